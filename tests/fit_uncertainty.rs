//! Trust in a fit (issue 18): the standard errors cover the truth at their stated rate,
//! and a record that cannot separate k from α says so, naming the combination it does fix.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use piezo_workbench::hysteresis::BoucWenParams;
use piezo_workbench::identify::synth::{reference_input, synthetic_displacement};
use piezo_workbench::identify::uncertainty::uncertainty;
use piezo_workbench::identify::{FitSettings, fit, problem_for};

const SIGMA_UM: f64 = 0.01;

/// 50 noise seeds on the 40 000-sample reference sweep (0–130 V, two periods at 0.5 Hz,
/// 10 kHz, σ = 10 nm): a ±2σ interval of an unbiased Gaussian estimate holds the truth
/// in 95.4 % of seeds. With 50 seeds, 43 or more per parameter (a one-sided binomial
/// bound about 2.5σ below the expected 47.7) says the errors are not understated; all 50
/// on every parameter with most estimates far inside would say they are overstated, so
/// the rate within 1σ (68 %) is checked too.
#[test]
fn standard_errors_cover_the_truth_at_their_stated_rate() {
    let truth = BoucWenParams::REFERENCE;
    let u = reference_input();
    let names = ["k", "alpha", "beta", "gamma", "x0"];
    let true_values = [
        truth.k_um_per_v,
        truth.alpha_um_per_v,
        truth.beta_per_v,
        truth.gamma_per_v,
        truth.x0_um,
    ];
    let seeds = 50;
    let mut within_2 = [0usize; 5];
    let mut within_1 = [0usize; 5];
    for seed in 0..seeds {
        let x = synthetic_displacement(&truth, &u, SIGMA_UM, 1_000 + seed);
        let settings = FitSettings::default();
        let problem = problem_for(&u, &x, &settings).unwrap();
        let r = fit(&problem, &settings, &mut [], None).unwrap();
        let unc = r
            .uncertainty
            .expect("a refined fit reports its uncertainty");
        assert_eq!(unc.names, names);
        assert!(unc.identifiable, "seed {seed}: {:?}", unc.warnings);
        assert!(
            (unc.sigma_um / SIGMA_UM - 1.0).abs() < 0.03,
            "seed {seed}: noise estimate {} µm",
            unc.sigma_um
        );
        let est = [
            r.params.k_um_per_v,
            r.params.alpha_um_per_v,
            r.params.beta_per_v,
            r.params.gamma_per_v,
            r.params.x0_um,
        ];
        for j in 0..5 {
            let z = (est[j] - true_values[j]) / unc.std_err[j];
            if z.abs() <= 2.0 {
                within_2[j] += 1;
            }
            if z.abs() <= 1.0 {
                within_1[j] += 1;
            }
        }
    }
    for j in 0..5 {
        println!(
            "{:5}: within 1σ {}/{seeds}, within 2σ {}/{seeds}",
            names[j], within_1[j], within_2[j]
        );
        assert!(
            within_2[j] >= 43,
            "{}: {}/{seeds} within 2σ",
            names[j],
            within_2[j]
        );
        assert!(
            (24..=44).contains(&within_1[j]),
            "{}: {}/{seeds} within 1σ (68 % expected)",
            names[j],
            within_1[j]
        );
    }
}

/// A stack whose β and γ are negligible over the record behaves as x = (k + α) u: any k
/// with α = (k + α) − k fits equally well. The analysis at the truth must say that k and
/// α are not identifiable and name the sum the data fix.
#[test]
fn a_record_where_k_and_alpha_trade_off_is_flagged_with_the_combination() {
    let truth = BoucWenParams {
        k_um_per_v: 0.25,
        alpha_um_per_v: 0.11,
        beta_per_v: 1e-7,
        gamma_per_v: 5e-8,
        n: 1.0,
        x0_um: 0.0,
    };
    let u = reference_input();
    let x = synthetic_displacement(&truth, &u, SIGMA_UM, 7);
    let settings = FitSettings::default();
    let problem = problem_for(&u, &x, &settings).unwrap();
    let theta = problem.free().vector(&truth);
    let unc = uncertainty(&problem, &theta);
    println!("{:?}", unc.warnings);
    assert!(!unc.identifiable);
    let k_alpha = unc
        .warnings
        .iter()
        .find(|w| w.starts_with("k and alpha"))
        .unwrap_or_else(|| panic!("no k–alpha warning in {:?}", unc.warnings));
    assert!(k_alpha.contains("k + 1.000·alpha ≈ 0.36"), "{k_alpha}");
    assert!(unc.correlation[0][1] < -0.99, "{:?}", unc.correlation[0]);
    // The same analysis on the reference stack, whose loop is wide, is clean.
    let x = synthetic_displacement(&BoucWenParams::REFERENCE, &u, SIGMA_UM, 7);
    let problem = problem_for(&u, &x, &settings).unwrap();
    let unc = uncertainty(&problem, &problem.free().vector(&BoucWenParams::REFERENCE));
    assert!(unc.identifiable, "{:?}", unc.warnings);
}
