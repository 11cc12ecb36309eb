//! Simulated stage throughput: both axes, every effect on, at 50 kHz (issue 2).
//! Criterion reports elements/s; divided by 50 000 that is the real-time factor.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use piezo_workbench::stage::{Measurement, SimStage, SimStageConfig, Stage};

fn bench(c: &mut Criterion) {
    let n = 50_000; // one second of plant time
    let x: Vec<f64> = (0..n)
        .map(|i| 60.0 * (1.0 - (i as f64 * 6.28e-5).cos()))
        .collect();
    let y: Vec<f64> = (0..n)
        .map(|i| 60.0 * (1.0 - (i as f64 * 6.28e-5).sin()))
        .collect();
    let mut stage = SimStage::new(SimStageConfig::default()).expect("default stage");
    let mut out = Measurement::with_capacity(n);
    let mut group = c.benchmark_group("sim_stage");
    group.throughput(Throughput::Elements(n as u64));
    group.bench_function("both_axes_1s_block", |b| {
        b.iter(|| stage.run_block(black_box(&x), black_box(&y), &mut out))
    });
    // Small blocks, as a 10 kHz control loop sends them (5 plant samples each).
    group.bench_function("both_axes_1s_in_5_sample_blocks", |b| {
        b.iter(|| {
            for (xs, ys) in x.chunks(5).zip(y.chunks(5)) {
                let _ = stage.run_block(black_box(xs), black_box(ys), &mut out);
            }
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
