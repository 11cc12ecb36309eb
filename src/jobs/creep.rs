//! The creep identification: a shaped step held under the dynamic feedforward, the
//! drift after it fitted per axis ([`crate::control::creep::fit`]) and refined once, for
//! `experiment creep`, the worker and the tracking panel alike.

use super::spec::loop_spec;
use super::{JobError, Observer, SetupError, safe_end};
use crate::control::creep::{CreepModel, CreepModels, fit};
use crate::control::{LoopSpec, Mode, Shape, Trajectory, TrajectoryRun};
use crate::session::Session;
use crate::stage::Stage;

/// Time at constant velocity of the shaped step, s.
const PASS_S: f64 = 0.02;
/// Its raised-cosine blends, s (the dynamic feedforward follows it without ringing).
const BLEND_S: f64 = 0.005;
/// Holds a creep identification takes: without compensation, with the first fit, with
/// the refined one.
pub const HOLDS: usize = 3;

/// What to hold, under what.
#[derive(Debug, Clone)]
pub struct CreepSpec {
    /// The step, µm.
    pub step_um: f64,
    /// How long it is held, s.
    pub hold_s: f64,
    /// The session's loop under the dynamic feedforward (its creep is replaced by each
    /// hold's own).
    pub setup: LoopSpec,
    /// Where the models came from, for the session.
    pub session_name: String,
}

/// Where the identification is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CreepProgress {
    /// The hold (0: uncompensated, 1: the first fit, 2: the refined one).
    pub hold: usize,
    /// Stage time held so far in this hold, s.
    pub held_s: f64,
    /// The hold's length after the step, s.
    pub hold_s: f64,
}

/// What it found.
#[derive(Debug, Clone, PartialEq)]
pub struct CreepOutput {
    /// The step, µm.
    pub step_um: f64,
    /// How long it was held, s.
    pub hold_s: f64,
    /// Drift from 0.5 s to the end without compensation, % of the step, X and Y.
    pub drift_pct: [f64; 2],
    /// The same with the fitted models compensated.
    pub compensated_drift_pct: [f64; 2],
    /// The fitted models (for the session's `model.creep`).
    pub models: CreepModels,
}

impl CreepSpec {
    /// A `step_um` step held `hold_s` on `session`'s loop: the dynamic feedforward,
    /// which inverts the measured plant, so the session needs one.
    pub fn new(session: &Session, step_um: f64, hold_s: f64) -> Result<Self, SetupError> {
        let finite_positive = |field, value: f64, expected| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(SetupError::Setting {
                    field,
                    value,
                    expected,
                })
            }
        };
        finite_positive("step_um", step_um, "a step above 0 µm")?;
        finite_positive("hold_s", hold_s, "a hold above 0 s")?;
        let setup = loop_spec(session, Mode::DynamicFeedforward).map_err(|e| match e {
            SetupError::NoPlant { .. } => SetupError::NoPlant {
                what: "the creep test (it holds a step under the dynamic feedforward)".into(),
            },
            other => other,
        })?;
        Ok(Self {
            step_um,
            hold_s,
            setup,
            session_name: session.name.clone(),
        })
    }

    fn trajectory(&self) -> Trajectory {
        Trajectory::new(
            Shape::Ramp {
                from_um: 0.0,
                to_um: self.step_um,
                pass_s: PASS_S,
                blend_s: BLEND_S,
                hold_s: self.hold_s,
            },
            1.0,
        )
    }
}

/// One hold's record after the step: the bin times, s, and the mean position, µm.
type Held = (Vec<f64>, [Vec<f64>; 2]);

/// Identifies the creep: three holds, each from rest on a stage `stage_for(hold)` gives
/// (a fresh one each: the creep of one hold must not be the start of the next), each
/// ended at 0 V. The first is without compensation (the creep itself), the second with
/// its fit compensated (what that left is fitted again and added), the third with the
/// sum (the figure reported). The observer sees each hold's progress every 0.1 s of
/// stage time; a `Break` stops the job.
pub fn run(
    spec: &CreepSpec,
    stage_for: &mut dyn FnMut(usize) -> Result<Box<dyn Stage>, JobError>,
    observer: &mut dyn Observer<CreepProgress>,
) -> Result<CreepOutput, JobError> {
    let traj = spec.trajectory();
    traj.validate().map_err(SetupError::from)?;
    let source = format!(
        "a {} µm step held {} s under dynamic feedforward, fitted and refined once ({}), {}",
        spec.step_um,
        spec.hold_s,
        spec.session_name,
        crate::plant::utc_now_rfc3339()
    );
    let mut hold = |index: usize, creep: Option<&CreepModels>| -> Result<Held, JobError> {
        let mut stage = stage_for(index)?;
        let result = hold_once(spec, &traj, index, creep, stage.as_mut(), observer);
        let safe = stage.go_safe();
        safe_end(result, safe)
    };
    let (t0, raw) = hold(0, None)?;
    let first = CreepModels {
        x: fit(&t0, &raw[0])?,
        y: fit(&t0, &raw[1])?,
        source: source.clone(),
    };
    let (t1, left) = hold(1, Some(&first))?;
    // The compensation's efficiency e: the share of the creep the first fit took out.
    // The compensation eases the drive off on the hysteresis inverse's reversal branch,
    // whose slope the model (fitted to full loops) gets wrong by several %, so e is not
    // 1. What the first fit left is fitted and added scaled by 1/e, a Newton step rather
    // than a fixed-point one, so that a gain error does not leave (1 − e)² behind.
    let efficiency = |axis: usize| {
        let (d0, d1) = (
            signed_drift(&t0, &raw[axis]),
            signed_drift(&t1, &left[axis]),
        );
        let e = if d0.abs() > 1e-9 { 1.0 - d1 / d0 } else { 1.0 };
        e.clamp(0.5, 1.5)
    };
    let models = CreepModels {
        x: add(&first.x, fit(&t1, &left[0])?, efficiency(0)),
        y: add(&first.y, fit(&t1, &left[1])?, efficiency(1)),
        source,
    };
    let (t2, held) = hold(2, Some(&models))?;
    let drift = |t: &[f64], v: &[f64]| 100.0 * signed_drift(t, v).abs() / spec.step_um;
    Ok(CreepOutput {
        step_um: spec.step_um,
        hold_s: spec.hold_s,
        drift_pct: [drift(&t0, &raw[0]), drift(&t0, &raw[1])],
        compensated_drift_pct: [drift(&t2, &held[0]), drift(&t2, &held[1])],
        models,
    })
}

/// The drift from 0.5 s after the step to the end, µm, signed.
fn signed_drift(t: &[f64], v: &[f64]) -> f64 {
    let from = t.iter().position(|&ti| ti >= 0.5).unwrap_or(0);
    match (v.last(), v.get(from)) {
        (Some(last), Some(first)) => last - first,
        _ => 0.0,
    }
}

/// `a` plus the refit `b` of what `a` left, scaled by `1/e`.
fn add(a: &CreepModel, b: CreepModel, e: f64) -> CreepModel {
    let mut m = a.clone();
    for (w, r) in m.weight.iter_mut().zip(&b.weight) {
        *w += r / e;
    }
    m.fit_rms_um = b.fit_rms_um;
    m
}

/// One hold from rest with `creep` compensated: 100 bins per decade of time after the
/// step, each the mean of its ticks, timed at the middle of its ticks.
fn hold_once(
    spec: &CreepSpec,
    traj: &Trajectory,
    index: usize,
    creep: Option<&CreepModels>,
    stage: &mut dyn Stage,
    observer: &mut dyn Observer<CreepProgress>,
) -> Result<Held, JobError> {
    let setup = LoopSpec {
        creep: creep.cloned(),
        ..spec.setup.clone()
    };
    let dt = 1.0 / setup.control.control_rate_hz;
    let t_step = traj.ramp_in_s + PASS_S + BLEND_S;
    let report_every = ((0.1 / dt).round() as usize).max(1);
    let mut lp = setup.build(stage).map_err(SetupError::from)?;
    let mut bins: Vec<(f64, [f64; 2], usize)> = Vec::new();
    let mut ticks = 0usize;
    let mut run = TrajectoryRun::new(&lp, traj, spec.step_um, false);
    while !run.done() {
        let mut s = run.step(&mut lp, [0.0, 0.0]);
        s.t_s -= run.start_s();
        ticks += 1;
        if ticks.is_multiple_of(report_every) {
            let progress = CreepProgress {
                hold: index,
                held_s: (s.t_s - t_step).max(0.0),
                hold_s: spec.hold_s,
            };
            if observer.observe(&progress).is_break() {
                return Err(JobError::Stopped);
            }
        }
        let t = s.t_s - t_step;
        if t <= 0.0 {
            continue;
        }
        let bin = (100.0 * (t / 1e-3).max(1.0).log10()).floor();
        match bins.last_mut() {
            Some((b, sum, n)) if *b == bin => {
                sum[0] += s.measured_um[0];
                sum[1] += s.measured_um[1];
                *n += 1;
            }
            _ => bins.push((bin, s.measured_um, 1)),
        }
    }
    let r = run.finish(&lp);
    if !r.trips.is_empty() {
        return Err(JobError::failed(
            "creep test",
            format!("the creep test tripped: {}", r.trips.join("; ")),
        ));
    }
    let mut t_first = 0.0;
    let (mut t, mut x, mut y) = (Vec::new(), Vec::new(), Vec::new());
    for (_, sum, n) in &bins {
        let n = *n as f64;
        t.push(t_first + 0.5 * n * dt);
        t_first += n * dt;
        x.push(sum[0] / n);
        y.push(sum[1] / n);
    }
    Ok((t, [x, y]))
}
