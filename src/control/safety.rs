//! The instability detector: trips the loop to the safe state (outputs ramped to 0 V,
//! loop open) and says why. It watches, per axis:
//!
//! - **non-finite values** anywhere (reference, measurement, output);
//! - **sustained growth of the error**: the RMS error over consecutive short windows
//!   rising by a factor in each of several windows in a row, above a floor;
//! - **a saturated output**: the voltage on a rail for longer than a limit while the
//!   error is large (the loop has lost authority);
//! - **sustained energy near the first resonance**: the RMS of the measured position
//!   through a band-pass around the stage's first modes staying above a threshold
//!   without decaying for several windows (an oscillating loop rings there and keeps
//!   ringing; the ringing after a reference step decays, and normal tracking content is
//!   orders of magnitude lower in frequency). A loop too slow to see the band (its
//!   Nyquist frequency below 1.5 × the band centre, as over a slow hardware link) cannot
//!   watch it, so that check is off there; the other three still run.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::filters::Biquad;
use crate::stage::Axis;
use crate::validate::{FieldError, Validate, check_positive, check_range};

/// Detector thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// Window of the error-growth and resonance checks, s.
    pub window_s: f64,
    /// Consecutive growing windows that trip.
    pub growth_windows: u32,
    /// Growth factor per window that counts.
    pub growth_factor: f64,
    /// RMS error below which growth is ignored, µm.
    pub growth_floor_um: f64,
    /// Time on a rail that trips (with a large error), s.
    pub saturation_s: f64,
    /// Error that counts as large while saturated, µm.
    pub saturation_error_um: f64,
    /// Centre of the resonance band, Hz.
    pub resonance_hz: f64,
    /// Quality factor of the resonance band-pass (2 spans roughly ±25 %).
    pub resonance_q: f64,
    /// RMS in the resonance band that trips, µm.
    pub resonance_rms_um: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            window_s: 0.005,
            growth_windows: 4,
            growth_factor: 1.5,
            growth_floor_um: 0.2,
            saturation_s: 0.02,
            saturation_error_um: 2.0,
            resonance_hz: 390.0,
            resonance_q: 2.0,
            resonance_rms_um: 0.25,
        }
    }
}

impl Validate for SafetyConfig {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        check_positive(errors, path, "window_s", self.window_s, 1.0, "s");
        check_range(
            errors,
            path,
            "growth_windows",
            f64::from(self.growth_windows),
            2.0,
            100.0,
            "",
        );
        check_range(
            errors,
            path,
            "growth_factor",
            self.growth_factor,
            1.01,
            100.0,
            "",
        );
        check_positive(
            errors,
            path,
            "growth_floor_um",
            self.growth_floor_um,
            100.0,
            "µm",
        );
        check_positive(errors, path, "saturation_s", self.saturation_s, 10.0, "s");
        check_positive(
            errors,
            path,
            "saturation_error_um",
            self.saturation_error_um,
            100.0,
            "µm",
        );
        check_positive(errors, path, "resonance_hz", self.resonance_hz, 1e4, "Hz");
        check_positive(errors, path, "resonance_q", self.resonance_q, 100.0, "");
        check_positive(
            errors,
            path,
            "resonance_rms_um",
            self.resonance_rms_um,
            100.0,
            "µm",
        );
    }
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
            TripReason::StageFault { message } => write!(f, "stage fault: {message}"),
        }
    }
}

#[derive(Debug, Clone)]
struct AxisWatch {
    band: Biquad,
    window_sse: f64,
    band_sse: f64,
    last_band_rms: f64,
    band_sustained: u32,
    last_rms: f64,
    growing: u32,
    saturated_ticks: usize,
}

/// Watches both axes at the control rate.
#[derive(Debug, Clone)]
pub struct Detector {
    config: SafetyConfig,
    dt_s: f64,
    window_ticks: usize,
    ticks: usize,
    axes: [AxisWatch; 2],
}

impl Detector {
    /// A detector for a loop running at period `dt_s`.
    pub fn new(config: SafetyConfig, dt_s: f64) -> Self {
        let watch = || {
            // Band-pass (ωn/Q) s / (s² + (ωn/Q) s + ωn²) = 1 − notch with the same poles.
            AxisWatch {
                band: Biquad::notch(config.resonance_hz, 1.0 / (2.0 * config.resonance_q), dt_s),
                window_sse: 0.0,
                band_sse: 0.0,
                last_band_rms: 0.0,
                band_sustained: 0,
                last_rms: 0.0,
                growing: 0,
                saturated_ticks: 0,
            }
        };
        Self {
            config,
            dt_s,
            window_ticks: ((config.window_s / dt_s).round() as usize).max(1),
            ticks: 0,
            axes: [watch(), watch()],
        }
    }

    /// Checks one control tick; returns the first reason to trip, if any. With
    /// `feedback` false (open loop, feedforward) only non-finite values and resonant
    /// ringing trip: a growing or saturated error is then a tracking error, not an
    /// unstable loop.
    pub fn check(
        &mut self,
        reference_um: [f64; 2],
        measured_um: [f64; 2],
        output_v: [f64; 2],
        rails_v: (f64, f64),
        feedback: bool,
    ) -> Option<TripReason> {
        let c = self.config;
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
            let w = &mut self.axes[i];
            let e = reference_um[i] - measured_um[i];
            w.window_sse += e * e;
            // Band-pass = input − notch(input).
            let band = measured_um[i] - w.band.step(measured_um[i]);
            w.band_sse += band * band;
            let on_rail = output_v[i] <= rails_v.0 || output_v[i] >= rails_v.1;
            if feedback && on_rail && e.abs() > c.saturation_error_um {
                w.saturated_ticks += 1;
                let duration_s = w.saturated_ticks as f64 * self.dt_s;
                if duration_s >= c.saturation_s {
                    let rail_v = if output_v[i] <= rails_v.0 {
                        rails_v.0
                    } else {
                        rails_v.1
                    };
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
        if self.ticks.is_multiple_of(self.window_ticks) {
            let n = self.window_ticks as f64;
            for (i, axis) in Axis::BOTH.into_iter().enumerate() {
                let w = &mut self.axes[i];
                let rms = (w.window_sse / n).sqrt();
                let band_rms = (w.band_sse / n).sqrt();
                w.window_sse = 0.0;
                w.band_sse = 0.0;
                // Ringing after a step decays (ζ ≈ 0.015 loses about a fifth per 5 ms
                // window); an unstable or limit-cycling loop does not. Trip when the band
                // holds above the threshold without decaying for `growth_windows − 1`
                // windows in a row. The band filter needs a few windows to settle.
                let band_visible = 0.5 / self.dt_s >= 1.5 * c.resonance_hz;
                if band_visible
                    && self.ticks > 2 * self.window_ticks
                    && band_rms > c.resonance_rms_um
                    && band_rms >= 0.95 * w.last_band_rms
                {
                    w.band_sustained += 1;
                } else {
                    w.band_sustained = 0;
                }
                w.last_band_rms = band_rms;
                if w.band_sustained + 1 >= c.growth_windows {
                    return Some(TripReason::Resonance {
                        axis,
                        rms_um: band_rms,
                        freq_hz: c.resonance_hz,
                    });
                }
                if feedback && rms > c.growth_floor_um && rms > c.growth_factor * w.last_rms {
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
