//! `experiment`, `simulate` and `record`: open-loop work on the simulated stage.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use piezo_workbench::drive_file::{Drive, write_positions};
use piezo_workbench::experiments::record::RecordSettings;
use piezo_workbench::experiments::{hysteresis_loop, staircase, sweep, travel};
use piezo_workbench::stage::{Stage, run_waveform};
use serde::Serialize;

use super::table::{Row, emit, row};
use super::{JsonOpt, SessionOpt, StageOpt, choice, load_session, open_stage, sim_stage};
use piezo_workbench::choice::Choice;
use piezo_workbench::experiments::record::Shape;
use piezo_workbench::stage::Axis;

mod closed_loop;
mod creep;
use closed_loop::{closed_loop, closed_loop_on_board};
use creep::creep;

/// `experiment`: one of the paper's open-loop tests.
#[derive(Debug, clap::Args)]
pub struct ExperimentArgs {
    /// Which test.
    #[arg(value_parser = choice::<Which>())]
    pub which: Which,
    #[command(flatten)]
    pub session: SessionOpt,
    #[command(flatten)]
    pub json: JsonOpt,
    #[command(flatten)]
    pub stage: StageOpt,
    /// `sweep` and `creep`: store the measured plant (or creep) model in this session
    /// file (updated if it exists).
    #[arg(long)]
    pub save_session: Option<PathBuf>,
    /// `sweep` only: also write the measured points, per path, to this file: CSV
    /// (`path,freq_hz,mag_db,phase_deg,re,im`) or, with the `.s2p` extension, a
    /// Touchstone 2-port (magnitude/angle of the four drive-to-sensor paths).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// `sweep` and `closed-loop`: also draw the measurement to this .svg or .png (the
    /// plant's four paths over the fitted model; |T| and |S| measured over predicted).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// `creep` only: the step, µm, and how long it is held, s.
    #[arg(long, default_value_t = 40.0)]
    pub step_um: f64,
    /// `creep` only: how long the step is held, s.
    #[arg(long, default_value_t = 100.0)]
    pub hold_s: f64,
    /// `closed-loop` only: the loop measured.
    #[arg(long, value_parser = choice::<LoopController>(), default_value = "feedback")]
    pub controller: LoopController,
    /// `closed-loop` on `pyrpl://` only: the IIR module's decimation from 125 MHz (the
    /// damping loop runs at 125 MHz / loops).
    #[arg(long, default_value_t = 1000)]
    pub loops: u32,
}

impl ExperimentArgs {
    /// Runs the test.
    pub fn run(&self) -> Result<()> {
        if self.plot.is_some() && !matches!(self.which, Which::Sweep | Which::ClosedLoop) {
            anyhow::bail!(
                "--plot draws `experiment sweep` and `experiment closed-loop`, not `experiment {}`",
                self.which.name()
            );
        }
        if let Some(path) = &self.plot {
            piezo_workbench::report::check_format(path)?;
        }
        if let Which::Creep = self.which {
            return creep(
                self.session.session.as_deref(),
                self.json.json,
                &self.stage.stage,
                self.step_um,
                self.hold_s,
                self.save_session.as_deref(),
            );
        }
        if let Which::ClosedLoop = self.which {
            if self.stage.stage.starts_with("pyrpl://") {
                if self.plot.is_some() {
                    anyhow::bail!(
                        "--plot draws the host's closed-loop measurement; the board's loop is not drawn"
                    );
                }
                return closed_loop_on_board(
                    self.controller,
                    self.session.session.as_deref(),
                    self.json.json,
                    &self.stage.stage,
                    self.loops,
                );
            }
            return closed_loop(
                self.controller,
                self.session.session.as_deref(),
                self.json.json,
                &self.stage.stage,
                self.plot.as_deref(),
            );
        }
        experiment(
            self.which,
            self.session.session.as_deref(),
            self.json.json,
            &self.stage.stage,
            self.save_session.as_deref(),
            self.out.as_deref(),
            self.plot.as_deref(),
        )
    }
}

/// `simulate`: a recorded voltage file through the simulated stage.
#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    #[command(flatten)]
    pub session: SessionOpt,
    /// CSV with `x_v`, `y_v` and optionally `t_s` columns.
    #[arg(long)]
    pub input: PathBuf,
    /// Where to write `t_s,x_v,y_v,x_um,y_um`.
    #[arg(long)]
    pub out: PathBuf,
}

impl SimulateArgs {
    /// Runs the file through the stage.
    pub fn run(&self) -> Result<()> {
        simulate(self.session.session.as_deref(), &self.input, &self.out)
    }
}

/// `record`: an identification sweep from the simulated stage.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    #[command(flatten)]
    pub session: SessionOpt,
    /// The axis driven.
    #[arg(long, value_parser = choice::<Axis>(), default_value = "x")]
    pub axis: Axis,
    /// Drive shape: sine, triangle or nested (minor loops on a major cycle).
    #[arg(long, value_parser = choice::<Shape>(), default_value = "sine")]
    pub shape: Shape,
    /// Peak voltage, V.
    #[arg(long, default_value_t = 130.0)]
    pub amplitude_v: f64,
    /// Frequency of the major cycle, Hz.
    #[arg(long, default_value_t = 0.5)]
    pub freq_hz: f64,
    /// Major cycles.
    #[arg(long, default_value_t = 2.0)]
    pub cycles: f64,
    /// Rate of the saved record, Hz.
    #[arg(long, default_value_t = 5000.0)]
    pub record_rate_hz: f64,
    /// Where to write `t_s,x_v,x_um` (or `y_…`).
    #[arg(long)]
    pub out: PathBuf,
}

impl RecordArgs {
    /// Records the sweep.
    pub fn run(&self) -> Result<()> {
        let settings = RecordSettings {
            axis: self.axis,
            shape: self.shape,
            amplitude_v: self.amplitude_v,
            freq_hz: self.freq_hz,
            cycles: self.cycles,
            record_rate_hz: self.record_rate_hz,
        };
        record(self.session.session.as_deref(), &settings, &self.out)
    }
}

/// Which open-loop test.
#[derive(Debug, Clone, Copy)]
pub enum Which {
    /// 150 V on one axis: travel and cross-axis coupling.
    Travel,
    /// 2 V stepped-sine sweep 0.1–500 Hz: resonances.
    Sweep,
    /// 0–3 V staircase: resolution.
    Staircase,
    /// 0–130 V sine at 0.5 Hz: hysteresis loop width.
    Loop,
    /// The session's loop measured in closed loop: T, S, bandwidth, margins, a step.
    ClosedLoop,
    /// A step held under dynamic feedforward: the stack's creep, fitted.
    Creep,
}

pub use piezo_workbench::jobs::closed_loop::LoopController;

impl Choice for Which {
    const WHAT: &'static str = "experiment";
    const ALL: &'static [Self] = &[
        Which::Travel,
        Which::Sweep,
        Which::Staircase,
        Which::Loop,
        Which::ClosedLoop,
        Which::Creep,
    ];
    fn name(self) -> &'static str {
        match self {
            Which::Travel => "travel",
            Which::Sweep => "sweep",
            Which::Staircase => "staircase",
            Which::Loop => "loop",
            Which::ClosedLoop => "closed-loop",
            Which::Creep => "creep",
        }
    }
    fn help(self) -> &'static str {
        match self {
            Which::Travel => "150 V on one axis: travel and cross-axis coupling",
            Which::Sweep => "2 V stepped-sine sweep 0.1–500 Hz: resonances",
            Which::Staircase => "0–3 V staircase: resolution",
            Which::Loop => "0–130 V sine at 0.5 Hz: hysteresis loop width",
            Which::ClosedLoop => {
                "the session's loop in closed loop: T and S by stepped sine, bandwidth, margins, a shaped 5 µm step"
            }
            Which::Creep => {
                "a 40 µm step held 100 s under dynamic feedforward: the stack's creep, fitted"
            }
        }
    }
}

/// Runs one of the paper's open-loop tests. `save_session` (sweep only) stores the
/// identified plant in that session file (updating it if it exists, else writing the
/// session the test ran with).
pub fn experiment(
    which: Which,
    session_path: Option<&Path>,
    json: bool,
    stage: &str,
    save_session: Option<&Path>,
    out: Option<&Path>,
    plot: Option<&Path>,
) -> Result<()> {
    if save_session.is_some() && !matches!(which, Which::Sweep | Which::Creep) {
        anyhow::bail!(
            "--save-session stores a measured plant: it only goes with `experiment sweep`"
        );
    }
    if out.is_some() && !matches!(which, Which::Sweep) {
        anyhow::bail!(
            "--out writes a measured frequency response: it only goes with `experiment sweep`"
        );
    }
    let session = load_session(session_path)?;
    let mut stage = open_stage(stage, &session)?;
    let result = run_experiment(which, stage.as_mut(), json, out, plot);
    let safe = stage.go_safe();
    let plant = result?;
    safe.context("returning the stage to 0 V")?;
    if let (Some(path), Some(plant)) = (save_session, plant) {
        let mut target = if path.exists() {
            piezo_workbench::session::Session::load(path)?
        } else {
            session
        };
        target.plant = Some(plant);
        target.save(path)?;
        eprintln!("saved the measured plant to {}", path.display());
    }
    Ok(())
}

/// What `experiment sweep --json` prints: the fitted plant without its measured points
/// (those go to the session with `--save-session`).
#[derive(serde::Serialize)]
struct SweepJson<'a> {
    modes_hz: &'a [f64],
    peaks: &'a [sweep::Peak],
    plant: piezo_workbench::plant::PlantModel,
    coupling: sweep::Coupling,
}

fn run_experiment(
    which: Which,
    stage: &mut dyn Stage,
    json: bool,
    out: Option<&Path>,
    plot: Option<&Path>,
) -> Result<Option<piezo_workbench::plant::PlantModel>> {
    match which {
        Which::Travel => {
            let r =
                travel::run(stage, &travel::TravelSettings::default()).context("travel test")?;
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
            )?;
        }
        Which::Sweep => {
            let r = piezo_workbench::jobs::sweep::run(
                &piezo_workbench::jobs::sweep::SweepSpec::default(),
                stage,
                &mut piezo_workbench::jobs::unobserved,
            )
            .context("frequency sweep")?;
            if let Some(path) = plot {
                super::draw(
                    path,
                    "plant",
                    "the measured plant over the fitted model",
                    vec![piezo_workbench::report::sweep_figure(&r)],
                    2,
                )?;
            }
            if let Some(path) = out {
                piezo_workbench::experiments::response_file::write(path, &r).with_context(
                    || format!("writing the measured response to {}", path.display()),
                )?;
                eprintln!("wrote the measured points to {}", path.display());
            }
            let paper = ["356.96", "422.37", "424.00"];
            let mut rows: Vec<Row> = r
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
            for (name, p) in [("X", &r.plant.x), ("Y", &r.plant.y)] {
                rows.push(row(
                    format!("{name} DC gain"),
                    p.dc_gain_um_per_v,
                    4,
                    "µm/V",
                    "",
                ));
                for m in &p.modes {
                    rows.push(row(
                        format!("{name} mode {:.1} Hz: ζ", m.freq_hz),
                        m.damping_ratio,
                        4,
                        "",
                        "",
                    ));
                }
                rows.push(row(format!("{name} delay"), p.delay_s * 1e6, 1, "µs", ""));
                rows.push(row(
                    format!("{name} fit error"),
                    p.fit_rms_db,
                    3,
                    "dB rms",
                    "",
                ));
            }
            rows.push(row("coupling X→Y", r.coupling.x_to_y_pct, 2, "%", "2.28"));
            rows.push(row("coupling Y→X", r.coupling.y_to_x_pct, 2, "%", "1.98"));
            let mut plant = r.plant.clone();
            plant.x.measured = Default::default();
            plant.y.measured = Default::default();
            let view = SweepJson {
                modes_hz: &r.modes_hz,
                peaks: &r.peaks,
                plant,
                coupling: r.coupling,
            };
            emit(
                json,
                &view,
                "Measured plant: 2 V stepped-sine sweep, 0.1–500 Hz, modal fit",
                &rows,
            )?;
            return Ok(Some(r.plant));
        }
        Which::Staircase => {
            let r = staircase::run(stage, &staircase::StaircaseSettings::default())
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
            )?;
        }
        Which::ClosedLoop => anyhow::bail!("closed-loop runs through `closed_loop`"),
        Which::Creep => anyhow::bail!("creep runs through `creep`"),
        Which::Loop => {
            let r = hysteresis_loop::run(stage, &hysteresis_loop::LoopSettings::default())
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
            )?;
        }
    }
    Ok(None)
}

/// Runs a voltage file through the simulated stage.
pub fn simulate(session: Option<&Path>, input: &Path, out: &Path) -> Result<()> {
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

/// Records an identification sweep from the simulated stage.
pub fn record(session: Option<&Path>, settings: &RecordSettings, out: &Path) -> Result<()> {
    let session = load_session(session)?;
    let mut stage = sim_stage(&session)?;
    let spec = piezo_workbench::jobs::record::RecordSpec {
        settings: settings.clone(),
        compensate: None,
    };
    let sweep =
        piezo_workbench::jobs::record::run(&spec, &mut stage).context("recording the sweep")?;
    piezo_workbench::sweep::write(out, &sweep)?;
    eprintln!("wrote {} rows to {}", sweep.len(), out.display());
    Ok(())
}
