//! Identification throughput (issue 4): the population cost in ns per sample per
//! candidate, and the default HGAPSO fit of the 40 000-sample reference sweep.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use piezo_workbench::hysteresis::BoucWenParams;
use piezo_workbench::identify::synth::reference_sweep;
use piezo_workbench::identify::{FitSettings, Problem, fit, problem_for};
use rand::SeedableRng;

fn bench(c: &mut Criterion) {
    let (u, x) = reference_sweep();
    let settings = FitSettings::default();
    let problem = problem_for(&u, &x, &settings).unwrap();
    let dim = problem.bounds().dim();
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1);
    let mut population = vec![0.0; 48 * dim];
    for row in population.chunks_mut(dim) {
        problem.bounds().sample(&mut rng, row);
    }
    let mut costs = vec![0.0; 48];
    let mut group = c.benchmark_group("identify");
    group.throughput(Throughput::Elements((48 * u.len()) as u64));
    group.bench_function("population_48_cost_parallel", |b| {
        b.iter(|| problem.costs(black_box(&population), &mut costs))
    });
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    group.bench_function("population_48_cost_one_thread", |b| {
        b.iter(|| pool.install(|| problem.costs(black_box(&population), &mut costs)))
    });
    group.throughput(Throughput::Elements(u.len() as u64));
    let p = BoucWenParams::REFERENCE;
    group.bench_function("single_candidate_cost", |b| {
        b.iter(|| problem.rmse(black_box(&p), problem.conditioned_h_um(&p)))
    });
    group.finish();

    let mut group = c.benchmark_group("fit");
    group.sample_size(10);
    group.bench_function("hgapso_default_reference_sweep", |b| {
        b.iter(|| fit(&problem, &settings, &mut [], None).unwrap())
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
