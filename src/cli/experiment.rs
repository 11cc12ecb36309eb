//! `experiment`, `simulate` and `record`: open-loop work on the simulated stage.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use piezo_workbench::drive_file::{Drive, write_positions};
use piezo_workbench::experiments::record::{RecordSettings, record_sweep};
use piezo_workbench::experiments::{hysteresis_loop, staircase, sweep, travel};
use piezo_workbench::stage::{Stage, run_waveform};
use serde::Serialize;

use super::table::{Row, emit, row};
use super::{JsonOpt, SessionOpt, StageOpt, choice, load_session, open_stage, sim_stage};
use piezo_workbench::choice::Choice;
use piezo_workbench::experiments::record::Shape;
use piezo_workbench::stage::Axis;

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
            );
        }
        experiment(
            self.which,
            self.session.session.as_deref(),
            self.json.json,
            &self.stage.stage,
            self.save_session.as_deref(),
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

/// Which loop `experiment closed-loop` measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopController {
    /// The session's feedback alone.
    Feedback,
    /// Feedforward plus that feedback.
    Composite,
}

impl Choice for LoopController {
    const WHAT: &'static str = "controller";
    const ALL: &'static [Self] = &[LoopController::Feedback, LoopController::Composite];
    fn name(self) -> &'static str {
        match self {
            LoopController::Feedback => "feedback",
            LoopController::Composite => "composite",
        }
    }
}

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
) -> Result<()> {
    if save_session.is_some() && !matches!(which, Which::Sweep | Which::Creep) {
        anyhow::bail!(
            "--save-session stores a measured plant: it only goes with `experiment sweep`"
        );
    }
    let session = load_session(session_path)?;
    let mut stage = open_stage(stage, &session)?;
    let result = run_experiment(which, stage.as_mut(), json);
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
            let r =
                sweep::run(stage, &sweep::SweepSettings::default()).context("frequency sweep")?;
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

/// `experiment closed-loop`: the figures, measured beside what the session's measured
/// plant predicts for the same loop.
#[derive(Serialize)]
struct ClosedLoopJson<'a> {
    controller: &'static str,
    #[serde(flatten)]
    measured: &'a piezo_workbench::control::response::LoopResponse,
    /// The same figures predicted on the session's measured plant (absent without one).
    predicted: Option<PredictedJson>,
}

#[derive(Serialize)]
struct PredictedJson {
    bandwidth_hz: f64,
    gain_margin_db: f64,
    phase_margin_deg: f64,
    ms_db: f64,
    peak_t_db: f64,
}

/// `experiment closed-loop --stage pyrpl://…`: the board's measurement beside the same
/// loop on the simulated stage (host side) and the prediction.
#[derive(Serialize)]
struct BoardClosedLoopJson<'a> {
    controller: &'static str,
    stage: &'a str,
    #[serde(flatten)]
    measured: &'a piezo_workbench::control::response::LoopResponse,
    /// What went onto the board: gains in board units, the IIR's rounding.
    board: &'a piezo_workbench::stage::pyrpl::loader::BoardLoop,
    /// The same loop run by the host on the simulated stage at the session's rate.
    host_side: PredictedJson,
    /// The same figures predicted on the session's measured plant (absent without one).
    predicted: Option<PredictedJson>,
}

impl PredictedJson {
    /// The X loop of `config` predicted on the session's measured plant (None without
    /// one).
    fn on_plant(
        session: &piezo_workbench::session::Session,
        config: &piezo_workbench::control::ControlConfig,
    ) -> Option<Self> {
        session.plant.as_ref().map(|plant| {
            let a = piezo_workbench::control::tuning::analyse(
                &plant.x,
                &config.design(Axis::X),
                config.control_rate_hz,
                400,
            );
            Self {
                bandwidth_hz: a.figures.bandwidth_hz,
                gain_margin_db: a.figures.gain_margin_db,
                phase_margin_deg: a.figures.phase_margin_deg,
                ms_db: a.figures.ms_db,
                peak_t_db: a.figures.peak_t_db,
            }
        })
    }

    fn measured(r: &piezo_workbench::control::response::LoopResponse) -> Self {
        Self {
            bandwidth_hz: r.bandwidth_hz,
            gain_margin_db: r.gain_margin_db,
            phase_margin_deg: r.phase_margin_deg,
            ms_db: r.ms_db,
            peak_t_db: r.peak_t_db,
        }
    }
}

/// Loads the session's X loop onto the board, measures it there with the board's own
/// generators and scope, parks and disarms the board, and sets the figures beside the
/// same loop on the simulated stage.
fn closed_loop_on_board(
    controller: LoopController,
    session_path: Option<&Path>,
    json: bool,
    url: &str,
    loops: u32,
) -> Result<()> {
    use piezo_workbench::board::{plan as loader, response};
    use piezo_workbench::control::response::{ResponseSettings, measure, mode_grid};
    use piezo_workbench::control::{ClosedLoop, Mode};
    use piezo_workbench::stage::pyrpl::{client, iir::IirFormat};
    if let LoopController::Composite = controller {
        anyhow::bail!(
            "PyRPL's modules run the feedback loop only (feedforward needs the host): use --controller feedback"
        );
    }
    let session = load_session(session_path)?;
    let address = client::parse_url(url)?;
    let hw = &session.hardware;
    let plan = loader::plan(
        &session.control,
        Axis::X,
        hw,
        loops,
        &IirFormat::PYRPL,
        [hw.amplifier_min_v, hw.amplifier_max_v],
    )?;
    let mut board = client::PyrplBoard::connect(&address, hw.clone())?;
    let extra = |rate_hz: f64| {
        session
            .plant
            .as_ref()
            .map_or_else(Vec::new, |p| mode_grid(&p.x, rate_hz, 15))
    };
    let settings = ResponseSettings {
        extra_freqs_hz: extra(piezo_workbench::stage::pyrpl::iir::CLOCK_HZ / f64::from(loops)),
        ..ResponseSettings::default()
    };
    let measured = (|| -> Result<_> {
        board.load(&plan)?;
        eprintln!("loaded the X loop onto {address}; measuring on the board");
        let r = response::measure_on_board(&mut board, &plan, &settings, &mut |_| {})?;
        board.park()?;
        Ok(r)
    })();
    let measured = match measured {
        Ok(r) => r,
        Err(e) => {
            return Err(match board.disarm() {
                Ok(()) => e,
                Err(d) => e.context(format!(
                    "disarming the board failed too ({d}): its outputs may still be driven"
                )),
            });
        }
    };
    // The same loop on the simulated stage, run by the host.
    let models = super::track::session_models(&session)?;
    let mut stage = sim_stage(&session)?;
    let config = piezo_workbench::control::ControlConfig {
        mode: Mode::Feedback,
        ..session.control.clone()
    };
    let host = {
        let mut lp = ClosedLoop::new(&mut stage, config.clone(), models)?;
        lp.set_plant(session.plant.clone());
        measure(
            &mut lp,
            &ResponseSettings {
                extra_freqs_hz: extra(config.control_rate_hz),
                ..ResponseSettings::default()
            },
        )
    };
    let predicted = PredictedJson::on_plant(&session, &config);
    let host_side = PredictedJson::measured(&host);
    let r = &measured;
    emit(
        json,
        &BoardClosedLoopJson {
            controller: controller.name(),
            stage: url,
            measured: r,
            board: &plan,
            host_side,
            predicted,
        },
        &format!(
            "Closed loop on the board ({}, X axis), measured with the board's generators and scope",
            controller.name()
        ),
        &[
            row("bandwidth (−3 dB)", r.bandwidth_hz, 2, "Hz", ""),
            row("  same loop, host side", host.bandwidth_hz, 2, "Hz", ""),
            row("peak |T|", r.peak_t_db, 2, "dB", ""),
            row("max |S| (e/r)", r.ms_db, 2, "dB", ""),
            row("gain margin", r.gain_margin_db, 2, "dB", ""),
            row("  same loop, host side", host.gain_margin_db, 2, "dB", ""),
            row("phase margin", r.phase_margin_deg, 1, "°", ""),
            row(
                "gain margin at the plant input",
                r.input_loop.map_or(f64::NAN, |l| l.gain_margin_db),
                2,
                "dB",
                "",
            ),
            row(
                "IIR response change after rounding",
                plan.iir.as_ref().map_or(0.0, |q| q.worst_gain_change_db),
                6,
                "dB",
                "",
            ),
        ],
    )
}

/// Measures the session's loop in closed loop on the stage.
fn closed_loop(
    controller: LoopController,
    session_path: Option<&Path>,
    json: bool,
    stage: &str,
) -> Result<()> {
    use piezo_workbench::control::response::{ResponseSettings, measure};
    use piezo_workbench::control::{ClosedLoop, Mode};
    let session = load_session(session_path)?;
    let models = super::track::session_models(&session)?;
    let mut stage = open_stage(stage, &session)?;
    let mut config = piezo_workbench::control::link_rate_config(
        session.control.clone(),
        &stage.capabilities(),
        session.hardware.slew_v_per_s,
    );
    config.mode = match controller {
        LoopController::Feedback => Mode::Feedback,
        LoopController::Composite => Mode::Composite,
    };
    let predicted = PredictedJson::on_plant(&session, &config);
    let config_rate = config.control_rate_hz;
    let result = (|| -> Result<_> {
        let settings = ResponseSettings {
            extra_freqs_hz: session.plant.as_ref().map_or_else(Vec::new, |p| {
                piezo_workbench::control::response::mode_grid(&p.x, config_rate, 15)
            }),
            ..ResponseSettings::default()
        };
        let mut lp = ClosedLoop::new(&mut stage, config.clone(), models)?;
        lp.set_plant(session.plant.clone());
        let mut r = measure(&mut lp, &settings);
        if config.mode == Mode::Composite {
            // With feedforward, y/r is not the feedback loop's T, so T/(1 − T) says
            // nothing of its margins: they come from the same loop measured without
            // feedforward (the injection at the plant input holds either way).
            lp.set_mode(Mode::Feedback);
            let fb = measure(&mut lp, &settings);
            r.gain_margin_db = fb.gain_margin_db;
            r.phase_margin_deg = fb.phase_margin_deg;
            r.trips.extend(fb.trips);
        }
        Ok(r)
    })();
    let safe = stage.go_safe();
    let r = result?;
    safe.context("returning the stage to 0 V")?;
    let step = r.step.as_ref();
    emit(
        json,
        &ClosedLoopJson {
            controller: controller.name(),
            measured: &r,
            predicted,
        },
        &format!(
            "Closed loop ({}, X axis), measured by stepped sine on the reference",
            controller.name()
        ),
        &[
            row("bandwidth (−3 dB)", r.bandwidth_hz, 2, "Hz", ""),
            row("peak |T|", r.peak_t_db, 2, "dB", ""),
            row("max |S| (e/r)", r.ms_db, 2, "dB", ""),
            row(
                "max |S| at the plant input",
                r.input_loop.map_or(f64::NAN, |l| l.ms_db),
                2,
                "dB",
                "",
            ),
            row("gain margin", r.gain_margin_db, 2, "dB", ""),
            row("phase margin", r.phase_margin_deg, 1, "°", ""),
            row(
                "step rise",
                step.map_or(f64::NAN, |s| s.rise_time_s * 1e3),
                2,
                "ms",
                "",
            ),
            row(
                "step overshoot",
                step.map_or(f64::NAN, |s| s.overshoot_pct),
                1,
                "%",
                "",
            ),
            row(
                "step settling (2 %)",
                step.map_or(f64::NAN, |s| s.settling_time_s * 1e3),
                2,
                "ms",
                "",
            ),
        ],
    )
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
    let sweep = record_sweep(&mut stage, settings).context("recording the sweep")?;
    piezo_workbench::sweep::write(out, &sweep)?;
    eprintln!("wrote {} rows to {}", sweep.len(), out.display());
    Ok(())
}

/// What `experiment creep --json` prints.
#[derive(serde::Serialize)]
struct CreepJson<'a> {
    step_um: f64,
    hold_s: f64,
    drift_pct_x: f64,
    drift_pct_y: f64,
    compensated_drift_pct_x: f64,
    compensated_drift_pct_y: f64,
    creep: &'a piezo_workbench::control::creep::CreepModels,
}

/// `experiment creep`: a shaped step from rest held under the dynamic feedforward (without
/// creep compensation) on the stage; the position after it is fitted per axis
/// ([`piezo_workbench::control::creep::fit`]) and, with `--save-session`, stored as the
/// session's `model.creep`.
fn creep(
    session_path: Option<&Path>,
    json: bool,
    stage: &str,
    step_um: f64,
    hold_s: f64,
    save_session: Option<&Path>,
) -> Result<()> {
    use piezo_workbench::control::creep::{CreepModels, fit};
    use piezo_workbench::control::{ClosedLoop, Mode, Shape, Trajectory, run_trajectory_into};
    let session = load_session(session_path)?;
    let models = super::track::session_models(&session)?;
    if session.plant.is_none() {
        anyhow::bail!(
            "the creep test holds a step under the dynamic feedforward, which inverts the measured plant: measure it first with `experiment sweep --save-session FILE`"
        );
    }
    // A shaped step (20 ms at constant velocity with 5 ms blends), which the dynamic
    // feedforward follows without ringing; the record starts as it lands.
    let (pass_s, blend_s) = (0.02, 0.005);
    let traj = Trajectory::new(
        Shape::Ramp {
            from_um: 0.0,
            to_um: step_um,
            pass_s,
            blend_s,
            hold_s,
        },
        1.0,
    );
    traj.validate()?;
    // Three holds, each from rest on a fresh stage: without compensation (the creep
    // itself), with the first fit compensated (what it left, fitted again and added: the
    // hysteresis inverse's small reversal as the compensation eases the drive off is
    // part of the path), and with the sum (the figure reported).
    let dt = 1.0 / session.control.control_rate_hz;
    let t_step = traj.ramp_in_s + pass_s + blend_s;
    let hold = |creep: Option<&CreepModels>| -> Result<(Vec<f64>, [Vec<f64>; 2])> {
        let mut config = session.control.clone();
        config.mode = Mode::DynamicFeedforward;
        let mut stage = open_stage(stage, &session)?;
        let record = {
            let mut lp =
                ClosedLoop::measured(&mut stage, config, models, session.plant.clone(), creep)?;
            // 100 samples per decade of time after the step, each the mean of its ticks.
            let mut bins: Vec<(f64, [f64; 2], usize)> = Vec::new();
            let r = run_trajectory_into(&mut lp, &traj, step_um, &mut |s| {
                let t = s.t_s - t_step;
                if t <= 0.0 {
                    return;
                }
                let bin = (100.0 * (t / 1e-3).max(1.0).log10()).floor();
                match bins.last_mut() {
                    Some((b, sum, n)) if *b == bin => {
                        sum[0] += s.measured_um[0];
                        sum[1] += s.measured_um[1];
                        *n += 1;
                    }
                    _ => bins.push((bin, s.measured_um, 1)),
                }
            });
            if !r.trips.is_empty() {
                anyhow::bail!("the creep test tripped: {}", r.trips.join("; "));
            }
            bins
        };
        stage.go_safe().context("returning the stage to 0 V")?;
        // Each bin's time: the middle of its ticks (the bins are contiguous from the step).
        let mut t_first = 0.0;
        let (mut t, mut x, mut y) = (Vec::new(), Vec::new(), Vec::new());
        for (_, sum, n) in &record {
            let n = *n as f64;
            t.push(t_first + 0.5 * n * dt);
            t_first += n * dt;
            x.push(sum[0] / n);
            y.push(sum[1] / n);
        }
        Ok((t, [x, y]))
    };
    let drift = |t: &[f64], v: &[f64]| {
        let from = t.iter().position(|&ti| ti >= 0.5).unwrap_or(0);
        100.0 * (v[v.len() - 1] - v[from]).abs() / step_um
    };
    let source = format!(
        "a {step_um} µm step held {hold_s} s under dynamic feedforward, fitted and refined once ({}), {}",
        session.name,
        piezo_workbench::plant::utc_now_rfc3339()
    );
    let (t0, raw) = hold(None)?;
    let first = CreepModels {
        x: fit(&t0, &raw[0])?,
        y: fit(&t0, &raw[1])?,
        source: source.clone(),
    };
    let (t1, left) = hold(Some(&first))?;
    // The compensation's efficiency e: the share of the creep the first fit took out.
    // The compensation eases the drive off on the hysteresis inverse's reversal branch,
    // whose slope the model (fitted to full loops) gets wrong by several %, so e is not
    // 1. What the first fit left is fitted and added scaled by 1/e, a Newton step rather
    // than a fixed-point one, so that a gain error does not leave (1 − e)² behind.
    let signed = |t: &[f64], v: &[f64]| {
        let from = t.iter().position(|&ti| ti >= 0.5).unwrap_or(0);
        v[v.len() - 1] - v[from]
    };
    let add = |a: &piezo_workbench::control::creep::CreepModel,
               b: piezo_workbench::control::creep::CreepModel,
               e: f64| {
        let mut m = a.clone();
        for (w, r) in m.weight.iter_mut().zip(&b.weight) {
            *w += r / e;
        }
        m.fit_rms_um = b.fit_rms_um;
        m
    };
    let efficiency = |axis: usize| {
        let (d0, d1) = (signed(&t0, &raw[axis]), signed(&t1, &left[axis]));
        let e = if d0.abs() > 1e-9 { 1.0 - d1 / d0 } else { 1.0 };
        e.clamp(0.5, 1.5)
    };
    let models = CreepModels {
        x: add(&first.x, fit(&t1, &left[0])?, efficiency(0)),
        y: add(&first.y, fit(&t1, &left[1])?, efficiency(1)),
        source,
    };
    let (t2, held) = hold(Some(&models))?;
    let view = CreepJson {
        step_um,
        hold_s,
        drift_pct_x: drift(&t0, &raw[0]),
        drift_pct_y: drift(&t0, &raw[1]),
        compensated_drift_pct_x: drift(&t2, &held[0]),
        compensated_drift_pct_y: drift(&t2, &held[1]),
        creep: &models,
    };
    let mut rows = vec![
        row(
            "drift X (0.5 s to end)",
            view.drift_pct_x,
            3,
            "% of step",
            "",
        ),
        row(
            "drift Y (0.5 s to end)",
            view.drift_pct_y,
            3,
            "% of step",
            "",
        ),
        row(
            "compensated drift X",
            view.compensated_drift_pct_x,
            3,
            "% of step",
            "≤ 0.1",
        ),
        row(
            "compensated drift Y",
            view.compensated_drift_pct_y,
            3,
            "% of step",
            "≤ 0.1",
        ),
        row("fit residual X", models.x.fit_rms_um * 1e3, 1, "nm rms", ""),
        row("fit residual Y", models.y.fit_rms_um * 1e3, 1, "nm rms", ""),
    ];
    for (name, m) in [("X", &models.x), ("Y", &models.y)] {
        for (tau, w) in m.tau_s.iter().zip(&m.weight) {
            rows.push(row(
                format!("{name} weight at τ = {tau:.3} s"),
                100.0 * w,
                3,
                "%",
                "",
            ));
        }
    }
    emit(
        json,
        &view,
        "Creep of a held step under dynamic feedforward",
        &rows,
    )?;
    if let Some(path) = save_session {
        let mut target = if path.exists() {
            piezo_workbench::session::Session::load(path)?
        } else {
            session.clone()
        };
        target.model.creep = Some(models);
        target.save(path)?;
        eprintln!("saved the creep model to {}", path.display());
    }
    Ok(())
}
