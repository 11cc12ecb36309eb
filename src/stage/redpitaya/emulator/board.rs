//! The emulated board: its two outputs and inputs, the simulated stage behind them, the
//! error queue, acquisitions that take their time, and the record of everything played.
//! The SCPI command set it answers is in [`commands`].

use super::*;

mod commands;

#[derive(Debug, Clone)]
struct Output {
    table: Vec<f64>,
    amplitude: f64,
    offset: f64,
    freq_hz: f64,
    burst: bool,
    cycles: u32,
    enabled: bool,
    /// Last table index played (None before any burst).
    played_last: Option<f64>,
}

impl Default for Output {
    fn default() -> Self {
        Self {
            table: vec![0.0; SEGMENT_LEN],
            amplitude: 1.0,
            offset: 0.0,
            freq_hz: 1000.0,
            burst: false,
            cycles: 1,
            enabled: false,
            played_last: None,
        }
    }
}

impl Output {
    fn dac(v: f64) -> f64 {
        let q = 2.0 / 16_384.0;
        ((v.clamp(-1.0, 1.0) / q).round() * q).clamp(-1.0, 1.0)
    }

    /// The DAC voltage while holding.
    fn level(&self) -> f64 {
        if !self.enabled {
            return 0.0;
        }
        let sample = self.played_last.unwrap_or(self.table[0]);
        Self::dac(sample * self.amplitude + self.offset)
    }
}

/// The board's state, shared by all connections.
pub struct Board {
    pub(super) config: EmulatorConfig,
    stage: SimStage,
    outputs: [Output; 2],
    decimation: u32,
    binary: bool,
    order: ByteOrder,
    armed: bool,
    trigger_source: String,
    triggered: bool,
    fill_at: Option<Instant>,
    buffers: [Vec<f32>; 2],
    errors: VecDeque<(i32, String)>,
    /// The IEEE 488.2 standard event status register (`*ESR?` reads and clears it).
    esr: u8,
    /// Its enable mask (`*ESE`): which events set the status byte's ESB bit.
    ese: u8,
    pub(super) faults: Vec<Fault>,
    started: Instant,
    plant_s: f64,
    record: VecDeque<Played>,
    commands: u64,
    last_level_v: [f64; 2],
    checked_samples: u64,
    violations: Vec<String>,
    previous_v: [f64; 2],
    /// The newest ADC samples of each input (for `DATA:LAT:N?`).
    recent: [VecDeque<f32>; 2],
    /// When the plant last moved on a host-loop read (fast mode).
    last_read: Option<Instant>,
}

/// Played waveforms the board keeps for inspection (the checks cover all of them).
pub const RECORD_KEEP: usize = 64;

/// The error queue's length (the oldest are kept; the last says it overflowed).
pub const ERROR_QUEUE_LEN: usize = 64;

/// Status byte: the error queue is not empty.
pub const STB_ERROR_QUEUE: u8 = 0x04;
/// Status byte: an enabled standard event is set (ESB).
pub const STB_EVENT_SUMMARY: u8 = 0x20;
/// Standard event: operation complete (`*OPC`).
pub const ESR_OPERATION_COMPLETE: u8 = 0x01;
/// Standard event: a query error (−400 … −499).
pub const ESR_QUERY_ERROR: u8 = 0x04;
/// Standard event: a device-specific error (−300 … −399).
pub const ESR_DEVICE_ERROR: u8 = 0x08;
/// Standard event: an execution error (−200 … −299).
pub const ESR_EXECUTION_ERROR: u8 = 0x10;
/// Standard event: a command error (−100 … −199).
pub const ESR_COMMAND_ERROR: u8 = 0x20;

impl Board {
    /// A board on its own (the emulator wraps one; the fuzzer drives one directly).
    pub fn new(config: EmulatorConfig) -> Result<Self, EmulatorError> {
        let stage = SimStage::new(config.stage.clone())?;
        Ok(Self {
            config,
            stage,
            outputs: [Output::default(), Output::default()],
            decimation: 1,
            binary: false,
            order: ByteOrder::Big,
            armed: false,
            trigger_source: "DISABLED".into(),
            triggered: false,
            fill_at: None,
            buffers: [Vec::new(), Vec::new()],
            errors: VecDeque::new(),
            esr: 0,
            ese: 0,
            faults: Vec::new(),
            started: Instant::now(),
            plant_s: 0.0,
            record: VecDeque::new(),
            commands: 0,
            last_level_v: [0.0; 2],
            checked_samples: 0,
            violations: Vec::new(),
            previous_v: [0.0; 2],
            recent: [VecDeque::new(), VecDeque::new()],
            last_read: None,
        })
    }

    /// The last [`RECORD_KEEP`] bursts and level changes played, as amplifier volts.
    pub fn record(&self) -> impl Iterator<Item = &Played> {
        self.record.iter()
    }

    /// The amplifier voltages the outputs hold now.
    pub fn amplifier_v(&self) -> [f64; 2] {
        let w = &self.config.wiring;
        let (ox, oy) = (usize::from(w.out_x - 1), usize::from(w.out_y - 1));
        [
            w.amplifier_v(self.outputs[ox].level()),
            w.amplifier_v(self.outputs[oy].level()),
        ]
    }

    /// Whether each output is enabled (X, Y).
    pub fn outputs_enabled(&self) -> [bool; 2] {
        let w = &self.config.wiring;
        [
            self.outputs[usize::from(w.out_x - 1)].enabled,
            self.outputs[usize::from(w.out_y - 1)].enabled,
        ]
    }

    /// Commands handled so far.
    pub fn commands(&self) -> u64 {
        self.commands
    }

    /// Amplifier samples checked so far (every one ever played or held).
    pub fn checked_samples(&self) -> u64 {
        self.checked_samples
    }

    /// Every sample played that left the wiring's amplifier range or stepped faster than
    /// its slew limit (one DAC step of slack for quantisation), described; the first 100.
    pub fn violations(&self) -> &[String] {
        &self.violations
    }

    /// Checks and keeps one played waveform.
    fn push_played(&mut self, p: Played) {
        let w = &self.config.wiring;
        let lsb = w.amplifier_gain_v_per_v * 2.0 / 16_384.0;
        let max_step = w.slew_v_per_s / w.sample_rate_hz() + 1.5 * lsb;
        for axis in 0..2 {
            for (i, &v) in p.amplifier_v[axis].iter().enumerate() {
                let problem = if v < w.amplifier_min_v - lsb || v > w.amplifier_max_v + lsb {
                    Some(format!("{v:.3} V out of range"))
                } else if (v - self.previous_v[axis]).abs() > max_step {
                    Some(format!(
                        "step of {:.3} V in one sample",
                        v - self.previous_v[axis]
                    ))
                } else {
                    None
                };
                if let Some(what) = problem
                    && self.violations.len() < 100
                {
                    self.violations.push(format!(
                        "axis {axis}, sample {} of waveform {}: {what}",
                        i, self.checked_samples
                    ));
                }
                self.previous_v[axis] = v;
            }
        }
        self.checked_samples += p.amplifier_v[0].len() as u64;
        if self.record.len() == RECORD_KEEP {
            self.record.pop_front();
        }
        self.record.push_back(p);
    }

    fn push_error(&mut self, code: i32, text: impl Into<String>) {
        if self.errors.len() < ERROR_QUEUE_LEN {
            self.errors.push_back((code, text.into()));
        } else if let Some(last) = self.errors.back_mut() {
            // A full queue's last entry says so (SCPI-99, 21.8.1).
            *last = (-350, "Queue overflow".into());
        }
        // The error's class sets its event bit (IEEE 488.2, 11.5.1).
        self.esr |= match code {
            -199..=-100 => ESR_COMMAND_ERROR,
            -299..=-200 => ESR_EXECUTION_ERROR,
            -399..=-300 => ESR_DEVICE_ERROR,
            -499..=-400 => ESR_QUERY_ERROR,
            _ => 0,
        };
    }

    /// The status byte (`*STB?`): bit 2 when the error queue holds an error (SCPI-99's
    /// error/event queue summary, which Red Pitaya's `check_error` tests), bit 5 (ESB)
    /// when an enabled standard event is set.
    pub fn status_byte(&self) -> u8 {
        let mut stb = 0;
        if !self.errors.is_empty() {
            stb |= STB_ERROR_QUEUE;
        }
        if self.esr & self.ese != 0 {
            stb |= STB_EVENT_SUMMARY;
        }
        stb
    }

    /// Errors waiting in the queue.
    pub fn error_count(&self) -> usize {
        self.errors.len()
    }

    fn note_levels(&mut self) {
        let now = self.amplifier_v();
        if now != self.last_level_v {
            self.push_played(Played {
                amplifier_v: [vec![now[0]], vec![now[1]]],
            });
            self.last_level_v = now;
        }
    }

    fn fs(&self) -> f64 {
        super::super::BASE_CLOCK_HZ / f64::from(self.decimation.max(1))
    }

    /// Runs the plant holding the present levels for `seconds`.
    fn hold(&mut self, seconds: f64) {
        let n = (seconds * self.config.stage.sample_rate_hz).round() as usize;
        if n == 0 {
            return;
        }
        let v = self.amplifier_v();
        let mut m = Measurement::with_capacity(n.min(1 << 16));
        let mut left = n;
        while left > 0 {
            let k = left.min(1 << 16);
            let _ = self.stage.run_block(&vec![v[0]; k], &vec![v[1]; k], &mut m);
            self.remember(&m.x_um, &m.y_um);
            left -= k;
        }
        self.plant_s += n as f64 / self.config.stage.sample_rate_hz;
    }

    /// Keeps the newest ADC samples of what the sensor saw.
    fn remember(&mut self, x_um: &[f64], y_um: &[f64]) {
        let w = &self.config.wiring;
        let q = 2.0 / 16_384.0;
        let adc = |um: f64| ((w.sensor_v(um).clamp(-1.0, 1.0) / q).round() * q) as f32;
        let (ix, iy) = (usize::from(w.in_x - 1), usize::from(w.in_y - 1));
        for (input, values) in [(ix, x_um), (iy, y_um)] {
            let keep = &mut self.recent[input];
            for &v in values.iter().rev().take(SEGMENT_LEN).rev() {
                if keep.len() == SEGMENT_LEN {
                    keep.pop_front();
                }
                keep.push_back(adc(v));
            }
        }
    }

    /// In real time, brings the plant up to the wall clock (at most 1 s at a time).
    fn catch_up(&mut self) {
        if self.config.real_time {
            let wall = self.started.elapsed().as_secs_f64();
            if wall > self.plant_s {
                let lag = (wall - self.plant_s).min(1.0);
                self.hold(lag);
                self.plant_s = self.plant_s.max(wall);
            }
        }
    }

    /// Plays one burst on every enabled burst output (or holds, for `NOW`) and fills the
    /// acquisition buffers with what the sensor saw.
    fn acquire(&mut self, play: bool) {
        let fs = self.fs();
        let n = SEGMENT_LEN;
        let w = self.config.wiring.clone();
        let mut amp = [vec![0.0; n], vec![0.0; n]];
        for (axis, out) in [usize::from(w.out_x - 1), usize::from(w.out_y - 1)]
            .into_iter()
            .enumerate()
        {
            let o = &self.outputs[out];
            let held = w.amplifier_v(o.level());
            let burst_len = if play && o.enabled && o.burst {
                ((f64::from(o.cycles) * fs / o.freq_hz).round() as usize).min(n)
            } else {
                0
            };
            for (i, a) in amp[axis].iter_mut().enumerate() {
                *a = if i < burst_len {
                    let idx =
                        ((i as f64 * o.freq_hz * SEGMENT_LEN as f64 / fs) as usize) % SEGMENT_LEN;
                    w.amplifier_v(Output::dac(o.table[idx] * o.amplitude + o.offset))
                } else if burst_len > 0 {
                    let last = ((burst_len - 1) as f64 * o.freq_hz * SEGMENT_LEN as f64 / fs)
                        as usize
                        % SEGMENT_LEN;
                    w.amplifier_v(Output::dac(o.table[last] * o.amplitude + o.offset))
                } else {
                    held
                };
            }
            if burst_len > 0 {
                let last = ((burst_len - 1) as f64 * o.freq_hz * SEGMENT_LEN as f64 / fs) as usize
                    % SEGMENT_LEN;
                let value = o.table[last];
                self.outputs[out].played_last = Some(value);
            }
        }
        // The plant runs at its own rate; acquisition sample i sees the plant at i / fs.
        let plant_fs = self.config.stage.sample_rate_hz;
        let plant_n = ((n as f64) * plant_fs / fs).round() as usize;
        let drive = |axis: usize| -> Vec<f64> {
            (0..plant_n)
                .map(|k| amp[axis][((k as f64 * fs / plant_fs) as usize).min(n - 1)])
                .collect()
        };
        let (dx, dy) = (drive(0), drive(1));
        let mut m = Measurement::with_capacity(plant_n);
        let _ = self.stage.run_block(&dx, &dy, &mut m);
        self.remember(&m.x_um, &m.y_um);
        self.last_read = Some(Instant::now());
        self.plant_s += plant_n as f64 / plant_fs;
        let adc = |um: f64| -> f32 {
            let q = 2.0 / 16_384.0;
            ((w.sensor_v(um).clamp(-1.0, 1.0) / q).round() * q) as f32
        };
        let sample = |v: &[f64], i: usize| {
            v[((i as f64 * plant_fs / fs) as usize).min(v.len().saturating_sub(1))]
        };
        let xs: Vec<f32> = (0..n).map(|i| adc(sample(&m.x_um, i))).collect();
        let ys: Vec<f32> = (0..n).map(|i| adc(sample(&m.y_um, i))).collect();
        let (ix, iy) = (usize::from(w.in_x - 1), usize::from(w.in_y - 1));
        self.buffers[ix] = xs;
        self.buffers[iy] = ys;
        if play {
            self.push_played(Played { amplifier_v: amp });
            self.last_level_v = self.amplifier_v();
        }
        self.triggered = true;
        self.armed = false;
        let duration = Duration::from_secs_f64(n as f64 / fs);
        self.fill_at = Some(if self.config.real_time {
            Instant::now() + duration
        } else {
            Instant::now()
        });
    }
}
