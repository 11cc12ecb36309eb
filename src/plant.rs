//! The identified linear plant: what a frequency-response measurement on a stage found,
//! as a modal model per axis, and the fit that turns measured points into it.
//!
//! Everything that reasons about the loop (margins, Bode plots, the tuning rule, the
//! instability detector's band and thresholds, the board hand-over gate) reads this
//! model, stored in the session's `plant` section with when and how it was measured —
//! never the simulated stage's configuration, which stands in for a rig nobody can see
//! inside.
//!
//! ## The model
//!
//! Per axis, drive voltage to measured position (Fleming & Leang, *Design, Modeling and
//! Control of Nanopositioning Systems*, ch. 4: a sum of second-order modes plus a
//! feed-through for the modes above the band, and a pure delay for the electronics):
//!
//! ```text
//! G(s) = e^{−sτ} · ( r₀ + Σᵢ rᵢ ωᵢ² / (s² + 2ζᵢωᵢ s + ωᵢ²) )      DC gain = r₀ + Σ rᵢ
//! ```
//!
//! ## The fit
//!
//! For given frequencies, damping ratios and delay the model is linear in the residues,
//! so they come from linear least squares (variable projection); the nonlinear
//! parameters (ln fᵢ, ln ζᵢ, τ) are refined by Levenberg–Marquardt on the complex error
//! relative to the measured magnitude (every point weighs the same in dB), started from
//! the peaks the sweep found and the best of a small grid of damping ratios.

use std::f64::consts::PI;

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::validate::{FieldError, Validate, check_positive, check_range, join};

/// One identified mode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantMode {
    /// Natural frequency, Hz.
    pub freq_hz: f64,
    /// Damping ratio ζ.
    pub damping_ratio: f64,
    /// Its share of the DC gain, µm/V.
    pub residue_um_per_v: f64,
}

/// Measured frequency-response points (drive voltage → measured position).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrequencyPoints {
    /// Frequencies, Hz, ascending.
    pub freq_hz: Vec<f64>,
    /// Gain, µm/V.
    pub magnitude_um_per_v: Vec<f64>,
    /// Phase, degrees.
    pub phase_deg: Vec<f64>,
}

impl FrequencyPoints {
    /// The complex gain of point `i`.
    pub fn complex(&self, i: usize) -> (f64, f64) {
        let (m, p) = (self.magnitude_um_per_v[i], self.phase_deg[i].to_radians());
        (m * p.cos(), m * p.sin())
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.freq_hz.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.freq_hz.is_empty()
    }
}

/// The identified model of one axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisPlant {
    /// Gain at DC, µm/V.
    pub dc_gain_um_per_v: f64,
    /// Feed-through r₀ (modes above the band), µm/V.
    pub feedthrough_um_per_v: f64,
    /// The modes, ascending in frequency.
    pub modes: Vec<PlantMode>,
    /// Pure delay, s.
    pub delay_s: f64,
    /// RMS of the model's magnitude error over the fitted points, dB.
    pub fit_rms_db: f64,
    /// The points the model was fitted to (kept in the session for the Bode plot's
    /// measured-over-model view; left out of output when empty).
    #[serde(default, skip_serializing_if = "FrequencyPoints::is_empty")]
    pub measured: FrequencyPoints,
}

/// How and when a plant model was measured.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// When, UTC (RFC 3339).
    pub measured_at_utc: String,
    /// Which stage (its name) and link.
    pub stage: String,
    /// The method and its settings, for people.
    pub method: String,
}

/// The session's `plant` section: both axes and their coupling.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantModel {
    /// How and when it was measured.
    pub provenance: Provenance,
    /// X drive → X position.
    pub x: AxisPlant,
    /// Y drive → Y position.
    pub y: AxisPlant,
    /// Share of X drive seen on Y at low frequency, %.
    pub coupling_x_to_y_pct: f64,
    /// Share of Y drive seen on X at low frequency, %.
    pub coupling_y_to_x_pct: f64,
}

impl PlantModel {
    /// One axis's model.
    pub fn axis(&self, axis: crate::stage::Axis) -> &AxisPlant {
        match axis {
            crate::stage::Axis::X => &self.x,
            crate::stage::Axis::Y => &self.y,
        }
    }
}

impl Validate for PlantModel {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        self.x.validate(&join(path, "x"), errors);
        self.y.validate(&join(path, "y"), errors);
        for (name, v) in [
            ("coupling_x_to_y_pct", self.coupling_x_to_y_pct),
            ("coupling_y_to_x_pct", self.coupling_y_to_x_pct),
        ] {
            check_range(errors, path, name, v, -100.0, 100.0, "%");
        }
    }
}

impl Validate for AxisPlant {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        check_range(
            errors,
            path,
            "dc_gain_um_per_v",
            self.dc_gain_um_per_v,
            -1e3,
            1e3,
            "µm/V",
        );
        check_range(errors, path, "delay_s", self.delay_s, -0.01, 0.1, "s");
        for (i, m) in self.modes.iter().enumerate() {
            let p = join(path, &format!("modes[{i}]"));
            check_positive(errors, &p, "freq_hz", m.freq_hz, 1e6, "Hz");
            check_positive(errors, &p, "damping_ratio", m.damping_ratio, 10.0, "");
        }
        let n = self.measured.freq_hz.len();
        if self.measured.magnitude_um_per_v.len() != n || self.measured.phase_deg.len() != n {
            errors.push(FieldError {
                field: join(path, "measured"),
                value: format!(
                    "{} / {} / {} values",
                    n,
                    self.measured.magnitude_um_per_v.len(),
                    self.measured.phase_deg.len()
                ),
                expected: "as many magnitudes and phases as frequencies".into(),
            });
        }
    }
}

/// The present time, UTC, as RFC 3339 to the second (`2026-12-15T10:04:05Z`).
pub fn utc_now_rfc3339() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

/// A second-order mode of unit DC gain at `f` Hz: ωn² / (ωn² − ω² + j2ζωnω).
fn mode_response(freq_hz: f64, zeta: f64, f: f64) -> (f64, f64) {
    let wn = 2.0 * PI * freq_hz;
    let w = 2.0 * PI * f;
    let (re, im) = (wn * wn - w * w, 2.0 * zeta * wn * w);
    let d = re * re + im * im;
    (wn * wn * re / d, -wn * wn * im / d)
}

fn cmul(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0)
}

impl AxisPlant {
    /// The model's complex gain at `f` Hz (continuous time), µm/V.
    pub fn response(&self, f: f64) -> (f64, f64) {
        let mut g = (self.feedthrough_um_per_v, 0.0);
        for m in &self.modes {
            let r = mode_response(m.freq_hz, m.damping_ratio, f);
            g.0 += m.residue_um_per_v * r.0;
            g.1 += m.residue_um_per_v * r.1;
        }
        let ph = -2.0 * PI * f * self.delay_s;
        cmul(g, (ph.cos(), ph.sin()))
    }

    /// The lowest mode's frequency, Hz (None without modes).
    pub fn first_mode_hz(&self) -> Option<f64> {
        self.modes.first().map(|m| m.freq_hz)
    }

    /// The lightest damping of any mode (None without modes).
    pub fn min_damping(&self) -> Option<f64> {
        self.modes.iter().map(|m| m.damping_ratio).reduce(f64::min)
    }
}

/// The measured model of one axis run in time behind a zero-order hold, for predicting
/// what a control loop's voltages do: each mode a resonant biquad at a sub-rate of at
/// least eight samples per period of the highest mode, the feed-through, and the delay
/// rounded to sub-samples.
#[derive(Debug, Clone)]
pub struct DiscretePlant {
    modes: Vec<(f64, crate::filters::Biquad)>,
    feedthrough: f64,
    line: std::collections::VecDeque<f64>,
    sub: usize,
    y: f64,
}

impl DiscretePlant {
    /// The model of `plant` for a loop of period `dt_s`, at rest.
    pub fn new(plant: &AxisPlant, dt_s: f64) -> Self {
        let f_max = plant.modes.iter().map(|m| m.freq_hz).fold(0.0, f64::max);
        let sub = ((8.0 * f_max * dt_s).ceil() as usize).max(1);
        let ds = dt_s / sub as f64;
        let delay = (plant.delay_s.max(0.0) / ds).round() as usize;
        Self {
            modes: plant
                .modes
                .iter()
                .map(|m| {
                    (
                        m.residue_um_per_v,
                        crate::filters::Biquad::resonant_low_pass(m.freq_hz, m.damping_ratio, ds),
                    )
                })
                .collect(),
            feedthrough: plant.feedthrough_um_per_v,
            line: std::collections::VecDeque::from(vec![0.0; delay + 1]),
            sub,
            y: 0.0,
        }
    }

    /// Holds `u_v` for one loop period; returns the predicted position at its end, µm.
    pub fn hold(&mut self, u_v: f64) -> f64 {
        for _ in 0..self.sub {
            self.line.push_back(u_v);
            let ud = self.line.pop_front().unwrap_or(u_v);
            self.y = self.feedthrough * ud
                + self
                    .modes
                    .iter_mut()
                    .map(|(r, m)| *r * m.step(ud))
                    .sum::<f64>();
        }
        self.y
    }
}

/// Why a modal fit failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlantFitError {
    /// Too few points in the fitted band.
    #[error(
        "only {points} measured points between {f_min_hz} and {f_max_hz} Hz: too few to fit {params} parameters"
    )]
    TooFewPoints {
        /// Points in the band.
        points: usize,
        /// Band, Hz.
        f_min_hz: f64,
        /// Band, Hz.
        f_max_hz: f64,
        /// Parameters to fit.
        params: usize,
    },
    /// The least-squares problem was singular or the result not finite.
    #[error("the modal fit did not converge to finite values")]
    Degenerate,
}

/// Settings of [`fit_modal`].
#[derive(Debug, Clone, PartialEq)]
pub struct ModalFitSettings {
    /// Points below this are not fitted (creep and hysteresis dominate there), Hz.
    pub f_min_hz: f64,
    /// Levenberg–Marquardt iterations at most.
    pub max_iterations: usize,
}

impl Default for ModalFitSettings {
    fn default() -> Self {
        Self {
            f_min_hz: 5.0,
            max_iterations: 60,
        }
    }
}

/// The fitted points, weighted, as a real least-squares problem.
struct FitData {
    f: Vec<f64>,
    g: Vec<(f64, f64)>,
    w: Vec<f64>,
}

/// Residues and weighted residual for nonlinear parameters θ = [ln f, ln ζ]… + [τ·1e4].
fn project(data: &FitData, theta: &[f64], modes: usize) -> Option<(Vec<f64>, Vec<f64>)> {
    let n = data.f.len();
    let cols = modes + 1;
    let tau = theta[2 * modes] * 1e-4;
    let mut a = DMatrix::<f64>::zeros(2 * n, cols);
    let mut b = DVector::<f64>::zeros(2 * n);
    for i in 0..n {
        let f = data.f[i];
        let ph = -2.0 * PI * f * tau;
        let d = (ph.cos(), ph.sin());
        let w = data.w[i];
        let basis0 = d;
        a[(2 * i, 0)] = w * basis0.0;
        a[(2 * i + 1, 0)] = w * basis0.1;
        for m in 0..modes {
            let r = mode_response(theta[2 * m].exp(), theta[2 * m + 1].exp(), f);
            let v = cmul(r, d);
            a[(2 * i, m + 1)] = w * v.0;
            a[(2 * i + 1, m + 1)] = w * v.1;
        }
        b[2 * i] = w * data.g[i].0;
        b[2 * i + 1] = w * data.g[i].1;
    }
    let svd = a.clone().svd(true, true);
    let x = svd.solve(&b, 1e-12).ok()?;
    let res = &a * &x - &b;
    let residues: Vec<f64> = x.iter().copied().collect();
    if residues.iter().all(|v| v.is_finite()) {
        Some((residues, res.iter().copied().collect()))
    } else {
        None
    }
}

fn sse(r: &[f64]) -> f64 {
    r.iter().map(|v| v * v).sum()
}

/// Fits the modal model to measured points, starting from the given mode frequencies
/// (the sweep's peaks). Modes that the peaks missed (a weak mode close to a strong one
/// shows as a shoulder, not a peak) are added where the fit leaves its largest relative
/// error, and kept if they cut the fit error by more than a third; modes with a residue
/// below 0.5 % of the DC gain are dropped as spurious.
pub fn fit_modal(
    points: &FrequencyPoints,
    peak_hz: &[f64],
    settings: &ModalFitSettings,
) -> Result<AxisPlant, PlantFitError> {
    let mut starts: Vec<f64> = peak_hz.to_vec();
    let mut best = prune(points, fit_modal_with(points, &starts, settings)?, settings);
    starts = best.modes.iter().map(|m| m.freq_hz).collect();
    for _ in 0..3 {
        // Add a mode where the relative error is largest.
        let worst = (0..points.len())
            .filter(|&i| points.freq_hz[i] >= settings.f_min_hz)
            .map(|i| {
                let g = best.response(points.freq_hz[i]);
                let m = points.complex(i);
                let err = (g.0 - m.0).hypot(g.1 - m.1) / points.magnitude_um_per_v[i].max(1e-300);
                (points.freq_hz[i], err)
            })
            .max_by(|a, b| a.1.total_cmp(&b.1));
        let Some((f_add, err)) = worst else { break };
        if err < 0.05 {
            break;
        }
        let mut trial = starts.clone();
        trial.push(f_add);
        match fit_modal_with(points, &trial, settings) {
            Ok(p) if p.fit_rms_db < 0.67 * best.fit_rms_db => {
                best = prune(points, p, settings);
                starts = best.modes.iter().map(|m| m.freq_hz).collect();
            }
            _ => break,
        }
    }
    Ok(best)
}

/// Drops modes with a residue below 0.5 % of the DC gain or a damping ratio above 0.5
/// (spurious: the fit parked them where they do nothing) and refits without them.
fn prune(points: &FrequencyPoints, fit: AxisPlant, settings: &ModalFitSettings) -> AxisPlant {
    let dc = fit.dc_gain_um_per_v.abs().max(1e-12);
    let kept: Vec<f64> = fit
        .modes
        .iter()
        .filter(|m| m.residue_um_per_v.abs() >= 0.005 * dc && m.damping_ratio < 0.5)
        .map(|m| m.freq_hz)
        .collect();
    if kept.len() == fit.modes.len() || kept.is_empty() {
        return fit;
    }
    fit_modal_with(points, &kept, settings).unwrap_or(fit)
}

fn fit_modal_with(
    points: &FrequencyPoints,
    peak_hz: &[f64],
    settings: &ModalFitSettings,
) -> Result<AxisPlant, PlantFitError> {
    let modes = peak_hz.len();
    let mut data = FitData {
        f: Vec::new(),
        g: Vec::new(),
        w: Vec::new(),
    };
    for i in 0..points.len() {
        let f = points.freq_hz[i];
        let m = points.magnitude_um_per_v[i];
        if f >= settings.f_min_hz && m > 0.0 && m.is_finite() {
            data.f.push(f);
            data.g.push(points.complex(i));
            data.w.push(1.0 / m);
        }
    }
    let params = 2 * modes + 1 + modes + 1;
    if data.f.len() < params + 2 {
        return Err(PlantFitError::TooFewPoints {
            points: data.f.len(),
            f_min_hz: settings.f_min_hz,
            f_max_hz: points.freq_hz.last().copied().unwrap_or(0.0),
            params,
        });
    }
    // Start: the peaks, the best damping of a small grid (all modes alike), no delay.
    let mut theta = vec![0.0; 2 * modes + 1];
    let mut best = f64::INFINITY;
    for zeta in [0.003, 0.006, 0.012, 0.025, 0.05, 0.1] {
        let mut t = vec![0.0; 2 * modes + 1];
        for (m, &f) in peak_hz.iter().enumerate() {
            t[2 * m] = f.ln();
            t[2 * m + 1] = f64::ln(zeta);
        }
        if let Some((_, r)) = project(&data, &t, modes) {
            let c = sse(&r);
            if c < best {
                best = c;
                theta = t;
            }
        }
    }
    if !best.is_finite() {
        return Err(PlantFitError::Degenerate);
    }
    // Levenberg–Marquardt with a forward-difference Jacobian of the projected residual.
    let p = theta.len();
    let mut lambda = 1e-3;
    let (_, mut r) = project(&data, &theta, modes).ok_or(PlantFitError::Degenerate)?;
    let mut cost = sse(&r);
    for _ in 0..settings.max_iterations {
        let mut jac = DMatrix::<f64>::zeros(r.len(), p);
        for j in 0..p {
            let h = 1e-6 * (1.0 + theta[j].abs());
            let mut t = theta.clone();
            t[j] += h;
            let (_, rj) = project(&data, &t, modes).ok_or(PlantFitError::Degenerate)?;
            for i in 0..r.len() {
                jac[(i, j)] = (rj[i] - r[i]) / h;
            }
        }
        let jt = jac.transpose();
        let jtj = &jt * &jac;
        let g = &jt * DVector::from_column_slice(&r);
        let mut improved = false;
        for _ in 0..12 {
            let mut a = jtj.clone();
            for j in 0..p {
                a[(j, j)] += lambda * (jtj[(j, j)] + 1e-12);
            }
            let Some(step) = a.lu().solve(&(-&g)) else {
                lambda *= 10.0;
                continue;
            };
            let t: Vec<f64> = theta.iter().zip(step.iter()).map(|(a, b)| a + b).collect();
            if let Some((_, rt)) = project(&data, &t, modes) {
                let c = sse(&rt);
                if c < cost {
                    let rel = (cost - c) / cost.max(1e-300);
                    theta = t;
                    r = rt;
                    cost = c;
                    lambda = (lambda / 3.0).max(1e-9);
                    improved = rel > 1e-12;
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    let (res, _) = project(&data, &theta, modes).ok_or(PlantFitError::Degenerate)?;
    let mut plant_modes: Vec<PlantMode> = (0..modes)
        .map(|m| PlantMode {
            freq_hz: theta[2 * m].exp(),
            damping_ratio: theta[2 * m + 1].exp(),
            residue_um_per_v: res[m + 1],
        })
        .collect();
    plant_modes.sort_by(|a, b| a.freq_hz.total_cmp(&b.freq_hz));
    let mut plant = AxisPlant {
        dc_gain_um_per_v: res[0] + res[1..].iter().sum::<f64>(),
        feedthrough_um_per_v: res[0],
        modes: plant_modes,
        delay_s: theta[2 * modes] * 1e-4,
        fit_rms_db: 0.0,
        measured: points.clone(),
    };
    let mut sum_sq = 0.0;
    for (i, &f) in data.f.iter().enumerate() {
        let g = plant.response(f);
        let ratio = g.0.hypot(g.1) * data.w[i];
        sum_sq += (20.0 * ratio.log10()).powi(2);
    }
    plant.fit_rms_db = (sum_sq / data.f.len() as f64).sqrt();
    if !(plant.fit_rms_db.is_finite() && plant.dc_gain_um_per_v.is_finite()) {
        return Err(PlantFitError::Degenerate);
    }
    Ok(plant)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth() -> AxisPlant {
        AxisPlant {
            dc_gain_um_per_v: 0.36,
            feedthrough_um_per_v: 0.0,
            modes: vec![
                PlantMode {
                    freq_hz: 357.0,
                    damping_ratio: 0.012,
                    residue_um_per_v: 0.36 * 0.06,
                },
                PlantMode {
                    freq_hz: 422.0,
                    damping_ratio: 0.015,
                    residue_um_per_v: 0.36 * 0.94,
                },
            ],
            delay_s: 5e-5,
            fit_rms_db: 0.0,
            measured: FrequencyPoints::default(),
        }
    }

    #[test]
    fn recovers_a_two_mode_model_from_its_own_response() {
        let t = truth();
        let mut pts = FrequencyPoints::default();
        for i in 0..200 {
            let f = 5.0 * (100.0f64).powf(i as f64 / 199.0);
            let g = t.response(f);
            pts.freq_hz.push(f);
            pts.magnitude_um_per_v.push(g.0.hypot(g.1));
            pts.phase_deg.push(g.1.atan2(g.0).to_degrees());
        }
        let fit = fit_modal(&pts, &[355.0, 420.0], &ModalFitSettings::default()).unwrap();
        for (a, b) in fit.modes.iter().zip(&t.modes) {
            assert!((a.freq_hz / b.freq_hz - 1.0).abs() < 1e-4, "{a:?} vs {b:?}");
            assert!(
                (a.damping_ratio / b.damping_ratio - 1.0).abs() < 1e-3,
                "{a:?}"
            );
            assert!((a.residue_um_per_v / b.residue_um_per_v - 1.0).abs() < 1e-3);
        }
        assert!((fit.delay_s - 5e-5).abs() < 1e-7, "{}", fit.delay_s);
        assert!((fit.dc_gain_um_per_v - 0.36).abs() < 1e-4);
        assert!(fit.fit_rms_db < 1e-3);
    }
}
