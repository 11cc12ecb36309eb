//! The flexure mechanism: parameters, the closed-form model, the planar FE check, the
//! design targets and the link to the simulated stage (SPEC §1–2).
//!
//! [`analyse`] runs everything for one [`Geometry`]: the closed form of
//! [`closed_form`](mod@closed_form), and on the frame built by [`mesh`] one static load case at the
//! paper's 150 N input on both axes (amplification, input stiffness, output, stress) plus
//! the PZT-driven case (travel and cross-axis coupling, X and Y driven in turn) and the
//! lowest modes. It is cheap enough (about a millisecond) to run on every drag of a value.

pub mod closed_form;
pub mod frame;
pub mod mesh;

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use closed_form::{ClosedForm, REFERENCE_FORCE_N, closed_form};
pub use frame::{FrameError, Mode};
pub use mesh::{Part, StageMesh};

use crate::stage::SimStageConfig;
use crate::validate::{FieldError, Validate, check_range};
mod analysis;
pub use analysis::{
    Analysis, FemResults, GeometryReport, Masses, ModeKind, Target, analyse, apply_to_stage,
};
mod params;
pub use params::{PARAMS, ParamError, ParamSpec, param};

/// The mechanism's parameters (SPEC Tables 2–4 and the roles given in [`mesh`]). Lengths
/// in mm; the in-plane thickness of guides and push rods equals the hinge thickness `t`
/// (SPEC §2.4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Geometry {
    /// Leaf hinge thickness `t`.
    pub hinge_t_mm: f64,
    /// Leaf hinge length `l`.
    pub hinge_l_mm: f64,
    /// Out-of-plane width `h` of every flexure (SPEC §1: ≈ 6.25).
    pub width_h_mm: f64,
    /// Depth `b2` of the block between a limb's hinges.
    pub block_b2_mm: f64,
    /// Offset `t_d` between the two hinges of a limb.
    pub hinge_offset_td_mm: f64,
    /// Length `l2` of the block between a limb's hinges.
    pub block_l2_mm: f64,
    /// Input block depth across the PZT axis, `b0`.
    pub input_block_b0_mm: f64,
    /// Input block length along the PZT axis, `l1`.
    pub input_block_l1_mm: f64,
    /// Output block depth towards the carrier, `b1`.
    pub output_block_b1_mm: f64,
    /// Output block length along the PZT axis, `l3`.
    pub output_block_l3_mm: f64,
    /// Guide segment `a` (to the frame).
    pub guide_la_mm: f64,
    /// Guide segment `b` (the long cross piece).
    pub guide_lb_mm: f64,
    /// Guide segment `c` (at the carrier).
    pub guide_lc_mm: f64,
    /// Push-rod length `l_d`.
    pub push_rod_ld_mm: f64,
    /// Side of the square lens carrier.
    pub carrier_size_mm: f64,
    /// Moving mass on the carrier (carrier, lens, holder), g. Calibrated: see
    /// [`Geometry::default`].
    pub carrier_mass_g: f64,
    /// Radius of gyration of that mass about the stage centre, mm.
    pub carrier_gyration_mm: f64,
    /// Frame wall around the mechanism, for the footprint.
    pub frame_wall_mm: f64,
    /// Young's modulus (Table 2), GPa.
    pub modulus_gpa: f64,
    /// Density (Table 2), g/cm³.
    pub density_g_per_cm3: f64,
    /// Yield strength (Table 2), MPa.
    pub yield_mpa: f64,
    /// PZT stiffness `K_pzt` (Table 3), N/µm.
    pub pzt_stiffness_n_per_um: f64,
    /// PZT free stroke `u_max` at 150 V (Table 3), µm.
    pub pzt_stroke_um: f64,
    /// PZT length (Table 3).
    pub pzt_length_mm: f64,
    /// PZT width (Table 3).
    pub pzt_width_mm: f64,
    /// PZT mass, g (5.1 × 5.1 × 18 mm of PZT at 7.8 g/cm³).
    pub pzt_mass_g: f64,
}

impl Default for Geometry {
    /// SPEC Tables 2–4 as read in SPEC §1, h = 6.25 mm, and two calibrated values (the
    /// paper gives no masses): 163 g on the carrier puts the FE model's lower translation
    /// mode at the paper's 458.78 Hz, and a 12 mm radius of gyration its rotation mode at
    /// 386.45 Hz (FE: 385.2, 458.4, 482.9 Hz).
    fn default() -> Self {
        Self {
            hinge_t_mm: 1.0,
            hinge_l_mm: 3.0,
            width_h_mm: 6.25,
            block_b2_mm: 6.0,
            hinge_offset_td_mm: 0.9,
            block_l2_mm: 6.0,
            input_block_b0_mm: 13.0,
            input_block_l1_mm: 6.0,
            output_block_b1_mm: 2.05,
            output_block_l3_mm: 2.5,
            guide_la_mm: 27.0,
            guide_lb_mm: 30.0,
            guide_lc_mm: 3.3,
            push_rod_ld_mm: 17.0,
            carrier_size_mm: 40.0,
            carrier_mass_g: 163.0,
            carrier_gyration_mm: 12.0,
            frame_wall_mm: 10.0,
            modulus_gpa: 71.0,
            density_g_per_cm3: 2.81,
            yield_mpa: 503.0,
            pzt_stiffness_n_per_um: 60.0,
            pzt_stroke_um: 20.0,
            pzt_length_mm: 18.0,
            pzt_width_mm: 5.1,
            pzt_mass_g: 3.65,
        }
    }
}

impl Geometry {
    /// Sets a parameter by name or symbol after checking its range.
    pub fn set(&mut self, name: &str, value: f64) -> Result<(), ParamError> {
        let spec = param(name)?;
        if !(value.is_finite() && value >= spec.min && value <= spec.max) {
            return Err(ParamError::OutOfRange {
                name: spec.name,
                value,
                min: spec.min,
                max: spec.max,
                unit: spec.unit,
            });
        }
        (spec.set)(self, value);
        Ok(())
    }

    /// Applies `NAME=VALUE`.
    pub fn set_assignment(&mut self, text: &str) -> Result<(), ParamError> {
        let (name, value) = text.split_once('=').ok_or_else(|| ParamError::Syntax {
            text: text.to_owned(),
        })?;
        let value: f64 = value.trim().parse().map_err(|_| ParamError::Syntax {
            text: text.to_owned(),
        })?;
        self.set(name.trim(), value)
    }

    /// Young's modulus in N/mm².
    pub fn modulus_mpa(&self) -> f64 {
        self.modulus_gpa * 1000.0
    }

    /// Density in t/mm³ (the FE model's mass unit).
    pub fn density_t_per_mm3(&self) -> f64 {
        self.density_g_per_cm3 * 1e-9
    }

    /// Carrier rotary inertia about the centre, t·mm².
    pub fn carrier_inertia_t_mm2(&self) -> f64 {
        self.carrier_mass_g * 1e-6 * self.carrier_gyration_mm.powi(2)
    }

    /// Masses of the moving parts, t.
    pub fn masses_t(&self) -> Masses {
        let rho = self.density_t_per_mm3();
        let h = self.width_h_mm;
        let thin = rho * h * self.hinge_t_mm;
        Masses {
            carrier: self.carrier_mass_g * 1e-6,
            push_rod: thin * self.push_rod_ld_mm,
            output_block: rho * h * self.output_block_l3_mm * self.output_block_b1_mm,
            limb_block: rho * h * self.block_l2_mm * self.block_b2_mm,
            input_block: rho * h * self.input_block_l1_mm * self.input_block_b0_mm,
            pzt: self.pzt_mass_g * 1e-6,
            guide_a: thin * self.guide_la_mm,
            guide_b: thin * self.guide_lb_mm,
            guide_c: thin * self.guide_lc_mm,
        }
    }
}

impl Validate for Geometry {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        for p in PARAMS {
            check_range(errors, path, p.name, (p.get)(self), p.min, p.max, p.unit);
        }
    }
}
