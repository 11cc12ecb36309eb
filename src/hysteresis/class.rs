//! The hysteresis classes a session's feedforward can use, as models with their inverses.
//!
//! Classic Bouc–Wen stays in the session's `model.x`/`model.y` (SPEC §3). A richer class,
//! when chosen, is stored beside it as a [`ClassModel`] per axis; the feedforward then
//! inverts that model instead ([`ClassInverse`]): Prandtl–Ishlinskii analytically
//! ([`super::prandtl_ishlinskii::PrandtlIshlinskiiInverse`]), asymmetric Bouc–Wen by a
//! bracketed root search on the exact step (the output is monotone in the voltage where
//! `k + 2δu + dh/du > 0`, so the root is unique inside the rails).

use serde::{Deserialize, Serialize};

use super::bouc_wen::BoucWenParams;
use super::prandtl_ishlinskii::{PrandtlIshlinskii, PrandtlIshlinskiiInverse};

/// A hysteresis model class (see [`crate::identify::classes`] for how each is fitted).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HysteresisClass {
    /// Classic Bouc–Wen (SPEC §3).
    #[default]
    BoucWen,
    /// Bouc–Wen with a quadratic input-function term δ u².
    AsymmetricBoucWen,
    /// Generalised Prandtl–Ishlinskii (play operators plus a quadratic input function).
    PrandtlIshlinskii,
}

impl HysteresisClass {
    /// Every class, in the order comparisons list them.
    pub const ALL: [HysteresisClass; 3] = [
        HysteresisClass::BoucWen,
        HysteresisClass::AsymmetricBoucWen,
        HysteresisClass::PrandtlIshlinskii,
    ];

    /// The name used on the command line, in JSON and in the session.
    pub fn name(self) -> &'static str {
        match self {
            HysteresisClass::BoucWen => "bouc-wen",
            HysteresisClass::AsymmetricBoucWen => "asymmetric-bouc-wen",
            HysteresisClass::PrandtlIshlinskii => "prandtl-ishlinskii",
        }
    }
}

crate::choice::named_choice!(HysteresisClass, "model", &HysteresisClass::ALL);

/// One axis's model of a richer class.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "class", rename_all = "kebab-case", deny_unknown_fields)]
pub enum ClassModel {
    /// `x = k u + δ u² + h + x₀` with Bouc–Wen's h.
    AsymmetricBoucWen {
        /// The Bouc–Wen part.
        bouc_wen: BoucWenParams,
        /// The input-function term δ, µm/V².
        delta_um_per_v2: f64,
    },
    /// The generalised Prandtl–Ishlinskii model.
    PrandtlIshlinskii {
        /// Its parameters.
        model: PrandtlIshlinskii,
    },
}

impl ClassModel {
    /// The class.
    pub fn class(&self) -> HysteresisClass {
        match self {
            ClassModel::AsymmetricBoucWen { .. } => HysteresisClass::AsymmetricBoucWen,
            ClassModel::PrandtlIshlinskii { .. } => HysteresisClass::PrandtlIshlinskii,
        }
    }

    /// Whether the parameters are usable (finite, and as each class requires).
    pub fn is_valid(&self) -> bool {
        match self {
            ClassModel::AsymmetricBoucWen {
                bouc_wen,
                delta_um_per_v2,
            } => bouc_wen.is_valid() && bouc_wen.n == 1.0 && delta_um_per_v2.is_finite(),
            ClassModel::PrandtlIshlinskii { model } => model.is_valid(),
        }
    }

    /// The displacement over `u_v` from the state a stack conditioned over
    /// `[lo_v, hi_v]` and brought down to the first sample is in, into `out`.
    pub fn simulate_conditioned_into(&self, u_v: &[f64], lo_v: f64, hi_v: f64, out: &mut [f64]) {
        let first = u_v.first().copied().unwrap_or(lo_v);
        match self {
            ClassModel::AsymmetricBoucWen {
                bouc_wen,
                delta_um_per_v2,
            } => {
                let h0 = bouc_wen.conditioned_h_um(lo_v, hi_v, first);
                bouc_wen.simulate_into(u_v, h0, out);
                for (o, u) in out.iter_mut().zip(u_v) {
                    *o += delta_um_per_v2 * u * u;
                }
            }
            ClassModel::PrandtlIshlinskii { model } => {
                let z0 = model.conditioned_state(lo_v, hi_v, first);
                model.simulate_into(u_v, &z0, out);
            }
        }
    }

    /// The inverse of the model in the convention of a conditioned stage: cycled over
    /// `[lo_v, hi_v]`, at rest at `lo_v`, where the sensor reads 0 (the model is shifted
    /// to read 0 there).
    pub fn inverse_at_rest(&self, lo_v: f64, hi_v: f64) -> ClassInverse {
        match self {
            ClassModel::AsymmetricBoucWen {
                bouc_wen,
                delta_um_per_v2,
            } => {
                let h = bouc_wen.conditioned_h_um(lo_v, hi_v, lo_v);
                let mut p = *bouc_wen;
                let at_rest = p.k_um_per_v * lo_v + delta_um_per_v2 * lo_v * lo_v + h + p.x0_um;
                p.x0_um -= at_rest;
                ClassInverse::AsymmetricBoucWen(AsymmetricInverse {
                    params: p,
                    delta_um_per_v2: *delta_um_per_v2,
                    h_um: h,
                    u_v: lo_v,
                })
            }
            ClassModel::PrandtlIshlinskii { model } => {
                let z = model.conditioned_state(lo_v, hi_v, lo_v);
                let mut m = model.clone();
                m.x0_um -= m.output_um(lo_v, &z);
                ClassInverse::PrandtlIshlinskii(PrandtlIshlinskiiInverse::new(m, lo_v, z))
            }
        }
    }
}

/// A richer class's model stepped forward, from the conditioned rest at the lower rail
/// (zeroed there, as a stage's sensor is): what a simulated stage of that class drives.
#[derive(Debug, Clone)]
pub struct ClassForward {
    model: ClassModel,
    /// Bouc–Wen's h, or unused.
    h_um: f64,
    /// The plays' states, or empty.
    z_v: Vec<f64>,
    u_v: f64,
    zero_um: f64,
}

impl ClassForward {
    /// The model at rest at `lo_v` after cycling over `[lo_v, hi_v]`, reading 0 there.
    pub fn at_rest(model: ClassModel, lo_v: f64, hi_v: f64) -> Self {
        let (h_um, z_v) = match &model {
            ClassModel::AsymmetricBoucWen { bouc_wen, .. } => {
                (bouc_wen.conditioned_h_um(lo_v, hi_v, lo_v), Vec::new())
            }
            ClassModel::PrandtlIshlinskii { model } => {
                (0.0, model.conditioned_state(lo_v, hi_v, lo_v))
            }
        };
        let mut f = Self {
            model,
            h_um,
            z_v,
            u_v: lo_v,
            zero_um: 0.0,
        };
        f.zero_um = f.output_um();
        f
    }

    fn output_um(&self) -> f64 {
        let u = self.u_v;
        match &self.model {
            ClassModel::AsymmetricBoucWen {
                bouc_wen,
                delta_um_per_v2,
            } => bouc_wen.k_um_per_v * u + delta_um_per_v2 * u * u + self.h_um + bouc_wen.x0_um,
            ClassModel::PrandtlIshlinskii { model } => model.output_um(u, &self.z_v),
        }
    }

    /// The displacement after the input moves to `u_v`, µm.
    pub fn step(&mut self, u_v: f64) -> f64 {
        match &self.model {
            ClassModel::AsymmetricBoucWen { bouc_wen, .. } => {
                self.h_um = bouc_wen.h_next(self.h_um, u_v - self.u_v);
            }
            ClassModel::PrandtlIshlinskii { model } => {
                for (z, &r) in self.z_v.iter_mut().zip(&model.thresholds_v) {
                    *z = super::prandtl_ishlinskii::play(r, *z, u_v);
                }
            }
        }
        self.u_v = u_v;
        self.output_um() - self.zero_um
    }

    /// The input now, V.
    pub fn voltage_v(&self) -> f64 {
        self.u_v
    }
}

/// The asymmetric Bouc–Wen inverse: the state ĥ of the model the commanded voltages
/// drive, and the last voltage.
#[derive(Debug, Clone)]
pub struct AsymmetricInverse {
    params: BoucWenParams,
    delta_um_per_v2: f64,
    h_um: f64,
    u_v: f64,
}

impl AsymmetricInverse {
    /// The voltage inside `[lo_v, hi_v]` whose output is closest to `target_um`: the
    /// output is monotone in the voltage from the present state, so the root is
    /// bracketed by the rails and found by the Illinois form of regula falsi (Dowell &
    /// Jarratt, *BIT* 11, 1971: superlinear, and never leaves its bracket).
    pub fn step_within(&mut self, target_um: f64, lo_v: f64, hi_v: f64) -> f64 {
        let p = self.params;
        let (h, u_prev, d) = (self.h_um, self.u_v, self.delta_um_per_v2);
        let f =
            |u: f64| p.k_um_per_v * u + d * u * u + p.h_next(h, u - u_prev) + p.x0_um - target_um;
        let (mut a, mut b) = (lo_v, hi_v);
        let (mut fa, mut fb) = (f(a), f(b));
        let u = if !(target_um.is_finite()) {
            u_prev.clamp(lo_v, hi_v)
        } else if fa >= 0.0 {
            a
        } else if fb <= 0.0 {
            b
        } else {
            let mut side = 0i8;
            let mut c = 0.5 * (a + b);
            for _ in 0..100 {
                c = (a * fb - b * fa) / (fb - fa);
                if !(c > a && c < b) {
                    c = 0.5 * (a + b);
                }
                let fc = f(c);
                if fc == 0.0 || (b - a) < 1e-12 * (1.0 + c.abs()) {
                    break;
                }
                if fc < 0.0 {
                    a = c;
                    fa = fc;
                    if side == -1 {
                        fb *= 0.5;
                    }
                    side = -1;
                } else {
                    b = c;
                    fb = fc;
                    if side == 1 {
                        fa *= 0.5;
                    }
                    side = 1;
                }
            }
            c
        };
        self.h_um = p.h_next(h, u - u_prev);
        self.u_v = u;
        u
    }
}

/// The inverse of a richer class, as the feedforward steps it.
#[derive(Debug, Clone)]
pub enum ClassInverse {
    /// Asymmetric Bouc–Wen.
    AsymmetricBoucWen(AsymmetricInverse),
    /// Prandtl–Ishlinskii.
    PrandtlIshlinskii(PrandtlIshlinskiiInverse),
}

impl ClassInverse {
    /// The voltage inside `[lo_v, hi_v]` that reaches `target_um` (the rail where none
    /// does).
    pub fn step_within(&mut self, target_um: f64, lo_v: f64, hi_v: f64) -> f64 {
        match self {
            ClassInverse::AsymmetricBoucWen(i) => i.step_within(target_um, lo_v, hi_v),
            ClassInverse::PrandtlIshlinskii(i) => i.step_within(target_um, lo_v, hi_v),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_asymmetric_inverse_returns_the_voltages_that_made_a_record() {
        let m = ClassModel::AsymmetricBoucWen {
            bouc_wen: BoucWenParams {
                k_um_per_v: 0.3,
                alpha_um_per_v: -0.1,
                beta_per_v: 0.012,
                gamma_per_v: -0.003,
                n: 1.0,
                x0_um: 0.0,
            },
            delta_um_per_v2: 5e-4,
        };
        let u: Vec<f64> = (0..3000)
            .map(|i| 75.0 - 70.0 * (i as f64 * 0.004).cos() + 5.0 * (i as f64 * 0.05).sin())
            .map(|u: f64| u.clamp(0.0, 150.0))
            .collect();
        let ClassInverse::AsymmetricBoucWen(mut inv) = m.inverse_at_rest(0.0, 150.0) else {
            panic!("class")
        };
        // The forward model from the same (conditioned, zeroed) state.
        let mut x = vec![0.0; u.len()];
        let ClassModel::AsymmetricBoucWen {
            bouc_wen,
            delta_um_per_v2,
        } = &m
        else {
            panic!("class")
        };
        let mut h = inv.h_um;
        let mut prev = 0.0;
        for (xi, &ui) in x.iter_mut().zip(&u) {
            h = bouc_wen.h_next(h, ui - prev);
            prev = ui;
            *xi = inv.params.k_um_per_v * ui + delta_um_per_v2 * ui * ui + h + inv.params.x0_um;
        }
        for (i, (&ui, &xi)) in u.iter().zip(&x).enumerate() {
            let v = inv.step_within(xi, 0.0, 150.0);
            assert!((v - ui).abs() < 1e-6, "sample {i}: {v} vs {ui}");
        }
    }
}
