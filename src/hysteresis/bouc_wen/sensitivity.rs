//! Forward sensitivities of the n = 1 Bouc–Wen state: each step returns the new state
//! and its partial derivatives with respect to the old state and to (α, β, γ), so a
//! single pass over a record carries `∂h_i/∂(α, β, γ)` along with `h_i` (the chain rule
//! along the recurrence: `dh_i = ∂F/∂h · dh_{i−1} + ∂F/∂θ`). Gauss–Newton and
//! Levenberg–Marquardt fits use them instead of one extra pass per parameter.
//!
//! The derivatives are those of the step functions themselves, so they are exact for the
//! discrete model, in both discretisations:
//!
//! - **Exact** (see the module docs of [`super`]): on one side of h = 0,
//!   `h₁ = h₀ + (a − c h₀) R(c, v)` with `R = (1 − e^{−cv})/c`, so
//!   `∂h₁/∂h₀ = 1 − c R`, `∂h₁/∂a = R` and `∂h₁/∂c = −h₀ R + (a − c h₀) ∂R/∂c`. When the
//!   path crosses 0 at `v*` and carries on with `c'`, `h₁ = a R(c', v − v*)`, and `v*`
//!   moves with the parameters as `∂v* = −∂F/a` (F the first side's path, whose slope at
//!   the crossing is a): then `∂h₁ = R' ∂a + a ∂R'/∂c' ∂c' + (1 − c' R') ∂F`.
//! - **Paper**: `h₁ = h₀ + α Δu − β |Δu| h₀ − γ Δu |h₀|`, differentiated term by term.

use super::{Discretisation, crossing_v, relax, side_step};

/// Partial derivatives of one step's new state with respect to (h₀, α, β, γ).
pub type StepPartials = [f64; 4];

/// `∂R/∂c` for `R(c, v) = (1 − e^{−cv})/c`: `(v e^{−cv} − R)/c`, by its series
/// `v²(−1/2 + x/3 − x²/8 + x³/30 − x⁴/144)` (x = cv) where |x| < 0.02, where the closed
/// form would cancel (error below 4e-12 relative).
#[inline(always)]
fn relax_dc(c: f64, v: f64) -> f64 {
    let x = c * v;
    if x.abs() < 0.02 {
        v * v * (-0.5 + x * (1.0 / 3.0 + x * (-1.0 / 8.0 + x * (1.0 / 30.0 - x * (1.0 / 144.0)))))
    } else {
        (v * (-x).exp() - relax(c, v)) / c
    }
}

/// The exact n = 1 step ([`super::exact_step_n1`]) with its partials.
#[inline(always)]
pub fn exact_step_n1_partials(
    alpha: f64,
    beta: f64,
    gamma: f64,
    h0: f64,
    du: f64,
) -> (f64, StepPartials) {
    if du == 0.0 {
        return (h0, [1.0, 0.0, 0.0, 0.0]);
    }
    let (s, v) = if du > 0.0 { (1.0, du) } else { (-1.0, -du) };
    let a = s * alpha;
    let pos = h0 > 0.0 || (h0 == 0.0 && a >= 0.0);
    // c = β + side·s·γ on the side the path starts on, and the other side's c'.
    let side = if pos { 1.0 } else { -1.0 };
    let c = beta + side * s * gamma;
    let slope0 = a - c * h0;
    let r = relax(c, v);
    let h1 = side_step(h0, a, c, r);
    // dF over (h₀, α, β, γ) of the first side's path at v: ∂a = (0, s, 0, 0),
    // ∂c = (0, 0, 1, side·s).
    let path = |r: f64, dr_dc: f64| -> StepPartials {
        let df_dc = -h0 * r + slope0 * dr_dc;
        [1.0 - c * r, s * r, df_dc, side * s * df_dc]
    };
    if h0 * h1 >= 0.0 || !h1.is_finite() {
        return (h1, path(r, relax_dc(c, v)));
    }
    // The crossing, as in the value-only step: relax(c, v*) = q = −h0 / slope0.
    let q = -h0 / slope0;
    let v_star = crossing_v(c, q, v);
    let w = (v - v_star).max(0.0);
    let c_other = beta - side * s * gamma;
    let r_other = relax(c_other, w);
    let df = path(q, relax_dc(c, v_star));
    let e_other = 1.0 - c_other * r_other;
    let a_dr_dc_other = a * relax_dc(c_other, w);
    let h1 = a * r_other;
    (
        h1,
        [
            e_other * df[0],
            s * r_other + e_other * df[1],
            a_dr_dc_other + e_other * df[2],
            -side * s * a_dr_dc_other + e_other * df[3],
        ],
    )
}

/// The paper's explicit n = 1 step with its partials.
#[inline(always)]
pub fn paper_step_n1_partials(
    alpha: f64,
    beta: f64,
    gamma: f64,
    h0: f64,
    du: f64,
) -> (f64, StepPartials) {
    let h1 = h0 + alpha * du - beta * du.abs() * h0 - gamma * du * h0.abs();
    let sign_h = if h0 > 0.0 {
        1.0
    } else if h0 < 0.0 {
        -1.0
    } else {
        0.0
    };
    (
        h1,
        [
            1.0 - beta * du.abs() - gamma * du * sign_h,
            du,
            -du.abs() * h0,
            -du * h0.abs(),
        ],
    )
}

/// One n = 1 step in `form`, with its partials.
#[inline(always)]
pub fn step_n1_partials(
    form: Discretisation,
    alpha: f64,
    beta: f64,
    gamma: f64,
    h0: f64,
    du: f64,
) -> (f64, StepPartials) {
    match form {
        Discretisation::Exact => exact_step_n1_partials(alpha, beta, gamma, h0, du),
        Discretisation::Paper => paper_step_n1_partials(alpha, beta, gamma, h0, du),
    }
}

#[cfg(test)]
mod tests {
    use super::super::{BoucWenParams, exact_step_n1};
    use super::*;

    /// Central differences of one step, over (h₀, α, β, γ).
    fn numeric(form: Discretisation, x: [f64; 4], du: f64) -> StepPartials {
        let f = |x: [f64; 4]| {
            let p = BoucWenParams {
                k_um_per_v: 1.0,
                alpha_um_per_v: x[1],
                beta_per_v: x[2],
                gamma_per_v: x[3],
                n: 1.0,
                x0_um: 0.0,
            };
            p.h_next_in(form, x[0], du)
        };
        let mut out = [0.0; 4];
        for j in 0..4 {
            let step = 1e-6 * x[j].abs().max(1e-3);
            let (mut up, mut down) = (x, x);
            up[j] += step;
            down[j] -= step;
            out[j] = (f(up) - f(down)) / (2.0 * step);
        }
        out
    }

    #[test]
    fn the_step_partials_match_central_differences_on_both_sides_and_across_zero() {
        let (alpha, beta, gamma) = (0.06, 0.008, 0.004);
        // From either sign of h, up and down, small and large steps (|cv| on both sides
        // of the series' switch), and steps that cross h = 0.
        let cases = [
            (0.5, 0.3),
            (0.5, -0.3),
            (-0.5, 0.3),
            (-0.5, -0.3),
            (2.0, 4.0),
            (2.0, -4.0),
            (0.01, -5.0),
            (-0.01, 5.0),
            (0.3, -40.0),
            (-0.3, 40.0),
        ];
        for form in [Discretisation::Exact, Discretisation::Paper] {
            for &(h0, du) in &cases {
                let (h1, d) = step_n1_partials(form, alpha, beta, gamma, h0, du);
                let p = BoucWenParams {
                    k_um_per_v: 1.0,
                    alpha_um_per_v: alpha,
                    beta_per_v: beta,
                    gamma_per_v: gamma,
                    n: 1.0,
                    x0_um: 0.0,
                };
                assert_eq!(h1, p.h_next_in(form, h0, du), "{form:?} value");
                let num = numeric(form, [h0, alpha, beta, gamma], du);
                for j in 0..4 {
                    let tol = 1e-6 * num[j].abs().max(1e-3);
                    assert!(
                        (d[j] - num[j]).abs() < tol,
                        "{form:?} h0 {h0} du {du}: ∂{j} {} vs {}",
                        d[j],
                        num[j]
                    );
                }
            }
        }
        // The crossing cases do cross.
        let h1 = exact_step_n1(alpha, beta, gamma, 0.3, -40.0);
        assert!(h1 < 0.0, "{h1}");
    }

    #[test]
    fn the_series_of_dr_dc_agrees_with_the_closed_form_where_it_is_used() {
        // Near the switch the closed form is still accurate (cancellation costs about
        // 1e-16/x): the two must agree there to well below the series' own error bound.
        for v in [0.1, 1.0, 10.0] {
            for x in [0.005_f64, 0.0199] {
                let c = x / v;
                let r = -(-x).exp_m1() / c;
                let closed = (v * (-x).exp() - r) / c;
                let series = relax_dc(c, v);
                assert!(
                    (series - closed).abs() < 1e-10 * closed.abs(),
                    "v {v} x {x}: {series} vs {closed}"
                );
            }
        }
    }
}
