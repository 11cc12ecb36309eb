//! The airborne image-shift preset: a synthetic, seeded image motion that the stage must
//! cancel, seen only through a gyro-like measurement with latency, so it can be neither
//! previewed nor learned; the best linear predictor for that latency and spectrum; and
//! the bound it sets.
//!
//! ## The motion (per axis, independent phases and noise)
//!
//! - a slow drift (default 0.2 Hz, ±20 µm: the aircraft's attitude);
//! - a rotor line (17 Hz, ±3 µm) with its 2nd and 3rd harmonics at 1/3 and 1/10 of it;
//! - a structural line (100 Hz, ±0.5 µm);
//! - band-limited random motion (10–300 Hz, 0.1 µm rms: white noise through a
//!   second-order high-pass and a second-order low-pass, scaled to the rms over the run).
//!
//! All of it is synthetic: the numbers are the issue's, every knob is a field of
//! [`AirborneConfig`], and the GUI labels it so.
//!
//! ## Seeing it
//!
//! The controller gets `g[k] = d(t_k − L)`: the motion `L` late (default 0.5 ms, a
//! gyro's filter and bus). The reference the stage follows is the best linear predictor's
//! estimate of `d` at the time it is needed: an FIR Wiener filter over the last
//! [`PREDICTOR_TAPS`] gyro samples, designed from the motion's autocorrelation (the
//! preset's own spectrum: the lines and the filtered noise), for every horizon the loop
//! asks for (now, the tick's end, the dynamic feedforward's advance).
//!
//! ## The bound
//!
//! A perfect stage (no dynamics, no error) fed the predictor's estimate of `d(t)` would
//! still leave `d − d̂`: that residual, on this realisation, is the bound reported beside
//! the stage's own, so the user sees what is the latency's and what is the stage's.

use std::collections::HashMap;
use std::f64::consts::PI;
use std::sync::Mutex;

use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal, Uniform};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use crate::filters::Biquad;

/// The predictor's length, taps at the control rate.
pub const PREDICTOR_TAPS: usize = 96;

/// The preset's knobs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AirborneConfig {
    /// Noise seed (phases and the random motion).
    pub seed: u64,
    /// Length of the measured run (after a 0.25 s ramp-in), s.
    pub duration_s: f64,
    /// Drift amplitude, µm, and frequency, Hz.
    pub drift_um: f64,
    /// Drift frequency, Hz.
    pub drift_hz: f64,
    /// Rotor line amplitude, µm.
    pub rotor_um: f64,
    /// Rotor frequency, Hz.
    pub rotor_hz: f64,
    /// The rotor's 2nd and 3rd harmonics as shares of its amplitude.
    pub rotor_harmonics: [f64; 2],
    /// Structural line amplitude, µm.
    pub line_um: f64,
    /// Structural line frequency, Hz.
    pub line_hz: f64,
    /// Random motion, µm rms.
    pub random_rms_um: f64,
    /// Its band, Hz.
    pub random_band_hz: [f64; 2],
    /// The gyro's latency, s.
    pub latency_s: f64,
    /// The gyro's noise, µm rms.
    pub gyro_noise_um: f64,
    /// The noise the predictor is designed for, µm rms (at least the gyro's): above the
    /// gyro's own it trades a little of the bound for a much smoother reference, which
    /// the stage's dynamic inverse would otherwise amplify.
    pub predictor_noise_um: f64,
    /// Pixel pitch, µm (the residual is also given in pixels).
    pub pixel_um: f64,
}

impl Default for AirborneConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            duration_s: 10.0,
            drift_um: 20.0,
            drift_hz: 0.2,
            rotor_um: 3.0,
            rotor_hz: 17.0,
            rotor_harmonics: [1.0 / 3.0, 0.1],
            line_um: 0.5,
            line_hz: 100.0,
            random_rms_um: 0.1,
            random_band_hz: [10.0, 300.0],
            latency_s: 0.5e-3,
            gyro_noise_um: 0.001,
            predictor_noise_um: 0.001,
            pixel_um: 4.6,
        }
    }
}

/// Why the preset cannot run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AirborneError {
    /// A knob is out of range.
    #[error("airborne `{name}` = {value}: expected {expected}")]
    Setting {
        /// The knob.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What is expected.
        expected: &'static str,
    },
    /// The predictor's normal equations could not be solved.
    #[error("the airborne predictor's normal equations are singular")]
    Predictor,
}

/// One realisation of the motion and its predictor, at a control period.
#[derive(Debug)]
pub struct Airborne {
    config: AirborneConfig,
    dt_s: f64,
    centre_um: [f64; 2],
    ramp_in_s: f64,
    /// The motion about the centre, per tick from the start (including the ramp-in and
    /// a margin of history before it), µm.
    motion_um: Vec<[f64; 2]>,
    /// The gyro's reading per tick, µm (latency and noise).
    gyro_um: Vec<[f64; 2]>,
    /// Ticks of history before the run's start.
    history: usize,
    /// The motion's autocorrelation per lag in ticks (0 … taps + the longest horizon).
    autocorrelation: Vec<f64>,
    /// Predictor weights per horizon (bits of the horizon in s).
    weights: Mutex<HashMap<u64, std::sync::Arc<Vec<f64>>>>,
}

impl Airborne {
    /// A realisation for a loop of period `dt_s`, centred at `centre_um`.
    pub fn new(
        config: AirborneConfig,
        dt_s: f64,
        centre_um: [f64; 2],
    ) -> Result<Self, AirborneError> {
        let check = |name: &'static str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(AirborneError::Setting {
                    name,
                    value: v,
                    expected: "a finite number in its range",
                })
            }
        };
        check("duration_s", config.duration_s, 0.1, 3600.0)?;
        check("latency_s", config.latency_s, 0.0, 0.05)?;
        check("pixel_um", config.pixel_um, 1e-3, 1e3)?;
        check("gyro_noise_um", config.gyro_noise_um, 1e-6, 10.0)?;
        check("random_rms_um", config.random_rms_um, 0.0, 100.0)?;
        let [lo_hz, hi_hz] = config.random_band_hz;
        check("random_band_hz[0]", lo_hz, 1e-3, 0.45 / dt_s)?;
        check("random_band_hz[1]", hi_hz, lo_hz, 0.45 / dt_s)?;
        let ramp_in_s = 0.25;
        let latency_ticks = config.latency_s / dt_s;
        let history = PREDICTOR_TAPS + latency_ticks.ceil() as usize + 2;
        let ticks = history + ((ramp_in_s + config.duration_s) / dt_s).ceil() as usize + 16;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(config.seed);
        let phase = Uniform::new(0.0, 2.0 * PI).map_err(|_| AirborneError::Predictor)?;
        let lines = |rng: &mut Xoshiro256PlusPlus| -> Vec<(f64, f64, f64)> {
            let mut v = vec![
                (config.drift_um, config.drift_hz, phase.sample(rng)),
                (config.rotor_um, config.rotor_hz, phase.sample(rng)),
                (
                    config.rotor_um * config.rotor_harmonics[0],
                    2.0 * config.rotor_hz,
                    phase.sample(rng),
                ),
                (
                    config.rotor_um * config.rotor_harmonics[1],
                    3.0 * config.rotor_hz,
                    phase.sample(rng),
                ),
                (config.line_um, config.line_hz, phase.sample(rng)),
            ];
            v.retain(|l| l.0 != 0.0);
            v
        };
        let axis_lines = [lines(&mut rng), lines(&mut rng)];
        // Band-limited noise per axis, scaled to the rms over the whole record.
        let band = || {
            (
                high_pass(lo_hz, dt_s),
                Biquad::resonant_low_pass(hi_hz, std::f64::consts::FRAC_1_SQRT_2, dt_s),
            )
        };
        let mut noise = [vec![0.0; ticks], vec![0.0; ticks]];
        for n in &mut noise {
            let (mut hp, mut lp) = band();
            // Settle the filters first.
            for _ in 0..(2.0 / (lo_hz * dt_s)) as usize {
                let w: f64 = StandardNormal.sample(&mut rng);
                lp.step(hp.step(w));
            }
            for v in n.iter_mut() {
                let w: f64 = StandardNormal.sample(&mut rng);
                *v = lp.step(hp.step(w));
            }
            let rms = (n.iter().map(|v| v * v).sum::<f64>() / ticks as f64).sqrt();
            let k = if rms > 0.0 {
                config.random_rms_um / rms
            } else {
                0.0
            };
            n.iter_mut().for_each(|v| *v *= k);
        }
        let t0 = -(history as f64) * dt_s;
        let motion_at = |axis: usize, t: f64, k: usize| {
            axis_lines[axis]
                .iter()
                .map(|(a, f, p)| a * (2.0 * PI * f * t + p).sin())
                .sum::<f64>()
                + noise[axis][k]
        };
        let motion_um: Vec<[f64; 2]> = (0..ticks)
            .map(|k| {
                let t = t0 + k as f64 * dt_s;
                [motion_at(0, t, k), motion_at(1, t, k)]
            })
            .collect();
        // The gyro: the motion `latency` late (linear between ticks), plus its noise.
        let gyro_um: Vec<[f64; 2]> = (0..ticks)
            .map(|k| {
                let x = k as f64 - latency_ticks;
                let i = x.floor().max(0.0) as usize;
                let w = x - x.floor();
                let at = |axis: usize| {
                    let a = motion_um[i.min(ticks - 1)][axis];
                    let b = motion_um[(i + 1).min(ticks - 1)][axis];
                    a + w * (b - a)
                };
                let n0: f64 = StandardNormal.sample(&mut rng);
                let n1: f64 = StandardNormal.sample(&mut rng);
                [
                    at(0) + config.gyro_noise_um * n0,
                    at(1) + config.gyro_noise_um * n1,
                ]
            })
            .collect();
        // The motion's autocorrelation from its spectrum: the lines (the drift's phase
        // aside, all axes alike) and the noise through its band.
        let max_lag = PREDICTOR_TAPS + latency_ticks.ceil() as usize + 64;
        let noise_r = noise_autocorrelation(lo_hz, hi_hz, dt_s, max_lag, config.random_rms_um);
        let autocorrelation = (0..=max_lag)
            .map(|lag| {
                let tau = lag as f64 * dt_s;
                axis_lines[0]
                    .iter()
                    .map(|(a, f, _)| 0.5 * a * a * (2.0 * PI * f * tau).cos())
                    .sum::<f64>()
                    + noise_r[lag]
            })
            .collect();
        Ok(Self {
            config,
            dt_s,
            centre_um,
            ramp_in_s,
            motion_um,
            gyro_um,
            history,
            autocorrelation,
            weights: Mutex::new(HashMap::new()),
        })
    }

    /// The settings.
    pub fn config(&self) -> &AirborneConfig {
        &self.config
    }

    /// Ticks in the run (ramp-in and measured part).
    pub fn ticks(&self) -> usize {
        ((self.ramp_in_s + self.config.duration_s) / self.dt_s).round() as usize
    }

    /// The ramp-in, s.
    pub fn ramp_in_s(&self) -> f64 {
        self.ramp_in_s
    }

    /// The true image shift at tick `k` (what the stage must follow), µm.
    pub fn shift_um(&self, k: usize) -> [f64; 2] {
        let m = self.motion_um[(self.history + k).min(self.motion_um.len() - 1)];
        [self.centre_um[0] + m[0], self.centre_um[1] + m[1]]
    }

    /// The best linear predictor's estimate at tick `k` of the shift `ahead_s` after it,
    /// from the gyro's readings up to tick `k`, µm.
    pub fn predicted_um(&self, k: usize, ahead_s: f64) -> [f64; 2] {
        let w = self.weights_for(self.config.latency_s + ahead_s.max(0.0));
        let newest = self.history + k;
        let mut p = [0.0, 0.0];
        for (i, wi) in w.iter().enumerate() {
            let g = self.gyro_um[newest - i];
            p[0] += wi * g[0];
            p[1] += wi * g[1];
        }
        [self.centre_um[0] + p[0], self.centre_um[1] + p[1]]
    }

    /// The reference the loop follows at tick `k`, `ahead_s` after it: the predictor's
    /// estimate, blended in from `start_um` over the ramp-in.
    pub fn reference_um(&self, k: usize, ahead_s: f64, start_um: [f64; 2]) -> [f64; 2] {
        let p = self.predicted_um(k, ahead_s);
        let t = k as f64 * self.dt_s + ahead_s;
        if t >= self.ramp_in_s {
            return p;
        }
        let s = 0.5 * (1.0 - (PI * t.max(0.0) / self.ramp_in_s).cos());
        [
            start_um[0] + s * (p[0] - start_um[0]),
            start_um[1] + s * (p[1] - start_um[1]),
        ]
    }

    /// Wiener weights for a horizon (from the newest gyro sample), cached.
    fn weights_for(&self, horizon_s: f64) -> std::sync::Arc<Vec<f64>> {
        let key = horizon_s.to_bits();
        if let Ok(mut cache) = self.weights.lock() {
            if let Some(w) = cache.get(&key) {
                return w.clone();
            }
            let w = std::sync::Arc::new(self.design(horizon_s));
            cache.insert(key, w.clone());
            return w;
        }
        std::sync::Arc::new(self.design(horizon_s))
    }

    /// Solves `R w = p` for the horizon: `R` the gyro's autocorrelation over the taps
    /// (the motion's plus the gyro noise on the diagonal), `p` the correlation of the
    /// motion `horizon` ahead with each tap.
    fn design(&self, horizon_s: f64) -> Vec<f64> {
        let n = PREDICTOR_TAPS;
        let r = |lag: f64| self.autocorrelation_at(lag.abs());
        let mut m = DMatrix::<f64>::zeros(n, n);
        for i in 0..n {
            for j in 0..n {
                m[(i, j)] = r((i as f64 - j as f64) * self.dt_s);
            }
            m[(i, i)] += self
                .config
                .gyro_noise_um
                .max(self.config.predictor_noise_um)
                .powi(2);
        }
        // The gyro sample i ticks back is the motion `horizon + i·dt` before the target.
        let p = DVector::from_iterator(n, (0..n).map(|i| r(horizon_s + i as f64 * self.dt_s)));
        m.cholesky()
            .map(|c| c.solve(&p).iter().copied().collect())
            .unwrap_or_else(|| {
                let mut w = vec![0.0; n];
                w[0] = 1.0;
                w
            })
    }

    /// The autocorrelation at a lag in seconds (linear between ticks).
    fn autocorrelation_at(&self, lag_s: f64) -> f64 {
        let x = lag_s / self.dt_s;
        let i = x.floor() as usize;
        let w = x - x.floor();
        let r = &self.autocorrelation;
        let a = r.get(i).copied().unwrap_or(0.0);
        let b = r.get(i + 1).copied().unwrap_or(a);
        a + w * (b - a)
    }
}

/// A second-order Butterworth high-pass at `corner_hz` (bilinear, pre-warped).
fn high_pass(corner_hz: f64, dt_s: f64) -> Biquad {
    let w = 2.0 * PI * corner_hz;
    let k = w / (w * dt_s / 2.0).tan();
    let q = std::f64::consts::FRAC_1_SQRT_2;
    let a0 = k * k + w * k / q + w * w;
    Biquad::from_coefficients([
        k * k / a0,
        -2.0 * k * k / a0,
        k * k / a0,
        (2.0 * w * w - 2.0 * k * k) / a0,
        (k * k - w * k / q + w * w) / a0,
    ])
}

/// The autocorrelation of white noise through the preset's band, scaled to `rms²` at
/// lag 0, per lag in ticks: `∫ |H(f)|² cos(2πfτ) df` on a fine frequency grid.
fn noise_autocorrelation(lo_hz: f64, hi_hz: f64, dt_s: f64, max_lag: usize, rms: f64) -> Vec<f64> {
    let hp = high_pass(lo_hz, dt_s);
    let lp = Biquad::resonant_low_pass(hi_hz, std::f64::consts::FRAC_1_SQRT_2, dt_s);
    let nyquist = 0.5 / dt_s;
    let n = 20_000;
    let df = nyquist / n as f64;
    let power: Vec<(f64, f64)> = (0..n)
        .map(|i| {
            let f = (i as f64 + 0.5) * df;
            let (a, _) = hp.response(f, dt_s);
            let (b, _) = lp.response(f, dt_s);
            (f, (a * b).powi(2))
        })
        .collect();
    let r0: f64 = power.iter().map(|p| p.1).sum();
    (0..=max_lag)
        .map(|lag| {
            let tau = lag as f64 * dt_s;
            rms * rms
                * power
                    .iter()
                    .map(|(f, p)| p * (2.0 * PI * f * tau).cos())
                    .sum::<f64>()
                / r0
        })
        .collect()
}

/// What an airborne run left.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AirborneFigures {
    /// The stage's residual (true shift − position), rms, the worse axis, µm.
    pub residual_rms_um: f64,
    /// Its peak, either axis, µm.
    pub residual_peak_um: f64,
    /// The rms residual in pixels.
    pub residual_px_rms: f64,
    /// The bound: a perfect stage fed the same predictor, rms, the worse axis, µm.
    pub bound_rms_um: f64,
    /// The bound's peak, µm.
    pub bound_peak_um: f64,
    /// Share of the time either axis's residual is over 0.1 pixel, %.
    pub above_tenth_px_pct: f64,
}

/// Accumulates an airborne run's residuals as the ticks arrive.
#[derive(Debug, Clone, Default)]
pub struct AirborneAccumulator {
    n: usize,
    sum_sq: [f64; 2],
    bound_sq: [f64; 2],
    peak: f64,
    bound_peak: f64,
    above: usize,
    pixel_um: f64,
}

impl AirborneAccumulator {
    /// An empty accumulator for pixels of `pixel_um`.
    pub fn new(pixel_um: f64) -> Self {
        Self {
            pixel_um,
            ..Self::default()
        }
    }

    /// One measured tick: the stage's residual and the perfect stage's, µm.
    pub fn push(&mut self, residual_um: [f64; 2], bound_um: [f64; 2]) {
        self.n += 1;
        for i in 0..2 {
            self.sum_sq[i] += residual_um[i] * residual_um[i];
            self.bound_sq[i] += bound_um[i] * bound_um[i];
        }
        let worst = residual_um[0].abs().max(residual_um[1].abs());
        self.peak = self.peak.max(worst);
        self.bound_peak = self
            .bound_peak
            .max(bound_um[0].abs().max(bound_um[1].abs()));
        if worst > 0.1 * self.pixel_um {
            self.above += 1;
        }
    }

    /// The figures.
    pub fn finish(&self) -> AirborneFigures {
        let n = self.n.max(1) as f64;
        let rms = |s: [f64; 2]| (s[0] / n).sqrt().max((s[1] / n).sqrt());
        let residual_rms_um = rms(self.sum_sq);
        AirborneFigures {
            residual_rms_um,
            residual_peak_um: self.peak,
            residual_px_rms: residual_rms_um / self.pixel_um,
            bound_rms_um: rms(self.bound_sq),
            bound_peak_um: self.bound_peak,
            above_tenth_px_pct: 100.0 * self.above as f64 / n,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_preset_has_the_issue_s_components_and_the_predictor_beats_holding_the_last_reading() {
        let dt = 1e-4;
        let a = Airborne::new(AirborneConfig::default(), dt, [25.0, 25.0]).unwrap();
        let n = a.ticks();
        let ramp = (a.ramp_in_s() / dt) as usize;
        // The motion's rms: drift 20/√2, rotor 3/√2 and harmonics, line 0.5/√2, random 0.1.
        let expected = ((400.0 + 9.0 * (1.0 + 1.0 / 9.0 + 0.01) + 0.25) / 2.0 + 0.01f64).sqrt();
        let rms = ((ramp..n)
            .map(|k| (a.shift_um(k)[0] - 25.0).powi(2))
            .sum::<f64>()
            / (n - ramp) as f64)
            .sqrt();
        // Over 10 s the 0.2 Hz drift's two periods average its power to within a few %.
        assert!((rms / expected - 1.0).abs() < 0.05, "{rms} vs {expected}");
        // The predictor against the newest gyro reading held (0.5 ms old).
        let (mut e_pred, mut e_hold) = (0.0, 0.0);
        for k in ramp..n {
            let d = a.shift_um(k)[0];
            e_pred += (d - a.predicted_um(k, 0.0)[0]).powi(2);
            e_hold += (d - 25.0 - a.gyro_um[a.history + k][0]).powi(2);
        }
        let (e_pred, e_hold) = ((e_pred / n as f64).sqrt(), (e_hold / n as f64).sqrt());
        assert!(
            e_pred < 0.5 * e_hold,
            "predictor {e_pred} µm, hold {e_hold} µm"
        );
        assert!(e_pred < 0.1, "{e_pred}");
    }
}
