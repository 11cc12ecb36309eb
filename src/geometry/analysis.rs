//! The analysis of a mechanism: closed form beside the FE model (statics at 150 N, the
//! three lowest modes and their kinds, stresses), the Table 1 targets, and the scaling of
//! the simulated stage to a new geometry.

use super::*;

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

pub(super) fn pair_forces(bridge: &mesh::BridgeNodes, force_n: f64) -> [(usize, [f64; 3]); 2] {
    let d = bridge.pzt_dir;
    [
        (bridge.seats[0], [force_n * d[0], force_n * d[1], 0.0]),
        (bridge.seats[1], [-force_n * d[0], -force_n * d[1], 0.0]),
    ]
}

pub(super) fn along(u: &[f64], node: usize, dir: [f64; 2]) -> f64 {
    u[3 * node] * dir[0] + u[3 * node + 1] * dir[1]
}

pub(super) fn elongation(u: &[f64], bridge: &mesh::BridgeNodes) -> f64 {
    along(u, bridge.seats[0], bridge.pzt_dir) - along(u, bridge.seats[1], bridge.pzt_dir)
}

pub(super) fn max_stress(frame: &frame::Frame, u: &[f64]) -> Result<(f64, Part), FrameError> {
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
pub(super) fn classify(mesh: &StageMesh, mode: &Mode, gyration_mm: f64) -> ModeKind {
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
pub(super) fn footprint(mesh: &StageMesh, g: &Geometry) -> f64 {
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

pub(super) fn target(name: &'static str, value: f64, limit: f64, at_least: bool) -> Target {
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
pub(super) fn targets(
    g: &Geometry,
    cf: &ClosedForm,
    fem: &FemResults,
    footprint_mm: f64,
) -> Vec<Target> {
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
