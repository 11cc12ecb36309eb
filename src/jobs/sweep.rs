//! The plant measurement: a stepped-sine sweep of both axes and the modal fit
//! ([`crate::experiments::sweep`]), for `experiment sweep`, the worker and the
//! PID-tuning panel's "Measure plant" alike.

use super::{JobError, Observer, safe_end};
use crate::experiments::sweep::{SweepProgress, SweepResult, SweepSettings, run_observed};
use crate::stage::Stage;

/// How to sweep.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SweepSpec {
    /// Amplitude, offset, band, points, settling.
    pub settings: SweepSettings,
}

/// Sweeps both axes from rest and fits the plant; ends at 0 V. The observer sees each
/// measured point; a `Break` stops the sweep there ([`JobError::Stopped`]).
pub fn run(
    spec: &SweepSpec,
    stage: &mut dyn Stage,
    observer: &mut dyn Observer<SweepProgress>,
) -> Result<SweepResult, JobError> {
    let result = run_observed(stage, &spec.settings, &mut |p| observer.observe(&p));
    let safe = stage.go_safe();
    safe_end(result.map_err(JobError::from), safe)
}
