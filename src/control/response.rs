//! Measuring the loop on the stage, as it runs: the closed-loop frequency response
//! (complementary sensitivity T = y/r and S = e/r, by a stepped sine on the reference and
//! lock-in at each frequency), the −3 dB bandwidth, peak |T| and max |S|; the loop gain
//! itself, by a test sine added to the drive (L = −u_loop/u at the plant input: the
//! classical injection measurement, which holds for any structure, where L = T/(1 − T)
//! holds only for one degree of freedom), with its margins and Ms; and a shaped step.
//!
//! Nothing here reads the stage's configuration: it drives the reference of a running
//! [`ClosedLoop`] and reads what the loop measures, so it runs unchanged on the
//! simulated stage and on a rig.

use std::f64::consts::PI;

use nalgebra::Complex;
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
    /// Largest amplitude of the test signal added to the drive for the loop-gain
    /// measurement, V; less where the plant's gain would make it move more than
    /// [`INJECTION_TARGET_UM`] (0 skips it: the margins then come from T alone, which holds for a one-degree-of-
    /// freedom loop only).
    pub injection_v: f64,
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
            injection_v: 0.1,
            step_um: 5.0,
            step_shape_s: 2e-3,
        }
    }
}

/// The position amplitude the loop-gain test signal aims for at most, µm (the drive
/// amplitude is cut where the plant's gain is high).
pub const INJECTION_TARGET_UM: f64 = 0.05;

/// One measured frequency.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ResponsePoint {
    /// Frequency, Hz.
    pub freq_hz: f64,
    /// |T|, dB.
    pub t_db: f64,
    /// ∠T, degrees.
    pub t_deg: f64,
    /// |S| = |e/r|, dB.
    pub s_db: f64,
    /// |L|, dB, from the loop-gain measurement (NaN without it).
    pub l_db: f64,
    /// ∠L, degrees (NaN without it).
    pub l_deg: f64,
    /// |1/(1 + L)|, dB: the sensitivity at the plant input (NaN without it).
    pub s_loop_db: f64,
}

/// What the measurement found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoopResponse {
    /// Closed-loop −3 dB bandwidth, Hz (the first frequency where |T| falls below
    /// −3 dB, interpolated in log f; the highest frequency measured if it never does).
    pub bandwidth_hz: f64,
    /// Peak |T|, dB.
    pub peak_t_db: f64,
    /// Ms: max |S| = max |e/r|, dB.
    pub ms_db: f64,
    /// Gain margin of the tracking loop L_t = T/(1 − T) the measured T implies, dB (∞ if
    /// its phase never crosses −180° in the range). With a damping loop, L_t is the
    /// tracking controller times the damped plant, as the prediction defines it.
    pub gain_margin_db: f64,
    /// Phase margin of L_t, degrees (NaN if |L_t| never crosses 1 in the range).
    pub phase_margin_deg: f64,
    /// The whole loop broken at the plant input, from the injection measurement (absent
    /// without it): its margins and max |1/(1 + L)|.
    pub input_loop: Option<super::tuning::LoopMargins>,
    /// The shaped step's figures (2 % band), if the step ran.
    pub step: Option<StepMetrics>,
    /// Trip reasons (empty if none).
    pub trips: Vec<String>,
    /// Every measured frequency.
    pub points: Vec<ResponsePoint>,
}

/// One signal's component at one frequency: a least-squares fit of
/// `a + b·t + c·cos φ + d·sin φ` over the window, kept as its normal equations. The line
/// takes up a slow drift (creep, an integrator walking) that would otherwise leak into a
/// plain lock-in over a few periods, which matters most at the lowest frequencies, where
/// the window holds only a few periods. The component is `c − j·d`, in the convention
/// of a lock-in's `Σ v·e^{−jφ}`.
#[derive(Default, Clone, Copy)]
pub(crate) struct LockIn {
    normal: [[f64; 4]; 4],
    rhs: [f64; 4],
}

impl LockIn {
    /// Adds sample `v` at phase `phase` and time `t` (0 to 1 across the window).
    pub(crate) fn push(&mut self, v: f64, phase: f64, t: f64) {
        let (s, c) = phase.sin_cos();
        let basis = [1.0, t, c, s];
        for i in 0..4 {
            self.rhs[i] += basis[i] * v;
            for j in 0..4 {
                self.normal[i][j] += basis[i] * basis[j];
            }
        }
    }

    /// The fitted component `c − j·d` (zero if the window was too short to fit).
    fn component(&self) -> (f64, f64) {
        let m = nalgebra::Matrix4::from_fn(|i, j| self.normal[i][j]);
        let b = nalgebra::Vector4::from_fn(|i, _| self.rhs[i]);
        match m.lu().solve(&b) {
            Some(x) => (x[2], -x[3]),
            None => (0.0, 0.0),
        }
    }
}

/// Complex ratio a/b of two fitted components as (magnitude, phase rad).
pub(crate) fn ratio(a: LockIn, b: LockIn) -> (f64, f64) {
    let ((ar, ai), (br, bi)) = (a.component(), b.component());
    let den = br * br + bi * bi;
    let re = (ar * br + ai * bi) / den;
    let im = (ai * br - ar * bi) / den;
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
    let mut alive = drive(
        lp,
        (0.3 / dt) as usize,
        |_| hold,
        |_| [0.0; 2],
        |_, _, _| {},
    );
    let mut points = Vec::new();
    for f in grid(s, dt) {
        if !alive {
            break;
        }
        let (period, settle, measure) = windows(f, dt);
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
        let mut sums = [LockIn::default(); 4];
        alive = drive(
            lp,
            settle + measure,
            reference,
            |_| [0.0; 2],
            |i, smp, _| {
                if i >= settle {
                    let ph = w * i as f64;
                    let t = (i - settle) as f64 / measure as f64;
                    sums[0].push(smp.reference_um[k] - c, ph, t);
                    sums[1].push(smp.measured_um[k] - c, ph, t);
                    sums[2].push(smp.error_um[k], ph, t);
                    sums[3].push(smp.voltage_v[k], ph, t);
                }
            },
        );
        // The plant's gain here, y/u, from the same run: the test signal below is sized
        // so the position it causes stays small (a resonance near this frequency would
        // otherwise ring the stage into the detector).
        let plant_gain_um_per_v = ratio(sums[1], sums[3]).0;
        if alive {
            let (t_mag, t_ph) = ratio(sums[1], sums[0]);
            let (s_mag, _) = ratio(sums[2], sums[0]);
            points.push(ResponsePoint {
                freq_hz: f,
                t_db: 20.0 * t_mag.log10(),
                t_deg: t_ph.to_degrees(),
                s_db: 20.0 * s_mag.log10(),
                l_db: f64::NAN,
                l_deg: f64::NAN,
                s_loop_db: f64::NAN,
            });
        }
        if alive && s.injection_v > 0.0 {
            // The loop gain: a sine on the drive, the reference held.
            let d = s
                .injection_v
                .min(INJECTION_TARGET_UM / plant_gain_um_per_v.max(1e-9));
            let injection = move |i: usize| {
                let fade = (i as f64 / period as f64).min(1.0);
                let fade = 0.5 * (1.0 - (PI * fade).cos());
                let mut v = [0.0; 2];
                v[k] = d * fade * (w * i as f64).sin();
                v
            };
            let mut sums = [LockIn::default(); 2];
            alive = drive(
                lp,
                settle + measure,
                |_| hold,
                injection,
                |i, smp, fb| {
                    if i >= settle {
                        let ph = w * i as f64;
                        let t = (i - settle) as f64 / measure as f64;
                        sums[0].push(smp.voltage_v[k], ph, t);
                        sums[1].push(fb[k], ph, t);
                    }
                },
            );
            if alive && let Some(p) = points.last_mut() {
                // u = u_loop + d, so L = −u_loop/u.
                let (m, ph) = ratio(sums[1], sums[0]);
                let l = Complex::from_polar(m, ph + PI);
                p.l_db = 20.0 * l.norm().log10();
                p.l_deg = l.arg().to_degrees();
                p.s_loop_db = -20.0 * (l + 1.0).norm().log10();
            }
        }
    }
    // The shaped step.
    let mut step_metrics = None;
    if alive {
        alive = drive(
            lp,
            (0.1 / dt) as usize,
            |_| hold,
            |_| [0.0; 2],
            |_, _, _| {},
        );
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
        alive = drive(
            lp,
            n,
            reference,
            |_| [0.0; 2],
            |i, smp, _| {
                t.push(i as f64 * dt);
                y.push(smp.measured_um[k]);
            },
        );
        if alive {
            step_metrics = step(&t, &y, c, c + h, 0.0, 2.0);
        }
    }
    if let Some(reason) = lp.tripped() {
        trips.push(reason.to_string());
    }
    figures(points, step_metrics, trips)
}

/// The figures of a measured set of frequencies: bandwidth, peaks and both sets of
/// margins (those of the loop broken at the plant input where the injection ran).
pub(crate) fn figures(
    points: Vec<ResponsePoint>,
    step_metrics: Option<StepMetrics>,
    trips: Vec<String>,
) -> LoopResponse {
    let injected = points.iter().all(|p| p.l_db.is_finite()) && !points.is_empty();
    let input_loop = injected.then(|| {
        let l: Vec<(f64, Complex<f64>)> = points
            .iter()
            .map(|p| {
                (
                    p.freq_hz,
                    Complex::from_polar(10f64.powf(p.l_db / 20.0), p.l_deg.to_radians()),
                )
            })
            .collect();
        super::tuning::figures_of_loop(&l)
    });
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
        input_loop,
        step: step_metrics,
        trips,
        points,
    }
}

/// The frequencies a measurement visits, Hz, ascending.
pub fn grid(s: &ResponseSettings, dt: f64) -> Vec<f64> {
    let (f_lo, f_hi) = s.freq_range_hz;
    let f_hi = f_hi.min(0.45 / dt);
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
    grid
}

/// At frequency `f`: the period in ticks (rounded), and the settling and measuring
/// windows (`pub(crate)`: a board-side measurement sizes its records by them). The loop settles, then measures over (nearly) whole periods: the window is
/// rounded to the tick, which leaks a fraction of a sample out of thousands. The
/// frequency itself is not rounded to a whole number of ticks per period, so a fine grid
/// across a mode stays fine.
pub(crate) fn windows(f: f64, dt: f64) -> (usize, usize, usize) {
    let period_ticks = 1.0 / (f * dt);
    let period = period_ticks.round().max(2.0) as usize;
    let settle = (period_ticks * ((0.05 * f).ceil()).max(3.0)).ceil() as usize;
    let measure = (period_ticks * ((0.1 * f).ceil()).max(5.0)).round() as usize;
    (period, settle, measure)
}

/// Ticks a measurement with these settings takes at control period `dt` (for progress).
pub fn planned_ticks(s: &ResponseSettings, dt: f64) -> usize {
    let sines: usize = grid(s, dt)
        .iter()
        .map(|&f| {
            let (_, settle, measure) = windows(f, dt);
            (settle + measure) * if s.injection_v > 0.0 { 2 } else { 1 }
        })
        .sum();
    sines + ((0.3 + 0.1 + 0.3) / dt) as usize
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

/// Runs `n` ticks with reference `reference(i)` and drive test signal `injection(i)`,
/// showing each sample and the loop's own output to `see`; false once the loop has
/// tripped.
fn drive<S: Stage>(
    lp: &mut ClosedLoop<S>,
    n: usize,
    mut reference: impl FnMut(usize) -> [f64; 2],
    mut injection: impl FnMut(usize) -> [f64; 2],
    mut see: impl FnMut(usize, &super::Sample, [f64; 2]),
) -> bool {
    for i in 0..n {
        let sample = lp.tick_injected(reference(i), injection(i));
        see(i, &sample, lp.feedback_v());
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

/// Gain and phase margin of the tracking loop L_t = T/(1 − T) from the measured points
/// (the measured S is used for its magnitude only).
fn margins(points: &[ResponsePoint]) -> (f64, f64) {
    let l: Vec<(f64, Complex<f64>)> = points
        .iter()
        .map(|p| {
            let t = Complex::from_polar(10f64.powf(p.t_db / 20.0), p.t_deg.to_radians());
            (p.freq_hz, t / (Complex::new(1.0, 0.0) - t))
        })
        .collect();
    let m = super::tuning::figures_of_loop(&l);
    (m.gain_margin_db, m.phase_margin_deg)
}
