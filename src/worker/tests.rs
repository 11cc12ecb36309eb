//! Unit tests that need the test-only fault injection or the jobs' internals.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use super::jobs::{FRAME_RATE_HZ, Reporter, Watch, Watched, chunk_len};
use super::*;
use crate::control::{Mode, Shape, Trajectory};
use crate::session::Session;
use crate::stage::{Measurement, SimStage, Stage, StageError};

fn worker() -> Worker {
    let s = Session::paper_platform().unwrap();
    let stage = Box::new(SimStage::new(s.stage.clone()).unwrap());
    let mut config = WorkerConfig::new(s.control.clone(), [s.model.x.unwrap(), s.model.y.unwrap()]);
    config.pacing = Pacing::AsFastAsPossible;
    Worker::spawn(stage, config, Box::new(|| {})).unwrap()
}

fn wait_for(w: &Worker, mut pred: impl FnMut(&Event) -> bool) -> Event {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let e = w
            .events()
            .recv_timeout(left)
            .expect("event before the timeout");
        if pred(&e) {
            return e;
        }
    }
}

#[test]
fn a_panic_inside_the_worker_is_an_event_not_a_crash() {
    let w = worker();
    let hold = Trajectory::new(
        Shape::Step {
            from_um: 5.0,
            to_um: 5.0,
            at_s: 0.0,
        },
        100.0,
    );
    let id = w
        .begin(Job::Track(Box::new(
            crate::jobs::TrackSpec::new(
                &Session::paper_platform().unwrap(),
                hold,
                5.0,
                Mode::Composite,
            )
            .unwrap(),
        )))
        .unwrap();
    wait_for(&w, |e| matches!(e, Event::Started { .. }));
    w.send(Command::InjectPanic);
    let failed = wait_for(&w, |e| {
        matches!(e, Event::Finished { .. } | Event::Panicked { .. })
    });
    assert!(
        matches!(&failed, Event::Finished { id: i, outcome: Outcome::Failed { .. } } if *i == id),
        "the run ends with its terminal event first: {failed:?}"
    );
    let e = wait_for(&w, |e| matches!(e, Event::Panicked { .. }));
    let Event::Panicked { message } = e else {
        unreachable!()
    };
    assert!(message.contains("fault injection"), "{message}");
    // The thread still serves commands.
    w.send(Command::SetMode(Mode::Feedforward));
    wait_for(&w, |e| matches!(e, Event::ModeChanged(Mode::Feedforward)));
    w.shutdown();
}

/// The bound behind "Stop is heard within one frame": a stage job plays its blocks in
/// chunks of one frame of stage time and reads the commands before each, so a Stop
/// queued while chunk k plays ends the job before chunk k + 1.
#[test]
fn a_watched_stage_stops_before_the_next_frame_of_stage_time() {
    let s = Session::paper_platform().unwrap();
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let caps = stage.capabilities();
    let chunk = chunk_len(&caps);
    assert_eq!(
        chunk,
        (caps.sample_rate_hz / FRAME_RATE_HZ).round() as usize
    );
    let (cmd_tx, cmd_rx) = crossbeam_channel::unbounded();
    let (ev_tx, ev_rx) = crossbeam_channel::unbounded();
    let reporter = Reporter {
        events: ev_tx,
        wake: std::sync::Arc::new(|| {}),
    };
    // A queued gain change is deferred, not lost; then Stop arrives after chunk 3.
    cmd_tx.send(Command::SetMode(Mode::Feedback)).unwrap();
    let id = JobId(7);
    let n = 20 * chunk;
    let mut watch = Watch::new(id, &cmd_rx, &reporter, n);
    let x = vec![30.0; n];
    let y = vec![0.0; n];
    let mut out = Measurement::default();
    let mut stops = Some(cmd_tx.clone());
    let result = {
        let mut watched = Watched::new(&mut stage, &mut watch);
        // Play three chunks, then queue Stop and play the rest.
        let first = 3 * chunk;
        watched
            .run_block(&x[..first], &y[..first], &mut out)
            .unwrap();
        assert_eq!(out.len(), first);
        if let Some(tx) = stops.take() {
            tx.send(Command::Stop).unwrap();
        }
        watched.run_block(&x[first..], &y[first..], &mut out)
    };
    assert_eq!(result, Err(StageError::Interrupted));
    assert_eq!(watch.played, 3 * chunk, "no chunk played after the Stop");
    assert!(watch.stopped);
    assert!(matches!(
        watch.deferred.as_slice(),
        [Command::SetMode(Mode::Feedback)]
    ));
    assert_eq!(
        stage.applied_voltage_v(),
        [0.0, 0.0],
        "the stage went to 0 V"
    );
    // Progress went out with the job's id.
    let progress: Vec<Event> = ev_rx.try_iter().collect();
    assert!(
        progress
            .iter()
            .all(|e| matches!(e, Event::Progress { id: i, .. } if *i == id)),
        "{progress:?}"
    );
    assert!(!progress.is_empty());
}
