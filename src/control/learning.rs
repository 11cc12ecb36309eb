//! Iterative learning control (ILC) for a repeated reference: run the trajectory, look
//! at what it missed, correct the feedforward, run it again.
//!
//! ## What is learned
//!
//! A correction `c[k]` per tick and axis of the displacement the stack is asked for
//! (µm, added after the dynamic inverse and before the hysteresis inverse, see
//! [`super::controller::AxisController::step_planned`]). Because it enters ahead of the
//! hysteresis inverse, the learning acts on a nearly linear path; its table is stored in
//! the session ([`LearnedTable`]) and can be replayed without learning, as PI's DDL
//! does.
//!
//! ## The update (frequency domain, between trials)
//!
//! Whole-trial ILC (Bristow, Tharayil and Alleyne, *A survey of iterative learning
//! control*, IEEE CSM 2006): with `E_j`, `C_j` the spectra of trial j's error and
//! correction (zero-padded to twice the trial, so the non-causal filters do not wrap),
//!
//! ```text
//! C_{j+1} = Q · (C_j + γ · L · E_j),    L = conj(P̂) / (|P̂|² + ε)
//! ```
//!
//! - `P̂` is the modelled path from the correction to the sampled error, from the
//!   session's measured plant and the loop's own feedback:
//!   `P̂ = z · (G_s / G(0)) / (1 + K_y G_s)`, where `G_s` is the plant behind the
//!   zero-order hold as the loop samples it, `K_y` the feedback on the measurement (0
//!   without feedback), and `z` the one tick between a tick's drive and the sample that
//!   pairs the measurement at its end with the reference.
//! - `L` is the model inverse, regularised where the path is weak (at DC a feedback
//!   loop's integrator already removes the error, and inverting its tiny `P̂` would only
//!   amplify the sensor's noise).
//! - Both axes at once, with their cross terms: `P̂` is the 2×2 path from the two
//!   stacks' corrections to the two errors, with the measured static coupling between
//!   the axes, and `L = (P̂^H P̂ + ε I)⁻¹ P̂^H` (see `learning_filters`).
//! - `Q` is a zero-phase low-pass (fourth-order Butterworth magnitude) at the top of the
//!   band the plant was measured over: above it the model is an extrapolation.
//!
//! With an exact model each frequency's error shrinks by `|Q (1 − γ|P̂|²/(|P̂|² + ε))| < 1`
//! every trial, so the error norm falls monotonically. Convergence is watched: a trial
//! whose rms error grows ends the learning and the best table is kept.

use std::f64::consts::PI;
use std::sync::Arc;

use nalgebra::Complex;
use rustfft::{Fft, FftPlanner};
use serde::{Deserialize, Serialize};

use super::controller::Mode;
use super::feedback::AxisDesign;
use super::trajectory::Trajectory;
use crate::plant::{AxisPlant, PlantModel};

/// The learning's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearningConfig {
    /// Learning gain γ, in (0, 1].
    pub gain: f64,
    /// Q-filter corner, Hz (`None`: the top of the plant's measured band).
    pub q_corner_hz: Option<f64>,
    /// Regularisation ε of the model inverse, in units of the feedforward path's
    /// static |P̂|² (which is 1: the correction is a displacement). Where the path is
    /// weaker than √ε (under a feedback loop's integrator at low frequency) learning
    /// slows instead of amplifying noise.
    pub regularisation: f64,
}

impl Default for LearningConfig {
    fn default() -> Self {
        Self {
            gain: 0.8,
            q_corner_hz: None,
            regularisation: 0.01,
        }
    }
}

/// One trial's figures (over the path after the ramp-in).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Iteration {
    /// RMS error, the worse axis, µm.
    pub e_rms_um: f64,
    /// Largest error, either axis, µm.
    pub e_max_um: f64,
}

impl Iteration {
    /// A trial's figures from its tracking figures: the worse axis's rms and the largest
    /// error of either.
    pub fn of(m: &super::metrics::TrackingMetrics) -> Self {
        Self {
            e_rms_um: m.rms_err_x_um.max(m.rms_err_y_um),
            e_max_um: m.max_err_x_um.max(m.max_err_y_um),
        }
    }
}

/// A learned correction, kept in the session so it can be replayed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearnedTable {
    /// The trajectory it was learned on (a replay must run the same).
    pub trajectory: Trajectory,
    /// The controller it was learned under.
    pub mode: Mode,
    /// The control rate, Hz (one table entry per tick).
    pub control_rate_hz: f64,
    /// X correction per tick, µm.
    pub correction_x_um: Vec<f64>,
    /// Y correction per tick, µm.
    pub correction_y_um: Vec<f64>,
    /// The trials' figures, first (no correction) to last.
    pub iterations: Vec<Iteration>,
}

impl LearnedTable {
    /// The correction per tick as pairs.
    pub fn corrections(&self) -> Vec<[f64; 2]> {
        self.correction_x_um
            .iter()
            .zip(&self.correction_y_um)
            .map(|(x, y)| [*x, *y])
            .collect()
    }

    /// Whether this table was learned for `trajectory` under `mode` at `rate_hz`.
    pub fn matches(&self, trajectory: &Trajectory, mode: Mode, rate_hz: f64) -> bool {
        self.trajectory == *trajectory
            && self.mode == mode
            && (self.control_rate_hz - rate_hz).abs() < 1e-9
    }
}

/// The learning filter of both axes for one trial length.
pub struct Learner {
    len: usize,
    fft: Arc<dyn Fft<f64>>,
    ifft: Arc<dyn Fft<f64>>,
    /// Per bin: γ·L (the 2×2 learning filter, both axes and their cross terms) and Q.
    filters: Vec<([[Complex<f64>; 2]; 2], f64)>,
    q_corner_hz: f64,
}

impl Learner {
    /// A learner for trials of `ticks` ticks at period `dt_s`, on the measured `plant`,
    /// under `mode` with the feedback `designs` (used only when the mode feeds back).
    pub fn new(
        plant: &PlantModel,
        designs: &[AxisDesign; 2],
        mode: Mode,
        dt_s: f64,
        ticks: usize,
        config: &LearningConfig,
    ) -> Self {
        let len = (2 * ticks).max(2);
        let mut planner = FftPlanner::new();
        let fft = planner.plan_fft_forward(len);
        let ifft = planner.plan_fft_inverse(len);
        let top = |p: &AxisPlant| p.measured.freq_hz.last().copied();
        let q_corner_hz = config
            .q_corner_hz
            .or_else(|| match (top(&plant.x), top(&plant.y)) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            })
            .unwrap_or(0.2 / dt_s)
            .min(0.45 / dt_s);
        let filters = learning_filters(
            plant,
            designs,
            mode.uses_feedback(),
            dt_s,
            len,
            q_corner_hz,
            config,
        );
        Self {
            len,
            fft,
            ifft,
            filters,
            q_corner_hz,
        }
    }

    /// The Q-filter's corner in use, Hz.
    pub fn q_corner_hz(&self) -> f64 {
        self.q_corner_hz
    }

    /// One learning update: `corrections[k]` (per tick, both axes) from the trial's
    /// sampled errors `errors[k]` (reference − measured at the end of tick k).
    pub fn update(&self, corrections: &mut [[f64; 2]], errors: &[[f64; 2]]) {
        let n = corrections.len().min(errors.len());
        let spectrum = |v: &dyn Fn(usize) -> f64| -> Vec<Complex<f64>> {
            let mut x: Vec<Complex<f64>> = (0..self.len)
                .map(|k| Complex::new(if k < n { v(k) } else { 0.0 }, 0.0))
                .collect();
            self.fft.process(&mut x);
            x
        };
        let mut c = [0, 1].map(|a| spectrum(&|k| corrections[k][a]));
        let e = [0, 1].map(|a| spectrum(&|k| errors[k][a]));
        for (k, (l, q)) in self.filters.iter().enumerate() {
            let (c0, c1) = (c[0][k], c[1][k]);
            c[0][k] = (c0 + l[0][0] * e[0][k] + l[0][1] * e[1][k]) * *q;
            c[1][k] = (c1 + l[1][0] * e[0][k] + l[1][1] * e[1][k]) * *q;
        }
        let scale = 1.0 / self.len as f64;
        for (axis, ca) in c.iter_mut().enumerate() {
            self.ifft.process(ca);
            for (k, corr) in corrections.iter_mut().enumerate().take(n) {
                corr[axis] = ca[k].re * scale;
            }
        }
    }
}

/// The modelled path from a displacement correction at tick k to the sample error at
/// the end of that tick, at `freq_hz` (its sign dropped: the error falls as the
/// correction rises): `z · (G_s / G(0)) / (1 + K_y G_s)`, from the measured plant and,
/// when the loop feeds back, the design's `K_y`.
pub fn correction_path(
    plant: &AxisPlant,
    design: &AxisDesign,
    feedback: bool,
    dt_s: f64,
    freq_hz: f64,
) -> Complex<f64> {
    let f = freq_hz.max(1e-9);
    let (re, im) = super::tuning::sampled_plant(plant, f, dt_s);
    let gs = Complex::new(re, im);
    let w = 2.0 * PI * f * dt_s;
    let z = Complex::new(w.cos(), w.sin());
    let loop_gain = if feedback {
        design.response(f, dt_s).1 * gs
    } else {
        Complex::new(0.0, 0.0)
    };
    z * gs / plant.dc_gain_um_per_v / (loop_gain + 1.0)
}

/// One axis's γ·L and Q per FFT bin.
/// The learning filters per bin: `γ (M^H M + ε I)⁻¹ M^H` of the 2×2 path `M` from the
/// two stacks' corrections to the two sampled errors, and Q.
///
/// `M_ij = S_i · C_ij · z G_j`: stack j's correction moves its own axis (`z G_j`, the
/// measured plant behind the hold, normalised), the measured static coupling `C` carries
/// a share of it to the other axis's measurement, and each axis's own loop rejects what
/// arrives there (`S_i = 1 / (1 + K_i G_i)`). So the learning takes the cross terms out
/// by the model, not only as each axis's own disturbance.
fn learning_filters(
    plant: &PlantModel,
    designs: &[AxisDesign; 2],
    feedback: bool,
    dt_s: f64,
    len: usize,
    q_corner_hz: f64,
    config: &LearningConfig,
) -> Vec<([[Complex<f64>; 2]; 2], f64)> {
    let half = len / 2;
    let axes = [&plant.x, &plant.y];
    let coupling = [
        [1.0, plant.coupling_y_to_x_pct / 100.0],
        [plant.coupling_x_to_y_pct / 100.0, 1.0],
    ];
    // The path at the non-negative bins; the others are its mirror image.
    let paths: Vec<[[Complex<f64>; 2]; 2]> = (0..=half)
        .map(|k| {
            let f = k as f64 / (len as f64 * dt_s);
            let open = [0, 1].map(|j| correction_path(axes[j], &designs[j], false, dt_s, f));
            let sensitivity = [0, 1].map(|i| {
                if feedback && open[i].norm() > 0.0 {
                    correction_path(axes[i], &designs[i], true, dt_s, f) / open[i]
                } else {
                    Complex::new(1.0, 0.0)
                }
            });
            [0, 1].map(|i| [0, 1].map(|j| sensitivity[i] * open[j] * coupling[i][j]))
        })
        .collect();
    let eps = config.regularisation;
    (0..len)
        .map(|k| {
            let (m, f) = if k <= half {
                (paths[k], k as f64)
            } else {
                let p = paths[len - k];
                (p.map(|row| row.map(|v| v.conj())), (len - k) as f64)
            };
            let f_hz = f / (len as f64 * dt_s);
            let l = regularised_inverse(&m, eps).map(|row| row.map(|v| v * config.gain));
            let q = 1.0 / (1.0 + (f_hz / q_corner_hz).powi(8)).sqrt();
            (l, q)
        })
        .collect()
}

/// `(M^H M + ε I)⁻¹ M^H` for a 2×2 complex `M`.
fn regularised_inverse(m: &[[Complex<f64>; 2]; 2], eps: f64) -> [[Complex<f64>; 2]; 2] {
    let h = [0, 1].map(|i| [0, 1].map(|j| m[j][i].conj()));
    let mut a = [[Complex::new(0.0, 0.0); 2]; 2];
    for i in 0..2 {
        for j in 0..2 {
            a[i][j] = h[i][0] * m[0][j] + h[i][1] * m[1][j];
        }
        a[i][i] += eps;
    }
    let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
    if det.norm() == 0.0 {
        return [[Complex::new(0.0, 0.0); 2]; 2];
    }
    let inv = [
        [a[1][1] / det, -a[0][1] / det],
        [-a[1][0] / det, a[0][0] / det],
    ];
    [0, 1].map(|i| [0, 1].map(|j| inv[i][0] * h[0][j] + inv[i][1] * h[1][j]))
}

/// What a learning run did.
#[derive(Debug, Clone, PartialEq)]
pub struct Learned {
    /// The best correction found (per tick).
    pub corrections: Vec<[f64; 2]>,
    /// Every trial's figures, in order (the first without correction).
    pub iterations: Vec<Iteration>,
    /// Which trial the kept correction produced.
    pub best: usize,
    /// Why learning stopped early, if it did.
    pub stopped: Option<String>,
}

impl Learned {
    /// The table to keep in a session: the best correction, learned on `trajectory`
    /// under `mode` at `control_rate_hz`, with every trial's figures.
    pub fn into_table(
        self,
        trajectory: Trajectory,
        mode: Mode,
        control_rate_hz: f64,
    ) -> LearnedTable {
        let (correction_x_um, correction_y_um) =
            self.corrections.iter().map(|c| (c[0], c[1])).unzip();
        LearnedTable {
            trajectory,
            mode,
            control_rate_hz,
            correction_x_um,
            correction_y_um,
            iterations: self.iterations,
        }
    }
}

/// One trial: runs the trajectory with the given corrections from rest and returns its
/// figures and its sampled errors per tick.
pub type Trial<'a, E> = dyn FnMut(&[[f64; 2]]) -> Result<(Iteration, Vec<[f64; 2]>), E> + 'a;

/// Learns over up to `iterations` updates: trial 0 runs without correction, each later
/// one with the corrections the last update made. Learning stops early, keeping the best
/// table, if a trial's rms error grows by more than 2 % over the best so far.
pub fn learn<E>(
    learner: &Learner,
    ticks: usize,
    iterations: usize,
    trial: &mut Trial<'_, E>,
    progress: &mut dyn FnMut(usize, &Iteration),
) -> Result<Learned, E> {
    let mut corrections = vec![[0.0, 0.0]; ticks];
    let mut best = (f64::INFINITY, 0, corrections.clone());
    let mut log = Vec::with_capacity(iterations + 1);
    let mut stopped = None;
    for j in 0..=iterations {
        let (it, errors) = trial(&corrections)?;
        progress(j, &it);
        log.push(it);
        if it.e_rms_um < best.0 {
            best = (it.e_rms_um, j, corrections.clone());
        } else if it.e_rms_um > 1.02 * best.0 {
            stopped = Some(format!(
                "trial {j}'s rms error {:.4} µm grew over trial {}'s {:.4} µm: learning stopped, trial {}'s table kept",
                it.e_rms_um, best.1, best.0, best.1
            ));
            break;
        }
        if j < iterations {
            learner.update(&mut corrections, &errors);
        }
    }
    Ok(Learned {
        corrections: best.2,
        iterations: log,
        best: best.1,
        stopped,
    })
}

/// One learning trial on a fresh simulated stage (a copy of `stage`, its noise seed
/// moved on by `trial`): the trajectory from rest under `control` with the measured
/// `plant` (and `creep`, if measured), the corrections applied; returns the trial's
/// figures and its sampled errors per tick, or why it failed (a fault or a trip).
#[allow(clippy::too_many_arguments)]
pub fn sim_trial(
    stage: &crate::stage::sim::SimStageConfig,
    trial: u64,
    control: &super::ControlConfig,
    models: [crate::hysteresis::BoucWenParams; 2],
    plant: &PlantModel,
    creep: Option<&super::creep::CreepModels>,
    trajectory: &Trajectory,
    stroke_um: f64,
    corrections: &[[f64; 2]],
) -> Result<(Iteration, Vec<[f64; 2]>), String> {
    let mut config = stage.clone();
    config.seed = config.seed.wrapping_add(trial);
    let mut sim = crate::stage::sim::SimStage::new(config).map_err(|e| format!("{e:?}"))?;
    let mut lp = super::ClosedLoop::measured(
        &mut sim,
        control.clone(),
        models,
        Some(plant.clone()),
        creep,
    )
    .map_err(|e| e.to_string())?;
    let mut errors = Vec::new();
    let r = super::run_trajectory_with(&mut lp, trajectory, stroke_um, corrections, &mut |s| {
        errors.push(s.error_um)
    });
    if let Some(trip) = r.trips.first() {
        return Err(format!("trial {trial} tripped: {trip}"));
    }
    Ok((Iteration::of(&r.metrics), errors))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_learning_filter_inverts_the_coupled_path() {
        let c = |re: f64, im: f64| Complex::new(re, im);
        let m = [[c(0.9, -0.2), c(0.02, 0.01)], [c(-0.03, 0.0), c(0.8, 0.3)]];
        let l = regularised_inverse(&m, 1e-9);
        for i in 0..2 {
            for j in 0..2 {
                let v = l[i][0] * m[0][j] + l[i][1] * m[1][j];
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((v - c(want, 0.0)).norm() < 1e-6, "{i}{j}: {v}");
            }
        }
        // Without cross terms it is each axis's scalar regularised inverse.
        let d = [[c(0.5, 0.5), c(0.0, 0.0)], [c(0.0, 0.0), c(2.0, 0.0)]];
        let l = regularised_inverse(&d, 0.01);
        let p = d[0][0];
        assert!((l[0][0] - p.conj() / (p.norm_sqr() + 0.01)).norm() < 1e-12);
        assert!(l[0][1].norm() < 1e-15 && l[1][0].norm() < 1e-15);
    }
    use crate::control::PidGains;
    use crate::plant::{FrequencyPoints, PlantMode, Provenance};

    fn plant() -> PlantModel {
        let axis = AxisPlant {
            dc_gain_um_per_v: 0.3,
            feedthrough_um_per_v: 0.003,
            modes: vec![PlantMode {
                freq_hz: 420.0,
                damping_ratio: 0.015,
                residue_um_per_v: 0.297,
            }],
            delay_s: 46e-6,
            fit_rms_db: 0.0,
            measured: FrequencyPoints {
                freq_hz: vec![1.0, 500.0],
                magnitude_um_per_v: vec![0.3, 0.1],
                phase_deg: vec![0.0, -180.0],
            },
        };
        PlantModel {
            provenance: Provenance::default(),
            x: axis.clone(),
            y: axis,
            coupling_x_to_y_pct: 0.0,
            coupling_y_to_x_pct: 0.0,
        }
    }

    #[test]
    fn on_its_own_model_the_learning_converges_monotonically() {
        // The plant the learner assumes, run in time: trial error = r − P c, with the
        // correction through the model's own path (no feedback).
        let p = plant();
        let dt = 1e-4;
        let ticks = 4000;
        let learner = Learner::new(
            &p,
            &[
                AxisDesign::pid(PidGains::default()),
                AxisDesign::pid(PidGains::default()),
            ],
            Mode::DynamicFeedforward,
            dt,
            ticks,
            &LearningConfig::default(),
        );
        let reference: Vec<f64> = (0..ticks)
            .map(|k| {
                let t = k as f64 * dt;
                let ramp = (t / 0.05).min(1.0);
                ramp * 5.0 * (2.0 * PI * 180.0 * t).sin()
            })
            .collect();
        let mut trial = |c: &[[f64; 2]]| -> Result<(Iteration, Vec<[f64; 2]>), ()> {
            // y = G_n(c) through the discrete model, one tick later (the sample's pairing).
            let mut model = crate::plant::DiscretePlant::new(&p.x, dt);
            let mut errors = vec![[0.0; 2]; ticks];
            for k in 0..ticks {
                // The correction is a displacement: through the plant at unit DC gain.
                let dc = p.x.dc_gain_um_per_v;
                let y = model.hold(c[k][0] / dc);
                errors[k] = [reference[(k + 1).min(ticks - 1)] - y, 0.0];
            }
            let rms = (errors.iter().map(|e| e[0] * e[0]).sum::<f64>() / ticks as f64).sqrt();
            let max = errors.iter().map(|e| e[0].abs()).fold(0.0, f64::max);
            Ok((
                Iteration {
                    e_rms_um: rms,
                    e_max_um: max,
                },
                errors,
            ))
        };
        let out = learn(&learner, ticks, 10, &mut trial, &mut |_, _| {}).unwrap();
        let rms: Vec<f64> = out.iterations.iter().map(|i| i.e_rms_um).collect();
        // The model the test runs rounds the 46 µs delay to whole ticks, which the
        // learner does not know: a realistic model error, which sets a floor. Down to
        // it every trial improves (by about 1 − γ = 0.2 at first), and the learner
        // stops on the first trial that does not, keeping the best.
        for w in rms.windows(2).take(out.best) {
            assert!(w[1] < w[0], "not monotone before the floor: {rms:?}");
        }
        assert!(out.best >= 5, "{rms:?}");
        assert!(rms[out.best] < 0.01 * rms[0], "{rms:?}");
        assert!(rms[1] < 0.3 * rms[0], "{rms:?}");
    }
}
