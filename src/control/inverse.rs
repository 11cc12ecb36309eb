//! The dynamic inverse of one axis's measured linear dynamics, for feedforward at speed.
//!
//! The stage is hysteresis followed by the mechanism (SPEC §1; the simulated stage's
//! signal order): to make the position follow `r`, the stack must produce the
//! displacement `p = G_n⁻¹ r`, where `G_n = G / G(0)` is the measured plant normalised
//! to unit DC gain, and the drive is the hysteresis inverse of `p`. This module is the
//! `G_n⁻¹` part, built only from the session's identified [`AxisPlant`] (never the
//! simulated stage's configuration).
//!
//! ## How it is built
//!
//! `G(s) = e^{−sτ} (r₀ + Σ rᵢ ωᵢ²/(s² + 2ζᵢωᵢ s + ωᵢ²)) = e^{−sτ} N(s)/D(s)`. The
//! inverse is `e^{sτ} D(s)/N(s)`:
//!
//! - `e^{sτ}` (the plant's delay and the zero-order hold's half period) is a time
//!   advance: the reference is read that far ahead ([`DynamicInverse::advance_s`]),
//!   which a planned trajectory allows (preview-based inversion; Zou and Devasia, 2004).
//! - `D` (the modes) becomes zeros of the inverse and `N`'s zeros its poles, each root
//!   mapped by the matched pole-zero rule `z = e^{sT}`, so every mode and antiresonance
//!   lands exactly where it was measured; the DC gain is set to exactly 1.
//! - A zero of `N` in the right half plane (a non-minimum-phase plant) would be an
//!   unstable pole of the inverse: it is inverted by the zero-phase error tracking rule
//!   instead (ZPETC; Tomizuka, 1987): its factor `1 − q z⁻¹` is replaced by the
//!   non-causal `(1 − q z) / (1 − q)²`, which needs one more tick of preview per zero.
//! - Roots faster than 0.4 × the control rate, or beyond 1.5 × the highest frequency
//!   the plant was measured at, are kept only at DC: the loop cannot act there, or the
//!   measurement never saw them (Fleming & Leang, ch. 4, truncate the modal series the
//!   same way). The second matters: the fitted feed-through `r₀` stands for modes above
//!   the band, and with the modes it places a zero pair far above it (near 4 kHz on the
//!   shipped stage, ζ ≈ 0.002) that no sweep measured. Inverted, it was a pole with a
//!   gain in the thousands, which any broadband reference (a predicted one) rang.

use std::f64::consts::PI;

use nalgebra::{Complex, DMatrix};

use crate::filters::Biquad;
use crate::plant::AxisPlant;

/// Above this share of the control rate a root is kept only at DC.
pub const ROOT_LIMIT_OF_RATE: f64 = 0.4;

/// Above this multiple of the highest measured frequency a root is kept only at DC.
pub const ROOT_LIMIT_OF_BAND: f64 = 1.5;

/// Why no inverse could be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InverseError {
    /// The plant's DC gain is zero or not a number.
    #[error("the measured plant's DC gain is {0} µm/V: nothing to invert")]
    NoGain(f64),
    /// The polynomial's roots could not be found.
    #[error("the measured plant's zeros could not be found")]
    Roots,
}

/// One root of the plant's numerator or denominator, as the inverse treats it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Root {
    /// The root, rad/s.
    pub s: Complex<f64>,
    /// Its frequency |s|/2π, Hz.
    pub freq_hz: f64,
    /// How it is used.
    pub use_: RootUse,
}

/// How a root of the plant enters the inverse.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RootUse {
    /// A mode (plant pole): a zero of the inverse.
    Cancelled,
    /// A stable plant zero: a pole of the inverse.
    Inverted,
    /// An unstable plant zero: inverted by ZPETC (preview).
    ZeroPhase,
    /// Too fast for the loop: kept at DC only.
    Dropped,
}

/// The running inverse of one axis's normalised dynamics.
#[derive(Debug, Clone)]
pub struct DynamicInverse {
    sections: Vec<Biquad>,
    /// FIR over the preview window: `taps[j]` multiplies the input `j` ticks ahead.
    taps: Vec<f64>,
    advance_s: f64,
    dt_s: f64,
    roots: Vec<Root>,
}

impl DynamicInverse {
    /// The inverse of `plant`'s normalised dynamics for a loop of period `dt_s`.
    pub fn new(plant: &AxisPlant, dt_s: f64) -> Result<Self, InverseError> {
        let dc = plant.feedthrough_um_per_v
            + plant.modes.iter().map(|m| m.residue_um_per_v).sum::<f64>();
        if !dc.is_finite() || dc.abs() < 1e-12 {
            return Err(InverseError::NoGain(dc));
        }
        // Polynomials in σ = s/ω₀ (ascending powers), so their coefficients are O(1).
        let w0 = plant
            .modes
            .first()
            .map_or(2.0 * PI * 100.0, |m| 2.0 * PI * m.freq_hz);
        let quad = |f_hz: f64, zeta: f64| {
            let w = 2.0 * PI * f_hz / w0;
            vec![w * w, 2.0 * zeta * w, 1.0]
        };
        let mode_polys: Vec<Vec<f64>> = plant
            .modes
            .iter()
            .map(|m| quad(m.freq_hz, m.damping_ratio))
            .collect();
        let den = mode_polys.iter().fold(vec![1.0], |a, p| poly_mul(&a, p));
        let mut num = poly_scale(&den, plant.feedthrough_um_per_v / dc);
        for (i, m) in plant.modes.iter().enumerate() {
            let others = mode_polys
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .fold(vec![1.0], |a, (_, p)| poly_mul(&a, p));
            let w = 2.0 * PI * m.freq_hz / w0;
            num = poly_add(&num, &poly_scale(&others, m.residue_um_per_v * w * w / dc));
        }
        let band_hz = plant
            .measured
            .freq_hz
            .last()
            .copied()
            .filter(|f| f.is_finite() && *f > 0.0)
            .map_or(f64::INFINITY, |f| ROOT_LIMIT_OF_BAND * f);
        let limit = 2.0 * PI * (ROOT_LIMIT_OF_RATE / dt_s).min(band_hz);
        let mut roots = Vec::new();
        for r in poly_roots(&den)? {
            let s = r * w0;
            roots.push(root(
                s,
                if s.norm() > limit {
                    RootUse::Dropped
                } else {
                    RootUse::Cancelled
                },
            ));
        }
        for r in poly_roots(&num)? {
            let s = r * w0;
            let use_ = if s.norm() > limit {
                RootUse::Dropped
            } else if s.re < 0.0 {
                RootUse::Inverted
            } else {
                RootUse::ZeroPhase
            };
            roots.push(root(s, use_));
        }
        let z_of = |s: Complex<f64>| (s * dt_s).exp();
        let pick = |u: RootUse| -> Vec<Complex<f64>> {
            roots
                .iter()
                .filter(|r| r.use_ == u)
                .map(|r| z_of(r.s))
                .collect()
        };
        // Causal part: zeros at the modes, poles at the stable plant zeros, paired into
        // second-order sections (each as polynomials in z⁻¹).
        let zeros = quadratics(&pick(RootUse::Cancelled));
        let poles = quadratics(&pick(RootUse::Inverted));
        let n = zeros.len().max(poles.len());
        let one = [1.0, 0.0, 0.0];
        let sections: Vec<Biquad> = (0..n)
            .map(|i| {
                let b = zeros.get(i).copied().unwrap_or(one);
                let a = poles.get(i).copied().unwrap_or(one);
                Biquad::from_coefficients([b[0], b[1], b[2], a[1], a[2]])
            })
            .collect();
        // Non-causal part: each unstable plant zero q gives the factor (1 − q z); the
        // product's coefficient j multiplies the input j ticks ahead.
        let mut taps = vec![1.0];
        for q in quadratics(&pick(RootUse::ZeroPhase)) {
            taps = poly_mul(&taps, &q);
        }
        while taps.len() > 1 && taps.last() == Some(&0.0) {
            taps.pop();
        }
        let dc_sections: f64 = sections
            .iter()
            .map(|b| {
                let [b0, b1, b2, a1, a2] = b.coefficients();
                (b0 + b1 + b2) / (1.0 + a1 + a2)
            })
            .product();
        let dc_taps: f64 = taps.iter().sum();
        let scale = 1.0 / (dc_sections * dc_taps);
        for t in &mut taps {
            *t *= scale;
        }
        // A plant of relative degree d (more modes than zeros kept) has an inverse that
        // differentiates d times; the causal sections do it by backward differences,
        // which lag half a period each, so the input is read that much earlier too.
        let count = |u: RootUse| roots.iter().filter(|r| r.use_ == u).count() as f64;
        let degree =
            count(RootUse::Cancelled) - count(RootUse::Inverted) - count(RootUse::ZeroPhase);
        Ok(Self {
            sections,
            taps,
            advance_s: (plant.delay_s.max(0.0) + 0.5 * dt_s * (1.0 + degree)).max(0.0),
            dt_s,
            roots,
        })
    }

    /// How far ahead of the tick the first input must be read, s: the plant's delay,
    /// half a control period (the zero-order hold) and half a period per degree of the
    /// plant's roll-off (see [`Self::new`]).
    pub fn advance_s(&self) -> f64 {
        self.advance_s
    }

    /// How many ticks of preview beyond [`Self::advance_s`] the input window holds
    /// (one per unstable plant zero; 0 for a minimum-phase plant).
    pub fn preview_ticks(&self) -> usize {
        self.taps.len() - 1
    }

    /// The roots of the plant and how each is used.
    pub fn roots(&self) -> &[Root] {
        &self.roots
    }

    /// One tick: `window[j]` is the input (µm) at `advance_s + j·T` after this tick, for
    /// `j = 0..=preview_ticks()` (shorter windows repeat their last value). Returns the
    /// displacement the stack must make now, µm.
    pub fn step(&mut self, window: &[f64]) -> f64 {
        let last = window.last().copied().unwrap_or(0.0);
        let mut v: f64 = self
            .taps
            .iter()
            .enumerate()
            .map(|(j, t)| t * window.get(j).copied().unwrap_or(last))
            .sum();
        for s in &mut self.sections {
            v = s.step(v);
        }
        v
    }

    /// Puts the inverse in the steady state of a constant input `x_um`.
    pub fn reset_to(&mut self, x_um: f64) {
        let mut v = x_um * self.taps.iter().sum::<f64>();
        for s in &mut self.sections {
            s.reset_to(v);
            let [b0, b1, b2, a1, a2] = s.coefficients();
            v *= (b0 + b1 + b2) / (1.0 + a1 + a2);
        }
    }

    /// The inverse's complex gain at `freq_hz` (the window read at the tick, so without
    /// the advance).
    pub fn response(&self, freq_hz: f64) -> Complex<f64> {
        let w = 2.0 * PI * freq_hz * self.dt_s;
        let zinv = Complex::new(w.cos(), -w.sin());
        let z = Complex::new(w.cos(), w.sin());
        let mut fir = Complex::new(0.0, 0.0);
        let mut zj = Complex::new(1.0, 0.0);
        for t in &self.taps {
            fir += zj * *t;
            zj *= z;
        }
        self.sections
            .iter()
            .fold(fir, |acc, b| acc * super::feedback::biquad_at(b, zinv))
    }
}

fn root(s: Complex<f64>, use_: RootUse) -> Root {
    Root {
        s,
        freq_hz: s.norm() / (2.0 * PI),
        use_,
    }
}

/// `a · b` for polynomials with ascending coefficients.
fn poly_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
}

fn poly_add(a: &[f64], b: &[f64]) -> Vec<f64> {
    (0..a.len().max(b.len()))
        .map(|i| a.get(i).unwrap_or(&0.0) + b.get(i).unwrap_or(&0.0))
        .collect()
}

fn poly_scale(a: &[f64], k: f64) -> Vec<f64> {
    a.iter().map(|x| x * k).collect()
}

/// The roots of a polynomial (ascending coefficients), from its companion matrix. A
/// vanishing leading coefficient lowers the degree (those roots are at infinity).
fn poly_roots(p: &[f64]) -> Result<Vec<Complex<f64>>, InverseError> {
    let scale = p.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    let mut deg = p.len().saturating_sub(1);
    while deg > 0 && p[deg].abs() <= 1e-12 * scale {
        deg -= 1;
    }
    if deg == 0 {
        return Ok(Vec::new());
    }
    let lead = p[deg];
    let mut c = DMatrix::<f64>::zeros(deg, deg);
    for i in 1..deg {
        c[(i, i - 1)] = 1.0;
    }
    for i in 0..deg {
        c[(i, deg - 1)] = -p[i] / lead;
    }
    let roots: Vec<Complex<f64>> = c.complex_eigenvalues().iter().copied().collect();
    if roots.iter().any(|r| !r.re.is_finite() || !r.im.is_finite()) {
        return Err(InverseError::Roots);
    }
    Ok(roots)
}

/// Roots in z grouped into real polynomials in z⁻¹ of degree ≤ 2, `[1, c1, c2]`: a
/// conjugate pair `(1 − q z⁻¹)(1 − q̄ z⁻¹)`, real roots two at a time.
fn quadratics(zs: &[Complex<f64>]) -> Vec<[f64; 3]> {
    let mut out = Vec::new();
    let mut reals = Vec::new();
    for q in zs {
        if q.im.abs() < 1e-12 * q.norm().max(1e-300) {
            reals.push(q.re);
        } else if q.im > 0.0 {
            out.push([1.0, -2.0 * q.re, q.norm_sqr()]);
        }
    }
    for pair in reals.chunks(2) {
        match pair {
            [a, b] => out.push([1.0, -(a + b), a * b]),
            [a] => out.push([1.0, -a, 0.0]),
            _ => {}
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::{FrequencyPoints, PlantMode};

    fn plant(modes: &[(f64, f64, f64)], feedthrough: f64, delay_s: f64) -> AxisPlant {
        let modes: Vec<PlantMode> = modes
            .iter()
            .map(|&(freq_hz, damping_ratio, residue_um_per_v)| PlantMode {
                freq_hz,
                damping_ratio,
                residue_um_per_v,
            })
            .collect();
        AxisPlant {
            dc_gain_um_per_v: feedthrough + modes.iter().map(|m| m.residue_um_per_v).sum::<f64>(),
            feedthrough_um_per_v: feedthrough,
            modes,
            delay_s,
            fit_rms_db: 0.0,
            measured: FrequencyPoints::default(),
        }
    }

    /// |inverse × sampled plant × advance / DC − 1| at `f`.
    fn mismatch(p: &AxisPlant, inv: &DynamicInverse, dt: f64, f: f64) -> f64 {
        let (re, im) = crate::control::tuning::sampled_plant(p, f, dt);
        let g = Complex::new(re, im) / p.dc_gain_um_per_v;
        let lead = Complex::new(0.0, 2.0 * PI * f * inv.advance_s()).exp();
        (g * inv.response(f) * lead - 1.0).norm()
    }

    #[test]
    fn the_inverse_undoes_the_stage_like_plant_through_its_modes() {
        // The shape of the shipped stage's measured X axis: a weak rotation mode below
        // the axis's own, feed-through and a 46 µs delay.
        let p = plant(
            &[(356.96, 0.012, 0.0174), (422.38, 0.015, 0.2723)],
            0.00326,
            46e-6,
        );
        let dt = 1e-4;
        let inv = DynamicInverse::new(&p, dt).unwrap();
        assert_eq!(inv.preview_ticks(), 0, "{:?}", inv.roots());
        // Within 1 % (magnitude and phase together) up to 300 Hz, through both modes and
        // the antiresonance between them (the zero-order hold's sinc is the rest).
        for f in [1.0, 36.0, 90.0, 180.0, 300.0, 356.96, 380.0, 422.38] {
            let e = mismatch(&p, &inv, dt, f);
            assert!(e < 0.01, "{f} Hz: |inverse·plant − 1| = {e:.4}");
        }
        assert!((inv.response(0.0).re - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_non_minimum_phase_plant_is_inverted_with_preview_and_zero_phase() {
        // A second mode of opposite sign puts a zero in the right half plane (with its
        // mirror image in the left: a real pair ±a).
        let p = plant(&[(300.0, 0.02, 1.0), (500.0, 0.02, -0.6)], 0.0, 0.0);
        let dt = 1e-4;
        let inv = DynamicInverse::new(&p, dt).unwrap();
        let unstable = inv
            .roots()
            .iter()
            .filter(|r| r.use_ == RootUse::ZeroPhase)
            .count();
        assert_eq!(unstable, 1, "{:?}", inv.roots());
        assert_eq!(inv.preview_ticks(), 1);
        // Zero phase error: inverse × plant is real (and near 1 well below the zeros).
        for f in [5.0, 36.0, 90.0, 150.0] {
            let (re, im) = crate::control::tuning::sampled_plant(&p, f, dt);
            let g = Complex::new(re, im) / p.dc_gain_um_per_v;
            let lead = Complex::new(0.0, 2.0 * PI * f * inv.advance_s()).exp();
            let prod = g * inv.response(f) * lead;
            // The hold's own phase (half a period) is in the advance; the sinc and the
            // matched-z approximation leave a little.
            assert!(
                prod.arg().abs() < 0.02,
                "{f} Hz: phase {:.4} rad",
                prod.arg()
            );
        }
        let prod = {
            let (re, im) = crate::control::tuning::sampled_plant(&p, 5.0, dt);
            Complex::new(re, im) / p.dc_gain_um_per_v * inv.response(5.0)
        };
        assert!((prod.norm() - 1.0).abs() < 0.01, "{}", prod.norm());
        // And it runs stably: a step in settles.
        let mut inv = inv;
        let mut out = 0.0;
        for _ in 0..20_000 {
            out = inv.step(&[1.0, 1.0]);
        }
        assert!((out - 1.0).abs() < 1e-9, "{out}");
    }

    #[test]
    fn reset_puts_it_in_the_steady_state() {
        let p = plant(&[(400.0, 0.01, 0.3)], 0.003, 40e-6);
        let mut inv = DynamicInverse::new(&p, 1e-4).unwrap();
        inv.reset_to(12.5);
        for _ in 0..5 {
            assert!((inv.step(&[12.5]) - 12.5).abs() < 1e-9);
        }
    }
}
