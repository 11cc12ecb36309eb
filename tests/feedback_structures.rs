//! Issue 15's feedback structures and auto-tuner: the tuner keeps its constraints on
//! every plant of the family (a property test over random plants, checked on a finer
//! grid than the tuner's own); each tuned structure measured in closed loop on the
//! simulated stage agrees with its prediction; no structure drives outside 0–150 V or
//! faster than the slew limit; and the loop tuned on the default stage stays stable,
//! unchanged, on a stage whose modes moved by −10 % and whose damping halved.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use piezo_workbench::control::autotune::{Family, TuneSettings, tune, tune_axis};
use piezo_workbench::control::response::{ResponseSettings, measure, mode_grid};
use piezo_workbench::control::tuning::PlantGrid;
use piezo_workbench::control::{ClosedLoop, ControlConfig, Mode, Structure};
use piezo_workbench::plant::{AxisPlant, PlantMode};
use piezo_workbench::session::Session;
use piezo_workbench::stage::SimStage;
use proptest::prelude::*;

/// The tuner's result for `structure` on the default session's measured plant.
fn tune_default(s: &Session, structure: Structure) -> piezo_workbench::control::autotune::Tuned {
    let settings = TuneSettings {
        structure,
        ..TuneSettings::default()
    };
    tune(
        s.plant.as_ref(),
        &s.control,
        &settings,
        &|| false,
        &mut |_| {},
    )
    .unwrap()
}

/// [`tune_default`] for each structure, computed once per test binary: the tests that
/// need a tuned loop share it (issue 30: the suite re-ran the same auto-tunes).
fn tuned_once(structure: Structure) -> &'static piezo_workbench::control::autotune::Tuned {
    static CACHE: [std::sync::OnceLock<piezo_workbench::control::autotune::Tuned>; 4] =
        [const { std::sync::OnceLock::new() }; 4];
    let i = Structure::ALL.iter().position(|s| *s == structure).unwrap();
    CACHE[i].get_or_init(|| tune_default(&Session::paper_platform().unwrap(), structure))
}

fn tuned(structure: Structure) -> (Session, ControlConfig) {
    let s = Session::paper_platform().unwrap();
    let t = tuned_once(structure);
    let mut control = s.control.clone();
    t.apply(&mut control);
    (s, control)
}

/// Measures `control`'s loop in closed loop on `stage`, with the session's models and
/// measured plant (the detector's bands and the fine grid across its modes).
fn measure_on(
    mut stage: SimStage,
    s: &Session,
    control: &ControlConfig,
) -> piezo_workbench::control::response::LoopResponse {
    let plant = s.plant.clone().unwrap();
    let mut lp = ClosedLoop::new(
        &mut stage,
        control.clone(),
        [s.model.x.unwrap(), s.model.y.unwrap()],
    )
    .unwrap();
    lp.set_plant(Some(plant.clone()));
    let settings = ResponseSettings {
        extra_freqs_hz: mode_grid(&plant.x, control.control_rate_hz, 15),
        ..ResponseSettings::default()
    };
    measure(&mut lp, &settings)
}

/// Tunes `structure` on the default session, measures it in closed loop on the
/// simulated stage, and compares with the prediction; returns the measured bandwidth
/// (Hz) and step.
fn measured_against_predicted(
    structure: Structure,
) -> (f64, piezo_workbench::control::metrics::StepMetrics) {
    let (s, mut control) = tuned(structure);
    control.mode = Mode::Feedback;
    let plant = s.plant.clone().unwrap();
    let predicted = piezo_workbench::control::tuning::analyse(
        &plant.x,
        &control.design(piezo_workbench::stage::Axis::X),
        control.control_rate_hz,
        400,
    );
    let r = measure_on(SimStage::new(s.stage.clone()).unwrap(), &s, &control);
    let step = r.step.expect("the step ran");
    println!(
        "{}: measured bandwidth {:.1} Hz, GM {:.1} dB, PM {:.1}°, Ms {:.2} dB, peak |T| {:.2} dB; step rise {:.2} ms, overshoot {:.1} %, settling {:.2} ms | predicted bandwidth {:.1} Hz, GM {:.1} dB, PM {:.1}°, Ms {:.2} dB",
        structure.name(),
        r.bandwidth_hz,
        r.gain_margin_db,
        r.phase_margin_deg,
        r.ms_db,
        r.peak_t_db,
        step.rise_time_s * 1e3,
        step.overshoot_pct,
        step.settling_time_s * 1e3,
        predicted.figures.bandwidth_hz,
        predicted.figures.gain_margin_db,
        predicted.figures.phase_margin_deg,
        predicted.figures.ms_db
    );
    assert!(r.trips.is_empty(), "{:?}", r.trips);
    assert!(
        (r.bandwidth_hz / predicted.figures.bandwidth_hz - 1.0).abs() < 0.10,
        "{}: bandwidth measured {} vs predicted {}",
        structure.name(),
        r.bandwidth_hz,
        predicted.figures.bandwidth_hz
    );
    assert!(
        (r.phase_margin_deg - predicted.figures.phase_margin_deg).abs() < 5.0,
        "{}: PM measured {} vs predicted {}",
        structure.name(),
        r.phase_margin_deg,
        predicted.figures.phase_margin_deg
    );
    assert!(
        (r.ms_db - predicted.figures.ms_db).abs() < 1.0,
        "{}: Ms measured {} vs predicted {}",
        structure.name(),
        r.ms_db,
        predicted.figures.ms_db
    );
    // The damping structures are designed for bandwidth: they must deliver it.
    if structure.damps() || structure == Structure::PidNotch {
        assert!(r.bandwidth_hz > 36.0, "{}", r.bandwidth_hz);
    }
    (r.bandwidth_hz, step)
}

/// Issue 15's step spec: a 5 µm step settles to 2 % within 5 ms, overshooting ≤ 5 %.
fn assert_step_meets_spec(step: &piezo_workbench::control::metrics::StepMetrics) {
    assert!(
        step.overshoot_pct <= 5.0 && step.settling_time_s <= 5e-3,
        "{step:?}"
    );
}

#[test]
fn pid_notch_measured_agrees_with_predicted() {
    let (_, step) = measured_against_predicted(Structure::PidNotch);
    // The tuner held the step spec on the model; the stage meets it too.
    assert_step_meets_spec(&step);
}

#[test]
fn irc_measured_agrees_with_predicted() {
    measured_against_predicted(Structure::Irc);
}

#[test]
fn ppf_measured_agrees_with_predicted() {
    let (bandwidth_hz, step) = measured_against_predicted(Structure::Ppf);
    // The best loop: issue 15's goals of ≥ 180 Hz and the step spec, on the stage.
    assert!(bandwidth_hz >= 180.0, "{bandwidth_hz}");
    assert_step_meets_spec(&step);
}

/// Every structure, on a 5 µm step and a 40 µm, 36 Hz sine: the drive stays within the
/// rails and within the slew limit at every tick.
#[test]
fn no_structure_drives_outside_the_rails_or_the_slew_limit() {
    use piezo_workbench::control::{Shape, Trajectory};
    for structure in Structure::ALL {
        let (s, mut control) = tuned(structure);
        for mode in [Mode::Feedback, Mode::Composite] {
            control.mode = mode;
            let dt = 1.0 / control.control_rate_hz;
            let max_step_v = control.slew_v_per_s * dt * (1.0 + 1e-9);
            let mut stage = SimStage::new(s.stage.clone()).unwrap();
            let mut lp = ClosedLoop::new(
                &mut stage,
                control.clone(),
                [s.model.x.unwrap(), s.model.y.unwrap()],
            )
            .unwrap();
            lp.set_plant(s.plant.clone());
            let step = Trajectory::new(
                Shape::Step {
                    from_um: 20.0,
                    to_um: 25.0,
                    at_s: 0.05,
                },
                1.0,
            );
            let sine = Trajectory::new(
                Shape::Sine {
                    offset_um: 5.0,
                    amplitude_um: 40.0,
                    freq_hz: 36.0,
                },
                7.0,
            );
            let mut last = [0.0f64; 2];
            for traj in [step, sine] {
                let n = (traj.duration_s() / dt) as usize;
                for i in 0..n {
                    let smp = lp.tick(traj.reference(i as f64 * dt));
                    for k in 0..2 {
                        let v = smp.voltage_v[k];
                        assert!(
                            (0.0..=150.0).contains(&v),
                            "{} {}: {v} V",
                            structure.name(),
                            mode.name()
                        );
                        assert!(
                            (v - last[k]).abs() <= max_step_v,
                            "{} {}: {} V in one tick",
                            structure.name(),
                            mode.name(),
                            v - last[k]
                        );
                        last[k] = v;
                    }
                }
            }
            assert!(
                lp.tripped().is_none(),
                "{} {}: {:?}",
                structure.name(),
                mode.name(),
                lp.tripped()
            );
        }
    }
}

/// The loop tuned on the default stage, run unchanged on a stage whose modes moved by
/// −10 % and whose damping halved: it stays stable (no trip over a step and a sine, and
/// a measured gain margin that is still positive). PPF is the representative case kept
/// in the suite (the closed-loop measurement takes seconds per structure); IRC and the
/// notches hold there too, and every goal after re-measuring is `bench --robustness`.
#[test]
fn the_default_tuned_loop_stays_stable_on_a_softer_less_damped_stage() {
    for structure in [Structure::Ppf] {
        let (s, mut control) = tuned(structure);
        control.mode = Mode::Feedback;
        let mut cfg = s.stage.clone();
        for m in [&mut cfg.x.mode, &mut cfg.y.mode, &mut cfg.rotation_mode] {
            m.freq_hz *= 0.9;
            m.damping_ratio *= 0.5;
        }
        // The detector knows only what was measured (on the default stage).
        let r = measure_on(SimStage::new(cfg).unwrap(), &s, &control);
        println!(
            "{} unchanged on modes ×0.9, damping ×0.5: bandwidth {:.1} Hz, GM {:.1} dB, PM {:.1}°, Ms {:.2} dB",
            structure.name(),
            r.bandwidth_hz,
            r.gain_margin_db,
            r.phase_margin_deg,
            r.ms_db
        );
        assert!(r.trips.is_empty(), "{}: {:?}", structure.name(), r.trips);
        assert!(r.gain_margin_db > 3.0, "{}: {r:?}", structure.name());
        assert!(r.phase_margin_deg > 30.0, "{}: {r:?}", structure.name());
    }
}

fn random_plant() -> impl Strategy<Value = AxisPlant> {
    (
        0.1f64..1.0,
        150.0f64..900.0,
        0.005f64..0.05,
        0.0f64..1e-4,
        1.05f64..1.5,
    )
        .prop_map(|(g0, f1, zeta, delay, ratio)| {
            // Two modes: a weak one below the main one, as on a stage with a carrier
            // rotation.
            let weak = 0.06 * g0;
            AxisPlant {
                dc_gain_um_per_v: g0,
                feedthrough_um_per_v: 0.01 * g0,
                modes: vec![
                    PlantMode {
                        freq_hz: f1,
                        damping_ratio: zeta * 0.8,
                        residue_um_per_v: weak,
                    },
                    PlantMode {
                        freq_hz: f1 * ratio,
                        damping_ratio: zeta,
                        residue_um_per_v: 0.93 * g0,
                    },
                ],
                delay_s: delay,
                fit_rms_db: 0.0,
                measured: Default::default(),
            }
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 4, .. ProptestConfig::default() })]

    /// Whatever the plant, a design the tuner returns meets its constraints on every
    /// plant of the family, read on a grid finer than the tuner's own.
    #[test]
    fn the_tuner_keeps_its_constraints_on_random_plants(
        plant in random_plant(),
        which in 0usize..4,
    ) {
        let structure = Structure::ALL[which];
        let settings = TuneSettings {
            structure,
            starts: 4,
            evaluations_per_start: 120,
            // The margins are what this test is about (the step has tests of its own).
            step: None,
            ..TuneSettings::default()
        };
        let r = tune_axis("X", &plant, 10_000.0, &settings, &|| false, &mut |_| {});
        let Ok(t) = r else {
            // Infeasible is an honest answer; it must say what it missed.
            let e = r.unwrap_err().to_string();
            prop_assert!(e.contains("misses") || e.contains("mode"), "{}", e);
            return Ok(());
        };
        let c = settings.constraints;
        let f = Family::default();
        // On the measured plant, the physical loop's margins.
        let nominal = PlantGrid::new(&plant, 10_000.0, 800, 240).analyse(&t.design).figures;
        let input = nominal.plant_input;
        let pm = if input.phase_margin_deg.is_nan() { 180.0 } else { input.phase_margin_deg };
        prop_assert!(input.gain_margin_db >= c.gain_margin_db - 0.3, "{} GM {}", structure.name(), input.gain_margin_db);
        prop_assert!(pm >= c.phase_margin_deg - 1.5, "{} PM {}", structure.name(), pm);
        prop_assert!(input.ms_db <= c.ms_db + 0.15, "{} Ms {}", structure.name(), input.ms_db);
        // On every member, at the span's ends and its middle: stable, Ms bounded.
        let spreads = [1.0 - f.freq_spread, 1.0, 1.0 + f.freq_spread];
        for zs in [f.damping_scale.0, 1.0, f.damping_scale.1] {
            for s0 in spreads {
                for s1 in spreads {
                    for g in [f.dc_gain_span.0, 1.0, f.dc_gain_span.1] {
                        let mut p = plant.clone();
                        p.dc_gain_um_per_v *= g;
                        p.feedthrough_um_per_v *= g;
                        p.modes[0].freq_hz *= s0;
                        p.modes[1].freq_hz *= s1;
                        for m in &mut p.modes {
                            m.damping_ratio *= zs;
                            m.residue_um_per_v *= g;
                        }
                        let a = PlantGrid::new(&p, 10_000.0, 800, 240).analyse(&t.design).figures;
                        let at = format!("{} on ×{s0}/×{s1}, ζ×{zs}, gain ×{g}", structure.name());
                        prop_assert!(a.stable, "unstable: {at}");
                        prop_assert!(a.plant_input.ms_db <= c.family_ms_db + 0.15, "Ms {} {at}", a.plant_input.ms_db);
                    }
                }
            }
        }
    }
}

/// The tuner is deterministic: the same plant and settings give the same design, figure
/// for figure (here on a one-start search, which costs a tenth of the default's), and
/// the default design names the constraint that stopped it and meets the step spec.
#[test]
fn tuning_twice_gives_the_same_design() {
    let s = Session::paper_platform().unwrap();
    let short = TuneSettings {
        structure: Structure::Ppf,
        starts: 1,
        evaluations_per_start: 80,
        ..TuneSettings::default()
    };
    let run = || tune(s.plant.as_ref(), &s.control, &short, &|| false, &mut |_| {});
    let (b, c) = (run(), run());
    match (&b, &c) {
        (Ok(b), Ok(c)) => {
            for k in 0..2 {
                assert_eq!(b.axes[k].design, c.axes[k].design);
                assert_eq!(b.axes[k].active_constraint, c.axes[k].active_constraint);
                assert_eq!(b.axes[k].evaluations, c.axes[k].evaluations);
            }
        }
        (Err(b), Err(c)) => assert_eq!(b.to_string(), c.to_string()),
        _ => panic!("one run found a design, the other did not: {b:?} / {c:?}"),
    }
    let a = tuned_once(Structure::Ppf);
    for k in 0..2 {
        assert!(!a.axes[k].active_constraint.is_empty());
        let step = a.axes[k].step.expect("a step prediction");
        assert!(step.meets_spec, "{step:?}");
    }
}
