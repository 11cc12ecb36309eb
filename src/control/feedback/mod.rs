//! The feedback structures, per axis: what the loop feeds back between the measured
//! position and the drive, on top of (or instead of) the feedforward.
//!
//! - **`pid`**: the paper's PID (SPEC §5), [`super::pid`].
//! - **`pid-notch`**: the PID followed by up to two notches placed on the measured modes,
//!   the usual industrial baseline (Fleming & Leang, *Design, Modeling and Control of
//!   Nanopositioning Systems*, ch. 8, "notch filters").
//! - **`irc`**: integral resonant control (Fleming & Leang ch. 9; Aphale, Fleming and
//!   Moheimani, *Smart Mater. Struct.* 2007) with an outer tracking PI (Fleming, Aphale and
//!   Moheimani, *IEEE T-Nano* 2010). A feedthrough `d` larger than the plant's DC gain is
//!   subtracted from the measurement, `ỹ = d·u − y`; the plant `d − G` then has a zero
//!   pair below every pole pair, its phase lies in [0°, 180°], and an integrator `k/s`
//!   around it damps every mode with an infinite gain margin in continuous time. The
//!   tracking PI's output `w` is the damping loop's reference:
//!   `u = (k/s)·(w − ỹ)`, `w = PI(r − y)`.
//! - **`ppf`**: positive position feedback (Fleming & Leang ch. 9; Goh and Caughey 1985):
//!   a resonant low-pass `Γ·ω_f²/(s² + 2ζ_f ω_f s + ω_f²)` of the measurement added to the
//!   drive (positive feedback, stable while `Γ·G(0) < 1`), again with an outer PI:
//!   `u = PI(r − y) + Γ·F(y)`.
//!
//! Every structure runs at the control rate in discrete time, and its frequency
//! response ([`AxisDesign::response`]) is computed from the same difference equations, so
//! the loop analysis predicts what runs. Each is written as `u = K_r·r − K_y·y`: `K_y`
//! sets the loop gain `L = K_y·G` (margins, sensitivity), and `K_r` the reference path.
//!
//! With feedforward (the composite controller) the feedback acts on what the
//! feedforward did not achieve: the damping loops and the tracking derivative see
//! `y − r`, not `y`, and the proportional term sees the error whatever its setpoint
//! weight, so a perfect feedforward leaves the feedback silent. The loop it closes is
//! the same.

use std::f64::consts::PI;

use nalgebra::Complex;
use serde::{Deserialize, Serialize};

use super::pid::{Pid, PidGains};
pub use response::{DesignResponse, biquad_at};

mod response;
use crate::filters::Biquad;
use crate::validate::{FieldError, Validate, check_positive, check_range, join};

/// Which feedback structure the loop runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum Structure {
    /// PID alone.
    #[default]
    #[serde(rename = "pid")]
    Pid,
    /// PID with up to two notches.
    #[serde(rename = "pid-notch")]
    PidNotch,
    /// Integral resonant control with a tracking PI.
    #[serde(rename = "irc")]
    Irc,
    /// Positive position feedback with a tracking PI.
    #[serde(rename = "ppf")]
    Ppf,
}

impl Structure {
    /// Every structure.
    pub const ALL: [Structure; 4] = [
        Structure::Pid,
        Structure::PidNotch,
        Structure::Irc,
        Structure::Ppf,
    ];

    /// The CLI and session name.
    pub fn name(self) -> &'static str {
        match self {
            Structure::Pid => "pid",
            Structure::PidNotch => "pid-notch",
            Structure::Irc => "irc",
            Structure::Ppf => "ppf",
        }
    }

    /// What people call it.
    pub fn label(self) -> &'static str {
        match self {
            Structure::Pid => "PID",
            Structure::PidNotch => "PID + notches",
            Structure::Irc => "IRC damping + PI tracking",
            Structure::Ppf => "PPF damping + PI tracking",
        }
    }

    /// Whether it has a damping loop (IRC or PPF).
    pub fn damps(self) -> bool {
        matches!(self, Structure::Irc | Structure::Ppf)
    }
}

crate::choice::named_choice!(Structure, "structure", &Structure::ALL);

/// Most notches a `pid-notch` design carries.
pub const MAX_NOTCHES: usize = 2;

/// A notch on the feedback path.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NotchConfig {
    /// Centre, Hz.
    pub freq_hz: f64,
    /// Width as a damping ratio (larger is wider).
    pub damping_ratio: f64,
}

/// The parameters of a damping loop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Damping {
    /// Integral resonant control.
    Irc {
        /// The integrator's gain k, 1/s (`u = (k/s)(w − ỹ)`).
        gain_per_s: f64,
        /// The feedthrough d, µm/V (larger than the plant's DC gain).
        feedthrough_um_per_v: f64,
    },
    /// Positive position feedback.
    Ppf {
        /// The filter's frequency ω_f/2π, Hz.
        freq_hz: f64,
        /// The filter's damping ratio ζ_f.
        damping_ratio: f64,
        /// Its gain Γ, V/µm.
        gain_v_per_um: f64,
    },
}

impl Damping {
    /// The structure it belongs to.
    pub fn structure(&self) -> Structure {
        match self {
            Damping::Irc { .. } => Structure::Irc,
            Damping::Ppf { .. } => Structure::Ppf,
        }
    }
}

/// One axis's feedback design: everything [`Feedback`] runs and the analysis reads.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AxisDesign {
    /// The structure.
    pub structure: Structure,
    /// PID gains (`pid`, `pid-notch`) or the tracking PI (`irc`, `ppf`; the derivative
    /// term is used as well if set).
    pub gains: PidGains,
    /// Notches on the PID's output (`pid-notch` only; others ignore them).
    pub notches: Vec<NotchConfig>,
    /// The damping loop (`irc`, `ppf`; must match the structure).
    pub damping: Option<Damping>,
}

impl AxisDesign {
    /// A plain PID.
    pub fn pid(gains: PidGains) -> Self {
        Self {
            structure: Structure::Pid,
            gains,
            notches: Vec::new(),
            damping: None,
        }
    }

    /// The same design with other gains.
    pub fn with_gains(mut self, gains: PidGains) -> Self {
        self.gains = gains;
        self
    }

    /// The notches that run (only a `pid-notch` design runs any).
    pub fn active_notches(&self) -> &[NotchConfig] {
        if self.structure == Structure::PidNotch {
            &self.notches[..self.notches.len().min(MAX_NOTCHES)]
        } else {
            &[]
        }
    }

    /// The damping loop that runs (only if it matches the structure).
    pub fn active_damping(&self) -> Option<Damping> {
        self.damping
            .filter(|d| self.structure.damps() && d.structure() == self.structure)
    }

    /// `(K_r, K_y)` at `freq_hz` for control period `dt_s`, where the controller is
    /// `u = K_r·r − K_y·y`: the frequency response of exactly the difference equations
    /// [`Feedback::step`] runs.
    pub fn response(&self, freq_hz: f64, dt_s: f64) -> (Complex<f64>, Complex<f64>) {
        let w = 2.0 * PI * freq_hz * dt_s;
        let zinv = Complex::new(w.cos(), -w.sin());
        self.response_at(zinv, dt_s)
    }

    /// [`Self::response`] at a given `z⁻¹` (callers that evaluate many designs on one
    /// grid keep `z⁻¹`).
    pub fn response_at(&self, zinv: Complex<f64>, dt_s: f64) -> (Complex<f64>, Complex<f64>) {
        self.response_plan(dt_s).at(zinv)
    }

    /// The design's coefficients at control period `dt_s`, worked out once, for
    /// evaluating `(K_r, K_y)` at many `z⁻¹` (a grid of hundreds of frequencies per
    /// candidate in the tuner; a biquad's coefficients cost a tangent each).
    pub fn response_plan(&self, dt_s: f64) -> DesignResponse {
        DesignResponse::new(self, dt_s)
    }
}

impl Validate for AxisDesign {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        self.gains.validate(&join(path, "gains"), errors);
    }
}

/// Checks one axis's notches and damping loop (called by the control section, which
/// knows the rate).
pub fn validate_parts(
    notches: &[NotchConfig],
    damping: Option<&Damping>,
    control_rate_hz: f64,
    path: &str,
    errors: &mut Vec<FieldError>,
) {
    if notches.len() > MAX_NOTCHES {
        errors.push(FieldError {
            field: path.to_owned(),
            value: format!("{} notches", notches.len()),
            expected: format!("at most {MAX_NOTCHES}"),
        });
    }
    let nyquist = 0.45 * control_rate_hz;
    for (i, n) in notches.iter().enumerate() {
        let p = format!("{path}[{i}]");
        check_positive(errors, &p, "freq_hz", n.freq_hz, nyquist, "Hz");
        check_positive(errors, &p, "damping_ratio", n.damping_ratio, 2.0, "");
    }
    let dt = 1.0 / control_rate_hz;
    match damping {
        None => {}
        Some(Damping::Irc {
            gain_per_s,
            feedthrough_um_per_v,
        }) => {
            check_positive(errors, path, "gain_per_s", *gain_per_s, 1e7, "1/s");
            check_positive(
                errors,
                path,
                "feedthrough_um_per_v",
                *feedthrough_um_per_v,
                1e3,
                "µm/V",
            );
            // The damping integrator's own pole 1 − kTd must lie inside the unit circle.
            check_range(
                errors,
                path,
                "gain_per_s × feedthrough_um_per_v × T",
                gain_per_s * feedthrough_um_per_v * dt,
                0.0,
                1.0,
                "",
            );
        }
        Some(Damping::Ppf {
            freq_hz,
            damping_ratio,
            gain_v_per_um,
        }) => {
            check_positive(errors, path, "freq_hz", *freq_hz, nyquist, "Hz");
            check_positive(errors, path, "damping_ratio", *damping_ratio, 5.0, "");
            check_range(
                errors,
                path,
                "gain_v_per_um",
                *gain_v_per_um,
                0.0,
                1e3,
                "V/µm",
            );
        }
    }
}

/// What a damping loop keeps between ticks.
#[derive(Debug, Clone)]
enum DampingState {
    None,
    Irc {
        gain_per_s: f64,
        feedthrough_um_per_v: f64,
        /// Its output (the integrator's state), V.
        output_v: f64,
    },
    Ppf {
        /// Unit-DC-gain resonant low-pass of the measurement.
        filter: Biquad,
        gain_v_per_um: f64,
        /// The filter's last output, µm.
        filtered_um: f64,
    },
}

/// One axis's feedback as it runs.
#[derive(Debug, Clone)]
pub struct Feedback {
    design: AxisDesign,
    dt_s: f64,
    pid: Pid,
    notches: Vec<Biquad>,
    damping: DampingState,
    last_v: f64,
    /// The PI's last output, V.
    last_pid_v: f64,
    /// What the damping loops last filtered (`y − expected`), µm.
    last_input_um: f64,
}

impl Feedback {
    /// A controller at rest.
    pub fn new(design: AxisDesign, dt_s: f64) -> Self {
        let mut f = Self {
            pid: Pid::new(design.gains, dt_s),
            notches: Vec::new(),
            damping: DampingState::None,
            design: AxisDesign::pid(design.gains),
            dt_s,
            last_v: 0.0,
            last_pid_v: 0.0,
            last_input_um: 0.0,
        };
        f.set_design(design);
        f
    }

    /// The design in use.
    pub fn design(&self) -> &AxisDesign {
        &self.design
    }

    /// The PID or tracking gains in use.
    pub fn gains(&self) -> PidGains {
        self.pid.gains()
    }

    /// Changes the PID or tracking gains without a bump.
    pub fn set_gains(&mut self, gains: PidGains) {
        self.pid.set_gains(gains);
        self.design.gains = gains;
    }

    /// Changes the whole design while running, without a bump, whether the structure
    /// stays or changes: the PI absorbs changed gains; a new notch, or a PPF filter,
    /// starts in the steady state of what it filters; the IRC integrator starts at the
    /// present output; and the tracking integrator takes up whatever the new
    /// arrangement would otherwise add or drop (a PPF term, the IRC's share).
    pub fn set_design(&mut self, design: AxisDesign) {
        self.set_gains(design.gains);
        let pid_out = self.last_v;
        let notches: Vec<Biquad> = design
            .active_notches()
            .iter()
            .enumerate()
            .map(|(i, n)| {
                let mut b = Biquad::notch(n.freq_hz, n.damping_ratio, self.dt_s);
                if self.design.active_notches().get(i) == Some(n)
                    && let Some(old) = self.notches.get(i)
                {
                    b = *old;
                } else {
                    b.reset_to(pid_out);
                }
                b
            })
            .collect();
        self.notches = notches;
        // Whatever changes, the output continues from where it was: the tracking
        // integrator moves by `shift`, which puts the new arrangement in the steady state
        // of the present output and the last inputs.
        let target = self.last_v;
        let w = self.last_pid_v;
        let (damping, shift) = match (design.active_damping(), &self.damping) {
            // Same structure, no damping loop: the PI and the kept notches see to it.
            (None, DampingState::None) => (DampingState::None, 0.0),
            // Leaving a damping loop: the PI's output, which the notches (at their
            // steady state) pass on, takes the present output.
            (None, _) => (DampingState::None, target - w),
            (
                Some(Damping::Irc {
                    gain_per_s,
                    feedthrough_um_per_v,
                }),
                old,
            ) => (
                DampingState::Irc {
                    gain_per_s,
                    feedthrough_um_per_v,
                    // The integrator is the output: it starts at the present one.
                    output_v: match old {
                        DampingState::Irc { output_v, .. } => *output_v,
                        _ => target,
                    },
                },
                // Its steady state: w = d·u − (y − expected).
                feedthrough_um_per_v * target - self.last_input_um - w,
            ),
            (
                Some(Damping::Ppf {
                    freq_hz,
                    damping_ratio,
                    gain_v_per_um,
                }),
                old,
            ) => {
                let mut filter = Biquad::resonant_low_pass(freq_hz, damping_ratio, self.dt_s);
                // The filter starts in the steady state of what it filters.
                let filtered_um = match old {
                    DampingState::Ppf { filtered_um, .. } => *filtered_um,
                    _ => self.last_input_um,
                };
                filter.reset_to(filtered_um);
                (
                    DampingState::Ppf {
                        filter,
                        gain_v_per_um,
                        filtered_um,
                    },
                    target - (w + gain_v_per_um * filtered_um),
                )
            }
        };
        self.damping = damping;
        self.pid.shift_integral(shift);
        self.last_pid_v += shift;
        self.design = design;
    }

    /// One control step. `expected_um` is what the drive's other part (the feedforward)
    /// is expected to produce (the reference in the composite controller, 0 alone): the
    /// damping loops act on `y − expected`. `saturated_high`/`_low` say where the final
    /// output is pinned, so no integrator winds up against it.
    pub fn step(
        &mut self,
        reference_um: f64,
        measured_um: f64,
        expected_um: f64,
        saturated_high: bool,
        saturated_low: bool,
    ) -> f64 {
        let w = self.pid.step(
            reference_um,
            measured_um,
            expected_um,
            saturated_high,
            saturated_low,
        );
        self.last_pid_v = w;
        self.last_input_um = measured_um - expected_um;
        let out = match &mut self.damping {
            DampingState::None => {
                let mut u = w;
                for n in &mut self.notches {
                    u = n.step(u);
                }
                u
            }
            DampingState::Irc {
                gain_per_s,
                feedthrough_um_per_v,
                output_v,
            } => {
                let y = measured_um - expected_um;
                let filtered = *feedthrough_um_per_v * *output_v - y;
                let du = *gain_per_s * self.dt_s * (w - filtered);
                if !((saturated_high && du > 0.0) || (saturated_low && du < 0.0)) {
                    *output_v += du;
                }
                *output_v
            }
            DampingState::Ppf {
                filter,
                gain_v_per_um,
                filtered_um,
            } => {
                *filtered_um = filter.step(measured_um - expected_um);
                w + *gain_v_per_um * *filtered_um
            }
        };
        self.last_v = out;
        out
    }

    /// The last output, V.
    pub fn output_v(&self) -> f64 {
        self.last_v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn designs() -> Vec<AxisDesign> {
        let gains = PidGains {
            kp_v_per_um: 0.1,
            ki_v_per_um_s: 300.0,
            kd_v_s_per_um: 1e-5,
            tf_s: 2e-4,
            setpoint_weight: 0.6,
        };
        vec![
            AxisDesign::pid(gains),
            AxisDesign {
                structure: Structure::PidNotch,
                gains,
                notches: vec![
                    NotchConfig {
                        freq_hz: 420.0,
                        damping_ratio: 0.3,
                    },
                    NotchConfig {
                        freq_hz: 360.0,
                        damping_ratio: 0.2,
                    },
                ],
                damping: None,
            },
            AxisDesign {
                structure: Structure::Irc,
                gains,
                notches: Vec::new(),
                damping: Some(Damping::Irc {
                    gain_per_s: 4000.0,
                    feedthrough_um_per_v: 0.6,
                }),
            },
            AxisDesign {
                structure: Structure::Ppf,
                gains,
                notches: Vec::new(),
                damping: Some(Damping::Ppf {
                    freq_hz: 400.0,
                    damping_ratio: 0.3,
                    gain_v_per_um: 1.5,
                }),
            },
        ]
    }

    /// The frequency response the analysis uses is the response of the difference
    /// equations that run: drive r and y with sines and lock in on u.
    #[test]
    fn the_response_is_that_of_the_running_controller() {
        let dt = 1e-4;
        for d in designs() {
            for f in [3.0, 90.0, 410.0, 2000.0] {
                let (kr, ky) = d.response(f, dt);
                for (which, want) in [(0, kr), (1, -ky)] {
                    let mut fb = Feedback::new(d.clone(), dt);
                    let w = 2.0 * PI * f * dt;
                    let n = (200.0 / (f * dt)).round() as usize;
                    let start = n / 2;
                    let (mut re, mut im, mut rr, mut ri) = (0.0, 0.0, 0.0, 0.0);
                    for k in 0..n {
                        let s = (w * k as f64).sin();
                        let (r, y) = if which == 0 { (s, 0.0) } else { (0.0, s) };
                        let u = fb.step(r, y, 0.0, false, false);
                        if k >= start {
                            let (sn, cs) = (w * k as f64).sin_cos();
                            re += u * cs;
                            im -= u * sn;
                            rr += s * cs;
                            ri -= s * sn;
                        }
                    }
                    // Integrators carry the start-up transient as a constant: remove
                    // nothing, the window is long and whole periods cancel a constant.
                    let got = Complex::new(re, im) / Complex::new(rr, ri);
                    let err = (got - want).norm() / want.norm().max(1e-9);
                    assert!(
                        err < 0.02,
                        "{} at {f} Hz, {}: ran {got}, predicted {want}",
                        d.structure.name(),
                        if which == 0 { "K_r" } else { "−K_y" }
                    );
                }
            }
        }
    }

    /// Switching between any two structures while running continues from the present
    /// output: on a rig a bump of tens of volts would move the stage.
    #[test]
    fn a_change_of_structure_does_not_bump_the_output() {
        let dt = 1e-4;
        let all = designs();
        for from in &all {
            for to in &all {
                let mut fb = Feedback::new(from.clone(), dt);
                let mut last = 0.0;
                // Hold at 25 µm with a slowly drifting measurement.
                for k in 0..3000 {
                    last = fb.step(25.0, 24.9 + 1e-5 * k as f64, 0.0, false, false);
                }
                fb.set_design(to.clone());
                // The next tick, and 2 ms on (a filter started from rest would have
                // risen most of the way by then).
                for k in [3000, 3001, 3020] {
                    let next = fb.step(25.0, 24.9 + 1e-5 * k as f64, 0.0, false, false);
                    if k == 3001 {
                        for j in 3002..3020 {
                            fb.step(25.0, 24.9 + 1e-5 * j as f64, 0.0, false, false);
                        }
                    }
                    assert!(
                        (next - last).abs() < 0.05 * last.abs().max(1.0),
                        "{} → {} (tick {k}): {last} → {next}",
                        from.structure.name(),
                        to.structure.name()
                    );
                }
            }
        }
    }

    #[test]
    fn a_design_change_does_not_bump_the_output() {
        let dt = 1e-4;
        for d in designs() {
            let mut fb = Feedback::new(d.clone(), dt);
            let mut last = 0.0;
            for k in 0..2000 {
                last = fb.step(10.0, 9.5 + 1e-4 * k as f64, 0.0, false, false);
            }
            let mut changed = d.clone();
            changed.gains.kp_v_per_um *= 1.5;
            changed.damping = match d.damping {
                Some(Damping::Ppf {
                    freq_hz,
                    damping_ratio,
                    gain_v_per_um,
                }) => Some(Damping::Ppf {
                    freq_hz,
                    damping_ratio,
                    gain_v_per_um: 0.5 * gain_v_per_um,
                }),
                other => other,
            };
            fb.set_design(changed);
            let next = fb.step(10.0, 9.5 + 1e-4 * 2000.0, 0.0, false, false);
            assert!(
                (next - last).abs() < 0.05,
                "{}: {last} → {next}",
                d.structure.name()
            );
        }
    }
}
