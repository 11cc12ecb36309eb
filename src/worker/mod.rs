//! The worker: the one owner of the stage, its links and every long job. It owns a
//! [`Stage`] and the control loop, steps the loop at the control rate, runs the jobs the
//! GUI (or a test) asks for, and talks over crossbeam channels — one [`Command`] enum in,
//! one [`Event`] enum out, and telemetry batches on their own bounded channel.
//!
//! - Every job ([`Job`]) carries a [`JobId`] the caller chose and ends with exactly one
//!   [`Event::Finished`]; callers ignore events whose id they no longer wait for.
//! - Stage jobs (records, step tests, plant sweeps) run on this thread in chunks of one
//!   frame of stage time and hear Stop and Cancel between chunks ([`jobs`]); fits,
//!   imports, link checks and geometry analyses run on job threads this module spawns.
//!   This is the only module that spawns threads or opens a link.
//! - Lifecycle events are sent blocking (they are few); telemetry goes in batches at GUI
//!   rate with `try_send`: when the channel is full the batch is dropped and counted, so
//!   the loop never waits for a reader and memory stays bounded.
//! - A panic inside the worker is caught, the stage is sent to its safe state, the job
//!   in progress finishes as failed, and the panic is reported as [`Event::Panicked`]; the
//!   thread keeps serving commands.
//! - Pacing: real time (live tuning: simulated time follows the wall clock) or as fast
//!   as possible (batch runs).
//! - The GUI is woken through a closure it hands in (`move || ctx.request_repaint()`),
//!   so this module knows nothing of the GUI toolkit.

mod airborne_job;
pub mod jobs;
pub mod messages;
pub mod recorder;
mod state;

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::thread::JoinHandle;

use crossbeam_channel::{Receiver, Sender, bounded};

use crate::control::ControlConfig;
use crate::hysteresis::BoucWenParams;
use crate::stage::Stage;
pub use messages::{
    AirborneSetup, Command, CreepSetup, Event, FitProgress, Job, JobId, LearnSetup, LoopSetup,
    Outcome, Output, Pacing, Progress, ReportDone, ReportSetup, StageChoice, TelemetryBatch,
};
pub use recorder::Recorder;
use state::State;
pub(crate) use state::panic_message;

/// Most points a finished run's trace carries.
pub const TRACE_POINTS: usize = 6_000;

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
    ids: JobIds,
    handle: Option<JoinHandle<()>>,
}

/// Hands out job ids for one worker (clones share the counter; ids are never reused).
#[derive(Debug, Clone)]
pub struct JobIds(Arc<AtomicU64>);

impl JobIds {
    /// The next id.
    pub fn next_id(&self) -> JobId {
        JobId(self.0.fetch_add(1, Ordering::Relaxed))
    }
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
        let reporter = jobs::Reporter {
            events: ev_tx,
            wake: Arc::from(wake),
        };
        let handle = std::thread::Builder::new()
            .name("piezo-worker".into())
            .spawn(move || {
                match State::new(stage, config, reporter.clone(), tel_tx, dropped_w, cmd_rx) {
                    Ok(mut state) => state.serve(),
                    Err(message) => {
                        reporter.emit(Event::StartFailed(message.to_string()));
                        reporter.emit(Event::ShutDown);
                    }
                }
            })?;
        Ok(Self {
            commands: cmd_tx,
            events: ev_rx,
            telemetry: tel_rx,
            dropped,
            ids: JobIds(Arc::new(AtomicU64::new(1))),
            handle: Some(handle),
        })
    }

    /// A fresh job id (ids are never reused by one worker).
    pub fn new_job_id(&self) -> JobId {
        self.ids.next_id()
    }

    /// A handle that hands out this worker's job ids (for a caller that queues commands
    /// before sending them).
    pub fn job_ids(&self) -> JobIds {
        self.ids.clone()
    }

    /// Starts `job` under a fresh id and returns it (None if the worker has gone).
    pub fn begin(&self, job: Job) -> Option<JobId> {
        let id = self.new_job_id();
        self.send(Command::Begin { id, job }).then_some(id)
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
        self.stop_thread();
    }

    fn stop_thread(&mut self) {
        let _ = self.commands.send(Command::Shutdown);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.stop_thread();
    }
}

#[cfg(test)]
mod tests;
