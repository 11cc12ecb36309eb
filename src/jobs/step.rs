//! The shaped step test, as the auto-tuner judges a design: a raised-cosine rise of the
//! tuner's length under the feedback alone, measured on a stage through the track job,
//! with the tuner's prediction on the measured plant beside it. The tuning panel's step
//! test and the report's closed-loop part both build it here.

use super::{SetupError, TrackSpec};
use crate::control::autotune::{StepPrediction, StepSpec, predicted_step_trace};
use crate::control::{ControlConfig, Mode, Shape, Trajectory};
use crate::plant::PlantModel;
use crate::session::Session;
use crate::stage::Axis;

/// A shaped step from one level to another.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShapedStep {
    /// Where it starts, µm.
    pub from_um: f64,
    /// Where it ends, µm.
    pub to_um: f64,
    /// When the rise starts after the path's start, s.
    pub at_s: f64,
    /// How long the end level is held after the rise, s.
    pub hold_s: f64,
}

impl Default for ShapedStep {
    /// The tuner's 5 µm step from 20 µm, 0.1 s in, held 0.2 s.
    fn default() -> Self {
        Self {
            from_um: 20.0,
            to_um: 25.0,
            at_s: 0.1,
            hold_s: 0.2,
        }
    }
}

/// The tuner's prediction of a shaped step on one axis: its trace (s from the path's
/// start, µm) and figures.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictedStep {
    /// (t, position) points.
    pub trace: Vec<[f64; 2]>,
    /// Overshoot and settling.
    pub figures: StepPrediction,
}

impl ShapedStep {
    /// The path: the raised-cosine rise of the tuner's length, then the hold.
    pub fn trajectory(&self) -> Trajectory {
        Trajectory::new(
            Shape::ShapedStep {
                from_um: self.from_um,
                to_um: self.to_um,
                at_s: self.at_s,
                rise_s: StepSpec::default().shape_s,
            },
            self.hold_s,
        )
    }

    /// The track job that measures it: the path under the session's feedback alone,
    /// every tick kept.
    pub fn spec(&self, session: &Session) -> Result<TrackSpec, SetupError> {
        let stroke = (self.to_um - self.from_um).abs().max(1.0);
        let mut spec = TrackSpec::new(session, self.trajectory(), stroke, Mode::Feedback)?;
        spec.keep_samples = true;
        Ok(spec)
    }

    /// The tuner's prediction on the measured plant for both axes under `control`'s
    /// designs (`None` where the linear model diverges).
    pub fn predicted(
        &self,
        plant: &PlantModel,
        control: &ControlConfig,
    ) -> Option<[PredictedStep; 2]> {
        let dt = 1.0 / control.control_rate_hz;
        let spec = StepSpec {
            height_um: self.to_um - self.from_um,
            ..StepSpec::default()
        };
        let axis = |a: Axis| -> Option<PredictedStep> {
            let design = control.design(a);
            // Over the test's whole hold (a slow loop settles after the tuner's window).
            let window_s = spec.shape_s + self.hold_s;
            let (t, y) = predicted_step_trace(plant.axis(a), &design, dt, &spec, window_s)?;
            let figures = StepPrediction::judge(&t, &y, &spec)?;
            let trace = t
                .iter()
                .zip(&y)
                .map(|(t, y)| [self.at_s + t, self.from_um + y])
                .take_while(|p| p[0] <= self.at_s + spec.shape_s + self.hold_s)
                .collect();
            Some(PredictedStep { trace, figures })
        };
        Some([axis(Axis::X)?, axis(Axis::Y)?])
    }
}
