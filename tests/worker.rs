//! The worker thread: gains change live, telemetry never blocks the loop, trips and
//! panics become events, every run ends with one terminal event.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use piezo_workbench::control::{PidGains, Shape, Trajectory};
use piezo_workbench::jobs::TrackSpec;
use piezo_workbench::session::Session;
use piezo_workbench::stage::{Axis, SimStage};
use piezo_workbench::worker::{
    Command, Event, Job, JobId, Outcome, Output, Pacing, Progress, Worker, WorkerConfig,
};

fn worker(pacing: Pacing, telemetry_capacity: usize) -> Worker {
    let s = Session::paper_platform().unwrap();
    let stage = Box::new(SimStage::new(s.stage.clone()).unwrap());
    let mut config = WorkerConfig::new(s.control.clone(), [s.model.x.unwrap(), s.model.y.unwrap()]);
    config.pacing = pacing;
    config.telemetry_capacity = telemetry_capacity;
    Worker::spawn(stage, config, Box::new(|| {})).unwrap()
}

/// Starts a trajectory run: the job layer's spec on the paper platform's session.
fn start(w: &Worker, trajectory: Trajectory, stroke_um: f64) -> JobId {
    start_with(
        w,
        &Session::paper_platform().unwrap(),
        trajectory,
        stroke_um,
    )
}

/// Starts a trajectory run with `session`'s loop.
fn start_with(w: &Worker, session: &Session, trajectory: Trajectory, stroke_um: f64) -> JobId {
    let spec = TrackSpec::new(session, trajectory, stroke_um, session.control.mode).unwrap();
    w.begin(Job::Track(Box::new(spec)))
        .expect("the worker is up")
}

/// Whether `e` ends job `id`'s run with its figures.
fn completed(e: &Event) -> bool {
    matches!(
        e,
        Event::Finished {
            outcome: Outcome::Done(Output::Run { .. }),
            ..
        }
    )
}

fn failed(e: &Event) -> bool {
    matches!(
        e,
        Event::Finished {
            outcome: Outcome::Failed { .. },
            ..
        }
    )
}

fn hold(level_um: f64, seconds: f64) -> Trajectory {
    Trajectory::new(
        Shape::Step {
            from_um: level_um,
            to_um: level_um,
            at_s: 0.0,
        },
        seconds,
    )
}

fn wait_for(w: &Worker, timeout: Duration, mut pred: impl FnMut(&Event) -> bool) -> Event {
    let deadline = Instant::now() + timeout;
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

/// RMS of tick-to-tick changes: the loop's fast response to sensor noise, which scales
/// with the proportional gain, free of the slow drift a plain standard deviation sees.
fn jitter(v: &[f64]) -> f64 {
    let d: Vec<f64> = v.windows(2).map(|w| w[1] - w[0]).collect();
    (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt()
}

#[test]
fn a_gain_change_takes_effect_within_one_telemetry_batch() {
    let w = worker(Pacing::RealTime, 64);
    // Without a measured plant the gate has nothing to predict from and lets the stiff
    // gains through (with it, they are predicted unstable and refused: see below).
    let mut unmeasured = Session::paper_platform().unwrap();
    unmeasured.plant = None;
    start_with(&w, &unmeasured, hold(20.0, 30.0), 20.0);
    wait_for(&w, Duration::from_secs(5), |e| {
        matches!(e, Event::Started { .. })
    });
    // Let it settle for a few batches, reading telemetry.
    let mut before = Vec::new();
    for _ in 0..20 {
        let b = w.telemetry().recv_timeout(Duration::from_secs(5)).unwrap();
        before = b.samples.iter().map(|s| s.voltage_v[0]).collect();
    }
    let stiff = PidGains {
        kp_v_per_um: 0.5,
        ..PidGains::default()
    };
    w.send(Command::SetGains([stiff, stiff]));
    let applied_at = match wait_for(&w, Duration::from_secs(5), |e| {
        matches!(e, Event::GainsApplied { .. })
    }) {
        Event::GainsApplied { at_s, gains } => {
            assert_eq!(gains[0], stiff);
            at_s
        }
        _ => unreachable!(),
    };
    // The first batch that ends after the change carries the new gains, and its
    // voltage already shows them: 25× the proportional gain on 4 nm of sensor noise.
    let after = loop {
        let b = w.telemetry().recv_timeout(Duration::from_secs(5)).unwrap();
        if b.samples.last().unwrap().t_s > applied_at + 1e-9 {
            assert_eq!(
                b.gains[0], stiff,
                "the batch after the change runs the new gains"
            );
            break b
                .samples
                .iter()
                .filter(|s| s.t_s > applied_at)
                .map(|s| s.voltage_v[0])
                .collect::<Vec<_>>();
        }
    };
    assert!(after.len() > 10, "{} samples after the change", after.len());
    let (sb, sa) = (jitter(&before), jitter(&after));
    println!("voltage jitter before {sb:.6} V, after {sa:.6} V");
    assert!(sa > 5.0 * sb, "before {sb}, after {sa}");
    w.shutdown();
}

/// Nobody reads telemetry for a while (a long frame, a run as fast as possible): the
/// loop never waits for the GUI, and when the GUI reads again it gets every tick — the
/// waiting ones merged into fewer batches — with nothing dropped. Only past the
/// recorder's length of waiting ticks do the oldest go (counted), so memory stays
/// bounded.
#[test]
fn telemetry_keeps_every_tick_while_nobody_reads_it_with_memory_bounded() {
    let capacity = 4;
    let w = worker(Pacing::AsFastAsPossible, capacity);
    start(&w, hold(10.0, 3.0), 10.0);
    let e = wait_for(&w, Duration::from_secs(20), |e| {
        matches!(e, Event::Finished { .. })
    });
    assert!(completed(&e), "{e:?}");
    assert!(w.telemetry().len() <= capacity);
    assert_eq!(
        w.dropped_batches(),
        0,
        "nothing dropped within the recorder's length"
    );
    // 3.25 s of ticks at 10 kHz, every one of them, in order.
    let mut ticks = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(5);
    while ticks.len() < 32_500 && Instant::now() < deadline {
        if let Ok(b) = w.telemetry().recv_timeout(Duration::from_millis(200)) {
            ticks.extend(b.samples.iter().map(|s| s.t_s));
        }
    }
    assert_eq!(ticks.len(), 32_500);
    assert!(
        ticks.windows(2).all(|p| p[1] > p[0]),
        "in order, none twice"
    );
    // 15 s unread: more than the 10 s recorder; the oldest waiting ticks go, counted.
    start(&w, hold(10.0, 15.0), 10.0);
    wait_for(&w, Duration::from_secs(60), |e| {
        matches!(e, Event::Finished { .. })
    });
    assert!(w.dropped_batches() > 0);
    let mut held = 0;
    while let Ok(b) = w.telemetry().recv_timeout(Duration::from_millis(500)) {
        held += b.samples.len();
    }
    // The recorder's 10 s, and the few batches that went before the channel filled.
    assert!(
        (100_000..=100_000 + capacity * 200).contains(&held),
        "{held} ticks held"
    );
    w.shutdown();
}

#[test]
fn an_unstable_gain_set_trips_and_reports_why() {
    let w = worker(Pacing::AsFastAsPossible, 1024);
    let hot = PidGains {
        kp_v_per_um: 2.0,
        ki_v_per_um_s: 2000.0,
        ..PidGains::default()
    };
    // The session has no plant to predict from, so the gate lets the gains through
    // (with a warning) and the detector catches them.
    let mut hot_session = Session::paper_platform().unwrap();
    hot_session.plant = None;
    hot_session.control.gains_x = hot;
    hot_session.control.gains_y = hot;
    start_with(&w, &hot_session, hold(20.0, 2.0), 20.0);
    let e = wait_for(&w, Duration::from_secs(10), |e| {
        matches!(e, Event::Finished { .. })
    });
    let Event::Finished {
        outcome: Outcome::Tripped { reason, at_s },
        ..
    } = e
    else {
        panic!("{e:?}")
    };
    println!("tripped at {at_s:.3} s: {reason}");
    assert!(at_s < 0.25 + 0.05, "trip at {at_s} s (ramp-in 0.25 s)");
    // Every voltage the worker reported stayed within 0–150 V.
    for b in w.telemetry().try_iter() {
        assert!(
            b.samples
                .iter()
                .all(|s| s.voltage_v.iter().all(|v| (0.0..=150.0).contains(v)))
        );
    }
    // A new run is refused until the trip is reset; after a reset it runs.
    start(&w, hold(5.0, 0.1), 5.0);
    let e = wait_for(&w, Duration::from_secs(5), |e| {
        matches!(e, Event::Finished { .. } | Event::Started { .. })
    });
    assert!(failed(&e), "{e:?}");
    w.send(Command::SetGains([PidGains::default(); 2]));
    w.send(Command::Reset);
    wait_for(&w, Duration::from_secs(5), |e| {
        matches!(e, Event::ResetDone)
    });
    start(&w, hold(5.0, 0.1), 5.0);
    let e = wait_for(&w, Duration::from_secs(10), |e| {
        matches!(e, Event::Finished { .. })
    });
    assert!(completed(&e), "{e:?}");
    w.shutdown();
}

#[test]
fn a_circle_run_completes_with_its_radial_error_and_exports_the_recording() {
    let w = worker(Pacing::AsFastAsPossible, 1024);
    let traj = Trajectory::new(
        Shape::Circle {
            diameter_um: 40.0,
            center_um: [27.0, 27.0],
            freq_hz: 1.0,
        },
        2.0,
    );
    start(&w, traj, 40.0);
    let e = wait_for(&w, Duration::from_secs(20), |e| {
        matches!(e, Event::Finished { .. })
    });
    let Event::Finished {
        outcome: Outcome::Done(Output::Run { metrics, .. }),
        ..
    } = e
    else {
        panic!("{e:?}")
    };
    let radial = metrics.radial_max_um.unwrap();
    assert!(radial > 0.0 && radial < 1.0, "{metrics:?}");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rec.csv");
    w.begin(Job::ExportRecording(path.clone()));
    let e = wait_for(&w, Duration::from_secs(5), |e| {
        matches!(e, Event::Finished { .. })
    });
    let Event::Finished {
        outcome: Outcome::Done(Output::Exported { rows, .. }),
        ..
    } = e
    else {
        panic!("{e:?}")
    };
    // 2.25 s of 10 kHz ticks fit in the 10 s recorder.
    assert_eq!(rows, 22_500);
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.starts_with("# piezo-workbench recording"));
    assert_eq!(text.lines().count(), 22_500 + 2);
    w.shutdown();
}

#[test]
fn dropping_the_gui_side_stops_the_worker_cleanly() {
    let w = worker(Pacing::AsFastAsPossible, 4);
    start(&w, hold(5.0, 1000.0), 5.0);
    let t = Instant::now();
    drop(w);
    assert!(t.elapsed() < Duration::from_secs(5));
}

#[test]
fn a_fit_on_the_worker_streams_progress_and_cancels_with_a_terminal_event() {
    use piezo_workbench::experiments::record::RecordSettings;
    use piezo_workbench::identify::FitSettings;
    use piezo_workbench::identify::classes::{ClassFit, HysteresisClass};
    use piezo_workbench::jobs::fit::FitSpec;
    use piezo_workbench::jobs::record::RecordSpec;
    let w = worker(Pacing::AsFastAsPossible, 16);
    w.begin(Job::Record(Box::new(RecordSpec {
        settings: RecordSettings::default(),
        compensate: None,
    })));
    let e = wait_for(&w, Duration::from_secs(10), |e| {
        matches!(e, Event::Finished { .. })
    });
    let Event::Finished {
        outcome: Outcome::Done(Output::Recorded(sweep)),
        ..
    } = e
    else {
        panic!("{e:?}")
    };
    let rec = sweep.x.clone().unwrap();
    assert_eq!(rec.voltage_v.len(), 20_000);
    // A complete fit streams one progress event per generation and completes.
    let fit = w
        .begin(Job::Fit(Box::new(
            FitSpec::new(
                rec.voltage_v.clone(),
                rec.displacement_um.clone(),
                HysteresisClass::BoucWen,
                FitSettings::default(),
            )
            .unwrap(),
        )))
        .unwrap();
    let mut generations = Vec::new();
    let done = wait_for(&w, Duration::from_secs(30), |e| {
        if let Event::Progress {
            id,
            progress: Progress::Fit(p),
        } = e
        {
            assert_eq!(*id, fit);
            generations.push(p.generation);
            assert_eq!(p.population_alpha_beta.len(), 48);
        }
        matches!(e, Event::Finished { id, .. } if *id == fit)
    });
    let Event::Finished {
        outcome: Outcome::Done(Output::Fitted(result)),
        ..
    } = done
    else {
        panic!("{done:?}")
    };
    let ClassFit::BoucWen(result) = *result else {
        panic!("a Bouc–Wen spec fitted another class")
    };
    assert_eq!(generations, (0..=result.generations).collect::<Vec<_>>());
    // A long fit is cancelled part-way and ends with FitCancelled.
    let mut long = FitSettings::default();
    long.stop.max_generations = 100_000;
    long.stop.stall_generations = usize::MAX;
    let long_fit = w
        .begin(Job::Fit(Box::new(
            FitSpec::new(
                rec.voltage_v,
                rec.displacement_um,
                HysteresisClass::BoucWen,
                long,
            )
            .unwrap(),
        )))
        .unwrap();
    wait_for(
        &w,
        Duration::from_secs(10),
        |e| matches!(e, Event::Progress { id, progress: Progress::Fit(p) } if *id == long_fit && p.generation >= 3),
    );
    w.send(Command::Cancel(long_fit));
    let e = wait_for(
        &w,
        Duration::from_secs(10),
        |e| matches!(e, Event::Finished { id, .. } if *id == long_fit),
    );
    assert!(
        matches!(
            e,
            Event::Finished {
                outcome: Outcome::Stopped { .. },
                ..
            }
        ),
        "{e:?}"
    );
    w.shutdown();
}

/// A run through the worker, as the GUI starts it, drives the same stepper as `track`
/// (issue 30): under the dynamic controller that includes the internal model at the
/// reference's harmonics, which the worker's own copy of the loop used to leave out (a
/// 36 Hz circle: 0.86 µm radial in the tracking panel against 0.23 µm from `track`).
/// The PPF loop `tune --controller ppf` designs for the default stage, on both axes
/// (a damping structure, so the dynamic mode takes its internal model), in the paper
/// platform's session with its measured plant.
fn ppf_session() -> Session {
    let mut s = Session::paper_platform().unwrap();
    let ppf_gains = piezo_workbench::control::PidGains {
        kp_v_per_um: 0.63,
        ki_v_per_um_s: 1268.0,
        kd_v_s_per_um: 0.0,
        tf_s: 2e-4,
        setpoint_weight: 0.41,
    };
    let ppf = piezo_workbench::control::Damping::Ppf {
        freq_hz: 528.0,
        damping_ratio: 0.55,
        gain_v_per_um: 2.04,
    };
    s.control.structure = piezo_workbench::control::Structure::Ppf;
    s.control.gains_x = ppf_gains;
    s.control.gains_y = ppf_gains;
    s.control.damping_x = Some(ppf);
    s.control.damping_y = Some(ppf);
    s
}

/// One path (issue 30): the same track spec run by the job layer as `track` runs it and
/// through the worker as the tracking panel drives it (a fresh worker on a fresh stage,
/// a batch at a time) gives the same figures to every digit, for every controller. The
/// 36 Hz dynamic circle is the case (CLI 0.229 µm against the panel's 0.860 µm
/// before).
#[test]
fn the_cli_and_the_worker_run_one_track_spec_to_the_same_digit_for_every_controller() {
    use piezo_workbench::control::Mode;
    use piezo_workbench::control::trajectory::Kind;
    use piezo_workbench::jobs::TrackRequest;
    let s = ppf_session();
    for mode in Mode::ALL {
        let request = TrackRequest {
            kind: Kind::Circle,
            amplitude_um: 40.0,
            freq_hz: Some(36.0),
            cycles: Some(3.0),
            mode,
            axes: piezo_workbench::control::trajectory::Axes::Both,
            hold_s: None,
        };
        let spec = TrackSpec::from_request(&s, &request).unwrap();
        // The command line's path.
        let mut stage = SimStage::new(s.stage.clone()).unwrap();
        let cli = piezo_workbench::jobs::track::run(
            &spec,
            &mut stage,
            &mut piezo_workbench::jobs::unobserved,
        )
        .unwrap()
        .record
        .metrics;
        // The worker's.
        let stage = Box::new(SimStage::new(s.stage.clone()).unwrap());
        let mut config = WorkerConfig::new(
            Session::paper_platform().unwrap().control,
            [s.model.x.unwrap(), s.model.y.unwrap()],
        );
        config.pacing = Pacing::AsFastAsPossible;
        let w = Worker::spawn(stage, config, Box::new(|| {})).unwrap();
        let id = w.begin(Job::Track(Box::new(spec))).unwrap();
        let e = wait_for(
            &w,
            Duration::from_secs(60),
            |e| matches!(e, Event::Finished { id: i, .. } if *i == id),
        );
        let Event::Finished {
            outcome: Outcome::Done(Output::Run { metrics, .. }),
            ..
        } = e
        else {
            panic!("{mode:?}: {e:?}")
        };
        println!(
            "{:>10}: radial rms CLI {:.6} µm, worker {:.6} µm",
            mode.name(),
            cli.radial_rms_um.unwrap(),
            metrics.radial_rms_um.unwrap()
        );
        assert_eq!(metrics, cli, "{mode:?}");
        w.shutdown();
    }
}

/// The gate lives in the worker: gains the measured plant predicts unstable never reach
/// the stage, whichever path asks — a run's spec, a live gain or feedback change, a
/// stage change, and the hand-over of a loop to a PyRPL board (refused before any
/// connection is tried).
#[test]
fn the_worker_refuses_predicted_unstable_gains_on_every_path() {
    use piezo_workbench::control::tuning::GateError;
    use piezo_workbench::jobs::{JobError, SetupError};
    use piezo_workbench::worker::{LoopSetup, StageChoice};
    let s = Session::paper_platform().unwrap();
    assert!(
        s.plant.is_some(),
        "the paper platform's session has its measured plant"
    );
    let hot = PidGains {
        kp_v_per_um: 2.0,
        ki_v_per_um_s: 2000.0,
        ..PidGains::default()
    };
    let mut hot_session = s.clone();
    hot_session.control.gains_x = hot;
    hot_session.control.gains_y = hot;
    let refused_by_gate = |e: &Event| {
        matches!(
            e,
            Event::Finished {
                outcome: Outcome::Failed {
                    error: JobError::Setup(SetupError::Gate(GateError::Unstable { .. })),
                    ..
                },
                ..
            }
        )
    };
    let w = worker(Pacing::AsFastAsPossible, 1024);
    // 1. A run's spec.
    let id = start_with(&w, &hot_session, hold(20.0, 0.5), 20.0);
    let e = wait_for(
        &w,
        Duration::from_secs(10),
        |e| matches!(e, Event::Finished { id: i, .. } if *i == id),
    );
    assert!(refused_by_gate(&e), "run: {e:?}");
    // 2. Live gains, then 3. live feedback, during a stable run.
    let id = start_with(&w, &s, hold(20.0, 30.0), 20.0);
    wait_for(&w, Duration::from_secs(10), |e| {
        matches!(e, Event::Started { .. })
    });
    w.send(Command::SetGains([hot, hot]));
    let e = wait_for(&w, Duration::from_secs(10), |e| {
        matches!(e, Event::Refused { .. } | Event::GainsApplied { .. })
    });
    assert!(
        matches!(e, Event::Refused { what: "gains", .. }),
        "gains: {e:?}"
    );
    w.send(Command::SetFeedback(Box::new(hot_session.control.clone())));
    let e = wait_for(&w, Duration::from_secs(10), |e| {
        matches!(e, Event::Refused { .. } | Event::FeedbackApplied(_))
    });
    assert!(
        matches!(
            e,
            Event::Refused {
                what: "feedback",
                ..
            }
        ),
        "feedback: {e:?}"
    );
    w.send(Command::Stop);
    wait_for(
        &w,
        Duration::from_secs(10),
        |e| matches!(e, Event::Finished { id: i, .. } if *i == id),
    );
    // 4. A stage change.
    let id = w
        .begin(Job::UseStage {
            stage: StageChoice::Simulated(Box::new(s.stage.clone())),
            setup: Box::new(LoopSetup {
                control: hot_session.control.clone(),
                models: [s.model.x.unwrap(), s.model.y.unwrap()],
                plant: s.plant.clone(),
                link_slew_v_per_s: s.hardware.slew_v_per_s,
            }),
        })
        .unwrap();
    let e = wait_for(
        &w,
        Duration::from_secs(10),
        |e| matches!(e, Event::Finished { id: i, .. } if *i == id),
    );
    assert!(refused_by_gate(&e), "stage change: {e:?}");
    // 5. The board hand-over: nobody listens at the address, so anything but the gate's
    // refusal would be a link error. The hot loop with a hundred times its integral gain:
    // unstable at any rate by Routh's test on the measured mode (2ζω(1 + G₀k_p) < G₀k_i).
    use piezo_workbench::stage::pyrpl::iir::IirFormat;
    let hw = &s.hardware;
    let mut board_hot = hot_session.control.clone();
    board_hot.gains_x.ki_v_per_um_s *= 100.0;
    let plan = piezo_workbench::board::plan::plan(
        &board_hot,
        piezo_workbench::stage::Axis::X,
        hw,
        1000,
        &IirFormat::PYRPL,
        [hw.amplifier_min_v, hw.amplifier_max_v],
    )
    .unwrap();
    // The job layer refuses to build the spec from that session, before any connection.
    let mut board_session = s.clone();
    board_session.control = board_hot.clone();
    let built = piezo_workbench::jobs::board::BoardLoadSpec::new(
        &board_session,
        "127.0.0.1:9",
        piezo_workbench::stage::Axis::X,
        1000,
    );
    assert!(
        matches!(built, Err(SetupError::Gate(GateError::Unstable { .. }))),
        "board spec: {built:?}"
    );
    // A spec put together by hand (or changed after it was built) is gated again by the
    // worker, at the board's rate on the spec's plant.
    let mut at_board = board_hot.clone();
    at_board.control_rate_hz = piezo_workbench::stage::pyrpl::iir::CLOCK_HZ / f64::from(plan.loops);
    let id = w
        .begin(Job::LoadBoardLoop(Box::new(
            piezo_workbench::jobs::board::BoardLoadSpec {
                address: "127.0.0.1:9".into(),
                wiring: hw.clone(),
                plan,
                control: at_board,
                plant: s.plant.clone().unwrap(),
            },
        )))
        .unwrap();
    let e = wait_for(
        &w,
        Duration::from_secs(10),
        |e| matches!(e, Event::Finished { id: i, .. } if *i == id),
    );
    assert!(refused_by_gate(&e), "board hand-over: {e:?}");
    w.shutdown();
}

/// The closed-loop measurement and the creep identification are the job layer's specs on
/// every path: the worker (the stage job played in frames through its watched stage; the
/// creep's holds on fresh copies of the twin) gives the figures the command line's path
/// gives, to every digit.
#[test]
fn the_worker_runs_the_closed_loop_and_creep_specs_as_the_cli_does() {
    use piezo_workbench::jobs::closed_loop::{ClosedLoopSpec, LoopController};
    use piezo_workbench::jobs::creep::CreepSpec;
    use piezo_workbench::worker::CreepSetup;
    // The shipped session: under PPF the composite controller's 422 Hz point drives the
    // mode past what the detector allows, and the measurement fails on its trip.
    let s = Session::paper_platform().unwrap();
    let spawn = || {
        let stage = Box::new(SimStage::new(s.stage.clone()).unwrap());
        let mut config =
            WorkerConfig::new(s.control.clone(), [s.model.x.unwrap(), s.model.y.unwrap()]);
        config.pacing = Pacing::AsFastAsPossible;
        Worker::spawn(stage, config, Box::new(|| {})).unwrap()
    };
    let finished = |w: &Worker, id| {
        let e = wait_for(
            w,
            Duration::from_secs(60),
            |e| matches!(e, Event::Finished { id: i, .. } if *i == id),
        );
        match e {
            Event::Finished {
                outcome: Outcome::Done(output),
                ..
            } => output,
            other => panic!("{other:?}"),
        }
    };
    // The closed loop, under the feedback alone and under the composite controller.
    for controller in [LoopController::Feedback, LoopController::Composite] {
        let spec = ClosedLoopSpec::new(&s, controller, Axis::X).unwrap();
        let mut stage = SimStage::new(s.stage.clone()).unwrap();
        let cli = piezo_workbench::jobs::closed_loop::run(&spec, &mut stage).unwrap();
        let w = spawn();
        let id = w.begin(Job::MeasureLoop(Box::new(spec))).unwrap();
        let Output::Loop(worker) = finished(&w, id) else {
            panic!("not a loop measurement")
        };
        println!(
            "{controller:?}: bandwidth CLI {:.6} Hz, worker {:.6} Hz; GM {:.4} / {:.4} dB",
            cli.measured.bandwidth_hz,
            worker.measured.bandwidth_hz,
            cli.measured.gain_margin_db,
            worker.measured.gain_margin_db
        );
        assert!(cli.measured.bandwidth_hz > 1.0, "{:?}", cli.measured);
        // Compared through Debug, which prints every f64 to the digit that round-trips
        // and makes NaN (a figure that has no value) equal to NaN.
        assert_eq!(format!("{worker:?}"), format!("{cli:?}"), "{controller:?}");
        w.shutdown();
    }
    // The creep, with 2 s holds.
    let spec = CreepSpec::new(&s, 40.0, 2.0).unwrap();
    let cli = piezo_workbench::jobs::creep::run(
        &spec,
        &mut |_| Ok(Box::new(SimStage::new(s.stage.clone()).unwrap())),
        &mut piezo_workbench::jobs::unobserved,
    )
    .unwrap();
    let w = spawn();
    let id = w
        .begin(Job::Creep(Box::new(CreepSetup {
            stage: s.stage.clone(),
            spec,
        })))
        .unwrap();
    let Output::Creep(worker) = finished(&w, id) else {
        panic!("not a creep identification")
    };
    println!(
        "creep: drift X {:.4} % → compensated {:.4} % (CLI), {:.4} % (worker)",
        cli.drift_pct[0], cli.compensated_drift_pct[0], worker.compensated_drift_pct[0]
    );
    assert!(
        cli.compensated_drift_pct[0] < 0.5 * cli.drift_pct[0],
        "{cli:?}"
    );
    // The models' provenance carries the time they were made; the figures do not.
    let mut worker = *worker;
    worker.models.source = cli.models.source.clone();
    assert_eq!(format!("{worker:?}"), format!("{cli:?}"));
    w.shutdown();
}

/// The report job on the worker (the GUI's "Report…") writes what `report` writes: the
/// same parts, the same figures and data, to the digit.
#[test]
fn the_worker_writes_the_report_the_cli_writes() {
    use piezo_workbench::report::{Part, ReportSpec};
    use piezo_workbench::worker::ReportSetup;
    let s = Session::paper_platform().unwrap();
    let mut spec = ReportSpec::all(s.clone(), None);
    spec.parts = vec![Part::Plant, Part::Tune, Part::ClosedLoop];
    let cli_dir = tempfile::tempdir().unwrap();
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let report =
        piezo_workbench::report::run(&spec, &mut stage, &mut piezo_workbench::jobs::unobserved)
            .unwrap();
    piezo_workbench::report::write(&report, cli_dir.path()).unwrap();

    let stage = Box::new(SimStage::new(s.stage.clone()).unwrap());
    let mut config = WorkerConfig::new(s.control.clone(), [s.model.x.unwrap(), s.model.y.unwrap()]);
    config.pacing = Pacing::AsFastAsPossible;
    let w = Worker::spawn(stage, config, Box::new(|| {})).unwrap();
    let worker_dir = tempfile::tempdir().unwrap();
    let id = w
        .begin(Job::Report(Box::new(ReportSetup {
            stage: s.stage.clone(),
            spec,
            dir: worker_dir.path().to_path_buf(),
        })))
        .unwrap();
    let mut parts_seen = Vec::new();
    let e = wait_for(&w, Duration::from_secs(60), |e| {
        if let Event::Progress {
            progress: Progress::Report(p),
            ..
        } = e
        {
            parts_seen.push(p.part);
        }
        matches!(e, Event::Finished { id: i, .. } if *i == id)
    });
    let Event::Finished {
        outcome: Outcome::Done(Output::Report(done)),
        ..
    } = e
    else {
        panic!("{e:?}")
    };
    assert_eq!(parts_seen, [Part::Plant, Part::Tune, Part::ClosedLoop]);
    assert_eq!(
        done.written.plots,
        ["plant", "tune_loop", "closed_loop", "step"]
    );
    let json = |dir: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
    };
    // Everything but when it was made.
    assert_eq!(
        json(cli_dir.path())["parts"],
        json(worker_dir.path())["parts"]
    );
    for name in &done.written.plots {
        let read = |dir: &std::path::Path| {
            std::fs::read_to_string(dir.join(format!("{name}.csv"))).unwrap()
        };
        assert_eq!(read(cli_dir.path()), read(worker_dir.path()), "{name}.csv");
    }
    w.shutdown();
}
