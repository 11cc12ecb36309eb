//! The `piezo-workbench` binary: the GUI by default (once it lands), subcommands for
//! headless jobs. Parses arguments, loads the session, runs the core, prints results as
//! a table or JSON. All errors reach the user as text with their context; none panics.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, anyhow};
use clap::{Parser, Subcommand, ValueEnum};
use serde::Serialize;

use piezo_workbench::drive_file::{Drive, write_positions};
use piezo_workbench::experiments::{hysteresis_loop, staircase, sweep, travel};
use piezo_workbench::session::Session;
use piezo_workbench::stage::{SimStage, Stage, run_waveform};

/// Design, identify, tune and drive a two-axis piezo nanopositioning stage.
#[derive(Debug, Parser)]
#[command(name = "piezo-workbench", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run one of the paper's open-loop tests on the simulated stage.
    Experiment {
        /// Which test.
        #[arg(value_enum)]
        which: Which,
        /// Session file (default: the built-in paper platform).
        #[arg(long)]
        session: Option<PathBuf>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Run a recorded voltage file through the simulated stage.
    Simulate {
        /// Session file (default: the built-in paper platform).
        #[arg(long)]
        session: Option<PathBuf>,
        /// CSV with `x_v`, `y_v` and optionally `t_s` columns.
        #[arg(long)]
        input: PathBuf,
        /// Where to write `t_s,x_v,y_v,x_um,y_um`.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Which {
    /// 150 V on one axis: travel and cross-axis coupling.
    Travel,
    /// 2 V stepped-sine sweep 0.1–500 Hz: resonances.
    Sweep,
    /// 0–3 V staircase: resolution.
    Staircase,
    /// 0–130 V sine at 0.5 Hz: hysteresis loop width.
    Loop,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        None => {
            use clap::CommandFactory;
            Cli::command().print_help()?;
            println!();
            Ok(())
        }
        Some(Command::Experiment {
            which,
            session,
            json,
        }) => experiment(which, session.as_deref(), json),
        Some(Command::Simulate {
            session,
            input,
            out,
        }) => simulate(session.as_deref(), &input, &out),
    }
}

fn load_session(path: Option<&Path>) -> Result<Session> {
    Ok(match path {
        Some(p) => Session::load(p)?,
        None => Session::paper_platform()?,
    })
}

fn sim_stage(session: &Session) -> Result<SimStage> {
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

/// One row of a readable result table.
struct Row {
    quantity: &'static str,
    value: String,
    unit: &'static str,
    paper: &'static str,
}

fn row(
    quantity: &'static str,
    value: f64,
    decimals: usize,
    unit: &'static str,
    paper: &'static str,
) -> Row {
    Row {
        quantity,
        value: format!("{value:.decimals$}"),
        unit,
        paper,
    }
}

fn print_table(title: &str, rows: &[Row]) {
    println!("{title}");
    let w = rows
        .iter()
        .map(|r| r.quantity.len())
        .max()
        .unwrap_or(8)
        .max(8);
    let v = rows.iter().map(|r| r.value.len()).max().unwrap_or(5).max(5);
    println!(
        "  {:<w$}  {:>v$}  {:<6}  paper",
        "quantity", "value", "unit"
    );
    for r in rows {
        println!(
            "  {:<w$}  {:>v$}  {:<6}  {}",
            r.quantity, r.value, r.unit, r.paper
        );
    }
}

fn emit<T: Serialize>(json: bool, result: &T, title: &str, rows: &[Row]) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(result)?);
    } else {
        print_table(title, rows);
    }
    Ok(())
}

fn experiment(which: Which, session: Option<&Path>, json: bool) -> Result<()> {
    let session = load_session(session)?;
    let mut stage = sim_stage(&session)?;
    match which {
        Which::Travel => {
            let r = travel::run(&mut stage, &travel::TravelSettings::default())
                .context("travel test")?;
            emit(
                json,
                &r,
                "Travel and coupling at 150 V (one axis driven, the other at 0 V)",
                &[
                    row("travel X", r.travel_x_um, 2, "µm", "53.76"),
                    row("travel Y", r.travel_y_um, 2, "µm", "53.92"),
                    row("coupling X→Y", r.coupling_x_pct, 2, "%", "2.28"),
                    row("coupling Y→X", r.coupling_y_pct, 2, "%", "1.98"),
                ],
            )
        }
        Which::Sweep => {
            let r = sweep::run(&mut stage, &sweep::SweepSettings::default())
                .context("frequency sweep")?;
            let paper = ["356.96", "422.37", "424.00"];
            let rows: Vec<Row> = r
                .modes_hz
                .iter()
                .enumerate()
                .map(|(i, &f)| {
                    row(
                        ["mode 1", "mode 2", "mode 3"][i.min(2)],
                        f,
                        2,
                        "Hz",
                        paper[i.min(2)],
                    )
                })
                .collect();
            emit(
                json,
                &r,
                "Resonances found in a 2 V stepped-sine sweep, 0.1–500 Hz",
                &rows,
            )
        }
        Which::Staircase => {
            let r = staircase::run(&mut stage, &staircase::StaircaseSettings::default())
                .context("staircase test")?;
            emit(
                json,
                &r,
                "Resolution from a 0–3 V staircase (6σ of plateau fluctuation)",
                &[
                    row("resolution", r.resolution_nm, 1, "nm", "30"),
                    row("resolution X", r.resolution_x_nm, 1, "nm", ""),
                    row("resolution Y", r.resolution_y_nm, 1, "nm", ""),
                    row("largest p-p", r.peak_to_peak_nm, 1, "nm", ""),
                    row("step X", r.step_x_nm, 1, "nm", ""),
                    row("step Y", r.step_y_nm, 1, "nm", ""),
                ],
            )
        }
        Which::Loop => {
            let r = hysteresis_loop::run(&mut stage, &hysteresis_loop::LoopSettings::default())
                .context("loop test")?;
            emit(
                json,
                &r,
                "Open-loop hysteresis, 0–130 V sine at 0.5 Hz",
                &[
                    row("loop width", r.loop_width_pct, 2, "%", ""),
                    row("width X", r.x.width_um, 2, "µm", ""),
                    row("width Y", r.y.width_um, 2, "µm", ""),
                    row("range X", r.x.range_um, 2, "µm", ""),
                    row("range Y", r.y.range_um, 2, "µm", ""),
                ],
            )
        }
    }
}

fn simulate(session: Option<&Path>, input: &Path, out: &Path) -> Result<()> {
    let session = load_session(session)?;
    let mut stage = sim_stage(&session)?;
    let drive = Drive::read(input)?;
    let (x_v, y_v) = drive.resampled(stage.capabilities().sample_rate_hz);
    let m = run_waveform(&mut stage, &x_v, &y_v).context("running the drive through the stage")?;
    stage.go_safe().context("returning the stage to 0 V")?;
    write_positions(out, &x_v, &y_v, &m)?;
    eprintln!("wrote {} samples to {}", m.len(), out.display());
    Ok(())
}
