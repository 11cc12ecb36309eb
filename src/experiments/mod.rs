//! The paper's open-loop tests (SPEC §6), runnable on any [`Stage`].
//!
//! Each test is a settings struct with the paper's defaults, a function that drives a
//! stage and measures, and a serialisable result whose field names are the CLI's JSON
//! keys. The tests only talk to the stage through [`crate::stage::run_waveform`], so a
//! hardware link with a capped block length runs them segment by segment unchanged.
//!
//! - [`travel`]: 150 V on one axis, 0 V on the other → travel and cross-axis coupling.
//! - [`sweep`]: 2 V stepped-sine sweep 0.1–500 Hz → frequency response and resonances.
//! - [`staircase`]: 0–3 V triangular staircase → resolution.
//! - [`hysteresis_loop`]: 0–130 V sine at 0.5 Hz → loop width as % of range.
//! - [`record`]: an identification sweep of a chosen shape, for the fitter.

pub mod hysteresis_loop;
pub mod record;
pub mod response_file;
pub mod staircase;
pub mod sweep;
pub mod travel;

use crate::stage::{Axis, Measurement, Stage, StageError, run_waveform};

/// Why an experiment could not finish.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExperimentError {
    /// The stage refused a block or faulted (it is at 0 V now).
    #[error(transparent)]
    Stage(#[from] StageError),
    /// A setting is out of range.
    #[error("invalid experiment setting `{field}` = {value}: expected {expected}")]
    Setting {
        /// The setting's name.
        field: &'static str,
        /// Its value.
        value: f64,
        /// What was expected.
        expected: &'static str,
    },
    /// The data did not allow the figure to be computed.
    #[error("{0}")]
    Analysis(String),
    /// The caller's observer asked to stop (the stage is left where the experiment was;
    /// callers send it to 0 V).
    #[error("cancelled")]
    Cancelled,
}

/// Checks an experiment setting, `min ≤ value ≤ max`.
pub(crate) fn check_setting(
    field: &'static str,
    value: f64,
    min: f64,
    max: f64,
    expected: &'static str,
) -> Result<(), ExperimentError> {
    if value.is_finite() && value >= min && value <= max {
        Ok(())
    } else {
        Err(ExperimentError::Setting {
            field,
            value,
            expected,
        })
    }
}

/// Number of stage samples in `duration_s` (at least one).
pub(crate) fn samples(stage: &dyn Stage, duration_s: f64) -> usize {
    ((duration_s * stage.capabilities().sample_rate_hz).round() as usize).max(1)
}

/// A raised-cosine transition from `from_v` to `to_v` over `n` samples (zero slope at
/// both ends, so no mode is kicked), ending exactly at `to_v`.
pub(crate) fn raised_cosine(from_v: f64, to_v: f64, n: usize) -> impl Iterator<Item = f64> {
    (1..=n).map(move |i| {
        let s = 0.5 * (1.0 - (std::f64::consts::PI * i as f64 / n as f64).cos());
        from_v + (to_v - from_v) * s
    })
}

/// Drives one axis with `drive_v` while the other stays at `other_v`.
pub(crate) fn drive_axis(
    stage: &mut dyn Stage,
    axis: Axis,
    drive_v: &[f64],
    other_v: f64,
) -> Result<Measurement, StageError> {
    let other = vec![other_v; drive_v.len()];
    match axis {
        Axis::X => run_waveform(stage, drive_v, &other),
        Axis::Y => run_waveform(stage, &other, drive_v),
    }
}

/// The measured trace of one axis.
pub(crate) fn trace(m: &Measurement, axis: Axis) -> &[f64] {
    match axis {
        Axis::X => &m.x_um,
        Axis::Y => &m.y_um,
    }
}

/// Mean of the last `n` samples (or all of them if fewer).
pub(crate) fn tail_mean(values: &[f64], n: usize) -> f64 {
    let tail = &values[values.len().saturating_sub(n)..];
    tail.iter().sum::<f64>() / tail.len().max(1) as f64
}
