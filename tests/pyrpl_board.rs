//! The board-side loop over PyRPL's monitor protocol, against `emulate --pyrpl`'s
//! emulator: the session's PPF loop loaded, read back, measured on the board beside the
//! same loop on the simulated stage; every injected fault ends disarmed and recoverable.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use piezo_workbench::board::response::measure_on_board;
use piezo_workbench::control::response::{ResponseSettings, measure};
use piezo_workbench::control::{ClosedLoop, ControlConfig, Mode};
use piezo_workbench::stage::pyrpl::client::{BoardError, PyrplBoard};
use piezo_workbench::stage::pyrpl::emulator::{PyrplEmulator, PyrplEmulatorConfig};
use piezo_workbench::stage::pyrpl::iir::IirFormat;
use piezo_workbench::stage::pyrpl::loader;
use piezo_workbench::stage::redpitaya::RedPitayaConfig;
use piezo_workbench::stage::redpitaya::emulator::Fault;
use piezo_workbench::stage::{Axis, SimStage, SimStageConfig};

mod fixtures;
use fixtures::ppf;

fn emulator() -> PyrplEmulator {
    PyrplEmulator::start(
        "127.0.0.1:0",
        PyrplEmulatorConfig {
            stage: SimStageConfig::default(),
            wiring: RedPitayaConfig::default(),
            cycles_per_step: 1000,
            real_time: false,
        },
    )
    .unwrap()
}

/// The same loop, run by the host at the session's 10 kHz on `stage` (feedback only).
fn host_loop(stage: &mut SimStage) -> ClosedLoop<&mut SimStage> {
    let session = piezo_workbench::session::Session::paper_platform().unwrap();
    let models = [session.model.x.unwrap(), session.model.y.unwrap()];
    let config = ControlConfig {
        mode: Mode::Feedback,
        ..ppf()
    };
    ClosedLoop::new(stage, config, models).unwrap()
}

/// The PPF loop planned for X through `wiring` (IIR at loops 1000, the amplifier's
/// 0–150 V).
fn ppf_plan(wiring: &RedPitayaConfig) -> loader::BoardLoop {
    piezo_workbench::board::plan::plan(
        &ppf(),
        Axis::X,
        wiring,
        1000,
        &IirFormat::PYRPL,
        [0.0, 150.0],
    )
    .unwrap()
}

/// The PPF loop planned (IIR at loops 1000) and loaded onto `emulator`'s board.
fn loaded(emulator: &PyrplEmulator) -> (PyrplBoard, loader::BoardLoop) {
    let wiring = RedPitayaConfig::default();
    let plan = ppf_plan(&wiring);
    let mut board = PyrplBoard::connect(&emulator.addr.to_string(), wiring).unwrap();
    board.load(&plan).unwrap();
    (board, plan)
}

fn settings() -> ResponseSettings {
    ResponseSettings {
        points: 40,
        freq_range_hz: (5.0, 2000.0),
        ..ResponseSettings::default()
    }
}

#[test]
fn the_ppf_loop_on_the_board_has_the_bandwidth_of_the_same_loop_on_the_host() {
    let emulator = emulator();
    let (mut board, plan) = loaded(&emulator);
    let on_board = measure_on_board(&mut board, &plan, &settings(), &mut |_| {}).unwrap();
    board.disarm().unwrap();

    let mut stage = SimStage::new(SimStageConfig::default()).unwrap();
    let mut lp = host_loop(&mut stage);
    let host = measure(
        &mut lp,
        &ResponseSettings {
            injection_v: 0.1,
            ..settings()
        },
    );
    eprintln!(
        "board: {} Hz, GM_t {} dB, host GM_t {} dB; input loop: GM {} dB, PM {}; host: {} Hz, GM {} dB",
        on_board.bandwidth_hz,
        on_board.gain_margin_db,
        host.gain_margin_db,
        on_board.input_loop.map_or(f64::NAN, |l| l.gain_margin_db),
        on_board.input_loop.map_or(f64::NAN, |l| l.phase_margin_deg),
        host.bandwidth_hz,
        host.input_loop.map_or(f64::NAN, |l| l.gain_margin_db)
    );
    // Measured: 255.8 Hz on the board against 236.3 Hz on the host's 10 kHz loop (the
    // board runs the same continuous design at 125 kHz, without the host's tick of
    // delay); the tracking loop's gain margin 13.1 dB against 13.6 dB.
    let ratio = on_board.bandwidth_hz / host.bandwidth_hz;
    assert!(
        (ratio - 1.0).abs() < 0.1,
        "board {} Hz against host {} Hz",
        on_board.bandwidth_hz,
        host.bandwidth_hz
    );
    assert!(
        on_board.gain_margin_db >= 6.0,
        "gain margin {} dB",
        on_board.gain_margin_db
    );
    assert!(on_board.trips.is_empty(), "{:?}", on_board.trips);
}

/// Gains zero and no module on a DAC: what a fault must leave.
fn assert_disarmed(emulator: &PyrplEmulator) {
    emulator.with_rig(|rig| {
        rig.run(2000).unwrap();
        let v = rig.applied_voltage_v();
        assert!(v[0].abs() < 1e-6 && v[1].abs() < 1e-6, "{v:?} V");
        for k in 0..3u32 {
            let base = piezo_workbench::stage::pyrpl::registers::dsp_base(k);
            use piezo_workbench::stage::pyrpl::monitor::RegisterBus;
            use piezo_workbench::stage::pyrpl::registers::{dsp, pid};
            assert_eq!(rig.board.read(base + pid::P).unwrap(), 0);
            assert_eq!(rig.board.read(base + pid::I).unwrap(), 0);
            assert_eq!(rig.board.read(base + dsp::OUTPUT_DIRECT).unwrap(), 0);
        }
    });
}

/// Every injected fault ends with a clear error, the board disarmed and the stage at
/// 0 V; the driver loads and records again afterwards.
#[test]
fn each_injected_fault_ends_disarmed_at_zero_volts_and_the_driver_works_after() {
    let emulator = emulator();
    let wiring = RedPitayaConfig {
        timeout_ms: 300,
        ..RedPitayaConfig::default()
    };
    let plan = ppf_plan(&wiring);
    let mut board = PyrplBoard::connect(&emulator.addr.to_string(), wiring).unwrap();
    use piezo_workbench::stage::pyrpl::registers::slot;
    for (fault, expect) in [
        (Fault::DropAfter(3), "link"),
        (Fault::DelayNextReply(Duration::from_millis(1500)), "link"),
        (Fault::GarbageNextReply, "out of step"),
        (Fault::LoseNextTrigger, "did not end"),
    ] {
        board.load(&plan).unwrap();
        board.play_sine(0, 1.0, 0, 3000, 0).unwrap();
        emulator.inject(fault);
        // A record: arming, polling, reading; each fault hits one of them.
        let err = board.record([slot::IN1, slot::ASG0], 64).unwrap_err();
        let text = err.to_string();
        assert!(text.contains(expect), "{fault:?}: {text}");
        assert!(text.contains("disarmed"), "{fault:?}: {text}");
        assert!(matches!(
            err,
            BoardError::Link { .. } | BoardError::Timeout { .. }
        ));
        assert_disarmed(&emulator);
        // The driver works again.
        board.load(&plan).unwrap();
        let rec = board.record([slot::IN1, slot::ASG0], 64).unwrap();
        assert_eq!(rec.channels[0].len(), 16_384);
        board.disarm().unwrap();
    }
}

/// The fast-tracking sine (48 µm, 36 Hz) on the board-side loop: its error beside the
/// same loop run by the host on the simulated stage (measured: RMS 4.59 µm on the board
/// against 4.42 µm on the host; the feedback loop alone lags some 13° at 36 Hz).
#[test]
fn the_fast_sine_on_the_board_side_loop_matches_the_host_side_loop() {
    let emulator = emulator();
    let (mut board, plan) = loaded(&emulator);
    // 6 … 54 µm: inside the sensor channel's ±1 V (0 … 60 µm with the default wiring).
    let (stroke, centre, f) = (48.0, 30.0, 36.0);
    let t = piezo_workbench::board::response::track_sine_on_board(
        &mut board, &plan, f, stroke, centre, 3.0,
    )
    .unwrap();
    board.park().unwrap();
    assert!(t.cycles >= 3.0, "{t:?}");

    let mut stage = SimStage::new(SimStageConfig::default()).unwrap();
    let mut lp = host_loop(&mut stage);
    // The path `track --trajectory sine --freq-hz 36` runs (its ramp-in, three cycles),
    // X only, about the same centre.
    let mut path = piezo_workbench::control::trajectory::standard(
        piezo_workbench::control::trajectory::Kind::Sine,
        stroke,
        Some(f),
        Some(3.0),
        2.0 * centre,
    )
    .unwrap();
    path.axes = piezo_workbench::control::trajectory::Axes::X;
    let host = piezo_workbench::control::closed_loop::run_trajectory(&mut lp, &path, stroke);
    let host_rms = host.metrics.rms_err_x_um;
    assert!(
        (t.rms_err_um / host_rms - 1.0).abs() < 0.15,
        "board {} µm against host {host_rms} µm",
        t.rms_err_um
    );
    assert!(t.phase_lag_deg > 5.0 && t.phase_lag_deg < 25.0, "{t:?}");
}

/// Open-loop work through the board's generators and scope: a block played on the
/// `pyrpl://` stage moves the stage as the same block moves the simulated stage, blocks
/// join without a gap on the stage's clock, and `go_safe` ends at 0 V.
#[test]
fn open_loop_blocks_play_through_the_generators_and_record_through_the_scope() {
    use piezo_workbench::stage::pyrpl::stage::PyrplStage;
    use piezo_workbench::stage::{Measurement, Stage, run_waveform};
    let emulator = emulator();
    let mut board =
        PyrplStage::connect(&emulator.addr.to_string(), RedPitayaConfig::default()).unwrap();
    let caps = board.capabilities();
    assert_eq!(caps.max_block_len, Some(16_384));
    let fs = caps.sample_rate_hz;
    assert!((fs - 125e6 / 2048.0).abs() < 1e-6, "{fs}");
    // 0.5 s of a 4 Hz sine from 20 to 100 V: two blocks and a bit.
    let n = (0.5 * fs) as usize;
    let wave: Vec<f64> = (0..n)
        .map(|i| 60.0 - 40.0 * (std::f64::consts::TAU * 4.0 * i as f64 / fs).cos())
        .collect();
    let ramp_in: Vec<f64> = (0..2000).map(|i| 20.0 * i as f64 / 2000.0).collect();
    let mut m = Measurement::default();
    board.run_block(&ramp_in, &vec![0.0; 2000], &mut m).unwrap();
    let on_board = run_waveform(&mut board, &wave, &vec![0.0; n]).unwrap();
    assert_eq!(on_board.len(), n);
    let dt = on_board.t_s[1] - on_board.t_s[0];
    assert!((dt * fs - 1.0).abs() < 1e-9);
    assert!(
        on_board
            .t_s
            .windows(2)
            .all(|w| (w[1] - w[0] - dt).abs() < 1e-9)
    );

    let mut sim = SimStage::new(SimStageConfig {
        sample_rate_hz: fs,
        ..SimStageConfig::default()
    })
    .unwrap();
    sim.run_block(&ramp_in, &vec![0.0; 2000], &mut m).unwrap();
    let on_sim = run_waveform(&mut sim, &wave, &vec![0.0; n]).unwrap();
    let span = |x: &[f64]| {
        let tail = &x[x.len() / 2..];
        tail.iter().copied().fold(f64::NEG_INFINITY, f64::max)
            - tail.iter().copied().fold(f64::INFINITY, f64::min)
    };
    let (a, b) = (span(&on_board.x_um), span(&on_sim.x_um));
    assert!(
        a > 20.0 && (a / b - 1.0).abs() < 0.02,
        "board {a} µm against sim {b} µm"
    );
    board.go_safe().unwrap();
    assert_disarmed(&emulator);
}
