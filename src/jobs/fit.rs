//! The fit job: one hysteresis class fitted to one axis of a record
//! ([`crate::identify::classes::fit_class`]), for `fit`, the worker and the
//! identification panel alike.

use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use super::{JobError, Observer, SetupError};
use crate::identify::classes::{ClassFit, HysteresisClass, fit_class};
use crate::identify::{FitSettings, Progress};

/// What to fit, to what.
#[derive(Debug, Clone, PartialEq)]
pub struct FitSpec {
    /// Drive voltage, V.
    pub voltage_v: Vec<f64>,
    /// Measured displacement, µm.
    pub displacement_um: Vec<f64>,
    /// The hysteresis class.
    pub class: HysteresisClass,
    /// The search: method, seed, budget, the start, the box.
    pub settings: FitSettings,
    /// Whether the observer is shown the population each generation (the panel's
    /// scatter; it costs a borrow only).
    pub with_population: bool,
}

impl FitSpec {
    /// `class` fitted to the record (`voltage_v`, `displacement_um`) with `settings`.
    /// A record or a box the fit cannot start from is refused here, before any work.
    pub fn new(
        voltage_v: Vec<f64>,
        displacement_um: Vec<f64>,
        class: HysteresisClass,
        settings: FitSettings,
    ) -> Result<Self, SetupError> {
        // The Bouc–Wen problem checks the record (lengths, samples, a moving drive) and
        // the box; the Prandtl–Ishlinskii fit needs the same record.
        let mut checked = settings.clone();
        checked.free.asymmetric = class == HysteresisClass::AsymmetricBoucWen;
        if checked.free.asymmetric {
            checked.bounds = checked
                .bounds
                .filter(|b| b.dim() == checked.free.names().len());
        }
        crate::identify::problem_for(&voltage_v, &displacement_um, &checked)
            .map_err(SetupError::Record)?;
        Ok(Self {
            voltage_v,
            displacement_um,
            class,
            settings,
            with_population: false,
        })
    }
}

/// Hands the identify module's generations to a job observer; a `Break` raises the
/// fit's cancel flag, so the search stops at its next generation and skips the
/// refinement (the search's own stop would refine what it had).
struct Forward<'o> {
    inner: &'o mut dyn for<'a> Observer<Progress<'a>>,
    population: bool,
    stop: Arc<AtomicBool>,
}

impl crate::identify::Observer for Forward<'_> {
    fn observe(&mut self, p: &Progress<'_>) -> ControlFlow<()> {
        if self.inner.observe(p).is_break() {
            self.stop.store(true, Ordering::Relaxed);
        }
        ControlFlow::Continue(())
    }

    fn wants_population(&self) -> bool {
        self.population
    }
}

/// Fits. The observer sees every generation of the global search; a `Break` ends the
/// job with [`JobError::Stopped`].
pub fn run(
    spec: &FitSpec,
    observer: &mut dyn for<'a> Observer<Progress<'a>>,
) -> Result<ClassFit, JobError> {
    let stop = Arc::new(AtomicBool::new(false));
    let mut forward = Forward {
        inner: observer,
        population: spec.with_population,
        stop: stop.clone(),
    };
    let fitted = fit_class(
        &spec.voltage_v,
        &spec.displacement_um,
        spec.class,
        &spec.settings,
        &mut [&mut forward],
        Some(stop.clone()),
    )?;
    if stop.load(Ordering::Relaxed) {
        return Err(JobError::Stopped);
    }
    Ok(fitted)
}
