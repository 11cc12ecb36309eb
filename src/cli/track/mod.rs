//! `track`: a trajectory on the simulated stage under a chosen controller.

use std::path::{Path, PathBuf};

use std::ops::ControlFlow;

use anyhow::{Result, anyhow};
use piezo_workbench::control::learning::{Iteration, LearnedTable};
use piezo_workbench::control::metrics::{StepMetrics, step};
use piezo_workbench::control::{Mode, RunRecord, Sample, Shape, Trajectory};
use piezo_workbench::hysteresis::BoucWenParams;
use piezo_workbench::jobs::{TrackRequest, TrackSpec};
use piezo_workbench::session::Session;
use serde::Serialize;

use super::table::{Row, emit, row};
use super::{JsonOpt, SessionOpt, StageOpt, choice, load_session, open_stage};

pub use piezo_workbench::control::trajectory::{Axes, Kind};

mod airborne;
mod board;
mod csv;
mod drift;
use airborne::airborne;
use board::track_on_board;
use csv::{run_to_file, stream_csv};
use drift::Drift;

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
    #[command(flatten)]
    pub air: airborne::AirborneArgs,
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
    /// Also draw the run to this .svg or .png: the path (desired against actual, equal
    /// scales) and the error against time; for the airborne preset, the residual against
    /// the bound and their spectra.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Learn a feedforward correction over N iterations (ILC) before the reported run.
    #[arg(long, value_name = "N")]
    pub learn: Option<usize>,
    /// Learning: run every trial on the one stage, each from where the last left it, as
    /// on a rig (`true`, the default), or each on a fresh stage at rest (`false`).
    #[arg(long, value_name = "BOOL", default_value_t = true, action = clap::ArgAction::Set)]
    pub learn_continuous: bool,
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

pub use piezo_workbench::jobs::spec::session_models;

impl TrackArgs {
    /// What the flags ask for.
    pub fn request(&self) -> TrackRequest {
        TrackRequest {
            kind: self.kind,
            amplitude_um: self.amplitude_um,
            freq_hz: self.freq_hz,
            cycles: self.cycles,
            mode: self.mode,
            axes: self.axes,
            hold_s: self.hold_s,
        }
    }
}

/// The trajectory `track` runs, centred in the models' travel range.
pub fn trajectory(args: &TrackArgs, models: &[BoucWenParams; 2]) -> Result<Trajectory> {
    Ok(args.request().trajectory(models)?)
}

/// Runs a trajectory under a controller on a session's stage through the job layer
/// ([`piezo_workbench::jobs::track`]), handing every tick to `sink` as it happens. The
/// figures are computed as the run goes, so memory stays flat however long it is; `keep`
/// also keeps the ticks in the record (a step run needs them for its step figures).
/// What the gate predicted goes to stderr (not for learning trials, which run quietly).
/// Where a run's stage comes from: the stage continuous learning ran on, when there is
/// one (it carries on where the last trial left it), or a fresh one opened from `url`.
pub struct StageSource<'a> {
    /// The stage's URL (`sim`, `class:…`, `pyrpl://…`, …).
    pub url: &'a str,
    /// A stage already open.
    pub carried: Option<Box<dyn piezo_workbench::stage::Stage>>,
}

impl<'a> StageSource<'a> {
    /// A fresh stage from `url`.
    pub fn fresh(url: &'a str) -> Self {
        Self { url, carried: None }
    }

    fn open(&mut self, session: &Session) -> Result<Box<dyn piezo_workbench::stage::Stage>> {
        match self.carried.take() {
            Some(s) => Ok(s),
            None => open_stage(self.url, session),
        }
    }
}

pub fn run(
    session: &Session,
    args: &TrackArgs,
    stage: &mut StageSource<'_>,
    keep: bool,
    corrections: &[[f64; 2]],
    sink: &mut dyn FnMut(&Sample),
) -> Result<RunRecord> {
    let mut spec = TrackSpec::from_request(session, &args.request())?;
    spec.keep_samples = keep;
    if !corrections.is_empty() {
        spec.corrections = Some(std::sync::Arc::new(corrections.to_vec()));
    }
    let mut stage = stage.open(session)?;
    let out = piezo_workbench::jobs::track::run(&spec, &mut stage, &mut |s: &Sample| {
        sink(s);
        ControlFlow::Continue(())
    })?;
    for note in &out.notes {
        eprintln!("{note}");
    }
    Ok(out.record)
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
    #[serde(skip_serializing_if = "Option::is_none")]
    predictor: Option<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    oracle_rms_um: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    convergence_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    gyro_corner_hz: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    residual_unfiltered_rms_um: Option<f64>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    iterations: Vec<Iteration>,
    #[serde(skip_serializing_if = "Option::is_none")]
    trial0_rms_um: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    gain_over_trial0: Option<f64>,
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
    if let Some(path) = &args.plot {
        piezo_workbench::report::check_format(path)?;
    }
    let mut session = load_session(session)?;
    if let Some(seed) = args.seed {
        session.stage.seed = seed;
    }
    if args.kind == Kind::Airborne {
        return airborne(&session, args, json, stage);
    }
    if stage.starts_with("pyrpl://") {
        if args.plot.is_some() {
            anyhow::bail!("--plot draws a run on the host; the board's loop is not drawn");
        }
        return track_on_board(&session, args, json, stage);
    }
    let planned = trajectory(args, &session_models(&session)?)?;
    // Step figures need the ticks; a long hold keeps none (its drift is taken as it
    // goes).
    let keep = args.kind == Kind::Step && planned.path_duration_s() <= 10.0;
    let mut drift = Drift::of(&planned);
    // The plot keeps at most about 20 000 ticks, evenly (a long run draws no better).
    let stride = ((planned.duration_s() * session.control.control_rate_hz / 20_000.0).ceil()
        as usize)
        .max(1);
    let mut drawn: Vec<Sample> = Vec::new();
    let mut ticks = 0usize;
    let drawing = args.plot.is_some();
    let mut observe = |s: &Sample| {
        if let Some(d) = &mut drift {
            d.push(s);
        }
        if drawing && ticks.is_multiple_of(stride) && s.t_s >= planned.ramp_in_s {
            drawn.push(*s);
        }
        ticks += 1;
    };
    let mut corrections = Vec::new();
    let mut iterations = Vec::new();
    let mut source = StageSource::fresh(stage);
    if let Some(n) = args.learn {
        let (table, stage_after) = learn(&session, args, stage, n)?;
        source.carried = stage_after;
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
        let spec = TrackSpec::from_request(&session, &args.request())?.replaying(&session)?;
        corrections = spec.corrections.map(|c| c.to_vec()).unwrap_or_default();
    }
    let r = match out {
        Some(out) => run_to_file(
            &session,
            args,
            &mut source,
            keep,
            &corrections,
            out,
            &mut observe,
        )?,
        None => run(
            &session,
            args,
            &mut source,
            keep,
            &corrections,
            &mut observe,
        )?,
    };
    let drift_pct = drift.as_ref().and_then(Drift::pct);
    if let Some(path) = &args.plot {
        let figures = piezo_workbench::report::track_figures(&[(args.mode, drawn)]);
        super::draw(
            path,
            "track",
            "desired against actual, and the error",
            figures,
            2,
        )?;
    }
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
        predictor: air.map(|a| piezo_workbench::choice::Choice::name(a.predictor)),
        oracle_rms_um: air.and_then(|a| a.oracle_rms_um),
        convergence_s: air.and_then(|a| a.convergence_s),
        gyro_corner_hz: air.and_then(|a| a.gyro_corner_hz),
        residual_unfiltered_rms_um: air.and_then(|a| a.residual_unfiltered_rms_um),
        trial0_rms_um: iterations.first().map(|i| i.e_rms_um),
        gain_over_trial0: iterations
            .first()
            .map(|i| i.e_rms_um / m.rms_err_x_um.max(m.rms_err_y_um)),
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

/// Learns a correction for this trajectory and controller over `iterations` updates
/// through the job layer ([`piezo_workbench::jobs::learn`]): by default every trial on the
/// one stage, from where the last left it; with `--learn-continuous false` each from
/// rest on a fresh stage whose noise seed moves on. Prints each trial's figures to
/// stderr.
fn learn(
    session: &Session,
    args: &TrackArgs,
    stage: &str,
    iterations: usize,
) -> Result<(LearnedTable, Option<Box<dyn piezo_workbench::stage::Stage>>)> {
    use piezo_workbench::jobs::JobError;
    use piezo_workbench::jobs::learn::{LearnSpec, Trial, run_learning_carried};
    let mut spec = LearnSpec::new(
        TrackSpec::from_request(session, &args.request())?,
        iterations,
    )?;
    spec.continuous = args.learn_continuous;
    eprintln!(
        "learning over {iterations} iterations ({} ticks a trial, Q-filter corner {:.0} Hz)",
        spec.ticks(),
        spec.learner()?.q_corner_hz()
    );
    let mut stage_for = |trial: u64| {
        let mut s = session.clone();
        s.stage.seed = s.stage.seed.wrapping_add(trial);
        open_stage(stage, &s).map_err(|e| JobError::failed("learning", format!("{e:#}")))
    };
    let (out, stage_after) = run_learning_carried(&spec, &mut stage_for, &mut |t: &Trial| {
        eprintln!(
            "  trial {:>2}: rms {:.4} µm, max {:.4} µm",
            t.trial, t.iteration.e_rms_um, t.iteration.e_max_um
        );
        ControlFlow::Continue(())
    })?;
    if let Some(why) = &out.stopped {
        eprintln!("{why}");
    }
    let traj = spec.track.trajectory.clone();
    Ok((
        out.into_table(traj, args.mode, session.control.control_rate_hz),
        stage_after,
    ))
}
