//! One call from a recorded sweep to a fitted Bouc–Wen model: the global search by the
//! chosen method, then the local refinement.

use super::error::IdentifyError;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use serde::Serialize;

use super::baselines::{De, Ga, Pso};
use super::hgapso::Hgapso;
use super::initial_state::InitialState;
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
    /// Keep the search box as a wall: never widen it along a bound the best point ends on.
    pub strict_bounds: bool,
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
            strict_bounds: false,
        }
    }
}

/// A fitted model and how it was found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitResult {
    /// The fitted parameters.
    pub params: BoucWenParams,
    /// The model's hysteretic state at the record's first sample, µm (searched, or as
    /// assumed by [`Self::initial_state`]).
    pub h0_um: f64,
    /// The range of states the fitted model can reach, µm: h0 lies inside it.
    pub h0_range_um: (f64, f64),
    /// The asymmetric class's input-function term δ (x gains δ·u²), µm/V²; 0 for
    /// classic Bouc–Wen.
    pub delta_um_per_v2: f64,
    /// How the starting state was taken.
    pub initial_state: InitialState,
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
    /// Bounds of the search box the search ended on: widened ones, and any the final
    /// point still sits on.
    pub bound_warnings: Vec<String>,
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

/// Times the search box is widened along a bound the best point ends on before the fit
/// is reported as it stands.
pub const MAX_WIDENINGS: usize = 2;

/// A coordinate within this share of its box's width of a bound is on it.
const ON_BOUND: f64 = 1e-6;

/// Fits a problem. Observers see every generation of the global search; the cancel flag
/// stops it (the refinement is then skipped).
///
/// The box is where the search starts, not a wall: when the best point ends on a bound
/// (and [`FitSettings::strict_bounds`] is off) the box is widened along that bound and the
/// fit runs again from the widened box, with the previous best among the starts, at most
/// [`MAX_WIDENINGS`] times. A bound the final point still sits on is named in
/// [`FitResult::bound_warnings`].
pub fn fit(
    problem: &BoucWenProblem,
    settings: &FitSettings,
    observers: &mut [&mut dyn Observer],
    cancel: Option<Arc<AtomicBool>>,
) -> Result<FitResult, IdentifyError> {
    let start = std::time::Instant::now();
    let mut round = fit_round(problem, settings, observers, cancel.clone(), None)?;
    let mut notes = Vec::new();
    let mut widened: Option<BoucWenProblem> = None;
    for _ in 0..MAX_WIDENINGS {
        let current = widened.as_ref().unwrap_or(problem);
        let hits = bounds_hit(current, &round.theta);
        if settings.strict_bounds || hits.is_empty() || round.cancelled {
            break;
        }
        let Some(bounds) = widen(current, &hits) else {
            break;
        };
        for hit in &hits {
            notes.push(format!(
                "{} ended on its {} bound {:.6} of the search box; the box was widened to {:.6}..{:.6} and the fit run again",
                hit.name,
                hit.side(),
                hit.value,
                bounds.lower()[hit.index],
                bounds.upper()[hit.index],
            ));
        }
        let next = current.rebounded(bounds)?;
        let previous = round.theta.clone();
        round = fit_round(&next, settings, observers, cancel.clone(), Some(previous))?;
        widened = Some(next);
    }
    let last = widened.as_ref().unwrap_or(problem);
    let mut bound_warnings = notes;
    for hit in bounds_hit(last, &round.theta) {
        bound_warnings.push(format!(
            "{} sits on the {} bound {:.6} of the search box{}: the best point may lie beyond it",
            hit.name,
            hit.side(),
            hit.value,
            if settings.strict_bounds {
                " (--strict-bounds)"
            } else {
                ""
            }
        ));
    }
    let bounds = last.bounds();
    let (params, h0_um) = last.decode(&round.theta);
    let h_max = super::initial_state::envelope_um(&params);
    // Beyond the envelope by more than its own uncertainty (a saturated start fitted
    // through noise lands a hair either side of it).
    let h0_se = round
        .uncertainty
        .as_ref()
        .and_then(|u| {
            u.names
                .iter()
                .position(|n| *n == "h0")
                .map(|i| u.std_err[i])
        })
        .unwrap_or(0.0);
    if h0_um.abs() > h_max * (1.0 + 1e-9) + 3.0 * h0_se {
        bound_warnings.push(format!(
            "h0 {h0_um:.4} µm lies outside the states the fitted model can reach (±{h_max:.4} µm): the model relaxes onto its envelope within the record"
        ));
    }
    Ok(FitResult {
        params,
        h0_um,
        h0_range_um: envelope_range(&params),
        delta_um_per_v2: last.free().delta_um_per_v2(&round.theta),
        initial_state: last.free().initial,
        rmse_um: round.rmse_um,
        global_rmse_um: round.global_rmse_um,
        evaluations: round.evaluations,
        refine_evaluations: round.refine_evaluations,
        generations: round.generations,
        wall_s: start.elapsed().as_secs_f64(),
        method: settings.method,
        seed: settings.seed,
        termination: round.termination,
        bounds: bounds
            .lower()
            .iter()
            .copied()
            .zip(bounds.upper().iter().copied())
            .collect(),
        names: last.free().names(),
        history: round.history,
        uncertainty: round.uncertainty,
        bound_warnings,
    })
}

/// The range of states the fitted model can reach, µm (±∞ where a branch does not
/// saturate).
fn envelope_range(p: &BoucWenParams) -> (f64, f64) {
    let h = super::initial_state::envelope_um(p);
    (-h, h)
}

/// One search and its refinement over one box.
struct Round {
    theta: Vec<f64>,
    rmse_um: f64,
    global_rmse_um: f64,
    evaluations: usize,
    refine_evaluations: usize,
    generations: usize,
    termination: Termination,
    history: Vec<f64>,
    uncertainty: Option<super::Uncertainty>,
    cancelled: bool,
}

fn fit_round(
    problem: &BoucWenProblem,
    settings: &FitSettings,
    observers: &mut [&mut dyn Observer],
    cancel: Option<Arc<AtomicBool>>,
    previous: Option<Vec<f64>>,
) -> Result<Round, IdentifyError> {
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
    let mut outcome = exec.run();
    if let Some(p) = previous {
        // The last box's best, which lies inside this wider one, races with the rest.
        outcome.finalists.push(p);
    }
    let cancelled = outcome.termination == Termination::Cancelled;
    let refined = settings.refine && !cancelled;
    let (theta, rmse_um, refine_evaluations, uncertainty) = if refined {
        // Levenberg–Marquardt, on one-pass sensitivities where the model has them, straight
        // from the global search's finalists (raced: a few steps each, then the best one
        // on); otherwise Nelder–Mead first (there are no cheap derivatives to follow from
        // far away). LM only keeps steps that lower the cost, and its last normal
        // equations give the uncertainty.
        let (polished, start_theta, start_rmse, nm_passes) =
            if levenberg::has_sensitivities(problem) {
                let p = levenberg::race(problem, &outcome.finalists)
                    .unwrap_or_else(|| levenberg::polish(problem, &outcome.best));
                (p, outcome.best.clone(), outcome.best_cost, 0)
            } else {
                let r = refine(problem, &outcome.best, &NelderMead::default());
                (
                    levenberg::polish(problem, &r.theta),
                    r.theta,
                    r.rmse_um,
                    r.evaluations,
                )
            };
        let passes = nm_passes + polished.passes;
        if polished.rmse_um < start_rmse {
            let unc = super::uncertainty::uncertainty(problem, &polished.theta);
            (polished.theta, polished.rmse_um, passes, Some(unc))
        } else {
            let unc = super::uncertainty::uncertainty(problem, &start_theta);
            (start_theta, start_rmse, passes, Some(unc))
        }
    } else {
        (outcome.best.clone(), outcome.best_cost, 0, None)
    };
    Ok(Round {
        theta,
        rmse_um,
        global_rmse_um: outcome.best_cost,
        evaluations: outcome.evaluations + refine_evaluations,
        refine_evaluations,
        generations: outcome.generations,
        termination: outcome.termination,
        history: outcome.history,
        uncertainty,
        cancelled,
    })
}

/// A searched coordinate that ended on a bound of the box.
struct BoundHit {
    index: usize,
    name: &'static str,
    upper: bool,
    value: f64,
}

impl BoundHit {
    fn side(&self) -> &'static str {
        if self.upper { "upper" } else { "lower" }
    }
}

/// The coordinates of `theta` on a bound of the problem's box.
fn bounds_hit(problem: &BoucWenProblem, theta: &[f64]) -> Vec<BoundHit> {
    let bounds = problem.bounds();
    let names = problem.free().names();
    let mut hits = Vec::new();
    for (i, &t) in theta.iter().enumerate() {
        let (lo, hi) = (bounds.lower()[i], bounds.upper()[i]);
        let tol = ON_BOUND * (hi - lo);
        let name = names.get(i).copied().unwrap_or("?");
        if t <= lo + tol {
            hits.push(BoundHit {
                index: i,
                name,
                upper: false,
                value: lo,
            });
        } else if t >= hi - tol {
            hits.push(BoundHit {
                index: i,
                name,
                upper: true,
                value: hi,
            });
        }
    }
    hits
}

/// The box widened by its width along each bound hit, short of the model's own limits
/// (k > 0, n ≥ 1). `None` when no bound can move.
fn widen(problem: &BoucWenProblem, hits: &[BoundHit]) -> Option<Bounds> {
    let bounds = problem.bounds();
    let mut lower = bounds.lower().to_vec();
    let mut upper = bounds.upper().to_vec();
    let mut moved = false;
    for hit in hits {
        let i = hit.index;
        let w = bounds.width(i);
        if hit.upper {
            upper[i] += w;
            moved = true;
        } else {
            let floor = match hit.name {
                "k" => lower[i] * 0.1,
                "n" => 1.0,
                _ => f64::NEG_INFINITY,
            };
            let to = (lower[i] - w).max(floor);
            if to < lower[i] {
                lower[i] = to;
                moved = true;
            }
        }
    }
    if !moved {
        return None;
    }
    Bounds::new(lower, upper).ok()
}
