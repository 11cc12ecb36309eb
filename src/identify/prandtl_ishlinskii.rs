//! Fitting the generalised Prandtl–Ishlinskii model
//! ([`crate::hysteresis::prandtl_ishlinskii`]) to a recorded sweep.
//!
//! The thresholds are a fixed grid over the record's voltage range, `rᵢ = i U / (M + 1)`
//! for i = 1…M ([`PLAYS`] of them), so that the widest play still turns inside the
//! record. Given the plays' starting states, every coefficient enters linearly — the
//! weights (held non-negative, [`super::nnls`]), a₁, a₂ and x₀ (free) — so one pass over
//! the record builds the normal equations and the constrained least-squares solve gives
//! the best model outright.
//!
//! The starting states are the only nonlinear part, and they follow the same choice as
//! the Bouc–Wen fit ([`InitialState`]): at rest every play is at 0; conditioned, each has
//! come down from the record's top after cycling; free, the stack rested at a voltage
//! `u_rest` (searched) and was brought monotonically to the first sample, so each play
//! sits at `F_r[u_rest → u₀]` — a family that holds the virgin stack (`u_rest` = 0) and
//! the states left by a long excursion either way. The search over `u_rest` runs through
//! the same [`Executor`] and solvers as every other fit, over the one-dimensional
//! [`PiProblem`].

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use nalgebra::{DMatrix, DVector};

use super::error::IdentifyError;
use super::fit::FitSettings;
use super::initial_state::InitialState;
use super::nnls::nnls;
use super::problem::{Bounds, Problem, sanitize};
use super::solver::{Executor, Observer, StopRules};
use crate::hysteresis::prandtl_ishlinskii::{PrandtlIshlinskii, play};

/// Play operators on the grid.
pub const PLAYS: usize = 12;

/// A fitted Prandtl–Ishlinskii model and how it was found.
#[derive(Debug, Clone, PartialEq)]
pub struct PiFit {
    /// The model.
    pub model: PrandtlIshlinskii,
    /// The plays' states at the first sample, V.
    pub z0_v: Vec<f64>,
    /// The rest voltage the free start found (`None` unless free).
    pub rest_v: Option<f64>,
    /// RMSE on the record, µm.
    pub rmse_um: f64,
    /// Passes over the record.
    pub evaluations: usize,
    /// Wall time, s.
    pub wall_s: f64,
    /// Whether every branch rises with u over the record's range (the inverse is unique).
    pub monotone: bool,
}

/// The search over the starting state: one coordinate, the rest voltage.
pub struct PiProblem {
    u_v: Vec<f64>,
    x_um: Vec<f64>,
    thresholds_v: Vec<f64>,
    initial: InitialState,
    range_v: (f64, f64),
    bounds: Bounds,
}

impl PiProblem {
    /// The problem over a record, with the thresholds' grid and the rest voltage's box
    /// (the record's range widened by half of it each way) derived from it.
    pub fn new(u_v: &[f64], x_um: &[f64], initial: InitialState) -> Result<Self, IdentifyError> {
        if u_v.len() != x_um.len() {
            return Err(IdentifyError::LengthMismatch {
                voltage: u_v.len(),
                displacement: x_um.len(),
            });
        }
        if u_v.len() < 10 {
            return Err(IdentifyError::TooFewSamples(u_v.len()));
        }
        if let Some((i, v)) = u_v
            .iter()
            .chain(x_um)
            .enumerate()
            .find(|(_, v)| !v.is_finite())
        {
            return Err(IdentifyError::NonFinite {
                index: i,
                value: *v,
            });
        }
        let (lo, hi) = u_v
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &u| {
                (a.min(u), b.max(u))
            });
        let span = hi - lo;
        if span.is_nan() || span <= 0.0 {
            return Err(IdentifyError::ConstantVoltage);
        }
        let thresholds_v = (1..=PLAYS)
            .map(|i| span * i as f64 / (PLAYS + 1) as f64)
            .collect();
        let bounds = Bounds::new(vec![lo - 0.5 * span], vec![hi + 0.5 * span])?;
        Ok(Self {
            u_v: u_v.to_vec(),
            x_um: x_um.to_vec(),
            thresholds_v,
            initial,
            range_v: (lo, hi),
            bounds,
        })
    }

    /// The same record over another grid of thresholds (positive, increasing), V.
    pub fn with_thresholds(mut self, thresholds_v: Vec<f64>) -> Self {
        self.thresholds_v = thresholds_v;
        self
    }

    /// The best model from the start the problem's initial state gives (at rest, or
    /// conditioned; from rest at 0 V when free), and its RMSE, µm.
    pub fn solve_at_start(&self) -> Option<(PrandtlIshlinskii, f64)> {
        let (model, sse) = self.solve(&self.start(0.0))?;
        Some((model, (sse / self.u_v.len() as f64).sqrt()))
    }

    /// The plays' states at the first sample for a rest voltage (used when free).
    fn start(&self, rest_v: f64) -> Vec<f64> {
        let u0 = self.u_v[0];
        let template = PrandtlIshlinskii {
            thresholds_v: self.thresholds_v.clone(),
            weights_um_per_v: vec![0.0; self.thresholds_v.len()],
            linear_um_per_v: 0.0,
            quadratic_um_per_v2: 0.0,
            x0_um: 0.0,
        };
        match self.initial {
            InitialState::Free => template.rested_state(rest_v, u0),
            InitialState::Rest => template.rested_state(0.0, u0),
            InitialState::Conditioned => {
                template.conditioned_state(self.range_v.0, self.range_v.1, u0)
            }
        }
    }

    /// The best model from the plays' states `z0_v`, and its sum of squared errors.
    fn solve(&self, z0_v: &[f64]) -> Option<(PrandtlIshlinskii, f64)> {
        // Columns: u, u², the plays, 1.
        let plays = self.thresholds_v.len();
        let p = plays + 3;
        let mut ata = DMatrix::<f64>::zeros(p, p);
        let mut atb = DVector::<f64>::zeros(p);
        let mut z = z0_v.to_vec();
        let mut row = vec![0.0; p];
        let mut xx = 0.0;
        for (&u, &x) in self.u_v.iter().zip(&self.x_um) {
            row[0] = u;
            row[1] = u * u;
            for (i, (zi, &r)) in z.iter_mut().zip(&self.thresholds_v).enumerate() {
                *zi = play(r, *zi, u);
                row[2 + i] = *zi;
            }
            row[p - 1] = 1.0;
            for i in 0..p {
                atb[i] += row[i] * x;
                for j in i..p {
                    ata[(i, j)] += row[i] * row[j];
                }
            }
            xx += x * x;
        }
        for i in 0..p {
            for j in 0..i {
                ata[(i, j)] = ata[(j, i)];
            }
        }
        let mut constrained = vec![true; p];
        constrained[0] = false;
        constrained[1] = false;
        constrained[p - 1] = false;
        let theta = nnls(&ata, &atb, &constrained)?;
        let sse = (xx - 2.0 * theta.dot(&atb) + (&ata * &theta).dot(&theta)).max(0.0);
        let model = PrandtlIshlinskii {
            thresholds_v: self.thresholds_v.clone(),
            weights_um_per_v: (0..plays).map(|i| theta[2 + i].max(0.0)).collect(),
            linear_um_per_v: theta[0],
            quadratic_um_per_v2: theta[1],
            x0_um: theta[p - 1],
        };
        model.is_valid().then_some((model, sse))
    }
}

impl Problem for PiProblem {
    fn bounds(&self) -> &Bounds {
        &self.bounds
    }

    fn cost(&self, x: &[f64]) -> f64 {
        let n = self.u_v.len() as f64;
        self.solve(&self.start(x[0]))
            .map_or(f64::INFINITY, |(_, sse)| sanitize((sse / n).sqrt()))
    }
}

/// Fits the model to a record. Where the start is free the rest voltage is searched with
/// `settings`' method and seed (a smaller population: the search is one-dimensional);
/// otherwise the constrained least squares runs once.
pub fn fit_pi(
    u_v: &[f64],
    x_um: &[f64],
    settings: &FitSettings,
    observers: &mut [&mut dyn Observer],
    cancel: Option<Arc<AtomicBool>>,
) -> Result<PiFit, IdentifyError> {
    let start = std::time::Instant::now();
    let problem = PiProblem::new(u_v, x_um, settings.free.initial)?;
    let (rest_v, evaluations) = if settings.free.initial == InitialState::Free {
        let population = settings.population.clamp(4, 12);
        let mut exec = Executor::new(&problem, settings.method.solver(population))
            .with_stop_rules(StopRules {
                max_generations: settings.stop.max_generations.min(10),
                ..settings.stop.clone()
            })?
            .with_seed(settings.seed);
        for obs in observers.iter_mut() {
            exec = exec.with_observer(&mut **obs);
        }
        if let Some(c) = cancel {
            exec = exec.with_cancel(c);
        }
        let outcome = exec.run();
        // The virgin stack is a point of the family the search may straddle: keep it
        // when it is at least as good.
        let best = outcome.best[0];
        let pick = if problem.cost(&[0.0]) <= outcome.best_cost {
            0.0
        } else {
            best
        };
        (Some(pick), outcome.evaluations + 1)
    } else {
        (None, 0)
    };
    let z0_v = problem.start(rest_v.unwrap_or(0.0));
    let (model, _) = problem.solve(&z0_v).ok_or(IdentifyError::Singular(
        "the play operators' normal equations",
    ))?;
    // The RMSE from a fresh pass, not the normal equations' sum.
    let mut out = vec![0.0; u_v.len()];
    model.simulate_into(u_v, &z0_v, &mut out);
    let sse: f64 = out.iter().zip(x_um).map(|(m, x)| (m - x).powi(2)).sum();
    let rmse_um = (sse / u_v.len() as f64).sqrt();
    let monotone = model.is_monotone(problem.range_v.0, problem.range_v.1);
    Ok(PiFit {
        model,
        z0_v,
        rest_v,
        rmse_um,
        evaluations: evaluations + 2,
        wall_s: start.elapsed().as_secs_f64(),
        monotone,
    })
}
