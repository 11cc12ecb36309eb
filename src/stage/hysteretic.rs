//! A quasi-static simulated stage whose hysteresis is of a richer class than the twin's
//! Bouc–Wen: each axis is a [`ClassModel`] (asymmetric Bouc–Wen or Prandtl–Ishlinskii,
//! as fitted to a record), read by a sensor with white noise, with no mechanical
//! dynamics. It stands in for a stack of that class where the drive is slow against the
//! stage's modes (a 0.5 Hz sine against modes at hundreds of hertz), so that a
//! feedforward can be judged on a material it was not built from. `--stage
//! class:SESSION.json` on the command line.
//!
//! Conventions are those of the simulated stage: the stack is conditioned over the
//! amplifier's range and rests at its lower rail, where the sensor reads 0; a fault
//! (non-finite input) leaves the outputs at 0 V.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::{Axis, Capabilities, Measurement, Stage, StageError};
use crate::hysteresis::class::{ClassForward, ClassModel};

/// The stage.
#[derive(Debug, Clone)]
pub struct HystereticStage {
    axes: [ClassForward; 2],
    models: [ClassModel; 2],
    rails_v: (f64, f64),
    sample_rate_hz: f64,
    noise_um: f64,
    rng: Xoshiro256PlusPlus,
    applied_v: [f64; 2],
    sample: u64,
}

impl HystereticStage {
    /// A stage of the two axes' models over the rails `rails_v`, sampled at
    /// `sample_rate_hz`, with sensor noise of `noise_um` rms from `seed`.
    pub fn new(
        models: [ClassModel; 2],
        rails_v: (f64, f64),
        sample_rate_hz: f64,
        noise_um: f64,
        seed: u64,
    ) -> Self {
        let axes = models
            .clone()
            .map(|m| ClassForward::at_rest(m, rails_v.0, rails_v.1));
        Self {
            axes,
            models,
            rails_v,
            sample_rate_hz,
            noise_um,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
            applied_v: [rails_v.0; 2],
            sample: 0,
        }
    }

    fn noise(&mut self) -> f64 {
        if self.noise_um > 0.0 {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            self.noise_um * z
        } else {
            0.0
        }
    }

    /// Both axes back at rest at the lower rail, conditioned as at the start.
    fn reset_to_rest(&mut self) {
        let (lo, hi) = self.rails_v;
        self.axes = self
            .models
            .clone()
            .map(|m| ClassForward::at_rest(m, lo, hi));
        self.applied_v = [lo; 2];
    }
}

impl Stage for HystereticStage {
    fn name(&self) -> String {
        format!(
            "quasi-static stage ({} / {})",
            self.models[0].class().name(),
            self.models[1].class().name()
        )
    }

    fn capabilities(&self) -> Capabilities {
        Capabilities {
            sample_rate_hz: self.sample_rate_hz,
            host_closed_loop: true,
            host_loop_max_rate_hz: None,
            max_block_len: None,
            voltage_min_v: self.rails_v.0,
            voltage_max_v: self.rails_v.1,
        }
    }

    fn run_block(
        &mut self,
        x_v: &[f64],
        y_v: &[f64],
        out: &mut Measurement,
    ) -> Result<(), StageError> {
        out.clear();
        super::check_lengths(x_v, y_v)?;
        if let Err(e) = super::check_finite(x_v, y_v) {
            self.reset_to_rest();
            return Err(e);
        }
        let (lo, hi) = self.rails_v;
        for (&ux, &uy) in x_v.iter().zip(y_v) {
            let u = [ux.clamp(lo, hi), uy.clamp(lo, hi)];
            let x = self.axes[0].step(u[0]) + self.noise();
            let y = self.axes[1].step(u[1]) + self.noise();
            self.applied_v = u;
            out.t_s.push(self.sample as f64 / self.sample_rate_hz);
            out.x_um.push(x);
            out.y_um.push(y);
            self.sample += 1;
        }
        if out.x_um.iter().chain(&out.y_um).any(|v| !v.is_finite()) {
            out.clear();
            self.reset_to_rest();
            return Err(StageError::Diverged { axis: Axis::X });
        }
        Ok(())
    }

    fn go_safe(&mut self) -> Result<(), StageError> {
        // To 0 V (inside the rails) in a ramp of one volt a sample, as a stack would be
        // discharged.
        let safe = 0.0f64.clamp(self.rails_v.0, self.rails_v.1);
        let toward = |u: f64| {
            if u > safe {
                (u - 1.0).max(safe)
            } else {
                (u + 1.0).min(safe)
            }
        };
        let [mut ux, mut uy] = self.applied_v;
        while ux != safe || uy != safe {
            ux = toward(ux);
            uy = toward(uy);
            self.axes[0].step(ux);
            self.axes[1].step(uy);
            self.sample += 1;
        }
        self.applied_v = [ux, uy];
        Ok(())
    }

    fn applied_voltage_v(&self) -> [f64; 2] {
        self.applied_v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hysteresis::prandtl_ishlinskii::PrandtlIshlinskii;

    fn stage() -> HystereticStage {
        let thresholds_v: Vec<f64> = (1..=6).map(|i| 20.0 * i as f64).collect();
        let model = ClassModel::PrandtlIshlinskii {
            model: PrandtlIshlinskii {
                weights_um_per_v: vec![0.02; 6],
                thresholds_v,
                linear_um_per_v: 0.1,
                quadratic_um_per_v2: 3e-4,
                x0_um: 0.0,
            },
        };
        HystereticStage::new([model.clone(), model], (0.0, 150.0), 10_000.0, 0.0, 1)
    }

    #[test]
    fn it_reads_zero_at_rest_rises_with_the_drive_and_a_fault_leaves_it_at_zero_volts() {
        let mut s = stage();
        let mut out = Measurement::default();
        s.run_block(&[0.0], &[0.0], &mut out).unwrap();
        assert_eq!((out.x_um[0], out.y_um[0]), (0.0, 0.0));
        let ramp: Vec<f64> = (0..=100).map(|i| i as f64).collect();
        s.run_block(&ramp, &ramp, &mut out).unwrap();
        assert!(
            out.x_um.windows(2).all(|w| w[1] >= w[0]),
            "monotone on a rising ramp"
        );
        assert!(out.x_um[100] > 10.0, "{}", out.x_um[100]);
        let e = s
            .run_block(&[10.0, f64::NAN], &[0.0, 0.0], &mut out)
            .unwrap_err();
        assert!(
            matches!(
                e,
                StageError::NonFiniteVoltage {
                    axis: Axis::X,
                    index: 1,
                    ..
                }
            ),
            "{e}"
        );
        assert_eq!(s.applied_voltage_v(), [0.0, 0.0]);
        s.run_block(&[80.0], &[80.0], &mut out).unwrap();
        s.go_safe().unwrap();
        assert_eq!(s.applied_voltage_v(), [0.0, 0.0]);
    }
}
