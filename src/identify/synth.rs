//! Synthetic sweeps: the discrete Bouc–Wen model's response plus seeded Gaussian noise,
//! for testing the fitter against known parameters and for the benchmark's reference.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::hysteresis::BoucWenParams;

/// The displacement the discrete model gives for `u_v` (from h = 0), plus white
/// Gaussian noise of `noise_um` rms from generator seed `seed`.
pub fn synthetic_displacement(
    params: &BoucWenParams,
    u_v: &[f64],
    noise_um: f64,
    seed: u64,
) -> Vec<f64> {
    let mut x = vec![0.0; u_v.len()];
    params.simulate_into(u_v, 0.0, &mut x);
    if noise_um > 0.0 {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        for v in &mut x {
            let z: f64 = StandardNormal.sample(&mut rng);
            *v += noise_um * z;
        }
    }
    x
}

/// The benchmark's reference input (issue 9): fs = 10 kHz, 40 000 samples,
/// u = 65 (1 − cos(2π · 0.5 · t)) V.
pub fn reference_input() -> Vec<f64> {
    (0..40_000)
        .map(|i| 65.0 * (1.0 - (2.0 * std::f64::consts::PI * 0.5 * i as f64 / 10_000.0).cos()))
        .collect()
}

/// The benchmark's reference sweep: [`reference_input`] through
/// [`BoucWenParams::REFERENCE`] with σ = 0.01 µm noise from a fixed seed.
pub fn reference_sweep() -> (Vec<f64>, Vec<f64>) {
    let u = reference_input();
    let x = synthetic_displacement(&BoucWenParams::REFERENCE, &u, 0.01, 20_261_213);
    (u, x)
}
