//! The controllers of SPEC §5 / Fig. 9, per axis: open loop (a fixed gain), Bouc–Wen
//! feedforward (the exact inverse), PID on the measured position, and the composite
//! (feedforward plus PID), with an optional notch on the feedback path; every output
//! through the [`VoltageLimiter`].

use serde::{Deserialize, Serialize};

use super::limiter::VoltageLimiter;
use super::pid::{Pid, PidGains};
use super::safety::SafetyConfig;
use crate::filters::Biquad;
use crate::hysteresis::{BoucWenInverse, BoucWenParams};
use crate::validate::{FieldError, Validate, check_positive, join};

/// Which controller drives the stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Voltage proportional to the reference (the model's static gain): no compensation.
    Open,
    /// Inverse Bouc–Wen feedforward.
    #[serde(rename = "ff")]
    Feedforward,
    /// PID feedback alone.
    Pid,
    /// Feedforward plus PID (the paper's composite controller).
    #[default]
    Composite,
}

impl Mode {
    /// Every mode, in the order the A/B comparison shows them.
    pub const ALL: [Mode; 4] = [Mode::Open, Mode::Feedforward, Mode::Pid, Mode::Composite];

    /// The CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Open => "open",
            Mode::Feedforward => "ff",
            Mode::Pid => "pid",
            Mode::Composite => "composite",
        }
    }

    fn uses_pid(self) -> bool {
        matches!(self, Mode::Pid | Mode::Composite)
    }
}

crate::choice::named_choice!(Mode, "controller", &Mode::ALL);

/// A notch on the feedback path.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NotchConfig {
    /// Centre, Hz.
    pub freq_hz: f64,
    /// Width as a damping ratio (larger is wider).
    pub damping_ratio: f64,
}

/// The `control` section of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    /// Control rate, Hz (the plant runs at its own rate, a whole multiple of this).
    pub control_rate_hz: f64,
    /// The controller.
    pub mode: Mode,
    /// X gains.
    pub gains_x: PidGains,
    /// Y gains.
    pub gains_y: PidGains,
    /// Optional notch on the feedback path.
    pub notch: Option<NotchConfig>,
    /// Slew limit of the commanded voltage, V/s.
    pub slew_v_per_s: f64,
    /// The instability detector's thresholds.
    pub safety: SafetyConfig,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            control_rate_hz: 10_000.0,
            mode: Mode::Composite,
            gains_x: PidGains::default(),
            gains_y: PidGains::default(),
            notch: None,
            slew_v_per_s: 20_000.0,
            safety: SafetyConfig::default(),
        }
    }
}

impl Validate for ControlConfig {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        check_positive(
            errors,
            path,
            "control_rate_hz",
            self.control_rate_hz,
            1e6,
            "Hz",
        );
        self.gains_x.validate(&join(path, "gains_x"), errors);
        self.gains_y.validate(&join(path, "gains_y"), errors);
        if let Some(n) = &self.notch {
            check_positive(
                errors,
                &join(path, "notch"),
                "freq_hz",
                n.freq_hz,
                0.45 * self.control_rate_hz,
                "Hz",
            );
            check_positive(
                errors,
                &join(path, "notch"),
                "damping_ratio",
                n.damping_ratio,
                2.0,
                "",
            );
        }
        check_positive(errors, path, "slew_v_per_s", self.slew_v_per_s, 1e9, "V/s");
        self.safety.validate(&join(path, "safety"), errors);
    }
}

/// The static gain the open-loop controller divides by: the model's rise over a
/// 0 → `max_v` ramp from the conditioned rest state, per volt, µm/V.
pub fn open_loop_gain(model: &BoucWenParams, max_v: f64) -> f64 {
    let h0 = model.conditioned_h_um(0.0, max_v, 0.0);
    let rise = model.k_um_per_v * max_v + model.h_next(h0, max_v) - h0;
    (rise / max_v).max(1e-9)
}

/// The travel both axes' models reach at `max_v` (the smaller), µm; `None` without a
/// model. Standard trajectories are centred in it.
pub fn common_travel_um<'a>(
    models: impl IntoIterator<Item = &'a BoucWenParams>,
    max_v: f64,
) -> Option<f64> {
    models
        .into_iter()
        .map(|m| open_loop_gain(m, max_v) * max_v)
        .reduce(f64::min)
}

/// One axis's controller.
#[derive(Debug, Clone)]
pub struct AxisController {
    model: BoucWenParams,
    inverse: BoucWenInverse,
    open_gain_um_per_v: f64,
    pid: Pid,
    notch: Option<Biquad>,
    limiter: VoltageLimiter,
    last_ff_v: f64,
    last_fb_v: f64,
}

impl AxisController {
    /// A controller at rest (0 V) for the given model and gains.
    pub fn new(
        model: BoucWenParams,
        gains: PidGains,
        config: &ControlConfig,
        rails_v: (f64, f64),
    ) -> Self {
        let dt_s = 1.0 / config.control_rate_hz;
        Self {
            model,
            // The stage's sensor reads 0 at the conditioned rest: invert the model in
            // that convention.
            inverse: BoucWenInverse::conditioned(
                model.zeroed_at_rest(rails_v.0, rails_v.1),
                rails_v.0,
                rails_v.1,
                rails_v.0,
            ),
            open_gain_um_per_v: open_loop_gain(&model, rails_v.1),
            pid: Pid::new(gains, dt_s),
            notch: config
                .notch
                .map(|n| Biquad::notch(n.freq_hz, n.damping_ratio, dt_s)),
            limiter: VoltageLimiter::new(rails_v.0, rails_v.1, config.slew_v_per_s, dt_s, 0.0),
            last_ff_v: 0.0,
            last_fb_v: 0.0,
        }
    }

    /// The gains in use.
    pub fn gains(&self) -> PidGains {
        self.pid.gains()
    }

    /// Changes the gains without a bump.
    pub fn set_gains(&mut self, gains: PidGains) {
        self.pid.set_gains(gains);
    }

    /// Replaces the notch on the feedback path (its state starts from rest; `None`
    /// removes it).
    pub fn set_notch(&mut self, notch: Option<NotchConfig>, dt_s: f64) {
        self.notch = notch.map(|n| Biquad::notch(n.freq_hz, n.damping_ratio, dt_s));
    }

    /// The feedforward model.
    pub fn model(&self) -> &BoucWenParams {
        &self.model
    }

    /// The last limited output, V.
    pub fn output_v(&self) -> f64 {
        self.limiter.last_v()
    }

    /// The limiter (range and slew), for callers that ramp through it.
    pub fn limiter_mut(&mut self) -> &mut VoltageLimiter {
        &mut self.limiter
    }

    /// One control step: the limited voltage for reference `r` given measurement `y`.
    pub fn step(&mut self, mode: Mode, reference_um: f64, measured_um: f64) -> f64 {
        let (lo, hi) = self.limiter.range_v();
        let ff_v = match mode {
            Mode::Open => reference_um / self.open_gain_um_per_v,
            Mode::Feedforward | Mode::Composite => {
                match self.inverse.step_within(reference_um, lo, hi) {
                    Ok(u) => u,
                    // A locally non-invertible model: hold the last feedforward voltage.
                    Err(_) => self.last_ff_v,
                }
            }
            Mode::Pid => 0.0,
        };
        self.last_ff_v = ff_v;
        let mut fb_v = 0.0;
        if mode.uses_pid() {
            let last = self.limiter.last_v();
            fb_v = self
                .pid
                .step(reference_um, measured_um, last >= hi, last <= lo);
            if let Some(n) = &mut self.notch {
                fb_v = n.step(fb_v);
            }
        }
        self.last_fb_v = fb_v;
        self.limiter.apply(ff_v + fb_v)
    }

    /// The feedback part of the last output (before the limiter), V: what the loop
    /// itself contributed, for the detector.
    pub fn feedback_v(&self) -> f64 {
        self.last_fb_v
    }

    /// Forgets all state (feedforward memory, PID) and the output returns to `at_v`.
    pub fn reset(&mut self, config: &ControlConfig, rails_v: (f64, f64), at_v: f64) {
        let gains = self.pid.gains();
        *self = Self::new(self.model, gains, config, rails_v);
        self.limiter = VoltageLimiter::new(
            rails_v.0,
            rails_v.1,
            config.slew_v_per_s,
            1.0 / config.control_rate_hz,
            at_v,
        );
    }
}
