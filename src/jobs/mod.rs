//! The job layer: every job the workbench runs, once, for the CLI, the worker and the
//! GUI alike (issue 30).
//!
//! A job is a *spec* built from a [`crate::session::Session`] by one validating
//! constructor (a typed [`SetupError`] when the session lacks what the job needs) and one
//! `run(spec, stage, observer)` that returns the job's output or a typed [`JobError`].
//! Progress and cancellation go through one [`Observer`] shape: each long job hands its
//! observer what it has done and stops when the observer answers
//! [`ControlFlow::Break`]. The CLI only parses arguments into specs and prints outputs;
//! the worker only owns threads, chunking, pacing and cancellation; the GUI only builds
//! specs and draws.
//!
//! Depends on: control, stage, experiments, identify, session. Knows nothing of threads
//! or egui.

use std::ops::ControlFlow;

pub mod airborne;
pub mod board;
pub mod closed_loop;
pub mod creep;
mod error;
pub mod fit;
pub mod learn;
pub mod record;
pub mod spec;
pub mod step;
pub mod sweep;
pub mod track;
pub mod tune;

pub use error::{JobError, SetupError, safe_end};
pub use spec::loop_spec;
pub use track::{TrackRequest, TrackRun, TrackSpec};

/// What a long job shows its progress to, and how it is stopped: `observe` gets each
/// step (a tick, a frequency point, a trial) and answers whether to go on.
pub trait Observer<P: ?Sized> {
    /// One step done; [`ControlFlow::Break`] stops the job there.
    fn observe(&mut self, progress: &P) -> ControlFlow<()>;
}

impl<P: ?Sized, F: FnMut(&P) -> ControlFlow<()>> Observer<P> for F {
    fn observe(&mut self, progress: &P) -> ControlFlow<()> {
        self(progress)
    }
}

/// An observer that watches nothing and never stops the job.
pub fn unobserved<P: ?Sized>(_: &P) -> ControlFlow<()> {
    ControlFlow::Continue(())
}
