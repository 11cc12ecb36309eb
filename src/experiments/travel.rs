//! Travel and cross-axis coupling (SPEC §6, test 1; paper Fig. 7a).
//!
//! For each axis in turn: rest at 0 V, take the baseline of both sensors, ramp the axis
//! smoothly to 150 V with the other at 0 V, hold, take the plateau of both sensors, ramp
//! back and rest again. Travel is the driven axis's rise; coupling is the other axis's rise as a
//! percentage of that travel (X→Y for `coupling_x_pct`). Plateaus are averaged so the
//! figures are not set by sensor noise, and the other axis's baseline is interpolated
//! between the rests before and after, since it may still be creeping back from the
//! previous axis's run. The hold includes the first second of creep,
//! as a measurement on the rig would.

use serde::Serialize;

use super::{ExperimentError, check_setting, drive_axis, raised_cosine, samples, tail_mean, trace};
use crate::stage::{Axis, Stage};

/// How the travel test drives the stage.
#[derive(Debug, Clone, PartialEq)]
pub struct TravelSettings {
    /// The drive voltage at full travel, V (the paper: 150 V).
    pub voltage_v: f64,
    /// Rest at 0 V before each axis, s.
    pub rest_s: f64,
    /// Smooth ramp up (and down), s.
    pub ramp_s: f64,
    /// Hold at full voltage, s.
    pub hold_s: f64,
    /// Averaging window at the end of the hold, s.
    pub average_s: f64,
    /// Window at the end of the rest whose linear trend gives the baseline, s.
    pub trend_s: f64,
}

impl Default for TravelSettings {
    fn default() -> Self {
        Self {
            voltage_v: 150.0,
            rest_s: 5.0,
            ramp_s: 1.0,
            hold_s: 1.0,
            average_s: 0.25,
            trend_s: 1.0,
        }
    }
}

/// Travel and coupling of both axes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TravelResult {
    /// X travel at full voltage, µm.
    pub travel_x_um: f64,
    /// Y travel at full voltage, µm.
    pub travel_y_um: f64,
    /// Y motion while X travels, as % of the X travel (X→Y coupling).
    pub coupling_x_pct: f64,
    /// X motion while Y travels, as % of the Y travel (Y→X coupling).
    pub coupling_y_pct: f64,
    /// Y motion while X travels, µm.
    pub cross_x_um: f64,
    /// X motion while Y travels, µm.
    pub cross_y_um: f64,
    /// The drive voltage used, V.
    pub voltage_v: f64,
}

/// The least-squares line through the last `n` samples of `v`, evaluated at sample
/// index `at` (counted from the start of `v`).
fn trend_at(v: &[f64], n: usize, at: f64) -> f64 {
    let start = v.len().saturating_sub(n.max(2));
    let tail = &v[start..];
    let m = tail.len() as f64;
    let i_mean = start as f64 + (m - 1.0) / 2.0;
    let v_mean = tail.iter().sum::<f64>() / m;
    let (mut siv, mut sii) = (0.0, 0.0);
    for (j, &x) in tail.iter().enumerate() {
        let di = (start + j) as f64 - i_mean;
        siv += di * (x - v_mean);
        sii += di * di;
    }
    let slope = if sii > 0.0 { siv / sii } else { 0.0 };
    v_mean + slope * (at - i_mean)
}

/// Runs the travel and coupling test on both axes, X first.
pub fn run(
    stage: &mut dyn Stage,
    settings: &TravelSettings,
) -> Result<TravelResult, ExperimentError> {
    let caps = stage.capabilities();
    check_setting(
        "voltage_v",
        settings.voltage_v,
        0.0,
        caps.voltage_max_v,
        "a voltage within the amplifier's range",
    )?;
    for (field, v) in [
        ("rest_s", settings.rest_s),
        ("ramp_s", settings.ramp_s),
        ("hold_s", settings.hold_s),
        ("average_s", settings.average_s),
        ("trend_s", settings.trend_s),
    ] {
        check_setting(field, v, 1e-3, 600.0, "a duration from 1 ms to 600 s")?;
    }
    if settings.average_s > settings.hold_s {
        return Err(ExperimentError::Setting {
            field: "average_s",
            value: settings.average_s,
            expected: "no longer than the hold",
        });
    }
    if settings.trend_s > settings.rest_s {
        return Err(ExperimentError::Setting {
            field: "trend_s",
            value: settings.trend_s,
            expected: "no longer than the rest",
        });
    }
    let n_rest = samples(stage, settings.rest_s);
    let n_ramp = samples(stage, settings.ramp_s);
    let n_hold = samples(stage, settings.hold_s);
    let n_avg = samples(stage, settings.average_s);
    let mut drive: Vec<f64> = vec![0.0; n_rest];
    drive.extend(raised_cosine(0.0, settings.voltage_v, n_ramp));
    drive.extend(std::iter::repeat_n(settings.voltage_v, n_hold));
    let top_end = drive.len();
    drive.extend(raised_cosine(settings.voltage_v, 0.0, n_ramp));
    // The baseline window's centre and the plateau window's centre, in samples: the
    // baseline is extrapolated along its own trend to the plateau, since an axis may
    // still be creeping back from the previous axis's run.
    let n_trend = samples(stage, settings.trend_s).min(n_rest);
    let t_top = top_end as f64 - n_avg as f64 / 2.0;

    let mut figures = [(0.0, 0.0); 2];
    for (slot, axis) in figures.iter_mut().zip(Axis::BOTH) {
        let m = drive_axis(stage, axis, &drive, 0.0)?;
        let own = trace(&m, axis);
        let other = trace(&m, axis.other());
        let base_own = trend_at(&own[..n_rest], n_trend, t_top);
        let base_other = trend_at(&other[..n_rest], n_trend, t_top);
        let top_own = tail_mean(&own[..top_end], n_avg);
        let top_other = tail_mean(&other[..top_end], n_avg);
        *slot = (top_own - base_own, top_other - base_other);
    }
    let [(travel_x_um, cross_x_um), (travel_y_um, cross_y_um)] = figures;
    let pct = |cross: f64, travel: f64| {
        if travel.abs() > 0.0 {
            100.0 * cross.abs() / travel.abs()
        } else {
            f64::NAN
        }
    };
    Ok(TravelResult {
        travel_x_um,
        travel_y_um,
        coupling_x_pct: pct(cross_x_um, travel_x_um),
        coupling_y_pct: pct(cross_y_um, travel_y_um),
        cross_x_um,
        cross_y_um,
        voltage_v: settings.voltage_v,
    })
}
