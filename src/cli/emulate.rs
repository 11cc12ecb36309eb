//! `emulate`: the Red Pitaya SCPI emulator on a socket, until interrupted; with
//! `--pyrpl`, a PyRPL board (its monitor protocol, its PID, IIR, generator and scope
//! modules in fixed point) closed on the simulated stage.

use std::time::Duration;

use anyhow::{Result, anyhow};
use piezo_workbench::stage::redpitaya::emulator::{Emulator, EmulatorConfig};

use super::SessionOpt;

/// `emulate`: the Red Pitaya SCPI subset served from the simulated stage.
#[derive(Debug, clap::Args)]
pub struct EmulateArgs {
    /// Address to listen on (loopback unless told otherwise; port 0 picks one).
    #[arg(long, default_value = "127.0.0.1:5000")]
    pub bind: String,
    /// The plant and the wiring.
    #[command(flatten)]
    pub session: SessionOpt,
    /// Noise seed of the plant.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Delay before each command, ms.
    #[arg(long, default_value_t = 0.0)]
    pub latency_ms: f64,
    /// Do not wait out acquisitions in wall-clock time.
    #[arg(long)]
    pub fast: bool,
    /// Emulate a board running PyRPL's bitstream (the monitor protocol; default port
    /// 2222) instead of the SCPI server.
    #[arg(long)]
    pub pyrpl: bool,
    /// `--pyrpl`: clock cycles of 8 ns per emulator step (the twin runs at 125 MHz /
    /// this: 1000 gives 125 kHz).
    #[arg(long, default_value_t = piezo_workbench::stage::pyrpl::emulator::DEFAULT_CYCLES_PER_STEP)]
    pub cycles_per_step: u32,
}

/// Serves until the process is stopped.
pub fn run(args: &EmulateArgs) -> Result<()> {
    let (bind, seed, latency_ms, fast) = (&args.bind, args.seed, args.latency_ms, args.fast);
    let session = args.session.load()?;
    let mut stage = session.stage.clone();
    if let Some(seed) = seed {
        stage.seed = seed;
    }
    if !(latency_ms.is_finite() && latency_ms >= 0.0) {
        return Err(anyhow!("--latency-ms {latency_ms}: expected a number ≥ 0"));
    }
    if args.pyrpl {
        use piezo_workbench::stage::pyrpl::emulator::{PyrplEmulator, PyrplEmulatorConfig};
        if !(10..=100_000).contains(&args.cycles_per_step) {
            return Err(anyhow!(
                "--cycles-per-step {}: expected 10 … 100 000",
                args.cycles_per_step
            ));
        }
        // The SCPI server's default port would be a surprise for a PyRPL client.
        let bind = if bind == "127.0.0.1:5000" {
            "127.0.0.1:2222"
        } else {
            bind.as_str()
        };
        let emulator = PyrplEmulator::start(
            bind,
            PyrplEmulatorConfig {
                stage,
                wiring: session.hardware.clone(),
                cycles_per_step: args.cycles_per_step,
                real_time: !fast,
            },
        )?;
        outln!(
            "PyRPL board listening on {} (pyrpl://{})",
            emulator.addr,
            emulator.addr
        )?;
        if !emulator.addr.ip().is_loopback() {
            eprintln!(
                "warning: serving on a non-loopback address; anyone on that network can drive it"
            );
        }
        loop {
            std::thread::sleep(Duration::from_secs(3600));
        }
    }
    let emulator = Emulator::start(
        bind,
        EmulatorConfig {
            stage,
            wiring: session.hardware.clone(),
            latency: Duration::from_secs_f64(latency_ms / 1000.0),
            real_time: !fast,
        },
    )?;
    outln!("listening on {}", emulator.addr)?;
    if !emulator.addr.ip().is_loopback() {
        eprintln!(
            "warning: serving on a non-loopback address; anyone on that network can drive it"
        );
    }
    loop {
        std::thread::sleep(Duration::from_secs(3600));
    }
}
