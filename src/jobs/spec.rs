//! The parts every job spec shares: the session's models and the loop it describes,
//! checked once, and the plan of a loop on a given stage (its rate and the gate).

use super::SetupError;
use crate::control::tuning::{GateError, gate};
use crate::control::{ControlConfig, LoopSpec, Mode, link_rate_config};
use crate::hysteresis::BoucWenParams;
use crate::session::Session;
use crate::stage::Capabilities;

/// The session's feedforward models, or which axis lacks one.
pub fn session_models(session: &Session) -> Result<[BoucWenParams; 2], SetupError> {
    let need = |m: Option<BoucWenParams>, axis: &'static str, axis_lower: &'static str| {
        m.ok_or(SetupError::NoModel { axis, axis_lower })
    };
    Ok([
        need(session.model.x, "X", "x")?,
        need(session.model.y, "Y", "y")?,
    ])
}

/// The loop the session describes under controller `mode`: its control section, models,
/// classes, measured plant and creep. A dynamic controller needs the measured plant.
pub fn loop_spec(session: &Session, mode: Mode) -> Result<LoopSpec, SetupError> {
    let models = session_models(session)?;
    if mode.is_dynamic() && session.plant.is_none() {
        return Err(SetupError::NoPlant {
            what: format!("the {} controller", mode.name()),
        });
    }
    let mut control = session.control.clone();
    control.mode = mode;
    Ok(LoopSpec {
        control,
        models,
        classes: session.model.class_models(),
        plant: session.plant.clone(),
        creep: session.model.creep.clone(),
    })
}

/// How a loop runs on one stage: its control section at the rate the link keeps, and
/// what the gate predicted (for the user).
#[derive(Debug, Clone)]
pub struct LoopPlan {
    /// The control section at the loop's rate.
    pub control: ControlConfig,
    /// What the gate predicted or warned, for the user (empty when quiet).
    pub notes: Vec<String>,
}

/// The gate: whether `control`'s feedback may run on a stage, predicted on the measured
/// plant at the loop's rate. Gains predicted unstable are refused wherever they come
/// from; without a measured plant the loop runs with a warning (the detector still
/// watches it). Quiet when `quiet` (learning trials).
pub fn gate_loop(
    plant: Option<&crate::plant::PlantModel>,
    control: &ControlConfig,
    quiet: bool,
) -> Result<Vec<String>, GateError> {
    match gate(plant, control) {
        Ok(_) if quiet => Ok(Vec::new()),
        Ok([ax, ay]) => Ok(vec![format!(
            "predicted on the measured plant at {:.0} Hz, the loop broken at the plant input: gain margin X {:.1} / Y {:.1} dB, phase margin X {:.1} / Y {:.1}°; bandwidth X {:.1} / Y {:.1} Hz",
            control.control_rate_hz,
            ax.figures.plant_input.gain_margin_db,
            ay.figures.plant_input.gain_margin_db,
            ax.figures.plant_input.phase_margin_deg,
            ay.figures.plant_input.phase_margin_deg,
            ax.figures.bandwidth_hz,
            ay.figures.bandwidth_hz
        )]),
        Err(e @ GateError::NoPlant) => Ok(vec![format!("warning: {e}")]),
        Err(e) => Err(e),
    }
}

/// The loop `spec` describes, planned for a stage with capabilities `caps`: over a link that cannot keep the session's rate the rate drops to what
/// it keeps and each tick's step to one sample's slew (`link_slew_v_per_s`), and a
/// feedback controller passes the gate at the rate it will run (over a slow link a
/// measured plant is required). `quiet` keeps the gate's prediction out of the notes.
pub fn plan_loop(
    spec: &LoopSpec,
    caps: &Capabilities,
    link_slew_v_per_s: f64,
    quiet: bool,
) -> Result<LoopPlan, SetupError> {
    let session_rate = spec.control.control_rate_hz;
    let slow_link = caps.host_loop_max_rate_hz.is_some_and(|m| m < session_rate);
    if !spec.control.mode.uses_feedback() {
        return Ok(LoopPlan {
            control: link_rate_config(spec.control.clone(), caps, link_slew_v_per_s),
            notes: Vec::new(),
        });
    }
    if slow_link {
        let max_hz = caps.host_loop_max_rate_hz.unwrap_or(0.0);
        if max_hz.is_nan() || max_hz < 1.0 {
            return Err(SetupError::Unsupported(format!(
                "the link allows no host loop (measured rate {max_hz:.1} Hz)"
            )));
        }
        let control = link_rate_config(spec.control.clone(), caps, link_slew_v_per_s);
        let rate = control.control_rate_hz;
        let [ax, ay] = gate(spec.plant.as_ref(), &control)?;
        let note = format!(
            "host loop over the link at {rate:.1} Hz (the session's gains were set for {session_rate:.0} Hz), on the measured plant, broken at the plant input: predicted gain margin X {:.1} / Y {:.1} dB, phase margin X {:.1} / Y {:.1}°; bandwidth X {:.1} / Y {:.1} Hz; voltage slew held to {:.0} V/s so each tick is one sample's step",
            ax.figures.plant_input.gain_margin_db,
            ay.figures.plant_input.gain_margin_db,
            ax.figures.plant_input.phase_margin_deg,
            ay.figures.plant_input.phase_margin_deg,
            ax.figures.bandwidth_hz,
            ay.figures.bandwidth_hz,
            control.slew_v_per_s
        );
        return Ok(LoopPlan {
            control,
            notes: vec![note],
        });
    }
    let notes = gate_loop(spec.plant.as_ref(), &spec.control, quiet)?;
    Ok(LoopPlan {
        control: spec.control.clone(),
        notes,
    })
}
