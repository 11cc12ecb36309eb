//! Local refinement by Nelder–Mead, on a profiled cost where the model allows it. The
//! fit uses it only where Levenberg–Marquardt has no one-pass sensitivities (n searched
//! or not 1; see [`super::levenberg`]); it then hands its optimum to LM.
//!
//! For n = 1 the Bouc–Wen response is linear in k, in x0, and — for a given sign of α —
//! in |α|: with `g(u; β, γ)` the hysteretic response for α = 1, the model is
//! `x = k u + α g + x0`, and α = −1 gives `−g(u; β, −γ)`. So for fixed (β, γ) the best
//! k, α and x0 follow from a small linear least-squares problem, and the refinement only
//! has to search (β, γ) — two dimensions instead of four to six (variable projection).
//! For other n it searches the full parameter vector. Nelder–Mead runs in coordinates
//! scaled to the search box, with the box as a hard wall.

use super::initial_state::InitialState;
use super::problem::{BoucWenProblem, FreeParams, Problem};
use crate::hysteresis::BoucWenParams;

/// The result of a refinement.
#[derive(Debug, Clone, PartialEq)]
pub struct Refined {
    /// The refined parameters.
    pub params: BoucWenParams,
    /// The refined search vector (the parameters and, where searched, h0).
    pub theta: Vec<f64>,
    /// Their RMSE, µm (computed directly, not from the normal equations).
    pub rmse_um: f64,
    /// Passes over the data used.
    pub evaluations: usize,
}

/// Nelder–Mead settings.
#[derive(Debug, Clone, PartialEq)]
pub struct NelderMead {
    /// Most cost evaluations.
    pub max_evaluations: usize,
    /// Stop when the simplex is smaller than this in box-scaled coordinates.
    pub x_tolerance: f64,
    /// Stop when the costs across the simplex differ by less than this, relative.
    pub f_tolerance: f64,
    /// Initial simplex size in box-scaled coordinates.
    pub initial_step: f64,
}

impl Default for NelderMead {
    fn default() -> Self {
        Self {
            max_evaluations: 400,
            x_tolerance: 1e-9,
            f_tolerance: 1e-12,
            initial_step: 0.02,
        }
    }
}

impl NelderMead {
    /// Minimises `f` over the unit box `[0, 1]^d` from `start`; returns (x, f(x), evals).
    pub fn minimise(
        &self,
        start: &[f64],
        mut f: impl FnMut(&[f64]) -> f64,
    ) -> (Vec<f64>, f64, usize) {
        let d = start.len();
        let clamp = |x: &mut Vec<f64>| x.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
        let mut evals = 0;
        let mut eval = |x: &[f64], evals: &mut usize| {
            *evals += 1;
            let c = f(x);
            if c.is_finite() { c } else { f64::INFINITY }
        };
        let mut simplex: Vec<Vec<f64>> = vec![start.to_vec()];
        for i in 0..d {
            let mut v = start.to_vec();
            v[i] += if v[i] + self.initial_step <= 1.0 {
                self.initial_step
            } else {
                -self.initial_step
            };
            simplex.push(v);
        }
        let mut costs: Vec<f64> = simplex.iter().map(|x| eval(x, &mut evals)).collect();
        // Adaptive coefficients (Gao & Han) keep the method working as d grows.
        let df = d as f64;
        let (alpha, gamma, rho, sigma) =
            (1.0, 1.0 + 2.0 / df, 0.75 - 1.0 / (2.0 * df), 1.0 - 1.0 / df);
        while evals < self.max_evaluations {
            let mut order: Vec<usize> = (0..=d).collect();
            order.sort_by(|&a, &b| costs[a].total_cmp(&costs[b]));
            simplex = order.iter().map(|&i| simplex[i].clone()).collect();
            costs = order.iter().map(|&i| costs[i]).collect();
            let size = simplex[1..]
                .iter()
                .map(|v| {
                    v.iter()
                        .zip(&simplex[0])
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0, f64::max)
                })
                .fold(0.0, f64::max);
            let spread = (costs[d] - costs[0]).abs() / costs[0].abs().max(1e-300);
            if size < self.x_tolerance || (costs[d].is_finite() && spread < self.f_tolerance) {
                break;
            }
            let centroid: Vec<f64> = (0..d)
                .map(|j| simplex[..d].iter().map(|v| v[j]).sum::<f64>() / df)
                .collect();
            let along = |t: f64| {
                let mut v: Vec<f64> = centroid
                    .iter()
                    .zip(&simplex[d])
                    .map(|(c, w)| c + t * (c - w))
                    .collect();
                clamp(&mut v);
                v
            };
            let xr = along(alpha);
            let fr = eval(&xr, &mut evals);
            if fr < costs[0] {
                let xe = along(alpha * gamma);
                let fe = eval(&xe, &mut evals);
                if fe < fr {
                    simplex[d] = xe;
                    costs[d] = fe;
                } else {
                    simplex[d] = xr;
                    costs[d] = fr;
                }
            } else if fr < costs[d - 1] {
                simplex[d] = xr;
                costs[d] = fr;
            } else {
                let (xc, fc) = if fr < costs[d] {
                    let xc = along(alpha * rho);
                    let fc = eval(&xc, &mut evals);
                    (xc, fc)
                } else {
                    let xc = along(-rho);
                    let fc = eval(&xc, &mut evals);
                    (xc, fc)
                };
                if fc < costs[d].min(fr) {
                    simplex[d] = xc;
                    costs[d] = fc;
                } else {
                    for i in 1..=d {
                        let v: Vec<f64> = simplex[0]
                            .iter()
                            .zip(&simplex[i])
                            .map(|(b, x)| b + sigma * (x - b))
                            .collect();
                        costs[i] = eval(&v, &mut evals);
                        simplex[i] = v;
                    }
                }
            }
        }
        let best = (0..=d)
            .min_by(|&a, &b| costs[a].total_cmp(&costs[b]))
            .unwrap_or(0);
        (simplex[best].clone(), costs[best], evals)
    }
}

/// Solves the small symmetric system `a x = b` (n ≤ 3) by Gaussian elimination with
/// partial pivoting; `None` if it is singular.
fn solve_small<const N: usize>(mut a: [[f64; N]; N], mut b: [f64; N]) -> Option<[f64; N]> {
    for col in 0..N {
        let pivot = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < 1e-300 {
            return None;
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        for row in col + 1..N {
            let f = a[row][col] / a[col][col];
            for k in col..N {
                a[row][k] -= f * a[col][k];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; N];
    for row in (0..N).rev() {
        let s: f64 = (row + 1..N).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - s) / a[row][row];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// The profiled fit for n = 1: given (β, γ) and the sign of α, the best (k, |α|, x0) by
/// linear least squares, with |α| ≥ 0 enforced. Returns the parameters and their SSE.
pub fn profile_n1(
    problem: &BoucWenProblem,
    beta: f64,
    gamma: f64,
    sign: f64,
    free: &FreeParams,
) -> Option<(BoucWenParams, f64)> {
    // Basis g for α = sign: α = −1 is −g(u; β, −γ) for the α = 1 recurrence.
    let gamma_basis = sign * gamma;
    let basis = BoucWenParams {
        k_um_per_v: 1.0,
        alpha_um_per_v: 1.0,
        beta_per_v: beta,
        gamma_per_v: gamma_basis,
        n: 1.0,
        x0_um: 0.0,
    };
    let (u, x) = (problem.u_v(), problem.x_um());
    let x0_fixed = if free.fit_x0 { 0.0 } else { free.x0_um };
    // The sums that do not involve g are the same for every (β, γ): computed once.
    let [suu, su, sux, sx, sxx] = problem.data_sums(x0_fixed);
    let (mut sug, mut sgg, mut sg, mut sgx) = (0.0, 0.0, 0.0, 0.0);
    // The profile path runs only where the start does not depend on a searched h0.
    let mut h = problem.start_h_um(&basis, None);
    let mut u_prev = u.first().copied()?;
    let form = problem.discretisation();
    for (&ui, &xi) in u.iter().zip(x) {
        h = basis.h_next_in(form, h, ui - u_prev);
        u_prev = ui;
        let g = sign * h;
        sug += ui * g;
        sgg += g * g;
        sg += g;
        sgx += g * (xi - x0_fixed);
    }
    if !h.is_finite() {
        return None;
    }
    let n = u.len() as f64;
    // Unknowns θ = (k, c[, x0]), model x − x0_fixed ≈ k u + c g (+ x0).
    let sse = |k: f64, c: f64, x0: f64| {
        sxx - 2.0 * (k * sux + c * sgx + x0 * sx)
            + k * k * suu
            + c * c * sgg
            + x0 * x0 * n
            + 2.0 * (k * c * sug + k * x0 * su + c * x0 * sg)
    };
    let (k, c, x0) = if free.fit_x0 {
        let [k, c, x0] = solve_small(
            [[suu, sug, su], [sug, sgg, sg], [su, sg, n]],
            [sux, sgx, sx],
        )?;
        if c >= 0.0 {
            (k, c, x0)
        } else {
            let [k, x0] = solve_small([[suu, su], [su, n]], [sux, sx])?;
            (k, 0.0, x0)
        }
    } else {
        let [k, c] = solve_small([[suu, sug], [sug, sgg]], [sux, sgx])?;
        if c >= 0.0 {
            (k, c, 0.0)
        } else {
            (sux / suu, 0.0, 0.0)
        }
    };
    let params = BoucWenParams {
        k_um_per_v: k,
        alpha_um_per_v: sign * c,
        beta_per_v: beta,
        gamma_per_v: gamma,
        n: 1.0,
        x0_um: if free.fit_x0 { x0 } else { x0_fixed },
    };
    Some((params, sse(k, c, x0).max(0.0)))
}

/// Refines `start` (a point of the problem's search vector) by Nelder–Mead.
pub fn refine(problem: &BoucWenProblem, start: &[f64], nm: &NelderMead) -> Refined {
    let free = *problem.free();
    let bounds = problem.bounds().clone();
    let start_params = free.params(start);
    if !free.fit_n && free.n == 1.0 && free.initial != InitialState::Free && !free.asymmetric {
        // Search (β, γ) only, scaled to their intervals.
        let (lb, ub) = (bounds.lower(), bounds.upper());
        let scale = |v: f64, i: usize| (v - lb[i]) / (ub[i] - lb[i]);
        let unscale = |s: f64, i: usize| lb[i] + s * (ub[i] - lb[i]);
        let sign = if start_params.alpha_um_per_v < 0.0 {
            -1.0
        } else {
            1.0
        };
        let n = problem.len().max(1) as f64;
        let s0 = [
            scale(start_params.beta_per_v, 2).clamp(0.0, 1.0),
            scale(start_params.gamma_per_v, 3).clamp(0.0, 1.0),
        ];
        let cost = |s: &[f64]| {
            profile_n1(problem, unscale(s[0], 2), unscale(s[1], 3), sign, &free)
                .map_or(f64::INFINITY, |(_, sse)| (sse / n).sqrt())
        };
        let (best, _, evals) = nm.minimise(&s0, cost);
        let refined = profile_n1(
            problem,
            unscale(best[0], 2),
            unscale(best[1], 3),
            sign,
            &free,
        )
        .map(|(p, _)| p);
        let params = refined.unwrap_or(start_params);
        let rmse_um = problem.rmse(&params, problem.start_h_um(&params, None));
        // Never hand back something worse than the start.
        let start_rmse = problem.rmse(&start_params, problem.start_h_um(&start_params, None));
        if rmse_um <= start_rmse {
            return Refined {
                params,
                theta: free.vector(&params, 0.0),
                rmse_um,
                evaluations: evals + 2,
            };
        }
        return Refined {
            params: start_params,
            theta: start.to_vec(),
            rmse_um: start_rmse,
            evaluations: evals + 2,
        };
    }
    let d = bounds.dim();
    let s0: Vec<f64> = (0..d)
        .map(|i| ((start[i] - bounds.lower()[i]) / bounds.width(i)).clamp(0.0, 1.0))
        .collect();
    let to_x = |s: &[f64]| -> Vec<f64> {
        (0..d)
            .map(|i| bounds.lower()[i] + s[i] * bounds.width(i))
            .collect()
    };
    let (best, cost, evals) = nm.minimise(&s0, |s| problem.cost(&to_x(s)));
    let start_cost = problem.cost(start);
    if cost <= start_cost {
        let theta = to_x(&best);
        Refined {
            params: free.params(&theta),
            theta,
            rmse_um: cost,
            evaluations: evals + 1,
        }
    } else {
        Refined {
            params: start_params,
            theta: start.to_vec(),
            rmse_um: start_cost,
            evaluations: evals + 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nelder_mead_finds_the_minimum_of_a_shifted_bowl() {
        let nm = NelderMead {
            max_evaluations: 2000,
            ..NelderMead::default()
        };
        let (x, f, _) = nm.minimise(&[0.9, 0.1, 0.5], |v| {
            (v[0] - 0.3).powi(2) + 2.0 * (v[1] - 0.7).powi(2) + (v[2] - 0.45).powi(2)
        });
        assert!(f < 1e-12, "f = {f}");
        assert!(
            (x[0] - 0.3).abs() < 1e-5 && (x[1] - 0.7).abs() < 1e-5,
            "{x:?}"
        );
    }

    #[test]
    fn small_systems_solve_and_singular_ones_are_refused() {
        let x = solve_small(
            [[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]],
            [1.0, 2.0, 3.0],
        )
        .unwrap();
        assert!((4.0 * x[0] + x[1] - 1.0).abs() < 1e-12);
        assert!((x[1] + 2.0 * x[2] - 3.0).abs() < 1e-12);
        assert!(solve_small([[1.0, 2.0], [2.0, 4.0]], [1.0, 2.0]).is_none());
    }
}
