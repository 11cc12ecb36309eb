//! Measuring the loop on the stage, as it runs: the closed-loop frequency response
//! (complementary sensitivity T = y/r and sensitivity S = e/r, by a stepped sine on the
//! reference and lock-in at each frequency), the −3 dB bandwidth, peak |T| and max |S|,
//! the margins of the loop gain the measurement implies (L = T/S), and a shaped step.
//!
//! Nothing here reads the stage's configuration: it drives the reference of a running
//! [`ClosedLoop`] and reads what the loop measures, so it runs unchanged on the
//! simulated stage and on a rig.

use std::f64::consts::PI;

use serde::Serialize;

use super::closed_loop::ClosedLoop;
use super::metrics::{StepMetrics, step};
use crate::stage::{Axis, Stage};

/// How to measure.
#[derive(Debug, Clone, PartialEq)]
pub struct ResponseSettings {
    /// The axis whose reference is swept (the other holds its position).
    pub axis: Axis,
    /// Where both axes hold, µm (mid-travel keeps the drive off the rails).
    pub center_um: f64,
    /// Sine amplitude on the reference, µm (small: the loop is measured about a point).
    pub amplitude_um: f64,
    /// Lowest and highest frequency, Hz.
    pub freq_range_hz: (f64, f64),
    /// Frequencies, log-spaced.
    pub points: usize,
    /// More frequencies to measure (a fine grid across the measured plant's modes, where
    /// a log grid steps over the peak that sets the gain margin).
    pub extra_freqs_hz: Vec<f64>,
    /// Step height, µm.
    pub step_um: f64,
    /// Raised-cosine rise of the shaped step, s (smooth enough not to ring the mode).
    pub step_shape_s: f64,
}

impl Default for ResponseSettings {
    fn default() -> Self {
        Self {
            axis: Axis::X,
            center_um: 25.0,
            amplitude_um: 0.5,
            freq_range_hz: (1.0, 2_000.0),
            points: 40,
            extra_freqs_hz: Vec::new(),
            step_um: 5.0,
            step_shape_s: 2e-3,
        }
    }
}

/// One measured frequency.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ResponsePoint {
    /// Frequency, Hz.
    pub freq_hz: f64,
    /// |T|, dB.
    pub t_db: f64,
    /// ∠T, degrees.
    pub t_deg: f64,
    /// |S|, dB.
    pub s_db: f64,
}

/// What the measurement found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoopResponse {
    /// Closed-loop −3 dB bandwidth, Hz (the first frequency where |T| falls below
    /// −3 dB, interpolated in log f; the highest frequency measured if it never does).
    pub bandwidth_hz: f64,
    /// Peak |T|, dB.
    pub peak_t_db: f64,
    /// Max |S|, dB.
    pub ms_db: f64,
    /// Gain margin of L = T/S, dB (∞ if its phase never crosses −180° in the range).
    pub gain_margin_db: f64,
    /// Phase margin of L, degrees (NaN if |L| never crosses 1 in the range).
    pub phase_margin_deg: f64,
    /// The shaped step's figures (2 % band), if the step ran.
    pub step: Option<StepMetrics>,
    /// Trip reasons (empty if none).
    pub trips: Vec<String>,
    /// Every measured frequency.
    pub points: Vec<ResponsePoint>,
}

/// Lock-in sums of one signal at one frequency.
#[derive(Default, Clone, Copy)]
struct LockIn {
    re: f64,
    im: f64,
}

impl LockIn {
    fn push(&mut self, v: f64, phase: f64) {
        let (s, c) = phase.sin_cos();
        self.re += v * c;
        self.im -= v * s;
    }
}

/// Complex ratio a/b as (magnitude, phase rad).
fn ratio(a: LockIn, b: LockIn) -> (f64, f64) {
    let den = b.re * b.re + b.im * b.im;
    let re = (a.re * b.re + a.im * b.im) / den;
    let im = (a.im * b.re - a.re * b.im) / den;
    (re.hypot(im), im.atan2(re))
}

/// Runs the measurement on a running loop (it is left holding `center_um`).
pub fn measure<S: Stage>(lp: &mut ClosedLoop<S>, s: &ResponseSettings) -> LoopResponse {
    let k = match s.axis {
        Axis::X => 0,
        Axis::Y => 1,
    };
    let dt = lp.dt_s();
    let hold = [s.center_um; 2];
    let mut trips = Vec::new();
    // Settle at the centre from wherever the loop was.
    let mut alive = drive(lp, (0.3 / dt) as usize, |_| hold, |_, _| {});
    let (f_lo, f_hi) = s.freq_range_hz;
    let f_hi = f_hi.min(0.45 / dt);
    let mut points = Vec::new();
    let mut grid: Vec<f64> = (0..s.points.max(2))
        .map(|j| f_lo * (f_hi / f_lo).powf(j as f64 / (s.points.max(2) - 1) as f64))
        .chain(
            s.extra_freqs_hz
                .iter()
                .copied()
                .filter(|f| *f > f_lo && *f < f_hi),
        )
        .collect();
    grid.sort_by(f64::total_cmp);
    for f in grid {
        if !alive {
            break;
        }
        // Settle, then measure over (nearly) whole periods: the window is rounded to the
        // tick, which leaks a fraction of a sample out of thousands. The frequency itself
        // is not rounded to a whole number of ticks per period, so a fine grid across a
        // mode stays fine.
        let period_ticks = 1.0 / (f * dt);
        let period = period_ticks.round().max(2.0) as usize;
        let settle = (period_ticks * ((0.05 * f).ceil()).max(3.0)).ceil() as usize;
        let measure = (period_ticks * ((0.1 * f).ceil()).max(5.0)).round() as usize;
        let (a, c) = (s.amplitude_um, s.center_um);
        let w = 2.0 * PI * f * dt;
        let reference = move |i: usize| {
            let mut r = hold;
            // The amplitude rises over the first period, so the sine starts smoothly.
            let fade = (i as f64 / period as f64).min(1.0);
            let fade = 0.5 * (1.0 - (PI * fade).cos());
            r[k] = c + a * fade * (w * i as f64).sin();
            r
        };
        let mut sums = [LockIn::default(); 3];
        alive = drive(lp, settle + measure, reference, |i, smp| {
            if i >= settle {
                let ph = w * i as f64;
                sums[0].push(smp.reference_um[k] - c, ph);
                sums[1].push(smp.measured_um[k] - c, ph);
                sums[2].push(smp.error_um[k], ph);
            }
        });
        if alive {
            let (t_mag, t_ph) = ratio(sums[1], sums[0]);
            let (s_mag, _) = ratio(sums[2], sums[0]);
            points.push(ResponsePoint {
                freq_hz: f,
                t_db: 20.0 * t_mag.log10(),
                t_deg: t_ph.to_degrees(),
                s_db: 20.0 * s_mag.log10(),
            });
        }
    }
    // The shaped step.
    let mut step_metrics = None;
    if alive {
        alive = drive(lp, (0.1 / dt) as usize, |_| hold, |_, _| {});
    }
    if alive {
        let n_shape = (s.step_shape_s / dt).round().max(1.0) as usize;
        let (c, h) = (s.center_um, s.step_um);
        let n = (0.3 / dt) as usize;
        let mut t = Vec::with_capacity(n);
        let mut y = Vec::with_capacity(n);
        let reference = move |i: usize| {
            let mut r = hold;
            let x = (i as f64 / n_shape as f64).min(1.0);
            r[k] = c + h * 0.5 * (1.0 - (PI * x).cos());
            r
        };
        alive = drive(lp, n, reference, |i, smp| {
            t.push(i as f64 * dt);
            y.push(smp.measured_um[k]);
        });
        if alive {
            step_metrics = step(&t, &y, c, c + h, 0.0, 2.0);
        }
    }
    if let Some(reason) = lp.tripped() {
        trips.push(reason.to_string());
    }
    let (gain_margin_db, phase_margin_deg) = margins(&points);
    LoopResponse {
        bandwidth_hz: bandwidth(&points),
        peak_t_db: points
            .iter()
            .map(|p| p.t_db)
            .fold(f64::NEG_INFINITY, f64::max),
        ms_db: points
            .iter()
            .map(|p| p.s_db)
            .fold(f64::NEG_INFINITY, f64::max),
        gain_margin_db,
        phase_margin_deg,
        step: step_metrics,
        trips,
        points,
    }
}

/// A fine grid across each of a measured plant's modes as the loop sees them (folded
/// below the loop's Nyquist frequency): `per_mode` points over ±6ζ of the mode.
pub fn mode_grid(
    plant: &crate::plant::AxisPlant,
    control_rate_hz: f64,
    per_mode: usize,
) -> Vec<f64> {
    let mut out = Vec::new();
    for m in &plant.modes {
        let fa = super::safety::folded_hz(m.freq_hz, control_rate_hz);
        let half = (6.0 * m.damping_ratio).clamp(0.02, 0.2) * fa;
        for j in 0..per_mode {
            out.push(fa - half + 2.0 * half * j as f64 / (per_mode.max(2) - 1) as f64);
        }
    }
    out
}

/// Runs `n` ticks with reference `reference(i)`, showing each sample to `see`; false
/// once the loop has tripped.
fn drive<S: Stage>(
    lp: &mut ClosedLoop<S>,
    n: usize,
    mut reference: impl FnMut(usize) -> [f64; 2],
    mut see: impl FnMut(usize, &super::Sample),
) -> bool {
    for i in 0..n {
        let sample = lp.tick(reference(i));
        see(i, &sample);
        if lp.tripped().is_some() {
            return false;
        }
    }
    true
}

/// The first −3 dB crossing of |T|, interpolated in log f.
fn bandwidth(points: &[ResponsePoint]) -> f64 {
    for w in points.windows(2) {
        let (a, b) = (w[0], w[1]);
        if a.t_db >= -3.0 && b.t_db < -3.0 {
            let x = (a.t_db + 3.0) / (a.t_db - b.t_db);
            return (a.freq_hz.ln() + x * (b.freq_hz.ln() - a.freq_hz.ln())).exp();
        }
    }
    match points.first() {
        Some(p) if p.t_db < -3.0 => p.freq_hz,
        _ => points.last().map_or(f64::NAN, |p| p.freq_hz),
    }
}

/// Gain and phase margin of L = T/S from the measured points: L's magnitude and phase
/// follow from T and S = 1 − T (the measured S is used for its magnitude only).
fn margins(points: &[ResponsePoint]) -> (f64, f64) {
    // L = T / (1 − T), from T's magnitude and phase.
    let l: Vec<(f64, f64, f64)> = points
        .iter()
        .map(|p| {
            let (m, ph) = (10f64.powf(p.t_db / 20.0), p.t_deg.to_radians());
            let (tr, ti) = (m * ph.cos(), m * ph.sin());
            let (dr, di) = (1.0 - tr, -ti);
            let den = dr * dr + di * di;
            let (lr, li) = ((tr * dr + ti * di) / den, (ti * dr - tr * di) / den);
            (p.freq_hz, lr.hypot(li), li.atan2(lr))
        })
        .collect();
    let mut gm = f64::INFINITY;
    let mut pm = f64::NAN;
    for w in l.windows(2) {
        let ((_, m0, p0), (_, m1, p1)) = (w[0], w[1]);
        // Phase crossing of −180°: the phase wraps from near −π to near +π. The
        // magnitude there is interpolated (in log) at the crossing of the unwrapped phase.
        if p0 < 0.0 && p1 > 0.0 && (p0 - p1).abs() > PI && gm.is_infinite() {
            let p1u = p1 - 2.0 * PI;
            let x = ((-PI - p0) / (p1u - p0)).clamp(0.0, 1.0);
            let m = (m0.ln() + x * (m1.ln() - m0.ln())).exp();
            gm = -20.0 * m.log10();
        }
        if m0 >= 1.0 && m1 < 1.0 && pm.is_nan() {
            let x = (m0.ln()) / (m0.ln() - m1.ln());
            let ph = p0 + x * (p1 - p0);
            pm = 180.0 + ph.to_degrees();
        }
    }
    (gm, pm)
}
