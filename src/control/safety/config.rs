//! The detector's settings (the session's `control.safety` section) and their range
//! checks.

use super::*;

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
