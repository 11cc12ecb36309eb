//! Where the model's hysteretic state h is at a record's first sample.
//!
//! A record can begin anywhere: a virgin stack (h = 0), a stack conditioned over the
//! record's range and brought to its first voltage (SPEC §3), or a record cut out of a
//! longer run, mid-branch. Assuming one of these for every record breaks the others (issue
//! 29), so by default the state is a searched parameter, `h0`, beside `x0`.
//!
//! The state a Bouc–Wen model can reach is bounded: on a branch that moves with α the
//! ODE's fixed point is `|h|ⁿ = |α| / c` with `c = β + sign(α)·γ` (SPEC §3's equation
//! with dh = 0), and from inside `[−h_max, h_max]` no input drives h out of it. The search
//! does not clamp `h0` to that envelope (a clamp would give it a flat cost, and the
//! sensitivities a zero column, wherever a candidate's envelope is narrower than its h0);
//! a start from outside relaxes onto it within the record, and the fit warns when the
//! fitted `h0` lies outside the envelope of the fitted model.

use serde::Serialize;

use crate::hysteresis::BoucWenParams;

/// How a fit takes the hysteretic state at the record's first sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum InitialState {
    /// Searched (`h0`), inside the envelope the model can reach.
    #[default]
    Free,
    /// h = 0: a virgin (or demagnetised) stack.
    Rest,
    /// Cycled over the record's voltage range and brought down to its first voltage (SPEC
    /// §3's conditioning): the workbench's own recorder starts here.
    Conditioned,
}

impl InitialState {
    /// Every choice.
    pub const ALL: [InitialState; 3] = [
        InitialState::Free,
        InitialState::Rest,
        InitialState::Conditioned,
    ];

    /// The name used on the command line and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            InitialState::Free => "free",
            InitialState::Rest => "rest",
            InitialState::Conditioned => "conditioned",
        }
    }
}

crate::choice::named_choice!(InitialState, "initial state", &InitialState::ALL);

/// The largest |h| the model can reach: `(|α| / c)^{1/n}` with `c = β + sign(α)·γ`, or
/// `+∞` where that branch does not saturate (c ≤ 0).
pub fn envelope_um(p: &BoucWenParams) -> f64 {
    let a = p.alpha_um_per_v;
    let c = p.beta_per_v + a.signum() * p.gamma_per_v;
    if c.is_nan() || c <= 0.0 || !a.is_finite() {
        return f64::INFINITY;
    }
    let h = a.abs() / c;
    if p.n == 1.0 { h } else { h.powf(1.0 / p.n) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_envelope_is_the_branch_the_model_saturates_on() {
        let p = BoucWenParams {
            k_um_per_v: 0.42,
            alpha_um_per_v: -0.11,
            beta_per_v: 0.012,
            gamma_per_v: -0.004,
            n: 1.0,
            x0_um: 0.0,
        };
        let hmax = envelope_um(&p);
        assert!((hmax - 0.11 / 0.016).abs() < 1e-12, "{hmax}");
        // Driven far in both directions from rest, h ends at ±h_max.
        let up = p.h_next(0.0, 2000.0);
        let down = p.h_next(0.0, -2000.0);
        assert!((up.abs() - hmax).abs() < 1e-9 && (down.abs() - hmax).abs() < 1e-9);
        assert!(up * down < 0.0);
    }
}
