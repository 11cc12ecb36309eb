//! The `piezo-workbench` binary: the workbench window by default, subcommands for
//! headless jobs. Each subcommand's arguments are a `clap::Args` struct in `cli/`
//! (the shared `--session`, `--json` and `--stage` flags flattened in), whose `run`
//! loads the session, runs the core and prints a table or JSON. Errors reach the user as
//! text with their context; none panics.

mod cli;

use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};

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
    Experiment(cli::experiment::ExperimentArgs),
    /// Run a recorded voltage file through the simulated stage.
    Simulate(cli::experiment::SimulateArgs),
    /// Record an identification sweep from the simulated stage.
    Record(cli::experiment::RecordArgs),
    /// Fit the Bouc–Wen model to a recorded sweep.
    Fit(cli::fit::FitArgs),
    /// Track a trajectory on the simulated stage under a controller.
    Track(cli::track::TrackArgs),
    /// Serve the Red Pitaya SCPI subset from the simulated stage (for the driver, tests
    /// and demos without a board).
    Emulate(cli::emulate::EmulateArgs),
    /// The mechanism: closed-form and FE results and the design targets.
    Geometry(cli::geometry::GeometryArgs),
    /// Measure the headline speed figures (median, min, max of repeated runs).
    Bench(cli::bench::BenchArgs),
    /// Make a synthetic sweep with the discrete Bouc–Wen model.
    Synth(cli::fit::SynthArgs),
    /// Auto-tune a feedback structure on the session's measured plant (robust margins
    /// over a family of plants around it).
    Tune(cli::tune::TuneArgs),
    /// The session's damping loop as a PyRPL board's IIR module would hold it: parallel
    /// sections at 125 MHz / loops, rounded to the board's fixed point, checked for
    /// range and stability, with the designed against the rounded poles and response.
    Board(cli::board::BoardArgs),
    /// Write a self-contained report: the session's plant, fit, tune, closed loop,
    /// tracking and airborne parts, run through the job layer, as one HTML page with
    /// its plots (SVG, PNG) and the data behind them (CSV, report.json).
    Report(cli::report::ReportArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        // A reader that went away (`… | head`) is not an error of ours.
        Err(e)
            if e.chain().any(|c| {
                c.downcast_ref::<std::io::Error>()
                    .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            }) =>
        {
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        #[cfg(feature = "gui")]
        None => {
            piezo_workbench::gui::run().map_err(|e| anyhow::anyhow!("the workbench window: {e}"))
        }
        #[cfg(not(feature = "gui"))]
        None => {
            use clap::CommandFactory;
            let help = Cli::command().render_help();
            use std::io::Write as _;
            writeln!(std::io::stdout().lock(), "{help}")?;
            Ok(())
        }
        Some(Command::Experiment(a)) => a.run(),
        Some(Command::Simulate(a)) => a.run(),
        Some(Command::Record(a)) => a.run(),
        Some(Command::Fit(a)) => cli::fit::run_fit(&a),
        Some(Command::Track(a)) => a.run(),
        Some(Command::Emulate(a)) => cli::emulate::run(&a),
        Some(Command::Geometry(a)) => cli::geometry::run(&a),
        Some(Command::Bench(a)) => a.run(),
        Some(Command::Synth(a)) => a.run(),
        Some(Command::Tune(a)) => a.run(),
        Some(Command::Board(a)) => a.run(),
        Some(Command::Report(a)) => a.run(),
    }
}
