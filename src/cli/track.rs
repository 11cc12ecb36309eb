//! `track`: a trajectory on the simulated stage under a chosen controller.

use std::path::{Path, PathBuf};

use anyhow::{Result, anyhow};
use piezo_workbench::control::controller::common_travel_um;
use piezo_workbench::control::learning::{Iteration, LearnedTable};
use piezo_workbench::control::metrics::{StepMetrics, step};
use piezo_workbench::control::{
    ClosedLoop, Mode, RunRecord, Sample, Shape, Trajectory, run_trajectory_blocks,
    run_trajectory_with,
};
use piezo_workbench::hysteresis::BoucWenParams;
use piezo_workbench::session::Session;
use serde::Serialize;

use super::table::{Row, emit, row};
use super::{JsonOpt, SessionOpt, StageOpt, choice, load_session, open_stage};

pub use piezo_workbench::control::trajectory::{Axes, Kind};

/// `track`: a trajectory on the stage under a controller.
#[derive(Debug, Clone, clap::Args)]
pub struct TrackArgs {
    /// The trajectory.
    #[arg(long = "trajectory", value_name = "TRAJECTORY", value_parser = choice::<Kind>())]
    pub kind: Kind,
    /// Stroke (sine, step) or diameter (circle, spiral), µm.
    #[arg(long, default_value_t = 48.0)]
    pub amplitude_um: f64,
    /// Frequency, Hz (default 0.5 for the sine, 1 for circle and spiral).
    #[arg(long)]
    pub freq_hz: Option<f64>,
    /// Cycles (default 3; the spiral 4).
    #[arg(long)]
    pub cycles: Option<f64>,
    /// The controller.
    #[arg(long = "controller", value_name = "CONTROLLER", value_parser = choice::<Mode>())]
    pub mode: Mode,
    /// Which axes follow the path; a held axis stays at the path's centre, and its error
    /// is reported as `cross_axis_pct`.
    #[arg(long, value_name = "AXES", value_parser = choice::<Axes>(), default_value = "both")]
    pub axes: Axes,
    /// The simulated stage's noise seed (the session's by default).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Airborne: the measured run's length, s (default 10).
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Airborne: the pixel pitch the residual is also given in, µm.
    #[arg(long, default_value_t = 4.6)]
    pub pixel_um: f64,
    /// How long a step (or a ramp) is held after it, s (reported: `drift_pct`, the
    /// position's change from 0.5 s after it lands to the end, as % of the step).
    #[arg(long)]
    pub hold_s: Option<f64>,
    #[command(flatten)]
    pub session: SessionOpt,
    #[command(flatten)]
    pub json: JsonOpt,
    /// Write every control tick to this CSV.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Learn a feedforward correction over N iterations (ILC) before the reported run.
    #[arg(long, value_name = "N")]
    pub learn: Option<usize>,
    /// Replay the correction learned on this trajectory and controller (the session's
    /// `learned` table) without learning.
    #[arg(long, conflicts_with = "learn")]
    pub replay: bool,
    /// Write the session with the learned table here (the session's other sections
    /// unchanged; the previous file survives a failed write).
    #[arg(long, requires = "learn")]
    pub save_session: Option<PathBuf>,
    #[command(flatten)]
    pub stage: StageOpt,
}

impl TrackArgs {
    /// Runs the trajectory and prints its figures.
    pub fn run(&self) -> Result<()> {
        track(
            self,
            self.session.session.as_deref(),
            self.json.json,
            self.out.as_deref(),
            &self.stage.stage,
        )
    }
}

/// The feedforward models of a session, or a clear error.
pub fn session_models(session: &Session) -> Result<[BoucWenParams; 2]> {
    let need = |m: Option<BoucWenParams>, axis: &str| {
        m.ok_or_else(|| anyhow!("the session has no {axis} hysteresis model; fit one with `piezo-workbench fit SWEEP.csv --axis {} --save-session FILE`", axis.to_lowercase()))
    };
    Ok([need(session.model.x, "X")?, need(session.model.y, "Y")?])
}

/// The trajectory `track` runs, centred in the models' travel range.
pub fn trajectory(args: &TrackArgs, models: &[BoucWenParams; 2]) -> Result<Trajectory> {
    let a = args.amplitude_um;
    let travel = common_travel_um(models, 150.0).unwrap_or(f64::INFINITY);
    let mut t = piezo_workbench::control::trajectory::standard(
        args.kind,
        a,
        args.freq_hz,
        args.cycles,
        travel,
    )?;
    t.axes = args.axes;
    if let Some(hold) = args.hold_s {
        match &mut t.shape {
            // The step's path lasts `at_s + cycles`: the hold is the part after the step.
            Shape::Step { .. } => t.cycles = hold,
            Shape::Ramp { hold_s, .. } => *hold_s = hold,
            _ => {
                return Err(anyhow!(
                    "--hold-s holds a step or a ramp at its end, not a {}",
                    t.shape.name()
                ));
            }
        }
        t.validate()?;
    }
    Ok(t)
}

/// Runs a trajectory under a controller on a session's simulated stage, handing every
/// tick to `sink` as it happens. A host loop keeps no ticks (its figures are computed
/// as it goes), so memory stays flat however long the run; `keep` also keeps them in the
/// record (a step run needs them for its step figures).
pub fn run(
    session: &Session,
    args: &TrackArgs,
    stage: &str,
    keep: bool,
    corrections: &[[f64; 2]],
    sink: &mut dyn FnMut(&Sample),
) -> Result<RunRecord> {
    let models = session_models(session)?;
    let traj = trajectory(args, &models)?;
    let mut stage = open_stage(stage, session)?;
    let mut config = session.control.clone();
    config.mode = args.mode;
    let caps = stage.capabilities();
    let feedback = args.mode.uses_feedback();
    if args.mode.is_dynamic() && session.plant.is_none() {
        return Err(anyhow!(
            "the {} controller inverts the measured plant, and the session has none: measure it with `piezo-workbench experiment sweep --save-session FILE`",
            args.mode.name()
        ));
    }
    // A host loop (its configuration), or none: a board plays whole segments.
    let host = if caps.host_closed_loop
        && feedback
        && caps
            .host_loop_max_rate_hz
            .is_some_and(|m| m < config.control_rate_hz)
    {
        let max_hz = caps.host_loop_max_rate_hz.unwrap_or(0.0);
        Some(link_rate_loop(session, &caps, config.clone(), max_hz)?)
    } else if caps.host_closed_loop && feedback {
        // Both axes' gains are gated on the measured plant; without one, the run goes
        // ahead on the simulated stage with a warning (the detector still watches it).
        match piezo_workbench::control::tuning::gate(session.plant.as_ref(), &config) {
            // Learning trials (with a correction) run quietly.
            Ok(_) if !corrections.is_empty() => {}
            Ok([ax, ay]) => eprintln!(
                "predicted on the measured plant at {:.0} Hz: gain margin X {:.1} / Y {:.1} dB, phase margin X {:.1} / Y {:.1}°, bandwidth X {:.1} / Y {:.1} Hz",
                config.control_rate_hz,
                ax.figures.gain_margin_db,
                ay.figures.gain_margin_db,
                ax.figures.phase_margin_deg,
                ay.figures.phase_margin_deg,
                ax.figures.bandwidth_hz,
                ay.figures.bandwidth_hz
            ),
            Err(e @ piezo_workbench::control::tuning::GateError::NoPlant) => {
                eprintln!("warning: {e}")
            }
            Err(e) => return Err(e.into()),
        }
        Some(config.clone())
    } else if !corrections.is_empty()
        && caps.host_closed_loop
        && caps
            .host_loop_max_rate_hz
            .is_none_or(|m| m >= config.control_rate_hz)
    {
        // A learned correction is applied tick by tick: a feedforward run with one goes
        // through the host loop too (it reads no measurement).
        Some(config.clone())
    } else if !corrections.is_empty() {
        return Err(anyhow!(
            "a learned correction is applied tick by tick, at the session's control rate, which this link cannot keep"
        ));
    } else {
        None
    };
    let record = if let Some(config) = host {
        stream(
            &mut stage,
            config,
            models,
            session,
            &traj,
            args.amplitude_um,
            keep,
            corrections,
            sink,
        )
    } else {
        // A board plays whole segments: the run is in memory anyway.
        run_trajectory_blocks(
            stage.as_mut(),
            &config,
            models,
            session.plant.as_ref(),
            session.model.creep.as_ref(),
            &session.model.class_models(),
            &traj,
            args.amplitude_um,
        )
        .inspect(|r| r.samples.iter().for_each(&mut *sink))
        .map_err(anyhow::Error::from)
    };
    let safe = stage.go_safe();
    let record = record?;
    safe.map_err(|e| anyhow!("returning the stage to 0 V: {e}"))?;
    Ok(record)
}

/// A host loop over `stage` with the session's measured plant and creep, run through
/// [`run_trajectory_with`], keeping the ticks only if asked.
#[allow(clippy::too_many_arguments)]
fn stream<S: piezo_workbench::stage::Stage>(
    stage: S,
    config: piezo_workbench::control::ControlConfig,
    models: [BoucWenParams; 2],
    session: &Session,
    traj: &Trajectory,
    stroke_um: f64,
    keep: bool,
    corrections: &[[f64; 2]],
    sink: &mut dyn FnMut(&Sample),
) -> Result<RunRecord> {
    let mut lp = ClosedLoop::measured(
        stage,
        config,
        models,
        session.plant.clone(),
        session.model.creep.as_ref(),
    )?;
    lp.set_class_models(session.model.class_models());
    let lp = &mut lp;
    let mut kept = Vec::new();
    let mut record = run_trajectory_with(lp, traj, stroke_um, corrections, &mut |s| {
        if keep {
            kept.push(*s);
        }
        sink(s);
    });
    record.samples = kept;
    Ok(record)
}

/// A host loop over a slow link: the control rate drops to what the link keeps (a whole
/// divisor of the stage's rate), each tick's voltage step to one sample's slew, and the
/// user is told what the session's gains do at that rate (the linear model's margins);
/// an unstable prediction is refused. Returns the loop's configuration at that rate.
fn link_rate_loop(
    session: &Session,
    caps: &piezo_workbench::stage::Capabilities,
    mut config: piezo_workbench::control::ControlConfig,
    max_hz: f64,
) -> Result<piezo_workbench::control::ControlConfig> {
    if max_hz.is_nan() || max_hz < 1.0 {
        return Err(anyhow!(
            "the link allows no host loop (measured rate {max_hz:.1} Hz)"
        ));
    }
    let session_rate = config.control_rate_hz;
    config =
        piezo_workbench::control::link_rate_config(config, caps, session.hardware.slew_v_per_s);
    let rate = config.control_rate_hz;
    let [ax, ay] = piezo_workbench::control::tuning::gate(session.plant.as_ref(), &config)?;
    eprintln!(
        "host loop over the link at {rate:.1} Hz (the session's gains were set for {session_rate:.0} Hz), on the measured plant: predicted gain margin X {:.1} / Y {:.1} dB, phase margin X {:.1} / Y {:.1}°, bandwidth X {:.1} / Y {:.1} Hz; voltage slew held to {:.0} V/s so each tick is one sample's step",
        ax.figures.gain_margin_db,
        ay.figures.gain_margin_db,
        ax.figures.phase_margin_deg,
        ay.figures.phase_margin_deg,
        ax.figures.bandwidth_hz,
        ay.figures.bandwidth_hz,
        config.slew_v_per_s
    );
    Ok(config)
}

#[derive(Serialize)]
struct TrackJson<'a> {
    max_err_x_um: f64,
    max_err_y_um: f64,
    rms_err_x_um: f64,
    rms_err_y_um: f64,
    err_pct_x: f64,
    err_pct_y: f64,
    e_rms_pct_x: f64,
    e_rms_pct_y: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    cross_axis_pct: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    drift_pct: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    residual_rms_um: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    residual_peak_um: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    residual_px_rms: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    bound_rms_um: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    bound_peak_um: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    bound_instant_rms_um: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    above_tenth_px_pct: Option<f64>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    iterations: Vec<Iteration>,
    #[serde(skip_serializing_if = "Option::is_none")]
    radial_max_um: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    radial_rms_um: Option<f64>,
    phase_lag_x_deg: Option<f64>,
    phase_lag_y_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    step_x: Option<StepMetrics>,
    #[serde(skip_serializing_if = "Option::is_none")]
    step_y: Option<StepMetrics>,
    trips: &'a [String],
    #[serde(skip_serializing_if = "<[String]>::is_empty")]
    warnings: &'a [String],
    controller: &'static str,
    samples: usize,
}

/// The `track` subcommand.
pub fn track(
    args: &TrackArgs,
    session: Option<&Path>,
    json: bool,
    out: Option<&Path>,
    stage: &str,
) -> Result<()> {
    let mut session = load_session(session)?;
    if let Some(seed) = args.seed {
        session.stage.seed = seed;
    }
    if args.kind == Kind::Airborne {
        return airborne(&session, args, json, stage);
    }
    if stage.starts_with("pyrpl://") {
        return track_on_board(&session, args, json, stage);
    }
    let planned = trajectory(args, &session_models(&session)?)?;
    // Step figures need the ticks; a long hold keeps none (its drift is taken as it
    // goes).
    let keep = args.kind == Kind::Step && planned.path_duration_s() <= 10.0;
    let mut drift = Drift::of(&planned);
    let mut observe = |s: &Sample| {
        if let Some(d) = &mut drift {
            d.push(s);
        }
    };
    let mut corrections = Vec::new();
    let mut iterations = Vec::new();
    if let Some(n) = args.learn {
        let table = learn(&session, args, stage, n)?;
        corrections = table.corrections();
        iterations = table.iterations.clone();
        if let Some(path) = &args.save_session {
            let mut target = if path.exists() {
                Session::load(path)?
            } else {
                session.clone()
            };
            target.learned = Some(table.clone());
            target.save(path)?;
            eprintln!("saved the learned table to {}", path.display());
        }
        session.learned = Some(table);
    } else if args.replay {
        let traj = trajectory(args, &session_models(&session)?)?;
        match &session.learned {
            Some(t) if t.matches(&traj, args.mode, session.control.control_rate_hz) => {
                corrections = t.corrections();
            }
            Some(t) => {
                return Err(anyhow!(
                    "the session's learned table is for a {} run under {} at {} Hz, not this one: learn it with --learn N --save-session FILE",
                    t.trajectory.shape.name(),
                    t.mode.name(),
                    t.control_rate_hz
                ));
            }
            None => {
                return Err(anyhow!(
                    "the session has no learned table: learn one with --learn N --save-session FILE"
                ));
            }
        }
    }
    let r = match out {
        Some(out) => run_to_file(&session, args, stage, keep, &corrections, out, &mut observe)?,
        None => run(&session, args, stage, keep, &corrections, &mut observe)?,
    };
    let drift_pct = drift.as_ref().and_then(Drift::pct);
    report(args, json, &r, Some(&planned), drift_pct, None, iterations)
}

/// Prints a run's figures (with the airborne preset's, for that run).
fn report(
    args: &TrackArgs,
    json: bool,
    r: &RunRecord,
    planned: Option<&Trajectory>,
    drift_pct: Option<f64>,
    air: Option<piezo_workbench::control::airborne::AirborneFigures>,
    iterations: Vec<Iteration>,
) -> Result<()> {
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    let m = &r.metrics;
    // Step figures, for a step trajectory.
    let (step_x, step_y) = match (&args.kind, planned.map(|t| t.shape.clone())) {
        (
            Kind::Step,
            Some(Shape::Step {
                from_um,
                to_um,
                at_s,
            }),
        ) => {
            let ramp = Trajectory::new(
                Shape::Step {
                    from_um,
                    to_um,
                    at_s,
                },
                1.0,
            )
            .ramp_in_s;
            let t: Vec<f64> = r.samples.iter().map(|s| s.t_s).collect();
            let ax = |i: usize| {
                r.samples
                    .iter()
                    .map(|s| s.measured_um[i])
                    .collect::<Vec<f64>>()
            };
            (
                step(&t, &ax(0), from_um, to_um, ramp + at_s, 2.0),
                step(&t, &ax(1), from_um, to_um, ramp + at_s, 2.0),
            )
        }
        _ => (None, None),
    };
    let j = TrackJson {
        max_err_x_um: m.max_err_x_um,
        max_err_y_um: m.max_err_y_um,
        rms_err_x_um: m.rms_err_x_um,
        rms_err_y_um: m.rms_err_y_um,
        err_pct_x: m.err_pct_x,
        err_pct_y: m.err_pct_y,
        e_rms_pct_x: 100.0 * m.rms_err_x_um / args.amplitude_um,
        e_rms_pct_y: 100.0 * m.rms_err_y_um / args.amplitude_um,
        cross_axis_pct: args.axes.held().map(|i| [m.err_pct_x, m.err_pct_y][i]),
        drift_pct,
        residual_rms_um: air.map(|a| a.residual_rms_um),
        residual_peak_um: air.map(|a| a.residual_peak_um),
        residual_px_rms: air.map(|a| a.residual_px_rms),
        bound_rms_um: air.map(|a| a.bound_rms_um),
        bound_peak_um: air.map(|a| a.bound_peak_um),
        bound_instant_rms_um: air.map(|a| a.bound_instant_rms_um),
        above_tenth_px_pct: air.map(|a| a.above_tenth_px_pct),
        iterations,
        radial_max_um: m.radial_max_um,
        radial_rms_um: m.radial_rms_um,
        phase_lag_x_deg: m.phase_lag_x_deg,
        phase_lag_y_deg: m.phase_lag_y_deg,
        step_x: step_x.clone(),
        step_y,
        trips: &r.trips,
        warnings: &r.warnings,
        controller: r.mode.name(),
        samples: m.samples,
    };
    let mut rows: Vec<Row> = vec![
        row(
            "max error X",
            m.max_err_x_um,
            3,
            "µm",
            "ff 2.23, composite 0.43",
        ),
        row(
            "max error Y",
            m.max_err_y_um,
            3,
            "µm",
            "ff 2.15, composite 0.47",
        ),
        row("RMS error X", m.rms_err_x_um, 3, "µm", ""),
        row("RMS error Y", m.rms_err_y_um, 3, "µm", ""),
        row(
            "max error X / stroke",
            m.err_pct_x,
            2,
            "%",
            "ff 4.65, composite 0.90",
        ),
        row(
            "max error Y / stroke",
            m.err_pct_y,
            2,
            "%",
            "ff 4.45, composite 0.98",
        ),
    ];
    if let Some(rad) = m.radial_max_um {
        rows.push(row("max radial error", rad, 3, "µm", "submicron"));
    }
    if let Some(lag) = m.phase_lag_x_deg {
        rows.push(row("phase lag X", lag, 2, "°", ""));
    }
    if let Some(sx) = &step_x {
        rows.push(row(
            "rise time X (10–90 %)",
            sx.rise_time_s * 1e3,
            2,
            "ms",
            "",
        ));
        rows.push(row("overshoot X", sx.overshoot_pct, 2, "%", ""));
        rows.push(row(
            "settling time X (2 %)",
            sx.settling_time_s * 1e3,
            2,
            "ms",
            "",
        ));
        rows.push(row(
            "steady-state error X",
            sx.steady_state_error_um,
            4,
            "µm",
            "",
        ));
    }
    emit(
        json,
        &j,
        &format!(
            "Tracking with the {} controller{}",
            r.mode.name(),
            if r.trips.is_empty() {
                String::new()
            } else {
                format!(" — TRIPPED: {}", r.trips.join("; "))
            }
        ),
        &rows,
    )
}

/// Runs with every tick streamed to `path` as CSV (atomically: the file appears only
/// when the run is over and written; a failed run or write leaves what was there).
fn run_to_file(
    session: &Session,
    args: &TrackArgs,
    stage: &str,
    keep: bool,
    corrections: &[[f64; 2]],
    path: &Path,
    observe: &mut dyn FnMut(&Sample),
) -> Result<RunRecord> {
    use piezo_workbench::worker::recorder::{SAMPLES_CSV_HEADER, write_sample_row};
    let header = [
        format!("# piezo-workbench track, controller {}", args.mode.name()),
        SAMPLES_CSV_HEADER.to_owned(),
    ];
    // The trips are known only at the end; they are in the printed figures.
    stream_csv(path, &header, |rows| {
        run(session, args, stage, keep, corrections, &mut |s| {
            observe(s);
            rows.row(|mut w| write_sample_row(&mut w, s));
        })
    })
}

/// A CSV being streamed: rows go to the file until one fails to write, and that error
/// is kept (the run may go on; the file will not be kept).
struct RowWriter<'a> {
    w: &'a mut dyn std::io::Write,
    error: Option<std::io::Error>,
}

impl RowWriter<'_> {
    /// Writes one row unless an earlier one failed; whether all rows so far were
    /// written.
    fn row(&mut self, write: impl FnOnce(&mut dyn std::io::Write) -> std::io::Result<()>) -> bool {
        if self.error.is_none()
            && let Err(e) = write(&mut *self.w)
        {
            self.error = Some(e);
        }
        self.error.is_none()
    }
}

/// Runs `run` with its rows streamed to `path` after the `header` lines, written
/// atomically: the file appears only when the run is over and every row was written; a
/// failed run or write leaves what was there.
fn stream_csv<T>(
    path: &Path,
    header: &[String],
    run: impl FnOnce(&mut RowWriter<'_>) -> Result<T>,
) -> Result<T> {
    use std::io::Write as _;
    let mut outcome: Option<Result<T>> = None;
    let written = piezo_workbench::atomic_file::write_with(path, |file| {
        let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
        for line in header {
            writeln!(w, "{line}")?;
        }
        let mut rows = RowWriter {
            w: &mut w,
            error: None,
        };
        let result = run(&mut rows);
        if let Some(e) = rows.error.take() {
            return Err(e);
        }
        let failed = result.is_err();
        outcome = Some(result);
        if failed {
            return Err(std::io::Error::other("the run failed"));
        }
        w.flush()
    });
    match (outcome, written) {
        (Some(Err(e)), _) => Err(e),
        (Some(Ok(r)), Ok(())) => Ok(r),
        (_, Err(e)) => Err(anyhow!("{}: {e}", path.display())),
        (None, Ok(())) => Err(anyhow!("{}: the run did not start", path.display())),
    }
}

/// Learns a correction for this trajectory and controller over `iterations` updates
/// (ILC, [`piezo_workbench::control::learning`]), each trial from rest; on the simulated
/// stage each trial draws fresh noise (its seed moves on), as repeated runs on a rig
/// would. Prints each trial's figures to stderr.
fn learn(
    session: &Session,
    args: &TrackArgs,
    stage: &str,
    iterations: usize,
) -> Result<LearnedTable> {
    use piezo_workbench::control::learning::{Learner, LearningConfig, learn};
    if !args.mode.uses_feedforward() {
        return Err(anyhow!(
            "--learn corrects the feedforward: use a controller with one (ff, composite, dynamic-ff or dynamic), not {}",
            args.mode.name()
        ));
    }
    let plant = session.plant.as_ref().ok_or_else(|| {
        anyhow!(
            "learning inverts the measured plant, and the session has none: measure it with `piezo-workbench experiment sweep --save-session FILE`"
        )
    })?;
    let traj = trajectory(args, &session_models(session)?)?;
    let dt = 1.0 / session.control.control_rate_hz;
    let ticks = (traj.duration_s() / dt).round() as usize;
    let learner = Learner::new(
        plant,
        &session.control.designs(),
        args.mode,
        dt,
        ticks,
        &LearningConfig::default(),
    );
    eprintln!(
        "learning over {iterations} iterations ({ticks} ticks a trial, Q-filter corner {:.0} Hz)",
        learner.q_corner_hz()
    );
    let mut trial_no = 0u64;
    let mut trial = |c: &[[f64; 2]]| -> Result<(Iteration, Vec<[f64; 2]>)> {
        let mut s = session.clone();
        s.stage.seed = s.stage.seed.wrapping_add(trial_no);
        trial_no += 1;
        let mut errors = Vec::with_capacity(ticks);
        let r = run(&s, args, stage, false, c, &mut |x| errors.push(x.error_um))?;
        if !r.trips.is_empty() {
            return Err(anyhow!(
                "trial {} tripped: {}",
                trial_no - 1,
                r.trips.join("; ")
            ));
        }
        Ok((Iteration::of(&r.metrics), errors))
    };
    let out = learn(&learner, ticks, iterations, &mut trial, &mut |j, it| {
        eprintln!(
            "  trial {j:>2}: rms {:.4} µm, max {:.4} µm",
            it.e_rms_um, it.e_max_um
        )
    })?;
    if let Some(why) = &out.stopped {
        eprintln!("{why}");
    }
    Ok(out.into_table(traj, args.mode, session.control.control_rate_hz))
}

/// The drift of a held step: the mean position over [`DRIFT_WINDOW_S`] from
/// [`DRIFT_FROM_S`] after the step, against the mean over the hold's last window, as %
/// of the step (the worse axis).
struct Drift {
    step_um: f64,
    from_s: f64,
    end_s: f64,
    start: ([f64; 2], usize),
    last: std::collections::VecDeque<[f64; 2]>,
    window: usize,
}

/// When the drift's first window starts after the step, s (its ringing is over).
const DRIFT_FROM_S: f64 = 0.5;

/// How long each window the drift averages is, s.
const DRIFT_WINDOW_S: f64 = 0.01;

impl Drift {
    /// A watch for a step (or a ramp, a shaped step) held at least a second past
    /// [`DRIFT_FROM_S`] after it lands.
    fn of(t: &Trajectory) -> Option<Self> {
        let (step_um, lands_s) = match t.shape {
            Shape::Step {
                from_um,
                to_um,
                at_s,
            } => ((to_um - from_um).abs(), at_s),
            Shape::Ramp {
                from_um,
                to_um,
                pass_s,
                blend_s,
                ..
            } => ((to_um - from_um).abs(), pass_s + blend_s),
            _ => return None,
        };
        (t.path_duration_s() - lands_s > DRIFT_FROM_S + 1.0).then(|| Self {
            step_um,
            from_s: t.ramp_in_s + lands_s + DRIFT_FROM_S,
            end_s: t.ramp_in_s + t.path_duration_s(),
            start: ([0.0; 2], 0),
            last: std::collections::VecDeque::new(),
            window: 0,
        })
    }

    fn push(&mut self, s: &Sample) {
        if s.t_s < self.from_s || s.t_s > self.end_s + 1e-12 {
            return;
        }
        if s.t_s < self.from_s + DRIFT_WINDOW_S {
            self.start.0[0] += s.measured_um[0];
            self.start.0[1] += s.measured_um[1];
            self.start.1 += 1;
            self.window = self.start.1;
        }
        self.last.push_back(s.measured_um);
        if self.last.len() > self.window.max(1) {
            self.last.pop_front();
        }
    }

    fn pct(&self) -> Option<f64> {
        let n = self.start.1;
        if n == 0 || self.last.len() < n || self.step_um <= 0.0 {
            return None;
        }
        let end = self
            .last
            .iter()
            .fold([0.0; 2], |a, m| [a[0] + m[0], a[1] + m[1]]);
        let d = |i: usize| (end[i] - self.start.0[i]).abs() / n as f64;
        Some(100.0 * d(0).max(d(1)) / self.step_um)
    }
}

/// Runs the airborne preset once, handing each tick to a sink that may stop it.
type AirborneRunner<'a> = dyn FnMut(
        &mut dyn FnMut(&piezo_workbench::control::airborne::AirborneTick) -> bool,
    ) -> Result<piezo_workbench::control::airborne::AirborneRun>
    + 'a;

/// `track --trajectory airborne --out FILE`: the run streamed to `path` as it goes (the
/// samples' columns, then the true shift, the residual and the bound's residual per
/// axis), written atomically.
fn airborne_to_file(
    path: &Path,
    args: &TrackArgs,
    run_with: &mut AirborneRunner<'_>,
) -> Result<piezo_workbench::control::airborne::AirborneRun> {
    use piezo_workbench::worker::recorder::{SAMPLES_CSV_HEADER, write_sample_fields};
    let header = [
        format!(
            "# piezo-workbench track, airborne preset (synthetic), controller {}",
            args.mode.name()
        ),
        format!(
            "{SAMPLES_CSV_HEADER},shift_x_um,shift_y_um,residual_x_um,residual_y_um,bound_x_um,bound_y_um"
        ),
    ];
    stream_csv(path, &header, |rows| {
        run_with(&mut |t| {
            rows.row(|mut w| {
                write_sample_fields(&mut w, &t.sample)?;
                writeln!(
                    w,
                    ",{:.5},{:.5},{:.5},{:.5},{:.5},{:.5}",
                    t.shift_um[0],
                    t.shift_um[1],
                    t.residual_um[0],
                    t.residual_um[1],
                    t.bound_um[0],
                    t.bound_um[1]
                )
            })
        })
    })
}

/// `track --trajectory airborne`: the synthetic image shift
/// ([`piezo_workbench::control::airborne`]) followed through the gyro's latency by the
/// predictor and the stage's loop; the residual is the true shift minus the stage's
/// position, the bound what a perfect stage fed the same predictor would leave.
fn airborne(session: &Session, args: &TrackArgs, json: bool, stage: &str) -> Result<()> {
    use piezo_workbench::control::airborne::{
        Airborne, AirborneConfig, AirborneRun, AirborneTick, run_airborne,
    };
    let models = session_models(session)?;
    if args.mode.is_dynamic() && session.plant.is_none() {
        return Err(anyhow!(
            "the {} controller inverts the measured plant, and the session has none: measure it with `piezo-workbench experiment sweep --save-session FILE`",
            args.mode.name()
        ));
    }
    let travel = common_travel_um(&models, 150.0).unwrap_or(50.0);
    let config = AirborneConfig {
        seed: args.seed.unwrap_or(1),
        duration_s: args.duration_s.unwrap_or(10.0),
        pixel_um: args.pixel_um,
        ..AirborneConfig::default()
    };
    let mut control = session.control.clone();
    control.mode = args.mode;
    let dt = 1.0 / control.control_rate_hz;
    let mut air = Airborne::new(config, dt, [0.5 * travel; 2])?;
    let mut st = open_stage(stage, session)?;
    if !st.capabilities().host_closed_loop {
        return Err(anyhow!(
            "the airborne preset needs a host loop (its reference is predicted as it happens)"
        ));
    }
    let mut run_with = |sink: &mut dyn FnMut(&AirborneTick) -> bool| -> Result<AirborneRun> {
        let mut lp = ClosedLoop::measured(
            &mut st,
            control.clone(),
            models,
            session.plant.clone(),
            session.model.creep.as_ref(),
        )?;
        Ok(run_airborne(&mut lp, &mut air, sink))
    };
    let run = match args.out.as_deref() {
        None => run_with(&mut |_| true)?,
        Some(path) => airborne_to_file(path, args, &mut run_with)?,
    };
    st.go_safe()
        .map_err(|e| anyhow!("returning the stage to 0 V: {e}"))?;
    eprintln!(
        "airborne (synthetic) seed {}, {} s: residual {:.3} µm rms, {:.3} µm peak ({:.4} px rms at {} µm); bound {:.3} µm rms (a perfect stage in this loop; {:.3} µm for a loop that takes no time)",
        config.seed,
        config.duration_s,
        run.figures.residual_rms_um,
        run.figures.residual_peak_um,
        run.figures.residual_px_rms,
        config.pixel_um,
        run.figures.bound_rms_um,
        run.figures.bound_instant_rms_um
    );
    report(
        args,
        json,
        &run.record,
        None,
        None,
        Some(run.figures),
        Vec::new(),
    )
}

/// `track --stage pyrpl://…`: a sine on the board-side loop (the session's X loop loaded
/// onto the board), beside the same loop run by the host on the simulated stage.
fn track_on_board(session: &Session, args: &TrackArgs, json: bool, url: &str) -> Result<()> {
    use piezo_workbench::stage::pyrpl::{client, iir::IirFormat, loader, response};
    if args.kind != Kind::Sine || args.mode != piezo_workbench::control::Mode::Feedback {
        return Err(anyhow!(
            "on a PyRPL board, `track` runs a sine under the board-side feedback loop: use --trajectory sine --controller feedback"
        ));
    }
    let models = session_models(session)?;
    let planned = trajectory(args, &models)?;
    let freq_hz = planned.freq_hz().unwrap_or(0.5);
    // The sine's centre: halfway between its extremes over the path.
    let (lo, hi) = (0..=2000)
        .map(|i| planned.reference(planned.duration_s() * f64::from(i) / 2000.0)[0])
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
            (lo.min(x), hi.max(x))
        });
    let centre_um = 0.5 * (lo + hi);
    let cycles = args.cycles.unwrap_or(3.0);
    let address = client::parse_url(url)?;
    let hw = &session.hardware;
    let plan = loader::plan(
        &session.control,
        piezo_workbench::stage::Axis::X,
        hw,
        1000,
        &IirFormat::PYRPL,
        [hw.amplifier_min_v, hw.amplifier_max_v],
    )?;
    let mut board = client::PyrplBoard::connect(&address, hw.clone())?;
    let on_board = (|| -> Result<_> {
        board.load(&plan)?;
        let t = response::track_sine_on_board(
            &mut board,
            &plan,
            freq_hz,
            args.amplitude_um,
            centre_um,
            cycles,
        )?;
        board.park()?;
        Ok(t)
    })();
    let on_board = match on_board {
        Ok(t) => t,
        Err(e) => {
            let _ = board.disarm();
            return Err(e);
        }
    };
    // The same loop, run by the host on the simulated stage, X only.
    let host_args = TrackArgs {
        axes: piezo_workbench::control::trajectory::Axes::X,
        ..args.clone()
    };
    let host = run(session, &host_args, "sim", false, &[], &mut |_| {})?;
    #[derive(serde::Serialize)]
    struct Report<'a> {
        stage: &'a str,
        controller: &'static str,
        board: response::BoardTracking,
        host_side: &'a piezo_workbench::control::metrics::TrackingMetrics,
        loaded: &'a loader::BoardLoop,
    }
    let m = &host.metrics;
    emit(
        json,
        &Report {
            stage: url,
            controller: "feedback",
            board: on_board,
            host_side: m,
            loaded: &plan,
        },
        &format!(
            "{:.0} µm sine at {} Hz on the board-side loop (X), beside the host's loop on the simulated stage",
            args.amplitude_um, freq_hz
        ),
        &[
            row("RMS error, board", on_board.rms_err_um, 3, "µm", ""),
            row("RMS error, host side", m.rms_err_x_um, 3, "µm", ""),
            row("max error, board", on_board.max_err_um, 3, "µm", ""),
            row("max error, host side", m.max_err_x_um, 3, "µm", ""),
            row("phase lag, board", on_board.phase_lag_deg, 2, "°", ""),
            row(
                "phase lag, host side",
                m.phase_lag_x_deg.unwrap_or(f64::NAN),
                2,
                "°",
                "",
            ),
        ],
    )
}
