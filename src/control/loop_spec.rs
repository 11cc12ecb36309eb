//! What a loop is made of, as one value: the control section, the feedforward models
//! (Bouc–Wen and any richer class), the measured plant and creep. [`LoopSpec::build`]
//! makes a [`ClosedLoop`] of it on a stage; [`ClosedLoop::configure`] puts a running loop
//! (the worker's, on the stage it owns) in the same state, so a run in the GUI and one on
//! the command line drive the same controller.

use super::closed_loop::{ClosedLoop, LoopError};
use super::controller::ControlConfig;
use crate::hysteresis::BoucWenParams;
use crate::hysteresis::class::ClassModel;
use crate::stage::Stage;

/// A loop's controller and what it knows of the stage.
#[derive(Debug, Clone)]
pub struct LoopSpec {
    /// The control section: rate, controller, feedback, limits, detector thresholds.
    pub control: ControlConfig,
    /// Bouc–Wen feedforward models (X, Y).
    pub models: [BoucWenParams; 2],
    /// A richer hysteresis class per axis the feedforward inverts instead (or none).
    pub classes: [Option<ClassModel>; 2],
    /// The measured plant (the detector's bands, the dynamic inverse, the decoupling).
    pub plant: Option<crate::plant::PlantModel>,
    /// The measured creep the feedforward compensates.
    pub creep: Option<super::creep::CreepModels>,
}

impl LoopSpec {
    /// A loop over `stage` in this state.
    pub fn build<S: Stage>(&self, stage: S) -> Result<ClosedLoop<S>, LoopError> {
        let mut lp = ClosedLoop::new(stage, self.control.clone(), self.models)?;
        lp.configure(self)?;
        Ok(lp)
    }
}

impl<S: Stage> ClosedLoop<S> {
    /// Puts the loop in the state `spec` describes: its whole control section (the rate
    /// must be the loop's), models, classes, plant and creep. The controllers restart
    /// from rest at the present voltage (through the slew limit); the loop's clock, its
    /// last measurement and any trip stay. On a fresh loop this is the state
    /// [`LoopSpec::build`] makes.
    pub fn configure(&mut self, spec: &LoopSpec) -> Result<(), LoopError> {
        let rate = self.config().control_rate_hz;
        if spec.control.control_rate_hz != rate {
            return Err(LoopError::RateChanged {
                loop_hz: rate,
                spec_hz: spec.control.control_rate_hz,
            });
        }
        self.replace_controllers(spec.control.clone(), spec.models);
        self.set_creep(spec.creep.as_ref());
        self.set_class_models(spec.classes.clone());
        self.set_plant(spec.plant.clone());
        Ok(())
    }
}
