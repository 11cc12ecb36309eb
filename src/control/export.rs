//! The designed controller as a board-side loop can load it: discrete second-order
//! sections (SOS) plus gains, per axis, at the control rate, in JSON.
//!
//! Every structure is written as the same three blocks, which a board runs in order:
//!
//! 1. **tracking**: a discrete PID, `w = Kp (b·r − y) + Ki·T Σ e − Kd·D(y)` with
//!    `e = r − y` (backward-Euler integrator; the derivative of the measurement through
//!    a first-order filter; b the setpoint weight);
//! 2. **damping**: a cascade of sections `D(z)` on an input that the `damping.input`
//!    field names, added to or closing around `w`:
//!    - `pid`, `pid-notch`: none (`input` is `"none"`), `u = N(z)·w`;
//!    - `irc`: `u = D(z)·(w + y_d)` with `D(z) = kT/(1 − (1 − kTd) z⁻¹)` and
//!      `y_d = y − expected` (`expected` is the reference under feedforward, else 0);
//!    - `ppf`: `u = w + Γ·F(z)·y_d`, `F` the unit-DC-gain resonant low-pass;
//! 3. **notches**: sections `N(z)` on `w` (`pid-notch` only).
//!
//! Sections use the convention `y[n] = b0 x[n] + b1 x[n−1] + b2 x[n−2] − a1 y[n−1] −
//! a2 y[n−2]` with a0 = 1. The output goes through the limits (`output_v`, `slew_v_per_s`)
//! like the host loop's. `check` holds the design's `K_r` and `K_y` at a few frequencies
//! so a loader can verify what it built.

use serde::Serialize;

use super::controller::ControlConfig;
use super::feedback::{AxisDesign, Damping};
use crate::filters::Biquad;
use crate::stage::Axis;

pub use crate::filters::Section;

/// The tracking PID's discrete gains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrackingExport {
    /// Proportional gain, V/µm.
    pub kp_v_per_um: f64,
    /// Integral gain per tick, V/µm (Ki·T).
    pub ki_t_v_per_um: f64,
    /// Derivative gain, V·s/µm, on the measurement.
    pub kd_v_s_per_um: f64,
    /// Derivative filter pole a = tf/(tf + T).
    pub derivative_pole: f64,
    /// Setpoint weight b of the proportional term: `Kp (b·r − y)`.
    pub setpoint_weight: f64,
}

/// The damping block.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DampingExport {
    /// What it filters: `none`, `w_plus_y` (IRC) or `y` (PPF).
    pub input: &'static str,
    /// Its gain on the sections' output, V/µm (1 for IRC, whose section carries kT).
    pub gain: f64,
    /// The sections.
    pub sections: Vec<Section>,
}

/// One frequency of the design's response, for a loader to check against.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CheckPoint {
    /// Frequency, Hz.
    pub freq_hz: f64,
    /// K_r, (re, im), V/µm.
    pub k_r: [f64; 2],
    /// K_y, (re, im), V/µm.
    pub k_y: [f64; 2],
}

/// One axis.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AxisExport {
    /// `x` or `y`.
    pub axis: &'static str,
    /// The tracking PID.
    pub tracking: TrackingExport,
    /// The damping block.
    pub damping: DampingExport,
    /// The notch sections.
    pub notches: Vec<Section>,
    /// The design's own response.
    pub check: Vec<CheckPoint>,
}

/// The whole export.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControllerExport {
    /// Format tag.
    pub format: &'static str,
    /// The structure's name.
    pub structure: &'static str,
    /// The control rate, Hz.
    pub sample_rate_hz: f64,
    /// Output limits, V.
    pub output_v: [f64; 2],
    /// Slew limit, V/s.
    pub slew_v_per_s: f64,
    /// X and Y.
    pub axes: Vec<AxisExport>,
}

/// The frequencies of [`AxisExport::check`], Hz.
pub const CHECK_FREQS_HZ: [f64; 5] = [1.0, 10.0, 100.0, 300.0, 1000.0];

/// Exports one axis's design at period `dt_s`.
pub fn export_axis(axis: &'static str, design: &AxisDesign, dt_s: f64) -> AxisExport {
    let g = design.gains;
    let tracking = TrackingExport {
        kp_v_per_um: g.kp_v_per_um,
        ki_t_v_per_um: g.ki_v_per_um_s * dt_s,
        kd_v_s_per_um: g.kd_v_s_per_um,
        derivative_pole: g.tf_s / (g.tf_s + dt_s),
        setpoint_weight: g.setpoint_weight,
    };
    let damping = match design.active_damping() {
        None => DampingExport {
            input: "none",
            gain: 0.0,
            sections: Vec::new(),
        },
        Some(Damping::Irc {
            gain_per_s,
            feedthrough_um_per_v,
        }) => {
            let kt = gain_per_s * dt_s;
            DampingExport {
                input: "w_plus_y",
                gain: 1.0,
                sections: vec![Section {
                    b: [kt, 0.0, 0.0],
                    a: [1.0, -(1.0 - kt * feedthrough_um_per_v), 0.0],
                }],
            }
        }
        Some(Damping::Ppf {
            freq_hz,
            damping_ratio,
            gain_v_per_um,
        }) => DampingExport {
            input: "y",
            gain: gain_v_per_um,
            sections: vec![Section::of(&Biquad::resonant_low_pass(
                freq_hz,
                damping_ratio,
                dt_s,
            ))],
        },
    };
    let notches = design
        .active_notches()
        .iter()
        .map(|n| Section::of(&Biquad::notch(n.freq_hz, n.damping_ratio, dt_s)))
        .collect();
    let check = CHECK_FREQS_HZ
        .iter()
        .filter(|f| **f < 0.5 / dt_s)
        .map(|&f| {
            let (kr, ky) = design.response(f, dt_s);
            CheckPoint {
                freq_hz: f,
                k_r: [kr.re, kr.im],
                k_y: [ky.re, ky.im],
            }
        })
        .collect();
    AxisExport {
        axis,
        tracking,
        damping,
        notches,
        check,
    }
}

/// Exports a control section's feedback, with the output limits `rails_v`.
pub fn export(control: &ControlConfig, rails_v: (f64, f64)) -> ControllerExport {
    let dt = 1.0 / control.control_rate_hz;
    ControllerExport {
        format: "piezo-workbench controller sos v1",
        structure: control.structure.name(),
        sample_rate_hz: control.control_rate_hz,
        output_v: [rails_v.0, rails_v.1],
        slew_v_per_s: control.slew_v_per_s,
        axes: vec![
            export_axis("x", &control.design(Axis::X), dt),
            export_axis("y", &control.design(Axis::Y), dt),
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::feedback::Structure;
    use crate::control::pid::PidGains;
    use nalgebra::Complex;

    /// The exported blocks, run as the module's doc says, give the design's K_y.
    #[test]
    fn the_sections_rebuild_the_designs_response() {
        let dt = 1e-4;
        for damping in [
            Damping::Irc {
                gain_per_s: 3000.0,
                feedthrough_um_per_v: 0.6,
            },
            Damping::Ppf {
                freq_hz: 420.0,
                damping_ratio: 0.3,
                gain_v_per_um: 1.2,
            },
        ] {
            let design = AxisDesign {
                structure: damping.structure(),
                gains: PidGains {
                    kp_v_per_um: 0.05,
                    ki_v_per_um_s: 500.0,
                    kd_v_s_per_um: 0.0,
                    tf_s: 2e-4,
                    setpoint_weight: 1.0,
                },
                notches: Vec::new(),
                damping: Some(damping),
            };
            let e = export_axis("x", &design, dt);
            for f in [5.0, 200.0, 420.0] {
                let w = 2.0 * std::f64::consts::PI * f * dt;
                let zinv = Complex::new(w.cos(), -w.sin());
                let sec = |s: &Section| {
                    (Complex::new(s.b[0], 0.0) + zinv * s.b[1] + zinv * zinv * s.b[2])
                        / (Complex::new(1.0, 0.0) + zinv * s.a[1] + zinv * zinv * s.a[2])
                };
                let t = &e.tracking;
                let pi = Complex::new(t.kp_v_per_um, 0.0)
                    + Complex::new(t.ki_t_v_per_um, 0.0) / (Complex::new(1.0, 0.0) - zinv);
                let d = e.damping.sections.iter().map(sec).product::<Complex<f64>>();
                // u = K_r r − K_y y.
                let ky = match e.damping.input {
                    "w_plus_y" => d * (pi - 1.0),
                    "y" => pi - d * e.damping.gain,
                    _ => unreachable!(),
                };
                let (_, want) = design.response(f, dt);
                assert!((ky - want).norm() < 1e-9 * want.norm(), "{f} Hz");
            }
            assert_eq!(e.notches.len(), 0);
            assert_ne!(design.structure, Structure::Pid);
        }
    }
}
