//! Control and tracking on the default simulated stage (issue 5's "must show"): the
//! paper's Fig. 8, circles and spirals, and the safety net.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use piezo_workbench::control::controller::open_loop_gain;
use piezo_workbench::control::{
    ClosedLoop, ControlConfig, Mode, PidGains, RunRecord, Shape, Trajectory, run_trajectory,
};
use piezo_workbench::experiments::record::{RecordSettings, Shape as SweepShape, record_sweep};
use piezo_workbench::hysteresis::BoucWenParams;
use piezo_workbench::identify::{FitSettings, fit, problem_for};
use piezo_workbench::session::Session;
use piezo_workbench::stage::{Axis, SimStage};
use proptest::prelude::*;

fn session() -> Session {
    Session::paper_platform().unwrap()
}

/// Records a sweep from a fresh simulated stage and fits Bouc–Wen to it, as a user
/// would: X with nested minor loops, Y with a plain 0–130 V sine.
fn fitted_models() -> [BoucWenParams; 2] {
    fitted_models_from(piezo_workbench::identify::InitialState::Free)
}

/// The models fitted to sweeps the twin records (it starts them conditioned), with the
/// fit's starting state taken as `initial`.
fn fitted_models_from(initial: piezo_workbench::identify::InitialState) -> [BoucWenParams; 2] {
    let mut out = [BoucWenParams::REFERENCE; 2];
    for (slot, (axis, shape)) in out
        .iter_mut()
        .zip([(Axis::X, SweepShape::Nested), (Axis::Y, SweepShape::Sine)])
    {
        let mut stage = SimStage::new(session().stage).unwrap();
        let sweep = record_sweep(
            &mut stage,
            &RecordSettings {
                axis,
                shape,
                ..RecordSettings::default()
            },
        )
        .unwrap();
        let rec = sweep.axis(axis).unwrap();
        let mut settings = FitSettings::default();
        settings.free.initial = initial;
        let problem = problem_for(&rec.voltage_v, &rec.displacement_um, &settings).unwrap();
        *slot = fit(&problem, &settings, &mut [], None).unwrap().params;
    }
    out
}

fn run(models: [BoucWenParams; 2], mode: Mode, traj: &Trajectory, stroke_um: f64) -> RunRecord {
    let mut stage = SimStage::new(session().stage).unwrap();
    let config = ControlConfig {
        mode,
        ..session().control
    };
    let mut lp = ClosedLoop::new(&mut stage, config, models).unwrap();
    run_trajectory(&mut lp, traj, stroke_um)
}

fn paper_sine() -> Trajectory {
    Trajectory::new(
        Shape::Sine {
            amplitude_um: 48.0,
            offset_um: 0.0,
            freq_hz: 0.5,
        },
        3.0,
    )
}

fn centre(models: &[BoucWenParams; 2]) -> f64 {
    0.5 * models
        .iter()
        .map(|m| open_loop_gain(m, 150.0) * 150.0)
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn fig_8_feedforward_composite_and_open_loop_on_a_48_um_sine() {
    let models = fitted_models();
    let traj = paper_sine();
    let ff = run(models, Mode::Feedforward, &traj, 48.0);
    let comp = run(models, Mode::Composite, &traj, 48.0);
    let open = run(models, Mode::Open, &traj, 48.0);
    for (name, r) in [("ff", &ff), ("composite", &comp), ("open", &open)] {
        println!(
            "{name:9}: max error {:.3} / {:.3} µm ({:.2} / {:.2} %), RMS {:.3} / {:.3} µm, trips {:?}",
            r.metrics.max_err_x_um,
            r.metrics.max_err_y_um,
            r.metrics.err_pct_x,
            r.metrics.err_pct_y,
            r.metrics.rms_err_x_um,
            r.metrics.rms_err_y_um,
            r.trips
        );
        assert!(r.trips.is_empty(), "{name} tripped: {:?}", r.trips);
    }
    // Paper: feedforward 2.23 / 2.15 µm; the test window is 1.5–3.0 µm per axis.
    for e in [ff.metrics.max_err_x_um, ff.metrics.max_err_y_um] {
        assert!((1.5..=3.0).contains(&e), "feedforward max error {e} µm");
    }
    // Paper: composite 0.43 / 0.47 µm; here at most 0.5 µm.
    for e in [comp.metrics.max_err_x_um, comp.metrics.max_err_y_um] {
        assert!(e <= 0.5, "composite max error {e} µm");
    }
    // Open loop (the model's static gain only) is several times worse than feedforward.
    assert!(
        open.metrics.max_err_x_um >= 2.0 * ff.metrics.max_err_x_um,
        "open {} vs ff {}",
        open.metrics.max_err_x_um,
        ff.metrics.max_err_x_um
    );
    // (4.3 vs 1.9 µm on the recalibrated counter-clockwise twin)
    assert!(open.metrics.max_err_y_um >= 2.0 * ff.metrics.max_err_y_um);
}

#[test]
fn the_default_session_carries_a_fitted_model_so_ff_works_out_of_the_box() {
    let s = session();
    let models = [s.model.x.unwrap(), s.model.y.unwrap()];
    // The stored models are what fitting the shipped example sweeps gives under the
    // convention they were recorded in (the twin's recorder starts conditioned; the
    // session's provenance says so). With h0 searched instead the fit moves k by 3.5 %
    // and the run below holds all the same.
    let refit = fitted_models_from(piezo_workbench::identify::InitialState::Conditioned);
    for (a, b) in models.iter().zip(&refit) {
        assert!(
            (a.k_um_per_v - b.k_um_per_v).abs() < 1e-3 * b.k_um_per_v,
            "{a:?} vs {b:?}"
        );
    }
    let r = run(models, Mode::Feedforward, &paper_sine(), 48.0);
    assert!(
        r.metrics.max_err_x_um < 3.0 && r.metrics.max_err_y_um < 3.0,
        "{:?}",
        r.metrics
    );
}

#[test]
fn circle_and_spiral_at_1_hz_with_the_composite_controller_stay_within_1_um_radially() {
    let s = session();
    let models = [s.model.x.unwrap(), s.model.y.unwrap()];
    let c = centre(&models);
    for shape in [
        Shape::Circle {
            diameter_um: 48.0,
            center_um: [c, c],
            freq_hz: 1.0,
        },
        Shape::Spiral {
            diameter_um: 48.0,
            center_um: [c, c],
            freq_hz: 1.0,
        },
    ] {
        let traj = Trajectory::new(shape.clone(), 3.0);
        let r = run(models, Mode::Composite, &traj, 48.0);
        let radial = r.metrics.radial_max_um.unwrap();
        println!(
            "{shape:?}: radial max {radial:.3} µm, RMS {:.3} µm",
            r.metrics.radial_rms_um.unwrap()
        );
        assert!(r.trips.is_empty(), "{:?}", r.trips);
        assert!(radial < 1.0, "radial error {radial} µm");
    }
}

#[test]
fn unstable_gains_trip_to_safe_state_within_50_ms_and_never_leave_0_to_150_v() {
    let s = session();
    let models = [s.model.x.unwrap(), s.model.y.unwrap()];
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let hot = PidGains {
        kp_v_per_um: 2.0,
        ki_v_per_um_s: 2000.0,
        kd_v_s_per_um: 0.0,
        tf_s: 2e-4,
        setpoint_weight: 1.0,
    };
    let config = ControlConfig {
        mode: Mode::Composite,
        gains_x: hot,
        gains_y: hot,
        ..s.control.clone()
    };
    let mut lp = ClosedLoop::new(&mut stage, config, models).unwrap();
    let traj = Trajectory::new(
        Shape::Step {
            from_um: 20.0,
            to_um: 20.0,
            at_s: 0.0,
        },
        0.3,
    );
    let r = run_trajectory(&mut lp, &traj, 20.0);
    let at = lp.tripped_at_s().expect("the unstable loop must trip");
    println!("tripped at {:.1} ms: {:?}", at * 1e3, r.trips);
    assert!(at <= 0.05, "tripped only after {at} s");
    assert_eq!(r.trips.len(), 1);
    assert!(
        r.samples
            .iter()
            .all(|s| s.voltage_v.iter().all(|v| (0.0..=150.0).contains(v)))
    );
    // After the trip the outputs are at 0 V.
    let after: Vec<_> = r.samples.iter().filter(|s| s.t_s > at + 1e-4).collect();
    assert!(!after.is_empty() && after.iter().all(|s| s.voltage_v == [0.0, 0.0]));
}

#[test]
fn a_nan_reference_trips_at_once() {
    let s = session();
    let models = [s.model.x.unwrap(), s.model.y.unwrap()];
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let mut lp = ClosedLoop::new(&mut stage, s.control.clone(), models).unwrap();
    for _ in 0..10 {
        lp.tick([5.0, 5.0]);
    }
    let sample = lp.tick([f64::NAN, 5.0]);
    assert!(lp.tripped().is_some(), "{sample:?}");
    assert!(
        lp.tripped()
            .unwrap()
            .to_string()
            .contains("not a finite number")
    );
    assert_eq!(lp.tick([5.0, 5.0]).voltage_v, [0.0, 0.0]);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]

    /// Whatever the gains, controller and trajectory, no commanded voltage leaves 0–150 V
    /// and no step exceeds the slew limit.
    #[test]
    fn no_gains_or_trajectory_command_a_voltage_outside_0_to_150_v(
        kp in 0.0f64..5.0,
        ki in 0.0f64..5000.0,
        kd in 0.0f64..1e-3,
        mode in prop::sample::select(vec![Mode::Open, Mode::Feedforward, Mode::Feedback, Mode::Composite]),
        amp in 1.0f64..120.0,
        freq in 0.5f64..50.0,
        circle in any::<bool>(),
    ) {
        let s = session();
        let models = [s.model.x.unwrap(), s.model.y.unwrap()];
        let mut stage = SimStage::new(s.stage.clone()).unwrap();
        let g = PidGains { kp_v_per_um: kp, ki_v_per_um_s: ki, kd_v_s_per_um: kd, tf_s: 2e-4, setpoint_weight: 1.0 };
        let config = ControlConfig { mode, gains_x: g, gains_y: g, ..s.control.clone() };
        let slew_step = config.slew_v_per_s / config.control_rate_hz;
        let mut lp = ClosedLoop::new(&mut stage, config, models).unwrap();
        let shape = if circle {
            Shape::Circle { diameter_um: amp, center_um: [27.0, 27.0], freq_hz: freq }
        } else {
            Shape::Sine { amplitude_um: amp, offset_um: 0.0, freq_hz: freq }
        };
        let traj = Trajectory { ramp_in_s: 0.02, ..Trajectory::new(shape, 0.15 * freq) };
        let r = run_trajectory(&mut lp, &traj, amp);
        let mut last = [0.0, 0.0];
        for smp in &r.samples {
            for i in 0..2 {
                let v = smp.voltage_v[i];
                prop_assert!((0.0..=150.0).contains(&v), "voltage {} at {} s", v, smp.t_s);
                // A trip may drop to 0 V at once in the record; the stage itself ramps.
                if r.trips.is_empty() {
                    prop_assert!((v - last[i]).abs() <= slew_step + 1e-9, "slew {} → {}", last[i], v);
                }
                last[i] = v;
            }
        }
    }
}

#[test]
fn a_sweep_driven_through_the_inverse_model_has_a_far_narrower_loop() {
    use piezo_workbench::experiments::hysteresis_loop::loop_width;
    use piezo_workbench::experiments::record::record_compensated;
    let s = session();
    let settings = RecordSettings {
        shape: SweepShape::Sine,
        cycles: 2.0,
        ..RecordSettings::default()
    };
    let width = |sweep: &piezo_workbench::sweep::Sweep| {
        let a = sweep.x.as_ref().unwrap();
        let half = a.voltage_v.len() / 2;
        let (u, x) = (&a.voltage_v[half..], &a.displacement_um[half..]);
        let range =
            x.iter().cloned().fold(f64::MIN, f64::max) - x.iter().cloned().fold(f64::MAX, f64::min);
        100.0 * loop_width(u, x, 64).unwrap().0.abs() / range
    };
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let plain = record_sweep(&mut stage, &settings).unwrap();
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let comp = record_compensated(&mut stage, &settings, &s.model.x.unwrap()).unwrap();
    let (wp, wc) = (width(&plain), width(&comp));
    println!("loop width plain {wp:.2} %, compensated {wc:.2} %");
    assert!(wp > 8.0, "plain {wp}");
    assert!(wc < wp / 3.0, "compensated {wc} vs plain {wp}");
}

#[test]
fn a_block_run_of_feedforward_gives_the_closed_loop_runs_figures() {
    use piezo_workbench::control::trajectory::{Kind, standard};
    use piezo_workbench::control::{ClosedLoop, Mode, run_trajectory, run_trajectory_blocks};
    use piezo_workbench::session::Session;
    use piezo_workbench::stage::SimStage;
    let session = Session::paper_platform().unwrap();
    let models = [session.model.x.unwrap(), session.model.y.unwrap()];
    let traj = standard(Kind::Sine, 48.0, None, Some(1.0), 53.0).unwrap();
    for mode in [Mode::Open, Mode::Feedforward] {
        let mut config = session.control.clone();
        config.mode = mode;
        let mut a = SimStage::new(session.stage.clone()).unwrap();
        let mut lp = ClosedLoop::new(&mut a, config.clone(), models).unwrap();
        let looped = run_trajectory(&mut lp, &traj, 48.0);
        let mut b = SimStage::new(session.stage.clone()).unwrap();
        let blocks = run_trajectory_blocks(
            &mut b,
            &config,
            models,
            None,
            None,
            &[None, None],
            &traj,
            48.0,
        )
        .unwrap();
        let (x, y) = (looped.metrics.max_err_x_um, blocks.metrics.max_err_x_um);
        assert!(
            (x - y).abs() < 1e-6 * x.max(1.0),
            "{mode:?}: loop {x} vs blocks {y}"
        );
    }
    let mut config = session.control.clone();
    config.mode = Mode::Feedback;
    let mut c = SimStage::new(session.stage.clone()).unwrap();
    assert!(
        run_trajectory_blocks(
            &mut c,
            &config,
            models,
            None,
            None,
            &[None, None],
            &traj,
            48.0
        )
        .unwrap_err()
        .to_string()
        .contains("host closed loop")
    );
}
