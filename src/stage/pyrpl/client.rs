//! The host's side of a PyRPL board (`pyrpl://HOST:PORT`): loads a loop, plays the
//! generators, records with the scope, and on any fault of the link or the board
//! reconnects and disarms it, so a failure leaves gains at zero and the outputs at 0 V.

use std::net::TcpStream;
use std::time::{Duration, Instant};

use super::iir::IirFormat;
use super::loader::{self, BoardLoop, LoadError};
use super::monitor::{MonitorClient, MonitorError};
use super::registers::{self, asg, dsp, dsp_base, scope, sign_extend, slot, to_word};
use crate::stage::redpitaya::RedPitayaConfig;

/// Why a board operation failed. Every one leaves the board disarmed (if it could be
/// reached again), which the message says.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BoardError {
    /// The address is not `pyrpl://HOST:PORT`.
    #[error("{0:?} is not a pyrpl://HOST:PORT address")]
    Address(String),
    /// The link failed.
    #[error("the PyRPL board at {address}: {message}; {after}")]
    Link {
        /// The board.
        address: String,
        /// What failed.
        message: String,
        /// What was done about it.
        after: String,
    },
    /// The loop was refused.
    #[error("{0}")]
    Load(#[from] LoadError),
    /// An acquisition did not end.
    #[error(
        "the scope's acquisition at {address} did not end within {waited_s:.1} s (a lost trigger?); {after}"
    )]
    Timeout {
        /// The board.
        address: String,
        /// How long the driver waited.
        waited_s: f64,
        /// What was done about it.
        after: String,
    },
}

/// `pyrpl://HOST:PORT` → `HOST:PORT` (the port defaults to the monitor's 2222).
pub fn parse_url(url: &str) -> Result<String, BoardError> {
    let rest = url
        .strip_prefix("pyrpl://")
        .ok_or_else(|| BoardError::Address(url.to_owned()))?;
    if rest.is_empty() || rest.contains('/') {
        return Err(BoardError::Address(url.to_owned()));
    }
    Ok(if rest.contains(':') {
        rest.to_owned()
    } else {
        format!("{rest}:{}", super::monitor::DEFAULT_PORT)
    })
}

/// A connected board.
pub struct PyrplBoard {
    address: String,
    client: Option<MonitorClient<TcpStream>>,
    /// The wiring around the board.
    pub wiring: RedPitayaConfig,
    /// The IIR's fixed point the loops are planned in.
    pub format: IirFormat,
}

/// One two-channel scope record, counts, in time order.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// The sample period, s.
    pub dt_s: f64,
    /// Channel 1 and channel 2.
    pub channels: [Vec<i64>; 2],
}

impl PyrplBoard {
    /// Connects to `address` (`HOST:PORT`) and disarms the board.
    pub fn connect(address: &str, wiring: RedPitayaConfig) -> Result<Self, BoardError> {
        let mut board = Self {
            address: address.to_owned(),
            client: None,
            wiring,
            format: IirFormat::PYRPL,
        };
        board.with_link(|bus| loader::disarm(bus).map_err(Into::into))?;
        Ok(board)
    }

    fn open(&self) -> Result<MonitorClient<TcpStream>, MonitorError> {
        let timeout = Duration::from_millis(self.wiring.timeout_ms.max(100));
        let addrs: Vec<_> = std::net::ToSocketAddrs::to_socket_addrs(&self.address)?.collect();
        let mut last = None;
        for a in addrs {
            match TcpStream::connect_timeout(&a, timeout) {
                Ok(s) => {
                    s.set_read_timeout(Some(timeout))?;
                    s.set_write_timeout(Some(timeout))?;
                    s.set_nodelay(true)?;
                    return Ok(MonitorClient::new(s));
                }
                Err(e) => last = Some(e),
            }
        }
        Err(MonitorError::Io(last.unwrap_or_else(|| {
            std::io::Error::new(std::io::ErrorKind::NotFound, "no address to connect to")
        })))
    }

    /// Runs `f` on the link (opening it if needed). On a failure the link is dropped,
    /// a fresh one opened and the board disarmed on it; the error says how that went.
    fn with_link<T>(
        &mut self,
        f: impl FnOnce(&mut MonitorClient<TcpStream>) -> Result<T, BoardError>,
    ) -> Result<T, BoardError> {
        let attempt = (|| {
            if self.client.is_none() {
                self.client = Some(
                    self.open()
                        .map_err(|e| self.link_error(&e, "not connected"))?,
                );
            }
            match &mut self.client {
                Some(c) => f(c),
                None => Err(self.link_error(
                    &MonitorError::Io(std::io::ErrorKind::NotConnected.into()),
                    "not connected",
                )),
            }
        })();
        match attempt {
            Ok(v) => Ok(v),
            Err(e) => {
                let after = self.recover();
                Err(match e {
                    BoardError::Link { message, .. } => BoardError::Link {
                        address: self.address.clone(),
                        message,
                        after,
                    },
                    BoardError::Timeout {
                        address, waited_s, ..
                    } => BoardError::Timeout {
                        address,
                        waited_s,
                        after,
                    },
                    other => other,
                })
            }
        }
    }

    fn link_error(&self, e: &MonitorError, after: &str) -> BoardError {
        BoardError::Link {
            address: self.address.clone(),
            message: e.to_string(),
            after: after.to_owned(),
        }
    }

    /// Drops the link, opens a fresh one, brings the stage down to rest and disarms the
    /// board; says what happened.
    fn recover(&mut self) -> String {
        self.client = None;
        match self.open() {
            Ok(mut c) => {
                // The loop on the board outlives the link: it takes the reference down
                // to rest along a smooth ramp, then everything is switched off.
                let ramped = ramp_reference_to_rest(&mut c);
                match loader::disarm(&mut c) {
                    Ok(()) => {
                        self.client = Some(c);
                        match ramped {
                            Ok(()) => "the reference was ramped to rest and the board disarmed (gains 0, outputs 0 V) on a fresh link".into(),
                            Err(e) => format!("the board was disarmed (gains 0, outputs 0 V) on a fresh link without a ramp ({e})"),
                        }
                    }
                    Err(e) => format!("disarming on a fresh link failed too: {e}"),
                }
            }
            Err(e) => format!("the board could not be reached again to disarm it: {e}"),
        }
    }

    /// Disarms the board: every gain 0, every module off the DACs (0 V out).
    pub fn disarm(&mut self) -> Result<(), BoardError> {
        self.with_link(|bus| loader::disarm(bus).map_err(Into::into))
    }

    /// The normal end of a run: the reference ramped to rest ([`RAMP_S`]) with the loop
    /// still running, then the board disarmed.
    pub fn park(&mut self) -> Result<(), BoardError> {
        self.with_link(|bus| {
            ramp_reference_to_rest(bus)?;
            loader::disarm(bus).map_err(Into::into)
        })
    }

    /// Loads `plan` (disarming first; see [`loader::load`]).
    pub fn load(&mut self, plan: &BoardLoop) -> Result<(), BoardError> {
        let format = self.format;
        self.with_link(|bus| loader::load(bus, plan, &format).map_err(Into::into))
    }

    /// Generator `channel` (0: asg0, 1: asg1) plays `offset + amplitude · sin(2π f t)`,
    /// counts, routed to `output_direct` (a [`dsp`] output code).
    pub fn play_sine(
        &mut self,
        channel: usize,
        freq_hz: f64,
        amplitude_counts: i64,
        offset_counts: i64,
        output_direct: u32,
    ) -> Result<(), BoardError> {
        let k = channel.min(1) as u32;
        let table: Vec<u32> = (0..asg::TABLE_LEN)
            .map(|i| {
                let v = (std::f64::consts::TAU * i as f64 / asg::TABLE_LEN as f64).sin();
                to_word((v * 8191.0).round() as i64, registers::SIGNAL_BITS)
            })
            .collect();
        // One table per period: the counter wraps at 2^30 and steps every 8 ns.
        let step = (freq_hz * (1u64 << 30) as f64 * registers::CYCLE_S).round() as u32;
        let amplitude = amplitude_counts.clamp(0, 1 << 13) as u32;
        let offset = to_word(offset_counts, registers::SIGNAL_BITS);
        self.with_link(|bus| {
            load_generator(bus, k, &table, (offset << 16) | amplitude, step)?;
            bus.write(dsp_base(slot::ASG0 + k) + dsp::OUTPUT_DIRECT, output_direct)?;
            start_generators(bus, [k == 0, k == 1], 1)?;
            Ok(())
        })
    }

    /// Runs `f` on the link's register map (see [`Self::with_link`]: a failure
    /// disarms the board).
    pub(super) fn with_bus<T>(
        &mut self,
        f: impl FnOnce(&mut MonitorClient<TcpStream>) -> Result<T, MonitorError>,
    ) -> Result<T, BoardError> {
        self.with_link(|bus| f(bus).map_err(Into::into))
    }

    /// Records the DSP signals `inputs` (slots) for 16 384 samples at 125 MHz /
    /// `decimation` (a power of two up to 65 536), waiting at most the record's length
    /// plus the link's timeout.
    ///
    /// The scope's channels take their inputs from the input selects of slots asg0 and
    /// asg1 (as in PyRPL); those are set here.
    pub fn record(&mut self, inputs: [u32; 2], decimation: u32) -> Result<Record, BoardError> {
        self.record_triggered(inputs, decimation, scope::TRIGGER_NOW, None)
    }

    /// [`Self::record`] triggered by `trigger_source` (a [`scope`] trigger code); once
    /// the scope is armed, `start` (if any) is written to the generators' configuration
    /// register (to start them, and with them a generator-triggered record).
    pub(super) fn record_triggered(
        &mut self,
        inputs: [u32; 2],
        decimation: u32,
        trigger_source: u32,
        start: Option<u32>,
    ) -> Result<Record, BoardError> {
        let decimation = decimation.clamp(1, 65_536).next_power_of_two();
        let dt_s = f64::from(decimation) * registers::CYCLE_S;
        let wait = Duration::from_secs_f64(dt_s * scope::LEN as f64)
            + Duration::from_millis(self.wiring.timeout_ms);
        let address = self.address.clone();
        self.with_link(|bus| {
            bus.write(dsp_base(slot::ASG0) + dsp::INPUT, inputs[0])?;
            bus.write(dsp_base(slot::ASG1) + dsp::INPUT, inputs[1])?;
            bus.write(scope::BASE + scope::DECIMATION, decimation)?;
            bus.write(scope::BASE + scope::TRIGGER_DELAY, scope::LEN as u32)?;
            bus.write(scope::BASE + scope::CONTROL, scope::RESET)?;
            bus.write(scope::BASE + scope::TRIGGER_SOURCE, trigger_source)?;
            bus.write(scope::BASE + scope::CONTROL, scope::ARMED)?;
            if let Some(config) = start {
                bus.write(asg::BASE + asg::CONFIG, config)?;
            }
            let start = Instant::now();
            while bus.read(scope::BASE + scope::CONTROL)? & scope::ARMED != 0 {
                if start.elapsed() > wait {
                    return Err(BoardError::Timeout {
                        address: address.clone(),
                        waited_s: start.elapsed().as_secs_f64(),
                        after: String::new(),
                    });
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            let trigger = bus.read(scope::BASE + scope::WRITE_POINTER_TRIGGER)? as usize;
            let mut channels = [Vec::new(), Vec::new()];
            for (k, base) in [scope::DATA_CH1, scope::DATA_CH2].into_iter().enumerate() {
                let raw = bus.reads(scope::BASE + base, scope::LEN)?;
                // PyRPL's order: the trace starts one after the pointer at the trigger.
                channels[k] = (0..scope::LEN)
                    .map(|i| {
                        sign_extend(raw[(trigger + 1 + i) % scope::LEN], registers::SIGNAL_BITS)
                    })
                    .collect();
            }
            Ok(Record { dt_s, channels })
        })
    }

    /// Reads one register (for reports and tests).
    pub fn read(&mut self, address: u32) -> Result<u32, BoardError> {
        self.with_link(|bus| bus.read(address).map_err(Into::into))
    }
}

impl From<MonitorError> for BoardError {
    fn from(e: MonitorError) -> Self {
        BoardError::Link {
            address: String::new(),
            message: e.to_string(),
            after: String::new(),
        }
    }
}

/// How long the ramp to rest takes, s (a raised cosine: no step to ring the modes).
pub const RAMP_S: f64 = 0.05;

/// Plays both generators once along a raised cosine from where each is to 0 counts
/// over [`RAMP_S`] (asg0 is the loaded loop's reference, so the loop takes the stage to
/// the sensor's zero, its rest at 0 V; in open-loop work the generators drive the DACs
/// themselves), and waits for them to end (by their own outputs, so a board that runs
/// faster or slower than the wall clock is waited for all the same).
fn ramp_reference_to_rest(bus: &mut MonitorClient<TcpStream>) -> Result<(), MonitorError> {
    let n = asg::TABLE_LEN;
    let config = bus.read(asg::BASE + asg::CONFIG)?;
    let mut which = [false; 2];
    for k in 0..2u32 {
        let from = sign_extend(
            bus.read(dsp_base(slot::ASG0 + k) + dsp::CURRENT_OUTPUT)?,
            registers::SIGNAL_BITS,
        );
        // A channel that is off and at 0 stays so.
        let on = (config >> (16 * k)) & asg::ZERO == 0;
        if !on && from == 0 {
            continue;
        }
        which[k as usize] = true;
        let table: Vec<u32> = (0..n)
            .map(|i| {
                let shape = 0.5 * (1.0 + (std::f64::consts::PI * i as f64 / (n - 1) as f64).cos());
                to_word((from as f64 * shape).round() as i64, registers::SIGNAL_BITS)
            })
            .collect();
        let step = ((1u64 << 30) as f64 * registers::CYCLE_S / RAMP_S).round() as u32;
        // Amplitude 1 (2^13), no offset: the output is the table.
        load_generator(bus, k, &table, 1 << 13, step)?;
    }
    start_generators(bus, which, asg::ONCE | 1)?;
    let deadline = Instant::now() + Duration::from_secs_f64(10.0 * RAMP_S + 1.0);
    loop {
        let mut at_rest = true;
        for k in 0..2u32 {
            let now = sign_extend(
                bus.read(dsp_base(slot::ASG0 + k) + dsp::CURRENT_OUTPUT)?,
                registers::SIGNAL_BITS,
            );
            at_rest &= now == 0;
        }
        if at_rest || Instant::now() > deadline {
            break;
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    // Let the loop settle at rest for a moment (each read is a step of time on an
    // emulator that follows the link).
    let settle = Instant::now() + Duration::from_secs_f64(RAMP_S);
    while Instant::now() < settle {
        bus.read(dsp_base(slot::ASG0) + dsp::CURRENT_OUTPUT)?;
        std::thread::sleep(Duration::from_micros(500));
    }
    Ok(())
}

/// Loads generator `k` (0: asg0, 1: asg1) with `table`, `scale` (the amplitude in bits
/// 0–13, the offset in 16–29) and `step` without a jump at its output: it holds its
/// present output (as an offset over a zero amplitude) while the table changes, then
/// sits in reset at the new table's first sample until [`start_generators`].
pub(super) fn load_generator(
    bus: &mut MonitorClient<TcpStream>,
    k: u32,
    table: &[u32],
    scale: u32,
    step: u32,
) -> Result<(), MonitorError> {
    let regs = asg::BASE + if k == 0 { 0 } else { asg::CHANNEL_B };
    let data = asg::BASE + if k == 0 { asg::TABLE_A } else { asg::TABLE_B };
    let shift = 16 * k;
    let now = bus.read(dsp_base(slot::ASG0 + k) + dsp::CURRENT_OUTPUT)? & 0x3FFF;
    bus.write(regs + asg::SCALE, now << 16)?;
    let config = bus.read(asg::BASE + asg::CONFIG)?;
    bus.write(
        asg::BASE + asg::CONFIG,
        (config & !(0xFFFF << shift)) | (asg::RESET << shift),
    )?;
    bus.writes(data, table)?;
    bus.write(regs + asg::COUNTER_WRAP, (1 << 30) - 1)?;
    bus.write(regs + asg::START_PHASE, 0)?;
    bus.write(regs + asg::COUNTER_STEP, step)?;
    bus.write(regs + asg::SCALE, scale)
}

/// Starts the generators marked in `which` in one write (so together), each with the
/// configuration `bits` (1: at once, periodic; add [`asg::ONCE`] to play the table once).
pub(super) fn start_generators(
    bus: &mut MonitorClient<TcpStream>,
    which: [bool; 2],
    bits: u32,
) -> Result<(), MonitorError> {
    let config = bus.read(asg::BASE + asg::CONFIG)?;
    bus.write(asg::BASE + asg::CONFIG, start_word(config, which, bits))
}

/// The configuration word that starts the channels marked in `which` with `bits` and
/// leaves the others as in `config`.
pub(super) fn start_word(config: u32, which: [bool; 2], bits: u32) -> u32 {
    let mut word = config;
    for (k, on) in which.into_iter().enumerate() {
        if on {
            let shift = 16 * k as u32;
            word = (word & !(0xFFFF << shift)) | (bits << shift);
        }
    }
    word
}
