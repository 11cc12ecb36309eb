//! The factorised frame: sparse Cholesky of the stiffness for static load cases, and
//! subspace iteration on the consistent mass for the lowest modes.

use super::*;

pub(super) struct Assembled {
    pub(super) free_index: Vec<usize>,
    pub(super) free: usize,
    pub(super) stiffness: CscMatrix<f64>,
    pub(super) mass: CscMatrix<f64>,
    pub(super) factor: CscCholesky<f64>,
}

/// A frame assembled and factorised, ready for load cases and modes.
pub struct FrameSolver {
    pub(super) assembled: Assembled,
}

impl FrameSolver {
    /// Number of free degrees of freedom.
    pub fn free_dofs(&self) -> usize {
        self.assembled.free
    }

    /// Static displacements (global vector, 3 per node; fixed DOFs are 0) under nodal
    /// loads given as `(node, [Fx N, Fy N, Mz N·mm])`.
    pub fn solve(&self, loads: &[(usize, [f64; 3])]) -> Vec<f64> {
        let a = &self.assembled;
        let mut f = DMatrix::zeros(a.free, 1);
        for &(node, load) in loads {
            for (d, value) in load.iter().enumerate() {
                let fi = a.free_index[DOF_PER_NODE * node + d];
                if fi != usize::MAX {
                    f[(fi, 0)] += value;
                }
            }
        }
        let x = a.factor.solve(&f);
        self.expand(x.column(0).iter().copied())
    }

    pub(super) fn expand(&self, free_values: impl Iterator<Item = f64>) -> Vec<f64> {
        let a = &self.assembled;
        let values: Vec<f64> = free_values.collect();
        a.free_index
            .iter()
            .map(|&fi| if fi == usize::MAX { 0.0 } else { values[fi] })
            .collect()
    }

    /// The `count` lowest modes, by subspace iteration on the stiffness factor with a
    /// Rayleigh–Ritz step (relative eigenvalue change below 1e-9).
    pub fn modes(&self, count: usize) -> Result<Vec<Mode>, FrameError> {
        let a = &self.assembled;
        let n = a.free;
        if count == 0 {
            return Ok(Vec::new());
        }
        if count > n {
            return Err(FrameError::TooFewDofs {
                wanted: count,
                available: n,
            });
        }
        let p = (2 * count).max(count + 6).min(n);
        // Start vectors (Bathe): the mass diagonal, then unit vectors at the degrees of
        // freedom with the largest mass-to-stiffness ratio.
        let mass_diag: Vec<f64> = (0..n).map(|i| diagonal(&a.mass, i)).collect();
        let mut ratio: Vec<(usize, f64)> = (0..n)
            .map(|i| {
                (
                    i,
                    mass_diag[i] / diagonal(&a.stiffness, i).max(f64::MIN_POSITIVE),
                )
            })
            .collect();
        ratio.sort_by(|x, y| y.1.total_cmp(&x.1));
        let mut x = DMatrix::zeros(n, p);
        for i in 0..n {
            x[(i, 0)] = mass_diag[i];
        }
        for (j, &(i, _)) in ratio.iter().take(p - 1).enumerate() {
            x[(i, j + 1)] = 1.0;
        }
        let mut previous = vec![0.0; count];
        const MAX_ITERATIONS: usize = 200;
        for _ in 0..MAX_ITERATIONS {
            let mx = &a.mass * &x;
            // Inverse iteration, then an orthonormal basis of the result (K⁻¹ M shrinks
            // everything by ω², so the columns are rescaled before they can underflow).
            let y = a.factor.solve(&mx).qr().q();
            let k_r = y.transpose() * (&a.stiffness * &y);
            let m_r = y.transpose() * (&a.mass * &y);
            let (values, vectors) = generalized_eigen(&symmetrize(k_r), &symmetrize(m_r))?;
            x = &y * vectors;
            let converged = values
                .iter()
                .take(count)
                .zip(&previous)
                .all(|(now, before)| ((now - before) / now).abs() < 1e-9);
            previous = values.iter().take(count).copied().collect();
            if converged {
                return Ok((0..count)
                    .map(|j| {
                        let mut shape = self.expand(x.column(j).iter().copied());
                        let scale = shape
                            .chunks(DOF_PER_NODE)
                            .map(|c| c[0].hypot(c[1]))
                            .fold(0.0, f64::max);
                        if scale > 0.0 {
                            shape.iter_mut().for_each(|v| *v /= scale);
                        }
                        Mode {
                            freq_hz: previous[j].max(0.0).sqrt() / std::f64::consts::TAU,
                            shape,
                        }
                    })
                    .collect());
            }
        }
        Err(FrameError::NoConvergence {
            iterations: MAX_ITERATIONS,
        })
    }
}

pub(super) fn diagonal(m: &CscMatrix<f64>, i: usize) -> f64 {
    m.get_entry(i, i).map(|e| e.into_value()).unwrap_or(0.0)
}

pub(super) fn symmetrize(a: DMatrix<f64>) -> DMatrix<f64> {
    (&a + a.transpose()) * 0.5
}

/// Eigenvalues (ascending) and M-orthonormal vectors of `K v = λ M v` for small dense
/// symmetric matrices with `M` positive definite.
pub(super) fn generalized_eigen(
    k: &DMatrix<f64>,
    m: &DMatrix<f64>,
) -> Result<(Vec<f64>, DMatrix<f64>), FrameError> {
    let chol = m.clone().cholesky().ok_or(FrameError::Mechanism)?;
    let l = chol.l();
    let l_inv = l.clone().try_inverse().ok_or(FrameError::Mechanism)?;
    let a = symmetrize(&l_inv * k * l_inv.transpose());
    let eig = SymmetricEigen::new(a);
    let mut order: Vec<usize> = (0..eig.eigenvalues.len()).collect();
    order.sort_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]));
    let values: Vec<f64> = order.iter().map(|&i| eig.eigenvalues[i]).collect();
    let z = DMatrix::from_columns(
        &order
            .iter()
            .map(|&i| eig.eigenvectors.column(i).into_owned())
            .collect::<Vec<DVector<f64>>>(),
    );
    Ok((values, l_inv.transpose() * z))
}
