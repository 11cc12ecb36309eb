//! The worker thread: gains change live, telemetry never blocks the loop, trips and
//! panics become events, every run ends with one terminal event.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use piezo_workbench::control::{PidGains, Shape, Trajectory};
use piezo_workbench::session::Session;
use piezo_workbench::stage::SimStage;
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

/// Starts a trajectory run.
fn start(w: &Worker, trajectory: Trajectory, stroke_um: f64) -> JobId {
    w.begin(Job::Track {
        trajectory,
        stroke_um,
        corrections: None,
    })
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
    start(&w, hold(20.0, 30.0), 20.0);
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

#[test]
fn telemetry_keeps_flowing_while_nobody_reads_it_with_memory_bounded() {
    let capacity = 4;
    let w = worker(Pacing::AsFastAsPossible, capacity);
    start(&w, hold(10.0, 3.0), 10.0);
    // Nobody reads telemetry; the run still completes, batches are dropped and counted.
    let e = wait_for(&w, Duration::from_secs(20), |e| {
        matches!(e, Event::Finished { .. })
    });
    assert!(completed(&e), "{e:?}");
    assert!(w.telemetry().len() <= capacity);
    // 3.25 s at 1/60 s per batch: about 195 batches, all but `capacity` dropped.
    let dropped = w.dropped_batches();
    assert!(dropped >= 150, "dropped {dropped}");
    // The queue holds the oldest batches; once a reader drains it, new batches flow
    // again and carry the count of what was dropped meanwhile.
    let queued: Vec<_> = w.telemetry().try_iter().collect();
    assert_eq!(queued.len(), capacity);
    start(&w, hold(10.0, 0.1), 10.0);
    let next = w.telemetry().recv_timeout(Duration::from_secs(5)).unwrap();
    assert!(
        next.dropped_total >= dropped,
        "{} < {dropped}",
        next.dropped_total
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
    w.send(Command::SetGains([hot, hot]));
    start(&w, hold(20.0, 2.0), 20.0);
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
    let w = worker(Pacing::AsFastAsPossible, 16);
    w.begin(Job::RecordSweep(RecordSettings::default()));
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
        .begin(Job::Fit {
            voltage_v: rec.voltage_v.clone(),
            displacement_um: rec.displacement_um.clone(),
            settings: FitSettings::default(),
        })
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
    assert_eq!(generations, (0..=result.generations).collect::<Vec<_>>());
    // A long fit is cancelled part-way and ends with FitCancelled.
    let mut long = FitSettings::default();
    long.stop.max_generations = 100_000;
    long.stop.stall_generations = usize::MAX;
    let long_fit = w
        .begin(Job::Fit {
            voltage_v: rec.voltage_v,
            displacement_um: rec.displacement_um,
            settings: long,
        })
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
/// The worker's loop has been idling before the run, so its stage is not in the CLI's
/// exact state: the figures agree to 2 %, not to the digit (they do to four).
#[test]
fn a_dynamic_circle_through_the_worker_gets_the_figures_track_gets() {
    use piezo_workbench::control::trajectory::{Kind, standard};
    use piezo_workbench::control::{ClosedLoop, Mode, run_trajectory};
    let s = Session::paper_platform().unwrap();
    let models = [s.model.x.unwrap(), s.model.y.unwrap()];
    let travel = piezo_workbench::control::controller::common_travel_um(&models, 150.0).unwrap();
    let traj = standard(Kind::Circle, 40.0, Some(36.0), Some(3.0), travel).unwrap();
    // The PPF loop `tune --controller ppf` designs for the default stage, on both axes:
    // a damping structure, so the dynamic mode takes its internal model.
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
    for mode in [Mode::Dynamic, Mode::Composite] {
        // The command line's path.
        let mut control = s.control.clone();
        control.structure = piezo_workbench::control::Structure::Ppf;
        control.gains_x = ppf_gains;
        control.gains_y = ppf_gains;
        control.damping_x = Some(ppf);
        control.damping_y = Some(ppf);
        control.mode = mode;
        let stage = SimStage::new(s.stage.clone()).unwrap();
        let mut lp =
            ClosedLoop::measured(stage, control.clone(), models, s.plant.clone(), None).unwrap();
        let record = run_trajectory(&mut lp, &traj, 40.0);
        assert!(record.warnings.is_empty(), "{:?}", record.warnings);
        let cli = record.metrics;
        // The worker's, as the tracking panel drives it.
        let stage = Box::new(SimStage::new(s.stage.clone()).unwrap());
        let mut config = WorkerConfig::new(control, models);
        config.pacing = Pacing::AsFastAsPossible;
        config.plant = s.plant.clone();
        let w = Worker::spawn(stage, config, Box::new(|| {})).unwrap();
        let id = start(&w, traj.clone(), 40.0);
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
            panic!("{e:?}")
        };
        let (a, b) = (cli.radial_rms_um.unwrap(), metrics.radial_rms_um.unwrap());
        println!("{mode:?}: track {a:.4} µm radial rms, worker {b:.4} µm");
        assert!(
            (b / a - 1.0).abs() < 0.02,
            "{mode:?}: worker {b} vs track {a}"
        );
    }
}
