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

/// The common route's setup for one step ([`BoucWenInverse::route_on_side`]): the
/// residual r and its sign s, the last voltage, the side's c and the quintic's
/// coefficients.
#[derive(Debug, Clone, Copy)]
struct OnSide {
    r: f64,
    s: f64,
    u_prev: f64,
    c: f64,
    b: f64,
    inv_b: f64,
    q2: f64,
    q3: f64,
    q4: f64,
    q5: f64,
}

impl OnSide {
    /// The quintic's root v = |Δu|: the series reversion, then one Newton step.
    #[inline(always)]
    fn root(&self) -> f64 {
        let Self {
            r,
            b,
            inv_b,
            q2,
            q3,
            q4,
            q5,
            ..
        } = *self;
        let target = r.abs();
        let w = target * inv_b;
        let w2 = w * w;
        let v0 = w + (-q2 * inv_b) * w2 + ((2.0 * q2 * q2 - q3 * b) * (inv_b * inv_b)) * (w2 * w);
        let (v02, v03) = (v0 * v0, v0 * v0 * v0);
        let f = (b * v0 - target + q2 * v02) + v03 * (q3 + q4 * v0 + q5 * v02);
        let df = (b + 2.0 * q2 * v0) + v02 * (3.0 * q3 + 4.0 * q4 * v0 + 5.0 * q5 * v02);
        v0 - f / df
    }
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
        self.step_by(x_ref_um, u_min_v, u_max_v, true)
    }

    /// [`Self::step_within`], by the route on one side ([`Self::step_on_side`]) where
    /// `on_side` allows it and it applies, else by the bracketed Newton.
    fn step_by(
        &mut self,
        x_ref_um: f64,
        u_min_v: f64,
        u_max_v: f64,
        on_side: bool,
    ) -> Result<f64, InverseError> {
        if on_side
            && let Some(route) = self.route_on_side(x_ref_um)
            && let Some(u) = self.finish_on_side(&route, route.root(), u_min_v, u_max_v)
        {
            return Ok(u);
        }
        self.step_bracketed(x_ref_um, u_min_v, u_max_v)
    }

    /// Both axes' inverses stepped at once: [`Self::step_within`] for each, with the
    /// common route's two chains of dependent operations side by side, so that the
    /// processor runs them together (issue 18: the inverse is a chain of divisions,
    /// so each one alone left the processor mostly waiting). The answers are each
    /// inverse's own, bit for bit.
    pub fn step_within_both(
        inverses: [&mut Self; 2],
        x_ref_um: [f64; 2],
        u_min_v: [f64; 2],
        u_max_v: [f64; 2],
    ) -> [Result<f64, InverseError>; 2] {
        let [a, b] = inverses;
        let routes = [a.route_on_side(x_ref_um[0]), b.route_on_side(x_ref_um[1])];
        let roots = [routes[0].map(|r| r.root()), routes[1].map(|r| r.root())];
        let finish = |inverse: &mut Self, j: usize| {
            let done = match (&routes[j], roots[j]) {
                (Some(route), Some(v)) => inverse.finish_on_side(route, v, u_min_v[j], u_max_v[j]),
                _ => None,
            };
            match done {
                Some(u) => Ok(u),
                None => inverse.step_bracketed(x_ref_um[j], u_min_v[j], u_max_v[j]),
            }
        };
        [finish(a, 0), finish(b, 1)]
    }

    /// The general step: Newton on the exact step inside a bracket.
    fn step_bracketed(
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

    /// The common n = 1 step by a cheaper route. Where the step stays on its side of
    /// h = 0 and inside [`relax`]'s series, the model's `h₁ − ĥ = s A R(v)` (with
    /// `A = α − s c ĥ`) makes `F(v) = k v + A R(v) − |r|` a quintic in v = |Δu|:
    /// `B v + q₂ v² + … + q₅ v⁵ − |r|` with `B = k + A`. Its root is the series reversion
    /// `v = w − (q₂/B) w² + ((2q₂² − q₃B)/B²) w³` of `w = |r|/B` (error O((cv)³)
    /// relative) polished by one Newton step (error O((cv)⁷)), then one exact model step
    /// gives ĥ's new value and checks that the voltage meets the reference.
    ///
    /// This is its setup: `None` where the step is not the common case (the first
    /// call, a non-finite or met reference, a non-monotone model, n ≠ 1), which the
    /// bracketed route then handles, errors included.
    #[inline(always)]
    fn route_on_side(&self, x_ref_um: f64) -> Option<OnSide> {
        let p = self.model.params;
        let u_prev = self.model.u_prev_v?;
        let h = self.model.h_um;
        let r = x_ref_um - p.x0_um - p.k_um_per_v * u_prev - h;
        if p.n != 1.0 || !r.is_finite() || r == 0.0 {
            return None;
        }
        // Each direction's side, c, A and 1/B from ĥ alone, so that the divisions run
        // while r (which waits for the reference) is still being formed.
        let side = |s: f64| {
            let pos = h > 0.0 || (h == 0.0 && s * p.alpha_um_per_v >= 0.0);
            let c = if pos {
                p.beta_per_v + s * p.gamma_per_v
            } else {
                p.beta_per_v - s * p.gamma_per_v
            };
            let a = p.alpha_um_per_v - s * c * h;
            let b = p.k_um_per_v + a;
            (c, a, b, 1.0 / b)
        };
        let (up, down) = (side(1.0), side(-1.0));
        let (s, (c, a, b, inv_b)) = if r > 0.0 { (1.0, up) } else { (-1.0, down) };
        // B = k + α − s c ĥ is the model's slope k + dh/du on this side: the route
        // needs it positive (monotone), as the bracketed route checks it.
        if b <= 0.0 || !b.is_finite() {
            return None;
        }
        // A R(v) = A (v − c v²/2 + c² v³/6 − c³ v⁴/24 + c⁴ v⁵/120), as `relax` writes it.
        let q3 = a * c * c * (1.0 / 6.0);
        let q4 = -q3 * c * 0.25;
        Some(OnSide {
            r,
            s,
            u_prev,
            c,
            b,
            inv_b,
            q2: -0.5 * a * c,
            q3,
            q4,
            q5: -q4 * c * 0.2,
        })
    }

    /// The common route's end: the voltage for the root `v`, ĥ stepped with it and the
    /// reference checked. `None` (nothing changed) where the root leaves the series or
    /// the check fails: the bracketed Newton takes over.
    ///
    /// The check allows the voltage's own rounding (a few ulp of u times k) on top of
    /// the bracketed route's 1e-14 relative: no f64 voltage does better. Issue 18: the
    /// bracketed route made three or four exact model steps a tick where this makes
    /// one, with one division on the way from the reference to the voltage.
    #[inline(always)]
    fn finish_on_side(
        &mut self,
        route: &OnSide,
        v: f64,
        u_min_v: f64,
        u_max_v: f64,
    ) -> Option<f64> {
        let p = self.model.params;
        let h = self.model.h_um;
        let k = p.k_um_per_v;
        let OnSide {
            r, s, u_prev, c, ..
        } = *route;
        let in_series = v.is_finite() && v >= 0.0 && (c * v).abs() < RELAX_SERIES_LIMIT;
        if !in_series {
            return None;
        }
        let wanted = u_prev + s * v;
        let u = wanted.clamp(u_min_v, u_max_v);
        // The model's exact step on this side (what `h_next` gives where the step does
        // not cross 0): the limits only shorten it, so it keeps the direction.
        let step_v = s * (u - u_prev);
        let h1 = side_step(h, s * p.alpha_um_per_v, c, relax(c, step_v));
        if h * h1 < 0.0 || step_v < 0.0 {
            return None;
        }
        if u == wanted {
            let f = k * (u - u_prev) + h1 - h - r;
            let tolerance = 1e-14 * (r.abs() + k * v + h.abs()) + 4.0 * f64::EPSILON * k * u.abs();
            let met = f.abs() <= tolerance;
            if !met {
                return None;
            }
        }
        self.model.h_um = h1;
        self.model.u_prev_v = Some(u);
        Some(u)
    }

    /// Forgets the history.
    pub fn reset(&mut self) {
        self.model.h_um = 0.0;
        self.model.u_prev_v = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The route on one side and the bracketed Newton give the same voltages (to a few
    /// ulp) along a path that turns, pauses, crawls and jumps, on a stack with either
    /// loop direction; the route on one side is taken at nearly every sample.
    #[test]
    fn the_route_on_one_side_agrees_with_the_bracketed_newton() {
        let reference = BoucWenParams::REFERENCE;
        let counter_clockwise = BoucWenParams {
            alpha_um_per_v: -0.15,
            beta_per_v: 0.015,
            gamma_per_v: -0.005,
            ..reference
        };
        for p in [reference, counter_clockwise] {
            let mut fast = BoucWenInverse::conditioned(p, 0.0, 150.0, 0.0);
            let mut bracketed = fast.clone();
            let mut taken = 0;
            let samples = 20_000;
            for i in 0..samples {
                let t = i as f64 * 1e-4;
                // Slow and fast sines, a hold and a 5 µm jump every 0.25 s.
                let x_ref_um = 20.0
                    + 15.0 * (2.0 * std::f64::consts::PI * t).sin()
                    + 2.0 * (2.0 * std::f64::consts::PI * 40.0 * t).sin()
                    + if (i / 2500) % 2 == 0 { 0.0 } else { 5.0 }
                    + if (i / 700) % 5 == 0 {
                        0.0
                    } else {
                        1e-9 * i as f64
                    };
                let before = fast.clone();
                let u_fast = fast.step_by(x_ref_um, 0.0, 150.0, true).unwrap();
                let u_bracketed = bracketed.step_by(x_ref_um, 0.0, 150.0, false).unwrap();
                let scale = 1.0 + u_bracketed.abs();
                assert!(
                    (u_fast - u_bracketed).abs() <= 1e-12 * scale,
                    "sample {i}: {u_fast} V against {u_bracketed} V"
                );
                // Keep both on the same state, so each sample is compared on its own.
                bracketed = fast.clone();
                let mut probe = before;
                if let Some(route) = probe.route_on_side(x_ref_um)
                    && probe
                        .finish_on_side(&route, route.root(), 0.0, 150.0)
                        .is_some()
                {
                    taken += 1;
                }
            }
            assert!(
                taken > samples * 99 / 100,
                "the route on one side took {taken} of {samples}"
            );
        }
    }
}
