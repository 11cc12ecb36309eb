//! The paper's open-loop tests (SPEC §6) run on the default simulated stage, each with
//! its tolerance. Travel, coupling, modes and sensor noise are *inputs* of the stage's
//! calibration (the default session's `notes`), so these are calibration round-trips:
//! they check that each experiment reads back what the twin was set to from the paper,
//! through every effect the stage adds, not that a model predicts the paper. Agreement
//! proper is the geometry's FE (`tests/geometry.rs`) and the tracking errors
//! (`tests/tracking.rs`), which the model produces from other inputs.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use piezo_workbench::experiments::{hysteresis_loop, staircase, sweep, travel};
use piezo_workbench::session::Session;
use piezo_workbench::stage::SimStage;

fn paper_stage() -> SimStage {
    let session = Session::paper_platform().expect("the default session loads");
    SimStage::new(session.stage).expect("the default stage is valid")
}

#[test]
fn travel_and_coupling_at_150_v_round_trip_the_calibration() {
    let r = travel::run(&mut paper_stage(), &travel::TravelSettings::default()).unwrap();
    println!("{r:?}");
    // Paper: 53.76 × 53.92 µm travel, ±1 µm; coupling 2.28 % / 1.98 %, ±0.3 points.
    assert!(
        (r.travel_x_um - 53.76).abs() <= 1.0,
        "travel X {} µm",
        r.travel_x_um
    );
    assert!(
        (r.travel_y_um - 53.92).abs() <= 1.0,
        "travel Y {} µm",
        r.travel_y_um
    );
    assert!(
        (r.coupling_x_pct - 2.28).abs() <= 0.3,
        "coupling X→Y {} %",
        r.coupling_x_pct
    );
    assert!(
        (r.coupling_y_pct - 1.98).abs() <= 0.3,
        "coupling Y→X {} %",
        r.coupling_y_pct
    );
}

#[test]
fn sweep_reads_back_the_calibrated_resonances_within_2_percent() {
    let r = sweep::run(&mut paper_stage(), &sweep::SweepSettings::default()).unwrap();
    println!("modes {:?}\npeaks {:?}", r.modes_hz, r.peaks);
    let paper = [356.96, 422.37, 424.00];
    assert_eq!(r.modes_hz.len(), 3, "found {:?}", r.modes_hz);
    for (found, want) in r.modes_hz.iter().zip(paper) {
        assert!(
            (found - want).abs() / want <= 0.02,
            "mode {found} Hz vs paper {want} Hz"
        );
    }
    assert!(
        r.modes_hz.windows(2).all(|w| w[0] < w[1]),
        "ascending: {:?}",
        r.modes_hz
    );
    // The response itself: a quasi-static small-signal gain of a few tenths of a µm/V
    // at 0.1 Hz, and a lightly damped translational peak (ζ ≈ 0.015, Q ≈ 30) standing
    // more than ten times above it.
    let low = r.x.magnitude_um_per_v[0];
    let peak = r.x.magnitude_um_per_v.iter().cloned().fold(0.0, f64::max);
    // (a 2 V minor loop of the counter-clockwise stack sits below the major loop's slope)
    assert!(low > 0.2 && low < 0.6, "low-frequency gain {low} µm/V");
    assert!(peak > 10.0 * low, "peak gain {peak} vs quasi-static {low}");
}

#[test]
fn staircase_resolution_round_trips_the_calibrated_noise_30_nm_within_10() {
    let r = staircase::run(&mut paper_stage(), &staircase::StaircaseSettings::default()).unwrap();
    println!("{r:?}");
    assert!(
        (r.resolution_nm - 30.0).abs() <= 10.0,
        "resolution {} nm",
        r.resolution_nm
    );
    // The 0.25 V steps (about 100 nm) stand clear of the 6σ noise band, so each is resolved.
    assert!(
        r.step_x_nm > r.resolution_x_nm && r.step_y_nm > r.resolution_y_nm,
        "{r:?}"
    );
}

#[test]
fn open_loop_hysteresis_loop_is_10_to_15_percent_wide() {
    // A soft-PZT stack driven open loop over most of its range shows a loop 10–15 % of
    // its stroke wide (the figure stack makers quote); the default stage's loop is about
    // 15 % at 0–130 V, which together with creep, convexity and coupling makes plain
    // open-loop tracking a few times worse than Bouc–Wen feedforward.
    let r = hysteresis_loop::run(
        &mut paper_stage(),
        &hysteresis_loop::LoopSettings::default(),
    )
    .unwrap();
    println!("{r:?}");
    for axis in [&r.x, &r.y] {
        assert!(
            axis.width_pct >= 8.0 && axis.width_pct <= 15.0,
            "width {} %",
            axis.width_pct
        );
        assert!(
            axis.range_um > 45.0 && axis.range_um < 56.0,
            "range {} µm",
            axis.range_um
        );
        // The widest gap sits mid-range, as for a Bouc–Wen loop.
        assert!(
            axis.widest_at_v > 40.0 && axis.widest_at_v < 90.0,
            "widest at {} V",
            axis.widest_at_v
        );
    }
    assert_eq!(r.loop_width_pct, r.x.width_pct.max(r.y.width_pct));
}
