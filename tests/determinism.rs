//! Same seed, same output, bit for bit; a different seed, different noise.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use piezo_workbench::stage::{Measurement, SimStage, SimStageConfig, Stage};

fn record(seed: u64) -> Measurement {
    record_cut(seed, &[1, 5, 7, 1000, 48_987])
}

/// The test waveform through a fresh stage, cut into blocks of the given lengths.
fn record_cut(seed: u64, cuts: &[usize]) -> Measurement {
    let config = SimStageConfig {
        seed,
        ..SimStageConfig::default()
    };
    let mut stage = SimStage::new(config).unwrap();
    let n = 50_000;
    let x: Vec<f64> = (0..n)
        .map(|i| 60.0 * (1.0 - (i as f64 * 1e-4).cos()))
        .collect();
    let y: Vec<f64> = (0..n)
        .map(|i| 40.0 + 30.0 * (i as f64 * 3e-4).sin())
        .collect();
    let mut all = Measurement::default();
    let mut part = Measurement::default();
    // Uneven blocks: the result must not depend on how the waveform was cut.
    let mut start = 0;
    for &len in cuts {
        stage
            .run_block(&x[start..start + len], &y[start..start + len], &mut part)
            .unwrap();
        all.extend_from(&part);
        start += len;
    }
    all
}

/// One block of 50 000 samples and the same waveform in many uneven blocks give the
/// same output bit for bit: nothing in the stage depends on where a block starts.
#[test]
fn one_block_and_many_blocks_give_the_same_output_bit_for_bit() {
    let one = record_cut(7, &[50_000]);
    let mut cuts = Vec::new();
    let mut left = 50_000usize;
    let mut len = 1usize;
    while left > 0 {
        let l = len.min(left);
        cuts.push(l);
        left -= l;
        len = len * 3 % 997 + 1;
    }
    assert!(cuts.len() > 50, "{} blocks", cuts.len());
    let many = record_cut(7, &cuts);
    assert_eq!(one.len(), many.len());
    for i in 0..one.len() {
        assert_eq!(one.x_um[i].to_bits(), many.x_um[i].to_bits(), "x at {i}");
        assert_eq!(one.y_um[i].to_bits(), many.y_um[i].to_bits(), "y at {i}");
    }
}

#[test]
fn same_seed_gives_the_same_output_bit_for_bit() {
    let a = record(7);
    let b = record(7);
    assert_eq!(a.len(), 50_000);
    for i in 0..a.len() {
        assert_eq!(a.x_um[i].to_bits(), b.x_um[i].to_bits(), "x at {i}");
        assert_eq!(a.y_um[i].to_bits(), b.y_um[i].to_bits(), "y at {i}");
        assert_eq!(a.t_s[i].to_bits(), b.t_s[i].to_bits(), "t at {i}");
    }
}

#[test]
fn different_seeds_give_different_noise_of_the_same_size() {
    let a = record(7);
    let b = record(8);
    let diffs: Vec<f64> = a.x_um.iter().zip(&b.x_um).map(|(p, q)| p - q).collect();
    assert!(diffs.iter().any(|d| *d != 0.0));
    // The difference of two independent noise records: √2 × the single-record noise
    // (sensor 4.3 nm and amplifier noise), far below a micrometre.
    let rms = (diffs.iter().map(|d| d * d).sum::<f64>() / diffs.len() as f64).sqrt();
    assert!(rms > 0.004 && rms < 0.02, "rms difference {rms} µm");
}

#[test]
fn timestamps_run_at_50_khz_without_gaps() {
    let m = record(1);
    for w in m.t_s.windows(2) {
        assert!((w[1] - w[0] - 2e-5).abs() < 1e-12);
    }
}

/// Holding a voltage for n samples reads what a block of the same n samples reads at its
/// last one, bit for bit: the sensor noise a hold skips drawing does not shift the rest.
#[test]
fn a_hold_reads_what_a_block_reads_at_its_last_sample() {
    let mut held = SimStage::new(SimStageConfig::default()).unwrap();
    let mut blocked = held.clone();
    let mut block = Measurement::default();
    for tick in 0..4000 {
        // Both axes move: a 10 kHz host loop's staircase with 5 samples a step.
        let t = tick as f64 * 1e-4;
        let (x_v, y_v) = (
            75.0 + 60.0 * (2.0 * std::f64::consts::PI * 7.0 * t).sin(),
            75.0 + 60.0 * (2.0 * std::f64::consts::PI * 3.0 * t).cos(),
        );
        let samples = 1 + tick % 7;
        let reading = held.hold(x_v, y_v, samples).unwrap();
        blocked
            .run_block(&vec![x_v; samples], &vec![y_v; samples], &mut block)
            .unwrap();
        let last = [block.x_um[samples - 1], block.y_um[samples - 1]];
        assert_eq!(reading[0].to_bits(), last[0].to_bits(), "x at tick {tick}");
        assert_eq!(reading[1].to_bits(), last[1].to_bits(), "y at tick {tick}");
    }
}
