//! The optimiser seams, after argmin: a [`Solver`] steps one generation at a time on a
//! [`Problem`]; the [`Executor`] owns the loop, applies the [`StopRules`] and the cancel
//! flag, and shows every generation to the [`Observer`]s, which may also stop the run.
//!
//! Randomness comes from one seeded generator owned by the executor and drawn only on
//! the executor's thread; populations are evaluated in parallel but each candidate's
//! cost does not depend on the split, so the same seed gives the same result whatever
//! the thread count (the wall-time stop rule is the one exception, by its nature).

use super::error::IdentifyError;
use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

use super::problem::{Problem, sanitize};

/// The generator every solver draws from.
pub type Rng = Xoshiro256PlusPlus;

/// A population: `len` candidates of `dim` coordinates each, stored row by row, with
/// their costs.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Population {
    /// Coordinates, row by row.
    pub positions: Vec<f64>,
    /// One cost per candidate.
    pub costs: Vec<f64>,
    /// Coordinates per candidate.
    pub dim: usize,
}

impl Population {
    /// Number of candidates.
    pub fn len(&self) -> usize {
        self.costs.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.costs.is_empty()
    }

    /// Candidate `i`'s coordinates.
    pub fn get(&self, i: usize) -> &[f64] {
        &self.positions[i * self.dim..(i + 1) * self.dim]
    }

    /// Candidate `i`'s coordinates, mutable.
    pub fn get_mut(&mut self, i: usize) -> &mut [f64] {
        &mut self.positions[i * self.dim..(i + 1) * self.dim]
    }

    /// Indices sorted by cost, best first (ties by index, so the order is deterministic).
    pub fn ranking(&self) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..self.len()).collect();
        idx.sort_by(|&a, &b| self.costs[a].total_cmp(&self.costs[b]).then(a.cmp(&b)));
        idx
    }

    /// Mean of the finite costs.
    pub fn mean_cost(&self) -> f64 {
        let finite: Vec<f64> = self
            .costs
            .iter()
            .copied()
            .filter(|c| c.is_finite())
            .collect();
        if finite.is_empty() {
            f64::INFINITY
        } else {
            finite.iter().sum::<f64>() / finite.len() as f64
        }
    }

    /// Diversity: the mean over coordinates of the population's standard deviation,
    /// each as a fraction of the search interval's width (0 when collapsed).
    pub fn diversity(&self, widths: &[f64]) -> f64 {
        let n = self.len();
        if n < 2 || self.dim == 0 {
            return 0.0;
        }
        let mut total = 0.0;
        for d in 0..self.dim {
            let mean = (0..n).map(|i| self.get(i)[d]).sum::<f64>() / n as f64;
            let var = (0..n).map(|i| (self.get(i)[d] - mean).powi(2)).sum::<f64>() / n as f64;
            total += var.sqrt() / widths[d];
        }
        total / self.dim as f64
    }

    /// Evaluates every candidate (in parallel where the problem allows).
    pub fn evaluate(&mut self, problem: &dyn Problem) {
        self.costs
            .resize(self.positions.len() / self.dim.max(1), f64::INFINITY);
        problem.costs(&self.positions, &mut self.costs);
        for c in &mut self.costs {
            *c = sanitize(*c);
        }
    }
}

/// What a solver keeps between generations, as far as the executor needs to know it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct State {
    /// Generations completed.
    pub generation: usize,
    /// Cost evaluations so far.
    pub evaluations: usize,
    /// The best point found.
    pub best: Vec<f64>,
    /// Its cost.
    pub best_cost: f64,
    /// The current population.
    pub population: Population,
}

impl State {
    /// Takes `x` as the new best if it is better.
    pub fn offer(&mut self, x: &[f64], cost: f64) {
        if cost < self.best_cost || self.best.is_empty() {
            self.best_cost = cost;
            self.best.clear();
            self.best.extend_from_slice(x);
        }
    }

    /// Offers every candidate of the current population as the best.
    pub fn offer_population(&mut self) {
        let pop = std::mem::take(&mut self.population);
        for i in 0..pop.len() {
            self.offer(pop.get(i), pop.costs[i]);
        }
        self.population = pop;
    }
}

/// A population-based optimiser, stepped one generation at a time.
pub trait Solver {
    /// A short name ("hgapso", "ga", …).
    fn name(&self) -> &'static str;

    /// Creates and evaluates the first population.
    fn init(&mut self, problem: &dyn Problem, rng: &mut Rng) -> State;

    /// Advances one generation. `progress` is generation / planned generations, 0–1,
    /// for schedules such as a falling inertia.
    fn next_iter(&mut self, problem: &dyn Problem, state: &mut State, rng: &mut Rng, progress: f64);
}

/// When a run stops.
#[derive(Debug, Clone, PartialEq)]
pub struct StopRules {
    /// At most this many generations.
    pub max_generations: usize,
    /// Stop when the best cost has not improved by more than `stall_tolerance`
    /// (relative) for this many generations.
    pub stall_generations: usize,
    /// Relative improvement that counts as progress for the stall rule.
    pub stall_tolerance: f64,
    /// Stop as soon as the best cost is at or below this.
    pub target_cost: Option<f64>,
    /// Stop after this much wall time.
    pub max_wall: Option<Duration>,
}

impl Default for StopRules {
    fn default() -> Self {
        Self {
            max_generations: 200,
            stall_generations: 25,
            stall_tolerance: 1e-4,
            target_cost: None,
            max_wall: None,
        }
    }
}

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// The generation budget was used.
    MaxGenerations,
    /// No progress for the stall window.
    Stalled,
    /// The target cost was reached.
    TargetReached,
    /// The wall-time budget was used.
    WallTime,
    /// The cancel flag was raised.
    Cancelled,
    /// An observer asked to stop.
    ObserverStop,
}

/// What observers are shown after every generation.
#[derive(Debug, Clone, Copy)]
pub struct Progress<'a> {
    /// Generations completed.
    pub generation: usize,
    /// Evaluations so far.
    pub evaluations: usize,
    /// Best cost so far.
    pub best_cost: f64,
    /// Mean cost of the current population.
    pub mean_cost: f64,
    /// Population diversity (see [`Population::diversity`]).
    pub diversity: f64,
    /// The best point so far.
    pub best: &'a [f64],
    /// The population, for observers that asked for it.
    pub population: Option<&'a Population>,
    /// Wall time so far, s.
    pub elapsed_s: f64,
}

/// Sees every generation; may stop the run.
pub trait Observer {
    /// Called after the first population and after every generation.
    fn observe(&mut self, progress: &Progress<'_>) -> ControlFlow<()>;

    /// Whether [`Progress::population`] should be filled in (it costs a borrow only).
    fn wants_population(&self) -> bool {
        false
    }
}

/// The outcome of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// The best point.
    pub best: Vec<f64>,
    /// Its cost.
    pub best_cost: f64,
    /// Generations completed.
    pub generations: usize,
    /// Cost evaluations used.
    pub evaluations: usize,
    /// Why it stopped.
    pub termination: Termination,
    /// Wall time, s.
    pub wall_s: f64,
    /// The best cost after each generation (index 0: the first population).
    pub history: Vec<f64>,
    /// Starts for a local refinement: the best point, then up to
    /// [`FINALISTS`] − 1 more of the final population, best first, each at least
    /// [`FINALIST_SPACING`] of the box (in every-coordinate max norm) from those before.
    pub finalists: Vec<Vec<f64>>,
}

/// Finalists an [`Outcome`] keeps.
pub const FINALISTS: usize = 3;

/// Least distance between finalists, as a share of each coordinate's box width.
pub const FINALIST_SPACING: f64 = 0.05;

/// The best point and the best distinct members of `population` (see
/// [`Outcome::finalists`]).
fn finalists(best: &[f64], population: &Population, widths: &[f64]) -> Vec<Vec<f64>> {
    let mut out = vec![best.to_vec()];
    for i in population.ranking() {
        if out.len() >= FINALISTS {
            break;
        }
        let x = population.get(i);
        if !population.costs[i].is_finite() {
            continue;
        }
        let apart = out.iter().all(|f| {
            f.iter()
                .zip(x)
                .zip(widths)
                .any(|((a, b), w)| (a - b).abs() > FINALIST_SPACING * w)
        });
        if apart {
            out.push(x.to_vec());
        }
    }
    out
}

/// Owns the loop: runs a solver on a problem under stop rules, observers and a cancel
/// flag.
pub struct Executor<'a> {
    problem: &'a dyn Problem,
    solver: Box<dyn Solver + 'a>,
    stop: StopRules,
    seed: u64,
    observers: Vec<&'a mut dyn Observer>,
    cancel: Option<Arc<AtomicBool>>,
}

impl<'a> Executor<'a> {
    /// A run of `solver` on `problem` with default stop rules and seed 0.
    pub fn new(problem: &'a dyn Problem, solver: Box<dyn Solver + 'a>) -> Self {
        Self {
            problem,
            solver,
            stop: StopRules::default(),
            seed: 0,
            observers: Vec::new(),
            cancel: None,
        }
    }

    /// Sets the stop rules; refuses a zero generation budget.
    pub fn with_stop_rules(mut self, stop: StopRules) -> Result<Self, IdentifyError> {
        if stop.max_generations == 0 {
            return Err(IdentifyError::StopRule {
                rule: "max_generations",
                expected: "at least 1",
                value: 0.0,
            });
        }
        if stop.stall_tolerance.is_nan() || stop.stall_tolerance < 0.0 {
            return Err(IdentifyError::StopRule {
                rule: "stall_tolerance",
                expected: "≥ 0",
                value: stop.stall_tolerance,
            });
        }
        self.stop = stop;
        Ok(self)
    }

    /// Sets the seed.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Adds an observer.
    pub fn with_observer(mut self, observer: &'a mut dyn Observer) -> Self {
        self.observers.push(observer);
        self
    }

    /// Sets a flag that stops the run when raised (checked every generation).
    pub fn with_cancel(mut self, cancel: Arc<AtomicBool>) -> Self {
        self.cancel = Some(cancel);
        self
    }

    /// Runs to a stop rule.
    pub fn run(mut self) -> Outcome {
        let start = Instant::now();
        let mut rng = Rng::seed_from_u64(self.seed);
        let mut state = self.solver.init(self.problem, &mut rng);
        state.offer_population();
        let widths: Vec<f64> = (0..self.problem.bounds().dim())
            .map(|i| self.problem.bounds().width(i))
            .collect();
        let mut history = vec![state.best_cost];
        let mut stall_ref = state.best_cost;
        let mut stall_count = 0;
        let mut termination = self.notify(&state, &widths, start);
        while termination.is_none() {
            if let Some(t) = self.check_stop(&state, start, stall_count) {
                termination = Some(t);
                break;
            }
            let progress = state.generation as f64 / self.stop.max_generations as f64;
            self.solver
                .next_iter(self.problem, &mut state, &mut rng, progress);
            state.generation += 1;
            state.offer_population();
            history.push(state.best_cost);
            if state.best_cost < stall_ref * (1.0 - self.stop.stall_tolerance)
                || !stall_ref.is_finite()
            {
                stall_ref = state.best_cost;
                stall_count = 0;
            } else {
                stall_count += 1;
            }
            termination = self.notify(&state, &widths, start);
        }
        Outcome {
            finalists: finalists(&state.best, &state.population, &widths),
            best: state.best,
            best_cost: state.best_cost,
            generations: state.generation,
            evaluations: state.evaluations,
            termination: termination.unwrap_or(Termination::MaxGenerations),
            wall_s: start.elapsed().as_secs_f64(),
            history,
        }
    }

    fn check_stop(&self, state: &State, start: Instant, stall_count: usize) -> Option<Termination> {
        if self
            .cancel
            .as_ref()
            .is_some_and(|c| c.load(Ordering::Relaxed))
        {
            return Some(Termination::Cancelled);
        }
        if self.stop.target_cost.is_some_and(|t| state.best_cost <= t) {
            return Some(Termination::TargetReached);
        }
        if state.generation >= self.stop.max_generations {
            return Some(Termination::MaxGenerations);
        }
        if stall_count >= self.stop.stall_generations {
            return Some(Termination::Stalled);
        }
        if self.stop.max_wall.is_some_and(|w| start.elapsed() >= w) {
            return Some(Termination::WallTime);
        }
        None
    }

    fn notify(&mut self, state: &State, widths: &[f64], start: Instant) -> Option<Termination> {
        let mut stop = None;
        let diversity = state.population.diversity(widths);
        let mean_cost = state.population.mean_cost();
        for obs in &mut self.observers {
            let progress = Progress {
                generation: state.generation,
                evaluations: state.evaluations,
                best_cost: state.best_cost,
                mean_cost,
                diversity,
                best: &state.best,
                population: obs.wants_population().then_some(&state.population),
                elapsed_s: start.elapsed().as_secs_f64(),
            };
            if obs.observe(&progress).is_break() {
                stop = Some(Termination::ObserverStop);
            }
        }
        stop
    }
}

/// A uniformly random initial population of `size` candidates, evaluated.
pub fn random_population(problem: &dyn Problem, size: usize, rng: &mut Rng) -> Population {
    let dim = problem.bounds().dim();
    let mut pop = Population {
        positions: vec![0.0; size * dim],
        costs: vec![f64::INFINITY; size],
        dim,
    };
    for i in 0..size {
        problem.bounds().sample(rng, pop.get_mut(i));
    }
    pop.evaluate(problem);
    pop
}

/// The first state of a population-based solver: `size` random candidates, evaluated.
pub fn initial_state(problem: &dyn Problem, size: usize, rng: &mut Rng) -> State {
    let population = random_population(problem, size, rng);
    State {
        evaluations: size,
        best_cost: f64::INFINITY,
        population,
        ..State::default()
    }
}

/// The moving parts of a particle swarm — velocities and each particle's best-so-far —
/// shared by the plain PSO and HGAPSO's PSO step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Swarm {
    /// Velocities, row by row like the positions.
    pub velocities: Vec<f64>,
    /// Each particle's best position and cost.
    pub memory: Population,
}

impl Swarm {
    /// A swarm over `population` with random velocities of up to a tenth of each
    /// interval.
    pub fn new(problem: &dyn Problem, population: &Population, rng: &mut Rng) -> Self {
        use rand::RngExt;
        let dim = population.dim;
        let velocities = (0..population.len() * dim)
            .map(|j| {
                let w = problem.bounds().width(j % dim);
                rng.random_range(-0.1 * w..0.1 * w)
            })
            .collect();
        Self {
            velocities,
            memory: population.clone(),
        }
    }

    /// One PSO move of every particle, `v ← w v + c1 r1 (P − x) + c2 r2 (G − x)` with
    /// |v| limited to `v_max` of each interval, then `x ← x + v` and the bounds (SPEC §4).
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        problem: &dyn Problem,
        population: &mut Population,
        global_best: &[f64],
        w: f64,
        (c1, c2): (f64, f64),
        v_max: f64,
        boundary: super::problem::BoundaryHandling,
        rng: &mut Rng,
    ) {
        use rand::RngExt;
        let bounds = problem.bounds();
        let dim = population.dim;
        for i in 0..population.len() {
            for d in 0..dim {
                let j = i * dim + d;
                let x = population.positions[j];
                let vmax = v_max * bounds.width(d);
                let r1: f64 = rng.random();
                let r2: f64 = rng.random();
                let v = &mut self.velocities[j];
                *v = (w * *v
                    + c1 * r1 * (self.memory.positions[j] - x)
                    + c2 * r2 * (global_best[d] - x))
                    .clamp(-vmax, vmax);
                population.positions[j] = x + *v;
            }
            bounds.apply(population.get_mut(i), boundary, rng);
        }
    }

    /// Keeps each particle's better position in its memory.
    pub fn remember(&mut self, population: &Population) {
        let dim = population.dim;
        for i in 0..population.len() {
            if population.costs[i] < self.memory.costs[i] {
                self.memory.positions[i * dim..(i + 1) * dim].copy_from_slice(population.get(i));
                self.memory.costs[i] = population.costs[i];
            }
        }
    }
}
