//! The open-loop hysteresis loop and its width (SPEC §6; the paper's open-loop sine).
//!
//! Each axis in turn is driven with `u = max_v/2 · (1 − cos 2πft)` for a few cycles from
//! rest; the last cycle is split into its rising and falling halves, both are averaged
//! in voltage bins, and the loop width is the largest gap between the falling and the
//! rising branch at the same voltage, as a percentage of the cycle's displacement range.
//! The sign of the gap tells the loop's direction: falling branch above the rising one
//! is counter-clockwise in the voltage–displacement plane.

use std::f64::consts::PI;

use serde::Serialize;

use super::{ExperimentError, check_setting, drive_axis, samples, trace};
use crate::stage::{Axis, Stage};

/// How the loop test drives the stage.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopSettings {
    /// Peak voltage, V (the paper: 130 V).
    pub max_v: f64,
    /// Drive frequency, Hz (the paper: 0.5 Hz).
    pub freq_hz: f64,
    /// Cycles driven; the last one is analysed.
    pub cycles: usize,
    /// Voltage bins per branch.
    pub bins: usize,
}

impl Default for LoopSettings {
    fn default() -> Self {
        Self {
            max_v: 130.0,
            freq_hz: 0.5,
            cycles: 3,
            bins: 64,
        }
    }
}

/// One axis's loop.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct AxisLoop {
    /// Loop width as % of the displacement range.
    pub width_pct: f64,
    /// Loop width, µm.
    pub width_um: f64,
    /// "clockwise" or "counter-clockwise" in the voltage–displacement plane.
    pub direction: &'static str,
    /// Displacement range over the cycle, µm.
    pub range_um: f64,
    /// Voltage at which the branches are furthest apart, V.
    pub widest_at_v: f64,
    /// The last cycle's drive, V (for plotting).
    #[serde(skip)]
    pub voltage_v: Vec<f64>,
    /// The last cycle's measured displacement, µm (for plotting).
    #[serde(skip)]
    pub displacement_um: Vec<f64>,
}

/// The loop test's outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoopResult {
    /// The wider of the two axes' loops, % of range.
    pub loop_width_pct: f64,
    /// X's loop.
    pub x: AxisLoop,
    /// Y's loop.
    pub y: AxisLoop,
}

/// Width of a loop given one cycle that rises over its first half and falls over the
/// second: returns (signed gap µm, voltage of the widest gap V). The gap is falling
/// minus rising branch at the voltage where its magnitude is largest: positive for a
/// counter-clockwise loop.
pub fn loop_width(voltage_v: &[f64], displacement_um: &[f64], bins: usize) -> Option<(f64, f64)> {
    let n = voltage_v.len().min(displacement_um.len());
    if n < 4 || bins == 0 {
        return None;
    }
    let (lo, hi) = voltage_v[..n]
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    // Leave out the turning points, where both branches meet.
    let span = hi - lo;
    let (lo, hi) = (lo + 0.02 * span, hi - 0.02 * span);
    let mut sums = vec![[0.0f64; 4]; bins]; // rising sum, rising count, falling sum, falling count
    for i in 1..n {
        let v = voltage_v[i];
        if v < lo || v >= hi {
            continue;
        }
        let b = (((v - lo) / (hi - lo)) * bins as f64) as usize;
        let Some(bin) = sums.get_mut(b.min(bins - 1)) else {
            continue;
        };
        if voltage_v[i] >= voltage_v[i - 1] {
            bin[0] += displacement_um[i];
            bin[1] += 1.0;
        } else {
            bin[2] += displacement_um[i];
            bin[3] += 1.0;
        }
    }
    sums.iter()
        .enumerate()
        .filter(|(_, b)| b[1] > 0.0 && b[3] > 0.0)
        .map(|(i, b)| {
            (
                b[2] / b[3] - b[0] / b[1],
                lo + (i as f64 + 0.5) * (hi - lo) / bins as f64,
            )
        })
        .max_by(|a, b| a.0.abs().total_cmp(&b.0.abs()))
}

/// Runs the loop test on both axes, X first.
pub fn run(stage: &mut dyn Stage, s: &LoopSettings) -> Result<LoopResult, ExperimentError> {
    let caps = stage.capabilities();
    check_setting(
        "max_v",
        s.max_v,
        1.0,
        caps.voltage_max_v,
        "a voltage within the amplifier's range",
    )?;
    check_setting(
        "freq_hz",
        s.freq_hz,
        1e-3,
        caps.sample_rate_hz / 100.0,
        "a frequency below 1 % of the sample rate",
    )?;
    check_setting("cycles", s.cycles as f64, 1.0, 1000.0, "1 to 1000 cycles")?;
    check_setting("bins", s.bins as f64, 4.0, 10_000.0, "4 to 10000 bins")?;
    let n_cycle = samples(stage, 1.0 / s.freq_hz);
    let fs = caps.sample_rate_hz;
    let drive: Vec<f64> = (0..n_cycle * s.cycles)
        .map(|i| 0.5 * s.max_v * (1.0 - (2.0 * PI * s.freq_hz * i as f64 / fs).cos()))
        .collect();
    let mut loops = Vec::with_capacity(2);
    for axis in Axis::BOTH {
        let m = drive_axis(stage, axis, &drive, 0.0)?;
        let start = n_cycle * (s.cycles - 1);
        let u = drive[start..].to_vec();
        let x = trace(&m, axis)[start..].to_vec();
        let (lo, hi) = x
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        let range_um = hi - lo;
        let (gap_um, widest_at_v) = loop_width(&u, &x, s.bins).ok_or_else(|| {
            ExperimentError::Analysis("the loop has too few samples to measure".into())
        })?;
        let width_um = gap_um.abs();
        loops.push(AxisLoop {
            direction: if gap_um >= 0.0 {
                "counter-clockwise"
            } else {
                "clockwise"
            },
            width_pct: 100.0 * width_um / range_um,
            width_um,
            range_um,
            widest_at_v,
            voltage_v: u,
            displacement_um: x,
        });
    }
    let y = loops.pop().unwrap_or_default();
    let x = loops.pop().unwrap_or_default();
    Ok(LoopResult {
        loop_width_pct: x.width_pct.max(y.width_pct),
        x,
        y,
    })
}
