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

use super::controller::ControlConfig;
use super::pid::PidGains;
use crate::filters::Biquad;
use crate::plant::AxisPlant;
use crate::stage::{Axis, Stage, StageError, run_waveform};

/// What an open-loop step test found.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepIdentification {
    /// Static gain, µm/V.
    pub gain_um_per_v: f64,
    /// Ringing frequency, Hz.
    pub ringing_hz: f64,
    /// Damping ratio from the logarithmic decrement.
    pub damping_ratio: f64,
}

/// Why a step test read nothing.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TuningError {
    /// The stage faulted or was stopped (it is at 0 V).
    #[error(transparent)]
    Stage(#[from] StageError),
    /// No oscillation to read a resonance from.
    #[error("the step response shows no ringing to read a resonance from")]
    NoRinging,
    /// Too little of it to read the damping.
    #[error("too few ringing peaks to read the damping")]
    TooFewPeaks,
}

/// Samples a step test plays at `fs`: 0.5 s bias ramp, 0.3 s hold, 0.2 s step.
pub fn step_test_samples(fs: f64) -> usize {
    (0.5 * fs) as usize + (0.3 * fs) as usize + (0.2 * fs) as usize
}

/// Runs a small open-loop step on one axis (bias, settle, step, record) and reads K,
/// f_r and ζ from the response.
pub fn step_test(
    stage: &mut dyn Stage,
    axis: Axis,
    bias_v: f64,
    step_v: f64,
) -> Result<StepIdentification, TuningError> {
    let fs = stage.capabilities().sample_rate_hz;
    let n_bias = (0.5 * fs) as usize;
    let n_hold = (0.3 * fs) as usize;
    let n_step = (0.2 * fs) as usize;
    let mut drive: Vec<f64> = (0..n_bias)
        .map(|i| bias_v * 0.5 * (1.0 - (PI * i as f64 / n_bias as f64).cos()))
        .collect();
    drive.extend(std::iter::repeat_n(bias_v, n_hold));
    drive.extend(std::iter::repeat_n(bias_v + step_v, n_step));
    let zeros = vec![0.0; drive.len()];
    let m = match axis {
        Axis::X => run_waveform(stage, &drive, &zeros),
        Axis::Y => run_waveform(stage, &zeros, &drive),
    }?;
    let _ = stage.go_safe();
    let y = match axis {
        Axis::X => &m.x_um,
        Axis::Y => &m.y_um,
    };
    let before = &y[n_bias + n_hold - (0.05 * fs) as usize..n_bias + n_hold];
    let after = &y[n_bias + n_hold..];
    let y0 = before.iter().sum::<f64>() / before.len() as f64;
    let tail = &after[after.len() - (0.05 * fs) as usize..];
    let y1 = tail.iter().sum::<f64>() / tail.len() as f64;
    let gain_um_per_v = (y1 - y0) / step_v;
    // Ringing about the final value in the first 30 ms: zero crossings give the
    // period, successive positive peaks the decrement. Later the slower-decaying share
    // of a second mode (the carrier's rotation) beats with the first and the decrement
    // stops meaning one mode's damping.
    let ring: Vec<f64> = after[..(0.03 * fs) as usize]
        .iter()
        .map(|v| v - y1)
        .collect();
    let crossings: Vec<usize> = (1..ring.len())
        .filter(|&i| ring[i - 1] < 0.0 && ring[i] >= 0.0)
        .collect();
    if crossings.len() < 3 {
        return Err(TuningError::NoRinging);
    }
    let periods =
        (crossings[crossings.len() - 1] - crossings[0]) as f64 / (crossings.len() - 1) as f64;
    let ringing_hz = fs / periods;
    let peaks: Vec<f64> = crossings
        .windows(2)
        .map(|w| {
            ring[w[0]..w[1]]
                .iter()
                .cloned()
                .fold(f64::NEG_INFINITY, f64::max)
        })
        .filter(|p| *p > 0.0)
        .collect();
    if peaks.len() < 2 {
        return Err(TuningError::TooFewPeaks);
    }
    let cycles = (peaks.len() - 1) as f64;
    let delta = (peaks[0] / peaks[peaks.len() - 1]).ln() / cycles;
    let damping_ratio = delta / (4.0 * PI * PI + delta * delta).sqrt();
    Ok(StepIdentification {
        gain_um_per_v,
        ringing_hz,
        damping_ratio,
    })
}

/// The resonance-limited rule above, for gain margin `gm`.
pub fn gains_from_step(id: &StepIdentification, gm: f64) -> PidGains {
    let share = std::f64::consts::SQRT_2 * gm * id.gain_um_per_v;
    let wr = 2.0 * PI * id.ringing_hz;
    PidGains {
        kp_v_per_um: 2.0 * id.damping_ratio / share,
        ki_v_per_um_s: 2.0 * id.damping_ratio * wr / share,
        kd_v_s_per_um: 0.0,
        tf_s: PidGains::default().tf_s,
    }
}

/// The resonance-limited rule for a measured multi-mode plant: at each mode the plant's
/// gain is |G(jωᵢ)| (the measured model's, not a guess from K/2ζ); Kp and Ki share the
/// budget in quadrature there, `Kp = 1/(√2·GM·|G(jωᵢ)|)`, `Ki = ωᵢ·Kp`, and the mode that
/// allows the least wins. For one mode, |G(jω_r)| ≈ K/(2ζ) and this is the step rule.
/// `None` without modes.
pub fn gains_from_plant(plant: &AxisPlant, gm: f64) -> Option<PidGains> {
    plant
        .modes
        .iter()
        .map(|m| {
            let g = plant.response(m.freq_hz);
            let mag = g.0.hypot(g.1).max(1e-12);
            let kp = 1.0 / (std::f64::consts::SQRT_2 * gm * mag);
            (kp, 2.0 * PI * m.freq_hz * kp)
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(kp, ki)| PidGains {
            kp_v_per_um: kp,
            ki_v_per_um_s: ki,
            kd_v_s_per_um: 0.0,
            tf_s: PidGains::default().tf_s,
        })
}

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
    /// |L|, dB.
    pub magnitude_db: Vec<f64>,
    /// ∠L, degrees (unwrapped).
    pub phase_deg: Vec<f64>,
    /// Gain margin, dB (infinite if the phase never crosses −180°).
    pub gain_margin_db: f64,
    /// Phase margin, degrees (NaN if |L| never crosses 1).
    pub phase_margin_deg: f64,
    /// Gain-crossover frequency, Hz.
    pub crossover_hz: f64,
    /// Closed-loop −3 dB bandwidth, Hz.
    pub bandwidth_hz: f64,
    /// Whether the margins are both positive.
    pub stable: bool,
}

/// L(e^{jωT}) = C(e^{jωT}) · G_zoh(e^{jωT}): the controller and the *measured* plant
/// (the session's identified model, its own delay included) as the sampled loop sees it
/// — the zero-order hold `(1 − e^{−sT})/(sT)` times the continuous plant, summed over its
/// aliases `G(j(ω + kω_s))`, |k| ≤ [`ALIASES`] (at 10 kHz the aliases of a 422 Hz mode
/// are negligible; over a 1 kHz link they are not). The loop measures at the end of a
/// period and holds the new voltage for the next, so the hold is the whole loop delay
/// (its e^{−jωT/2} and the sampler together give one period; no further e^{−jωT}).
/// Over `points` log-spaced frequencies up to 0.45 × the control rate, and
/// [`MODE_GRID_POINTS`] more across each mode.
pub fn analyse(
    plant: &AxisPlant,
    gains: &PidGains,
    config: &ControlConfig,
    points: usize,
) -> LoopAnalysis {
    let t = 1.0 / config.control_rate_hz;
    let f_max = 0.45 * config.control_rate_hz;
    let notch = config
        .notch
        .map(|n| Biquad::notch(n.freq_hz, n.damping_ratio, t));
    let a = gains.tf_s / (gains.tf_s + t);
    // A log grid, plus a fine linear one across each mode as the loop sees it (folded
    // below Nyquist): a lightly damped peak is a few per cent wide, and a log grid of a
    // few hundred points steps over it, which moves the gain margin by decibels.
    let mut grid: Vec<f64> = (0..points)
        .map(|i| 0.1 * (f_max / 0.1).powf(i as f64 / (points.max(2) - 1) as f64))
        .collect();
    for m in &plant.modes {
        let fa = super::safety::folded_hz(m.freq_hz, 1.0 / t);
        let half = (6.0 * m.damping_ratio).clamp(0.02, 0.2) * fa;
        for j in 0..=MODE_GRID_POINTS {
            let f = fa - half + 2.0 * half * j as f64 / MODE_GRID_POINTS as f64;
            if f > 0.1 && f < f_max {
                grid.push(f);
            }
        }
    }
    grid.sort_by(f64::total_cmp);
    grid.dedup();
    let points = grid.len();
    let mut freq_hz = Vec::with_capacity(points);
    let mut l = Vec::with_capacity(points);
    for &f in &grid {
        let w = 2.0 * PI * f * t;
        let zinv = (w.cos(), -w.sin());
        let one_minus_zinv = (1.0 - zinv.0, -zinv.1);
        // Integrator Ki T / (1 − z⁻¹)
        let d = one_minus_zinv.0 * one_minus_zinv.0 + one_minus_zinv.1 * one_minus_zinv.1;
        let integ = (
            gains.ki_v_per_um_s * t * one_minus_zinv.0 / d,
            -gains.ki_v_per_um_s * t * one_minus_zinv.1 / d,
        );
        // Derivative (1 − a)(1 − z⁻¹)/T / (1 − a z⁻¹)
        let den = (1.0 - a * zinv.0, -a * zinv.1);
        let dd = den.0 * den.0 + den.1 * den.1;
        let num = (
            (1.0 - a) * one_minus_zinv.0 / t,
            (1.0 - a) * one_minus_zinv.1 / t,
        );
        let deriv = (
            (num.0 * den.0 + num.1 * den.1) / dd,
            (num.1 * den.0 - num.0 * den.1) / dd,
        );
        let mut c = (
            gains.kp_v_per_um + integ.0 + gains.kd_v_s_per_um * deriv.0,
            integ.1 + gains.kd_v_s_per_um * deriv.1,
        );
        if let Some(n) = &notch {
            let (m, p) = n.response(f, t);
            c = cmul(c, (m * p.cos(), m * p.sin()));
        }
        let g = sampled_plant(plant, f, t);
        let lv = cmul(c, g);
        freq_hz.push(f);
        l.push(lv);
    }
    let magnitude_db: Vec<f64> = l.iter().map(|v| 20.0 * v.0.hypot(v.1).log10()).collect();
    let mut phase_deg: Vec<f64> = Vec::with_capacity(points);
    let mut prev = 0.0;
    for v in &l {
        let mut p = v.1.atan2(v.0).to_degrees();
        while p - prev > 180.0 {
            p -= 360.0;
        }
        while p - prev < -180.0 {
            p += 360.0;
        }
        phase_deg.push(p);
        prev = p;
    }
    let mut crossover_hz = f64::NAN;
    let mut phase_margin_deg = f64::NAN;
    for i in 1..points {
        if magnitude_db[i - 1] >= 0.0 && magnitude_db[i] < 0.0 && crossover_hz.is_nan() {
            let w = magnitude_db[i - 1] / (magnitude_db[i - 1] - magnitude_db[i]);
            crossover_hz = freq_hz[i - 1] + w * (freq_hz[i] - freq_hz[i - 1]);
            let ph = phase_deg[i - 1] + w * (phase_deg[i] - phase_deg[i - 1]);
            phase_margin_deg = 180.0 + ph;
        }
    }
    // Gain margin: the smallest 1/|L| where the phase crosses −180° (mod 360°).
    let mut gain_margin_db = f64::INFINITY;
    for i in 1..points {
        let (p0, p1) = (phase_deg[i - 1], phase_deg[i]);
        let k0 = ((p0 + 180.0) / 360.0).floor();
        let k1 = ((p1 + 180.0) / 360.0).floor();
        if k0 != k1 {
            let target = k0.max(k1) * 360.0 - 180.0;
            let w = (target - p0) / (p1 - p0);
            let m = magnitude_db[i - 1] + w * (magnitude_db[i] - magnitude_db[i - 1]);
            gain_margin_db = gain_margin_db.min(-m);
        }
    }
    let bandwidth_hz = l
        .iter()
        .zip(&freq_hz)
        .find(|(v, _)| {
            let one_plus = (1.0 + v.0, v.1);
            v.0.hypot(v.1) / one_plus.0.hypot(one_plus.1) < std::f64::consts::FRAC_1_SQRT_2
        })
        .map_or(f64::NAN, |(_, f)| *f);
    let stable = gain_margin_db > 0.0 && (phase_margin_deg.is_nan() || phase_margin_deg > 0.0);
    LoopAnalysis {
        freq_hz,
        magnitude_db,
        phase_deg,
        gain_margin_db,
        phase_margin_deg,
        crossover_hz,
        bandwidth_hz,
        stable,
    }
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
    let ax = analyse(&plant.x, &config.gains_x, config, 300);
    let ay = analyse(&plant.y, &config.gains_y, config, 300);
    for (axis, a) in [("X", &ax), ("Y", &ay)] {
        if !a.stable {
            return Err(GateError::Unstable {
                axis,
                rate_hz: config.control_rate_hz,
                gain_margin_db: a.gain_margin_db,
                phase_margin_deg: a.phase_margin_deg,
            });
        }
    }
    Ok([ax, ay])
}

/// How fast ringing near `band_hz` dies away in the closed loop the measured plant and
/// `config`'s controller for one axis (`gains`) predict: the linear loop is simulated (the
/// plant's modes, feed-through and delay, held for each control period; the PID and
/// notch as they run), the reference steps by 1 µm, and the error through a band-pass at
/// `band_hz` (damping `band_zeta`, as the detector filters it) is read in windows of
/// `window_ticks`. Returns the fitted ratio of one window's RMS to the last's (1 if it does
/// not decay), or `None` if the simulation gives nothing to read.
///
/// Integral action at a lightly damped mode takes damping away (its phase is −90° there
/// on top of the mode's −90°), so the closed loop may ring far longer than the open-loop
/// ζ says; this is what the detector expects of a healthy loop.
pub fn predicted_band_decay(
    plant: &AxisPlant,
    gains: &PidGains,
    config: &ControlConfig,
    band_hz: f64,
    band_zeta: f64,
    window_ticks: usize,
) -> Option<f64> {
    let dt = 1.0 / config.control_rate_hz;
    let mut model = crate::plant::DiscretePlant::new(plant, dt);
    let mut pid = super::pid::Pid::new(*gains, dt);
    let mut notch = config
        .notch
        .map(|n| Biquad::notch(n.freq_hz, n.damping_ratio, dt));
    let mut band = Biquad::notch(band_hz, band_zeta, dt);
    let ticks = (0.3 / dt).ceil() as usize;
    let window_ticks = window_ticks.max(1);
    let mut rms = Vec::with_capacity(ticks / window_ticks + 1);
    let (mut y, mut sse) = (0.0, 0.0);
    for k in 0..ticks {
        let mut u = pid.step(1.0, y, false, false);
        if let Some(n) = &mut notch {
            u = n.step(u);
        }
        y = model.hold(u);
        let e = 1.0 - y;
        let b = e - band.step(e);
        sse += b * b;
        if (k + 1) % window_ticks == 0 {
            rms.push((sse / window_ticks as f64).sqrt());
            sse = 0.0;
        }
    }
    // A log-linear fit over the ringing: from the third window while it stays above a
    // thousandth of its peak.
    let peak = rms.iter().copied().fold(0.0, f64::max);
    let pts: Vec<(f64, f64)> = rms
        .iter()
        .enumerate()
        .skip(2)
        .take_while(|(_, r)| **r > 1e-3 * peak)
        .map(|(i, r)| (i as f64, r.ln()))
        .collect();
    if pts.len() < 3 || !peak.is_finite() {
        return None;
    }
    let n = pts.len() as f64;
    let (sx, sy) = pts.iter().fold((0.0, 0.0), |a, p| (a.0 + p.0, a.1 + p.1));
    let (mx, my) = (sx / n, sy / n);
    let (num, den) = pts.iter().fold((0.0, 0.0), |a, p| {
        (a.0 + (p.0 - mx) * (p.1 - my), a.1 + (p.0 - mx) * (p.0 - mx))
    });
    let d = (num / den).exp();
    d.is_finite().then_some(d.min(1.0))
}
