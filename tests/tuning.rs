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
