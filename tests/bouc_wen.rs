//! Bouc–Wen (SPEC §3): the closed-form limits, the degenerate case, and the inverse.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use piezo_workbench::hysteresis::{BoucWen, BoucWenInverse, BoucWenParams};
use proptest::prelude::*;

#[test]
fn long_monotone_ramp_saturates_at_alpha_over_beta_plus_gamma() {
    let p = BoucWenParams::REFERENCE;
    let mut bw = BoucWen::new(p);
    // 0 → 2000 V in 0.01 V steps: (β + γ) · 2000 = 24 e-folds, far into saturation.
    for i in 0..=200_000 {
        bw.step(i as f64 * 0.01);
    }
    let limit = p.alpha_um_per_v / (p.beta_per_v + p.gamma_per_v);
    assert!(
        (bw.h_um() - limit).abs() < 1e-3 * limit,
        "h = {} µm, limit {limit} µm",
        bw.h_um()
    );
    assert!((p.h_saturation_um() - limit).abs() < 1e-12);
}

#[test]
fn falling_ramp_saturates_at_minus_alpha_over_beta_plus_gamma() {
    let p = BoucWenParams::REFERENCE;
    let mut bw = BoucWen::new(p);
    for i in 0..=200_000 {
        bw.step(-(i as f64) * 0.01);
    }
    let limit = -p.alpha_um_per_v / (p.beta_per_v + p.gamma_per_v);
    assert!(
        (bw.h_um() - limit).abs() < 1e-3 * limit.abs(),
        "h = {}",
        bw.h_um()
    );
}

#[test]
fn alpha_zero_gives_no_hysteresis() {
    let p = BoucWenParams {
        alpha_um_per_v: 0.0,
        ..BoucWenParams::REFERENCE
    };
    let u: Vec<f64> = (0..20_000)
        .map(|i| 65.0 * (1.0 - (i as f64 * 2e-3).cos()) + 5.0 * (i as f64 * 0.031).sin())
        .collect();
    let mut x = vec![0.0; u.len()];
    let h_end = p.simulate_into(&u, 0.0, &mut x);
    assert_eq!(h_end, 0.0);
    for (xi, ui) in x.iter().zip(&u) {
        assert!((xi - p.k_um_per_v * ui).abs() < 1e-12);
    }
}

#[test]
fn general_n_matches_n_one_when_n_is_one_and_differs_otherwise() {
    let u: Vec<f64> = (0..5000)
        .map(|i| 60.0 * (1.0 - (i as f64 * 5e-3).cos()))
        .collect();
    let p1 = BoucWenParams::REFERENCE;
    let p2 = BoucWenParams { n: 2.0, ..p1 };
    let (mut x1, mut x2) = (vec![0.0; u.len()], vec![0.0; u.len()]);
    p1.simulate_into(&u, 0.0, &mut x1);
    p2.simulate_into(&u, 0.0, &mut x2);
    // n = 2 saturates at sqrt(α/(β+γ)) = sqrt(5) ≈ 2.24 µm instead of 5 µm.
    let mut bw = BoucWen::new(p2);
    for i in 0..=200_000 {
        bw.step(i as f64 * 0.01);
    }
    assert!((bw.h_um() - 5f64.sqrt()).abs() < 1e-2, "h = {}", bw.h_um());
    assert!(x1.iter().zip(&x2).any(|(a, b)| (a - b).abs() > 0.5));
}

#[test]
fn rmse_is_zero_on_the_model_own_output_and_grows_with_a_wrong_k() {
    let p = BoucWenParams::REFERENCE;
    let u: Vec<f64> = (0..10_000)
        .map(|i| 65.0 * (1.0 - (i as f64 * 1e-3).cos()))
        .collect();
    let mut x = vec![0.0; u.len()];
    p.simulate_into(&u, 0.0, &mut x);
    assert!(p.rmse_um(&u, 0.0, &x) < 1e-12);
    let wrong = BoucWenParams {
        k_um_per_v: 0.37,
        ..p
    };
    let e = wrong.rmse_um(&u, 0.0, &x);
    // 0.01 µm/V on a signal averaging 65 V with rms about 80 V: about 0.8 µm.
    assert!(e > 0.5 && e < 1.0, "rmse {e}");
}

fn params() -> impl Strategy<Value = BoucWenParams> {
    (
        0.1f64..1.0,
        0.0f64..0.3,
        0.001f64..0.05,
        -1.0f64..1.0,
        1.0f64..3.0,
        -5.0f64..5.0,
    )
        .prop_map(|(k, alpha, beta, gamma_frac, n, x0)| BoucWenParams {
            k_um_per_v: k,
            alpha_um_per_v: alpha,
            beta_per_v: beta,
            // |γ| < β keeps the loop bounded and the model monotone.
            gamma_per_v: gamma_frac * beta * 0.9,
            n,
            x0_um: x0,
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

    /// Inverse then forward returns the wanted displacement within 1e-9 µm.
    #[test]
    fn inverse_then_forward_returns_the_input(
        p in params(),
        amp in 1.0f64..30.0,
        offset in 0.0f64..30.0,
        f1 in 1e-4f64..5e-3,
        f2 in 1e-3f64..3e-2,
        ripple in 0.0f64..0.3,
        len in 100usize..3000,
    ) {
        let mut inv = BoucWenInverse::new(p);
        let mut fwd = BoucWen::new(p);
        for i in 0..len {
            let t = i as f64;
            // Nested minor loops: a slow sine with a faster ripple on top.
            let x_ref = offset + amp * (1.0 - (f1 * t).cos()) + ripple * amp * (f2 * t).sin();
            let u = inv.step(x_ref).unwrap();
            let x = fwd.step(u);
            prop_assert!((x - x_ref).abs() <= 1e-9, "sample {}: x_ref {} got {} (u = {})", i, x_ref, x, u);
        }
    }
}

#[test]
fn inverse_within_limits_tracks_the_applied_voltage() {
    let p = BoucWenParams::REFERENCE;
    let mut inv = BoucWenInverse::new(p);
    let mut fwd = BoucWen::new(p);
    // Ask for more than 150 V can give; the inverse's state must follow the clamped
    // voltage so it agrees with the forward model fed the same voltage.
    for i in 0..4000 {
        let x_ref = 40.0 * (1.0 - (i as f64 * 2e-3).cos());
        let u = inv.step_within(x_ref, 0.0, 150.0).unwrap();
        assert!((0.0..=150.0).contains(&u));
        fwd.step(u);
        assert!((inv.h_um() - fwd.h_um()).abs() < 1e-12, "sample {i}");
    }
}

#[test]
fn inverse_refuses_non_finite_references() {
    let mut inv = BoucWenInverse::new(BoucWenParams::REFERENCE);
    assert!(inv.step(f64::NAN).is_err());
    assert!(inv.step(f64::INFINITY).is_err());
}

/// Parameters anywhere in the fitter's default box for a 0–130 V sweep of a stage with a
/// 0.4 µm/V mean slope (`identify::problem::default_bounds`: k ∈ [0.2 s, 2 s],
/// α ∈ [−s, s], β ∈ [0, 20/U], γ ∈ [−20/U, 20/U]), both loop directions, kept where the
/// hysteresis stays bounded (β > 0, β + sign(α)·γ > 0; SPEC §3).
fn box_params() -> impl Strategy<Value = BoucWenParams> {
    let s = 0.4;
    let b = 20.0 / 130.0;
    (0.2 * s..2.0 * s, -s..s, 1e-4..b, -b..b, -10.0f64..10.0)
        .prop_filter(
            "bounded hysteresis",
            |&(_, a, beta, g, _): &(f64, f64, f64, f64, f64)| beta + a.signum() * g > 1e-4,
        )
        .prop_map(|(k, alpha, beta, gamma, x0)| BoucWenParams {
            k_um_per_v: k,
            alpha_um_per_v: alpha,
            beta_per_v: beta,
            gamma_per_v: gamma,
            n: 1.0,
            x0_um: x0,
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

    /// Over the whole default box, both signs of α and γ, from the conditioned state: the
    /// inverse either refuses (the model is not monotone there, and it says so with the
    /// slope) or its voltages, fed to the forward model, give the reference to 1e-9 µm.
    #[test]
    fn the_inverse_is_exact_over_the_whole_fitting_box(
        p in box_params(),
        amp in 1.0f64..25.0,
        f1 in 1e-4f64..5e-3,
        ripple in 0.0f64..0.3,
        len in 100usize..2000,
    ) {
        let mut inv = BoucWenInverse::conditioned(p, 0.0, 150.0, 0.0);
        let mut fwd = BoucWen::conditioned(p, 0.0, 150.0, 0.0);
        let rest = p.rest_um(0.0, 150.0);
        for i in 0..len {
            let t = i as f64;
            let x_ref = rest + amp * (1.0 - (f1 * t).cos()) + ripple * amp * (7.0 * f1 * t).sin();
            match inv.step(x_ref) {
                Ok(u) => {
                    let x = fwd.step(u);
                    prop_assert!((x - x_ref).abs() <= 1e-9, "sample {}: x_ref {} got {} (u = {})", i, x_ref, x, u);
                }
                // A model that is not monotone along this path cannot be inverted; the
                // inverse says so (how often, is counted in the test below).
                Err(piezo_workbench::hysteresis::InverseError::NotMonotone { .. }) => break,
                Err(e) => prop_assert!(false, "{}", e),
            }
        }
    }
}

/// 2 000 seeded draws from the same box: no inverse that answers is off by more than
/// 1e-9 µm, and most models in the box (all that are monotone along the path) invert.
#[test]
fn most_of_the_fitting_box_inverts_and_every_answer_is_exact() {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(13);
    let (s, b) = (0.4, 20.0 / 130.0);
    let (mut exact, mut refused, mut n) = (0, 0, 0);
    let mut worst = 0.0f64;
    while n < 2000 {
        let p = BoucWenParams {
            k_um_per_v: rng.random_range(0.2 * s..2.0 * s),
            alpha_um_per_v: rng.random_range(-s..s),
            beta_per_v: rng.random_range(1e-4..b),
            gamma_per_v: rng.random_range(-b..b),
            n: 1.0,
            x0_um: rng.random_range(-10.0..10.0),
        };
        if p.beta_per_v + p.alpha_um_per_v.signum() * p.gamma_per_v <= 1e-4 {
            continue;
        }
        n += 1;
        let mut inv = BoucWenInverse::conditioned(p, 0.0, 150.0, 0.0);
        let mut fwd = BoucWen::conditioned(p, 0.0, 150.0, 0.0);
        let rest = p.rest_um(0.0, 150.0);
        let mut ok = true;
        for i in 0..1000 {
            let t = i as f64;
            let x_ref = rest + 20.0 * (1.0 - (0.003 * t).cos()) + 2.0 * (0.05 * t).sin();
            match inv.step(x_ref) {
                Ok(u) => worst = worst.max((fwd.step(u) - x_ref).abs()),
                Err(_) => {
                    ok = false;
                    break;
                }
            }
        }
        if ok {
            exact += 1;
        } else {
            refused += 1;
        }
    }
    eprintln!("{exact} inverted, {refused} refused, worst error {worst:e} µm");
    assert!(worst <= 1e-9, "worst error {worst} µm");
    assert!(exact >= 1500, "{exact} of 2000 inverted");
}
