//! What crosses between the GUI (or a test) and the worker: one [`Command`] enum in, one
//! [`Event`] enum out, and telemetry batches on their own channel.
//!
//! Every piece of work the worker does for the GUI is a [`Job`] with a [`JobId`] that the
//! caller picks ([`super::Worker::new_job_id`]), so the caller can match every event to
//! what it asked for and ignore the stale ones. A job gets one [`Event::Started`], any
//! number of [`Event::Progress`], and exactly one terminal [`Event::Finished`].

use std::path::PathBuf;
use std::sync::Arc;

use crate::control::autotune::Tuned;
use crate::control::metrics::{StepMetrics, TrackingMetrics};
use crate::control::tuning::StepIdentification;
use crate::control::{ControlConfig, Mode, PidGains, Sample, TripReason};
use crate::experiments::sweep::SweepProgress;
use crate::geometry::{Analysis, Geometry};
use crate::hysteresis::BoucWenParams;
use crate::identify::FitSettings;
use crate::plant::PlantModel;
use crate::stage::redpitaya::{LinkReport, RedPitayaConfig};
use crate::stage::{Axis, SimStageConfig};
use crate::sweep::Sweep;

/// Which job an event is about. The caller allocates it, so it knows the id before the
/// worker answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct JobId(pub u64);

impl std::fmt::Display for JobId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "#{}", self.0)
    }
}

/// How simulated time relates to the wall clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// Simulated time follows the wall clock (live tuning).
    RealTime,
    /// As fast as the machine allows (batch runs).
    AsFastAsPossible,
}

/// Which stage the loop and every stage job run on.
#[derive(Debug, Clone)]
pub enum StageChoice {
    /// A simulated stage with this configuration.
    Simulated(Box<SimStageConfig>),
    /// The board the last successful [`Job::CheckLink`] connected to.
    CheckedBoard,
}

/// What the loop needs besides its stage when the stage changes.
#[derive(Debug, Clone)]
pub struct LoopSetup {
    /// The controller, at the session's rate (the worker lowers it to what the link keeps).
    pub control: ControlConfig,
    /// Feedforward models.
    pub models: [BoucWenParams; 2],
    /// The measured plant for the detector, if any.
    pub plant: Option<PlantModel>,
    /// The link's slew limit, V/s (for a networked board's host loop).
    pub link_slew_v_per_s: f64,
}

/// Work the worker does and reports on by id.
#[derive(Debug, Clone)]
pub enum Job {
    /// Track a trajectory: the job layer's spec ([`crate::jobs::track`]), the loop put
    /// in the state it describes and gated on the stage in use, then run a batch at a
    /// time (it starts where the stage rests). A new one stops the one running.
    Track(Box<crate::jobs::TrackSpec>),
    /// Record an identification sweep from the stage, plain or driven through a
    /// model's inverse ([`crate::jobs::record`]).
    Record(Box<crate::jobs::record::RecordSpec>),
    /// An open-loop step test on one axis for the step-response tuning rule.
    StepTest {
        /// Which axis.
        axis: Axis,
        /// Bias voltage, V.
        bias_v: f64,
        /// Step height, V.
        step_v: f64,
    },
    /// Measure the plant (frequency-response sweep and modal fit;
    /// [`crate::jobs::sweep`]). On success the worker's detector uses it from then on.
    MeasurePlant(Box<crate::jobs::sweep::SweepSpec>),
    /// Measure a loop in closed loop (T and S by a stepped sine on the reference, the
    /// loop gain by injection, a shaped step; [`crate::jobs::closed_loop`]), gated on
    /// the stage in use.
    MeasureLoop(Box<crate::jobs::closed_loop::ClosedLoopSpec>),
    /// Auto-tune a feedback structure on a measured plant ([`crate::jobs::tune`]; on a
    /// job thread; cancellable).
    Tune(Box<crate::jobs::tune::TuneSpec>),
    /// Identify the stack's creep ([`crate::jobs::creep`]): three holds, each from
    /// rest on a fresh copy of the simulated stage (on a job thread; cancellable).
    Creep(Box<CreepSetup>),
    /// Learn a feedforward correction for a trajectory (ILC) on the simulated twin: each
    /// trial from rest on a fresh copy of the stage (on a job thread; cancellable between
    /// trials).
    Learn(Box<LearnSetup>),
    /// Run the airborne image-shift preset on the simulated twin (a fresh copy, from
    /// rest; on a job thread; cancellable): the residual, its spectrum and the bound.
    Airborne(Box<AirborneSetup>),
    /// Write a report of the session ([`crate::report`]) into a folder: its parts run on
    /// a fresh copy of the simulated stage (on a job thread; cancellable between parts).
    Report(Box<ReportSetup>),
    /// Fit a hysteresis class to a record ([`crate::jobs::fit`]; on a job thread; a new
    /// fit cancels the running one).
    Fit(Box<crate::jobs::fit::FitSpec>),
    /// Fit every hysteresis class to a record and report them side by side (on a job
    /// thread; cancellable between classes).
    CompareClasses {
        /// Drive voltage, V.
        voltage_v: Vec<f64>,
        /// Measured displacement, µm.
        displacement_um: Vec<f64>,
        /// How to fit (the start, method, seed and budget apply to every class).
        settings: FitSettings,
    },
    /// Import a sweep file (on a job thread: a file of millions of rows takes seconds).
    ImportSweep {
        /// The file.
        path: PathBuf,
        /// An explicit column mapping (`t=1,u=2,x=3`), if any.
        columns: Option<String>,
    },
    /// Write the recorder's history to CSV.
    ExportRecording(PathBuf),
    /// Connect to a Red Pitaya, measure the link, and keep the board ready for
    /// [`StageChoice::CheckedBoard`] (on a job thread: connecting can take the timeout).
    CheckLink(Box<RedPitayaConfig>),
    /// Move the loop and every later stage job to another stage (at rest; a run in
    /// progress is stopped first).
    UseStage {
        /// The stage.
        stage: StageChoice,
        /// The loop on it.
        setup: Box<LoopSetup>,
    },
    /// Analyse a mechanism (closed form, FE statics and modes) on a job thread.
    AnalyseGeometry(Box<Geometry>),
    /// Load a planned loop onto a PyRPL board ([`crate::jobs::board`]), reading back
    /// every register, on a job thread; the loop then runs on the board. The worker
    /// gates the spec's loop at the board's rate on its measured plant again before any
    /// connection.
    LoadBoardLoop(Box<crate::jobs::board::BoardLoadSpec>),
}

impl Job {
    /// A short name for status lines.
    pub fn name(&self) -> &'static str {
        match self {
            Job::Track(_) => "run",
            Job::Record(s) if s.compensate.is_some() => "compensated record",
            Job::Record(_) => "record",
            Job::StepTest { .. } => "step test",
            Job::MeasurePlant(_) => "plant measurement",
            Job::MeasureLoop(_) => "closed-loop measurement",
            Job::Tune(_) => "auto-tune",
            Job::Creep(_) => "creep identification",
            Job::Learn(_) => "learning",
            Job::Airborne(_) => "airborne run",
            Job::Report(_) => "report",
            Job::Fit(_) => "fit",
            Job::CompareClasses { .. } => "class comparison",
            Job::ImportSweep { .. } => "import",
            Job::ExportRecording(_) => "export",
            Job::CheckLink(_) => "link check",
            Job::UseStage { .. } => "stage change",
            Job::AnalyseGeometry(_) => "geometry analysis",
            Job::LoadBoardLoop(_) => "board load",
        }
    }
}

/// What the GUI asks of the worker.
#[derive(Debug, Clone)]
pub enum Command {
    /// Start a job under the caller's id.
    Begin {
        /// Its id (from [`super::Worker::new_job_id`]).
        id: JobId,
        /// The job.
        job: Job,
    },
    /// Cancel one job (it ends with [`Outcome::Stopped`]); unknown or finished ids are
    /// ignored.
    Cancel(JobId),
    /// Stop whatever drives the stage (a run or a stage job) and ramp it to 0 V.
    Stop,
    /// Pause the running trajectory (the loop keeps holding the present reference).
    Pause,
    /// Resume a paused trajectory.
    Resume,
    /// Change the PID gains of X and Y, live and without a bump.
    SetGains([PidGains; 2]),
    /// Choose the controller.
    SetMode(Mode),
    /// Replace the feedforward models.
    LoadModels([BoucWenParams; 2]),
    /// Put in (or take out) a richer hysteresis class per axis for the feedforward to
    /// invert (the session's `model.class_models()`).
    LoadClassModels(Box<[Option<crate::hysteresis::class::ClassModel>; 2]>),
    /// Replace the feedback of both axes live: the structure, gains, notches and damping
    /// loops of this control section (its rates, limits and thresholds are ignored).
    SetFeedback(Box<ControlConfig>),
    /// Choose the pacing.
    SetPacing(Pacing),
    /// Clear a trip and return the stage to rest at 0 V.
    Reset,
    /// For fault-injection tests: panic inside the worker.
    #[cfg(test)]
    InjectPanic,
    /// Stop the thread (after ramping the stage to 0 V).
    Shutdown,
}

/// How far a job has got.
#[derive(Debug, Clone)]
pub enum Progress {
    /// A stage job played `done_s` of its `total_s` (stage seconds).
    Stage {
        /// Played so far, s.
        done_s: f64,
        /// The whole job, s.
        total_s: f64,
    },
    /// A plant measurement moved on a frequency point.
    Plant(SweepProgress),
    /// One generation of a fit.
    Fit(Box<FitProgress>),
    /// The auto-tuner's share done (0–1).
    Tune(f64),
    /// A creep hold moved on.
    Creep(crate::jobs::creep::CreepProgress),
    /// A report started a part.
    Report(crate::report::ReportProgress),
    /// A learning trial finished: its number (0 without correction) and figures.
    Learn {
        /// The trial.
        trial: usize,
        /// Trials planned (the first plus one per update).
        of: usize,
        /// Its figures.
        iteration: crate::control::learning::Iteration,
    },
}

/// What [`Job::Learn`] learns on.
#[derive(Debug, Clone)]
pub struct LearnSetup {
    /// The simulated stage each trial copies (its seed moved on per trial).
    pub stage: crate::stage::sim::SimStageConfig,
    /// The job.
    pub spec: crate::jobs::learn::LearnSpec,
}

/// What [`Job::Creep`] holds on.
#[derive(Debug, Clone)]
pub struct CreepSetup {
    /// The simulated stage each hold copies.
    pub stage: crate::stage::sim::SimStageConfig,
    /// The job.
    pub spec: crate::jobs::creep::CreepSpec,
}

/// What [`Job::Report`] makes, on what, and where it goes.
#[derive(Debug, Clone)]
pub struct ReportSetup {
    /// The simulated stage the parts run on (a fresh copy).
    pub stage: crate::stage::sim::SimStageConfig,
    /// The parts and the session.
    pub spec: crate::report::ReportSpec,
    /// The folder written.
    pub dir: PathBuf,
}

/// What [`Job::Airborne`] runs on.
#[derive(Debug, Clone)]
pub struct AirborneSetup {
    /// The simulated stage the run copies.
    pub stage: crate::stage::sim::SimStageConfig,
    /// The job.
    pub spec: crate::jobs::airborne::AirborneSpec,
}

/// A written report.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportDone {
    /// What was written.
    pub written: crate::report::Written,
    /// The parts skipped, and why.
    pub skipped: Vec<String>,
}

/// What a job that completed produced.
#[derive(Debug, Clone)]
pub enum Output {
    /// A run finished its trajectory.
    Run {
        /// Its figures (after the ramp-in).
        metrics: TrackingMetrics,
        /// Step-response figures per axis, for a step trajectory.
        step: Option<[StepMetrics; 2]>,
        /// The run's ticks after the ramp-in, thinned to at most
        /// [`super::TRACE_POINTS`] evenly spaced ones.
        trace: Arc<Vec<Sample>>,
        /// What the gate predicted before the run and what the run changed on its own.
        notes: Vec<String>,
    },
    /// A sweep recorded from the stage.
    Recorded(Box<Sweep>),
    /// A compensated sweep (displacement against the equivalent linear voltage).
    Compensated(Box<Sweep>),
    /// An open-loop step test's reading.
    StepIdentified {
        /// Which axis.
        axis: Axis,
        /// What it found.
        id: StepIdentification,
    },
    /// A measured plant.
    Plant(Box<PlantModel>),
    /// A closed-loop measurement, beside its prediction.
    Loop(Box<crate::jobs::closed_loop::ClosedLoopOutput>),
    /// A creep identification.
    Creep(Box<crate::jobs::creep::CreepOutput>),
    /// An auto-tuner's result.
    Tuned(Box<Tuned>),
    /// A learned table.
    Learned(Box<crate::control::learning::LearnedTable>),
    /// An airborne run's report.
    Airborne(Box<crate::control::airborne::AirborneReport>),
    /// A report written: where, its size, its plots, the parts skipped and why.
    Report(Box<ReportDone>),
    /// A fit's result.
    Fitted(Box<crate::identify::classes::ClassFit>),
    /// Every hysteresis class on one record, in [`crate::hysteresis::class::HysteresisClass::ALL`]'s order.
    Classes(Vec<ClassSummary>),
    /// An imported sweep file.
    Imported {
        /// The file.
        path: PathBuf,
        /// Its SHA-256, lower-case hex.
        sha256: String,
        /// The data.
        sweep: Box<Sweep>,
    },
    /// The recording was written.
    Exported {
        /// Where.
        path: PathBuf,
        /// Rows.
        rows: usize,
    },
    /// A link check's figures (the board is kept for [`StageChoice::CheckedBoard`]).
    Link(Box<LinkReport>),
    /// A loop is running on the PyRPL board at this address (every register read back).
    BoardLoaded {
        /// The board.
        address: String,
        /// Registers written and read back.
        registers: usize,
    },
    /// The stage in use now.
    StageInUse {
        /// Its name ("simulated", a board's identity).
        name: String,
        /// Whether it is the simulated stage.
        simulated: bool,
        /// The loop's rate on it, Hz.
        control_rate_hz: f64,
    },
    /// A geometry analysis.
    Geometry {
        /// What was analysed.
        geometry: Box<Geometry>,
        /// The result.
        analysis: Box<Analysis>,
        /// How long it took, ms.
        compute_ms: f64,
    },
}

/// How a job ended.
#[derive(Debug, Clone)]
pub enum Outcome {
    /// It did what it was asked.
    Done(Output),
    /// Stop or Cancel ended it; the stage is at 0 V.
    Stopped {
        /// Stage seconds it played before stopping (0 for jobs off the stage).
        played_s: f64,
    },
    /// The loop tripped to the safe state.
    Tripped {
        /// Why.
        reason: TripReason,
        /// Loop time of the trip, s.
        at_s: f64,
    },
    /// It could not start or failed; the stage is at 0 V unless the error says it is
    /// not ([`crate::jobs::JobError::NotSafe`]).
    Failed {
        /// Why, typed.
        error: crate::jobs::JobError,
        /// For an import: whether an explicit column mapping would help.
        needs_mapping: bool,
    },
}

impl Outcome {
    /// A failure of job `job` with a message.
    pub fn failed_in(job: &'static str, message: impl Into<String>) -> Self {
        Self::error(crate::jobs::JobError::failed(job, message))
    }

    /// A failure with its typed error.
    pub fn error(error: impl Into<crate::jobs::JobError>) -> Self {
        Outcome::Failed {
            error: error.into(),
            needs_mapping: false,
        }
    }

    /// The failure's message, if it failed.
    pub fn failure(&self) -> Option<String> {
        match self {
            Outcome::Failed { error, .. } => Some(error.to_string()),
            _ => None,
        }
    }
}

/// What the worker tells the GUI.
#[derive(Debug, Clone)]
pub enum Event {
    /// A job started.
    Started {
        /// Its id.
        id: JobId,
    },
    /// A job moved on.
    Progress {
        /// Its id.
        id: JobId,
        /// How far.
        progress: Progress,
    },
    /// A job ended: exactly one per job.
    Finished {
        /// Its id.
        id: JobId,
        /// How.
        outcome: Outcome,
    },
    /// A live change was refused (the gate predicted it unstable on the measured plant);
    /// the loop keeps what it had.
    Refused {
        /// What was asked ("gains", "feedback").
        what: &'static str,
        /// Why.
        error: crate::control::tuning::GateError,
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
    /// The feedback changed (the control section now in use).
    FeedbackApplied(Box<ControlConfig>),
    /// New models are in use.
    ModelsLoaded,
    /// Paused or resumed.
    Paused(bool),
    /// The trip is cleared.
    ResetDone,
    /// The stage did not confirm 0 V when the worker sent it there (outside a job, or
    /// after one): its actuators may still be driven.
    NotSafe {
        /// What the stage answered.
        error: crate::stage::StageError,
    },
    /// A panic was caught inside the worker; the stage went to 0 V.
    Panicked {
        /// The panic message.
        message: String,
    },
    /// The worker could not start on its stage (it has ended).
    StartFailed(String),
    /// The thread has ended.
    ShutDown,
}

/// One generation of a running fit, for live plots.
#[derive(Debug, Clone, PartialEq)]
pub struct FitProgress {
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

/// A batch of control ticks.
#[derive(Debug, Clone)]
pub struct TelemetryBatch {
    /// The run (None when idle).
    pub run: Option<JobId>,
    /// The ticks.
    pub samples: Vec<Sample>,
    /// Gains in effect at the end of the batch.
    pub gains: [PidGains; 2],
    /// How often waiting ticks were dropped so far: the GUI fell more than the
    /// recorder's length behind (until then every tick arrives, in larger batches).
    pub dropped_total: u64,
}

/// One class of a comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassSummary {
    /// The class.
    pub class: crate::hysteresis::class::HysteresisClass,
    /// RMSE on the record, µm.
    pub rmse_um: f64,
    /// Coefficients the model has.
    pub parameter_count: usize,
    /// Wall time of its fit, s.
    pub wall_s: f64,
    /// Its model for the session's feedforward (`None` for classic Bouc–Wen).
    pub model: Option<crate::hysteresis::class::ClassModel>,
}
