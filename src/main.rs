//! The `piezo-workbench` binary: the GUI by default (once it lands), subcommands for
//! headless jobs. Parses arguments and hands each job to `cli`, which loads the session,
//! runs the core and prints a table or JSON. Errors reach the user as text with their
//! context; none panics.

mod cli;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};
use piezo_workbench::experiments::record::{RecordSettings, Shape};
use piezo_workbench::identify::Method;
use piezo_workbench::stage::Axis;

/// Design, identify, tune and drive a two-axis piezo nanopositioning stage.
#[derive(Debug, Parser)]
#[command(name = "piezo-workbench", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum AxisArg {
    X,
    Y,
}

impl From<AxisArg> for Axis {
    fn from(a: AxisArg) -> Axis {
        match a {
            AxisArg::X => Axis::X,
            AxisArg::Y => Axis::Y,
        }
    }
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run one of the paper's open-loop tests on the simulated stage.
    Experiment {
        /// Which test.
        #[arg(value_enum)]
        which: cli::experiment::Which,
        /// Session file (default: the built-in paper platform).
        #[arg(long)]
        session: Option<PathBuf>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// `sim` or `redpitaya://HOST:PORT`.
        #[arg(long, default_value = "sim")]
        stage: String,
        /// `sweep` only: store the measured plant model in this session file (updated
        /// if it exists).
        #[arg(long)]
        save_session: Option<PathBuf>,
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
    /// Record an identification sweep from the simulated stage.
    Record {
        /// Session file (default: the built-in paper platform).
        #[arg(long)]
        session: Option<PathBuf>,
        /// The axis driven.
        #[arg(long, value_enum, default_value = "x")]
        axis: AxisArg,
        /// Drive shape: sine, triangle or nested (minor loops on a major cycle).
        #[arg(long, default_value = "sine")]
        shape: Shape,
        /// Peak voltage, V.
        #[arg(long, default_value_t = 130.0)]
        amplitude_v: f64,
        /// Frequency of the major cycle, Hz.
        #[arg(long, default_value_t = 0.5)]
        freq_hz: f64,
        /// Major cycles.
        #[arg(long, default_value_t = 2.0)]
        cycles: f64,
        /// Rate of the saved record, Hz.
        #[arg(long, default_value_t = 5000.0)]
        record_rate_hz: f64,
        /// Where to write `t_s,x_v,x_um` (or `y_…`).
        #[arg(long)]
        out: PathBuf,
    },
    /// Fit the Bouc–Wen model to a recorded sweep.
    Fit {
        /// The sweep (CSV; columns found by header name and unit).
        sweep: PathBuf,
        /// The axis to fit.
        #[arg(long, value_enum, default_value = "x")]
        axis: AxisArg,
        /// Explicit 1-based columns for files without a header, e.g. t=2,u=4,x=3 (or x=3:nm).
        #[arg(long)]
        columns: Option<String>,
        /// Global optimiser.
        #[arg(long, default_value = "hgapso")]
        method: Method,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Most generations of the global search.
        #[arg(long)]
        generations: Option<usize>,
        /// Population size.
        #[arg(long)]
        population: Option<usize>,
        /// Fit the offset x0 (the default: a conditioned rig is zeroed at rest, where the
        /// model's h is not 0); kept for scripts that pass it.
        #[arg(long, conflicts_with = "fix_x0")]
        fit_x0: bool,
        /// Hold x0 at 0 instead of fitting it.
        #[arg(long)]
        fix_x0: bool,
        /// Fit the exponent n too.
        #[arg(long)]
        fit_n: bool,
        /// How the model is stepped: `exact` (rate independent) or `paper` (SPEC §3's
        /// explicit step, for comparison with the paper).
        #[arg(long, default_value = "exact")]
        discretisation: piezo_workbench::hysteresis::Discretisation,
        /// Override the search box, e.g. k=0.1:1,alpha=-0.5:0.5.
        #[arg(long)]
        bounds: Option<String>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Store the fitted model in this session file (created from the default if absent).
        #[arg(long)]
        save_session: Option<PathBuf>,
        /// Write t, u, measured, model and residual to this CSV.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Track a trajectory on the simulated stage under a controller.
    Track {
        /// The trajectory.
        #[arg(long, value_enum)]
        trajectory: cli::track::Kind,
        /// Stroke (sine, step) or diameter (circle, spiral), µm.
        #[arg(long, default_value_t = 48.0)]
        amplitude_um: f64,
        /// Frequency, Hz (default 0.5 for the sine, 1 for circle and spiral).
        #[arg(long)]
        freq_hz: Option<f64>,
        /// Cycles (default 3; the spiral 4).
        #[arg(long)]
        cycles: Option<f64>,
        /// The controller.
        #[arg(long)]
        controller: piezo_workbench::control::Mode,
        /// Session file (default: the built-in paper platform).
        #[arg(long)]
        session: Option<PathBuf>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Write every control tick to this CSV.
        #[arg(long)]
        out: Option<PathBuf>,
        /// `sim` or `redpitaya://HOST:PORT` (open and ff only: the link cannot close a
        /// loop per sample).
        #[arg(long, default_value = "sim")]
        stage: String,
    },
    /// Serve the Red Pitaya SCPI subset from the simulated stage (for the driver, tests
    /// and demos without a board).
    Emulate {
        /// Address to listen on (loopback unless told otherwise; port 0 picks one).
        #[arg(long, default_value = "127.0.0.1:5000")]
        bind: String,
        /// Session file: the plant and the wiring (default: the built-in paper platform).
        #[arg(long)]
        session: Option<PathBuf>,
        /// Noise seed of the plant.
        #[arg(long)]
        seed: Option<u64>,
        /// Delay before each command, ms.
        #[arg(long, default_value_t = 0.0)]
        latency_ms: f64,
        /// Do not wait out acquisitions in wall-clock time.
        #[arg(long)]
        fast: bool,
    },
    /// The mechanism: closed-form and FE results and the design targets.
    Geometry {
        /// Session file (default: the built-in paper platform).
        #[arg(long)]
        session: Option<PathBuf>,
        /// Change a parameter, by field name or paper symbol: `--set t=0.8`.
        #[arg(long = "set", value_name = "NAME=VALUE")]
        set: Vec<String>,
        /// Print JSON instead of tables.
        #[arg(long)]
        json: bool,
        /// Write the session, with the changed geometry, to this file.
        #[arg(long)]
        save_session: Option<PathBuf>,
        /// With --save-session: carry the geometry into the stage (strokes, modes).
        #[arg(long, requires = "save_session")]
        apply_to_stage: bool,
    },
    /// Measure the headline speed figures (median, min, max of repeated runs).
    Bench {
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Fewer, shorter runs (under ten seconds).
        #[arg(long)]
        quick: bool,
    },
    /// Make a synthetic sweep with the discrete Bouc–Wen model.
    Synth {
        /// Model, e.g. k=0.36,alpha=0.06,beta=0.008,gamma=0.004 (n, x0 optional).
        #[arg(long)]
        params: String,
        /// Voltage CSV (`u_v` or `x_v`, optionally `t_s`).
        #[arg(long)]
        input: PathBuf,
        /// Gaussian noise, µm rms.
        #[arg(long, default_value_t = 0.0)]
        noise_um: f64,
        /// Seed of the noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// How the model is stepped: `exact` or `paper` (SPEC §3's explicit step).
        #[arg(long, default_value = "exact")]
        discretisation: piezo_workbench::hysteresis::Discretisation,
        /// Where to write `t_s,x_v,x_um`.
        #[arg(long)]
        out: PathBuf,
    },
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
        Some(Command::Experiment {
            which,
            session,
            json,
            stage,
            save_session,
        }) => cli::experiment::experiment(
            which,
            session.as_deref(),
            json,
            &stage,
            save_session.as_deref(),
        ),
        Some(Command::Emulate {
            bind,
            session,
            seed,
            latency_ms,
            fast,
        }) => cli::emulate::run(&bind, session.as_deref(), seed, latency_ms, fast),
        Some(Command::Simulate {
            session,
            input,
            out,
        }) => cli::experiment::simulate(session.as_deref(), &input, &out),
        Some(Command::Record {
            session,
            axis,
            shape,
            amplitude_v,
            freq_hz,
            cycles,
            record_rate_hz,
            out,
        }) => {
            let settings = RecordSettings {
                axis: axis.into(),
                shape,
                amplitude_v,
                freq_hz,
                cycles,
                record_rate_hz,
            };
            cli::experiment::record(session.as_deref(), &settings, &out)
        }
        Some(Command::Fit {
            sweep,
            axis,
            columns,
            method,
            seed,
            generations,
            population,
            fit_x0: _,
            fix_x0,
            fit_n,
            discretisation,
            bounds,
            json,
            save_session,
            out,
        }) => cli::fit::run_fit(&cli::fit::FitArgs {
            sweep,
            axis: axis.into(),
            columns,
            method,
            seed,
            generations,
            population,
            fit_x0: !fix_x0,
            fit_n,
            discretisation,
            bounds,
            json,
            save_session,
            out,
        }),
        Some(Command::Track {
            trajectory,
            amplitude_um,
            freq_hz,
            cycles,
            controller,
            session,
            json,
            out,
            stage,
        }) => cli::track::track(
            &cli::track::TrackArgs {
                kind: trajectory,
                amplitude_um,
                freq_hz,
                cycles,
                mode: controller,
            },
            session.as_deref(),
            json,
            out.as_deref(),
            &stage,
        ),
        Some(Command::Geometry {
            session,
            set,
            json,
            save_session,
            apply_to_stage,
        }) => cli::geometry::run(&cli::geometry::GeometryArgs {
            session: session.as_deref(),
            set: &set,
            json,
            save_session: save_session.as_deref(),
            apply_to_stage,
        }),
        Some(Command::Bench { json, quick }) => cli::bench::print(&cli::bench::run(quick)?, json),
        Some(Command::Synth {
            params,
            input,
            noise_um,
            seed,
            discretisation,
            out,
        }) => cli::fit::synth(&params, &input, noise_um, seed, discretisation, &out),
    }
}
