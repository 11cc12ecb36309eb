//! Recording an identification sweep from a stage: a chosen drive shape on one axis,
//! the other at 0 V, the measured displacement kept at a chosen (lower) rate.

use std::f64::consts::PI;

use super::{ExperimentError, check_setting, drive_axis, samples, trace};
use crate::stage::{Axis, Stage};
use crate::sweep::{AxisRecord, Sweep};

/// The drive's shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Shape {
    /// `A/2 (1 − cos 2πft)`: full cycles from 0 V to the amplitude.
    #[default]
    Sine,
    /// A triangle from 0 V to the amplitude.
    Triangle,
    /// A raised-cosine major cycle with minor loops on it (nested loops), for
    /// identification data that exercises the model's memory.
    Nested,
}

impl crate::choice::Choice for Shape {
    const WHAT: &'static str = "shape";
    const ALL: &'static [Self] = &[Shape::Sine, Shape::Triangle, Shape::Nested];
    fn name(self) -> &'static str {
        match self {
            Shape::Sine => "sine",
            Shape::Triangle => "triangle",
            Shape::Nested => "nested",
        }
    }
}

crate::choice::from_str_by_choice!(Shape);

/// How to record.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordSettings {
    /// The axis driven.
    pub axis: Axis,
    /// The shape.
    pub shape: Shape,
    /// Peak voltage, V.
    pub amplitude_v: f64,
    /// Frequency of the major cycle, Hz.
    pub freq_hz: f64,
    /// Major cycles.
    pub cycles: f64,
    /// Rate of the saved record, Hz (the stage's rate divided by a whole number).
    pub record_rate_hz: f64,
}

impl Default for RecordSettings {
    fn default() -> Self {
        Self {
            axis: Axis::X,
            shape: Shape::Sine,
            amplitude_v: 130.0,
            freq_hz: 0.5,
            cycles: 2.0,
            record_rate_hz: 5_000.0,
        }
    }
}

/// The drive voltage of a shape at phase `cycles` (in major cycles), 0 to `amplitude_v`.
pub fn shape_voltage(shape: Shape, amplitude_v: f64, cycles: f64) -> f64 {
    let f = cycles.fract();
    match shape {
        Shape::Sine => 0.5 * amplitude_v * (1.0 - (2.0 * PI * cycles).cos()),
        Shape::Triangle => amplitude_v * if f < 0.5 { 2.0 * f } else { 2.0 - 2.0 * f },
        Shape::Nested => {
            // A major cycle to 90 % of the amplitude with six minor loops riding on it,
            // faded in and out so the record starts and ends at 0 V.
            let major = 0.45 * amplitude_v * (1.0 - (2.0 * PI * cycles).cos());
            let fade = (PI * f).sin().powi(2);
            let minor = 0.08 * amplitude_v * (12.0 * PI * cycles).sin() * fade;
            (major + minor).clamp(0.0, amplitude_v)
        }
    }
}

/// Records the *compensated* sweep: the shape is turned into the displacement a linear
/// actuator would give (`k_open · u`, `k_open` the model's static gain), the drive is
/// that displacement through the inverse Bouc–Wen model (SPEC §3), and the record pairs
/// the measured displacement with the *equivalent linear voltage* `u`. Plotted over the
/// plain sweep, it shows how much of the loop the feedforward removes.
pub fn record_compensated(
    stage: &mut dyn Stage,
    s: &RecordSettings,
    model: &crate::hysteresis::BoucWenParams,
) -> Result<Sweep, ExperimentError> {
    let caps = stage.capabilities();
    let k_open = crate::control::controller::open_loop_gain(model, caps.voltage_max_v);
    let (lo, hi) = (caps.voltage_min_v, caps.voltage_max_v);
    let zeroed = model.zeroed_at_rest(lo, hi);
    record_with(stage, s, |linear| {
        let mut inverse = crate::hysteresis::BoucWenInverse::conditioned(zeroed, lo, hi, lo);
        linear
            .iter()
            .map(|&u| {
                inverse
                    .step_within(k_open * (u - lo), caps.voltage_min_v, caps.voltage_max_v)
                    .unwrap_or(u)
            })
            .collect()
    })
}

/// Drives the stage and records the sweep: the drive is settled from rest, and the
/// record holds every n-th sample so that it is at `record_rate_hz`.
pub fn record_sweep(stage: &mut dyn Stage, s: &RecordSettings) -> Result<Sweep, ExperimentError> {
    record_with(stage, s, <[f64]>::to_vec)
}

/// The shared recording: checks the settings, builds the shape's voltages, drives the
/// stage with `drive_of(shape)`, and pairs the shape's voltages with the measured
/// displacement at the record rate.
fn record_with(
    stage: &mut dyn Stage,
    s: &RecordSettings,
    drive_of: impl FnOnce(&[f64]) -> Vec<f64>,
) -> Result<Sweep, ExperimentError> {
    let caps = stage.capabilities();
    check_setting(
        "amplitude_v",
        s.amplitude_v,
        0.1,
        caps.voltage_max_v,
        "a peak within the amplifier's range",
    )?;
    check_setting(
        "freq_hz",
        s.freq_hz,
        1e-3,
        caps.sample_rate_hz / 100.0,
        "a frequency below 1 % of the sample rate",
    )?;
    check_setting("cycles", s.cycles, 0.5, 1000.0, "0.5 to 1000 cycles")?;
    check_setting(
        "record_rate_hz",
        s.record_rate_hz,
        1.0,
        caps.sample_rate_hz,
        "a rate up to the stage's",
    )?;
    let every = ((caps.sample_rate_hz / s.record_rate_hz).round() as usize).max(1);
    let n = samples(stage, s.cycles / s.freq_hz);
    let fs = caps.sample_rate_hz;
    let shape: Vec<f64> = (0..n)
        .map(|i| shape_voltage(s.shape, s.amplitude_v, s.freq_hz * i as f64 / fs))
        .collect();
    let drive = drive_of(&shape);
    let m = drive_axis(stage, s.axis, &drive, 0.0)?;
    let own = trace(&m, s.axis);
    let keep = |v: &[f64]| v.iter().step_by(every).copied().collect::<Vec<f64>>();
    let record = AxisRecord {
        voltage_v: keep(&shape),
        displacement_um: keep(own),
    };
    let t0 = m.t_s.first().copied().unwrap_or(0.0);
    let t: Vec<f64> = m.t_s.iter().step_by(every).map(|t| t - t0).collect();
    stage.go_safe()?;
    Ok(Sweep {
        t_s: Some(t),
        x: (s.axis == Axis::X).then_some(record.clone()),
        y: (s.axis == Axis::Y).then_some(record),
    })
}
