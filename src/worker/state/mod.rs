//! The worker thread's state: the loop on the present stage, the run in progress, the
//! pacing, the recorder, and the command dispatch.

use std::collections::VecDeque;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TryRecvError, TrySendError};

use super::jobs::{self, Reporter, Watch, Watched};
use super::messages::{
    Command, Event, Job, JobId, LoopSetup, Outcome, Output, Pacing, Progress, StageChoice,
    TelemetryBatch,
};
use super::{Recorder, TRACE_POINTS, WorkerConfig};
use crate::control::metrics::StepMetrics;
use crate::control::{ClosedLoop, Sample, Shape, TrajectoryRun};
use crate::stage::{SimStage, Stage};

mod run;
mod stage_jobs;

/// A trajectory in progress.
struct Run {
    id: JobId,
    /// The run itself: the same stepper `track` drives (controller, internal model,
    /// figures), a batch at a time.
    stepper: TrajectoryRun,
    paused: bool,
    samples: Vec<Sample>,
    /// The job (its learned correction per tick).
    spec: Box<crate::jobs::TrackSpec>,
    /// What the gate predicted before the run.
    notes: Vec<String>,
}

/// Everything the worker thread owns.
pub(super) struct State {
    lp: ClosedLoop<Box<dyn Stage>>,
    reporter: Reporter,
    telemetry: Sender<TelemetryBatch>,
    dropped: Arc<AtomicU64>,
    batch_s: f64,
    batch_ticks: usize,
    recorder_s: f64,
    pacing: Pacing,
    recorder: Recorder,
    run: Option<Run>,
    /// The stage job in progress (for the panic path's terminal event).
    stage_job: Option<JobId>,
    wall_start: Instant,
    sim_start_s: f64,
    hold_um: [f64; 2],
    /// The cancel flags of the compute jobs running (fits and auto-tunes).
    cancel_flags: Vec<jobs::CancelFlag>,
    /// The board the last link check connected to.
    checked_board: Arc<Mutex<Option<Box<dyn Stage>>>>,
    /// The command channel, read by stage jobs between chunks.
    commands: Receiver<Command>,
    /// Commands a stage job read but did not act on; served before the channel.
    deferred: VecDeque<Command>,
    /// Telemetry the channel had no room for yet, oldest first (a batch per run, merged):
    /// the GUI gets every tick, in fewer and larger batches when it falls behind.
    pending: VecDeque<TelemetryBatch>,
}

/// A panic payload as text.
pub(crate) fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

impl State {
    pub fn new(
        stage: Box<dyn Stage>,
        config: WorkerConfig,
        reporter: Reporter,
        telemetry: Sender<TelemetryBatch>,
        dropped: Arc<AtomicU64>,
        commands: Receiver<Command>,
    ) -> Result<Self, crate::control::LoopError> {
        let rate = config.control.control_rate_hz;
        let mut lp = ClosedLoop::new(stage, config.control, config.models)?;
        lp.set_plant(config.plant);
        Ok(Self {
            lp,
            reporter,
            telemetry,
            dropped,
            batch_s: config.batch_s,
            batch_ticks: ((config.batch_s * rate).round() as usize).max(1),
            recorder_s: config.recorder_s,
            pacing: config.pacing,
            recorder: Recorder::new(config.recorder_s, rate),
            run: None,
            stage_job: None,
            wall_start: Instant::now(),
            sim_start_s: 0.0,
            hold_um: [0.0, 0.0],
            cancel_flags: Vec::new(),
            checked_board: Arc::new(Mutex::new(None)),
            commands,
            deferred: VecDeque::new(),
            pending: VecDeque::new(),
        })
    }

    fn emit(&self, e: Event) -> bool {
        self.reporter.emit(e)
    }

    fn finish(&self, id: JobId, outcome: Outcome) -> bool {
        self.emit(Event::Finished { id, outcome })
    }

    /// Serves commands until shutdown or until the GUI goes away.
    pub fn serve(&mut self) {
        let commands = self.commands.clone();
        loop {
            let command = if let Some(c) = self.deferred.pop_front() {
                Some(c)
            } else if self.run.is_none() {
                match commands.recv_timeout(Duration::from_millis(50)) {
                    Ok(c) => Some(c),
                    Err(RecvTimeoutError::Timeout) => None,
                    Err(RecvTimeoutError::Disconnected) => Some(Command::Shutdown),
                }
            } else {
                match commands.try_recv() {
                    Ok(c) => Some(c),
                    Err(TryRecvError::Empty) => None,
                    Err(TryRecvError::Disconnected) => Some(Command::Shutdown),
                }
            };
            let outcome = catch_unwind(AssertUnwindSafe(|| {
                if let Some(c) = command
                    && !self.handle(c)
                {
                    return false;
                }
                if self.run.is_some() {
                    self.step_batch();
                } else if !self.pending.is_empty() {
                    // Idle: what the GUI had no room for goes as it makes room.
                    self.flush_telemetry();
                }
                true
            }));
            match outcome {
                Ok(true) => {}
                Ok(false) => break,
                Err(payload) => {
                    let message = panic_message(payload.as_ref());
                    if !self.go_safe_or_say() {
                        break;
                    }
                    self.lp.rearm();
                    let ended = self.run.take().map(|r| r.id).or(self.stage_job.take());
                    if let Some(id) = ended {
                        self.finish(
                            id,
                            Outcome::failed_in("worker", format!("worker panic: {message}")),
                        );
                    }
                    if !self.emit(Event::Panicked { message }) {
                        break;
                    }
                }
            }
        }
        jobs::cancel_where(&mut self.cancel_flags, |_| true);
        if let Some(r) = self.run.take() {
            let played_s = r.stepper.tick() as f64 * self.lp.dt_s();
            self.finish(r.id, Outcome::Stopped { played_s });
        }
        self.go_safe_or_say();
        // The GUI may be gone already: nobody is left to tell.
        self.emit(Event::ShutDown);
    }

    /// Sends the stage to 0 V; a stage that does not confirm it is reported
    /// ([`Event::NotSafe`]). False if the GUI has gone.
    fn go_safe_or_say(&mut self) -> bool {
        match self.lp.stage_mut().go_safe() {
            Ok(()) => true,
            Err(error) => self.emit(Event::NotSafe { error }),
        }
    }

    /// Ends the run in progress, if any, with Stopped and the stage at 0 V.
    fn stop_run(&mut self) -> bool {
        if let Some(r) = self.run.take() {
            let safe = self.lp.stage_mut().go_safe();
            self.lp.rearm();
            self.hold_um = [0.0, 0.0];
            let played_s = r.stepper.tick() as f64 * self.lp.dt_s();
            let outcome = match safe {
                Ok(()) => Outcome::Stopped { played_s },
                Err(safe) => Outcome::error(crate::jobs::JobError::NotSafe { safe, after: None }),
            };
            return self.finish(r.id, outcome);
        }
        true
    }

    /// Handles one command; false to shut down.
    fn handle(&mut self, command: Command) -> bool {
        match command {
            Command::Begin { id, job } => self.begin(id, job),
            Command::Cancel(id) => {
                if self.run.as_ref().is_some_and(|r| r.id == id) {
                    return self.stop_run();
                }
                jobs::cancel_where(&mut self.cancel_flags, |f| f.id == id);
                true
            }
            Command::Stop => self.stop_run(),
            Command::Pause | Command::Resume => {
                let pause = matches!(command, Command::Pause);
                if let Some(r) = self.run.as_mut() {
                    r.paused = pause;
                }
                self.reset_pacing();
                self.emit(Event::Paused(pause))
            }
            Command::SetGains(g) => {
                let mut asked = self.lp.config().clone();
                asked.gains_x = g[0];
                asked.gains_y = g[1];
                if let Err(error) = self.gate(&asked) {
                    return self.emit(Event::Refused {
                        what: "gains",
                        error,
                    });
                }
                self.lp.set_gains(g);
                self.emit(Event::GainsApplied {
                    gains: g,
                    at_s: self.lp.time_s(),
                })
            }
            Command::SetMode(m) => {
                self.lp.set_mode(m);
                self.emit(Event::ModeChanged(m))
            }
            Command::LoadModels(m) => {
                self.lp.set_models(m);
                self.emit(Event::ModelsLoaded)
            }
            Command::LoadClassModels(m) => {
                self.lp.set_class_models(*m);
                self.emit(Event::ModelsLoaded)
            }
            Command::SetFeedback(c) => {
                let mut asked = self.lp.config().clone();
                asked.take_feedback(&c);
                if let Err(error) = self.gate(&asked) {
                    return self.emit(Event::Refused {
                        what: "feedback",
                        error,
                    });
                }
                self.lp.set_feedback(&c);
                self.emit(Event::FeedbackApplied(Box::new(self.lp.config().clone())))
            }
            Command::SetPacing(p) => {
                self.pacing = p;
                self.reset_pacing();
                true
            }
            Command::Reset => match self.lp.stage_mut().go_safe() {
                Ok(()) => {
                    self.lp.rearm();
                    self.hold_um = [0.0, 0.0];
                    self.emit(Event::ResetDone)
                }
                // The trip stays: the stage did not confirm 0 V.
                Err(error) => self.emit(Event::NotSafe { error }),
            },
            #[cfg(test)]
            Command::InjectPanic => panic!("fault injection: panic requested by a test"),
            Command::Shutdown => false,
        }
    }

    /// Starts job `id`.
    fn begin(&mut self, id: JobId, job: Job) -> bool {
        match job {
            Job::Track(spec) => self.start_run(id, spec),
            Job::Record(_) | Job::StepTest { .. } | Job::MeasureLoop(_) | Job::MeasurePlant(_) => {
                if self.run.is_some() {
                    return self.finish(
                        id,
                        Outcome::failed_in(job.name(), "a trajectory is running: stop it first"),
                    );
                }
                self.emit(Event::Started { id });
                self.stage_job = Some(id);
                let outcome = self.stage_job(id, job);
                self.stage_job = None;
                self.lp.rearm();
                self.hold_um = [0.0, 0.0];
                if let Outcome::Done(Output::Plant(plant)) = &outcome {
                    self.lp.set_plant(Some((**plant).clone()));
                }
                self.finish(id, outcome)
            }
            Job::CompareClasses {
                voltage_v,
                displacement_um,
                settings,
            } => self.spawn_cancellable(id, jobs::ComputeKind::Fit, "classes", move |_, cancel| {
                jobs::compare_classes_job(&voltage_v, &displacement_um, &settings, cancel)
            }),
            Job::Fit(spec) => {
                // One fit at a time: a new one cancels the one running.
                jobs::cancel_where(&mut self.cancel_flags, |f| f.kind == jobs::ComputeKind::Fit);
                self.spawn_cancellable(id, jobs::ComputeKind::Fit, "fit", move |r, cancel| {
                    jobs::fit_job(id, &spec, cancel, r)
                })
            }
            Job::Tune(spec) => {
                self.spawn_cancellable(id, jobs::ComputeKind::Tune, "tune", move |r, cancel| {
                    jobs::tune_job(id, &spec, cancel, r)
                })
            }
            Job::Creep(setup) => {
                self.spawn_cancellable(id, jobs::ComputeKind::Creep, "creep", move |r, cancel| {
                    jobs::creep_job(id, &setup, cancel, r)
                })
            }
            Job::Learn(setup) => {
                self.spawn_cancellable(id, jobs::ComputeKind::Learn, "learn", move |r, cancel| {
                    jobs::learn_job(id, &setup, cancel, r)
                })
            }
            Job::Airborne(setup) => self.spawn_cancellable(
                id,
                jobs::ComputeKind::Airborne,
                "airborne",
                move |r, cancel| super::airborne_job::airborne_job(id, &setup, cancel, r),
            ),
            Job::Report(setup) => {
                self.spawn_cancellable(id, jobs::ComputeKind::Report, "report", move |r, cancel| {
                    jobs::report_job(id, &setup, cancel, r)
                })
            }
            Job::ImportSweep { path, columns } => {
                jobs::spawn(&self.reporter, id, "import", move |_| {
                    jobs::import_job(path, columns)
                });
                true
            }
            Job::ExportRecording(path) => {
                self.emit(Event::Started { id });
                let header = format!(
                    "piezo-workbench recording, {} ticks, gains {:?}",
                    self.recorder.len(),
                    self.lp.gains()
                );
                let outcome = match self.recorder.export_csv(&path, &header) {
                    Ok(rows) => Outcome::Done(Output::Exported { path, rows }),
                    Err(e) => Outcome::failed_in("export", format!("{}: {e}", path.display())),
                };
                self.finish(id, outcome)
            }
            Job::CheckLink(config) => {
                let slot = Arc::clone(&self.checked_board);
                jobs::spawn(&self.reporter, id, "link", move |_| {
                    jobs::link_job(*config, &slot)
                });
                true
            }
            Job::UseStage { stage, setup } => {
                self.stop_run();
                self.emit(Event::Started { id });
                let outcome = self.use_stage(stage, *setup);
                self.finish(id, outcome)
            }
            Job::LoadBoardLoop(spec) => {
                jobs::spawn(&self.reporter, id, "board", move |_| {
                    jobs::board_load_job(&spec)
                });
                true
            }
            Job::AnalyseGeometry(geometry) => {
                jobs::spawn(&self.reporter, id, "geometry", move |_| {
                    jobs::geometry_job(*geometry)
                });
                true
            }
        }
    }

    /// Runs `body` on a job thread (one Started, one Finished) with a cancel flag that
    /// `Command::Cancel(id)` sets, filed under `kind`.
    fn spawn_cancellable(
        &mut self,
        id: JobId,
        kind: jobs::ComputeKind,
        name: &str,
        body: impl FnOnce(&Reporter, &Arc<AtomicBool>) -> Outcome + Send + 'static,
    ) -> bool {
        let cancel = Arc::new(AtomicBool::new(false));
        self.cancel_flags.push(jobs::CancelFlag {
            id,
            kind,
            flag: cancel.clone(),
        });
        jobs::spawn(&self.reporter, id, name, move |r| body(r, &cancel));
        true
    }

    /// The gate on a live change: feedback the measured plant predicts unstable at the
    /// loop's rate is refused, whatever asks for it (the loop keeps what it had). Without
    /// a measured plant there is nothing to predict from, and the detector watches.
    fn gate(
        &self,
        asked: &crate::control::ControlConfig,
    ) -> Result<(), crate::control::tuning::GateError> {
        crate::jobs::spec::gate_loop(self.lp.plant(), asked, true).map(|_| ())
    }

    fn reset_pacing(&mut self) {
        self.wall_start = Instant::now();
        self.sim_start_s = self.lp.time_s();
    }
}
