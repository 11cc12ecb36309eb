//! The step a design must take: the shaped step's spec, and what the measured plant's
//! linear model predicts for it (the figures and the trace).

use super::*;

/// A step the design must take on the measured plant (simulated on its linear model,
/// the shaped step `experiment closed-loop` measures).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepSpec {
    /// Step height, µm.
    pub height_um: f64,
    /// Raised-cosine rise, s.
    pub shape_s: f64,
    /// Settling band, % of the height.
    pub band_pct: f64,
    /// Latest settling (from the start of the step), s.
    pub settling_s: f64,
    /// Largest overshoot, %.
    pub overshoot_pct: f64,
}

impl Default for StepSpec {
    /// Issue 15's goal: a 5 µm step shaped over 2 ms, inside 2 % within 5 ms, at most 5 %
    /// overshoot.
    fn default() -> Self {
        Self {
            height_um: 5.0,
            shape_s: 2e-3,
            band_pct: 2.0,
            settling_s: 5e-3,
            overshoot_pct: 5.0,
        }
    }
}

/// What the measured plant's linear model predicts for the step (the tuner holds the
/// spec on every plant of the family).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepPrediction {
    /// Overshoot, %.
    pub overshoot_pct: f64,
    /// Settling (from the start of the step), s.
    pub settling_s: f64,
    /// Whether it meets the spec.
    pub meets_spec: bool,
}

/// How long [`predicted_step`] simulates, s: a step that has not reached 90 % by then
/// has no rise time.
pub const STEP_WINDOW_S: f64 = 0.1;

/// The shaped step on the plant's linear model under `design`, with the figures
/// [`crate::control::metrics::step`] reads from a measurement.
pub fn predicted_step(
    plant: &AxisPlant,
    design: &AxisDesign,
    dt_s: f64,
    spec: &StepSpec,
) -> Option<StepPrediction> {
    let (t, y) = predicted_step_trace(plant, design, dt_s, spec, STEP_WINDOW_S)?;
    StepPrediction::judge(&t, &y, spec)
}

impl StepPrediction {
    /// A predicted trace (times from the rise's start, position above the start) read as
    /// [`crate::control::metrics::step`] reads a measurement, and judged against `spec`.
    pub fn judge(t: &[f64], y: &[f64], spec: &StepSpec) -> Option<Self> {
        let m = crate::control::metrics::step(t, y, 0.0, spec.height_um, 0.0, spec.band_pct)?;
        Some(Self {
            overshoot_pct: m.overshoot_pct,
            settling_s: m.settling_time_s,
            meets_spec: m.overshoot_pct <= spec.overshoot_pct
                && m.settling_time_s <= spec.settling_s,
        })
    }
}

/// The shaped step [`predicted_step`] judges, as a trace over `window_s`: times from the
/// start of the rise, s, and the predicted position above the starting level, µm (`None`
/// if the linear model diverges). What the tuning panel draws beside a measured shaped
/// step.
pub fn predicted_step_trace(
    plant: &AxisPlant,
    design: &AxisDesign,
    dt_s: f64,
    spec: &StepSpec,
    window_s: f64,
) -> Option<(Vec<f64>, Vec<f64>)> {
    let mut model = crate::plant::DiscretePlant::new(plant, dt_s);
    let mut fb = crate::control::feedback::Feedback::new(design.clone(), dt_s);
    let n = (window_s / dt_s) as usize;
    let n_shape = (spec.shape_s / dt_s).round().max(1.0);
    let mut t = Vec::with_capacity(n);
    let mut y = Vec::with_capacity(n);
    let mut meas = 0.0;
    for i in 0..n {
        let x = (i as f64 / n_shape).min(1.0);
        // 0.5 (1 − cos π) is exactly 1: the shape's end needs no cosine.
        let r = if x >= 1.0 {
            spec.height_um
        } else {
            spec.height_um * 0.5 * (1.0 - (PI * x).cos())
        };
        let u = fb.step(r, meas, 0.0, false, false);
        meas = model.hold(u);
        if !meas.is_finite() {
            return None;
        }
        t.push(i as f64 * dt_s);
        y.push(meas);
    }
    Some((t, y))
}
