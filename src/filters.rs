//! Small discrete-time filters shared by the simulated plant and, later, the controller.
//!
//! All filters here run at a fixed sample period chosen at construction and keep their
//! own state; none allocates. Coefficients come from exact (zero-order-hold) or
//! pre-warped bilinear discretisation, so a resonance sits at exactly the configured
//! frequency whatever the sample rate.

use std::f64::consts::PI;

use serde::Serialize;

use crate::lanes::{F2, Lanes};

/// Values this small are set to zero by the filters' `flush`. A filter decaying toward
/// a zero input would otherwise reach subnormal numbers, which cost about a hundred
/// cycles per operation on x86: a stage resting at 0 V ran three times slower before
/// the simulated stage flushed its filters every few dozen samples.
#[inline(always)]
pub fn flush_tiny(v: f64) -> f64 {
    if v.abs() < 1e-200 { 0.0 } else { v }
}

/// A first-order low-pass `H(s) = 1 / (1 + s/ωc)`, discretised exactly for a
/// piecewise-constant input (zero-order hold): `y ← y + a (x − y)`, `a = 1 − e^(−ωc T)`.
#[derive(Debug, Clone, Copy)]
pub struct FirstOrderLowPass {
    a: f64,
    y: f64,
}

impl FirstOrderLowPass {
    /// A filter with corner `corner_hz` at sample period `dt_s`, initialised at `y0`.
    pub fn new(corner_hz: f64, dt_s: f64, y0: f64) -> Self {
        let a = 1.0 - (-2.0 * PI * corner_hz * dt_s).exp();
        Self { a, y: y0 }
    }

    /// A filter with time constant `tau_s` instead of a corner frequency.
    pub fn with_time_constant(tau_s: f64, dt_s: f64, y0: f64) -> Self {
        let a = 1.0 - (-dt_s / tau_s).exp();
        Self { a, y: y0 }
    }

    /// Advances one sample and returns the output.
    #[inline(always)]
    pub fn step(&mut self, x: f64) -> f64 {
        self.y += self.a * (x - self.y);
        self.y
    }

    /// The current output.
    pub fn value(&self) -> f64 {
        self.y
    }

    /// The update's coefficient `a` in `y ← y + a (x − y)`.
    pub fn coefficient(&self) -> f64 {
        self.a
    }

    /// Sets vanishingly small state to zero (see [`flush_tiny`]).
    pub fn flush(&mut self) {
        self.y = flush_tiny(self.y);
    }

    /// Sets the state (and so the output) to `y`.
    pub fn reset_to(&mut self, y: f64) {
        self.y = y;
    }
}

/// One second-order section run over two signals in the two lanes of an [`F2`]
/// ([`Biquad::lanes`]): [`Biquad::step`]'s arithmetic, so each lane gives the bits the
/// section gives alone (issue 18: the safety detector's band filters, two per band).
#[derive(Debug, Clone, Copy)]
pub(crate) struct BiquadLanes {
    b0: F2,
    b1: F2,
    b2: F2,
    a1: F2,
    a2: F2,
    x1: F2,
    x2: F2,
    y1: F2,
    y2: F2,
}

impl BiquadLanes {
    /// Advances both lanes one sample and returns their outputs.
    #[inline(always)]
    pub(crate) fn step(&mut self, x: F2) -> F2 {
        let b = [self.b0, self.b1, self.b2, self.a1, self.a2];
        direct_form_1(
            b,
            [&mut self.x1, &mut self.x2, &mut self.y1, &mut self.y2],
            x,
        )
    }
}

/// One step of a section in direct form I, `b = [b0, b1, b2, a1, a2]` and `state =
/// [x₋₁, x₋₂, y₋₁, y₋₂]`, in one lane or two.
#[inline(always)]
fn direct_form_1<L: Lanes>(b: [L; 5], state: [&mut L; 4], x: L) -> L {
    let [x1, x2, y1, y2] = state;
    let y = b[0] * x + b[1] * *x1 + b[2] * *x2 - b[3] * *y1 - b[4] * *y2;
    *x2 = *x1;
    *x1 = x;
    *y2 = *y1;
    *y1 = y;
    y
}

/// A second-order section in direct form I:
/// `y = b0 x + b1 x₋₁ + b2 x₋₂ − a1 y₋₁ − a2 y₋₂`.
#[derive(Debug, Clone, Copy)]
pub struct Biquad {
    b0: f64,
    b1: f64,
    b2: f64,
    a1: f64,
    a2: f64,
    x1: f64,
    x2: f64,
    y1: f64,
    y2: f64,
}

impl Biquad {
    /// A unit-DC-gain resonant low-pass `ωn² / (s² + 2ζωn s + ωn²)` (one mechanical
    /// mode), by the bilinear transform pre-warped at ωn so the resonance is exact.
    pub fn resonant_low_pass(freq_hz: f64, damping_ratio: f64, dt_s: f64) -> Self {
        let wn = 2.0 * PI * freq_hz;
        let k = wn / (wn * dt_s / 2.0).tan();
        let k2 = k * k;
        let wn2 = wn * wn;
        let a0 = k2 + 2.0 * damping_ratio * wn * k + wn2;
        Self {
            b0: wn2 / a0,
            b1: 2.0 * wn2 / a0,
            b2: wn2 / a0,
            a1: (2.0 * wn2 - 2.0 * k2) / a0,
            a2: (k2 - 2.0 * damping_ratio * wn * k + wn2) / a0,
            x1: 0.0,
            x2: 0.0,
            y1: 0.0,
            y2: 0.0,
        }
    }

    /// A notch `(s² + ωn²) / (s² + 2ζωn s + ωn²)` at `freq_hz` whose width is set by
    /// `damping_ratio`, pre-warped bilinear; unit gain at DC and at Nyquist.
    pub fn notch(freq_hz: f64, damping_ratio: f64, dt_s: f64) -> Self {
        let wn = 2.0 * PI * freq_hz;
        let k = wn / (wn * dt_s / 2.0).tan();
        let k2 = k * k;
        let wn2 = wn * wn;
        let a0 = k2 + 2.0 * damping_ratio * wn * k + wn2;
        Self {
            b0: (k2 + wn2) / a0,
            b1: (2.0 * wn2 - 2.0 * k2) / a0,
            b2: (k2 + wn2) / a0,
            a1: (2.0 * wn2 - 2.0 * k2) / a0,
            a2: (k2 - 2.0 * damping_ratio * wn * k + wn2) / a0,
            x1: 0.0,
            x2: 0.0,
            y1: 0.0,
            y2: 0.0,
        }
    }

    /// A section from its coefficients `[b0, b1, b2, a1, a2]` (a0 = 1), at rest.
    pub fn from_coefficients(c: [f64; 5]) -> Self {
        let [b0, b1, b2, a1, a2] = c;
        Self {
            b0,
            b1,
            b2,
            a1,
            a2,
            x1: 0.0,
            x2: 0.0,
            y1: 0.0,
            y2: 0.0,
        }
    }

    /// Advances one sample and returns the output.
    #[inline(always)]
    pub fn step(&mut self, x: f64) -> f64 {
        let b = [self.b0, self.b1, self.b2, self.a1, self.a2];
        direct_form_1(
            b,
            [&mut self.x1, &mut self.x2, &mut self.y1, &mut self.y2],
            x,
        )
    }

    /// Two copies of this section (its state as it is), one per lane of an [`F2`]: for
    /// two signals through the same filter at once.
    pub(crate) fn lanes(&self) -> BiquadLanes {
        let both = F2::splat;
        BiquadLanes {
            b0: both(self.b0),
            b1: both(self.b1),
            b2: both(self.b2),
            a1: both(self.a1),
            a2: both(self.a2),
            x1: both(self.x1),
            x2: both(self.x2),
            y1: both(self.y1),
            y2: both(self.y2),
        }
    }

    /// Sets vanishingly small state to zero (see [`flush_tiny`]); call it every few
    /// dozen samples where the input may rest at exactly zero.
    pub fn flush(&mut self) {
        for v in [&mut self.x1, &mut self.x2, &mut self.y1, &mut self.y2] {
            *v = flush_tiny(*v);
        }
    }

    /// Puts the filter in the steady state of a constant input `x` (output = DC gain · x).
    pub fn reset_to(&mut self, x: f64) {
        let dc = (self.b0 + self.b1 + self.b2) / (1.0 + self.a1 + self.a2);
        self.x1 = x;
        self.x2 = x;
        self.y1 = dc * x;
        self.y2 = dc * x;
    }

    /// The coefficients `[b0, b1, b2, a1, a2]` (a0 = 1).
    pub fn coefficients(&self) -> [f64; 5] {
        [self.b0, self.b1, self.b2, self.a1, self.a2]
    }

    /// The state: the last two inputs and outputs, `[x₋₁, x₋₂, y₋₁, y₋₂]`.
    pub fn state(&self) -> [f64; 4] {
        [self.x1, self.x2, self.y1, self.y2]
    }

    /// The complex gain at `freq_hz` for sample period `dt_s`, as (magnitude, phase rad).
    pub fn response(&self, freq_hz: f64, dt_s: f64) -> (f64, f64) {
        let w = 2.0 * PI * freq_hz * dt_s;
        // z⁻¹ = e^{−jw}
        let (c1, s1) = (w.cos(), -w.sin());
        let (c2, s2) = ((2.0 * w).cos(), -(2.0 * w).sin());
        let num_re = self.b0 + self.b1 * c1 + self.b2 * c2;
        let num_im = self.b1 * s1 + self.b2 * s2;
        let den_re = 1.0 + self.a1 * c1 + self.a2 * c2;
        let den_im = self.a1 * s1 + self.a2 * s2;
        let mag = (num_re.hypot(num_im)) / den_re.hypot(den_im);
        let phase = num_im.atan2(num_re) - den_im.atan2(den_re);
        (mag, phase)
    }
}

/// One second-order section.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Section {
    /// Numerator b0, b1, b2.
    pub b: [f64; 3],
    /// Denominator 1, a1, a2.
    pub a: [f64; 3],
}

impl Section {
    /// The section of a biquad.
    pub fn of(b: &Biquad) -> Self {
        let [b0, b1, b2, a1, a2] = b.coefficients();
        Self {
            b: [b0, b1, b2],
            a: [1.0, a1, a2],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resonant_low_pass_has_unit_dc_gain_and_peaks_at_its_frequency() {
        let dt = 1.0 / 50_000.0;
        let f = Biquad::resonant_low_pass(422.37, 0.015, dt);
        let (dc, _) = f.response(1e-3, dt);
        assert!((dc - 1.0).abs() < 1e-9, "dc gain {dc}");
        let (peak, phase) = f.response(422.37, dt);
        // |H(jωn)| = 1/(2ζ) for the continuous prototype; pre-warping keeps it there.
        assert!(
            (peak - 1.0 / 0.03).abs() / (1.0 / 0.03) < 1e-3,
            "peak {peak}"
        );
        assert!((phase + PI / 2.0).abs() < 1e-6, "phase {phase}");
    }

    #[test]
    fn notch_removes_its_frequency_and_passes_dc() {
        let dt = 1.0e-4;
        let f = Biquad::notch(357.0, 0.3, dt);
        assert!(f.response(357.0, dt).0 < 1e-9);
        assert!((f.response(0.01, dt).0 - 1.0).abs() < 1e-6);
    }

    #[test]
    fn first_order_low_pass_settles_to_its_input() {
        let mut f = FirstOrderLowPass::new(1000.0, 1e-5, 0.0);
        for _ in 0..10_000 {
            f.step(2.0);
        }
        assert!((f.value() - 2.0).abs() < 1e-12);
    }
}
