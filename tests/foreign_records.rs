//! Records the workbench did not write (issue 29): sweeps made by an independent
//! implementation (the Bouc–Wen ODE integrated by RK4 in 16 sub-steps a sample, with u
//! linear between samples), each beginning in a different state, with the truth beside
//! each. Copied from `shared/records/` into `tests/data/records/` so that a fresh clone
//! has them. The fit must find the state at the first sample instead of assuming one.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use piezo_workbench::identify::problem::FreeParams;
use piezo_workbench::identify::{FitResult, FitSettings, InitialState, fit, problem_for};
use piezo_workbench::sweep::{ImportOptions, import};

fn record(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/records")
        .join(name)
}

/// The truth file beside a record.
struct Truth {
    k: f64,
    alpha: f64,
    beta: f64,
    gamma: f64,
    h0_um: f64,
    x0_um: f64,
    sigma_um: f64,
}

fn truth(name: &str) -> Truth {
    let text = std::fs::read_to_string(record(&format!("{name}.truth.json"))).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let f = |path: &[&str]| {
        path.iter()
            .fold(&v, |v, k| &v[*k])
            .as_f64()
            .unwrap_or_else(|| panic!("{name}: no {path:?}"))
    };
    Truth {
        k: f(&["params", "k"]),
        alpha: f(&["params", "alpha"]),
        beta: f(&["params", "beta"]),
        gamma: f(&["params", "gamma"]),
        h0_um: f(&["h0_um"]),
        x0_um: f(&["x0_um"]),
        sigma_um: f(&["sigma_um"]),
    }
}

fn fit_record(name: &str, initial: InitialState, seed: u64) -> FitResult {
    let sweep = import(&record(&format!("{name}.csv")), &ImportOptions::default()).unwrap();
    let r = sweep.x.as_ref().expect("an X record");
    let settings = FitSettings {
        seed,
        free: FreeParams {
            initial,
            ..FreeParams::default()
        },
        ..FitSettings::default()
    };
    let problem = problem_for(&r.voltage_v, &r.displacement_um, &settings).unwrap();
    fit(&problem, &settings, &mut [], None).unwrap()
}

/// Issue 29's must-show for one record, seed 1: RMSE ≤ 1.05 σ; k and α within 2 % of the
/// truth, β and γ within 10 %, h0 within 5 % of the range the model can reach; the truth
/// inside 3 standard errors of every searched parameter.
fn check(name: &str) {
    let t = truth(name);
    let r = fit_record(name, InitialState::Free, 1);
    let p = r.params;
    let unc = r
        .uncertainty
        .as_ref()
        .expect("a refined fit has its errors");
    let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
    let range = r.h0_range_um.1 - r.h0_range_um.0;
    println!(
        "{name}: rmse/σ {:.4}; k {:.5} ({:.2} %), α {:.5} ({:.2} %), β {:.6} ({:.2} %), γ {:.6} ({:.2} %), h0 {:.4} vs {:.4} ({:.2} % of {range:.2}), x0 {:.4}; lag {}, N_eff {:.0}; {:?}",
        r.rmse_um / t.sigma_um,
        p.k_um_per_v,
        100.0 * rel(p.k_um_per_v, t.k),
        p.alpha_um_per_v,
        100.0 * rel(p.alpha_um_per_v, t.alpha),
        p.beta_per_v,
        100.0 * rel(p.beta_per_v, t.beta),
        p.gamma_per_v,
        100.0 * rel(p.gamma_per_v, t.gamma),
        r.h0_um,
        t.h0_um,
        100.0 * (r.h0_um - t.h0_um).abs() / range,
        p.x0_um,
        unc.hac_lag,
        unc.effective_samples,
        unc.warnings,
    );
    assert!(
        r.rmse_um <= 1.05 * t.sigma_um,
        "{name}: RMSE {} µm",
        r.rmse_um
    );
    assert!(rel(p.k_um_per_v, t.k) < 0.02, "{name}: k {}", p.k_um_per_v);
    assert!(
        rel(p.alpha_um_per_v, t.alpha) < 0.02,
        "{name}: α {}",
        p.alpha_um_per_v
    );
    assert!(
        rel(p.beta_per_v, t.beta) < 0.10,
        "{name}: β {}",
        p.beta_per_v
    );
    assert!(
        rel(p.gamma_per_v, t.gamma) < 0.10,
        "{name}: γ {}",
        p.gamma_per_v
    );
    assert!(range.is_finite() && range > 0.0, "{name}: range {range}");
    assert!(
        (r.h0_um - t.h0_um).abs() < 0.05 * range,
        "{name}: h0 {} vs {}",
        r.h0_um,
        t.h0_um
    );
    let truths = [
        ("k", t.k),
        ("alpha", t.alpha),
        ("beta", t.beta),
        ("gamma", t.gamma),
        ("x0", t.x0_um),
        ("h0", t.h0_um),
    ];
    let values = [
        p.k_um_per_v,
        p.alpha_um_per_v,
        p.beta_per_v,
        p.gamma_per_v,
        p.x0_um,
        r.h0_um,
    ];
    for (j, (n, v)) in truths.iter().enumerate() {
        let i = unc.names.iter().position(|m| m == n).unwrap();
        let z = (values[j] - v) / unc.std_err[i];
        assert!(
            z.abs() < 3.0,
            "{name}: {n} is {z:.2} standard errors from the truth"
        );
    }
    assert!(
        r.bound_warnings.is_empty(),
        "{name}: {:?}",
        r.bound_warnings
    );
}

#[test]
fn a_virgin_stack_is_fitted_from_the_state_it_starts_in() {
    check("virgin-triangle");
}

#[test]
fn a_bipolar_record_after_rest_is_fitted_from_the_state_it_starts_in() {
    check("bipolar-sine");
}

#[test]
fn a_record_cut_mid_branch_is_fitted_from_the_state_it_starts_in() {
    check("midcycle-multisine");
}

/// The conventions a user can still choose: assuming rest on the virgin record is right
/// (and reaches the noise floor), assuming the conditioned start there is wrong and shows.
#[test]
fn an_assumed_start_fits_where_it_is_true_and_shows_where_it_is_not() {
    let t = truth("virgin-triangle");
    let rest = fit_record("virgin-triangle", InitialState::Rest, 1);
    assert_eq!(rest.h0_um, 0.0);
    assert!(rest.rmse_um <= 1.05 * t.sigma_um, "rest: {}", rest.rmse_um);
    let conditioned = fit_record("virgin-triangle", InitialState::Conditioned, 1);
    assert!(
        conditioned.rmse_um > 3.0 * t.sigma_um,
        "conditioned: {}",
        conditioned.rmse_um
    );
}

/// A record of our own that no fit was tuned on, made without the project's model code:
/// the n = 1 ODE integrated by RK4 (16 sub-steps a sample, u linear between samples), a
/// clockwise loop (α > 0, unlike the shared records), a two-tone drive at 8 kHz, begun
/// after a virgin ramp to the drive's first voltage and 1.3 s of the same drive.
#[test]
fn a_two_tone_record_made_by_rk4_after_a_history_is_fitted_from_the_state_it_starts_in() {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let (k, alpha, beta, gamma, x0, sigma) = (0.28, 0.07, 0.009, 0.002, -0.3, 0.015);
    let fs = 8_000.0;
    let drive = |t: f64| {
        70.0 + 45.0 * (2.0 * std::f64::consts::PI * 0.7 * t).sin()
            + 20.0 * (2.0 * std::f64::consts::PI * 3.1 * t + 1.0).sin()
    };
    let dh = |h: f64, du_dt: f64| alpha * du_dt - beta * du_dt.abs() * h - gamma * du_dt * h.abs();
    let mut h = 0.0;
    let step = |h: &mut f64, u0: f64, u1: f64| {
        let m = 16;
        let rate = (u1 - u0) * fs; // du/dt, constant over the sample
        let dt = 1.0 / (fs * m as f64);
        for _ in 0..m {
            let k1 = dh(*h, rate);
            let k2 = dh(*h + 0.5 * dt * k1, rate);
            let k3 = dh(*h + 0.5 * dt * k2, rate);
            let k4 = dh(*h + dt * k3, rate);
            *h += dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
        }
    };
    // The virgin ramp to the first voltage, in 2000 samples, then 1.3 s of the drive.
    let t_pre = -1.3;
    let u_start = drive(t_pre);
    for i in 0..2000 {
        let (a, b) = (
            u_start * i as f64 / 2000.0,
            u_start * (i + 1) as f64 / 2000.0,
        );
        step(&mut h, a, b);
    }
    let pre = (1.3 * fs) as usize;
    for i in 0..pre {
        let t = t_pre + i as f64 / fs;
        step(&mut h, drive(t), drive(t + 1.0 / fs));
    }
    let h0_truth = h;
    let n = (4.0 * fs) as usize;
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(2029);
    let noise = Normal::new(0.0, sigma).unwrap();
    let mut u = Vec::with_capacity(n);
    let mut x = Vec::with_capacity(n);
    for i in 0..n {
        let t = i as f64 / fs;
        if i > 0 {
            step(&mut h, drive(t - 1.0 / fs), drive(t));
        }
        u.push(drive(t));
        x.push(k * drive(t) + h + x0 + noise.sample(&mut rng));
    }
    let settings = FitSettings::default();
    let problem = problem_for(&u, &x, &settings).unwrap();
    let r = fit(&problem, &settings, &mut [], None).unwrap();
    let p = r.params;
    let range = r.h0_range_um.1 - r.h0_range_um.0;
    println!(
        "own RK4 record: rmse/σ {:.4}, {p:?}, h0 {:.4} vs {h0_truth:.4} (range {range:.3}), {:?}",
        r.rmse_um / sigma,
        r.h0_um,
        r.bound_warnings
    );
    let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
    assert!(r.rmse_um <= 1.05 * sigma, "RMSE {} µm", r.rmse_um);
    assert!(
        rel(p.k_um_per_v, k) < 0.02 && rel(p.alpha_um_per_v, alpha) < 0.02,
        "{p:?}"
    );
    assert!(
        rel(p.beta_per_v, beta) < 0.10 && rel(p.gamma_per_v, gamma) < 0.10,
        "{p:?}"
    );
    assert!((r.h0_um - h0_truth).abs() < 0.05 * range, "h0 {}", r.h0_um);
    assert!(
        h0_truth.abs() > 0.05 * range,
        "the record does not start near rest: {h0_truth}"
    );
}

/// `not-bouc-wen.csv` is an asymmetric Prandtl–Ishlinskii material with creep (issue 29):
/// no Bouc–Wen reproduces it. Every class is fitted; the best richer class must leave at
/// least 30 % less than classic Bouc–Wen. Then each class's inverse drives a 40 µm,
/// 0.5 Hz sine (feedforward alone) on a quasi-static stage whose hysteresis is the
/// record's own class (a Prandtl–Ishlinskii on the truth's grid), through the same loop
/// `track` runs.
#[test]
fn the_non_bouc_wen_record_is_fitted_better_by_a_richer_class_and_its_inverse_tracks_better() {
    use piezo_workbench::control::trajectory::{Kind, standard};
    use piezo_workbench::control::{ClosedLoop, Mode, run_trajectory};
    use piezo_workbench::hysteresis::class::HysteresisClass;
    use piezo_workbench::identify::classes::compare;
    use piezo_workbench::session::Session;
    use piezo_workbench::stage::hysteretic::HystereticStage;

    let sweep = import(&record("not-bouc-wen.csv"), &ImportOptions::default()).unwrap();
    let r = sweep.x.as_ref().unwrap();
    let fits = compare(&r.voltage_v, &r.displacement_um, &FitSettings::default()).unwrap();
    for f in &fits {
        println!(
            "{:22} rmse {:.4} µm, {} parameters, {:.0} ms",
            f.class().name(),
            f.rmse_um(),
            f.parameter_count(),
            f.wall_s() * 1e3
        );
    }
    let rmse = |c: HysteresisClass| fits.iter().find(|f| f.class() == c).unwrap().rmse_um();
    let bw = rmse(HysteresisClass::BoucWen);
    let best =
        rmse(HysteresisClass::AsymmetricBoucWen).min(rmse(HysteresisClass::PrandtlIshlinskii));
    assert!(
        best <= 0.7 * bw,
        "best richer {best} µm vs Bouc–Wen {bw} µm"
    );

    // The stage: the record's class on the grid its truth file names (plays at 10, 20, …
    // 110 V, r = 0 being the linear term), fitted to the record — not the model the
    // Prandtl–Ishlinskii class fits (its twelve plays sit at multiples of 140/13 V), so
    // that no inverse is the stage's own.
    let grid: Vec<f64> = (1..=11).map(|i| 10.0 * i as f64).collect();
    let (stage_model, stage_rmse) = piezo_workbench::identify::prandtl_ishlinskii::PiProblem::new(
        &r.voltage_v,
        &r.displacement_um,
        InitialState::Rest,
    )
    .unwrap()
    .with_thresholds(grid)
    .solve_at_start()
    .unwrap();
    println!("stage: plays at 10…110 V, {stage_rmse:.4} µm on the record");
    let truth =
        piezo_workbench::hysteresis::class::ClassModel::PrandtlIshlinskii { model: stage_model };
    let bouc_wen = match &fits[0] {
        piezo_workbench::identify::classes::ClassFit::BoucWen(r) => r.params,
        _ => unreachable!(),
    };
    let session = Session::paper_platform().unwrap();
    let mut config = session.control.clone();
    config.mode = Mode::Feedforward;
    let track = |class: Option<HysteresisClass>| {
        let stage = HystereticStage::new(
            [truth.clone(), truth.clone()],
            (0.0, 150.0),
            50_000.0,
            0.01,
            1,
        );
        let mut lp = ClosedLoop::new(stage, config.clone(), [bouc_wen; 2]).unwrap();
        let model = class.and_then(|c| fits.iter().find(|f| f.class() == c).unwrap().class_model());
        lp.set_class_models([model.clone(), model]);
        let travel =
            piezo_workbench::control::controller::common_travel_um(&[bouc_wen; 2], 150.0).unwrap();
        // 40 µm: from the conditioned rest this material reaches about 45 µm at 150 V, so
        // a 48 µm sine clips at its top whatever the inverse.
        let mut t = standard(Kind::Sine, 40.0, Some(0.5), Some(1.0), travel).unwrap();
        t.axes = piezo_workbench::control::trajectory::Axes::X;
        run_trajectory(&mut lp, &t, 40.0).metrics
    };
    let m_bw = track(None);
    let m_asym = track(Some(HysteresisClass::AsymmetricBoucWen));
    let m_pi = track(Some(HysteresisClass::PrandtlIshlinskii));
    for (name, m) in [
        ("bouc-wen", &m_bw),
        ("asymmetric-bouc-wen", &m_asym),
        ("prandtl-ishlinskii", &m_pi),
    ] {
        println!(
            "ff with the {name:20} inverse: rms {:.4} µm, max {:.4} µm",
            m.rms_err_x_um, m.max_err_x_um
        );
    }
    assert!(
        m_pi.rms_err_x_um < 0.2 * m_bw.rms_err_x_um,
        "{m_pi:?} vs {m_bw:?}"
    );
    assert!(
        m_asym.rms_err_x_um < m_bw.rms_err_x_um,
        "{m_asym:?} vs {m_bw:?}"
    );
}
