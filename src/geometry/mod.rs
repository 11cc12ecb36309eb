//! The flexure mechanism: parameters, the closed-form model, the planar FE check, the
//! design targets and the link to the simulated stage (SPEC §1–2).
//!
//! [`analyse`] runs everything for one [`Geometry`]: the closed form of
//! [`closed_form`], and on the frame built by [`mesh`] one static load case at the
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

/// One editable parameter: its name, symbol, unit, valid range and accessors.
#[derive(Clone, Copy)]
pub struct ParamSpec {
    /// Field name (the `--set` name and the session key).
    pub name: &'static str,
    /// The paper's symbol, also accepted by `--set`.
    pub symbol: &'static str,
    /// Unit for display.
    pub unit: &'static str,
    /// Smallest valid value.
    pub min: f64,
    /// Largest valid value.
    pub max: f64,
    /// What it is.
    pub help: &'static str,
    /// Reads the value.
    pub get: fn(&Geometry) -> f64,
    /// Writes the value.
    pub set: fn(&mut Geometry, f64),
}

impl std::fmt::Debug for ParamSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} ({}) [{}, {}] {}",
            self.name, self.symbol, self.min, self.max, self.unit
        )
    }
}

macro_rules! params {
    ($( $field:ident, $symbol:literal, $unit:literal, $min:literal, $max:literal, $help:literal; )*) => {
        /// Every editable parameter, in display order.
        pub const PARAMS: &[ParamSpec] = &[
            $( ParamSpec {
                name: stringify!($field),
                symbol: $symbol,
                unit: $unit,
                min: $min,
                max: $max,
                help: $help,
                get: |g| g.$field,
                set: |g, v| g.$field = v,
            }, )*
        ];
    };
}

params! {
    hinge_t_mm, "t", "mm", 0.5, 2.0, "leaf hinge thickness";
    hinge_l_mm, "l", "mm", 2.0, 8.0, "leaf hinge length";
    width_h_mm, "h", "mm", 3.0, 15.0, "out-of-plane width";
    hinge_offset_td_mm, "t_d", "mm", 0.3, 3.0, "offset between a limb's hinges";
    block_l2_mm, "l2", "mm", 2.0, 15.0, "limb block length";
    block_b2_mm, "b2", "mm", 2.0, 12.0, "limb block depth";
    input_block_b0_mm, "b0", "mm", 6.0, 25.0, "input block depth";
    input_block_l1_mm, "l1", "mm", 2.0, 15.0, "input block length";
    output_block_b1_mm, "b1", "mm", 1.0, 8.0, "output block depth";
    output_block_l3_mm, "l3", "mm", 1.0, 10.0, "output block length";
    guide_la_mm, "l_a", "mm", 5.0, 50.0, "guide segment a";
    guide_lb_mm, "l_b", "mm", 5.0, 50.0, "guide segment b";
    guide_lc_mm, "l_c", "mm", 1.0, 15.0, "guide segment c";
    push_rod_ld_mm, "l_d", "mm", 5.0, 40.0, "push-rod length";
    carrier_size_mm, "s", "mm", 20.0, 70.0, "carrier side";
    carrier_mass_g, "m_c", "g", 10.0, 1000.0, "moving mass on the carrier";
    carrier_gyration_mm, "r_g", "mm", 3.0, 40.0, "carrier radius of gyration";
    frame_wall_mm, "w", "mm", 2.0, 30.0, "frame wall";
    modulus_gpa, "E", "GPa", 40.0, 220.0, "Young's modulus";
    density_g_per_cm3, "rho", "g/cm³", 1.0, 9.0, "density";
    yield_mpa, "sigma_y", "MPa", 50.0, 2000.0, "yield strength";
    pzt_stiffness_n_per_um, "K_pzt", "N/µm", 5.0, 500.0, "PZT stiffness";
    pzt_stroke_um, "u_max", "µm", 1.0, 100.0, "PZT free stroke";
    pzt_length_mm, "L_pzt", "mm", 5.0, 40.0, "PZT length";
    pzt_width_mm, "w_pzt", "mm", 2.0, 10.0, "PZT width";
    pzt_mass_g, "m_pzt", "g", 0.1, 50.0, "PZT mass";
}

/// A bad `--set` or parameter value.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ParamError {
    /// No parameter has this name or symbol.
    #[error("unknown geometry parameter `{name}`; valid names: {valid}")]
    Unknown {
        /// What was given.
        name: String,
        /// Every valid name with its symbol.
        valid: String,
    },
    /// Outside the valid range.
    #[error(
        "geometry parameter `{name}` = {value} is out of range: expected {min} to {max} {unit}"
    )]
    OutOfRange {
        /// The parameter.
        name: &'static str,
        /// What was given.
        value: f64,
        /// Smallest valid value.
        min: f64,
        /// Largest valid value.
        max: f64,
        /// Its unit.
        unit: &'static str,
    },
    /// Not `NAME=VALUE` with a number.
    #[error("`{text}` is not NAME=VALUE with a number")]
    Syntax {
        /// What was given.
        text: String,
    },
}

/// Finds a parameter by field name or paper symbol (case-insensitive).
pub fn param(name: &str) -> Result<&'static ParamSpec, ParamError> {
    PARAMS
        .iter()
        .find(|p| p.name.eq_ignore_ascii_case(name) || p.symbol.eq_ignore_ascii_case(name))
        .ok_or_else(|| ParamError::Unknown {
            name: name.to_owned(),
            valid: PARAMS
                .iter()
                .map(|p| format!("{} ({})", p.name, p.symbol))
                .collect::<Vec<_>>()
                .join(", "),
        })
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

/// Masses of the moving parts, t.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Masses {
    /// Carrier, lens and holder.
    pub carrier: f64,
    /// One push rod.
    pub push_rod: f64,
    /// One output block.
    pub output_block: f64,
    /// One limb's connecting block.
    pub limb_block: f64,
    /// One input block.
    pub input_block: f64,
    /// One PZT.
    pub pzt: f64,
    /// Guide segment a.
    pub guide_a: f64,
    /// Guide segment b.
    pub guide_b: f64,
    /// Guide segment c.
    pub guide_c: f64,
}

/// What a mode mostly does, judged from the carrier's motion in its shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ModeKind {
    /// Carrier translation along X.
    X,
    /// Carrier translation along Y.
    Y,
    /// Carrier rotation about Z.
    Rotation,
    /// The carrier hardly moves: a local mode of a guide, rod or bridge.
    Local,
}

/// The FE model's results.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FemResults {
    /// Amplification at 150 N input, `[X, Y]`: carrier motion over PZT elongation.
    pub amp: [f64; 2],
    /// Input stiffness at 150 N (force over PZT elongation), `[X, Y]`, N/µm.
    pub k_in_n_per_um: [f64; 2],
    /// Carrier motion at 150 N input on both axes, `[X, Y]`, µm.
    pub output_150n_um: [f64; 2],
    /// Largest fibre (= von Mises) stress at 150 N on both axes, MPa.
    pub max_stress_mpa: f64,
    /// Where that stress is.
    pub max_stress_part: Part,
    /// Carrier travel with the PZT at full stroke (PZT as a spring), X driven, µm.
    pub travel_x_um: f64,
    /// Carrier travel with Y driven, µm.
    pub travel_y_um: f64,
    /// Largest stress at full stroke on both axes, MPa.
    pub max_stress_full_stroke_mpa: f64,
    /// Y motion over X motion with X driven, %.
    pub coupling_x_to_y_pct: f64,
    /// X motion over Y motion with Y driven, %.
    pub coupling_y_to_x_pct: f64,
    /// The lowest three modes, Hz.
    pub modes_hz: Vec<f64>,
    /// What each mode does.
    pub mode_kinds: Vec<ModeKind>,
    /// Nodes, elements and free degrees of freedom of the model.
    pub nodes: usize,
    /// Elements.
    pub elements: usize,
    /// Free degrees of freedom.
    pub dofs: usize,
}

/// One Table 1 design target.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Target {
    /// Which quantity.
    pub name: &'static str,
    /// Its value.
    pub value: f64,
    /// The limit.
    pub limit: f64,
    /// `"min"` if the value must reach the limit, `"max"` if it must stay under it.
    pub kind: &'static str,
    /// Whether it is met.
    pub pass: bool,
    /// Distance to the limit as a percentage of the limit; negative when failed.
    pub margin_pct: f64,
}

/// Everything the geometry editor and `geometry` CLI show.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GeometryReport {
    /// Closed-form amplification `c21/(2 c11)` (unloaded, both axes).
    pub amp: f64,
    /// Closed-form input stiffness `1/(2 c11)`, N/µm.
    pub k_in_n_per_um: f64,
    /// Closed-form output stiffness, N/µm.
    pub k_out_n_per_um: f64,
    /// Closed-form travel X (Eq. 8), µm.
    pub travel_x_um: f64,
    /// Closed-form travel Y, µm.
    pub travel_y_um: f64,
    /// Closed-form first frequency (Eq. 10), Hz.
    pub f1_hz: f64,
    /// Every closed-form quantity.
    pub closed_form: ClosedForm,
    /// The FE model's results.
    pub fem: FemResults,
    /// Table 1 targets.
    pub targets: Vec<Target>,
    /// Footprint of the layout including the frame wall (larger side), mm.
    pub footprint_mm: f64,
    /// The parameters analysed.
    pub geometry: Geometry,
}

/// The full analysis: the report and what the editor draws.
#[derive(Debug, Clone)]
pub struct Analysis {
    /// The numbers.
    pub report: GeometryReport,
    /// The mesh of the 150 N load case (no PZT springs).
    pub static_mesh: StageMesh,
    /// Its displacement at 150 N on both axes (3 values per node, mm).
    pub static_displacement: Vec<f64>,
    /// The mesh with the PZT springs (travel and modes).
    pub modal_mesh: StageMesh,
    /// The lowest three modes on `modal_mesh`.
    pub modes: Vec<Mode>,
}

fn pair_forces(bridge: &mesh::BridgeNodes, force_n: f64) -> [(usize, [f64; 3]); 2] {
    let d = bridge.pzt_dir;
    [
        (bridge.seats[0], [force_n * d[0], force_n * d[1], 0.0]),
        (bridge.seats[1], [-force_n * d[0], -force_n * d[1], 0.0]),
    ]
}

fn along(u: &[f64], node: usize, dir: [f64; 2]) -> f64 {
    u[3 * node] * dir[0] + u[3 * node + 1] * dir[1]
}

fn elongation(u: &[f64], bridge: &mesh::BridgeNodes) -> f64 {
    along(u, bridge.seats[0], bridge.pzt_dir) - along(u, bridge.seats[1], bridge.pzt_dir)
}

fn max_stress(frame: &frame::Frame, u: &[f64]) -> Result<(f64, Part), FrameError> {
    let forces = frame.element_forces(u)?;
    Ok(forces
        .iter()
        .zip(&frame.elements)
        .map(|(f, e)| (f.max_stress_mpa, Part::from_label(e.part)))
        .fold((0.0, Part::Carrier), |best, next| {
            if next.0 > best.0 { next } else { best }
        }))
}

/// Classifies a mode by where the carrier's kinetic energy goes: translation along X or Y
/// (`m u²`) or rotation (`J θ² = m (r_g θ)²`).
fn classify(mesh: &StageMesh, mode: &Mode, gyration_mm: f64) -> ModeKind {
    let c = mesh.carrier;
    let (ux, uy, rot) = (
        mode.shape[3 * c].abs(),
        mode.shape[3 * c + 1].abs(),
        mode.shape[3 * c + 2].abs() * gyration_mm,
    );
    // Shapes are scaled so the largest node translation is 1.
    if ux.max(uy).max(rot) < 0.2 {
        ModeKind::Local
    } else if rot >= ux && rot >= uy {
        ModeKind::Rotation
    } else if ux >= uy {
        ModeKind::X
    } else {
        ModeKind::Y
    }
}

/// Runs the closed form and the FE model, and checks the targets.
pub fn analyse(g: &Geometry) -> Result<Analysis, FrameError> {
    let cf = closed_form(g);

    // 150 N on both axes, PZT force-driven.
    let static_mesh = mesh::build(g, false);
    let solver = static_mesh.frame.solver()?;
    let mut loads = Vec::with_capacity(4);
    loads.extend(pair_forces(&static_mesh.x, REFERENCE_FORCE_N));
    loads.extend(pair_forces(&static_mesh.y, REFERENCE_FORCE_N));
    let u = solver.solve(&loads);
    let c = static_mesh.carrier;
    let out = [
        along(&u, c, static_mesh.x.out_dir),
        along(&u, c, static_mesh.y.out_dir),
    ];
    let e = [
        elongation(&u, &static_mesh.x),
        elongation(&u, &static_mesh.y),
    ];
    let (stress, stress_part) = max_stress(&static_mesh.frame, &u)?;

    // PZT at full stroke: free elongation u_max → a force pair K_pzt u_max with the stack
    // as a spring; X and Y driven in turn, then together for the stress.
    let modal_mesh = mesh::build(g, true);
    let modal = modal_mesh.frame.solver()?;
    let block_force = g.pzt_stiffness_n_per_um * g.pzt_stroke_um;
    let ux_drive = modal.solve(&pair_forces(&modal_mesh.x, block_force));
    let uy_drive = modal.solve(&pair_forces(&modal_mesh.y, block_force));
    let cm = modal_mesh.carrier;
    let travel_x = along(&ux_drive, cm, modal_mesh.x.out_dir) * 1000.0;
    let travel_y = along(&uy_drive, cm, modal_mesh.y.out_dir) * 1000.0;
    let coupling_xy =
        along(&ux_drive, cm, modal_mesh.y.out_dir).abs() * 1000.0 / travel_x.abs() * 100.0;
    let coupling_yx =
        along(&uy_drive, cm, modal_mesh.x.out_dir).abs() * 1000.0 / travel_y.abs() * 100.0;
    let both: Vec<f64> = ux_drive.iter().zip(&uy_drive).map(|(a, b)| a + b).collect();
    let (stress_full, _) = max_stress(&modal_mesh.frame, &both)?;
    let modes = modal.modes(3)?;
    let mode_kinds = modes
        .iter()
        .map(|m| classify(&modal_mesh, m, g.carrier_gyration_mm))
        .collect();

    let fem = FemResults {
        amp: [out[0] / e[0], out[1] / e[1]],
        k_in_n_per_um: [
            REFERENCE_FORCE_N / e[0] / 1000.0,
            REFERENCE_FORCE_N / e[1] / 1000.0,
        ],
        output_150n_um: [out[0] * 1000.0, out[1] * 1000.0],
        max_stress_mpa: stress,
        max_stress_part: stress_part,
        travel_x_um: travel_x,
        travel_y_um: travel_y,
        max_stress_full_stroke_mpa: stress_full,
        coupling_x_to_y_pct: coupling_xy,
        coupling_y_to_x_pct: coupling_yx,
        modes_hz: modes.iter().map(|m| m.freq_hz).collect(),
        mode_kinds,
        nodes: modal_mesh.frame.nodes.len(),
        elements: modal_mesh.frame.elements.len(),
        dofs: modal.free_dofs(),
    };
    let footprint_mm = footprint(&modal_mesh, g);
    let targets = targets(g, &cf, &fem, footprint_mm);
    Ok(Analysis {
        report: GeometryReport {
            amp: cf.amp,
            k_in_n_per_um: cf.k_in_n_per_um,
            k_out_n_per_um: cf.k_out_n_per_um,
            travel_x_um: cf.travel_x_um,
            travel_y_um: cf.travel_y_um,
            f1_hz: cf.f1_hz,
            closed_form: cf,
            fem,
            targets,
            footprint_mm,
            geometry: *g,
        },
        static_mesh,
        static_displacement: u,
        modal_mesh,
        modes,
    })
}

/// The larger side of the layout's bounding box (nodes, plus half the input blocks'
/// depth) with the frame wall on both sides, mm.
fn footprint(mesh: &StageMesh, g: &Geometry) -> f64 {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in &mesh.frame.nodes {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    span + g.input_block_b0_mm / 2.0 + 2.0 * g.frame_wall_mm
}

fn target(name: &'static str, value: f64, limit: f64, at_least: bool) -> Target {
    let (pass, margin) = if at_least {
        (value >= limit, (value - limit) / limit * 100.0)
    } else {
        (value <= limit, (limit - value) / limit * 100.0)
    };
    Target {
        name,
        value,
        limit,
        kind: if at_least { "min" } else { "max" },
        pass,
        margin_pct: margin,
    }
}

/// SPEC Table 1 targets: footprint, travel (closed form, Eq. 8), first frequency (FE,
/// which includes the rotation mode), coupling (FE), plus the FE stress at full stroke
/// against the yield strength.
fn targets(g: &Geometry, cf: &ClosedForm, fem: &FemResults, footprint_mm: f64) -> Vec<Target> {
    let f1 = fem.modes_hz.first().copied().unwrap_or(0.0);
    vec![
        target("footprint_mm", footprint_mm, 130.0, false),
        target("travel_x_um", cf.travel_x_um, 50.0, true),
        target("travel_y_um", cf.travel_y_um, 50.0, true),
        target("f1_hz", f1, 300.0, true),
        target(
            "coupling_pct",
            fem.coupling_x_to_y_pct.max(fem.coupling_y_to_x_pct),
            2.5,
            false,
        ),
        target(
            "stress_full_stroke_mpa",
            fem.max_stress_full_stroke_mpa,
            g.yield_mpa,
            false,
        ),
    ]
}

/// Carries a geometry change into the simulated stage: each axis' PZT stroke scales with
/// the closed-form travel, its own mode and the rotation mode with the FE modes, all
/// relative to `reference` (the geometry the stage was calibrated on). The simulated
/// stage holds *measured* values (53.76 µm, 422 Hz), which differ from the models' (54.1
/// µm, 459 Hz) as the paper's measurements differ from its theory; scaling keeps that
/// calibration while the geometry moves.
pub fn apply_to_stage(
    stage: &mut SimStageConfig,
    now: &GeometryReport,
    reference: &GeometryReport,
) {
    let ratio = |a: f64, b: f64| {
        if b.abs() > 0.0 && a.is_finite() {
            a / b
        } else {
            1.0
        }
    };
    stage.x.pzt.stroke_um *= ratio(now.travel_x_um, reference.travel_x_um);
    stage.y.pzt.stroke_um *= ratio(now.travel_y_um, reference.travel_y_um);
    let mode_of = |r: &GeometryReport, kind: ModeKind| {
        r.fem
            .mode_kinds
            .iter()
            .position(|k| *k == kind)
            .map(|i| r.fem.modes_hz[i])
    };
    for (kind, freq) in [
        (ModeKind::X, &mut stage.x.mode.freq_hz),
        (ModeKind::Y, &mut stage.y.mode.freq_hz),
        (ModeKind::Rotation, &mut stage.rotation_mode.freq_hz),
    ] {
        if let (Some(a), Some(b)) = (mode_of(now, kind), mode_of(reference, kind)) {
            *freq *= ratio(a, b);
        }
    }
}
