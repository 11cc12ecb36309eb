//! Closed-loop simulation speed (issue 5): composite control at 10 kHz over the 50 kHz
//! stage, both axes, as fast as possible. Criterion reports control ticks per second;
//! divided by 10 000 that is the real-time factor.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use piezo_workbench::control::{ClosedLoop, Mode, Shape, Trajectory, run_trajectory};
use piezo_workbench::session::Session;
use piezo_workbench::stage::SimStage;

fn bench(c: &mut Criterion) {
    let s = Session::paper_platform().unwrap();
    let models = [s.model.x.unwrap(), s.model.y.unwrap()];
    let traj = Trajectory {
        ramp_in_s: 0.0,
        start_um: [47.0, 27.0],
        ..Trajectory::new(
            Shape::Circle {
                diameter_um: 40.0,
                center_um: [27.0, 27.0],
                freq_hz: 1.0,
            },
            1.0,
        )
    };
    let mut group = c.benchmark_group("closed_loop");
    group.throughput(Throughput::Elements(10_000));
    group.sample_size(20);
    // The loop alone: 10 000 ticks (1 s) of reference → controllers → stage → detector.
    let mut stage = SimStage::new(s.stage.clone()).unwrap();
    let config = piezo_workbench::control::ControlConfig {
        mode: Mode::Composite,
        ..s.control.clone()
    };
    let mut lp = ClosedLoop::new(&mut stage, config, models).unwrap();
    // Ramp onto the circle first (a jump onto it would ring the stage and trip).
    let ramp = Trajectory {
        ramp_in_s: 0.25,
        start_um: [0.0, 0.0],
        ..traj.clone()
    };
    for k in 0..2_500 {
        lp.tick(ramp.reference(k as f64 * 1e-4));
    }
    assert!(lp.tripped().is_none());
    group.bench_function("composite_1s_circle_ticks", |b| {
        b.iter(|| {
            // One revolution per iteration, so iterations join without a jump.
            let mut last = [0.0; 2];
            for k in 0..10_000 {
                last = lp.tick(traj.reference(k as f64 * 1e-4)).measured_um;
            }
            last
        })
    });
    // A whole run as `track` does it, figures included.
    group.bench_function("composite_1s_circle_run_with_metrics", |b| {
        let with_ramp = Trajectory {
            ramp_in_s: 0.25,
            start_um: [0.0, 0.0],
            ..traj.clone()
        };
        b.iter(|| {
            let mut stage = SimStage::new(s.stage.clone()).unwrap();
            let config = piezo_workbench::control::ControlConfig {
                mode: Mode::Composite,
                ..s.control.clone()
            };
            let mut lp = ClosedLoop::new(&mut stage, config, models).unwrap();
            run_trajectory(&mut lp, &with_ramp, 40.0)
        })
    });
    group.finish();
    assert!(
        lp.tripped().is_none(),
        "the benchmark loop tripped: {:?}",
        lp.tripped()
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
