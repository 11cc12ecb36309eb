//! The identification record: a voltage sweep of one axis and the displacement it moves,
//! plain or driven through a model's inverse ([`crate::experiments::record`]), for
//! `record`, the worker and the hysteresis panel alike.

use super::{JobError, safe_end};
use crate::experiments::record::{RecordSettings, record_compensated, record_sweep};
use crate::hysteresis::BoucWenParams;
use crate::stage::Stage;
use crate::sweep::Sweep;

/// What to record.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordSpec {
    /// The axis, shape, amplitude, frequency, cycles and record rate.
    pub settings: RecordSettings,
    /// Drive through this model's inverse (the compensated record), or plain.
    pub compensate: Option<BoucWenParams>,
}

/// Records from rest; ends at 0 V.
pub fn run(spec: &RecordSpec, stage: &mut dyn Stage) -> Result<Sweep, JobError> {
    let result = match &spec.compensate {
        Some(model) => record_compensated(stage, &spec.settings, model),
        None => record_sweep(stage, &spec.settings),
    };
    let safe = stage.go_safe();
    safe_end(result.map_err(JobError::from), safe)
}
