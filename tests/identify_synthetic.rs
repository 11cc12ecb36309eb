//! HGAPSO on synthetic sweeps with known parameters (issue 4's "must show"): four
//! parameter sets across the search box, three input shapes including nested minor
//! loops, 40 000 samples, σ = 10 nm, five seeds each.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::f64::consts::PI;

use piezo_workbench::hysteresis::BoucWenParams;
use piezo_workbench::identify::synth::synthetic_displacement;
use piezo_workbench::identify::{FitSettings, Method, Problem, fit, problem_for};

const N: usize = 40_000;
const SIGMA_UM: f64 = 0.01;

fn bw(k: f64, alpha: f64, beta: f64, gamma: f64) -> BoucWenParams {
    BoucWenParams {
        k_um_per_v: k,
        alpha_um_per_v: alpha,
        beta_per_v: beta,
        gamma_per_v: gamma,
        n: 1.0,
        x0_um: 0.0,
    }
}

/// 0–130 V raised cosine, two cycles.
fn cosine() -> Vec<f64> {
    (0..N)
        .map(|i| 65.0 * (1.0 - (2.0 * PI * 2.0 * i as f64 / N as f64).cos()))
        .collect()
}

/// A large cycle with minor loops riding on it: nested loops.
fn nested() -> Vec<f64> {
    (0..N)
        .map(|i| {
            let t = i as f64 / N as f64;
            let major = 55.0 * (1.0 - (2.0 * PI * 1.5 * t).cos());
            let minor = 10.0 * (2.0 * PI * 9.0 * t).sin() * (PI * t).sin();
            (major + minor + 10.0).clamp(0.0, 150.0)
        })
        .collect()
}

/// A triangle whose amplitude falls cycle by cycle (first-order reversal curves).
fn decaying_triangle() -> Vec<f64> {
    (0..N)
        .map(|i| {
            let t = i as f64 / N as f64 * 5.0;
            let amp = 140.0 * (1.0 - 0.15 * t.floor());
            let frac = t.fract();
            amp * if frac < 0.5 {
                2.0 * frac
            } else {
                2.0 - 2.0 * frac
            }
        })
        .collect()
}

fn check(truth: BoucWenParams, u: &[f64], label: &str) {
    for seed in 1..=5u64 {
        let x = synthetic_displacement(&truth, u, SIGMA_UM, 1000 + seed);
        let settings = FitSettings {
            seed,
            ..FitSettings::default()
        };
        let problem = problem_for(u, &x, &settings).unwrap();
        let r = fit(&problem, &settings, &mut [], None).unwrap();
        let p = r.params;
        let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
        println!(
            "{label} seed {seed}: rmse {:.4} σ, k {:.5} α {:.5} β {:.5} γ {:.5}, {} evals, {:.3} s",
            r.rmse_um / SIGMA_UM,
            p.k_um_per_v,
            p.alpha_um_per_v,
            p.beta_per_v,
            p.gamma_per_v,
            r.evaluations,
            r.wall_s
        );
        assert!(
            r.rmse_um <= 1.05 * SIGMA_UM,
            "{label} seed {seed}: RMSE {} µm",
            r.rmse_um
        );
        assert!(
            rel(p.k_um_per_v, truth.k_um_per_v) <= 0.02,
            "{label} seed {seed}: k {p:?}"
        );
        assert!(
            rel(p.alpha_um_per_v, truth.alpha_um_per_v) <= 0.02,
            "{label} seed {seed}: α {p:?}"
        );
        assert!(
            rel(p.beta_per_v, truth.beta_per_v) <= 0.10,
            "{label} seed {seed}: β {p:?}"
        );
        assert!(
            rel(p.gamma_per_v, truth.gamma_per_v) <= 0.10,
            "{label} seed {seed}: γ {p:?}"
        );
    }
}

#[test]
fn hgapso_recovers_the_reference_parameters_on_a_cosine_sweep() {
    check(BoucWenParams::REFERENCE, &cosine(), "reference/cosine");
}

#[test]
fn hgapso_recovers_a_wide_loop_on_nested_minor_loops() {
    check(bw(0.32, 0.12, 0.015, 0.005), &nested(), "wide/nested");
}

#[test]
fn hgapso_recovers_a_narrow_loop_with_negative_gamma_on_a_decaying_triangle() {
    check(
        bw(0.5, 0.03, 0.02, -0.01),
        &decaying_triangle(),
        "narrow/triangle",
    );
}

#[test]
fn hgapso_recovers_a_counter_clockwise_loop_with_negative_alpha() {
    check(bw(0.45, -0.08, 0.012, -0.006), &nested(), "ccw/nested");
}

#[test]
fn the_same_seed_gives_the_same_fit_whatever_the_thread_count() {
    let u = cosine();
    let x = synthetic_displacement(&BoucWenParams::REFERENCE, &u, SIGMA_UM, 5);
    let settings = FitSettings {
        seed: 9,
        ..FitSettings::default()
    };
    let problem = problem_for(&u, &x, &settings).unwrap();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| fit(&problem, &settings, &mut [], None).unwrap())
    };
    let one = run(1);
    let three = run(3);
    assert_eq!(one.params, three.params);
    assert_eq!(one.evaluations, three.evaluations);
    assert_eq!(one.history, three.history);
    // A different seed takes a different path (the fitted model may agree closely).
    let other = fit(
        &problem,
        &FitSettings {
            seed: 10,
            ..settings.clone()
        },
        &mut [],
        None,
    )
    .unwrap();
    assert_ne!(one.history, other.history);
}

#[test]
fn every_method_runs_and_hgapso_is_not_worse_than_plain_ga_and_pso_on_the_same_budget() {
    let u = nested();
    let x = synthetic_displacement(&bw(0.32, 0.12, 0.015, 0.005), &u, SIGMA_UM, 77);
    // Global search only, so the comparison is of the optimisers themselves; the budget
    // is the same number of cost evaluations (HGAPSO evaluates 1.25 × its swarm per
    // generation, so it gets fewer generations).
    let budget = 3000;
    let mut finals = Vec::new();
    for method in Method::ALL {
        let per_gen = if method == Method::Hgapso { 60 } else { 48 };
        let mut total = 0.0;
        for seed in 1..=5 {
            let settings = FitSettings {
                method,
                seed,
                refine: false,
                stop: piezo_workbench::identify::StopRules {
                    max_generations: (budget - 48) / per_gen,
                    stall_generations: usize::MAX,
                    ..FitSettings::default().stop
                },
                ..FitSettings::default()
            };
            let problem = problem_for(&u, &x, &settings).unwrap();
            let r = fit(&problem, &settings, &mut [], None).unwrap();
            assert!(
                r.evaluations <= budget,
                "{} used {}",
                method.name(),
                r.evaluations
            );
            total += r.rmse_um.ln();
        }
        let geo_mean = (total / 5.0).exp();
        println!(
            "{}: geometric-mean final cost {:.4} σ",
            method.name(),
            geo_mean / SIGMA_UM
        );
        finals.push((method, geo_mean));
    }
    let cost = |m: Method| finals.iter().find(|(k, _)| *k == m).unwrap().1;
    assert!(cost(Method::Hgapso) <= cost(Method::Ga), "{finals:?}");
    assert!(cost(Method::Hgapso) <= cost(Method::Pso), "{finals:?}");
}

/// Issue 18: the default fit (a short global search, then Levenberg–Marquardt raced from
/// its finalists) reaches J < 1.05σ on the reference sweep from every seed, including
/// seed 17, whose best point after 8 generations sits in a poorer basin at a bound of β
/// (0.56 µm) and which LM from that point alone did not leave.
#[test]
fn the_default_fit_reaches_the_noise_floor_from_every_seed() {
    let (u, x) = piezo_workbench::identify::synth::reference_sweep();
    let mut worst: (f64, u64) = (0.0, 0);
    for seed in 1..=20 {
        let settings = FitSettings {
            seed,
            ..FitSettings::default()
        };
        let problem = problem_for(&u, &x, &settings).unwrap();
        let r = fit(&problem, &settings, &mut [], None).unwrap();
        let over_sigma = r.rmse_um / 0.01;
        if over_sigma > worst.0 {
            worst = (over_sigma, seed);
        }
    }
    assert!(worst.0 < 1.05, "seed {}: J = {:.3} σ", worst.1, worst.0);
}

/// The search box is where the search starts, not a wall (issue 29). A stack whose loop
/// closes within a few volts (β = 0.25 /V, against the default box's 20/U = 0.15 /V for
/// this 130 V record) has its best point outside the default box. The fit says that β
/// ended on its upper bound, widens the box, and reaches the noise floor;
/// `--strict-bounds` keeps the wall and says where the best point stuck.
#[test]
fn a_best_point_outside_the_default_box_is_named_and_reached_by_widening_it() {
    let truth = bw(0.36, 0.3, 0.25, 0.05);
    let u = cosine();
    let x = synthetic_displacement(&truth, &u, SIGMA_UM, 4242);
    let settings = FitSettings::default();
    let problem = problem_for(&u, &x, &settings).unwrap();
    let beta_upper = problem.bounds().upper()[2];
    assert!(
        beta_upper < truth.beta_per_v,
        "the default box holds β: {beta_upper}"
    );
    let r = fit(&problem, &settings, &mut [], None).unwrap();
    println!(
        "widened: {:?}; rmse {} µm; {:?}",
        r.bound_warnings, r.rmse_um, r.params
    );
    assert!(
        r.bound_warnings
            .iter()
            .any(|w| w.starts_with("beta ended on its upper bound")),
        "{:?}",
        r.bound_warnings
    );
    assert!(
        r.rmse_um <= 1.05 * SIGMA_UM,
        "widened fit: {} µm",
        r.rmse_um
    );
    assert!(
        (r.params.beta_per_v / truth.beta_per_v - 1.0).abs() < 0.1,
        "{:?}",
        r.params
    );
    assert!(
        r.bounds[2].1 > truth.beta_per_v,
        "the reported box is the widened one"
    );

    let strict = FitSettings {
        strict_bounds: true,
        ..FitSettings::default()
    };
    let r = fit(&problem, &strict, &mut [], None).unwrap();
    println!("strict: {:?}; rmse {} µm", r.bound_warnings, r.rmse_um);
    assert!(r.rmse_um > 1.5 * SIGMA_UM, "strict fit: {} µm", r.rmse_um);
    assert!(
        r.bound_warnings
            .iter()
            .any(|w| w.starts_with("beta sits on the upper bound")),
        "{:?}",
        r.bound_warnings
    );
}
