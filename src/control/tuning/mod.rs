//! Tuning helpers: PID gains from an open-loop step test by a documented rule, and the
//! loop's frequency response with its gain and phase margins and bandwidth.
//!
//! ## The step-response rule
//!
//! The paper tuned its PID by step response (SPEC §5). A flexure stage is a lightly
//! damped resonance on top of a static gain, so what limits the gains is the loop gain
//! at the resonance, not a time constant (Ziegler–Nichols or SIMC rules, made for lag
//! plants, give unstable gains here). From a small open-loop voltage step the workbench
//! reads the static gain K (µm/V), the ringing frequency f_r and the damping ratio ζ
//! (logarithmic decrement of successive ringing peaks). At the resonance the plant's gain
//! is about K/(2ζ); the integral and proportional terms act there in quadrature, so
//! giving each half the budget of a gain margin GM,
//!
//! ```text
//! Ki = 2ζ ω_r / (√2 · GM · K)        Kp = 2ζ / (√2 · GM · K)        Kd = 0
//! ```
//!
//! makes |L(jω_r)| = 1/GM. GM = 2.5 (8 dB) is the default. The resulting loop is
//! integral-dominant, with a bandwidth of a few tens of hertz: ample for the paper's
//! 0.5–1 Hz trajectories, where the feedforward does the heavy lifting.

use std::f64::consts::PI;

use serde::Serialize;

use nalgebra::Complex;

use super::controller::ControlConfig;
use super::feedback::AxisDesign;
use super::pid::PidGains;
use crate::plant::AxisPlant;
use crate::stage::{Axis, Stage, StageError, run_waveform};

mod margins;
mod rules;
use margins::Walk;
pub use margins::{LoopMargins, disk_gain_phase, figures_of_loop};
pub use rules::{
    StepIdentification, TuningError, gains_from_plant, gains_from_step, step_test,
    step_test_samples,
};

/// Points of the fine grid [`analyse`] lays across each mode (±6 ζ of its frequency).
pub const MODE_GRID_POINTS: usize = 120;

/// Aliases summed on each side in [`analyse`].
pub const ALIASES: i32 = 12;

/// The plant behind a zero-order hold, as seen at the sampler (period `t`):
/// Σ_k G(f + k/T) · ZOH(f + k/T), as (re, im).
pub fn sampled_plant(plant: &AxisPlant, f: f64, t: f64) -> (f64, f64) {
    let mut sum = (0.0, 0.0);
    for k in -ALIASES..=ALIASES {
        let fk = f + f64::from(k) / t;
        if fk == 0.0 {
            continue;
        }
        // G at negative frequency is the conjugate of G at the positive one.
        let g = plant.response(fk.abs());
        let g = if fk < 0.0 { (g.0, -g.1) } else { g };
        // ZOH(jω) = e^{−jωT/2} · sin(ωT/2)/(ωT/2).
        let x = PI * fk * t;
        let sinc = x.sin() / x;
        let zoh = (sinc * (-x).cos(), sinc * (-x).sin());
        let v = cmul(g, zoh);
        sum = (sum.0 + v.0, sum.1 + v.1);
    }
    sum
}

fn cmul(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0)
}

/// The loop's frequency response and its figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoopAnalysis {
    /// Frequencies, Hz.
    pub freq_hz: Vec<f64>,
    /// |L|, dB: the physical loop `L = K_y·G`, broken at the plant input (the curve its
    /// `plant_input` margins are read from).
    pub magnitude_db: Vec<f64>,
    /// ∠L, degrees (unwrapped).
    pub phase_deg: Vec<f64>,
    /// |T| = |y/r|, dB.
    pub t_db: Vec<f64>,
    /// |S| = |e/r| = |1/(1 + L_t)|, dB.
    pub s_db: Vec<f64>,
    /// The loop's figures (margins, bandwidth, peaks, stability), flattened into the
    /// same object in JSON.
    #[serde(flatten)]
    pub figures: LoopFigures,
}

/// A plant's sampled response on a frequency grid, kept so that many designs can be
/// analysed on it without recomputing the plant (the tuner's inner loop).
#[derive(Debug, Clone)]
pub struct PlantGrid {
    /// Control period, s.
    pub dt_s: f64,
    /// Frequencies, Hz, ascending.
    pub freq_hz: Vec<f64>,
    zinv: Vec<Complex<f64>>,
    g: Vec<Complex<f64>>,
    /// |G(0)|, µm/V: what [`LoopFigures::input_disturbance_peak_db`] is relative to.
    dc_gain_um_per_v: f64,
}

/// The lowest frequency of a [`PlantGrid`], Hz: low enough that an integrating loop's
/// gain dwarfs 1 there, so the Nyquist count starts from the integrator's own phase.
pub const GRID_LOW_HZ: f64 = 1e-3;

impl PlantGrid {
    /// `points` log-spaced frequencies from [`GRID_LOW_HZ`] to 0.45 × the control rate
    /// (and the Nyquist frequency),
    /// and [`MODE_GRID_POINTS`] (or `per_mode`) more across each mode as the loop sees it
    /// (folded below Nyquist): a lightly damped peak is a few per cent wide, and a log grid
    /// of a few hundred points steps over it, which moves the gain margin by decibels.
    pub fn new(plant: &AxisPlant, control_rate_hz: f64, points: usize, per_mode: usize) -> Self {
        let t = 1.0 / control_rate_hz;
        let f_max = 0.45 * control_rate_hz;
        let mut grid: Vec<f64> = (0..points)
            .map(|i| {
                GRID_LOW_HZ * (f_max / GRID_LOW_HZ).powf(i as f64 / (points.max(2) - 1) as f64)
            })
            .collect();
        // Nyquist itself, where L is real, closes the Nyquist count.
        grid.push(0.5 * control_rate_hz);
        for m in &plant.modes {
            let fa = super::safety::folded_hz(m.freq_hz, 1.0 / t);
            let half = (6.0 * m.damping_ratio).clamp(0.02, 0.2) * fa;
            for j in 0..=per_mode {
                let f = fa - half + 2.0 * half * j as f64 / per_mode.max(1) as f64;
                if f > GRID_LOW_HZ && f < f_max {
                    grid.push(f);
                }
            }
        }
        grid.sort_by(f64::total_cmp);
        grid.dedup();
        let zinv = grid
            .iter()
            .map(|f| {
                let w = 2.0 * PI * f * t;
                Complex::new(w.cos(), -w.sin())
            })
            .collect();
        let g = grid
            .iter()
            .map(|&f| {
                let (re, im) = sampled_plant(plant, f, t);
                Complex::new(re, im)
            })
            .collect();
        Self {
            dt_s: t,
            freq_hz: grid,
            zinv,
            g,
            dc_gain_um_per_v: plant.dc_gain_um_per_v.abs(),
        }
    }

    /// The figures of `design` on this plant, without the per-frequency curves (the
    /// tuner's fast path).
    pub fn figures(&self, design: &AxisDesign) -> LoopFigures {
        self.figures_spanned(design, None, false)
    }

    /// [`Self::figures`], with the input loop also read over a span of plant gain
    /// (`span_stable`, `span_ms_db`). `lean`: only what the tuner's constraints read
    /// (the reference-to-output margins and Ms, and the disk margin, come out NaN).
    pub fn figures_spanned(
        &self,
        design: &AxisDesign,
        span: Option<(f64, f64)>,
        lean: bool,
    ) -> LoopFigures {
        let mut walk = Walk::spanned(span, lean);
        let k = design.response_plan(self.dt_s);
        let mut peak2 = 0.0f64;
        for i in 0..self.freq_hz.len() {
            let (kr, ky) = k.at(self.zinv[i]);
            let l = ky * self.g[i];
            walk.push(self.freq_hz[i], kr * self.g[i], l);
            peak2 = peak2.max(self.g[i].norm_sqr() / (l + 1.0).norm_sqr());
        }
        let mut f = walk.finish(self.freq_hz.last().copied().unwrap_or(f64::NAN));
        f.input_disturbance_peak_db = self.relative_db(peak2);
        f
    }

    /// A squared magnitude of G·S, relative to |G(0)|, in dB.
    fn relative_db(&self, peak2: f64) -> f64 {
        10.0 * (peak2 / (self.dc_gain_um_per_v * self.dc_gain_um_per_v)).log10()
    }

    /// Σ |1 − T| over the grid's points inside `band_hz`, and how many there are (the
    /// tuner's `iae` objective).
    pub fn error_in_band(&self, design: &AxisDesign, band_hz: (f64, f64)) -> (f64, usize) {
        let (mut sum, mut n) = (0.0, 0);
        let k = design.response_plan(self.dt_s);
        for i in 0..self.freq_hz.len() {
            let f = self.freq_hz[i];
            if f < band_hz.0 || f > band_hz.1 {
                continue;
            }
            let (kr, ky) = k.at(self.zinv[i]);
            let t = kr * self.g[i] / (ky * self.g[i] + 1.0);
            sum += (Complex::new(1.0, 0.0) - t).norm();
            n += 1;
        }
        (sum, n)
    }

    /// The physical loop `L = K_y·G` at each grid frequency, broken at the plant input
    /// (the curve the `plant_input` margins are read from): what the report's and
    /// `tune --plot`'s Bode plot draws.
    pub fn input_loop(&self, design: &AxisDesign) -> Vec<(f64, Complex<f64>)> {
        let k = design.response_plan(self.dt_s);
        (0..self.freq_hz.len())
            .map(|i| (self.freq_hz[i], k.at(self.zinv[i]).1 * self.g[i]))
            .collect()
    }

    /// The full analysis of `design` on this plant.
    pub fn analyse(&self, design: &AxisDesign) -> LoopAnalysis {
        let n = self.freq_hz.len();
        let mut walk = Walk::default();
        let mut out = LoopAnalysis {
            freq_hz: self.freq_hz.clone(),
            magnitude_db: Vec::with_capacity(n),
            phase_deg: Vec::with_capacity(n),
            t_db: Vec::with_capacity(n),
            s_db: Vec::with_capacity(n),
            figures: LoopFigures::NONE,
        };
        let mut prev = 0.0;
        let mut peak2 = 0.0f64;
        let k = design.response_plan(self.dt_s);
        for i in 0..n {
            let (kr, ky) = k.at(self.zinv[i]);
            let (gr, l) = (kr * self.g[i], ky * self.g[i]);
            peak2 = peak2.max(self.g[i].norm_sqr() / (l + 1.0).norm_sqr());
            let (t, s) = walk.push(self.freq_hz[i], gr, l);
            out.magnitude_db.push(20.0 * l.norm().log10());
            let mut p = l.arg().to_degrees();
            while p - prev > 180.0 {
                p -= 360.0;
            }
            while p - prev < -180.0 {
                p += 360.0;
            }
            out.phase_deg.push(p);
            prev = p;
            out.t_db.push(20.0 * t.norm().log10());
            out.s_db.push(20.0 * s.norm().log10());
        }
        out.figures = walk.finish(self.freq_hz.last().copied().unwrap_or(f64::NAN));
        out.figures.input_disturbance_peak_db = self.relative_db(peak2);
        out
    }
}

/// A loop's figures: what [`LoopAnalysis`] reads from its curves, and all the tuner's
/// fast path computes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LoopFigures {
    /// Gain margin of the tracking loop L_t = T/(1 − T), dB: the smallest change of loop
    /// gain, up or down, that reaches instability (|20 log |L_t|| where ∠L_t crosses
    /// −180°; infinite if it never does), given negative when the closed loop is
    /// unstable. With a damping loop, L_t is the tracking controller times the damped
    /// plant.
    pub gain_margin_db: f64,
    /// Phase margin of L_t, degrees: the least distance of ∠L_t from −180° where |L_t|
    /// crosses 1 (NaN if it never does).
    pub phase_margin_deg: f64,
    /// Gain-crossover frequency of L_t (the first), Hz.
    pub crossover_hz: f64,
    /// Closed-loop −3 dB bandwidth (the first frequency where |T| falls below −3 dB), Hz.
    pub bandwidth_hz: f64,
    /// Peak |T|, dB.
    pub peak_t_db: f64,
    /// Max |S| = max |e/r| (Ms), dB.
    pub ms_db: f64,
    /// Gain margin of the damping loop alone (broken at the plant input, tracking open),
    /// dB; infinite without one.
    pub damping_gain_margin_db: f64,
    /// Its phase margin, degrees (NaN if its gain never crosses 1).
    pub damping_phase_margin_deg: f64,
    /// Max |1/(1 + L)| of the whole loop broken at the plant input, dB (how much an
    /// input disturbance is amplified; equals `ms_db` for a one-degree-of-freedom loop).
    pub input_ms_db: f64,
    /// The margins of the physical loop, `L = K_y·G` broken at the plant input with
    /// everything else closed (Skogestad & Postlethwaite §2.4): what the amplifier and
    /// the stage close, whatever the reference path does.
    pub plant_input: LoopMargins,
    /// Whether the closed loop is stable (Nyquist: the encirclements of −1 by L, counted
    /// from the unwrapped phase of 1 + L up to the Nyquist frequency).
    pub stable: bool,
    /// Whether it stays stable for every plant gain g of the span it was read over
    /// (the loop g·L; `stable` when read at the nominal gain only).
    pub span_stable: bool,
    /// The largest max |1/(1 + g·L)| at the nominal gain and the span's ends, dB
    /// (`plant_input.ms_db` when read at the nominal gain only).
    pub span_ms_db: f64,
    /// The peak of |G·S| = |G/(1 + L)| relative to |G(0)|, dB: how far the closed loop
    /// lets a disturbance at the plant input (the hysteresis, the amplifier's noise) ring
    /// at a mode. It is the internal model's and the learning's correction path
    /// (`learning::correction_path`): a damping loop brings it down to a few dB, a loop
    /// that leaves a mode undamped (PID, notches) keeps the mode's whole peak.
    pub input_disturbance_peak_db: f64,
}

impl LoopFigures {
    /// No figures (an empty grid).
    pub const NONE: LoopFigures = LoopFigures {
        gain_margin_db: f64::NAN,
        phase_margin_deg: f64::NAN,
        crossover_hz: f64::NAN,
        bandwidth_hz: f64::NAN,
        peak_t_db: f64::NAN,
        ms_db: f64::NAN,
        damping_gain_margin_db: f64::NAN,
        damping_phase_margin_deg: f64::NAN,
        input_ms_db: f64::NAN,
        plant_input: LoopMargins::NONE,
        stable: false,
        span_stable: false,
        span_ms_db: f64::NAN,
        input_disturbance_peak_db: f64::NAN,
    };
}

/// L(e^{jωT}) = K_y(e^{jωT}) · G_zoh(e^{jωT}): the design's feedback path and the
/// *measured* plant (the session's identified model, its own delay included) as the
/// sampled loop sees it — the zero-order hold `(1 − e^{−sT})/(sT)` times the continuous
/// plant, summed over its aliases `G(j(ω + kω_s))`, |k| ≤ [`ALIASES`] (at 10 kHz the
/// aliases of a 422 Hz mode are negligible; over a 1 kHz link they are not). The loop
/// measures at the end of a period and holds the new voltage for the next, so the hold
/// is the whole loop delay (its e^{−jωT/2} and the sampler together give one period; no
/// further e^{−jωT}). T = G·K_r/(1 + L) and S = 1/(1 + L). Over `points` log-spaced
/// frequencies up to 0.45 × the control rate, and [`MODE_GRID_POINTS`] more across each
/// mode.
pub fn analyse(
    plant: &AxisPlant,
    design: &AxisDesign,
    control_rate_hz: f64,
    points: usize,
) -> LoopAnalysis {
    PlantGrid::new(plant, control_rate_hz, points, MODE_GRID_POINTS).analyse(design)
}

/// Why the loop gate refused a controller.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GateError {
    /// No identified plant to predict from.
    #[error(
        "the session has no measured plant, so the loop's margins cannot be predicted: measure it first (`piezo-workbench experiment sweep --save-session FILE`, or \"Measure plant\" in the PID-tuning panel)"
    )]
    NoPlant,
    /// An axis's gains are predicted unstable.
    #[error(
        "{axis} gains are predicted unstable at {rate_hz:.1} Hz on the measured plant (gain margin {gain_margin_db:.1} dB, phase margin {phase_margin_deg:.1}°): lower Kp and Ki, or run open/ff"
    )]
    Unstable {
        /// The axis (upper-case name).
        axis: &'static str,
        /// The control rate, Hz.
        rate_hz: f64,
        /// Predicted gain margin, dB.
        gain_margin_db: f64,
        /// Predicted phase margin, degrees.
        phase_margin_deg: f64,
    },
}

/// The gate every feedback run on a rig passes: both axes' gains, at the loop's rate, on
/// the session's measured plant, must be predicted stable. Returns both analyses.
pub fn gate(
    plant: Option<&crate::plant::PlantModel>,
    config: &ControlConfig,
) -> Result<[LoopAnalysis; 2], GateError> {
    let plant = plant.ok_or(GateError::NoPlant)?;
    let ax = analyse(
        &plant.x,
        &config.design(Axis::X),
        config.control_rate_hz,
        300,
    );
    let ay = analyse(
        &plant.y,
        &config.design(Axis::Y),
        config.control_rate_hz,
        300,
    );
    for (axis, a) in [("X", &ax), ("Y", &ay)] {
        if !a.figures.stable {
            return Err(GateError::Unstable {
                axis,
                rate_hz: config.control_rate_hz,
                gain_margin_db: a.figures.gain_margin_db,
                phase_margin_deg: a.figures.phase_margin_deg,
            });
        }
    }
    Ok([ax, ay])
}
