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
//! gyro's filter and bus). The reference the stage follows is a linear predictor's
//! estimate of `d` at the time it is needed: an FIR Wiener filter over the last
//! [`PREDICTOR_TAPS`] gyro samples, designed from the motion's spectrum (the preset's
//! own: the lines and the filtered noise) for every horizon the loop asks for (now, the
//! tick's end, the dynamic feedforward's advance). Toeplitz normal equations, solved by
//! Levinson's recursion.
//!
//! The reference predictor is shaped for the stage ([`Airborne::shape_for_stage`]): it
//! also counts as error the stack displacement its output would ask for above the band
//! the plant was measured over, with a weight chosen from the slew limit. Without that,
//! the gyro's noise, extrapolated and then inverted, becomes volts of chatter.
//!
//! Under the dynamic controller the loop also puts oscillators at the motion's lines
//! (the rotor, its harmonics and the structural line: part of the spectrum the predictor
//! is designed for), [`super::internal_model::InternalModel::at_lines`].
//!
//! ## The bound
//!
//! A perfect stage (no dynamics, no error) in the same sampled loop is, at each tick,
//! where it was told to be one tick before, and then the best linear predictor could
//! use the gyro's readings only up to that tick: what it leaves, `d[k] − d̂[k | k − 1]`,
//! on this realisation, is the bound reported beside the stage's own, so the user sees
//! what is the latency's and what is the stage's. The bound for a loop that takes no
//! time (`d[k] − d̂[k | k]`, the latency alone) is reported too; no sampled loop
//! reaches it.

use std::collections::HashMap;
use std::f64::consts::PI;
use std::sync::Mutex;

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal, Uniform};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use super::closed_loop::{ClosedLoop, RunRecord, Sample};
use super::controller::Mode;
use super::internal_model::{InternalModel, Watch};
use super::inverse::DynamicInverse;
use super::metrics::TrackingAccumulator;
use crate::filters::Biquad;
use crate::stage::Stage;

/// The predictor's length, taps at the control rate (0.1 s at 10 kHz: long enough to
/// resolve the rotor's lines, which a 96-tap window could not).
pub const PREDICTOR_TAPS: usize = 1024;

/// The penalty weights [`Airborne::shape_for_stage`] tries, least first.
pub const PENALTY_LADDER: &[f64] = &[1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0];

/// A cached predictor's key: its horizon's and design noise's bits, and whether it is
/// the shaped (reference) one.
type WeightKey = (u64, u64, bool);

/// What the reference predictor is shaped for: the stage that follows it, from its
/// measured plant and the loop's limits.
pub struct StageLimits<'a> {
    /// The top of the band the plant was measured over, Hz.
    pub band_hz: f64,
    /// How far past the tick the inverse reads the reference, s.
    pub advance_s: f64,
    /// The stack displacement per µm of reference at a frequency (the dynamic inverse's
    /// gain, or 1 without one).
    pub drive_um_per_um: &'a dyn Fn(f64) -> f64,
    /// Volts per µm of stack displacement (1 / the measured DC gain).
    pub volts_per_um: f64,
    /// The most the drive may step in one tick (the slew limit × the period), V.
    pub step_limit_v: f64,
}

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
    /// The noise the stage's reference predictor is designed for, µm rms (at least the
    /// gyro's): above the gyro's own it smooths the reference, which the stage's dynamic
    /// inverse would otherwise amplify. The bound is always designed for the gyro's own
    /// noise, so this knob does not move it.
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

/// How long the motion fades in before it counts, s.
pub const RAMP_IN_S: f64 = 0.25;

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
    /// The penalty's autocorrelation per lag (the gyro's reading through a high-pass at
    /// the stage's band; zeros until [`Self::set_stage_band`]).
    penalty: Vec<f64>,
    /// The motion's spectrum.
    spectrum: Spectrum,
    /// Predictor weights per horizon and design noise (their bits, s and µm).
    weights: Mutex<HashMap<WeightKey, std::sync::Arc<Vec<f64>>>>,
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
        let ramp_in_s = RAMP_IN_S;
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
        // The motion's spectrum: the lines (the drift's phase aside, all axes alike) and
        // the noise through its band; the gyro's noise is added in the design.
        let max_lag = PREDICTOR_TAPS + latency_ticks.ceil() as usize + 64;
        let spectrum = Spectrum {
            lines: axis_lines[0].iter().map(|(a, f, _)| (*a, *f)).collect(),
            noise: noise_power(lo_hz, hi_hz, dt_s, config.random_rms_um),
            dt_s,
        };
        let autocorrelation = spectrum.autocorrelation(max_lag, &|_| 1.0, 0.0);
        Ok(Self {
            config,
            dt_s,
            centre_um,
            ramp_in_s,
            motion_um,
            gyro_um,
            history,
            autocorrelation,
            penalty: vec![0.0; max_lag + 1],
            spectrum,
            weights: Mutex::new(HashMap::new()),
        })
    }

    /// Shapes the reference predictor for the stage that will follow it, and returns
    /// the penalty weight chosen.
    ///
    /// The plain best predictor extrapolates with a gain that rises with frequency
    /// (about 30 at 4 kHz on the default preset), and a dynamic inverse, whose own gain
    /// rises as f² above the modes, turns the gyro's noise into volts of chatter at the
    /// Nyquist rate that ride the slew limit; the slew limit's distortion then rings the
    /// modes. So the reference predictor minimises
    /// `E|d − d̂|² + λ E|HP · D · d̂|²`: its output's stack displacement (`D`, the
    /// inverse's gain, at least 1) above the band the plant was measured over (`HP`, a
    /// second-order high-pass at its top) is counted as error. The solution is
    /// `w = (R + λ R_pen)⁻¹ p`.
    ///
    /// λ is the least on a decade ladder (10⁻³ … 10³) whose predicted drive keeps its
    /// tick-to-tick steps within the slew limit with a 4σ margin: step rms ≤
    /// `limits.step_limit_v / 4`, computed from the spectrum through the predictor, the
    /// inverse and the volts per µm. Nothing in it is fitted to a stage. The bound keeps
    /// the plain best predictor.
    pub fn shape_for_stage(&mut self, limits: &StageLimits<'_>) -> f64 {
        let corner = if limits.band_hz.is_finite() && limits.band_hz > 0.0 {
            limits.band_hz.min(0.45 / self.dt_s)
        } else {
            0.45 / self.dt_s
        };
        let hp = high_pass(corner, self.dt_s);
        let dt = self.dt_s;
        let shape =
            |f: f64| hp.response(f, dt).0.powi(2) * (limits.drive_um_per_um)(f).max(1.0).powi(2);
        let unit = self.spectrum.autocorrelation(
            self.penalty.len() - 1,
            &shape,
            self.config.gyro_noise_um,
        );
        let mut chosen = PENALTY_LADDER[PENALTY_LADDER.len() - 1];
        for &lambda in PENALTY_LADDER {
            self.set_penalty(&unit, lambda);
            let w = self.weights_for(limits.advance_s, self.reference_noise_um(), true);
            if self.drive_step_rms_v(&w, limits) <= 0.25 * limits.step_limit_v {
                chosen = lambda;
                break;
            }
        }
        self.set_penalty(&unit, chosen);
        chosen
    }

    fn set_penalty(&mut self, unit: &[f64], lambda: f64) {
        self.penalty = unit.iter().map(|v| lambda * v).collect();
        if let Ok(mut cache) = self.weights.lock() {
            cache.retain(|k, _| !k.2);
        }
    }

    /// The rms of the drive's tick-to-tick step that predictor `w` would ask for, V:
    /// the spectrum (lines, band noise, gyro noise) through `w`, the stage's inverse and
    /// volts per µm, and the first difference.
    fn drive_step_rms_v(&self, w: &[f64], limits: &StageLimits<'_>) -> f64 {
        let dt = self.dt_s;
        let gain = |f: f64| {
            let theta = 2.0 * PI * f * dt;
            let wf: nalgebra::Complex<f64> = w
                .iter()
                .enumerate()
                .map(|(i, wi)| nalgebra::Complex::from_polar(*wi, -theta * i as f64))
                .sum();
            let step = 2.0 * (0.5 * theta).sin();
            (wf.norm() * (limits.drive_um_per_um)(f) * limits.volts_per_um * step).powi(2)
        };
        let lines: f64 = self
            .spectrum
            .lines
            .iter()
            .map(|(a, f)| 0.5 * a * a * gain(*f))
            .sum();
        // The grid in blocks of ten (its power summed), for speed.
        let white = self.config.gyro_noise_um.powi(2) / self.spectrum.noise.len().max(1) as f64;
        let grid: f64 = self
            .spectrum
            .noise
            .chunks(10)
            .map(|c| {
                let power: f64 = c.iter().map(|(_, p)| p + white).sum();
                power * gain(c[c.len() / 2].0)
            })
            .sum();
        (lines + grid).sqrt()
    }

    /// The lines of the motion's spectrum, Hz: the rotor, its harmonics and the
    /// structural line (not the drift, which is the attitude's slow wander). They are
    /// part of the spectrum the predictor is designed for; the loop may put oscillators
    /// there.
    pub fn lines_hz(&self) -> Vec<f64> {
        let c = &self.config;
        [
            (c.rotor_um, c.rotor_hz),
            (c.rotor_um * c.rotor_harmonics[0], 2.0 * c.rotor_hz),
            (c.rotor_um * c.rotor_harmonics[1], 3.0 * c.rotor_hz),
            (c.line_um, c.line_hz),
        ]
        .into_iter()
        .filter(|(a, f)| *a != 0.0 && *f > 0.0)
        .map(|(_, f)| f)
        .collect()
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

    /// The reference predictor's estimate at tick `k` of the shift `ahead_s` after it,
    /// from the gyro's readings up to tick `k`, µm: designed for
    /// [`AirborneConfig::predictor_noise_um`] (at least the gyro's own), which keeps its
    /// gain above the motion's band low.
    pub fn predicted_um(&self, k: usize, ahead_s: f64) -> [f64; 2] {
        self.apply(
            &self.weights_for(ahead_s, self.reference_noise_um(), true),
            k,
        )
    }

    /// The best linear predictor's estimate (designed for the gyro's own noise) at tick
    /// `k` of the shift `ahead_s` after it, µm: what the bound is made of.
    pub fn best_predicted_um(&self, k: usize, ahead_s: f64) -> [f64; 2] {
        self.apply(
            &self.weights_for(ahead_s, self.config.gyro_noise_um, false),
            k,
        )
    }

    /// The noise the reference predictor is designed for, µm rms.
    fn reference_noise_um(&self) -> f64 {
        self.config
            .gyro_noise_um
            .max(self.config.predictor_noise_um)
    }

    fn apply(&self, w: &[f64], k: usize) -> [f64; 2] {
        let newest = self.history + k;
        let mut p = [0.0, 0.0];
        for (i, wi) in w.iter().enumerate() {
            let g = self.gyro_um[newest - i];
            p[0] += wi * g[0];
            p[1] += wi * g[1];
        }
        [self.centre_um[0] + p[0], self.centre_um[1] + p[1]]
    }

    /// The bound's two residuals at tick `k` (after the ramp-in), µm per axis:
    ///
    /// - `digital`: a perfect stage in this loop. At tick `k` it is where it was told to
    ///   be one tick before, and at that tick the best predictor could only use the
    ///   gyro's readings up to then: its estimate for `k` made at `k − 1`.
    /// - `instant`: a perfect stage and a loop that takes no time: the estimate for `k`
    ///   made from the readings up to `k` itself. No sampled loop reaches it.
    pub fn bound_residuals_um(&self, k: usize) -> ([f64; 2], [f64; 2]) {
        let d = self.shift_um(k);
        let digital = self.best_predicted_um(k.saturating_sub(1), self.dt_s);
        let instant = self.best_predicted_um(k, 0.0);
        (
            [d[0] - digital[0], d[1] - digital[1]],
            [d[0] - instant[0], d[1] - instant[1]],
        )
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

    /// The predictor's complex gain at `freq_hz` for a horizon `ahead_s` past the tick
    /// (the gyro's latency added): how it passes, advances and amplifies each frequency.
    pub fn predictor_response(&self, ahead_s: f64, freq_hz: f64) -> nalgebra::Complex<f64> {
        let w = self.weights_for(ahead_s, self.reference_noise_um(), true);
        let theta = 2.0 * PI * freq_hz * self.dt_s;
        w.iter()
            .enumerate()
            .map(|(i, wi)| nalgebra::Complex::from_polar(*wi, -theta * i as f64))
            .sum()
    }

    /// Wiener weights for the estimate `ahead_s` past the newest gyro sample's tick (the
    /// latency added), designed for gyro noise `noise_um` (and, for the reference, the
    /// stage's band); cached.
    fn weights_for(
        &self,
        ahead_s: f64,
        noise_um: f64,
        reference: bool,
    ) -> std::sync::Arc<Vec<f64>> {
        let horizon_s = self.config.latency_s + ahead_s.max(0.0);
        let key = (horizon_s.to_bits(), noise_um.to_bits(), reference);
        if let Ok(mut cache) = self.weights.lock() {
            if let Some(w) = cache.get(&key) {
                return w.clone();
            }
            let w = std::sync::Arc::new(self.design(horizon_s, noise_um, reference));
            cache.insert(key, w.clone());
            return w;
        }
        std::sync::Arc::new(self.design(horizon_s, noise_um, reference))
    }

    /// Solves `R w = p` for the horizon: `R` the gyro's autocorrelation over the taps
    /// (the motion's plus the noise on the diagonal), `p` the correlation of the motion
    /// `horizon` ahead with each tap.
    fn design(&self, horizon_s: f64, noise_um: f64, penalised: bool) -> Vec<f64> {
        let n = PREDICTOR_TAPS;
        let r = |lag: f64| self.autocorrelation_at(lag.abs());
        // R is symmetric Toeplitz: its first column, solved by Levinson's recursion.
        let column: Vec<f64> = (0..n)
            .map(|i| {
                let mut v = self.autocorrelation[i];
                if penalised {
                    v += self.penalty[i];
                }
                if i == 0 {
                    v += noise_um.powi(2);
                }
                v
            })
            .collect();
        // The gyro sample i ticks back is the motion `horizon + i·dt` before the target.
        let p: Vec<f64> = (0..n)
            .map(|i| r(horizon_s + i as f64 * self.dt_s))
            .collect();
        levinson(&column, &p).unwrap_or_else(|| {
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

/// Solves `T x = b` for the symmetric Toeplitz `T` with first column `column`
/// (Levinson's recursion, O(n²)); `None` if a leading minor is not positive.
fn levinson(column: &[f64], b: &[f64]) -> Option<Vec<f64>> {
    let n = b.len().min(column.len());
    if n == 0 || column[0] <= 0.0 {
        return None;
    }
    // f: T_k f = e_1; its reverse solves T_k g = e_k.
    let mut f = vec![1.0 / column[0]];
    let mut x = vec![b[0] / column[0]];
    let mut next = Vec::with_capacity(n);
    for k in 1..n {
        let e: f64 = (0..k).map(|i| column[k - i] * f[i]).sum();
        let denom = 1.0 - e * e;
        if denom.is_nan() || denom <= 1e-15 {
            return None;
        }
        next.clear();
        next.extend((0..=k).map(|i| {
            let fi = if i < k { f[i] } else { 0.0 };
            let gi = if i > 0 { f[k - i] } else { 0.0 };
            (fi - e * gi) / denom
        }));
        std::mem::swap(&mut f, &mut next);
        let ex: f64 = (0..k).map(|i| column[k - i] * x[i]).sum();
        x.push(0.0);
        let c = b[k] - ex;
        for i in 0..=k {
            x[i] += c * f[k - i];
        }
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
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

/// The power of white noise through the preset's band on a fine frequency grid, as
/// `(f, share of rms²)` pairs summing to `rms²`.
fn noise_power(lo_hz: f64, hi_hz: f64, dt_s: f64, rms: f64) -> Vec<(f64, f64)> {
    let hp = high_pass(lo_hz, dt_s);
    let lp = Biquad::resonant_low_pass(hi_hz, std::f64::consts::FRAC_1_SQRT_2, dt_s);
    let nyquist = 0.5 / dt_s;
    let n = 20_000;
    let df = nyquist / n as f64;
    let mut power: Vec<(f64, f64)> = (0..n)
        .map(|i| {
            let f = (i as f64 + 0.5) * df;
            let (a, _) = hp.response(f, dt_s);
            let (b, _) = lp.response(f, dt_s);
            (f, (a * b).powi(2))
        })
        .collect();
    let total: f64 = power.iter().map(|p| p.1).sum();
    if total > 0.0 {
        power.iter_mut().for_each(|p| p.1 *= rms * rms / total);
    }
    power
}

/// The motion's one-sided spectrum: its lines and its band-limited noise.
#[derive(Debug, Clone)]
struct Spectrum {
    /// (amplitude µm, frequency Hz) per line.
    lines: Vec<(f64, f64)>,
    /// (frequency Hz, power µm²) on a fine grid.
    noise: Vec<(f64, f64)>,
    dt_s: f64,
}

impl Spectrum {
    /// The autocorrelation per lag in ticks (0 ..= `max_lag`) of the motion plus white
    /// noise of `white_rms_um` (the gyro's), each frequency weighted by `weight(f)`:
    /// `Σ P(f) w(f) cos(2πfτ)`.
    fn autocorrelation(
        &self,
        max_lag: usize,
        weight: &dyn Fn(f64) -> f64,
        white_rms_um: f64,
    ) -> Vec<f64> {
        let weighted: Vec<(f64, f64)> = self
            .noise
            .iter()
            .map(|(f, p)| (*f, p * weight(*f)))
            .collect();
        let white = white_rms_um * white_rms_um / self.noise.len().max(1) as f64;
        let white_weighted: Vec<f64> = if white > 0.0 {
            self.noise.iter().map(|(f, _)| white * weight(*f)).collect()
        } else {
            Vec::new()
        };
        let mut out: Vec<f64> = (0..=max_lag)
            .map(|lag| {
                let tau = lag as f64 * self.dt_s;
                self.lines
                    .iter()
                    .map(|(a, f)| 0.5 * a * a * weight(*f) * (2.0 * PI * f * tau).cos())
                    .sum()
            })
            .collect();
        // The grid's terms by a rotating phasor per frequency (exact to rounding over
        // these few thousand lags).
        for (i, (f, p)) in weighted.iter().enumerate() {
            let power = p + white_weighted.get(i).copied().unwrap_or(0.0);
            if power == 0.0 {
                continue;
            }
            let step = nalgebra::Complex::from_polar(1.0, 2.0 * PI * f * self.dt_s);
            let mut z = nalgebra::Complex::new(power, 0.0);
            for v in out.iter_mut() {
                *v += z.re;
                z *= step;
            }
        }
        out
    }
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
    /// The bound: a perfect stage in this loop fed the best linear predictor (see
    /// [`Airborne::bound_residuals_um`]), rms, the worse axis, µm.
    pub bound_rms_um: f64,
    /// The bound's peak, µm.
    pub bound_peak_um: f64,
    /// The same for a loop that takes no time (the gyro's latency alone), rms, µm.
    pub bound_instant_rms_um: f64,
    /// Share of the time either axis's residual is over 0.1 pixel, %.
    pub above_tenth_px_pct: f64,
}

/// Accumulates an airborne run's residuals as the ticks arrive.
#[derive(Debug, Clone, Default)]
pub struct AirborneAccumulator {
    n: usize,
    sum_sq: [f64; 2],
    bound_sq: [f64; 2],
    instant_sq: [f64; 2],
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

    /// One measured tick: the stage's residual and the bound's two, µm.
    pub fn push(&mut self, residual_um: [f64; 2], bound_um: [f64; 2], instant_um: [f64; 2]) {
        self.n += 1;
        for i in 0..2 {
            self.sum_sq[i] += residual_um[i] * residual_um[i];
            self.bound_sq[i] += bound_um[i] * bound_um[i];
            self.instant_sq[i] += instant_um[i] * instant_um[i];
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
            bound_instant_rms_um: rms(self.instant_sq),
            above_tenth_px_pct: 100.0 * self.above as f64 / n,
        }
    }
}

/// Shapes `air`'s reference predictor for the loop (see [`Airborne::shape_for_stage`]),
/// from the loop's measured plant, its dynamic inverses (under a dynamic controller) and
/// its slew limit; returns the penalty weight, or `None` without a measured plant.
pub fn shape_for_loop<S: Stage>(lp: &ClosedLoop<S>, air: &mut Airborne) -> Option<f64> {
    let plant = lp.plant()?;
    let band_hz = [&plant.x, &plant.y]
        .iter()
        .filter_map(|a| a.measured.freq_hz.last().copied())
        .fold(f64::INFINITY, f64::min);
    let dc = plant
        .x
        .dc_gain_um_per_v
        .abs()
        .min(plant.y.dc_gain_um_per_v.abs());
    if dc.is_nan() || dc <= 0.0 {
        return None;
    }
    let inverses: Vec<&DynamicInverse> = if lp.mode().is_dynamic() {
        lp.dynamic().into_iter().flatten().collect()
    } else {
        Vec::new()
    };
    let advance_s = inverses.iter().map(|d| d.advance_s()).fold(0.0, f64::max);
    let drive = |f: f64| {
        inverses
            .iter()
            .map(|d| d.response(f).norm())
            .fold(1.0, f64::max)
    };
    Some(air.shape_for_stage(&StageLimits {
        band_hz,
        advance_s,
        drive_um_per_um: &drive,
        volts_per_um: 1.0 / dc,
        step_limit_v: lp.config().slew_v_per_s * lp.dt_s(),
    }))
}

/// One tick of an airborne run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AirborneTick {
    /// The loop's sample (its reference is the predictor's estimate).
    pub sample: Sample,
    /// The true image shift at the sample's time, µm.
    pub shift_um: [f64; 2],
    /// The true shift minus the stage's position, µm.
    pub residual_um: [f64; 2],
    /// The bound's residual at the tick (a perfect stage in this loop), µm; zero in the
    /// ramp-in.
    pub bound_um: [f64; 2],
    /// Whether the tick is past the ramp-in (and so counts).
    pub measured: bool,
}

/// What an airborne run gives: the loop's record (tracking of the predicted reference)
/// and the residual's figures.
#[derive(Debug, Clone, PartialEq)]
pub struct AirborneRun {
    /// The loop's figures (against the predicted reference), trips and warnings.
    pub record: RunRecord,
    /// The residual against the true shift, and the bound.
    pub figures: AirborneFigures,
    /// The reference predictor's penalty weight, where it was shaped for the stage.
    pub penalty_weight: Option<f64>,
}

/// Runs the preset through a loop: each tick the loop follows the predictor's estimate
/// for every horizon it asks for (the dynamic feedforward's advance among them), and
/// the residual is the true shift minus the measured position. Each tick goes to `sink`
/// and none is kept; the run stops early when `sink` returns `false` (a cancel).
pub fn run_airborne<S: Stage>(
    lp: &mut ClosedLoop<S>,
    air: &mut Airborne,
    sink: &mut dyn FnMut(&AirborneTick) -> bool,
) -> AirborneRun {
    let penalty_weight = shape_for_loop(lp, air);
    let air: &Airborne = air;
    let dt = lp.dt_s();
    let t0 = lp.time_s();
    let start_um = lp.measured_um();
    let mut residuals = AirborneAccumulator::new(air.config().pixel_um);
    let mut tracking = TrackingAccumulator::new(air.config().drift_um.max(1.0), None, None);
    let ramp_ticks = (air.ramp_in_s() / dt).round() as usize;
    // Under the dynamic controller the spectrum's lines get an internal model.
    let lines = air.lines_hz();
    let lowest_hz = lines.iter().copied().fold(f64::INFINITY, f64::min);
    let stroke_um = 2.0 * air.config().drift_um.max(1.0);
    let mut internal = match (lp.mode(), lp.plant()) {
        (Mode::Dynamic, Some(plant)) if lowest_hz.is_finite() => Some((
            InternalModel::at_lines(plant, &lp.config().designs(), true, dt, &lines),
            Watch::new(lowest_hz, dt, stroke_um),
        )),
        _ => None,
    };
    let mut warnings = Vec::new();
    if internal.as_ref().is_some_and(|(im, _)| !im.is_active()) {
        internal = None;
        warnings.push(
            "no internal model at the motion's lines: this loop leaves a lightly damped mode in the correction path (it peaks over 20 dB on the measured model); a damping structure (irc, ppf) takes one"
                .to_owned(),
        );
    }
    for k in 0..air.ticks() {
        let now = k as f64 * dt;
        let c = internal
            .as_ref()
            .map_or([0.0, 0.0], |(im, _)| im.correction(now));
        let mut s = lp.tick_planned(&|ahead| air.reference_um(k, ahead, start_um), c);
        if let Some((im, watch)) = &mut internal {
            im.update(now, s.error_um);
            if let Some((rms, best)) = watch.push(s.error_um, s.reference_um) {
                internal = None;
                warnings.push(format!(
                    "the internal model at the motion's lines diverged (a period's rms error {rms:.3} µm where its best period would give {best:.3} µm) and was switched off at {:.3} s",
                    s.t_s - t0
                ));
            }
        }
        s.t_s -= t0;
        // The sample's measurement is the position at the tick's end: tick k + 1.
        let shift_um = air.shift_um(k + 1);
        let residual_um = [
            shift_um[0] - s.measured_um[0],
            shift_um[1] - s.measured_um[1],
        ];
        let measured = k + 1 >= ramp_ticks;
        let mut bound_um = [0.0, 0.0];
        if measured {
            let (bound, instant) = air.bound_residuals_um(k + 1);
            bound_um = bound;
            residuals.push(residual_um, bound, instant);
            tracking.push(s.t_s - air.ramp_in_s(), s.reference_um, s.measured_um);
        }
        let go_on = sink(&AirborneTick {
            sample: s,
            shift_um,
            residual_um,
            bound_um,
            measured,
        });
        if !go_on {
            break;
        }
    }
    AirborneRun {
        record: RunRecord {
            samples: Vec::new(),
            metrics: tracking.finish(),
            trips: lp
                .tripped()
                .map(|r| vec![r.to_string()])
                .unwrap_or_default(),
            warnings,
            mode: lp.mode(),
        },
        figures: residuals.finish(),
        penalty_weight,
    }
}

/// One band of a residual's spectrum.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SpectrumBand {
    /// The band's centre (geometric), Hz.
    pub freq_hz: f64,
    /// The residual's rms in the band, the worse axis, µm.
    pub stage_um: f64,
    /// The bound's rms in the band, µm.
    pub bound_um: f64,
}

/// What the tracking panel shows of an airborne run: its figures, the residual and the
/// bound over time (thinned) and their spectra.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AirborneReport {
    /// The figures.
    pub figures: AirborneFigures,
    /// The reference predictor's penalty weight, if it was shaped for the stage.
    pub penalty_weight: Option<f64>,
    /// Time after the ramp-in, s, residual X, Y and the bound's X, µm, at most
    /// [`REPORT_POINTS`] evenly spaced ticks.
    pub trace: Vec<[f64; 4]>,
    /// The residual's and the bound's spectra in log-spaced bands.
    pub spectrum: Vec<SpectrumBand>,
    /// Trips and warnings of the loop.
    pub notes: Vec<String>,
}

/// The most points an [`AirborneReport`]'s trace keeps.
pub const REPORT_POINTS: usize = 4000;

/// Bands per decade of an [`AirborneReport`]'s spectrum.
pub const BANDS_PER_DECADE: usize = 12;

/// Collects an airborne run's residuals tick by tick for an [`AirborneReport`].
#[derive(Debug, Clone, Default)]
pub struct AirborneRecorder {
    residual: [Vec<f64>; 2],
    bound: [Vec<f64>; 2],
    t_s: Vec<f64>,
}

impl AirborneRecorder {
    /// Measured ticks kept.
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    /// Whether none was kept.
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }

    /// Keeps a measured tick.
    pub fn push(&mut self, tick: &AirborneTick, ramp_in_s: f64) {
        if !tick.measured {
            return;
        }
        self.t_s.push(tick.sample.t_s - ramp_in_s);
        for i in 0..2 {
            self.residual[i].push(tick.residual_um[i]);
            self.bound[i].push(tick.bound_um[i]);
        }
    }

    /// The report of a finished run.
    pub fn report(&self, run: &AirborneRun, dt_s: f64) -> AirborneReport {
        let n = self.t_s.len();
        let every = n.div_ceil(REPORT_POINTS).max(1);
        let trace = (0..n)
            .step_by(every)
            .map(|k| {
                [
                    self.t_s[k],
                    self.residual[0][k],
                    self.residual[1][k],
                    self.bound[0][k],
                ]
            })
            .collect();
        let stage = [0, 1].map(|i| band_rms(&self.residual[i], dt_s));
        let bound = [0, 1].map(|i| band_rms(&self.bound[i], dt_s));
        let spectrum = stage[0]
            .iter()
            .zip(&stage[1])
            .zip(bound[0].iter().zip(&bound[1]))
            .map(|((a, b), (c, d))| SpectrumBand {
                freq_hz: a.0,
                stage_um: a.1.max(b.1),
                bound_um: c.1.max(d.1),
            })
            .collect();
        let mut notes = run.record.trips.clone();
        notes.extend(run.record.warnings.iter().cloned());
        AirborneReport {
            figures: run.figures,
            penalty_weight: run.penalty_weight,
            trace,
            spectrum,
            notes,
        }
    }
}

/// A record's rms in log-spaced bands ([`BANDS_PER_DECADE`]) from its frequency
/// resolution to Nyquist: (centre Hz, µm). The bands' powers add up to the record's
/// mean square (Parseval), so the spectrum shows where the rms comes from.
pub fn band_rms(x: &[f64], dt_s: f64) -> Vec<(f64, f64)> {
    use rustfft::FftPlanner;
    use rustfft::num_complex::Complex as C;
    let n = x.len();
    if n < 4 {
        return Vec::new();
    }
    let mut buf: Vec<C<f64>> = x.iter().map(|v| C::new(*v, 0.0)).collect();
    FftPlanner::new().plan_fft_forward(n).process(&mut buf);
    let df = 1.0 / (n as f64 * dt_s);
    let nyquist = 0.5 / dt_s;
    // One-sided power per bin, summing to the mean square.
    let power = |k: usize| {
        let p = buf[k].norm_sqr() / (n as f64 * n as f64);
        if k == 0 || 2 * k == n { p } else { 2.0 * p }
    };
    let ratio = 10f64.powf(1.0 / BANDS_PER_DECADE as f64);
    let mut out = Vec::new();
    let mut lo = df;
    let mut k = 1;
    // DC (the mean) goes with the first band.
    let mut acc = power(0);
    while lo < nyquist {
        let hi = lo * ratio;
        while k <= n / 2 && (k as f64) * df < hi {
            acc += power(k);
            k += 1;
        }
        out.push(((lo * hi).sqrt().min(nyquist), acc.sqrt()));
        acc = 0.0;
        lo = hi;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn band_rms_adds_up_to_the_record_s_rms_and_puts_a_line_in_its_band() {
        let dt = 1e-4;
        let x: Vec<f64> = (0..20_000)
            .map(|k| 0.3 * (2.0 * PI * 17.0 * k as f64 * dt).sin() + 0.05)
            .collect();
        let bands = band_rms(&x, dt);
        let total: f64 = bands.iter().map(|b| b.1 * b.1).sum::<f64>().sqrt();
        let rms = (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt();
        assert!((total / rms - 1.0).abs() < 1e-9, "{total} vs {rms}");
        let peak = bands
            .iter()
            .fold((0.0, 0.0), |a, b| if b.1 > a.1 { *b } else { a });
        assert!(peak.0 > 15.0 && peak.0 < 19.5, "{peak:?}");
        assert!((peak.1 - 0.3 / 2f64.sqrt()).abs() < 0.01, "{peak:?}");
    }

    #[test]
    fn levinson_solves_a_toeplitz_system_like_a_dense_solve() {
        let n = 40;
        let column: Vec<f64> = (0..n)
            .map(|i| {
                (-(i as f64) / 7.0).exp() * (0.3 * i as f64).cos() + if i == 0 { 0.1 } else { 0.0 }
            })
            .collect();
        let b: Vec<f64> = (0..n).map(|i| (0.17 * i as f64).sin() + 0.5).collect();
        let x = levinson(&column, &b).unwrap();
        let m = nalgebra::DMatrix::from_fn(n, n, |i, j| column[i.abs_diff(j)]);
        let dense = m
            .clone()
            .lu()
            .solve(&nalgebra::DVector::from_vec(b.clone()))
            .unwrap();
        for i in 0..n {
            assert!(
                (x[i] - dense[i]).abs() < 1e-9 * dense.amax(),
                "{i}: {} vs {}",
                x[i],
                dense[i]
            );
        }
        // A matrix that is not positive definite is refused.
        assert!(levinson(&[1.0, 2.0], &[1.0, 1.0]).is_none());
    }

    #[test]
    fn shaping_for_a_stage_lowers_the_predictor_s_gain_above_its_band() {
        let dt = 1e-4;
        let mut a = Airborne::new(AirborneConfig::default(), dt, [25.0, 25.0]).unwrap();
        let before = a.predictor_response(2e-4, 4000.0).norm();
        // An inverse whose gain rises as f² above 400 Hz, 3.4 V per µm, 2 V per tick.
        let drive = |f: f64| (f / 400.0).powi(2).max(1.0);
        let lambda = a.shape_for_stage(&StageLimits {
            band_hz: 500.0,
            advance_s: 2e-4,
            drive_um_per_um: &drive,
            volts_per_um: 3.4,
            step_limit_v: 2.0,
        });
        let after = a.predictor_response(2e-4, 4000.0).norm();
        assert!(PENALTY_LADDER.contains(&lambda), "{lambda}");
        assert!(before > 10.0 && after < 0.2 * before, "{before} -> {after}");
        // In the band it still advances: at 17 Hz the gain stays near 1.
        let in_band = a.predictor_response(2e-4, 17.0).norm();
        assert!((in_band - 1.0).abs() < 0.02, "{in_band}");
        // The bound's predictor is not shaped.
        let k = 5000;
        let (best, shaped) = (a.best_predicted_um(k, 2e-4), a.predicted_um(k, 2e-4));
        assert!(best != shaped);
    }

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
