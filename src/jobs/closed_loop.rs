//! The closed-loop measurement: the session's loop measured on a stage (T and S by a
//! stepped sine on the reference, the loop gain by injection at the plant input, a
//! shaped step; [`crate::control::response`]) beside what the measured plant predicts
//! for it, for `experiment closed-loop`, the worker and the PID-tuning panel alike.

use super::spec::{loop_spec, plan_loop};
use super::{JobError, SetupError, safe_end};
use crate::choice::Choice;
use crate::control::response::{LoopResponse, ResponseSettings, measure, mode_grid};
use crate::control::tuning::{LoopFigures, analyse};
use crate::control::{LoopSpec, Mode};
use crate::session::Session;
use crate::stage::{Axis, Stage};

/// Which loop is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LoopController {
    /// The session's feedback alone: y/r is the feedback loop's T.
    #[default]
    Feedback,
    /// The session's feedforward plus that feedback: y/r is the tracking the user gets.
    Composite,
}

impl Choice for LoopController {
    const WHAT: &'static str = "controller";
    const ALL: &'static [Self] = &[LoopController::Feedback, LoopController::Composite];
    fn name(self) -> &'static str {
        match self {
            LoopController::Feedback => "feedback",
            LoopController::Composite => "composite",
        }
    }
}

impl LoopController {
    /// The controller mode it runs.
    pub fn mode(self) -> Mode {
        match self {
            LoopController::Feedback => Mode::Feedback,
            LoopController::Composite => Mode::Composite,
        }
    }
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct ClosedLoopSpec {
    /// The loop measured.
    pub controller: LoopController,
    /// The session's loop under that controller.
    pub setup: LoopSpec,
    /// The axis swept, the grid, amplitudes, injection and step.
    pub settings: ResponseSettings,
    /// A fine grid of this many points across each measured mode (folded to the rate
    /// the loop runs at) is added to the log grid, where the plant is known.
    pub points_per_mode: Option<usize>,
    /// The link's slew limit, V/s (a slow link's host loop steps one sample per tick).
    pub link_slew_v_per_s: f64,
}

/// What the measurement gives.
#[derive(Debug, Clone, PartialEq)]
pub struct ClosedLoopOutput {
    /// The loop measured.
    pub controller: LoopController,
    /// The measured figures, curves and step.
    pub measured: LoopResponse,
    /// The same loop's figures predicted on the measured plant at the rate it ran
    /// (absent without a plant).
    pub predicted: Option<LoopFigures>,
    /// The rate the loop ran at, Hz (the link's, over a slow one).
    pub control_rate_hz: f64,
    /// What the gate predicted or warned.
    pub notes: Vec<String>,
}

impl ClosedLoopSpec {
    /// The session's loop under `controller`, swept on `axis` with the default settings
    /// and a 15-point grid across each measured mode.
    pub fn new(
        session: &Session,
        controller: LoopController,
        axis: Axis,
    ) -> Result<Self, SetupError> {
        Ok(Self {
            controller,
            setup: loop_spec(session, controller.mode())?,
            settings: ResponseSettings {
                axis,
                ..ResponseSettings::default()
            },
            points_per_mode: Some(15),
            link_slew_v_per_s: session.hardware.slew_v_per_s,
        })
    }
}

impl ClosedLoopSpec {
    /// The settings measured at loop rate `rate_hz`: the spec's, with the fine grid
    /// across the measured modes folded to that rate.
    pub fn settings_at(&self, rate_hz: f64) -> ResponseSettings {
        let mut settings = self.settings.clone();
        if let (Some(n), Some(p)) = (self.points_per_mode, self.setup.plant.as_ref()) {
            settings.extra_freqs_hz = mode_grid(p.axis(settings.axis), rate_hz, n);
        }
        settings
    }

    /// Stage time the measurement takes at a loop period of `dt_s`, s (twice the
    /// measurement under `composite`).
    pub fn planned_s(&self, dt_s: f64) -> f64 {
        let once = crate::control::response::planned_ticks(&self.settings_at(1.0 / dt_s), dt_s)
            as f64
            * dt_s;
        match self.controller {
            LoopController::Feedback => once,
            LoopController::Composite => 2.0 * once,
        }
    }
}

/// Measures from rest on `stage` (gated at the rate the link keeps); ends at 0 V.
///
/// Under `composite`, y/r is the tracking the feedforward and feedback give together,
/// which is not the feedback loop's T, so its T/(1 − T) says nothing of the margins:
/// the gain and phase margins then come from the same loop measured a second time
/// without the feedforward (the loop gain by injection at the plant input is the
/// feedback's either way).
pub fn run(spec: &ClosedLoopSpec, stage: &mut dyn Stage) -> Result<ClosedLoopOutput, JobError> {
    let result = run_on(spec, stage);
    let safe = stage.go_safe();
    safe_end(result, safe)
}

fn run_on(spec: &ClosedLoopSpec, stage: &mut dyn Stage) -> Result<ClosedLoopOutput, JobError> {
    let plan = plan_loop(
        &spec.setup,
        &stage.capabilities(),
        spec.link_slew_v_per_s,
        false,
    )?;
    let rate = plan.control.control_rate_hz;
    let axis = spec.settings.axis;
    let plant = spec.setup.plant.as_ref();
    let settings = spec.settings_at(rate);
    let predicted =
        plant.map(|p| analyse(p.axis(axis), &plan.control.design(axis), rate, 400).figures);
    let setup = LoopSpec {
        control: plan.control.clone(),
        ..spec.setup.clone()
    };
    let mut lp = setup.build(&mut *stage).map_err(SetupError::from)?;
    let mut measured = measure(&mut lp, &settings);
    if spec.controller == LoopController::Composite {
        lp.set_mode(Mode::Feedback);
        let fb = measure(&mut lp, &settings);
        measured.gain_margin_db = fb.gain_margin_db;
        measured.phase_margin_deg = fb.phase_margin_deg;
        measured.trips.extend(fb.trips);
    }
    if let Some(reason) = lp.tripped() {
        return Err(JobError::failed(
            "closed-loop measurement",
            format!("the loop tripped: {reason}"),
        ));
    }
    Ok(ClosedLoopOutput {
        controller: spec.controller,
        measured,
        predicted,
        control_rate_hz: rate,
        notes: plan.notes,
    })
}
