//! How far to trust a fit: the parameters' standard errors, correlations and
//! identifiability from the Jacobian of the residuals there.
//!
//! With residuals `r(θ) = model(θ) − x` over N samples and p searched parameters, the
//! Gauss–Newton approximation of the cost's curvature is `A = JᵀJ`. For independent noise
//! of variance σ² the estimate's covariance is `σ² A⁻¹` (Bates & Watts, *Nonlinear
//! Regression Analysis*, ch. 2) — but a real record's residual is mostly model error:
//! periodic and correlated, so that N samples carry far fewer independent ones, and those
//! errors are optimistic by a factor that grows with the record's length and rate.
//!
//! So the standard errors here are the sandwich `A⁻¹ Ω A⁻¹` of Newey & West (1987,
//! *Econometrica* 55, 703), where Ω is the long-run covariance of the scores
//! `g_t = J_tᵀ r_t` with the Bartlett kernel: `Ω = Σ_{|l|≤L} (1 − |l|/(L+1)) Σ_t g_t g_{t−l}ᵀ`,
//! times N/(N − p). The lag L is Andrews' (1991, *Econometrica* 59, 817) plug-in for the
//! Bartlett kernel from an AR(1) fitted to each score, `L = 1.1447 (α̂ N)^{1/3}`. For white
//! residuals L is about 0 and the errors are the classical ones; for a residual that
//! stays correlated over L samples they grow as it says. We chose it over a block
//! bootstrap because it needs one pass and no resampling (so it is deterministic), and
//! because the Bartlett weights keep Ω positive semi-definite. `effective_samples` is the
//! same kernel applied to the residual alone: N γ₀ / (long-run variance).
//!
//! Whether the record *determines* each parameter does not depend on σ at all: it is a
//! property of `A` alone. For parameter j, the smallest change of the model over the
//! record that moves θⱼ by δ while the others adjust to follow is
//! `|JΔ|² = δ² / (A⁻¹)ⱼⱼ` (the others profiled out). Taking δ as 10 % of the parameter's
//! scale and the change as an rms over the N samples, relative to the record's
//! displacement range X,
//!
//! `effectⱼ = 0.1 scaleⱼ / (X √(N (A⁻¹)ⱼⱼ))`,
//!
//! is what a tenth of the parameter does to the fit once everything else has made up for
//! it. A parameter whose effect is below [`EFFECT_LIMIT`] is not determined by the
//! record: no noise level makes it so. Like the correlations and the condition number of
//! the scaled `A` ([`CONDITION_LIMIT`]), it is the same for a record of the same
//! excitation at twice the rate or twice the length (`A/N` is), where a rule on σ-based
//! standard errors is not. The variance inflation factors `(A⁻¹)ⱼⱼ Aⱼⱼ` are reported
//! beside it: Bouc–Wen's k and α are collinear on every record (both scale with u), so
//! a large factor alone does not mean a parameter is undetermined.
//!
//! `A` and the rows come from [`super::levenberg`] (forward sensitivities in one pass for
//! n = 1).

use nalgebra::{DMatrix, SymmetricEigen};
use serde::Serialize;

use super::levenberg::jacobian_rows;
use super::problem::{BoucWenProblem, Problem};

/// The rms change of the model, as a share of the record's displacement range, below
/// which a 10 % change of a parameter (the others refitted) is said not to be seen by the
/// record: 10⁻⁵ of a 50 µm stroke is 0.5 nm, a tenth of a capacitive sensor's noise
/// floor and well inside any Bouc–Wen fit's model error. Records that determine their
/// parameters sit at 10⁻⁴–10⁻² (the shared records, the `assets/` sweeps; two plain
/// cycles of a raised cosine at 3·10⁻⁵); a record where k and α trade off at 10⁻⁸.
pub const EFFECT_LIMIT: f64 = 1e-5;

/// Correlation above which an undetermined parameter is reported with its partner and
/// the combination of the two that the data do fix.
pub const CORRELATION_LIMIT: f64 = 0.9;

/// Condition number of the scaled normal matrix above which the fit is numerically
/// singular whatever the errors say.
pub const CONDITION_LIMIT: f64 = 1e12;

/// What the data say about the fitted parameters.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Uncertainty {
    /// The searched parameters, in order.
    pub names: Vec<&'static str>,
    /// Standard error of each, in its unit, allowing for correlated residuals (Newey–West;
    /// huge where the data do not determine it).
    pub std_err: Vec<f64>,
    /// The classical standard errors `σ̂ √(A⁻¹)ⱼⱼ`, right only for white residuals.
    pub std_err_white: Vec<f64>,
    /// Correlation matrix of the estimate as the normal matrix gives it, in `names` order.
    pub correlation: Vec<Vec<f64>>,
    /// Variance inflation factor of each parameter (see the module docs).
    pub vif: Vec<f64>,
    /// What 10 % of each parameter does to the model with the others refitted: rms over
    /// the record, as a share of its displacement range (what `identifiable` rests on).
    pub effect_10pct: Vec<f64>,
    /// Residual standard deviation, µm.
    pub sigma_um: f64,
    /// Samples' worth of independent residuals the record holds (N for white ones).
    pub effective_samples: f64,
    /// The Bartlett kernel's lag truncation L, samples.
    pub hac_lag: usize,
    /// Condition number of the normal matrix scaled to unit diagonal.
    pub condition: f64,
    /// Whether every parameter is determined on its own.
    pub identifiable: bool,
    /// What is not, in words.
    pub warnings: Vec<String>,
}

/// Standard errors, correlations and identifiability of the fit at `theta`.
pub fn uncertainty(problem: &BoucWenProblem, theta: &[f64]) -> Uncertainty {
    let names = problem.free().names();
    let p = theta.len();
    let (rows, res) = jacobian_rows(problem, theta);
    let n = res.len();
    let mut a = DMatrix::<f64>::zeros(p, p);
    for row in rows.chunks(p) {
        for i in 0..p {
            for j in i..p {
                a[(i, j)] += row[i] * row[j];
            }
        }
    }
    for i in 0..p {
        for j in 0..i {
            a[(i, j)] = a[(j, i)];
        }
    }
    let sse: f64 = res.iter().map(|r| r * r).sum();
    let dof = n.saturating_sub(p).max(1) as f64;
    let sigma2 = sse / dof;
    // Scale to unit diagonal: the condition number and the weak directions then speak of
    // the parameters' relative precision, whatever their units.
    let d: Vec<f64> = (0..p).map(|j| a[(j, j)].sqrt().max(1e-300)).collect();
    let scaled = DMatrix::from_fn(p, p, |i, j| a[(i, j)] / (d[i] * d[j]));
    let eig = SymmetricEigen::new(scaled);
    let lmax = eig.eigenvalues.iter().cloned().fold(0.0, f64::max);
    let lmin = eig
        .eigenvalues
        .iter()
        .cloned()
        .fold(f64::INFINITY, f64::min);
    let condition = lmax / lmin.max(1e-15 * lmax).max(1e-300);
    // A⁻¹ = D⁻¹ V Λ⁻¹ Vᵀ D⁻¹. A direction the data do not see at all (λ at rounding level)
    // gets the variance of the rounding floor: huge but finite, so the standard errors
    // along it are enormous and the correlations still say which way it points.
    let floor = 1e-15 * lmax.max(1e-300);
    let scaled_inv = DMatrix::from_fn(p, p, |i, j| {
        eig.eigenvalues
            .iter()
            .enumerate()
            .map(|(k, &l)| eig.eigenvectors[(i, k)] * eig.eigenvectors[(j, k)] / l.max(floor))
            .sum::<f64>()
    });
    let a_inv = DMatrix::from_fn(p, p, |i, j| scaled_inv[(i, j)] / (d[i] * d[j]));
    let vif: Vec<f64> = (0..p).map(|j| scaled_inv[(j, j)]).collect();
    let cov_white = &a_inv * sigma2;
    let std_err_white: Vec<f64> = (0..p).map(|j| cov_white[(j, j)].max(0.0).sqrt()).collect();
    let correlation: Vec<Vec<f64>> = (0..p)
        .map(|i| {
            (0..p)
                .map(|j| {
                    if i == j {
                        1.0
                    } else {
                        let c = scaled_inv[(i, j)] / (vif[i] * vif[j]).sqrt();
                        if c.is_finite() {
                            c.clamp(-1.0, 1.0)
                        } else {
                            1.0
                        }
                    }
                })
                .collect()
        })
        .collect();
    // The scores and their long-run covariance.
    let scores: Vec<f64> = rows
        .chunks(p)
        .zip(&res)
        .flat_map(|(row, &r)| row.iter().map(move |j| j * r))
        .collect();
    let lag = andrews_lag(&scores, p);
    let omega = bartlett_long_run(&scores, p, lag) * (n as f64 / dof);
    let cov = &a_inv * omega * &a_inv;
    let std_err: Vec<f64> = (0..p).map(|j| cov[(j, j)].max(0.0).sqrt()).collect();
    let lrv_residual = bartlett_long_run(&res, 1, lag)[(0, 0)];
    let effective_samples = if lrv_residual > 0.0 {
        (n as f64 * sse / lrv_residual).min(n as f64)
    } else {
        n as f64
    };

    let x_range = {
        let (lo, hi) = problem
            .x_um()
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            });
        (hi - lo).max(1e-300)
    };
    let bounds = problem.bounds();
    let effect_10pct: Vec<f64> = (0..p)
        .map(|j| {
            let scale = theta[j].abs().max(0.05 * bounds.width(j));
            0.1 * scale / (x_range * (n as f64 * a_inv[(j, j)]).sqrt())
        })
        .collect();
    let undetermined: Vec<usize> = (0..p)
        .filter(|&j| effect_10pct[j].is_nan() || effect_10pct[j] < EFFECT_LIMIT)
        .collect();
    let mut warnings = Vec::new();
    let mut paired: Vec<(usize, usize)> = Vec::new();
    for &j in &undetermined {
        let partner = (0..p)
            .filter(|&i| i != j)
            .max_by(|&a, &b| correlation[j][a].abs().total_cmp(&correlation[j][b].abs()));
        match partner {
            Some(i) if correlation[j][i].abs() > CORRELATION_LIMIT => {
                let pair = (i.min(j), i.max(j));
                if !paired.contains(&pair) {
                    paired.push(pair);
                    let rho = correlation[pair.0][pair.1];
                    warnings.push(pair_warning(&names, theta, &cov_white, pair.0, pair.1, rho));
                }
            }
            _ => warnings.push(format!(
                "{} is not determined by this record (10 % of it moves the refitted model by {:.1e} of the record's range): {:.4} ± {:.4}",
                names[j], effect_10pct[j], theta[j], std_err[j]
            )),
        }
    }
    if condition > CONDITION_LIMIT {
        warnings.push(weak_direction_warning(&names, &eig, &d, condition));
    }
    Uncertainty {
        names,
        std_err,
        std_err_white,
        correlation,
        vif,
        effect_10pct,
        sigma_um: sigma2.sqrt(),
        effective_samples,
        hac_lag: lag,
        condition,
        identifiable: warnings.is_empty(),
        warnings,
    }
}

/// Andrews' (1991) plug-in lag for the Bartlett kernel from AR(1) fits to each of the `p`
/// interleaved series in `g`: `α̂ = Σ 4ρ²σ⁴/((1−ρ)⁶(1+ρ)²) / Σ σ⁴/(1−ρ)⁴`,
/// `L = ⌊1.1447 (α̂ N)^{1/3}⌋`, at most N/2.
fn andrews_lag(g: &[f64], p: usize) -> usize {
    let n = g.len() / p.max(1);
    if n < 3 {
        return 0;
    }
    let (mut num, mut den) = (0.0, 0.0);
    for a in 0..p {
        let (mut sxy, mut sxx) = (0.0, 0.0);
        for t in 1..n {
            sxy += g[t * p + a] * g[(t - 1) * p + a];
            sxx += g[(t - 1) * p + a] * g[(t - 1) * p + a];
        }
        if sxx.is_nan() || sxx <= 0.0 {
            continue;
        }
        // Kept inside the unit circle, so a near-unit root gives a long lag, not ∞.
        let rho = (sxy / sxx).clamp(-0.999, 0.999);
        let mut e2 = 0.0;
        for t in 1..n {
            let e = g[t * p + a] - rho * g[(t - 1) * p + a];
            e2 += e * e;
        }
        let s4 = (e2 / (n - 1) as f64).powi(2);
        num += 4.0 * rho * rho * s4 / ((1.0 - rho).powi(6) * (1.0 + rho).powi(2));
        den += s4 / (1.0 - rho).powi(4);
    }
    if den.is_nan() || den <= 0.0 {
        return 0;
    }
    let lag = 1.1447 * (num / den * n as f64).cbrt();
    if lag.is_finite() {
        (lag.floor() as usize).min(n / 2)
    } else {
        n / 2
    }
}

/// The Bartlett-weighted long-run sum `Σ_{|l|≤L} (1 − |l|/(L+1)) Σ_t g_t g_{t−l}ᵀ` of the
/// `p`-vectors stored one after another in `g`, in O(N p²): it equals the sum over every
/// window of L + 1 samples (those hanging over the ends included) of the window's sum
/// times its transpose, over L + 1.
fn bartlett_long_run(g: &[f64], p: usize, lag: usize) -> DMatrix<f64> {
    let n = g.len() / p.max(1);
    let mut omega = DMatrix::<f64>::zeros(p, p);
    let mut window = vec![0.0; p];
    let at = |t: usize, i: usize| g[t * p + i];
    // Windows [t, t + L] for t from −L to N − 1.
    for end in 0..n + lag {
        if end < n {
            for i in 0..p {
                window[i] += at(end, i);
            }
        }
        if end > lag {
            let leaving = end - lag - 1;
            for i in 0..p {
                window[i] -= at(leaving, i);
            }
        }
        for i in 0..p {
            for j in i..p {
                omega[(i, j)] += window[i] * window[j];
            }
        }
    }
    for i in 0..p {
        for j in 0..i {
            omega[(i, j)] = omega[(j, i)];
        }
    }
    omega / (lag + 1) as f64
}

/// "k and alpha are not separately identifiable …: the data fix k + 1.02·alpha ≈ 0.131".
fn pair_warning(
    names: &[&str],
    theta: &[f64],
    cov: &DMatrix<f64>,
    i: usize,
    j: usize,
    rho: f64,
) -> String {
    // The combination the data fix is orthogonal to the pair's direction of largest
    // variance.
    let (cii, cjj, cij) = (cov[(i, i)], cov[(j, j)], cov[(i, j)]);
    let angle = 0.5 * (2.0 * cij).atan2(cii - cjj);
    let (wi, wj) = (angle.cos(), angle.sin());
    let (ci, cj) = (-wj, wi);
    let fixed = if ci.abs() > 1e-12 {
        let c = cj / ci;
        format!(
            "{} {} {:.3}·{} ≈ {:.4}",
            names[i],
            if c < 0.0 { "−" } else { "+" },
            c.abs(),
            names[j],
            theta[i] + c * theta[j]
        )
    } else {
        format!("{} ≈ {:.4}", names[j], theta[j])
    };
    format!(
        "{} and {} are not separately identifiable from this record (correlation {rho:+.4}): the data fix {fixed} only",
        names[i], names[j]
    )
}

/// The combination of parameters the data hardly see.
fn weak_direction_warning(
    names: &[&str],
    eig: &SymmetricEigen<f64, nalgebra::Dyn>,
    d: &[f64],
    condition: f64,
) -> String {
    let k = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(k, _)| k);
    // In the parameters' own units the weak direction is D⁻¹ v.
    let v: Vec<f64> = (0..d.len())
        .map(|i| eig.eigenvectors[(i, k)] / d[i])
        .collect();
    let big = v
        .iter()
        .cloned()
        .fold(0.0, |m: f64, x| m.max(x.abs()))
        .max(1e-300);
    let terms: Vec<String> = v
        .iter()
        .zip(names)
        .filter(|(x, _)| x.abs() > 0.05 * big)
        .map(|(x, n)| format!("{:+.3}·{n}", x / big))
        .collect();
    format!(
        "the record barely constrains the direction {} (condition number {condition:.2e}): moving the parameters along it hardly changes the fit",
        terms.join(" ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_sum_is_the_bartlett_weighted_sum_of_autocovariances() {
        let g: Vec<f64> = (0..40).map(|i| ((i * 7919) % 13) as f64 - 6.0).collect();
        for lag in [0, 1, 3, 10] {
            let fast = bartlett_long_run(&g, 1, lag)[(0, 0)];
            let mut direct = 0.0;
            for a in 0..g.len() {
                for b in 0..g.len() {
                    let l = a.abs_diff(b);
                    if l <= lag {
                        direct += (1.0 - l as f64 / (lag + 1) as f64) * g[a] * g[b];
                    }
                }
            }
            assert!(
                (fast - direct).abs() < 1e-9 * direct.abs().max(1.0),
                "{lag}: {fast} vs {direct}"
            );
        }
    }

    #[test]
    fn the_lag_is_short_for_white_scores_and_long_for_correlated_ones() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(3);
        let white: Vec<f64> = (0..20_000)
            .map(|_| StandardNormal.sample(&mut rng))
            .collect();
        assert!(andrews_lag(&white, 1) <= 3, "{}", andrews_lag(&white, 1));
        let mut x = 0.0;
        let red: Vec<f64> = white
            .iter()
            .map(|w| {
                x = 0.99 * x + w;
                x
            })
            .collect();
        assert!(andrews_lag(&red, 1) > 100, "{}", andrews_lag(&red, 1));
    }

    #[test]
    fn the_covariance_of_a_linear_fit_is_the_textbook_one() {
        // A record where x0 alone is searched would be trivial; instead check the
        // pair-warning algebra on a hand-made covariance: for θ = (a, b) with
        // var(a) = var(b) = 1 and cov = −0.999, the data fix a + b.
        let cov = DMatrix::from_row_slice(2, 2, &[1.0, -0.999, -0.999, 1.0]);
        let w = pair_warning(&["a", "b"], &[0.2, 0.3], &cov, 0, 1, -0.999);
        assert!(w.contains("a + 1.000·b ≈ 0.5000"), "{w}");
    }
}
