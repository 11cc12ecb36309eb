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
            Job::RecordSweep(_)
            | Job::RecordCompensated { .. }
            | Job::StepTest { .. }
            | Job::MeasureLoop(_)
            | Job::MeasurePlant(_) => {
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
            Job::Fit {
                voltage_v,
                displacement_um,
                settings,
            } => {
                // One fit at a time: a new one cancels the one running.
                jobs::cancel_where(&mut self.cancel_flags, |f| f.kind == jobs::ComputeKind::Fit);
                self.spawn_cancellable(id, jobs::ComputeKind::Fit, "fit", move |r, cancel| {
                    jobs::fit_job(id, voltage_v, displacement_um, settings, cancel.clone(), r)
                })
            }
            Job::Tune {
                plant,
                control,
                settings,
            } => self.spawn_cancellable(id, jobs::ComputeKind::Tune, "tune", move |r, cancel| {
                jobs::tune_job(id, &plant, &control, &settings, cancel, r)
            }),
            Job::Learn(setup) => {
                self.spawn_cancellable(id, jobs::ComputeKind::Learn, "learn", move |r, cancel| {
                    jobs::learn_job(id, &setup, cancel, r)
                })
            }
            Job::Airborne(setup) => self.spawn_cancellable(
                id,
                jobs::ComputeKind::Airborne,
                "airborne",
                move |r, cancel| jobs::airborne_job(id, &setup, cancel, r),
            ),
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
            Job::LoadBoardLoop {
                address,
                control,
                plant,
                wiring,
                plan,
            } => {
                jobs::spawn(&self.reporter, id, "board", move |_| {
                    jobs::board_load_job(&address, *wiring, &plan, &control, plant.as_deref())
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

    /// Starts a track job on the loop: the spec is planned for the stage in use (its
    /// rate and the gate: predicted-unstable gains never reach the stage), the loop is
    /// put in the state the spec describes, and the job layer's stepper runs it.
    fn start_run(&mut self, id: JobId, mut spec: Box<crate::jobs::TrackSpec>) -> bool {
        self.stop_run();
        if self.lp.tripped().is_some() {
            return self.finish(
                id,
                Outcome::failed_in("run", "the loop is tripped: reset it first"),
            );
        }
        let caps = self.lp.stage_mut().capabilities();
        let plan = match spec.plan(&caps) {
            Ok(plan) => plan,
            Err(e) => return self.finish(id, Outcome::error(e)),
        };
        if let Err(e) = self.lp.configure(&spec.planned(&plan)) {
            return self.finish(id, Outcome::error(crate::jobs::SetupError::from(e)));
        }
        spec.trajectory.start_um = self.hold_um;
        let stepper = TrajectoryRun::new(
            &self.lp,
            &spec.trajectory,
            spec.stroke_um,
            spec.corrections.is_some(),
        );
        let samples = Vec::with_capacity(stepper.ticks().min(2_000_000));
        self.run = Some(Run {
            id,
            stepper,
            paused: false,
            samples,
            spec,
            notes: plan.notes,
        });
        self.reset_pacing();
        self.emit(Event::Started { id })
    }

    /// Runs a stage job from rest through [`Watched`]; ends at 0 V.
    fn stage_job(&mut self, id: JobId, job: Job) -> Outcome {
        use crate::jobs::JobError;
        if let Err(safe) = self.lp.stage_mut().go_safe() {
            return Outcome::error(JobError::NotSafe { safe, after: None });
        }
        let name = job.name();
        let fs = self.lp.stage_mut().capabilities().sample_rate_hz;
        let total = match &job {
            Job::RecordSweep(s) | Job::RecordCompensated { settings: s, .. } => {
                (s.cycles / s.freq_hz * fs).round() as usize
            }
            Job::StepTest { .. } => crate::control::tuning::step_test_samples(fs),
            Job::MeasureLoop(s) => {
                (crate::control::response::planned_ticks(s, self.lp.dt_s()) as f64
                    * self.lp.dt_s()
                    * fs) as usize
            }
            _ => 0,
        };
        // A closed-loop measurement runs the loop as it is now, on the watched stage.
        let loop_setup = (
            self.lp.config().clone(),
            self.lp.models(),
            self.lp.plant().cloned(),
        );
        let commands = self.commands.clone();
        let reporter = self.reporter.clone();
        let mut watch = Watch::new(id, &commands, &reporter, total);
        let failed = |e: &dyn std::fmt::Display| JobError::failed(name, e.to_string());
        let result: Result<Output, JobError> = {
            let mut stage = Watched::new(self.lp.stage_mut(), &mut watch);
            match job {
                Job::RecordSweep(s) => crate::experiments::record::record_sweep(&mut stage, &s)
                    .map(|w| Output::Recorded(Box::new(w)))
                    .map_err(|e| failed(&e)),
                Job::RecordCompensated { settings, model } => {
                    crate::experiments::record::record_compensated(&mut stage, &settings, &model)
                        .map(|w| Output::Compensated(Box::new(w)))
                        .map_err(|e| failed(&e))
                }
                Job::StepTest {
                    axis,
                    bias_v,
                    step_v,
                } => crate::control::tuning::step_test(&mut stage, axis, bias_v, step_v)
                    .map(|s| Output::StepIdentified { axis, id: s })
                    .map_err(|e| failed(&e)),
                Job::MeasureLoop(settings) => {
                    let (mut config, models, plant) = loop_setup;
                    // The feedback loop alone, so that what is measured is what the
                    // panel predicts (with feedforward, y/r is not the loop's T).
                    config.mode = crate::control::Mode::Feedback;
                    match ClosedLoop::new(&mut stage, config, models) {
                        Ok(mut lp) => {
                            lp.set_plant(plant);
                            let r = crate::control::response::measure(&mut lp, &settings);
                            match lp.tripped() {
                                Some(reason) => Err(failed(&format!("the loop tripped: {reason}"))),
                                None => Ok(Output::Loop(Box::new(r))),
                            }
                        }
                        Err(e) => Err(crate::jobs::SetupError::from(e).into()),
                    }
                }
                Job::MeasurePlant(settings) => {
                    let mut observe = |p| {
                        reporter.emit(Event::Progress {
                            id,
                            progress: Progress::Plant(p),
                        });
                        std::ops::ControlFlow::Continue(())
                    };
                    crate::experiments::sweep::run_observed(&mut stage, &settings, &mut observe)
                        .map(|m| Output::Plant(Box::new(m.plant)))
                        .map_err(|e| failed(&e))
                }
                other => Err(failed(&format!("{} is not a stage job", other.name()))),
            }
        };
        let safe = self.lp.stage_mut().go_safe();
        self.deferred.extend(watch.deferred.drain(..));
        let played_s = watch.played as f64 / fs;
        match crate::jobs::safe_end(result, safe) {
            Err(e) if e.is_unsafe() => Outcome::error(e),
            _ if watch.stopped => Outcome::Stopped { played_s },
            Ok(output) => Outcome::Done(output),
            Err(e) => Outcome::error(e),
        }
    }

    /// The gate on a live change: feedback the measured plant predicts unstable at the
    /// loop's rate is refused, whatever asks for it (the loop keeps what it had). Without
    /// a measured plant there is nothing to predict from, and the detector watches.
    fn gate(
        &self,
        asked: &crate::control::ControlConfig,
    ) -> Result<(), crate::control::tuning::GateError> {
        use crate::control::tuning::{GateError, gate};
        match gate(self.lp.plant(), asked) {
            Ok(_) | Err(GateError::NoPlant) => Ok(()),
            Err(e) => Err(e),
        }
    }

    /// Rebuilds the loop on another stage, at the rate its link keeps.
    fn use_stage(&mut self, choice: StageChoice, setup: LoopSetup) -> Outcome {
        let (stage, simulated): (Box<dyn Stage>, bool) = match choice {
            StageChoice::Simulated(config) => match SimStage::new(*config) {
                Ok(s) => (Box::new(s), true),
                Err(e) => {
                    return Outcome::failed_in("stage change", format!("the simulated stage: {e}"));
                }
            },
            StageChoice::CheckedBoard => {
                let board = self.checked_board.lock().ok().and_then(|mut b| b.take());
                match board {
                    Some(b) => (b, false),
                    None => {
                        return Outcome::failed_in(
                            "stage change",
                            "no board is connected: check the link first",
                        );
                    }
                }
            }
        };
        let caps = stage.capabilities();
        let control =
            crate::control::link_rate_config(setup.control, &caps, setup.link_slew_v_per_s);
        let rate = control.control_rate_hz;
        // The gate at the rate the loop will run: gains that the measured plant predicts
        // unstable over this link never reach its stage.
        if control.mode.uses_feedback()
            && let Err(e) = crate::control::tuning::gate(setup.plant.as_ref(), &control)
            && e != crate::control::tuning::GateError::NoPlant
        {
            return Outcome::error(crate::jobs::SetupError::Gate(e));
        }
        let name = stage.name();
        match ClosedLoop::new(stage, control, setup.models) {
            Ok(mut lp) => {
                lp.set_plant(setup.plant);
                // The stage left behind goes to 0 V first; one that cannot is kept (and
                // said), so that it is not dropped while driven.
                if let Err(safe) = self.lp.stage_mut().go_safe() {
                    return Outcome::error(crate::jobs::JobError::NotSafe { safe, after: None });
                }
                self.lp = lp;
                self.batch_ticks = ((self.batch_s * rate).round() as usize).max(1);
                self.recorder = Recorder::new(self.recorder_s, rate);
                self.hold_um = [0.0, 0.0];
                self.reset_pacing();
                Outcome::Done(Output::StageInUse {
                    name,
                    simulated,
                    control_rate_hz: rate,
                })
            }
            Err(e) => Outcome::failed_in("stage change", format!("the loop on {name}: {e}")),
        }
    }

    fn reset_pacing(&mut self) {
        self.wall_start = Instant::now();
        self.sim_start_s = self.lp.time_s();
    }

    /// Runs one telemetry batch of ticks and publishes it.
    fn step_batch(&mut self) {
        let mut batch = Vec::with_capacity(self.batch_ticks);
        let run = self.run.as_ref().map(|r| r.id);
        for _ in 0..self.batch_ticks {
            // A running trajectory is planned: the loop may read it ahead (the dynamic
            // modes' preview) and pairs each sample with the reference at its instant.
            let sample = match self.run.as_mut() {
                Some(r) if !r.paused => {
                    self.hold_um = r.stepper.next_reference_um();
                    let c = r.spec.correction(r.stepper.tick());
                    r.stepper.step(&mut self.lp, c)
                }
                _ => self.lp.tick(self.hold_um),
            };
            self.recorder.push(sample);
            if let Some(r) = self.run.as_mut() {
                r.samples.push(sample);
            }
            batch.push(sample);
            if let Some(reason) = self.lp.tripped().cloned() {
                let at_s = self.lp.tripped_at_s().unwrap_or(0.0);
                self.publish(run, batch);
                self.run = None;
                self.hold_um = [0.0, 0.0];
                if let Some(id) = run {
                    self.finish(id, Outcome::Tripped { reason, at_s });
                }
                return;
            }
            if self.run.as_ref().is_some_and(|r| r.stepper.done()) {
                break;
            }
        }
        self.publish(run, batch);
        if self.run.as_ref().is_some_and(|r| r.stepper.done())
            && let Some(r) = self.run.take()
        {
            let (step, trace) = run_step_and_trace(&r);
            // The figures the stepper computed as the ticks came, as `track` reports them.
            let record = r.stepper.finish(&self.lp);
            let mut notes = r.notes;
            notes.extend(record.warnings);
            self.finish(
                r.id,
                Outcome::Done(Output::Run {
                    metrics: record.metrics,
                    step,
                    trace: Arc::new(trace),
                    notes,
                }),
            );
        }
        if self.pacing == Pacing::RealTime {
            let sim_elapsed = self.lp.time_s() - self.sim_start_s;
            let wall_elapsed = self.wall_start.elapsed().as_secs_f64();
            if sim_elapsed > wall_elapsed {
                std::thread::sleep(Duration::from_secs_f64(
                    (sim_elapsed - wall_elapsed).min(0.1),
                ));
            }
        }
    }

    /// Hands a batch to the GUI. What the channel has no room for waits and is merged
    /// with what follows (per run), so a GUI that falls behind — a frame that takes long,
    /// a run as fast as possible — still gets every tick. Only past the recorder's length
    /// of waiting ticks do the oldest go, and they are counted as dropped batches.
    fn publish(&mut self, run: Option<JobId>, samples: Vec<Sample>) {
        let gains = self.lp.gains();
        match self.pending.back_mut() {
            Some(b) if b.run == run => {
                b.samples.extend(samples);
                b.gains = gains;
            }
            _ => self.pending.push_back(TelemetryBatch {
                run,
                samples,
                gains,
                dropped_total: 0,
            }),
        }
        self.flush_telemetry();
        let limit = self.recorder.capacity();
        let mut waiting: usize = self.pending.iter().map(|b| b.samples.len()).sum();
        while waiting > limit {
            let Some(front) = self.pending.front_mut() else {
                break;
            };
            let excess = (waiting - limit).min(front.samples.len());
            front.samples.drain(..excess);
            waiting -= excess;
            self.dropped.fetch_add(1, Ordering::Relaxed);
            if front.samples.is_empty() {
                self.pending.pop_front();
            }
        }
    }

    /// Sends the waiting telemetry the channel has room for, oldest first.
    fn flush_telemetry(&mut self) {
        let mut sent = false;
        while let Some(mut b) = self.pending.pop_front() {
            b.dropped_total = self.dropped.load(Ordering::Relaxed);
            match self.telemetry.try_send(b) {
                Ok(()) => sent = true,
                Err(TrySendError::Full(b)) => {
                    self.pending.push_front(b);
                    break;
                }
                // Nobody is listening any more.
                Err(TrySendError::Disconnected(_)) => {
                    self.pending.clear();
                    break;
                }
            }
        }
        if sent {
            (self.reporter.wake)();
        }
    }
}

/// Step figures (for a step trajectory) and the thinned trace of a finished run.
fn run_step_and_trace(r: &Run) -> (Option<[StepMetrics; 2]>, Vec<Sample>) {
    let first = r.samples.first().map_or(0.0, |s| s.t_s);
    let trajectory = r.stepper.trajectory();
    let t0 = first + trajectory.ramp_in_s;
    let path: Vec<Sample> = r
        .samples
        .iter()
        .filter(|s| s.t_s >= t0 && trajectory.on_path(s.t_s - first + 1e-12))
        .copied()
        .collect();
    let step = match trajectory.shape {
        Shape::Step {
            from_um,
            to_um,
            at_s,
        }
        | Shape::ShapedStep {
            from_um,
            to_um,
            at_s,
            ..
        } => {
            let t: Vec<f64> = path.iter().map(|s| s.t_s - t0).collect();
            let axis = |k: usize| {
                let y: Vec<f64> = path.iter().map(|s| s.measured_um[k]).collect();
                crate::control::metrics::step(&t, &y, from_um, to_um, at_s, 2.0)
            };
            axis(0).zip(axis(1)).map(|(x, y)| [x, y])
        }
        _ => None,
    };
    let stride = path.len().div_ceil(TRACE_POINTS).max(1);
    let trace = path.iter().step_by(stride).copied().collect();
    (step, trace)
}
