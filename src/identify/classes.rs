//! The hysteresis classes a record can be fitted with, and one call that fits a record
//! with any of them.
//!
//! - **Bouc–Wen** (SPEC §3): `x = k u + h + x₀`, `dh = α du − β|du|h − γ du|h|`.
//! - **Asymmetric Bouc–Wen**: the same with an input-function term, `x = k u + δ u² + h +
//!   x₀`. Classic Bouc–Wen's loop is centrally symmetric; a stack's is not — its
//!   ascending and descending branches bend differently — and Zhu & Wang (*Sens.
//!   Actuators A* 181, 51–60, 2012) report about 30 % lower modelling error from a
//!   non-symmetrical Bouc–Wen. We take the asymmetry as a quadratic input function, the
//!   form the "generalised input function" Bouc–Wen and Prandtl–Ishlinskii variants use
//!   (e.g. Kang et al., *Sens. Actuators A*, 2020; Gu, Zhu & Ding, *IEEE TIE*, 2014), not
//!   Zhu & Wang's operator itself: it adds one coefficient that enters linearly, so the
//!   same search, sensitivities and uncertainty serve it ([`super::problem::FreeParams::asymmetric`]).
//! - **Prandtl–Ishlinskii**, generalised: twelve play operators on a fixed grid with a
//!   quadratic input function, weights by constrained least squares
//!   ([`super::prandtl_ishlinskii`]).

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use super::error::IdentifyError;
use super::fit::{FitResult, FitSettings, fit, problem_for};
use super::prandtl_ishlinskii::{PiFit, fit_pi};
use super::solver::Observer;

use crate::hysteresis::class::ClassModel;
pub use crate::hysteresis::class::HysteresisClass;

/// A record fitted with one class.
#[derive(Debug, Clone, PartialEq)]
pub enum ClassFit {
    /// Either Bouc–Wen class (the asymmetric one has its δ in the result).
    BoucWen(Box<FitResult>),
    /// The Prandtl–Ishlinskii class.
    PrandtlIshlinskii(PiFit),
}

impl ClassFit {
    /// The class.
    pub fn class(&self) -> HysteresisClass {
        match self {
            ClassFit::BoucWen(r) if r.names.contains(&"delta") => {
                HysteresisClass::AsymmetricBoucWen
            }
            ClassFit::BoucWen(_) => HysteresisClass::BoucWen,
            ClassFit::PrandtlIshlinskii(_) => HysteresisClass::PrandtlIshlinskii,
        }
    }

    /// RMSE on the record, µm.
    pub fn rmse_um(&self) -> f64 {
        match self {
            ClassFit::BoucWen(r) => r.rmse_um,
            ClassFit::PrandtlIshlinskii(r) => r.rmse_um,
        }
    }

    /// Coefficients the model has: the searched ones for Bouc–Wen (k, α, β, γ, x₀, δ; the
    /// start h₀ and n are counted where searched), every weight and coefficient for
    /// Prandtl–Ishlinskii (its start, where searched, too).
    pub fn parameter_count(&self) -> usize {
        match self {
            ClassFit::BoucWen(r) => r.names.len(),
            ClassFit::PrandtlIshlinskii(r) => {
                r.model.parameter_count() + usize::from(r.rest_v.is_some())
            }
        }
    }

    /// The model for the session's feedforward (`None` for classic Bouc–Wen, which the
    /// session keeps in `model.x`/`model.y`).
    pub fn class_model(&self) -> Option<ClassModel> {
        match self {
            ClassFit::BoucWen(r) if r.names.contains(&"delta") => {
                Some(ClassModel::AsymmetricBoucWen {
                    bouc_wen: r.params,
                    delta_um_per_v2: r.delta_um_per_v2,
                })
            }
            ClassFit::BoucWen(_) => None,
            ClassFit::PrandtlIshlinskii(r) => Some(ClassModel::PrandtlIshlinskii {
                model: r.model.clone(),
            }),
        }
    }

    /// The model's displacement over the record it was fitted to, from the start it found.
    pub fn model_over(&self, u_v: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; u_v.len()];
        match self {
            ClassFit::BoucWen(r) => {
                r.params.simulate_into(u_v, r.h0_um, &mut out);
                for (o, u) in out.iter_mut().zip(u_v) {
                    *o += r.delta_um_per_v2 * u * u;
                }
            }
            ClassFit::PrandtlIshlinskii(r) => r.model.simulate_into(u_v, &r.z0_v, &mut out),
        }
        out
    }

    /// Wall time of the fit, s.
    pub fn wall_s(&self) -> f64 {
        match self {
            ClassFit::BoucWen(r) => r.wall_s,
            ClassFit::PrandtlIshlinskii(r) => r.wall_s,
        }
    }
}

/// Fits a record with `class`; `settings` choose the search (method, seed, budget, the
/// start, the box) as for [`fit`].
pub fn fit_class(
    u_v: &[f64],
    x_um: &[f64],
    class: HysteresisClass,
    settings: &FitSettings,
    observers: &mut [&mut dyn Observer],
    cancel: Option<Arc<AtomicBool>>,
) -> Result<ClassFit, IdentifyError> {
    match class {
        HysteresisClass::BoucWen | HysteresisClass::AsymmetricBoucWen => {
            let mut s = settings.clone();
            s.free.asymmetric = class == HysteresisClass::AsymmetricBoucWen;
            if s.free.asymmetric {
                // A user-given box has no δ: derive the whole box from the data instead.
                s.bounds = s.bounds.filter(|b| b.dim() == s.free.names().len());
            }
            let problem = problem_for(u_v, x_um, &s)?;
            Ok(ClassFit::BoucWen(Box::new(fit(
                &problem, &s, observers, cancel,
            )?)))
        }
        HysteresisClass::PrandtlIshlinskii => Ok(ClassFit::PrandtlIshlinskii(fit_pi(
            u_v, x_um, settings, observers, cancel,
        )?)),
    }
}

/// Every class on one record, in [`HysteresisClass::ALL`]'s order.
pub fn compare(
    u_v: &[f64],
    x_um: &[f64],
    settings: &FitSettings,
) -> Result<Vec<ClassFit>, IdentifyError> {
    Ok(compare_until(u_v, x_um, settings, &|| false)?.unwrap_or_default())
}

/// [`compare`], asking `cancelled` before each class: `None` once it says so.
pub fn compare_until(
    u_v: &[f64],
    x_um: &[f64],
    settings: &FitSettings,
    cancelled: &dyn Fn() -> bool,
) -> Result<Option<Vec<ClassFit>>, IdentifyError> {
    let mut fits = Vec::with_capacity(HysteresisClass::ALL.len());
    for class in HysteresisClass::ALL {
        if cancelled() {
            return Ok(None);
        }
        fits.push(fit_class(u_v, x_um, class, settings, &mut [], None)?);
    }
    Ok(Some(fits))
}
