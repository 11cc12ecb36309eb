//! The session's loop in PyRPL's own terms (`tune --export FILE.pyrpl.json`): for each
//! axis, the modules the board loader ([`super::plan`]) lays the loop out on, each with
//! the arguments PyRPL's Python API takes, so a user can set a board up by hand with
//! `iir.setup(zeros=…, poles=…, gain=…, loops=…)` and `pid.p`, `pid.i`.
//!
//! Conventions, as PyRPL defines them (its `iir` and `pid` hardware modules):
//!
//! - The IIR is PyRPL's `IirFilter` (`iir_theory.py`, PyRPL 0.9.9.1 as PyPI serves it):
//!   `H(s) = k · Π(s − 2π z) / Π(s − 2π p)` with zeros and poles in Hz on the s-plane and
//!   `k = gain · Π|2π p| / Π|2π z|`; it maps zeros and poles to the z-plane by the
//!   matched transform `e^{2π s T}` at `T = loops / 125 MHz`, expands
//!   `k · Π(x − z_d) / Π(x − p_d)` into `c + Σ r_i / (x − p_i)` (`residues`: c = k when
//!   there are as many zeros as poles, else 0) and builds the sections
//!   `c + Σ r_i / (1 − p_i z⁻¹)` (`rp2coefficients`). So what the board runs is
//!   `c + z · (H_zpk(z) − c)`: the strictly proper part one sample earlier than the
//!   zeros and poles say, and `gain` is PyRPL's normalisation, not the DC gain. The
//!   export starts from the loader's own discrete filter `d + S(z)` (its designed
//!   sections, in board units: a constant path d and one section S) and hands PyRPL
//!   `H_zpk = d + z⁻¹ S(z)`: its zeros and poles mapped back, `s = ln z / (2π T)`, with
//!   `gain` chosen so that `k` is d (the leading coefficient; S's own when d is 0). PyRPL
//!   then builds the loader's filter. `dc_gain` states the filter's DC gain for a reader.
//!   (Checked against PyRPL 0.9.9.1's `IirFilter` itself, run on an export: the same
//!   sections within the coefficients' rounding.)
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
    /// Zeros, Hz, s-plane, as (re, im) pairs.
    pub zeros: Vec<[f64; 2]>,
    /// Poles, Hz, s-plane, as (re, im) pairs: `complex(re, im)` in Python.
    pub poles: Vec<[f64; 2]>,
    /// PyRPL's `gain` argument: `k = gain · Π|2πp| / Π|2πz|` is the leading coefficient
    /// in z of the zeros and poles given (the module's doc says how PyRPL builds its
    /// sections from them).
    pub gain: f64,
    /// The filter's DC gain, counts per count (for the reader; PyRPL does not take it).
    pub dc_gain: f64,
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
        let iir = match (design.active_damping(), plan.iir.as_ref()) {
            (Some(Damping::Ppf { .. }), Some(q)) => {
                Some(pyrpl_iir(&q.designed, q.dt_s, sensor, plan.loops)?)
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
            "iir: PyRPL's IirFilter, H(s) = k·Π(s − 2πz)/Π(s − 2πp), zeros and poles in Hz on the s-plane, k = gain·Π|2πp|/Π|2πz|, mapped to z = exp(2πsT) at T = loops/125 MHz with k the leading coefficient in z, expanded by PyRPL into c + Σ r/(1 − p z⁻¹) (one sample ahead of its zeros and poles); the zeros and poles given are those of the loader's filter with that sample taken back, gain chosen so PyRPL builds the loader's filter; dc_gain is its DC gain",
            "pid: p dimensionless, i the integrator's unity-gain frequency in Hz (p + i/(j f))",
            "gains in board units: DAC counts per ADC count, from V/µm by the wiring (sensor µm/V over amplifier V/V)",
            "the loop u = kp(b·r − y) + ki∫(r − y) + Γ·F(y), negative feedback through the stage, broken at the plant input",
        ],
        module_rate_hz: CLOCK_HZ / f64::from(loops),
        x: axis(Axis::X)?,
        y: axis(Axis::Y)?,
    })
}

/// The real part given to a zero at the module's Nyquist frequency, Hz (see
/// [`pyrpl_iir`]).
const NYQUIST_ZERO_RE_HZ: f64 = -1e-6;

/// The loader's damping filter (parallel sections in board units at period `dt_s`) as
/// PyRPL's `IirFilter` arguments: its zeros and poles mapped back to the s-plane through
/// PyRPL's matched map, and the `gain` that makes PyRPL's leading coefficient the
/// loader's. One second-order section beside a constant path (what the loader makes of
/// PPF) is what this maps; its zeros must be a conjugate pair, positive reals, or the
/// double zero at z = −1 of a bilinear low-pass.
fn pyrpl_iir(
    sections: &[crate::stage::pyrpl::iir::BoardSection],
    dt_s: f64,
    input: &'static str,
    loops: u32,
) -> Result<PyrplIir, LoadError> {
    use nalgebra::Complex;
    let unsupported = |reason| LoadError::Unsupported {
        structure: "ppf",
        reason,
    };
    type Sections<'a> = Vec<&'a crate::stage::pyrpl::iir::BoardSection>;
    let (constant, dynamic): (Sections<'_>, Sections<'_>) = sections
        .iter()
        .partition(|s| s.a1 == 0.0 && s.a2 == 0.0 && s.b1 == 0.0);
    let [sec] = dynamic.as_slice() else {
        return Err(unsupported(
            "the export maps one second-order section (and a constant path) to PyRPL's zeros and poles",
        ));
    };
    let d: f64 = constant.iter().map(|s| s.b0).sum();
    // What PyRPL is handed: d + z⁻¹ (b0 + b1 z⁻¹)/(1 + a1 z⁻¹ + a2 z⁻²) (the module's
    // doc says why the shift), over one denominator in powers of z:
    // (n0 z² + n1 z + n2) / (z² + a1 z + a2).
    let (n0, n1, n2) = (d, d * sec.a1 + sec.b0, d * sec.a2 + sec.b1);
    // Its zeros, and its leading coefficient (PyRPL's k).
    let (zd, lead): (Vec<Complex<f64>>, f64) = if n0 != 0.0 {
        let disc = Complex::new(n1 * n1 - 4.0 * n0 * n2, 0.0).sqrt();
        (
            vec![(-n1 + disc) / (2.0 * n0), (-n1 - disc) / (2.0 * n0)],
            n0,
        )
    } else if n1 != 0.0 {
        (vec![Complex::new(-n2 / n1, 0.0)], n1)
    } else {
        (Vec::new(), n2)
    };
    let tau = std::f64::consts::TAU;
    let back = |z: Complex<f64>| z.ln() / (tau * dt_s);
    let poles: Vec<Complex<f64>> = sec.poles().iter().map(|&p| back(p)).collect();
    let nyquist_hz = 0.5 / dt_s;
    let zeros: Vec<Complex<f64>> = if zd.len() == 2 && zd.iter().all(|z| (z + 1.0).norm() < 1e-6) {
        // The bilinear double zero at z = −1: a conjugate pair at the Nyquist frequency,
        // which PyRPL's map sends to −1 both. Its real part is a hair below 0, since
        // PyRPL's `iir.zeros` rewrites a real part of exactly 0 to −1 Hz (which would move
        // the zeros to −0.99995); at −10⁻⁶ Hz they sit 5·10⁻¹¹ inside −1.
        vec![
            Complex::new(NYQUIST_ZERO_RE_HZ, nyquist_hz),
            Complex::new(NYQUIST_ZERO_RE_HZ, -nyquist_hz),
        ]
    } else if zd.iter().all(|z| z.im.abs() > 1e-12 || z.re > 0.0) {
        zd.iter().map(|&z| back(z)).collect()
    } else {
        return Err(unsupported(
            "the filter's zeros include a negative real one, which PyRPL's matched map cannot place",
        ));
    };
    let norm = |v: &[Complex<f64>]| v.iter().map(|c| (c * tau).norm()).product::<f64>();
    let gain = lead * norm(&zeros) / norm(&poles);
    let dc_gain = (n0 + n1 + n2) / (1.0 + sec.a1 + sec.a2);
    let pairs = |v: &[Complex<f64>]| v.iter().map(|c| [c.re, c.im]).collect();
    Ok(PyrplIir {
        input,
        zeros: pairs(&zeros),
        poles: pairs(&poles),
        gain,
        dc_gain,
        loops,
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
    fn the_pyrpl_export_is_the_loaders_filter_through_pyrpls_own_map() {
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
        assert_eq!(iir.loops, loops);
        // Through PyRPL's own steps (IirFilter.coefficients): z = exp(2π s T), k =
        // gain·Π|2πp|/Π|2πz|, the expansion k·Π(x − z_d)/Π(x − p_d) = c + Σ r_i/(x − p_i)
        // (`residues`: c = k with as many zeros as poles), and the sections
        // c + Σ r_i/(1 − p_i z⁻¹) (`rp2coefficients`). The result is the loader's filter,
        // with its designed poles.
        let q = plan.iir.as_ref().unwrap();
        let dt = q.dt_s;
        let tau = std::f64::consts::TAU;
        let to_z = |p: &[f64; 2]| (Complex::new(p[0], p[1]) * (tau * dt)).exp();
        let zd: Vec<Complex<f64>> = iir.zeros.iter().map(to_z).collect();
        let pd: Vec<Complex<f64>> = iir.poles.iter().map(to_z).collect();
        assert_eq!((zd.len(), pd.len()), (2, 2));
        for p in &pd {
            let nearest = |v: &[f64; 2]| (p - Complex::new(v[0], v[1])).norm();
            let (designed, rounded, moved) = q
                .poles
                .iter()
                .map(|ps| (nearest(&ps.designed), nearest(&ps.quantised), ps.moved))
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .unwrap();
            assert!(
                designed < 1e-12,
                "pole {p}: {designed} from the loader's design"
            );
            assert!(
                rounded <= moved + 1e-12,
                "{rounded} from the rounded pole, moved {moved}"
            );
        }
        let norm = |v: &[[f64; 2]]| {
            v.iter()
                .map(|c| (Complex::new(c[0], c[1]) * tau).norm())
                .product::<f64>()
        };
        let k = iir.gain * norm(&iir.poles) / norm(&iir.zeros);
        let residue = |i: usize| {
            let mut r = Complex::new(k, 0.0);
            for (j, p) in pd.iter().enumerate() {
                r *= pd[i] - zd[j];
                if j != i {
                    r /= pd[i] - p;
                }
            }
            r
        };
        let c = if zd.len() == pd.len() { k } else { 0.0 };
        for f in [0.0, 10.0, 420.0, 5_000.0, 40_000.0, 60_000.0] {
            let zinv = Complex::from_polar(1.0, -tau * f * dt);
            let pyrpl: Complex<f64> = (0..pd.len())
                .map(|i| residue(i) / (1.0 - pd[i] * zinv))
                .sum::<Complex<f64>>()
                + c;
            let loader: Complex<f64> = q.designed.iter().map(|s| s.response(f, dt)).sum();
            assert!(
                (pyrpl - loader).norm() < 1e-9 * loader.norm().max(1e-3 * iir.dc_gain.abs()),
                "at {f} Hz: PyRPL's {pyrpl} against the loader's {loader}"
            );
        }
        // The DC gain is Γ in board units.
        let dc: f64 = q.designed.iter().map(|s| s.response(0.0, dt).re).sum();
        assert!(
            (dc / iir.dc_gain - 1.0).abs() < 1e-9,
            "{dc} vs {}",
            iir.dc_gain
        );
        assert!((iir.dc_gain - 0.8 * board_units(&wiring)).abs() < 1e-9 * iir.dc_gain.abs());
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
