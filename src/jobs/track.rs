//! The track job: a trajectory under a controller on any stage. The CLI's `track`, the
//! worker's runs (the tracking panel, A/B) and the learning trials all build a
//! [`TrackSpec`] and run it here, so a figure seen in one is the figure of the others.

use std::ops::ControlFlow;
use std::sync::Arc;

use super::spec::{LoopPlan, loop_spec, plan_loop, session_models};
use super::{JobError, Observer, SetupError, safe_end};
use crate::control::controller::common_travel_um;
use crate::control::trajectory::{Axes, Kind, standard};
use crate::control::{
    LoopSpec, Mode, RunRecord, Sample, Shape, Trajectory, TrajectoryRun, run_trajectory_blocks,
};
use crate::session::Session;
use crate::stage::{Capabilities, Stage};

/// A standard trajectory asked for by its settings (the CLI's flags, the tracking
/// panel's fields).
#[derive(Debug, Clone, PartialEq)]
pub struct TrackRequest {
    /// The trajectory.
    pub kind: Kind,
    /// Stroke (sine, step) or diameter (circle, spiral), µm.
    pub amplitude_um: f64,
    /// Frequency, Hz (the trajectory's default if none).
    pub freq_hz: Option<f64>,
    /// Cycles (the trajectory's default if none).
    pub cycles: Option<f64>,
    /// The controller.
    pub mode: Mode,
    /// Which axes follow the path.
    pub axes: Axes,
    /// How long a step or a ramp is held after it, s.
    pub hold_s: Option<f64>,
}

impl TrackRequest {
    /// The trajectory, centred in the models' travel range.
    pub fn trajectory(
        &self,
        models: &[crate::hysteresis::BoucWenParams; 2],
    ) -> Result<Trajectory, SetupError> {
        let travel = common_travel_um(models, 150.0).unwrap_or(f64::INFINITY);
        let mut t = standard(
            self.kind,
            self.amplitude_um,
            self.freq_hz,
            self.cycles,
            travel,
        )?;
        t.axes = self.axes;
        if let Some(hold) = self.hold_s {
            match &mut t.shape {
                // The step's path lasts `at_s + cycles`: the hold is the part after it.
                Shape::Step { .. } => t.cycles = hold,
                Shape::Ramp { hold_s, .. } => *hold_s = hold,
                _ => {
                    return Err(SetupError::Unsupported(format!(
                        "--hold-s holds a step or a ramp at its end, not a {}",
                        t.shape.name()
                    )));
                }
            }
            t.validate()?;
        }
        Ok(t)
    }
}

/// A track job: the path, what its errors are relative to, the loop, any learned
/// correction, and the link's slew (for a host loop over a slow link).
#[derive(Debug, Clone)]
pub struct TrackSpec {
    /// The path (it starts where the stage rests, `start_um`).
    pub trajectory: Trajectory,
    /// Stroke the error percentages refer to, µm.
    pub stroke_um: f64,
    /// The loop.
    pub setup: LoopSpec,
    /// A learned correction of each stack's displacement per tick, replayed.
    pub corrections: Option<Arc<Vec<[f64; 2]>>>,
    /// The link's slew limit, V/s (a board's host loop holds each tick to one sample).
    pub link_slew_v_per_s: f64,
    /// Keep every tick in the record (a step's figures need them).
    pub keep_samples: bool,
}

impl TrackSpec {
    /// `trajectory` under controller `mode` with the session's loop, checked: the
    /// trajectory is valid, both axes have models, a dynamic controller has a plant.
    pub fn new(
        session: &Session,
        trajectory: Trajectory,
        stroke_um: f64,
        mode: Mode,
    ) -> Result<Self, SetupError> {
        trajectory.validate()?;
        Ok(Self {
            trajectory,
            stroke_um,
            setup: loop_spec(session, mode)?,
            corrections: None,
            link_slew_v_per_s: session.hardware.slew_v_per_s,
            keep_samples: false,
        })
    }

    /// The standard trajectory `request` asks for, on the session's loop.
    pub fn from_request(session: &Session, request: &TrackRequest) -> Result<Self, SetupError> {
        let trajectory = request.trajectory(&session_models(session)?)?;
        Self::new(session, trajectory, request.amplitude_um, request.mode)
    }

    /// The session's learned table for this run, replayed, or why it cannot be.
    pub fn replaying(mut self, session: &Session) -> Result<Self, SetupError> {
        let mode = self.setup.control.mode;
        let rate = session.control.control_rate_hz;
        match &session.learned {
            Some(t) if t.matches(&self.trajectory, mode, rate) => {
                self.corrections = Some(Arc::new(t.corrections()));
                Ok(self)
            }
            Some(t) => Err(SetupError::Unsupported(format!(
                "the session's learned table is for a {} run under {} at {} Hz, not this one: learn it with --learn N --save-session FILE",
                t.trajectory.shape.name(),
                t.mode.name(),
                t.control_rate_hz
            ))),
            None => Err(SetupError::Unsupported(
                "the session has no learned table: learn one with --learn N --save-session FILE"
                    .into(),
            )),
        }
    }

    /// Whether the run needs a loop on the host (feedback, or a correction added per tick).
    fn needs_host_loop(&self) -> bool {
        self.setup.control.mode.uses_feedback() || self.corrections.is_some()
    }

    /// The loop this run drives on a stage with `caps`: its rate and the gate's verdict.
    /// Refuses predicted-unstable gains, and a correction the link cannot keep up with.
    pub fn plan(&self, caps: &Capabilities) -> Result<LoopPlan, SetupError> {
        if self.corrections.is_some()
            && !self.setup.control.mode.uses_feedback()
            && (!caps.host_closed_loop
                || caps
                    .host_loop_max_rate_hz
                    .is_some_and(|m| m < self.setup.control.control_rate_hz))
        {
            return Err(SetupError::Unsupported(
                "a learned correction is applied tick by tick, at the session's control rate, which this link cannot keep".into(),
            ));
        }
        if self.needs_host_loop() && !caps.host_closed_loop {
            return Err(crate::control::LoopError::NeedsHostLoop {
                mode: self.setup.control.mode.name(),
            }
            .into());
        }
        plan_loop(
            &self.setup,
            caps,
            self.link_slew_v_per_s,
            self.corrections.is_some(),
        )
    }

    /// The loop's spec at the planned rate.
    pub fn planned(&self, plan: &LoopPlan) -> LoopSpec {
        LoopSpec {
            control: plan.control.clone(),
            ..self.setup.clone()
        }
    }

    /// The correction for tick `k` (0 past the table's end or without one).
    pub fn correction(&self, k: usize) -> [f64; 2] {
        self.corrections
            .as_ref()
            .and_then(|c| c.get(k).copied())
            .unwrap_or([0.0, 0.0])
    }
}

/// A finished track job.
#[derive(Debug, Clone)]
pub struct TrackRun {
    /// The figures, trips and warnings (and the ticks if the spec keeps them).
    pub record: RunRecord,
    /// What the gate predicted or warned before the run, for the user.
    pub notes: Vec<String>,
    /// Whether the observer stopped it before its end.
    pub stopped: bool,
}

/// Runs `spec` on `stage`, handing each tick (its time from the run's start) to
/// `observer`, which may stop it; the stage goes to 0 V at the end, and a stage that
/// does not get there fails the job. A stage that closes a loop on the host runs the
/// controller tick by tick ([`TrajectoryRun`], as the worker does a batch at a time); a
/// board that only plays whole segments gets the open-loop controllers' voltages
/// computed ahead ([`run_trajectory_blocks`]).
pub fn run<S: Stage>(
    spec: &TrackSpec,
    stage: &mut S,
    observer: &mut dyn Observer<Sample>,
) -> Result<TrackRun, JobError> {
    let result = run_on(spec, stage, observer);
    let safe = stage.go_safe();
    safe_end(result, safe)
}

fn run_on<S: Stage>(
    spec: &TrackSpec,
    stage: &mut S,
    observer: &mut dyn Observer<Sample>,
) -> Result<TrackRun, JobError> {
    let caps = stage.capabilities();
    let plan = spec.plan(&caps)?;
    if !caps.host_closed_loop {
        let s = spec.planned(&plan);
        let mut record = run_trajectory_blocks(
            stage,
            &s.control,
            s.models,
            s.plant.as_ref(),
            s.creep.as_ref(),
            &s.classes,
            &spec.trajectory,
            spec.stroke_um,
        )
        .map_err(SetupError::from)?;
        let mut stopped = false;
        for sample in &record.samples {
            if observer.observe(sample).is_break() {
                stopped = true;
                break;
            }
        }
        if !spec.keep_samples {
            record.samples = Vec::new();
        }
        return Ok(TrackRun {
            record,
            notes: plan.notes,
            stopped,
        });
    }
    let mut lp = spec
        .planned(&plan)
        .build(&mut *stage)
        .map_err(SetupError::from)?;
    let mut run = TrajectoryRun::new(
        &lp,
        &spec.trajectory,
        spec.stroke_um,
        spec.corrections.is_some(),
    );
    let mut kept = Vec::new();
    let mut stopped = false;
    while !run.done() {
        let c = spec.correction(run.tick());
        let mut s = run.step(&mut lp, c);
        s.t_s -= run.start_s();
        if spec.keep_samples {
            kept.push(s);
        }
        if observer.observe(&s) == ControlFlow::Break(()) {
            stopped = true;
            break;
        }
    }
    let mut record = run.finish(&lp);
    record.samples = kept;
    Ok(TrackRun {
        record,
        notes: plan.notes,
        stopped,
    })
}
