//! The jobs' bodies.
//!
//! - **Stage jobs** (records, step tests, plant sweeps) run on the worker thread, the
//!   stage's one owner, through `Watched`: a stage wrapper that plays each block in
//!   chunks of one GUI frame of stage time (1/60 s) — or the link's own segment where the
//!   link caps the block — and reads the command channel before every chunk. Stop,
//!   Cancel of this job and Shutdown end the job before the next chunk, so a job hears
//!   Stop within one frame's worth of stage time; any other command waits until the job
//!   is over.
//! - **Compute jobs** (fits, imports, link checks, geometry analyses) run on job threads
//!   that the worker spawns; each sends its own terminal event.

use std::ops::ControlFlow;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender};

use super::messages::{Command, Event, FitProgress, JobId, Outcome, Output, Progress};
use crate::stage::{Capabilities, Measurement, Stage, StageError};

/// Frames per second the chunking of stage jobs is sized for.
pub const FRAME_RATE_HZ: f64 = 60.0;

/// Fewest wall seconds between two progress events of a stage job.
const PROGRESS_EVERY: Duration = Duration::from_millis(50);

/// Where a job's events go.
#[derive(Clone)]
pub(super) struct Reporter {
    pub events: Sender<Event>,
    pub wake: Arc<dyn Fn() + Send + Sync>,
}

impl Reporter {
    /// Sends an event and wakes the GUI; false once nobody listens.
    pub fn emit(&self, e: Event) -> bool {
        let ok = self.events.send(e).is_ok();
        (self.wake)();
        ok
    }
}

/// What a stage job hears between chunks.
pub(super) struct Watch<'a> {
    id: JobId,
    commands: &'a Receiver<Command>,
    reporter: &'a Reporter,
    /// Commands read but not for this job: served after it.
    pub deferred: Vec<Command>,
    /// Whether Stop, Cancel or Shutdown ended the job.
    pub stopped: bool,
    /// Samples played so far.
    pub played: usize,
    total: usize,
    last_progress: Option<Instant>,
}

impl<'a> Watch<'a> {
    /// A watch for job `id`, expecting `total` samples (0: unknown, no stage progress).
    pub fn new(
        id: JobId,
        commands: &'a Receiver<Command>,
        reporter: &'a Reporter,
        total: usize,
    ) -> Self {
        Self {
            id,
            commands,
            reporter,
            deferred: Vec::new(),
            stopped: false,
            played: 0,
            total,
            last_progress: None,
        }
    }

    /// Reads what is queued: Break on Stop, Cancel of this job or Shutdown.
    fn poll(&mut self, fs: f64) -> ControlFlow<()> {
        while let Ok(c) = self.commands.try_recv() {
            match c {
                Command::Stop => self.stopped = true,
                Command::Cancel(id) if id == self.id => self.stopped = true,
                Command::Shutdown => {
                    self.stopped = true;
                    self.deferred.push(Command::Shutdown);
                }
                other => self.deferred.push(other),
            }
        }
        if self.stopped {
            return ControlFlow::Break(());
        }
        let due = self
            .last_progress
            .is_none_or(|t| t.elapsed() >= PROGRESS_EVERY);
        if self.total > 0 && due {
            self.last_progress = Some(Instant::now());
            self.reporter.emit(Event::Progress {
                id: self.id,
                progress: Progress::Stage {
                    done_s: self.played as f64 / fs,
                    total_s: self.total as f64 / fs,
                },
            });
        }
        ControlFlow::Continue(())
    }
}

/// Samples per chunk: one frame of stage time, or the link's own block where it caps
/// the block length (a networked board plays whole segments; cutting them smaller would
/// add round trips and seams).
pub fn chunk_len(caps: &Capabilities) -> usize {
    caps.max_block_len
        .unwrap_or_else(|| (caps.sample_rate_hz / FRAME_RATE_HZ).round() as usize)
        .max(1)
}

/// A stage that plays every block in chunks and stops between them when its [`Watch`]
/// says so (with [`StageError::Interrupted`], the stage at 0 V).
pub(super) struct Watched<'s, 'w> {
    stage: &'s mut dyn Stage,
    watch: &'s mut Watch<'w>,
    part: Measurement,
    /// Samples held since the watch was last read.
    held_since_poll: usize,
    /// The stage's chunk and sample rate, read once: `hold` runs every control period.
    chunk: usize,
    sample_rate_hz: f64,
}

impl<'s, 'w> Watched<'s, 'w> {
    /// Wraps `stage`.
    pub fn new(stage: &'s mut dyn Stage, watch: &'s mut Watch<'w>) -> Self {
        let caps = stage.capabilities();
        Self {
            chunk: chunk_len(&caps),
            sample_rate_hz: caps.sample_rate_hz,
            stage,
            watch,
            part: Measurement::default(),
            held_since_poll: 0,
        }
    }
}

impl Stage for Watched<'_, '_> {
    fn name(&self) -> String {
        self.stage.name()
    }

    fn capabilities(&self) -> Capabilities {
        self.stage.capabilities()
    }

    fn run_block(
        &mut self,
        x_v: &[f64],
        y_v: &[f64],
        out: &mut Measurement,
    ) -> Result<(), StageError> {
        crate::stage::check_lengths(x_v, y_v)?;
        let caps = self.stage.capabilities();
        let chunk = chunk_len(&caps);
        out.clear();
        for (xs, ys) in x_v.chunks(chunk).zip(y_v.chunks(chunk)) {
            if self.watch.poll(caps.sample_rate_hz).is_break() {
                // Stopped: a stage that cannot confirm 0 V says so instead.
                self.stage.go_safe()?;
                return Err(StageError::Interrupted);
            }
            self.stage.run_block(xs, ys, &mut self.part)?;
            out.extend_from(&self.part);
            self.watch.played += xs.len();
        }
        Ok(())
    }

    /// A control period goes to the stage as it is (a stage may hold without reading
    /// every sample, and the job must see the stage the command line sees); the watch
    /// is read once a chunk's worth of samples has been held.
    fn hold(&mut self, x_v: f64, y_v: f64, samples: usize) -> Result<[f64; 2], StageError> {
        if self.held_since_poll >= self.chunk {
            self.held_since_poll = 0;
            if self.watch.poll(self.sample_rate_hz).is_break() {
                self.stage.go_safe()?;
                return Err(StageError::Interrupted);
            }
        }
        let last = self.stage.hold(x_v, y_v, samples)?;
        self.held_since_poll += samples;
        self.watch.played += samples;
        Ok(last)
    }

    fn go_safe(&mut self) -> Result<(), StageError> {
        self.stage.go_safe()
    }

    fn applied_voltage_v(&self) -> [f64; 2] {
        self.stage.applied_voltage_v()
    }
}

/// An observer's answer for a job with cancel flag `cancel`: stop once it is set.
fn until(cancel: &AtomicBool) -> ControlFlow<()> {
    if cancel.load(Ordering::Relaxed) {
        ControlFlow::Break(())
    } else {
        ControlFlow::Continue(())
    }
}

/// Runs `body` on a job thread named `name`: one Started, then exactly one Finished
/// (a panic in `body` is a failure, not a lost job).
pub(super) fn spawn(
    reporter: &Reporter,
    id: JobId,
    name: &str,
    body: impl FnOnce(&Reporter) -> Outcome + Send + 'static,
) {
    let r = reporter.clone();
    let spawned = std::thread::Builder::new()
        .name(format!("piezo-{name}-{}", id.0))
        .spawn(move || {
            r.emit(Event::Started { id });
            let outcome = catch_unwind(AssertUnwindSafe(|| body(&r))).unwrap_or_else(|p| {
                Outcome::failed_in(
                    "job",
                    format!("job panic: {}", super::panic_message(p.as_ref())),
                )
            });
            r.emit(Event::Finished { id, outcome });
        });
    if let Err(e) = spawned {
        reporter.emit(Event::Finished {
            id,
            outcome: Outcome::failed_in("job", format!("could not start the {name} thread: {e}")),
        });
    }
}

/// The fit job ([`crate::jobs::fit`]): progress per generation (the best model and the
/// population on (α, β)), cancelled between generations.
pub(super) fn fit_job(
    id: JobId,
    spec: &crate::jobs::fit::FitSpec,
    cancel: &AtomicBool,
    reporter: &Reporter,
) -> Outcome {
    use crate::identify::Progress as Generation;
    let free = spec.settings.free;
    let mut spec = spec.clone();
    spec.with_population = true;
    let fitted = crate::jobs::fit::run(&spec, &mut |p: &Generation<'_>| {
        let population_alpha_beta = p
            .population
            .map(|pop| {
                (0..pop.len())
                    .map(|i| [pop.get(i)[1], pop.get(i)[2]])
                    .collect()
            })
            .unwrap_or_default();
        let progress = FitProgress {
            generation: p.generation,
            evaluations: p.evaluations,
            best_cost: p.best_cost,
            mean_cost: p.mean_cost,
            diversity: p.diversity,
            best: free.params(p.best),
            population_alpha_beta,
        };
        let sent = reporter.emit(Event::Progress {
            id,
            progress: Progress::Fit(Box::new(progress)),
        });
        if sent && !cancel.load(Ordering::Relaxed) {
            ControlFlow::Continue(())
        } else {
            ControlFlow::Break(())
        }
    });
    match fitted {
        Ok(f) => Outcome::Done(Output::Fitted(Box::new(f))),
        Err(crate::jobs::JobError::Stopped) => Outcome::Stopped { played_s: 0.0 },
        Err(e) => Outcome::error(e),
    }
}

/// The class comparison: every class fitted in turn, the cancel flag read between them.
pub(super) fn compare_classes_job(
    voltage_v: &[f64],
    displacement_um: &[f64],
    settings: &crate::identify::FitSettings,
    cancel: &AtomicBool,
) -> Outcome {
    let cancelled = || cancel.load(Ordering::Relaxed);
    match crate::identify::classes::compare_until(voltage_v, displacement_um, settings, &cancelled)
    {
        Ok(Some(fits)) => Outcome::Done(Output::Classes(
            fits.iter()
                .map(|f| super::messages::ClassSummary {
                    class: f.class(),
                    rmse_um: f.rmse_um(),
                    parameter_count: f.parameter_count(),
                    wall_s: f.wall_s(),
                    model: f.class_model(),
                })
                .collect(),
        )),
        Ok(None) => Outcome::Stopped { played_s: 0.0 },
        Err(e) => Outcome::failed_in("class comparison", e.to_string()),
    }
}

/// The auto-tune job ([`crate::jobs::tune`]): progress as the tuner moves on (at most
/// every 50 ms), cancelled at its next evaluation.
pub(super) fn tune_job(
    id: JobId,
    spec: &crate::jobs::tune::TuneSpec,
    cancel: &AtomicBool,
    reporter: &Reporter,
) -> Outcome {
    let mut last = Instant::now();
    let tuned = crate::jobs::tune::run(spec, &mut |&share: &f64| {
        if last.elapsed().as_secs_f64() >= 0.05 || share >= 1.0 {
            last = Instant::now();
            reporter.emit(Event::Progress {
                id,
                progress: Progress::Tune(share),
            });
        }
        until(cancel)
    });
    match tuned {
        Ok(t) => Outcome::Done(Output::Tuned(Box::new(t))),
        Err(crate::jobs::JobError::Stopped) => Outcome::Stopped { played_s: 0.0 },
        Err(e) => Outcome::error(e),
    }
}

/// The creep job ([`crate::jobs::creep`]): each hold on a fresh copy of the simulated
/// stage, progress every 0.1 s of stage time, cancelled between ticks.
pub(super) fn creep_job(
    id: JobId,
    setup: &super::CreepSetup,
    cancel: &AtomicBool,
    reporter: &Reporter,
) -> Outcome {
    use crate::jobs::JobError;
    let mut stage_for = |_hold: usize| -> Result<Box<dyn Stage>, JobError> {
        crate::stage::sim::SimStage::new(setup.stage.clone())
            .map(|s| Box::new(s) as Box<dyn Stage>)
            .map_err(|e| {
                JobError::failed("creep identification", format!("the simulated stage: {e}"))
            })
    };
    let found = crate::jobs::creep::run(
        &setup.spec,
        &mut stage_for,
        &mut |p: &crate::jobs::creep::CreepProgress| {
            reporter.emit(Event::Progress {
                id,
                progress: Progress::Creep(*p),
            });
            until(cancel)
        },
    );
    match found {
        Ok(out) => Outcome::Done(Output::Creep(Box::new(out))),
        Err(JobError::Stopped) => Outcome::Stopped { played_s: 0.0 },
        Err(e) => Outcome::error(e),
    }
}

/// The report job ([`crate::report`]): every part on one fresh copy of the simulated
/// stage, a progress event as each part starts, cancelled between parts; then the
/// folder written.
pub(super) fn report_job(
    id: JobId,
    setup: &super::ReportSetup,
    cancel: &AtomicBool,
    reporter: &Reporter,
) -> Outcome {
    use crate::jobs::JobError;
    let mut stage = match crate::stage::sim::SimStage::new(setup.stage.clone()) {
        Ok(s) => s,
        Err(e) => return Outcome::failed_in("report", format!("the simulated stage: {e}")),
    };
    let made = crate::report::run(
        &setup.spec,
        &mut stage,
        &mut |p: &crate::report::ReportProgress| {
            reporter.emit(Event::Progress {
                id,
                progress: Progress::Report(*p),
            });
            until(cancel)
        },
    );
    match made {
        Ok(report) => match crate::report::write(&report, &setup.dir) {
            Ok(written) => Outcome::Done(Output::Report(Box::new(super::ReportDone {
                written,
                skipped: report
                    .skipped
                    .iter()
                    .map(|(p, why)| format!("{}: {why}", crate::choice::Choice::name(*p)))
                    .collect(),
            }))),
            Err(e) => Outcome::failed_in("report", e.to_string()),
        },
        Err(JobError::Stopped) => Outcome::Stopped { played_s: 0.0 },
        Err(e) => Outcome::error(e),
    }
}

/// The learning job: trials on fresh copies of the simulated stage, one update between
/// each, a progress event per trial; cancelled between trials.
pub(super) fn learn_job(
    id: JobId,
    setup: &super::LearnSetup,
    cancel: &AtomicBool,
    reporter: &Reporter,
) -> Outcome {
    use crate::jobs::JobError;
    use crate::jobs::learn::{Trial, run_learning};
    let spec = &setup.spec;
    let mut stage_for = |trial: u64| {
        if cancel.load(Ordering::Relaxed) {
            return Err(JobError::Stopped);
        }
        let mut config = setup.stage.clone();
        config.seed = config.seed.wrapping_add(trial);
        crate::stage::sim::SimStage::new(config)
            .map_err(|e| JobError::failed("learning", format!("the simulated stage: {e}")))
    };
    let learned = run_learning(spec, &mut stage_for, &mut |t: &Trial| {
        reporter.emit(Event::Progress {
            id,
            progress: Progress::Learn {
                trial: t.trial,
                of: t.of,
                iteration: t.iteration,
            },
        });
        until(cancel)
    });
    let c = &spec.track.setup.control;
    match learned {
        Ok(out) => Outcome::Done(Output::Learned(Box::new(out.into_table(
            spec.track.trajectory.clone(),
            c.mode,
            c.control_rate_hz,
        )))),
        Err(JobError::Stopped) => Outcome::Stopped { played_s: 0.0 },
        Err(e) => Outcome::error(e),
    }
}

/// Imports a sweep file and hashes it.
pub(super) fn import_job(path: PathBuf, columns: Option<String>) -> Outcome {
    use crate::sweep::{ColumnMap, ImportOptions, SweepError, import};
    let failed = |message: String, needs_mapping: bool| Outcome::Failed {
        error: crate::jobs::JobError::failed("import", message),
        needs_mapping,
    };
    let columns = match columns.as_deref().map(ColumnMap::parse).transpose() {
        Ok(c) => c,
        Err(e) => return failed(format!("column mapping: {e}"), true),
    };
    match import(&path, &ImportOptions { columns }) {
        Ok(sweep) => match crate::session::SweepRef::of_file(&path) {
            Ok(r) => Outcome::Done(Output::Imported {
                path,
                sha256: r.sha256,
                sweep: Box::new(sweep),
            }),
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

/// Connects to a board, measures the link, and leaves the board in `slot`.
pub(super) fn link_job(
    config: crate::stage::redpitaya::RedPitayaConfig,
    slot: &Mutex<Option<Box<dyn Stage>>>,
) -> Outcome {
    match crate::stage::redpitaya::check_link(config) {
        Ok((report, board)) => {
            match slot.lock() {
                Ok(mut s) => *s = Some(Box::new(board)),
                Err(_) => return Outcome::failed_in("link check", "the board slot is poisoned"),
            }
            Outcome::Done(Output::Link(Box::new(report)))
        }
        Err(e) => Outcome::failed_in("link check", e.to_string()),
    }
}

/// Analyses a mechanism.
pub(super) fn geometry_job(geometry: crate::geometry::Geometry) -> Outcome {
    let t = Instant::now();
    match crate::geometry::analyse(&geometry) {
        Ok(a) => Outcome::Done(Output::Geometry {
            geometry: Box::new(geometry),
            analysis: Box::new(a),
            compute_ms: t.elapsed().as_secs_f64() * 1e3,
        }),
        Err(e) => Outcome::failed_in(
            "geometry analysis",
            format!("the FE model could not be solved: {e}"),
        ),
    }
}

/// What a cancellable compute job is: a new fit cancels the fit running, an auto-tune
/// stays.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum ComputeKind {
    /// `Job::Fit`.
    Fit,
    /// `Job::Tune`.
    Tune,
    /// `Job::Learn`.
    Learn,
    /// `Job::Airborne`.
    Airborne,
    /// `Job::Creep`.
    Creep,
    /// `Job::Report`.
    Report,
}

/// A running compute job's cancel flag.
#[derive(Debug)]
pub(super) struct CancelFlag {
    /// The job.
    pub id: JobId,
    /// Its kind.
    pub kind: ComputeKind,
    /// Set to cancel it.
    pub flag: Arc<AtomicBool>,
}

/// Marks the flags `hit` selects and drops them.
pub(super) fn cancel_where(flags: &mut Vec<CancelFlag>, hit: impl Fn(&CancelFlag) -> bool) {
    flags.retain(|f| {
        let hit = hit(f);
        if hit {
            f.flag.store(true, Ordering::Relaxed);
        }
        !hit
    });
}

/// Loads the spec's loop onto its PyRPL board ([`crate::jobs::board::run`], which
/// gates the spec's loop at the board's rate on its plant before any connection): the
/// loop then runs on the board (the link is closed after; a failure leaves the board
/// disarmed, as the error says).
pub(super) fn board_load_job(spec: &crate::jobs::board::BoardLoadSpec) -> Outcome {
    match crate::jobs::board::run(spec) {
        Ok(loaded) => Outcome::Done(Output::BoardLoaded {
            address: loaded.address,
            registers: loaded.registers,
        }),
        Err(e) => Outcome::error(e),
    }
}
