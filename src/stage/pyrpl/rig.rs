//! The board-side loop closed on the simulated stage: a [`Board`] between the twin's
//! sensors and amplifiers, wired and scaled as the session's `hardware` section says,
//! stepped together at the emulator's rate.
//!
//! The analog front end is the SCPI rig's (the same cables): a sensor channel reads
//! `(x − sensor_offset_um) / sensor_um_per_v` volts at its fast ADC, and an amplifier
//! drives `amplifier_offset_v + amplifier_gain_v_per_v · v` from its DAC's `v`. With the
//! default wiring (150 V/V, no offset) the DAC's 0 V is the actuator's 0 V, so a board
//! whose modules are off or disarmed leaves the stage at 0 V.

use super::board::Board;
use super::registers::{counts_to_volts, volts_to_counts};
use crate::stage::redpitaya::RedPitayaConfig;
use crate::stage::{SimStage, SimStageConfig, Stage, StageError};
use crate::validate::ConfigErrors;

/// The board on the twin.
#[derive(Debug, Clone)]
pub struct BoardRig {
    /// The board's DSP.
    pub board: Board,
    stage: SimStage,
    wiring: RedPitayaConfig,
    cycles_per_step: u64,
    measured_um: [f64; 2],
    steps: u64,
}

impl BoardRig {
    /// A rig stepping every `cycles_per_step` clock cycles of 8 ns: the twin is built
    /// from `stage` at that rate (125 MHz / `cycles_per_step`).
    pub fn new(
        mut stage: SimStageConfig,
        wiring: RedPitayaConfig,
        cycles_per_step: u32,
    ) -> Result<Self, ConfigErrors> {
        stage.sample_rate_hz = super::iir::CLOCK_HZ / f64::from(cycles_per_step.max(1));
        Ok(Self {
            board: Board::default(),
            stage: SimStage::new(stage)?,
            wiring,
            cycles_per_step: u64::from(cycles_per_step.max(1)),
            measured_um: [0.0; 2],
            steps: 0,
        })
    }

    /// The emulator's step, s.
    pub fn dt_s(&self) -> f64 {
        self.cycles_per_step as f64 * super::registers::CYCLE_S
    }

    /// Simulated time since the start, s.
    pub fn time_s(&self) -> f64 {
        self.steps as f64 * self.dt_s()
    }

    /// The twin's last sensor readings, µm.
    pub fn measured_um(&self) -> [f64; 2] {
        self.measured_um
    }

    /// The voltages at the actuators, V.
    pub fn applied_voltage_v(&self) -> [f64; 2] {
        self.stage.applied_voltage_v()
    }

    /// The ADC counts a sensor reading gives.
    fn adc_counts(&self, x_um: f64) -> i64 {
        volts_to_counts(self.wiring.sensor_v(x_um))
    }

    /// The amplifier's output for a DAC's counts, V.
    fn amplifier_v(&self, counts: i64) -> f64 {
        self.wiring.amplifier_v(counts_to_volts(counts))
    }

    /// Runs `steps` steps. On a fault of the twin the board is disarmed (every gain 0,
    /// every output off its DAC) and the stage ramped to 0 V, and the fault returned.
    pub fn run(&mut self, steps: u64) -> Result<(), StageError> {
        let (ix, iy) = (
            usize::from(self.wiring.in_x.clamp(1, 2) - 1),
            usize::from(self.wiring.in_y.clamp(1, 2) - 1),
        );
        let (ox, oy) = (
            usize::from(self.wiring.out_x.clamp(1, 2) - 1),
            usize::from(self.wiring.out_y.clamp(1, 2) - 1),
        );
        for _ in 0..steps {
            let mut adc = [0i64; 2];
            adc[ix] = self.adc_counts(self.measured_um[0]);
            adc[iy] = self.adc_counts(self.measured_um[1]);
            let dac = self.board.step(adc, self.cycles_per_step);
            let (vx, vy) = (self.amplifier_v(dac[ox]), self.amplifier_v(dac[oy]));
            match self.stage.hold(vx, vy, 1) {
                Ok(m) => self.measured_um = m,
                Err(e) => {
                    self.board.disarm();
                    // The fault, unless the ramp to 0 V failed after it: that one says
                    // the outputs may still be driven, and comes first.
                    return Err(match self.stage.go_safe() {
                        Ok(()) => e,
                        Err(safe) => safe,
                    });
                }
            }
            self.steps += 1;
        }
        Ok(())
    }

    /// Disarms the board and ramps the stage to 0 V: what the emulator does on a fault.
    pub fn go_safe(&mut self) -> Result<(), StageError> {
        self.board.disarm();
        self.stage.go_safe()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::pyrpl::monitor::RegisterBus;
    use crate::stage::pyrpl::registers::{
        dsp, dsp_base, i_register, p_register, pid, slot, to_word,
    };

    /// An integral loop on the board holds the stage at a setpoint, with the output
    /// limited to the amplifier's range; disarming leaves 0 V.
    #[test]
    fn an_integral_loop_on_the_board_holds_a_setpoint_and_disarms_to_zero_volts() {
        let mut rig =
            BoardRig::new(SimStageConfig::default(), RedPitayaConfig::default(), 1000).unwrap();
        let target_um = 20.0;
        let wiring = RedPitayaConfig::default();
        let sp = volts_to_counts(wiring.sensor_v(target_um));
        let (lo, hi) = (
            volts_to_counts(wiring.dac_v(0.0)),
            volts_to_counts(wiring.dac_v(150.0)),
        );
        let bus = &mut rig.board;
        let base = dsp_base(slot::PID0);
        // A board's PID computes input − setpoint: negative gains close a negative
        // feedback loop on a stage that moves up with voltage. ki: a 3 Hz crossover on
        // about 0.33 µm/V of plant (60 µm/V of sensor, 150 V/V of amplifier); an
        // integrator alone must stay below 2ζω of the lightly damped modes (about 8 Hz
        // here), which is what the damping loop is for.
        let ki = -(2.0 * std::f64::consts::PI * 3.0) / (0.33 * 150.0 / 60.0);
        for (offset, value) in [
            (dsp::INPUT, slot::IN1),
            (pid::SETPOINT, to_word(sp, 14)),
            (pid::P, to_word(p_register(0.0).unwrap(), 24)),
            (pid::I, to_word(i_register(ki).unwrap(), 24)),
            (pid::MIN_VOLTAGE, to_word(lo, 14)),
            (pid::MAX_VOLTAGE, to_word(hi, 14)),
            (dsp::OUTPUT_DIRECT, dsp::OUTPUT_OUT1),
        ] {
            bus.write(base + offset, value).unwrap();
        }
        rig.run(125_000 / 2).unwrap(); // 0.5 s
        let [x, _] = rig.measured_um();
        assert!((x - target_um).abs() < 0.05, "x at {x} µm");
        let [vx, vy] = rig.applied_voltage_v();
        assert!(vx > 10.0 && vx < 150.0 && vy.abs() < 1e-9, "{vx} V, {vy} V");
        rig.go_safe().unwrap();
        rig.run(10).unwrap();
        assert_eq!(rig.applied_voltage_v(), [0.0, 0.0]);
    }
}
