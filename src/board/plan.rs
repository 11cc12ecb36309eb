//! The session's designed loop for one axis as a PyRPL board's modules hold it: the
//! gains scaled from V per µm to DAC counts per ADC count by the wiring, the PPF filter as
//! the IIR's rounded parallel sections, the register writes that lay the loop out on the
//! axis's DAC ([`crate::stage::pyrpl::loader`] documents the layout and sends them), and
//! the loop broken at the plant input predicted on the measured plant. Lives above the
//! stage: it reads the controller's design.

use crate::control::ControlConfig;
use crate::control::feedback::{Damping, Structure};
use crate::stage::Axis;
use crate::stage::pyrpl::iir::{self, BoardSection, IirFormat};
use crate::stage::pyrpl::loader::{BoardLoop, LoadError, Write, board_units, channels};
use crate::stage::pyrpl::registers::{
    self, dsp, dsp_base, i_register, p_register, pid, slot, to_word, volts_to_counts,
};
use crate::stage::redpitaya::RedPitayaConfig;

/// The designed damping block of one axis as the board's parallel sections at
/// `loops`: the design re-discretised at the module's rate (its continuous parameters
/// are what was designed), then split into first-order numerators.
pub fn damping_sections(
    design: &crate::control::feedback::AxisDesign,
    loops: u32,
) -> Result<(Vec<BoardSection>, f64), iir::IirError> {
    let dt_s = iir::module_period_s(loops)?;
    let export = crate::control::export::export_axis("x", design, dt_s);
    let mut sections = Vec::new();
    for s in &export.damping.sections {
        sections.extend(iir::parallel_of(s)?);
    }
    Ok((sections, dt_s))
}

/// The loop of `axis` from the session's `control` design, scaled by `wiring`, with
/// the IIR at `loops` in `format`, and the output limited to `limits_v` at the
/// amplifier. Checks everything that can be checked before sending.
pub fn plan(
    control: &ControlConfig,
    axis: Axis,
    wiring: &RedPitayaConfig,
    loops: u32,
    format: &IirFormat,
    limits_v: [f64; 2],
) -> Result<BoardLoop, LoadError> {
    let design = control.design(axis);
    let name = design.structure.name();
    match design.structure {
        Structure::Irc => {
            return Err(LoadError::Unsupported {
                structure: name,
                reason: "its integrator acts on w + y, and the modules cannot sum two signals ahead of the IIR",
            });
        }
        Structure::PidNotch => {
            return Err(LoadError::Unsupported {
                structure: name,
                reason: "notches would have to follow the PID in series; the board only sums modules",
            });
        }
        Structure::Pid | Structure::Ppf => {}
    }
    let g = design.gains;
    if g.kd_v_s_per_um != 0.0 {
        return Err(LoadError::Unsupported {
            structure: name,
            reason: "PyRPL's bitstream builds its PID without the derivative path",
        });
    }
    for v in limits_v {
        if !(v >= wiring.amplifier_min_v && v <= wiring.amplifier_max_v) {
            return Err(LoadError::Limit {
                value_v: v,
                lo_v: wiring.amplifier_min_v,
                hi_v: wiring.amplifier_max_v,
            });
        }
    }
    let scale = board_units(wiring);
    let kp = g.kp_v_per_um * scale;
    let ki_per_s = g.ki_v_per_um_s * scale;
    let b = g.setpoint_weight;
    let gain = |what: &'static str, value: f64, reg: Option<i64>| {
        reg.ok_or(LoadError::GainRange { what, value })
    };
    let p_ref = gain("kp·b", kp * b, p_register(kp * b))?;
    let p_y = gain("kp", kp, p_register(-kp))?;
    let i_err = gain("ki", ki_per_s, i_register(-ki_per_s))?;
    let counts = |v: f64| volts_to_counts(wiring.dac_v(v));
    let limits_counts = [counts(limits_v[0]), counts(limits_v[1])];
    let (dac, adc) = channels(wiring, axis);

    let (iir, damping_gain) = match design.active_damping() {
        Some(Damping::Ppf { gain_v_per_um, .. }) => {
            let gamma = gain_v_per_um * scale;
            let (sections, dt_s) = damping_sections(&design, loops)?;
            let scaled: Vec<BoardSection> = sections
                .iter()
                .map(|s| BoardSection {
                    b0: s.b0 * gamma,
                    b1: s.b1 * gamma,
                    ..*s
                })
                .collect();
            let mut freqs = vec![10.0, 100.0, 1000.0];
            if let Some(Damping::Ppf { freq_hz, .. }) = design.damping {
                freqs.push(freq_hz);
            }
            (Some(iir::quantise(&scaled, format, dt_s, &freqs)?), gamma)
        }
        _ => (None, 0.0),
    };

    let mut writes = Vec::new();
    let mut w = |address: u32, value: u32, what: String, verify: bool| {
        writes.push(Write {
            address,
            value,
            what,
            verify,
        });
    };
    let sig = registers::SIGNAL_BITS;
    let full = [-(1i64 << (sig - 1)), (1i64 << (sig - 1)) - 1];
    for (k, (input, p, i, lim, diff, what)) in [
        (adc, 0, i_err, limits_counts, true, "integral of y − r"),
        (slot::ASG0, p_ref, 0, full, false, "kp·b·r"),
        (adc, p_y, 0, full, false, "−kp·y"),
    ]
    .into_iter()
    .enumerate()
    {
        let base = dsp_base(k as u32);
        let m = format!("pid{k} ({what})");
        w(base + dsp::INPUT, input, format!("{m}: input"), true);
        w(base + pid::SETPOINT, 0, format!("{m}: setpoint"), true);
        w(
            base + pid::P,
            to_word(p, pid::GAINBITS),
            format!("{m}: p"),
            true,
        );
        w(
            base + pid::I,
            to_word(i, pid::GAINBITS),
            format!("{m}: i"),
            true,
        );
        w(
            base + pid::INPUT_FILTER,
            0,
            format!("{m}: input filter off"),
            true,
        );
        w(
            base + pid::MIN_VOLTAGE,
            to_word(lim[0], sig),
            format!("{m}: lower limit"),
            true,
        );
        w(
            base + pid::MAX_VOLTAGE,
            to_word(lim[1], sig),
            format!("{m}: upper limit"),
            true,
        );
        let mode = if diff { 0b1000 } else { 0 };
        w(base + pid::PAUSE_GAINS, mode, format!("{m}: mode"), true);
        w(
            base + pid::IVAL,
            0,
            format!("{m}: integrator emptied"),
            false,
        );
    }
    let base = dsp_base(slot::IIR);
    if let Some(q) = &iir {
        w(base + dsp::INPUT, adc, "iir: input".into(), true);
        w(base + iir_reg::LOOPS, loops, "iir: loops".into(), true);
        for (k, word) in q.words().into_iter().enumerate() {
            let (section, coefficient) = (k / 8, ["b0", "b1", "−a1", "−a2"][(k % 8) / 2]);
            let half = if k % 2 == 0 { "low" } else { "high" };
            w(
                base + iir_reg::COEFFICIENTS + 4 * k as u32,
                word,
                format!("iir: section {section} {coefficient} ({half} word)"),
                true,
            );
        }
        w(
            base + iir_reg::CONTROL,
            iir_reg::ON | iir_reg::COPY,
            "iir: on".into(),
            true,
        );
    }
    // The outputs last: nothing reaches a DAC until every gain is in place.
    let mut outputs: Vec<Write> = (0..3u32)
        .map(|k| Write {
            address: dsp_base(k) + dsp::OUTPUT_DIRECT,
            value: dac,
            what: format!("pid{k}: output"),
            verify: true,
        })
        .collect();
    if iir.is_some() {
        outputs.push(Write {
            address: base + dsp::OUTPUT_DIRECT,
            value: dac,
            what: "iir: output".into(),
            verify: true,
        });
    }
    Ok(BoardLoop {
        axis: if axis == Axis::X { "x" } else { "y" },
        kp,
        ki_per_s,
        setpoint_weight: b,
        damping_gain,
        iir,
        loops,
        limits_counts,
        writes,
        outputs,
    })
}

use registers::iir as iir_reg;

/// The loop's margins predicted on a measured plant, with the IIR as designed and as the
/// board holds it after rounding.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct BoardMargins {
    /// With the designed sections.
    pub designed: crate::control::tuning::LoopMargins,
    /// With the rounded sections.
    pub quantised: crate::control::tuning::LoopMargins,
}

/// The loop broken at the plant input, `L = K_y · G_zoh` at the IIR's rate, on the
/// session's measured `plant` (µm/V): `K_y = kp + ki T/(1 − z⁻¹) − Γ F(z)` in board
/// units, scaled back to V/µm by the wiring, with `F` designed and rounded.
pub fn predicted_margins(
    plan: &BoardLoop,
    wiring: &RedPitayaConfig,
    plant: &crate::plant::AxisPlant,
) -> BoardMargins {
    use crate::control::tuning::{figures_of_loop, sampled_plant};
    use nalgebra::Complex;
    let dt = f64::from(plan.loops) / iir::CLOCK_HZ;
    let scale = board_units(wiring);
    let f_max = 0.45 / dt;
    let mut grid: Vec<f64> = (0..600)
        .map(|i| 1e-2 * (f_max / 1e-2).powf(f64::from(i) / 599.0))
        .collect();
    for m in &plant.modes {
        grid.extend((0..200).map(|i| m.freq_hz * (0.8 + 0.4 * f64::from(i) / 199.0)));
    }
    grid.retain(|f| *f > 0.0 && *f < f_max);
    grid.sort_by(f64::total_cmp);
    let loop_with = |sections: &[BoardSection]| {
        let points: Vec<(f64, Complex<f64>)> = grid
            .iter()
            .map(|&f| {
                let zinv = Complex::from_polar(1.0, -std::f64::consts::TAU * f * dt);
                let pi = plan.kp + plan.ki_per_s * dt / (Complex::new(1.0, 0.0) - zinv);
                let k_y = (pi - iir::sum_response(sections, f, dt)) / scale;
                let (re, im) = sampled_plant(plant, f, dt);
                (f, k_y * Complex::new(re, im))
            })
            .collect();
        figures_of_loop(&points)
    };
    let (designed, quantised) = match &plan.iir {
        Some(q) => (loop_with(&q.designed), loop_with(&q.quantised)),
        None => (loop_with(&[]), loop_with(&[])),
    };
    BoardMargins {
        designed,
        quantised,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::PidGains;
    use crate::stage::SimStageConfig;
    use crate::stage::pyrpl::iir::IirError;
    use crate::stage::pyrpl::loader::{hold_reference, load};
    use crate::stage::pyrpl::monitor::{MonitorError, RegisterBus};
    use crate::stage::pyrpl::rig::BoardRig;

    /// The PPF loop `tune --controller ppf` designs for the default stage (its X axis).
    fn ppf() -> ControlConfig {
        ControlConfig {
            structure: Structure::Ppf,
            gains_x: PidGains {
                kp_v_per_um: 0.63,
                ki_v_per_um_s: 1268.0,
                kd_v_s_per_um: 0.0,
                tf_s: 2e-4,
                setpoint_weight: 0.41,
            },
            damping_x: Some(Damping::Ppf {
                freq_hz: 528.0,
                damping_ratio: 0.55,
                gain_v_per_um: 2.04,
            }),
            ..ControlConfig::default()
        }
    }

    /// A board that answers one address with a bit flipped, as a board with another
    /// bitstream (or a bad link) might.
    struct Flipping<'a> {
        board: &'a mut crate::stage::pyrpl::board::Board,
        address: u32,
    }

    impl RegisterBus for Flipping<'_> {
        fn read(&mut self, address: u32) -> Result<u32, MonitorError> {
            let v = self.board.read(address)?;
            Ok(if address == self.address { v ^ 1 } else { v })
        }
        fn write(&mut self, address: u32, value: u32) -> Result<(), MonitorError> {
            self.board.write(address, value)
        }
    }

    /// Runs `rig` for `steps` and returns the peak-to-peak of X over the last `tail`.
    fn ripple(rig: &mut BoardRig, steps: u64, tail: u64) -> f64 {
        rig.run(steps - tail).unwrap();
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for _ in 0..tail {
            rig.run(1).unwrap();
            let x = rig.measured_um()[0];
            lo = lo.min(x);
            hi = hi.max(x);
        }
        hi - lo
    }

    #[test]
    fn the_ppf_loop_goes_onto_the_board_reads_back_and_holds_the_stage() {
        let wiring = RedPitayaConfig::default();
        let format = IirFormat::PYRPL;
        let plan = plan(&ppf(), Axis::X, &wiring, 1000, &format, [0.0, 150.0]).unwrap();
        // 0.63 V/µm × 60 µm/V ÷ 150 V/V = 0.252 counts per count.
        assert!((plan.kp - 0.252).abs() < 1e-12, "{}", plan.kp);
        let q = plan.iir.as_ref().unwrap();
        assert!(q.worst_gain_change_db < 0.01, "{}", q.worst_gain_change_db);

        let mut rig = BoardRig::new(SimStageConfig::default(), wiring.clone(), 1000).unwrap();
        load(&mut rig.board, &plan, &format).unwrap();
        let target_um = 25.0;
        hold_reference(&mut rig.board, volts_to_counts(wiring.sensor_v(target_um))).unwrap();
        // 0.2 s to settle, then the last 20 ms: held at 25 µm to within the sensor's
        // noise and the ADC's 7 nm counts.
        let ripple_um = ripple(&mut rig, 25_000, 2_500);
        let x = rig.measured_um()[0];
        assert!((x - target_um).abs() < 0.1, "x at {x} µm");
        assert!(ripple_um < 0.2, "ripple {ripple_um} µm");

        // The same register read back wrong: refused, named, and the board disarmed.
        let address = plan.writes[2].address;
        let mut flipping = Flipping {
            board: &mut rig.board,
            address,
        };
        match load(&mut flipping, &plan, &format) {
            Err(LoadError::Mismatch {
                address: a, what, ..
            }) => {
                assert_eq!(a, address);
                assert!(what.contains("pid0") && what.contains(": p"), "{what}");
            }
            other => panic!("not refused: {other:?}"),
        }
        rig.run(12_500).unwrap();
        assert_eq!(rig.applied_voltage_v(), [0.0, 0.0]);
        // The driver works again after: a clean load holds the stage again.
        load(&mut rig.board, &plan, &format).unwrap();
        hold_reference(&mut rig.board, volts_to_counts(wiring.sensor_v(target_um))).unwrap();
        ripple(&mut rig, 25_000, 2_500);
        assert!((rig.measured_um()[0] - target_um).abs() < 0.1);
    }

    /// The largest excursion of X from `to_um` between 5 and 50 ms after the reference
    /// steps there from `from_um`, µm: how much the step rings.
    fn ringing_after_step(control: &ControlConfig, from_um: f64, to_um: f64) -> f64 {
        let wiring = RedPitayaConfig::default();
        let format = IirFormat::PYRPL;
        let plan = plan(control, Axis::X, &wiring, 1000, &format, [0.0, 150.0]).unwrap();
        let mut rig = BoardRig::new(SimStageConfig::default(), wiring.clone(), 1000).unwrap();
        load(&mut rig.board, &plan, &format).unwrap();
        let counts = |x: f64| volts_to_counts(wiring.sensor_v(x));
        hold_reference(&mut rig.board, counts(from_um)).unwrap();
        rig.run(40_000).unwrap();
        hold_reference(&mut rig.board, counts(to_um)).unwrap();
        rig.run(625).unwrap();
        let mut worst = 0.0f64;
        for _ in 0..5625 {
            rig.run(1).unwrap();
            worst = worst.max((rig.measured_um()[0] - to_um).abs());
        }
        worst
    }

    /// The PI gains the PPF design was tuned with are unstable on their own (a 420 Hz
    /// mode with ζ ≈ 0.01 allows an integral crossover of a few Hz): without the IIR a
    /// 2 µm step rings up to the rails; with the board's IIR it has settled to within
    /// 0.1 µm 5 ms after the step (measured: 0.044 µm against 145 µm).
    #[test]
    fn the_boards_ppf_loop_damps_what_the_pi_alone_leaves_ringing() {
        let damped = ringing_after_step(&ppf(), 20.0, 22.0);
        let undamped = ringing_after_step(
            &ControlConfig {
                structure: Structure::Pid,
                ..ppf()
            },
            20.0,
            22.0,
        );
        assert!(damped < 0.1, "{damped} µm");
        assert!(undamped > 10.0, "{undamped} µm");
    }

    /// The margins on the default session's measured plant hardly move with rounding
    /// (predicted: gain margin 6.21 dB, phase margin 58.1° at the plant input, against
    /// 5.9 dB and 58.1° measured on the emulated board).
    #[test]
    fn the_margins_after_rounding_are_the_designed_ones() {
        let wiring = RedPitayaConfig::default();
        let session = crate::session::Session::paper_platform().unwrap();
        let plant = &session.plant.as_ref().unwrap().x;
        let plan = plan(
            &ppf(),
            Axis::X,
            &wiring,
            1000,
            &IirFormat::PYRPL,
            [0.0, 150.0],
        )
        .unwrap();
        let m = predicted_margins(&plan, &wiring, plant);
        let (d, q) = (m.designed, m.quantised);
        assert!((d.gain_margin_db - 6.21).abs() < 0.05, "{m:?}");
        assert!((d.phase_margin_deg - 58.1).abs() < 0.5, "{m:?}");
        assert!((d.gain_margin_db - q.gain_margin_db).abs() < 0.01, "{m:?}");
        assert!(
            (d.phase_margin_deg - q.phase_margin_deg).abs() < 0.05,
            "{m:?}"
        );
    }

    #[test]
    fn loops_the_board_cannot_run_are_refused_before_anything_is_sent() {
        let wiring = RedPitayaConfig::default();
        let format = IirFormat::PYRPL;
        let irc = ControlConfig {
            structure: Structure::Irc,
            damping_x: Some(Damping::Irc {
                gain_per_s: 3000.0,
                feedthrough_um_per_v: 0.5,
            }),
            ..ppf()
        };
        let err = plan(&irc, Axis::X, &wiring, 1000, &format, [0.0, 150.0]).unwrap_err();
        assert!(err.to_string().contains("w + y"), "{err}");
        let err = plan(&ppf(), Axis::X, &wiring, 1000, &format, [0.0, 200.0]).unwrap_err();
        assert!(
            matches!(err, LoadError::Limit { value_v: 200.0, .. }),
            "{err}"
        );
        // A PPF filter so lightly damped at the fastest module rate that rounding puts
        // its poles on the unit circle.
        let mut fragile = ppf();
        fragile.damping_x = Some(Damping::Ppf {
            freq_hz: 400.0,
            damping_ratio: 2e-6,
            gain_v_per_um: 2.0,
        });
        let err = plan(&fragile, Axis::X, &wiring, 5, &format, [0.0, 150.0]).unwrap_err();
        assert!(
            matches!(err, LoadError::Iir(IirError::Unstable { .. })),
            "{err}"
        );
        // A board reporting other fixed point is refused before any loop register.
        let plan = plan(&ppf(), Axis::X, &wiring, 1000, &format, [0.0, 150.0]).unwrap();
        let mut board = crate::stage::pyrpl::board::Board::new(IirFormat {
            shift: 30,
            ..format
        });
        let err = load(&mut board, &plan, &format).unwrap_err();
        assert!(
            matches!(
                err,
                LoadError::Bitstream {
                    what: "IIRSHIFT",
                    found: 30,
                    expected: 29
                }
            ),
            "{err}"
        );
    }
}
