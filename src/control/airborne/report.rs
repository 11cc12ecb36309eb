//! What an airborne run leaves: the residual's figures as the ticks arrive, the
//! recorder and the report (trace and spectrum per band) the GUI draws.

use super::*;

/// What an airborne run left.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AirborneFigures {
    /// The stage's residual (true shift − position), rms, the worse axis, µm.
    pub residual_rms_um: f64,
    /// Its peak, either axis, µm.
    pub residual_peak_um: f64,
    /// The rms residual in pixels.
    pub residual_px_rms: f64,
    /// The bound: a perfect stage in this loop fed the best linear predictor (see
    /// [`Airborne::bound_residuals_um`]), rms, the worse axis, µm.
    pub bound_rms_um: f64,
    /// The bound's peak, µm.
    pub bound_peak_um: f64,
    /// The same for a loop that takes no time (the gyro's latency alone), rms, µm.
    pub bound_instant_rms_um: f64,
    /// Share of the time either axis's residual is over 0.1 pixel, %.
    pub above_tenth_px_pct: f64,
    /// Which predictor the reference came from.
    pub predictor: PredictorKind,
    /// The same loop's residual with the oracle predictor, rms, µm, where it was run
    /// beside (see [`crate::jobs::airborne`]).
    pub oracle_rms_um: Option<f64>,
    /// When the residual's moving rms (over [`CONVERGENCE_WINDOW_S`], the worse axis)
    /// first stays within 1.2× of its final value (the rms over the run's last
    /// quarter), s after the ramp-in: the end of the first window of that streak.
    pub convergence_s: Option<f64>,
    /// For a rate gyro, the stabiliser's corner, Hz: `residual_rms_um` is then the
    /// residual against the shift above it.
    pub gyro_corner_hz: Option<f64>,
    /// For a rate gyro, the residual against the unfiltered shift, rms, the worse axis,
    /// µm (the motion below the corner is the pointing system's).
    pub residual_unfiltered_rms_um: Option<f64>,
}

/// The moving rms's window for [`AirborneFigures::convergence_s`], s.
pub const CONVERGENCE_WINDOW_S: f64 = 0.5;

/// The blocks the moving rms is kept in, s.
const BLOCK_S: f64 = 0.01;

/// Accumulates an airborne run's residuals as the ticks arrive.
#[derive(Debug, Clone, Default)]
pub struct AirborneAccumulator {
    n: usize,
    sum_sq: [f64; 2],
    bound_sq: [f64; 2],
    instant_sq: [f64; 2],
    peak: f64,
    bound_peak: f64,
    above: usize,
    pixel_um: f64,
    predictor: PredictorKind,
    gyro_corner_hz: Option<f64>,
    unfiltered_sq: Option<[f64; 2]>,
    /// Sums of squares per [`BLOCK_S`] block, per axis, and the ticks in the open block.
    blocks: Vec<[f64; 2]>,
    in_block: usize,
    block_ticks: usize,
}

impl AirborneAccumulator {
    /// An empty accumulator for pixels of `pixel_um`.
    pub fn new(pixel_um: f64) -> Self {
        Self {
            pixel_um,
            ..Self::default()
        }
    }

    /// Counts ticks of `dt_s` into the convergence blocks.
    pub fn set_period(&mut self, dt_s: f64) {
        self.block_ticks = (BLOCK_S / dt_s).round().max(1.0) as usize;
    }

    /// Counts the residual against the unfiltered shift too, for a rate gyro whose
    /// stabiliser leaks below `corner_hz`.
    pub fn set_gyro_corner(&mut self, corner_hz: Option<f64>) {
        self.gyro_corner_hz = corner_hz;
        self.unfiltered_sq = corner_hz.map(|_| [0.0, 0.0]);
    }

    /// One measured tick's residual against the unfiltered shift, µm.
    pub fn push_unfiltered(&mut self, residual_um: [f64; 2]) {
        if let Some(s) = &mut self.unfiltered_sq {
            s[0] += residual_um[0] * residual_um[0];
            s[1] += residual_um[1] * residual_um[1];
        }
    }

    /// Names the predictor the reference came from.
    pub fn set_predictor(&mut self, predictor: PredictorKind) {
        self.predictor = predictor;
    }

    /// One measured tick: the stage's residual and the bound's two, µm.
    pub fn push(&mut self, residual_um: [f64; 2], bound_um: [f64; 2], instant_um: [f64; 2]) {
        self.n += 1;
        for i in 0..2 {
            self.sum_sq[i] += residual_um[i] * residual_um[i];
            self.bound_sq[i] += bound_um[i] * bound_um[i];
            self.instant_sq[i] += instant_um[i] * instant_um[i];
        }
        if self.block_ticks > 0 {
            if self.in_block == 0 {
                self.blocks.push([0.0, 0.0]);
            }
            if let Some(b) = self.blocks.last_mut() {
                b[0] += residual_um[0] * residual_um[0];
                b[1] += residual_um[1] * residual_um[1];
            }
            self.in_block = (self.in_block + 1) % self.block_ticks;
        }
        let worst = residual_um[0].abs().max(residual_um[1].abs());
        self.peak = self.peak.max(worst);
        self.bound_peak = self
            .bound_peak
            .max(bound_um[0].abs().max(bound_um[1].abs()));
        if worst > 0.1 * self.pixel_um {
            self.above += 1;
        }
    }

    /// The figures.
    pub fn finish(&self) -> AirborneFigures {
        let n = self.n.max(1) as f64;
        let rms = |s: [f64; 2]| (s[0] / n).sqrt().max((s[1] / n).sqrt());
        let residual_rms_um = rms(self.sum_sq);
        AirborneFigures {
            residual_rms_um,
            residual_peak_um: self.peak,
            residual_px_rms: residual_rms_um / self.pixel_um,
            bound_rms_um: rms(self.bound_sq),
            bound_peak_um: self.bound_peak,
            bound_instant_rms_um: rms(self.instant_sq),
            above_tenth_px_pct: 100.0 * self.above as f64 / n,
            predictor: self.predictor,
            oracle_rms_um: None,
            convergence_s: self.convergence_s(),
            gyro_corner_hz: self.gyro_corner_hz,
            residual_unfiltered_rms_um: self.unfiltered_sq.map(rms),
        }
    }

    /// See [`AirborneFigures::convergence_s`]; `None` for a run shorter than four
    /// windows.
    fn convergence_s(&self) -> Option<f64> {
        let per = (CONVERGENCE_WINDOW_S / BLOCK_S).round() as usize;
        // Whole blocks only.
        let full = if self.in_block == 0 {
            self.blocks.len()
        } else {
            self.blocks.len().saturating_sub(1)
        };
        if self.block_ticks == 0 || full < 4 * per {
            return None;
        }
        let blocks = &self.blocks[..full];
        let rms = |bs: &[[f64; 2]]| {
            let n = (bs.len() * self.block_ticks) as f64;
            let s = bs
                .iter()
                .fold([0.0, 0.0], |a, b| [a[0] + b[0], a[1] + b[1]]);
            (s[0] / n).sqrt().max((s[1] / n).sqrt())
        };
        let last = rms(&blocks[full - full / 4..]);
        // The last window that is over 1.2× the final value; the streak starts after it.
        let over = (per..=full)
            .rev()
            .find(|&end| rms(&blocks[end - per..end]) > 1.2 * last);
        let end = over.map_or(per, |e| e + 1);
        Some(end as f64 * BLOCK_S)
    }
}

/// One band of a residual's spectrum.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SpectrumBand {
    /// The band's centre (geometric), Hz.
    pub freq_hz: f64,
    /// The residual's rms in the band, the worse axis, µm.
    pub stage_um: f64,
    /// The bound's rms in the band, µm.
    pub bound_um: f64,
}

/// What the tracking panel shows of an airborne run: its figures, the residual and the
/// bound over time (thinned) and their spectra.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AirborneReport {
    /// The figures.
    pub figures: AirborneFigures,
    /// The reference predictor's penalty weight, if it was shaped for the stage.
    pub penalty_weight: Option<f64>,
    /// Time after the ramp-in, s, residual X, Y and the bound's X, µm, at most
    /// [`REPORT_POINTS`] evenly spaced ticks.
    pub trace: Vec<[f64; 4]>,
    /// The residual's and the bound's spectra in log-spaced bands.
    pub spectrum: Vec<SpectrumBand>,
    /// Trips and warnings of the loop.
    pub notes: Vec<String>,
    /// The oracle predictor's run beside it, where there was one: time after the ramp-in,
    /// s, residual X and Y, µm, thinned like `trace`.
    pub oracle_trace: Vec<[f64; 3]>,
    /// The learned predictor's lines at each design (empty for the oracle).
    pub lines: Vec<LineEstimate>,
}

/// The most points an [`AirborneReport`]'s trace keeps.
pub const REPORT_POINTS: usize = 4000;

/// Bands per decade of an [`AirborneReport`]'s spectrum.
pub const BANDS_PER_DECADE: usize = 12;

/// Collects an airborne run's residuals tick by tick for an [`AirborneReport`].
#[derive(Debug, Clone, Default)]
pub struct AirborneRecorder {
    residual: [Vec<f64>; 2],
    bound: [Vec<f64>; 2],
    t_s: Vec<f64>,
}

impl AirborneRecorder {
    /// Measured ticks kept.
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    /// Whether none was kept.
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }

    /// Keeps a measured tick.
    pub fn push(&mut self, tick: &AirborneTick, ramp_in_s: f64) {
        if !tick.measured {
            return;
        }
        self.t_s.push(tick.sample.t_s - ramp_in_s);
        for i in 0..2 {
            self.residual[i].push(tick.residual_um[i]);
            self.bound[i].push(tick.bound_um[i]);
        }
    }

    /// The report of a finished run.
    pub fn report(&self, run: &AirborneRun, dt_s: f64) -> AirborneReport {
        let n = self.t_s.len();
        let every = n.div_ceil(REPORT_POINTS).max(1);
        let trace = (0..n)
            .step_by(every)
            .map(|k| {
                [
                    self.t_s[k],
                    self.residual[0][k],
                    self.residual[1][k],
                    self.bound[0][k],
                ]
            })
            .collect();
        let stage = [0, 1].map(|i| band_rms(&self.residual[i], dt_s));
        let bound = [0, 1].map(|i| band_rms(&self.bound[i], dt_s));
        let spectrum = stage[0]
            .iter()
            .zip(&stage[1])
            .zip(bound[0].iter().zip(&bound[1]))
            .map(|((a, b), (c, d))| SpectrumBand {
                freq_hz: a.0,
                stage_um: a.1.max(b.1),
                bound_um: c.1.max(d.1),
            })
            .collect();
        let mut notes = run.record.trips.clone();
        notes.extend(run.record.warnings.iter().cloned());
        AirborneReport {
            figures: run.figures,
            penalty_weight: run.penalty_weight,
            trace,
            spectrum,
            notes,
            oracle_trace: Vec::new(),
            lines: run.learned_lines.clone(),
        }
    }
}

impl AirborneReport {
    /// The report with the oracle's run beside (from its recorder), thinned like the
    /// trace.
    pub fn with_oracle(mut self, oracle: &AirborneRecorder) -> Self {
        let n = oracle.t_s.len();
        let every = n.div_ceil(REPORT_POINTS).max(1);
        self.oracle_trace = (0..n)
            .step_by(every)
            .map(|k| [oracle.t_s[k], oracle.residual[0][k], oracle.residual[1][k]])
            .collect();
        self
    }
}

/// A record's rms in log-spaced bands ([`BANDS_PER_DECADE`]) from its frequency
/// resolution to Nyquist: (centre Hz, µm). The bands' powers add up to the record's
/// mean square (Parseval), so the spectrum shows where the rms comes from.
pub fn band_rms(x: &[f64], dt_s: f64) -> Vec<(f64, f64)> {
    use rustfft::FftPlanner;
    use rustfft::num_complex::Complex as C;
    let n = x.len();
    if n < 4 {
        return Vec::new();
    }
    let mut buf: Vec<C<f64>> = x.iter().map(|v| C::new(*v, 0.0)).collect();
    FftPlanner::new().plan_fft_forward(n).process(&mut buf);
    let df = 1.0 / (n as f64 * dt_s);
    let nyquist = 0.5 / dt_s;
    // One-sided power per bin, summing to the mean square.
    let power = |k: usize| {
        let p = buf[k].norm_sqr() / (n as f64 * n as f64);
        if k == 0 || 2 * k == n { p } else { 2.0 * p }
    };
    let ratio = 10f64.powf(1.0 / BANDS_PER_DECADE as f64);
    let mut out = Vec::new();
    let mut lo = df;
    let mut k = 1;
    // DC (the mean) goes with the first band.
    let mut acc = power(0);
    while lo < nyquist {
        let hi = lo * ratio;
        while k <= n / 2 && (k as f64) * df < hi {
            acc += power(k);
            k += 1;
        }
        out.push(((lo * hi).sqrt().min(nyquist), acc.sqrt()));
        acc = 0.0;
        lo = hi;
    }
    out
}
