//! A design's frequency response: `(K_r, K_y)` of exactly the difference equations
//! [`super::Feedback::step`] runs, with the coefficients worked out once per control
//! period so that a grid of hundreds of frequencies costs no transcendental per point.

use nalgebra::Complex;

use super::{AxisDesign, Damping};
use crate::filters::Biquad;

/// What follows the PI(D) in a [`DesignResponse`].
#[derive(Debug, Clone)]
enum ResponseKind {
    /// Notches in series (none for a plain PID), as biquad coefficients.
    Notches(Vec<[f64; 5]>),
    /// The IRC loop: `u_k = (1 − kTd) u_{k−1} + kT (w_k + y_k)`.
    Irc {
        /// kT.
        kt: f64,
        /// 1 − kTd.
        pole: f64,
    },
    /// The PPF filter and its gain.
    Ppf {
        /// The resonant low-pass's coefficients.
        filter: [f64; 5],
        /// Its gain, V/µm.
        gain_v_per_um: f64,
    },
}

/// A design's `(K_r, K_y)`, its coefficients worked out for one control period
/// ([`AxisDesign::response_plan`]).
#[derive(Debug, Clone)]
pub struct DesignResponse {
    ki_dt: f64,
    a: f64,
    deriv_scale: f64,
    kd: f64,
    kp_r: f64,
    kp_y: f64,
    kind: ResponseKind,
}

impl DesignResponse {
    /// The coefficients of `design` at control period `dt_s`.
    pub fn new(design: &AxisDesign, dt_s: f64) -> Self {
        let g = &design.gains;
        let a = g.tf_s / (g.tf_s + dt_s);
        let kind = match design.active_damping() {
            None => ResponseKind::Notches(
                design
                    .active_notches()
                    .iter()
                    .map(|n| Biquad::notch(n.freq_hz, n.damping_ratio, dt_s).coefficients())
                    .collect(),
            ),
            Some(Damping::Irc {
                gain_per_s,
                feedthrough_um_per_v,
            }) => {
                let kt = gain_per_s * dt_s;
                ResponseKind::Irc {
                    kt,
                    pole: 1.0 - kt * feedthrough_um_per_v,
                }
            }
            Some(Damping::Ppf {
                freq_hz,
                damping_ratio,
                gain_v_per_um,
            }) => ResponseKind::Ppf {
                filter: Biquad::resonant_low_pass(freq_hz, damping_ratio, dt_s).coefficients(),
                gain_v_per_um,
            },
        };
        Self {
            ki_dt: g.ki_v_per_um_s * dt_s,
            a,
            deriv_scale: (1.0 - a) / dt_s,
            kd: g.kd_v_s_per_um,
            kp_r: g.kp_v_per_um * g.setpoint_weight,
            kp_y: g.kp_v_per_um,
            kind,
        }
    }

    /// `(K_r, K_y)` at `z⁻¹`: the frequency response of exactly the difference equations
    /// [`super::Feedback::step`] runs.
    pub fn at(&self, zinv: Complex<f64>) -> (Complex<f64>, Complex<f64>) {
        let one = Complex::new(1.0, 0.0);
        let one_minus = one - zinv;
        // Backward-Euler integrator Ki·T/(1 − z⁻¹); the derivative of the measurement
        // through the first-order filter: (1 − a)(1 − z⁻¹)/T / (1 − a z⁻¹).
        let integ = Complex::new(self.ki_dt, 0.0) / one_minus;
        let deriv = one_minus * self.deriv_scale / (one - zinv * self.a);
        let pi_r = Complex::new(self.kp_r, 0.0) + integ;
        let pi_y = Complex::new(self.kp_y, 0.0) + integ + deriv * self.kd;
        match &self.kind {
            ResponseKind::Notches(notches) => {
                let mut n = one;
                for c in notches {
                    n *= coefficients_at(c, zinv);
                }
                (pi_r * n, pi_y * n)
            }
            &ResponseKind::Irc { kt, pole } => {
                let den = one - zinv * pole;
                (pi_r * kt / den, (pi_y - one) * kt / den)
            }
            ResponseKind::Ppf {
                filter,
                gain_v_per_um,
            } => {
                let f = coefficients_at(filter, zinv);
                (pi_r, pi_y - f * *gain_v_per_um)
            }
        }
    }
}

/// A biquad's gain at `z⁻¹` from its coefficients `[b0, b1, b2, a1, a2]`.
fn coefficients_at(c: &[f64; 5], zinv: Complex<f64>) -> Complex<f64> {
    let [b0, b1, b2, a1, a2] = *c;
    let z2 = zinv * zinv;
    (Complex::new(b0, 0.0) + zinv * b1 + z2 * b2) / (Complex::new(1.0, 0.0) + zinv * a1 + z2 * a2)
}

/// A biquad's gain at `z⁻¹`.
pub fn biquad_at(b: &Biquad, zinv: Complex<f64>) -> Complex<f64> {
    coefficients_at(&b.coefficients(), zinv)
}
