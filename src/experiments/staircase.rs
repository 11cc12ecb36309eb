//! Resolution from a triangular voltage staircase (SPEC §6, test 3; paper Fig. 7c).
//!
//! Each axis in turn steps 0 → `max_v` → 0 in `step_v` steps, holding each level. The
//! paper read its 30 nm as the largest fluctuation within the steps. Peak-to-peak of a
//! noisy plateau grows with how many samples one looks at, so the workbench reports the
//! usual nanopositioning figure instead — resolution = 6σ of a plateau's fluctuation
//! (the band that holds 99.7 % of readings), where σ is measured on each plateau after
//! its settling part and after removing its linear trend (creep) — and gives the largest
//! plateau's 6σ as `resolution_nm`, with the raw peak-to-peak alongside.

use serde::Serialize;

use super::{ExperimentError, check_setting, drive_axis, samples, trace};
use crate::stage::{Axis, Stage};

/// How the staircase drives the stage.
#[derive(Debug, Clone, PartialEq)]
pub struct StaircaseSettings {
    /// Top of the staircase, V (the paper: 3 V).
    pub max_v: f64,
    /// Height of one step, V.
    pub step_v: f64,
    /// Duration of each level, s.
    pub plateau_s: f64,
    /// Leading share of each plateau left out as settling, 0–0.9.
    pub settle_fraction: f64,
}

impl Default for StaircaseSettings {
    fn default() -> Self {
        Self {
            max_v: 3.0,
            step_v: 0.25,
            plateau_s: 0.3,
            settle_fraction: 0.4,
        }
    }
}

/// Resolution figures of both axes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StaircaseResult {
    /// The worse axis's resolution (6σ of the noisiest plateau), nm.
    pub resolution_nm: f64,
    /// X's resolution, nm.
    pub resolution_x_nm: f64,
    /// Y's resolution, nm.
    pub resolution_y_nm: f64,
    /// The largest peak-to-peak fluctuation on any plateau (after detrending), nm.
    pub peak_to_peak_nm: f64,
    /// Mean displacement per voltage step on X, nm.
    pub step_x_nm: f64,
    /// Mean displacement per voltage step on Y, nm.
    pub step_y_nm: f64,
}

/// Standard deviation and peak-to-peak of `v` about its least-squares line.
fn detrended_spread(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let t_mean = (n - 1.0) / 2.0;
    let v_mean = v.iter().sum::<f64>() / n;
    let (mut stv, mut stt) = (0.0, 0.0);
    for (i, &x) in v.iter().enumerate() {
        let dt = i as f64 - t_mean;
        stv += dt * (x - v_mean);
        stt += dt * dt;
    }
    let slope = if stt > 0.0 { stv / stt } else { 0.0 };
    let (mut ss, mut lo, mut hi) = (0.0, f64::INFINITY, f64::NEG_INFINITY);
    for (i, &x) in v.iter().enumerate() {
        let r = x - v_mean - slope * (i as f64 - t_mean);
        ss += r * r;
        lo = lo.min(r);
        hi = hi.max(r);
    }
    ((ss / (n - 1.0).max(1.0)).sqrt(), hi - lo)
}

/// Runs the staircase on both axes, X first.
pub fn run(
    stage: &mut dyn Stage,
    s: &StaircaseSettings,
) -> Result<StaircaseResult, ExperimentError> {
    let caps = stage.capabilities();
    check_setting(
        "max_v",
        s.max_v,
        0.0,
        caps.voltage_max_v,
        "a voltage within the amplifier's range",
    )?;
    check_setting(
        "step_v",
        s.step_v,
        1e-4,
        s.max_v.max(1e-4),
        "a step from 0.1 mV to max_v",
    )?;
    check_setting(
        "plateau_s",
        s.plateau_s,
        0.01,
        60.0,
        "a duration from 10 ms to 60 s",
    )?;
    check_setting(
        "settle_fraction",
        s.settle_fraction,
        0.0,
        0.9,
        "a fraction from 0 to 0.9",
    )?;
    let steps = (s.max_v / s.step_v).round() as usize;
    let levels: Vec<f64> = (0..=steps)
        .chain((0..steps).rev())
        .map(|i| (i as f64 * s.step_v).min(s.max_v))
        .collect();
    let n_plateau = samples(stage, s.plateau_s);
    let skip = (s.settle_fraction * n_plateau as f64) as usize;
    let n_rest = samples(stage, 0.5);
    let mut drive = vec![0.0; n_rest];
    for &level in &levels {
        drive.extend(std::iter::repeat_n(level, n_plateau));
    }

    let mut per_axis = [(0.0, 0.0, 0.0); 2];
    let mut p2p_max: f64 = 0.0;
    for (slot, axis) in per_axis.iter_mut().zip(Axis::BOTH) {
        let m = drive_axis(stage, axis, &drive, 0.0)?;
        let own = &trace(&m, axis)[n_rest..];
        let mut sigma_max: f64 = 0.0;
        let mut means = Vec::with_capacity(levels.len());
        for plateau in own.chunks(n_plateau) {
            let settled = &plateau[skip.min(plateau.len().saturating_sub(2))..];
            let (sigma, p2p) = detrended_spread(settled);
            sigma_max = sigma_max.max(sigma);
            p2p_max = p2p_max.max(p2p);
            means.push(settled.iter().sum::<f64>() / settled.len() as f64);
        }
        let rise: f64 = means.windows(2).take(steps).map(|w| w[1] - w[0]).sum();
        let step_nm = 1e3 * rise / steps.max(1) as f64;
        *slot = (6.0 * sigma_max * 1e3, step_nm, 0.0);
    }
    Ok(StaircaseResult {
        resolution_nm: per_axis[0].0.max(per_axis[1].0),
        resolution_x_nm: per_axis[0].0,
        resolution_y_nm: per_axis[1].0,
        peak_to_peak_nm: p2p_max * 1e3,
        step_x_nm: per_axis[0].1,
        step_y_nm: per_axis[1].1,
    })
}
