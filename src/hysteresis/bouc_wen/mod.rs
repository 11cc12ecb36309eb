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
//! input increments rather than in time: a sample moves u by `Δu_i = u_i − u_{i−1}`, along
//! a straight line, and the update says where h ends up.
//!
//! ## Two discretisations
//!
//! - [`Discretisation::Exact`] (the default everywhere): for n = 1 the ODE in u is linear
//!   on each side of h = 0, so a step has a closed-form solution. Writing `v = |Δu|`,
//!   `s = sign Δu`, `a = s α` and `c± = β ± s γ` (the sign of h picks the side),
//!   `dh/dv = a − c± h` gives `h(v) = h₀ + (a − c h₀) (1 − e^{−c v}) / c`; when the path
//!   reaches h = 0 inside the step it continues from 0 on the other side with the other
//!   c (it can cross at most once). The result does not depend on how a record is
//!   sampled: a 1 kHz and a 50 kHz record of the same excitation give the same loop, so a
//!   fit at one rate holds at another.
//! - [`Discretisation::Paper`]: SPEC §3 taken literally as an explicit step,
//!   `h_i = h_{i−1} + α Δu − β |Δu| h_{i−1} − γ Δu |h_{i−1}|`, kept for comparison with the
//!   paper's numbers. Its loop shrinks as the step grows (first-order error in c·|Δu|).
//!
//! For n ≠ 1 both use the explicit step (there is no closed form).
//!
//! ## Loop direction and the conditioned state
//!
//! With α, β, γ > 0 the loop runs clockwise in the u–x plane; a voltage-driven stack
//! lags and runs counter-clockwise, which is the same model with α < 0 and γ < 0 (SPEC
//! §3, "Direction"). Everything here accepts both signs. A rig is cycled before use and
//! its sensor zeroed at rest; [`BoucWenParams::conditioned_h_um`] gives the state after
//! that conditioning, and models of the rig start from it.
//!
//! Because the step is a monotone function of Δu for a fixed `h_{i−1}`, the inverse is
//! solved per sample (see [`BoucWenInverse`]).

use serde::{Deserialize, Serialize};
mod inverse;
pub mod sensitivity;
pub use inverse::{BoucWenInverse, InverseError};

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
/// // The continuous model's h = α/(β+γ) (1 − e^{−(β+γ)u}); the exact step gives it to
/// // rounding, whatever the step size.
/// assert!((h_end - 5.0 * (1.0 - (-0.012f64 * 130.0).exp())).abs() < 1e-12);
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

    /// One update of the hysteretic state, `h_{i−1}` and `Δu_i` → `h_i`, in the default
    /// [`Discretisation::Exact`] form.
    #[inline(always)]
    pub fn h_next(&self, h: f64, du_v: f64) -> f64 {
        if self.n == 1.0 {
            self.h_next_n1(h, du_v)
        } else {
            self.h_next_explicit(h, du_v)
        }
    }

    /// One update in the chosen discretisation.
    #[inline(always)]
    pub fn h_next_in(&self, form: Discretisation, h: f64, du_v: f64) -> f64 {
        match form {
            Discretisation::Exact => self.h_next(h, du_v),
            Discretisation::Paper => self.h_next_explicit(h, du_v),
        }
    }

    /// SPEC §3's explicit step, any n.
    #[inline(always)]
    pub fn h_next_explicit(&self, h: f64, du_v: f64) -> f64 {
        if self.n == 1.0 {
            return h + self.alpha_um_per_v * du_v
                - self.beta_per_v * du_v.abs() * h
                - self.gamma_per_v * du_v * h.abs();
        }
        let ah = h.abs();
        let ahn1 = ah.powf(self.n - 1.0);
        h + self.alpha_um_per_v * du_v
            - self.beta_per_v * du_v.abs() * ahn1 * h
            - self.gamma_per_v * du_v * ahn1 * ah
    }

    /// [`Self::h_next`] for n = 1 (the exponent is not read): the exact step.
    #[inline(always)]
    pub fn h_next_n1(&self, h: f64, du_v: f64) -> f64 {
        exact_step_n1(
            self.alpha_um_per_v,
            self.beta_per_v,
            self.gamma_per_v,
            h,
            du_v,
        )
    }

    /// The model's displacement at rest at `u_lo_v` after conditioning over
    /// `[u_lo_v, u_hi_v]`, µm: what a rig's sensor reads (≈ 0 after zeroing) when the model
    /// fits it.
    pub fn rest_um(&self, u_lo_v: f64, u_hi_v: f64) -> f64 {
        self.k_um_per_v * u_lo_v + self.conditioned_h_um(u_lo_v, u_hi_v, u_lo_v) + self.x0_um
    }

    /// The same model with x0 moved so that it reads 0 at rest at `u_lo_v` after
    /// conditioning over `[u_lo_v, u_hi_v]`: the convention of a rig whose sensor is
    /// zeroed there. Feedforward inverts this form, so a reference of 0 µm means the
    /// rest position whatever offset the fit left.
    pub fn zeroed_at_rest(&self, u_lo_v: f64, u_hi_v: f64) -> Self {
        Self {
            x0_um: self.x0_um - self.rest_um(u_lo_v, u_hi_v),
            ..*self
        }
    }

    /// The hysteretic state of a conditioned actuator: cycled between `u_lo_v` and
    /// `u_hi_v` until the loop closes, then brought down from `u_hi_v` to `u_at_v` and
    /// left there. A rig is conditioned like this before use (SPEC §3); models of it
    /// start here. Exact for n = 1 (each ramp is one exact step); for n ≠ 1 the ramps
    /// are taken in 1000 explicit steps.
    pub fn conditioned_h_um(&self, u_lo_v: f64, u_hi_v: f64, u_at_v: f64) -> f64 {
        let span = u_hi_v - u_lo_v;
        if !(span.is_finite() && span > 0.0) {
            return 0.0;
        }
        let ramp = |h: f64, du: f64| {
            if self.n == 1.0 {
                self.h_next_n1(h, du)
            } else {
                (0..1000).fold(h, |h, _| self.h_next_explicit(h, du / 1000.0))
            }
        };
        let mut h = 0.0;
        for _ in 0..CONDITIONING_CYCLES {
            h = ramp(h, span);
            h = ramp(h, -span);
        }
        h = ramp(h, span);
        let down = u_at_v.clamp(u_lo_v, u_hi_v) - u_hi_v;
        if down < 0.0 { ramp(h, down) } else { h }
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
            let m = u_v.len().min(out_um.len());
            let out = &mut out_um[..m];
            return p.for_each_state_n1(&u_v[..m], h0_um, |i, u, h| {
                out[i] = p.k_um_per_v * u + h + p.x0_um;
            });
        }
        for (x, &u) in out_um.iter_mut().zip(u_v) {
            h = p.h_next(h, u - u_prev);
            *x = p.k_um_per_v * u + h + p.x0_um;
            u_prev = u;
        }
        h
    }

    /// Runs the exact n = 1 recurrence over `u_v` from state `h0_um` (the first sample has
    /// Δu = 0), calling `visit(i, u_i, h_i)` for each sample; returns the last state. The
    /// exponent is not read. Bit for bit the states of [`Self::h_next_n1`] step by step.
    ///
    /// It is arranged for speed: within a run of samples that move u one way on one side
    /// of h = 0, `a` and `c` are fixed, so the relaxation `R(c, v)` of each sample does not
    /// wait for h and only one multiply-add of [`side_step`] sits on the h → h chain; a sample that
    /// reaches or crosses 0, or turns, takes the general step. (The straightforward loop
    /// re-derives the side and c from h at every sample and ran at about 6 ns a sample
    /// here, against about 3.7 for this one.)
    #[inline]
    pub fn for_each_state_n1(
        &self,
        u_v: &[f64],
        h0_um: f64,
        mut visit: impl FnMut(usize, f64, f64),
    ) -> f64 {
        let (alpha, beta, gamma) = (self.alpha_um_per_v, self.beta_per_v, self.gamma_per_v);
        let mut h = h0_um;
        let n = u_v.len();
        let Some(&first) = u_v.first() else {
            return h;
        };
        let mut u_prev = first;
        let mut i = 0;
        while i < n {
            let du = u_v[i] - u_prev;
            if du == 0.0 {
                visit(i, u_v[i], h);
                i += 1;
                continue;
            }
            let s = if du > 0.0 { 1.0 } else { -1.0 };
            let a = s * alpha;
            let pos = h > 0.0 || (h == 0.0 && a >= 0.0);
            let c = if pos {
                beta + s * gamma
            } else {
                beta - s * gamma
            };
            while i < n {
                let u = u_v[i];
                let du = u - u_prev;
                let onward = du * s > 0.0; // false for a turn, a pause or NaN
                if !onward {
                    break;
                }
                // exact_step_n1's arithmetic on this side: h (1 − c R) + a R, R = R(c, |du|).
                let h1 = side_step(h, a, c, relax(c, du * s));
                u_prev = u;
                // (An infinite h1 on the same side is what exact_step_n1 returns too.)
                let same_side = h * h1 > 0.0;
                if !same_side {
                    h = exact_step_n1(alpha, beta, gamma, h, du);
                    visit(i, u, h);
                    i += 1;
                    break;
                }
                h = h1;
                visit(i, u, h);
                i += 1;
            }
        }
        h
    }

    /// Root-mean-square difference between the model's output for `u_v` (from state
    /// `h0_um`) and `x_um`, without storing the model output: SPEC §4's objective J.
    pub fn rmse_um(&self, u_v: &[f64], h0_um: f64, x_um: &[f64]) -> f64 {
        let n = u_v.len().min(x_um.len());
        if n == 0 {
            return f64::NAN;
        }
        let mut h = h0_um;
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

/// Full cycles [`BoucWenParams::conditioned_h_um`] runs: the memory of the virgin state
/// decays by `e^{−c·span}` per ramp, so eight cycles close the loop to rounding for any
/// loop that is visibly saturating.
pub const CONDITIONING_CYCLES: usize = 8;

/// How the model's ODE is stepped over one input increment (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Discretisation {
    /// The closed-form solution over each increment (n = 1): independent of the rate.
    #[default]
    Exact,
    /// SPEC §3's explicit step, as the paper writes it.
    Paper,
}

crate::choice::named_choice!(
    Discretisation,
    "discretisation",
    &[Discretisation::Exact, Discretisation::Paper]
);

impl Discretisation {
    /// The name used on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Discretisation::Exact => "exact",
            Discretisation::Paper => "paper",
        }
    }
}

/// Where [`relax`] takes its series: `|c v|` below this (error below 5e-12 relative).
pub const RELAX_SERIES_LIMIT: f64 = 0.02;

/// The powers of one step's `v = |Δu|` that [`relax`]'s series needs:
/// `[v, v²/2, v³/6, v⁴/24, v⁵/120]`. They depend on the input alone, so a pass that
/// steps many parameter sets over one record computes them once a sample.
#[inline(always)]
pub fn relax_powers(v: f64) -> [f64; 5] {
    let v2 = v * v;
    let v3 = v2 * v;
    [
        v,
        0.5 * v2,
        v3 * (1.0 / 6.0),
        v2 * v2 * (1.0 / 24.0),
        v3 * v2 * (1.0 / 120.0),
    ]
}

/// [`relax`]'s series on precomputed [`relax_powers`]:
/// `v − c v²/2 + c² v³/6 − c³ v⁴/24 + c⁴ v⁵/120`, in multiplications and subtractions
/// only (a division would sit on the h → h chain). Valid where
/// `|c v| <` [`RELAX_SERIES_LIMIT`]: the next term is below x⁵/720 < 5e-12 relative.
#[inline(always)]
pub fn relax_series(c: f64, p: &[f64; 5]) -> f64 {
    p[0] - c * (p[1] - c * (p[2] - c * (p[3] - c * p[4])))
}

/// `(1 − e^{−c v}) / c` (→ v as c → 0), the relaxation of one exact step, without
/// cancellation: a fifth-order series where `|c v| <` [`RELAX_SERIES_LIMIT`], `expm1`
/// elsewhere.
///
/// The series is Horner's in `x = c v`, which costs the fewest operations for one
/// parameter set; [`relax_series`] is the same polynomial arranged for many parameter
/// sets over one record (it agrees to rounding).
#[inline(always)]
pub fn relax(c: f64, v: f64) -> f64 {
    const THIRD: f64 = 1.0 / 3.0;
    let x = c * v;
    if x.abs() < RELAX_SERIES_LIMIT {
        // In multiplications only (a division would sit on the h → h chain); to x⁴, so
        // the error is below x⁵/720 < 5e-12 relative.
        v * (1.0 - 0.5 * x * (1.0 - THIRD * x * (1.0 - 0.25 * x * (1.0 - 0.2 * x))))
    } else {
        -(-x).exp_m1() / c
    }
}

/// The exact step on the side of 0 where the path starts: `h + (a − c h) R`, written as
/// `h (1 − c R) + a R` (h e^{−cv} plus the relaxation toward a/c), so that of a run of
/// steps with fixed (a, c) only one multiply and one add sit on the h → h chain; the
/// factors `1 − c R` and `a R` do not wait for h.
#[inline(always)]
pub fn side_step(h: f64, a: f64, c: f64, r: f64) -> f64 {
    h * (1.0 - c * r) + a * r
}

/// The exact n = 1 Bouc–Wen step: the state after u moves by `du` from state `h0`.
///
/// On the side of h = 0 where the path runs, `dh/dv = a − c h` with `v = |du|`,
/// `a = sign(du) α` and `c = β + sign(du) sign(h) γ`; if the path reaches 0 within the
/// step it carries on from 0 on the other side (once at most: from h = 0 it moves
/// in the direction of a and cannot come back).
#[inline(always)]
pub fn exact_step_n1(alpha: f64, beta: f64, gamma: f64, h0: f64, du: f64) -> f64 {
    if du == 0.0 {
        return h0;
    }
    let (s, v) = if du > 0.0 { (1.0, du) } else { (-1.0, -du) };
    let a = s * alpha;
    let pos = h0 > 0.0 || (h0 == 0.0 && a >= 0.0);
    let sg = s * gamma;
    let c = if pos { beta + sg } else { beta - sg };
    let h1 = side_step(h0, a, c, relax(c, v));
    // Crossed h = 0 inside the step (from h0 = 0 the path cannot cross; NaN returns).
    if h0 * h1 >= 0.0 || !h1.is_finite() {
        return h1;
    }
    let v_star = crossing_v(c, -h0 / (a - c * h0), v);
    let w = (v - v_star).max(0.0);
    let c_other = if pos { beta - sg } else { beta + sg };
    a * relax(c_other, w)
}

/// Where a crossing step's path meets h = 0: the `v*` with `relax(c, v*) = q`, where
/// `q = −h0 / slope0` (`v`, the whole step, if none: cannot happen for a crossing path,
/// as relax(c, ·) < 1/c for c > 0, but safe).
#[inline(always)]
pub(super) fn crossing_v(c: f64, q: f64, v: f64) -> f64 {
    let cq = c * q;
    if cq.abs() < 1e-12 {
        q
    } else if cq < 1.0 {
        -(-cq).ln_1p() / c
    } else {
        v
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

    /// A model of a conditioned actuator resting at `u_at_v` (see
    /// [`BoucWenParams::conditioned_h_um`]), with that voltage as the previous input.
    pub fn conditioned(params: BoucWenParams, u_lo_v: f64, u_hi_v: f64, u_at_v: f64) -> Self {
        Self {
            params,
            h_um: params.conditioned_h_um(u_lo_v, u_hi_v, u_at_v),
            u_prev_v: Some(u_at_v),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A long ramp in one step equals the same ramp in ten thousand: the exact step does
    /// not depend on the step size; the paper's explicit step does.
    #[test]
    fn exact_step_is_independent_of_the_step_size() {
        for p in [
            BoucWenParams::REFERENCE,
            BoucWenParams {
                alpha_um_per_v: -0.15,
                gamma_per_v: -0.005,
                beta_per_v: 0.015,
                ..BoucWenParams::REFERENCE
            },
        ] {
            for (h0, du) in [(0.0, 130.0), (3.0, -130.0), (-2.0, 40.0), (4.0, -0.3)] {
                let one = p.h_next(h0, du);
                let many = (0..10_000).fold(h0, |h, _| p.h_next(h, du / 10_000.0));
                assert!(
                    (one - many).abs() < 1e-9,
                    "{p:?} h0 {h0} du {du}: {one} vs {many}"
                );
                let coarse = (0..10).fold(h0, |h, _| p.h_next_explicit(h, du / 10.0));
                assert!(
                    du.abs() < 40.0 || (coarse - one).abs() > 1e-4,
                    "the explicit step should differ"
                );
            }
        }
    }

    #[test]
    fn exact_step_matches_the_closed_form_on_a_ramp() {
        let p = BoucWenParams::REFERENCE;
        // From h = 0 rising: h = α/(β+γ) (1 − e^{−(β+γ)u}).
        let h = p.h_next(0.0, 50.0);
        assert!((h - 5.0 * (1.0 - (-0.012f64 * 50.0).exp())).abs() < 1e-13);
        // From h = 4 falling by 100 V: first towards 0 with c = β − γ... no: falling
        // with h > 0 gives c = β − γ = 0.004, a = −α; check against fine explicit steps.
        let fine = (0..2_000_000).fold(4.0, |h, _| p.h_next_explicit(h, -100.0 / 2e6));
        assert!((p.h_next(4.0, -100.0) - fine).abs() < 1e-5);
    }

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

    /// The run-wise batch loop against the plain step, on a record that turns often,
    /// holds still, takes large and small steps and drives h across 0 both ways, for
    /// both signs of α and γ, from states on both sides of 0 and at 0.
    #[test]
    fn the_run_wise_batch_loop_is_the_plain_step_bit_for_bit() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(5);
        let mut u = vec![40.0];
        for i in 0..20_000 {
            let last = u[u.len() - 1];
            let du = match i % 7 {
                0 => 0.0,
                1 => rng.random_range(-30.0..30.0),
                _ => rng.random_range(-0.5..0.6),
            };
            u.push(f64::clamp(last + du, 0.0, 150.0));
        }
        for (alpha, gamma) in [
            (0.06, 0.004),
            (-0.15, -0.005),
            (0.1, -0.009),
            (-0.05, 0.007),
        ] {
            let p = BoucWenParams {
                alpha_um_per_v: alpha,
                gamma_per_v: gamma,
                beta_per_v: 0.012,
                ..BoucWenParams::REFERENCE
            };
            for h0 in [0.0, 1.5, -1.5] {
                let mut batch = vec![0.0; u.len()];
                let h_end = p.simulate_into(&u, h0, &mut batch);
                let (mut h, mut u_prev) = (h0, u[0]);
                let mut crossings = 0;
                for (i, &ui) in u.iter().enumerate() {
                    let next = p.h_next_n1(h, ui - u_prev);
                    crossings += usize::from(next * h < 0.0);
                    h = next;
                    u_prev = ui;
                    let x = p.k_um_per_v * ui + h + p.x0_um;
                    assert_eq!(
                        x.to_bits(),
                        batch[i].to_bits(),
                        "α {alpha} γ {gamma} h0 {h0} sample {i}"
                    );
                }
                assert_eq!(h.to_bits(), h_end.to_bits());
                assert!(crossings > 10, "the record must cross 0: {crossings}");
            }
        }
    }
}
