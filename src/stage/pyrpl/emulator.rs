//! `emulate --pyrpl`: a PyRPL board on a socket. It serves the monitor protocol over
//! the [`BoardRig`] (PyRPL's modules in fixed point, closed on the simulated stage
//! through the session's wiring), with the SCPI emulator's injectable faults.
//!
//! Time: in real time a thread steps the rig with the wall clock, as a board runs
//! whatever the host does. Otherwise (`--fast`) the rig advances only with the link:
//! each request by the time it would take on a 100 Mbit/s LAN (100 µs plus the words'
//! transfer), and a read of the scope's control register while it records by the rest
//! of the acquisition (as if the host had waited for it). The fast mode gives the same
//! figures on every run.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use super::monitor::{self, Command, MonitorError, RegisterBus};
use super::registers::scope;
use super::rig::BoardRig;
use crate::stage::SimStageConfig;
use crate::stage::redpitaya::RedPitayaConfig;
use crate::stage::redpitaya::emulator::{EmulatorError, Fault, accept_thread, listen};

/// How the board emulator behaves.
#[derive(Debug, Clone)]
pub struct PyrplEmulatorConfig {
    /// The plant.
    pub stage: SimStageConfig,
    /// The analog chain around the board: the session's `hardware` section.
    pub wiring: RedPitayaConfig,
    /// Clock cycles per emulator step (the twin runs at 125 MHz / this).
    pub cycles_per_step: u32,
    /// Step with the wall clock (off: with the link; see the module's doc).
    pub real_time: bool,
}

/// The emulator's default step: 1000 cycles, the twin at 125 kHz.
pub const DEFAULT_CYCLES_PER_STEP: u32 = 1000;

/// Simulated time a request costs in fast mode, s (a LAN round trip).
const REQUEST_S: f64 = 100e-6;

/// Simulated time a word costs in fast mode, s (4 bytes at 100 Mbit/s).
const WORD_S: f64 = 0.32e-6;

struct Shared {
    rig: BoardRig,
    faults: Vec<Fault>,
    /// Fractional steps owed to the rig in fast mode.
    owed_steps: f64,
    /// What the rig's last fault was.
    last_fault: Option<String>,
}

impl Shared {
    fn advance(&mut self, steps: u64) {
        if steps == 0 {
            return;
        }
        if let Err(e) = self.rig.run(steps) {
            // The rig has disarmed the board and ramped the stage to 0 V.
            self.last_fault = Some(e.to_string());
        }
    }
}

fn lock(shared: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    shared
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A running board emulator.
pub struct PyrplEmulator {
    /// The address it listens on.
    pub addr: SocketAddr,
    shared: Arc<Mutex<Shared>>,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl PyrplEmulator {
    /// Binds (`127.0.0.1:0` picks a free port) and serves connections, one thread each.
    pub fn start(bind: &str, config: PyrplEmulatorConfig) -> Result<Self, EmulatorError> {
        let (listener, addr) = listen(bind)?;
        let rig = BoardRig::new(config.stage, config.wiring, config.cycles_per_step)?;
        let dt_s = rig.dt_s();
        let shared = Arc::new(Mutex::new(Shared {
            rig,
            faults: Vec::new(),
            owed_steps: 0.0,
            last_fault: None,
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        let sh = shared.clone();
        let real_time = config.real_time;
        let st = stop.clone();
        threads.push(accept_thread(
            listener,
            stop.clone(),
            "pyrpl-emulator",
            move |stream| connection(stream, sh.clone(), st.clone(), real_time, dt_s),
        )?);
        if real_time {
            let (sh, st) = (shared.clone(), stop.clone());
            let clock = std::thread::Builder::new()
                .name("pyrpl-emulator-clock".into())
                .spawn(move || {
                    let start = Instant::now();
                    let mut done = 0u64;
                    while !st.load(Ordering::Relaxed) {
                        std::thread::sleep(Duration::from_millis(1));
                        let due = (start.elapsed().as_secs_f64() / dt_s) as u64;
                        lock(&sh).advance(due.saturating_sub(done));
                        done = due.max(done);
                    }
                })
                .map_err(|e| EmulatorError::Thread(e.to_string()))?;
            threads.push(clock);
        }
        Ok(Self {
            addr,
            shared,
            stop,
            threads,
        })
    }

    /// Arms a one-shot fault for the link.
    pub fn inject(&self, fault: Fault) {
        lock(&self.shared).faults.push(fault);
    }

    /// Runs `f` on the rig (its board, the twin's state).
    pub fn with_rig<T>(&self, f: impl FnOnce(&mut BoardRig) -> T) -> T {
        f(&mut lock(&self.shared).rig)
    }

    /// The rig's last fault, if any.
    pub fn last_fault(&self) -> Option<String> {
        lock(&self.shared).last_fault.clone()
    }
}

impl Drop for PyrplEmulator {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// One connection's view of the board: the register map, with time and faults.
struct Link {
    shared: Arc<Mutex<Shared>>,
    real_time: bool,
    dt_s: f64,
    /// Set when the next answer is to be garbled.
    garble: Arc<AtomicBool>,
}

impl RegisterBus for Link {
    fn request(&mut self, _command: Command, words: usize) -> Result<(), MonitorError> {
        let mut delay = None;
        {
            let mut s = lock(&self.shared);
            let mut drop_now = false;
            for f in &mut s.faults {
                if let Fault::DropAfter(n) = f {
                    if *n == 0 {
                        drop_now = true;
                    } else {
                        *n -= 1;
                    }
                }
            }
            if drop_now {
                s.faults.retain(|f| !matches!(f, Fault::DropAfter(0)));
                return Err(MonitorError::Io(std::io::Error::new(
                    std::io::ErrorKind::ConnectionAborted,
                    "the emulator dropped the connection (injected fault)",
                )));
            }
            if let Some(i) = s
                .faults
                .iter()
                .position(|f| matches!(f, Fault::DelayNextReply(_)))
                && let Fault::DelayNextReply(d) = s.faults.remove(i)
            {
                delay = Some(d);
            }
            if let Some(i) = s.faults.iter().position(|f| *f == Fault::GarbageNextReply) {
                s.faults.remove(i);
                self.garble.store(true, Ordering::Relaxed);
            }
            if !self.real_time {
                s.owed_steps += (REQUEST_S + words as f64 * WORD_S) / self.dt_s;
                let whole = s.owed_steps.floor();
                s.owed_steps -= whole;
                s.advance(whole as u64);
            }
        }
        if let Some(d) = delay {
            std::thread::sleep(d);
        }
        Ok(())
    }

    fn read(&mut self, address: u32) -> Result<u32, MonitorError> {
        let mut s = lock(&self.shared);
        if !self.real_time && address == scope::BASE + scope::CONTROL {
            // The host polls for the end of an acquisition: let it end.
            let cycles = s.rig.board.scope.cycles_to_go();
            let per_step = (self.dt_s / super::registers::CYCLE_S).round() as u64;
            if cycles > 0 && !s.rig.board.scope.trigger_lost() {
                s.advance(cycles.div_ceil(per_step.max(1)) + 1);
            }
        }
        s.rig.board.read(address)
    }

    fn write(&mut self, address: u32, value: u32) -> Result<(), MonitorError> {
        let mut s = lock(&self.shared);
        s.rig.board.write(address, value)?;
        if address == scope::BASE + scope::CONTROL
            && value & scope::ARMED != 0
            && let Some(i) = s.faults.iter().position(|f| *f == Fault::LoseNextTrigger)
        {
            s.faults.remove(i);
            s.rig.board.scope.lose_trigger();
        }
        Ok(())
    }
}

/// A stream whose next write loses its first byte's meaning when asked (a garbled
/// echo: the client must see that it is out of step).
struct Garbling<'a> {
    stream: &'a mut TcpStream,
    garble: Arc<AtomicBool>,
}

impl Read for Garbling<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.stream.read(buf)
    }
}

impl Write for Garbling<'_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if !buf.is_empty() && self.garble.swap(false, Ordering::Relaxed) {
            let mut bad = buf.to_vec();
            bad[0] ^= 0x55;
            return self.stream.write(&bad);
        }
        self.stream.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.stream.flush()
    }
}

fn connection(
    mut stream: TcpStream,
    shared: Arc<Mutex<Shared>>,
    stop: Arc<AtomicBool>,
    real_time: bool,
    dt_s: f64,
) {
    let _ = stream.set_nodelay(true);
    let garble = Arc::new(AtomicBool::new(false));
    let mut link = Link {
        shared,
        real_time,
        dt_s,
        garble: garble.clone(),
    };
    if stop.load(Ordering::Relaxed) {
        return;
    }
    let mut wrapped = Garbling {
        stream: &mut stream,
        garble,
    };
    // Until the client closes, the link fails or a fault drops it.
    let _ = monitor::serve(&mut wrapped, &mut link);
}
