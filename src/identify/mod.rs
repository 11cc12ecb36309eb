//! Identification: fitting the Bouc–Wen model (SPEC §3) to a recorded sweep with the
//! paper's HGAPSO (SPEC §4) and its baselines.
//!
//! The seams follow argmin: a [`problem::Problem`] (a cost over a box), a
//! [`solver::Solver`] that steps one generation, an [`solver::Executor`] that owns the
//! loop and its stop rules, and [`solver::Observer`]s that see every generation (the GUI
//! streams them; the CLI draws a progress bar). [`fit::fit`] ties them together with the
//! local refinement of [`refine`]. Everything is seeded; population costs are computed
//! in parallel (rayon) but never depend on the split, so results do not depend on the
//! thread count. Knows nothing of the GUI or the stage.

#[cfg(target_arch = "x86_64")]
pub mod avx2;
pub mod baselines;
pub mod classes;
pub mod error;
pub mod fit;
pub mod hgapso;
pub mod initial_state;
pub mod levenberg;
pub mod nnls;
pub mod prandtl_ishlinskii;
pub mod problem;
pub mod refine;
pub mod solver;
pub mod synth;
pub mod uncertainty;

pub use error::IdentifyError;
pub use fit::{FitResult, FitSettings, Method, fit, problem_for};
pub use initial_state::InitialState;
pub use problem::{BoucWenProblem, BoundaryHandling, Bounds, FreeParams, Problem};
pub use solver::{Executor, Observer, Outcome, Progress, Solver, StopRules, Termination};
pub use uncertainty::Uncertainty;
