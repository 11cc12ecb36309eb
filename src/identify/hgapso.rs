//! HGAPSO: the hybrid genetic algorithm / particle swarm of SPEC §4 (paper Fig. 5).
//!
//! Each generation:
//! 1. rank the swarm by fitness into quartiles; keep the best 75 % and refill the worst
//!    quarter with copies (position, velocity and memory) of medium-fitness particles,
//!    drawn at random from the second and third quartiles;
//! 2. PSO update of every particle, `v ← w v + c1 r1 (P − x) + c2 r2 (G − x)`,
//!    `x ← x + v`, with the inertia falling linearly `w = w_s − (w_s − w_e) t/T`
//!    and |v| limited to a share of the box; evaluate;
//! 3. real-coded crossover and mutation between elites drawn at random from the two
//!    complementary subgroups of the elite half — one parent from the best quartile,
//!    one from the second — giving `offspring` children (blend crossover, BLX-α, then
//!    Gaussian mutation whose width shrinks over the run); evaluate;
//! 4. merge: the children and the PSO-updated particles compete, and the best
//!    `population` of them form the next swarm (children start with zero velocity and
//!    their own memory).

use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};

use super::problem::{BoundaryHandling, Problem};
use super::solver::{Population, Rng, Solver, State, Swarm, initial_state};

/// HGAPSO settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Hgapso {
    /// Swarm size.
    pub population: usize,
    /// Children per generation.
    pub offspring: usize,
    /// Inertia at the start, w_s.
    pub w_start: f64,
    /// Inertia at the end, w_e.
    pub w_end: f64,
    /// Cognitive weight c1.
    pub c1: f64,
    /// Social weight c2.
    pub c2: f64,
    /// Largest velocity, as a share of each interval's width.
    pub v_max: f64,
    /// BLX-α extension of the crossover interval.
    pub blend_alpha: f64,
    /// Probability that a child's coordinate mutates.
    pub mutation_rate: f64,
    /// Mutation width at the start, as a share of the interval.
    pub mutation_start: f64,
    /// Mutation width at the end.
    pub mutation_end: f64,
    /// What happens at the bounds.
    pub boundary: BoundaryHandling,
    swarm: Swarm,
}

impl Default for Hgapso {
    fn default() -> Self {
        Self::new(48)
    }
}

impl Hgapso {
    /// HGAPSO with a swarm of `population` and the usual weights.
    pub fn new(population: usize) -> Self {
        Self {
            population: population.max(4),
            offspring: (population / 4).max(2),
            w_start: 0.9,
            w_end: 0.4,
            c1: 1.6,
            c2: 1.6,
            v_max: 0.2,
            blend_alpha: 0.3,
            mutation_rate: 0.2,
            mutation_start: 0.05,
            mutation_end: 0.002,
            boundary: BoundaryHandling::Reflect,
            swarm: Swarm::default(),
        }
    }
}

/// Copies candidate `from` over candidate `to` within one population.
fn copy_within(pop: &mut Population, from: usize, to: usize) {
    let dim = pop.dim;
    pop.positions
        .copy_within(from * dim..(from + 1) * dim, to * dim);
    pop.costs[to] = pop.costs[from];
}

/// Copies candidate `from` of `src` over candidate `to` of `dst` (same dim).
fn copy_row(dst: &mut Population, to: usize, src: &Population, from: usize) {
    let dim = dst.dim;
    dst.positions[to * dim..(to + 1) * dim]
        .copy_from_slice(&src.positions[from * dim..(from + 1) * dim]);
    dst.costs[to] = src.costs[from];
}

impl Solver for Hgapso {
    fn name(&self) -> &'static str {
        "hgapso"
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
        let n = self.population;
        let dim = state.population.dim;
        let bounds = problem.bounds();
        let q = n / 4;

        // 1. Quartiles: the worst quarter becomes copies of medium-fitness particles
        //    (position, memory and velocity).
        let rank = state.population.ranking();
        for &worst in &rank[n - q..] {
            let donor = rank[q + rng.random_range(0..(n - 2 * q).max(1))];
            copy_within(&mut state.population, donor, worst);
            copy_within(&mut self.swarm.memory, donor, worst);
            self.swarm
                .velocities
                .copy_within(donor * dim..(donor + 1) * dim, worst * dim);
        }

        // 2. PSO update with linearly falling inertia.
        let w = self.w_start - (self.w_start - self.w_end) * progress.clamp(0.0, 1.0);
        let g = state.best.clone();
        let (c, v_max, boundary) = ((self.c1, self.c2), self.v_max, self.boundary);
        self.swarm.step(
            problem,
            &mut state.population,
            &g,
            w,
            c,
            v_max,
            boundary,
            rng,
        );
        state.population.evaluate(problem);
        state.evaluations += n;
        self.swarm.remember(&state.population);
        state.offer_population();

        // 3. Crossover and mutation between the two elite subgroups.
        let rank = state.population.ranking();
        let (best_q, second_q) = (&rank[..q.max(1)], &rank[q.max(1)..(2 * q).max(2)]);
        let sigma = self.mutation_start
            * (self.mutation_end / self.mutation_start).powf(progress.clamp(0.0, 1.0));
        let mut children = Population {
            positions: vec![0.0; self.offspring * dim],
            costs: vec![f64::INFINITY; self.offspring],
            dim,
        };
        for c in 0..self.offspring {
            let a = best_q[rng.random_range(0..best_q.len())];
            let b = second_q[rng.random_range(0..second_q.len())];
            for d in 0..dim {
                let (xa, xb) = (state.population.get(a)[d], state.population.get(b)[d]);
                let (lo, hi) = (xa.min(xb), xa.max(xb));
                let ext = self.blend_alpha * (hi - lo);
                let mut x = if hi > lo {
                    rng.random_range(lo - ext..=hi + ext)
                } else {
                    lo
                };
                if rng.random::<f64>() < self.mutation_rate {
                    let z: f64 = StandardNormal.sample(rng);
                    x += z * sigma * bounds.width(d);
                }
                children.positions[c * dim + d] = x;
            }
            bounds.apply(children.get_mut(c), self.boundary, rng);
        }
        children.evaluate(problem);
        state.evaluations += self.offspring;

        // 4. Merge: children displace the worst particles they beat.
        let rank = state.population.ranking();
        let mut child_order = children.ranking();
        child_order.truncate(self.offspring);
        let mut worst = rank.iter().rev();
        for &c in &child_order {
            let Some(&slot) = worst.next() else { break };
            if children.costs[c] < state.population.costs[slot] {
                copy_row(&mut state.population, slot, &children, c);
                copy_row(&mut self.swarm.memory, slot, &children, c);
                self.swarm.velocities[slot * dim..(slot + 1) * dim].fill(0.0);
            }
        }
    }
}
