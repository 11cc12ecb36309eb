//! The honest twin (issue 13): the simulated stack's loop runs counter-clockwise, the
//! plant is measured (never read from the stage's configuration), the detector leaves
//! healthy runs alone and trips unstable ones, and fits do not depend on the sample rate.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use piezo_workbench::control::safety::{Detector, SafetyConfig, TripReason, folded_hz};
use piezo_workbench::control::tuning::{analyse, gate};
use piezo_workbench::control::{
    ClosedLoop, Mode, PidGains, Shape, Trajectory, run_trajectory, trajectory,
};
use piezo_workbench::experiments::{hysteresis_loop, sweep};
use piezo_workbench::hysteresis::{BoucWenParams, Discretisation};
use piezo_workbench::identify::synth::synthetic_displacement_in;
use piezo_workbench::identify::{FitSettings, fit, problem_for};
use piezo_workbench::plant::PlantModel;
use piezo_workbench::session::Session;
use piezo_workbench::stage::{SimStage, SimStageConfig};

fn measure(config: &SimStageConfig) -> sweep::SweepResult {
    let mut stage = SimStage::new(config.clone()).unwrap();
    sweep::run(&mut stage, &sweep::SweepSettings::default()).unwrap()
}

/// A stage whose modes moved by ±10 % and whose damping halved.
fn perturbed(base: &SimStageConfig) -> SimStageConfig {
    let mut c = base.clone();
    c.x.mode.freq_hz *= 0.9;
    c.y.mode.freq_hz *= 1.1;
    c.rotation_mode.freq_hz *= 1.1;
    for m in [&mut c.x.mode, &mut c.y.mode, &mut c.rotation_mode] {
        m.damping_ratio *= 0.5;
    }
    c
}

fn check_modes_found(config: &SimStageConfig, plant: &PlantModel) {
    for (name, axis, own) in [
        ("x", &plant.x, &config.x.mode),
        ("y", &plant.y, &config.y.mode),
    ] {
        for want in [own, &config.rotation_mode] {
            let got = axis
                .modes
                .iter()
                .min_by(|a, b| {
                    (a.freq_hz - want.freq_hz)
                        .abs()
                        .total_cmp(&(b.freq_hz - want.freq_hz).abs())
                })
                .unwrap_or_else(|| panic!("{name}: no modes"));
            assert!(
                (got.freq_hz / want.freq_hz - 1.0).abs() < 0.01,
                "{name}: {got:?} vs {want:?}"
            );
            assert!(
                (got.damping_ratio / want.damping_ratio - 1.0).abs() < 0.2,
                "{name}: {got:?} vs {want:?}"
            );
        }
        assert!(
            axis.fit_rms_db < 0.5,
            "{name}: fit error {} dB",
            axis.fit_rms_db
        );
    }
}

#[test]
fn the_simulated_loop_runs_counter_clockwise_and_rests_at_zero() {
    let s = Session::paper_platform().unwrap();
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let r = hysteresis_loop::run(&mut stage, &hysteresis_loop::LoopSettings::default()).unwrap();
    assert_eq!(r.x.direction, "counter-clockwise", "{r:?}");
    assert_eq!(r.y.direction, "counter-clockwise", "{r:?}");
    // Conditioned and zeroed: at rest at 0 V the sensor reads 0 (within its noise).
    let mut fresh = SimStage::new(s.stage.clone()).unwrap();
    let m = piezo_workbench::stage::run_waveform(&mut fresh, &[0.0; 5000], &[0.0; 5000]).unwrap();
    let mean = m.x_um.iter().sum::<f64>() / m.len() as f64;
    assert!(mean.abs() < 0.005, "rest reading {mean} µm");
}

#[test]
fn the_sweep_finds_every_mode_on_the_default_and_a_perturbed_stage() {
    let s = Session::paper_platform().unwrap();
    for config in [s.stage.clone(), perturbed(&s.stage)] {
        let r = measure(&config);
        eprintln!("{:?} {:?}", r.modes_hz, r.coupling);
        check_modes_found(&config, &r.plant);
        assert!((r.coupling.x_to_y_pct - config.coupling_x_to_y_pct).abs() < 0.1);
        assert!((r.coupling.y_to_x_pct - config.coupling_y_to_x_pct).abs() < 0.1);
    }
}

#[test]
fn the_analysis_follows_the_measured_plant_not_the_stage_configuration() {
    let mut s = Session::paper_platform().unwrap();
    let before = analyse(
        &s.plant.as_ref().unwrap().x,
        &piezo_workbench::control::AxisDesign::pid(s.control.gains_x),
        s.control.control_rate_hz,
        300,
    );
    // Move the simulated stage's modes alone: the analysis does not move.
    s.stage = perturbed(&s.stage);
    let same = analyse(
        &s.plant.as_ref().unwrap().x,
        &piezo_workbench::control::AxisDesign::pid(s.control.gains_x),
        s.control.control_rate_hz,
        300,
    );
    // (Compared as text: a loop without a damping part has a NaN phase margin for it.)
    assert_eq!(format!("{before:?}"), format!("{same:?}"));
    // Re-measure: it follows the stage.
    s.plant = Some(measure(&s.stage).plant);
    let after = analyse(
        &s.plant.as_ref().unwrap().x,
        &piezo_workbench::control::AxisDesign::pid(s.control.gains_x),
        s.control.control_rate_hz,
        300,
    );
    assert!(
        (after.figures.gain_margin_db - before.figures.gain_margin_db).abs() > 1.0,
        "GM {} → {}",
        before.figures.gain_margin_db,
        after.figures.gain_margin_db
    );
    // Without a plant the gate says so.
    s.plant = None;
    assert!(gate(None, &s.control).is_err());
}

#[allow(clippy::too_many_arguments)]
fn run(
    config: &SimStageConfig,
    session: &Session,
    plant: &PlantModel,
    mode: Mode,
    gains: Option<PidGains>,
    rate_hz: f64,
    traj: &Trajectory,
    stroke: f64,
) -> (piezo_workbench::control::RunRecord, Option<f64>) {
    let mut control = session.control.clone();
    control.mode = mode;
    control.control_rate_hz = rate_hz;
    if let Some(g) = gains {
        control.gains_x = g;
        control.gains_y = g;
    }
    let mut stage = SimStage::new(config.clone()).unwrap();
    let models = [session.model.x.unwrap(), session.model.y.unwrap()];
    let mut lp = ClosedLoop::new(&mut stage, control, models).unwrap();
    lp.set_plant(Some(plant.clone()));
    let r = run_trajectory(&mut lp, traj, stroke);
    (r, lp.tripped_at_s())
}

#[test]
fn healthy_runs_never_trip() {
    let s = Session::paper_platform().unwrap();
    let travel = 47.0;
    let mut stages = vec![(s.stage.clone(), s.plant.clone().unwrap())];
    let mut light = s.stage.clone();
    for m in [
        &mut light.x.mode,
        &mut light.y.mode,
        &mut light.rotation_mode,
    ] {
        m.damping_ratio = 0.005;
    }
    let light_plant = measure(&light).plant;
    stages.push((light, light_plant));
    // Modes moved by ±10 % and damping halved, re-measured.
    let moved = perturbed(&s.stage);
    let moved_plant = measure(&moved).plant;
    stages.push((moved, moved_plant));
    use trajectory::Kind;
    let mut cases: Vec<(Kind, f64, f64)> = Vec::new();
    for f in [0.5, 2.0, 5.0, 10.0, 16.0, 25.0, 36.0, 50.0, 100.0] {
        cases.push((Kind::Sine, 48.0, f));
    }
    cases.push((Kind::Sine, 10.0, 180.0));
    for f in [1.0, 5.0, 16.0, 36.0] {
        cases.push((Kind::Circle, 40.0, f));
        cases.push((Kind::Spiral, 40.0, f));
    }
    for a in [5.0, 20.0, 40.0] {
        cases.push((Kind::Step, a, 1.0));
    }
    let mut runs = 0;
    for (config, plant) in &stages {
        for &(kind, a, f) in &cases {
            let cycles = (f * 0.6).clamp(1.0, 20.0);
            let traj = trajectory::standard(kind, a, Some(f), Some(cycles), travel).unwrap();
            for mode in Mode::ALL {
                let trips = run(config, &s, plant, mode, None, 10_000.0, &traj, a)
                    .0
                    .trips;
                assert!(
                    trips.is_empty(),
                    "{mode:?} on {kind:?} {a} µm {f} Hz (X mode {} Hz, ζ {}): {trips:?}",
                    config.x.mode.freq_hz,
                    config.x.mode.damping_ratio
                );
                runs += 1;
            }
        }
    }
    // A host loop over a link runs at 1 kHz (the workbench's cap): the modes sit near
    // its Nyquist frequency there. The session's gains, the default stage.
    let (config, plant) = &stages[0];
    for &(kind, a, f) in cases.iter().filter(|c| c.2 <= 10.0) {
        let cycles = (f * 0.6).clamp(1.0, 20.0);
        let traj = trajectory::standard(kind, a, Some(f), Some(cycles), travel).unwrap();
        for mode in [Mode::Feedback, Mode::Composite] {
            let trips = run(config, &s, plant, mode, None, 1_000.0, &traj, a)
                .0
                .trips;
            assert!(
                trips.is_empty(),
                "1 kHz loop, {mode:?} on {kind:?} {a} µm {f} Hz: {trips:?}"
            );
            runs += 1;
        }
    }
    eprintln!("{runs} healthy runs, none tripped");
}

/// The critical gain scale of the default gains at `rate_hz` (where the predicted gain
/// margin reaches 0 dB).
fn critical_scale(s: &Session, plant: &PlantModel, rate_hz: f64, base: PidGains) -> f64 {
    let mut control = s.control.clone();
    control.control_rate_hz = rate_hz;
    let a = analyse(
        &plant.x,
        &piezo_workbench::control::AxisDesign::pid(base),
        control.control_rate_hz,
        600,
    );
    10f64.powf(a.figures.gain_margin_db / 20.0)
}

fn scaled(g: PidGains, k: f64) -> PidGains {
    PidGains {
        kp_v_per_um: g.kp_v_per_um * k,
        ki_v_per_um_s: g.ki_v_per_um_s * k,
        ..g
    }
}

#[test]
fn unstable_and_marginal_gains_trip_within_50_ms_at_10_khz_and_250_hz() {
    let s = Session::paper_platform().unwrap();
    let plant = s.plant.clone().unwrap();
    let traj = Trajectory::new(
        Shape::Step {
            from_um: 20.0,
            to_um: 25.0,
            at_s: 0.1,
        },
        1.0,
    );
    let hold = Trajectory::new(
        Shape::Step {
            from_um: 20.0,
            to_um: 20.0,
            at_s: 0.1,
        },
        3.0,
    );
    for rate in [10_000.0, 250.0] {
        let base = if rate < 1000.0 {
            PidGains {
                kp_v_per_um: 0.002,
                ki_v_per_um_s: 6.0,
                ..s.control.gains_x
            }
        } else {
            s.control.gains_x
        };
        let crit = critical_scale(&s, &plant, rate, base);
        for (what, k) in [
            ("clearly unstable", 4.0 * crit),
            ("just past the margin", 1.25 * crit),
        ] {
            let gains = scaled(base, k);
            // The unstable loop is kicked by a 5 µm step; the marginal one holds 20 µm and
            // grows its oscillation out of the noise, so the latency measured is the
            // detector's own (after a reference step the detector waits for a decay span
            // before judging: up to 40 ms more, the price of telling a kicked healthy
            // loop's ringing from a growing one).
            let traj = if k > 2.0 * crit {
                traj.clone()
            } else {
                hold.clone()
            };
            let (record, at) = run(
                &s.stage,
                &s,
                &plant,
                Mode::Feedback,
                Some(gains),
                rate,
                &traj,
                5.0,
            );
            assert!(!record.trips.is_empty(), "{what} at {rate} Hz did not trip");
            let at = at.unwrap();
            // Onset: the first tick from which the X error, band-passed at the folded
            // mode the loop oscillates at (an independent filter, Q = 5), keeps exceeding
            // the amplitude the session tells the detector to tolerate (its
            // `resonance_rms_um` as a sine's peak) every half period for 10 ms: an
            // oscillation below that is, by the session's own setting, not a fault.
            let f_osc = plant
                .x
                .modes
                .iter()
                .map(|m| folded_hz(m.freq_hz, rate))
                .max_by(|a, b| {
                    let e = |f: f64| band_energy(&record.samples, f, rate);
                    e(*a).total_cmp(&e(*b))
                })
                .unwrap();
            let tolerated_um = std::f64::consts::SQRT_2 * s.control.safety.resonance_rms_um;
            // Never above the tolerated level before the trip: the detector caught it
            // before it showed.
            let onset = onset_s(&record.samples, f_osc, rate, tolerated_um, 0.01, at).unwrap_or(at);
            eprintln!(
                "{what} at {rate} Hz: {:?} at {at:.3} s, oscillation visible from {onset:.3} s ({f_osc:.0} Hz)",
                record.trips
            );
            assert!(
                at - onset < 0.05,
                "{what} at {rate} Hz: tripped {:.1} ms after the oscillation showed",
                (at - onset) * 1e3
            );
        }
    }
}

fn band_pass(samples: &[piezo_workbench::control::Sample], f: f64, rate: f64) -> Vec<f64> {
    let mut notch = piezo_workbench::filters::Biquad::notch(f, 0.1, 1.0 / rate);
    samples
        .iter()
        .map(|s| s.error_um[0] - notch.step(s.error_um[0]))
        .collect()
}

fn band_energy(samples: &[piezo_workbench::control::Sample], f: f64, rate: f64) -> f64 {
    band_pass(samples, f, rate).iter().map(|v| v * v).sum()
}

/// The first time from which |band-passed error| exceeds `level` at least once every
/// half period (plus a tick) for `hold_s`, or until the trip at `trip_s` (after which the
/// loop is open and the record shows only the ring-down).
fn onset_s(
    samples: &[piezo_workbench::control::Sample],
    f: f64,
    rate: f64,
    level: f64,
    hold_s: f64,
    trip_s: f64,
) -> Option<f64> {
    let b = band_pass(samples, f, rate);
    let gap = (0.5 * rate / f).ceil() as usize + 1;
    let need = (hold_s * rate).ceil() as usize;
    let end = samples
        .iter()
        .position(|s| s.t_s >= trip_s)
        .unwrap_or(samples.len());
    let above: Vec<usize> = (0..end).filter(|&i| b[i].abs() > level).collect();
    let mut start = *above.first()?;
    for w in above.windows(2) {
        if w[1] - w[0] > gap {
            start = w[1];
        } else if w[1] - start >= need {
            return Some(samples[start].t_s);
        }
    }
    // Above the level into the trip: it showed from `start` on.
    above
        .last()
        .filter(|&&last| end - last <= gap)
        .map(|_| samples[start].t_s)
}

/// Feeds the detector a synthetic record and returns when it tripped, s.
fn detector_trip(
    rate_hz: f64,
    plant: &PlantModel,
    record: impl Fn(f64) -> ([f64; 2], [f64; 2], [f64; 2], [f64; 2]),
    start_s: f64,
) -> Option<(f64, TripReason)> {
    let dt = 1.0 / rate_hz;
    let mut d = Detector::with_plant(SafetyConfig::default(), dt, Some(plant));
    for k in 0..(2.0 * rate_hz) as usize {
        let t = k as f64 * dt;
        let (r, y, u, u_fb) = record(t);
        if let Some(reason) = d.check(r, y, u, u_fb, (0.0, 150.0), true) {
            return Some((t - start_s, reason));
        }
    }
    None
}

#[test]
fn the_detector_catches_a_limit_cycle_and_rail_to_rail_cycling_within_50_ms() {
    let s = Session::paper_platform().unwrap();
    let plant = s.plant.clone().unwrap();
    let f_mode = plant.x.modes.last().unwrap().freq_hz;
    for rate in [10_000.0, 250.0] {
        // A constant-amplitude oscillation at the mode (as the loop samples it) from 0.5 s,
        // closed by the loop: the feedback voltage is what drives the plant there (its
        // size is 1 µm over the sampled plant's gain at the mode).
        let start = 0.5;
        let g = {
            let v = piezo_workbench::control::tuning::sampled_plant(&plant.x, f_mode, 1.0 / rate);
            v.0.hypot(v.1)
        };
        let cycle = |t: f64| {
            let (osc, drive) = if t >= start {
                let w = 2.0 * std::f64::consts::PI * f_mode * t;
                (w.sin(), -w.sin() / g)
            } else {
                (0.0, 0.0)
            };
            (
                [20.0, 20.0],
                [20.0 + osc, 20.0],
                [60.0 + drive, 60.0],
                [drive, 0.0],
            )
        };
        let (latency, reason) = detector_trip(rate, &plant, cycle, start).expect("no trip");
        eprintln!(
            "limit cycle at {rate} Hz: {reason} after {:.1} ms",
            latency * 1e3
        );
        assert!((0.0..0.05).contains(&latency), "{latency} s");
        // Rail-to-rail: the output flips between 0 and 150 V every 8 ms from 0.5 s.
        let rails = |t: f64| {
            let u = if t < start {
                60.0
            } else if ((t - start) / 0.008) as i64 % 2 == 0 {
                150.0
            } else {
                0.0
            };
            // The error stays small, so neither the saturation check (which needs a large
            // error) nor the band check sees it: only the rail-to-rail check can.
            ([20.0, 20.0], [20.0, 20.0], [u, 60.0], [u - 60.0, 0.0])
        };
        let (latency, reason) = detector_trip(rate, &plant, rails, start).expect("no trip");
        assert!(matches!(reason, TripReason::RailToRail { .. }), "{reason}");
        eprintln!(
            "rail to rail at {rate} Hz: {reason} after {:.1} ms",
            latency * 1e3
        );
        assert!((0.0..0.05).contains(&latency), "{latency} s");
        // A healthy forced response, the same amplitude in the reference: no trip.
        let forced = |t: f64| {
            let r = 20.0 + 1.0 * (2.0 * std::f64::consts::PI * f_mode * t).sin();
            (
                [r, 20.0],
                [20.0 + 0.5 * (r - 20.0), 20.0],
                [60.0, 60.0],
                [0.0, 0.0],
            )
        };
        assert!(detector_trip(rate, &plant, forced, 0.0).is_none());
        // Ringing at the mode that the loop did not make (the drive's or the stack's own
        // harmonics), answered by the feedback with |L| = 0.3 of it: no trip, however
        // long it lasts.
        let ring = |t: f64| {
            let w = 2.0 * std::f64::consts::PI * f_mode * t;
            (
                [20.0, 20.0],
                [20.0 + w.sin(), 20.0],
                [60.0, 60.0],
                [0.3 * w.sin() / g, 0.0],
            )
        };
        assert!(detector_trip(rate, &plant, ring, 0.0).is_none());
    }
}

/// The same excitation recorded at 1, 5 and 50 kHz fits to parameters within 1 % of each
/// other with the exact step; the paper's explicit step drifts with the rate.
#[test]
fn fitted_parameters_do_not_depend_on_the_sample_rate() {
    let truth = BoucWenParams {
        k_um_per_v: 0.45,
        alpha_um_per_v: -0.15,
        beta_per_v: 0.015,
        gamma_per_v: -0.005,
        n: 1.0,
        x0_um: -6.0,
    };
    let mut fits = Vec::new();
    for fs in [1_000.0, 5_000.0, 50_000.0] {
        let n = (4.0 * fs) as usize;
        let u: Vec<f64> = (0..n)
            .map(|i| 65.0 * (1.0 - (std::f64::consts::PI * i as f64 / fs).cos()))
            .collect();
        let x = synthetic_displacement_in(Discretisation::Exact, &truth, &u, 0.001, 3);
        let settings = FitSettings::default();
        let p = problem_for(&u, &x, &settings).unwrap();
        let r = fit(&p, &settings, &mut [], None).unwrap();
        eprintln!("{fs} Hz: {:?} rmse {}", r.params, r.rmse_um);
        fits.push(r.params);
    }
    for p in &fits[1..] {
        for (a, b, name) in [
            (p.k_um_per_v, fits[0].k_um_per_v, "k"),
            (p.alpha_um_per_v, fits[0].alpha_um_per_v, "alpha"),
            (p.beta_per_v, fits[0].beta_per_v, "beta"),
            (p.gamma_per_v, fits[0].gamma_per_v, "gamma"),
        ] {
            assert!((a / b - 1.0).abs() < 0.01, "{name}: {a} vs {b}");
        }
    }
}
