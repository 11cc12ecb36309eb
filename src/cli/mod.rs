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

/// The simulated stage of a session.
pub fn sim_stage(session: &Session) -> Result<SimStage> {
    SimStage::new(session.stage.clone()).map_err(|errors| {
        anyhow!(
            "invalid stage configuration: {}",
            errors
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join("; ")
        )
    })
}
