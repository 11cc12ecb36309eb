//! The loop measured in closed loop (issue 15's `experiment closed-loop`): what the
//! stepped sine on the reference measures agrees with what the session's measured plant
//! predicts for the same loop.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use piezo_workbench::control::response::{ResponseSettings, measure, mode_grid};
use piezo_workbench::control::tuning::analyse;
use piezo_workbench::control::{ClosedLoop, Mode};
use piezo_workbench::session::Session;
use piezo_workbench::stage::{SimStage, Stage};

#[test]
fn the_measured_bandwidth_and_phase_margin_agree_with_the_prediction() {
    let s = Session::paper_platform().unwrap();
    let plant = s
        .plant
        .clone()
        .expect("the default session has a measured plant");
    let mut config = s.control.clone();
    config.mode = Mode::Feedback;
    let predicted = analyse(
        &plant.x,
        &piezo_workbench::control::AxisDesign::pid(config.gains_x),
        config.control_rate_hz,
        400,
    );
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let mut lp = ClosedLoop::new(
        &mut stage,
        config.clone(),
        [s.model.x.unwrap(), s.model.y.unwrap()],
    )
    .unwrap();
    let settings = ResponseSettings {
        extra_freqs_hz: mode_grid(&plant.x, config.control_rate_hz, 15),
        ..ResponseSettings::default()
    };
    let r = measure(&mut lp, &settings);
    println!(
        "measured: bandwidth {:.3} Hz, PM {:.1}°, GM {:.1} dB, max |S| {:.2} dB, peak |T| {:.2} dB; predicted: bandwidth {:.3} Hz, PM {:.1}°, GM {:.1} dB",
        r.bandwidth_hz,
        r.phase_margin_deg,
        r.gain_margin_db,
        r.ms_db,
        r.peak_t_db,
        predicted.figures.bandwidth_hz,
        predicted.figures.phase_margin_deg,
        predicted.figures.gain_margin_db
    );
    assert!(r.trips.is_empty(), "{:?}", r.trips);
    assert!(
        (r.bandwidth_hz / predicted.figures.bandwidth_hz - 1.0).abs() < 0.10,
        "bandwidth measured {} vs predicted {}",
        r.bandwidth_hz,
        predicted.figures.bandwidth_hz
    );
    assert!(
        (r.phase_margin_deg - predicted.figures.phase_margin_deg).abs() < 5.0,
        "PM measured {} vs predicted {}",
        r.phase_margin_deg,
        predicted.figures.phase_margin_deg
    );
    // The gain margin is read at the −180° crossing of L across the mode, from the fine
    // grid the measured plant's modes give.
    assert!(
        (r.gain_margin_db - predicted.figures.gain_margin_db).abs() < 1.5,
        "GM measured {} vs predicted {}",
        r.gain_margin_db,
        predicted.figures.gain_margin_db
    );
    // The shaped 5 µm step under this slow integral loop: no overshoot to speak of.
    let step = r.step.expect("the step ran");
    assert!(step.overshoot_pct < 5.0, "{step:?}");
    // The stage was driven within its rails throughout.
    let [x, y] = stage.applied_voltage_v();
    assert!((0.0..=150.0).contains(&x) && (0.0..=150.0).contains(&y));
}
