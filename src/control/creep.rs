//! Creep: the slow drift of a piezo stack after a change of drive, its model identified
//! from a held step, and its compensation in the feedforward.
//!
//! ## The model
//!
//! A stack's creep grows about logarithmically with time (Fleming & Leang, *Design,
//! Modeling and Control of Nanopositioning Systems*, ch. 11). A logarithm over a few
//! decades is well approximated by a sum of first-order lags whose time constants are
//! spread evenly in log-time (a Prony series), each adding a share `wⱼ` of the
//! displacement `h` the stack makes before creep:
//!
//! ```text
//! x = h + Σⱼ wⱼ Lⱼ(h),    Lⱼ = 1/(1 + s τⱼ),    τⱼ on a half-decade grid
//! ```
//!
//! The time constants are fixed (half a decade apart from [`TAU_MIN_S`] up to the
//! record's length); the weights are what a held step measures, by linear least squares
//! on `x(t) = H + Σⱼ bⱼ (1 − e^{−t/τⱼ})`, `wⱼ = bⱼ/H`.
//!
//! ## The compensation
//!
//! The model is inverted exactly, tick by tick: with each lag stepped as
//! `Lⱼ ← Lⱼ + aⱼ (h − Lⱼ)`, the displacement that gives `x = p` now is
//! `h = (p − Σ wⱼ (1 − aⱼ) Lⱼ) / (1 + Σ wⱼ aⱼ)`.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::validate::{FieldError, Validate, check_range, join};

/// The shortest creep time constant modelled, s (faster creep hides in the step's own
/// transient).
pub const TAU_MIN_S: f64 = 0.05;

/// One axis's creep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreepModel {
    /// Time constants, s, ascending.
    pub tau_s: Vec<f64>,
    /// Each lag's share of the displacement.
    pub weight: Vec<f64>,
    /// RMS of the fit's residual over the record, µm.
    pub fit_rms_um: f64,
}

/// Both axes' creep and where it was measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreepModels {
    /// X.
    pub x: CreepModel,
    /// Y.
    pub y: CreepModel,
    /// How and when it was measured, for people.
    pub source: String,
}

impl Validate for CreepModels {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        for (name, m) in [("x", &self.x), ("y", &self.y)] {
            let p = join(path, name);
            if m.tau_s.len() != m.weight.len() {
                errors.push(FieldError {
                    field: join(&p, "weight"),
                    value: format!(
                        "{} weights for {} time constants",
                        m.weight.len(),
                        m.tau_s.len()
                    ),
                    expected: "one weight per time constant".into(),
                });
            }
            for (i, t) in m.tau_s.iter().enumerate() {
                check_range(errors, &p, &format!("tau_s[{i}]"), *t, 1e-4, 1e6, "s");
            }
            for (i, w) in m.weight.iter().enumerate() {
                check_range(errors, &p, &format!("weight[{i}]"), *w, -0.5, 0.5, "");
            }
        }
    }
}

/// Why a creep fit failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CreepError {
    /// The record is too short or too flat to fit.
    #[error(
        "the held step is too short to fit creep (needs ≥ {need_s} s after the step, has {have_s:.3} s)"
    )]
    TooShort {
        /// Needed, s.
        need_s: f64,
        /// Recorded, s.
        have_s: f64,
    },
    /// The step did not move the stage.
    #[error("the held step moved the stage by only {0:.4} µm")]
    NoStep(f64),
}

/// The half-decade grid of time constants from [`TAU_MIN_S`] up to `record_s`.
pub fn time_constants(record_s: f64) -> Vec<f64> {
    let step = 10f64.sqrt();
    std::iter::successors(Some(TAU_MIN_S), |t| Some(t * step))
        .take_while(|t| *t <= record_s * 1.0001)
        .collect()
}

/// Fits the creep of a held step: `t_s` from the step, `x_um` the position relative to
/// where the stage rested before it. Samples before 2 × [`TAU_MIN_S`] are skipped (the
/// step's own transient).
pub fn fit(t_s: &[f64], x_um: &[f64]) -> Result<CreepModel, CreepError> {
    let start = 2.0 * TAU_MIN_S;
    let pts: Vec<(f64, f64)> = t_s
        .iter()
        .zip(x_um)
        .filter(|(t, _)| **t >= start)
        .map(|(t, x)| (*t, *x))
        .collect();
    let have_s = pts.last().map_or(0.0, |p| p.0);
    if pts.len() < 20 || have_s < 10.0 * start {
        return Err(CreepError::TooShort {
            need_s: 10.0 * start,
            have_s,
        });
    }
    let tau = time_constants(have_s);
    // Weights per sample so that every decade of time counts the same (the record is
    // uniform in time, so late samples would otherwise swamp the early decades).
    let weight = |i: usize| {
        let dt = if i + 1 < pts.len() {
            pts[i + 1].0 - pts[i].0
        } else {
            pts[i].0 - pts[i - 1].0
        };
        (dt / pts[i].0).sqrt()
    };
    let n = tau.len() + 1;
    let mut a = DMatrix::<f64>::zeros(pts.len(), n);
    let mut b = DVector::<f64>::zeros(pts.len());
    for (i, &(t, x)) in pts.iter().enumerate() {
        let w = weight(i);
        a[(i, 0)] = w;
        for (j, tj) in tau.iter().enumerate() {
            a[(i, j + 1)] = w * (1.0 - (-t / tj).exp());
        }
        b[i] = w * x;
    }
    // A light ridge keeps neighbouring lags from trading large opposite weights.
    let mut ata = a.transpose() * &a;
    let scale = ata.diagonal().max();
    for j in 1..n {
        ata[(j, j)] += 1e-9 * scale;
    }
    let atb = a.transpose() * &b;
    let sol = ata
        .cholesky()
        .map(|c| c.solve(&atb))
        .unwrap_or_else(|| DVector::zeros(n));
    let h = sol[0];
    if h.abs() < 1e-3 {
        return Err(CreepError::NoStep(h));
    }
    let model_at = |t: f64| {
        h + tau
            .iter()
            .enumerate()
            .map(|(j, tj)| sol[j + 1] * (1.0 - (-t / tj).exp()))
            .sum::<f64>()
    };
    let fit_rms_um = (pts
        .iter()
        .map(|&(t, x)| (x - model_at(t)).powi(2))
        .sum::<f64>()
        / pts.len() as f64)
        .sqrt();
    Ok(CreepModel {
        weight: (1..n).map(|j| sol[j] / h).collect(),
        tau_s: tau,
        fit_rms_um,
    })
}

/// The running inverse of one axis's creep model.
#[derive(Debug, Clone)]
pub struct CreepInverse {
    a: Vec<f64>,
    /// Each lag's weight times `1 − a`: its share of the held creep.
    held_w: Vec<f64>,
    lag: Vec<f64>,
    /// 1 over the instantaneous gain `1 + Σ w a` (formed once: the division sat on the
    /// way from the reference to the voltage).
    inv_gain: f64,
}

impl CreepInverse {
    /// The inverse of `model` at tick `dt_s`, at rest.
    pub fn new(model: &CreepModel, dt_s: f64) -> Self {
        let a: Vec<f64> = model
            .tau_s
            .iter()
            .map(|t| 1.0 - (-dt_s / t).exp())
            .collect();
        let gain = 1.0 + model.weight.iter().zip(&a).map(|(w, a)| w * a).sum::<f64>();
        Self {
            lag: vec![0.0; a.len()],
            held_w: model
                .weight
                .iter()
                .zip(&a)
                .map(|(w, a)| w * (1.0 - a))
                .collect(),
            a,
            inv_gain: 1.0 / gain,
        }
    }

    /// The displacement the stack must make now for the position `p_um`.
    pub fn step(&mut self, p_um: f64) -> f64 {
        let held: f64 = self.held_w.iter().zip(&self.lag).map(|(w, l)| w * l).sum();
        let h = (p_um - held) * self.inv_gain;
        for (l, a) in self.lag.iter_mut().zip(&self.a) {
            *l += a * (h - *l);
        }
        h
    }

    /// Forgets the history (the stack at rest).
    pub fn reset(&mut self) {
        self.lag.iter_mut().for_each(|l| *l = 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stack creeping by `c` per decade through lags at 0.1 … 100 s (a grid the fit
    /// does not share).
    fn creeping_step(c: f64, h: f64, dt: f64, seconds: f64) -> (Vec<f64>, Vec<f64>) {
        let taus = [0.1, 1.0, 10.0, 100.0];
        let n = (seconds / dt) as usize;
        let mut lags = [0.0; 4];
        let (mut t, mut x) = (Vec::new(), Vec::new());
        for k in 0..n {
            for (l, tau) in lags.iter_mut().zip(taus) {
                *l += (1.0 - (-dt / tau).exp()) * (h - *l);
            }
            t.push((k + 1) as f64 * dt);
            x.push(h + c * lags.iter().sum::<f64>());
        }
        (t, x)
    }

    #[test]
    fn the_fit_and_its_inverse_hold_a_creeping_step_to_a_tenth_of_a_percent() {
        let dt = 1e-3;
        let (t, x) = creeping_step(0.006, 40.0, dt, 100.0);
        // Uncompensated, the step drifts by about 2 % from 0.1 s to 100 s.
        let i0 = (0.1 / dt) as usize;
        let drift = (x[x.len() - 1] - x[i0]) / 40.0;
        assert!(drift > 0.015, "{drift}");
        let model = fit(&t, &x).unwrap();
        assert!(model.fit_rms_um < 0.005, "{model:?}");
        // The inverse drives the same stack: h from the inverse, x from the stack.
        let mut inv = CreepInverse::new(&model, dt);
        let taus = [0.1, 1.0, 10.0, 100.0];
        let mut lags = [0.0; 4];
        let mut xs = Vec::new();
        for _ in 0..t.len() {
            let h = inv.step(40.0);
            for (l, tau) in lags.iter_mut().zip(taus) {
                *l += (1.0 - (-dt / tau).exp()) * (h - *l);
            }
            xs.push(h + 0.006 * lags.iter().sum::<f64>());
        }
        // The goal: drift ≤ 0.1 % of the step, from 0.5 s after it on (the fit sees the
        // fastest lags only by their tails, which shows as an offset, not a drift).
        let i1 = (0.5 / dt) as usize;
        let worst = xs[i1..]
            .iter()
            .map(|v| (v - xs[i1]).abs() / 40.0)
            .fold(0.0, f64::max);
        assert!(worst < 0.001, "compensated drift {:.4} %", 100.0 * worst);
        assert!(worst < 0.1 * drift, "{worst} against {drift}");
    }
}
