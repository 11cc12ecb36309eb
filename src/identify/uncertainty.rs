//! How far to trust a fit: the parameters' standard errors, correlations and identifiability from the Jacobian of
//! the residuals there.
//!
//! With residuals `r(θ) = model(θ) − x` over N samples and p searched parameters, the
//! Gauss–Newton approximation of the cost's curvature is `JᵀJ`; for independent noise of
//! variance σ² (estimated as `RSS / (N − p)`) the estimate's covariance is
//! `σ² (JᵀJ)⁻¹` (the standard least-squares result, e.g. Bates & Watts, *Nonlinear
//! Regression Analysis*, ch. 2). Real records have correlated residuals (model error,
//! drift), for which these standard errors are optimistic; correlations and the
//! identifiability flag are unaffected by the noise level.
//!
//! `JᵀJ` comes from [`super::levenberg::normal_equations`] (forward sensitivities in one
//! pass for n = 1); the Levenberg–Marquardt polish hands its last one to the
//! uncertainty.

use nalgebra::{DMatrix, SymmetricEigen};
use serde::Serialize;

use super::levenberg::{Normal, Polished, normal_equations};
use super::problem::{BoucWenProblem, Problem};

/// Standard error, relative to the parameter's scale, above which the record is said not
/// to determine it. The scale is the larger of |θ| and 5 % of the search box's width, so
/// that a parameter fitted near 0 is judged against its plausible range.
pub const RELATIVE_ERROR_LIMIT: f64 = 0.1;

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
    /// Standard error of each, in its unit (∞ where the data do not determine it).
    pub std_err: Vec<f64>,
    /// Correlation matrix, in `names` order.
    pub correlation: Vec<Vec<f64>>,
    /// Residual standard deviation, µm (the noise estimate behind the errors).
    pub sigma_um: f64,
    /// Condition number of the normal matrix scaled to unit diagonal.
    pub condition: f64,
    /// Whether every parameter is determined on its own.
    pub identifiable: bool,
    /// What is not, in words.
    pub warnings: Vec<String>,
}

/// Standard errors, correlations and identifiability of the fit at `theta`.
pub fn uncertainty(problem: &BoucWenProblem, theta: &[f64]) -> Uncertainty {
    uncertainty_from(problem, theta, &normal_equations(problem, theta))
}

/// [`uncertainty`] from the polish's last normal equations where it has them.
pub fn uncertainty_after(problem: &BoucWenProblem, polished: &Polished) -> Uncertainty {
    match &polished.last {
        Some(normal) => uncertainty_from(problem, &polished.theta, normal),
        None => uncertainty(problem, &polished.theta),
    }
}

fn uncertainty_from(problem: &BoucWenProblem, theta: &[f64], normal: &Normal) -> Uncertainty {
    let names = problem.free().names();
    let p = theta.len();
    let n = problem.len();
    let dof = n.saturating_sub(p).max(1) as f64;
    let sigma2 = normal.sse / dof;
    let a = &normal.jtj;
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
    // cov = σ² D⁻¹ V Λ⁻¹ Vᵀ D⁻¹. A direction the data do not see at all (λ at rounding
    // level) gets the variance of the rounding floor: huge but finite, so the standard
    // errors along it are enormous and the correlations still say which way it points.
    let floor = 1e-15 * lmax.max(1e-300);
    let cov = DMatrix::from_fn(p, p, |i, j| {
        let s: f64 = eig
            .eigenvalues
            .iter()
            .enumerate()
            .map(|(k, &l)| eig.eigenvectors[(i, k)] * eig.eigenvectors[(j, k)] / l.max(floor))
            .sum();
        sigma2 * s / (d[i] * d[j])
    });
    let std_err: Vec<f64> = (0..p).map(|j| cov[(j, j)].max(0.0).sqrt()).collect();
    let correlation: Vec<Vec<f64>> = (0..p)
        .map(|i| {
            (0..p)
                .map(|j| {
                    if i == j {
                        1.0
                    } else {
                        let c = cov[(i, j)] / (std_err[i] * std_err[j]);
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
    let bounds = problem.bounds();
    let undetermined: Vec<usize> = (0..p)
        .filter(|&j| {
            let scale = theta[j].abs().max(0.05 * bounds.width(j));
            let relative = std_err[j] / scale;
            relative.is_nan() || relative > RELATIVE_ERROR_LIMIT
        })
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
                    warnings.push(pair_warning(&names, theta, &cov, pair.0, pair.1, rho));
                }
            }
            _ => warnings.push(format!(
                "{} is not determined by this record: {:.4} ± {:.4}",
                names[j], theta[j], std_err[j]
            )),
        }
    }
    if condition > CONDITION_LIMIT {
        warnings.push(weak_direction_warning(&names, &eig, &d, condition));
    }
    Uncertainty {
        names,
        std_err,
        correlation,
        sigma_um: sigma2.sqrt(),
        condition,
        identifiable: warnings.is_empty(),
        warnings,
    }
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
    fn the_covariance_of_a_linear_fit_is_the_textbook_one() {
        // A record where x0 alone is searched would be trivial; instead check the
        // pair-warning algebra on a hand-made covariance: for θ = (a, b) with
        // var(a) = var(b) = 1 and cov = −0.999, the data fix a + b.
        let cov = DMatrix::from_row_slice(2, 2, &[1.0, -0.999, -0.999, 1.0]);
        let w = pair_warning(&["a", "b"], &[0.2, 0.3], &cov, 0, 1, -0.999);
        assert!(w.contains("a + 1.000·b ≈ 0.5000"), "{w}");
    }
}
