//! Least squares with some coefficients held non-negative: the active-set method of
//! Lawson & Hanson (*Solving Least Squares Problems*, 1974, ch. 23), on the normal
//! equations `AᵀA θ = Aᵀb`, with unconstrained coefficients kept in the passive set from
//! the start. The systems here are small (a model's handful of coefficients over a long
//! record), so each passive-set solve is a Cholesky factorisation of a few rows.

use nalgebra::{DMatrix, DVector};

/// The coefficients minimising `|Aθ − b|²` with `θⱼ ≥ 0` where `constrained[j]`, from
/// `ata = AᵀA` and `atb = Aᵀb`. `None` if a passive set's system is singular.
pub fn nnls(ata: &DMatrix<f64>, atb: &DVector<f64>, constrained: &[bool]) -> Option<DVector<f64>> {
    let p = atb.len();
    // Scale to unit diagonal so that the tolerances speak of every column alike.
    let d: Vec<f64> = (0..p).map(|j| ata[(j, j)].sqrt().max(1e-300)).collect();
    let a = DMatrix::from_fn(p, p, |i, j| ata[(i, j)] / (d[i] * d[j]));
    let b = DVector::from_fn(p, |i, _| atb[i] / d[i]);
    let tol = 1e-12 * b.amax().max(1e-300);
    let mut passive: Vec<bool> = constrained.iter().map(|c| !c).collect();
    let solve = |passive: &[bool]| -> Option<DVector<f64>> {
        let idx: Vec<usize> = (0..p).filter(|&j| passive[j]).collect();
        let mut s = DVector::zeros(p);
        if idx.is_empty() {
            return Some(s);
        }
        let sub = DMatrix::from_fn(idx.len(), idx.len(), |i, j| a[(idx[i], idx[j])]);
        let rhs = DVector::from_fn(idx.len(), |i, _| b[idx[i]]);
        let sol = sub.cholesky()?.solve(&rhs);
        for (k, &j) in idx.iter().enumerate() {
            s[j] = sol[k];
        }
        Some(s)
    };
    let mut x = solve(&passive)?;
    // Start feasible: a free solve can leave constrained coefficients at 0 only.
    for j in 0..p {
        if constrained[j] {
            x[j] = 0.0;
        }
    }
    for _ in 0..3 * p + 10 {
        let w = &b - &a * &x;
        let Some(j) = (0..p)
            .filter(|&j| constrained[j] && !passive[j] && w[j] > tol)
            .max_by(|&i, &k| w[i].total_cmp(&w[k]))
        else {
            break;
        };
        passive[j] = true;
        loop {
            let s = solve(&passive)?;
            let bad: Vec<usize> = (0..p)
                .filter(|&i| constrained[i] && passive[i] && s[i] <= 0.0)
                .collect();
            if bad.is_empty() {
                x = s;
                break;
            }
            let step = bad
                .iter()
                .map(|&i| x[i] / (x[i] - s[i]))
                .fold(1.0f64, f64::min);
            x = &x + (&s - &x) * step;
            for i in 0..p {
                if constrained[i] && passive[i] && x[i] <= 1e-15 {
                    passive[i] = false;
                    x[i] = 0.0;
                }
            }
        }
    }
    Some(DVector::from_fn(p, |j, _| x[j] / d[j]))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Columns (1, t, t²) over t ∈ [0, 1] and a target whose unconstrained fit has a
    /// negative t coefficient: with t held non-negative, the answer is the best fit of
    /// (1, t²) alone, and the Kuhn–Tucker conditions hold.
    #[test]
    fn a_coefficient_that_would_go_negative_is_held_at_zero_and_the_rest_refit() {
        let t: Vec<f64> = (0..50).map(|i| i as f64 / 49.0).collect();
        let b: Vec<f64> = t.iter().map(|t| 1.0 - 0.8 * t + 2.0 * t * t).collect();
        let cols = |t: f64| [1.0, t, t * t];
        let mut ata = DMatrix::zeros(3, 3);
        let mut atb = DVector::zeros(3);
        for (ti, bi) in t.iter().zip(&b) {
            let c = cols(*ti);
            for i in 0..3 {
                atb[i] += c[i] * bi;
                for j in 0..3 {
                    ata[(i, j)] += c[i] * c[j];
                }
            }
        }
        let free = nnls(&ata, &atb, &[false, false, false]).unwrap();
        assert!((free[1] + 0.8).abs() < 1e-9, "{free}");
        let held = nnls(&ata, &atb, &[false, true, false]).unwrap();
        assert_eq!(held[1], 0.0);
        // The reduced problem's solution.
        let sub =
            DMatrix::from_row_slice(2, 2, &[ata[(0, 0)], ata[(0, 2)], ata[(2, 0)], ata[(2, 2)]]);
        let r = sub
            .cholesky()
            .unwrap()
            .solve(&DVector::from_vec(vec![atb[0], atb[2]]));
        assert!((held[0] - r[0]).abs() < 1e-9 && (held[2] - r[1]).abs() < 1e-9);
        // Kuhn–Tucker: the gradient along the held coefficient points outward.
        let grad = &atb - &ata * &held;
        assert!(grad[1] <= 1e-9, "{grad}");
    }
}
