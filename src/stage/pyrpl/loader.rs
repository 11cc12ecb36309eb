//! Puts a planned loop ([`BoardLoop`], planned from the session's design by
//! `crate::board::plan`, a layer above the stage) onto a PyRPL board and checks that the
//! board holds what was sent.
//!
//! The host's loop is `u = kp (b r − y) + ki ∫(r − y) + Γ F(y)` (PI tracking with
//! setpoint weight b, PPF damping; the controller's feedback). PyRPL's modules
//! compute `input − setpoint` and sum whatever is routed to a DAC, so the loop is laid
//! out on the axis's DAC as:
//!
//! | module | input | does |
//! |---|---|---|
//! | pid0, differential with pid1 | the sensor | `−ki ∫(y − r)`, limited to the amplifier's range |
//! | pid1 | asg0 (the reference) | `kp b · r` |
//! | pid2 | the sensor | `−kp · y` |
//! | iir | the sensor | `Γ F(y)`: the PPF filter's sections with Γ in their numerators |
//!
//! every gain scaled from V per µm to DAC counts per ADC count by the wiring. That takes
//! all three PIDs and the one IIR of PyRPL's bitstream: a board runs one axis's loop.
//!
//! Refused before anything is sent: IRC (its integrator acts on `w + y`, a sum the
//! modules cannot form ahead of the IIR), a derivative gain or notches (not in PyRPL's
//! PID), a gain that does not fit the 24-bit registers, a limit outside the amplifier's
//! range, and an IIR whose rounded poles are not inside the unit circle
//! ([`super::iir::quantise`]). Sending starts by disarming the board; every register
//! written is then read back, and a mismatch disarms the board and names the register.

use super::iir::{IirError, IirFormat, Quantised};
use super::monitor::{MonitorError, RegisterBus};
use super::registers::{self, asg, dsp, dsp_base, pid, slot, to_word};
use crate::stage::Axis;
use crate::stage::redpitaya::RedPitayaConfig;
use registers::iir as iir_reg;

/// Why a loop cannot go onto the board, or did not arrive as sent.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LoadError {
    /// The structure has no board-side form.
    #[error("the {structure} structure cannot run on PyRPL's modules: {reason}")]
    Unsupported {
        /// The structure.
        structure: &'static str,
        /// Why.
        reason: &'static str,
    },
    /// A gain outside its register.
    #[error("{what} = {value} does not fit the board's 24-bit gain register")]
    GainRange {
        /// Which gain.
        what: &'static str,
        /// Its board value.
        value: f64,
    },
    /// A limit outside the amplifier's range.
    #[error("the output limit {value_v} V lies outside the amplifier's {lo_v} … {hi_v} V")]
    Limit {
        /// The limit.
        value_v: f64,
        /// The amplifier's range.
        lo_v: f64,
        /// The amplifier's range.
        hi_v: f64,
    },
    /// The IIR's sections.
    #[error("the damping loop on the board's IIR: {0}")]
    Iir(#[from] IirError),
    /// The board reports other fixed-point constants than the loop was planned for.
    #[error(
        "the board's {what} is {found}; the loop was planned for {expected} (another bitstream?)"
    )]
    Bitstream {
        /// Which constant.
        what: &'static str,
        /// What the board reports.
        found: u32,
        /// What was planned.
        expected: u32,
    },
    /// A register read back other than it was written.
    #[error(
        "register {address:#010x} ({what}) reads back {read:#x} after {wrote:#x} was written; the board is disarmed"
    )]
    Mismatch {
        /// Its address.
        address: u32,
        /// What it is.
        what: String,
        /// What was written.
        wrote: u32,
        /// What came back.
        read: u32,
    },
    /// The link.
    #[error("the board's link: {0}")]
    Link(String),
}

impl From<MonitorError> for LoadError {
    fn from(e: MonitorError) -> Self {
        LoadError::Link(e.to_string())
    }
}

/// One register write of a plan.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Write {
    /// Byte address.
    pub address: u32,
    /// The word.
    pub value: u32,
    /// What it sets.
    pub what: String,
    /// Whether the board reads it back as written (the integrator's register reads the
    /// integrator, not what was written).
    pub verify: bool,
}

/// One axis's loop as the board will hold it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BoardLoop {
    /// The axis.
    pub axis: &'static str,
    /// The designed gains in board units (DAC counts per ADC count; per second for the
    /// integral).
    pub kp: f64,
    /// Integral gain, counts per count per second.
    pub ki_per_s: f64,
    /// Setpoint weight.
    pub setpoint_weight: f64,
    /// The PPF gain Γ, counts per count (0 without damping).
    pub damping_gain: f64,
    /// The IIR's sections, designed and rounded (None without damping).
    pub iir: Option<Quantised>,
    /// The IIR's decimation.
    pub loops: u32,
    /// The output limits, DAC counts.
    pub limits_counts: [i64; 2],
    /// The writes that configure the modules, in order.
    pub writes: Vec<Write>,
    /// The writes that route the modules to the axis's DAC, sent once the rest reads
    /// back as written.
    pub outputs: Vec<Write>,
}

impl BoardLoop {
    /// The axis the loop runs.
    pub fn axis(&self) -> Axis {
        if self.axis == "y" { Axis::Y } else { Axis::X }
    }
}

/// A controller gain's factor from V at the amplifier per µm at the sensor to DAC
/// counts per ADC count, by `wiring`.
pub fn board_units(wiring: &RedPitayaConfig) -> f64 {
    wiring.sensor_um_per_v / wiring.amplifier_gain_v_per_v
}

/// The direct-output code of `axis`'s DAC and the slot of its ADC in `wiring`.
pub fn channels(wiring: &RedPitayaConfig, axis: Axis) -> (u32, u32) {
    let (out, input) = match axis {
        Axis::X => (wiring.out_x, wiring.in_x),
        Axis::Y => (wiring.out_y, wiring.in_y),
    };
    let dac = if out == 2 {
        dsp::OUTPUT_OUT2
    } else {
        dsp::OUTPUT_OUT1
    };
    let adc = if input == 2 { slot::IN2 } else { slot::IN1 };
    (dac, adc)
}

/// Every gain to zero, the integrators emptied, the IIR off and every module off the
/// DACs: a board whose outputs then read 0 V.
pub fn disarm(bus: &mut impl RegisterBus) -> Result<(), MonitorError> {
    for k in 0..3u32 {
        let base = dsp_base(k);
        bus.write(base + dsp::OUTPUT_DIRECT, dsp::OUTPUT_OFF)?;
        bus.write(base + pid::P, 0)?;
        bus.write(base + pid::I, 0)?;
        bus.write(base + pid::IVAL, 0)?;
    }
    let base = dsp_base(slot::IIR);
    bus.write(base + dsp::OUTPUT_DIRECT, dsp::OUTPUT_OFF)?;
    bus.write(base + iir_reg::CONTROL, iir_reg::COPY)?;
    for k in [slot::ASG0, slot::ASG1] {
        bus.write(dsp_base(k) + dsp::OUTPUT_DIRECT, dsp::OUTPUT_OFF)?;
    }
    bus.write(asg::BASE + asg::CONFIG, asg::ZERO | (asg::ZERO << 16))
}

/// The fixed-point constants the board must report for a plan made with `format`.
fn check_bitstream(bus: &mut impl RegisterBus, format: &IirFormat) -> Result<(), LoadError> {
    let pid0 = dsp_base(slot::PID0);
    let iir0 = dsp_base(slot::IIR);
    for (address, what, expected) in [
        (pid0 + pid::PSR_REG, "PID PSR", pid::PSR),
        (pid0 + pid::ISR_REG, "PID ISR", pid::ISR),
        (pid0 + pid::GAINBITS_REG, "PID GAINBITS", pid::GAINBITS),
        (iir0 + iir_reg::BITS_REG, "IIRBITS", format.bits),
        (iir0 + iir_reg::SHIFT_REG, "IIRSHIFT", format.shift),
        (
            iir0 + iir_reg::STAGES_REG,
            "IIRSTAGES",
            format.stages as u32,
        ),
    ] {
        let found = bus.read(address)?;
        if found != expected {
            return Err(LoadError::Bitstream {
                what,
                found,
                expected,
            });
        }
    }
    Ok(())
}

/// The reference generator asg0 held at `reference_counts` (a DC level: the table at
/// zero, amplitude 0, the offset the reference), routed to no DAC.
pub fn hold_reference(
    bus: &mut impl RegisterBus,
    reference_counts: i64,
) -> Result<(), MonitorError> {
    let offset = to_word(reference_counts, registers::SIGNAL_BITS);
    bus.write(asg::BASE + asg::SCALE, offset << 16)?;
    let config = bus.read(asg::BASE + asg::CONFIG)?;
    // Channel A: trigger immediately, running, not at zero.
    bus.write(asg::BASE + asg::CONFIG, (config & 0xFFFF_0000) | 1)
}

/// Writes `writes`, then reads back every one that reads as written.
fn send_and_verify(bus: &mut impl RegisterBus, writes: &[Write]) -> Result<(), LoadError> {
    for w in writes {
        bus.write(w.address, w.value)?;
    }
    for w in writes.iter().filter(|w| w.verify) {
        let read = bus.read(w.address)?;
        if read != w.value {
            return Err(LoadError::Mismatch {
                address: w.address,
                what: w.what.clone(),
                wrote: w.value,
                read,
            });
        }
    }
    Ok(())
}

/// Sends `plan` to the board: disarms it, checks its fixed-point constants, writes
/// every register, reads each back, and leaves the loop running. On any failure the
/// board is disarmed (as far as the link allows) and the error returned.
pub fn load(
    bus: &mut impl RegisterBus,
    plan: &BoardLoop,
    format: &IirFormat,
) -> Result<(), LoadError> {
    let result = (|| {
        disarm(bus)?;
        check_bitstream(bus, format)?;
        send_and_verify(bus, &plan.writes)?;
        send_and_verify(bus, &plan.outputs)
    })();
    match result {
        Err(e) => Err(match disarm(bus) {
            Ok(()) => e,
            Err(d) => LoadError::Link(format!(
                "{e}; disarming the board after it failed too ({d}): its outputs may still be driven"
            )),
        }),
        ok => ok,
    }
}
