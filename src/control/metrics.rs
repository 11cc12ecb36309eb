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

/// Running sums for a signal's phase at one frequency: Σs·cos, Σs·sin, Σcos, Σsin and Σs,
/// so that the mean can be removed at the end (Σ(s − s̄)cos = Σs·cos − s̄·Σcos).
#[derive(Debug, Clone, Copy, Default)]
struct PhaseSums {
    sc: f64,
    ss: f64,
    c: f64,
    s: f64,
    sum: f64,
}

impl PhaseSums {
    fn push(&mut self, value: f64, cos: f64, sin: f64) {
        self.sc += value * cos;
        self.ss += value * sin;
        self.c += cos;
        self.s += sin;
        self.sum += value;
    }

    /// The phase, rad, over `n` samples.
    fn phase(&self, n: usize) -> f64 {
        let mean = self.sum / n.max(1) as f64;
        let re = self.sc - mean * self.c;
        let im = -(self.ss - mean * self.s);
        im.atan2(re)
    }
}

/// The tracking figures of a run, computed as its samples arrive: memory stays the same
/// however long the run (a one-hour soak at 10 kHz is 36 million ticks).
#[derive(Debug, Clone)]
pub struct TrackingAccumulator {
    stroke_um: f64,
    center_um: Option<[f64; 2]>,
    freq_hz: Option<f64>,
    n: usize,
    max: [f64; 2],
    ss: [f64; 2],
    radial_max: f64,
    radial_ss: f64,
    /// Reference X, Y and measured X, Y.
    phase: [PhaseSums; 4],
}

impl TrackingAccumulator {
    /// `stroke_um` is the range the percentage refers to (the paper: the 48 µm stroke);
    /// `center_um` enables the radial error; `freq_hz` the phase lag.
    pub fn new(stroke_um: f64, center_um: Option<[f64; 2]>, freq_hz: Option<f64>) -> Self {
        Self {
            stroke_um,
            center_um,
            freq_hz,
            n: 0,
            max: [0.0; 2],
            ss: [0.0; 2],
            radial_max: 0.0,
            radial_ss: 0.0,
            phase: [PhaseSums::default(); 4],
        }
    }

    /// Takes one sample at path time `t_s`.
    pub fn push(&mut self, t_s: f64, reference: [f64; 2], measured: [f64; 2]) {
        self.n += 1;
        for a in 0..2 {
            let e = measured[a] - reference[a];
            self.max[a] = self.max[a].max(e.abs());
            self.ss[a] += e * e;
        }
        if let Some(c) = self.center_um {
            let rr = (reference[0] - c[0]).hypot(reference[1] - c[1]);
            let rm = (measured[0] - c[0]).hypot(measured[1] - c[1]);
            let e = rm - rr;
            self.radial_max = self.radial_max.max(e.abs());
            self.radial_ss += e * e;
        }
        if let Some(f) = self.freq_hz {
            let (sin, cos) = (2.0 * PI * f * t_s).sin_cos();
            for (sums, v) in
                self.phase
                    .iter_mut()
                    .zip([reference[0], reference[1], measured[0], measured[1]])
            {
                sums.push(v, cos, sin);
            }
        }
    }

    /// The figures over everything pushed.
    pub fn finish(&self) -> TrackingMetrics {
        let n = self.n;
        let rms = |ss: f64| (ss / n.max(1) as f64).sqrt();
        let lag = |a: usize| {
            self.freq_hz.map(|_| {
                let d = self.phase[a].phase(n) - self.phase[a + 2].phase(n);
                // Wrap to (−180°, 180°].
                let d = (d + PI).rem_euclid(2.0 * PI) - PI;
                d.to_degrees()
            })
        };
        let radial = self
            .center_um
            .map(|_| (self.radial_max, rms(self.radial_ss)));
        TrackingMetrics {
            max_err_x_um: self.max[0],
            max_err_y_um: self.max[1],
            rms_err_x_um: rms(self.ss[0]),
            rms_err_y_um: rms(self.ss[1]),
            err_pct_x: 100.0 * self.max[0] / self.stroke_um,
            err_pct_y: 100.0 * self.max[1] / self.stroke_um,
            phase_lag_x_deg: lag(0),
            phase_lag_y_deg: lag(1),
            radial_max_um: radial.map(|r| r.0),
            radial_rms_um: radial.map(|r| r.1),
            samples: n,
        }
    }
}

/// Computes the tracking figures over the given samples (what [`TrackingAccumulator`]
/// gives when they are pushed in order). `stroke_um` is the range the percentage refers
/// to; `center_um` enables the radial error; `freq_hz` enables the phase lag.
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
    let mut acc = TrackingAccumulator::new(stroke_um, center_um, freq_hz);
    for i in 0..n {
        acc.push(
            t_s[i],
            [reference[0][i], reference[1][i]],
            [measured[0][i], measured[1][i]],
        );
    }
    acc.finish()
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

    /// The running sums give what the two-pass formulas give (mean removed before the
    /// phase sums, every sample kept): the streaming path changes no figure beyond
    /// rounding.
    #[test]
    fn the_streaming_figures_match_the_two_pass_ones() {
        let n = 20_000;
        let f = 5.0;
        let t: Vec<f64> = (0..n).map(|i| i as f64 * 1e-4).collect();
        let c = [27.0, 27.0];
        let r: [Vec<f64>; 2] = [
            t.iter()
                .map(|t| c[0] + 20.0 * (2.0 * PI * f * t).cos())
                .collect(),
            t.iter()
                .map(|t| c[1] + 20.0 * (2.0 * PI * f * t).sin())
                .collect(),
        ];
        let m: [Vec<f64>; 2] = [
            t.iter()
                .map(|t| c[0] + 19.8 * (2.0 * PI * f * t - 0.03).cos() + 0.01 * (3.0 * t).sin())
                .collect(),
            t.iter()
                .map(|t| c[1] + 20.1 * (2.0 * PI * f * t - 0.05).sin())
                .collect(),
        ];
        let got = tracking(&t, [&r[0], &r[1]], [&m[0], &m[1]], 48.0, Some(c), Some(f));
        let two_pass_phase = |s: &[f64]| {
            let mean = s.iter().sum::<f64>() / n as f64;
            let (mut re, mut im) = (0.0, 0.0);
            for (&t, &v) in t.iter().zip(s) {
                let a = 2.0 * PI * f * t;
                re += (v - mean) * a.cos();
                im -= (v - mean) * a.sin();
            }
            im.atan2(re)
        };
        for a in 0..2 {
            let lag = (two_pass_phase(&r[a]) - two_pass_phase(&m[a])).to_degrees();
            let got_lag = if a == 0 {
                got.phase_lag_x_deg
            } else {
                got.phase_lag_y_deg
            };
            assert!(
                (got_lag.unwrap() - lag).abs() < 1e-9,
                "{got_lag:?} vs {lag}"
            );
            let e: Vec<f64> = m[a].iter().zip(&r[a]).map(|(m, r)| m - r).collect();
            let max = e.iter().fold(0.0f64, |x, v| x.max(v.abs()));
            let rms = (e.iter().map(|v| v * v).sum::<f64>() / n as f64).sqrt();
            let (got_max, got_rms) = if a == 0 {
                (got.max_err_x_um, got.rms_err_x_um)
            } else {
                (got.max_err_y_um, got.rms_err_y_um)
            };
            assert_eq!(got_max, max);
            assert!((got_rms - rms).abs() < 1e-12 * rms.max(1.0));
        }
        // The lags are the ones put in: 0.03 rad on X, 0.05 rad on Y.
        assert!((got.phase_lag_x_deg.unwrap() - 0.03f64.to_degrees()).abs() < 0.01);
        assert!((got.phase_lag_y_deg.unwrap() - 0.05f64.to_degrees()).abs() < 0.01);
        assert_eq!(got.samples, n);
    }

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
