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

mod board;
pub use board::{Board, RECORD_KEEP};

/// Why the emulator could not start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EmulatorError {
    /// The plant's configuration is invalid.
    #[error("invalid stage configuration: {0}")]
    Config(#[from] crate::validate::ConfigErrors),
    /// The address cannot be listened on.
    #[error("cannot listen on {bind}: {message}")]
    Listen {
        /// The address.
        bind: String,
        /// The system's reason.
        message: String,
    },
    /// The server thread could not start.
    #[error("could not start the server thread: {0}")]
    Thread(String),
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
    pub fn start(bind: &str, config: EmulatorConfig) -> Result<Self, EmulatorError> {
        let (listener, addr) = listen(bind)?;
        let board = Arc::new(Mutex::new(Board::new(config)?));
        let stop = Arc::new(AtomicBool::new(false));
        let (b, s) = (board.clone(), stop.clone());
        let thread = accept_thread(listener, stop.clone(), "rp-emulator", move |stream| {
            serve(stream, &b, &s)
        })?;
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

/// Binds `bind` for an emulator (non-blocking, so its accept loop can see a stop).
pub(crate) fn listen(bind: &str) -> Result<(TcpListener, SocketAddr), EmulatorError> {
    let io = |e: std::io::Error| EmulatorError::Listen {
        bind: bind.to_owned(),
        message: e.to_string(),
    };
    let listener = TcpListener::bind(bind).map_err(io)?;
    let addr = listener.local_addr().map_err(io)?;
    listener.set_nonblocking(true).map_err(io)?;
    Ok((listener, addr))
}

/// A thread that accepts connections on `listener` until `stop`, each served by
/// `handle` on a thread of its own.
pub(crate) fn accept_thread(
    listener: TcpListener,
    stop: Arc<AtomicBool>,
    name: &str,
    handle: impl Fn(TcpStream) + Clone + Send + 'static,
) -> Result<std::thread::JoinHandle<()>, EmulatorError> {
    let conn_name = format!("{name}-conn");
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((stream, _)) => {
                        let handle = handle.clone();
                        let _ = std::thread::Builder::new()
                            .name(conn_name.clone())
                            .spawn(move || handle(stream));
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(5)),
                }
            }
        })
        .map_err(|e| EmulatorError::Thread(e.to_string()))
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
