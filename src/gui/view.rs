//! The view state the panels share: the status line and errors, the sweep on screen,
//! the stage in use, the jobs in flight and the command queue.

use std::path::PathBuf;

use super::plot::ExportSink;
use super::state::{JobOwner, Jobs, RunOwner};

use crate::session::SweepRef;
use crate::stage::Axis;
use crate::sweep::Sweep;
use crate::worker::{Command, Job, JobId, JobIds};

/// The sweep on screen: shown by the hysteresis panel, fitted by the identification
/// panel.
#[derive(Debug)]
pub struct SweepView {
    /// The sweep and where it came from (`None` for a recording).
    pub data: Option<(Option<PathBuf>, Sweep)>,
    /// The axis shown and fitted.
    pub axis: Axis,
    /// Bumped whenever the data or the axis changes (plot caches key on it).
    pub version: u64,
}

impl Default for SweepView {
    fn default() -> Self {
        Self {
            data: None,
            axis: Axis::X,
            version: 0,
        }
    }
}

impl SweepView {
    /// Shows `sweep` (from `path`, or recorded when `None`).
    pub fn set(&mut self, path: Option<PathBuf>, sweep: Sweep) {
        self.axis = if sweep.x.is_some() { Axis::X } else { Axis::Y };
        self.data = Some((path, sweep));
        self.version += 1;
    }

    /// The voltage and displacement of the shown axis, if loaded.
    pub fn record_of_axis(&self) -> Option<(&[f64], &[f64])> {
        let (_, s) = self.data.as_ref()?;
        let a = s.axis(self.axis)?;
        Some((&a.voltage_v, &a.displacement_um))
    }

    /// Number of samples loaded.
    pub fn samples(&self) -> usize {
        self.data.as_ref().map_or(0, |(_, s)| s.len())
    }
}

/// Lines the view's log keeps.
pub const LOG_LINES: usize = 500;

/// What the panels share.
pub struct ViewState {
    /// A one-line status.
    pub status: String,
    /// The last error shown to the user (file problems, refused commands).
    pub error: Option<String>,
    /// Trip reasons seen this session.
    pub trips: Vec<String>,
    /// What the runs go to ("simulated (paper platform)" or a board's name).
    pub stage_label: String,
    /// Whether the runs go to the simulated stage.
    pub on_simulated: bool,
    /// The status line to show once a stage change arrives.
    pub stage_note: Option<String>,
    /// The jobs in flight and what each is for.
    pub jobs: Jobs,
    /// The sweep on screen.
    pub sweep: SweepView,
    /// Where the session was opened from or saved to.
    pub session_path: Option<PathBuf>,
    /// Where plot exports report back.
    pub export: ExportSink,
    /// What the worker said besides the status (the gate's predictions, the runs'
    /// warnings), newest last, at most [`LOG_LINES`].
    pub log: std::collections::VecDeque<String>,
    queued: Vec<Command>,
    ids: JobIds,
}

impl ViewState {
    /// A fresh view over a worker whose ids come from `ids`.
    pub fn new(ids: JobIds, stage_label: String, on_simulated: bool) -> Self {
        Self {
            status: "simulated stage ready".into(),
            error: None,
            trips: Vec::new(),
            stage_label,
            on_simulated,
            stage_note: None,
            jobs: Jobs::default(),
            sweep: SweepView::default(),
            session_path: None,
            export: ExportSink::default(),
            log: std::collections::VecDeque::new(),
            queued: Vec::new(),
            ids,
        }
    }

    /// Keeps a line in the log (the oldest goes past [`LOG_LINES`]).
    pub fn log(&mut self, line: String) {
        if self.log.len() == LOG_LINES {
            self.log.pop_front();
        }
        self.log.push_back(line);
    }

    /// Starts `job` for `owner` (queued for the end of the frame).
    pub fn begin(&mut self, owner: JobOwner, job: Job) -> JobId {
        let id = self.ids.next_id();
        self.jobs.insert(id, owner);
        self.queued.push(Command::Begin { id, job });
        id
    }

    /// Queues a command for the end of the frame.
    pub fn send(&mut self, command: Command) {
        self.queued.push(command);
    }

    /// The commands queued this frame, in order.
    pub fn take_queued(&mut self) -> Vec<Command> {
        std::mem::take(&mut self.queued)
    }

    /// Starts a run of the job layer's track spec (a new one replaces the one running;
    /// its events no longer matter). A spec the session could not make is shown as the
    /// error and nothing starts.
    pub fn start_run(
        &mut self,
        owner: RunOwner,
        spec: Result<crate::jobs::TrackSpec, crate::jobs::SetupError>,
    ) -> Option<JobId> {
        let spec = match spec {
            Ok(spec) => spec,
            Err(e) => {
                self.error = Some(e.to_string());
                return None;
            }
        };
        if let Some((old, ..)) = self.jobs.run() {
            self.jobs.remove(old);
        }
        let mode = spec.setup.control.mode;
        Some(self.begin(JobOwner::Run(owner, mode), Job::Track(Box::new(spec))))
    }

    /// Imports a sweep file; `restoring` is the session's reference when it reloads its
    /// own (the hash is compared when it arrives).
    pub fn import(&mut self, path: PathBuf, columns: Option<String>, restoring: Option<SweepRef>) {
        self.begin(
            JobOwner::Import {
                path: path.clone(),
                restoring,
                attach: true,
            },
            Job::ImportSweep { path, columns },
        );
    }

    /// Shows a sweep without making it the session's (the first screen's example).
    pub fn show_example(&mut self, path: PathBuf) {
        self.begin(
            JobOwner::Import {
                path: path.clone(),
                restoring: None,
                attach: false,
            },
            Job::ImportSweep {
                path,
                columns: None,
            },
        );
    }

    /// The file being imported, if any.
    pub fn importing(&self) -> Option<&PathBuf> {
        self.jobs.owners.values().find_map(|o| match o {
            JobOwner::Import { path, .. } => Some(path),
            _ => None,
        })
    }

    /// Whether a job that drives the stage is in flight (a run, record, step test or
    /// plant sweep, or a change of stage): the stage has one owner at a time.
    pub fn stage_busy(&self) -> bool {
        self.jobs.any(|o| {
            matches!(
                o,
                JobOwner::Run(..)
                    | JobOwner::Record
                    | JobOwner::Compensated
                    | JobOwner::StepTest(_)
                    | JobOwner::Plant
                    | JobOwner::UseStage
            )
        })
    }

    /// Whether a trajectory is running on the worker (a run job is in flight).
    pub fn running(&self) -> bool {
        self.jobs.run().is_some()
    }

    /// The worker moved the loop to another stage.
    pub(super) fn stage_in_use(&mut self, name: String, simulated: bool, rate_hz: f64) {
        self.on_simulated = simulated;
        if simulated {
            self.stage_label = "simulated (paper platform)".into();
            self.status = self
                .stage_note
                .take()
                .unwrap_or_else(|| "runs go to the simulated stage".into());
        } else {
            self.stage_label = name;
            self.status = format!(
                "runs now go to {} — host loop at {rate_hz:.0} Hz",
                self.stage_label
            );
        }
    }
}
