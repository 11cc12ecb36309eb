//! The controllers of SPEC §5 / Fig. 9, per axis: open loop (a fixed gain), Bouc–Wen
//! feedforward (the exact inverse), feedback on the measured position (the session's
//! structure, [`super::feedback`]: PID, PID with notches, IRC or PPF damping with PI
//! tracking), and the composite (feedforward plus that feedback); every output through
//! the [`VoltageLimiter`].

use serde::{Deserialize, Serialize};

use super::creep::CreepInverse;
pub use super::feedback::NotchConfig;
use super::feedback::{AxisDesign, Damping, Feedback, Structure, validate_parts};
use super::inverse::DynamicInverse;
use super::limiter::VoltageLimiter;
use super::pid::PidGains;
use super::safety::SafetyConfig;
use crate::hysteresis::class::{ClassInverse, ClassModel};
use crate::hysteresis::{BoucWenInverse, BoucWenParams};
use crate::stage::Axis;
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
    /// The session's feedback structure alone (`pid` is accepted for it, the name it
    /// had when the only structure was a PID).
    #[serde(alias = "pid")]
    Feedback,
    /// Feedforward plus the feedback structure (the paper's composite controller).
    #[default]
    Composite,
    /// Dynamic feedforward: the hysteresis inverse cascaded with the inverse of the
    /// measured linear dynamics ([`super::inverse`]), read ahead along the planned
    /// reference, with the measured cross-axis coupling taken out.
    #[serde(rename = "dynamic-ff")]
    DynamicFeedforward,
    /// Dynamic feedforward plus the session's feedback structure.
    Dynamic,
}

impl Mode {
    /// Every mode, in the order the A/B comparison shows them.
    pub const ALL: [Mode; 6] = [
        Mode::Open,
        Mode::Feedforward,
        Mode::Feedback,
        Mode::Composite,
        Mode::DynamicFeedforward,
        Mode::Dynamic,
    ];

    /// The CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Open => "open",
            Mode::Feedforward => "ff",
            Mode::Feedback => "feedback",
            Mode::Composite => "composite",
            Mode::DynamicFeedforward => "dynamic-ff",
            Mode::Dynamic => "dynamic",
        }
    }

    /// Other names it is known by.
    pub fn aliases(self) -> &'static [&'static str] {
        match self {
            Mode::Feedback => &["pid"],
            _ => &[],
        }
    }

    /// Whether the feedback structure runs.
    pub fn uses_feedback(self) -> bool {
        matches!(self, Mode::Feedback | Mode::Composite | Mode::Dynamic)
    }

    /// Whether the feedforward runs (static or dynamic).
    pub fn uses_feedforward(self) -> bool {
        matches!(
            self,
            Mode::Feedforward | Mode::Composite | Mode::DynamicFeedforward | Mode::Dynamic
        )
    }

    /// Whether the feedforward inverts the measured dynamics too (it then needs the
    /// session's measured plant and reads the reference ahead).
    pub fn is_dynamic(self) -> bool {
        matches!(self, Mode::DynamicFeedforward | Mode::Dynamic)
    }
}

crate::choice::named_choice!(Mode, "controller", &Mode::ALL, aliases);

/// The `control` section of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    /// Control rate, Hz (the plant runs at its own rate, a whole multiple of this).
    pub control_rate_hz: f64,
    /// The controller.
    pub mode: Mode,
    /// The feedback structure both axes run.
    #[serde(default)]
    pub structure: Structure,
    /// X gains: the PID's, or the tracking PI's under a damping loop.
    pub gains_x: PidGains,
    /// Y gains.
    pub gains_y: PidGains,
    /// X notches on the PID's output (`pid-notch`; at most two).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub notches_x: Vec<NotchConfig>,
    /// Y notches.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub notches_y: Vec<NotchConfig>,
    /// X damping loop (`irc`, `ppf`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub damping_x: Option<Damping>,
    /// Y damping loop.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub damping_y: Option<Damping>,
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
            structure: Structure::Pid,
            gains_x: PidGains::default(),
            gains_y: PidGains::default(),
            notches_x: Vec::new(),
            notches_y: Vec::new(),
            damping_x: None,
            damping_y: None,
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
        for (axis, notches, damping) in [
            ("x", &self.notches_x, &self.damping_x),
            ("y", &self.notches_y, &self.damping_y),
        ] {
            validate_parts(
                notches,
                None,
                self.control_rate_hz,
                &join(path, &format!("notches_{axis}")),
                errors,
            );
            validate_parts(
                &[],
                damping.as_ref(),
                self.control_rate_hz,
                &join(path, &format!("damping_{axis}")),
                errors,
            );
            if self.structure.damps() && damping.map(|d| d.structure()) != Some(self.structure) {
                errors.push(FieldError {
                    field: join(path, &format!("damping_{axis}")),
                    value: damping.map_or("none".into(), |d| d.structure().name().into()),
                    expected: format!(
                        "a {} damping loop (structure is {})",
                        self.structure.name(),
                        self.structure.name()
                    ),
                });
            }
        }
        check_positive(errors, path, "slew_v_per_s", self.slew_v_per_s, 1e9, "V/s");
        self.safety.validate(&join(path, "safety"), errors);
    }
}

impl ControlConfig {
    /// One axis's feedback design.
    pub fn design(&self, axis: Axis) -> AxisDesign {
        let (gains, notches, damping) = match axis {
            Axis::X => (self.gains_x, &self.notches_x, self.damping_x),
            Axis::Y => (self.gains_y, &self.notches_y, self.damping_y),
        };
        AxisDesign {
            structure: self.structure,
            gains,
            notches: notches.clone(),
            damping,
        }
    }

    /// Both axes' designs.
    pub fn designs(&self) -> [AxisDesign; 2] {
        [self.design(Axis::X), self.design(Axis::Y)]
    }

    /// Puts a structure and both axes' designs in place (the design's own structure is
    /// ignored in favour of `structure`).
    pub fn set_designs(&mut self, structure: Structure, designs: [AxisDesign; 2]) {
        let [x, y] = designs;
        self.structure = structure;
        self.gains_x = x.gains;
        self.gains_y = y.gains;
        self.notches_x = x.notches;
        self.notches_y = y.notches;
        self.damping_x = x.damping;
        self.damping_y = y.damping;
    }

    /// The feedback part of `other` (structure, gains, notches, damping) put into this
    /// one; rates, limits and safety stay.
    pub fn take_feedback(&mut self, other: &ControlConfig) {
        self.set_designs(other.structure, other.designs());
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
    feedback: Feedback,
    limiter: VoltageLimiter,
    dynamic: Option<DynamicInverse>,
    creep: Option<CreepInverse>,
    /// A richer hysteresis class the feedforward inverts instead of Bouc–Wen, with its
    /// inverse's state.
    class: Option<(ClassModel, ClassInverse)>,
    last_ff_v: f64,
    last_fb_v: f64,
}

impl AxisController {
    /// A controller at rest (0 V) for the given model and feedback design.
    pub fn new(
        model: BoucWenParams,
        design: AxisDesign,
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
            feedback: Feedback::new(design, dt_s),
            limiter: VoltageLimiter::new(rails_v.0, rails_v.1, config.slew_v_per_s, dt_s, 0.0),
            dynamic: None,
            creep: None,
            class: None,
            last_ff_v: 0.0,
            last_fb_v: 0.0,
        }
    }

    /// Puts in (or takes out) a richer hysteresis class for the feedforward to invert
    /// instead of the Bouc–Wen model; its inverse starts at the conditioned rest at the
    /// lower rail, where the sensor reads 0.
    pub fn set_class(&mut self, model: Option<ClassModel>) {
        let (lo, hi) = self.limiter.range_v();
        self.class = model.map(|m| {
            let inverse = m.inverse_at_rest(lo, hi);
            (m, inverse)
        });
    }

    /// The richer class in use, if any.
    pub fn class(&self) -> Option<&ClassModel> {
        self.class.as_ref().map(|(m, _)| m)
    }

    /// The gains in use.
    pub fn gains(&self) -> PidGains {
        self.feedback.gains()
    }

    /// Changes the gains without a bump.
    pub fn set_gains(&mut self, gains: PidGains) {
        self.feedback.set_gains(gains);
    }

    /// The feedback design in use.
    pub fn design(&self) -> &AxisDesign {
        self.feedback.design()
    }

    /// Changes the feedback design live (see [`Feedback::set_design`]).
    pub fn set_design(&mut self, design: AxisDesign) {
        self.feedback.set_design(design);
    }

    /// Puts in (or takes out) the inverse of the measured linear dynamics that the
    /// dynamic modes run; it starts at rest.
    pub fn set_dynamic(&mut self, dynamic: Option<DynamicInverse>) {
        self.dynamic = dynamic;
    }

    /// Puts in (or takes out) the creep compensation the feedforward runs (static or
    /// dynamic).
    pub fn set_creep(&mut self, creep: Option<CreepInverse>) {
        self.creep = creep;
    }

    /// The creep compensation in use, if any.
    pub fn creep(&self) -> Option<&CreepInverse> {
        self.creep.as_ref()
    }

    /// The dynamic inverse in use, if any.
    pub fn dynamic(&self) -> Option<&DynamicInverse> {
        self.dynamic.as_ref()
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
        self.step_injected(mode, reference_um, measured_um, 0.0)
    }

    /// [`Self::step`] with a test signal `injection_v` added before the limiter.
    pub fn step_injected(
        &mut self,
        mode: Mode,
        reference_um: f64,
        measured_um: f64,
        injection_v: f64,
    ) -> f64 {
        self.step_planned(
            mode,
            reference_um,
            &[reference_um],
            0.0,
            measured_um,
            injection_v,
        )
    }

    /// One control step along a planned reference. `reference_um` is the reference now
    /// (what the feedback compares with the measurement); `ahead_um[j]` is the
    /// displacement the mechanism must make at [`DynamicInverse::advance_s`] + j ticks
    /// from now (the dynamic modes invert the dynamics from it; the others ignore it);
    /// `correction_um` is a learned correction of the displacement the stack is asked
    /// for (0 without learning).
    pub fn step_planned(
        &mut self,
        mode: Mode,
        reference_um: f64,
        ahead_um: &[f64],
        correction_um: f64,
        measured_um: f64,
        injection_v: f64,
    ) -> f64 {
        let (lo, hi) = self.limiter.range_v();
        let target_um = self.feedforward_target(mode, reference_um, ahead_um, correction_um);
        let inverse = target_um.map(|p_um| match &mut self.class {
            Some((_, c)) => Ok(c.step_within(p_um, lo, hi)),
            None => self.inverse.step_within(p_um, lo, hi),
        });
        self.finish_step(mode, reference_um, inverse, measured_um, injection_v)
    }

    /// [`Self::step_planned`] for both axes at once (`axes[0]` X, `axes[1]` Y): the
    /// same answers, with the two Bouc–Wen inverses stepped side by side
    /// ([`BoucWenInverse::step_within_both`]).
    pub fn step_both(
        axes: &mut [AxisController; 2],
        mode: Mode,
        reference_um: [f64; 2],
        ahead_um: [&[f64]; 2],
        correction_um: [f64; 2],
        measured_um: [f64; 2],
        injection_v: [f64; 2],
    ) -> [f64; 2] {
        let [x, y] = axes;
        let ranges = [x.limiter.range_v(), y.limiter.range_v()];
        let targets = [
            x.feedforward_target(mode, reference_um[0], ahead_um[0], correction_um[0]),
            y.feedforward_target(mode, reference_um[1], ahead_um[1], correction_um[1]),
        ];
        let inverses = match targets {
            [Some(tx), Some(ty)] if x.class.is_none() && y.class.is_none() => {
                let [ux, uy] = BoucWenInverse::step_within_both(
                    [&mut x.inverse, &mut y.inverse],
                    [tx, ty],
                    [ranges[0].0, ranges[1].0],
                    [ranges[0].1, ranges[1].1],
                );
                [Some(ux), Some(uy)]
            }
            _ => {
                let one = |a: &mut AxisController, t: f64, (lo, hi): (f64, f64)| match &mut a.class
                {
                    Some((_, c)) => Ok(c.step_within(t, lo, hi)),
                    None => a.inverse.step_within(t, lo, hi),
                };
                [
                    targets[0].map(|t| one(x, t, ranges[0])),
                    targets[1].map(|t| one(y, t, ranges[1])),
                ]
            }
        };
        let [ix, iy] = inverses;
        [
            x.finish_step(mode, reference_um[0], ix, measured_um[0], injection_v[0]),
            y.finish_step(mode, reference_um[1], iy, measured_um[1], injection_v[1]),
        ]
    }

    /// The displacement the static inverse is asked for: the reference (or the dynamic
    /// inverse's answer) with the learned correction, through the creep compensation;
    /// `None` for the modes without a Bouc–Wen feedforward.
    fn feedforward_target(
        &mut self,
        mode: Mode,
        reference_um: f64,
        ahead_um: &[f64],
        correction_um: f64,
    ) -> Option<f64> {
        match mode {
            // The static inverse compensates creep too, where it was measured.
            Mode::Feedforward | Mode::Composite => Some(match &mut self.creep {
                Some(c) => c.step(reference_um + correction_um),
                None => reference_um + correction_um,
            }),
            Mode::DynamicFeedforward | Mode::Dynamic => {
                let p = match &mut self.dynamic {
                    Some(d) => d.step(ahead_um),
                    None => ahead_um.first().copied().unwrap_or(reference_um),
                } + correction_um;
                // The creep compensation turns the wanted position into the stack's
                // displacement before creep.
                Some(match &mut self.creep {
                    Some(c) => c.step(p),
                    None => p,
                })
            }
            Mode::Open | Mode::Feedback => None,
        }
    }

    /// The rest of a step once the inverse has answered (`inverse`, `None` without a
    /// Bouc–Wen feedforward): the feedforward voltage, the feedback and the limiter.
    fn finish_step(
        &mut self,
        mode: Mode,
        reference_um: f64,
        inverse: Option<Result<f64, crate::hysteresis::InverseError>>,
        measured_um: f64,
        injection_v: f64,
    ) -> f64 {
        let (lo, hi) = self.limiter.range_v();
        let ff_v = match (mode, inverse) {
            (Mode::Open, _) => reference_um / self.open_gain_um_per_v,
            (_, Some(Ok(u))) => u,
            // A locally non-invertible model: hold the last feedforward voltage.
            (_, Some(Err(_))) => self.last_ff_v,
            (_, None) => 0.0,
        };
        self.last_ff_v = ff_v;
        let mut fb_v = 0.0;
        if mode.uses_feedback() {
            let last = self.limiter.last_v();
            // With feedforward, the damping loops act on what it did not achieve.
            let expected_um = if mode.uses_feedforward() {
                reference_um
            } else {
                0.0
            };
            fb_v = self.feedback.step(
                reference_um,
                measured_um,
                expected_um,
                last >= hi,
                last <= lo,
            );
        }
        self.last_fb_v = fb_v;
        self.limiter.apply(ff_v + fb_v + injection_v)
    }

    /// The feedback part of the last output (before the limiter), V: what the loop
    /// itself contributed, for the detector.
    pub fn feedback_v(&self) -> f64 {
        self.last_fb_v
    }

    /// Forgets all state (feedforward memory, feedback) and the output returns to `at_v`.
    pub fn reset(&mut self, config: &ControlConfig, rails_v: (f64, f64), at_v: f64) {
        let design = self.feedback.design().clone();
        let dynamic = self.dynamic.take();
        let creep = self.creep.take();
        let class = self.class.take().map(|(m, _)| m);
        *self = Self::new(self.model, design, config, rails_v);
        self.dynamic = dynamic;
        self.creep = creep;
        self.set_class(class);
        if let Some(d) = &mut self.dynamic {
            d.reset_to(0.0);
        }
        if let Some(c) = &mut self.creep {
            c.reset();
        }
        self.limiter = VoltageLimiter::new(
            rails_v.0,
            rails_v.1,
            config.slew_v_per_s,
            1.0 / config.control_rate_hz,
            at_v,
        );
    }
}
