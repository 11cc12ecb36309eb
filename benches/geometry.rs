//! Geometry recompute: closed form, FE statics and the three lowest modes (issue 3; goal
//! under 5 ms so the editor can follow a drag).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use piezo_workbench::geometry::{Geometry, analyse, closed_form, mesh};

fn bench(c: &mut Criterion) {
    let g = Geometry::default();
    let mut group = c.benchmark_group("geometry");
    group.bench_function("closed_form", |b| b.iter(|| closed_form(black_box(&g))));
    group.bench_function("mesh_and_factor", |b| {
        b.iter(|| {
            let m = mesh::build(black_box(&g), true);
            m.frame.solver().map(|s| s.free_dofs()).unwrap()
        })
    });
    group.bench_function("full_recompute", |b| {
        b.iter(|| analyse(black_box(&g)).unwrap())
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
