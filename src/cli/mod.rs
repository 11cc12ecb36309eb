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
pub mod board;
pub mod emulate;
pub mod experiment;
pub mod figures;
pub mod fit;
pub mod geometry;
pub mod report;
pub mod robustness;
pub mod table;
pub mod track;
pub mod tune;

use std::path::{Path, PathBuf};

use anyhow::{Result, anyhow};
use piezo_workbench::choice::Choice;
use piezo_workbench::session::Session;
use piezo_workbench::stage::SimStage;

/// `--session`, shared by every subcommand that reads a session.
#[derive(Debug, Clone, clap::Args)]
pub struct SessionOpt {
    /// Session file (default: the built-in paper platform).
    #[arg(long)]
    pub session: Option<PathBuf>,
}

impl SessionOpt {
    /// The session it names, or the built-in paper platform.
    pub fn load(&self) -> Result<Session> {
        load_session(self.session.as_deref())
    }
}

/// `--json`, shared by every subcommand that prints figures.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct JsonOpt {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// `--stage`, shared by every subcommand that can run on a board.
#[derive(Debug, Clone, clap::Args)]
pub struct StageOpt {
    /// `sim`, `redpitaya://HOST:PORT` (a board plays and records whole segments, so
    /// only open-loop work and the open and ff controllers run on it) or
    /// `pyrpl://HOST:PORT` (PyRPL's bitstream: open-loop work through its generators and
    /// scope; `experiment closed-loop` and a `track` sine on the board-side loop).
    #[arg(long, default_value = "sim")]
    pub stage: String,
}

/// The one way an enum of the core becomes an argument: its [`Choice`] names, listed in
/// `--help` with their help lines, matched case-insensitively by the same
/// [`piezo_workbench::choice::parse`] that reads them from files.
pub fn choice<T: Choice + Clone + Send + Sync>() -> ChoiceParser<T> {
    ChoiceParser(std::marker::PhantomData)
}

/// The value parser [`choice`] returns.
#[derive(Clone)]
pub struct ChoiceParser<T>(std::marker::PhantomData<T>);

impl<T: Choice + Clone + Send + Sync> clap::builder::TypedValueParser for ChoiceParser<T> {
    type Value = T;

    fn parse_ref(
        &self,
        _cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &std::ffi::OsStr,
    ) -> Result<T, clap::Error> {
        let text = value.to_string_lossy();
        piezo_workbench::choice::parse::<T>(&text).map_err(|e| {
            let flag = arg.map_or_else(String::new, |a| format!("{a}: "));
            clap::Error::raw(clap::error::ErrorKind::InvalidValue, format!("{flag}{e}\n"))
        })
    }

    fn possible_values(
        &self,
    ) -> Option<Box<dyn Iterator<Item = clap::builder::PossibleValue> + '_>> {
        Some(Box::new(T::ALL.iter().map(|&c| {
            let v = clap::builder::PossibleValue::new(c.name());
            if c.help().is_empty() {
                v
            } else {
                v.help(c.help())
            }
        })))
    }
}

/// `--plot FILE`: the command's figures drawn as one, `columns` panels to a row, to an
/// .svg or .png (its extension checked before the command ran).
pub fn draw(
    path: &Path,
    name: &str,
    title: &str,
    figures: Vec<piezo_workbench::report::Figure>,
    columns: usize,
) -> Result<()> {
    piezo_workbench::report::Figure::merge(name, title, figures, columns).write(path)?;
    eprintln!("drew {title} to {}", path.display());
    Ok(())
}

/// The session at `path`, or the built-in paper platform.
pub fn load_session(path: Option<&Path>) -> Result<Session> {
    Ok(match path {
        Some(p) => Session::load(p)?,
        None => Session::paper_platform()?,
    })
}

/// The stage a job runs on: `sim` (the session's simulated stage),
/// `redpitaya://HOST:PORT` or `pyrpl://HOST:PORT` (the session's wiring, at that address). A board's identity
/// and link figures go to stderr.
pub fn open_stage(spec: &str, session: &Session) -> Result<Box<dyn piezo_workbench::stage::Stage>> {
    use piezo_workbench::stage::redpitaya::{RedPitayaConfig, RedPitayaStage, parse_url};
    if spec == "sim" {
        return Ok(Box::new(sim_stage(session)?));
    }
    if let Some(path) = spec.strip_prefix("class:") {
        return Ok(Box::new(class_stage(std::path::Path::new(path), session)?));
    }
    if spec.starts_with("pyrpl://") {
        let address = piezo_workbench::stage::pyrpl::client::parse_url(spec)?;
        use piezo_workbench::stage::Stage as _;
        let stage = piezo_workbench::stage::pyrpl::stage::PyrplStage::connect(
            &address,
            session.hardware.clone(),
        )?;
        eprintln!(
            "connected: {} — open loop at {:.0} Hz through its generators and scope",
            stage.name(),
            stage.capabilities().sample_rate_hz
        );
        return Ok(Box::new(stage));
    }
    let address = parse_url(spec).ok_or_else(|| {
        anyhow!(
            "unknown stage `{spec}`: expected `sim`, `class:SESSION.json`, `redpitaya://HOST:PORT` or `pyrpl://HOST:PORT`"
        )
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

/// The quasi-static stage whose hysteresis is the richer class stored in the session at
/// `path` (`model.x_class`, and `model.y_class` or else X's for Y), over the running
/// session's amplifier range and sample rate, with 10 nm of sensor noise.
pub fn class_stage(
    path: &std::path::Path,
    session: &Session,
) -> Result<piezo_workbench::stage::hysteretic::HystereticStage> {
    let source = Session::load(path)?;
    let x = source.model.x_class.clone().ok_or_else(|| {
        anyhow!(
            "{}: has no model.x_class; fit a record with `fit FILE --model prandtl-ishlinskii --save-session {}`",
            path.display(),
            path.display()
        )
    })?;
    let y = source.model.y_class.clone().unwrap_or_else(|| x.clone());
    let stage = &session.stage;
    let rails_v = (
        stage.x.amplifier.min_v.max(stage.y.amplifier.min_v),
        stage.x.amplifier.max_v.min(stage.y.amplifier.max_v),
    );
    Ok(piezo_workbench::stage::hysteretic::HystereticStage::new(
        [x, y],
        rails_v,
        stage.sample_rate_hz,
        0.01,
        1,
    ))
}

/// The simulated stage of a session.
pub fn sim_stage(session: &Session) -> Result<SimStage> {
    SimStage::new(session.stage.clone())
        .map_err(|errors| anyhow!("invalid stage configuration: {errors}"))
}
