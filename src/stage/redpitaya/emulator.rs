//! A Red Pitaya SCPI server in software, backed by the simulated stage: 14-bit DACs on
//! ±1 V → the amplifier gain of the session → [`SimStage`] (amplifier, PZT, modes,
//! sensor) → the sensor scale → 14-bit ADCs on ±1 V. It serves the command subset the
//! driver uses (see the module above), in short or long form and any case, several
//! commands per packet or one split across packets, with an error queue, ASCII and binary
//! data replies, per-command latency, acquisitions that take the time they would take
//! (unless `real_time` is off, for fast tests), and injectable faults. It records every
//! waveform it plays, as amplifier volts, so tests can prove nothing out of range or over
//! the slew limit was ever sent.
//!
//! Assumptions to confirm on a real board are listed in the README's hardware section:
//! the output holds a burst's last sample after the burst; an enabled output with a
//! table but no burst yet sits at the table's first sample; `ACQ:TRIG:DLY 8192` puts the
//! trigger at the start of the returned buffer.

use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use super::scpi::{self, ByteOrder, Parsed};
use super::{RedPitayaConfig, SEGMENT_LEN};
use crate::stage::{Measurement, SimStage, SimStageConfig, Stage};

/// A one-shot fault for the next connection activity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fault {
    /// Close the connection after this many further commands.
    DropAfter(usize),
    /// Hold the next query's reply for this long.
    DelayNextReply(Duration),
    /// Answer the next query with a garbage line.
    GarbageNextReply,
    /// Ignore the next generator trigger.
    LoseNextTrigger,
}

/// How the emulator behaves.
#[derive(Debug, Clone)]
pub struct EmulatorConfig {
    /// The plant.
    pub stage: SimStageConfig,
    /// The analog chain around the board (amplifier gain, sensor scale): the same values
    /// the driver's session holds.
    pub wiring: RedPitayaConfig,
    /// Delay before each command is handled.
    pub latency: Duration,
    /// Acquisitions and idle time take wall-clock time (off: as fast as possible).
    pub real_time: bool,
}

/// One played burst (or level change), as the amplifier voltages it commanded.
#[derive(Debug, Clone, PartialEq)]
pub struct Played {
    /// X and Y amplifier voltages, one per sample.
    pub amplifier_v: [Vec<f64>; 2],
}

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
    config: EmulatorConfig,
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
    faults: Vec<Fault>,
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

impl Board {
    /// A board on its own (the emulator wraps one; the fuzzer drives one directly).
    pub fn new(config: EmulatorConfig) -> Result<Self, String> {
        let stage = SimStage::new(config.stage.clone()).map_err(|e| format!("{e:?}"))?;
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
        if self.errors.len() < 64 {
            self.errors.push_back((code, text.into()));
        }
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
        super::BASE_CLOCK_HZ / f64::from(self.decimation.max(1))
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

    /// Handles one received line (`;`-separated commands); returns the replies.
    pub fn handle_line(&mut self, line: &str) -> Vec<Vec<u8>> {
        scpi::split_commands(line)
            .filter_map(scpi::parse)
            .filter_map(|p| self.handle(&p))
            .collect()
    }

    /// Handles one command; returns the reply bytes of a query.
    fn handle(&mut self, p: &Parsed) -> Option<Vec<u8>> {
        self.commands += 1;
        self.catch_up();
        let ch = p.channel.map(|c| usize::from(c.clamp(1, 2)) - 1);
        let arg = p.args.trim().to_ascii_uppercase();
        let number = || p.args.trim().parse::<f64>().ok();
        let text = |s: String| Some(s.into_bytes());
        macro_rules! bad {
            ($code:expr, $msg:expr) => {{
                self.push_error($code, $msg);
                return None;
            }};
        }
        match (p.header.as_str(), p.query) {
            ("*IDN", true) => text("REDPITAYA,INSTR2020,0,piezo-workbench emulator".into()),
            ("*RST", false) | ("GEN:RST", false) => {
                self.outputs = [Output::default(), Output::default()];
                self.note_levels();
                None
            }
            ("SYST:ERR", true) => {
                let (code, msg) = self.errors.pop_front().unwrap_or((0, "No error".into()));
                text(format!("{code},\"{msg}\""))
            }
            ("ACQ:RST", false) => {
                self.armed = false;
                self.triggered = false;
                self.fill_at = None;
                None
            }
            ("ACQ:DEC", false) => match number() {
                Some(d) if (1.0..=65_536.0).contains(&d) && d.fract() == 0.0 => {
                    self.decimation = d as u32;
                    None
                }
                _ => bad!(-222, format!("ACQ:DEC {}: data out of range", p.args)),
            },
            ("ACQ:DEC", true) => text(self.decimation.to_string()),
            ("ACQ:DATA:FORM", false) => match arg.as_str() {
                "BIN" => {
                    self.binary = true;
                    None
                }
                "ASCII" => {
                    self.binary = false;
                    None
                }
                _ => bad!(
                    -224,
                    format!("ACQ:DATA:FORMAT {}: illegal parameter", p.args)
                ),
            },
            ("ACQ:DATA:FORM", true) => text(if self.binary { "BIN" } else { "ASCII" }.into()),
            ("ACQ:DATA:UNIT", false) => match arg.as_str() {
                "VOLTS" => None,
                _ => bad!(
                    -224,
                    format!("ACQ:DATA:UNITS {}: only VOLTS is emulated", p.args)
                ),
            },
            ("ACQ:DATA:UNIT", true) => text("VOLTS".into()),
            ("ACQ:DATA:BYTE:ORD", false) => match arg.as_str() {
                "BEND" => {
                    self.order = ByteOrder::Big;
                    None
                }
                "LEND" => {
                    self.order = ByteOrder::Little;
                    None
                }
                _ => bad!(
                    -224,
                    format!("ACQ:DATA:BYTE:ORDER {}: illegal parameter", p.args)
                ),
            },
            ("ACQ:TRIG:DLY", false) => None,
            ("ACQ:STAR", false) => {
                self.armed = true;
                self.triggered = false;
                self.fill_at = None;
                None
            }
            ("ACQ:STOP", false) => {
                self.armed = false;
                None
            }
            ("ACQ:TRIG", false) => {
                self.trigger_source = arg.clone();
                if arg == "NOW" && self.armed {
                    self.acquire(false);
                }
                None
            }
            ("ACQ:TRIG:STAT", true) => text(if self.triggered { "TD" } else { "WAIT" }.into()),
            ("ACQ:TRIG:FILL", true) => {
                let full = self.fill_at.is_some_and(|t| Instant::now() >= t);
                text(if full { "1" } else { "0" }.into())
            }
            ("ACQ:SOUR:DATA", true) => {
                let Some(c) = ch else {
                    bad!(-113, "ACQ:SOUR<n>:DATA? needs a channel")
                };
                if let Some(t) = self.fill_at {
                    let now = Instant::now();
                    if t > now {
                        std::thread::sleep(t - now);
                    }
                }
                let data = &self.buffers[c];
                if data.is_empty() {
                    bad!(-200, "no acquisition to read");
                }
                if self.binary {
                    let mut b = scpi::encode_block(data, self.order);
                    b.extend_from_slice(scpi::TERMINATOR);
                    Some(b)
                } else {
                    text(scpi::format_list(data))
                }
            }
            ("SOUR:VOLT:OFFS", true) => {
                let Some(c) = ch else {
                    bad!(-113, "SOUR<n>:VOLT:OFFS? needs a channel")
                };
                text(format!("{}", self.outputs[c].offset))
            }
            ("ACQ:SOUR:DATA:LAT:N", true) => {
                let Some(c) = ch else {
                    bad!(-113, "ACQ:SOUR<n>:DATA:LAT:N? needs a channel")
                };
                let Some(n) = number().filter(|n| *n >= 1.0 && *n <= SEGMENT_LEN as f64) else {
                    bad!(
                        -222,
                        format!(
                            "ACQ:SOUR<n>:DATA:LAT:N? {}: expected 1 to {SEGMENT_LEN}",
                            p.args
                        )
                    )
                };
                if !self.config.real_time {
                    // As fast as possible, the plant moves only while a host loop holds a
                    // level: by the wall time since the last read (at most 1 s).
                    let since = self
                        .last_read
                        .map_or(0.0, |t| t.elapsed().as_secs_f64().min(1.0));
                    self.hold(since);
                }
                self.last_read = Some(Instant::now());
                let keep = &self.recent[c];
                if keep.is_empty() {
                    bad!(-200, "no samples acquired yet");
                }
                let n = (n as usize).min(keep.len());
                let data: Vec<f32> = keep.iter().skip(keep.len() - n).copied().collect();
                if self.binary {
                    let mut b = scpi::encode_block(&data, self.order);
                    b.extend_from_slice(scpi::TERMINATOR);
                    Some(b)
                } else {
                    text(scpi::format_list(&data))
                }
            }
            ("SOUR:FUNC", false) => {
                if ch.is_none() {
                    bad!(-113, "SOUR<n>:FUNC needs a channel");
                }
                None
            }
            ("SOUR:VOLT", false)
            | ("SOUR:VOLT:OFFS", false)
            | ("SOUR:FREQ:FIX", false)
            | ("SOUR:BURS:NCYC", false) => {
                let (Some(c), Some(v)) = (ch, number()) else {
                    bad!(
                        -222,
                        format!("{} {}: needs a channel and a number", p.header, p.args)
                    )
                };
                let o = &mut self.outputs[c];
                match p.header.as_str() {
                    "SOUR:VOLT" => o.amplitude = v.clamp(0.0, 1.0),
                    "SOUR:VOLT:OFFS" => o.offset = v.clamp(-1.0, 1.0),
                    "SOUR:FREQ:FIX" => o.freq_hz = v.max(1e-3),
                    _ => o.cycles = v.max(1.0) as u32,
                }
                self.note_levels();
                None
            }
            ("SOUR:BURS:STAT", false) => {
                let Some(c) = ch else {
                    bad!(-113, "SOUR<n>:BURS:STAT needs a channel")
                };
                self.outputs[c].burst = arg == "BURST" || arg == "ON";
                None
            }
            ("SOUR:TRAC:DATA:DATA", false) => {
                let Some(c) = ch else {
                    bad!(-113, "SOUR<n>:TRAC:DATA:DATA needs a channel")
                };
                match scpi::parse_list(&p.args) {
                    Ok(v)
                        if !v.is_empty()
                            && v.len() <= SEGMENT_LEN
                            && v.iter().all(|x| x.abs() <= 1.0) =>
                    {
                        let n = v.len();
                        // Shorter tables are stretched over the buffer, as the board does.
                        self.outputs[c].table = (0..SEGMENT_LEN)
                            .map(|i| f64::from(v[i * n / SEGMENT_LEN]))
                            .collect();
                        self.outputs[c].played_last = None;
                        self.note_levels();
                        None
                    }
                    Ok(v) => bad!(
                        -222,
                        format!(
                            "waveform of {} values: expected 1 to {SEGMENT_LEN} values within ±1 V",
                            v.len()
                        )
                    ),
                    Err(e) => bad!(-222, format!("waveform: {e}")),
                }
            }
            ("SOUR:TRIG:INT", false) => {
                if let Some(i) = self
                    .faults
                    .iter()
                    .position(|f| *f == Fault::LoseNextTrigger)
                {
                    self.faults.remove(i);
                    return None;
                }
                if self.armed && self.trigger_source.starts_with("AWG") {
                    self.acquire(true);
                } else {
                    // Generator fired without an armed acquisition: the plant still moves.
                    let armed = self.armed;
                    self.acquire(true);
                    self.triggered = armed && self.triggered;
                }
                None
            }
            ("OUTP:STAT", false) => {
                let Some(c) = ch else {
                    bad!(-113, "OUTPUT<n>:STATE needs a channel")
                };
                self.outputs[c].enabled = arg == "ON" || arg == "1";
                if !self.outputs[c].enabled {
                    self.outputs[c].played_last = None;
                }
                self.note_levels();
                None
            }
            ("OUTP:STAT", true) => {
                let Some(c) = ch else {
                    bad!(-113, "OUTPUT<n>:STATE? needs a channel")
                };
                text(if self.outputs[c].enabled { "ON" } else { "OFF" }.into())
            }
            _ => {
                let q = if p.query { "?" } else { "" };
                bad!(-113, format!("undefined header {}{q}", p.header))
            }
        }
    }
}

/// A running emulator.
pub struct Emulator {
    /// The address it listens on.
    pub addr: SocketAddr,
    board: Arc<Mutex<Board>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Emulator {
    /// Binds (`127.0.0.1:0` picks a free port) and serves connections on a thread each.
    pub fn start(bind: &str, config: EmulatorConfig) -> Result<Self, String> {
        let listener =
            TcpListener::bind(bind).map_err(|e| format!("cannot listen on {bind}: {e}"))?;
        let addr = listener.local_addr().map_err(|e| e.to_string())?;
        listener.set_nonblocking(true).map_err(|e| e.to_string())?;
        let board = Arc::new(Mutex::new(Board::new(config)?));
        let stop = Arc::new(AtomicBool::new(false));
        let (b, s) = (board.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("rp-emulator".into())
            .spawn(move || {
                while !s.load(Ordering::Relaxed) {
                    match listener.accept() {
                        Ok((stream, _)) => {
                            let (b, s) = (b.clone(), s.clone());
                            let _ = std::thread::Builder::new()
                                .name("rp-emulator-conn".into())
                                .spawn(move || serve(stream, &b, &s));
                        }
                        Err(_) => std::thread::sleep(Duration::from_millis(5)),
                    }
                }
            })
            .map_err(|e| e.to_string())?;
        Ok(Self {
            addr,
            board,
            stop,
            thread: Some(thread),
        })
    }

    /// The board's state (record, outputs).
    pub fn board(&self) -> MutexGuard<'_, Board> {
        self.board
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Arms a one-shot fault.
    pub fn inject(&self, fault: Fault) {
        self.board().faults.push(fault);
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn lock(board: &Mutex<Board>) -> MutexGuard<'_, Board> {
    board
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Serves one connection until it closes, the emulator stops or a fault drops it.
fn serve(mut stream: TcpStream, board: &Mutex<Board>, stop: &AtomicBool) {
    let _ = stream.set_read_timeout(Some(Duration::from_millis(50)));
    let _ = stream.set_nodelay(true);
    let mut pending: Vec<u8> = Vec::new();
    let mut buf = vec![0u8; 1 << 16];
    while !stop.load(Ordering::Relaxed) {
        match stream.read(&mut buf) {
            Ok(0) => return,
            Ok(n) => pending.extend_from_slice(&buf[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(_) => return,
        }
        while let Some(i) = pending.windows(2).position(|w| w == scpi::TERMINATOR) {
            let line: Vec<u8> = pending.drain(..i + 2).take(i).collect();
            let line = String::from_utf8_lossy(&line).into_owned();
            for command in scpi::split_commands(&line) {
                let Some(parsed) = scpi::parse(command) else {
                    continue;
                };
                let latency = lock(board).config.latency;
                if !latency.is_zero() {
                    std::thread::sleep(latency);
                }
                let mut b = lock(board);
                // Faults armed for this connection's next activity.
                let mut drop_now = false;
                for f in &mut b.faults {
                    if let Fault::DropAfter(n) = f {
                        if *n == 0 {
                            drop_now = true;
                        } else {
                            *n -= 1;
                        }
                    }
                }
                if drop_now {
                    b.faults.retain(|f| !matches!(f, Fault::DropAfter(0)));
                    return;
                }
                let reply = b.handle(&parsed);
                let Some(mut reply) = reply else { continue };
                let mut delay = None;
                if let Some(i) = b
                    .faults
                    .iter()
                    .position(|f| matches!(f, Fault::DelayNextReply(_)))
                    && let Fault::DelayNextReply(d) = b.faults.remove(i)
                {
                    delay = Some(d);
                }
                if let Some(i) = b.faults.iter().position(|f| *f == Fault::GarbageNextReply) {
                    b.faults.remove(i);
                    reply = b"\x15garbage\x7f".to_vec();
                }
                drop(b);
                if let Some(d) = delay {
                    std::thread::sleep(d);
                }
                if !reply.ends_with(scpi::TERMINATOR) {
                    reply.extend_from_slice(scpi::TERMINATOR);
                }
                if stream.write_all(&reply).is_err() {
                    return;
                }
            }
        }
    }
}
