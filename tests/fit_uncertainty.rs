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
    let names = ["k", "alpha", "beta", "gamma", "x0", "h0"];
    let true_h0 = piezo_workbench::identify::synth::conditioned_start(&truth, &u);
    let true_values = [
        truth.k_um_per_v,
        truth.alpha_um_per_v,
        truth.beta_per_v,
        truth.gamma_per_v,
        truth.x0_um,
        true_h0,
    ];
    let seeds = 50;
    let mut within_2 = [0usize; 6];
    let mut within_1 = [0usize; 6];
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
            r.h0_um,
        ];
        for j in 0..6 {
            let z = (est[j] - true_values[j]) / unc.std_err[j];
            if z.abs() <= 2.0 {
                within_2[j] += 1;
            }
            if z.abs() <= 1.0 {
                within_1[j] += 1;
            }
        }
    }
    for j in 0..6 {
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
    let h0 = piezo_workbench::identify::synth::conditioned_start(&truth, &u);
    let theta = problem.free().vector(&truth, h0);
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
    let reference = BoucWenParams::REFERENCE;
    let h0 = piezo_workbench::identify::synth::conditioned_start(&reference, &u);
    let unc = uncertainty(&problem, &problem.free().vector(&reference, h0));
    assert!(unc.identifiable, "{:?}", unc.warnings);
}

/// The verdict rests on what the record determines, not on a white-noise σ (issue 29):
/// the same excitation recorded at twice the rate, or for twice as long, with the same
/// model error (a stack whose exponent is n = 2, fitted with n = 1), gives the same
/// `identifiable` and the same warnings — for a stack the record pins down and for one it
/// cannot (k and α trading off). The classical errors shrink by about √2 with twice the
/// samples; the ones that allow for the correlated residual say the record holds far
/// fewer independent samples than it has.
#[test]
fn the_verdict_does_not_change_with_the_rate_or_the_length_of_the_record() {
    let record = |fs_hz: f64, periods: f64, truth: &BoucWenParams| {
        let n = (periods * 2.0 * fs_hz) as usize;
        let u: Vec<f64> = (0..n)
            .map(|i| 65.0 * (1.0 - (2.0 * std::f64::consts::PI * 0.5 * i as f64 / fs_hz).cos()))
            .collect();
        let x = synthetic_displacement(truth, &u, SIGMA_UM, 31);
        (u, x)
    };
    let pinned = BoucWenParams {
        n: 2.0,
        beta_per_v: 0.02,
        gamma_per_v: 0.004,
        ..BoucWenParams::REFERENCE
    };
    let degenerate = BoucWenParams {
        k_um_per_v: 0.25,
        alpha_um_per_v: 0.11,
        beta_per_v: 1e-7,
        gamma_per_v: 5e-8,
        n: 2.0,
        x0_um: 0.0,
    };
    for (truth, expect) in [(pinned, true), (degenerate, false)] {
        let mut verdicts = Vec::new();
        for (label, fs, periods) in [
            ("1x", 10_000.0, 2.0),
            ("2x rate", 20_000.0, 2.0),
            ("2x length", 10_000.0, 4.0),
        ] {
            let (u, x) = record(fs, periods, &truth);
            let settings = FitSettings::default();
            let problem = problem_for(&u, &x, &settings).unwrap();
            let r = fit(&problem, &settings, &mut [], None).unwrap();
            let unc = r.uncertainty.unwrap();
            let flagged: Vec<String> = unc
                .warnings
                .iter()
                .map(|w| w.split(" (").next().unwrap_or("").to_owned())
                .collect();
            println!(
                "k {} {label}: rmse {:.4} µm, identifiable {}, lag {}, N_eff {:.0} of {}, effect {:?}, se k {:.2e} (white {:.2e}); {flagged:?}",
                truth.k_um_per_v,
                r.rmse_um,
                unc.identifiable,
                unc.hac_lag,
                unc.effective_samples,
                u.len(),
                unc.effect_10pct
                    .iter()
                    .map(|v| format!("{v:.2e}"))
                    .collect::<Vec<_>>(),
                unc.std_err[0],
                unc.std_err_white[0],
            );
            if expect {
                // The model error is there, and the errors say how few independent
                // samples it leaves.
                assert!(r.rmse_um > 2.0 * SIGMA_UM, "{label}: {} µm", r.rmse_um);
                assert!(
                    unc.effective_samples < 0.05 * u.len() as f64,
                    "{label}: {}",
                    unc.effective_samples
                );
                assert!(unc.std_err[0] > 5.0 * unc.std_err_white[0], "{label}");
            }
            verdicts.push((unc.identifiable, flagged));
        }
        assert_eq!(verdicts[0].0, expect, "{:?}", verdicts[0].1);
        if expect {
            assert_eq!(verdicts[0], verdicts[1], "2x rate");
            assert_eq!(verdicts[0], verdicts[2], "2x length");
        } else {
            // A degenerate record has a ridge of equally good fits, and each record's
            // search ends somewhere else on it: the verdict is the same, the pair it
            // names need not be.
            for (v, label) in verdicts.iter().zip(["1x", "2x rate", "2x length"]) {
                assert!(!v.0 && !v.1.is_empty(), "{label}: {v:?}");
            }
        }
    }
}
