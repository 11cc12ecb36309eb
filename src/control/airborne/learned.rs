//! The learned predictor: the same FIR Wiener predictor as the oracle's, but designed
//! from nothing except the gyro's own samples.
//!
//! It is the autocorrelation (Yule–Walker) method of linear prediction, re-solved as the
//! data comes in (Haykin, *Adaptive Filter Theory*, 5th ed., §3 "Linear prediction" and
//! §9's block methods; Kay, *Modern Spectral Estimation*, §7): the stabiliser keeps the
//! last [`LEARN_WINDOW_S`] of gyro readings, estimates their autocorrelation (a Hann
//! taper against the drift's leakage, by FFT), and solves the Toeplitz normal equations
//! `R w = r_h` for each horizon `h` the loop asks for (Levinson's recursion). The window
//! starts with what the gyro read before the loop engaged (the predictor's length of
//! history, the same the oracle has) and grows; the design is renewed every
//! [`REDESIGN_EARLY_S`] for the first [`EARLY_S`], then every [`REDESIGN_S`], so a
//! wandering rotor and a drifting line are followed by a window that moves with them.
//!
//! Because the gyro's noise is white and in the samples, `R`'s diagonal already carries
//! it, and `r_h = R(h)` for `h > 0` is the motion's own autocorrelation: nothing about
//! the noise needs to be told. The only sensor figure it takes is the gyro's latency (a
//! datasheet figure of the sensor, not of the disturbance), since no estimate from the
//! gyro alone can see how late it is.
//!
//! The reference's shaping for the stage (the drive above the measured band counted as
//! error, [`super::Airborne::shape_for_stage`]) uses the same estimate: the penalty's
//! autocorrelation is the windowed spectrum weighted by the stage's shape, and the weight
//! λ is re-chosen at each design (from the last one's neighbour up) by the same 4σ slew
//! test, on the estimated spectrum.
//!
//! The lines it reports (and the internal model is put at) are the estimated spectrum's
//! peaks: a Blackman–Harris taper (sidelobes under −92 dB, so a strong line's skirts are
//! not taken for lines), local maxima [`LINE_PROMINENCE_DB`] over the spectrum's median
//! within ±20 % of them, above [`MIN_LINE_HZ`], refined by a parabola on the log power.
//!
//! Nothing here reads the preset ([`super::AirborneConfig`]): it is built from a period,
//! a latency and a number of taps, and fed samples.

use std::sync::Arc;

use rustfft::FftPlanner;
use rustfft::num_complex::Complex as C;

use super::predictor::{levinson, levinson_many};
use super::spectral::{bin_hz, blackman_harris, hann, peaks, tapered_power};
use super::{PENALTY_LADDER, PREDICTOR_TAPS};

/// How long a new design is blended in over the last (raised cosine), s: a step in
/// the reference at a design would ring a lightly damped mode through the inverse.
pub const BLEND_S: f64 = 0.02;

/// The longest stretch of gyro readings the estimate is made from, s.
pub const LEARN_WINDOW_S: f64 = 1.6;

/// How often the design is renewed at first, s.
pub const REDESIGN_EARLY_S: f64 = 0.1;

/// For how long (of readings) the design is renewed at [`REDESIGN_EARLY_S`], s.
pub const EARLY_S: f64 = 2.0;

/// How often the design is renewed after that, s.
pub const REDESIGN_S: f64 = 0.25;

/// How far a reported line stands over the spectrum around it, dB.
pub const LINE_PROMINENCE_DB: f64 = 20.0;

/// The lowest frequency reported as a line, Hz (below it is the attitude's drift, which
/// a window of a second or two cannot resolve as a line).
pub const MIN_LINE_HZ: f64 = 3.0;

/// The most lines reported per axis.
pub const MAX_LINES: usize = 6;

/// The stage's shape the reference predictor is penalised with, sampled on a grid (so
/// the predictor can re-use it at every design): see [`super::StageLimits`].
#[derive(Debug, Clone)]
pub struct SampledShape {
    /// `|HP(f)|² · max(1, D(f))²` on `0 ..= Nyquist` in equal steps.
    pub shape: Vec<f64>,
    /// `D(f)` (the inverse's gain, at least 1) on the same grid.
    pub drive: Vec<f64>,
    /// Volts per µm of stack displacement.
    pub volts_per_um: f64,
    /// The most the drive may step in a tick, V.
    pub step_limit_v: f64,
    /// The inverse's advance, s (the horizon the slew test is made at).
    pub advance_s: f64,
}

impl SampledShape {
    fn at(grid: &[f64], f_hz: f64, nyquist_hz: f64) -> f64 {
        if grid.is_empty() {
            return 1.0;
        }
        let x = (f_hz / nyquist_hz).clamp(0.0, 1.0) * (grid.len() - 1) as f64;
        let i = (x.floor() as usize).min(grid.len() - 1);
        let j = (i + 1).min(grid.len() - 1);
        grid[i] + (x - i as f64) * (grid[j] - grid[i])
    }
}

/// The lines one design found, per axis, Hz.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LineEstimate {
    /// Readings' time of the design, s from the run's start (negative in the history).
    pub t_s: f64,
    /// The lines per axis, Hz, ascending.
    pub lines_hz: [Vec<f64>; 2],
}

/// One axis's current estimate.
#[derive(Debug, Clone, Default)]
struct AxisEstimate {
    /// The readings' increments' autocorrelation, lags 0 ..= taps + the longest
    /// horizon.
    r: Vec<f64>,
    /// The penalty's autocorrelation at λ = 1 (the shaped increments').
    penalty: Vec<f64>,
    /// The Toeplitz column solved with: `r + λ penalty`.
    column: Vec<f64>,
    /// The increments' windowed spectrum's power per FFT bin (all bins, summing to
    /// `r[0]`).
    power: Vec<f64>,
    /// λ's index in the ladder.
    lambda: Option<usize>,
}

/// The learned predictor of both axes.
pub struct LearnedPredictor {
    dt_s: f64,
    latency_s: f64,
    taps: usize,
    max_lag: usize,
    /// Every reading fed, oldest first, µm.
    readings: Vec<[f64; 2]>,
    /// Their increments (`steps[i] = readings[i + 1] − readings[i]`), µm.
    steps: Vec<[f64; 2]>,
    /// The reading count at which the next design is made.
    next_design: usize,
    /// How many readings came before the run's start (for the lines' times).
    before_start: usize,
    shape: Option<SampledShape>,
    axes: [AxisEstimate; 2],
    /// Weights per horizon (its bits, s), per axis, for the current design.
    cache: std::sync::Mutex<std::collections::HashMap<u64, [Arc<Vec<f64>>; 2]>>,
    /// The last design's weights, blended out over [`BLEND_S`] after a new design.
    previous: std::collections::HashMap<u64, [Arc<Vec<f64>>; 2]>,
    /// The reading count at the newest design.
    designed_at: usize,
    lines: Vec<LineEstimate>,
    designs: usize,
}

impl std::fmt::Debug for LearnedPredictor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LearnedPredictor")
            .field("dt_s", &self.dt_s)
            .field("latency_s", &self.latency_s)
            .field("readings", &self.readings.len())
            .field("designs", &self.designs)
            .finish()
    }
}

impl LearnedPredictor {
    /// A predictor for readings every `dt_s` from a gyro `latency_s` late (its
    /// datasheet's figure), [`PREDICTOR_TAPS`] long.
    pub fn new(dt_s: f64, latency_s: f64) -> Self {
        let taps = PREDICTOR_TAPS;
        let max_lag = taps + (latency_s / dt_s).ceil() as usize + 64;
        Self {
            dt_s,
            latency_s,
            taps,
            max_lag,
            readings: Vec::new(),
            steps: Vec::new(),
            next_design: 0,
            before_start: 0,
            shape: None,
            axes: Default::default(),
            cache: Default::default(),
            previous: Default::default(),
            designed_at: 0,
            lines: Vec::new(),
            designs: 0,
        }
    }

    /// Shapes the reference for the stage from now on (see
    /// [`super::Airborne::shape_for_stage`]).
    pub fn set_shape(&mut self, shape: SampledShape) {
        self.shape = Some(shape);
        if !self.readings.is_empty() {
            self.design();
        }
    }

    /// Marks the run's start: the readings so far came before it.
    pub fn start(&mut self) {
        self.before_start = self.readings.len();
        if self.designs == 0 && !self.readings.is_empty() {
            self.design();
        }
    }

    /// A new reading, µm per axis; renews the design when one is due.
    pub fn observe(&mut self, reading_um: [f64; 2]) {
        if let Some(last) = self.readings.last() {
            self.steps
                .push([reading_um[0] - last[0], reading_um[1] - last[1]]);
        }
        self.readings.push(reading_um);
        if self.readings.len() >= self.next_design && self.readings.len() > self.before_start {
            self.design();
        }
    }

    /// The estimate of the motion `ahead_s` past the newest reading's tick (the latency
    /// added), µm per axis; the newest reading while there is no design.
    pub fn predict_um(&self, ahead_s: f64) -> [f64; 2] {
        let Some(newest) = self.readings.len().checked_sub(1) else {
            return [0.0, 0.0];
        };
        if self.designs == 0 {
            return self.readings[newest];
        }
        let change = |w: &[Arc<Vec<f64>>; 2]| {
            [0, 1].map(|axis| {
                w[axis]
                    .iter()
                    .zip(self.steps.iter().rev())
                    .map(|(wi, s)| wi * s[axis])
                    .sum::<f64>()
            })
        };
        let mut c = change(&self.weights(ahead_s));
        let since = (self.readings.len() - self.designed_at) as f64 * self.dt_s;
        if since < BLEND_S
            && let Some(old) = self.previous.get(&ahead_s.max(0.0).to_bits())
        {
            let a = 0.5 * (1.0 - (PI_F * since / BLEND_S).cos());
            let o = change(old);
            c = [0, 1].map(|i| o[i] + a * (c[i] - o[i]));
        }
        let g = self.readings[newest];
        [g[0] + c[0], g[1] + c[1]]
    }

    /// The lines each design found, in order.
    pub fn lines(&self) -> &[LineEstimate] {
        &self.lines
    }

    /// The newest design's lines, per axis, Hz.
    pub fn current_lines_hz(&self) -> [Vec<f64>; 2] {
        self.lines
            .last()
            .map_or([Vec::new(), Vec::new()], |l| l.lines_hz.clone())
    }

    /// The largest reading so far, either axis, µm: the motion's reach as the gyro saw
    /// it (what a divergence watch measures a stroke by, without being told one).
    pub fn peak_um(&self) -> f64 {
        self.readings
            .iter()
            .fold(0.0, |m, r| m.max(r[0].abs()).max(r[1].abs()))
    }

    /// How many designs were made.
    pub fn designs(&self) -> usize {
        self.designs
    }

    /// How many readings the newest design was made from.
    pub fn window_s(&self) -> f64 {
        self.readings.len().min(self.window_len()) as f64 * self.dt_s
    }

    /// The penalty weight of each axis's newest design.
    pub fn penalty_weights(&self) -> [Option<f64>; 2] {
        self.axes
            .each_ref()
            .map(|a| a.lambda.map(|i| PENALTY_LADDER[i]))
    }

    fn window_len(&self) -> usize {
        (LEARN_WINDOW_S / self.dt_s).round() as usize
    }

    fn weights(&self, ahead_s: f64) -> [Arc<Vec<f64>>; 2] {
        let key = ahead_s.max(0.0).to_bits();
        let solve = || {
            let h = (self.latency_s + ahead_s.max(0.0)) / self.dt_s;
            [0, 1].map(|a| {
                let est = &self.axes[a];
                Arc::new(self.solve(&est.column, est, h))
            })
        };
        match self.cache.lock() {
            Ok(mut cache) => cache.entry(key).or_insert_with(solve).clone(),
            Err(_) => solve(),
        }
    }

    /// The weights on the past increments for the motion `h` ticks past the newest
    /// reading (the latency included), from the increments' autocorrelation `r` and
    /// the Toeplitz `column` (`r` plus the penalty); none (hold the newest reading)
    /// where it cannot be solved.
    ///
    /// The target is the motion's change over the horizon, `d(k + h) − d(k)`, the sum of
    /// the `h` increments to come, predicted from the past ones: the drift, which
    /// dominates the readings' power by eight decades and which a window of a second or
    /// two cannot resolve, is in the increments a small low-frequency part, so the
    /// normal equations are well conditioned and the drift's slope is carried by the
    /// newest reading plus the predicted change. Its correlation with the increment `i`
    /// back is `Σ_{j=1..h} r(j + i)` (the fractional part of `h` linear).
    fn solve(&self, column: &[f64], est: &AxisEstimate, h: f64) -> Vec<f64> {
        let p = self.target_correlation(est, h);
        levinson(&column[..self.taps.min(column.len())], &p).unwrap_or_else(|| vec![0.0; self.taps])
    }

    /// The right-hand side of [`Self::solve`]: the change over `h` ticks against each
    /// past increment.
    fn target_correlation(&self, est: &AxisEstimate, h: f64) -> Vec<f64> {
        let r = &est.r;
        let whole = h.floor().max(0.0) as usize;
        let frac = h - h.floor();
        let at = |lag: usize| r.get(lag).copied().unwrap_or(0.0);
        // Prefix sums: s[m] = Σ_{l < m} r(l).
        let mut sums = Vec::with_capacity(self.taps + whole + 3);
        sums.push(0.0);
        for l in 0..self.taps + whole + 2 {
            let last = sums[sums.len() - 1];
            sums.push(last + at(l));
        }
        (0..self.taps)
            .map(|i| sums[i + 1 + whole] - sums[i + 1] + frac * at(i + 1 + whole))
            .collect()
    }

    /// Solves every horizon of the last design at once for the new one (the forward
    /// recursion shared), into the cache.
    fn solve_known_horizons(&mut self) {
        let keys: Vec<u64> = self.previous.keys().copied().collect();
        if keys.is_empty() {
            return;
        }
        let mut solved: Vec<[Vec<f64>; 2]> =
            keys.iter().map(|_| [Vec::new(), Vec::new()]).collect();
        for axis in 0..2 {
            let est = &self.axes[axis];
            let rhs: Vec<Vec<f64>> = keys
                .iter()
                .map(|k| {
                    let h = (self.latency_s + f64::from_bits(*k)) / self.dt_s;
                    self.target_correlation(est, h)
                })
                .collect();
            let refs: Vec<&[f64]> = rhs.iter().map(|v| v.as_slice()).collect();
            let column = &est.column[..self.taps.min(est.column.len())];
            let xs = levinson_many(column, &refs)
                .unwrap_or_else(|| keys.iter().map(|_| vec![0.0; self.taps]).collect());
            for (s, x) in solved.iter_mut().zip(xs) {
                s[axis] = x;
            }
        }
        if let Ok(mut cache) = self.cache.lock() {
            for (k, [x, y]) in keys.into_iter().zip(solved) {
                cache.insert(k, [Arc::new(x), Arc::new(y)]);
            }
        }
    }

    /// Renews the estimate and the design from the window of readings.
    fn design(&mut self) {
        let n = self.readings.len().min(self.window_len());
        if n < 16 {
            return;
        }
        let start = self.readings.len() - n;
        let nfft = (n + self.max_lag + 1).next_power_of_two();
        let mut planner = FftPlanner::<f64>::new();
        let forward = planner.plan_fft_forward(nfft);
        let inverse = planner.plan_fft_inverse(nfft);
        let nyquist = 0.5 / self.dt_s;
        let df = 1.0 / (nfft as f64 * self.dt_s);
        let mut found = [Vec::new(), Vec::new()];
        for axis in 0..2 {
            let x: Vec<f64> = self.readings[start..].iter().map(|r| r[axis]).collect();
            // The increments, whose spectrum the drift hardly reaches (see `solve`).
            let dx: Vec<f64> = x.windows(2).map(|w| w[1] - w[0]).collect();
            let (power, norm) = tapered_power(&dx, nfft, forward.as_ref(), hann);
            let correlate = |weight: &dyn Fn(f64) -> f64| -> Vec<f64> {
                let mut buf: Vec<C<f64>> = power
                    .iter()
                    .enumerate()
                    .map(|(b, p)| C::new(p * weight(bin_hz(b, nfft, df)), 0.0))
                    .collect();
                inverse.process(&mut buf);
                buf.iter()
                    .take(self.max_lag + 1)
                    .map(|v| v.re / (nfft as f64 * norm))
                    .collect()
            };
            let r = correlate(&|_| 1.0);
            // The penalty is on the predicted change's drive: the newest reading's own
            // is the hold's, which no predictor takes away. (Counting the whole
            // reference's, with its cross term, left 5–10 % more residual on the
            // shipped stage and both perturbed ones: it trades prediction for the
            // reading's noise.)
            let penalty = match &self.shape {
                Some(s) => correlate(&|f| SampledShape::at(&s.shape, f, nyquist)),
                None => vec![0.0; r.len()],
            };
            let scale = nfft as f64 * norm;
            let est = &mut self.axes[axis];
            est.power = power.iter().map(|p| p / scale).collect();
            est.r = r;
            est.penalty = penalty;
            // The lines, from a taper whose skirts are far under the random motion.
            let (bh, _) = tapered_power(&x, nfft, forward.as_ref(), blackman_harris);
            found[axis] = peaks(&bh, df, nyquist, nfft as f64 / n as f64);
        }
        for axis in 0..2 {
            let lambda = self.choose_lambda(axis, forward.as_ref());
            let est = &mut self.axes[axis];
            est.lambda = lambda;
            let l = lambda.map_or(0.0, |i| PENALTY_LADDER[i]);
            est.column = est
                .r
                .iter()
                .zip(&est.penalty)
                .map(|(r, p)| r + l * p)
                .collect();
        }
        if let Ok(mut cache) = self.cache.lock() {
            self.previous = std::mem::take(&mut *cache);
        }
        self.designed_at = self.readings.len();
        self.solve_known_horizons();
        self.designs += 1;
        let t_s = (self.readings.len() as f64 - self.before_start as f64) * self.dt_s;
        self.lines.push(LineEstimate {
            t_s,
            lines_hz: found,
        });
        let early = (self.readings.len() as f64 * self.dt_s) < EARLY_S;
        let every = if early { REDESIGN_EARLY_S } else { REDESIGN_S };
        self.next_design = self.readings.len() + (every / self.dt_s).round().max(1.0) as usize;
    }

    /// The least penalty on the ladder, searched from one under the last design's,
    /// whose drive keeps its tick steps within a quarter of the slew limit on the
    /// estimated spectrum, or, where none does, the one past which a tenfold penalty
    /// takes less than a tenth off them (the drive left is then the motion's own, in
    /// the band, which no penalty should trade prediction for: a gust); `None` without
    /// a shape.
    fn choose_lambda(&self, axis: usize, forward: &dyn rustfft::Fft<f64>) -> Option<usize> {
        let shape = self.shape.as_ref()?;
        let est = &self.axes[axis];
        let h = (self.latency_s + shape.advance_s) / self.dt_s;
        let nfft = est.power.len();
        let df = 1.0 / (nfft as f64 * self.dt_s);
        let nyquist = 0.5 / self.dt_s;
        let step_rms = |i: usize| {
            let l = PENALTY_LADDER[i];
            let column: Vec<f64> = est
                .r
                .iter()
                .zip(&est.penalty)
                .map(|(r, p)| r + l * p)
                .collect();
            let w = self.solve(&column, est, h);
            let mut buf: Vec<C<f64>> = (0..nfft)
                .map(|j| C::new(w.get(j).copied().unwrap_or(0.0), 0.0))
                .collect();
            forward.process(&mut buf);
            let step_sq: f64 = buf
                .iter()
                .zip(&est.power)
                .enumerate()
                .map(|(b, (wf, p))| {
                    // The reference is F·g with F = 1 + W (1 − z⁻¹), and its tick step
                    // (1 − z⁻¹) F g = F Δg: the increments' power through F.
                    let f = bin_hz(b, nfft, df);
                    let theta = 2.0 * PI_F * bin_hz(b, nfft, df) * self.dt_s;
                    let diff = C::new(1.0 - theta.cos(), theta.sin());
                    let transfer = (C::new(1.0, 0.0) + wf * diff).norm();
                    let g =
                        transfer * SampledShape::at(&shape.drive, f, nyquist) * shape.volts_per_um;
                    p * g * g
                })
                .sum();
            step_sq.sqrt()
        };
        let limit = 0.25 * shape.step_limit_v;
        let last = PENALTY_LADDER.len() - 1;
        let mut i = est.lambda.map_or(0, |i| i.saturating_sub(1));
        let mut step = step_rms(i);
        while step > limit && i < last {
            let next = step_rms(i + 1);
            if next > 0.9 * step {
                break;
            }
            i += 1;
            step = next;
        }
        Some(i)
    }
}

const PI_F: f64 = std::f64::consts::PI;

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    /// A gyro reading made here, by the test, of lines that jump half way: the learned
    /// predictor is built from a period and a latency only, so whatever it finds it
    /// found in the samples.
    fn readings(
        dt: f64,
        n: usize,
        jump: usize,
        before: &[(f64, f64)],
        after: &[(f64, f64)],
    ) -> Vec<[f64; 2]> {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
        // Each line's phase runs on continuously through the jump.
        let mut phase = vec![0.0; before.len()];
        (0..n)
            .map(|k| {
                let lines = if k < jump { before } else { after };
                let mut v = 5.0 * (2.0 * PI_F * 0.2 * k as f64 * dt).sin();
                for (i, (a, f)) in lines.iter().enumerate() {
                    phase[i] += 2.0 * PI_F * f * dt;
                    v += a * phase[i].sin();
                }
                let noise: f64 = StandardNormal.sample(&mut rng);
                [v + 0.001 * noise, 0.5 * v + 0.001 * noise]
            })
            .collect()
    }

    #[test]
    fn the_learned_predictor_finds_the_lines_in_the_samples_and_follows_them_when_they_move() {
        let dt = 1e-4;
        let (n, jump) = (60_000, 30_000);
        let before = [(3.0, 17.0), (1.0, 34.0), (0.5, 100.0)];
        let after = [(3.0, 23.0), (1.0, 46.0), (0.5, 140.0)];
        let g = readings(dt, n, jump, &before, &after);
        let mut p = LearnedPredictor::new(dt, 5e-4);
        let (mut err, mut hold, mut count) = (0.0, 0.0, 0usize);
        let latency = 5;
        for k in 0..n {
            p.observe(g[k]);
            // The estimate of the reading `latency` ticks on (the motion now, for a gyro
            // that late), against holding the newest reading; over the last second.
            if k + latency < n && k > n - 10_000 {
                let e = p.predict_um(0.0);
                err += (g[k + latency][0] - e[0]).powi(2);
                hold += (g[k + latency][0] - g[k][0]).powi(2);
                count += 1;
            }
            if k == jump - 1 {
                let lines = p.current_lines_hz();
                for (_, f) in before {
                    assert!(
                        lines[0].iter().any(|l| (l - f).abs() < 0.02 * f),
                        "before the jump: {f} Hz not in {:?}",
                        lines[0]
                    );
                }
            }
        }
        let lines = p.current_lines_hz();
        for (_, f) in after {
            assert!(
                lines[0].iter().any(|l| (l - f).abs() < 0.02 * f),
                "after the jump: {f} Hz not in {:?}",
                lines[0]
            );
            assert!(
                lines[1].iter().any(|l| (l - f).abs() < 0.02 * f),
                "{lines:?}"
            );
        }
        assert!(
            !lines[0].iter().any(|l| (l - 17.0).abs() < 1.0),
            "the old line is gone: {lines:?}"
        );
        let (err, hold) = ((err / count as f64).sqrt(), (hold / count as f64).sqrt());
        // 0.5 ms of 3 µm at 23 Hz is 0.2 µm held; the prediction is far closer (the
        // noise's 1 nm and the estimate's error).
        assert!(hold > 0.1, "{hold}");
        assert!(err < 0.02 * hold, "predicted {err} µm, held {hold} µm");
        // Designs were renewed through the run (every 0.1 s, then 0.25 s).
        assert!(p.designs() > 25, "{}", p.designs());
    }
}
