//! The job layer's errors: what stops a job from being set up, and what ends one.

use crate::control::LoopError;
use crate::control::TrajectoryError;
use crate::control::tuning::GateError;
use crate::stage::StageError;

/// Why a job cannot be built from the session (nothing has touched a stage).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SetupError {
    /// An axis has no hysteresis model.
    #[error(
        "the session has no {axis} hysteresis model; fit one with `piezo-workbench fit SWEEP.csv --axis {axis_lower} --save-session FILE`"
    )]
    NoModel {
        /// The axis, upper case.
        axis: &'static str,
        /// The axis, lower case (the CLI's spelling).
        axis_lower: &'static str,
    },
    /// The job inverts or models the measured plant, and the session has none.
    #[error(
        "{what} inverts the measured plant, and the session has none: measure it with `piezo-workbench experiment sweep --save-session FILE` (or \"Measure plant\" in the PID-tuning panel)"
    )]
    NoPlant {
        /// What needs it ("the dynamic controller", "learning").
        what: String,
    },
    /// The trajectory is not one the stage can follow.
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    /// The gate refused the loop (predicted unstable, or nothing to predict from on a
    /// rig).
    #[error(transparent)]
    Gate(#[from] GateError),
    /// The loop cannot be built on this stage.
    #[error(transparent)]
    Loop(#[from] LoopError),
    /// The airborne preset's settings are out of range.
    #[error(transparent)]
    Airborne(#[from] crate::control::airborne::AirborneError),
    /// The record (or the search box) is not one a fit can start from.
    #[error(transparent)]
    Record(crate::identify::IdentifyError),
    /// The loop cannot be put on the board (its structure, its rounding, its wiring).
    #[error(transparent)]
    Board(#[from] crate::stage::pyrpl::loader::LoadError),
    /// A setting of the job is out of range (`field` = `value`: expected …).
    #[error("invalid setting `{field}` = {value}: expected {expected}")]
    Setting {
        /// The setting's name.
        field: &'static str,
        /// Its value.
        value: f64,
        /// What was expected.
        expected: &'static str,
    },
    /// The job asks what its controller or stage does not do.
    #[error("{0}")]
    Unsupported(String),
}

/// Why a job ended without its output.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    /// It could not be set up.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// The stage faulted (it has gone to 0 V).
    #[error(transparent)]
    Stage(#[from] StageError),
    /// The job (done or failed) could not return the stage to 0 V: the actuators may
    /// still be driven.
    #[error("the stage did not return to 0 V: {safe}{}", after.as_ref().map(|e| format!(" (after: {e})")).unwrap_or_default())]
    NotSafe {
        /// What going safe answered.
        safe: StageError,
        /// The job's own error, if it had failed too.
        after: Option<Box<JobError>>,
    },
    /// The observer (a cancel, a Stop) ended it before its end.
    #[error("stopped before its end")]
    Stopped,
    /// An experiment (a sweep, a record, a step test) could not finish.
    #[error(transparent)]
    Experiment(crate::experiments::ExperimentError),
    /// An identification (a fit) could not be set up or run.
    #[error(transparent)]
    Identify(#[from] crate::identify::IdentifyError),
    /// The auto-tuner found no design (or had nothing to tune).
    #[error(transparent)]
    Tune(crate::control::autotune::TuneError),
    /// The creep could not be fitted.
    #[error(transparent)]
    Creep(#[from] crate::control::creep::CreepError),
    /// The board refused or lost the loop (it disarms where it can, as the error says).
    #[error(transparent)]
    Board(#[from] crate::stage::pyrpl::client::BoardError),
    /// A job-specific failure (a fit, an import, a link), with the job's name.
    #[error("{message}")]
    Failed {
        /// The job ("fit", "import", …).
        job: &'static str,
        /// What went wrong.
        message: String,
    },
}

impl JobError {
    /// A failure of job `job` with its message.
    pub fn failed(job: &'static str, message: impl Into<String>) -> Self {
        JobError::Failed {
            job,
            message: message.into(),
        }
    }

    /// Whether the stage may still be driven (it did not confirm 0 V).
    pub fn is_unsafe(&self) -> bool {
        matches!(self, JobError::NotSafe { .. })
    }
}

impl From<crate::experiments::ExperimentError> for JobError {
    /// A stage fault stays a stage fault, a stop stays a stop: the rest is the
    /// experiment's own.
    fn from(e: crate::experiments::ExperimentError) -> Self {
        use crate::experiments::ExperimentError as E;
        match e {
            E::Stage(StageError::Interrupted) | E::Cancelled => JobError::Stopped,
            E::Stage(s) => JobError::Stage(s),
            other => JobError::Experiment(other),
        }
    }
}

impl From<crate::control::autotune::TuneError> for JobError {
    /// A cancelled tune is a stopped job.
    fn from(e: crate::control::autotune::TuneError) -> Self {
        use crate::control::autotune::TuneError as E;
        match e {
            E::Cancelled => JobError::Stopped,
            E::NoPlant => JobError::Setup(SetupError::NoPlant {
                what: "the auto-tuner".into(),
            }),
            other => JobError::Tune(other),
        }
    }
}

/// A job's result after the stage was sent to 0 V (`safe`, what that answered): a stage
/// that did not get there turns any result into [`JobError::NotSafe`], so no job reports
/// done without the actuators at rest.
pub fn safe_end<T>(
    result: Result<T, JobError>,
    safe: Result<(), StageError>,
) -> Result<T, JobError> {
    match (result, safe) {
        (r, Ok(())) => r,
        (Ok(_), Err(safe)) => Err(JobError::NotSafe { safe, after: None }),
        (Err(e), Err(safe)) => Err(JobError::NotSafe {
            safe,
            after: Some(Box::new(e)),
        }),
    }
}
