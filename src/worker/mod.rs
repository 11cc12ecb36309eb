//! The worker: the one module that spawns a thread. It owns a [`Stage`] and the control
//! loop, steps the loop at the control rate, and talks to the GUI (or a test) over
//! crossbeam channels — one [`Command`] enum in, one [`Event`] enum out, and telemetry
//! batches on their own bounded channel.
//!
//! - Lifecycle events are sent blocking (they are few); telemetry goes in batches at GUI
//!   rate with `try_send`: when the channel is full the batch is dropped and counted, so
//!   the loop never waits for a reader and memory stays bounded.
//! - Every run has an id and ends with exactly one of `Completed`, `Stopped`, `Tripped`
//!   or `Failed`.
//! - A panic inside the worker is caught, the stage is sent to its safe state, and the
//!   panic is reported as [`Event::Panicked`]; the thread keeps serving commands.
//! - Pacing: real time (live tuning: simulated time follows the wall clock) or as fast
//!   as possible (batch runs).
//! - The GUI is woken through a closure it hands in (`move || ctx.request_repaint()`),
//!   so this module knows nothing of egui.

pub mod recorder;

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TrySendError, bounded};

use std::ops::ControlFlow;
use std::sync::atomic::AtomicBool;

use crate::control::metrics::{StepMetrics, TrackingMetrics, tracking};
use crate::control::tuning::{StepIdentification, step_test};
use crate::control::{
    ClosedLoop, ControlConfig, Mode, NotchConfig, PidGains, Sample, Shape, Trajectory, TripReason,
};
use crate::experiments::record::{RecordSettings, record_compensated, record_sweep};
use crate::hysteresis::BoucWenParams;
use crate::identify::problem::FreeParams;
use crate::identify::{FitResult, FitSettings, Observer, Progress, Termination, fit, problem_for};
use crate::stage::Axis;
use crate::stage::Stage;
use crate::sweep::Sweep;
pub use recorder::Recorder;

/// How simulated time relates to the wall clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// Simulated time follows the wall clock (live tuning).
    RealTime,
    /// As fast as the machine allows (batch runs).
    AsFastAsPossible,
}

/// What the GUI asks of the worker.
#[derive(Debug, Clone)]
pub enum Command {
    /// Start a trajectory; `stroke_um` is what error percentages refer to.
    Start {
        /// The path.
        trajectory: Trajectory,
        /// Stroke for the error percentage, µm.
        stroke_um: f64,
    },
    /// Pause the running trajectory (the loop keeps holding the present reference).
    Pause,
    /// Resume a paused trajectory.
    Resume,
    /// Stop the running trajectory and ramp the stage to 0 V.
    Stop,
    /// Change the PID gains of X and Y, live and without a bump.
    SetGains([PidGains; 2]),
    /// Choose the controller.
    SetMode(Mode),
    /// Replace the feedforward models.
    LoadModels([BoucWenParams; 2]),
    /// Choose the pacing.
    SetPacing(Pacing),
    /// Clear a trip and return the stage to rest at 0 V.
    Reset,
    /// Write the recorder's history to CSV.
    ExportRecording(PathBuf),
    /// Record an identification sweep from the stage (refused while a run goes on).
    RecordSweep(RecordSettings),
    /// Record the same sweep driven through the inverse of `model` (feedforward), to see
    /// the compensated loop.
    RecordCompensated {
        /// The sweep's shape and rate.
        settings: RecordSettings,
        /// The model whose inverse drives the stage.
        model: BoucWenParams,
    },
    /// Fit Bouc–Wen to a record on a job thread; progress streams as events.
    Fit {
        /// Drive voltage, V.
        voltage_v: Vec<f64>,
        /// Measured displacement, µm.
        displacement_um: Vec<f64>,
        /// How to fit.
        settings: FitSettings,
    },
    /// Cancel the running fit.
    CancelFit,
    /// Import a sweep file on a job thread (a file of millions of rows takes seconds).
    LoadSweep {
        /// The file.
        path: PathBuf,
        /// An explicit column mapping (`t=1,u=2,x=3`), if any.
        columns: Option<String>,
    },
    /// Replace the feedback notch of both axes, live.
    SetNotch(Option<NotchConfig>),
    /// An open-loop step test on one axis for the step-response tuning rule (refused
    /// while a run goes on): bias, settle, step, read gain, ringing and damping.
    IdentifyStep {
        /// Which axis.
        axis: Axis,
        /// Bias voltage, V.
        bias_v: f64,
        /// Step height, V.
        step_v: f64,
    },
    /// Measure the plant on the stage (the frequency-response sweep and its modal fit;
    /// refused while a run goes on). Progress streams as [`Event::PlantProgress`];
    /// [`Command::CancelPlant`] or [`Command::Stop`] stops it at the next point.
    MeasurePlant(Box<crate::experiments::sweep::SweepSettings>),
    /// Cancel a running plant measurement.
    CancelPlant,
    /// For fault-injection tests: panic inside the worker.
    InjectPanic,
    /// Stop the thread (after ramping the stage to 0 V).
    Shutdown,
}

/// What the worker tells the GUI.
#[derive(Debug, Clone)]
pub enum Event {
    /// A run started.
    Started {
        /// Its id.
        run_id: u64,
    },
    /// A run finished its trajectory.
    Completed {
        /// Its id.
        run_id: u64,
        /// Its figures (after the ramp-in).
        metrics: TrackingMetrics,
        /// Step-response figures per axis, for a step trajectory.
        step: Option<[StepMetrics; 2]>,
        /// The run's ticks after the ramp-in, thinned to at most [`TRACE_POINTS`] evenly
        /// spaced ones (for plots of a finished run).
        trace: Arc<Vec<Sample>>,
    },
    /// A run was stopped by a command.
    Stopped {
        /// Its id.
        run_id: u64,
    },
    /// The loop tripped to the safe state.
    Tripped {
        /// The run, if one was going.
        run_id: u64,
        /// Why.
        reason: TripReason,
        /// Loop time of the trip, s.
        at_s: f64,
    },
    /// A run could not start or failed.
    Failed {
        /// Its id.
        run_id: u64,
        /// Why.
        message: String,
    },
    /// New gains are in effect from `at_s`.
    GainsApplied {
        /// The gains.
        gains: [PidGains; 2],
        /// Loop time, s.
        at_s: f64,
    },
    /// The controller changed.
    ModeChanged(Mode),
    /// The notch changed.
    NotchApplied(Option<NotchConfig>),
    /// An open-loop step test finished.
    StepIdentified {
        /// Which axis.
        axis: Axis,
        /// What it found.
        id: StepIdentification,
    },
    /// An open-loop step test could not run or read nothing.
    StepIdentifyFailed(String),
    /// New models are in use.
    ModelsLoaded,
    /// Paused or resumed.
    Paused(bool),
    /// The trip is cleared.
    ResetDone,
    /// The recording was written.
    Exported {
        /// Where.
        path: PathBuf,
        /// Rows.
        rows: usize,
    },
    /// Writing the recording failed.
    ExportFailed {
        /// Where.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// A sweep was recorded from the stage.
    SweepRecorded(Box<Sweep>),
    /// A sweep file was imported.
    SweepLoaded {
        /// The file.
        path: PathBuf,
        /// Its SHA-256, lower-case hex.
        sha256: String,
        /// The data.
        sweep: Box<Sweep>,
    },
    /// A sweep file could not be imported.
    SweepLoadFailed {
        /// The file.
        path: PathBuf,
        /// The importer's error.
        message: String,
        /// Whether an explicit column mapping would help.
        needs_mapping: bool,
    },
    /// A compensated sweep was recorded (displacement against the equivalent linear
    /// voltage).
    CompensatedRecorded(Box<Sweep>),
    /// Recording a sweep failed.
    RecordFailed(String),
    /// A fit started.
    FitStarted {
        /// Its id.
        job_id: u64,
    },
    /// One generation of a fit.
    FitProgress(Box<FitProgress>),
    /// A fit finished.
    FitCompleted {
        /// Its id.
        job_id: u64,
        /// The result.
        result: Box<FitResult>,
    },
    /// A fit was cancelled.
    FitCancelled {
        /// Its id.
        job_id: u64,
    },
    /// A fit could not run.
    FitFailed {
        /// Its id.
        job_id: u64,
        /// Why.
        message: String,
    },
    /// A plant measurement moved on.
    PlantProgress(crate::experiments::sweep::SweepProgress),
    /// A plant measurement finished; the worker's detector uses it from now on.
    PlantMeasured(Box<crate::plant::PlantModel>),
    /// A plant measurement was cancelled or failed (the stage is at 0 V).
    PlantFailed(String),
    /// A panic was caught inside the worker; the stage went to 0 V.
    Panicked {
        /// The panic message.
        message: String,
    },
    /// The thread has ended.
    ShutDown,
}

/// One generation of a running fit, for live plots.
#[derive(Debug, Clone, PartialEq)]
pub struct FitProgress {
    /// The fit.
    pub job_id: u64,
    /// Generation.
    pub generation: usize,
    /// Evaluations so far.
    pub evaluations: usize,
    /// Best RMSE so far, µm.
    pub best_cost: f64,
    /// Mean RMSE of the population, µm.
    pub mean_cost: f64,
    /// Population diversity.
    pub diversity: f64,
    /// The best model so far.
    pub best: BoucWenParams,
    /// The population projected on (α, β).
    pub population_alpha_beta: Vec<[f64; 2]>,
}

struct FitStream {
    job_id: u64,
    free: FreeParams,
    events: Sender<Event>,
    wake: Arc<dyn Fn() + Send + Sync>,
}

impl Observer for FitStream {
    fn observe(&mut self, p: &Progress<'_>) -> ControlFlow<()> {
        let population_alpha_beta = p
            .population
            .map(|pop| {
                (0..pop.len())
                    .map(|i| [pop.get(i)[1], pop.get(i)[2]])
                    .collect()
            })
            .unwrap_or_default();
        let progress = FitProgress {
            job_id: self.job_id,
            generation: p.generation,
            evaluations: p.evaluations,
            best_cost: p.best_cost,
            mean_cost: p.mean_cost,
            diversity: p.diversity,
            best: self.free.params(p.best),
            population_alpha_beta,
        };
        if self
            .events
            .send(Event::FitProgress(Box::new(progress)))
            .is_err()
        {
            return ControlFlow::Break(());
        }
        (self.wake)();
        ControlFlow::Continue(())
    }

    fn wants_population(&self) -> bool {
        true
    }
}

/// A batch of control ticks.
#[derive(Debug, Clone)]
pub struct TelemetryBatch {
    /// The run (0 when idle).
    pub run_id: u64,
    /// The ticks.
    pub samples: Vec<Sample>,
    /// Gains in effect at the end of the batch.
    pub gains: [PidGains; 2],
    /// Batches dropped so far because nobody read them.
    pub dropped_total: u64,
}

/// How the worker is set up.
pub struct WorkerConfig {
    /// The controller's configuration.
    pub control: ControlConfig,
    /// Feedforward models.
    pub models: [BoucWenParams; 2],
    /// Simulated seconds per telemetry batch (GUI rate: 1/60 s is a frame).
    pub batch_s: f64,
    /// Batches the telemetry channel holds before dropping.
    pub telemetry_capacity: usize,
    /// Seconds the recorder keeps.
    pub recorder_s: f64,
    /// The pacing at start.
    pub pacing: Pacing,
    /// The session's measured plant, for the detector's bands (None: configured band).
    pub plant: Option<crate::plant::PlantModel>,
}

impl WorkerConfig {
    /// Defaults: 1/60 s batches, 16 in flight, a 10 s recorder, real-time pacing.
    pub fn new(control: ControlConfig, models: [BoucWenParams; 2]) -> Self {
        Self {
            control,
            models,
            batch_s: 1.0 / 60.0,
            telemetry_capacity: 16,
            recorder_s: 10.0,
            pacing: Pacing::RealTime,
            plant: None,
        }
    }
}

/// The GUI's handle on the worker thread.
pub struct Worker {
    commands: Sender<Command>,
    events: Receiver<Event>,
    telemetry: Receiver<TelemetryBatch>,
    dropped: Arc<AtomicU64>,
    handle: Option<JoinHandle<()>>,
}

impl Worker {
    /// Spawns the worker on `stage`. `wake` is called after every event or batch.
    pub fn spawn(
        stage: Box<dyn Stage>,
        config: WorkerConfig,
        wake: Box<dyn Fn() + Send + Sync>,
    ) -> std::io::Result<Self> {
        let (cmd_tx, cmd_rx) = bounded::<Command>(256);
        let (ev_tx, ev_rx) = bounded::<Event>(1024);
        let (tel_tx, tel_rx) = bounded::<TelemetryBatch>(config.telemetry_capacity.max(1));
        let dropped = Arc::new(AtomicU64::new(0));
        let dropped_w = dropped.clone();
        let handle = std::thread::Builder::new()
            .name("piezo-worker".into())
            .spawn(move || {
                let mut state = match State::new(
                    stage,
                    config,
                    ev_tx.clone(),
                    tel_tx,
                    dropped_w,
                    wake,
                    cmd_rx.clone(),
                ) {
                    Ok(s) => s,
                    Err(message) => {
                        let _ = ev_tx.send(Event::Failed { run_id: 0, message });
                        let _ = ev_tx.send(Event::ShutDown);
                        return;
                    }
                };
                state.serve(&cmd_rx);
            })?;
        Ok(Self {
            commands: cmd_tx,
            events: ev_rx,
            telemetry: tel_rx,
            dropped,
            handle: Some(handle),
        })
    }

    /// Queues a command; false if the worker has gone.
    pub fn send(&self, command: Command) -> bool {
        self.commands.send(command).is_ok()
    }

    /// The lifecycle events.
    pub fn events(&self) -> &Receiver<Event> {
        &self.events
    }

    /// The telemetry batches.
    pub fn telemetry(&self) -> &Receiver<TelemetryBatch> {
        &self.telemetry
    }

    /// Telemetry batches dropped so far.
    pub fn dropped_batches(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Asks the worker to stop and waits for it.
    pub fn shutdown(mut self) {
        let _ = self.commands.send(Command::Shutdown);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.commands.send(Command::Shutdown);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

struct Run {
    id: u64,
    trajectory: Trajectory,
    stroke_um: f64,
    tick: usize,
    ticks: usize,
    paused: bool,
    samples: Vec<Sample>,
}

struct State {
    lp: ClosedLoop<Box<dyn Stage>>,
    events: Sender<Event>,
    telemetry: Sender<TelemetryBatch>,
    dropped: Arc<AtomicU64>,
    wake: Arc<dyn Fn() + Send + Sync>,
    batch_ticks: usize,
    pacing: Pacing,
    recorder: Recorder,
    run: Option<Run>,
    next_run_id: u64,
    wall_start: Instant,
    sim_start_s: f64,
    hold_um: [f64; 2],
    fit_cancel: Option<Arc<AtomicBool>>,
    next_job_id: u64,
    /// The command channel, read by long jobs on this thread for Stop and Cancel.
    commands: Receiver<Command>,
    /// Commands a long job read but did not act on; served before the channel.
    deferred: std::collections::VecDeque<Command>,
}

impl State {
    fn new(
        stage: Box<dyn Stage>,
        config: WorkerConfig,
        events: Sender<Event>,
        telemetry: Sender<TelemetryBatch>,
        dropped: Arc<AtomicU64>,
        wake: Box<dyn Fn() + Send + Sync>,
        commands: Receiver<Command>,
    ) -> Result<Self, String> {
        let rate = config.control.control_rate_hz;
        let mut lp =
            ClosedLoop::new(stage, config.control, config.models).map_err(|e| e.to_string())?;
        lp.set_plant(config.plant);
        Ok(Self {
            lp,
            events,
            telemetry,
            dropped,
            wake: Arc::from(wake),
            fit_cancel: None,
            next_job_id: 1,
            batch_ticks: ((config.batch_s * rate).round() as usize).max(1),
            pacing: config.pacing,
            recorder: Recorder::new(config.recorder_s, rate),
            run: None,
            next_run_id: 1,
            wall_start: Instant::now(),
            sim_start_s: 0.0,
            hold_um: [0.0, 0.0],
            commands,
            deferred: std::collections::VecDeque::new(),
        })
    }

    fn emit(&self, e: Event) -> bool {
        let ok = self.events.send(e).is_ok();
        (self.wake)();
        ok
    }

    /// Serves commands until shutdown or until the GUI goes away.
    fn serve(&mut self, commands: &Receiver<Command>) {
        loop {
            let idle = self.run.is_none();
            let command = if let Some(c) = self.deferred.pop_front() {
                Some(c)
            } else if idle {
                match commands.recv_timeout(Duration::from_millis(50)) {
                    Ok(c) => Some(c),
                    Err(RecvTimeoutError::Timeout) => None,
                    Err(RecvTimeoutError::Disconnected) => Some(Command::Shutdown),
                }
            } else {
                match commands.try_recv() {
                    Ok(c) => Some(c),
                    Err(crossbeam_channel::TryRecvError::Empty) => None,
                    Err(crossbeam_channel::TryRecvError::Disconnected) => Some(Command::Shutdown),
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
                }
                true
            }));
            match outcome {
                Ok(true) => {}
                Ok(false) => break,
                Err(payload) => {
                    let message = payload
                        .downcast_ref::<&str>()
                        .map(|s| (*s).to_owned())
                        .or_else(|| payload.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "unknown panic".into());
                    let _ = self.lp.stage_mut().go_safe();
                    self.lp.rearm();
                    if let Some(run) = self.run.take() {
                        let _ = self.emit(Event::Failed {
                            run_id: run.id,
                            message: format!("worker panic: {message}"),
                        });
                    }
                    if !self.emit(Event::Panicked { message }) {
                        break;
                    }
                }
            }
        }
        if let Some(c) = self.fit_cancel.take() {
            c.store(true, Ordering::Relaxed);
        }
        let _ = self.lp.stage_mut().go_safe();
        let _ = self.emit(Event::ShutDown);
    }

    /// Handles one command; false to shut down.
    fn handle(&mut self, command: Command) -> bool {
        match command {
            Command::Start {
                trajectory,
                stroke_um,
            } => {
                let id = self.next_run_id;
                self.next_run_id += 1;
                if let Some(old) = self.run.take() {
                    self.emit(Event::Stopped { run_id: old.id });
                }
                if let Err(message) = trajectory.validate() {
                    return self.emit(Event::Failed {
                        run_id: id,
                        message,
                    });
                }
                if self.lp.tripped().is_some() {
                    return self.emit(Event::Failed {
                        run_id: id,
                        message: "the loop is tripped: reset it first".into(),
                    });
                }
                let ticks = (trajectory.duration_s() / self.lp.dt_s()).round() as usize;
                let mut trajectory = trajectory;
                trajectory.start_um = self.hold_um;
                self.run = Some(Run {
                    id,
                    trajectory,
                    stroke_um,
                    tick: 0,
                    ticks,
                    paused: false,
                    samples: Vec::with_capacity(ticks.min(2_000_000)),
                });
                self.reset_pacing();
                self.emit(Event::Started { run_id: id })
            }
            Command::Pause | Command::Resume => {
                let pause = matches!(command, Command::Pause);
                if let Some(r) = self.run.as_mut() {
                    r.paused = pause;
                }
                self.reset_pacing();
                self.emit(Event::Paused(pause))
            }
            Command::Stop => {
                if let Some(r) = self.run.take() {
                    let _ = self.lp.stage_mut().go_safe();
                    self.lp.rearm();
                    self.hold_um = [0.0, 0.0];
                    return self.emit(Event::Stopped { run_id: r.id });
                }
                true
            }
            Command::SetGains(g) => {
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
            Command::SetPacing(p) => {
                self.pacing = p;
                self.reset_pacing();
                true
            }
            Command::Reset => {
                let _ = self.lp.stage_mut().go_safe();
                self.lp.rearm();
                self.hold_um = [0.0, 0.0];
                self.emit(Event::ResetDone)
            }
            Command::ExportRecording(path) => {
                let header = format!(
                    "piezo-workbench recording, {} ticks, gains {:?}",
                    self.recorder.len(),
                    self.lp.gains()
                );
                match self.recorder.export_csv(&path, &header) {
                    Ok(rows) => self.emit(Event::Exported { path, rows }),
                    Err(e) => self.emit(Event::ExportFailed {
                        path,
                        message: e.to_string(),
                    }),
                }
            }
            Command::RecordSweep(settings) => {
                if self.run.is_some() {
                    return self.emit(Event::RecordFailed(
                        "a trajectory is running: stop it first".into(),
                    ));
                }
                // Records start from rest (a hardware host loop may still hold a level).
                let _ = self.lp.stage_mut().go_safe();
                let result = record_sweep(self.lp.stage_mut(), &settings);
                self.lp.rearm();
                self.hold_um = [0.0, 0.0];
                match result {
                    Ok(sweep) => self.emit(Event::SweepRecorded(Box::new(sweep))),
                    Err(e) => self.emit(Event::RecordFailed(e.to_string())),
                }
            }
            Command::RecordCompensated { settings, model } => {
                if self.run.is_some() {
                    return self.emit(Event::RecordFailed(
                        "a trajectory is running: stop it first".into(),
                    ));
                }
                let _ = self.lp.stage_mut().go_safe();
                let result = record_compensated(self.lp.stage_mut(), &settings, &model);
                self.lp.rearm();
                self.hold_um = [0.0, 0.0];
                match result {
                    Ok(sweep) => self.emit(Event::CompensatedRecorded(Box::new(sweep))),
                    Err(e) => self.emit(Event::RecordFailed(e.to_string())),
                }
            }
            Command::Fit {
                voltage_v,
                displacement_um,
                settings,
            } => {
                let job_id = self.next_job_id;
                self.next_job_id += 1;
                if let Some(old) = self.fit_cancel.take() {
                    old.store(true, Ordering::Relaxed);
                }
                let cancel = Arc::new(AtomicBool::new(false));
                self.fit_cancel = Some(cancel.clone());
                let events = self.events.clone();
                let wake = self.wake.clone();
                let spawned = std::thread::Builder::new()
                    .name(format!("piezo-fit-{job_id}"))
                    .spawn(move || {
                        let send = |e: Event| {
                            let _ = events.send(e);
                            wake();
                        };
                        let problem = match problem_for(&voltage_v, &displacement_um, &settings) {
                            Ok(p) => p,
                            Err(message) => return send(Event::FitFailed { job_id, message }),
                        };
                        send(Event::FitStarted { job_id });
                        let mut stream = FitStream {
                            job_id,
                            free: settings.free,
                            events: events.clone(),
                            wake: wake.clone(),
                        };
                        match fit(&problem, &settings, &mut [&mut stream], Some(cancel)) {
                            Ok(r) if r.termination == Termination::Cancelled => {
                                send(Event::FitCancelled { job_id })
                            }
                            Ok(r) => send(Event::FitCompleted {
                                job_id,
                                result: Box::new(r),
                            }),
                            Err(message) => send(Event::FitFailed { job_id, message }),
                        }
                    });
                match spawned {
                    Ok(_) => true,
                    Err(e) => self.emit(Event::FitFailed {
                        job_id,
                        message: format!("could not start the fit thread: {e}"),
                    }),
                }
            }
            Command::LoadSweep { path, columns } => {
                let events = self.events.clone();
                let wake = self.wake.clone();
                let spawned = std::thread::Builder::new()
                    .name("piezo-import".into())
                    .spawn(move || {
                        let event = load_sweep_job(path, columns);
                        let _ = events.send(event);
                        wake();
                    });
                match spawned {
                    Ok(_) => true,
                    Err(e) => self.emit(Event::RecordFailed(format!(
                        "could not start the import thread: {e}"
                    ))),
                }
            }
            Command::CancelFit => {
                if let Some(c) = self.fit_cancel.take() {
                    c.store(true, Ordering::Relaxed);
                }
                true
            }
            Command::SetNotch(n) => {
                self.lp.set_notch(n);
                self.emit(Event::NotchApplied(n))
            }
            Command::IdentifyStep {
                axis,
                bias_v,
                step_v,
            } => {
                if self.run.is_some() {
                    return self.emit(Event::StepIdentifyFailed(
                        "a trajectory is running: stop it first".into(),
                    ));
                }
                let _ = self.lp.stage_mut().go_safe();
                let result = step_test(self.lp.stage_mut(), axis, bias_v, step_v);
                self.lp.rearm();
                self.hold_um = [0.0, 0.0];
                match result {
                    Ok(id) => self.emit(Event::StepIdentified { axis, id }),
                    Err(e) => self.emit(Event::StepIdentifyFailed(e)),
                }
            }
            Command::MeasurePlant(settings) => {
                if self.run.is_some() {
                    return self.emit(Event::PlantFailed(
                        "a trajectory is running: stop it first".into(),
                    ));
                }
                let result = self.measure_plant(&settings);
                self.lp.rearm();
                self.hold_um = [0.0, 0.0];
                match result {
                    Ok(plant) => {
                        self.lp.set_plant(Some(plant.clone()));
                        self.emit(Event::PlantMeasured(Box::new(plant)))
                    }
                    Err(e) => self.emit(Event::PlantFailed(e)),
                }
            }
            // Only heard inside a measurement; otherwise there is nothing to cancel.
            Command::CancelPlant => true,
            Command::InjectPanic => panic!("fault injection: panic requested by a test"),
            Command::Shutdown => false,
        }
    }

    /// The plant sweep from rest, streaming progress and listening for Stop, Cancel and
    /// Shutdown between points; other commands wait in `deferred`. Ends at 0 V.
    fn measure_plant(
        &mut self,
        settings: &crate::experiments::sweep::SweepSettings,
    ) -> Result<crate::plant::PlantModel, String> {
        let _ = self.lp.stage_mut().go_safe();
        let events = self.events.clone();
        let wake = Arc::clone(&self.wake);
        let commands = self.commands.clone();
        let mut deferred = Vec::new();
        let mut observe = |p: crate::experiments::sweep::SweepProgress| {
            let _ = events.send(Event::PlantProgress(p));
            wake();
            let mut stop = false;
            while let Ok(c) = commands.try_recv() {
                match c {
                    Command::CancelPlant | Command::Stop => stop = true,
                    Command::Shutdown => {
                        stop = true;
                        deferred.push(Command::Shutdown);
                    }
                    other => deferred.push(other),
                }
            }
            if stop {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        };
        let result =
            crate::experiments::sweep::run_observed(self.lp.stage_mut(), settings, &mut observe);
        self.deferred.extend(deferred);
        let _ = self.lp.stage_mut().go_safe();
        Ok(result.map_err(|e| e.to_string())?.plant)
    }

    fn reset_pacing(&mut self) {
        self.wall_start = Instant::now();
        self.sim_start_s = self.lp.time_s();
    }

    /// Runs one telemetry batch of ticks and publishes it.
    fn step_batch(&mut self) {
        let mut batch = Vec::with_capacity(self.batch_ticks);
        let run_id = self.run.as_ref().map_or(0, |r| r.id);
        for _ in 0..self.batch_ticks {
            let reference = match self.run.as_mut() {
                Some(r) if !r.paused => {
                    let t = r.tick as f64 * self.lp.dt_s();
                    r.tick += 1;
                    r.trajectory.reference(t)
                }
                _ => self.hold_um,
            };
            self.hold_um = reference;
            let sample = self.lp.tick(reference);
            self.recorder.push(sample);
            if let Some(r) = self.run.as_mut() {
                r.samples.push(sample);
            }
            batch.push(sample);
            if let Some(reason) = self.lp.tripped().cloned() {
                let at_s = self.lp.tripped_at_s().unwrap_or(0.0);
                self.publish(run_id, batch);
                self.run = None;
                self.hold_um = [0.0, 0.0];
                self.emit(Event::Tripped {
                    run_id,
                    reason,
                    at_s,
                });
                return;
            }
            if self.run.as_ref().is_some_and(|r| r.tick >= r.ticks) {
                break;
            }
        }
        self.publish(run_id, batch);
        if self.run.as_ref().is_some_and(|r| r.tick >= r.ticks)
            && let Some(r) = self.run.take()
        {
            let metrics = run_metrics(&r);
            let (step, trace) = run_step_and_trace(&r);
            self.emit(Event::Completed {
                run_id: r.id,
                metrics,
                step,
                trace: Arc::new(trace),
            });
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

    fn publish(&self, run_id: u64, samples: Vec<Sample>) {
        let batch = TelemetryBatch {
            run_id,
            samples,
            gains: self.lp.gains(),
            dropped_total: self.dropped.load(Ordering::Relaxed),
        };
        match self.telemetry.try_send(batch) {
            Ok(()) => (self.wake)(),
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// Imports a sweep file and hashes it (the job behind [`Command::LoadSweep`]).
fn load_sweep_job(path: PathBuf, columns: Option<String>) -> Event {
    use crate::sweep::{ColumnMap, ImportOptions, SweepError, import};
    let failed = |message: String, needs_mapping: bool| Event::SweepLoadFailed {
        path: path.clone(),
        message,
        needs_mapping,
    };
    let columns = match columns.as_deref().map(ColumnMap::parse).transpose() {
        Ok(c) => c,
        Err(e) => return failed(format!("column mapping: {e}"), true),
    };
    match import(&path, &ImportOptions { columns }) {
        Ok(sweep) => match crate::session::SweepRef::of_file(&path) {
            Ok(r) => Event::SweepLoaded {
                path,
                sha256: r.sha256,
                sweep: Box::new(sweep),
            },
            Err(e) => failed(format!("{}: {e}", path.display()), false),
        },
        Err(e) => {
            let needs = matches!(
                e,
                SweepError::Ambiguous { .. }
                    | SweepError::NoHeader { .. }
                    | SweepError::Missing { .. }
            );
            failed(e.to_string(), needs)
        }
    }
}

/// Most points a finished run's trace carries.
pub const TRACE_POINTS: usize = 6_000;

/// Step figures (for a step trajectory) and the thinned trace of a finished run.
fn run_step_and_trace(r: &Run) -> (Option<[StepMetrics; 2]>, Vec<Sample>) {
    let t0 = r.samples.first().map_or(0.0, |s| s.t_s) + r.trajectory.ramp_in_s;
    let path: Vec<Sample> = r.samples.iter().filter(|s| s.t_s >= t0).copied().collect();
    let step = match r.trajectory.shape {
        Shape::Step {
            from_um,
            to_um,
            at_s,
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

fn run_metrics(r: &Run) -> TrackingMetrics {
    let ramp = r.trajectory.ramp_in_s;
    let path: Vec<&Sample> = r
        .samples
        .iter()
        .filter(|s| s.t_s - r.samples[0].t_s >= ramp)
        .collect();
    let t0 = r.samples.first().map_or(0.0, |s| s.t_s);
    let t: Vec<f64> = path.iter().map(|s| s.t_s - t0 - ramp).collect();
    let col = |f: &dyn Fn(&Sample) -> f64| path.iter().map(|s| f(s)).collect::<Vec<f64>>();
    let (rx, ry) = (col(&|s| s.reference_um[0]), col(&|s| s.reference_um[1]));
    let (mx, my) = (col(&|s| s.measured_um[0]), col(&|s| s.measured_um[1]));
    tracking(
        &t,
        [&rx, &ry],
        [&mx, &my],
        r.stroke_um,
        r.trajectory.center_um(),
        r.trajectory.freq_hz(),
    )
}
