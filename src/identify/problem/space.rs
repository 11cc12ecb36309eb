//! The search space every identification solver works in: the box and how a solver
//! treats its walls, the [`Problem`] seam, and which Bouc–Wen parameters are searched.

use super::*;

/// How a candidate that leaves the box is brought back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BoundaryHandling {
    /// Mirror it back in at the bound it crossed (repeatedly, for large steps).
    #[default]
    Reflect,
    /// Draw the offending coordinate afresh, uniformly inside the box.
    Resample,
}

/// A search box: `lower[i] ≤ x[i] ≤ upper[i]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Bounds {
    lower: Vec<f64>,
    upper: Vec<f64>,
}

impl Bounds {
    /// A box; every lower bound must be finite and below its upper bound.
    pub fn new(lower: Vec<f64>, upper: Vec<f64>) -> Result<Self, IdentifyError> {
        if lower.len() != upper.len() || lower.is_empty() {
            return Err(IdentifyError::BoundsShape {
                lower: lower.len(),
                upper: upper.len(),
            });
        }
        for (i, (&l, &u)) in lower.iter().zip(&upper).enumerate() {
            if !(l.is_finite() && u.is_finite() && l < u) {
                return Err(IdentifyError::BoundInterval {
                    index: i,
                    lower: l,
                    upper: u,
                });
            }
        }
        Ok(Self { lower, upper })
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.lower.len()
    }

    /// Lower bounds.
    pub fn lower(&self) -> &[f64] {
        &self.lower
    }

    /// Upper bounds.
    pub fn upper(&self) -> &[f64] {
        &self.upper
    }

    /// Width of each interval.
    pub fn width(&self, i: usize) -> f64 {
        self.upper[i] - self.lower[i]
    }

    /// A uniformly random point.
    pub fn sample(&self, rng: &mut impl rand::Rng, out: &mut [f64]) {
        for (i, x) in out.iter_mut().enumerate() {
            *x = rng.random_range(self.lower[i]..self.upper[i]);
        }
    }

    /// Brings `x` back into the box.
    pub fn apply(&self, x: &mut [f64], handling: BoundaryHandling, rng: &mut impl rand::Rng) {
        for (i, xi) in x.iter_mut().enumerate() {
            let (lo, hi) = (self.lower[i], self.upper[i]);
            if *xi >= lo && *xi <= hi {
                continue;
            }
            if !xi.is_finite() {
                *xi = rng.random_range(lo..hi);
                continue;
            }
            match handling {
                BoundaryHandling::Resample => *xi = rng.random_range(lo..hi),
                BoundaryHandling::Reflect => {
                    // Unfold the real line onto [lo, hi] by mirror images.
                    let w = hi - lo;
                    let mut r = (*xi - lo).rem_euclid(2.0 * w);
                    if r > w {
                        r = 2.0 * w - r;
                    }
                    *xi = lo + r;
                }
            }
        }
    }
}

/// A cost to minimise over a box.
pub trait Problem: Sync {
    /// The search box (its dimension is the problem's).
    fn bounds(&self) -> &Bounds;

    /// The cost of one candidate. Non-finite results are treated as +∞ by solvers.
    fn cost(&self, x: &[f64]) -> f64;

    /// Costs of many candidates stored row by row in `xs` (`dim` values each) into
    /// `out`. The default evaluates them in parallel one by one; a problem can do better.
    /// Each candidate's cost must not depend on how the batch is split, so results are
    /// the same whatever the thread count.
    fn costs(&self, xs: &[f64], out: &mut [f64]) {
        let dim = self.bounds().dim();
        out.par_iter_mut()
            .zip(xs.par_chunks(dim))
            .for_each(|(c, x)| *c = sanitize(self.cost(x)));
    }
}

/// Non-finite costs become +∞ so comparisons stay total.
pub fn sanitize(c: f64) -> f64 {
    if c.is_finite() { c } else { f64::INFINITY }
}

/// Which Bouc–Wen parameters are searched; the rest are fixed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FreeParams {
    /// Search x0 (else it is `x0_um`).
    pub fit_x0: bool,
    /// Search n (else it is `n`).
    pub fit_n: bool,
    /// x0 when not searched, µm.
    pub x0_um: f64,
    /// n when not searched.
    pub n: f64,
    /// The hysteretic state at the first sample: searched (`h0`, the default) or assumed.
    pub initial: InitialState,
    /// The asymmetric Bouc–Wen class: an input-function term δ·u² beside k·u, searched
    /// as `delta` (µm/V²); see [`super::classes`].
    pub asymmetric: bool,
}

impl Default for FreeParams {
    /// k, α, β, γ, x0 and the starting state h0 searched, n = 1. x0 is searched because a
    /// rig's sensor is zeroed wherever it was zeroed, and h0 because a record can begin
    /// in any state the stack can be in (issue 29).
    fn default() -> Self {
        Self {
            fit_x0: true,
            fit_n: false,
            x0_um: 0.0,
            n: 1.0,
            initial: InitialState::Free,
            asymmetric: false,
        }
    }
}

impl FreeParams {
    /// Names of the searched coordinates, in order: k, alpha, beta, gamma, then x0, h0,
    /// n and delta where searched.
    pub fn names(&self) -> Vec<&'static str> {
        let mut names = vec!["k", "alpha", "beta", "gamma"];
        if self.fit_x0 {
            names.push("x0");
        }
        if self.initial == InitialState::Free {
            names.push("h0");
        }
        if self.fit_n {
            names.push("n");
        }
        if self.asymmetric {
            names.push("delta");
        }
        names
    }

    /// Where delta sits in a search vector (`None` unless asymmetric).
    pub fn delta_index(&self) -> Option<usize> {
        self.asymmetric.then(|| {
            4 + usize::from(self.fit_x0)
                + usize::from(self.initial == InitialState::Free)
                + usize::from(self.fit_n)
        })
    }

    /// The asymmetry δ of a search vector, µm/V² (0 unless asymmetric).
    pub fn delta_um_per_v2(&self, v: &[f64]) -> f64 {
        self.delta_index()
            .and_then(|i| v.get(i).copied())
            .unwrap_or(0.0)
    }

    /// Where h0 sits in a search vector (`None` unless it is searched).
    pub fn h0_index(&self) -> Option<usize> {
        (self.initial == InitialState::Free).then_some(4 + usize::from(self.fit_x0))
    }

    /// The searched starting state of a search vector, µm (`None` unless searched).
    pub fn h0_um(&self, v: &[f64]) -> Option<f64> {
        self.h0_index().and_then(|i| v.get(i).copied())
    }

    /// The full parameter set a search vector stands for (the start aside: see
    /// [`Self::h0_um`]).
    pub fn params(&self, v: &[f64]) -> BoucWenParams {
        let x0_um = if self.fit_x0 {
            v.get(4).copied().unwrap_or(self.x0_um)
        } else {
            self.x0_um
        };
        let n_index = 4 + usize::from(self.fit_x0) + usize::from(self.h0_index().is_some());
        let n = if self.fit_n {
            v.get(n_index).copied().unwrap_or(self.n)
        } else {
            self.n
        };
        BoucWenParams {
            k_um_per_v: v[0],
            alpha_um_per_v: v[1],
            beta_per_v: v[2],
            gamma_per_v: v[3],
            n,
            x0_um,
        }
    }

    /// The search vector of a parameter set starting at `h0_um` (ignored unless h0 is
    /// searched).
    pub fn vector(&self, p: &BoucWenParams, h0_um: f64) -> Vec<f64> {
        self.vector_with(p, h0_um, 0.0)
    }

    /// [`Self::vector`] with the asymmetry `delta_um_per_v2` (ignored unless asymmetric).
    pub fn vector_with(&self, p: &BoucWenParams, h0_um: f64, delta_um_per_v2: f64) -> Vec<f64> {
        let mut v = vec![p.k_um_per_v, p.alpha_um_per_v, p.beta_per_v, p.gamma_per_v];
        if self.fit_x0 {
            v.push(p.x0_um);
        }
        if self.initial == InitialState::Free {
            v.push(h0_um);
        }
        if self.fit_n {
            v.push(p.n);
        }
        if self.asymmetric {
            v.push(delta_um_per_v2);
        }
        v
    }
}
