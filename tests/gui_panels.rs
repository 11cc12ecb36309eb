//! Headless UI tests of the geometry, PID-tuning and tracking panels, by label through
//! the AccessKit tree (egui_kittest), against the real worker on the simulated stage.

#![cfg(feature = "gui")]
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use egui_kittest::Harness;
use egui_kittest::kittest::{NodeT, Queryable};
use piezo_workbench::gui::{PanelKind, WorkbenchApp};

mod fixtures;
mod support;
use support::step_until;

/// Held by the test that loads every core (the auto-tune) and by the test whose loop
/// runs against a real-time board (the emulator paces its samples to the wall clock):
/// the test harness runs a binary's tests side by side, and a host loop starved of CPU
/// by the tuner falls behind its board and trips, as it did in CI.
static CPU_HEAVY: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn cpu_heavy() -> std::sync::MutexGuard<'static, ()> {
    CPU_HEAVY.lock().unwrap_or_else(|e| e.into_inner())
}

fn harness(panel: PanelKind) -> Harness<'static, WorkbenchApp> {
    let mut app = WorkbenchApp::new(eframe::egui::Context::default()).unwrap();
    app.panel = panel;
    let mut h = Harness::builder()
        .with_size([1500.0, 1000.0])
        .build_ui_state(|ui, app: &mut WorkbenchApp| app.show(ui), app);
    h.step();
    h
}

fn label_text(h: &Harness<'static, WorkbenchApp>, contains: &str) -> String {
    let node = h.get_by_label_contains(contains);
    let n = node.accesskit_node();
    n.label().or_else(|| n.value()).unwrap_or_default()
}

#[test]
fn dragging_a_geometry_value_changes_the_fe_result_shown() {
    let mut h = harness(PanelKind::Geometry);
    let before = label_text(&h, "FE amplification X =");
    assert!(before.contains("3.1"), "{before}");
    h.get_by_label("leaf hinge thickness (t)")
        .set_value_accesskit(0.8);
    h.step();
    h.step();
    assert_eq!(h.state().session.geometry.hinge_t_mm, 0.8);
    // On a loaded machine the recompute can overrun a frame and move to a job thread
    // (see `a_slow_recompute_moves_to_a_job_thread_and_still_arrives`): give it frames.
    let start = std::time::Instant::now();
    let mut after = label_text(&h, "FE amplification X =");
    while after == before && start.elapsed() < Duration::from_secs(20) {
        h.step();
        std::thread::sleep(Duration::from_millis(10));
        after = label_text(&h, "FE amplification X =");
    }
    assert_ne!(before, after, "the FE result did not follow the drag");
    // Thinner hinges amplify more (the lever arm wins over the hinges' own stretch).
    let amp = |s: &str| {
        s.split('=')
            .nth(1)
            .unwrap()
            .split(',')
            .next()
            .unwrap()
            .trim()
            .parse::<f64>()
            .unwrap()
    };
    assert!(amp(&after) > amp(&before), "{before} → {after}");
    // The targets show pass/fail.
    assert!(
        h.query_all_by_label("pass").count() >= 4,
        "the targets show pass/fail"
    );
}

#[test]
fn apply_to_stage_restarts_the_worker_on_the_new_stage() {
    let mut h = harness(PanelKind::Geometry);
    let stroke = h.state().session.stage.x.pzt.stroke_um;
    h.get_by_label("leaf hinge length (l)")
        .set_value_accesskit(4.0);
    h.step();
    h.get_by_label("Apply to stage").click_accesskit();
    h.step();
    let s = h.state();
    assert_ne!(s.session.stage.x.pzt.stroke_um, stroke);
    assert!(
        s.view.status.contains("stage updated from the geometry"),
        "{}",
        s.view.status
    );
    assert!(s.view.error.is_none(), "{:?}", s.view.error);
}

#[test]
fn a_step_test_reports_its_metrics() {
    let mut h = harness(PanelKind::Tuning);
    // The hard step under the session's composite controller.
    h.state_mut().tuning.step_kind = piezo_workbench::gui::tuning_panel::StepKind::Hard;
    h.get_by_label("Step test").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(20), |a| a
            .tuning
            .step_metrics
            .is_some()
            || a.tuning.trip.is_some()),
        "no step result"
    );
    h.step();
    let m = h
        .state()
        .tuning
        .step_metrics
        .clone()
        .expect("metrics, not a trip");
    for axis in &m {
        assert!(
            axis.rise_time_s > 0.0 && axis.rise_time_s < 0.05,
            "{axis:?}"
        );
        assert!(axis.steady_state_error_um.abs() < 0.1, "{axis:?}");
    }
    for row in [
        "rise time",
        "overshoot",
        "settling (2 %)",
        "steady-state error",
    ] {
        assert!(h.query_by_label(row).is_some(), "{row} not shown");
    }
}

#[test]
fn changing_kp_reaches_the_worker_and_changes_the_response() {
    let mut h = harness(PanelKind::Tuning);
    let run_step = |h: &mut Harness<'static, WorkbenchApp>| {
        h.state_mut().tuning.step_metrics = None;
        h.get_by_label("Step test").click_accesskit();
        assert!(
            step_until(h, Duration::from_secs(20), |a| a
                .tuning
                .step_metrics
                .is_some()),
            "no step result"
        );
        h.state().tuning.step_metrics.clone().unwrap()[0].clone()
    };
    let slow = run_step(&mut h);
    h.get_by_label("Kp").set_value_accesskit(0.06);
    assert!(
        step_until(&mut h, Duration::from_secs(5), |a| (a.tuning.worker_gains
            [0]
        .kp_v_per_um
            - 0.06)
            .abs()
            < 1e-12),
        "the worker never reported Kp = 0.06"
    );
    assert_eq!(
        h.state().session.control.gains_y.kp_v_per_um,
        0.06,
        "same gains on both axes"
    );
    let fast = run_step(&mut h);
    assert!(
        (fast.rise_time_s - slow.rise_time_s).abs() > 1e-4
            || (fast.overshoot_pct - slow.overshoot_pct).abs() > 0.5,
        "the response did not change: {slow:?} vs {fast:?}"
    );
}

#[test]
fn gains_the_measured_plant_predicts_unstable_are_refused_and_the_session_keeps_its_own() {
    let mut h = harness(PanelKind::Tuning);
    let stable = [
        h.state().session.control.gains_x,
        h.state().session.control.gains_y,
    ];
    assert!(h.state().session.plant.is_some());
    h.get_by_label("Kp").set_value_accesskit(2.0);
    assert!(
        step_until(&mut h, Duration::from_secs(5), |a| a
            .view
            .error
            .as_deref()
            .is_some_and(|e| e.contains("predicted unstable"))),
        "the refusal is shown: {:?}",
        h.state().view.error
    );
    let s = h.state();
    assert_eq!(
        [s.session.control.gains_x, s.session.control.gains_y],
        stable,
        "the session goes back to the gains the worker runs"
    );
    assert_eq!(s.tuning.worker_gains, stable);
}

/// A plant model that no longer fits the stage (measured before the stage changed: here
/// its modes twenty times better damped than they are) lets gains through that the real
/// stage cannot take, and the detector trips the loop.
#[test]
fn an_unstable_gain_set_trips_with_its_reason_and_the_last_stable_gains_come_back() {
    let mut h = harness(PanelKind::Tuning);
    let stable = [
        h.state().session.control.gains_x,
        h.state().session.control.gains_y,
    ];
    // A step test on the stale model puts the worker's loop in its state.
    if let Some(p) = h.state_mut().session.plant.as_mut() {
        for m in p.x.modes.iter_mut().chain(p.y.modes.iter_mut()) {
            m.damping_ratio = (20.0 * m.damping_ratio).min(0.9);
        }
    }
    h.get_by_label("Step test").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(20), |a| a
            .tuning
            .step_metrics
            .is_some()),
        "the first step test did not finish: {:?} / {}",
        h.state().view.error,
        h.state().view.status
    );
    h.get_by_label("Kp").set_value_accesskit(2.0);
    h.step();
    h.get_by_label("Step test").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(20), |a| a.tuning.trip.is_some()),
        "no trip"
    );
    h.step();
    let banner = label_text(&h, "Tripped:");
    assert!(
        banner.len() > "Tripped: ".len(),
        "the trip shows its reason: {banner}"
    );
    assert_eq!(h.state().tuning.last_stable, stable);
    h.get_by_label("Back to last stable gains")
        .click_accesskit();
    h.step();
    let s = h.state();
    assert_eq!(
        [s.session.control.gains_x, s.session.control.gains_y],
        stable
    );
    assert!(s.tuning.trip.is_none());
    assert!(
        step_until(&mut h, Duration::from_secs(5), |a| a.tuning.worker_gains
            == stable),
        "the worker did not get the stable gains back"
    );
    // And the loop runs again.
    h.get_by_label("Step test").click_accesskit();
    step_until(&mut h, Duration::from_secs(20), |a| {
        a.tuning.step_metrics.is_some() || a.tuning.trip.is_some() || a.view.error.is_some()
    });
    let s = h.state();
    assert!(
        s.tuning.step_metrics.is_some(),
        "no run after restore: trip {:?}, error {:?}, status {:?}, running {}",
        s.tuning.trip,
        s.view.error,
        s.view.status,
        s.view.running()
    );
}

#[test]
fn a_circle_run_produces_telemetry_and_a_radial_error() {
    let mut h = harness(PanelKind::Tracking);
    h.get_by_label("Run").click_accesskit();
    assert!(step_until(&mut h, Duration::from_secs(30), |a| a
        .tracking
        .last
        .is_some()
        || a.tuning.trip.is_some()));
    h.step();
    let s = h.state();
    let last = s.tracking.last.as_ref().expect("a finished run");
    assert!(s.telemetry.len() > 1000, "telemetry: {}", s.telemetry.len());
    assert!(last.trace.len() > 100);
    let radial = last
        .metrics
        .radial_max_um
        .expect("a circle has a radial error");
    assert!(
        radial > 0.0 && radial < 2.0,
        "composite circle radial error {radial} µm"
    );
    assert!(h.query_by_label("radial max [µm]").is_some());
    assert!(
        h.query_by_label(&format!("{radial:.3}")).is_some(),
        "the radial error is shown"
    );
}

#[test]
fn the_ab_run_fills_a_result_row_for_every_controller() {
    let mut h = harness(PanelKind::Tracking);
    h.state_mut().tracking.cycles = 1.0;
    h.step();
    h.get_by_label("Run A/B").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(60), |a| !a
            .tracking
            .ab_running()
            && !a.tracking.ab.is_empty()),
        "A/B did not finish"
    );
    h.step();
    let s = h.state();
    let modes: Vec<&str> = s.tracking.ab.iter().map(|r| r.mode.name()).collect();
    assert_eq!(
        modes,
        [
            "open",
            "ff",
            "feedback",
            "composite",
            "dynamic-ff",
            "dynamic"
        ]
    );
    let radial: Vec<f64> = s
        .tracking
        .ab
        .iter()
        .map(|r| r.metrics.radial_max_um.unwrap())
        .collect();
    // Composite tracks the circle better than open loop, and dynamic feedforward
    // better than the static one.
    assert!(radial[3] < radial[0], "{radial:?}");
    assert!(radial[4] < radial[1], "{radial:?}");
    for r in &radial {
        assert!(
            h.query_by_label(&format!("{r:.3}")).is_some(),
            "row for {r} not shown"
        );
    }
}

#[test]
fn learning_from_the_tracking_panel_lowers_the_error_and_stores_the_table() {
    let _heavy = cpu_heavy();
    let mut h = harness(PanelKind::Tracking);
    {
        let s = h.state_mut();
        s.tracking.kind = piezo_workbench::control::trajectory::Kind::Sine;
        s.tracking.amplitude_um = 10.0;
        s.tracking.freq_hz = 180.0;
        s.tracking.cycles = 36.0;
        s.tracking.mode = piezo_workbench::control::Mode::Dynamic;
        s.tracking.learn_iterations = 3;
    }
    h.step();
    h.get_by_label("Learn").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(120), |a| a
            .tracking
            .learned
            .is_some()),
        "learning did not finish: {:?}",
        h.state().tracking.failure
    );
    h.step();
    let s = h.state();
    let table = s.tracking.learned.as_ref().unwrap();
    let rms: Vec<f64> = table.iterations.iter().map(|i| i.e_rms_um).collect();
    assert_eq!(rms.len(), 4, "{rms:?}");
    // Three updates cut a 180 Hz sine's error at least five-fold.
    assert!(rms[3] < 0.2 * rms[0], "{rms:?}");
    assert_eq!(s.session.learned.as_ref(), Some(table));
    assert!(s.tracking.learning.is_none());
    assert!(h.query_by_label("Learning (ILC)").is_some());
    // Learn once, replay: "Run" on the same settings applies the table on the worker's
    // own stage, and the error stays down where the learning left it.
    let learned = rms[3];
    h.get_by_label("Run").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(60), |a| a
            .tracking
            .last
            .is_some()
            && !a.view.running()),
        "the replay did not finish"
    );
    let s = h.state();
    assert!(s.tracking.replaying);
    let m = &s.tracking.last.as_ref().unwrap().metrics;
    let replayed = m.rms_err_x_um.max(m.rms_err_y_um);
    assert!(
        replayed < 2.0 * learned && replayed < 0.3 * rms[0],
        "replayed {replayed} µm, learned {learned} µm, first {} µm",
        rms[0]
    );
}

#[test]
fn the_airborne_preset_runs_from_the_tracking_panel_and_shows_residual_bound_and_spectrum() {
    let _heavy = cpu_heavy();
    let mut h = harness(PanelKind::Tracking);
    {
        let s = h.state_mut();
        s.tracking.kind = piezo_workbench::control::trajectory::Kind::Airborne;
        s.tracking.mode = piezo_workbench::control::Mode::Composite;
    }
    h.step();
    // Every knob is there, by label, and the preset says it is synthetic.
    for knob in ["Seed", "Duration", "Rotor", "Gyro latency", "Pixel pitch"] {
        assert!(h.query_by_label(knob).is_some(), "{knob}");
    }
    assert!(h.query_by_label_contains("SYNTHETIC").is_some());
    h.state_mut().tracking.air.duration_s = 1.0;
    h.step();
    h.get_by_label("Run").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(120), |a| a
            .tracking
            .airborne
            .is_some()),
        "the airborne run did not finish: {:?}",
        h.state().tracking.failure
    );
    h.step();
    let s = h.state();
    assert!(s.tracking.airborne_job.is_none());
    let r = s.tracking.airborne.as_ref().unwrap();
    let f = &r.figures;
    // A real stage leaves more than the perfect one in the same loop, and the share of
    // time above 0.1 px is a share.
    assert!(
        f.residual_rms_um > f.bound_rms_um && f.bound_rms_um > 0.0,
        "{f:?}"
    );
    assert!((0.0..=100.0).contains(&f.above_tenth_px_pct), "{f:?}");
    // A second of residual at 10 kHz, thinned to the trace's limit, and its spectrum up
    // to Nyquist with the bound beside it.
    assert!(
        r.trace.len() > 1000 && r.trace.len() <= 4000,
        "{}",
        r.trace.len()
    );
    let top = r.spectrum.last().unwrap().freq_hz;
    assert!(top > 4000.0 && top <= 5000.0, "{top}");
    let total: f64 = r
        .spectrum
        .iter()
        .map(|b| b.stage_um.powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(total >= 0.9 * f.residual_rms_um, "{total} vs {f:?}");
    assert!(h.query_by_label_contains("Airborne (synthetic)").is_some());
    // By default the predictor is learned from the gyro, with the oracle's run beside
    // (its residual over time too), and the lines it found at each design are drawn.
    assert_eq!(
        f.predictor,
        piezo_workbench::control::airborne::PredictorKind::Learned
    );
    let oracle = f.oracle_rms_um.expect("the oracle's run beside");
    assert!(oracle > 0.0 && oracle < 1.0, "{f:?}");
    assert!(r.oracle_trace.len() > 1000, "{}", r.oracle_trace.len());
    assert!(!r.lines.is_empty() && r.lines.iter().any(|l| !l.lines_hz[0].is_empty()));
    assert!(h.query_by_label("Predictor").is_some());
    assert!(
        h.query_by_label_contains("the oracle's, same run")
            .is_some()
    );
}

#[test]
fn the_hardware_window_connects_and_shows_the_idn_and_link_figures() {
    let _heavy = cpu_heavy();
    use piezo_workbench::stage::redpitaya::RedPitayaConfig;
    use piezo_workbench::stage::redpitaya::emulator::{Emulator, EmulatorConfig};
    let emu = Emulator::start(
        "127.0.0.1:0",
        EmulatorConfig {
            stage: piezo_workbench::session::Session::paper_platform()
                .unwrap()
                .stage,
            wiring: RedPitayaConfig::default(),
            latency: Duration::ZERO,
            real_time: true,
        },
    )
    .unwrap();
    let mut h = harness(PanelKind::Hysteresis);
    h.get_by_label("Hardware...").click_accesskit();
    h.step();
    h.state_mut().hardware.address = emu.addr.to_string();
    h.step();
    h.get_by_label("Connect").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(20), |a| a
            .hardware
            .last
            .is_some()),
        "no link report"
    );
    h.step();
    let idn = label_text(&h, "IDN:");
    assert!(idn.contains("REDPITAYA"), "{idn}");
    assert!(h.query_by_label_contains("Round trip:").is_some());
    assert!(h.query_by_label_contains("samples/s").is_some());
    // The check left the outputs off at 0 V.
    assert_eq!(emu.board().outputs_enabled(), [false, false]);

    // Runs go to the board: a step test under the session's controller, with the loop at
    // the link's rate.
    h.get_by_label("Use this board").click_accesskit();
    step_until(&mut h, Duration::from_secs(20), |a| !a.stage_busy());
    assert!(
        h.state().view.stage_label.starts_with("Red Pitaya"),
        "{}",
        h.state().view.stage_label
    );
    assert!(
        h.state().view.status.contains("host loop at"),
        "{}",
        h.state().view.status
    );
    h.state_mut().panel = PanelKind::Tuning;
    h.step();
    h.get_by_label("Step test").click_accesskit();
    step_until(&mut h, Duration::from_secs(30), |a| {
        a.tuning.step_metrics.is_some() || a.tuning.trip.is_some() || a.view.error.is_some()
    });
    let s = h.state();
    let m = s.tuning.step_metrics.clone().unwrap_or_else(|| {
        panic!(
            "no step on the board: trip {:?}, error {:?}",
            s.tuning.trip, s.view.error
        )
    });
    assert!(m[0].steady_state_error_um.abs() < 0.3, "{m:?}");
    assert!(emu.board().checked_samples() > 1000);
    assert!(
        emu.board().violations().is_empty(),
        "{:?}",
        emu.board().violations()
    );
    // And back.
    h.get_by_label("Back to the simulated stage")
        .click_accesskit();
    step_until(&mut h, Duration::from_secs(20), |a| !a.stage_busy());
    assert!(h.state().view.stage_label.starts_with("simulated"));
}

#[test]
fn a_slow_recompute_moves_to_a_job_thread_and_still_arrives() {
    let mut h = harness(PanelKind::Geometry);
    // Pretend the last recompute took longer than a frame: the next goes off the GUI
    // thread, frames keep coming, and the result lands.
    h.state_mut().geometry.compute_ms = 50.0;
    h.get_by_label("leaf hinge length (l)")
        .set_value_accesskit(4.0);
    h.step();
    assert_ne!(
        h.state().geometry.computed_for.map(|g| g.hinge_l_mm),
        Some(4.0),
        "computed inline"
    );
    assert!(
        step_until(&mut h, Duration::from_secs(10), |a| a
            .geometry
            .computed_for
            .map(|g| g.hinge_l_mm)
            == Some(4.0)),
        "the job's result never arrived"
    );
    let shown = label_text(&h, "FE amplification X =");
    let a = h.state().geometry.analysis.as_ref().unwrap().report.fem.amp[0];
    assert!(shown.contains(&format!("{a:.3}")), "{shown} vs {a}");
}

#[test]
fn the_step_response_rule_proposes_gains_that_can_be_applied() {
    let mut h = harness(PanelKind::Tuning);
    h.get_by_label("Tune from step response").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(30), |a| a
            .tuning
            .identified
            .is_some()
            || a.view.error.is_some()),
        "no identification"
    );
    h.step();
    let (_, id, gains) = h
        .state()
        .tuning
        .identified
        .expect("identified, not an error");
    assert!((id.ringing_hz - 422.37).abs() < 0.03 * 422.37, "{id:?}");
    assert!(
        gains.kp_v_per_um > 0.0 && gains.ki_v_per_um_s > 0.0,
        "{gains:?}"
    );
    h.get_by_label("Use these gains").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(5), |a| a.tuning.worker_gains
            == [gains, gains]),
        "the rule's gains did not reach the worker"
    );
}

/// "Measure plant" runs the sweep on the worker (the window keeps drawing, progress
/// arrives), the measured modes become the session's plant and the Bode plot reads them;
/// a second measurement is cancelled part-way and leaves the plant as it was.
#[test]
fn measure_plant_runs_on_the_worker_with_progress_and_cancel() {
    let mut h = harness(PanelKind::Tuning);
    h.state_mut().session.plant = None;
    h.step();
    assert!(h.query_by_label_contains("No measured plant").is_some());
    h.get_by_label("Measure plant").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(30), |a| a
            .tuning
            .measuring
            .is_some_and(|p| p.fraction > 0.1)),
        "no progress"
    );
    assert!(
        step_until(&mut h, Duration::from_secs(120), |a| a
            .session
            .plant
            .is_some()),
        "no plant: {}",
        h.state().view.status
    );
    h.step();
    let plant = h.state().session.plant.clone().unwrap();
    let stage = &h.state().session.stage;
    for (axis, own) in [(&plant.x, &stage.x.mode), (&plant.y, &stage.y.mode)] {
        assert!(
            axis.modes
                .iter()
                .any(|m| (m.freq_hz / own.freq_hz - 1.0).abs() < 0.01),
            "{axis:?}"
        );
    }
    assert!(h.query_by_label_contains("Plant measured").is_some());
    // Again, then Cancel: the worker stops at the next point, the plant stays.
    h.get_by_label("Measure plant").click_accesskit();
    assert!(step_until(&mut h, Duration::from_secs(30), |a| a
        .tuning
        .measuring
        .is_some_and(|p| p.fraction > 0.05)));
    h.get_by_label("Cancel").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(10), |a| a
            .tuning
            .measuring
            .is_none()),
        "the cancel was not heard"
    );
    assert!(
        h.state().view.status.contains("cancelled"),
        "{}",
        h.state().view.status
    );
    assert_eq!(h.state().session.plant.as_ref(), Some(&plant));
}

/// "Tune from measured plant" applies the resonance-limited rule to the session's measured
/// plant (not the stage's configuration): the gains shown give the chosen margin on that
/// plant, and "Use the plant rule's gains" puts them on the running loop.
#[test]
fn the_plant_rule_tunes_from_the_measured_plant() {
    let mut h = harness(PanelKind::Tuning);
    h.get_by_label("Tune from measured plant").click_accesskit();
    h.step();
    let (axis, gains) = h.state().tuning.from_plant.expect("gains from the plant");
    let plant = h.state().session.plant.clone().unwrap();
    let want = piezo_workbench::control::tuning::gains_from_plant(plant.axis(axis), 2.5).unwrap();
    assert_eq!(gains, want);
    let a = piezo_workbench::control::tuning::analyse(
        plant.axis(axis),
        &piezo_workbench::control::AxisDesign::pid(gains),
        h.state().session.control.control_rate_hz,
        300,
    );
    assert!(a.figures.stable && a.figures.gain_margin_db > 5.0, "{a:?}");
    assert!(
        h.query_by_label_contains("from the measured plant")
            .is_some()
    );
    h.get_by_label("Use the plant rule's gains")
        .click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(5), |a| a.tuning.worker_gains
            == [gains, gains]),
        "the rule's gains did not reach the worker"
    );
}

/// A stage whose blocks take the wall time they cover, as a rig's do: the simulated
/// stage underneath, paced so that played time never runs ahead of the wall clock.
struct RigPaced {
    inner: piezo_workbench::stage::SimStage,
    start: Option<std::time::Instant>,
    played: usize,
}

impl piezo_workbench::stage::Stage for RigPaced {
    fn name(&self) -> String {
        "rig stand-in (paced simulated stage)".into()
    }
    fn capabilities(&self) -> piezo_workbench::stage::Capabilities {
        self.inner.capabilities()
    }
    fn run_block(
        &mut self,
        x_v: &[f64],
        y_v: &[f64],
        out: &mut piezo_workbench::stage::Measurement,
    ) -> Result<(), piezo_workbench::stage::StageError> {
        let start = *self.start.get_or_insert_with(std::time::Instant::now);
        self.inner.run_block(x_v, y_v, out)?;
        self.played += x_v.len();
        let due = Duration::from_secs_f64(self.played as f64 / self.capabilities().sample_rate_hz);
        if let Some(wait) = due.checked_sub(start.elapsed()) {
            std::thread::sleep(wait);
        }
        Ok(())
    }
    fn go_safe(&mut self) -> Result<(), piezo_workbench::stage::StageError> {
        self.inner.go_safe()
    }
    fn applied_voltage_v(&self) -> [f64; 2] {
        self.inner.applied_voltage_v()
    }
}

/// The "stopped after X s" figure of the status line.
fn stopped_after_s(status: &str) -> f64 {
    status
        .split("stopped after ")
        .nth(1)
        .and_then(|r| r.trim_end_matches(" s").parse().ok())
        .unwrap_or_else(|| panic!("no stop figure in {status:?}"))
}

#[test]
fn stop_interrupts_a_record_and_a_step_test_within_one_frame_of_stage_time() {
    let session = piezo_workbench::session::Session::paper_platform().unwrap();
    let stage = RigPaced {
        inner: piezo_workbench::stage::SimStage::new(session.stage.clone()).unwrap(),
        start: None,
        played: 0,
    };
    let app =
        WorkbenchApp::on_stage(eframe::egui::Context::default(), session, Box::new(stage)).unwrap();
    let mut h = Harness::builder()
        .with_size([1500.0, 1000.0])
        .build_ui_state(|ui, app: &mut WorkbenchApp| app.show(ui), app);
    h.step();
    // One frame of stage time, and the slack for the frame that carries the click and
    // the progress throttle of the first reading (both wall time, not stage time).
    let frame_s = 1.0 / 60.0;

    // A 40 s record (20 cycles at 0.5 Hz), stopped from its own button after ~0.3 s.
    h.state_mut().hysteresis.record.cycles = 20.0;
    h.step();
    h.get_by_label("Record").click_accesskit();
    let t_start = std::time::Instant::now();
    assert!(step_until(&mut h, Duration::from_secs(10), |a| a
        .hysteresis
        .progress
        .is_some_and(|(done, _)| done > 0.3)));
    h.get_by_label("Stop recording").click_accesskit();
    let t_click = t_start.elapsed().as_secs_f64();
    assert!(step_until(&mut h, Duration::from_secs(5), |a| a
        .hysteresis
        .recording
        .is_none()));
    let played = stopped_after_s(&h.state().view.status);
    println!("record: Stop clicked at {t_click:.3} s wall, the job played {played:.3} s");
    assert!(played > 0.3 && played < 40.0, "{played}");
    assert!(
        played <= t_click + 2.0 * frame_s + 0.05,
        "played {played} s, Stop at {t_click} s"
    );
    assert!(
        h.state().view.sweep.data.is_none(),
        "a stopped record is not shown"
    );

    // The open-loop step test (1 s), stopped with the top bar's Stop.
    h.state_mut().panel = PanelKind::Tuning;
    h.step();
    h.get_by_label("Tune from step response").click_accesskit();
    let t_start = std::time::Instant::now();
    assert!(step_until(&mut h, Duration::from_secs(10), |a| a
        .tuning
        .step_progress
        .is_some_and(|(done, _)| done > 0.2)));
    h.get_by_label("Stop").click_accesskit();
    let t_click = t_start.elapsed().as_secs_f64();
    assert!(step_until(&mut h, Duration::from_secs(5), |a| !a
        .tuning
        .identifying));
    let played = stopped_after_s(&h.state().view.status);
    println!("step test: Stop clicked at {t_click:.3} s wall, the job played {played:.3} s");
    assert!(played > 0.2 && played < 1.0, "{played}");
    assert!(
        played <= t_click + 2.0 * frame_s + 0.05,
        "played {played} s, Stop at {t_click} s"
    );
    assert!(h.state().tuning.identified.is_none());
    assert!(h.state().view.error.is_none(), "{:?}", h.state().view.error);
}

/// The structure section: auto-tune PPF on the worker (progress, then the design in the
/// session and on the loop), measure the loop, and see measured over predicted; then
/// one click back to the previous feedback.
#[test]
fn auto_tune_designs_the_chosen_structure_and_the_loop_is_measured() {
    let _heavy = cpu_heavy();
    use piezo_workbench::control::Structure;
    let mut h = harness(PanelKind::Tuning);
    h.state_mut().tuning.structure.chosen = Structure::Ppf;
    h.step();
    h.get_by_label("Auto-tune").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(120), |a| a
            .session
            .control
            .structure
            == Structure::Ppf),
        "not tuned: {}",
        h.state().view.status
    );
    h.step();
    let t = h.state().tuning.structure.tuned.clone().unwrap();
    assert!(
        t.axes[0].predicted.bandwidth_hz > 150.0,
        "{:?}",
        t.axes[0].predicted
    );
    // The worker says the new feedback is in effect.
    assert!(step_until(&mut h, Duration::from_secs(10), |a| a
        .tuning
        .worker_gains[0]
        == a.session.control.gains_x));
    assert!(h.query_by_label_contains("PPF gain").is_some());
    // The axes were tuned apart: editing one no longer writes the other.
    assert!(!h.state().tuning.both_axes);
    h.get_by_label("Measure closed loop").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(120), |a| a
            .tuning
            .structure
            .measured
            .is_some()),
        "not measured: {}",
        h.state().view.status
    );
    h.step();
    let m = h.state().tuning.structure.measured.clone().unwrap();
    let predicted = t.axes[0].predicted.bandwidth_hz;
    assert!(
        (m.bandwidth_hz / predicted - 1.0).abs() < 0.10,
        "measured {} vs predicted {predicted}",
        m.bandwidth_hz
    );
    assert!(h.query_by_label_contains("Measured: bandwidth").is_some());
    h.get_by_label("Back to the previous feedback")
        .click_accesskit();
    h.step();
    h.step();
    assert_eq!(h.state().session.control.structure, Structure::Pid);
}

/// The hardware window's PyRPL part: the session's PPF loop as the board would hold it
/// (the IIR's rounding, the margins both ways), then "Load loop onto board" on the
/// emulated board, every register read back.
#[test]
fn the_hardware_window_shows_the_boards_loop_and_loads_it() {
    use piezo_workbench::stage::pyrpl::emulator::{PyrplEmulator, PyrplEmulatorConfig};
    use piezo_workbench::stage::pyrpl::monitor::RegisterBus;
    use piezo_workbench::stage::pyrpl::registers::{dsp_base, pid, slot};
    use piezo_workbench::stage::redpitaya::RedPitayaConfig;
    let emu = PyrplEmulator::start(
        "127.0.0.1:0",
        PyrplEmulatorConfig {
            stage: piezo_workbench::session::Session::paper_platform()
                .unwrap()
                .stage,
            wiring: RedPitayaConfig::default(),
            cycles_per_step: 1000,
            real_time: false,
        },
    )
    .unwrap();
    let mut h = harness(PanelKind::Hysteresis);
    h.state_mut().session.control = fixtures::ppf();
    // The changed session marks itself unsaved, which moves the top bar's widgets.
    h.step();
    h.get_by_label("Hardware...").click_accesskit();
    h.step();
    assert!(h.state().hardware.open, "the window did not open");
    h.state_mut().hardware.pyrpl_address = emu.addr.to_string();
    for _ in 0..4 {
        h.step();
    }
    h.get_by_label("Check loop").click_accesskit();
    h.step();
    h.step();
    let margins = label_text(&h, "Margins at the plant input");
    assert!(margins.contains("after rounding 6.2"), "{margins}");
    assert!(label_text(&h, "IIR: 2 sections").contains("125000 Hz"));
    h.get_by_label("Load loop onto board").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(20), |a| a
            .hardware
            .loaded
            .is_some()),
        "no load outcome"
    );
    let loaded = h.state().hardware.loaded.clone().unwrap();
    assert!(
        loaded
            .as_ref()
            .is_ok_and(|m| m.contains("read back as written")),
        "{loaded:?}"
    );
    // The integral gain is on the board.
    let i = emu.with_rig(|rig| rig.board.read(dsp_base(slot::PID0) + pid::I).unwrap());
    assert_ne!(i, 0);
}

/// The step test is shaped as the tuner judges by default (issue 30): the tuner's
/// raised-cosine step under the feedback alone, with its prediction on the measured
/// plant beside the measurement, and the two agree.
#[test]
fn the_default_step_test_is_the_tuners_shaped_step_and_matches_its_prediction() {
    use piezo_workbench::gui::tuning_panel::StepKind;
    let mut h = harness(PanelKind::Tuning);
    assert_eq!(h.state().tuning.step_kind, StepKind::Shaped);
    h.get_by_label("Step test").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(20), |a| a
            .tuning
            .step_metrics
            .is_some()),
        "the step test did not finish: {:?}",
        h.state().view.error
    );
    let s = h.state();
    let measured = s.tuning.step_metrics.clone().unwrap();
    let predicted = s
        .tuning
        .step_predicted
        .clone()
        .expect("the session has a measured plant");
    for k in 0..2 {
        let (m, p) = (&measured[k], &predicted[k].figures);
        println!(
            "axis {k}: overshoot measured {:.2} %, predicted {:.2} %; settling measured {:.2} ms, predicted {:.2} ms",
            m.overshoot_pct,
            p.overshoot_pct,
            1e3 * m.settling_time_s,
            1e3 * p.settling_s
        );
        assert!(
            (m.overshoot_pct - p.overshoot_pct).abs() < 2.0,
            "axis {k}: overshoot {} vs {}",
            m.overshoot_pct,
            p.overshoot_pct
        );
        assert!(
            (m.settling_time_s / p.settling_s - 1.0).abs() < 0.15,
            "axis {k}: settling {} vs {} s",
            m.settling_time_s,
            p.settling_s
        );
    }
    assert!(predicted[0].trace.len() > 100);
    // The PPF design `tune --controller ppf` makes for this stage: the tuner promised
    // ≤ 5 % and ≤ 5 ms, and the shaped step measured on the stage keeps it.
    {
        let c = &mut h.state_mut().session.control;
        let g = piezo_workbench::control::PidGains {
            kp_v_per_um: 0.63,
            ki_v_per_um_s: 1268.0,
            kd_v_s_per_um: 0.0,
            tf_s: 2e-4,
            setpoint_weight: 0.41,
        };
        let d = piezo_workbench::control::Damping::Ppf {
            freq_hz: 528.0,
            damping_ratio: 0.55,
            gain_v_per_um: 2.04,
        };
        c.structure = piezo_workbench::control::Structure::Ppf;
        (c.gains_x, c.gains_y, c.damping_x, c.damping_y) = (g, g, Some(d), Some(d));
    }
    h.state_mut().tuning.step_metrics = None;
    h.get_by_label("Step test").click_accesskit();
    assert!(step_until(&mut h, Duration::from_secs(20), |a| a
        .tuning
        .step_metrics
        .is_some()));
    let s = h.state();
    let measured = s.tuning.step_metrics.clone().unwrap();
    let predicted = s.tuning.step_predicted.clone().unwrap();
    for k in 0..2 {
        let (m, p) = (&measured[k], &predicted[k].figures);
        println!(
            "PPF axis {k}: overshoot measured {:.2} %, predicted {:.2} %; settling measured {:.2} ms, predicted {:.2} ms",
            m.overshoot_pct,
            p.overshoot_pct,
            1e3 * m.settling_time_s,
            1e3 * p.settling_s
        );
        assert!(p.meets_spec, "the tuner's own promise: {p:?}");
        assert!(
            m.overshoot_pct <= 5.0 && m.settling_time_s <= 5e-3,
            "axis {k}: {m:?}"
        );
    }
}

/// "Measure creep" runs the job layer's creep identification on the worker (three holds
/// on fresh copies of the twin), shows its figures, and the fitted model becomes the
/// session's, which the row then says it compensates.
#[test]
fn measure_creep_runs_on_the_worker_and_the_model_becomes_the_sessions() {
    let mut h = harness(PanelKind::Tracking);
    assert!(h.state().session.model.creep.is_none());
    h.state_mut().tracking.creep.hold_s = 5.0;
    h.step();
    h.get_by_label("Measure creep").click_accesskit();
    assert!(
        step_until(&mut h, Duration::from_secs(60), |a| a
            .tracking
            .creep
            .job
            .is_none()
            && (a.tracking.creep.last.is_some()
                || a.tracking.creep.failure.is_some())),
        "the creep identification did not finish"
    );
    h.step();
    let s = h.state();
    assert_eq!(s.tracking.creep.failure, None);
    let last = s.tracking.creep.last.clone().unwrap();
    println!(
        "creep, 5 s holds: drift {:?} % → compensated {:?} %",
        last.drift_pct, last.compensated_drift_pct
    );
    for axis in 0..2 {
        assert!(
            last.compensated_drift_pct[axis] < 0.25 * last.drift_pct[axis],
            "{last:?}"
        );
    }
    assert_eq!(s.session.model.creep.as_ref(), Some(&last.models));
    assert!(
        h.query_by_label_contains("compensated by the session's model")
            .is_some()
    );
}
