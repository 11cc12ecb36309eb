//! The session's loop in PyRPL's own terms (`tune --export FILE.pyrpl.json`): for each
//! axis, the modules the board loader ([`super::plan`]) lays the loop out on, each with
//! the arguments PyRPL's Python API takes, so a user can set a board up by hand with
//! `iir.setup(zeros=…, poles=…, gain=…, loops=…)` and `pid.p`, `pid.i`.
//!
//! Conventions, as PyRPL defines them (its `iir` and `pid` hardware modules):
//!
//! - The IIR's transfer function is `H(s) = k · Π(s − 2π z) / Π(s − 2π p)`, with zeros and
//!   poles in Hz on the s-plane and `k` set so the DC gain is `gain`; PyRPL discretises it
//!   itself (bilinear, not pre-warped) at `125 MHz / loops`. The damping block here is
//!   the PPF filter `Γ ω² / (s² + 2ζω s + ω²)`: no zeros, two poles, DC gain Γ. The host
//!   and the loader discretise it pre-warped at ω, so the exported poles are scaled by
//!   `tan(x)/x`, `x = π f dt` (1 + 1.2·10⁻⁵ at 420 Hz and 125 kHz), which makes PyRPL's
//!   filter the loader's.
//! - A PID's `p` is dimensionless and its `i` is the integrator's unity-gain frequency in
//!   Hz: `p + i / (j f)`, so `i = k_i / 2π`.
//! - Gains are in the board's units: DAC counts per ADC count (volts at the board's
//!   output per volt at its input), from V/µm by the wiring (sensor µm/V over the
//!   amplifier's V/V).
//! - Signs are the modules' own: the loop is `u = k_p (b r − y) + k_i ∫(r − y) + Γ F(y)`,
//!   fed back negatively by the stage (`y` rises with `u`); it is broken at the plant
//!   input (the amplifier's input).

use serde::Serialize;

use crate::control::ControlConfig;
use crate::control::feedback::Damping;
use crate::stage::Axis;
use crate::stage::pyrpl::iir::{CLOCK_HZ, IirFormat};
use crate::stage::pyrpl::loader::LoadError;
use crate::stage::redpitaya::RedPitayaConfig;

/// PyRPL's IIR set-up for the damping block.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PyrplIir {
    /// The module's input (the axis's sensor).
    pub input: &'static str,
    /// Zeros, Hz, s-plane, as (re, im) pairs (none for PPF).
    pub zeros: Vec<[f64; 2]>,
    /// Poles, Hz, s-plane, as (re, im) pairs: `complex(re, im)` in Python.
    pub poles: Vec<[f64; 2]>,
    /// The DC gain, counts per count.
    pub gain: f64,
    /// The decimation from 125 MHz.
    pub loops: u32,
}

/// One PID module's set-up.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PyrplPid {
    /// The module.
    pub module: &'static str,
    /// Its input.
    pub input: &'static str,
    /// What it computes in the loop.
    pub role: &'static str,
    /// Proportional gain, counts per count.
    pub p: f64,
    /// The integrator's unity-gain frequency, Hz.
    pub i: f64,
}

/// One axis's board loop in PyRPL's terms.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PyrplAxis {
    /// The feedback structure.
    pub structure: &'static str,
    /// The three PIDs.
    pub pids: Vec<PyrplPid>,
    /// The damping block, if the structure has one.
    pub iir: Option<PyrplIir>,
    /// The output limits at the amplifier, V.
    pub limits_v: [f64; 2],
}

/// The `.pyrpl.json` export.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PyrplExport {
    /// What the file is.
    pub format: &'static str,
    /// Its conventions, in words.
    pub conventions: Vec<&'static str>,
    /// The IIR's module rate, Hz (125 MHz / loops).
    pub module_rate_hz: f64,
    /// X's loop.
    pub x: PyrplAxis,
    /// Y's loop.
    pub y: PyrplAxis,
}

/// The session's loop on both axes for a board wired as `wiring`, the IIR at `loops`;
/// refused as the loader refuses it (IRC, notches, a derivative, a gain that does not
/// fit, an IIR whose rounded poles leave the unit circle).
pub fn export(
    control: &ControlConfig,
    wiring: &RedPitayaConfig,
    loops: u32,
) -> Result<PyrplExport, LoadError> {
    let limits_v = [wiring.amplifier_min_v, wiring.amplifier_max_v];
    let axis = |a: Axis| -> Result<PyrplAxis, LoadError> {
        // The loader's own plan: whatever it refuses, this refuses.
        let plan = super::plan::plan(control, a, wiring, loops, &IirFormat::PYRPL, limits_v)?;
        let design = control.design(a);
        let sensor = match a {
            Axis::X => sensor_name(wiring.in_x),
            Axis::Y => sensor_name(wiring.in_y),
        };
        let tau = std::f64::consts::TAU;
        let pids = vec![
            PyrplPid {
                module: "pid0",
                input: sensor,
                role: "−k_i ∫(y − r): differential with pid1, which carries r",
                p: 0.0,
                i: -plan.ki_per_s / tau,
            },
            PyrplPid {
                module: "pid1",
                input: "asg0",
                role: "k_p b · r",
                p: plan.kp * plan.setpoint_weight,
                i: 0.0,
            },
            PyrplPid {
                module: "pid2",
                input: sensor,
                role: "−k_p · y",
                p: -plan.kp,
                i: 0.0,
            },
        ];
        let iir = match design.active_damping() {
            Some(Damping::Ppf {
                freq_hz,
                damping_ratio,
                ..
            }) => {
                // Pre-warped: the host's filter is the bilinear map pre-warped at the
                // filter's frequency; PyRPL maps without pre-warping, so the poles are
                // scaled by tan(x)/x, x = π f dt, and PyRPL's map lands them on the
                // host's.
                let x = std::f64::consts::PI * freq_hz * f64::from(plan.loops) / CLOCK_HZ;
                let f = freq_hz * x.tan() / x;
                let z = damping_ratio;
                let poles = if z < 1.0 {
                    let (re, im) = (-z * f, f * (1.0 - z * z).sqrt());
                    vec![[re, im], [re, -im]]
                } else {
                    let d = f * (z * z - 1.0).sqrt();
                    vec![[-z * f + d, 0.0], [-z * f - d, 0.0]]
                };
                Some(PyrplIir {
                    input: sensor,
                    zeros: Vec::new(),
                    poles,
                    gain: plan.damping_gain,
                    loops: plan.loops,
                })
            }
            _ => None,
        };
        Ok(PyrplAxis {
            structure: design.structure.name(),
            pids,
            iir,
            limits_v,
        })
    };
    Ok(PyrplExport {
        format: "piezo-workbench pyrpl loop, v1",
        conventions: vec![
            "iir: H(s) = k·Π(s − 2πz)/Π(s − 2πp), zeros and poles in Hz on the s-plane, k such that H(0) = gain; PyRPL discretises it (bilinear) at 125 MHz / loops",
            "pid: p dimensionless, i the integrator's unity-gain frequency in Hz (p + i/(j f))",
            "gains in board units: DAC counts per ADC count, from V/µm by the wiring (sensor µm/V over amplifier V/V)",
            "the loop u = kp(b·r − y) + ki∫(r − y) + Γ·F(y), negative feedback through the stage, broken at the plant input",
        ],
        module_rate_hz: CLOCK_HZ / f64::from(loops),
        x: axis(Axis::X)?,
        y: axis(Axis::Y)?,
    })
}

/// PyRPL's name for an analogue input.
fn sensor_name(input: u8) -> &'static str {
    if input == 2 { "in2" } else { "in1" }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::feedback::{Damping, Structure};
    use crate::stage::pyrpl::loader::board_units;
    use nalgebra::Complex;

    #[test]
    fn the_pyrpl_export_is_the_loaders_filter_within_its_rounding() {
        let session = crate::session::Session::paper_platform().unwrap();
        let mut control = session.control.clone();
        control.structure = Structure::Ppf;
        let ppf = Damping::Ppf {
            freq_hz: 420.0,
            damping_ratio: 0.3,
            gain_v_per_um: 0.8,
        };
        control.damping_x = Some(ppf);
        control.damping_y = Some(ppf);
        let wiring = session.hardware.clone();
        let loops = 1000;
        let e = export(&control, &wiring, loops).unwrap();
        let plan = super::super::plan::plan(
            &control,
            Axis::X,
            &wiring,
            loops,
            &IirFormat::PYRPL,
            [wiring.amplifier_min_v, wiring.amplifier_max_v],
        )
        .unwrap();
        let iir = e.x.iir.as_ref().unwrap();
        assert!(iir.zeros.is_empty());
        assert_eq!(iir.loops, loops);
        // The s-plane poles (Hz) through PyRPL's own (bilinear) map at the module's
        // period land on the loader's rounded poles, within how far rounding moved them.
        let q = plan.iir.as_ref().unwrap();
        let dt = q.dt_s;
        for p in &iir.poles {
            let s = Complex::new(p[0], p[1]) * std::f64::consts::TAU;
            let z = (Complex::new(1.0, 0.0) + s * (dt / 2.0))
                / (Complex::new(1.0, 0.0) - s * (dt / 2.0));
            let (d, moved) = q
                .poles
                .iter()
                .map(|ps| {
                    let r = Complex::new(ps.quantised[0], ps.quantised[1]);
                    ((z - r).norm(), ps.moved)
                })
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .unwrap();
            assert!(
                d <= moved + 1e-12,
                "pole {p:?} → z {z}: {d} from the loader's, which rounding moved {moved}"
            );
        }
        // The DC gain is Γ in board units: the designed sections sum to it at DC.
        let dc: f64 = q.designed.iter().map(|s| s.response(0.0, dt).re).sum();
        assert!((dc / iir.gain - 1.0).abs() < 1e-9, "{dc} vs {}", iir.gain);
        assert!((iir.gain - 0.8 * board_units(&wiring)).abs() < 1e-9 * iir.gain.abs());
        // The PIDs: i in Hz is k_i / 2π, and pid.p's and pid.i's registers as PyRPL
        // computes them are the loader's.
        let i_hz = e.x.pids[0].i;
        let ki = control.design(Axis::X).gains.ki_v_per_um_s * board_units(&wiring);
        assert!((i_hz + ki / std::f64::consts::TAU).abs() < 1e-9 * ki);
        let register =
            |hz: f64| (hz * (1u64 << 32) as f64 * std::f64::consts::TAU * 8e-9).round() as i64;
        assert_eq!(
            Some(register(i_hz)),
            crate::stage::pyrpl::registers::i_register(-plan.ki_per_s)
        );
        assert_eq!(
            Some((e.x.pids[2].p * 4096.0).round() as i64),
            crate::stage::pyrpl::registers::p_register(-plan.kp)
        );
        // IRC has no board form, and says why.
        control.structure = Structure::Irc;
        assert!(export(&control, &wiring, loops).is_err());
    }
}
