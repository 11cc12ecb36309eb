//! Reference trajectories in XY (SPEC §5, §6): sine, triangle with rounded corners,
//! ramp at constant velocity, step, staircase, circle, spiral, or points read from CSV. Every trajectory starts with a smooth ramp-in from where the
//! stage rests, so the stage is never kicked, and reports its own duration.

use std::f64::consts::PI;
use std::path::Path;

use serde::{Deserialize, Serialize};

mod path;

mod error;
mod standard;
pub use error::TrajectoryError;
pub use standard::{Kind, standard};

/// The shape of a reference path.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Shape {
    /// Both axes `offset + A/2 (1 − cos 2πft)`: 0 → A, as in the paper's Fig. 8.
    Sine {
        /// Stroke A, µm.
        amplitude_um: f64,
        /// Offset, µm.
        offset_um: f64,
        /// Frequency, Hz.
        freq_hz: f64,
    },
    /// Both axes a triangle wave from `offset` to `offset + A` and back, its corners
    /// rounded by a constant-acceleration blend over `rounding` of each half period (so
    /// the velocity is continuous and the acceleration bounded).
    Triangle {
        /// Stroke A, µm.
        amplitude_um: f64,
        /// Offset, µm.
        offset_um: f64,
        /// Frequency, Hz.
        freq_hz: f64,
        /// Share of each half period spent turning, in (0, 1).
        rounding: f64,
    },
    /// Both axes from `from_um` to `to_um` at constant velocity over `pass_s`, with a
    /// constant-acceleration start and stop of `blend_s` each, then held.
    Ramp {
        /// Start, µm.
        from_um: f64,
        /// End, µm.
        to_um: f64,
        /// Time at constant velocity plus one blend, s.
        pass_s: f64,
        /// Acceleration (and deceleration) time, s.
        blend_s: f64,
        /// Hold at the end, s.
        hold_s: f64,
    },
    /// Both axes at `from_um` until `at_s`, then at `to_um`.
    Step {
        /// Level before the step, µm.
        from_um: f64,
        /// Level after the step, µm.
        to_um: f64,
        /// Step time after the ramp-in, s.
        at_s: f64,
    },
    /// Both axes at `from_um` until `at_s`, then a raised-cosine rise over `rise_s` to
    /// `to_um`: the shaped step the auto-tuner judges a design by
    /// ([`super::autotune::StepSpec`]).
    ShapedStep {
        /// Level before the step, µm.
        from_um: f64,
        /// Level after the step, µm.
        to_um: f64,
        /// When the rise starts after the ramp-in, s.
        at_s: f64,
        /// Rise time of the raised cosine, s.
        rise_s: f64,
    },
    /// Both axes climb `steps` equal steps of `step_um`, each held `hold_s`, then back.
    Staircase {
        /// Step height, µm.
        step_um: f64,
        /// Steps up (and as many down).
        steps: usize,
        /// Hold per level, s.
        hold_s: f64,
    },
    /// A circle of diameter `diameter_um` about `center_um`.
    Circle {
        /// Diameter, µm.
        diameter_um: f64,
        /// Centre (x, y), µm.
        center_um: [f64; 2],
        /// Revolutions per second, Hz.
        freq_hz: f64,
    },
    /// A spiral whose radius swells out to `diameter_um`/2 over half the run and back in
    /// (a raised-cosine envelope: amplitude-modulated).
    Spiral {
        /// Largest diameter, µm.
        diameter_um: f64,
        /// Centre (x, y), µm.
        center_um: [f64; 2],
        /// Revolutions per second, Hz.
        freq_hz: f64,
    },
    /// Points (t, x, y) read from CSV, interpolated linearly.
    Points {
        /// Times, s, increasing.
        t_s: Vec<f64>,
        /// X references, µm.
        x_um: Vec<f64>,
        /// Y references, µm.
        y_um: Vec<f64>,
    },
}

impl Shape {
    /// The shape's name, for people.
    pub fn name(&self) -> &'static str {
        match self {
            Shape::Sine { .. } => "sine",
            Shape::Triangle { .. } => "triangle",
            Shape::Ramp { .. } => "ramp",
            Shape::Step { .. } => "step",
            Shape::ShapedStep { .. } => "shaped step",
            Shape::Staircase { .. } => "staircase",
            Shape::Circle { .. } => "circle",
            Shape::Spiral { .. } => "spiral",
            Shape::Points { .. } => "points",
        }
    }
}

/// A trajectory: a shape, how long it runs, and its ramp-in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Trajectory {
    /// The path.
    pub shape: Shape,
    /// Cycles (periodic shapes) — the run lasts `cycles / freq_hz` after the ramp-in.
    pub cycles: f64,
    /// Ramp-in from the rest position, s.
    pub ramp_in_s: f64,
    /// Lead-out after the path, s: a sine or circle runs on while its amplitude falls
    /// to the path's centre (a scan's turnaround, outside the measured path, so the
    /// figures are not taken where the motion stops abruptly); 0 for none.
    #[serde(default)]
    pub ramp_out_s: f64,
    /// Where the stage rests before the run, µm.
    pub start_um: [f64; 2],
    /// Which axes follow the path; another holds the path's centre (after blending
    /// there from rest during the ramp-in), so what it does is cross-axis error.
    #[serde(default)]
    pub axes: Axes,
}

/// Which axes a trajectory moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axes {
    /// Both.
    #[default]
    Both,
    /// X alone.
    X,
    /// Y alone.
    Y,
}

impl Axes {
    /// The CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Axes::Both => "both",
            Axes::X => "x",
            Axes::Y => "y",
        }
    }

    /// The index of the axis that holds still, if one does.
    pub fn held(self) -> Option<usize> {
        match self {
            Axes::Both => None,
            Axes::X => Some(1),
            Axes::Y => Some(0),
        }
    }
}

crate::choice::named_choice!(Axes, "axes", &[Axes::Both, Axes::X, Axes::Y]);

impl Trajectory {
    /// A trajectory with a 0.25 s ramp-in from the origin.
    pub fn new(shape: Shape, cycles: f64) -> Self {
        Self {
            shape,
            cycles,
            ramp_in_s: 0.25,
            ramp_out_s: 0.0,
            start_um: [0.0, 0.0],
            axes: Axes::Both,
        }
    }

    /// Checks the numbers; the error names the bad one.
    pub fn validate(&self) -> Result<(), TrajectoryError> {
        let pos = |name: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(TrajectoryError::Setting {
                    name,
                    value: v,
                    expected: "a positive number",
                })
            }
        };
        pos("cycles", self.cycles)?;
        for (name, v) in [
            ("ramp_in_s", self.ramp_in_s),
            ("ramp_out_s", self.ramp_out_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(TrajectoryError::Setting {
                    name,
                    value: v,
                    expected: "≥ 0",
                });
            }
        }
        match &self.shape {
            Shape::Sine {
                amplitude_um,
                freq_hz,
                ..
            } => {
                pos("amplitude_um", *amplitude_um)?;
                pos("freq_hz", *freq_hz)
            }
            Shape::Circle {
                diameter_um,
                freq_hz,
                ..
            }
            | Shape::Spiral {
                diameter_um,
                freq_hz,
                ..
            } => {
                pos("diameter_um", *diameter_um)?;
                pos("freq_hz", *freq_hz)
            }
            Shape::Triangle {
                amplitude_um,
                freq_hz,
                rounding,
                ..
            } => {
                pos("amplitude_um", *amplitude_um)?;
                pos("freq_hz", *freq_hz)?;
                if rounding.is_finite() && *rounding > 0.0 && *rounding < 1.0 {
                    Ok(())
                } else {
                    Err(TrajectoryError::Setting {
                        name: "rounding",
                        value: *rounding,
                        expected: "between 0 and 1 (exclusive)",
                    })
                }
            }
            Shape::Ramp {
                pass_s,
                blend_s,
                hold_s,
                ..
            } => {
                pos("pass_s", *pass_s)?;
                pos("blend_s", *blend_s)?;
                pos("hold_s", *hold_s + 1e-300)?;
                if blend_s < pass_s {
                    Ok(())
                } else {
                    Err(TrajectoryError::Setting {
                        name: "blend_s",
                        value: *blend_s,
                        expected: "shorter than pass_s",
                    })
                }
            }
            Shape::Step { at_s, .. } => pos("at_s", *at_s + 1e-300),
            Shape::ShapedStep { at_s, rise_s, .. } => {
                pos("at_s", *at_s + 1e-300)?;
                pos("rise_s", *rise_s)
            }
            Shape::Staircase { steps, hold_s, .. } => {
                pos("steps", *steps as f64)?;
                pos("hold_s", *hold_s)
            }
            Shape::Points { t_s, x_um, y_um } => {
                if t_s.len() < 2 || t_s.len() != x_um.len() || t_s.len() != y_um.len() {
                    return Err(TrajectoryError::Points(
                        "trajectory points need at least two rows of t, x, y",
                    ));
                }
                if t_s.windows(2).any(|w| w[1] <= w[0]) {
                    return Err(TrajectoryError::Points(
                        "trajectory point times must increase",
                    ));
                }
                Ok(())
            }
        }
    }

    /// Duration of the path itself (after the ramp-in), s.
    pub fn path_duration_s(&self) -> f64 {
        match &self.shape {
            Shape::Sine { freq_hz, .. }
            | Shape::Triangle { freq_hz, .. }
            | Shape::Circle { freq_hz, .. }
            | Shape::Spiral { freq_hz, .. } => self.cycles / freq_hz,
            Shape::Ramp {
                pass_s,
                blend_s,
                hold_s,
                ..
            } => pass_s + blend_s + hold_s,
            Shape::Step { at_s, .. } => at_s + self.cycles,
            Shape::ShapedStep { at_s, rise_s, .. } => at_s + rise_s + self.cycles,
            Shape::Staircase { steps, hold_s, .. } => (2 * steps + 1) as f64 * hold_s,
            Shape::Points { t_s, .. } => t_s.last().copied().unwrap_or(0.0),
        }
    }

    /// Total duration, s.
    pub fn duration_s(&self) -> f64 {
        self.ramp_in_s + self.path_duration_s() + self.ramp_out_s
    }

    /// Whether time `t` from the start lies on the measured path (after the ramp-in,
    /// before the lead-out).
    pub fn on_path(&self, t: f64) -> bool {
        t > self.ramp_in_s && t <= self.ramp_in_s + self.path_duration_s() + 1e-12
    }

    /// The point the lead-out settles on: the path's centre (sine: mid-stroke).
    fn rest_after(&self) -> [f64; 2] {
        match &self.shape {
            Shape::Sine {
                amplitude_um,
                offset_um,
                ..
            }
            | Shape::Triangle {
                amplitude_um,
                offset_um,
                ..
            } => [offset_um + 0.5 * amplitude_um; 2],
            Shape::Circle { center_um, .. } | Shape::Spiral { center_um, .. } => *center_um,
            _ => self.path(self.path_duration_s()),
        }
    }

    /// The path's fundamental frequency, Hz (for phase lag), if periodic.
    pub fn freq_hz(&self) -> Option<f64> {
        match &self.shape {
            Shape::Sine { freq_hz, .. }
            | Shape::Triangle { freq_hz, .. }
            | Shape::Circle { freq_hz, .. }
            | Shape::Spiral { freq_hz, .. } => Some(*freq_hz),
            _ => None,
        }
    }

    /// The path's centre for radial error, if it has one.
    pub fn center_um(&self) -> Option<[f64; 2]> {
        match &self.shape {
            Shape::Circle { center_um, .. } | Shape::Spiral { center_um, .. } => Some(*center_um),
            _ => None,
        }
    }

    /// The reference at time `t` from the start: a raised-cosine blend from the rest
    /// position to the path during the ramp-in (to the running path for a sine or a
    /// circle), then the path.
    pub fn reference(&self, t: f64) -> [f64; 2] {
        let mut r = self.reference_both(t);
        if let Some(i) = self.axes.held() {
            let c = self.rest_after()[i];
            r[i] = if t < self.ramp_in_s {
                let s = 0.5 * (1.0 - (PI * t / self.ramp_in_s).cos());
                self.start_um[i] + s * (c - self.start_um[i])
            } else {
                c
            };
        }
        r
    }

    /// [`Self::reference`] with both axes on the path.
    fn reference_both(&self, t: f64) -> [f64; 2] {
        let end = self.ramp_in_s + self.path_duration_s();
        if t > end && self.ramp_out_s > 0.0 {
            let s = 0.5 * (1.0 + (PI * ((t - end) / self.ramp_out_s).min(1.0)).cos());
            let (p, c) = (self.path(t - self.ramp_in_s), self.rest_after());
            return [c[0] + s * (p[0] - c[0]), c[1] + s * (p[1] - c[1])];
        }
        if t < self.ramp_in_s {
            let s = 0.5 * (1.0 - (PI * t / self.ramp_in_s).cos());
            // A sine or circle is already running as it is blended in (its amplitude
            // grows from the rest position), so a loop that adapts to the motion, and
            // the stage's own transients, settle before the path is measured; the
            // other shapes blend to their first point.
            let p = match self.shape {
                Shape::Sine { .. } | Shape::Triangle { .. } | Shape::Circle { .. } => {
                    self.path(t - self.ramp_in_s)
                }
                _ => self.path(0.0),
            };
            return [
                self.start_um[0] + s * (p[0] - self.start_um[0]),
                self.start_um[1] + s * (p[1] - self.start_um[1]),
            ];
        }
        self.path(t - self.ramp_in_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rounded_triangle_spans_its_stroke_with_a_continuous_constant_velocity() {
        let t = Trajectory::new(
            Shape::Triangle {
                amplitude_um: 10.0,
                offset_um: 5.0,
                freq_hz: 2.0,
                rounding: 0.2,
            },
            1.0,
        );
        let dt = 1e-5;
        let x: Vec<f64> = (0..=50_000)
            .map(|k| t.reference(t.ramp_in_s + k as f64 * dt)[0])
            .collect();
        let (lo, hi) = x
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(*v), b.max(*v))
            });
        assert!(
            (lo - 5.0).abs() < 1e-9 && (hi - 15.0).abs() < 1e-6,
            "{lo} {hi}"
        );
        // Velocity continuous (no step bigger than the acceleration allows) and constant
        // between the corners: 2 × stroke × f / (1 − rounding/2) = 44.44 µm/s.
        let v: Vec<f64> = x.windows(2).map(|w| (w[1] - w[0]) / dt).collect();
        let max_dv = v
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max);
        assert!(max_dv < 0.1, "velocity jumps by {max_dv} µm/s");
        let cruise = v[12_500];
        assert!((cruise - 40.0 / 0.9).abs() < 1e-6, "{cruise}");
    }

    #[test]
    fn the_ramp_cruises_at_constant_velocity_and_lands_on_its_end() {
        let t = Trajectory::new(
            Shape::Ramp {
                from_um: 10.0,
                to_um: 30.0,
                pass_s: 0.5,
                blend_s: 0.05,
                hold_s: 0.1,
            },
            1.0,
        );
        let at = |s: f64| t.reference(t.ramp_in_s + s)[0];
        assert!((at(0.0) - 10.0).abs() < 1e-12);
        assert!((at(0.3) - at(0.2) - 4.0).abs() < 1e-9, "40 µm/s cruise");
        assert!((at(0.55) - 30.0).abs() < 1e-12 && (at(0.64) - 30.0).abs() < 1e-12);
        assert!((t.path_duration_s() - 0.65).abs() < 1e-12);
    }

    #[test]
    fn circles_start_smoothly_and_keep_their_radius() {
        let t = Trajectory::new(
            Shape::Circle {
                diameter_um: 48.0,
                center_um: [27.0, 27.0],
                freq_hz: 1.0,
            },
            2.0,
        );
        assert_eq!(t.reference(0.0), [0.0, 0.0]);
        // The ramp-in ends on the circle, continuously.
        let a = t.reference(t.ramp_in_s - 1e-9);
        let b = t.reference(t.ramp_in_s);
        assert!((a[0] - b[0]).abs() < 1e-6 && (a[1] - b[1]).abs() < 1e-6);
        for i in 0..100 {
            let p = t.reference(t.ramp_in_s + i as f64 * 0.013);
            let r = ((p[0] - 27.0).powi(2) + (p[1] - 27.0).powi(2)).sqrt();
            assert!((r - 24.0).abs() < 1e-9);
        }
    }

    #[test]
    fn spirals_ramp_out_and_back_in() {
        let t = Trajectory::new(
            Shape::Spiral {
                diameter_um: 40.0,
                center_um: [27.0, 27.0],
                freq_hz: 1.0,
            },
            4.0,
        );
        let r = |s: f64| {
            let p = t.reference(t.ramp_in_s + s);
            ((p[0] - 27.0).powi(2) + (p[1] - 27.0).powi(2)).sqrt()
        };
        assert!(r(0.0) < 1e-9);
        assert!((r(2.0) - 20.0).abs() < 1e-9);
        assert!(r(4.0) < 1e-9);
    }
}
