//! Bouc–Wen batch throughput: ns per sample on a 40 000-sample sweep (issue 2).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use piezo_workbench::hysteresis::BoucWenParams;

fn sweep() -> Vec<f64> {
    // The benchmark reference input: fs = 10 kHz, u = 65 (1 − cos(2π · 0.5 · t)) V.
    (0..40_000)
        .map(|i| 65.0 * (1.0 - (2.0 * std::f64::consts::PI * 0.5 * i as f64 / 10_000.0).cos()))
        .collect()
}

fn bench(c: &mut Criterion) {
    let u = sweep();
    let mut out = vec![0.0; u.len()];
    let mut group = c.benchmark_group("bouc_wen");
    group.throughput(Throughput::Elements(u.len() as u64));
    group.bench_function("batch_n1_40k", |b| {
        b.iter(|| BoucWenParams::REFERENCE.simulate_into(black_box(&u), 0.0, black_box(&mut out)))
    });
    let p2 = BoucWenParams {
        n: 1.5,
        ..BoucWenParams::REFERENCE
    };
    group.bench_function("batch_n1.5_40k", |b| {
        b.iter(|| p2.simulate_into(black_box(&u), 0.0, black_box(&mut out)))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
