//! The control loop over a [`Stage`]: at every control tick the reference is sampled,
//! each axis's controller computes a limited voltage from the last measurement, the
//! stage runs that voltage for one control period (several plant samples, zero-order
//! hold), and the detector checks the tick. A trip ramps the outputs to 0 V through the
//! stage's safe state, opens the loop and is reported once.
//!
//! The measurement used at a tick is the last plant sample of the previous period: one
//! control period of delay, as on a real digital controller.

use serde::Serialize;

use super::controller::{AxisController, ControlConfig, Mode};
use super::internal_model::{InternalModel, Watch};
use super::inverse::DynamicInverse;
use super::metrics::{TrackingAccumulator, TrackingMetrics, tracking};
use super::pid::PidGains;
use super::safety::{Detector, TripReason};
use super::trajectory::Trajectory;
use crate::hysteresis::BoucWenParams;
use crate::stage::{Axis, Stage, StageError};

mod blocks;
mod run;
pub use blocks::{link_rate_config, run_trajectory_blocks};
pub use run::{RunRecord, TrajectoryRun, run_trajectory, run_trajectory_into, run_trajectory_with};

/// One control tick's telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Sample {
    /// Time since the loop started, s.
    pub t_s: f64,
    /// Reference, µm.
    pub reference_um: [f64; 2],
    /// Measured position (end of the tick), µm.
    pub measured_um: [f64; 2],
    /// Applied voltage, V.
    pub voltage_v: [f64; 2],
    /// Reference minus measured, µm.
    pub error_um: [f64; 2],
}

/// Errors that stop a loop from being built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LoopError {
    /// The plant rate is not a whole multiple of the control rate.
    #[error(
        "the stage's {plant_hz} Hz is not a whole multiple of the {control_hz} Hz control rate"
    )]
    Rates {
        /// Plant rate, Hz.
        plant_hz: f64,
        /// Control rate, Hz.
        control_hz: f64,
    },
    /// The stage cannot close a loop on the host.
    #[error("this stage cannot close a loop sample by sample on the host")]
    NoHostLoop,
    /// A loop was asked to take a controller made for another rate.
    #[error("the loop runs at {loop_hz} Hz; a controller set for {spec_hz} Hz cannot be put in it")]
    RateChanged {
        /// The loop's rate, Hz.
        loop_hz: f64,
        /// The controller's, Hz.
        spec_hz: f64,
    },
    /// A feedback controller was asked of a stage that only plays whole segments.
    #[error(
        "the {mode} controller needs a host closed loop, which this stage cannot run (it plays and records whole segments); use open or ff"
    )]
    NeedsHostLoop {
        /// The controller's name.
        mode: &'static str,
    },
    /// The stage faulted (it is at 0 V).
    #[error(transparent)]
    Stage(#[from] crate::stage::StageError),
    /// The link cannot keep the requested control rate.
    #[error(
        "a {control_hz} Hz host loop is faster than this link allows (about {max_hz:.0} Hz: one set and one read per tick)"
    )]
    LinkTooSlow {
        /// Requested control rate, Hz.
        control_hz: f64,
        /// What the link allows, Hz.
        max_hz: f64,
    },
}

/// A running control loop over a stage it owns (or borrows: `&mut S` is a stage too).
pub struct ClosedLoop<S: Stage> {
    stage: S,
    config: ControlConfig,
    axes: [AxisController; 2],
    mode: Mode,
    detector: Detector,
    dt_s: f64,
    t_s: f64,
    measured_um: [f64; 2],
    tripped: Option<TripReason>,
    tripped_at_s: Option<f64>,
    plant_per_tick: usize,
    rails_v: (f64, f64),
    plant: Option<crate::plant::PlantModel>,
    decoupling: [[f64; 2]; 2],
    /// The stage's answer when a trip could not bring it to 0 V.
    not_safe: Option<StageError>,
}

const IDENTITY: [[f64; 2]; 2] = [[1.0, 0.0], [0.0, 1.0]];

/// The most preview ticks a dynamic inverse may ask for (one per unstable plant zero).
pub const MAX_PREVIEW_TICKS: usize = 7;

/// The map from the wanted measured positions to the mechanism's own motions that the
/// measured low-frequency coupling implies: each measured axis sees its own motion plus
/// a share of the other's (`y = y_m + c_xy x_m`), so the motions are the inverse of
/// `[[1, c_yx], [c_xy, 1]]` applied to the wanted positions.
fn decoupling(plant: &crate::plant::PlantModel) -> [[f64; 2]; 2] {
    let (cxy, cyx) = (
        plant.coupling_x_to_y_pct / 100.0,
        plant.coupling_y_to_x_pct / 100.0,
    );
    let det = 1.0 - cxy * cyx;
    if !det.is_finite() || det.abs() < 1e-6 {
        return IDENTITY;
    }
    [[1.0 / det, -cyx / det], [-cxy / det, 1.0 / det]]
}

impl<S: Stage> ClosedLoop<S> {
    /// A loop over `stage` with feedforward models for X and Y.
    pub fn new(
        stage: S,
        config: ControlConfig,
        models: [BoucWenParams; 2],
    ) -> Result<Self, LoopError> {
        let caps = stage.capabilities();
        if !caps.host_closed_loop {
            return Err(LoopError::NoHostLoop);
        }
        if let Some(max_hz) = caps.host_loop_max_rate_hz
            && config.control_rate_hz > max_hz
        {
            return Err(LoopError::LinkTooSlow {
                control_hz: config.control_rate_hz,
                max_hz,
            });
        }
        let ratio = caps.sample_rate_hz / config.control_rate_hz;
        if (ratio - ratio.round()).abs() > 1e-9 || ratio < 1.0 {
            return Err(LoopError::Rates {
                plant_hz: caps.sample_rate_hz,
                control_hz: config.control_rate_hz,
            });
        }
        let rails_v = (caps.voltage_min_v, caps.voltage_max_v);
        let axes = [
            AxisController::new(models[0], config.design(Axis::X), &config, rails_v),
            AxisController::new(models[1], config.design(Axis::Y), &config, rails_v),
        ];
        let dt_s = 1.0 / config.control_rate_hz;
        let plant_per_tick = ratio.round() as usize;
        Ok(Self {
            stage,
            detector: Detector::new(config.safety, dt_s),
            mode: config.mode,
            config,
            axes,
            dt_s,
            t_s: 0.0,
            measured_um: [0.0, 0.0],
            tripped: None,
            tripped_at_s: None,
            plant_per_tick,
            rails_v,
            plant: None,
            decoupling: IDENTITY,
            not_safe: None,
        })
    }

    /// A loop over `stage` that knows what the session measured: [`Self::new`], then
    /// [`Self::set_plant`] and [`Self::set_creep`] (each optional, as a session may not
    /// have measured them yet).
    pub fn measured(
        stage: S,
        config: ControlConfig,
        models: [BoucWenParams; 2],
        plant: Option<crate::plant::PlantModel>,
        creep: Option<&super::creep::CreepModels>,
    ) -> Result<Self, LoopError> {
        let mut lp = Self::new(stage, config, models)?;
        lp.set_plant(plant);
        lp.set_creep(creep);
        Ok(lp)
    }

    /// Gives the detector the measured plant: its bands move to the plant's modes (folded
    /// into this loop's band) and its decay expectations follow their damping.
    /// The dynamic modes invert its linear dynamics and take out its cross-axis
    /// coupling.
    pub fn set_plant(&mut self, plant: Option<crate::plant::PlantModel>) {
        self.detector = Detector::for_loop(
            self.config.safety,
            self.config.control_rate_hz,
            &self.config.designs(),
            plant.as_ref(),
        );
        for (i, axis) in [Axis::X, Axis::Y].into_iter().enumerate() {
            let inverse = plant
                .as_ref()
                .and_then(|p| DynamicInverse::new(p.axis(axis), self.dt_s).ok());
            self.axes[i].set_dynamic(inverse);
        }
        self.decoupling = plant.as_ref().map_or(IDENTITY, decoupling);
        self.plant = plant;
    }

    /// Gives the dynamic modes the creep to compensate (or none); the compensation
    /// starts from a stack at rest.
    pub fn set_creep(&mut self, creep: Option<&super::creep::CreepModels>) {
        for (i, a) in self.axes.iter_mut().enumerate() {
            a.set_creep(creep.map(|c| {
                super::creep::CreepInverse::new(if i == 0 { &c.x } else { &c.y }, self.dt_s)
            }));
        }
    }

    /// Whether the dynamic modes can run (a measured plant gave both axes an inverse).
    pub fn has_dynamic_inverse(&self) -> bool {
        self.axes.iter().all(|a| a.dynamic().is_some())
    }

    /// The controller in use.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Switches controller; the new one starts from rest but the output continues from
    /// the present voltage (through the slew limit).
    pub fn set_mode(&mut self, mode: Mode) {
        if mode != self.mode {
            for a in &mut self.axes {
                let at = a.output_v();
                a.reset(&self.config, self.rails_v, at);
            }
            self.mode = mode;
        }
    }

    /// Changes the gains of both axes without a bump.
    pub fn set_gains(&mut self, gains: [PidGains; 2]) {
        self.axes[0].set_gains(gains[0]);
        self.axes[1].set_gains(gains[1]);
        self.config.gains_x = gains[0];
        self.config.gains_y = gains[1];
        // New gains, new expectations of how the loop rings.
        self.detector = Detector::for_loop(
            self.config.safety,
            self.config.control_rate_hz,
            &self.config.designs(),
            self.plant.as_ref(),
        );
    }

    /// Changes the feedback of both axes live (structure, gains, notches, damping loop,
    /// from `feedback`'s control section; rates, limits and thresholds stay), without a
    /// bump where the structure stays.
    pub fn set_feedback(&mut self, feedback: &ControlConfig) {
        self.config.take_feedback(feedback);
        for (a, d) in self.axes.iter_mut().zip(self.config.designs()) {
            a.set_design(d);
        }
        self.detector = Detector::for_loop(
            self.config.safety,
            self.config.control_rate_hz,
            &self.config.designs(),
            self.plant.as_ref(),
        );
    }

    /// The feedforward models in use (X, Y).
    pub fn models(&self) -> [BoucWenParams; 2] {
        [*self.axes[0].model(), *self.axes[1].model()]
    }

    /// The measured plant the detector uses, if any.
    pub fn plant(&self) -> Option<&crate::plant::PlantModel> {
        self.plant.as_ref()
    }

    /// Each axis's dynamic inverse (X, Y), where the measured plant gave one.
    pub fn dynamic(&self) -> [Option<&DynamicInverse>; 2] {
        [self.axes[0].dynamic(), self.axes[1].dynamic()]
    }

    /// The control section in use (its feedback as last changed).
    pub fn config(&self) -> &ControlConfig {
        &self.config
    }

    /// Each axis's feedback contribution at the last tick, before the limiter, V.
    pub fn feedback_v(&self) -> [f64; 2] {
        [self.axes[0].feedback_v(), self.axes[1].feedback_v()]
    }

    /// The gains in use.
    pub fn gains(&self) -> [PidGains; 2] {
        [self.axes[0].gains(), self.axes[1].gains()]
    }

    /// Why the loop tripped, if it did.
    pub fn tripped(&self) -> Option<&TripReason> {
        self.tripped.as_ref()
    }

    /// Loop time at which it tripped, s.
    pub fn tripped_at_s(&self) -> Option<f64> {
        self.tripped_at_s
    }

    /// Clears a trip so the loop can run again (the controllers restart from rest).
    pub fn rearm(&mut self) {
        self.tripped = None;
        self.not_safe = None;
        self.tripped_at_s = None;
        for a in &mut self.axes {
            a.reset(&self.config, self.rails_v, 0.0);
        }
        self.detector = Detector::for_loop(
            self.config.safety,
            self.config.control_rate_hz,
            &self.config.designs(),
            self.plant.as_ref(),
        );
    }

    /// Replaces the control section (at the loop's rate) and the models: both axes'
    /// controllers are built anew from rest and continue from the present voltage; the
    /// detector follows the new feedback. Dynamic inverse, creep and class come after
    /// (see [`super::loop_spec::LoopSpec`]).
    pub(super) fn replace_controllers(
        &mut self,
        config: ControlConfig,
        models: [BoucWenParams; 2],
    ) {
        self.mode = config.mode;
        self.config = config;
        for (i, axis) in [Axis::X, Axis::Y].into_iter().enumerate() {
            let at = self.axes[i].output_v();
            self.axes[i] = AxisController::new(
                models[i],
                self.config.design(axis),
                &self.config,
                self.rails_v,
            );
            self.axes[i].reset(&self.config, self.rails_v, at);
        }
        self.detector = Detector::for_loop(
            self.config.safety,
            self.config.control_rate_hz,
            &self.config.designs(),
            self.plant.as_ref(),
        );
    }

    /// Replaces the feedforward models (the controllers restart from the present
    /// voltage).
    pub fn set_models(&mut self, models: [BoucWenParams; 2]) {
        for i in 0..2 {
            let at = self.axes[i].output_v();
            let design = self.axes[i].design().clone();
            let (dynamic, creep, class) = (
                self.axes[i].dynamic().cloned(),
                self.axes[i].creep().cloned(),
                self.axes[i].class().cloned(),
            );
            self.axes[i] = AxisController::new(models[i], design, &self.config, self.rails_v);
            self.axes[i].set_dynamic(dynamic);
            self.axes[i].set_creep(creep);
            self.axes[i].set_class(class);
            self.axes[i].reset(&self.config, self.rails_v, at);
        }
    }

    /// Puts in (or takes out) a richer hysteresis class for each axis's feedforward
    /// (the session's `model.class_models()`); an axis without one inverts Bouc–Wen.
    pub fn set_class_models(&mut self, models: [Option<crate::hysteresis::class::ClassModel>; 2]) {
        let [x, y] = models;
        self.axes[0].set_class(x);
        self.axes[1].set_class(y);
    }

    /// Why the stage did not confirm 0 V after a trip, if it did not.
    pub fn not_safe(&self) -> Option<&StageError> {
        self.not_safe.as_ref()
    }

    /// The stage.
    pub fn stage_mut(&mut self) -> &mut S {
        &mut self.stage
    }

    /// Gives the stage back.
    pub fn into_stage(self) -> S {
        self.stage
    }

    /// Loop time, s.
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// The latest measured position, µm.
    pub fn measured_um(&self) -> [f64; 2] {
        self.measured_um
    }

    /// The control period, s.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    fn trip(&mut self, reason: TripReason) {
        if self.tripped.is_none() {
            self.tripped = Some(reason);
            self.tripped_at_s = Some(self.t_s + self.dt_s);
            // The stage ramps its own outputs to 0 V; the controllers follow. A stage
            // that cannot confirm it is kept as the trip's second word.
            if let Err(e) = self.stage.go_safe() {
                self.not_safe = Some(e);
            }
            for a in &mut self.axes {
                a.reset(&self.config, self.rails_v, 0.0);
            }
        }
    }

    /// One control tick toward `reference_um`. After a trip the loop stays open at 0 V.
    pub fn tick(&mut self, reference_um: [f64; 2]) -> Sample {
        self.tick_injected(reference_um, [0.0, 0.0])
    }

    /// One control tick along a planned reference: `reference(d)` is the reference `d`
    /// seconds after this tick, for any `d ≥ 0`. The feedback compares the reference now
    /// with the measurement; the dynamic modes read it ahead by their inverse's advance
    /// (preview); `correction_um` is a learned correction of each stack's displacement
    /// ([`super::learning`]). The sample pairs the measurement at the end of the tick
    /// with the reference at that same instant, so its error is what a user would
    /// measure.
    pub fn tick_planned(
        &mut self,
        reference: &dyn Fn(f64) -> [f64; 2],
        correction_um: [f64; 2],
    ) -> Sample {
        let now = reference(0.0);
        let mut voltage_v = [0.0, 0.0];
        if self.tripped.is_none() {
            voltage_v = planned_step(
                &mut self.axes,
                self.mode,
                &self.decoupling,
                self.dt_s,
                reference,
                correction_um,
                self.measured_um,
            );
            self.hold_and_check(now, &mut voltage_v);
        }
        self.finish_tick(reference(self.dt_s), voltage_v)
    }

    /// [`Self::tick`] with `injection_v` added to each axis's drive after the controller
    /// and before the limiter: the test signal of a loop-gain measurement (the loop's
    /// own contribution comes back as [`Self::feedback_v`]).
    pub fn tick_injected(&mut self, reference_um: [f64; 2], injection_v: [f64; 2]) -> Sample {
        let mut voltage_v = [0.0, 0.0];
        if self.tripped.is_none() {
            voltage_v = AxisController::step_both(
                &mut self.axes,
                self.mode,
                reference_um,
                [&reference_um[..1], &reference_um[1..]],
                [0.0, 0.0],
                self.measured_um,
                injection_v,
            );
            self.hold_and_check(reference_um, &mut voltage_v);
        }
        self.finish_tick(reference_um, voltage_v)
    }

    /// Holds the voltages for one period and lets the detector check the tick.
    fn hold_and_check(&mut self, reference_um: [f64; 2], voltage_v: &mut [f64; 2]) {
        match self
            .stage
            .hold(voltage_v[0], voltage_v[1], self.plant_per_tick)
        {
            Ok(m) => self.measured_um = m,
            Err(e) => self.trip(TripReason::StageFault {
                message: stage_message(&e),
            }),
        }
        if self.tripped.is_none()
            && let Some(reason) = self.detector.check(
                reference_um,
                self.measured_um,
                *voltage_v,
                [self.axes[0].feedback_v(), self.axes[1].feedback_v()],
                self.rails_v,
                self.mode.uses_feedback(),
            )
        {
            self.trip(reason);
        }
    }

    /// The end of a tick: after a trip the plant runs on at 0 V; the clock advances and
    /// the sample pairs the measurement with `reference_um`.
    fn finish_tick(&mut self, reference_um: [f64; 2], mut voltage_v: [f64; 2]) -> Sample {
        if self.tripped.is_some() {
            // Open loop at 0 V: keep the plant (and its clock) running so the record
            // shows the ring-down.
            voltage_v = [0.0, 0.0];
            if let Ok(m) = self.stage.hold(0.0, 0.0, self.plant_per_tick) {
                self.measured_um = m;
            }
        }
        self.t_s += self.dt_s;
        Sample {
            t_s: self.t_s,
            reference_um,
            measured_um: self.measured_um,
            voltage_v,
            error_um: [
                reference_um[0] - self.measured_um[0],
                reference_um[1] - self.measured_um[1],
            ],
        }
    }
}

/// Both axes' controllers stepped along a planned reference (see
/// [`ClosedLoop::tick_planned`]): the dynamic modes read the reference ahead by their
/// inverse's advance and preview, mapped to the mechanism's own motions by `decoupling`.
fn planned_step(
    axes: &mut [AxisController; 2],
    mode: Mode,
    decoupling: &[[f64; 2]; 2],
    dt_s: f64,
    reference: &dyn Fn(f64) -> [f64; 2],
    correction_um: [f64; 2],
    measured_um: [f64; 2],
) -> [f64; 2] {
    let now = reference(0.0);
    let mut ahead = [[0.0; MAX_PREVIEW_TICKS + 1]; 2];
    let mut len = [1; 2];
    for i in 0..2 {
        ahead[i] = [now[i]; MAX_PREVIEW_TICKS + 1];
        if mode.is_dynamic()
            && let Some(d) = axes[i].dynamic()
        {
            len[i] = (d.preview_ticks() + 1).min(ahead[i].len());
            let advance = d.advance_s();
            for (j, a) in ahead[i].iter_mut().enumerate().take(len[i]) {
                let r = reference(advance + j as f64 * dt_s);
                *a = decoupling[i][0] * r[0] + decoupling[i][1] * r[1];
            }
        }
    }
    AxisController::step_both(
        axes,
        mode,
        now,
        [&ahead[0][..len[0]], &ahead[1][..len[1]]],
        correction_um,
        measured_um,
        [0.0, 0.0],
    )
}

fn stage_message(e: &StageError) -> String {
    e.to_string()
}
