//! The GUI's side of the worker protocol: which panel owns each job it asked for
//! ([`JobOwner`], [`Jobs`]), and how each [`Event`] changes the view state
//! ([`super::view`]) and the panels. Events of a job the GUI no longer waits for (an
//! older fit, a superseded geometry, a run that was replaced) are dropped by id.

use std::collections::BTreeMap;
use std::path::PathBuf;

use super::app::WorkbenchApp;
use super::tracking_panel::TrackResult;
use crate::control::Mode;
use crate::session::SweepRef;
use crate::stage::Axis;
use crate::worker::{Command, Event, JobId, Outcome, Output, Pacing, Progress};

/// A context over the app's session and view, next to a panel borrowed from the same
/// app.
macro_rules! cx {
    ($app:ident) => {
        $crate::gui::panel::PanelCx {
            session: &mut $app.session,
            view: &mut $app.view,
        }
    };
}
pub(super) use cx;

/// Which panel started the run in progress (the worker runs one at a time).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunOwner {
    /// The tuning panel's step test.
    StepTest,
    /// A single tracking run.
    Tracking,
    /// One run of the A/B sequence.
    Ab,
    /// The top bar's quick circle.
    TopBar,
}

/// What a job the GUI started is for.
#[derive(Debug, Clone, PartialEq)]
pub enum JobOwner {
    /// A trajectory run, for `owner`, under controller `mode`.
    Run(RunOwner, Mode),
    /// The hysteresis panel's record.
    Record,
    /// The hysteresis panel's compensated record.
    Compensated,
    /// The tuning panel's open-loop step test.
    StepTest(Axis),
    /// The tuning panel's plant measurement.
    Plant,
    /// The tuning panel's closed-loop measurement.
    LoopMeasurement,
    /// The tuning panel's auto-tune.
    Tune,
    /// The tracking panel's learning run.
    Learn,
    /// The tracking panel's airborne run.
    Airborne,
    /// The tracking panel's creep identification.
    Creep,
    /// The identification panel's fit.
    Fit,
    /// The identification panel's class comparison.
    Classes,
    /// A sweep import; `restoring` is the session's reference when it reloads its own.
    Import {
        /// The file.
        path: PathBuf,
        /// The session's reference, for the hash check.
        restoring: Option<SweepRef>,
        /// Whether the sweep becomes the session's (false for the example the first
        /// screen shows: the user did not choose it, so the session is not changed).
        attach: bool,
    },
    /// The recorder export.
    Export,
    /// The hardware window's link check.
    Link,
    /// The hardware window's load of a loop onto a PyRPL board.
    BoardLoad,
    /// A change of stage.
    UseStage,
    /// The geometry panel's off-thread recompute.
    Geometry,
    /// The top bar's report.
    Report,
}

/// The jobs in flight, by id.
#[derive(Debug, Default)]
pub struct Jobs {
    pub(super) owners: BTreeMap<JobId, JobOwner>,
}

impl Jobs {
    /// Records that `id` is for `owner`.
    pub fn insert(&mut self, id: JobId, owner: JobOwner) {
        self.owners.insert(id, owner);
    }

    /// Whether a job for `pred` is in flight.
    pub fn any(&self, pred: impl Fn(&JobOwner) -> bool) -> bool {
        self.owners.values().any(pred)
    }

    /// The run in flight, if any.
    pub fn run(&self) -> Option<(JobId, RunOwner, Mode)> {
        self.owners.iter().find_map(|(id, o)| match o {
            JobOwner::Run(r, m) => Some((*id, *r, *m)),
            _ => None,
        })
    }

    /// Forgets every job (the worker was replaced).
    pub fn clear(&mut self) {
        self.owners.clear();
    }

    fn get(&self, id: JobId) -> Option<&JobOwner> {
        self.owners.get(&id)
    }

    /// Forgets `id` (its events are dropped from now on).
    pub fn remove(&mut self, id: JobId) -> Option<JobOwner> {
        self.owners.remove(&id)
    }
}

impl WorkbenchApp {
    /// Drains worker events and routes them; called before drawing.
    pub fn drain_events(&mut self) {
        while let Ok(batch) = self.worker.telemetry().try_recv() {
            self.telemetry.push(&batch);
            self.tuning.push(&batch);
            let tracking = matches!(
                self.view.jobs.run(),
                Some((id, RunOwner::Tracking | RunOwner::Ab, _)) if batch.run == Some(id)
            );
            if tracking && self.tracking.live.len() < 2_000_000 {
                self.tracking.live.extend_from_slice(&batch.samples);
            }
        }
        while let Ok(event) = self.worker.events().try_recv() {
            self.apply(event);
        }
    }

    fn apply(&mut self, event: Event) {
        match event {
            Event::Started { id } => {
                if let Some(JobOwner::Run(..)) = self.view.jobs.get(id) {
                    self.view.status = format!("run {id} started");
                }
            }
            Event::Progress { id, progress } => match (self.view.jobs.get(id), progress) {
                (Some(JobOwner::Plant), Progress::Plant(p)) => self.tuning.measuring = Some(p),
                (Some(JobOwner::Fit), Progress::Fit(p)) => self.identification.history.push(*p),
                (
                    Some(JobOwner::Record | JobOwner::Compensated),
                    Progress::Stage { done_s, total_s },
                ) => {
                    self.hysteresis.progress = Some((done_s, total_s));
                }
                (Some(JobOwner::StepTest(_)), Progress::Stage { done_s, total_s }) => {
                    self.tuning.step_progress = Some((done_s, total_s));
                }
                (Some(JobOwner::LoopMeasurement), Progress::Stage { done_s, total_s }) => {
                    self.tuning.structure.measuring = Some(done_s / total_s.max(1e-9));
                }
                (Some(JobOwner::Tune), Progress::Tune(share)) => {
                    self.tuning.structure.tuning = Some(share);
                }
                (
                    Some(JobOwner::Learn),
                    Progress::Learn {
                        trial,
                        of,
                        iteration,
                    },
                ) => {
                    self.tracking.on_trial(trial, of, iteration);
                }
                (Some(JobOwner::Report), Progress::Report(p)) => {
                    if let Some(job) = &mut self.report.job {
                        job.1 = Some(p);
                    }
                }
                (Some(JobOwner::Creep), Progress::Creep(c)) => {
                    if let Some(job) = &mut self.tracking.creep.job {
                        job.1 = Some(c);
                    }
                }
                (Some(JobOwner::Airborne), Progress::Stage { done_s, total_s }) => {
                    if let Some(a) = &mut self.tracking.airborne_job {
                        a.1 = done_s / total_s.max(1e-9);
                    }
                }
                _ => {}
            },
            Event::Finished { id, outcome } => {
                if let Some(owner) = self.view.jobs.remove(id) {
                    self.finished(id, owner, outcome);
                }
            }
            Event::GainsApplied { gains, .. } => self.tuning.worker_gains = gains,
            Event::Panicked { message } => {
                self.view.error = Some(format!("worker panic (stage at 0 V): {message}"))
            }
            Event::StartFailed(message) => {
                self.view.error = Some(format!("the worker could not start: {message}"))
            }
            Event::ResetDone => self.view.status = "trip cleared; stage at rest".into(),
            Event::NotSafe { error } => {
                let line = format!("the stage did not confirm 0 V: {error}");
                self.view.error = Some(line.clone());
                self.view.trips.push(line);
            }
            Event::Refused { what, error } => {
                self.view.error = Some(format!("the worker refused the {what}: {error}"));
                // The session shows what the loop runs, not what was refused.
                if what == "gains" {
                    let [x, y] = self.tuning.worker_gains;
                    self.session.control.gains_x = x;
                    self.session.control.gains_y = y;
                }
            }
            Event::FeedbackApplied(c) => self.tuning.worker_gains = [c.gains_x, c.gains_y],
            Event::ModeChanged(_) | Event::ModelsLoaded | Event::Paused(_) | Event::ShutDown => {}
        }
    }

    /// A job ended: its owner takes the outcome.
    fn finished(&mut self, id: JobId, owner: JobOwner, outcome: Outcome) {
        match (owner, outcome) {
            (JobOwner::Run(run, mode), outcome) => self.run_finished(id, run, mode, outcome),
            (owner, Outcome::Done(output)) => self.output(owner, output),
            (owner, Outcome::Stopped { played_s }) => {
                self.clear_busy(&owner);
                self.view.status = format!("{} stopped after {played_s:.2} s", owner_name(&owner));
                if owner == JobOwner::Plant {
                    self.view.status = "plant measurement cancelled (stage at 0 V)".into();
                }
                if owner == JobOwner::Fit {
                    self.identification.outcome = "cancelled".into();
                    self.view.status = "fit cancelled".into();
                }
            }
            (owner, Outcome::Tripped { reason, at_s }) => {
                self.clear_busy(&owner);
                self.trip(
                    format!("{reason} (at {at_s:.3} s)"),
                    at_s,
                    &reason.to_string(),
                );
            }
            (
                owner,
                Outcome::Failed {
                    error,
                    needs_mapping,
                },
            ) => {
                let message = error.to_string();
                self.clear_busy(&owner);
                match owner {
                    JobOwner::Import { path, .. } => {
                        self.hysteresis.needs_mapping = needs_mapping;
                        self.hysteresis.path_text = path.display().to_string();
                        self.view.error = Some(message);
                    }
                    JobOwner::Fit => {
                        self.identification.outcome = format!("failed: {message}");
                        self.view.status = format!("fit failed: {message}");
                    }
                    JobOwner::Classes => {
                        self.view.status = format!("class comparison failed: {message}");
                    }
                    JobOwner::Plant => self.view.status = format!("plant not measured: {message}"),
                    JobOwner::Link => self.hardware.last = Some(Err(message)),
                    JobOwner::BoardLoad => self.hardware.loaded = Some(Err(message)),
                    JobOwner::Geometry => self.geometry.error = Some(message),
                    JobOwner::StepTest(_) => {
                        self.view.error = Some(format!("open-loop step test: {message}"))
                    }
                    JobOwner::Record | JobOwner::Compensated => {
                        self.view.error = Some(format!("recording failed: {message}"))
                    }
                    other => self.view.error = Some(format!("{}: {message}", owner_name(&other))),
                }
            }
        }
    }

    /// Clears the "busy" marks a panel keeps for its job.
    fn clear_busy(&mut self, owner: &JobOwner) {
        match owner {
            JobOwner::Plant => self.tuning.measuring = None,
            JobOwner::LoopMeasurement => self.tuning.structure.measuring = None,
            JobOwner::Tune => self.tuning.structure.tuning = None,
            JobOwner::Learn => self.tracking.learning = None,
            JobOwner::Airborne => self.tracking.airborne_job = None,
            JobOwner::Creep => self.tracking.creep.job = None,
            JobOwner::Report => self.report.job = None,
            JobOwner::StepTest(_) => {
                self.tuning.identifying = false;
                self.tuning.step_progress = None;
            }
            JobOwner::Record | JobOwner::Compensated => {
                self.hysteresis.progress = None;
                self.hysteresis.recording = None;
            }
            JobOwner::Import { .. } => {}
            JobOwner::Fit => self.identification.job = None,
            JobOwner::Classes => self.identification.comparing = None,
            JobOwner::Link => self.hardware.checking = None,
            JobOwner::BoardLoad => self.hardware.loading = None,
            JobOwner::Geometry => {
                if let Some((_, g)) = self.geometry.job.take() {
                    self.geometry.computed_for = Some(g);
                }
            }
            JobOwner::Run(..) | JobOwner::Export | JobOwner::UseStage => {}
        }
    }

    fn trip(&mut self, text: String, at_s: f64, reason: &str) {
        self.tuning.trip = Some(text);
        let line = format!("TRIP at {at_s:.3} s: {reason}");
        self.view.status = line.clone();
        self.view.trips.push(line);
    }

    fn run_finished(&mut self, id: JobId, run: RunOwner, mode: Mode, outcome: Outcome) {
        match outcome {
            Outcome::Done(Output::Run {
                metrics,
                step,
                trace,
                notes,
            }) => {
                for note in notes {
                    self.view.log(note);
                }
                // A run that finished without tripping: its gains are stable.
                self.tuning.last_stable =
                    [self.session.control.gains_x, self.session.control.gains_y];
                let result = TrackResult {
                    mode,
                    metrics: metrics.clone(),
                    trace,
                };
                match run {
                    RunOwner::StepTest => {
                        self.tuning.step_metrics = step;
                        self.tuning.step_trace = Some(result.trace.clone());
                    }
                    RunOwner::Tracking => self.tracking.last = Some(result),
                    RunOwner::Ab => self.tracking.on_ab_done(&mut cx!(self), Some(result)),
                    RunOwner::TopBar => {}
                }
                self.view.status = format!(
                    "run {id} done: max error {:.3} / {:.3} µm{}",
                    metrics.max_err_x_um,
                    metrics.max_err_y_um,
                    metrics
                        .radial_max_um
                        .map(|r| format!(", radial {r:.3} µm"))
                        .unwrap_or_default()
                );
            }
            Outcome::Done(_) => {}
            Outcome::Tripped { reason, at_s } => {
                self.trip(
                    format!("{reason} (at {at_s:.3} s)"),
                    at_s,
                    &reason.to_string(),
                );
                if run == RunOwner::Ab {
                    self.tracking.on_ab_done(&mut cx!(self), None);
                }
            }
            Outcome::Stopped { .. } => {
                self.end_ab();
                self.view.status = format!("run {id} stopped");
            }
            Outcome::Failed { error, .. } => {
                self.end_ab();
                self.view.error = Some(error.to_string());
            }
        }
    }

    /// A run ended without finishing (stopped, refused): an A/B sequence ends with it.
    fn end_ab(&mut self) {
        if !self.tracking.ab_queue.is_empty() {
            self.tracking.ab_queue.clear();
            self.view.send(Command::SetPacing(Pacing::RealTime));
        }
    }

    fn output(&mut self, owner: JobOwner, output: Output) {
        self.clear_busy(&owner);
        match output {
            Output::Recorded(sweep) => {
                self.view.sweep.set(None, *sweep);
                self.view.status = "sweep recorded from the stage".into();
            }
            Output::Compensated(sweep) => {
                self.hysteresis.compensated = Some(*sweep);
                self.hysteresis.compensated_version += 1;
                self.view.status = "compensated sweep recorded (inverse Bouc–Wen drive)".into();
            }
            Output::Imported {
                path,
                sha256,
                sweep,
            } => {
                if let JobOwner::Import {
                    restoring: Some(r), ..
                } = &owner
                    && r.path == path
                    && r.sha256 != sha256
                {
                    self.view.error = Some(format!(
                        "{} changed since the session was saved (SHA-256 differs)",
                        path.display()
                    ));
                }
                self.view.status = format!("loaded {} ({} rows)", path.display(), sweep.len());
                if matches!(owner, JobOwner::Import { attach: true, .. }) {
                    self.session.sweep = Some(SweepRef {
                        path: path.clone(),
                        sha256,
                    });
                } else {
                    self.view.status = format!(
                        "example sweep {} and the session's model — load or record your own",
                        path.file_name().map_or(path.display().to_string(), |f| f
                            .to_string_lossy()
                            .into_owned())
                    );
                }
                self.hysteresis.path_text = path.display().to_string();
                self.hysteresis.needs_mapping = false;
                self.view.sweep.set(Some(path), *sweep);
            }
            Output::StepIdentified { axis, id } => {
                self.tuning.on_identified(axis, id);
                self.view.status =
                    format!("step response of {axis:?}: ringing {:.1} Hz", id.ringing_hz);
            }
            Output::Plant(plant) => self.tuning.on_plant_measured(&mut cx!(self), *plant),
            Output::Loop(out) => {
                self.tuning.structure.measuring = None;
                let r = out.measured;
                self.view.status = format!(
                    "closed loop measured: bandwidth {:.1} Hz, gain margin {:.1} dB, phase margin {:.1}°",
                    r.bandwidth_hz, r.gain_margin_db, r.phase_margin_deg
                );
                self.tuning.structure.measured = Some(r);
            }
            Output::Tuned(t) => {
                self.tuning.structure.tuning = None;
                super::tuning_panel::on_tuned(&mut self.tuning, &mut cx!(self), *t);
            }
            Output::Fitted(fitted) => {
                let line = format!(
                    "fit done ({}): RMSE {:.2} nm in {:.0} ms",
                    fitted.class().name(),
                    fitted.rmse_um() * 1e3,
                    fitted.wall_s() * 1e3
                );
                self.identification.outcome = line.clone();
                if let crate::identify::classes::ClassFit::BoucWen(result) = *fitted {
                    self.identification.result = Some(*result);
                }
                self.view.status = line;
            }
            Output::Classes(rows) => {
                self.identification.comparing = None;
                self.view.status = format!(
                    "classes compared: {}",
                    rows.iter()
                        .map(|r| format!("{} {:.1} nm", r.class.name(), r.rmse_um * 1e3))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
                self.identification.classes = rows;
            }
            Output::Exported { path, rows } => {
                self.view.status = format!("wrote {rows} rows to {}", path.display())
            }
            Output::Link(report) => self.hardware.last = Some(Ok(*report)),
            Output::BoardLoaded { address, registers } => {
                let text = format!(
                    "The loop runs on the board at {address}: {registers} registers read back as written"
                );
                self.view.status = text.clone();
                self.hardware.loaded = Some(Ok(text));
            }
            Output::StageInUse {
                name,
                simulated,
                control_rate_hz,
            } => self.view.stage_in_use(name, simulated, control_rate_hz),
            Output::Geometry {
                geometry,
                analysis,
                compute_ms,
            } => self.geometry.store(*geometry, Ok(*analysis), compute_ms),
            Output::Learned(table) => {
                let it = &table.iterations;
                self.view.status = match (
                    it.first(),
                    it.iter().map(|i| i.e_rms_um).reduce(f64::min),
                ) {
                    (Some(first), Some(best)) => format!(
                        "learned over {} trials: rms error from {:.4} to {:.4} µm (the table is in the session)",
                        it.len(),
                        first.e_rms_um,
                        best
                    ),
                    _ => "learned".to_owned(),
                };
                self.session.learned = Some((*table).clone());
                self.tracking.learned = Some(*table);
            }
            Output::Airborne(report) => {
                let f = &report.figures;
                self.view.status = format!(
                    "airborne (synthetic): residual {:.3} µm rms, {:.3} µm peak; bound {:.3} µm rms",
                    f.residual_rms_um, f.residual_peak_um, f.bound_rms_um
                );
                self.tracking.airborne = Some(*report);
            }
            Output::Creep(out) => {
                self.view.log(format!(
                    "creep identified: drift X {:.3} / Y {:.3} % of the step, compensated {:.3} / {:.3} %; the model is the session's now",
                    out.drift_pct[0],
                    out.drift_pct[1],
                    out.compensated_drift_pct[0],
                    out.compensated_drift_pct[1]
                ));
                self.session.model.creep = Some(out.models.clone());
                self.tracking.creep.last = Some(*out);
            }
            Output::Report(done) => {
                let w = &done.written;
                self.view.status = format!(
                    "report written: {} ({} kB, {} plots)",
                    w.index.display(),
                    w.index_bytes / 1000,
                    w.plots.len()
                );
                for s in &done.skipped {
                    self.view.log(format!("report: skipped {s}"));
                }
                self.report.last = Some(*done);
            }
            Output::Run { .. } => {}
        }
    }
}

fn owner_name(owner: &JobOwner) -> &'static str {
    match owner {
        JobOwner::Run(..) => "run",
        JobOwner::Record => "record",
        JobOwner::Compensated => "compensated record",
        JobOwner::StepTest(_) => "step test",
        JobOwner::Plant => "plant measurement",
        JobOwner::LoopMeasurement => "closed-loop measurement",
        JobOwner::Tune => "auto-tune",
        JobOwner::Learn => "learning",
        JobOwner::Airborne => "airborne run",
        JobOwner::Creep => "creep identification",
        JobOwner::Fit => "fit",
        JobOwner::Classes => "class comparison",
        JobOwner::Import { .. } => "import",
        JobOwner::Export => "export",
        JobOwner::Link => "link check",
        JobOwner::BoardLoad => "board load",
        JobOwner::UseStage => "stage change",
        JobOwner::Geometry => "geometry analysis",
        JobOwner::Report => "report",
    }
}
