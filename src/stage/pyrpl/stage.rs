//! `--stage pyrpl://HOST:PORT` for open-loop work: a [`Stage`] that plays each block
//! through the board's two generators (asg0 on X's DAC, asg1 on Y's, once through the
//! table, holding the last value) and records the sensors with the scope, triggered by
//! the generators' start, so every open-loop experiment runs on it unchanged. The board's
//! loop modules stay disarmed; closed-loop work loads a loop onto them instead
//! ([`super::loader`], `experiment closed-loop --stage pyrpl://`).
//!
//! The rate is 125 MHz / a power of two (the scope's decimations; the generators step a
//! whole table index every `decimation` cycles): 2048 by default, 61.04 kHz. A block
//! holds at most 16 384 samples (the table and the buffer).

use super::client::{BoardError, PyrplBoard};
use super::registers::{
    self, asg, counts_to_volts, dsp, dsp_base, scope, slot, to_word, volts_to_counts,
};
use crate::stage::redpitaya::RedPitayaConfig;
use crate::stage::{Axis, Capabilities, Measurement, Stage, StageError};

/// The default decimation: 125 MHz / 2048 = 61.04 kHz.
pub const DEFAULT_DECIMATION: u32 = 2048;

/// Duration of the ramp to 0 V of [`Stage::go_safe`], s.
const SAFE_RAMP_S: f64 = 0.05;

/// A PyRPL board as an open-loop stage.
pub struct PyrplStage {
    board: PyrplBoard,
    address: String,
    decimation: u32,
    applied_v: [f64; 2],
    t_s: f64,
}

fn fault(e: BoardError) -> StageError {
    StageError::Fault(e.to_string())
}

impl PyrplStage {
    /// Connects to the board at `address` (`HOST:PORT`) with the session's `wiring`
    /// and disarms it.
    pub fn connect(address: &str, wiring: RedPitayaConfig) -> Result<Self, StageError> {
        crate::validate::ConfigErrors::check(crate::validate::Validate::errors(
            &wiring, "hardware",
        ))
        .map_err(|errors| StageError::Fault(format!("invalid wiring: {errors}")))?;
        Ok(Self {
            board: PyrplBoard::connect(address, wiring).map_err(fault)?,
            address: address.to_owned(),
            decimation: DEFAULT_DECIMATION,
            applied_v: [0.0; 2],
            t_s: 0.0,
        })
    }

    fn sample_rate_hz(&self) -> f64 {
        1.0 / (f64::from(self.decimation) * registers::CYCLE_S)
    }

    /// A table of voltages as DAC counts, padded with its last value.
    fn table(&self, v: &[f64]) -> Vec<u32> {
        let w = &self.board.wiring;
        let mut t: Vec<u32> = v
            .iter()
            .map(|&x| to_word(volts_to_counts(w.dac_v(x)), registers::SIGNAL_BITS))
            .collect();
        let last = t.last().copied().unwrap_or(0);
        t.resize(asg::TABLE_LEN, last);
        t
    }

    /// Plays `x_v`, `y_v` once and records both sensors over the same samples.
    fn play(&mut self, x_v: &[f64], y_v: &[f64]) -> Result<[Vec<i64>; 2], BoardError> {
        let w = self.board.wiring.clone();
        let (tx, ty) = (self.table(x_v), self.table(y_v));
        let (out_x, in_x) = super::loader::channels(&w, Axis::X);
        let (out_y, in_y) = super::loader::channels(&w, Axis::Y);
        let inputs = [in_x, in_y];
        let decimation = self.decimation;
        // One table index every `decimation` cycles: the counter wraps at 2^30 = 2^14
        // indices of 2^16.
        let step = (1u32 << 16) / decimation;
        self.board
            .with_bus(|bus| {
                for (k, table) in [tx, ty].iter().enumerate() {
                    // Amplitude 1 (2^13), no offset: the output is the table.
                    super::client::load_generator(bus, k as u32, table, 1 << 13, step)?;
                }
                bus.write(dsp_base(slot::ASG0) + dsp::OUTPUT_DIRECT, out_x)?;
                bus.write(dsp_base(slot::ASG1) + dsp::OUTPUT_DIRECT, out_y)?;
                bus.read(asg::BASE + asg::CONFIG)
            })
            .and_then(|config| {
                // The scope waits for the generators' start; both start in one write.
                let start = super::client::start_word(config, [true, true], asg::ONCE | 1);
                self.board
                    .record_triggered(inputs, decimation, scope::TRIGGER_ASG0, Some(start))
            })
            .map(|rec| rec.channels)
    }
}

impl Stage for PyrplStage {
    fn name(&self) -> String {
        format!("PyRPL board at {}", self.address)
    }

    fn capabilities(&self) -> Capabilities {
        let w = &self.board.wiring;
        Capabilities {
            sample_rate_hz: self.sample_rate_hz(),
            host_closed_loop: false,
            host_loop_max_rate_hz: None,
            max_block_len: Some(asg::TABLE_LEN),
            voltage_min_v: w.amplifier_min_v,
            voltage_max_v: w.amplifier_max_v,
        }
    }

    fn run_block(
        &mut self,
        x_v: &[f64],
        y_v: &[f64],
        out: &mut Measurement,
    ) -> Result<(), StageError> {
        out.clear();
        crate::stage::check_lengths(x_v, y_v)?;
        if x_v.is_empty() {
            return Ok(());
        }
        if x_v.len() > asg::TABLE_LEN {
            return Err(StageError::Fault(format!(
                "a block of {} samples: the board's generators hold {}",
                x_v.len(),
                asg::TABLE_LEN
            )));
        }
        let rate = self.sample_rate_hz();
        let w = self.board.wiring.clone();
        w.check_waveform_at(Axis::X, self.applied_v[0], x_v, rate)?;
        w.check_waveform_at(Axis::Y, self.applied_v[1], y_v, rate)?;
        let channels = self.play(x_v, y_v).map_err(fault)?;
        self.applied_v = [
            x_v.last().copied().unwrap_or(0.0),
            y_v.last().copied().unwrap_or(0.0),
        ];
        let um = |c: i64| w.position_um(counts_to_volts(c));
        let dt = 1.0 / rate;
        for i in 0..x_v.len() {
            out.t_s.push(self.t_s + i as f64 * dt);
            out.x_um.push(um(channels[0][i]));
            out.y_um.push(um(channels[1][i]));
        }
        self.t_s += x_v.len() as f64 * dt;
        Ok(())
    }

    fn go_safe(&mut self) -> Result<(), StageError> {
        let n = (SAFE_RAMP_S * self.sample_rate_hz()).ceil() as usize;
        let [x0, y0] = self.applied_v;
        let shape =
            |i: usize| 0.5 * (1.0 + (std::f64::consts::PI * (i + 1) as f64 / n as f64).cos());
        let x: Vec<f64> = (0..n).map(|i| x0 * shape(i)).collect();
        let y: Vec<f64> = (0..n).map(|i| y0 * shape(i)).collect();
        let mut m = Measurement::default();
        let ramped = self.run_block(&x, &y, &mut m);
        let disarmed = self.board.disarm().map_err(fault);
        self.applied_v = [0.0; 2];
        ramped.and(disarmed)
    }

    fn applied_voltage_v(&self) -> [f64; 2] {
        self.applied_v
    }
}
