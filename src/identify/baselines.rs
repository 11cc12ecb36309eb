//! The baselines HGAPSO is measured against: a plain real-coded GA, a plain global-best
//! PSO and differential evolution (rand/1/bin). Each evaluates one population per
//! generation, so equal budgets are equal generation counts × population.

use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};

use super::problem::{BoundaryHandling, Problem};
use super::solver::{Population, Rng, Solver, State, Swarm, initial_state};

/// Real-coded genetic algorithm: binary tournaments, BLX-α crossover, Gaussian mutation,
/// two elites carried over.
#[derive(Debug, Clone, PartialEq)]
pub struct Ga {
    /// Population size.
    pub population: usize,
    /// BLX-α extension.
    pub blend_alpha: f64,
    /// Per-coordinate mutation probability.
    pub mutation_rate: f64,
    /// Mutation width at the start, share of the interval (shrinks tenfold over the run).
    pub mutation_width: f64,
    /// Elites kept unchanged.
    pub elites: usize,
}

impl Ga {
    /// A GA with the usual settings.
    pub fn new(population: usize) -> Self {
        Self {
            population: population.max(4),
            blend_alpha: 0.3,
            mutation_rate: 0.2,
            mutation_width: 0.05,
            elites: 2,
        }
    }
}

fn tournament(pop: &Population, rng: &mut Rng) -> usize {
    let a = rng.random_range(0..pop.len());
    let b = rng.random_range(0..pop.len());
    if pop.costs[a] <= pop.costs[b] { a } else { b }
}

impl Solver for Ga {
    fn name(&self) -> &'static str {
        "ga"
    }

    fn init(&mut self, problem: &dyn Problem, rng: &mut Rng) -> State {
        initial_state(problem, self.population, rng)
    }

    fn next_iter(
        &mut self,
        problem: &dyn Problem,
        state: &mut State,
        rng: &mut Rng,
        progress: f64,
    ) {
        let bounds = problem.bounds();
        let pop = &state.population;
        let dim = pop.dim;
        let sigma = self.mutation_width * (0.1f64).powf(progress.clamp(0.0, 1.0));
        let mut next = Population {
            positions: Vec::with_capacity(pop.positions.len()),
            costs: vec![f64::INFINITY; self.population],
            dim,
        };
        let rank = pop.ranking();
        for &e in rank.iter().take(self.elites.min(self.population)) {
            next.positions.extend_from_slice(pop.get(e));
        }
        let mut child = vec![0.0; dim];
        while next.positions.len() < self.population * dim {
            let (a, b) = (tournament(pop, rng), tournament(pop, rng));
            for (d, c) in child.iter_mut().enumerate() {
                let (xa, xb) = (pop.get(a)[d], pop.get(b)[d]);
                let (lo, hi) = (xa.min(xb), xa.max(xb));
                let ext = self.blend_alpha * (hi - lo);
                *c = if hi > lo {
                    rng.random_range(lo - ext..=hi + ext)
                } else {
                    lo
                };
                if rng.random::<f64>() < self.mutation_rate {
                    let z: f64 = StandardNormal.sample(rng);
                    *c += z * sigma * bounds.width(d);
                }
            }
            bounds.apply(&mut child, BoundaryHandling::Reflect, rng);
            next.positions.extend_from_slice(&child);
        }
        next.evaluate(problem);
        state.evaluations += self.population;
        state.population = next;
    }
}

/// Global-best particle swarm with linearly falling inertia (0.9 → 0.4).
#[derive(Debug, Clone, PartialEq)]
pub struct Pso {
    /// Swarm size.
    pub population: usize,
    /// Cognitive weight.
    pub c1: f64,
    /// Social weight.
    pub c2: f64,
    /// Velocity limit, share of the interval.
    pub v_max: f64,
    swarm: Swarm,
}

impl Pso {
    /// A PSO with the usual settings.
    pub fn new(population: usize) -> Self {
        Self {
            population: population.max(2),
            c1: 1.6,
            c2: 1.6,
            v_max: 0.2,
            swarm: Swarm::default(),
        }
    }
}

impl Solver for Pso {
    fn name(&self) -> &'static str {
        "pso"
    }

    fn init(&mut self, problem: &dyn Problem, rng: &mut Rng) -> State {
        let state = initial_state(problem, self.population, rng);
        self.swarm = Swarm::new(problem, &state.population, rng);
        state
    }

    fn next_iter(
        &mut self,
        problem: &dyn Problem,
        state: &mut State,
        rng: &mut Rng,
        progress: f64,
    ) {
        let w = 0.9 - 0.5 * progress.clamp(0.0, 1.0);
        let g = state.best.clone();
        let (c, v_max) = ((self.c1, self.c2), self.v_max);
        self.swarm.step(
            problem,
            &mut state.population,
            &g,
            w,
            c,
            v_max,
            BoundaryHandling::Reflect,
            rng,
        );
        state.population.evaluate(problem);
        state.evaluations += self.population;
        self.swarm.remember(&state.population);
    }
}

/// Differential evolution, rand/1/bin.
#[derive(Debug, Clone, PartialEq)]
pub struct De {
    /// Population size.
    pub population: usize,
    /// Differential weight F.
    pub f: f64,
    /// Crossover probability CR.
    pub cr: f64,
}

impl De {
    /// DE with F = 0.7, CR = 0.9.
    pub fn new(population: usize) -> Self {
        Self {
            population: population.max(4),
            f: 0.7,
            cr: 0.9,
        }
    }
}

impl Solver for De {
    fn name(&self) -> &'static str {
        "de"
    }

    fn init(&mut self, problem: &dyn Problem, rng: &mut Rng) -> State {
        initial_state(problem, self.population, rng)
    }

    fn next_iter(
        &mut self,
        problem: &dyn Problem,
        state: &mut State,
        rng: &mut Rng,
        _progress: f64,
    ) {
        let bounds = problem.bounds();
        let n = self.population;
        let pop = &state.population;
        let dim = pop.dim;
        let mut trial = Population {
            positions: vec![0.0; n * dim],
            costs: vec![f64::INFINITY; n],
            dim,
        };
        for i in 0..n {
            let pick = |rng: &mut Rng, not: &[usize]| loop {
                let r = rng.random_range(0..n);
                if !not.contains(&r) {
                    break r;
                }
            };
            let a = pick(rng, &[i]);
            let b = pick(rng, &[i, a]);
            let c = pick(rng, &[i, a, b]);
            let forced = rng.random_range(0..dim);
            for d in 0..dim {
                let x = if d == forced || rng.random::<f64>() < self.cr {
                    pop.get(a)[d] + self.f * (pop.get(b)[d] - pop.get(c)[d])
                } else {
                    pop.get(i)[d]
                };
                trial.positions[i * dim + d] = x;
            }
            bounds.apply(trial.get_mut(i), BoundaryHandling::Reflect, rng);
        }
        trial.evaluate(problem);
        state.evaluations += n;
        for i in 0..n {
            if trial.costs[i] <= state.population.costs[i] {
                let row = trial.get(i).to_vec();
                state.population.get_mut(i).copy_from_slice(&row);
                state.population.costs[i] = trial.costs[i];
            }
        }
    }
}
