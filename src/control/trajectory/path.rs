//! Where each shape's path is at a time: the shapes' formulas, the rounded triangle and
//! the blended ramp, and the points read from a file.

use super::*;

impl Trajectory {
    /// The path at time `t` after the ramp-in.
    pub(super) fn path(&self, t: f64) -> [f64; 2] {
        match &self.shape {
            Shape::Sine {
                amplitude_um,
                offset_um,
                freq_hz,
            } => {
                let v = offset_um + 0.5 * amplitude_um * (1.0 - (2.0 * PI * freq_hz * t).cos());
                [v, v]
            }
            Shape::Triangle {
                amplitude_um,
                offset_um,
                freq_hz,
                rounding,
            } => {
                let v = offset_um + rounded_triangle(t * freq_hz, *rounding) * amplitude_um;
                [v, v]
            }
            Shape::Ramp {
                from_um,
                to_um,
                pass_s,
                blend_s,
                ..
            } => {
                let v = from_um + (to_um - from_um) * blended_pass(t, *pass_s, *blend_s);
                [v, v]
            }
            Shape::Step {
                from_um,
                to_um,
                at_s,
            } => {
                let v = if t < *at_s { *from_um } else { *to_um };
                [v, v]
            }
            Shape::ShapedStep {
                from_um,
                to_um,
                at_s,
                rise_s,
            } => {
                let x = ((t - at_s) / rise_s).clamp(0.0, 1.0);
                let v =
                    from_um + (to_um - from_um) * 0.5 * (1.0 - (std::f64::consts::PI * x).cos());
                [v, v]
            }
            Shape::Staircase {
                step_um,
                steps,
                hold_s,
            } => {
                let k = (t / hold_s).floor() as usize;
                let level = if k <= *steps {
                    k
                } else {
                    (2 * steps).saturating_sub(k)
                };
                let v = level as f64 * step_um;
                [v, v]
            }
            Shape::Circle {
                diameter_um,
                center_um,
                freq_hz,
            } => {
                let a = 2.0 * PI * freq_hz * t;
                [
                    center_um[0] + 0.5 * diameter_um * a.cos(),
                    center_um[1] + 0.5 * diameter_um * a.sin(),
                ]
            }
            Shape::Spiral {
                diameter_um,
                center_um,
                freq_hz,
            } => {
                // A raised-cosine envelope: out and back in with no kink at the widest
                // turn (a kink spreads the scan's spectrum over many harmonics).
                let duration = self.path_duration_s();
                let frac = 0.5 * (1.0 - (2.0 * PI * t.clamp(0.0, duration) / duration).cos());
                let r = 0.5 * diameter_um * frac;
                let a = 2.0 * PI * freq_hz * t;
                [center_um[0] + r * a.cos(), center_um[1] + r * a.sin()]
            }
            Shape::Points { t_s, x_um, y_um } => {
                let i = t_s.partition_point(|&ti| ti <= t);
                if i == 0 {
                    return [x_um[0], y_um[0]];
                }
                if i >= t_s.len() {
                    return [x_um[t_s.len() - 1], y_um[t_s.len() - 1]];
                }
                let w = (t - t_s[i - 1]) / (t_s[i] - t_s[i - 1]);
                [
                    x_um[i - 1] + w * (x_um[i] - x_um[i - 1]),
                    y_um[i - 1] + w * (y_um[i] - y_um[i - 1]),
                ]
            }
        }
    }
}

impl Trajectory {
    /// Reads `t_s,x_um,y_um` points from CSV (header required).
    pub fn read_points(path: &Path) -> Result<Shape, TrajectoryError> {
        let file = |line: Option<u64>, message: String| TrajectoryError::File {
            path: path.to_owned(),
            line,
            message,
        };
        let mut reader = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .from_path(path)
            .map_err(|e| file(None, e.to_string()))?;
        let headers: Vec<String> = reader
            .headers()
            .map_err(|e| file(None, e.to_string()))?
            .iter()
            .map(|h| h.trim_start_matches('\u{feff}').to_lowercase())
            .collect();
        let col = |n: &str| {
            headers.iter().position(|h| h == n).ok_or_else(|| {
                file(
                    Some(1),
                    format!("no `{n}` column (expected t_s, x_um, y_um), found {headers:?}"),
                )
            })
        };
        let (ti, xi, yi) = (col("t_s")?, col("x_um")?, col("y_um")?);
        let (mut t_s, mut x_um, mut y_um) = (Vec::new(), Vec::new(), Vec::new());
        for record in reader.records() {
            let record = record.map_err(|e| file(None, e.to_string()))?;
            let line = record.position().map_or(0, |p| p.line());
            let cell = |i: usize, name: &str| -> Result<f64, TrajectoryError> {
                let raw = record.get(i).unwrap_or("");
                raw.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| {
                        file(
                            Some(line),
                            format!("`{name}` is {raw:?}, expected a finite number"),
                        )
                    })
            };
            let t = cell(ti, "t_s")?;
            if t_s.last().is_some_and(|&p| t <= p) {
                return Err(file(Some(line), format!("`t_s` = {t} does not increase")));
            }
            t_s.push(t);
            x_um.push(cell(xi, "x_um")?);
            y_um.push(cell(yi, "y_um")?);
        }
        if t_s.len() < 2 {
            return Err(file(None, "needs at least two points".into()));
        }
        Ok(Shape::Points { t_s, x_um, y_um })
    }
}

/// A triangle wave of unit stroke (0 at phase 0, 1 at phase ½) with its corners
/// replaced by parabolas over `rounding` of each half period: the velocity turns at
/// constant acceleration, and the wave still spans exactly 0 to 1.
pub(super) fn rounded_triangle(phase: f64, rounding: f64) -> f64 {
    let u = phase.rem_euclid(1.0);
    // The linear wave's stroke grows so the rounded one spans 1; its slope is per period.
    let stroke = 1.0 / (1.0 - 0.5 * rounding);
    let slope = 2.0 * stroke;
    let b = 0.25 * rounding;
    // Distances from the nearest bottom (phase 0 or 1) and from the top (phase ½).
    let bottom = u.min(1.0 - u);
    let top = 0.5 - bottom;
    let x = if bottom < b {
        slope * b / 2.0 + slope * bottom * bottom / (2.0 * b)
    } else if top < b {
        stroke - slope * b / 2.0 - slope * top * top / (2.0 * b)
    } else {
        slope * bottom
    };
    x - slope * b / 2.0
}

/// A unit pass at constant velocity with constant-acceleration ends: 0 at `t ≤ 0`, 1 from
/// `pass_s + blend_s` on (the cruise lasts `pass_s − blend_s`).
pub(super) fn blended_pass(t: f64, pass_s: f64, blend_s: f64) -> f64 {
    let v = 1.0 / pass_s;
    if t <= 0.0 {
        0.0
    } else if t < blend_s {
        v * t * t / (2.0 * blend_s)
    } else if t <= pass_s {
        v * (t - 0.5 * blend_s)
    } else if t < pass_s + blend_s {
        1.0 - v * (pass_s + blend_s - t).powi(2) / (2.0 * blend_s)
    } else {
        1.0
    }
}
