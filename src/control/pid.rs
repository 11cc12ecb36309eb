//! A discrete PID in parallel form for one axis (SPEC §5's C(s)).
//!
//! `u = Kp e + I + Kd d`, where `I` integrates `Ki e` (backward Euler), and `d` is the
//! derivative of the *measurement* (not of the error, so a reference step does not kick
//! the output) through a first-order filter with time constant `tf_s`. Anti-windup:
//! the integrator holds while the final output (after feedforward and the limiter) is
//! saturated in the direction the error pushes. Gains may change while running without a
//! bump: the integrator absorbs the change of the proportional and derivative terms.

use serde::{Deserialize, Serialize};

use crate::validate::{FieldError, Validate, check_range};

/// PID gains for one axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidGains {
    /// Proportional gain, V/µm.
    pub kp_v_per_um: f64,
    /// Integral gain, V/(µm·s).
    pub ki_v_per_um_s: f64,
    /// Derivative gain, V·s/µm.
    pub kd_v_s_per_um: f64,
    /// Derivative filter time constant, s.
    pub tf_s: f64,
    /// Setpoint weight b of the proportional term, `Kp (b·r − y)` (1: on the error; 0: on
    /// the measurement alone). The integral always acts on the error and the loop sees
    /// only the measurement's share, so b changes how a reference step enters — its
    /// overshoot — and not the loop's margins (Åström & Hägglund, *Advanced PID
    /// Control*, ch. 3).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub setpoint_weight: f64,
}

fn one() -> f64 {
    1.0
}

fn is_one(v: &f64) -> bool {
    *v == 1.0
}

impl Default for PidGains {
    /// Integral-dominant gains for the paper's stage, from the resonance-limited rule of
    /// [`crate::control::tuning`]: the loop gain stays well below 1 at the lightly
    /// damped 422–424 Hz modes.
    fn default() -> Self {
        Self {
            kp_v_per_um: 0.02,
            ki_v_per_um_s: 60.0,
            kd_v_s_per_um: 0.0,
            tf_s: 2e-4,
            setpoint_weight: 1.0,
        }
    }
}

impl Validate for PidGains {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        check_range(
            errors,
            path,
            "kp_v_per_um",
            self.kp_v_per_um,
            0.0,
            1e3,
            "V/µm",
        );
        check_range(
            errors,
            path,
            "ki_v_per_um_s",
            self.ki_v_per_um_s,
            0.0,
            1e6,
            "V/(µm·s)",
        );
        check_range(
            errors,
            path,
            "kd_v_s_per_um",
            self.kd_v_s_per_um,
            0.0,
            10.0,
            "V·s/µm",
        );
        check_range(errors, path, "tf_s", self.tf_s, 1e-6, 1.0, "s");
        check_range(
            errors,
            path,
            "setpoint_weight",
            self.setpoint_weight,
            0.0,
            1.0,
            "",
        );
    }
}

/// The PID's state.
#[derive(Debug, Clone, PartialEq)]
pub struct Pid {
    gains: PidGains,
    dt_s: f64,
    /// 1/dt and the derivative filter's pole `Tf/(Tf + dt)`, formed once (issue 18: two
    /// divisions a tick sat on the way from the measurement to the voltage).
    inv_dt_per_s: f64,
    deriv_pole: f64,
    integral_v: f64,
    deriv_um_per_s: f64,
    prev_tracked_um: Option<f64>,
    last_reference_um: f64,
    last_measured_um: f64,
    last_expected_um: f64,
}

impl PidGains {
    /// The proportional and derivative terms for reference `r`, measurement `y`, the
    /// feedforward's expected output `x` (0 without one) and filtered rate `rate`
    /// (of `y − x`): `Kp·(b·r + (1 − b)·x − y) − Kd·rate`. Under feedforward (x = r)
    /// the proportional acts on the error alone, so the setpoint weight shapes only
    /// what feedback must follow by itself and never fights the feedforward.
    fn proportional_derivative_v(&self, r: f64, y: f64, x: f64, rate: f64) -> f64 {
        let b = self.setpoint_weight;
        self.kp_v_per_um * (b * r + (1.0 - b) * x - y) - self.kd_v_s_per_um * rate
    }
}

impl Pid {
    /// A PID at rest.
    pub fn new(gains: PidGains, dt_s: f64) -> Self {
        Self {
            gains,
            dt_s,
            inv_dt_per_s: 1.0 / dt_s,
            deriv_pole: gains.tf_s / (gains.tf_s + dt_s),
            integral_v: 0.0,
            deriv_um_per_s: 0.0,
            prev_tracked_um: None,
            last_reference_um: 0.0,
            last_measured_um: 0.0,
            last_expected_um: 0.0,
        }
    }

    /// The gains in use.
    pub fn gains(&self) -> PidGains {
        self.gains
    }

    /// The integrator's contribution, V.
    pub fn integral_v(&self) -> f64 {
        self.integral_v
    }

    /// Moves the integrator by `dv_v` (a caller that changes another part of the output
    /// keeps the total continuous this way).
    pub fn shift_integral(&mut self, dv_v: f64) {
        self.integral_v += dv_v;
    }

    /// Changes the gains without a jump in the output.
    pub fn set_gains(&mut self, gains: PidGains) {
        let (r, y, x) = (
            self.last_reference_um,
            self.last_measured_um,
            self.last_expected_um,
        );
        let old = self
            .gains
            .proportional_derivative_v(r, y, x, self.deriv_um_per_s);
        let new = gains.proportional_derivative_v(r, y, x, self.deriv_um_per_s);
        if gains.ki_v_per_um_s > 0.0 || self.gains.ki_v_per_um_s > 0.0 {
            self.integral_v += old - new;
        }
        self.gains = gains;
        self.deriv_pole = gains.tf_s / (gains.tf_s + self.dt_s);
    }

    /// One control step: reference, measurement and what the feedforward is expected
    /// to produce (the reference under feedforward, 0 without) in; the PID output out.
    /// The derivative acts on `y − expected`. `saturated_high` and `saturated_low` say
    /// whether the final output is pinned high or low, so the integrator holds instead
    /// of winding up.
    pub fn step(
        &mut self,
        reference_um: f64,
        measured_um: f64,
        expected_um: f64,
        saturated_high: bool,
        saturated_low: bool,
    ) -> f64 {
        let g = self.gains;
        let e = reference_um - measured_um;
        self.last_reference_um = reference_um;
        self.last_measured_um = measured_um;
        self.last_expected_um = expected_um;
        let winding_up = (saturated_high && e > 0.0) || (saturated_low && e < 0.0);
        if !winding_up {
            self.integral_v += g.ki_v_per_um_s * e * self.dt_s;
        }
        let tracked = measured_um - expected_um;
        let rate = self
            .prev_tracked_um
            .map_or(0.0, |p| (tracked - p) * self.inv_dt_per_s);
        self.prev_tracked_um = Some(tracked);
        let a = self.deriv_pole;
        self.deriv_um_per_s = a * self.deriv_um_per_s + (1.0 - a) * rate;
        g.proportional_derivative_v(reference_um, measured_um, expected_um, self.deriv_um_per_s)
            + self.integral_v
    }

    /// Clears the state (integrator, derivative, memory of the last measurement).
    pub fn reset(&mut self) {
        *self = Self::new(self.gains, self.dt_s);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gain_change_does_not_bump_the_output() {
        let mut pid = Pid::new(PidGains::default(), 1e-4);
        let mut out = 0.0;
        for i in 0..100 {
            out = pid.step(10.0, 9.0 + 0.001 * i as f64, 0.0, false, false);
        }
        pid.set_gains(PidGains {
            kp_v_per_um: 0.5,
            kd_v_s_per_um: 1e-4,
            ..PidGains::default()
        });
        // Same inputs as the last step: the output continues from where it was (only
        // the integrator's one-step increment and the changed rates differ).
        let next = pid.step(10.0, 9.0 + 0.001 * 100.0, 0.0, false, false);
        assert!((next - out).abs() < 0.02, "{out} → {next}");
    }

    #[test]
    fn under_feedforward_a_perfectly_followed_reference_leaves_it_silent() {
        // Setpoint weight 0.1 and a derivative: alone, a moving reference followed
        // exactly would still drive kp·(b − 1)·r and −kd·ṙ. Under feedforward
        // (expected = r) nothing is left to correct.
        let gains = PidGains {
            kp_v_per_um: 0.5,
            ki_v_per_um_s: 100.0,
            kd_v_s_per_um: 1e-3,
            setpoint_weight: 0.1,
            ..PidGains::default()
        };
        let (mut with_ff, mut alone) = (Pid::new(gains, 1e-4), Pid::new(gains, 1e-4));
        let (mut out_ff, mut out_alone) = (0.0_f64, 0.0_f64);
        for i in 0..200 {
            let r = 10.0 * (i as f64 * 1e-3).sin();
            out_ff = out_ff.max(with_ff.step(r, r, r, false, false).abs());
            out_alone = out_alone.max(alone.step(r, r, 0.0, false, false).abs());
        }
        assert!(out_ff < 1e-12, "{out_ff}");
        assert!(out_alone > 0.5, "{out_alone}");
    }

    #[test]
    fn the_integrator_holds_while_saturated() {
        let mut pid = Pid::new(PidGains::default(), 1e-4);
        pid.step(10.0, 0.0, 0.0, true, false);
        let held = pid.integral_v();
        pid.step(10.0, 0.0, 0.0, true, false);
        assert_eq!(pid.integral_v(), held);
        pid.step(10.0, 0.0, 0.0, false, false);
        assert!(pid.integral_v() > held);
    }
}
