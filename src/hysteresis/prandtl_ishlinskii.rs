//! A generalised (asymmetric) Prandtl–Ishlinskii model: a weighted sum of play operators
//! on a fixed grid of thresholds, plus a quadratic input function,
//!
//! `x = a₁ u + a₂ u² + Σᵢ wᵢ Fᵣᵢ[u] + x₀`,   `Fᵣ[u](t) = max(u − r, min(u + r, Fᵣ[u](t⁻)))`,
//!
//! after Gu, Zhu & Ding, "Modeling and compensation of asymmetric hysteresis nonlinearity
//! for piezoceramic actuators with a modified Prandtl–Ishlinskii model", *IEEE Trans. Ind.
//! Electron.* 61(3), 1583–1595 (2014), who add a polynomial input function to the classic
//! operator sum (Brokate & Sprekels, *Hysteresis and Phase Transitions*, 1996, ch. 2) so
//! that the loop need not be centrally symmetric. The model is rate independent. Its
//! weights enter linearly, so it is fitted by constrained least squares (`wᵢ ≥ 0`, as a
//! play's loop has positive area; [`crate::identify::prandtl_ishlinskii`]).
//!
//! Its inverse is analytic: along a monotone branch each play either holds its value or
//! follows `u ∓ r`, so the output is a quadratic in u between the voltages where a held
//! play starts to move, and each segment's quadratic is solved in closed form
//! ([`PrandtlIshlinskiiInverse`]). The model is invertible wherever the branch slope
//! `a₁ + 2a₂u + Σ_moving wᵢ` is positive; [`PrandtlIshlinskii::is_monotone`] checks the
//! weakest case (no play moving) over a voltage range.

use serde::{Deserialize, Serialize};

/// A play operator's output after input `u` from output `z`.
#[inline]
pub fn play(r_v: f64, z_v: f64, u_v: f64) -> f64 {
    (u_v - r_v).max((u_v + r_v).min(z_v))
}

/// The model's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrandtlIshlinskii {
    /// The plays' thresholds, V (positive, increasing).
    pub thresholds_v: Vec<f64>,
    /// Their weights, µm/V (non-negative).
    pub weights_um_per_v: Vec<f64>,
    /// The input function's linear coefficient a₁, µm/V.
    pub linear_um_per_v: f64,
    /// Its quadratic coefficient a₂, µm/V².
    pub quadratic_um_per_v2: f64,
    /// Offset, µm.
    pub x0_um: f64,
}

impl PrandtlIshlinskii {
    /// Number of searched/fitted coefficients: the weights, a₁, a₂ and x₀.
    pub fn parameter_count(&self) -> usize {
        self.weights_um_per_v.len() + 3
    }

    /// Whether the parameters are finite, the thresholds positive and increasing and the
    /// weights non-negative, with as many weights as thresholds.
    pub fn is_valid(&self) -> bool {
        self.thresholds_v.len() == self.weights_um_per_v.len()
            && self.thresholds_v.iter().all(|r| r.is_finite() && *r > 0.0)
            && self.thresholds_v.windows(2).all(|w| w[0] < w[1])
            && self
                .weights_um_per_v
                .iter()
                .all(|w| w.is_finite() && *w >= 0.0)
            && self.linear_um_per_v.is_finite()
            && self.quadratic_um_per_v2.is_finite()
            && self.x0_um.is_finite()
    }

    /// Whether every branch rises with u over `[lo_v, hi_v]` (so that the inverse is
    /// unique): `a₁ + 2a₂u > 0` at both ends, the slope with no play moving.
    pub fn is_monotone(&self, lo_v: f64, hi_v: f64) -> bool {
        let slope = |u: f64| self.linear_um_per_v + 2.0 * self.quadratic_um_per_v2 * u;
        slope(lo_v) > 0.0 && slope(hi_v) > 0.0
    }

    /// The output for input `u_v` with the plays at `z_v` (already updated to `u_v`).
    pub fn output_um(&self, u_v: f64, z_v: &[f64]) -> f64 {
        let plays: f64 = self
            .weights_um_per_v
            .iter()
            .zip(z_v)
            .map(|(w, z)| w * z)
            .sum();
        self.linear_um_per_v * u_v + self.quadratic_um_per_v2 * u_v * u_v + plays + self.x0_um
    }

    /// The plays' states of a stack at rest at `rest_v` and then brought monotonically to
    /// `u_v` (`rest_v = 0` and `u_v = 0` is a virgin stack: every play at 0).
    pub fn rested_state(&self, rest_v: f64, u_v: f64) -> Vec<f64> {
        self.thresholds_v
            .iter()
            .map(|&r| play(r, rest_v, u_v))
            .collect()
    }

    /// The plays' states of a stack cycled between `lo_v` and `hi_v` and brought down to
    /// `u_v` (SPEC §3's conditioning).
    pub fn conditioned_state(&self, lo_v: f64, hi_v: f64, u_v: f64) -> Vec<f64> {
        self.thresholds_v
            .iter()
            .map(|&r| {
                let z = play(r, play(r, 0.0, lo_v), hi_v);
                play(r, z, u_v.clamp(lo_v, hi_v))
            })
            .collect()
    }

    /// The model's displacement over `u_v` from the play states `z0_v`, into `out`.
    pub fn simulate_into(&self, u_v: &[f64], z0_v: &[f64], out: &mut [f64]) {
        let mut z = z0_v.to_vec();
        for (o, &u) in out.iter_mut().zip(u_v) {
            for (zi, &r) in z.iter_mut().zip(&self.thresholds_v) {
                *zi = play(r, *zi, u);
            }
            *o = self.output_um(u, &z);
        }
    }
}

/// The analytic inverse: the voltage that makes the model reach a displacement, stepped
/// along a trajectory (it carries the plays' states).
#[derive(Debug, Clone)]
pub struct PrandtlIshlinskiiInverse {
    model: PrandtlIshlinskii,
    z_v: Vec<f64>,
    u_v: f64,
}

impl PrandtlIshlinskiiInverse {
    /// An inverse whose model stands at `u_v` with the plays at `z_v`.
    pub fn new(model: PrandtlIshlinskii, u_v: f64, z_v: Vec<f64>) -> Self {
        Self { model, z_v, u_v }
    }

    /// The model inverted.
    pub fn model(&self) -> &PrandtlIshlinskii {
        &self.model
    }

    /// The voltage now, V.
    pub fn voltage_v(&self) -> f64 {
        self.u_v
    }

    /// The voltage inside `[lo_v, hi_v]` whose output is closest to `target_um`, and the
    /// plays moved to it.
    ///
    /// From the present voltage the branch is walked in the direction of the target:
    /// between two voltages where a held play starts to move, the output is
    /// `a₂v² + b v + c` with `b = a₁ + Σ_moving wᵢ`, and its rising root
    /// `v = −2(c − x*) / (b + √(b² − 4a₂(c − x*)))` is taken where it lies in the segment.
    pub fn step_within(&mut self, target_um: f64, lo_v: f64, hi_v: f64) -> f64 {
        let m = &self.model;
        let u0 = self.u_v.clamp(lo_v, hi_v);
        let now = m.output_um(u0, &self.z_v);
        let up = target_um > now;
        // Plays that move with u in this direction, and the voltages where the others
        // start to.
        let (mut b, mut c) = (m.linear_um_per_v, m.x0_um);
        let mut starts: Vec<(f64, usize)> = Vec::new();
        for (i, (&r, &z)) in m.thresholds_v.iter().zip(&self.z_v).enumerate() {
            let w = m.weights_um_per_v[i];
            let edge = if up { u0 - r } else { u0 + r };
            let moving = if up { z <= edge } else { z >= edge };
            if moving {
                b += w;
                c += if up { -w * r } else { w * r };
            } else {
                c += w * z;
                starts.push((if up { z + r } else { z - r }, i));
            }
        }
        if up {
            starts.sort_by(|a, b| a.0.total_cmp(&b.0));
        } else {
            starts.sort_by(|a, b| b.0.total_cmp(&a.0));
        }
        let a = m.quadratic_um_per_v2;
        let end = if up { hi_v } else { lo_v };
        let mut from = u0;
        let mut next = starts.into_iter().peekable();
        let v = loop {
            let seg_end = next
                .peek()
                .map_or(end, |&(s, _)| if up { s.min(end) } else { s.max(end) });
            let cc = c - target_um;
            let disc = b * b - 4.0 * a * cc;
            let root = if disc >= 0.0 && b + disc.sqrt() != 0.0 {
                -2.0 * cc / (b + disc.sqrt())
            } else {
                f64::NAN
            };
            let inside = if up {
                root >= from && root <= seg_end
            } else {
                root <= from && root >= seg_end
            };
            if inside {
                break root;
            }
            if seg_end == end {
                break end;
            }
            // The next play starts to move here.
            if let Some((_, i)) = next.next() {
                let (r, z, w) = (m.thresholds_v[i], self.z_v[i], m.weights_um_per_v[i]);
                b += w;
                c += if up { -w * r } else { w * r } - w * z;
            }
            from = seg_end;
        };
        let v = if v.is_finite() {
            v.clamp(lo_v, hi_v)
        } else {
            u0
        };
        for (z, &r) in self.z_v.iter_mut().zip(&m.thresholds_v) {
            *z = play(r, *z, v);
        }
        self.u_v = v;
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> PrandtlIshlinskii {
        let thresholds_v: Vec<f64> = (1..=12).map(|i| 10.0 * i as f64).collect();
        PrandtlIshlinskii {
            weights_um_per_v: thresholds_v
                .iter()
                .map(|r| 0.03 * (-r / 40.0).exp())
                .collect(),
            thresholds_v,
            linear_um_per_v: 0.05,
            quadratic_um_per_v2: 4.2e-4,
            x0_um: 0.3,
        }
    }

    #[test]
    fn the_inverse_reaches_every_target_on_both_branches_and_minor_loops() {
        let m = model();
        assert!(m.is_valid() && m.is_monotone(0.0, 150.0));
        // Drive the forward model along a path with turns, then invert its own output.
        let u: Vec<f64> = (0..4000)
            .map(|i| {
                let t = i as f64 / 4000.0;
                70.0 + 60.0 * (2.0 * std::f64::consts::PI * 2.0 * t).sin()
                    + 15.0 * (2.0 * std::f64::consts::PI * 11.0 * t).sin()
            })
            .map(|u: f64| u.clamp(0.0, 150.0))
            .collect();
        let z0 = m.rested_state(0.0, u[0]);
        let mut x = vec![0.0; u.len()];
        m.simulate_into(&u, &z0, &mut x);
        let mut inv = PrandtlIshlinskiiInverse::new(m.clone(), u[0], z0);
        for (i, (&ui, &xi)) in u.iter().zip(&x).enumerate() {
            let v = inv.step_within(xi, 0.0, 150.0);
            assert!((v - ui).abs() < 1e-7, "sample {i}: {v} vs {ui}");
        }
    }

    #[test]
    fn a_target_beyond_the_range_gives_the_rail() {
        let m = model();
        let mut inv = PrandtlIshlinskiiInverse::new(m.clone(), 0.0, m.rested_state(0.0, 0.0));
        assert_eq!(inv.step_within(1e6, 0.0, 150.0), 150.0);
        assert_eq!(inv.step_within(-1e6, 0.0, 150.0), 0.0);
    }

    #[test]
    fn the_conditioned_state_is_the_descending_branch_after_cycling() {
        let m = model();
        let z = m.conditioned_state(0.0, 150.0, 40.0);
        for (zi, r) in z.iter().zip(&m.thresholds_v) {
            // Came down from 150 V: each play sits at max(40 − r, min(40 + r, 150 − r)).
            assert_eq!(*zi, (40.0 - r).max((40.0 + r).min(150.0 - r)));
        }
    }
}
