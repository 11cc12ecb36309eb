//! `emulate`: the Red Pitaya SCPI emulator on a socket, until interrupted.

use std::path::Path;
use std::time::Duration;

use anyhow::{Result, anyhow};
use piezo_workbench::stage::redpitaya::emulator::{Emulator, EmulatorConfig};

use super::load_session;

/// Serves until the process is stopped.
pub fn run(
    bind: &str,
    session: Option<&Path>,
    seed: Option<u64>,
    latency_ms: f64,
    fast: bool,
) -> Result<()> {
    let session = load_session(session)?;
    let mut stage = session.stage.clone();
    if let Some(seed) = seed {
        stage.seed = seed;
    }
    if !(latency_ms.is_finite() && latency_ms >= 0.0) {
        return Err(anyhow!("--latency-ms {latency_ms}: expected a number ≥ 0"));
    }
    let emulator = Emulator::start(
        bind,
        EmulatorConfig {
            stage,
            wiring: session.hardware.clone(),
            latency: Duration::from_secs_f64(latency_ms / 1000.0),
            real_time: !fast,
        },
    )
    .map_err(|e| anyhow!(e))?;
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
