//! The instability detector: trips the loop to the safe state (outputs ramped to 0 V,
//! loop open) and says why. It watches, per axis:
//!
//! - **non-finite values** anywhere (reference, measurement, output);
//! - **sustained growth of the error**: the RMS error over consecutive short windows
//!   rising by a factor in each of several windows in a row, above a floor plus the
//!   reference's span so far (a slow loop on a fast reference legitimately misses by up
//!   to the span; beyond it the loop diverges);
//! - **a saturated output**: the voltage on a rail for longer than a limit while the
//!   error is large (the loop has lost authority);
//! - **rail-to-rail cycling**: the output hitting one rail, then the other, and back,
//!   three swings in a row each within a few saturation times of the last (an
//!   oscillation big enough to saturate; each rail visit alone is too short for the
//!   saturation check);
//! - **sustained oscillation at the plant's modes**, in the *error* (reference minus
//!   measurement), never in the position: a healthy run's position carries the
//!   trajectory's own content, its error carries only what the loop leaves. Per axis a
//!   bank of band-passes sits at each identified mode of the session's measured plant,
//!   folded into the loop's band (a 250 Hz host loop sees a 357 Hz mode at 107 Hz), with
//!   a width from its damping. The same filters run on the reference; a window trips
//!   the check when the error's band RMS is above the floor plus what the reference
//!   itself puts in the band, and it has not decayed as fast as the mode's own damping
//!   makes ringing decay (`e^{−ζωT}` per window) against the largest window of the last
//!   beat period (two modes ringing together beat, so one window may exceed the one
//!   before while the envelope decays): ringing after a step dies away at that rate; an
//!   unstable loop grows and a limit cycle holds its amplitude. Without a
//!   measured plant the band sits at `resonance_hz`.
//!
//! The oscillation, growth and saturation checks run only under feedback: without it the
//! loop cannot be unstable, and a large error is a tracking error.

use std::fmt;

use serde::{Deserialize, Serialize};

use super::feedback::{AxisDesign, Feedback};
use crate::filters::{Biquad, BiquadLanes};
use crate::lanes::F2;
use crate::stage::Axis;
use crate::validate::{FieldError, Validate, check_positive, check_range};
mod config;
pub use config::SafetyConfig;

/// The damping ratio `resonance_rms_um` is stated for; lighter modes scale it up.
pub const REFERENCE_DAMPING: f64 = 0.015;

/// The least share of the error's band RMS that the feedback voltage, through the
/// measured plant, must account for before an oscillation counts as the loop's own.
/// A loop with a 6 dB gain margin answers forced ringing with |L| ≤ 0.5 of it; a loop that
/// sustains an oscillation, with about 1.
pub const LOOP_SHARE_MIN: f64 = 0.7;

/// The most windows one beat may span in the decay test.
pub const MAX_BEAT_WINDOWS: usize = 8;

/// One band of the oscillation check.
#[derive(Debug, Clone)]
struct Band {
    /// The mode's frequency as the loop sees it (folded below Nyquist), Hz.
    freq_hz: f64,
    /// RMS in the band that counts, µm: `resonance_rms_um` scaled by the mode's
    /// quality factor relative to ζ = 0.015 (a forced response at a resonance grows with
    /// 1/ζ, so a lighter mode rings more in a healthy run).
    floor_um: f64,
    /// Expected amplitude ratio of free ringing from one window to the next (the
    /// predicted closed loop's, or the open-loop mode's without a controller to predict).
    decay_per_window: f64,
    /// The notch on the error (lane 0) and on the reference (lane 1).
    notches: BiquadLanes,
    /// Their band-passed squares summed over the window, the same lanes.
    sse: F2,
    /// The band's RMS in the last `span` windows, newest last.
    history: std::collections::VecDeque<f64>,
    /// Windows decay is judged over: enough for free ringing to fall by a fifth (so a
    /// slowly ringing healthy loop is told from a held one), and at least one beat with
    /// the nearest other mode (two modes ringing together beat), at most
    /// [`MAX_BEAT_WINDOWS`].
    span: usize,
    /// Reference RMS in the band in the last window (a jump is a reference transient).
    last_ref_rms: f64,
    /// The band-pass on the position the feedback voltage alone predicts.
    loop_part: Biquad,
    loop_sse: f64,
    sustained: u32,
}

/// Why the loop tripped.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TripReason {
    /// A NaN or infinity appeared.
    NonFinite {
        /// The axis.
        axis: Axis,
        /// What was not finite.
        what: &'static str,
    },
    /// The error kept growing.
    ErrorGrowth {
        /// The axis.
        axis: Axis,
        /// The last window's RMS error, µm.
        rms_um: f64,
    },
    /// The output sat on a rail with a large error.
    Saturated {
        /// The axis.
        axis: Axis,
        /// The rail, V.
        rail_v: f64,
        /// For how long, s.
        duration_s: f64,
    },
    /// The stage rang near its first resonance.
    Resonance {
        /// The axis.
        axis: Axis,
        /// RMS in the band, µm.
        rms_um: f64,
        /// The band's centre, Hz.
        freq_hz: f64,
    },
    /// The output swung from rail to rail.
    RailToRail {
        /// The axis.
        axis: Axis,
        /// Rail-to-rail swings seen.
        swings: u32,
    },
    /// The stage or its driver faulted.
    StageFault {
        /// What it said.
        message: String,
    },
}

impl fmt::Display for TripReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TripReason::NonFinite { axis, what } => write!(
                f,
                "{} {what} is not a finite number",
                axis.name().to_uppercase()
            ),
            TripReason::ErrorGrowth { axis, rms_um } => {
                write!(
                    f,
                    "{} error kept growing (RMS {rms_um:.3} µm): the loop is unstable",
                    axis.name().to_uppercase()
                )
            }
            TripReason::Saturated {
                axis,
                rail_v,
                duration_s,
            } => write!(
                f,
                "{} output held at the {rail_v} V rail for {:.0} ms with a large error",
                axis.name().to_uppercase(),
                duration_s * 1e3
            ),
            TripReason::Resonance {
                axis,
                rms_um,
                freq_hz,
            } => write!(
                f,
                "{} oscillating near its resonance (~{freq_hz:.0} Hz band, RMS {rms_um:.3} µm)",
                axis.name().to_uppercase()
            ),
            TripReason::RailToRail { axis, swings } => write!(
                f,
                "{} output swinging from rail to rail ({swings} swings): the loop is oscillating",
                axis.name().to_uppercase()
            ),
            TripReason::StageFault { message } => write!(f, "stage fault: {message}"),
        }
    }
}

#[derive(Debug, Clone)]
struct AxisWatch {
    bands: Vec<Band>,
    /// The measured plant, driven by the loop's feedback voltage (None without a plant).
    loop_model: Option<crate::plant::DiscretePlant>,
    window_sse: f64,
    last_rms: f64,
    growing: u32,
    saturated_ticks: usize,
    last_rail: Option<(bool, usize)>,
    swings: u32,
    ref_min: f64,
    ref_max: f64,
}

/// Watches both axes at the control rate.
#[derive(Debug, Clone)]
pub struct Detector {
    config: SafetyConfig,
    dt_s: f64,
    window_ticks: usize,
    /// Consecutive sustained windows that trip the oscillation check: as many as make
    /// `growth_windows` of the configured window's time (a slow loop's longer windows
    /// need fewer), two at least.
    sustain_windows: u32,
    /// Ticks within which a visit to the other rail counts as a swing.
    swing_ticks: usize,
    ticks: usize,
    /// Ticks to the end of the present window (a countdown: a division a tick would
    /// cost more than the rest of the check).
    window_left: usize,
    axes: [AxisWatch; 2],
}

/// A mode at `f` Hz as a loop sampled at `fs` Hz sees it: folded into [0, fs/2].
pub fn folded_hz(f: f64, fs: f64) -> f64 {
    let r = f.rem_euclid(fs);
    if r > fs / 2.0 { fs - r } else { r }
}

impl Detector {
    /// A detector for a loop running at period `dt_s`, with its band at the configured
    /// `resonance_hz` (no measured plant).
    pub fn new(config: SafetyConfig, dt_s: f64) -> Self {
        Self::with_plant(config, dt_s, None)
    }

    /// A detector whose bands sit at the measured plant's modes (folded into the loop's
    /// band) with widths and expected decay from their open-loop damping.
    pub fn with_plant(
        config: SafetyConfig,
        dt_s: f64,
        plant: Option<&crate::plant::PlantModel>,
    ) -> Self {
        Self::build(config, dt_s, plant, None)
    }

    /// The detector of a running loop: bands at the measured plant's modes, and the
    /// decay each band expects predicted from the plant and the loop's own feedback
    /// (`designs`, X and Y, at `control_rate_hz`; [`predicted_band_decay`]). Takes the
    /// loop's parts, not its control section, so that safety sits below the controller.
    pub fn for_loop(
        config: SafetyConfig,
        control_rate_hz: f64,
        designs: &[AxisDesign; 2],
        plant: Option<&crate::plant::PlantModel>,
    ) -> Self {
        Self::build(config, 1.0 / control_rate_hz, plant, Some(designs))
    }

    fn build(
        config: SafetyConfig,
        dt_s: f64,
        plant: Option<&crate::plant::PlantModel>,
        designs: Option<&[AxisDesign; 2]>,
    ) -> Self {
        let fs = 1.0 / dt_s;
        // At least three ticks a window, so a slow host loop still averages something.
        let window_ticks = ((config.window_s / dt_s).round() as usize).max(3);
        let window_s = window_ticks as f64 * dt_s;
        let bands_for = |axis: Axis| -> Vec<Band> {
            let modes: Vec<(f64, f64)> = match plant {
                Some(p) if !p.axis(axis).modes.is_empty() => p
                    .axis(axis)
                    .modes
                    .iter()
                    .map(|m| (m.freq_hz, m.damping_ratio))
                    .collect(),
                _ => vec![(config.resonance_hz, 0.5 / config.resonance_q)],
            };
            let folded: Vec<f64> = modes.iter().map(|&(f, _)| folded_hz(f, fs)).collect();
            let mut bands: Vec<Band> = Vec::new();
            for (f, zeta) in modes {
                let fa = folded_hz(f, fs);
                // A band at DC or at Nyquist cannot be told from drift or aliasing; a mode
                // folded onto another's band is watched there already.
                if fa < 0.02 * fs
                    || fa > 0.48 * fs
                    || bands.iter().any(|b| (b.freq_hz / fa - 1.0).abs() < 0.05)
                {
                    continue;
                }
                let band_zeta = 0.5 / config.resonance_q;
                let open_loop = (-zeta.max(1e-4) * 2.0 * std::f64::consts::PI * f * window_s).exp();
                let predicted = match (plant, designs) {
                    (Some(p), Some(d)) => predicted_band_decay(
                        p.axis(axis),
                        &d[axis.index()],
                        fs,
                        fa,
                        band_zeta,
                        window_ticks,
                    ),
                    _ => None,
                };
                let decay = predicted.unwrap_or(open_loop);
                // The nearest other frequency the band's samples beat with: another mode,
                // or the band's own mirror images about Nyquist and DC (a tone near
                // Nyquist, sampled, looks like one beating with its alias).
                let spacing_hz = folded
                    .iter()
                    .map(|&fb| (fb - fa).abs())
                    .chain([fs - 2.0 * fa, 2.0 * fa])
                    .filter(|&d| d > 1e-6)
                    .fold(f64::INFINITY, f64::min);
                let beat = if spacing_hz.is_finite() {
                    (1.0 / spacing_hz / window_s).ceil() as usize
                } else {
                    1
                };
                let fall = if decay < 1.0 {
                    (0.8f64.ln() / decay.ln()).ceil() as usize
                } else {
                    MAX_BEAT_WINDOWS
                };
                let span = beat.max(fall).clamp(1, MAX_BEAT_WINDOWS);
                // Width: a Q of 2 (±25 %) covers the mode moving with payload. Open loop,
                // ringing decays at the mode's own rate e^{−ζωt} (ω the true, not the
                // folded, frequency); in the loop, at the predicted rate.
                bands.push(Band {
                    freq_hz: fa,
                    floor_um: config.resonance_rms_um
                        * (REFERENCE_DAMPING / zeta.max(1e-4)).max(1.0),
                    decay_per_window: decay,
                    notches: Biquad::notch(fa, band_zeta, dt_s).lanes(),
                    sse: F2::splat(0.0),
                    history: std::collections::VecDeque::with_capacity(span + 1),
                    span,
                    last_ref_rms: 0.0,
                    loop_part: Biquad::notch(fa, band_zeta, dt_s),
                    loop_sse: 0.0,
                    sustained: 0,
                });
            }
            bands
        };
        let watch = |axis: Axis| AxisWatch {
            bands: bands_for(axis),
            loop_model: plant.map(|p| crate::plant::DiscretePlant::new(p.axis(axis), dt_s)),
            window_sse: 0.0,
            last_rms: 0.0,
            growing: 0,
            saturated_ticks: 0,
            last_rail: None,
            swings: 0,
            ref_min: f64::INFINITY,
            ref_max: f64::NEG_INFINITY,
        };
        let sustain_s = f64::from(config.growth_windows) * config.window_s;
        let sustain_windows = ((sustain_s / window_s).ceil() as u32).max(2);
        Self {
            config,
            dt_s,
            window_ticks,
            sustain_windows,
            swing_ticks: ((4.0 * config.saturation_s / dt_s).ceil() as usize).max(4),
            ticks: 0,
            window_left: window_ticks,
            axes: [watch(Axis::X), watch(Axis::Y)],
        }
    }

    /// Checks one control tick; returns the first reason to trip, if any. With
    /// `feedback` false (open loop, feedforward) only non-finite values trip: without
    /// feedback the loop cannot oscillate, and a large error is a tracking error.
    ///
    /// `feedback_v` is the feedback part of each output (what the loop itself added):
    /// with a measured plant, the oscillation check trips only where the position that
    /// voltage predicts carries at least [`LOOP_SHARE_MIN`] of the error's band RMS. A
    /// loop that sustains an oscillation closes it through its own feedback (|L| ≈ 1);
    /// ringing forced by the drive or by the stack's hysteresis harmonics is answered by
    /// the feedback only with |L| of it, well below 1 in a loop with a gain margin.
    pub fn check(
        &mut self,
        reference_um: [f64; 2],
        measured_um: [f64; 2],
        output_v: [f64; 2],
        feedback_v: [f64; 2],
        rails_v: (f64, f64),
        feedback: bool,
    ) -> Option<TripReason> {
        let c = self.config;
        let swing_ticks = self.swing_ticks;
        for (i, axis) in Axis::BOTH.into_iter().enumerate() {
            for (what, v) in [
                ("reference", reference_um[i]),
                ("measurement", measured_um[i]),
                ("output voltage", output_v[i]),
            ] {
                if !v.is_finite() {
                    return Some(TripReason::NonFinite { axis, what });
                }
            }
            if !feedback {
                continue;
            }
            let w = &mut self.axes[i];
            let e = reference_um[i] - measured_um[i];
            w.window_sse += e * e;
            w.ref_min = w.ref_min.min(reference_um[i]);
            w.ref_max = w.ref_max.max(reference_um[i]);
            let y_loop = w.loop_model.as_mut().map(|m| m.hold(feedback_v[i]));
            for b in &mut w.bands {
                // Band-pass = input − notch(input).
                let signals = F2::new([e, reference_um[i]]);
                let passed = signals - b.notches.step(signals);
                b.sse = b.sse + passed * passed;
                if let Some(y) = y_loop {
                    let bl = y - b.loop_part.step(y);
                    b.loop_sse += bl * bl;
                }
            }
            let at_lo = output_v[i] <= rails_v.0;
            let at_hi = output_v[i] >= rails_v.1;
            if at_lo || at_hi {
                // A visit to the other rail soon after the last one is a swing.
                if let Some((hi, at)) = w.last_rail
                    && hi != at_hi
                {
                    w.swings = if self.ticks.saturating_sub(at) <= swing_ticks {
                        w.swings + 1
                    } else {
                        1
                    };
                }
                w.last_rail = Some((at_hi, self.ticks));
                if w.swings >= 3 {
                    return Some(TripReason::RailToRail {
                        axis,
                        swings: w.swings,
                    });
                }
            } else if let Some((_, at)) = w.last_rail
                && self.ticks.saturating_sub(at) > swing_ticks
            {
                w.swings = 0;
            }
            if (at_lo || at_hi) && e.abs() > c.saturation_error_um {
                w.saturated_ticks += 1;
                let duration_s = w.saturated_ticks as f64 * self.dt_s;
                if duration_s >= c.saturation_s {
                    let rail_v = if at_lo { rails_v.0 } else { rails_v.1 };
                    return Some(TripReason::Saturated {
                        axis,
                        rail_v,
                        duration_s,
                    });
                }
            } else {
                w.saturated_ticks = 0;
            }
        }
        self.ticks += 1;
        self.window_left -= 1;
        let window_ends = self.window_left == 0;
        if window_ends {
            self.window_left = self.window_ticks;
        }
        if feedback && window_ends {
            let n = self.window_ticks as f64;
            for (i, axis) in Axis::BOTH.into_iter().enumerate() {
                let w = &mut self.axes[i];
                let rms = (w.window_sse / n).sqrt();
                w.window_sse = 0.0;
                for b in &mut w.bands {
                    let [error_sse, reference_sse] = b.sse.get();
                    let band_rms = (error_sse / n).sqrt();
                    let ref_rms = (reference_sse / n).sqrt();
                    // Without a plant model the loop's share cannot be told: assume 1.
                    let loop_share = if w.loop_model.is_some() {
                        (b.loop_sse / n).sqrt() / band_rms.max(1e-12)
                    } else {
                        1.0
                    };
                    b.sse = F2::splat(0.0);
                    b.loop_sse = 0.0;
                    // Free ringing decays by `decay_per_window`; anything holding above
                    // halfway between that and 1 is being sustained by the loop.
                    // Over the span free ringing falls to decay^span; anything holding
                    // above halfway between that and 1 is being sustained by the loop.
                    let hold = 0.5 * (1.0 + b.decay_per_window.powi(b.span as i32));
                    let before = b.history.iter().copied().fold(0.0, f64::max);
                    // A reference transient puts fresh energy in the band: judge its
                    // ringing only once a whole span has been seen since.
                    if ref_rms > 2.0 * b.last_ref_rms + 0.05 * b.floor_um {
                        b.history.clear();
                        b.sustained = 0;
                    }
                    b.last_ref_rms = ref_rms;
                    let judged = b.history.len() >= b.span;
                    let floor = b.floor_um + 2.0 * ref_rms;
                    // The band filters need a few windows to settle.
                    if judged
                        && self.ticks > 2 * self.window_ticks
                        && loop_share >= LOOP_SHARE_MIN
                        && band_rms > floor
                        && band_rms >= hold * before
                    {
                        b.sustained += 1;
                    } else {
                        b.sustained = 0;
                    }
                    b.history.push_back(band_rms);
                    if b.history.len() > b.span {
                        b.history.pop_front();
                    }
                    if b.sustained + 1 >= self.sustain_windows {
                        return Some(TripReason::Resonance {
                            axis,
                            rms_um: band_rms,
                            freq_hz: b.freq_hz,
                        });
                    }
                }
                // A tracking error can be as large as the trajectory's span (a slow loop
                // on a fast reference); growth only means divergence above that.
                let span = (w.ref_max - w.ref_min).max(0.0);
                if rms > c.growth_floor_um + span && rms > c.growth_factor * w.last_rms {
                    w.growing += 1;
                } else {
                    w.growing = 0;
                }
                w.last_rms = rms;
                if w.growing >= c.growth_windows {
                    return Some(TripReason::ErrorGrowth { axis, rms_um: rms });
                }
            }
        }
        None
    }
}

/// How fast ringing near `band_hz` dies away in the closed loop the measured plant and
/// the axis's feedback `design` at `control_rate_hz` predict: the linear loop is simulated (the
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
    plant: &crate::plant::AxisPlant,
    design: &AxisDesign,
    control_rate_hz: f64,
    band_hz: f64,
    band_zeta: f64,
    window_ticks: usize,
) -> Option<f64> {
    let dt = 1.0 / control_rate_hz;
    let mut model = crate::plant::DiscretePlant::new(plant, dt);
    let mut feedback = Feedback::new(design.clone(), dt);
    let mut band = Biquad::notch(band_hz, band_zeta, dt);
    let ticks = (0.3 / dt).ceil() as usize;
    let window_ticks = window_ticks.max(1);
    let mut rms = Vec::with_capacity(ticks / window_ticks + 1);
    let (mut y, mut sse) = (0.0, 0.0);
    for k in 0..ticks {
        let u = feedback.step(1.0, y, 0.0, false, false);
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
