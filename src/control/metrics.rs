//! Tracking and step-response figures (SPEC §5): per-axis max and RMS error, error as a
//! percentage of the stroke, phase lag, the radial (contour) error of circles and
//! spirals, and rise time, overshoot, settling time and steady-state error of a step.

use std::f64::consts::PI;

use serde::Serialize;

/// Tracking figures of a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrackingMetrics {
    /// Largest |error| on X, µm.
    pub max_err_x_um: f64,
    /// Largest |error| on Y, µm.
    pub max_err_y_um: f64,
    /// RMS error on X, µm.
    pub rms_err_x_um: f64,
    /// RMS error on Y, µm.
    pub rms_err_y_um: f64,
    /// X's max error as % of the stroke.
    pub err_pct_x: f64,
    /// Y's max error as % of the stroke.
    pub err_pct_y: f64,
    /// Phase lag of X behind its reference at the fundamental, degrees (if periodic).
    pub phase_lag_x_deg: Option<f64>,
    /// Phase lag of Y, degrees.
    pub phase_lag_y_deg: Option<f64>,
    /// Largest radial (contour) error, µm (circles and spirals).
    pub radial_max_um: Option<f64>,
    /// RMS radial error, µm.
    pub radial_rms_um: Option<f64>,
    /// Samples evaluated.
    pub samples: usize,
}

/// Phase of `signal` at `freq_hz` (mean removed), rad.
fn phase_at(t_s: &[f64], signal: &[f64], freq_hz: f64) -> f64 {
    let mean = signal.iter().sum::<f64>() / signal.len().max(1) as f64;
    let (mut re, mut im) = (0.0, 0.0);
    for (&t, &s) in t_s.iter().zip(signal) {
        let a = 2.0 * PI * freq_hz * t;
        re += (s - mean) * a.cos();
        im -= (s - mean) * a.sin();
    }
    im.atan2(re)
}

/// Computes the tracking figures over the given samples. `stroke_um` is the range the
/// percentage refers to (the paper: the 48 µm stroke); `center_um` enables the radial
/// error; `freq_hz` enables the phase lag.
pub fn tracking(
    t_s: &[f64],
    reference: [&[f64]; 2],
    measured: [&[f64]; 2],
    stroke_um: f64,
    center_um: Option<[f64; 2]>,
    freq_hz: Option<f64>,
) -> TrackingMetrics {
    let n = t_s
        .len()
        .min(reference[0].len())
        .min(measured[0].len())
        .min(reference[1].len())
        .min(measured[1].len());
    let axis = |a: usize| {
        let (mut max, mut ss) = (0.0f64, 0.0);
        for i in 0..n {
            let e = measured[a][i] - reference[a][i];
            max = max.max(e.abs());
            ss += e * e;
        }
        (max, (ss / n.max(1) as f64).sqrt())
    };
    let (mx, rx) = axis(0);
    let (my, ry) = axis(1);
    let lag = |a: usize| {
        freq_hz.map(|f| {
            let d = phase_at(&t_s[..n], &reference[a][..n], f)
                - phase_at(&t_s[..n], &measured[a][..n], f);
            // Wrap to (−180°, 180°].
            let d = (d + PI).rem_euclid(2.0 * PI) - PI;
            d.to_degrees()
        })
    };
    let (radial_max_um, radial_rms_um) = match center_um {
        Some(c) => {
            let (mut max, mut ss) = (0.0f64, 0.0);
            for i in 0..n {
                let rr = (reference[0][i] - c[0]).hypot(reference[1][i] - c[1]);
                let rm = (measured[0][i] - c[0]).hypot(measured[1][i] - c[1]);
                let e = rm - rr;
                max = max.max(e.abs());
                ss += e * e;
            }
            (Some(max), Some((ss / n.max(1) as f64).sqrt()))
        }
        None => (None, None),
    };
    TrackingMetrics {
        max_err_x_um: mx,
        max_err_y_um: my,
        rms_err_x_um: rx,
        rms_err_y_um: ry,
        err_pct_x: 100.0 * mx / stroke_um,
        err_pct_y: 100.0 * my / stroke_um,
        phase_lag_x_deg: lag(0),
        phase_lag_y_deg: lag(1),
        radial_max_um,
        radial_rms_um,
        samples: n,
    }
}

/// Step-response figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepMetrics {
    /// 10 % → 90 % rise time, s.
    pub rise_time_s: f64,
    /// Overshoot beyond the final value, % of the step.
    pub overshoot_pct: f64,
    /// Time after the step until the response stays within `band_pct` of the final
    /// value, s.
    pub settling_time_s: f64,
    /// Target minus the final value (mean of the last 10 %), µm.
    pub steady_state_error_um: f64,
    /// The settling band, % of the step.
    pub band_pct: f64,
}

/// Step figures of `y` (sampled at `t_s`) for a step from `from_um` to `to_um` at
/// `step_s`; settling within `band_pct` (2 % is usual).
pub fn step(
    t_s: &[f64],
    y_um: &[f64],
    from_um: f64,
    to_um: f64,
    step_s: f64,
    band_pct: f64,
) -> Option<StepMetrics> {
    let start = t_s.iter().position(|&t| t >= step_s)?;
    let (t, y) = (&t_s[start..], &y_um[start..]);
    if y.len() < 10 {
        return None;
    }
    let height = to_um - from_um;
    if height == 0.0 {
        return None;
    }
    let tail = &y[y.len() - y.len() / 10..];
    let final_um = tail.iter().sum::<f64>() / tail.len() as f64;
    let frac = |v: f64| (v - from_um) / height;
    let t10 = t
        .iter()
        .zip(y)
        .find(|(_, v)| frac(**v) >= 0.1)
        .map(|(t, _)| *t)?;
    let t90 = t
        .iter()
        .zip(y)
        .find(|(_, v)| frac(**v) >= 0.9)
        .map(|(t, _)| *t)?;
    let peak = y.iter().map(|&v| frac(v)).fold(f64::NEG_INFINITY, f64::max);
    let band = band_pct / 100.0 * height.abs();
    let last_out = y.iter().rposition(|v| (v - final_um).abs() > band);
    let settling = match last_out {
        None => 0.0,
        Some(i) if i + 1 < t.len() => t[i + 1] - step_s,
        Some(_) => f64::INFINITY,
    };
    Some(StepMetrics {
        rise_time_s: t90 - t10,
        overshoot_pct: (100.0 * (peak - frac(final_um))).max(0.0),
        settling_time_s: settling,
        steady_state_error_um: to_um - final_um,
        band_pct,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_first_order_step_has_its_textbook_figures() {
        let tau = 0.01;
        let t: Vec<f64> = (0..20_000).map(|i| i as f64 * 1e-5).collect();
        let y: Vec<f64> = t
            .iter()
            .map(|&t| {
                if t < 0.05 {
                    0.0
                } else {
                    10.0 * (1.0 - (-(t - 0.05) / tau).exp())
                }
            })
            .collect();
        let m = step(&t, &y, 0.0, 10.0, 0.05, 2.0).unwrap();
        // 10–90 % rise = τ ln 9; 2 % settling = τ ln 50; no overshoot.
        assert!((m.rise_time_s - tau * 9f64.ln()).abs() < 2e-5, "{m:?}");
        assert!((m.settling_time_s - tau * 50f64.ln()).abs() < 2e-4, "{m:?}");
        assert!(m.overshoot_pct < 1e-4, "{m:?}");
        assert!(m.steady_state_error_um.abs() < 1e-3);
    }

    #[test]
    fn a_lagging_sine_reports_its_lag() {
        let t: Vec<f64> = (0..10_000).map(|i| i as f64 * 1e-3).collect();
        let r: Vec<f64> = t.iter().map(|&t| (2.0 * PI * t).sin()).collect();
        let m: Vec<f64> = t.iter().map(|&t| (2.0 * PI * t - 0.1).sin()).collect();
        let k = tracking(&t, [&r, &r], [&m, &m], 2.0, None, Some(1.0));
        assert!((k.phase_lag_x_deg.unwrap() - 0.1f64.to_degrees()).abs() < 0.01);
    }
}
