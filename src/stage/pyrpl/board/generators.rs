//! The emulated board's signal generator (asg) channels and its scope.

use super::*;

/// One channel of the arbitrary-signal generator: a 16 384-sample table read by a
/// phase counter, scaled and offset.
#[derive(Debug, Clone)]
pub struct AsgChannel {
    pub(super) routing: Routing,
    pub(super) scale: u32,
    pub(super) counter_wrap: u32,
    pub(super) start_phase: u32,
    pub(super) counter_step: u32,
    pub(super) table: Vec<u32>,
    pub(super) counter: u64,
    /// A one-shot table has been played.
    pub(super) done: bool,
    /// Whether it ran at the last step (its start triggers the scope).
    pub(super) running: bool,
    pub(super) output: i64,
}

impl AsgChannel {
    pub(super) fn new() -> Self {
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
    pub(super) fn step(&mut self, config: u32, cycles: u64) -> i64 {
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
    pub(super) control: u32,
    pub(super) trigger_source: u32,
    pub(super) trigger_delay: u32,
    pub(super) decimation: u32,
    pub(super) write_pointer: u32,
    pub(super) write_pointer_trigger: u32,
    /// Samples still to write after the trigger (None: not triggered).
    pub(super) remaining: Option<u32>,
    /// The trigger of this acquisition will not come (an injected fault).
    pub(super) lost: bool,
    pub(super) phase: u64,
    pub(super) data: [Vec<u32>; 2],
}

impl Scope {
    pub(super) fn new() -> Self {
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
    pub(super) fn trigger(&mut self, source: u32) {
        if self.armed() && self.remaining.is_none() && self.trigger_source == source && !self.lost {
            // As on the FPGA, the pointer at the trigger is the last sample before it
            // (PyRPL's client reads the trace from the one after).
            self.write_pointer_trigger =
                (self.write_pointer + scope::LEN as u32 - 1) % scope::LEN as u32;
            self.remaining = Some(self.trigger_delay);
            self.phase = 0;
        }
    }

    pub(super) fn step(&mut self, inputs: [i64; 2], cycles: u64) {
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

    pub(super) fn read(&self, offset: u32) -> Option<u32> {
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

    pub(super) fn write(&mut self, offset: u32, value: u32) {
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
