//! The standard trajectories the CLI and the tracking panel name ([`Kind`]), centred in
//! the travel.

use super::*;

/// The standard test trajectories the `track` command and the tracking panel run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// A sine of stroke A on both axes, centred in the travel range.
    Sine,
    /// A circle of diameter A, centred in the travel range.
    Circle,
    /// A spiral out to diameter A and back in.
    Spiral,
    /// A step of A µm on both axes.
    Step,
    /// A triangle of stroke A with rounded corners, centred in the travel range.
    Triangle,
    /// One pass of A µm at constant velocity (in 1/f s), centred in the travel range.
    Ramp,
    /// The synthetic airborne image shift ([`super::airborne`]): not a planned path, so
    /// [`standard`] does not make it.
    Airborne,
}

crate::choice::named_choice!(
    Kind,
    "trajectory",
    &[
        Kind::Sine,
        Kind::Circle,
        Kind::Spiral,
        Kind::Step,
        Kind::Triangle,
        Kind::Ramp,
        Kind::Airborne
    ]
);

impl Kind {
    /// A name for people.
    pub fn name(self) -> &'static str {
        match self {
            Self::Sine => "sine",
            Self::Circle => "circle",
            Self::Spiral => "spiral",
            Self::Step => "step",
            Self::Triangle => "triangle",
            Self::Ramp => "ramp",
            Self::Airborne => "airborne",
        }
    }
}

/// A standard trajectory: `amplitude_um` is the stroke (sine, step) or the diameter
/// (circle, spiral), centred in the travel range `travel_um` (the sine too: one that
/// swings down to the 0 µm rest position asks for 0 V at its bottom, where the
/// amplifier's rail leaves no room to correct, which at speed costs microns; the step
/// and the ramp, a shaped step, start from rest, where the creep test fits its model);
/// frequency defaults to
/// 0.5 Hz for the sine and 1 Hz otherwise, cycles to 3 (the spiral 4; the step holds
/// 0.5 s after stepping at 0.2 s).
pub fn standard(
    kind: Kind,
    amplitude_um: f64,
    freq_hz: Option<f64>,
    cycles: Option<f64>,
    travel_um: f64,
) -> Result<Trajectory, TrajectoryError> {
    let c = 0.5 * travel_um;
    // A stroke's lower end, so that it is centred in the travel.
    let centred = if travel_um.is_finite() {
        (0.5 * (travel_um - amplitude_um)).max(0.0)
    } else {
        0.0
    };
    let (shape, default_cycles) = match kind {
        Kind::Airborne => return Err(TrajectoryError::NotPlanned(kind.name())),
        Kind::Sine => (
            Shape::Sine {
                amplitude_um,
                offset_um: centred,
                freq_hz: freq_hz.unwrap_or(0.5),
            },
            3.0,
        ),
        Kind::Circle => (
            Shape::Circle {
                diameter_um: amplitude_um,
                center_um: [c, c],
                freq_hz: freq_hz.unwrap_or(1.0),
            },
            3.0,
        ),
        Kind::Spiral => (
            Shape::Spiral {
                diameter_um: amplitude_um,
                center_um: [c, c],
                freq_hz: freq_hz.unwrap_or(1.0),
            },
            4.0,
        ),
        Kind::Step => (
            Shape::Step {
                from_um: 0.0,
                to_um: amplitude_um,
                at_s: 0.2,
            },
            0.5,
        ),
        Kind::Triangle => (
            Shape::Triangle {
                amplitude_um,
                offset_um: centred,
                freq_hz: freq_hz.unwrap_or(0.5),
                rounding: 0.1,
            },
            3.0,
        ),
        Kind::Ramp => {
            let pass_s = 1.0 / freq_hz.unwrap_or(1.0);
            (
                Shape::Ramp {
                    from_um: 0.0,
                    to_um: amplitude_um,
                    pass_s,
                    blend_s: 0.05 * pass_s,
                    hold_s: 0.1 * pass_s,
                },
                1.0,
            )
        }
    };
    let mut t = Trajectory::new(shape, cycles.unwrap_or(default_cycles));
    if matches!(kind, Kind::Sine | Kind::Triangle | Kind::Circle) {
        t.ramp_out_s = t.ramp_in_s;
    }
    t.validate()?;
    Ok(t)
}
