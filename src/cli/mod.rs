//! The subcommands' implementations (the binary's part; the core library does the work).

/// `println!` that returns the write error instead of panicking (a closed pipe, as in
/// `piezo-workbench … | head`, must not become a panic).
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
    }};
}

pub mod bench;
pub mod emulate;
pub mod experiment;
pub mod fit;
pub mod geometry;
pub mod table;
pub mod track;

use std::path::Path;

use anyhow::{Result, anyhow};
use piezo_workbench::session::Session;
use piezo_workbench::stage::SimStage;

/// The session at `path`, or the built-in paper platform.
pub fn load_session(path: Option<&Path>) -> Result<Session> {
    Ok(match path {
        Some(p) => Session::load(p)?,
        None => Session::paper_platform()?,
    })
}

/// The stage a job runs on: `sim` (the session's simulated stage) or
/// `redpitaya://HOST:PORT` (the session's wiring, at that address). A board's identity
/// and link figures go to stderr.
pub fn open_stage(spec: &str, session: &Session) -> Result<Box<dyn piezo_workbench::stage::Stage>> {
    use piezo_workbench::stage::redpitaya::{RedPitayaConfig, RedPitayaStage, parse_url};
    if spec == "sim" {
        return Ok(Box::new(sim_stage(session)?));
    }
    let address = parse_url(spec).ok_or_else(|| {
        anyhow!("unknown stage `{spec}`: expected `sim` or `redpitaya://HOST:PORT`")
    })?;
    let config = RedPitayaConfig {
        address,
        ..session.hardware.clone()
    };
    let stage = RedPitayaStage::connect(config)?;
    let s = stage.stats();
    eprintln!(
        "connected: {} — round trip {:.2} ms; a host closed loop could run at about {:.0} Hz over this link",
        stage.idn().trim(),
        s.round_trip_ms,
        s.host_loop_rate_hz()
    );
    Ok(Box::new(stage))
}

/// The simulated stage of a session.
pub fn sim_stage(session: &Session) -> Result<SimStage> {
    SimStage::new(session.stage.clone())
        .map_err(|errors| anyhow!("invalid stage configuration: {errors}"))
}
