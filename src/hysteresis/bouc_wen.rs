//! The Bouc–Wen hysteresis model (SPEC §3, Eqs. 11–12).
//!
//! Continuous form:
//!
//! ```text
//! x(t) = k u(t) + h(t) + x0
//! ḣ(t) = α u̇ − β |u̇| |h|^(n−1) h − γ u̇ |h|^n
//! ```
//!
//! The model is rate independent (time only enters through u̇), so it is discretised in
//! input increments rather than in time. With `Δu_i = u_i − u_{i−1}` the workbench uses
//! the explicit update
//!
//! ```text
//! h_i = h_{i−1} + α Δu_i − β |Δu_i| |h_{i−1}|^(n−1) h_{i−1} − γ Δu_i |h_{i−1}|^n
//! x_i = k u_i + h_i + x0
//! ```
//!
//! which is the "discrete Bouc–Wen" every part of the workbench (the simulated PZT,
//! the fitter's cost, feedforward, synthetic sweeps) shares, so that a model fitted on
//! one is exact on the others. Because `h_i` is piecewise linear in `Δu_i` for a fixed
//! `h_{i−1}`, the inverse can be solved exactly per sample (see [`BoucWenInverse`]).

use serde::{Deserialize, Serialize};

/// Parameters of the Bouc–Wen model, in the units of the stage output (µm) and the PZT
/// drive voltage (V).
///
/// For n = 1 the hysteretic part saturates on a long monotone ramp at
/// `alpha_um_per_v / (beta_per_v + gamma_per_v)` µm.
///
/// ```
/// use piezo_workbench::hysteresis::BoucWenParams;
///
/// let p = BoucWenParams::REFERENCE; // k 0.36, α 0.06, β 0.008, γ 0.004
/// assert!((p.h_saturation_um() - 5.0).abs() < 1e-12);
/// // A 0 → 130 V ramp, simulated in one allocation-free pass:
/// let u: Vec<f64> = (0..=1300).map(|i| i as f64 * 0.1).collect();
/// let mut x = vec![0.0; u.len()];
/// let h_end = p.simulate_into(&u, 0.0, &mut x);
/// // The continuous model's h = α/(β+γ) (1 − e^{−(β+γ)u}); 0.1 V steps are close to it.
/// assert!((h_end - 5.0 * (1.0 - (-0.012f64 * 130.0).exp())).abs() < 0.01);
/// assert!((x[1300] - (0.36 * 130.0 + h_end)).abs() < 1e-9);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoucWenParams {
    /// k: linear displacement per volt, µm/V.
    pub k_um_per_v: f64,
    /// α: hysteresis amplitude gain, µm/V.
    pub alpha_um_per_v: f64,
    /// β: loop-shape coefficient, 1/V (for n = 1; in general 1/(V·µm^(n−1))).
    pub beta_per_v: f64,
    /// γ: loop-shape coefficient, 1/V (for n = 1; in general 1/(V·µm^(n−1))).
    pub gamma_per_v: f64,
    /// n: smoothness exponent (usually 1), dimensionless, ≥ 1.
    pub n: f64,
    /// x0: displacement offset, µm.
    pub x0_um: f64,
}

impl BoucWenParams {
    /// The parameter set of the benchmark's reference sweep (issue 9):
    /// k = 0.36, α = 0.06, β = 0.008, γ = 0.004, n = 1, x0 = 0.
    pub const REFERENCE: Self = Self {
        k_um_per_v: 0.36,
        alpha_um_per_v: 0.06,
        beta_per_v: 0.008,
        gamma_per_v: 0.004,
        n: 1.0,
        x0_um: 0.0,
    };

    /// The saturation level of the hysteretic part on a long increasing ramp, µm
    /// (exact for n = 1: `α / (β + γ)`; `(α / (β + γ))^(1/n)` in general).
    pub fn h_saturation_um(&self) -> f64 {
        let s = self.beta_per_v + self.gamma_per_v;
        if s <= 0.0 {
            return f64::INFINITY;
        }
        (self.alpha_um_per_v / s).powf(1.0 / self.n)
    }

    /// Whether every parameter is finite and the model is well posed (k > 0, n ≥ 1).
    pub fn is_valid(&self) -> bool {
        [
            self.k_um_per_v,
            self.alpha_um_per_v,
            self.beta_per_v,
            self.gamma_per_v,
            self.n,
            self.x0_um,
        ]
        .iter()
        .all(|v| v.is_finite())
            && self.k_um_per_v > 0.0
            && self.n >= 1.0
    }

    /// One discrete update of the hysteretic state: `h_{i−1}` and `Δu_i` → `h_i`.
    #[inline(always)]
    pub fn h_next(&self, h: f64, du_v: f64) -> f64 {
        if self.n == 1.0 {
            self.h_next_n1(h, du_v)
        } else {
            let ah = h.abs();
            let ahn1 = ah.powf(self.n - 1.0);
            h + self.alpha_um_per_v * du_v
                - self.beta_per_v * du_v.abs() * ahn1 * h
                - self.gamma_per_v * du_v * ahn1 * ah
        }
    }

    /// [`Self::h_next`] for n = 1 (the exponent is not read).
    #[inline(always)]
    pub fn h_next_n1(&self, h: f64, du_v: f64) -> f64 {
        h + self.alpha_um_per_v * du_v
            - self.beta_per_v * du_v.abs() * h
            - self.gamma_per_v * du_v * h.abs()
    }

    /// Slope `dh_i/dΔu_i` for an increment of the given sign, at state `h_{i−1}`.
    ///
    /// `h_i = h_{i−1} + Δu · slope(sign(Δu))`: the update is linear on each side of 0.
    #[inline]
    fn h_slope(&self, h: f64, rising: bool) -> f64 {
        let ah = h.abs();
        let ahn1 = if self.n == 1.0 {
            1.0
        } else {
            ah.powf(self.n - 1.0)
        };
        let beta_term = self.beta_per_v * ahn1 * h;
        let gamma_term = self.gamma_per_v * ahn1 * ah;
        if rising {
            self.alpha_um_per_v - beta_term - gamma_term
        } else {
            self.alpha_um_per_v + beta_term - gamma_term
        }
    }

    /// Runs the discrete model over a whole input record, writing `x` into `out_um`.
    ///
    /// Starts from hysteretic state `h0_um` with the first sample as the previous input
    /// (so `Δu_0 = 0`). Allocation free: this is the identification cost's inner loop.
    /// Returns the final hysteretic state. `out_um` must be as long as `u_v`; extra
    /// output elements are left untouched.
    pub fn simulate_into(&self, u_v: &[f64], h0_um: f64, out_um: &mut [f64]) -> f64 {
        let Some(&first) = u_v.first() else {
            return h0_um;
        };
        let mut h = h0_um;
        let mut u_prev = first;
        let p = *self;
        if p.n == 1.0 {
            // n = 1 is the common case: a copy of the parameters with n known lets the
            // compiler drop the powf path from the loop.
            let p1 = BoucWenParams { n: 1.0, ..p };
            for (x, &u) in out_um.iter_mut().zip(u_v) {
                h = p1.h_next_n1(h, u - u_prev);
                *x = p1.k_um_per_v * u + h + p1.x0_um;
                u_prev = u;
            }
        } else {
            for (x, &u) in out_um.iter_mut().zip(u_v) {
                h = p.h_next(h, u - u_prev);
                *x = p.k_um_per_v * u + h + p.x0_um;
                u_prev = u;
            }
        }
        h
    }

    /// Root-mean-square difference between the model's output for `u_v` (from h = 0)
    /// and `x_um`, without storing the model output: SPEC §4's objective J.
    pub fn rmse_um(&self, u_v: &[f64], x_um: &[f64]) -> f64 {
        let n = u_v.len().min(x_um.len());
        if n == 0 {
            return f64::NAN;
        }
        let mut h = 0.0;
        let mut u_prev = u_v[0];
        let mut sum_sq = 0.0;
        for (&u, &x) in u_v[..n].iter().zip(&x_um[..n]) {
            h = self.h_next(h, u - u_prev);
            let e = self.k_um_per_v * u + h + self.x0_um - x;
            sum_sq += e * e;
            u_prev = u;
        }
        (sum_sq / n as f64).sqrt()
    }
}

/// The stateful forward model: one voltage sample in, one displacement out.
#[derive(Debug, Clone)]
pub struct BoucWen {
    params: BoucWenParams,
    h_um: f64,
    u_prev_v: Option<f64>,
}

impl BoucWen {
    /// A model at rest: h = 0, no previous input (the first sample has Δu = 0).
    pub fn new(params: BoucWenParams) -> Self {
        Self {
            params,
            h_um: 0.0,
            u_prev_v: None,
        }
    }

    /// The parameters in use.
    pub fn params(&self) -> &BoucWenParams {
        &self.params
    }

    /// The hysteretic state h, µm.
    pub fn h_um(&self) -> f64 {
        self.h_um
    }

    /// Advances by one input sample and returns the displacement x, µm.
    #[inline]
    pub fn step(&mut self, u_v: f64) -> f64 {
        let du = u_v - self.u_prev_v.unwrap_or(u_v);
        self.h_um = self.params.h_next(self.h_um, du);
        self.u_prev_v = Some(u_v);
        self.params.k_um_per_v * u_v + self.h_um + self.params.x0_um
    }

    /// Forgets the history: h = 0 and no previous input.
    pub fn reset(&mut self) {
        self.h_um = 0.0;
        self.u_prev_v = None;
    }
}

/// Why the inverse could not produce a voltage.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum InverseError {
    /// The model is locally non-monotone (k + dh/du ≤ 0), so no voltage reaches the
    /// wanted displacement along the requested direction.
    #[error("the Bouc–Wen model is not invertible here: k + dh/du = {slope} µm/V ≤ 0")]
    NotMonotone {
        /// The offending local slope, µm/V.
        slope: f64,
    },
    /// A non-finite displacement was requested.
    #[error("the requested displacement {x_ref_um} µm is not a finite number")]
    NonFinite {
        /// The offending reference, µm.
        x_ref_um: f64,
    },
}

/// The exact inverse of the discrete model, for feedforward (SPEC §3).
///
/// ```
/// use piezo_workbench::hysteresis::{BoucWen, BoucWenInverse, BoucWenParams};
///
/// let p = BoucWenParams::REFERENCE;
/// let (mut inverse, mut forward) = (BoucWenInverse::new(p), BoucWen::new(p));
/// for i in 0..1000 {
///     let x_ref_um = 24.0 * (1.0 - (i as f64 * 0.01).cos());
///     let u_v = inverse.step(x_ref_um).unwrap();
///     assert!((forward.step(u_v) - x_ref_um).abs() < 1e-9);
/// }
/// ```
///
/// It carries the same state ĥ as a forward model driven by the voltages it commands.
/// For each wanted `x_ref` it solves `k u_i + h_i(u_i) + x0 = x_ref` exactly: since
/// `h_i = ĥ + Δu · s±(ĥ)` is linear in `Δu` on each side of zero, `Δu = r / (k + s±)`
/// with `r = x_ref − x0 − k u_{i−1} − ĥ`, taking the side that matches the sign of r.
/// Feeding the commanded voltages to [`BoucWen`] with the same parameters returns
/// `x_ref` to rounding error.
#[derive(Debug, Clone)]
pub struct BoucWenInverse {
    params: BoucWenParams,
    h_um: f64,
    u_prev_v: Option<f64>,
}

impl BoucWenInverse {
    /// An inverse at rest (ĥ = 0, no previous command).
    pub fn new(params: BoucWenParams) -> Self {
        Self {
            params,
            h_um: 0.0,
            u_prev_v: None,
        }
    }

    /// The parameters in use.
    pub fn params(&self) -> &BoucWenParams {
        &self.params
    }

    /// The model state ĥ, µm.
    pub fn h_um(&self) -> f64 {
        self.h_um
    }

    /// Returns the voltage that makes the model reach `x_ref_um` at this sample and
    /// advances ĥ with it.
    ///
    /// The first call has no previous voltage: it uses the static inverse
    /// `(x_ref − x0 − ĥ)/k`, which is also exact since Δu = 0 there.
    pub fn step(&mut self, x_ref_um: f64) -> Result<f64, InverseError> {
        self.step_within(x_ref_um, f64::NEG_INFINITY, f64::INFINITY)
    }

    /// Like [`Self::step`], but the voltage is limited to `[u_min_v, u_max_v]` (the
    /// amplifier's range) and ĥ advances with the limited voltage, so the model state
    /// follows what the actuator really received.
    pub fn step_within(
        &mut self,
        x_ref_um: f64,
        u_min_v: f64,
        u_max_v: f64,
    ) -> Result<f64, InverseError> {
        if !x_ref_um.is_finite() {
            return Err(InverseError::NonFinite { x_ref_um });
        }
        let p = self.params;
        let Some(u_prev) = self.u_prev_v else {
            let u = ((x_ref_um - p.x0_um - self.h_um) / p.k_um_per_v).clamp(u_min_v, u_max_v);
            self.u_prev_v = Some(u);
            return Ok(u);
        };
        let r = x_ref_um - p.x0_um - p.k_um_per_v * u_prev - self.h_um;
        let du = if r == 0.0 {
            0.0
        } else {
            let slope = p.k_um_per_v + p.h_slope(self.h_um, r > 0.0);
            if slope <= 0.0 || !slope.is_finite() {
                return Err(InverseError::NotMonotone { slope });
            }
            r / slope
        };
        let u = (u_prev + du).clamp(u_min_v, u_max_v);
        self.h_um = p.h_next(self.h_um, u - u_prev);
        self.u_prev_v = Some(u);
        Ok(u)
    }

    /// Forgets the history.
    pub fn reset(&mut self) {
        self.h_um = 0.0;
        self.u_prev_v = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batch_and_stepper_agree_bit_for_bit() {
        let p = BoucWenParams::REFERENCE;
        let u: Vec<f64> = (0..2000)
            .map(|i| 65.0 * (1.0 - (i as f64 * 0.01).cos()))
            .collect();
        let mut batch = vec![0.0; u.len()];
        p.simulate_into(&u, 0.0, &mut batch);
        let mut bw = BoucWen::new(p);
        for (i, &ui) in u.iter().enumerate() {
            assert_eq!(bw.step(ui).to_bits(), batch[i].to_bits(), "sample {i}");
        }
    }
}
