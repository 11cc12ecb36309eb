//! The rig's wiring and analog scaling (the session's `hardware` section), the driver's
//! limits, and the `redpitaya://` address form.

use serde::{Deserialize, Serialize};

use super::ByteOrder;
use crate::stage::{Axis, StageError};
use crate::validate::{FieldError, Validate, check_range};

/// Samples in one generator table and one acquisition buffer.
pub const SEGMENT_LEN: usize = 16_384;

/// The fastest host loop the driver offers, Hz, whatever the round trip.
pub const HOST_LOOP_MAX_HZ: f64 = 1000.0;

/// Consecutive host-loop ticks over twice their period after which the driver stops the
/// loop: a loop whose period stretches is not the loop its gains were tuned for.
pub(super) const OVERRUN_TICKS: u32 = 5;

/// The ADC and DAC base clock, Hz.
pub const BASE_CLOCK_HZ: f64 = 125e6;

/// The rig's wiring and analog scaling, as the session records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RedPitayaConfig {
    /// Board address, `HOST:PORT` (the SCPI server listens on 5000).
    pub address: String,
    /// Amplifier gain, V out per V in.
    pub amplifier_gain_v_per_v: f64,
    /// Amplifier output at 0 V in, V.
    pub amplifier_offset_v: f64,
    /// Lowest voltage the driver will command, V.
    pub amplifier_min_v: f64,
    /// Highest voltage the driver will command, V.
    pub amplifier_max_v: f64,
    /// Fastest voltage change the driver will command, V/s.
    pub slew_v_per_s: f64,
    /// Sensor scale, µm per V at the ADC.
    pub sensor_um_per_v: f64,
    /// Sensor reading at 0 V, µm.
    pub sensor_offset_um: f64,
    /// Generator output driving the X amplifier (1 or 2).
    pub out_x: u8,
    /// Generator output driving the Y amplifier.
    pub out_y: u8,
    /// Input reading the X sensor channel (1 or 2).
    pub in_x: u8,
    /// Input reading the Y sensor channel.
    pub in_y: u8,
    /// Acquisition decimation (`ACQ:DEC`): rate = 125 MHz / decimation.
    pub decimation: u32,
    /// Timeout of every read, ms.
    pub timeout_ms: u64,
    /// Byte order of binary sample blocks.
    pub byte_order: ByteOrder,
}

impl Default for RedPitayaConfig {
    fn default() -> Self {
        Self {
            address: "127.0.0.1:5000".into(),
            amplifier_gain_v_per_v: 150.0,
            amplifier_offset_v: 0.0,
            amplifier_min_v: 0.0,
            amplifier_max_v: 150.0,
            slew_v_per_s: 50_000.0,
            sensor_um_per_v: 60.0,
            sensor_offset_um: 0.0,
            out_x: 1,
            out_y: 2,
            in_x: 1,
            in_y: 2,
            decimation: 2500,
            timeout_ms: 2000,
            byte_order: ByteOrder::Big,
        }
    }
}

impl Validate for RedPitayaConfig {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        check_range(
            errors,
            path,
            "amplifier_gain_v_per_v",
            self.amplifier_gain_v_per_v,
            1.0,
            1000.0,
            "V/V",
        );
        check_range(
            errors,
            path,
            "amplifier_offset_v",
            self.amplifier_offset_v,
            -200.0,
            200.0,
            "V",
        );
        check_range(
            errors,
            path,
            "amplifier_min_v",
            self.amplifier_min_v,
            -200.0,
            200.0,
            "V",
        );
        check_range(
            errors,
            path,
            "amplifier_max_v",
            self.amplifier_max_v,
            self.amplifier_min_v,
            1000.0,
            "V",
        );
        check_range(
            errors,
            path,
            "slew_v_per_s",
            self.slew_v_per_s,
            1.0,
            1e7,
            "V/s",
        );
        check_range(
            errors,
            path,
            "sensor_um_per_v",
            self.sensor_um_per_v,
            1e-3,
            1e4,
            "µm/V",
        );
        check_range(
            errors,
            path,
            "sensor_offset_um",
            self.sensor_offset_um,
            -1e4,
            1e4,
            "µm",
        );
        for (name, v) in [
            ("out_x", self.out_x),
            ("out_y", self.out_y),
            ("in_x", self.in_x),
            ("in_y", self.in_y),
        ] {
            check_range(errors, path, name, f64::from(v), 1.0, 2.0, "");
        }
        if self.out_x == self.out_y {
            errors.push(FieldError {
                field: crate::validate::join(path, "out_y"),
                value: self.out_y.to_string(),
                expected: "a different output from out_x".into(),
            });
        }
        let dec_ok =
            matches!(self.decimation, 1 | 2 | 4 | 8) || (16..=65_536).contains(&self.decimation);
        if !dec_ok {
            errors.push(FieldError {
                field: crate::validate::join(path, "decimation"),
                value: self.decimation.to_string(),
                expected: "1, 2, 4, 8 or 16 to 65536".into(),
            });
        }
        check_range(
            errors,
            path,
            "timeout_ms",
            self.timeout_ms as f64,
            10.0,
            60_000.0,
            "ms",
        );
    }
}

impl RedPitayaConfig {
    /// Sample rate of generator and acquisition, Hz.
    pub fn sample_rate_hz(&self) -> f64 {
        BASE_CLOCK_HZ / f64::from(self.decimation)
    }

    /// DAC volts for an amplifier voltage.
    pub fn dac_v(&self, amplifier_v: f64) -> f64 {
        (amplifier_v - self.amplifier_offset_v) / self.amplifier_gain_v_per_v
    }

    /// Amplifier volts for a DAC voltage.
    pub fn amplifier_v(&self, dac_v: f64) -> f64 {
        self.amplifier_offset_v + self.amplifier_gain_v_per_v * dac_v
    }

    /// Position for an ADC voltage, µm.
    pub fn position_um(&self, adc_v: f64) -> f64 {
        self.sensor_offset_um + self.sensor_um_per_v * adc_v
    }

    /// ADC voltage for a position.
    pub fn sensor_v(&self, position_um: f64) -> f64 {
        (position_um - self.sensor_offset_um) / self.sensor_um_per_v
    }

    /// Checks one axis' amplifier voltages (range, and slew from `from_v`), naming the
    /// first bad sample.
    pub fn check_waveform(&self, axis: Axis, from_v: f64, v: &[f64]) -> Result<(), StageError> {
        self.check_waveform_at(axis, from_v, v, self.sample_rate_hz())
    }

    /// [`Self::check_waveform`] for a waveform at `sample_rate_hz` (a board that plays
    /// at another rate than `decimation` gives).
    pub fn check_waveform_at(
        &self,
        axis: Axis,
        from_v: f64,
        v: &[f64],
        sample_rate_hz: f64,
    ) -> Result<(), StageError> {
        let max_step = self.slew_v_per_s / sample_rate_hz * (1.0 + 1e-9) + 1e-12;
        let mut previous = from_v;
        for (index, &value) in v.iter().enumerate() {
            if !value.is_finite() {
                return Err(StageError::NonFiniteVoltage { axis, index, value });
            }
            if value < self.amplifier_min_v - 1e-9 || value > self.amplifier_max_v + 1e-9 {
                return Err(StageError::Fault(format!(
                    "refused before sending: {axis:?} sample {index} is {value:.3} V, outside the amplifier range {}–{} V",
                    self.amplifier_min_v, self.amplifier_max_v
                )));
            }
            if (value - previous).abs() > max_step {
                return Err(StageError::Fault(format!(
                    "refused before sending: {axis:?} sample {index} steps {:.3} V in one sample ({:.0} V/s), over the {} V/s slew limit",
                    value - previous,
                    (value - previous).abs() * sample_rate_hz,
                    self.slew_v_per_s
                )));
            }
            previous = value;
        }
        Ok(())
    }
}

/// Parses `redpitaya://HOST:PORT`.
pub fn parse_url(url: &str) -> Option<String> {
    url.strip_prefix("redpitaya://")
        .map(|a| a.trim_end_matches('/').to_owned())
        .filter(|a| !a.is_empty())
}
