//! A gyro that is a gyro: it measures angular rate, with white rate noise (whose
//! integral is the angle random walk), a bias that wanders (a first-order Gauss–Markov
//! process: its bias instability over a correlation time), and the same latency as the
//! displacement gyro. The stabiliser integrates it to an image shift with a leak (a
//! first-order high-pass at [`RateGyro::corner_hz`]), as a camera's OIS does: below the
//! corner the bias's ramp and the random walk's drift would grow without end, and the
//! motion there is the pointing system's, not the stabiliser's.
//!
//! ## The defaults
//!
//! - Rate noise density 0.0028 °/s/√Hz: the figure TDK InvenSense gives for its
//!   ICM-42688-P ("gyroscope rate noise spectral density"), a MEMS gyro of the class OIS
//!   modules use; quoted from memory, not re-checked here (no copy of the datasheet was
//!   reachable). Its angle random walk is the same figure, 0.0028 °/√s (0.17 °/√h).
//! - Bias instability 5 °/h over a 100 s correlation time: an assumed figure typical of
//!   the class; the datasheet gives none.
//! - Focal length 4.5 mm (a phone camera module's), which turns the angle into image
//!   shift: 1° is 78.5 µm.
//! - The leak's corner 1 Hz.
//!
//! The image shift the stabiliser is responsible for is the same first-order high-pass
//! of the true shift; the residual is reported against it and against the unfiltered
//! shift.

use super::*;

/// The rate gyro's figures and the stabiliser's leak.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RateGyro {
    /// White rate noise, °/s/√Hz (one-sided).
    pub rate_noise_dps_rthz: f64,
    /// The bias's rms (its instability), °/h.
    pub bias_instability_dph: f64,
    /// The bias's correlation time, s.
    pub bias_tau_s: f64,
    /// The lens's focal length, mm: image shift per angle.
    pub focal_length_mm: f64,
    /// The stabiliser's leak: the integrator's high-pass corner, Hz.
    pub corner_hz: f64,
}

impl Default for RateGyro {
    fn default() -> Self {
        Self {
            rate_noise_dps_rthz: 0.0028,
            bias_instability_dph: 5.0,
            bias_tau_s: 100.0,
            focal_length_mm: 4.5,
            corner_hz: 1.0,
        }
    }
}

impl RateGyro {
    /// Image shift per degree, µm.
    pub fn um_per_deg(&self) -> f64 {
        self.focal_length_mm * 1e3 * PI / 180.0
    }

    /// Checks the figures.
    pub(super) fn check(&self, dt_s: f64) -> Result<(), AirborneError> {
        let bad = |name: &'static str, value: f64| AirborneError::Setting {
            name,
            value,
            expected: "a finite number in its range",
        };
        let r = |v: f64, lo: f64, hi: f64| v.is_finite() && v >= lo && v <= hi;
        if !r(self.rate_noise_dps_rthz, 0.0, 10.0) {
            return Err(bad("rate_noise_dps_rthz", self.rate_noise_dps_rthz));
        }
        if !r(self.bias_instability_dph, 0.0, 1e4) {
            return Err(bad("bias_instability_dph", self.bias_instability_dph));
        }
        if !r(self.bias_tau_s, 1e-3, 1e6) {
            return Err(bad("bias_tau_s", self.bias_tau_s));
        }
        if !r(self.focal_length_mm, 0.1, 1e4) {
            return Err(bad("focal_length_mm", self.focal_length_mm));
        }
        if !r(self.corner_hz, 1e-3, 0.1 / dt_s) {
            return Err(bad("gyro corner_hz", self.corner_hz));
        }
        Ok(())
    }

    /// The stabiliser's integrated reading per tick and the shift it is responsible for
    /// (the true shift through the same leak), µm, from the motion `motion_um` and the
    /// same motion `latency_ticks` late (`late_um`), per tick.
    pub(super) fn integrate(
        &self,
        seed: u64,
        dt_s: f64,
        motion_um: &[[f64; 2]],
        late_um: &[[f64; 2]],
    ) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
        let um_per_deg = self.um_per_deg();
        let noise_um_s = self.rate_noise_dps_rthz * um_per_deg * (0.5 / dt_s).sqrt();
        let bias_um_s = self.bias_instability_dph / 3600.0 * um_per_deg;
        let decay = (-dt_s / self.bias_tau_s).exp();
        let drive = bias_um_s * (1.0 - decay * decay).sqrt();
        let leak = (-2.0 * PI * self.corner_hz * dt_s).exp();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x6A7E_0B1A_5000_0002);
        let mut bias = [0, 1].map(|_| {
            let n: f64 = StandardNormal.sample(&mut rng);
            bias_um_s * n
        });
        let mut angle = [0.0, 0.0];
        let mut target = [0.0, 0.0];
        let mut readings = Vec::with_capacity(late_um.len());
        let mut targets = Vec::with_capacity(motion_um.len());
        for k in 0..late_um.len() {
            for axis in 0..2 {
                let rate = if k > 0 {
                    (late_um[k][axis] - late_um[k - 1][axis]) / dt_s
                } else {
                    0.0
                };
                let n: f64 = StandardNormal.sample(&mut rng);
                let w: f64 = StandardNormal.sample(&mut rng);
                bias[axis] = decay * bias[axis] + drive * w;
                let measured = rate + bias[axis] + noise_um_s * n;
                angle[axis] = leak * angle[axis] + measured * dt_s;
                let step = if k > 0 {
                    motion_um[k][axis] - motion_um[k - 1][axis]
                } else {
                    0.0
                };
                target[axis] = leak * target[axis] + step;
            }
            readings.push(angle);
            targets.push(target);
        }
        (readings, targets)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_integrated_rate_noise_is_the_angle_random_walk_through_the_leak() {
        // No motion, no bias: the reading is the rate noise integrated with the leak,
        // whose variance is N² / (8π f_c) for a one-sided density N (µm/s/√Hz).
        let g = RateGyro {
            bias_instability_dph: 0.0,
            ..RateGyro::default()
        };
        let dt = 1e-3;
        let n = 400_000;
        let still = vec![[0.0, 0.0]; n];
        let (readings, target) = g.integrate(3, dt, &still, &still);
        let density = g.rate_noise_dps_rthz * g.um_per_deg();
        let expected = (density * density / (8.0 * PI * g.corner_hz)).sqrt();
        let settled = &readings[10_000..];
        let rms = (settled.iter().map(|r| r[0] * r[0]).sum::<f64>() / settled.len() as f64).sqrt();
        assert!((rms / expected - 1.0).abs() < 0.1, "{rms} vs {expected} µm");
        assert!(target.iter().all(|t| t[0] == 0.0));
        // A 4.5 mm lens: 1° is 78.5 µm of image shift.
        assert!((g.um_per_deg() - 78.54).abs() < 0.01);
    }

    #[test]
    fn the_stabiliser_is_responsible_for_the_shift_above_its_corner() {
        // A 20 Hz line passes the 1 Hz leak; a 0.1 Hz one is mostly taken out, in the
        // target and, through the integrated rate, in the reading alike.
        let g = RateGyro {
            rate_noise_dps_rthz: 0.0,
            bias_instability_dph: 0.0,
            ..RateGyro::default()
        };
        let dt = 1e-4;
        for (f, lo, hi) in [(20.0, 0.99, 1.01), (0.1, 0.05, 0.15)] {
            let n = (30.0 / dt) as usize;
            let motion: Vec<[f64; 2]> = (0..n)
                .map(|k| {
                    let v = (2.0 * PI * f * k as f64 * dt).sin();
                    [v, v]
                })
                .collect();
            let (readings, target) = g.integrate(1, dt, &motion, &motion);
            let tail = n / 2..n;
            let amp = |v: &[[f64; 2]]| {
                v[tail.clone()]
                    .iter()
                    .fold(0.0f64, |m, x| m.max(x[0].abs()))
            };
            let (a, t) = (amp(&readings), amp(&target));
            assert!(t > lo && t < hi, "{f} Hz: target amplitude {t}");
            assert!((a - t).abs() < 1e-6, "{f} Hz: reading {a} vs target {t}");
        }
    }
}
