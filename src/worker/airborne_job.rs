//! The worker's airborne job: the preset's run (and the oracle's beside it) through
//! [`crate::jobs::airborne::run_both`], recorded for the tracking panel's view.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};

use super::jobs::Reporter;
use crate::worker::messages::{Event, JobId, Outcome, Output, Progress};

/// The airborne job: the preset on a fresh copy of the simulated stage, a progress
/// event every 0.1 s of stage time, cancelled between ticks.
pub(super) fn airborne_job(
    id: JobId,
    setup: &super::AirborneSetup,
    cancel: &AtomicBool,
    reporter: &Reporter,
) -> Outcome {
    use crate::control::airborne::{AirborneRecorder, AirborneTick};
    let spec = &setup.spec;
    let dt = 1.0 / spec.setup.control.control_rate_hz;
    let mut stage = match crate::stage::sim::SimStage::new(setup.stage.clone()) {
        Ok(st) => st,
        Err(e) => return Outcome::failed_in("airborne run", format!("the simulated stage: {e}")),
    };
    // The learned run, then the oracle's beside it (the progress counts both).
    let runs = if spec.predictor == crate::control::airborne::PredictorKind::Learned
        && spec.oracle_beside
    {
        2.0
    } else {
        1.0
    };
    let total_s = runs * spec.config.duration_s;
    let recorder = std::cell::RefCell::new(AirborneRecorder::default());
    let oracle = std::cell::RefCell::new(AirborneRecorder::default());
    let cancelled = std::cell::Cell::new(false);
    let progress_every = ((0.1 / dt).round() as usize).max(1);
    let ticks = std::cell::Cell::new(0usize);
    let watch = |into: &std::cell::RefCell<AirborneRecorder>, tick: &AirborneTick| {
        into.borrow_mut()
            .push(tick, crate::control::airborne::RAMP_IN_S);
        ticks.set(ticks.get() + 1);
        if ticks.get().is_multiple_of(progress_every) {
            if cancel.load(Ordering::Relaxed) {
                cancelled.set(true);
                return ControlFlow::Break(());
            }
            reporter.emit(Event::Progress {
                id,
                progress: Progress::Stage {
                    done_s: ticks.get() as f64 * dt,
                    total_s,
                },
            });
        }
        ControlFlow::Continue(())
    };
    let run = crate::jobs::airborne::run_both(
        spec,
        &mut stage,
        &mut |t: &AirborneTick| watch(&recorder, t),
        &mut |t: &AirborneTick| watch(&oracle, t),
    );
    let recorder = recorder.into_inner();
    let oracle = oracle.into_inner();
    match run {
        Err(crate::jobs::JobError::Stopped) => Outcome::Stopped {
            played_s: recorder.len() as f64 * dt,
        },
        Err(e) => Outcome::error(e),
        Ok(_) if cancelled.get() => Outcome::Stopped {
            played_s: recorder.len() as f64 * dt,
        },
        Ok(run) => Outcome::Done(Output::Airborne(Box::new(
            recorder.report(&run, dt).with_oracle(&oracle),
        ))),
    }
}
