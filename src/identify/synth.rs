//! Synthetic sweeps: the Bouc–Wen model's response plus seeded Gaussian noise, for
//! testing the fitter against known parameters and for the benchmark's reference. The
//! model starts conditioned over the record's voltage range, as the fitter assumes (a rig
//! is cycled before it is measured; SPEC §3).

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::hysteresis::{BoucWenParams, Discretisation};

/// The displacement the model (exact step) gives for `u_v`, from the conditioned state,
/// plus white Gaussian noise of `noise_um` rms from generator seed `seed`.
pub fn synthetic_displacement(
    params: &BoucWenParams,
    u_v: &[f64],
    noise_um: f64,
    seed: u64,
) -> Vec<f64> {
    synthetic_displacement_in(Discretisation::Exact, params, u_v, noise_um, seed)
}

/// [`synthetic_displacement`] with the model stepped in `form`.
pub fn synthetic_displacement_in(
    form: Discretisation,
    params: &BoucWenParams,
    u_v: &[f64],
    noise_um: f64,
    seed: u64,
) -> Vec<f64> {
    let mut x = vec![0.0; u_v.len()];
    let h0 = conditioned_start(params, u_v);
    let mut h = h0;
    let mut u_prev = u_v.first().copied().unwrap_or(0.0);
    for (xi, &u) in x.iter_mut().zip(u_v) {
        h = params.h_next_in(form, h, u - u_prev);
        *xi = params.k_um_per_v * u + h + params.x0_um;
        u_prev = u;
    }
    if noise_um > 0.0 {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        for v in &mut x {
            let z: f64 = StandardNormal.sample(&mut rng);
            *v += noise_um * z;
        }
    }
    x
}

/// The state a conditioned actuator starts a record in: cycled over the record's
/// voltage range and resting at its first voltage.
pub fn conditioned_start(params: &BoucWenParams, u_v: &[f64]) -> f64 {
    let (lo, hi) = u_v
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    params.conditioned_h_um(lo, hi, u_v.first().copied().unwrap_or(0.0))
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
