//! The closed-loop measurement of [`crate::control::response`], run on a board-side loop:
//! the board's generators make the stimulus and its scope records the response, so the
//! loop measured is the one on the FPGA, with nothing of the host in it.
//!
//! At each frequency:
//! - **T and S**: asg0 (the reference the loaded loop follows, see [`super::loader`])
//!   plays `centre + a sin(2π f t)`; the scope records the sensor and asg0. The record
//!   (16 384 samples, its decimation the shortest that holds the settling and measuring
//!   periods the host measurement uses) is fitted by the same lock-in over its tail.
//! - **L at the plant input**: asg0 holds the centre and asg1 adds a sine d to the axis's
//!   DAC; the scope records the DAC (u = d + the loop's own output) and asg1, and
//!   `L = d/u − 1`.

use std::f64::consts::TAU;

use nalgebra::Complex;

use crate::control::response::{
    LockIn, LoopResponse, ResponsePoint, ResponseSettings, figures, grid, ratio,
};
use crate::stage::pyrpl::client::{BoardError, PyrplBoard};
use crate::stage::pyrpl::loader::BoardLoop;
use crate::stage::pyrpl::registers::{COUNTS_PER_V, dsp, scope, slot, volts_to_counts};

/// The DAC test signal for the loop gain, counts (0.3 V at the amplifier with the
/// default wiring: enough above the DAC's 18 mV steps for the lock-in).
const INJECTION_COUNTS: i64 = 16;

/// Settling and measuring periods at `f` (those of the host measurement).
fn periods(f: f64) -> (f64, f64) {
    ((0.05 * f).ceil().max(3.0), (0.1 * f).ceil().max(5.0))
}

/// The shortest decimation (a power of two) whose record holds `seconds`.
fn decimation_for(seconds: f64) -> u32 {
    let needed = seconds / (scope::LEN as f64 * crate::stage::pyrpl::registers::CYCLE_S);
    let mut d = 1u32;
    while f64::from(d) < needed && d < 65_536 {
        d *= 2;
    }
    d
}

/// The lock-in components of two channels at `f` over the record's samples from
/// `from`, each about `centre` (counts).
fn lock_in(
    record: &crate::stage::pyrpl::client::Record,
    f: f64,
    from: usize,
    centre: [f64; 2],
) -> [LockIn; 2] {
    let mut sums = [LockIn::default(); 2];
    let n = record.channels[0].len();
    let span = (n - from).max(1) as f64;
    for i in from..n {
        let phase = TAU * f * i as f64 * record.dt_s;
        let t = (i - from) as f64 / span;
        for k in 0..2 {
            sums[k].push(record.channels[k][i] as f64 - centre[k], phase, t);
        }
    }
    sums
}

/// Measures the loaded loop of `plan`'s axis about `s.center_um` (`progress` sees the
/// fraction done). Leaves the reference at the centre and the test signal off.
pub fn measure_on_board(
    board: &mut PyrplBoard,
    plan: &BoardLoop,
    s: &ResponseSettings,
    progress: &mut dyn FnMut(f64),
) -> Result<LoopResponse, BoardError> {
    let w = board.wiring.clone();
    let (dac_code, adc) = crate::stage::pyrpl::loader::channels(&w, plan.axis());
    let dac_slot = if dac_code == dsp::OUTPUT_OUT2 {
        slot::OUT2
    } else {
        slot::OUT1
    };
    let counts_per_um = COUNTS_PER_V / w.sensor_um_per_v;
    let centre = volts_to_counts(w.sensor_v(s.center_um));
    let amplitude = (s.amplitude_um * counts_per_um).round() as i64;
    let freqs = grid(s, 1.0 / 125e3);
    let mut points = Vec::new();
    // Settle at the centre.
    board.play_sine(0, 1.0, 0, centre, dsp::OUTPUT_OFF)?;
    board.play_sine(1, 1.0, 0, 0, dsp::OUTPUT_OFF)?;
    board.record([adc, slot::ASG0], decimation_for(0.3))?;
    for (j, &f) in freqs.iter().enumerate() {
        let (settle, measure) = periods(f);
        let decimation = decimation_for((settle + measure) / f);
        // T: the reference's sine, the sensor against the reference.
        board.play_sine(0, f, amplitude, centre, dsp::OUTPUT_OFF)?;
        let rec = board.record([adc, slot::ASG0], decimation)?;
        let from = ((settle / f) / rec.dt_s).ceil() as usize;
        let c = centre as f64;
        let [y, r] = lock_in(&rec, f, from.min(rec.channels[0].len() - 2), [c, c]);
        let (t_mag, t_ph) = ratio(y, r);
        // S = e/r = 1 − T.
        let t = Complex::from_polar(t_mag, t_ph);
        let s_mag = (Complex::new(1.0, 0.0) - t).norm();
        // L: the test signal on the DAC, the reference held.
        board.play_sine(0, 1.0, 0, centre, dsp::OUTPUT_OFF)?;
        board.play_sine(1, f, INJECTION_COUNTS, 0, dac_code)?;
        let rec = board.record([dac_slot, slot::ASG1], decimation)?;
        board.play_sine(1, 1.0, 0, 0, dsp::OUTPUT_OFF)?;
        let [u, d] = lock_in(&rec, f, from.min(rec.channels[0].len() - 2), [0.0, 0.0]);
        let (m, ph) = ratio(d, u);
        let l = Complex::from_polar(m, ph) - 1.0;
        points.push(ResponsePoint {
            freq_hz: f,
            t_db: 20.0 * t_mag.log10(),
            t_deg: t_ph.to_degrees(),
            s_db: 20.0 * s_mag.log10(),
            l_db: 20.0 * l.norm().log10(),
            l_deg: l.arg().to_degrees(),
            s_loop_db: -20.0 * (l + 1.0).norm().log10(),
        });
        progress((j + 1) as f64 / freqs.len() as f64);
    }
    let mut trips = Vec::new();
    let overflow = board.read(
        crate::stage::pyrpl::registers::dsp_base(slot::IIR)
            + crate::stage::pyrpl::registers::iir::OVERFLOW,
    )?;
    if overflow != 0 {
        trips.push(format!(
            "the board's IIR overflowed during the measurement (flags {overflow:#x})"
        ));
    }
    Ok(figures(points, None, trips))
}

/// A sine tracked by the board-side loop.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct BoardTracking {
    /// Frequency, Hz.
    pub freq_hz: f64,
    /// Stroke (peak to peak), µm.
    pub stroke_um: f64,
    /// RMS of reference − position over the measured cycles, µm.
    pub rms_err_um: f64,
    /// Largest |reference − position|, µm.
    pub max_err_um: f64,
    /// The RMS error as % of the stroke.
    pub e_rms_pct: f64,
    /// The largest error as % of the stroke.
    pub err_pct: f64,
    /// The position's lag behind the reference at the sine's frequency, degrees.
    pub phase_lag_deg: f64,
    /// Cycles measured (after three to settle).
    pub cycles: f64,
    /// Samples measured.
    pub samples: usize,
}

/// The board-side loop of `plan` follows `centre ± stroke/2` at `freq_hz`, played by the
/// reference generator; the scope records it. Three cycles settle, then at least
/// `cycles` are measured (as many as the record holds). Leaves the reference at the
/// centre.
pub fn track_sine_on_board(
    board: &mut PyrplBoard,
    plan: &BoardLoop,
    freq_hz: f64,
    stroke_um: f64,
    centre_um: f64,
    cycles: f64,
) -> Result<BoardTracking, BoardError> {
    let w = board.wiring.clone();
    let (_, adc) = crate::stage::pyrpl::loader::channels(&w, plan.axis());
    let um_per_count = w.sensor_um_per_v / COUNTS_PER_V;
    let centre = volts_to_counts(w.sensor_v(centre_um));
    let amplitude = (0.5 * stroke_um / um_per_count).round() as i64;
    board.play_sine(0, 1.0, 0, centre, dsp::OUTPUT_OFF)?;
    board.record([adc, slot::ASG0], decimation_for(0.2))?;
    board.play_sine(0, freq_hz, amplitude, centre, dsp::OUTPUT_OFF)?;
    let settle = 3.0;
    let rec = board.record(
        [adc, slot::ASG0],
        decimation_for((settle + cycles) / freq_hz),
    )?;
    board.play_sine(0, 1.0, 0, centre, dsp::OUTPUT_OFF)?;
    let from = ((settle / freq_hz) / rec.dt_s).ceil() as usize;
    let n = rec.channels[0].len();
    let from = from.min(n - 2);
    let (mut sum2, mut worst) = (0.0f64, 0.0f64);
    for i in from..n {
        let e = (rec.channels[1][i] - rec.channels[0][i]) as f64 * um_per_count;
        sum2 += e * e;
        worst = worst.max(e.abs());
    }
    let samples = n - from;
    let rms = (sum2 / samples as f64).sqrt();
    let c = centre as f64;
    let [y, r] = lock_in(&rec, freq_hz, from, [c, c]);
    let (_, phase) = ratio(y, r);
    Ok(BoardTracking {
        freq_hz,
        stroke_um,
        rms_err_um: rms,
        max_err_um: worst,
        e_rms_pct: 100.0 * rms / stroke_um,
        err_pct: 100.0 * worst / stroke_um,
        phase_lag_deg: -phase.to_degrees(),
        cycles: samples as f64 * rec.dt_s * freq_hz,
        samples,
    })
}
