//! Frequency response by stepped-sine sweep, and resonances by peak picking (SPEC §6,
//! test 2; paper Fig. 7b).
//!
//! Each axis in turn is biased at `offset_v` and driven with a `amplitude_v` sine whose
//! frequency steps through a log grid from `f_start_hz` to `f_stop_hz` with continuous
//! phase. At each frequency the stage settles, then a lock-in (a single-bin DFT over a
//! whole number of cycles, referenced to the drive's own phase) gives the complex gain
//! from drive voltage to the axis's measured position. Resonances are the local maxima
//! of the magnitude with enough prominence; each candidate is then re-measured on a fine
//! grid around it (a "zoom", as a network analyser does) and located by parabolic
//! interpolation in dB. The modes are found in the data, never read from the plant's
//! configuration. A mode seen by both axes (the carrier's rotation) is reported once.
//!
//! The same lock-in also reads the *other* axis's position at every point, so one sweep
//! gives the complex response of all four paths (X→X, X→Y, Y→Y, Y→X). Each axis's own
//! response is then fitted with the modal model of [`crate::plant`] (DC gain, every
//! mode's frequency, damping and residue, a pure delay, the fit error), starting from
//! the peaks found; the cross paths give the low-frequency coupling. That
//! [`PlantModel`] is what the loop analysis, tuning and the detector use, and
//! `experiment sweep --save-session` stores it in the session.

use std::f64::consts::PI;

use serde::Serialize;

use super::{ExperimentError, check_setting, drive_axis, raised_cosine, samples, trace};
use crate::plant::{
    AxisPlant, FrequencyPoints, ModalFitSettings, PlantModel, Provenance, fit_modal,
};
use crate::stage::{Axis, Stage};

/// How the sweep drives the stage and finds peaks.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepSettings {
    /// Sine amplitude, V (the paper: 2 V).
    pub amplitude_v: f64,
    /// Bias voltage the sine rides on, V.
    pub offset_v: f64,
    /// First frequency, Hz.
    pub f_start_hz: f64,
    /// Last frequency, Hz.
    pub f_stop_hz: f64,
    /// Points on the coarse log grid.
    pub points: usize,
    /// Settling time at each frequency, s (at least one cycle).
    pub settle_s: f64,
    /// Measurement window at each frequency, s (rounded up to whole cycles).
    pub measure_s: f64,
    /// Peaks below this frequency are ignored: the response is quasi-static there, Hz.
    pub peak_min_hz: f64,
    /// Least prominence of a peak on the coarse grid, dB.
    pub prominence_db: f64,
    /// Half-width of the zoom around each candidate, as a fraction of its frequency.
    pub zoom_span: f64,
    /// Points in each zoom.
    pub zoom_points: usize,
    /// Peaks of the two axes closer than this fraction are one mode.
    pub merge_tolerance: f64,
    /// The modal fit (its lowest fitted frequency).
    pub fit: ModalFitSettings,
}

impl Default for SweepSettings {
    fn default() -> Self {
        Self {
            amplitude_v: 2.0,
            offset_v: 75.0,
            f_start_hz: 0.1,
            f_stop_hz: 500.0,
            points: 150,
            settle_s: 0.15,
            measure_s: 0.1,
            peak_min_hz: 20.0,
            prominence_db: 1.0,
            zoom_span: 0.04,
            zoom_points: 81,
            merge_tolerance: 0.002,
            fit: ModalFitSettings::default(),
        }
    }
}

/// A measured frequency response of one driven axis: drive voltage → its own measured
/// position, and → the other axis's (the cross path), on the same frequencies.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FrequencyResponse {
    /// Frequencies, Hz, ascending.
    pub freq_hz: Vec<f64>,
    /// Gain, µm/V.
    pub magnitude_um_per_v: Vec<f64>,
    /// Phase, degrees.
    pub phase_deg: Vec<f64>,
    /// Cross-path gain (the other axis's position), µm/V.
    pub cross_magnitude_um_per_v: Vec<f64>,
    /// Cross-path phase, degrees.
    pub cross_phase_deg: Vec<f64>,
}

impl FrequencyResponse {
    fn push(&mut self, f: f64, gain: Gain) {
        self.freq_hz.push(f);
        self.magnitude_um_per_v.push(gain.own.0);
        self.phase_deg.push(gain.own.1.to_degrees());
        self.cross_magnitude_um_per_v.push(gain.cross.0);
        self.cross_phase_deg.push(gain.cross.1.to_degrees());
    }

    fn extend(&mut self, other: &FrequencyResponse) {
        self.freq_hz.extend_from_slice(&other.freq_hz);
        self.magnitude_um_per_v
            .extend_from_slice(&other.magnitude_um_per_v);
        self.phase_deg.extend_from_slice(&other.phase_deg);
        self.cross_magnitude_um_per_v
            .extend_from_slice(&other.cross_magnitude_um_per_v);
        self.cross_phase_deg
            .extend_from_slice(&other.cross_phase_deg);
    }

    fn sorted(mut self) -> Self {
        let mut idx: Vec<usize> = (0..self.freq_hz.len()).collect();
        idx.sort_by(|&a, &b| self.freq_hz[a].total_cmp(&self.freq_hz[b]));
        let pick = |v: &[f64]| idx.iter().map(|&i| v[i]).collect::<Vec<_>>();
        self.magnitude_um_per_v = pick(&self.magnitude_um_per_v);
        self.phase_deg = pick(&self.phase_deg);
        self.cross_magnitude_um_per_v = pick(&self.cross_magnitude_um_per_v);
        self.cross_phase_deg = pick(&self.cross_phase_deg);
        self.freq_hz = pick(&self.freq_hz);
        self
    }

    /// The own path as plant-model points.
    pub fn own_points(&self) -> FrequencyPoints {
        FrequencyPoints {
            freq_hz: self.freq_hz.clone(),
            magnitude_um_per_v: self.magnitude_um_per_v.clone(),
            phase_deg: self.phase_deg.clone(),
        }
    }
}

/// Own and cross gains at one frequency, each as (|H|, ∠H rad).
#[derive(Debug, Clone, Copy)]
struct Gain {
    own: (f64, f64),
    cross: (f64, f64),
}

/// Low-frequency coupling between the axes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Coupling {
    /// X drive seen on Y, % of X's own response.
    pub x_to_y_pct: f64,
    /// Y drive seen on X, % of Y's own response.
    pub y_to_x_pct: f64,
}

/// One resonance found in the data.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Peak {
    /// The axis whose response shows it.
    pub axis: Axis,
    /// Its frequency, Hz.
    pub freq_hz: f64,
    /// The gain at the peak, µm/V.
    pub magnitude_um_per_v: f64,
}

/// The sweep's outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SweepResult {
    /// The first three resonances, Hz, ascending (modes seen on both axes counted once):
    /// the fitted modal frequencies.
    pub modes_hz: Vec<f64>,
    /// Every peak found, per axis (peak picking on the magnitude, before the fit).
    pub peaks: Vec<Peak>,
    /// The identified plant, as the session stores it.
    #[serde(skip)]
    pub plant: PlantModel,
    /// The low-frequency coupling.
    pub coupling: Coupling,
    /// X's response (coarse grid and zooms merged).
    #[serde(skip)]
    pub x: FrequencyResponse,
    /// Y's response (coarse grid and zooms merged).
    #[serde(skip)]
    pub y: FrequencyResponse,
}

/// A stepped-sine generator with continuous phase on one axis.
struct SineDriver<'a> {
    stage: &'a mut dyn Stage,
    axis: Axis,
    offset_v: f64,
    amplitude_v: f64,
    phase_rad: f64,
    fs_hz: f64,
    drive: Vec<f64>,
    phase: Vec<f64>,
}

impl SineDriver<'_> {
    /// Drives at `f_hz` for the settle time then measures the own and cross gains.
    fn measure(
        &mut self,
        f_hz: f64,
        settle_s: f64,
        measure_s: f64,
    ) -> Result<Gain, ExperimentError> {
        let n_settle = ((settle_s * f_hz).ceil().max(1.0) / f_hz * self.fs_hz).round() as usize;
        let cycles = (measure_s * f_hz).ceil().max(1.0);
        let n_meas = ((cycles / f_hz) * self.fs_hz).round() as usize;
        let dphi = 2.0 * PI * f_hz / self.fs_hz;
        self.drive.clear();
        self.phase.clear();
        for _ in 0..n_settle + n_meas {
            self.phase_rad = (self.phase_rad + dphi) % (2.0 * PI);
            self.phase.push(self.phase_rad);
            self.drive
                .push(self.offset_v + self.amplitude_v * self.phase_rad.sin());
        }
        let m = drive_axis(self.stage, self.axis, &self.drive, 0.0)?;
        let u = &self.drive[n_settle..];
        let ph = &self.phase[n_settle..];
        let (ur, ui) = lock_in(u, ph);
        let den = ur * ur + ui * ui;
        if den <= 0.0 {
            return Err(ExperimentError::Analysis(format!(
                "no drive signal at {f_hz} Hz"
            )));
        }
        // H = Y / U, for the driven axis and the other one.
        let ratio = |axis: Axis| {
            let (yr, yi) = lock_in(&trace(&m, axis)[n_settle..], ph);
            let hr = (yr * ur + yi * ui) / den;
            let hi = (yi * ur - yr * ui) / den;
            (hr.hypot(hi), hi.atan2(hr))
        };
        Ok(Gain {
            own: ratio(self.axis),
            cross: ratio(self.axis.other()),
        })
    }
}

/// Complex amplitude of `signal` at the reference phase `phase` (mean removed).
fn lock_in(signal: &[f64], phase: &[f64]) -> (f64, f64) {
    let n = signal.len().max(1) as f64;
    let mean = signal.iter().sum::<f64>() / n;
    let (mut re, mut im) = (0.0, 0.0);
    for (&s, &p) in signal.iter().zip(phase) {
        re += (s - mean) * p.cos();
        im -= (s - mean) * p.sin();
    }
    (2.0 * re / n, 2.0 * im / n)
}

/// Indices of local maxima of `db` with at least `min_prominence_db` of prominence.
///
/// Prominence: how far the peak stands above the higher of the two lowest points that
/// separate it from a higher point (or the ends) on either side.
pub fn find_peaks(db: &[f64], min_prominence_db: f64) -> Vec<usize> {
    let mut peaks = Vec::new();
    for i in 1..db.len().saturating_sub(1) {
        if !(db[i] > db[i - 1] && db[i] >= db[i + 1]) {
            continue;
        }
        let mut left_min = db[i];
        for j in (0..i).rev() {
            if db[j] > db[i] {
                break;
            }
            left_min = left_min.min(db[j]);
        }
        let mut right_min = db[i];
        for &v in &db[i + 1..] {
            if v > db[i] {
                break;
            }
            right_min = right_min.min(v);
        }
        if db[i] - left_min.max(right_min) >= min_prominence_db {
            peaks.push(i);
        }
    }
    peaks
}

/// Vertex of the parabola through three points, for sub-grid peak location.
fn parabolic_vertex(x: [f64; 3], y: [f64; 3]) -> (f64, f64) {
    let d1 = (y[1] - y[0]) / (x[1] - x[0]);
    let d2 = (y[2] - y[1]) / (x[2] - x[1]);
    let a = (d2 - d1) / (x[2] - x[0]);
    if a >= 0.0 || !a.is_finite() {
        return (x[1], y[1]);
    }
    let b = d1 - a * (x[0] + x[1]);
    let xv = (-b / (2.0 * a)).clamp(x[0], x[2]);
    let c = y[1] - a * x[1] * x[1] - b * x[1];
    (xv, a * xv * xv + b * xv + c)
}

fn to_db(mag: &[f64]) -> Vec<f64> {
    mag.iter().map(|m| 20.0 * m.max(1e-300).log10()).collect()
}

/// Where a sweep is, for a progress bar.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepProgress {
    /// The axis being driven.
    pub axis: Axis,
    /// The frequency just measured, Hz.
    pub freq_hz: f64,
    /// Share of the whole sweep done, 0–1 (the zooms are counted with their axis).
    pub fraction: f64,
}

/// Runs the sweep on both axes, X first, and picks the resonances.
pub fn run(stage: &mut dyn Stage, s: &SweepSettings) -> Result<SweepResult, ExperimentError> {
    run_observed(stage, s, &mut |_| std::ops::ControlFlow::Continue(()))
}

/// [`run`], showing each measured point to `observe`; a `Break` stops the sweep with
/// [`ExperimentError::Cancelled`] at the next point.
pub fn run_observed(
    stage: &mut dyn Stage,
    s: &SweepSettings,
    observe: &mut dyn FnMut(SweepProgress) -> std::ops::ControlFlow<()>,
) -> Result<SweepResult, ExperimentError> {
    let caps = stage.capabilities();
    check_setting(
        "amplitude_v",
        s.amplitude_v,
        1e-3,
        75.0,
        "an amplitude from 1 mV to 75 V",
    )?;
    if s.offset_v - s.amplitude_v < caps.voltage_min_v
        || s.offset_v + s.amplitude_v > caps.voltage_max_v
    {
        return Err(ExperimentError::Setting {
            field: "offset_v",
            value: s.offset_v,
            expected: "an offset that keeps offset ± amplitude inside the amplifier's range",
        });
    }
    check_setting(
        "f_start_hz",
        s.f_start_hz,
        1e-3,
        caps.sample_rate_hz / 10.0,
        "a frequency below a tenth of the sample rate",
    )?;
    check_setting(
        "f_stop_hz",
        s.f_stop_hz,
        s.f_start_hz,
        caps.sample_rate_hz / 10.0,
        "a frequency above f_start_hz and below a tenth of the sample rate",
    )?;
    check_setting(
        "points",
        s.points as f64,
        3.0,
        10_000.0,
        "3 to 10000 points",
    )?;
    check_setting(
        "zoom_points",
        s.zoom_points as f64,
        3.0,
        10_000.0,
        "3 to 10000 points",
    )?;
    check_setting(
        "zoom_span",
        s.zoom_span,
        1e-4,
        0.5,
        "a fraction from 0.0001 to 0.5",
    )?;

    let coarse: Vec<f64> = (0..s.points)
        .map(|i| s.f_start_hz * (s.f_stop_hz / s.f_start_hz).powf(i as f64 / (s.points - 1) as f64))
        .collect();
    let mut peaks = Vec::new();
    let mut responses = Vec::new();
    for axis in Axis::BOTH {
        // Bias the axis smoothly and let it settle before sweeping.
        let bias: Vec<f64> = raised_cosine(0.0, s.offset_v, samples(stage, 0.5))
            .chain(std::iter::repeat_n(s.offset_v, samples(stage, 1.0)))
            .collect();
        drive_axis(stage, axis, &bias, 0.0)?;
        let mut driver = SineDriver {
            stage: &mut *stage,
            axis,
            offset_v: s.offset_v,
            amplitude_v: s.amplitude_v,
            phase_rad: 0.0,
            fs_hz: caps.sample_rate_hz,
            drive: Vec::new(),
            phase: Vec::new(),
        };
        let mut frf = FrequencyResponse::default();
        let axis_start = if axis == Axis::X { 0.0 } else { 0.5 };
        let mut report = |f: f64, done: f64| {
            let progress = SweepProgress {
                axis,
                freq_hz: f,
                fraction: axis_start + 0.5 * done,
            };
            match observe(progress) {
                std::ops::ControlFlow::Continue(()) => Ok(()),
                std::ops::ControlFlow::Break(()) => Err(ExperimentError::Cancelled),
            }
        };
        for (i, &f) in coarse.iter().enumerate() {
            let g = driver.measure(f, s.settle_s, s.measure_s)?;
            frf.push(f, g);
            // The coarse grid is about four fifths of an axis's time.
            report(f, 0.8 * (i + 1) as f64 / coarse.len() as f64)?;
        }
        let db = to_db(&frf.magnitude_um_per_v);
        let candidates: Vec<f64> = find_peaks(&db, s.prominence_db)
            .into_iter()
            .map(|i| frf.freq_hz[i])
            .filter(|&f| f >= s.peak_min_hz)
            .collect();
        let zoom_total = (candidates.len() * s.zoom_points).max(1) as f64;
        for (c, fc) in candidates.into_iter().enumerate() {
            let lo = fc * (1.0 - s.zoom_span);
            let hi = (fc * (1.0 + s.zoom_span)).min(caps.sample_rate_hz / 10.0);
            let mut zoom = FrequencyResponse::default();
            for i in 0..s.zoom_points {
                let f = lo + (hi - lo) * i as f64 / (s.zoom_points - 1) as f64;
                let g = driver.measure(f, s.settle_s, s.measure_s)?;
                zoom.push(f, g);
                let done = (c * s.zoom_points + i + 1) as f64 / zoom_total;
                report(f, 0.8 + 0.2 * done)?;
            }
            let zdb = to_db(&zoom.magnitude_um_per_v);
            let before = peaks.len();
            // The zoom may split one coarse candidate into several close modes.
            for i in find_peaks(&zdb, s.prominence_db / 4.0) {
                let (f, peak_db) = parabolic_vertex(
                    [zoom.freq_hz[i - 1], zoom.freq_hz[i], zoom.freq_hz[i + 1]],
                    [zdb[i - 1], zdb[i], zdb[i + 1]],
                );
                peaks.push(Peak {
                    axis,
                    freq_hz: f,
                    magnitude_um_per_v: 10f64.powf(peak_db / 20.0),
                });
            }
            if peaks.len() == before {
                // The zoom kept the candidate but found no interior maximum (it sits at
                // an edge): keep the coarse estimate as a starting point for the fit.
                peaks.push(Peak {
                    axis,
                    freq_hz: fc,
                    magnitude_um_per_v: f64::NAN,
                });
            }
            frf.extend(&zoom);
        }
        // Back to 0 V from wherever the sine ended.
        let [ux, uy] = stage.applied_voltage_v();
        let from = match axis {
            Axis::X => ux,
            Axis::Y => uy,
        };
        let down: Vec<f64> = raised_cosine(from, 0.0, samples(stage, 0.5)).collect();
        drive_axis(stage, axis, &down, 0.0)?;
        responses.push(frf.sorted());
    }
    let mut it = responses.into_iter();
    let x = it.next().unwrap_or_default();
    let y = it.next().unwrap_or_default();
    let fit_axis = |axis: Axis, frf: &FrequencyResponse| -> Result<AxisPlant, ExperimentError> {
        let mut starts: Vec<f64> = peaks
            .iter()
            .filter(|p| p.axis == axis)
            .map(|p| p.freq_hz)
            .collect();
        starts.sort_by(f64::total_cmp);
        fit_modal(&frf.own_points(), &starts, &s.fit)
            .map_err(|e| ExperimentError::Analysis(format!("{} axis: {e}", axis.name())))
    };
    let px = fit_axis(Axis::X, &x)?;
    let py = fit_axis(Axis::Y, &y)?;
    let coupling_of = |frf: &FrequencyResponse, first_mode_hz: f64| {
        let mut ratios: Vec<f64> = (0..frf.freq_hz.len())
            .filter(|&i| frf.freq_hz[i] >= s.fit.f_min_hz && frf.freq_hz[i] <= first_mode_hz / 4.0)
            .map(|i| 100.0 * frf.cross_magnitude_um_per_v[i] / frf.magnitude_um_per_v[i])
            .collect();
        ratios.sort_by(f64::total_cmp);
        ratios.get(ratios.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let coupling = Coupling {
        x_to_y_pct: coupling_of(&x, px.first_mode_hz().unwrap_or(s.f_stop_hz)),
        y_to_x_pct: coupling_of(&y, py.first_mode_hz().unwrap_or(s.f_stop_hz)),
    };
    let fitted: Vec<Peak> = [(Axis::X, &px), (Axis::Y, &py)]
        .into_iter()
        .flat_map(|(axis, p)| {
            p.modes.iter().map(move |m| Peak {
                axis,
                freq_hz: m.freq_hz,
                magnitude_um_per_v: m.residue_um_per_v,
            })
        })
        .collect();
    let modes_hz = merge_modes(&fitted, s.merge_tolerance);
    let plant = PlantModel {
        provenance: Provenance {
            measured_at_utc: crate::plant::utc_now_rfc3339(),
            stage: stage.name(),
            method: format!(
                "stepped sine, {} V about {} V, {}–{} Hz ({} points + zooms), modal fit above {} Hz",
                s.amplitude_v, s.offset_v, s.f_start_hz, s.f_stop_hz, s.points, s.fit.f_min_hz
            ),
        },
        x: px,
        y: py,
        coupling_x_to_y_pct: coupling.x_to_y_pct,
        coupling_y_to_x_pct: coupling.y_to_x_pct,
    };
    Ok(SweepResult {
        modes_hz: modes_hz.into_iter().take(3).collect(),
        peaks,
        plant,
        coupling,
        x,
        y,
    })
}

/// Sorted distinct mode frequencies: peaks within `tolerance` (relative) of each other
/// that come from different axes are one mode seen twice, reported at their mean.
pub fn merge_modes(peaks: &[Peak], tolerance: f64) -> Vec<f64> {
    let mut sorted: Vec<&Peak> = peaks.iter().collect();
    sorted.sort_by(|a, b| a.freq_hz.total_cmp(&b.freq_hz));
    let mut modes: Vec<(f64, Axis, usize)> = Vec::new();
    for p in sorted {
        if let Some(last) = modes.last_mut()
            && last.1 != p.axis
            && last.2 == 1
            && (p.freq_hz - last.0).abs() <= tolerance * last.0
        {
            last.0 = 0.5 * (last.0 + p.freq_hz);
            last.2 = 2;
            continue;
        }
        modes.push((p.freq_hz, p.axis, 1));
    }
    modes.into_iter().map(|m| m.0).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn find_peaks_ignores_shoulders_and_keeps_prominent_maxima() {
        let db = [0.0, 1.0, 0.9, 1.05, 0.0, 5.0, 2.0, 2.5, 2.4, 3.0];
        // Index 1 is a shoulder (0.1 dB above the dip before the higher index 3);
        // index 3 stands 1.05 dB above its surroundings; index 5 stands 3 dB above the
        // 2.0 dB floor on its right; index 7 is a ripple.
        assert_eq!(find_peaks(&db, 1.0), vec![3, 5]);
        assert_eq!(find_peaks(&db, 2.0), vec![5]);
    }

    #[test]
    fn parabolic_vertex_recovers_a_parabola_peak() {
        let f = |x: f64| -2.0 * (x - 1.3) * (x - 1.3) + 4.0;
        let (xv, yv) = parabolic_vertex([1.0, 1.5, 2.0], [f(1.0), f(1.5), f(2.0)]);
        assert!((xv - 1.3).abs() < 1e-12 && (yv - 4.0).abs() < 1e-12);
    }

    #[test]
    fn a_mode_seen_on_both_axes_is_counted_once() {
        let p = |axis, f| Peak {
            axis,
            freq_hz: f,
            magnitude_um_per_v: 1.0,
        };
        let peaks = [
            p(Axis::X, 357.0),
            p(Axis::X, 422.4),
            p(Axis::Y, 357.2),
            p(Axis::Y, 424.0),
        ];
        let modes = merge_modes(&peaks, 0.002);
        assert_eq!(modes.len(), 3);
        assert!((modes[0] - 357.1).abs() < 1e-9);
    }
}
