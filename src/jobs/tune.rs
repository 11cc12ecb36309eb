//! The auto-tune job: a feedback structure designed on the session's measured plant and
//! the family around it ([`crate::control::autotune`]), for `tune`, the worker and the
//! PID-tuning panel alike.

use std::sync::atomic::{AtomicBool, Ordering};

use super::{JobError, Observer, SetupError};
use crate::control::ControlConfig;
use crate::control::autotune::{TuneSettings, Tuned, tune};
use crate::plant::PlantModel;
use crate::session::Session;

/// What to tune, on what.
#[derive(Debug, Clone, PartialEq)]
pub struct TuneSpec {
    /// The measured plant the design is judged on (and the family built around).
    pub plant: PlantModel,
    /// The session's control section: its rate, limits and present design.
    pub control: ControlConfig,
    /// The structure, objective, constraints and family.
    pub settings: TuneSettings,
}

impl TuneSpec {
    /// The tune `settings` ask for on `session`'s measured plant and control section; a
    /// session without a measured plant has nothing to tune on.
    pub fn new(session: &Session, settings: TuneSettings) -> Result<Self, SetupError> {
        let plant = session.plant.clone().ok_or_else(|| SetupError::NoPlant {
            what: "the auto-tuner".into(),
        })?;
        Ok(Self {
            plant,
            control: session.control.clone(),
            settings,
        })
    }
}

/// Tunes both axes. The observer hears the share done (0–1) as the search moves on;
/// [`ControlFlow::Break`] stops it at its next evaluation ([`JobError::Stopped`]). The
/// two axes are searched side by side on two threads, so the observer is `Send`.
pub fn run(spec: &TuneSpec, observer: &mut (dyn Observer<f64> + Send)) -> Result<Tuned, JobError> {
    let stop = AtomicBool::new(false);
    let cancelled = || stop.load(Ordering::Relaxed);
    let mut progress = |share: f64| {
        if observer.observe(&share).is_break() {
            stop.store(true, Ordering::Relaxed);
        }
    };
    let tuned = tune(
        Some(&spec.plant),
        &spec.control,
        &spec.settings,
        &cancelled,
        &mut progress,
    )?;
    Ok(tuned)
}
