//! Levenberg–Marquardt refinement of a Bouc–Wen fit, on the Gauss–Newton normal
//! equations `JᵀJ δ = Jᵀr` of the residuals `r(θ) = model(θ) − x`.
//!
//! For n = 1 (the default model) the normal equations come from one pass over the
//! record that carries the forward sensitivities of the hysteretic state
//! ([`crate::hysteresis::bouc_wen::sensitivity`]): the model is `x = k u + h + x0`, so a
//! row of J is `(u, ∂h/∂α, ∂h/∂β, ∂h/∂γ[, 1])`, and `JᵀJ` and `Jᵀr` are summed as the pass
//! goes, without storing J (memory independent of the record's length). A searched start
//! h0 adds the column `∂h/∂h0`, carried by the same chain rule from 1 at the first
//! sample. The conditioned start (SPEC §3) depends on (α, β, γ) too; its
//! derivatives are central differences of that one short computation. Where n is
//! searched or is not 1, J is taken by forward differences (one pass per parameter).
//!
//! The damping follows Marquardt (1963): `(JᵀJ + λ diag JᵀJ) δ = Jᵀr`, λ cut after a
//! step that lowers the cost and raised after one that does not, so the result is never
//! worse than the start. Steps are projected onto the search box.

use nalgebra::{DMatrix, DVector};

use super::initial_state::InitialState;
use super::problem::{BoucWenProblem, Problem};
use crate::hysteresis::BoucWenParams;
use crate::hysteresis::bouc_wen::sensitivity::step_n1_partials;

/// Levenberg–Marquardt iterations at most.
pub const MAX_ITERATIONS: usize = 60;

/// The Gauss–Newton normal equations at a point.
#[derive(Debug, Clone)]
pub struct Normal {
    /// `JᵀJ` (p × p).
    pub jtj: DMatrix<f64>,
    /// `Jᵀr`.
    pub jtr: DVector<f64>,
    /// `rᵀr`, µm².
    pub sse: f64,
    /// Passes over the record they took.
    pub passes: usize,
}

/// Whether [`normal_equations`] can use the one-pass forward sensitivities.
pub fn has_sensitivities(problem: &BoucWenProblem) -> bool {
    let free = problem.free();
    !free.fit_n && free.n == 1.0
}

/// The normal equations at `theta`.
pub fn normal_equations(problem: &BoucWenProblem, theta: &[f64]) -> Normal {
    if has_sensitivities(problem) {
        by_sensitivities(problem, theta)
    } else {
        by_differences(problem, theta)
    }
}

/// The starting state, its derivatives over (α, β, γ) and over a searched h0.
fn initial_state(
    problem: &BoucWenProblem,
    p: &BoucWenParams,
    theta: &[f64],
) -> (f64, [f64; 3], f64) {
    match problem.free().initial {
        InitialState::Free => (problem.free().h0_um(theta).unwrap_or(0.0), [0.0; 3], 1.0),
        InitialState::Rest => (0.0, [0.0; 3], 0.0),
        InitialState::Conditioned => {
            let (h, dh) = conditioned_state(problem, p);
            (h, dh, 0.0)
        }
    }
}

/// The conditioned starting state and its central-difference derivatives over
/// (α, β, γ).
fn conditioned_state(problem: &BoucWenProblem, p: &BoucWenParams) -> (f64, [f64; 3]) {
    let h = problem.conditioned_h_um(p);
    let mut dh = [0.0; 3];
    for (j, d) in dh.iter_mut().enumerate() {
        let at = |delta: f64| {
            let mut q = *p;
            match j {
                0 => q.alpha_um_per_v += delta,
                1 => q.beta_per_v += delta,
                _ => q.gamma_per_v += delta,
            }
            problem.conditioned_h_um(&q)
        };
        let value = [p.alpha_um_per_v, p.beta_per_v, p.gamma_per_v][j];
        let step = 1e-6 * value.abs().max(1e-3 * problem.bounds().width(j + 1));
        *d = (at(step) - at(-step)) / (2.0 * step);
    }
    (h, dh)
}

/// Most searched coordinates the one-pass sensitivities carry (k, α, β, γ, x0, h0, δ).
const P_MAX: usize = 7;

/// One pass over the record carrying the forward sensitivities: `f(row, r)` sees each
/// sample's row of J (its first `theta.len()` entries) and residual. Returns whether the
/// state stayed finite.
fn sensitivity_pass(
    problem: &BoucWenProblem,
    theta: &[f64],
    mut f: impl FnMut(&[f64; P_MAX], f64),
) -> bool {
    let free = problem.free();
    let params = free.params(theta);
    let (alpha, beta, gamma) = (params.alpha_um_per_v, params.beta_per_v, params.gamma_per_v);
    let form = problem.discretisation();
    let (mut h, mut dh, mut dh_h0) = initial_state(problem, &params, theta);
    // After (k, α, β, γ): x0's column (1) where searched, then h0's, then δ's (u²).
    let h0_slot = 4 + usize::from(free.fit_x0);
    let delta_slot = free.delta_index();
    let delta = free.delta_um_per_v2(theta);
    let (u, x) = (problem.u_v(), problem.x_um());
    let mut u_prev = u.first().copied().unwrap_or(0.0);
    for (&ui, &xi) in u.iter().zip(x) {
        let (h1, d) = step_n1_partials(form, alpha, beta, gamma, h, ui - u_prev);
        dh = [
            d[0] * dh[0] + d[1],
            d[0] * dh[1] + d[2],
            d[0] * dh[2] + d[3],
        ];
        dh_h0 *= d[0];
        h = h1;
        u_prev = ui;
        let r = params.k_um_per_v * ui + delta * ui * ui + h + params.x0_um - xi;
        let mut row = [ui, dh[0], dh[1], dh[2], 1.0, 0.0, 0.0];
        row[h0_slot] = dh_h0;
        if let Some(d) = delta_slot {
            row[d] = ui * ui;
        }
        f(&row, r);
    }
    h.is_finite()
}

fn by_sensitivities(problem: &BoucWenProblem, theta: &[f64]) -> Normal {
    let p = theta.len().min(P_MAX);
    let mut jtj = [[0.0; P_MAX]; P_MAX];
    let mut jtr = [0.0; P_MAX];
    let mut sse = 0.0;
    let finite = sensitivity_pass(problem, theta, |row, r| {
        for i in 0..p {
            jtr[i] += row[i] * r;
            for j in i..p {
                jtj[i][j] += row[i] * row[j];
            }
        }
        sse += r * r;
    });
    Normal {
        jtj: DMatrix::from_fn(p, p, |i, j| jtj[i.min(j)][i.max(j)]),
        jtr: DVector::from_fn(p, |i, _| jtr[i]),
        sse: if finite { sse } else { f64::INFINITY },
        passes: 1,
    }
}

/// Every sample's row of the Jacobian J (row-major, `theta.len()` values a sample) and
/// residual at `theta`: what a covariance that allows for correlated residuals needs.
pub fn jacobian_rows(problem: &BoucWenProblem, theta: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let p = theta.len();
    let n = problem.len();
    let mut rows = Vec::with_capacity(n * p);
    let mut res = Vec::with_capacity(n);
    if has_sensitivities(problem) && p <= P_MAX {
        sensitivity_pass(problem, theta, |row, r| {
            rows.extend_from_slice(&row[..p]);
            res.push(r);
        });
        return (rows, res);
    }
    let mut r0 = vec![0.0; n];
    residuals(problem, theta, &mut r0);
    let mut cols = vec![vec![0.0; n]; p];
    let mut plus = vec![0.0; n];
    let bounds = problem.bounds();
    for (j, col) in cols.iter_mut().enumerate() {
        let step = 1e-6 * theta[j].abs().max(1e-3 * bounds.width(j));
        let mut t = theta.to_vec();
        t[j] = theta[j] + step;
        residuals(problem, &t, &mut plus);
        for (c, (a, b)) in col.iter_mut().zip(plus.iter().zip(&r0)) {
            *c = (a - b) / step;
        }
    }
    for i in 0..n {
        rows.extend(cols.iter().map(|c| c[i]));
    }
    (rows, r0)
}

/// The model's residuals over the record for the search vector `theta`.
pub fn residuals(problem: &BoucWenProblem, theta: &[f64], out: &mut [f64]) {
    let (p, h) = problem.decode(theta);
    problem.model_into(&p, h, out);
    let delta = problem.free().delta_um_per_v2(theta);
    if delta != 0.0 {
        for (o, u) in out.iter_mut().zip(problem.u_v()) {
            *o += delta * u * u;
        }
    }
    for (r, x) in out.iter_mut().zip(problem.x_um()) {
        *r -= x;
    }
}

fn by_differences(problem: &BoucWenProblem, theta: &[f64]) -> Normal {
    let p = theta.len();
    let (rows, r) = jacobian_rows(problem, theta);
    let jac = DMatrix::from_row_slice(r.len(), p, &rows);
    let r = DVector::from_vec(r);
    Normal {
        jtj: jac.transpose() * &jac,
        jtr: jac.transpose() * &r,
        sse: r.norm_squared(),
        passes: p + 1,
    }
}

/// Sum of squared residuals at `theta`.
fn sse(problem: &BoucWenProblem, theta: &[f64]) -> f64 {
    let rmse = problem.cost(theta);
    rmse * rmse * problem.len() as f64
}

fn rmse_of(sse: f64, problem: &BoucWenProblem) -> f64 {
    (sse / problem.len().max(1) as f64).sqrt()
}

/// What [`polish`] found.
pub struct Polished {
    /// The parameters (search vector).
    pub theta: Vec<f64>,
    /// Their RMSE, µm.
    pub rmse_um: f64,
    /// Passes over the record it took.
    pub passes: usize,
    /// Iterations (normal equations formed).
    pub iterations: usize,
    /// Whether it stopped on its own (no further gain) rather than at its iteration cap.
    pub converged: bool,
}

/// Iterations each start of [`race`] gets before the best is carried on.
pub const RACE_ITERATIONS: usize = 4;

/// Levenberg–Marquardt from several starts (a global search's finalists): a few
/// iterations from each, then the one with the lowest cost carried on to convergence. A
/// global search stopped early can have its best point in a poorer basin (at an edge of
/// the box, say) than the runner-up; the race costs a few passes per start.
/// `None` without starts.
pub fn race(problem: &BoucWenProblem, starts: &[Vec<f64>]) -> Option<Polished> {
    let mut heats: Vec<Polished> = starts
        .iter()
        .map(|s| polish_for(problem, s, RACE_ITERATIONS))
        .collect();
    let passes: usize = heats.iter().map(|h| h.passes).sum();
    let best = (0..heats.len()).min_by(|&a, &b| heats[a].rmse_um.total_cmp(&heats[b].rmse_um))?;
    let heat = heats.swap_remove(best);
    if heat.converged {
        return Some(Polished { passes, ..heat });
    }
    let rest = polish(problem, &heat.theta);
    Some(Polished {
        passes: passes + rest.passes,
        iterations: heat.iterations + rest.iterations,
        ..rest
    })
}

/// Levenberg–Marquardt from `theta`, inside the problem's search box. It stops when a
/// step lowers the cost by less than 1e-10 relative, when no damping finds a lower cost,
/// or after [`MAX_ITERATIONS`].
pub fn polish(problem: &BoucWenProblem, theta: &[f64]) -> Polished {
    polish_for(problem, theta, MAX_ITERATIONS)
}

fn polish_for(problem: &BoucWenProblem, theta: &[f64], max_iterations: usize) -> Polished {
    let p = theta.len();
    let bounds = problem.bounds();
    let mut theta = theta.to_vec();
    let mut cost = sse(problem, &theta);
    let mut lambda = 1e-3;
    let mut passes = 1;
    let mut iterations = 0;
    let mut stopped = false;
    while iterations < max_iterations {
        iterations += 1;
        let normal = normal_equations(problem, &theta);
        passes += normal.passes;
        let (jtj, g) = (&normal.jtj, &normal.jtr);
        let mut improved = false;
        let mut converged = false;
        for _ in 0..8 {
            let mut a = jtj.clone();
            for j in 0..p {
                a[(j, j)] += lambda * jtj[(j, j)].max(1e-300);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(g)) else {
                lambda *= 10.0;
                continue;
            };
            let trial: Vec<f64> = theta
                .iter()
                .zip(step.iter())
                .enumerate()
                .map(|(j, (t, s))| (t - s).clamp(bounds.lower()[j], bounds.upper()[j]))
                .collect();
            let trial_cost = sse(problem, &trial);
            passes += 1;
            if trial_cost.is_finite() && trial_cost < cost {
                let gain = (cost - trial_cost) / cost.max(1e-300);
                theta = trial;
                cost = trial_cost;
                lambda = (lambda * 0.3).max(1e-12);
                improved = true;
                converged = gain < 1e-10;
                break;
            }
            lambda *= 10.0;
        }
        if !improved || converged {
            stopped = true;
            break;
        }
    }
    Polished {
        theta,
        rmse_um: rmse_of(cost, problem),
        passes,
        iterations,
        converged: stopped,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hysteresis::Discretisation;
    use crate::identify::fit::{FitSettings, problem_for};
    use crate::identify::synth::reference_sweep;

    /// The one-pass normal equations equal those of a Jacobian by central differences,
    /// in both discretisations, away from the optimum (where the residuals are large).
    #[test]
    fn the_sensitivity_pass_matches_the_jacobian_by_differences() {
        let (u, x) = reference_sweep();
        for form in [Discretisation::Exact, Discretisation::Paper] {
            let settings = FitSettings {
                discretisation: form,
                ..FitSettings::default()
            };
            let problem = problem_for(&u, &x, &settings).unwrap();
            let p = BoucWenParams {
                k_um_per_v: 0.30,
                alpha_um_per_v: 0.08,
                beta_per_v: 0.010,
                gamma_per_v: 0.003,
                n: 1.0,
                x0_um: 0.4,
            };
            let theta = problem.free().vector(&p, 1.5);
            let fast = by_sensitivities(&problem, &theta);
            // Central differences, column by column.
            let n = problem.len();
            let mut cols = Vec::new();
            let (mut plus, mut minus) = (vec![0.0; n], vec![0.0; n]);
            for j in 0..theta.len() {
                let step = 1e-6 * theta[j].abs().max(1e-6);
                let (mut tp, mut tm) = (theta.clone(), theta.clone());
                tp[j] += step;
                tm[j] -= step;
                residuals(&problem, &tp, &mut plus);
                residuals(&problem, &tm, &mut minus);
                cols.push(
                    plus.iter()
                        .zip(&minus)
                        .map(|(a, b)| (a - b) / (2.0 * step))
                        .collect::<Vec<_>>(),
                );
            }
            let mut r = vec![0.0; n];
            residuals(&problem, &theta, &mut r);
            let sse: f64 = r.iter().map(|v| v * v).sum();
            assert!((fast.sse - sse).abs() < 1e-9 * sse, "{form:?} sse");
            for i in 0..theta.len() {
                let jtr: f64 = cols[i].iter().zip(&r).map(|(a, b)| a * b).sum();
                let scale = (fast.jtj[(i, i)] * sse).sqrt();
                assert!(
                    (fast.jtr[i] - jtr).abs() < 1e-6 * scale,
                    "{form:?} Jᵀr[{i}] {} vs {jtr}",
                    fast.jtr[i]
                );
                for j in 0..theta.len() {
                    let a: f64 = cols[i].iter().zip(&cols[j]).map(|(a, b)| a * b).sum();
                    // Against the Cauchy–Schwarz scale: an off-diagonal sum can cancel to
                    // far below its terms.
                    let scale = (fast.jtj[(i, i)] * fast.jtj[(j, j)]).sqrt();
                    assert!(
                        (fast.jtj[(i, j)] - a).abs() < 1e-6 * scale,
                        "{form:?} JᵀJ[{i},{j}] {} vs {a}",
                        fast.jtj[(i, j)]
                    );
                }
            }
        }
    }

    /// From a start well away from the truth (every parameter off by 20–50 %), LM alone
    /// reaches the noise floor of the reference sweep (σ = 0.01 µm).
    #[test]
    fn lm_alone_reaches_the_noise_floor_from_a_rough_start() {
        let (u, x) = reference_sweep();
        let problem = problem_for(&u, &x, &FitSettings::default()).unwrap();
        let truth = BoucWenParams::REFERENCE;
        let start = BoucWenParams {
            k_um_per_v: truth.k_um_per_v * 1.2,
            alpha_um_per_v: truth.alpha_um_per_v * 0.6,
            beta_per_v: truth.beta_per_v * 1.5,
            gamma_per_v: truth.gamma_per_v * 0.5,
            ..truth
        };
        let h0 = problem.conditioned_h_um(&truth);
        let polished = polish(&problem, &problem.free().vector(&start, h0));
        assert!(polished.rmse_um < 1.05 * 0.01, "{}", polished.rmse_um);
        assert!(
            polished.iterations < MAX_ITERATIONS,
            "{}",
            polished.iterations
        );
    }
}
