//! The emulated board's DSP modules: the PID (its gains, integrator and saturation in
//! the bitstream's fixed point) and the IIR (its sections as the FPGA holds them).

use super::*;

/// One PID module.
#[derive(Debug, Clone, Default)]
pub struct PidModule {
    pub(super) routing: Routing,
    pub(super) setpoint: i64,
    pub(super) p: i64,
    pub(super) i: i64,
    pub(super) d: u32,
    pub(super) input_filter: u32,
    pub(super) min: i64,
    pub(super) max: i64,
    pub(super) pause: u32,
    /// The 48-bit integrator register.
    pub(super) integrator: i64,
    pub(super) output: i64,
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

    pub(super) fn read(&self, offset: u32) -> Option<u32> {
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

    pub(super) fn write(&mut self, offset: u32, value: u32) -> bool {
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
    pub(super) routing: Routing,
    pub(super) format: IirFormat,
    pub(super) loops: u32,
    pub(super) control: u32,
    pub(super) overflow: u32,
    pub(super) words: Vec<u32>,
    /// The running coefficients as the board holds them: b0, b1, −a1, −a2.
    pub(super) running: Vec<[i64; 4]>,
    /// Each section's recursive state w[n−1], w[n−2] and its latest output.
    pub(super) state: Vec<[i64; 3]>,
    /// Cycles since the last update.
    pub(super) phase: u64,
    pub(super) output: i64,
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
    pub(super) fn product(&mut self, y: i64, c: i64, bit: u32) -> i64 {
        let full = (i128::from(y) * i128::from(c)) >> self.format.shift;
        self.saturated(full, bit)
    }

    pub(super) fn saturated(&mut self, v: i128, bit: u32) -> i64 {
        let top = 1i128 << (iir::SIGNAL_BITS - 1);
        if v < -top || v >= top {
            self.overflow |= 1 << bit;
        }
        v.clamp(-top, top - 1) as i64
    }

    /// One update of every section with input `x`, counts.
    pub(super) fn update(&mut self, x: i64) {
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
    pub(super) fn copy_coefficients(&mut self) {
        let bits = self.format.bits;
        for (k, w) in self.words.chunks_exact(8).enumerate() {
            let v = |j: usize| crate::stage::pyrpl::iir::join_word(w[2 * j], w[2 * j + 1], bits);
            self.running[k] = [v(0), v(1), v(2), v(3)];
        }
    }

    pub(super) fn read(&self, offset: u32) -> Option<u32> {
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

    pub(super) fn write(&mut self, offset: u32, value: u32) -> bool {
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
