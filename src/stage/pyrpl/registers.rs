//! Where PyRPL's modules sit in the FPGA's address space and how their registers scale.
//!
//! Facts from PyRPL's `hardware_modules/dsp.py`, `pid.py` and `iir/iir.py` and its
//! `red_pitaya_pid_block.v` and `red_pitaya_iir_block.v` (written from them in our own
//! code). They are those of PyRPL's published bitstream; a board with another bitstream
//! may differ, so the loader reads back the constants each module reports (PSR, ISR,
//! GAINBITS; IIRBITS, IIRSHIFT, IIRSTAGES) and refuses a board whose values are not
//! these.
//!
//! Every DSP module sits at `0x4030_0000 + slot · 0x1_0000` and shares the first
//! registers: its input select (0x0, a slot number), its direct output (0x4: off, out1,
//! out2 or both; everything routed to one DAC is summed and saturated) and its
//! saturation flags (0x8). Signals are 14-bit two's complement, 8192 counts to 1 V at
//! the fast ADCs and DACs (±1 V full scale).

/// The first DSP module's address.
pub const DSP_BASE: u32 = 0x4030_0000;

/// Address step from one DSP slot to the next.
pub const DSP_STRIDE: u32 = 0x1_0000;

/// PyRPL's DSP slots (the `input` register's values; `dsp.py`'s `DSP_INPUTS`).
pub mod slot {
    /// The first PID module.
    pub const PID0: u32 = 0;
    /// The second PID module.
    pub const PID1: u32 = 1;
    /// The third PID module.
    pub const PID2: u32 = 2;
    /// The IIR module.
    pub const IIR: u32 = 4;
    /// The first arbitrary-signal generator's output.
    pub const ASG0: u32 = 8;
    /// The second arbitrary-signal generator's output.
    pub const ASG1: u32 = 9;
    /// Fast analog input 1.
    pub const IN1: u32 = 10;
    /// Fast analog input 2.
    pub const IN2: u32 = 11;
    /// Fast analog output 1 (what is sent to it).
    pub const OUT1: u32 = 12;
    /// Fast analog output 2.
    pub const OUT2: u32 = 13;
    /// No signal (reads 0).
    pub const OFF: u32 = 15;
    /// Slots there are.
    pub const COUNT: usize = 16;
}

/// The base address of a DSP slot.
pub const fn dsp_base(slot: u32) -> u32 {
    DSP_BASE + slot * DSP_STRIDE
}

/// Registers every DSP module has, as offsets from its base.
pub mod dsp {
    /// The input select: a slot number.
    pub const INPUT: u32 = 0x0;
    /// The direct output: [`OUTPUT_OFF`], [`OUTPUT_OUT1`], [`OUTPUT_OUT2`] or
    /// [`OUTPUT_BOTH`].
    pub const OUTPUT_DIRECT: u32 = 0x4;
    /// Bit 0: out1 saturated; bit 1: out2 saturated.
    pub const SATURATED: u32 = 0x8;
    /// Read-only: the module's present output, 14-bit counts.
    pub const CURRENT_OUTPUT: u32 = 0x10;
    /// Not sent to a DAC.
    pub const OUTPUT_OFF: u32 = 0;
    /// Summed into out1.
    pub const OUTPUT_OUT1: u32 = 1;
    /// Summed into out2.
    pub const OUTPUT_OUT2: u32 = 2;
    /// Summed into both.
    pub const OUTPUT_BOTH: u32 = 3;
}

/// A PID module's registers (`red_pitaya_pid_block.v`): the error is `input −
/// setpoint`; the output is `(error · p) >> PSR` plus the integrator's top bits, the
/// integrator adding `error · i` every 8 ns cycle into a 48-bit register that saturates
/// (it does not stop when the output is clamped: a board-side integrator winds up),
/// saturated to 14 bits and then clamped to `[min, max]`.
pub mod pid {
    /// The integrator: written as 16 bits (its value in counts, the top of the 48-bit
    /// register), read back the same way.
    pub const IVAL: u32 = 0x100;
    /// The setpoint, 14-bit counts.
    pub const SETPOINT: u32 = 0x104;
    /// The proportional gain, 24-bit two's complement with [`PSR`] fractional bits.
    pub const P: u32 = 0x108;
    /// The integral gain, 24-bit two's complement: `error · i / 2^ISR` per 8 ns cycle.
    pub const I: u32 = 0x10C;
    /// The derivative gain (disabled in PyRPL's bitstream).
    pub const D: u32 = 0x110;
    /// The input filter setting (four first-order stages; not emulated: a loader
    /// writes 0, all off).
    pub const INPUT_FILTER: u32 = 0x120;
    /// The output's lower limit, 14-bit counts.
    pub const MIN_VOLTAGE: u32 = 0x124;
    /// The output's upper limit, 14-bit counts.
    pub const MAX_VOLTAGE: u32 = 0x128;
    /// Bits 0–2: gains paused on sync; bit 3: differential mode.
    pub const PAUSE_GAINS: u32 = 0x12C;
    /// Read-only: the proportional gain's fractional bits.
    pub const PSR_REG: u32 = 0x200;
    /// Read-only: the integrator's shift.
    pub const ISR_REG: u32 = 0x204;
    /// Read-only: the gains' width.
    pub const GAINBITS_REG: u32 = 0x20C;
    /// PyRPL's proportional shift.
    pub const PSR: u32 = 12;
    /// PyRPL's integrator shift.
    pub const ISR: u32 = 32;
    /// PyRPL's gain width.
    pub const GAINBITS: u32 = 24;
    /// The integrator register's width, bits (`ISR + 16`).
    pub const INTEGRATOR_BITS: u32 = ISR + 16;
}

/// The IIR module's registers (`red_pitaya_iir_block.v`).
pub mod iir {
    /// `loops`: the module updates once every `loops` cycles of 8 ns.
    pub const LOOPS: u32 = 0x100;
    /// Bit 0: on; bit 1: shortcut (output = input); bit 2: copy the coefficient words
    /// into the running filter (continuously while set).
    pub const CONTROL: u32 = 0x104;
    /// Accumulated overflow flags (cleared while off).
    pub const OVERFLOW: u32 = 0x108;
    /// Read-only: bits per coefficient.
    pub const BITS_REG: u32 = 0x200;
    /// Read-only: fractional bits.
    pub const SHIFT_REG: u32 = 0x204;
    /// Read-only: sections.
    pub const STAGES_REG: u32 = 0x208;
    /// The coefficient words: eight per section (see [`super::super::iir::Quantised::words`]).
    pub const COEFFICIENTS: u32 = 0x8000;
    /// Control bit: on.
    pub const ON: u32 = 1;
    /// Control bit: shortcut.
    pub const SHORTCUT: u32 = 2;
    /// Control bit: copy the coefficients.
    pub const COPY: u32 = 4;
    /// The width of internal signals, bits (PyRPL's IIRSIGNALBITS).
    pub const SIGNAL_BITS: u32 = 32;
}

/// The two arbitrary-signal generators (`asg.py`): one module at [`asg::BASE`], channel
/// A's registers at the offsets below and channel B's 0x20 above them (its bits in the
/// shared configuration register 16 higher).
pub mod asg {
    /// The generators' base address.
    pub const BASE: u32 = 0x4020_0000;
    /// The shared configuration register: per channel, bits 0–2 the trigger source
    /// (1: immediately), bit 6 reset, bit 7 output at zero (off).
    pub const CONFIG: u32 = 0x0;
    /// Bits 0–13 the amplitude (unsigned, 2^13 = 1), bits 16–29 the offset (14-bit
    /// counts).
    pub const SCALE: u32 = 0x4;
    /// Where the phase counter wraps (`2^16 · 2^14 − 1` for a whole table).
    pub const COUNTER_WRAP: u32 = 0x8;
    /// The phase counter's start.
    pub const START_PHASE: u32 = 0xC;
    /// The phase counter's step per clock cycle (the table index is counter >> 16).
    pub const COUNTER_STEP: u32 = 0x10;
    /// Channel B's registers sit this far above channel A's.
    pub const CHANNEL_B: u32 = 0x20;
    /// Channel A's table (16 384 words of 14-bit counts); channel B's at 0x2_0000.
    pub const TABLE_A: u32 = 0x1_0000;
    /// Channel B's table.
    pub const TABLE_B: u32 = 0x2_0000;
    /// Samples in a table.
    pub const TABLE_LEN: usize = 16_384;
    /// Configuration bit: output at zero (per channel, +16 for B).
    pub const ZERO: u32 = 1 << 7;
    /// Configuration bit: state machine in reset.
    pub const RESET: u32 = 1 << 6;
    /// Configuration bit: play the table once and hold its last value.
    pub const ONCE: u32 = 1 << 5;
}

/// The scope (`scope.py`): two channels of 16 384 samples at 125 MHz / decimation, whose
/// inputs are the input selects of DSP slots asg0 (channel 1) and asg1 (channel 2).
pub mod scope {
    /// The scope's base address.
    pub const BASE: u32 = 0x4010_0000;
    /// Bit 0: arm the trigger (reads 1 until the acquisition has ended); bit 1: reset
    /// the write state machine.
    pub const CONTROL: u32 = 0x0;
    /// The trigger source: 1 immediately (others: edges of a channel, the generators).
    pub const TRIGGER_SOURCE: u32 = 0x4;
    /// Samples written after the trigger (16 384 for a whole buffer after it).
    pub const TRIGGER_DELAY: u32 = 0x10;
    /// The decimation: a power of two, 1 … 65 536.
    pub const DECIMATION: u32 = 0x14;
    /// Where the next sample goes.
    pub const WRITE_POINTER: u32 = 0x18;
    /// Where the write pointer was at the trigger.
    pub const WRITE_POINTER_TRIGGER: u32 = 0x1C;
    /// Channel 1's buffer.
    pub const DATA_CH1: u32 = 0x1_0000;
    /// Channel 2's buffer.
    pub const DATA_CH2: u32 = 0x2_0000;
    /// Samples in a buffer.
    pub const LEN: usize = 16_384;
    /// Control bit: armed.
    pub const ARMED: u32 = 1;
    /// Control bit: reset.
    pub const RESET: u32 = 2;
    /// Trigger source: at once.
    pub const TRIGGER_NOW: u32 = 1;
    /// Trigger source: the first generator's start (PyRPL's "asg1").
    pub const TRIGGER_ASG0: u32 = 8;
    /// Trigger source: the second generator's start ("asg2").
    pub const TRIGGER_ASG1: u32 = 9;
}

/// Bits of a fast-ADC or DAC sample and of every DSP signal.
pub const SIGNAL_BITS: u32 = 14;

/// Counts per volt at the fast ADCs and DACs (8192 counts = 1 V; the top count is
/// 8191).
pub const COUNTS_PER_V: f64 = 8192.0;

/// Length of the module clock's cycle, s (125 MHz).
pub const CYCLE_S: f64 = 8e-9;

/// `v` saturated to a signed `bits`-bit range.
pub fn saturate(v: i64, bits: u32) -> i64 {
    let top = 1i64 << (bits - 1);
    v.clamp(-top, top - 1)
}

/// The low `bits` of `word` as a signed number.
pub fn sign_extend(word: u32, bits: u32) -> i64 {
    let shift = 64 - bits;
    ((u64::from(word) << shift) as i64) >> shift
}

/// A signed value as the low `bits` of a register word.
pub fn to_word(v: i64, bits: u32) -> u32 {
    ((v as u64) & ((1u64 << bits) - 1)) as u32
}

/// A voltage at the fast ADCs or DACs as counts, saturated to 14 bits.
pub fn volts_to_counts(v: f64) -> i64 {
    saturate((v * COUNTS_PER_V).round() as i64, SIGNAL_BITS)
}

/// Counts as volts.
pub fn counts_to_volts(counts: i64) -> f64 {
    counts as f64 / COUNTS_PER_V
}

/// The PID proportional register for a gain (output counts per error count), if it
/// fits 24 bits.
pub fn p_register(gain: f64) -> Option<i64> {
    gain_register(gain * f64::from(1u32 << pid::PSR))
}

/// The PID integral register for an integral gain `ki_per_s` (output counts per error
/// count per second), if it fits: the integrator adds `error · i / 2^ISR` every cycle.
pub fn i_register(ki_per_s: f64) -> Option<i64> {
    gain_register(ki_per_s * CYCLE_S * (pid::ISR as f64).exp2())
}

/// The gains a PID's registers hold: (proportional, integral per second).
pub fn pid_gains(p: i64, i: i64) -> (f64, f64) {
    (
        p as f64 / f64::from(1u32 << pid::PSR),
        i as f64 / (CYCLE_S * (pid::ISR as f64).exp2()),
    )
}

fn gain_register(scaled: f64) -> Option<i64> {
    let top = 1i64 << (pid::GAINBITS - 1);
    let q = scaled.round();
    (q.is_finite() && q >= -(top as f64) && q < top as f64).then_some(q as i64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_and_scalings_are_pyrpls() {
        assert_eq!(dsp_base(slot::PID0), 0x4030_0000);
        assert_eq!(dsp_base(slot::PID1), 0x4031_0000);
        assert_eq!(dsp_base(slot::IIR), 0x4034_0000);
        assert_eq!(volts_to_counts(1.0), 8191);
        assert_eq!(volts_to_counts(-1.0), -8192);
        assert_eq!(volts_to_counts(0.5), 4096);
        assert_eq!(sign_extend(to_word(-5, 14), 14), -5);
        assert_eq!(to_word(-1, 14), 0x3FFF);
        assert_eq!(p_register(1.0), Some(4096));
        assert_eq!(p_register(2048.0), None);
        // PyRPL's `i` register is a unity-gain frequency f: i = f · 2^32 · 2π · 8 ns,
        // which is ki = 2π f per second here.
        let f_hz = 1000.0;
        let pyrpl = (f_hz * (32f64).exp2() * std::f64::consts::TAU * 8e-9).round() as i64;
        assert_eq!(i_register(std::f64::consts::TAU * f_hz), Some(pyrpl));
        let (p, ki) = pid_gains(4096, pyrpl);
        assert_eq!(p, 1.0);
        assert!((ki / (std::f64::consts::TAU * f_hz) - 1.0).abs() < 1e-4);
    }
}
