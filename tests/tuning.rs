//! Tuning helpers: the step-response rule and the loop's margins, checked against the
//! simulated closed loop.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use piezo_workbench::control::tuning::{analyse, gains_from_plant, gains_from_step, step_test};
use piezo_workbench::control::{
    ClosedLoop, ControlConfig, Mode, PidGains, Shape, Trajectory, run_trajectory,
};
use piezo_workbench::session::Session;
use piezo_workbench::stage::{Axis, SimStage};

#[test]
fn a_step_test_reads_the_stage_gain_resonance_and_damping() {
    let s = Session::paper_platform().unwrap();
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let id = step_test(&mut stage, Axis::X, 60.0, 3.0).unwrap();
    println!("{id:?}");
    // The X mode is 422.37 Hz with ζ = 0.015 (with 6 % of the motion on the 357 Hz
    // rotational mode, which blurs the decrement a little).
    assert!((id.ringing_hz - 422.37).abs() < 0.03 * 422.37, "{id:?}");
    assert!(
        id.damping_ratio > 0.008 && id.damping_ratio < 0.03,
        "{id:?}"
    );
    assert!(id.gain_um_per_v > 0.3 && id.gain_um_per_v < 0.5, "{id:?}");
}

#[test]
fn rule_gains_have_the_margins_they_were_designed_for_and_track_well() {
    let s = Session::paper_platform().unwrap();
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let id = step_test(&mut stage, Axis::X, 60.0, 3.0).unwrap();
    let gains = gains_from_step(&id, 2.5);
    // The session's measured plant (experiment sweep --save-session), not the stage.
    let plant = s.plant.clone().unwrap().x;
    let a = analyse(
        &plant,
        &piezo_workbench::control::AxisDesign::pid(gains),
        s.control.control_rate_hz,
        800,
    );
    println!(
        "gains {gains:?}: GM {:.1} dB, PM {:.0}°, crossover {:.1} Hz, bandwidth {:.1} Hz",
        a.figures.gain_margin_db,
        a.figures.phase_margin_deg,
        a.figures.crossover_hz,
        a.figures.bandwidth_hz
    );
    assert!(a.figures.stable);
    // Designed for GM = 2.5 (8 dB) at the resonance; the model differs a little from
    // what the step test saw.
    assert!(
        a.figures.gain_margin_db > 4.0 && a.figures.gain_margin_db < 14.0,
        "{a:?}"
    );
    assert!(
        a.figures.phase_margin_deg > 45.0,
        "PM {}",
        a.figures.phase_margin_deg
    );
    assert!(
        a.figures.bandwidth_hz > 3.0 && a.figures.bandwidth_hz < 100.0,
        "bandwidth {}",
        a.figures.bandwidth_hz
    );
    // And the simulated loop with those gains tracks the paper's sine without a trip.
    let config = ControlConfig {
        mode: Mode::Composite,
        gains_x: gains,
        gains_y: gains,
        ..s.control.clone()
    };
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let mut lp =
        ClosedLoop::new(&mut stage, config, [s.model.x.unwrap(), s.model.y.unwrap()]).unwrap();
    let traj = Trajectory::new(
        Shape::Sine {
            amplitude_um: 48.0,
            offset_um: 0.0,
            freq_hz: 0.5,
        },
        2.0,
    );
    let r = run_trajectory(&mut lp, &traj, 48.0);
    assert!(r.trips.is_empty(), "{:?}", r.trips);
    assert!(r.metrics.max_err_x_um < 0.6, "{:?}", r.metrics);
}

#[test]
fn margins_predict_which_gains_the_simulation_finds_unstable() {
    let s = Session::paper_platform().unwrap();
    // The session's measured plant (experiment sweep --save-session), not the stage.
    let plant = s.plant.clone().unwrap().x;
    let default = analyse(
        &plant,
        &piezo_workbench::control::AxisDesign::pid(s.control.gains_x),
        s.control.control_rate_hz,
        800,
    );
    assert!(default.figures.stable, "{default:?}");
    let hot = PidGains {
        kp_v_per_um: 2.0,
        ki_v_per_um_s: 2000.0,
        ..PidGains::default()
    };
    let a = analyse(
        &plant,
        &piezo_workbench::control::AxisDesign::pid(hot),
        s.control.control_rate_hz,
        800,
    );
    assert!(!a.figures.stable && a.figures.gain_margin_db < 0.0, "{a:?}");
}

#[test]
fn a_slow_sampled_loop_sees_the_resonance_folded_below_nyquist() {
    use piezo_workbench::control::tuning::sampled_plant;
    // Sampled at 600 Hz the 422 Hz mode folds to 600 − 422 = 178 Hz: the plant as the
    // loop sees it peaks there, where the continuous plant is flat. At 10 kHz the same
    // frequency is the continuous plant behind a hold (within 2 %).
    let s = Session::paper_platform().unwrap();
    // The session's measured plant (experiment sweep --save-session), not the stage.
    let plant = s.plant.clone().unwrap().x;
    let mag = |v: (f64, f64)| v.0.hypot(v.1);
    let f = 600.0 - plant.modes.last().unwrap().freq_hz;
    let continuous = mag(plant.response(f));
    let slow = mag(sampled_plant(&plant, f, 1.0 / 600.0));
    let fast = mag(sampled_plant(&plant, f, 1e-4));
    eprintln!(
        "|G({f:.0} Hz)| {continuous:.3}, sampled at 600 Hz {slow:.3}, at 10 kHz {fast:.3} µm/V"
    );
    assert!(
        slow > 3.0 * continuous,
        "the folded resonance is missing: {slow} vs {continuous}"
    );
    assert!(
        (fast / continuous - 1.0).abs() < 0.02,
        "{fast} vs {continuous}"
    );
}

#[test]
fn the_plant_rule_gives_its_margin_on_the_measured_plant() {
    let s = Session::paper_platform().unwrap();
    let plant = s.plant.clone().unwrap().x;
    let gains = gains_from_plant(&plant, 2.5).unwrap();
    let a = analyse(
        &plant,
        &piezo_workbench::control::AxisDesign::pid(gains),
        s.control.control_rate_hz,
        800,
    );
    eprintln!(
        "{gains:?}: GM {:.1} dB, PM {:.0}°",
        a.figures.gain_margin_db, a.figures.phase_margin_deg
    );
    // Designed for |L| = 1/2.5 (8 dB) at the worst mode; the hold's phase moves it a little.
    assert!(
        a.figures.stable && a.figures.gain_margin_db > 5.0 && a.figures.gain_margin_db < 11.0,
        "{a:?}"
    );
}

/// The margins do not depend on how finely the caller asks for the response: the grid is
/// refined across each mode, so 150 and 2 000 log points give the same gain margin.
#[test]
fn margins_do_not_depend_on_the_grid() {
    let s = Session::paper_platform().unwrap();
    let plant = s.plant.clone().unwrap().x;
    for gains in [s.control.gains_x, gains_from_plant(&plant, 2.5).unwrap()] {
        let coarse = analyse(
            &plant,
            &piezo_workbench::control::AxisDesign::pid(gains),
            s.control.control_rate_hz,
            150,
        );
        let fine = analyse(
            &plant,
            &piezo_workbench::control::AxisDesign::pid(gains),
            s.control.control_rate_hz,
            2000,
        );
        eprintln!(
            "GM {:.2} vs {:.2} dB, PM {:.2} vs {:.2}°",
            coarse.figures.gain_margin_db,
            fine.figures.gain_margin_db,
            coarse.figures.phase_margin_deg,
            fine.figures.phase_margin_deg
        );
        assert!((coarse.figures.gain_margin_db - fine.figures.gain_margin_db).abs() < 0.2);
        assert!((coarse.figures.phase_margin_deg - fine.figures.phase_margin_deg).abs() < 0.5);
    }
}

/// The balanced disk margin α = 2 / max |S − T| on loops where it is known in closed form,
/// and never more generous than the classical margins on the shipped loop.
#[test]
fn the_disk_margin_is_the_closed_form_on_known_loops() {
    use nalgebra::Complex;
    use piezo_workbench::control::tuning::{disk_gain_phase, figures_of_loop};
    // An integrator loop L = ω_c/(jω): |1 − L| = |1 + L| at every frequency, so
    // max |S − T| = 1 and α = 2: every gain (the disk reaches 0 and ∞) and 90° of phase,
    // which is also its classical phase margin.
    let integrator: Vec<(f64, Complex<f64>)> = (0..200)
        .map(|i| {
            let f = 10f64.powf(-1.0 + 4.0 * i as f64 / 199.0);
            (f, Complex::new(0.0, -100.0 / f))
        })
        .collect();
    let m = figures_of_loop(&integrator);
    assert!((m.disk_margin - 2.0).abs() < 1e-12, "{m:?}");
    assert!((m.disk_phase_margin_deg - 90.0).abs() < 1e-9, "{m:?}");
    assert!((m.phase_margin_deg - 90.0).abs() < 1e-6, "{m:?}");
    assert!(m.disk_gain_margin_db.is_infinite(), "{m:?}");
    // A loop on the unit circle 50° from −1: (1 − L)/(1 + L) = −j·tan(θ/2) for L = e^{jθ},
    // so α = 2·tan(25°), and the disk's phase margin is the 50° itself; its gain margin is
    // 20·log10((1 + tan 25°)/(1 − tan 25°)) = 8.78 dB.
    let theta = -(180.0f64 - 50.0).to_radians();
    let on_circle: Vec<(f64, Complex<f64>)> = (1..50)
        .map(|i| (f64::from(i), Complex::from_polar(1.0, theta)))
        .collect();
    let m = figures_of_loop(&on_circle);
    let h = 25f64.to_radians().tan();
    assert!((m.disk_margin - 2.0 * h).abs() < 1e-12, "{m:?}");
    assert!((m.disk_phase_margin_deg - 50.0).abs() < 1e-9, "{m:?}");
    let gain_db = 20.0 * ((1.0 + h) / (1.0 - h)).log10();
    assert!((m.disk_gain_margin_db - gain_db).abs() < 1e-12, "{m:?}");
    assert!((gain_db - 8.78).abs() < 0.005, "{gain_db}");
    assert_eq!(disk_gain_phase(2.0 * h).0, m.disk_gain_margin_db);
    // The shipped session's X loop on its measured plant: the disk (gain and phase
    // together) is inside the classical margins (each alone).
    let s = piezo_workbench::session::Session::paper_platform().unwrap();
    let plant = s.plant.as_ref().unwrap();
    let a = analyse(
        &plant.x,
        &s.control.design(piezo_workbench::stage::Axis::X),
        s.control.control_rate_hz,
        400,
    );
    let m = a.figures.plant_input;
    println!("shipped X loop at the plant input: {m:?}");
    assert!(m.disk_margin > 0.1 && m.disk_margin.is_finite(), "{m:?}");
    assert!(m.disk_gain_margin_db <= m.gain_margin_db + 1e-9, "{m:?}");
    assert!(
        m.disk_phase_margin_deg <= m.phase_margin_deg + 1e-9,
        "{m:?}"
    );
    assert_eq!(m.ms_db, a.figures.input_ms_db);
}
