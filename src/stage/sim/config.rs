//! The simulated stage's configuration (the session's `stage` section, SPEC §1, §6):
//! per-axis amplifier, PZT, mode and sensor, their range checks, and the stroke
//! calibration that derives the PZT's linear gain.

use serde::{Deserialize, Serialize};

use crate::hysteresis::{BoucWenParams, CONDITIONING_CYCLES};
use crate::validate::{FieldError, Validate, check_positive, check_range, join};

/// Configuration of the whole simulated stage (the `stage` section of a session).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimStageConfig {
    /// Plant integration, drive and sensor rate, Hz (the paper's sensor runs at 50 kHz).
    pub sample_rate_hz: f64,
    /// Seed of the noise generator.
    pub seed: u64,
    /// The X axis.
    pub x: AxisConfig,
    /// The Y axis.
    pub y: AxisConfig,
    /// The carrier's rotational (θz) mode, seen by both sensors.
    pub rotation_mode: ModeConfig,
    /// Share of X's mechanical motion that the Y sensor sees, %.
    pub coupling_x_to_y_pct: f64,
    /// Share of Y's mechanical motion that the X sensor sees, %.
    pub coupling_y_to_x_pct: f64,
}

/// One axis: amplifier, actuator, mechanism mode and sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisConfig {
    /// The voltage amplifier.
    pub amplifier: AmplifierConfig,
    /// The piezo stack, expressed at the stage output.
    pub pzt: PztConfig,
    /// The axis's own translational mode.
    pub mode: ModeConfig,
    /// Share of the sensed motion that rides on the rotational mode, 0–0.5.
    pub rotation_participation: f64,
    /// The displacement sensor.
    pub sensor: SensorConfig,
}

/// The voltage amplifier of one axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AmplifierConfig {
    /// Lowest output voltage, V.
    pub min_v: f64,
    /// Highest output voltage, V.
    pub max_v: f64,
    /// Small-signal bandwidth into the stack's capacitance, Hz.
    pub bandwidth_hz: f64,
    /// Largest output slew rate, V/s.
    pub slew_v_per_s: f64,
    /// Output voltage noise, V rms as white noise at the stage's sample rate (its density
    /// in band; the simulated amplifier band-limits it, see the module's doc).
    pub noise_v_rms: f64,
}

/// The piezo actuator, with its response expressed as stage-output displacement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PztConfig {
    /// Instantaneous (pre-creep) stage displacement after a 0 → max_v ramp from rest, µm.
    pub stroke_um: f64,
    /// Bouc–Wen α, µm/V.
    pub alpha_um_per_v: f64,
    /// Bouc–Wen β, 1/V.
    pub beta_per_v: f64,
    /// Bouc–Wen γ, 1/V.
    pub gamma_per_v: f64,
    /// Bouc–Wen n.
    pub n: f64,
    /// Convexity: quadratic stroke term q in q·u², µm/V².
    pub quadratic_um_per_v2: f64,
    /// Logarithmic creep, % of the instantaneous displacement per decade of time.
    pub creep_pct_per_decade: f64,
    /// Shortest creep time constant, s (the chain spans `creep_decades` decades from it).
    pub creep_tau_min_s: f64,
    /// Number of decades (Prony terms) in the creep chain.
    pub creep_decades: u32,
    /// Rate dependence: relative growth of α at high drive rate, dimensionless.
    pub rate_gain: f64,
    /// Rate dependence: the drive rate at which α has grown by half of `rate_gain`, V/s.
    pub rate_corner_v_per_s: f64,
    /// Rate dependence: time constant of the drive-rate filter, s.
    pub rate_tau_s: f64,
    /// Level asymmetry: α grows linearly with the drive level, from `1 − s` times its
    /// value at 0 V to `1 + s` times at full voltage (s is this, dimensionless).
    pub alpha_level_slope: f64,
}

/// One lightly damped mechanical mode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeConfig {
    /// Natural frequency, Hz.
    pub freq_hz: f64,
    /// Damping ratio ζ, dimensionless.
    pub damping_ratio: f64,
}

/// The displacement sensor of one axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// White measurement noise, nm rms per sample.
    pub noise_nm_rms: f64,
    /// Quantisation step of the reading, nm (0 for none).
    pub quantum_nm: f64,
}

impl Default for SimStageConfig {
    /// The paper's platform (SPEC §1, §6), calibrated as `sessions/paper-platform.json`
    /// documents.
    fn default() -> Self {
        let axis = |stroke_um: f64, freq_hz: f64| AxisConfig {
            amplifier: AmplifierConfig {
                min_v: 0.0,
                max_v: 150.0,
                bandwidth_hz: 3000.0,
                slew_v_per_s: 50_000.0,
                noise_v_rms: 0.003,
            },
            pzt: PztConfig {
                stroke_um,
                alpha_um_per_v: -0.15,
                beta_per_v: 0.015,
                gamma_per_v: -0.005,
                n: 1.0,
                quadratic_um_per_v2: 2.0e-5,
                creep_pct_per_decade: 0.6,
                creep_tau_min_s: 0.1,
                creep_decades: 4,
                rate_gain: 0.15,
                rate_corner_v_per_s: 1000.0,
                rate_tau_s: 0.005,
                alpha_level_slope: 0.3,
            },
            mode: ModeConfig {
                freq_hz,
                damping_ratio: 0.015,
            },
            rotation_participation: 0.06,
            sensor: SensorConfig {
                noise_nm_rms: 4.3,
                quantum_nm: 2.0,
            },
        };
        Self {
            sample_rate_hz: 50_000.0,
            seed: 1,
            x: axis(53.335, 422.37),
            y: axis(53.493, 424.00),
            rotation_mode: ModeConfig {
                freq_hz: 356.96,
                damping_ratio: 0.012,
            },
            coupling_x_to_y_pct: 2.28,
            coupling_y_to_x_pct: 1.98,
        }
    }
}

impl Validate for SimStageConfig {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        check_range(
            errors,
            path,
            "sample_rate_hz",
            self.sample_rate_hz,
            2_000.0,
            1.0e6,
            "Hz",
        );
        self.x.validate(&join(path, "x"), errors);
        self.y.validate(&join(path, "y"), errors);
        self.rotation_mode
            .validate(&join(path, "rotation_mode"), errors);
        check_range(
            errors,
            path,
            "coupling_x_to_y_pct",
            self.coupling_x_to_y_pct,
            -20.0,
            20.0,
            "%",
        );
        check_range(
            errors,
            path,
            "coupling_y_to_x_pct",
            self.coupling_y_to_x_pct,
            -20.0,
            20.0,
            "%",
        );
        let nyquist_hz = self.sample_rate_hz / 2.0;
        for (name, mode) in [
            ("x.mode", &self.x.mode),
            ("y.mode", &self.y.mode),
            ("rotation_mode", &self.rotation_mode),
        ] {
            if self.sample_rate_hz.is_finite() && mode.freq_hz >= 0.2 * nyquist_hz {
                errors.push(FieldError {
                    field: join(&join(path, name), "freq_hz"),
                    value: format!("{}", mode.freq_hz),
                    expected: format!(
                        "a mode below a tenth of the sample rate ({} Hz) so the plant is resolved",
                        0.1 * self.sample_rate_hz
                    ),
                });
            }
        }
    }
}

impl Validate for AxisConfig {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        self.amplifier.validate(&join(path, "amplifier"), errors);
        self.pzt.validate(&join(path, "pzt"), errors);
        self.mode.validate(&join(path, "mode"), errors);
        check_range(
            errors,
            path,
            "rotation_participation",
            self.rotation_participation,
            0.0,
            0.5,
            "",
        );
        self.sensor.validate(&join(path, "sensor"), errors);
    }
}

impl Validate for AmplifierConfig {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        check_range(errors, path, "min_v", self.min_v, -50.0, 0.0, "V");
        check_range(errors, path, "max_v", self.max_v, 1.0, 1000.0, "V");
        check_positive(errors, path, "bandwidth_hz", self.bandwidth_hz, 1.0e6, "Hz");
        check_positive(
            errors,
            path,
            "slew_v_per_s",
            self.slew_v_per_s,
            1.0e9,
            "V/s",
        );
        check_range(errors, path, "noise_v_rms", self.noise_v_rms, 0.0, 1.0, "V");
    }
}

impl Validate for PztConfig {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        check_positive(errors, path, "stroke_um", self.stroke_um, 1000.0, "µm");
        check_range(
            errors,
            path,
            "alpha_um_per_v",
            self.alpha_um_per_v,
            -10.0,
            10.0,
            "µm/V",
        );
        check_range(
            errors,
            path,
            "beta_per_v",
            self.beta_per_v,
            0.0,
            10.0,
            "1/V",
        );
        check_range(
            errors,
            path,
            "gamma_per_v",
            self.gamma_per_v,
            -10.0,
            10.0,
            "1/V",
        );
        check_range(errors, path, "n", self.n, 1.0, 5.0, "");
        check_range(
            errors,
            path,
            "quadratic_um_per_v2",
            self.quadratic_um_per_v2,
            -1.0e-3,
            1.0e-3,
            "µm/V²",
        );
        check_range(
            errors,
            path,
            "creep_pct_per_decade",
            self.creep_pct_per_decade,
            0.0,
            10.0,
            "%",
        );
        check_positive(
            errors,
            path,
            "creep_tau_min_s",
            self.creep_tau_min_s,
            100.0,
            "s",
        );
        if self.creep_decades > 8 {
            errors.push(FieldError {
                field: join(path, "creep_decades"),
                value: self.creep_decades.to_string(),
                expected: "a whole number from 0 to 8".into(),
            });
        }
        check_range(errors, path, "rate_gain", self.rate_gain, 0.0, 2.0, "");
        check_positive(
            errors,
            path,
            "rate_corner_v_per_s",
            self.rate_corner_v_per_s,
            1.0e7,
            "V/s",
        );
        check_positive(errors, path, "rate_tau_s", self.rate_tau_s, 10.0, "s");
        check_range(
            errors,
            path,
            "alpha_level_slope",
            self.alpha_level_slope,
            -0.9,
            0.9,
            "",
        );
        // Bounded hysteresis needs β > 0 and β + sign(α)·γ > 0 (SPEC §3's form).
        let bound = self.beta_per_v + self.alpha_um_per_v.signum() * self.gamma_per_v;
        if self.alpha_um_per_v != 0.0 && !(self.beta_per_v > 0.0 && bound > 0.0) {
            errors.push(FieldError {
                field: join(path, "gamma_per_v"),
                value: format!("{}", self.gamma_per_v),
                expected: "beta_per_v > 0 and beta_per_v + sign(alpha_um_per_v)·gamma_per_v > 0, so the hysteresis stays bounded".into(),
            });
        }
    }
}

impl Validate for ModeConfig {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        check_positive(errors, path, "freq_hz", self.freq_hz, 1.0e5, "Hz");
        check_positive(errors, path, "damping_ratio", self.damping_ratio, 1.0, "");
    }
}

impl Validate for SensorConfig {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        check_range(
            errors,
            path,
            "noise_nm_rms",
            self.noise_nm_rms,
            0.0,
            1000.0,
            "nm",
        );
        check_range(
            errors,
            path,
            "quantum_nm",
            self.quantum_nm,
            0.0,
            1000.0,
            "nm",
        );
    }
}

impl PztConfig {
    /// The Bouc–Wen hysteresis shape with the given linear gain.
    pub(super) fn bouc_wen(&self, k_um_per_v: f64) -> BoucWenParams {
        BoucWenParams {
            k_um_per_v,
            alpha_um_per_v: self.alpha_um_per_v,
            beta_per_v: self.beta_per_v,
            gamma_per_v: self.gamma_per_v,
            n: self.n,
            x0_um: 0.0,
        }
    }

    /// The hysteretic state, quasi-static, after the conditioning a rig gets before use:
    /// [`CONDITIONING_CYCLES`] slow full cycles 0 → `max_v` → 0, ending at rest at 0 V.
    /// Returns (h at rest, h at the top of the following 0 → `max_v` ramp).
    pub(super) fn conditioned_states(&self, max_v: f64) -> (f64, f64) {
        // h does not depend on k (the BW state is driven by u alone); the level factor
        // varies along the ramp, so it is stepped finely (each step is exact).
        const STEPS: usize = 3_000;
        let p = self.bouc_wen(1.0);
        let du = max_v / STEPS as f64;
        let ramp = |mut h: f64, up: bool| {
            for i in 1..=STEPS {
                let u = if up {
                    (i as f64 - 0.5) * du
                } else {
                    max_v - (i as f64 - 0.5) * du
                };
                let level = 1.0 + self.alpha_level_slope * (2.0 * u / max_v - 1.0);
                let scaled = BoucWenParams {
                    alpha_um_per_v: p.alpha_um_per_v * level,
                    ..p
                };
                h = scaled.h_next(h, if up { du } else { -du });
            }
            h
        };
        let mut h = 0.0;
        for _ in 0..CONDITIONING_CYCLES {
            h = ramp(h, true);
            h = ramp(h, false);
        }
        (h, ramp(h, true))
    }

    /// The linear gain k that makes a slow 0 → `max_v` ramp from the conditioned rest
    /// state rise by `stroke_um` of instantaneous displacement (hysteresis and convexity
    /// included, creep not).
    pub fn derived_k_um_per_v(&self, max_v: f64) -> f64 {
        self.k_from_states(max_v, self.conditioned_states(max_v))
    }

    /// [`Self::derived_k_um_per_v`] from already computed conditioned states.
    pub(super) fn k_from_states(&self, max_v: f64, (h_rest, h_top): (f64, f64)) -> f64 {
        (self.stroke_um - self.quadratic_um_per_v2 * max_v * max_v - (h_top - h_rest)) / max_v
    }
}
