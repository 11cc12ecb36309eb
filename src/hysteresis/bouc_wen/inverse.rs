//! The inverse model for feedforward (SPEC §3 inverted): the voltage that gives a wanted
//! displacement, by Newton's method on the exact step from the explicit estimate, with a
//! bracket and bisection where the state crosses zero.

use super::*;

/// Iterations the inverse allows per sample: Newton from the explicit step's answer
/// converges in two; the bisection fallback (where h crosses zero inside the step) needs
/// at most about sixty.
pub(super) const INVERSE_NEWTON_ITERATIONS: usize = 100;

/// Why the inverse could not produce a voltage.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum InverseError {
    /// The model is locally non-monotone (k + dh/du ≤ 0), so no voltage reaches the
    /// wanted displacement along the requested direction.
    #[error("the Bouc–Wen model is not invertible here: k + dh/du = {slope} µm/V ≤ 0")]
    NotMonotone {
        /// The offending local slope, µm/V.
        slope: f64,
    },
    /// A non-finite displacement was requested.
    #[error("the requested displacement {x_ref_um} µm is not a finite number")]
    NonFinite {
        /// The offending reference, µm.
        x_ref_um: f64,
    },
}

/// The exact inverse of the discrete model, for feedforward (SPEC §3).
///
/// ```
/// use piezo_workbench::hysteresis::{BoucWen, BoucWenInverse, BoucWenParams};
///
/// let p = BoucWenParams::REFERENCE;
/// let (mut inverse, mut forward) = (BoucWenInverse::new(p), BoucWen::new(p));
/// for i in 0..1000 {
///     let x_ref_um = 24.0 * (1.0 - (i as f64 * 0.01).cos());
///     let u_v = inverse.step(x_ref_um).unwrap();
///     assert!((forward.step(u_v) - x_ref_um).abs() < 1e-9);
/// }
/// ```
///
/// It carries the same state ĥ as a forward model driven by the voltages it commands.
/// For each wanted `x_ref` it solves `k u_i + h_i(u_i) + x0 = x_ref`: with
/// `r = x_ref − x0 − k u_{i−1} − ĥ` the step goes the way of r's sign; on that side
/// `k Δu + h(Δu) − ĥ` is monotone (the model is invertible where `k + dh/du > 0`), so
/// the explicit step's `Δu = r / (k + s±)` refined by Newton on the exact step solves it.
/// Feeding the commanded voltages to [`BoucWen`] with the same parameters returns
/// `x_ref` to rounding error.
#[derive(Debug, Clone)]
pub struct BoucWenInverse {
    /// The forward model the commanded voltages drive: its state is ĥ.
    model: BoucWen,
}

impl BoucWenInverse {
    /// An inverse at rest (ĥ = 0, no previous command).
    pub fn new(params: BoucWenParams) -> Self {
        Self {
            model: BoucWen::new(params),
        }
    }

    /// An inverse of a conditioned actuator resting at `u_at_v` (the state the rig is in
    /// after conditioning; see [`BoucWenParams::conditioned_h_um`]).
    pub fn conditioned(params: BoucWenParams, u_lo_v: f64, u_hi_v: f64, u_at_v: f64) -> Self {
        Self {
            model: BoucWen::conditioned(params, u_lo_v, u_hi_v, u_at_v),
        }
    }

    /// The parameters in use.
    pub fn params(&self) -> &BoucWenParams {
        self.model.params()
    }

    /// The model state ĥ, µm.
    pub fn h_um(&self) -> f64 {
        self.model.h_um()
    }

    /// Returns the voltage that makes the model reach `x_ref_um` at this sample and
    /// advances ĥ with it.
    ///
    /// The first call has no previous voltage: it uses the static inverse
    /// `(x_ref − x0 − ĥ)/k`, which is also exact since Δu = 0 there.
    pub fn step(&mut self, x_ref_um: f64) -> Result<f64, InverseError> {
        self.step_within(x_ref_um, f64::NEG_INFINITY, f64::INFINITY)
    }

    /// Like [`Self::step`], but the voltage is limited to `[u_min_v, u_max_v]` (the
    /// amplifier's range) and ĥ advances with the limited voltage, so the model state
    /// follows what the actuator really received.
    pub fn step_within(
        &mut self,
        x_ref_um: f64,
        u_min_v: f64,
        u_max_v: f64,
    ) -> Result<f64, InverseError> {
        if !x_ref_um.is_finite() {
            return Err(InverseError::NonFinite { x_ref_um });
        }
        let p = self.model.params;
        let Some(u_prev) = self.model.u_prev_v else {
            let u = ((x_ref_um - p.x0_um - self.model.h_um) / p.k_um_per_v).clamp(u_min_v, u_max_v);
            self.model.u_prev_v = Some(u);
            return Ok(u);
        };
        let r = x_ref_um - p.x0_um - p.k_um_per_v * u_prev - self.model.h_um;
        let du = if r == 0.0 {
            0.0
        } else {
            let rising = r > 0.0;
            let slope = p.k_um_per_v + p.h_slope(self.model.h_um, rising);
            if slope <= 0.0 || !slope.is_finite() {
                return Err(InverseError::NotMonotone { slope });
            }
            // Solve k Δu + h(Δu) − ĥ = r on the side r asks for: in v = |Δu| the
            // residual F(v) rises from −|r| (the model is monotone there), so Newton
            // from the explicit step's answer, kept inside a bracket and falling back to
            // bisection where h's slope jumps (h crossing zero), reaches rounding.
            let s = if rising { 1.0 } else { -1.0 };
            let residual = |v: f64| {
                let h1 = p.h_next(self.model.h_um, s * v);
                (s * (p.k_um_per_v * s * v + h1 - self.model.h_um - r), h1)
            };
            // The bracket starts open above; Newton steps that leave it are replaced by
            // bisection (or, while no upper bound is known, by doubling).
            let (mut lo, mut hi) = (0.0, f64::INFINITY);
            let mut v = (r / slope).abs();
            let tolerance = 1e-14 * (r.abs() + p.k_um_per_v * v + self.model.h_um.abs() + 1e-300);
            let mut converged = false;
            for _ in 0..INVERSE_NEWTON_ITERATIONS {
                let (f, h1) = residual(v);
                if f.abs() <= tolerance {
                    converged = true;
                    break;
                }
                if f < 0.0 {
                    lo = v;
                } else {
                    hi = v;
                }
                let d = p.k_um_per_v + p.h_slope(h1, rising);
                let newton = v - f / d;
                v = if d > 0.0 && newton > lo && newton < hi {
                    newton
                } else if hi.is_finite() {
                    0.5 * (lo + hi)
                } else {
                    2.0 * v.max(f64::MIN_POSITIVE)
                };
                if !v.is_finite() {
                    return Err(InverseError::NotMonotone { slope: d });
                }
                if hi - lo <= 1e-16 * (1.0 + v) {
                    converged = true;
                    break;
                }
            }
            if !converged {
                return Err(InverseError::NotMonotone { slope });
            }
            s * v
        };
        let u = (u_prev + du).clamp(u_min_v, u_max_v);
        self.model.h_um = p.h_next(self.model.h_um, u - u_prev);
        self.model.u_prev_v = Some(u);
        Ok(u)
    }

    /// Forgets the history.
    pub fn reset(&mut self) {
        self.model.h_um = 0.0;
        self.model.u_prev_v = None;
    }
}
