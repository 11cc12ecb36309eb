//! The learning job: a feedforward correction learned over repeated runs of one track
//! job (ILC, [`crate::control::learning`]), each trial from rest on a fresh stage. The
//! CLI's `track --learn` and the tracking panel's "Learn" both run it here, every trial
//! through [`super::track::run`].

use std::cell::Cell;
use std::ops::ControlFlow;
use std::sync::Arc;

use super::track::{TrackSpec, run};
use super::{JobError, Observer, SetupError};
use crate::control::learning::{Iteration, Learned, Learner, LearningConfig, learn};
use crate::stage::Stage;

/// A learning job: the run to learn on and how many updates.
#[derive(Debug, Clone)]
pub struct LearnSpec {
    /// The run each trial repeats (its corrections are the learner's).
    pub track: TrackSpec,
    /// Updates (trials: one more).
    pub iterations: usize,
    /// Whether every trial runs on the one stage, starting where the last trial left it
    /// (at 0 V, with whatever hysteresis, creep and drift it carries), as on a rig; the
    /// default. Without it each trial opens a fresh stage at rest.
    pub continuous: bool,
}

/// One finished trial: its number (0 without correction), how many are planned, and its
/// figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trial {
    /// The trial.
    pub trial: usize,
    /// Trials planned.
    pub of: usize,
    /// Its figures.
    pub iteration: Iteration,
}

impl LearnSpec {
    /// Learning `track` over `iterations` updates, checked: the controller has a
    /// feedforward to correct and the session measured the plant (the learning filter's
    /// model).
    pub fn new(track: TrackSpec, iterations: usize) -> Result<Self, SetupError> {
        let mode = track.setup.control.mode;
        if !mode.uses_feedforward() {
            return Err(SetupError::Unsupported(format!(
                "learning corrects the feedforward: use a controller with one (ff, composite, dynamic-ff or dynamic), not {}",
                mode.name()
            )));
        }
        if track.setup.plant.is_none() {
            return Err(SetupError::NoPlant {
                what: "learning".into(),
            });
        }
        Ok(Self {
            track,
            iterations,
            continuous: true,
        })
    }

    /// The learner (its Q-filter) for this run, on the measured plant.
    pub fn learner(&self) -> Result<Learner, SetupError> {
        let c = &self.track.setup.control;
        let plant = self.track.setup.plant.as_ref().ok_or(SetupError::NoPlant {
            what: "learning".into(),
        })?;
        Ok(Learner::new(
            plant,
            &c.designs(),
            c.mode,
            1.0 / c.control_rate_hz,
            self.ticks(),
            &LearningConfig::default(),
        ))
    }

    /// Ticks a trial lasts.
    pub fn ticks(&self) -> usize {
        let dt = 1.0 / self.track.setup.control.control_rate_hz;
        (self.track.trajectory.duration_s() / dt).round() as usize
    }
}

/// Runs the learning, each finished trial to `observer` (which may stop the learning:
/// the trials so far are kept). With [`LearnSpec::continuous`] every trial runs on the
/// stage `stage_for(0)` opens, each from where the last left it; otherwise trial `k` runs
/// on the stage `stage_for(k)` opens (fresh, at rest; on a simulated stage its noise
/// seed moved on by `k`, as repeated runs on a rig draw fresh noise). A trial that trips
/// or faults ends the job with its error.
pub fn run_learning<S: Stage>(
    spec: &LearnSpec,
    stage_for: &mut dyn FnMut(u64) -> Result<S, JobError>,
    observer: &mut dyn Observer<Trial>,
) -> Result<Learned, JobError> {
    run_learning_carried(spec, stage_for, observer).map(|(learned, _)| learned)
}

/// [`run_learning`], handing back the stage the continuous trials ran on (`None` for
/// fresh trials): the run that replays the table then starts where the last trial left
/// it, as it would on a rig, not on a stage the learning never saw.
pub fn run_learning_carried<S: Stage>(
    spec: &LearnSpec,
    stage_for: &mut dyn FnMut(u64) -> Result<S, JobError>,
    observer: &mut dyn Observer<Trial>,
) -> Result<(Learned, Option<S>), JobError> {
    let learner = spec.learner()?;
    let ticks = spec.ticks();
    let of = spec.iterations + 1;
    let halted = Cell::new(false);
    let mut trial_no = 0u64;
    let mut shared: Option<S> = None;
    let mut trial = |c: &[[f64; 2]]| -> Result<(Iteration, Vec<[f64; 2]>), JobError> {
        if halted.get() {
            return Err(JobError::Stopped);
        }
        let mut track = spec.track.clone();
        track.corrections = Some(Arc::new(c.to_vec()));
        let mut fresh;
        let stage = if spec.continuous {
            if shared.is_none() {
                shared = Some(stage_for(0)?);
            }
            match shared.as_mut() {
                Some(s) => s,
                None => return Err(JobError::failed("learning", "no stage")),
            }
        } else {
            fresh = stage_for(trial_no)?;
            &mut fresh
        };
        let mut errors = Vec::with_capacity(ticks);
        let out = run(&track, stage, &mut |s: &crate::control::Sample| {
            errors.push(s.error_um);
            ControlFlow::Continue(())
        })?;
        if let Some(trip) = out.record.trips.first() {
            return Err(JobError::failed(
                "learning",
                format!("trial {trial_no} tripped: {trip}"),
            ));
        }
        trial_no += 1;
        Ok((Iteration::of(&out.record.metrics), errors))
    };
    let result = learn(
        &learner,
        ticks,
        spec.iterations,
        &mut trial,
        &mut |j, it| {
            let t = Trial {
                trial: j,
                of,
                iteration: *it,
            };
            if observer.observe(&t).is_break() {
                halted.set(true);
            }
        },
    );
    match result {
        Ok(_) if halted.get() => Err(JobError::Stopped),
        Ok(learned) => Ok((learned, shared)),
        Err(e) => Err(e),
    }
}
