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

mod learned;
mod motion;
mod predictor;
mod rate_gyro;
mod report;
mod runner;
mod spectral;
pub use learned::{LearnedPredictor, LineEstimate, SampledShape};
use predictor::{Spectrum, high_pass, noise_power};
pub use rate_gyro::RateGyro;
pub use report::{
    AirborneAccumulator, AirborneFigures, AirborneRecorder, AirborneReport, BANDS_PER_DECADE,
    REPORT_POINTS, SpectrumBand, band_rms,
};
pub use runner::{AirborneRun, AirborneTick, run_airborne, shape_for_loop};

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
    /// How far the rotor's speed wanders (a slow random walk), ± % of `rotor_hz`.
    #[serde(default = "default_rotor_wander_pct")]
    pub rotor_wander_pct: f64,
    /// How far the structural line drifts over the run (linearly, from − to +), % of
    /// `line_hz`.
    #[serde(default = "default_line_drift_pct")]
    pub line_drift_pct: f64,
    /// The random band's rms from half way through the measured run, times what it was
    /// before (`random_rms_um` stays the run's rms: the gust moves power into the second
    /// half).
    #[serde(default = "default_gust_factor")]
    pub gust_factor: f64,
    /// What the gyro measures.
    #[serde(default)]
    pub gyro: GyroKind,
    /// The rate gyro's figures and the stabiliser's leak (for [`GyroKind::Rate`]).
    #[serde(default)]
    pub rate_gyro: RateGyro,
}

fn default_rotor_wander_pct() -> f64 {
    2.0
}

fn default_line_drift_pct() -> f64 {
    5.0
}

fn default_gust_factor() -> f64 {
    2.0
}

impl AirborneConfig {
    /// The preset with nothing moving: no rotor wander, no line drift, no gust.
    pub fn stationary(self) -> Self {
        Self {
            rotor_wander_pct: 0.0,
            line_drift_pct: 0.0,
            gust_factor: 1.0,
            ..self
        }
    }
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
            rotor_wander_pct: default_rotor_wander_pct(),
            line_drift_pct: default_line_drift_pct(),
            gust_factor: default_gust_factor(),
            gyro: GyroKind::Displacement,
            rate_gyro: RateGyro::default(),
        }
    }
}

/// What the gyro measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GyroKind {
    /// The image shift itself, late and with white noise (the preset's first gyro).
    #[default]
    Displacement,
    /// Angular rate, with rate noise, a wandering bias and the latency
    /// ([`RateGyro`]), integrated by the stabiliser with a leak.
    Rate,
}

impl crate::choice::Choice for GyroKind {
    const WHAT: &'static str = "gyro";
    const ALL: &'static [Self] = &[GyroKind::Displacement, GyroKind::Rate];
    fn name(self) -> &'static str {
        match self {
            GyroKind::Displacement => "displacement",
            GyroKind::Rate => "rate",
        }
    }
}

/// Which predictor the stage's reference comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PredictorKind {
    /// Designed from the gyro's own samples alone ([`LearnedPredictor`]).
    #[default]
    Learned,
    /// Designed from the preset's settings (the lines, their wander, the band): the
    /// oracle, which gives the bound.
    Oracle,
}

impl crate::choice::Choice for PredictorKind {
    const WHAT: &'static str = "predictor";
    const ALL: &'static [Self] = &[PredictorKind::Learned, PredictorKind::Oracle];
    fn name(self) -> &'static str {
        match self {
            PredictorKind::Learned => "learned",
            PredictorKind::Oracle => "oracle",
        }
    }
    fn help(self) -> &'static str {
        match self {
            PredictorKind::Learned => "designed from the gyro's samples alone",
            PredictorKind::Oracle => "designed from the preset's own settings (the bound's)",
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
    /// The gyro's reading per tick, µm (latency and noise; for a rate gyro, the
    /// stabiliser's leaky integral of its rate).
    gyro_um: Vec<[f64; 2]>,
    /// For a rate gyro, the shift the stabiliser is responsible for per tick, µm.
    target_um: Option<Vec<[f64; 2]>>,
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
    /// The learned predictor, fed the gyro's readings up to the current tick, when the
    /// reference comes from it.
    learned: Option<LearnedPredictor>,
    /// The readings fed to it so far (ticks from the record's start).
    fed: usize,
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
        check("rotor_wander_pct", config.rotor_wander_pct, 0.0, 20.0)?;
        check("line_drift_pct", config.line_drift_pct, 0.0, 20.0)?;
        check("gust_factor", config.gust_factor, 0.0, 10.0)?;
        if config.gyro == GyroKind::Rate {
            config.rate_gyro.check(dt_s)?;
        }
        let [lo_hz, hi_hz] = config.random_band_hz;
        check("random_band_hz[0]", lo_hz, 1e-3, 0.45 / dt_s)?;
        check("random_band_hz[1]", hi_hz, lo_hz, 0.45 / dt_s)?;
        let ramp_in_s = RAMP_IN_S;
        let latency_ticks = config.latency_s / dt_s;
        let history = PREDICTOR_TAPS + latency_ticks.ceil() as usize + 2;
        let ticks = history + ((ramp_in_s + config.duration_s) / dt_s).ceil() as usize + 16;
        let motion::Realisation {
            motion_um,
            gyro_um,
            target_um,
            spectrum,
        } = motion::realise(&config, dt_s, history, ticks, ramp_in_s)?;
        let max_lag = PREDICTOR_TAPS + latency_ticks.ceil() as usize + 64;
        let autocorrelation = spectrum.autocorrelation(max_lag, &|_| 1.0, 0.0);
        Ok(Self {
            config,
            dt_s,
            centre_um,
            ramp_in_s,
            motion_um,
            gyro_um,
            target_um,
            history,
            autocorrelation,
            penalty: vec![0.0; max_lag + 1],
            spectrum,
            weights: Mutex::new(HashMap::new()),
            learned: None,
            fed: 0,
        })
    }

    /// The same realisation with its reference from `kind`. The learned predictor is
    /// fed the readings before the run (as much history as the oracle's taps need).
    pub fn with_predictor(mut self, kind: PredictorKind) -> Self {
        self.learned = match kind {
            PredictorKind::Oracle => None,
            PredictorKind::Learned => {
                let mut p = LearnedPredictor::new(self.dt_s, self.config.latency_s);
                for g in &self.gyro_um[..self.history] {
                    p.observe(*g);
                }
                p.start();
                Some(p)
            }
        };
        self.fed = self.history;
        self
    }

    /// Which predictor the reference comes from.
    pub fn predictor(&self) -> PredictorKind {
        if self.learned.is_some() {
            PredictorKind::Learned
        } else {
            PredictorKind::Oracle
        }
    }

    /// The learned predictor, when the reference comes from it.
    pub fn learned(&self) -> Option<&LearnedPredictor> {
        self.learned.as_ref()
    }

    /// Feeds the learned predictor the gyro's readings up to tick `k` (the newest the
    /// loop may use at that tick); nothing for the oracle.
    pub fn read_gyro_to(&mut self, k: usize) {
        let Some(p) = self.learned.as_mut() else {
            return;
        };
        let last = (self.history + k).min(self.gyro_um.len() - 1);
        while self.fed <= last {
            p.observe(self.gyro_um[self.fed]);
            self.fed += 1;
        }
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
    ///
    /// For a rate gyro it is the shift above the stabiliser's corner (the true shift
    /// through its integrator's leak): what it is responsible for.
    pub fn shift_um(&self, k: usize) -> [f64; 2] {
        let i = (self.history + k).min(self.motion_um.len() - 1);
        let m = match &self.target_um {
            Some(t) => t[i],
            None => self.motion_um[i],
        };
        [self.centre_um[0] + m[0], self.centre_um[1] + m[1]]
    }

    /// The true image shift at tick `k`, unfiltered (for a displacement gyro the same as
    /// [`Self::shift_um`]), µm.
    pub fn raw_shift_um(&self, k: usize) -> [f64; 2] {
        let m = self.motion_um[(self.history + k).min(self.motion_um.len() - 1)];
        [self.centre_um[0] + m[0], self.centre_um[1] + m[1]]
    }

    /// The stabiliser's corner, Hz, for a rate gyro.
    pub fn gyro_corner_hz(&self) -> Option<f64> {
        (self.config.gyro == GyroKind::Rate).then_some(self.config.rate_gyro.corner_hz)
    }

    /// The reference predictor's estimate at tick `k` of the shift `ahead_s` after it,
    /// from the gyro's readings up to tick `k`, µm: designed for
    /// [`AirborneConfig::predictor_noise_um`] (at least the gyro's own), which keeps its
    /// gain above the motion's band low.
    pub fn predicted_um(&self, k: usize, ahead_s: f64) -> [f64; 2] {
        if let Some(p) = &self.learned {
            // Fed up to tick k by `read_gyro_to`: its newest reading is this tick's.
            let e = p.predict_um(ahead_s);
            return [self.centre_um[0] + e[0], self.centre_um[1] + e[1]];
        }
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
}

#[cfg(test)]
mod tests {
    use super::predictor::levinson;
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
