//! One call from a recorded sweep to a fitted Bouc–Wen model: the global search by the
//! chosen method, then the local refinement.

use super::error::IdentifyError;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use serde::Serialize;

use super::baselines::{De, Ga, Pso};
use super::hgapso::Hgapso;
use super::levenberg;
use super::problem::{BoucWenProblem, Bounds, FreeParams, Problem, default_bounds};
use super::refine::{NelderMead, refine};
use super::solver::{Executor, Observer, Solver, StopRules, Termination};
use crate::hysteresis::{BoucWenParams, Discretisation};

/// The global optimiser.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The paper's hybrid GA/PSO (SPEC §4).
    #[default]
    Hgapso,
    /// Plain real-coded GA.
    Ga,
    /// Plain particle swarm.
    Pso,
    /// Differential evolution.
    De,
}

impl Method {
    /// Every method.
    pub const ALL: [Method; 4] = [Method::Hgapso, Method::Ga, Method::Pso, Method::De];

    /// The lower-case name used on the command line and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Method::Hgapso => "hgapso",
            Method::Ga => "ga",
            Method::Pso => "pso",
            Method::De => "de",
        }
    }

    /// The solver with `population` candidates.
    pub fn solver(self, population: usize) -> Box<dyn Solver> {
        match self {
            Method::Hgapso => Box::new(Hgapso::new(population)),
            Method::Ga => Box::new(Ga::new(population)),
            Method::Pso => Box::new(Pso::new(population)),
            Method::De => Box::new(De::new(population)),
        }
    }
}

crate::choice::named_choice!(Method, "method", &Method::ALL);

/// Everything that shapes a fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FitSettings {
    /// Global optimiser.
    pub method: Method,
    /// Seed of the run.
    pub seed: u64,
    /// Population size.
    pub population: usize,
    /// Stop rules of the global search.
    pub stop: StopRules,
    /// Run the local refinement afterwards.
    pub refine: bool,
    /// Which parameters are searched.
    pub free: FreeParams,
    /// Search box; `None` derives it from the data.
    pub bounds: Option<Bounds>,
    /// How the model is stepped (exact by default; the paper's explicit form for
    /// comparison).
    pub discretisation: Discretisation,
}

impl Default for FitSettings {
    fn default() -> Self {
        Self {
            method: Method::Hgapso,
            seed: 1,
            population: 48,
            // Levenberg–Marquardt on the sensitivities converges from anywhere in the
            // right basin, and it races the search's finalists, so the global search only
            // has to find the basin: 8 generations (about 430 evaluations) reach the noise
            // floor on 40 of 40 seeds of the reference sweep, and so do 6 (issue 18's
            // note has the figures).
            stop: StopRules {
                max_generations: 8,
                stall_generations: 8,
                stall_tolerance: 1e-3,
                target_cost: None,
                max_wall: None,
            },
            refine: true,
            free: FreeParams::default(),
            bounds: None,
            discretisation: Discretisation::Exact,
        }
    }
}

/// A fitted model and how it was found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitResult {
    /// The fitted parameters.
    pub params: BoucWenParams,
    /// RMSE of the fitted model on the sweep, µm.
    pub rmse_um: f64,
    /// RMSE at the end of the global search, before refinement, µm.
    pub global_rmse_um: f64,
    /// Cost evaluations (passes over the data), global search plus refinement.
    pub evaluations: usize,
    /// Of which in the refinement.
    pub refine_evaluations: usize,
    /// Generations of the global search.
    pub generations: usize,
    /// Wall time, s.
    pub wall_s: f64,
    /// The global method.
    pub method: Method,
    /// The seed.
    pub seed: u64,
    /// Why the global search stopped.
    pub termination: Termination,
    /// The search box used: (lower, upper) per searched parameter, in `names` order.
    pub bounds: Vec<(f64, f64)>,
    /// Names of the searched parameters.
    pub names: Vec<&'static str>,
    /// Best cost after each generation of the global search, µm.
    pub history: Vec<f64>,
    /// Standard errors, correlations and identifiability at the optimum (after the
    /// refinement; `None` without one).
    pub uncertainty: Option<super::Uncertainty>,
}

/// Builds the problem for a sweep (deriving the bounds unless given).
pub fn problem_for(
    u_v: &[f64],
    x_um: &[f64],
    settings: &FitSettings,
) -> Result<BoucWenProblem, IdentifyError> {
    let bounds = match &settings.bounds {
        Some(b) => b.clone(),
        None => default_bounds(u_v, x_um, &settings.free)?,
    };
    Ok(
        BoucWenProblem::new(u_v.to_vec(), x_um.to_vec(), settings.free, bounds)?
            .with_discretisation(settings.discretisation),
    )
}

/// Fits a problem. Observers see every generation of the global search; the cancel flag
/// stops it (the refinement is then skipped).
pub fn fit(
    problem: &BoucWenProblem,
    settings: &FitSettings,
    observers: &mut [&mut dyn Observer],
    cancel: Option<Arc<AtomicBool>>,
) -> Result<FitResult, IdentifyError> {
    let start = std::time::Instant::now();
    let solver = settings.method.solver(settings.population);
    let mut exec = Executor::new(problem, solver)
        .with_stop_rules(settings.stop.clone())?
        .with_seed(settings.seed);
    for obs in observers.iter_mut() {
        exec = exec.with_observer(&mut **obs);
    }
    if let Some(c) = cancel {
        exec = exec.with_cancel(c);
    }
    let outcome = exec.run();
    let global = problem.free().params(&outcome.best);
    let refined = settings.refine && outcome.termination != Termination::Cancelled;
    let (params, rmse_um, refine_evaluations, uncertainty) = if refined {
        // Levenberg–Marquardt, on one-pass sensitivities where the model has them, straight
        // from the global search's finalists (raced: a few steps each, then the best one
        // on); otherwise Nelder–Mead first (there are no cheap derivatives to follow from
        // far away). LM only keeps steps that lower the cost, and its last normal
        // equations give the uncertainty.
        let (polished, start_params, start_rmse, nm_passes) =
            if levenberg::has_sensitivities(problem) {
                let p = levenberg::race(problem, &outcome.finalists)
                    .unwrap_or_else(|| levenberg::polish(problem, &outcome.best));
                (p, global, outcome.best_cost, 0)
            } else {
                let r = refine(problem, &outcome.best, &NelderMead::default());
                let start = problem.free().vector(&r.params);
                (
                    levenberg::polish(problem, &start),
                    r.params,
                    r.rmse_um,
                    r.evaluations,
                )
            };
        let unc = super::uncertainty::uncertainty_after(problem, &polished);
        let passes = nm_passes + polished.passes;
        if polished.rmse_um < start_rmse {
            let p = problem.free().params(&polished.theta);
            (p, polished.rmse_um, passes, Some(unc))
        } else {
            (start_params, start_rmse, passes, Some(unc))
        }
    } else {
        (global, outcome.best_cost, 0, None)
    };
    let bounds = problem.bounds();
    Ok(FitResult {
        params,
        rmse_um,
        global_rmse_um: outcome.best_cost,
        evaluations: outcome.evaluations + refine_evaluations,
        refine_evaluations,
        generations: outcome.generations,
        wall_s: start.elapsed().as_secs_f64(),
        method: settings.method,
        seed: settings.seed,
        termination: outcome.termination,
        bounds: bounds
            .lower()
            .iter()
            .copied()
            .zip(bounds.upper().iter().copied())
            .collect(),
        names: problem.free().names(),
        history: outcome.history,
        uncertainty,
    })
}
