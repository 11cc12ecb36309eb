//! A trajectory run over a loop: [`TrajectoryRun`] steps it a tick at a time (the
//! controller, the internal model at a periodic reference's harmonics, the figures as the
//! ticks arrive), and the `run_trajectory*` helpers drive it to the end.

use super::*;

/// A finished run: the record, its figures and any trip.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunRecord {
    /// Every tick.
    #[serde(skip)]
    pub samples: Vec<Sample>,
    /// Tracking figures after the ramp-in.
    pub metrics: TrackingMetrics,
    /// Trip reasons (empty if none).
    pub trips: Vec<String>,
    /// What the run changed on its own and why (empty if nothing).
    pub warnings: Vec<String>,
    /// The controller.
    pub mode: Mode,
}

/// Runs a whole trajectory through a loop and computes its figures over the path (after
/// the ramp-in). `stroke_um` is what the error percentage refers to. Keeps every tick in
/// [`RunRecord::samples`]; a long run should use [`run_trajectory_into`].
pub fn run_trajectory<S: Stage>(
    lp: &mut ClosedLoop<S>,
    trajectory: &Trajectory,
    stroke_um: f64,
) -> RunRecord {
    let ticks = (trajectory.duration_s() / lp.dt_s()).round() as usize;
    let mut samples = Vec::with_capacity(ticks);
    let mut record = run_trajectory_into(lp, trajectory, stroke_um, &mut |s| samples.push(*s));
    record.samples = samples;
    record
}

/// [`run_trajectory`] that hands each tick to `sink` as it happens and keeps none: the
/// figures are computed as the run goes, so memory stays flat however long it is.
pub fn run_trajectory_into<S: Stage>(
    lp: &mut ClosedLoop<S>,
    trajectory: &Trajectory,
    stroke_um: f64,
    sink: &mut dyn FnMut(&Sample),
) -> RunRecord {
    run_trajectory_with(lp, trajectory, stroke_um, &[], sink)
}

/// [`run_trajectory_into`] with a learned correction of each stack's displacement per
/// tick (`corrections_um[k]` at tick k; ticks past its end get none): a learning
/// iteration, or the replay of a learned table.
pub fn run_trajectory_with<S: Stage>(
    lp: &mut ClosedLoop<S>,
    trajectory: &Trajectory,
    stroke_um: f64,
    corrections_um: &[[f64; 2]],
    sink: &mut dyn FnMut(&Sample),
) -> RunRecord {
    let mut run = TrajectoryRun::new(lp, trajectory, stroke_um, !corrections_um.is_empty());
    while !run.done() {
        let c = corrections_um
            .get(run.tick())
            .copied()
            .unwrap_or([0.0, 0.0]);
        let mut s = run.step(lp, c);
        s.t_s -= run.start_s();
        sink(&s);
    }
    run.finish(lp)
}

/// A trajectory run over a loop, one tick at a time: the controller, the internal model
/// the dynamic mode adds at a periodic reference's harmonics, and the figures as the ticks
/// arrive. [`run_trajectory_with`] drives it to the end in one call; the worker drives the
/// same object a telemetry batch at a time, so a run in the GUI and one on the command
/// line are the same computation (issue 30).
#[derive(Debug)]
pub struct TrajectoryRun {
    trajectory: Trajectory,
    ticks: usize,
    tick: usize,
    start_s: f64,
    dt: f64,
    metrics: TrackingAccumulator,
    internal: Option<(InternalModel, Watch)>,
    warnings: Vec<String>,
}

impl TrajectoryRun {
    /// A run of `trajectory` (its stroke `stroke_um` for the figures) starting at the
    /// loop's present time. `learned` says a learned correction will be added to every
    /// tick: the internal model then stays out (the table does its job).
    pub fn new<S: Stage>(
        lp: &ClosedLoop<S>,
        trajectory: &Trajectory,
        stroke_um: f64,
        learned: bool,
    ) -> Self {
        let dt = lp.dt_s();
        let ticks = (trajectory.duration_s() / dt).round() as usize;
        let metrics =
            TrackingAccumulator::new(stroke_um, trajectory.center_um(), trajectory.freq_hz());
        // Under the dynamic controller a periodic reference's harmonics get an internal
        // model (not while a learned table does that job).
        let mut internal = match (lp.mode(), trajectory.freq_hz(), lp.plant()) {
            (Mode::Dynamic, Some(f0), Some(plant)) if !learned => Some((
                InternalModel::new(plant, &lp.config().designs(), true, dt, f0),
                Watch::new(f0, dt, stroke_um),
            )),
            _ => None,
        };
        let mut warnings = Vec::new();
        if internal.as_ref().is_some_and(|(im, _)| !im.is_active()) {
            internal = None;
            warnings.push(
                "no internal model at the reference's harmonics: this loop leaves a lightly damped mode in the correction path (it peaks over 20 dB on the measured model); a damping structure (irc, ppf) takes one"
                    .to_owned(),
            );
        }
        Self {
            trajectory: trajectory.clone(),
            ticks,
            tick: 0,
            start_s: lp.time_s(),
            dt,
            metrics,
            internal,
            warnings,
        }
    }

    /// Ticks the run lasts.
    pub fn ticks(&self) -> usize {
        self.ticks
    }

    /// Ticks done.
    pub fn tick(&self) -> usize {
        self.tick
    }

    /// Whether every tick is done.
    pub fn done(&self) -> bool {
        self.tick >= self.ticks
    }

    /// The loop's time at the run's start, s.
    pub fn start_s(&self) -> f64 {
        self.start_s
    }

    /// The trajectory.
    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }

    /// The reference at the next tick, µm.
    pub fn next_reference_um(&self) -> [f64; 2] {
        self.trajectory.reference(self.tick as f64 * self.dt)
    }

    /// One tick with the learned correction `correction_um` (0 without learning): the
    /// sample on the loop's own clock.
    pub fn step<S: Stage>(&mut self, lp: &mut ClosedLoop<S>, correction_um: [f64; 2]) -> Sample {
        let now = self.tick as f64 * self.dt;
        self.tick += 1;
        let mut c = correction_um;
        if let Some((im, _)) = &self.internal {
            let m = im.correction(now);
            c = [c[0] + m[0], c[1] + m[1]];
        }
        let trajectory = &self.trajectory;
        let s = lp.tick_planned(&|d| trajectory.reference(now + d), c);
        let mut diverged = None;
        if let Some((im, watch)) = &mut self.internal {
            im.update(now, s.error_um);
            diverged = watch.push(s.error_um, s.reference_um);
        }
        let t = s.t_s - self.start_s;
        if let Some((rms, best)) = diverged {
            self.internal = None;
            self.warnings.push(format!(
                "the internal model at the reference's harmonics diverged (a period's rms error {rms:.3} µm where its best period would give {best:.3} µm) and was switched off at {t:.3} s"
            ));
        }
        if self.trajectory.on_path(t) {
            self.metrics
                .push(t - self.trajectory.ramp_in_s, s.reference_um, s.measured_um);
        }
        s
    }

    /// The run's record: its figures, the loop's trips and what the run changed on its
    /// own. The samples are the caller's to keep.
    pub fn finish<S: Stage>(self, lp: &ClosedLoop<S>) -> RunRecord {
        let mut trips: Vec<String> = lp.tripped().map(|r| r.to_string()).into_iter().collect();
        if let Some(e) = lp.not_safe() {
            trips.push(format!("the stage did not confirm 0 V after the trip: {e}"));
        }
        RunRecord {
            samples: Vec::new(),
            metrics: self.metrics.finish(),
            trips,
            warnings: self.warnings,
            mode: lp.mode(),
        }
    }
}
