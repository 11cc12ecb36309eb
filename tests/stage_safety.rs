//! The simulated stage's limits and safe state: clamping, faults, and the ramp to 0 V.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use piezo_workbench::stage::{
    Axis, Measurement, SimStage, SimStageConfig, Stage, StageError, run_waveform,
};

fn stage() -> SimStage {
    SimStage::new(SimStageConfig::default()).unwrap()
}

#[test]
fn commands_outside_0_to_150_v_are_clamped_by_the_amplifier() {
    let mut s = stage();
    let n = 20_000;
    let m = run_waveform(&mut s, &vec![400.0; n], &vec![-80.0; n]).unwrap();
    let [ux, uy] = s.applied_voltage_v();
    assert!((ux - 150.0).abs() < 1e-9, "X at {ux} V");
    assert!(uy.abs() < 1e-9, "Y at {uy} V");
    // Position equals what 150 V gives, not what 400 V would.
    let x_end = m.x_um[n - 1];
    assert!(x_end > 50.0 && x_end < 57.0, "x = {x_end} µm");
}

#[test]
fn a_nan_voltage_is_refused_and_leaves_the_stage_at_0_v() {
    let mut s = stage();
    run_waveform(&mut s, &vec![100.0; 5000], &vec![50.0; 5000]).unwrap();
    let mut out = Measurement::default();
    let mut x = vec![100.0; 10];
    x[3] = f64::NAN;
    let err = s.run_block(&x, &[50.0; 10], &mut out).unwrap_err();
    assert!(
        matches!(err, StageError::NonFiniteVoltage { axis: Axis::X, index: 3, value } if value.is_nan()),
        "{err:?}"
    );
    assert!(err.to_string().contains("sample 3"), "{err}");
    assert!(err.to_string().contains("0 V"), "{err}");
    assert_eq!(s.applied_voltage_v(), [0.0, 0.0]);
}

#[test]
fn blocks_of_different_lengths_are_refused() {
    let mut s = stage();
    let mut out = Measurement::default();
    let err = s.run_block(&[1.0; 4], &[1.0; 3], &mut out).unwrap_err();
    assert_eq!(err, StageError::LengthMismatch { x_len: 4, y_len: 3 });
}

#[test]
fn going_safe_ramps_to_0_v_without_a_jump() {
    let mut s = stage();
    run_waveform(&mut s, &vec![150.0; 20_000], &vec![120.0; 20_000]).unwrap();
    let before = s.time_s();
    s.go_safe().unwrap();
    assert_eq!(s.applied_voltage_v(), [0.0, 0.0]);
    // The ramp takes the documented time; it is not an instant drop.
    assert!(s.time_s() - before >= piezo_workbench::stage::sim::SAFE_RAMP_S);
}

#[test]
fn an_invalid_configuration_names_every_bad_field() {
    let mut c = SimStageConfig::default();
    c.x.pzt.stroke_um = -3.0;
    c.y.mode.damping_ratio = f64::NAN;
    let errors = SimStage::new(c).unwrap_err();
    let text: Vec<String> = errors.iter().map(ToString::to_string).collect();
    assert_eq!(errors.len(), 2, "{text:?}");
    assert!(
        text[0].contains("stage.x.pzt.stroke_um") && text[0].contains("-3"),
        "{}",
        text[0]
    );
    assert!(
        text[1].contains("stage.y.mode.damping_ratio"),
        "{}",
        text[1]
    );
}
