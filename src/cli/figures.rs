//! The loop figures the CLI prints, one shape for `tune` and `experiment closed-loop`:
//! the reference-to-output figures and the margins of the loop broken at the plant
//! input, predicted on the measured plant or measured on a stage.

use piezo_workbench::control::response::LoopResponse;
use piezo_workbench::control::tuning::{LoopFigures, LoopMargins};
use serde::Serialize;

/// A loop's figures in the JSON the checks read.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct FiguresJson {
    pub bandwidth_hz: f64,
    pub gain_margin_db: f64,
    pub phase_margin_deg: f64,
    pub ms_db: f64,
    pub peak_t_db: f64,
    /// The margins of the physical loop, broken at the plant input (predicted, or
    /// measured by injection there; absent if nothing was injected).
    pub plant_input: Option<LoopMargins>,
    /// The peak of |G·S|/|G(0)|, dB, predicted (absent for a measurement).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub input_disturbance_peak_db: Option<f64>,
}

impl FiguresJson {
    /// A prediction's figures.
    pub fn of(f: &LoopFigures) -> Self {
        Self {
            bandwidth_hz: f.bandwidth_hz,
            gain_margin_db: f.gain_margin_db,
            phase_margin_deg: f.phase_margin_deg,
            ms_db: f.ms_db,
            peak_t_db: f.peak_t_db,
            plant_input: Some(f.plant_input),
            input_disturbance_peak_db: Some(f.input_disturbance_peak_db),
        }
    }

    /// A measurement's figures.
    pub fn measured(r: &LoopResponse) -> Self {
        Self {
            bandwidth_hz: r.bandwidth_hz,
            gain_margin_db: r.gain_margin_db,
            phase_margin_deg: r.phase_margin_deg,
            ms_db: r.ms_db,
            peak_t_db: r.peak_t_db,
            plant_input: r.input_loop,
            input_disturbance_peak_db: None,
        }
    }

    /// Figure by figure, the worse of two loops (the two axes, say).
    pub fn worse_of(x: &LoopFigures, y: &LoopFigures) -> Self {
        Self {
            bandwidth_hz: x.bandwidth_hz.min(y.bandwidth_hz),
            gain_margin_db: x.gain_margin_db.min(y.gain_margin_db),
            phase_margin_deg: x.phase_margin_deg.min(y.phase_margin_deg),
            ms_db: x.ms_db.max(y.ms_db),
            peak_t_db: x.peak_t_db.max(y.peak_t_db),
            plant_input: Some(x.plant_input.worse(&y.plant_input)),
            input_disturbance_peak_db: Some(
                x.input_disturbance_peak_db.max(y.input_disturbance_peak_db),
            ),
        }
    }
}
