//! The airborne preset's predictor: the motion's spectrum and autocorrelation, the FIR
//! Wiener filter for each horizon (Toeplitz normal equations by Levinson's recursion),
//! and its shaping for the stage (a penalty on the drive above the measured band).

use super::*;

/// Points of the stage's shape handed to the learned predictor, 0 to Nyquist.
const SHAPE_GRID: usize = 4096;

impl Airborne {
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
        if let Some(learned) = self.learned.as_mut() {
            // The learned predictor re-chooses its own weight at each design, on its own
            // estimate of the spectrum; it gets the stage's shape on a grid.
            let nyquist = 0.5 / dt;
            let grid = |g: &dyn Fn(f64) -> f64| -> Vec<f64> {
                (0..=SHAPE_GRID)
                    .map(|i| g(nyquist * i as f64 / SHAPE_GRID as f64))
                    .collect()
            };
            learned.set_shape(super::SampledShape {
                shape: grid(&shape),
                drive: grid(&|f| (limits.drive_um_per_um)(f).max(1.0)),
                volts_per_um: limits.volts_per_um,
                step_limit_v: limits.step_limit_v,
                advance_s: limits.advance_s,
            });
        }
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

    pub(super) fn set_penalty(&mut self, unit: &[f64], lambda: f64) {
        self.penalty = unit.iter().map(|v| lambda * v).collect();
        if let Ok(mut cache) = self.weights.lock() {
            cache.retain(|k, _| !k.2);
        }
    }

    /// The rms of the drive's tick-to-tick step that predictor `w` would ask for, V:
    /// the spectrum (lines, band noise, gyro noise) through `w`, the stage's inverse and
    /// volts per µm, and the first difference.
    pub(super) fn drive_step_rms_v(&self, w: &[f64], limits: &StageLimits<'_>) -> f64 {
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
}

impl Airborne {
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
    pub(super) fn weights_for(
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
    pub(super) fn design(&self, horizon_s: f64, noise_um: f64, penalised: bool) -> Vec<f64> {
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
    pub(super) fn autocorrelation_at(&self, lag_s: f64) -> f64 {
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
pub(super) fn levinson(column: &[f64], b: &[f64]) -> Option<Vec<f64>> {
    levinson_many(column, &[b]).and_then(|mut x| x.pop())
}

/// [`levinson`] for several right-hand sides at once: the forward vectors are worked
/// out once and each solution follows them (the same arithmetic, in the same order, as
/// one at a time).
pub(super) fn levinson_many(column: &[f64], bs: &[&[f64]]) -> Option<Vec<Vec<f64>>> {
    let n = bs
        .iter()
        .map(|b| b.len())
        .min()
        .unwrap_or(0)
        .min(column.len());
    if n == 0 || column[0] <= 0.0 {
        return None;
    }
    // f: T_k f = e_1; its reverse solves T_k g = e_k.
    let mut f = vec![1.0 / column[0]];
    let mut xs: Vec<Vec<f64>> = bs.iter().map(|b| vec![b[0] / column[0]]).collect();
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
        for (x, b) in xs.iter_mut().zip(bs) {
            let ex: f64 = (0..k).map(|i| column[k - i] * x[i]).sum();
            x.push(0.0);
            let c = b[k] - ex;
            for i in 0..=k {
                x[i] += c * f[k - i];
            }
        }
    }
    xs.iter()
        .all(|x| x.iter().all(|v| v.is_finite()))
        .then_some(xs)
}

/// A second-order Butterworth high-pass at `corner_hz` (bilinear, pre-warped).
pub(super) fn high_pass(corner_hz: f64, dt_s: f64) -> Biquad {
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
pub(super) fn noise_power(lo_hz: f64, hi_hz: f64, dt_s: f64, rms: f64) -> Vec<(f64, f64)> {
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
pub(super) struct Spectrum {
    /// (amplitude µm, frequency Hz) per line.
    pub(super) lines: Vec<(f64, f64)>,
    /// (frequency Hz, power µm²) on a fine grid.
    pub(super) noise: Vec<(f64, f64)>,
    pub(super) dt_s: f64,
}

impl Spectrum {
    /// The autocorrelation per lag in ticks (0 ..= `max_lag`) of the motion plus white
    /// noise of `white_rms_um` (the gyro's), each frequency weighted by `weight(f)`:
    /// `Σ P(f) w(f) cos(2πfτ)`.
    pub(super) fn autocorrelation(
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
