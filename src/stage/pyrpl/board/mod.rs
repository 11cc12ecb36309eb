//! PyRPL's PID and IIR modules in their fixed-point arithmetic, and the register map
//! that reaches them: the board side of the board-side loop, for the emulator.
//!
//! The arithmetic follows PyRPL's `red_pitaya_pid_block.v` and `red_pitaya_iir_block.v`
//! (see [`super::registers`]), with what the emulator leaves out said where it is:
//! - the modules are stepped once per emulator step of `cycles` clock cycles, each
//!   holding its input over the step (the FPGA samples every 8 ns; a plant whose fastest
//!   mode is below 1 kHz cannot tell at steps of 8 µs). The PID's integrator adds its
//!   `cycles` increments in one go, saturating as the register does; the IIR updates
//!   every `loops` cycles, as many times as fall in the step;
//! - the PID's input filters, its derivative path and the sync/pause logic are not
//!   emulated (a loader writes them off);
//! - the IIR's pipeline (a few cycles) is not emulated: its output is the sum of its
//!   sections' latest outputs.

use super::iir::IirFormat;
use super::monitor::{MonitorError, RegisterBus};
use super::registers::{self, dsp, iir, pid, saturate, scope, sign_extend, slot, to_word};

mod generators;
mod modules;
pub use generators::{AsgChannel, Scope};
pub use modules::{IirModule, PidModule};

/// The routing every DSP module has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Routing {
    input: u32,
    output_direct: u32,
    saturated: u32,
}

impl Default for Routing {
    fn default() -> Self {
        Self {
            input: slot::OFF,
            output_direct: dsp::OUTPUT_OFF,
            saturated: 0,
        }
    }
}

impl Routing {
    fn read(&self, offset: u32) -> Option<u32> {
        match offset {
            dsp::INPUT => Some(self.input),
            dsp::OUTPUT_DIRECT => Some(self.output_direct),
            dsp::SATURATED => Some(self.saturated),
            _ => None,
        }
    }

    fn write(&mut self, offset: u32, value: u32) -> bool {
        match offset {
            dsp::INPUT => self.input = value & 0xF,
            dsp::OUTPUT_DIRECT => self.output_direct = value & 0x3,
            _ => return false,
        }
        true
    }
}

/// The board's DSP: three PID modules, the IIR module and the two generators, routed
/// between the fast ADCs and DACs as their registers say.
#[derive(Debug, Clone)]
pub struct Board {
    /// pid0, pid1, pid2.
    pub pids: [PidModule; 3],
    /// The IIR module.
    pub iir: IirModule,
    /// The generators' channels A and B (DSP slots asg0 and asg1).
    pub asg: [AsgChannel; 2],
    asg_config: u32,
    /// The scope (its channels read the signals asg0's and asg1's input selects name).
    pub scope: Scope,
    signals: [i64; slot::COUNT],
}

impl Default for Board {
    fn default() -> Self {
        Self::new(IirFormat::PYRPL)
    }
}

impl Board {
    /// A board as after reset, with an IIR module of `format`.
    pub fn new(format: IirFormat) -> Self {
        Self {
            pids: [PidModule::new(), PidModule::new(), PidModule::new()],
            iir: IirModule::new(format),
            asg: [AsgChannel::new(), AsgChannel::new()],
            asg_config: registers::asg::ZERO | (registers::asg::ZERO << 16),
            scope: Scope::new(),
            signals: [0; slot::COUNT],
        }
    }

    /// Every gain to zero, the integrators emptied, the IIR off and every output off
    /// the DACs: what a fault leaves (the DACs then read 0 V).
    pub fn disarm(&mut self) {
        for p in &mut self.pids {
            p.p = 0;
            p.i = 0;
            p.integrator = 0;
            p.routing.output_direct = dsp::OUTPUT_OFF;
        }
        self.iir.control &= !iir::ON;
        self.iir.routing.output_direct = dsp::OUTPUT_OFF;
        for a in &mut self.asg {
            a.routing.output_direct = dsp::OUTPUT_OFF;
        }
        self.asg_config |= registers::asg::ZERO | (registers::asg::ZERO << 16);
        self.signals = [0; slot::COUNT];
    }

    /// Steps every module over `cycles` clock cycles with the ADCs at `in_counts`;
    /// returns the DACs' counts (each the saturated sum of what is routed to it).
    pub fn step(&mut self, in_counts: [i64; 2], cycles: u64) -> [i64; 2] {
        self.signals[slot::IN1 as usize] = in_counts[0];
        self.signals[slot::IN2 as usize] = in_counts[1];
        self.signals[slot::OFF as usize] = 0;
        let mut dac = [0i64; 2];
        let mut route = |routing: &Routing, value: i64| {
            for (k, out) in dac.iter_mut().enumerate() {
                if routing.output_direct & (1 << k) != 0 {
                    *out += value;
                }
            }
        };
        for k in 0..2 {
            let config = (self.asg_config >> (16 * k)) & 0xFFFF;
            let running = config & 0x7 != 0 && config & registers::asg::RESET == 0;
            if running && !self.asg[k].running {
                // A generator's start triggers a scope waiting for it.
                self.scope.trigger(scope::TRIGGER_ASG0 + k as u32);
            }
            self.asg[k].running = running;
            let out = self.asg[k].step(config, cycles);
            self.signals[(slot::ASG0 as usize) + k] = out;
            route(&self.asg[k].routing, out);
        }
        // pid0 and pid1 pair in differential mode: each one's partner is the other's
        // input.
        let inputs = [0, 1, 2].map(|k| self.signals[self.pids[k].routing.input as usize]);
        let partners = [inputs[1], inputs[0], 0];
        for (k, slot_k) in [slot::PID0, slot::PID1, slot::PID2].into_iter().enumerate() {
            let out = self.pids[k].step(inputs[k], partners[k], cycles);
            self.signals[slot_k as usize] = out;
            route(&self.pids[k].routing, out);
        }
        let input = self.signals[self.iir.routing.input as usize];
        let out = self.iir.step(input, cycles);
        self.signals[slot::IIR as usize] = out;
        route(&self.iir.routing, out);
        let dac = dac.map(|v| saturate(v, registers::SIGNAL_BITS));
        self.signals[slot::OUT1 as usize] = dac[0];
        self.signals[slot::OUT2 as usize] = dac[1];
        let recorded = [0, 1].map(|k| self.signals[self.asg[k].routing.input as usize]);
        self.scope.step(recorded, cycles);
        dac
    }

    /// The generator register at `address`, if it is one: (channel, offset).
    fn asg_register(address: u32) -> Option<(usize, u32)> {
        use registers::asg;
        let offset = address.checked_sub(asg::BASE)?;
        match offset {
            asg::SCALE..=asg::COUNTER_STEP => Some((0, offset)),
            o if (asg::SCALE + asg::CHANNEL_B..=asg::COUNTER_STEP + asg::CHANNEL_B)
                .contains(&o) =>
            {
                Some((1, o - asg::CHANNEL_B))
            }
            _ => None,
        }
    }

    /// The table word at `address`, if it is one: (channel, index).
    fn asg_table(address: u32) -> Option<(usize, usize)> {
        use registers::asg;
        let offset = address.checked_sub(asg::BASE)?;
        let len = (asg::TABLE_LEN * 4) as u32;
        if (asg::TABLE_A..asg::TABLE_A + len).contains(&offset) {
            Some((0, ((offset - asg::TABLE_A) / 4) as usize))
        } else if (asg::TABLE_B..asg::TABLE_B + len).contains(&offset) {
            Some((1, ((offset - asg::TABLE_B) / 4) as usize))
        } else {
            None
        }
    }

    fn read_asg(&self, address: u32) -> Option<u32> {
        use registers::asg;
        if address == asg::BASE + asg::CONFIG {
            return Some(self.asg_config);
        }
        if let Some((k, index)) = Self::asg_table(address) {
            return Some(self.asg[k].table[index]);
        }
        let (k, offset) = Self::asg_register(address)?;
        let a = &self.asg[k];
        Some(match offset {
            asg::SCALE => a.scale,
            asg::COUNTER_WRAP => a.counter_wrap,
            asg::START_PHASE => a.start_phase,
            _ => a.counter_step,
        })
    }

    fn write_asg(&mut self, address: u32, value: u32) {
        use registers::asg;
        if address == asg::BASE + asg::CONFIG {
            self.asg_config = value;
        } else if let Some((k, index)) = Self::asg_table(address) {
            self.asg[k].table[index] = value & 0x3FFF;
        } else if let Some((k, offset)) = Self::asg_register(address) {
            let a = &mut self.asg[k];
            match offset {
                asg::SCALE => a.scale = value & 0x3FFF_3FFF,
                asg::COUNTER_WRAP => a.counter_wrap = value,
                asg::START_PHASE => a.start_phase = value,
                asg::COUNTER_STEP => a.counter_step = value,
                _ => {}
            }
        }
    }

    fn module(address: u32) -> Option<(u32, u32)> {
        let relative = address.checked_sub(registers::DSP_BASE)?;
        let slot = relative / registers::DSP_STRIDE;
        (slot < slot::COUNT as u32).then_some((slot, relative % registers::DSP_STRIDE))
    }
}

impl RegisterBus for Board {
    fn read(&mut self, address: u32) -> Result<u32, MonitorError> {
        let value = match Self::module(address) {
            Some((s, dsp::CURRENT_OUTPUT)) => {
                Some(to_word(self.signals[s as usize], registers::SIGNAL_BITS))
            }
            Some((s @ (slot::PID0 | slot::PID1 | slot::PID2), offset)) => {
                self.pids[s as usize].read(offset)
            }
            Some((slot::IIR, offset)) => self.iir.read(offset),
            Some((s @ (slot::ASG0 | slot::ASG1), offset)) => {
                self.asg[(s - slot::ASG0) as usize].routing.read(offset)
            }
            None if (scope::BASE..scope::BASE + 0x3_0000).contains(&address) => {
                self.scope.read(address - scope::BASE)
            }
            None => self.read_asg(address),
            // Registers the emulator does not have read 0, as unmapped ones do on the
            // FPGA (every module acknowledges with 0 by default).
            _ => Some(0),
        };
        Ok(value.unwrap_or(0))
    }

    fn write(&mut self, address: u32, value: u32) -> Result<(), MonitorError> {
        match Self::module(address) {
            Some((s @ (slot::PID0 | slot::PID1 | slot::PID2), offset)) => {
                self.pids[s as usize].write(offset, value);
            }
            Some((slot::IIR, offset)) => {
                self.iir.write(offset, value);
            }
            Some((s @ (slot::ASG0 | slot::ASG1), offset)) => {
                self.asg[(s - slot::ASG0) as usize]
                    .routing
                    .write(offset, value);
            }
            None if (scope::BASE..scope::BASE + 0x3_0000).contains(&address) => {
                self.scope.write(address - scope::BASE, value);
            }
            None => self.write_asg(address, value),
            // The FPGA ignores writes it has no register for.
            _ => {}
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filters::Biquad;
    use crate::stage::pyrpl::iir::{self as board_iir, module_period_s, parallel_of, quantise};
    use crate::stage::pyrpl::registers::{dsp_base, i_register, p_register};

    fn write(board: &mut Board, slot: u32, offset: u32, value: u32) {
        board.write(dsp_base(slot) + offset, value).unwrap();
    }

    #[test]
    fn a_pid_module_scales_limits_and_winds_up_as_the_board_does() {
        let mut board = Board::default();
        let p = p_register(0.5).unwrap();
        let ki = 2000.0; // counts per count per second
        let i = i_register(ki).unwrap();
        write(&mut board, slot::PID0, dsp::INPUT, slot::IN1);
        write(&mut board, slot::PID0, dsp::OUTPUT_DIRECT, dsp::OUTPUT_OUT1);
        write(&mut board, slot::PID0, pid::P, to_word(p, 24));
        write(&mut board, slot::PID0, pid::I, to_word(i, 24));
        write(&mut board, slot::PID0, pid::SETPOINT, to_word(-100, 14));
        // Read back what was written (two's complement in the register's width).
        assert_eq!(
            board.read(dsp_base(slot::PID0) + pid::P).unwrap(),
            to_word(p, 24)
        );
        assert_eq!(board.read(dsp_base(slot::PID0) + pid::PSR_REG).unwrap(), 12);
        // An error of 200 counts (input 100, setpoint −100) for 1 ms in steps of 1000
        // cycles: p e = 100 counts at once, the integral ki e t = 400 counts after 1 ms.
        let steps = 125;
        let mut out = [0; 2];
        for _ in 0..steps {
            out = board.step([100, 0], 1000);
        }
        let expected = 100.0 + ki * 200.0 * (steps as f64 * 1000.0 * 8e-9);
        assert!(
            (out[0] as f64 - expected).abs() <= 2.0,
            "{out:?} vs {expected}"
        );
        assert_eq!(out[1], 0, "nothing routed to out2");
        // A limit clamps the output; the integrator keeps counting (wind-up).
        write(&mut board, slot::PID0, pid::MAX_VOLTAGE, to_word(600, 14));
        for _ in 0..(steps * 4) {
            out = board.step([100, 0], 1000);
        }
        assert_eq!(out[0], 600);
        let wound = board.pids[0].integrator_counts();
        assert!(wound > 1500, "integrator at {wound} counts");
        // The output saturates at 14 bits before the limit.
        write(&mut board, slot::PID0, pid::MAX_VOLTAGE, to_word(8191, 14));
        write(
            &mut board,
            slot::PID0,
            pid::P,
            to_word(p_register(1000.0).unwrap(), 24),
        );
        out = board.step([8000, 0], 1);
        assert_eq!(out[0], 8191);
        board.disarm();
        assert_eq!(board.step([8000, 0], 1000), [0, 0]);
    }

    /// The IIR module loaded with a quantised resonant section reproduces the section's
    /// response: its step response matches the floating-point filter to within the
    /// 14-bit input's rounding.
    #[test]
    fn the_iir_module_runs_the_quantised_sections() {
        let loops = 1000;
        let dt = module_period_s(loops).unwrap();
        let designed = Biquad::resonant_low_pass(400.0, 0.2, dt);
        let sections = parallel_of(&crate::filters::Section::of(&designed)).unwrap();
        let q = quantise(&sections, &IirFormat::PYRPL, dt, &[100.0]).unwrap();
        let mut board = Board::default();
        for (k, w) in q.words().iter().enumerate() {
            write(&mut board, slot::IIR, iir::COEFFICIENTS + 4 * k as u32, *w);
        }
        write(&mut board, slot::IIR, iir::LOOPS, loops);
        write(&mut board, slot::IIR, dsp::INPUT, slot::IN2);
        write(&mut board, slot::IIR, dsp::OUTPUT_DIRECT, dsp::OUTPUT_OUT2);
        write(&mut board, slot::IIR, iir::CONTROL, iir::ON | iir::COPY);
        assert_eq!(
            board_iir::stored_from_words(
                &(0..8)
                    .map(|k| board
                        .read(dsp_base(slot::IIR) + iir::COEFFICIENTS + 4 * k)
                        .unwrap())
                    .collect::<Vec<_>>(),
                &IirFormat::PYRPL
            )[0],
            q.stored[0]
        );
        let mut reference = designed;
        let step_counts = 2000;
        let mut worst = 0.0f64;
        for _ in 0..5000 {
            let out = board.step([0, step_counts], u64::from(loops));
            let y = reference.step(step_counts as f64);
            worst = worst.max((out[1] as f64 - y).abs());
        }
        // A 2000-count step. The board rounds every product down (an arithmetic shift),
        // a bias of half a count per product that the recursion's DC gain (about 2500
        // at 400 Hz and 125 kHz) carries into w; after the numerator it is a couple of
        // counts at the output. Measured: 3.6 counts at worst.
        assert!(worst <= 5.0, "worst difference {worst} counts");
        assert_eq!(board.iir.overflow(), 0);
        // Off clears the states and the output.
        write(&mut board, slot::IIR, iir::CONTROL, 0);
        assert_eq!(board.step([0, step_counts], 1000), [0, 0]);
    }
}
