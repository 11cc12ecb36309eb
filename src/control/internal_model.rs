//! Internal-model feedback at the harmonics of a periodic planned reference.
//!
//! A periodic reference leaves a periodic error: the hysteresis model's mismatch, the
//! cross-axis coupling and whatever the linear inverse misses all repeat with the
//! reference's period, so the error sits at its harmonics. By the internal model
//! principle a loop that contains an oscillator at each of those frequencies drives the
//! error there to zero in steady state. Here each harmonic's oscillator is an adaptive
//! phasor (adaptive feedforward cancellation, Messner and Bodson, 1995, which is
//! equivalent to a resonant controller at that frequency; the issue's anchor is the
//! internal-model spiral scan):
//!
//! ```text
//! c[k] = Re Σₕ aₕ e^{jωₕ tₖ}               (displacement correction, µm)
//! aₕ  ← aₕ + 2μ · e[k] e^{−jωₕ tₖ} / P̂(ωₕ)
//! ```
//!
//! where `P̂` is the modelled path from the correction to the sampled error
//! ([`super::learning::correction_path`]: the measured plant and the loop's own
//! feedback). With the model's phase right to within 90° each phasor converges, at the
//! rate `1 − μ` per tick when it is exact; μ is set so the error decays with a time
//! constant of [`SETTLE_PERIODS`] fundamental periods. It is feedback, not learning:
//! nothing is carried from one run to the next, and it starts from zero every run.

use std::f64::consts::PI;

use nalgebra::Complex;

use super::feedback::AxisDesign;
use super::learning::correction_path;
use crate::plant::PlantModel;

/// The error's decay time constant, in periods of the fundamental.
pub const SETTLE_PERIODS: f64 = 1.0;

/// How far a mode's frequency may be from where it was measured, as a share.
pub const FREQUENCY_UNCERTAINTY: f64 = 0.01;

/// The most the path's phase may turn across a harmonic's band for an oscillator to be
/// put there, rad (60°: a third of the way to divergence is left for the model's other
/// errors).
pub const MAX_PHASE_SPREAD_RAD: f64 = PI / 3.0;

/// The most the bank's sensitivity on the model may peak (6 dB).
pub const MAX_SENSITIVITY: f64 = 2.0;

/// The most the correction path |P̂| may peak anywhere on the grid for a bank to run
/// (20 dB: a damping loop leaves it at 2.5–5 on the shipped stage and its perturbed
/// twins; a PID, with or without notches, at 30–40).
pub const MAX_PATH_PEAK: f64 = 10.0;

/// Each slowdown of the adaptation multiplies μ by this.
pub const SLOWDOWN: f64 = 0.7;

/// At most this many slowdowns per oscillator on average (0.7¹³ ≈ 1 % of the first
/// rate).
pub const MAX_SLOWDOWNS: usize = 13;

/// The most harmonics modelled per axis.
pub const MAX_HARMONICS: usize = 12;

#[derive(Debug, Clone, Copy)]
struct Harmonic {
    w_rad_per_s: f64,
    /// The angle's offset, rad: moved when the oscillator is retuned, so its angle
    /// `ω t + φ` stays continuous.
    phase: f64,
    /// Where it was put, rad/s (a retune stays within 10 % of it).
    w0_rad_per_s: f64,
    /// 2μ / P̂(ω).
    gain: Complex<f64>,
    a: Complex<f64>,
}

/// The oscillators of both axes.
#[derive(Debug, Clone)]
pub struct InternalModel {
    axes: [Vec<Harmonic>; 2],
}

impl InternalModel {
    /// Oscillators at the harmonics of `fundamental_hz` up to the top of the band the
    /// plant was measured over (the model is not trusted above it) and below 0.45 × the
    /// control rate, at most [`MAX_HARMONICS`].
    pub fn new(
        plant: &PlantModel,
        designs: &[AxisDesign; 2],
        feedback: bool,
        dt_s: f64,
        fundamental_hz: f64,
    ) -> Self {
        let lines: Vec<f64> = (1..=MAX_HARMONICS)
            .map(|h| h as f64 * fundamental_hz)
            .collect();
        Self::at_lines(plant, designs, feedback, dt_s, &lines)
    }

    /// Oscillators at the given line frequencies (those up to the top of the measured
    /// band and below 0.45 × the control rate): a reference whose lines are known but not
    /// harmonics of one fundamental (the airborne preset's rotor and structure). The
    /// adaptation settles in [`SETTLE_PERIODS`] periods of the lowest line.
    pub fn at_lines(
        plant: &PlantModel,
        designs: &[AxisDesign; 2],
        feedback: bool,
        dt_s: f64,
        lines_hz: &[f64],
    ) -> Self {
        let lowest_hz = lines_hz
            .iter()
            .copied()
            .filter(|f| f.is_finite() && *f > 0.0)
            .fold(f64::INFINITY, f64::min);
        if !lowest_hz.is_finite() {
            return Self {
                axes: [Vec::new(), Vec::new()],
            };
        }
        let fundamental_hz = lowest_hz;
        let mu0 = fundamental_hz * dt_s / SETTLE_PERIODS;
        let axes = [0, 1].map(|i| {
            let axis = if i == 0 { &plant.x } else { &plant.y };
            let path = |f: f64| correction_path(axis, &designs[i], feedback, dt_s, f);
            let top = axis
                .measured
                .freq_hz
                .last()
                .copied()
                .unwrap_or(0.2 / dt_s)
                .min(0.45 / dt_s);
            let wanted: Vec<f64> = lines_hz
                .iter()
                .copied()
                .filter(|f| f.is_finite() && *f > 0.0 && *f <= top)
                .take(MAX_HARMONICS)
                .collect();
            let candidates: Vec<(f64, Complex<f64>)> = wanted
                .iter()
                .map(|&f| (f, path(f)))
                .filter(|(f, p)| {
                    // The path's phase must stay near its value at the harmonic over the
                    // oscillator's bandwidth and the model's frequency uncertainty, or a
                    // small error in a lightly damped mode's frequency turns it past 90°.
                    let span = (fundamental_hz / PI).max(FREQUENCY_UNCERTAINTY * f);
                    let steps = 8;
                    (0..=steps).all(|j| {
                        let g = f - span + 2.0 * span * j as f64 / steps as f64;
                        (path(g) / p).arg().abs() <= MAX_PHASE_SPREAD_RAD
                    })
                })
                .collect();
            // The bank is a loop around the path: between the harmonics its skirts add
            // up, and near a closed-loop resonance they can move a pole out. Its
            // sensitivity on the model, |1 / (1 + P̂ C)|, is checked on a fine grid and the
            // adaptation slowed until it peaks under MAX_SENSITIVITY.
            let grid = sensitivity_grid(&wanted, fundamental_hz, top, &path);
            // A loop that leaves a lightly damped mode in the path (a plain PID, or one
            // that notches the mode out instead of damping it) amplifies the bank's
            // skirts there by the mode's whole peak, where the hysteresis path's phase is
            // least like the model's: such a loop gets no bank.
            let path_peak = grid.iter().map(|g| g.1.norm()).fold(0.0, f64::max);
            if path_peak > MAX_PATH_PEAK {
                return Vec::new();
            }
            let mut rates = vec![mu0; candidates.len()];
            for _ in 0..MAX_SLOWDOWNS * candidates.len().max(1) {
                let (peak, at_hz) = bank_sensitivity_peak(&grid, &candidates, &rates, dt_s);
                if peak <= MAX_SENSITIVITY {
                    break;
                }
                // Slow the two oscillators either side of the peak.
                let below = candidates.iter().rposition(|(f, _)| *f <= at_hz);
                let above = candidates.iter().position(|(f, _)| *f > at_hz);
                for j in [below, above].into_iter().flatten() {
                    rates[j] *= SLOWDOWN;
                }
            }
            candidates
                .iter()
                .zip(&rates)
                .map(|(&(f, p), &mu)| Harmonic {
                    w_rad_per_s: 2.0 * PI * f,
                    phase: 0.0,
                    w0_rad_per_s: 2.0 * PI * f,
                    gain: Complex::new(2.0 * mu, 0.0) / p,
                    a: Complex::new(0.0, 0.0),
                })
                .collect()
        });
        Self { axes }
    }

    /// Whether either axis has an oscillator (a loop that leaves a mode undamped in the
    /// path gets none).
    pub fn is_active(&self) -> bool {
        self.axes.iter().any(|a| !a.is_empty())
    }

    /// How many harmonics each axis models.
    pub fn harmonics(&self) -> [usize; 2] {
        [self.axes[0].len(), self.axes[1].len()]
    }

    /// The correction for the tick at `t_s`, µm per axis.
    pub fn correction(&self, t_s: f64) -> [f64; 2] {
        self.axes.each_ref().map(|hs| {
            hs.iter()
                .map(|h| (h.a * Complex::new(0.0, h.w_rad_per_s * t_s + h.phase).exp()).re)
                .sum()
        })
    }

    /// Forgets what it adapted (the correction returns to zero).
    pub fn clear(&mut self) {
        for h in self.axes.iter_mut().flatten() {
            h.a = Complex::new(0.0, 0.0);
        }
    }

    /// Learns from the sample error at the end of the tick that started at `t_s`.
    pub fn update(&mut self, t_s: f64, error_um: [f64; 2]) {
        for (hs, e) in self.axes.iter_mut().zip(error_um) {
            for h in hs {
                h.a += h.gain * e * Complex::new(0.0, -(h.w_rad_per_s * t_s + h.phase)).exp();
            }
        }
    }

    /// Moves each oscillator to the nearest of `lines_hz` within 10 % of where it was
    /// put (a line whose frequency drifts, as a tracking estimate follows it), at time
    /// `t_s`: its angle stays continuous there, and its gain is re-taken from the path
    /// at the new frequency (the same rate μ). Returns how many moved.
    pub fn retune(
        &mut self,
        plant: &PlantModel,
        designs: &[AxisDesign; 2],
        feedback: bool,
        dt_s: f64,
        t_s: f64,
        lines_hz: &[f64],
    ) -> usize {
        let mut moved = 0;
        for (i, hs) in self.axes.iter_mut().enumerate() {
            let axis = if i == 0 { &plant.x } else { &plant.y };
            for h in hs.iter_mut() {
                let f0 = h.w0_rad_per_s / (2.0 * PI);
                let Some(f) = lines_hz
                    .iter()
                    .copied()
                    .filter(|f| f.is_finite() && (f - f0).abs() <= 0.1 * f0)
                    .min_by(|a, b| (a - f0).abs().total_cmp(&(b - f0).abs()))
                else {
                    continue;
                };
                let w = 2.0 * PI * f;
                if w == h.w_rad_per_s {
                    continue;
                }
                let old = correction_path(
                    axis,
                    &designs[i],
                    feedback,
                    dt_s,
                    h.w_rad_per_s / (2.0 * PI),
                );
                let new = correction_path(axis, &designs[i], feedback, dt_s, f);
                if new.norm() == 0.0 || !new.norm().is_finite() {
                    continue;
                }
                h.gain = h.gain * old / new;
                h.phase = (h.phase + (h.w_rad_per_s - w) * t_s).rem_euclid(2.0 * PI);
                h.w_rad_per_s = w;
                moved += 1;
            }
        }
        moved
    }
}

/// Watches the error period by period and tells when the bank diverges: a period whose
/// rms error (the worse axis), relative to the reference's own motion in that period
/// (the rms of its change per tick, so a lead-in's growing amplitude does not count),
/// is over twice the best period's, while the error is also over a limit (a share of
/// the stroke that the dynamic feedforward alone stays well under: a blow-up, not a
/// stage whose error ratio moves as its motion starts and stops).
#[derive(Debug, Clone)]
pub struct Watch {
    period_ticks: usize,
    ticks: usize,
    error_sq: f64,
    motion_sq: f64,
    last_reference_um: Option<[f64; 2]>,
    best_ratio: f64,
    limit_um: f64,
}

/// The watch's limit, as a share of the stroke: a period's rms error above it can be a
/// divergence.
pub const WATCH_LIMIT_OF_STROKE: f64 = 0.05;

impl Watch {
    /// A watch over periods of `fundamental_hz` at tick `dt_s`, for a path of stroke
    /// `stroke_um`.
    pub fn new(fundamental_hz: f64, dt_s: f64, stroke_um: f64) -> Self {
        Self {
            limit_um: WATCH_LIMIT_OF_STROKE * stroke_um,
            period_ticks: ((1.0 / (fundamental_hz * dt_s)).round() as usize).max(1),
            ticks: 0,
            error_sq: 0.0,
            motion_sq: 0.0,
            last_reference_um: None,
            best_ratio: f64::INFINITY,
        }
    }

    /// One sample; when its period ends in divergence, returns that period's rms error
    /// and the rms error the best period's ratio would have given at this motion, µm.
    pub fn push(&mut self, error_um: [f64; 2], reference_um: [f64; 2]) -> Option<(f64, f64)> {
        self.error_sq += error_um[0].powi(2).max(error_um[1].powi(2));
        if let Some(last) = self.last_reference_um {
            self.motion_sq += (reference_um[0] - last[0])
                .powi(2)
                .max((reference_um[1] - last[1]).powi(2));
        }
        self.last_reference_um = Some(reference_um);
        self.ticks += 1;
        if self.ticks < self.period_ticks {
            return None;
        }
        let n = self.ticks as f64;
        let (rms, motion) = ((self.error_sq / n).sqrt(), (self.motion_sq / n).sqrt());
        self.ticks = 0;
        self.error_sq = 0.0;
        self.motion_sq = 0.0;
        if motion <= 0.0 {
            return None;
        }
        let ratio = rms / motion;
        let diverged = ratio > 2.0 * self.best_ratio && rms > self.limit_um;
        let best = self.best_ratio * motion;
        self.best_ratio = self.best_ratio.min(ratio);
        diverged.then_some((rms, best))
    }
}

/// The path on a fine grid from a quarter of the lowest line to that much above the
/// top, between the lines (never on them, where the bank's gain is infinite):
/// (Hz, P̂).
fn sensitivity_grid(
    lines_hz: &[f64],
    lowest_hz: f64,
    top_hz: f64,
    path: &dyn Fn(f64) -> Complex<f64>,
) -> Vec<(f64, Complex<f64>)> {
    let step = (lowest_hz / 64.0).min(0.5);
    let n = ((top_hz + lowest_hz) / step) as usize;
    (0..n)
        .map(|k| 0.25 * lowest_hz + (k as f64 + 0.5) * step)
        .filter(|f| lines_hz.iter().all(|l| (f - l).abs() > 0.25 * step))
        .map(|f| (f, path(f)))
        .collect()
}

/// The peak of |1 / (1 + P̂ C)| on `grid` and where it is, Hz, where C is the bank of
/// `harmonics` at `rates`: each oscillator is the linear filter
/// `C_h(z) = ½ [g e^{jω}/(z − e^{jω}) + ḡ e^{−jω}/(z − e^{−jω})]`, `g = 2μ/P̂(ω)`, ω per tick.
fn bank_sensitivity_peak(
    grid: &[(f64, Complex<f64>)],
    harmonics: &[(f64, Complex<f64>)],
    rates: &[f64],
    dt_s: f64,
) -> (f64, f64) {
    grid.iter()
        .map(|&(f, p)| {
            let z = Complex::new(0.0, 2.0 * PI * f * dt_s).exp();
            let c: Complex<f64> = harmonics
                .iter()
                .zip(rates)
                .map(|(&(fh, ph), &mu)| {
                    let g = Complex::new(2.0 * mu, 0.0) / ph;
                    let w = Complex::new(0.0, 2.0 * PI * fh * dt_s).exp();
                    (g * w / (z - w) + g.conj() * w.conj() / (z - w.conj())) * 0.5
                })
                .sum();
            (1.0 / (p * c + 1.0).norm(), f)
        })
        .fold((0.0, f64::NAN), |a, b| if b.0 > a.0 { b } else { a })
}
