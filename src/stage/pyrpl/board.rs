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

/// One PID module.
#[derive(Debug, Clone, Default)]
pub struct PidModule {
    routing: Routing,
    setpoint: i64,
    p: i64,
    i: i64,
    d: u32,
    input_filter: u32,
    min: i64,
    max: i64,
    pause: u32,
    /// The 48-bit integrator register.
    integrator: i64,
    output: i64,
}

impl PidModule {
    /// A module as after reset: gains 0, limits the full 14-bit range.
    pub fn new() -> Self {
        Self {
            min: -(1 << 13),
            max: (1 << 13) - 1,
            pause: 0b111,
            ..Self::default()
        }
    }

    /// The integrator's top 16 bits (what register 0x100 reads), counts.
    pub fn integrator_counts(&self) -> i64 {
        self.integrator >> pid::ISR
    }

    /// Whether the module is in differential mode (its error is its input minus its
    /// partner's input; pid0 and pid1 pair).
    pub fn differential(&self) -> bool {
        self.pause & 0b1000 != 0
    }

    /// Steps the module over `cycles` clock cycles with `input` held (and, in
    /// differential mode, its partner's input `partner`); returns the output.
    pub fn step(&mut self, input: i64, partner: i64, cycles: u64) -> i64 {
        let reference = if self.differential() {
            partner
        } else {
            self.setpoint
        };
        let error = input - reference;
        let proportional = (error * self.p) >> pid::PSR;
        let top = 1i64 << (pid::INTEGRATOR_BITS - 1);
        // The register saturates at each cycle; with the error held the sum is
        // monotone, so saturating the total is the same.
        let increment = i128::from(error * self.i) * i128::from(cycles);
        let sum =
            (i128::from(self.integrator) + increment).clamp(-i128::from(top), i128::from(top - 1));
        self.integrator = sum as i64;
        let out = saturate(
            proportional + self.integrator_counts(),
            registers::SIGNAL_BITS,
        );
        self.output = if out >= self.max {
            self.max
        } else if out <= self.min {
            self.min
        } else {
            out
        };
        self.output
    }

    fn read(&self, offset: u32) -> Option<u32> {
        let bits = registers::SIGNAL_BITS;
        Some(match offset {
            pid::IVAL => to_word(self.integrator_counts(), 16),
            pid::SETPOINT => to_word(self.setpoint, bits),
            pid::P => to_word(self.p, pid::GAINBITS),
            pid::I => to_word(self.i, pid::GAINBITS),
            pid::D => self.d,
            pid::INPUT_FILTER => self.input_filter,
            pid::MIN_VOLTAGE => to_word(self.min, bits),
            pid::MAX_VOLTAGE => to_word(self.max, bits),
            pid::PAUSE_GAINS => self.pause,
            pid::PSR_REG => pid::PSR,
            pid::ISR_REG => pid::ISR,
            pid::GAINBITS_REG => pid::GAINBITS,
            other => return self.routing.read(other),
        })
    }

    fn write(&mut self, offset: u32, value: u32) -> bool {
        let bits = registers::SIGNAL_BITS;
        match offset {
            pid::IVAL => self.integrator = sign_extend(value, 16) << pid::ISR,
            pid::SETPOINT => self.setpoint = sign_extend(value, bits),
            pid::P => self.p = sign_extend(value, pid::GAINBITS),
            pid::I => self.i = sign_extend(value, pid::GAINBITS),
            pid::D => self.d = value & ((1 << pid::GAINBITS) - 1),
            pid::INPUT_FILTER => self.input_filter = value,
            pid::MIN_VOLTAGE => self.min = sign_extend(value, bits),
            pid::MAX_VOLTAGE => self.max = sign_extend(value, bits),
            pid::PAUSE_GAINS => self.pause = value & 0xF,
            other => return self.routing.write(other, value),
        }
        true
    }
}

/// The IIR module: up to `format.stages` parallel sections summed.
#[derive(Debug, Clone)]
pub struct IirModule {
    routing: Routing,
    format: IirFormat,
    loops: u32,
    control: u32,
    overflow: u32,
    words: Vec<u32>,
    /// The running coefficients as the board holds them: b0, b1, −a1, −a2.
    running: Vec<[i64; 4]>,
    /// Each section's recursive state w[n−1], w[n−2] and its latest output.
    state: Vec<[i64; 3]>,
    /// Cycles since the last update.
    phase: u64,
    output: i64,
}

impl IirModule {
    /// A module as after reset (off, loops 0, copying coefficients).
    pub fn new(format: IirFormat) -> Self {
        Self {
            routing: Routing::default(),
            format,
            loops: 0,
            control: iir::COPY,
            overflow: 0,
            words: vec![0; 8 * format.stages],
            running: vec![[0; 4]; format.stages],
            state: vec![[0; 3]; format.stages],
            phase: 0,
            output: 0,
        }
    }

    /// The accumulated overflow flags.
    pub fn overflow(&self) -> u32 {
        self.overflow
    }

    /// `(y · c) >> shift` saturated to the internal width, flagging `bit` on overflow.
    fn product(&mut self, y: i64, c: i64, bit: u32) -> i64 {
        let full = (i128::from(y) * i128::from(c)) >> self.format.shift;
        self.saturated(full, bit)
    }

    fn saturated(&mut self, v: i128, bit: u32) -> i64 {
        let top = 1i128 << (iir::SIGNAL_BITS - 1);
        if v < -top || v >= top {
            self.overflow |= 1 << bit;
        }
        v.clamp(-top, top - 1) as i64
    }

    /// One update of every section with input `x`, counts.
    fn update(&mut self, x: i64) {
        let mut sum = 0i128;
        for k in 0..self.running.len() {
            let [b0, b1, a1, a2] = self.running[k];
            let [w1, w2, _] = self.state[k];
            let p1 = self.product(w1, a1, 0);
            let p2 = self.product(w2, a2, 1);
            let w = self.saturated(i128::from(x) + i128::from(p1) + i128::from(p2), 2);
            let q0 = self.product(w, b0, 3);
            let q1 = self.product(w1, b1, 4);
            let z = self.saturated(i128::from(q0) + i128::from(q1), 5);
            self.state[k] = [w, w1, z];
            sum += i128::from(z);
        }
        let top = 1i128 << (registers::SIGNAL_BITS - 1);
        if sum < -top || sum >= top {
            self.overflow |= 1 << 6;
        }
        self.output = sum.clamp(-top, top - 1) as i64;
    }

    /// Steps the module over `cycles` clock cycles with `input` held; returns the output.
    pub fn step(&mut self, input: i64, cycles: u64) -> i64 {
        if self.control & iir::ON == 0 {
            self.state.iter_mut().for_each(|s| *s = [0; 3]);
            self.overflow = 0;
            self.output = 0;
            self.phase = 0;
        } else if self.loops > 0 {
            self.phase += cycles;
            while self.phase >= u64::from(self.loops) {
                self.phase -= u64::from(self.loops);
                self.update(input);
            }
        }
        if self.control & iir::SHORTCUT != 0 {
            input
        } else {
            self.output
        }
    }

    /// The running coefficients from the words. The FPGA copies them on every cycle
    /// while the copy bit is set; copying when a word or the bit changes gives the same
    /// running coefficients at every step.
    fn copy_coefficients(&mut self) {
        let bits = self.format.bits;
        for (k, w) in self.words.chunks_exact(8).enumerate() {
            let v = |j: usize| super::iir::join_word(w[2 * j], w[2 * j + 1], bits);
            self.running[k] = [v(0), v(1), v(2), v(3)];
        }
    }

    fn read(&self, offset: u32) -> Option<u32> {
        Some(match offset {
            iir::LOOPS => self.loops,
            iir::CONTROL => self.control,
            iir::OVERFLOW => self.overflow,
            iir::BITS_REG => self.format.bits,
            iir::SHIFT_REG => self.format.shift,
            iir::STAGES_REG => self.format.stages as u32,
            o if o >= iir::COEFFICIENTS => {
                let index = ((o - iir::COEFFICIENTS) / 4) as usize;
                return self.words.get(index).copied();
            }
            other => return self.routing.read(other),
        })
    }

    fn write(&mut self, offset: u32, value: u32) -> bool {
        match offset {
            // PyRPL's client writes loops into a 10-bit field (5 … 1023).
            iir::LOOPS => self.loops = value & 0x3FF,
            iir::CONTROL => self.control = value & 0x7,
            o if o >= iir::COEFFICIENTS => {
                let index = ((o - iir::COEFFICIENTS) / 4) as usize;
                match self.words.get_mut(index) {
                    Some(w) => *w = value,
                    None => return false,
                }
            }
            other => return self.routing.write(other, value),
        }
        if self.control & iir::COPY != 0 {
            self.copy_coefficients();
        }
        true
    }
}

/// One channel of the arbitrary-signal generator: a 16 384-sample table read by a
/// phase counter, scaled and offset.
#[derive(Debug, Clone)]
pub struct AsgChannel {
    routing: Routing,
    scale: u32,
    counter_wrap: u32,
    start_phase: u32,
    counter_step: u32,
    table: Vec<u32>,
    counter: u64,
    /// A one-shot table has been played.
    done: bool,
    /// Whether it ran at the last step (its start triggers the scope).
    running: bool,
    output: i64,
}

impl AsgChannel {
    fn new() -> Self {
        Self {
            routing: Routing::default(),
            scale: 0,
            counter_wrap: (1 << 30) - 1,
            start_phase: 0,
            counter_step: 0,
            table: vec![0; registers::asg::TABLE_LEN],
            counter: 0,
            done: false,
            running: false,
            output: 0,
        }
    }

    /// Steps over `cycles` clock cycles; `config` is this channel's 16 bits of the
    /// configuration register. Returns the output, counts.
    fn step(&mut self, config: u32, cycles: u64) -> i64 {
        let running = config & 0x7 != 0 && config & registers::asg::RESET == 0;
        if config & registers::asg::RESET != 0 {
            self.counter = u64::from(self.start_phase);
            self.done = false;
        }
        if running && !self.done {
            let wrap = u64::from(self.counter_wrap) + 1;
            let next = self.counter + u64::from(self.counter_step) * cycles;
            if config & registers::asg::ONCE != 0 && next >= wrap {
                // One table played: hold its last value.
                self.done = true;
                self.counter = wrap - 1;
            } else {
                self.counter = next % wrap;
            }
        }
        let index = ((self.counter >> 16) as usize) % self.table.len();
        let sample = sign_extend(self.table[index], registers::SIGNAL_BITS);
        let amplitude = i64::from(self.scale & 0x3FFF);
        let offset = sign_extend(self.scale >> 16, registers::SIGNAL_BITS);
        // Stopped, in reset or done, a channel outputs the sample its counter is at; only
        // the zero bit silences it.
        self.output = if config & registers::asg::ZERO != 0 {
            0
        } else {
            saturate(
                ((sample * amplitude) >> 13) + offset,
                registers::SIGNAL_BITS,
            )
        };
        self.output
    }
}

/// The scope: records two DSP signals into circular buffers at 125 MHz / decimation;
/// once armed and triggered it writes `trigger_delay` more samples and stops.
/// Not emulated: trigger edges and thresholds (only "immediately"), averaging.
#[derive(Debug, Clone)]
pub struct Scope {
    control: u32,
    trigger_source: u32,
    trigger_delay: u32,
    decimation: u32,
    write_pointer: u32,
    write_pointer_trigger: u32,
    /// Samples still to write after the trigger (None: not triggered).
    remaining: Option<u32>,
    /// The trigger of this acquisition will not come (an injected fault).
    lost: bool,
    phase: u64,
    data: [Vec<u32>; 2],
}

impl Scope {
    fn new() -> Self {
        Self {
            control: 0,
            trigger_source: 0,
            trigger_delay: scope::LEN as u32,
            decimation: 1,
            write_pointer: 0,
            write_pointer_trigger: 0,
            remaining: None,
            lost: false,
            phase: 0,
            data: [vec![0; scope::LEN], vec![0; scope::LEN]],
        }
    }

    /// Whether an acquisition is under way.
    pub fn armed(&self) -> bool {
        self.control & scope::ARMED != 0
    }

    /// Makes the acquisition under way (or the next) wait for a trigger that never
    /// comes, as when a trigger is lost.
    pub fn lose_trigger(&mut self) {
        self.lost = true;
    }

    /// Whether the trigger of this acquisition was lost.
    pub fn trigger_lost(&self) -> bool {
        self.lost
    }

    /// Clock cycles until the acquisition under way ends (0 if none).
    pub fn cycles_to_go(&self) -> u64 {
        if !self.armed() {
            return 0;
        }
        let samples = self.remaining.unwrap_or(self.trigger_delay);
        u64::from(samples) * u64::from(self.decimation.max(1))
    }

    /// The trigger `source` (a trigger code) fired: an armed scope waiting for it starts
    /// its acquisition's last `trigger_delay` samples.
    fn trigger(&mut self, source: u32) {
        if self.armed() && self.remaining.is_none() && self.trigger_source == source && !self.lost {
            // As on the FPGA, the pointer at the trigger is the last sample before it
            // (PyRPL's client reads the trace from the one after).
            self.write_pointer_trigger =
                (self.write_pointer + scope::LEN as u32 - 1) % scope::LEN as u32;
            self.remaining = Some(self.trigger_delay);
            self.phase = 0;
        }
    }

    fn step(&mut self, inputs: [i64; 2], cycles: u64) {
        if !self.armed() {
            return;
        }
        self.trigger(scope::TRIGGER_NOW);
        self.phase += cycles;
        let d = u64::from(self.decimation.max(1));
        while self.phase >= d {
            self.phase -= d;
            let at = self.write_pointer as usize % scope::LEN;
            for (buffer, v) in self.data.iter_mut().zip(inputs) {
                buffer[at] = to_word(v, registers::SIGNAL_BITS);
            }
            self.write_pointer = (self.write_pointer + 1) % scope::LEN as u32;
            if let Some(r) = &mut self.remaining {
                *r = r.saturating_sub(1);
                if *r == 0 {
                    self.control &= !scope::ARMED;
                    self.remaining = None;
                    self.phase = 0;
                    return;
                }
            }
        }
    }

    fn read(&self, offset: u32) -> Option<u32> {
        let len = (scope::LEN * 4) as u32;
        Some(match offset {
            scope::CONTROL => self.control,
            scope::TRIGGER_SOURCE => self.trigger_source,
            scope::TRIGGER_DELAY => self.trigger_delay,
            scope::DECIMATION => self.decimation,
            scope::WRITE_POINTER => self.write_pointer,
            scope::WRITE_POINTER_TRIGGER => self.write_pointer_trigger,
            o if (scope::DATA_CH1..scope::DATA_CH1 + len).contains(&o) => {
                self.data[0][((o - scope::DATA_CH1) / 4) as usize]
            }
            o if (scope::DATA_CH2..scope::DATA_CH2 + len).contains(&o) => {
                self.data[1][((o - scope::DATA_CH2) / 4) as usize]
            }
            _ => return None,
        })
    }

    fn write(&mut self, offset: u32, value: u32) {
        match offset {
            scope::CONTROL => {
                if value & scope::RESET != 0 {
                    self.write_pointer = 0;
                    self.remaining = None;
                    self.phase = 0;
                    self.lost = false;
                }
                self.control = value & scope::ARMED;
            }
            scope::TRIGGER_SOURCE => self.trigger_source = value & 0xF,
            scope::TRIGGER_DELAY => self.trigger_delay = value.max(1),
            // PyRPL offers powers of two from 1 to 65 536.
            scope::DECIMATION if value.is_power_of_two() && value <= 65_536 => {
                self.decimation = value;
            }
            _ => {}
        }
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
