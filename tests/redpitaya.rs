//! The Red Pitaya driver end to end against the emulator over loopback TCP.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use piezo_workbench::experiments::record::{RecordSettings, record_sweep};
use piezo_workbench::experiments::travel;
use piezo_workbench::identify::{FitSettings, fit, problem_for};
use piezo_workbench::session::Session;
use piezo_workbench::stage::redpitaya::emulator::{Emulator, EmulatorConfig, Fault};
use piezo_workbench::stage::redpitaya::{RedPitayaConfig, RedPitayaStage};
use piezo_workbench::stage::{Axis, Measurement, SimStage, Stage, StageError};
use proptest::prelude::*;

fn emulator(real_time: bool) -> (Emulator, RedPitayaConfig) {
    let session = Session::paper_platform().unwrap();
    let wiring = RedPitayaConfig::default();
    let emu = Emulator::start(
        "127.0.0.1:0",
        EmulatorConfig {
            stage: session.stage.clone(),
            wiring: wiring.clone(),
            latency: Duration::ZERO,
            real_time,
        },
    )
    .unwrap();
    let config = RedPitayaConfig {
        address: emu.addr.to_string(),
        timeout_ms: 500,
        ..wiring
    };
    (emu, config)
}

fn sim() -> SimStage {
    SimStage::new(Session::paper_platform().unwrap().stage).unwrap()
}

fn assert_safe(emu: &Emulator) {
    let b = emu.board();
    let v = b.amplifier_v();
    assert!(
        v[0].abs() < 0.05 && v[1].abs() < 0.05,
        "outputs not at 0 V: {v:?}"
    );
    assert_eq!(b.outputs_enabled(), [false, false], "outputs not off");
    let bad = b.violations();
    assert!(bad.is_empty(), "{bad:?}");
}

#[test]
fn the_travel_experiment_through_the_driver_matches_the_simulated_stage() {
    let (emu, config) = emulator(false);
    let mut rp = RedPitayaStage::connect(config).unwrap();
    assert!(rp.idn().contains("REDPITAYA"), "{}", rp.idn());
    let via_rp = travel::run(&mut rp, &travel::TravelSettings::default()).unwrap();
    let direct = travel::run(&mut sim(), &travel::TravelSettings::default()).unwrap();
    eprintln!("driver {via_rp:?}\ndirect {direct:?}");
    assert!(
        (via_rp.travel_x_um - direct.travel_x_um).abs() < 0.1,
        "{via_rp:?} vs {direct:?}"
    );
    assert!((via_rp.travel_y_um - direct.travel_y_um).abs() < 0.1);
    assert!((via_rp.coupling_x_pct - direct.coupling_x_pct).abs() < 0.05);
    assert!((via_rp.coupling_y_pct - direct.coupling_y_pct).abs() < 0.05);
    rp.go_safe().unwrap();
    assert_safe(&emu);
    assert!(rp.stats().segments > 10 && rp.stats().round_trip_ms > 0.0);
}

#[test]
fn an_identification_sweep_through_the_driver_fits_the_same_model() {
    let (emu, config) = emulator(false);
    let mut rp = RedPitayaStage::connect(config).unwrap();
    let settings = RecordSettings {
        axis: Axis::X,
        ..RecordSettings::default()
    };
    let via_rp = record_sweep(&mut rp, &settings).unwrap();
    let direct = record_sweep(&mut sim(), &settings).unwrap();
    let fit_of = |s: &piezo_workbench::sweep::Sweep| {
        let x = s.x.as_ref().unwrap();
        let fs = FitSettings::default();
        let p = problem_for(&x.voltage_v, &x.displacement_um, &fs).unwrap();
        fit(&p, &fs, &mut [], None).unwrap()
    };
    let (a, b) = (fit_of(&via_rp), fit_of(&direct));
    eprintln!(
        "driver {:?} rmse {}\ndirect {:?} rmse {}",
        a.params, a.rmse_um, b.params, b.rmse_um
    );
    assert!((a.params.k_um_per_v - b.params.k_um_per_v).abs() / b.params.k_um_per_v < 0.01);
    assert!(
        (a.params.alpha_um_per_v - b.params.alpha_um_per_v).abs() / b.params.alpha_um_per_v.abs()
            < 0.02
    );
    assert!(
        (a.rmse_um - b.rmse_um).abs() < 0.02,
        "RMSE {} vs {}",
        a.rmse_um,
        b.rmse_um
    );
    rp.go_safe().unwrap();
    assert_safe(&emu);
}

fn ramp(from: f64, to: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| from + (to - from) * (i + 1) as f64 / n as f64)
        .collect()
}

/// Drives to 60 V, arms `fault`, runs another block and checks the outcome.
fn fault_case(fault: Fault) -> String {
    let (emu, config) = emulator(false);
    let mut rp = RedPitayaStage::connect(config).unwrap();
    let mut m = Measurement::default();
    let up = ramp(0.0, 60.0, 20_000);
    rp.run_block(&up, &up, &mut m).unwrap();
    assert!((emu.board().amplifier_v()[0] - 60.0).abs() < 0.05);
    emu.inject(fault);
    let hold = vec![60.0; 20_000];
    let err = rp
        .run_block(&hold, &hold, &mut m)
        .expect_err("the fault must surface");
    assert!(matches!(err, StageError::Fault(_)), "{err:?}");
    assert!(
        m.is_empty(),
        "no partial data is returned as if it were whole"
    );
    assert_safe(&emu);
    assert_eq!(rp.applied_voltage_v(), [0.0, 0.0]);
    // And the driver works again.
    rp.run_block(&ramp(0.0, 10.0, 2000), &ramp(0.0, 10.0, 2000), &mut m)
        .unwrap();
    rp.go_safe().unwrap();
    assert_safe(&emu);
    err.to_string()
}

#[test]
fn a_dropped_connection_ends_at_0_v_with_a_clear_error() {
    let e = fault_case(Fault::DropAfter(2));
    assert!(
        e.contains("closed the connection") || e.contains("sending"),
        "{e}"
    );
}

#[test]
fn a_reply_later_than_the_timeout_ends_at_0_v_with_a_clear_error() {
    let e = fault_case(Fault::DelayNextReply(Duration::from_millis(900)));
    assert!(e.contains("no reply") && e.contains("500 ms"), "{e}");
}

#[test]
fn a_garbage_line_ends_at_0_v_with_a_clear_error() {
    let e = fault_case(Fault::GarbageNextReply);
    assert!(
        e.contains("unexpected reply") || e.contains("binary block"),
        "{e}"
    );
}

#[test]
fn a_lost_trigger_ends_at_0_v_with_a_clear_error() {
    let e = fault_case(Fault::LoseNextTrigger);
    assert!(e.contains("trigger lost"), "{e}");
}

#[test]
fn out_of_range_and_over_slew_waveforms_are_refused_before_sending() {
    let (emu, config) = emulator(false);
    let mut rp = RedPitayaStage::connect(config).unwrap();
    let mut m = Measurement::default();
    let before = emu.board().commands();
    let too_high = ramp(0.0, 151.0, 200_000);
    let e = rp
        .run_block(&too_high, &too_high, &mut m)
        .unwrap_err()
        .to_string();
    assert!(e.contains("outside the amplifier range"), "{e}");
    let jump = vec![5.0; 100];
    let e = rp.run_block(&jump, &jump, &mut m).unwrap_err().to_string();
    assert!(e.contains("slew limit"), "{e}");
    assert_eq!(
        emu.board().commands(),
        before,
        "nothing was sent for a refused block"
    );
}

#[test]
fn acquisitions_take_the_time_they_would_take_on_the_board() {
    let (emu, config) = emulator(true);
    let mut rp = RedPitayaStage::connect(config).unwrap();
    let mut m = Measurement::default();
    let t = Instant::now();
    let up = ramp(0.0, 30.0, 16_384);
    rp.run_block(&up, &up, &mut m).unwrap();
    let wall = t.elapsed().as_secs_f64();
    // One full buffer at 50 kHz is 0.328 s.
    assert!(wall >= 0.32, "a segment took only {wall} s");
    rp.go_safe().unwrap();
    drop(emu);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, .. ProptestConfig::default() })]
    #[test]
    fn random_trajectories_never_put_a_bad_waveform_on_the_wire(
        targets in proptest::collection::vec((-20.0f64..180.0, -20.0f64..180.0, 10usize..4000), 1..5)
    ) {
        let (emu, config) = emulator(false);
        let mut rp = RedPitayaStage::connect(config).unwrap();
        let mut m = Measurement::default();
        let mut at = [0.0, 0.0];
        for (x, y, n) in targets {
            let (xs, ys) = (ramp(at[0], x, n), ramp(at[1], y, n));
            match rp.run_block(&xs, &ys, &mut m) {
                Ok(()) => at = [x, y],
                Err(_) => at = rp.applied_voltage_v(),
            }
        }
        rp.go_safe().unwrap();
        let bad = emu.board().violations().to_vec();
        prop_assert!(bad.is_empty(), "{:?}", bad);
    }
}

/// A raw SCPI client: sends bytes, reads one CRLF line.
struct Raw(std::net::TcpStream, Vec<u8>);

impl Raw {
    fn connect(emu: &Emulator) -> Self {
        let s = std::net::TcpStream::connect(emu.addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        Raw(s, Vec::new())
    }
    fn send(&mut self, bytes: &[u8]) {
        use std::io::Write;
        self.0.write_all(bytes).unwrap();
    }
    fn line(&mut self) -> String {
        use std::io::Read;
        loop {
            if let Some(i) = self.1.windows(2).position(|w| w == b"\r\n") {
                let l: Vec<u8> = self.1.drain(..i + 2).take(i).collect();
                return String::from_utf8_lossy(&l).into_owned();
            }
            let mut b = [0u8; 65536];
            let n = self.0.read(&mut b).unwrap();
            assert!(n > 0, "closed");
            self.1.extend_from_slice(&b[..n]);
        }
    }
}

#[test]
fn the_emulator_speaks_the_scpi_dialect_and_records_what_it_was_sent() {
    let (emu, _) = emulator(false);
    let mut c = Raw::connect(&emu);
    // Several commands in one packet, long and short forms, any case.
    c.send(b"*idn?\r\nSYSTem:ERRor?\r\n");
    assert!(c.line().starts_with("REDPITAYA"));
    assert_eq!(c.line(), "0,\"No error\"");
    // One command split across packets.
    c.send(b"ACQuire:DECimation 25");
    std::thread::sleep(Duration::from_millis(30));
    c.send(b"00\r\nacq:dec?\r\n");
    assert_eq!(c.line(), "2500");
    // An unknown header goes on the error queue.
    c.send(b"SOUR1:FROBNICATE 3\r\nSYST:ERR?\r\nSYST:ERR?\r\n");
    assert!(c.line().starts_with("-113,"));
    assert!(c.line().starts_with('0'));
    // A burst, acquired and read back as ASCII: a 1 V table at 150 V/V is 150 V at once,
    // which the record flags as over the slew limit.
    c.send(b"OUTPUT1:STATE ON;SOUR1:BURS:STAT BURST;SOUR1:FREQ:FIX 3.0517578125\r\n");
    c.send(b"SOUR1:TRAC:DATA:DATA 1.0\r\nACQ:DATA:FORMAT ASCII;ACQ:START;ACQ:TRIG AWG_PE;SOUR:TRIG:INT\r\n");
    c.send(b"ACQ:TRIG:STAT?\r\nACQ:SOUR1:DATA?\r\n");
    assert_eq!(c.line(), "TD");
    let data = c.line();
    assert!(
        data.starts_with('{') && data.ends_with('}'),
        "{}",
        &data[..40.min(data.len())]
    );
    let values: Vec<f32> = data
        .trim_matches(|ch| ch == '{' || ch == '}')
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(values.len(), 16_384);
    // The sensor saw the stage move towards its 150 V position (~54 µm ≈ 0.9 V).
    assert!(values[16_000] > 0.5, "{}", values[16_000]);
    let b = emu.board();
    assert!(
        b.violations().iter().any(|v| v.contains("step")),
        "{:?}",
        b.violations()
    );
    assert!(b.checked_samples() >= 16_384);
    // The record keeps what was played, as amplifier volts: the 1 V table at 150 V/V.
    let last = b.record().last().expect("the burst is recorded");
    assert!(
        (last.amplifier_v[0][0] - 150.0).abs() < 0.05,
        "{}",
        last.amplifier_v[0][0]
    );
}

#[test]
fn a_host_closed_loop_runs_over_the_link_at_the_rate_it_allows() {
    use piezo_workbench::control::{
        ClosedLoop, ControlConfig, Mode, PidGains, Shape, Trajectory, run_trajectory,
    };
    let (emu, config) = emulator(true);
    let mut rp = RedPitayaStage::connect(config).unwrap();
    let caps = rp.capabilities();
    let max_hz = caps
        .host_loop_max_rate_hz
        .expect("the link reports its loop rate");
    eprintln!(
        "round trip {:.3} ms, host loop up to {max_hz:.0} Hz",
        rp.stats().round_trip_ms
    );
    let session = Session::paper_platform().unwrap();
    let models = [session.model.x.unwrap(), session.model.y.unwrap()];
    // 10 kHz is refused with the reason.
    let fast = ControlConfig {
        mode: Mode::Feedback,
        ..session.control.clone()
    };
    let e = ClosedLoop::new(&mut rp, fast, models)
        .err()
        .expect("10 kHz is too fast for the link")
        .to_string();
    assert!(e.contains("faster than this link allows"), "{e}");
    // 250 Hz (well inside what loopback allows), one sample's step per tick.
    let rate = 250.0;
    assert!(
        rate < max_hz,
        "loopback should allow {rate} Hz, measured {max_hz}"
    );
    let config = ControlConfig {
        mode: Mode::Feedback,
        control_rate_hz: rate,
        slew_v_per_s: 0.9 * rate,
        gains_x: PidGains {
            kp_v_per_um: 0.02,
            ki_v_per_um_s: 30.0,
            ..PidGains::default()
        },
        gains_y: PidGains {
            kp_v_per_um: 0.02,
            ki_v_per_um_s: 30.0,
            ..PidGains::default()
        },
        ..session.control.clone()
    };
    let step = Trajectory::new(
        Shape::Step {
            from_um: 0.0,
            to_um: 5.0,
            at_s: 0.05,
        },
        0.9,
    );
    let record = {
        let mut lp = ClosedLoop::new(&mut rp, config, models).unwrap();
        run_trajectory(&mut lp, &step, 5.0)
    };
    assert!(record.trips.is_empty(), "{:?}", record.trips);
    let last = record.samples.last().unwrap();
    eprintln!(
        "final {:?}, achieved {:.0} Hz over {} ticks",
        last.measured_um,
        rp.stats().host_loop_achieved_hz(),
        rp.stats().host_ticks
    );
    assert!(
        (last.measured_um[0] - 5.0).abs() < 0.3 && (last.measured_um[1] - 5.0).abs() < 0.3,
        "{last:?}"
    );
    assert!(rp.stats().host_ticks > 200);
    // Blocks are refused while the loop holds a level; go_safe walks it down and turns off.
    let mut m = Measurement::default();
    assert!(
        rp.run_block(&[1.0], &[1.0], &mut m)
            .unwrap_err()
            .to_string()
            .contains("host loop is holding")
    );
    rp.go_safe().unwrap();
    assert_safe(&emu);
}

#[test]
fn per_command_latency_shows_in_the_round_trip_and_the_loop_rate() {
    let session = Session::paper_platform().unwrap();
    let wiring = RedPitayaConfig::default();
    let emu = Emulator::start(
        "127.0.0.1:0",
        EmulatorConfig {
            stage: session.stage,
            wiring: wiring.clone(),
            latency: Duration::from_millis(2),
            real_time: false,
        },
    )
    .unwrap();
    let rp = RedPitayaStage::connect(RedPitayaConfig {
        address: emu.addr.to_string(),
        ..wiring
    })
    .unwrap();
    let s = rp.stats();
    assert!(
        s.round_trip_ms >= 2.0,
        "round trip {} ms with 2 ms latency",
        s.round_trip_ms
    );
    // One set and two reads per tick, half the period spare: at most 1/(4 × 2 ms).
    assert!(s.host_loop_rate_hz() <= 125.0, "{}", s.host_loop_rate_hz());
    assert_eq!(
        rp.capabilities().host_loop_max_rate_hz,
        Some(s.host_loop_rate_hz())
    );
}

/// A client that speaks to the board the way Red Pitaya's `redpitaya_scpi.py` does:
/// each command is a line ending in CRLF, each reply one line, and after every command
/// `check_error` reads `*STB?` as an integer and, when its error bit (4) is set, drains
/// the queue with `SYST:ERR:NEXT?` and `SYST:ERR:COUN?`. Every read has a 2 s timeout:
/// a call that hangs fails the test.
struct RpScpiClient {
    stream: std::net::TcpStream,
    pending: Vec<u8>,
}

impl RpScpiClient {
    fn connect(addr: std::net::SocketAddr) -> Self {
        let stream = std::net::TcpStream::connect(addr).unwrap();
        stream
            .set_read_timeout(Some(Duration::from_secs(2)))
            .unwrap();
        Self {
            stream,
            pending: Vec::new(),
        }
    }

    fn tx(&mut self, command: &str) {
        use std::io::Write;
        self.stream
            .write_all(format!("{command}\r\n").as_bytes())
            .unwrap();
    }

    fn rx(&mut self, after: &str) -> String {
        use std::io::Read;
        loop {
            if let Some(i) = self.pending.windows(2).position(|w| w == b"\r\n") {
                let line: Vec<u8> = self.pending.drain(..i + 2).take(i).collect();
                return String::from_utf8(line).unwrap();
            }
            let mut buf = [0u8; 65536];
            match self.stream.read(&mut buf) {
                Ok(0) => panic!("the board closed the connection after `{after}`"),
                Ok(n) => self.pending.extend_from_slice(&buf[..n]),
                Err(e) => panic!("no reply to `{after}` within 2 s: {e}"),
            }
        }
    }

    fn txrx(&mut self, query: &str) -> String {
        self.tx(query);
        self.rx(query)
    }

    /// `check_error`: the errors the board had queued, drained.
    fn check_error(&mut self) -> Vec<String> {
        let stb: u32 = self
            .txrx("*STB?")
            .trim()
            .parse()
            .expect("*STB? answers an integer");
        let mut errors = Vec::new();
        if stb & 0x4 != 0 {
            loop {
                let e = self.txrx("SYST:ERR:NEXT?");
                if e.starts_with("0,") {
                    break;
                }
                errors.push(e);
                if self.txrx("SYST:ERR:COUN?").trim() == "0" {
                    break;
                }
            }
        }
        errors
    }

    fn command(&mut self, command: &str) {
        self.tx(command);
        let errors = self.check_error();
        assert!(errors.is_empty(), "`{command}`: {errors:?}");
    }
}

#[test]
fn a_client_that_checks_errors_like_redpitaya_scpi_runs_a_burst_and_an_acquisition() {
    let (emu, _) = emulator(false);
    let mut c = RpScpiClient::connect(emu.addr);
    assert!(c.txrx("*IDN?").contains("REDPITAYA"));
    c.command("*CLS");
    // An arbitrary one-cycle burst on output 1, acquired on its trigger, as the
    // examples of Red Pitaya's documentation do it.
    let table: Vec<String> = (0..1000)
        .map(|i| {
            format!(
                "{:.4}",
                0.5 * (1.0 - (2.0 * std::f64::consts::PI * i as f64 / 1000.0).cos())
            )
        })
        .collect();
    for command in [
        "GEN:RST".to_owned(),
        "SOUR1:FUNC ARBITRARY".to_owned(),
        format!("SOUR1:TRAC:DATA:DATA {}", table.join(",")),
        "SOUR1:FREQ:FIX 100".to_owned(),
        "SOUR1:VOLT 0.2".to_owned(),
        "SOUR1:BURS:STAT BURST".to_owned(),
        "SOUR1:BURS:NCYC 1".to_owned(),
        "OUTPUT1:STATE ON".to_owned(),
        "ACQ:RST".to_owned(),
        "ACQ:DEC 64".to_owned(),
        "ACQ:DATA:FORMAT ASCII".to_owned(),
        "ACQ:DATA:UNITS VOLTS".to_owned(),
        "ACQ:START".to_owned(),
        "ACQ:TRIG AWG_PE".to_owned(),
        "SOUR1:TRIG:INT".to_owned(),
    ] {
        c.command(&command);
    }
    assert_eq!(c.txrx("ACQ:TRIG:STAT?"), "TD");
    assert!(c.check_error().is_empty());
    assert_eq!(c.txrx("ACQ:TRIG:FILL?"), "1");
    let data = c.txrx("ACQ:SOUR1:DATA?");
    let values = piezo_workbench::stage::redpitaya::scpi::parse_list(&data).unwrap();
    assert_eq!(values.len(), 16_384);
    assert!(c.check_error().is_empty());
    // The operation-complete query answers at once; every command completes in order.
    assert_eq!(c.txrx("*OPC?"), "1");
    // An unknown query answers (an empty line), pushes −113 and sets the command-error
    // event; check_error finds it, and *ESR? reads and clears the event.
    assert_eq!(c.txrx("ACQ:SOUR1:NOPE?"), "");
    let errors = c.check_error();
    assert_eq!(errors.len(), 1, "{errors:?}");
    assert!(errors[0].starts_with("-113,"), "{errors:?}");
    c.tx("FOO:BAR 1");
    assert_eq!(c.txrx("SYST:ERR:COUN?"), "1");
    assert_eq!(c.txrx("*ESR?"), "32");
    assert_eq!(c.txrx("*ESR?"), "0");
    // *CLS empties the queue; the queue's long and short forms agree.
    c.tx("*CLS");
    assert_eq!(c.txrx("SYSTEM:ERROR:COUNT?"), "0");
    assert_eq!(c.txrx("SYST:ERR?"), "0,\"No error\"");
    assert_eq!(c.txrx("*STB?"), "0");
    // *ESE enables the command-error event into the status byte's ESB bit (32).
    c.tx("*ESE 32");
    c.tx("FOO:BAR 1");
    assert_eq!(c.txrx("*STB?"), (4 | 32).to_string());
    c.tx("*CLS");
    c.command("OUTPUT1:STATE OFF");
}
