//! The control loop over a [`Stage`]: at every control tick the reference is sampled,
//! each axis's controller computes a limited voltage from the last measurement, the
//! stage runs that voltage for one control period (several plant samples, zero-order
//! hold), and the detector checks the tick. A trip ramps the outputs to 0 V through the
//! stage's safe state, opens the loop and is reported once.
//!
//! The measurement used at a tick is the last plant sample of the previous period: one
//! control period of delay, as on a real digital controller.

use serde::Serialize;

use super::controller::{AxisController, ControlConfig, Mode};
use super::internal_model::{InternalModel, Watch};
use super::inverse::DynamicInverse;
use super::metrics::{TrackingAccumulator, TrackingMetrics, tracking};
use super::pid::PidGains;
use super::safety::{Detector, TripReason};
use super::trajectory::Trajectory;
use crate::hysteresis::BoucWenParams;
use crate::stage::{Axis, Stage, StageError};

/// One control tick's telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Sample {
    /// Time since the loop started, s.
    pub t_s: f64,
    /// Reference, µm.
    pub reference_um: [f64; 2],
    /// Measured position (end of the tick), µm.
    pub measured_um: [f64; 2],
    /// Applied voltage, V.
    pub voltage_v: [f64; 2],
    /// Reference minus measured, µm.
    pub error_um: [f64; 2],
}

/// Errors that stop a loop from being built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LoopError {
    /// The plant rate is not a whole multiple of the control rate.
    #[error(
        "the stage's {plant_hz} Hz is not a whole multiple of the {control_hz} Hz control rate"
    )]
    Rates {
        /// Plant rate, Hz.
        plant_hz: f64,
        /// Control rate, Hz.
        control_hz: f64,
    },
    /// The stage cannot close a loop on the host.
    #[error("this stage cannot close a loop sample by sample on the host")]
    NoHostLoop,
    /// A loop was asked to take a controller made for another rate.
    #[error("the loop runs at {loop_hz} Hz; a controller set for {spec_hz} Hz cannot be put in it")]
    RateChanged {
        /// The loop's rate, Hz.
        loop_hz: f64,
        /// The controller's, Hz.
        spec_hz: f64,
    },
    /// A feedback controller was asked of a stage that only plays whole segments.
    #[error(
        "the {mode} controller needs a host closed loop, which this stage cannot run (it plays and records whole segments); use open or ff"
    )]
    NeedsHostLoop {
        /// The controller's name.
        mode: &'static str,
    },
    /// The stage faulted (it is at 0 V).
    #[error(transparent)]
    Stage(#[from] crate::stage::StageError),
    /// The link cannot keep the requested control rate.
    #[error(
        "a {control_hz} Hz host loop is faster than this link allows (about {max_hz:.0} Hz: one set and one read per tick)"
    )]
    LinkTooSlow {
        /// Requested control rate, Hz.
        control_hz: f64,
        /// What the link allows, Hz.
        max_hz: f64,
    },
}

/// A running control loop over a stage it owns (or borrows: `&mut S` is a stage too).
pub struct ClosedLoop<S: Stage> {
    stage: S,
    config: ControlConfig,
    axes: [AxisController; 2],
    mode: Mode,
    detector: Detector,
    dt_s: f64,
    t_s: f64,
    measured_um: [f64; 2],
    tripped: Option<TripReason>,
    tripped_at_s: Option<f64>,
    plant_per_tick: usize,
    rails_v: (f64, f64),
    plant: Option<crate::plant::PlantModel>,
    decoupling: [[f64; 2]; 2],
    /// The stage's answer when a trip could not bring it to 0 V.
    not_safe: Option<StageError>,
}

const IDENTITY: [[f64; 2]; 2] = [[1.0, 0.0], [0.0, 1.0]];

/// The most preview ticks a dynamic inverse may ask for (one per unstable plant zero).
pub const MAX_PREVIEW_TICKS: usize = 7;

/// The map from the wanted measured positions to the mechanism's own motions that the
/// measured low-frequency coupling implies: each measured axis sees its own motion plus
/// a share of the other's (`y = y_m + c_xy x_m`), so the motions are the inverse of
/// `[[1, c_yx], [c_xy, 1]]` applied to the wanted positions.
fn decoupling(plant: &crate::plant::PlantModel) -> [[f64; 2]; 2] {
    let (cxy, cyx) = (
        plant.coupling_x_to_y_pct / 100.0,
        plant.coupling_y_to_x_pct / 100.0,
    );
    let det = 1.0 - cxy * cyx;
    if !det.is_finite() || det.abs() < 1e-6 {
        return IDENTITY;
    }
    [[1.0 / det, -cyx / det], [-cxy / det, 1.0 / det]]
}

impl<S: Stage> ClosedLoop<S> {
    /// A loop over `stage` with feedforward models for X and Y.
    pub fn new(
        stage: S,
        config: ControlConfig,
        models: [BoucWenParams; 2],
    ) -> Result<Self, LoopError> {
        let caps = stage.capabilities();
        if !caps.host_closed_loop {
            return Err(LoopError::NoHostLoop);
        }
        if let Some(max_hz) = caps.host_loop_max_rate_hz
            && config.control_rate_hz > max_hz
        {
            return Err(LoopError::LinkTooSlow {
                control_hz: config.control_rate_hz,
                max_hz,
            });
        }
        let ratio = caps.sample_rate_hz / config.control_rate_hz;
        if (ratio - ratio.round()).abs() > 1e-9 || ratio < 1.0 {
            return Err(LoopError::Rates {
                plant_hz: caps.sample_rate_hz,
                control_hz: config.control_rate_hz,
            });
        }
        let rails_v = (caps.voltage_min_v, caps.voltage_max_v);
        let axes = [
            AxisController::new(models[0], config.design(Axis::X), &config, rails_v),
            AxisController::new(models[1], config.design(Axis::Y), &config, rails_v),
        ];
        let dt_s = 1.0 / config.control_rate_hz;
        let plant_per_tick = ratio.round() as usize;
        Ok(Self {
            stage,
            detector: Detector::new(config.safety, dt_s),
            mode: config.mode,
            config,
            axes,
            dt_s,
            t_s: 0.0,
            measured_um: [0.0, 0.0],
            tripped: None,
            tripped_at_s: None,
            plant_per_tick,
            rails_v,
            plant: None,
            decoupling: IDENTITY,
            not_safe: None,
        })
    }

    /// A loop over `stage` that knows what the session measured: [`Self::new`], then
    /// [`Self::set_plant`] and [`Self::set_creep`] (each optional, as a session may not
    /// have measured them yet).
    pub fn measured(
        stage: S,
        config: ControlConfig,
        models: [BoucWenParams; 2],
        plant: Option<crate::plant::PlantModel>,
        creep: Option<&super::creep::CreepModels>,
    ) -> Result<Self, LoopError> {
        let mut lp = Self::new(stage, config, models)?;
        lp.set_plant(plant);
        lp.set_creep(creep);
        Ok(lp)
    }

    /// Gives the detector the measured plant: its bands move to the plant's modes (folded
    /// into this loop's band) and its decay expectations follow their damping.
    /// The dynamic modes invert its linear dynamics and take out its cross-axis
    /// coupling.
    pub fn set_plant(&mut self, plant: Option<crate::plant::PlantModel>) {
        self.detector = Detector::for_loop(
            self.config.safety,
            self.config.control_rate_hz,
            &self.config.designs(),
            plant.as_ref(),
        );
        for (i, axis) in [Axis::X, Axis::Y].into_iter().enumerate() {
            let inverse = plant
                .as_ref()
                .and_then(|p| DynamicInverse::new(p.axis(axis), self.dt_s).ok());
            self.axes[i].set_dynamic(inverse);
        }
        self.decoupling = plant.as_ref().map_or(IDENTITY, decoupling);
        self.plant = plant;
    }

    /// Gives the dynamic modes the creep to compensate (or none); the compensation
    /// starts from a stack at rest.
    pub fn set_creep(&mut self, creep: Option<&super::creep::CreepModels>) {
        for (i, a) in self.axes.iter_mut().enumerate() {
            a.set_creep(creep.map(|c| {
                super::creep::CreepInverse::new(if i == 0 { &c.x } else { &c.y }, self.dt_s)
            }));
        }
    }

    /// Whether the dynamic modes can run (a measured plant gave both axes an inverse).
    pub fn has_dynamic_inverse(&self) -> bool {
        self.axes.iter().all(|a| a.dynamic().is_some())
    }

    /// The controller in use.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Switches controller; the new one starts from rest but the output continues from
    /// the present voltage (through the slew limit).
    pub fn set_mode(&mut self, mode: Mode) {
        if mode != self.mode {
            for a in &mut self.axes {
                let at = a.output_v();
                a.reset(&self.config, self.rails_v, at);
            }
            self.mode = mode;
        }
    }

    /// Changes the gains of both axes without a bump.
    pub fn set_gains(&mut self, gains: [PidGains; 2]) {
        self.axes[0].set_gains(gains[0]);
        self.axes[1].set_gains(gains[1]);
        self.config.gains_x = gains[0];
        self.config.gains_y = gains[1];
        // New gains, new expectations of how the loop rings.
        self.detector = Detector::for_loop(
            self.config.safety,
            self.config.control_rate_hz,
            &self.config.designs(),
            self.plant.as_ref(),
        );
    }

    /// Changes the feedback of both axes live (structure, gains, notches, damping loop,
    /// from `feedback`'s control section; rates, limits and thresholds stay), without a
    /// bump where the structure stays.
    pub fn set_feedback(&mut self, feedback: &ControlConfig) {
        self.config.take_feedback(feedback);
        for (a, d) in self.axes.iter_mut().zip(self.config.designs()) {
            a.set_design(d);
        }
        self.detector = Detector::for_loop(
            self.config.safety,
            self.config.control_rate_hz,
            &self.config.designs(),
            self.plant.as_ref(),
        );
    }

    /// The feedforward models in use (X, Y).
    pub fn models(&self) -> [BoucWenParams; 2] {
        [*self.axes[0].model(), *self.axes[1].model()]
    }

    /// The measured plant the detector uses, if any.
    pub fn plant(&self) -> Option<&crate::plant::PlantModel> {
        self.plant.as_ref()
    }

    /// Each axis's dynamic inverse (X, Y), where the measured plant gave one.
    pub fn dynamic(&self) -> [Option<&DynamicInverse>; 2] {
        [self.axes[0].dynamic(), self.axes[1].dynamic()]
    }

    /// The control section in use (its feedback as last changed).
    pub fn config(&self) -> &ControlConfig {
        &self.config
    }

    /// Each axis's feedback contribution at the last tick, before the limiter, V.
    pub fn feedback_v(&self) -> [f64; 2] {
        [self.axes[0].feedback_v(), self.axes[1].feedback_v()]
    }

    /// The gains in use.
    pub fn gains(&self) -> [PidGains; 2] {
        [self.axes[0].gains(), self.axes[1].gains()]
    }

    /// Why the loop tripped, if it did.
    pub fn tripped(&self) -> Option<&TripReason> {
        self.tripped.as_ref()
    }

    /// Loop time at which it tripped, s.
    pub fn tripped_at_s(&self) -> Option<f64> {
        self.tripped_at_s
    }

    /// Clears a trip so the loop can run again (the controllers restart from rest).
    pub fn rearm(&mut self) {
        self.tripped = None;
        self.not_safe = None;
        self.tripped_at_s = None;
        for a in &mut self.axes {
            a.reset(&self.config, self.rails_v, 0.0);
        }
        self.detector = Detector::for_loop(
            self.config.safety,
            self.config.control_rate_hz,
            &self.config.designs(),
            self.plant.as_ref(),
        );
    }

    /// Replaces the control section (at the loop's rate) and the models: both axes'
    /// controllers are built anew from rest and continue from the present voltage; the
    /// detector follows the new feedback. Dynamic inverse, creep and class come after
    /// (see [`super::loop_spec::LoopSpec`]).
    pub(super) fn replace_controllers(
        &mut self,
        config: ControlConfig,
        models: [BoucWenParams; 2],
    ) {
        self.mode = config.mode;
        self.config = config;
        for (i, axis) in [Axis::X, Axis::Y].into_iter().enumerate() {
            let at = self.axes[i].output_v();
            self.axes[i] = AxisController::new(
                models[i],
                self.config.design(axis),
                &self.config,
                self.rails_v,
            );
            self.axes[i].reset(&self.config, self.rails_v, at);
        }
        self.detector = Detector::for_loop(
            self.config.safety,
            self.config.control_rate_hz,
            &self.config.designs(),
            self.plant.as_ref(),
        );
    }

    /// Replaces the feedforward models (the controllers restart from the present
    /// voltage).
    pub fn set_models(&mut self, models: [BoucWenParams; 2]) {
        for i in 0..2 {
            let at = self.axes[i].output_v();
            let design = self.axes[i].design().clone();
            let (dynamic, creep, class) = (
                self.axes[i].dynamic().cloned(),
                self.axes[i].creep().cloned(),
                self.axes[i].class().cloned(),
            );
            self.axes[i] = AxisController::new(models[i], design, &self.config, self.rails_v);
            self.axes[i].set_dynamic(dynamic);
            self.axes[i].set_creep(creep);
            self.axes[i].set_class(class);
            self.axes[i].reset(&self.config, self.rails_v, at);
        }
    }

    /// Puts in (or takes out) a richer hysteresis class for each axis's feedforward
    /// (the session's `model.class_models()`); an axis without one inverts Bouc–Wen.
    pub fn set_class_models(&mut self, models: [Option<crate::hysteresis::class::ClassModel>; 2]) {
        let [x, y] = models;
        self.axes[0].set_class(x);
        self.axes[1].set_class(y);
    }

    /// Why the stage did not confirm 0 V after a trip, if it did not.
    pub fn not_safe(&self) -> Option<&StageError> {
        self.not_safe.as_ref()
    }

    /// The stage.
    pub fn stage_mut(&mut self) -> &mut S {
        &mut self.stage
    }

    /// Gives the stage back.
    pub fn into_stage(self) -> S {
        self.stage
    }

    /// Loop time, s.
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// The latest measured position, µm.
    pub fn measured_um(&self) -> [f64; 2] {
        self.measured_um
    }

    /// The control period, s.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    fn trip(&mut self, reason: TripReason) {
        if self.tripped.is_none() {
            self.tripped = Some(reason);
            self.tripped_at_s = Some(self.t_s + self.dt_s);
            // The stage ramps its own outputs to 0 V; the controllers follow. A stage
            // that cannot confirm it is kept as the trip's second word.
            if let Err(e) = self.stage.go_safe() {
                self.not_safe = Some(e);
            }
            for a in &mut self.axes {
                a.reset(&self.config, self.rails_v, 0.0);
            }
        }
    }

    /// One control tick toward `reference_um`. After a trip the loop stays open at 0 V.
    pub fn tick(&mut self, reference_um: [f64; 2]) -> Sample {
        self.tick_injected(reference_um, [0.0, 0.0])
    }

    /// One control tick along a planned reference: `reference(d)` is the reference `d`
    /// seconds after this tick, for any `d ≥ 0`. The feedback compares the reference now
    /// with the measurement; the dynamic modes read it ahead by their inverse's advance
    /// (preview); `correction_um` is a learned correction of each stack's displacement
    /// ([`super::learning`]). The sample pairs the measurement at the end of the tick
    /// with the reference at that same instant, so its error is what a user would
    /// measure.
    pub fn tick_planned(
        &mut self,
        reference: &dyn Fn(f64) -> [f64; 2],
        correction_um: [f64; 2],
    ) -> Sample {
        let now = reference(0.0);
        let mut voltage_v = [0.0, 0.0];
        if self.tripped.is_none() {
            voltage_v = planned_step(
                &mut self.axes,
                self.mode,
                &self.decoupling,
                self.dt_s,
                reference,
                correction_um,
                self.measured_um,
            );
            self.hold_and_check(now, &mut voltage_v);
        }
        self.finish_tick(reference(self.dt_s), voltage_v)
    }

    /// [`Self::tick`] with `injection_v` added to each axis's drive after the controller
    /// and before the limiter: the test signal of a loop-gain measurement (the loop's
    /// own contribution comes back as [`Self::feedback_v`]).
    pub fn tick_injected(&mut self, reference_um: [f64; 2], injection_v: [f64; 2]) -> Sample {
        let mut voltage_v = [0.0, 0.0];
        if self.tripped.is_none() {
            voltage_v = AxisController::step_both(
                &mut self.axes,
                self.mode,
                reference_um,
                [&reference_um[..1], &reference_um[1..]],
                [0.0, 0.0],
                self.measured_um,
                injection_v,
            );
            self.hold_and_check(reference_um, &mut voltage_v);
        }
        self.finish_tick(reference_um, voltage_v)
    }

    /// Holds the voltages for one period and lets the detector check the tick.
    fn hold_and_check(&mut self, reference_um: [f64; 2], voltage_v: &mut [f64; 2]) {
        match self
            .stage
            .hold(voltage_v[0], voltage_v[1], self.plant_per_tick)
        {
            Ok(m) => self.measured_um = m,
            Err(e) => self.trip(TripReason::StageFault {
                message: stage_message(&e),
            }),
        }
        if self.tripped.is_none()
            && let Some(reason) = self.detector.check(
                reference_um,
                self.measured_um,
                *voltage_v,
                [self.axes[0].feedback_v(), self.axes[1].feedback_v()],
                self.rails_v,
                self.mode.uses_feedback(),
            )
        {
            self.trip(reason);
        }
    }

    /// The end of a tick: after a trip the plant runs on at 0 V; the clock advances and
    /// the sample pairs the measurement with `reference_um`.
    fn finish_tick(&mut self, reference_um: [f64; 2], mut voltage_v: [f64; 2]) -> Sample {
        if self.tripped.is_some() {
            // Open loop at 0 V: keep the plant (and its clock) running so the record
            // shows the ring-down.
            voltage_v = [0.0, 0.0];
            if let Ok(m) = self.stage.hold(0.0, 0.0, self.plant_per_tick) {
                self.measured_um = m;
            }
        }
        self.t_s += self.dt_s;
        Sample {
            t_s: self.t_s,
            reference_um,
            measured_um: self.measured_um,
            voltage_v,
            error_um: [
                reference_um[0] - self.measured_um[0],
                reference_um[1] - self.measured_um[1],
            ],
        }
    }
}

/// Both axes' controllers stepped along a planned reference (see
/// [`ClosedLoop::tick_planned`]): the dynamic modes read the reference ahead by their
/// inverse's advance and preview, mapped to the mechanism's own motions by `decoupling`.
fn planned_step(
    axes: &mut [AxisController; 2],
    mode: Mode,
    decoupling: &[[f64; 2]; 2],
    dt_s: f64,
    reference: &dyn Fn(f64) -> [f64; 2],
    correction_um: [f64; 2],
    measured_um: [f64; 2],
) -> [f64; 2] {
    let now = reference(0.0);
    let mut ahead = [[0.0; MAX_PREVIEW_TICKS + 1]; 2];
    let mut len = [1; 2];
    for i in 0..2 {
        ahead[i] = [now[i]; MAX_PREVIEW_TICKS + 1];
        if mode.is_dynamic()
            && let Some(d) = axes[i].dynamic()
        {
            len[i] = (d.preview_ticks() + 1).min(ahead[i].len());
            let advance = d.advance_s();
            for (j, a) in ahead[i].iter_mut().enumerate().take(len[i]) {
                let r = reference(advance + j as f64 * dt_s);
                *a = decoupling[i][0] * r[0] + decoupling[i][1] * r[1];
            }
        }
    }
    AxisController::step_both(
        axes,
        mode,
        now,
        [&ahead[0][..len[0]], &ahead[1][..len[1]]],
        correction_um,
        measured_um,
        [0.0, 0.0],
    )
}

fn stage_message(e: &StageError) -> String {
    e.to_string()
}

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

/// The controller configuration for a host loop over a stage whose link limits the loop
/// rate (`caps.host_loop_max_rate_hz`): the control rate drops to the fastest whole
/// divisor of the stage's rate under that limit, and the voltage slew to what keeps each
/// tick's step within one sample of `link_slew_v_per_s` (a level change is a step at the
/// DAC). Unchanged when the stage keeps any rate.
pub fn link_rate_config(
    mut config: ControlConfig,
    caps: &crate::stage::Capabilities,
    link_slew_v_per_s: f64,
) -> ControlConfig {
    if let Some(max_hz) = caps.host_loop_max_rate_hz
        && max_hz >= 1.0
        && config.control_rate_hz > max_hz
    {
        let rate = caps.sample_rate_hz / (caps.sample_rate_hz / max_hz).ceil();
        config.control_rate_hz = rate;
        config.slew_v_per_s = config
            .slew_v_per_s
            .min(0.9 * link_slew_v_per_s / caps.sample_rate_hz * rate);
    }
    config
}

/// The figures of a run's ticks over the path (after the ramp-in).
fn record_of(
    samples: Vec<Sample>,
    trajectory: &Trajectory,
    stroke_um: f64,
    trips: Vec<String>,
    mode: Mode,
) -> RunRecord {
    let path: Vec<Sample> = samples
        .iter()
        .filter(|s| trajectory.on_path(s.t_s))
        .copied()
        .collect();
    let t: Vec<f64> = path.iter().map(|s| s.t_s - trajectory.ramp_in_s).collect();
    let col = |f: &dyn Fn(&Sample) -> f64| path.iter().map(f).collect::<Vec<f64>>();
    let (rx, ry) = (col(&|s| s.reference_um[0]), col(&|s| s.reference_um[1]));
    let (mx, my) = (col(&|s| s.measured_um[0]), col(&|s| s.measured_um[1]));
    let metrics = tracking(
        &t,
        [&rx, &ry],
        [&mx, &my],
        stroke_um,
        trajectory.center_um(),
        trajectory.freq_hz(),
    );
    RunRecord {
        samples,
        metrics,
        trips,
        warnings: Vec::new(),
        mode,
    }
}

/// Runs a trajectory open loop or under feedforward (static, or dynamic on the measured
/// `plant` with the measured `creep` compensated) on a stage that can only play and
/// record whole blocks (a hardware link): the controller's voltages are computed ahead at
/// the control rate (neither mode uses the measurement), held for each control period,
/// played through [`crate::stage::run_waveform`], and the measurement at the end of each
/// period becomes that tick's sample — the same figures [`run_trajectory`] gives.
// Issue 30 gathers these into one track job spec; until then each is its own argument.
#[allow(clippy::too_many_arguments)]
pub fn run_trajectory_blocks(
    stage: &mut dyn Stage,
    config: &ControlConfig,
    models: [BoucWenParams; 2],
    plant: Option<&crate::plant::PlantModel>,
    creep: Option<&super::creep::CreepModels>,
    classes: &[Option<crate::hysteresis::class::ClassModel>; 2],
    trajectory: &Trajectory,
    stroke_um: f64,
) -> Result<RunRecord, LoopError> {
    if config.mode.uses_feedback() {
        return Err(LoopError::NeedsHostLoop {
            mode: config.mode.name(),
        });
    }
    let caps = stage.capabilities();
    let ratio = caps.sample_rate_hz / config.control_rate_hz;
    if (ratio - ratio.round()).abs() > 1e-9 || ratio < 1.0 {
        return Err(LoopError::Rates {
            plant_hz: caps.sample_rate_hz,
            control_hz: config.control_rate_hz,
        });
    }
    let per_tick = ratio.round() as usize;
    let rails = (caps.voltage_min_v, caps.voltage_max_v);
    let mut axes = [
        AxisController::new(models[0], config.design(Axis::X), config, rails),
        AxisController::new(models[1], config.design(Axis::Y), config, rails),
    ];
    let dt = 1.0 / config.control_rate_hz;
    let mut coupling = IDENTITY;
    if let Some(p) = plant {
        for (a, axis) in axes.iter_mut().zip([Axis::X, Axis::Y]) {
            a.set_dynamic(DynamicInverse::new(p.axis(axis), dt).ok());
        }
        coupling = decoupling(p);
    }
    if let Some(c) = creep {
        axes[0].set_creep(Some(super::creep::CreepInverse::new(&c.x, dt)));
        axes[1].set_creep(Some(super::creep::CreepInverse::new(&c.y, dt)));
    }
    for (a, class) in axes.iter_mut().zip(classes) {
        a.set_class(class.clone());
    }
    let ticks = (trajectory.duration_s() / dt).round() as usize;
    let mut refs = Vec::with_capacity(ticks);
    let (mut xv, mut yv) = (
        Vec::with_capacity(ticks * per_tick),
        Vec::with_capacity(ticks * per_tick),
    );
    for k in 0..ticks {
        let now = k as f64 * dt;
        let plan = |d: f64| trajectory.reference(now + d);
        // Neither mode reads the measurement: the reference stands in for it.
        let v = planned_step(
            &mut axes,
            config.mode,
            &coupling,
            dt,
            &plan,
            [0.0, 0.0],
            plan(0.0),
        );
        xv.extend(std::iter::repeat_n(v[0], per_tick));
        yv.extend(std::iter::repeat_n(v[1], per_tick));
        // The sample pairs the measurement at the end of the tick with the reference
        // at that instant.
        refs.push((plan(dt), v));
    }
    let m = crate::stage::run_waveform(stage, &xv, &yv)?;
    let samples = refs
        .iter()
        .enumerate()
        .map(|(k, (r, v))| {
            let i = ((k + 1) * per_tick - 1).min(m.len().saturating_sub(1));
            let y = [m.x_um[i], m.y_um[i]];
            Sample {
                t_s: (k + 1) as f64 * dt,
                reference_um: *r,
                measured_um: y,
                voltage_v: *v,
                error_um: [r[0] - y[0], r[1] - y[1]],
            }
        })
        .collect();
    Ok(record_of(
        samples,
        trajectory,
        stroke_um,
        Vec::new(),
        config.mode,
    ))
}
