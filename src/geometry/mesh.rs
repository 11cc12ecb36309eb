//! Builds the planar frame model of the whole stage from the geometry parameters.
//!
//! ## Layout (mm, stage centre at the origin)
//!
//! * **Carrier**: a square of side `carrier_size_mm`, modelled as a rigid star (massless,
//!   1000× stiffened beams) from its centre node to its four corners and to the two
//!   push-rod attachment points; its mass and rotary inertia sit on the centre node.
//! * **Guides**: four L-shaped beams (SPEC §2.3), one at each carrier corner, mirror
//!   images of each other so all four have the same `C_gx` and `C_gy`: segment `c`
//!   (`l_c`) leaves the corner along ±y, segment `b` (`l_b`) runs outward along ±x,
//!   segment `a` (`l_a`) runs outward along ±y to the fixed frame. Thickness `t`.
//! * **Push rods**: a beam of length `l_d`, thickness `t`, from each bridge's output block
//!   to the middle of the carrier's left (X) and bottom (Y) edge.
//! * **Bridges** (one per axis; Y is X turned by 90°): in the bridge's own frame `a` runs
//!   along the PZT and `o` towards the carrier. Following SPEC §2.4, the planar model is
//!   the limb pair that carries the PZT force in series — upper limb, output block, lower
//!   limb — with the PZT axis (`o = 0`) as the bridge's symmetry line: the PZT seats slide
//!   along it without rotating (the boundary condition of the paper's quarter model; the
//!   mirrored half of the bridge supplies it in the hardware), and the PZT's middle is
//!   anchored. Each limb: output hinge on the line `o = o_out` from the output block
//!   (`a = ±l3/2`), the connecting block (length `l2`, depth `b2`) rising by `t_d`, and the
//!   input hinge on `o = o_out + t_d`, which meets the input block. Extending the PZT pulls
//!   the limbs straighter, so the output block moves towards the carrier.
//!
//! Roles given to the Table 4 values that the closed form does not use (their places in
//! the paper's Figure 2 are lost): `b0` is the input block's depth across the PZT axis and
//! `l1` its length along it (its section and its mass), `l3` is the output block's length
//! along the PZT axis (the spacing of the two output hinges), `b1` its depth towards the
//! carrier. The PZT (18 mm, Table 3) sits between the two seats; the output hinge line
//! clears the PZT's 5.1 mm width by 1 mm.
//!
//! Thin hinges are split into four elements, guides into six per long segment, push rods
//! into four; the sparse factor stays small because each chain is numbered in turn and
//! the carrier hub comes last.

use super::Geometry;
use super::frame::{Frame, Section};

/// Which part of the mechanism an element belongs to (stored in `Element::part`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Part {
    /// A leaf hinge of a bridge limb.
    Hinge = 0,
    /// The block between a limb's two hinges.
    LimbBlock = 1,
    /// The input block (PZT seat).
    InputBlock = 2,
    /// The output block.
    OutputBlock = 3,
    /// A push rod.
    PushRod = 4,
    /// An L-shaped guide beam.
    Guide = 5,
    /// The lens carrier.
    Carrier = 6,
    /// A piezo stack.
    Pzt = 7,
}

impl Part {
    /// The part for a stored label.
    pub fn from_label(label: u16) -> Self {
        match label {
            0 => Self::Hinge,
            1 => Self::LimbBlock,
            2 => Self::InputBlock,
            3 => Self::OutputBlock,
            4 => Self::PushRod,
            5 => Self::Guide,
            6 => Self::Carrier,
            _ => Self::Pzt,
        }
    }
}

/// The nodes of one bridge that loads and results refer to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BridgeNodes {
    /// The two PZT seats (upper `a > 0`, lower).
    pub seats: [usize; 2],
    /// Global unit vector of the bridge's `a` axis (along the PZT).
    pub pzt_dir: [f64; 2],
    /// Global unit vector from the bridge towards the carrier (output direction).
    pub out_dir: [f64; 2],
}

/// The stage as a frame, with the nodes that matter.
#[derive(Debug, Clone, PartialEq)]
pub struct StageMesh {
    /// The frame.
    pub frame: Frame,
    /// The carrier's centre node.
    pub carrier: usize,
    /// X-axis bridge.
    pub x: BridgeNodes,
    /// Y-axis bridge.
    pub y: BridgeNodes,
}

/// How much stiffer than aluminium of their own depth the input, output and carrier
/// blocks are made: they are solid blocks whose short, deep shapes a slender-beam element
/// would describe badly, so they are treated as rigid and their mass is lumped.
const BLOCK_STIFFENING: f64 = 1000.0;

/// How far the output hinge line sits from the PZT axis: half the PZT's width, the output
/// block's half depth and 1 mm clearance.
fn output_line_mm(g: &Geometry) -> f64 {
    g.pzt_width_mm / 2.0 + g.output_block_b1_mm / 2.0 + 1.0
}

/// Builds the stage mesh. With `with_pzt` the stacks are axial springs of `K_pzt` between
/// the seats and the anchored mid-point (for travel and modes); without, the seats' mean
/// position is tied and their separation is free, so that forces can be applied to them
/// (the paper's 150 N load case).
pub fn build(g: &Geometry, with_pzt: bool) -> StageMesh {
    let e = g.modulus_mpa();
    let rho = g.density_t_per_mm3();
    let h = g.width_h_mm;
    let m = g.masses_t();
    let thin = Section::rectangle(g.hinge_t_mm, h, e, rho);
    let rigid = Section::rectangle(10.0, h, e, rho).stiffened(BLOCK_STIFFENING);
    let mut frame = Frame::default();
    let half = g.carrier_size_mm / 2.0;

    // Guides, ground end first so the corner node closes each chain.
    let mut corners = Vec::with_capacity(4);
    for (sx, sy) in [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)] {
        let ground = frame.add_node(
            sx * (half + g.guide_lb_mm),
            sy * (half + g.guide_lc_mm + g.guide_la_mm),
        );
        frame.fix(ground, &[0, 1, 2]);
        let ab = frame.add_beam_to(
            ground,
            [sx * (half + g.guide_lb_mm), sy * (half + g.guide_lc_mm)],
            6,
            thin,
            Part::Guide as u16,
        );
        let bc = frame.add_beam_to(
            ab,
            [sx * half, sy * (half + g.guide_lc_mm)],
            6,
            thin,
            Part::Guide as u16,
        );
        corners.push(frame.add_beam_to(bc, [sx * half, sy * half], 2, thin, Part::Guide as u16));
    }

    // Bridges: X on the left (o = +x, a = +y), Y below (o = +y, a = −x).
    let o_out = output_line_mm(g);
    let rod_root_o = o_out + g.output_block_b1_mm / 2.0;
    let origin_o = -(half + g.push_rod_ld_mm + rod_root_o);
    let mut attach = Vec::with_capacity(2);
    let mut bridges = Vec::with_capacity(2);
    for (out_dir, pzt_dir) in [([1.0, 0.0], [0.0, 1.0]), ([0.0, 1.0], [-1.0, 0.0])] {
        let at = |a: f64, o: f64| -> [f64; 2] {
            [
                (origin_o + o) * out_dir[0] + a * pzt_dir[0],
                (origin_o + o) * out_dir[1] + a * pzt_dir[1],
            ]
        };
        let fixed_dofs: [usize; 2] = if out_dir[0] != 0.0 { [0, 2] } else { [1, 2] };
        let l = g.hinge_l_mm;
        let a_in = g.output_block_l3_mm / 2.0 + 2.0 * l + g.block_l2_mm;
        let mut seats = [0; 2];
        let mut hinge_ends = [0; 2];
        for (k, side) in [1.0, -1.0].into_iter().enumerate() {
            let p = at(side * g.pzt_length_mm / 2.0, 0.0);
            let seat = frame.add_node(p[0], p[1]);
            frame.fix(seat, &fixed_dofs);
            frame.point_masses.push((seat, m.input_block, 0.0));
            let input_block =
                Section::rectangle(g.input_block_b0_mm, h, e, 0.0).stiffened(BLOCK_STIFFENING);
            let root = frame.add_beam_to(
                seat,
                at(side * a_in, o_out + g.hinge_offset_td_mm),
                1,
                input_block,
                Part::InputBlock as u16,
            );
            let hinge_in = frame.add_beam_to(
                root,
                at(side * (a_in - l), o_out + g.hinge_offset_td_mm),
                4,
                thin,
                Part::Hinge as u16,
            );
            let block = Section::rectangle(g.block_b2_mm, h, e, rho);
            let block_end = frame.add_beam_to(
                hinge_in,
                at(side * (a_in - l - g.block_l2_mm), o_out),
                2,
                block,
                Part::LimbBlock as u16,
            );
            hinge_ends[k] = frame.add_beam_to(
                block_end,
                at(side * g.output_block_l3_mm / 2.0, o_out),
                4,
                thin,
                Part::Hinge as u16,
            );
            seats[k] = seat;
        }
        if with_pzt {
            let mid = at(0.0, 0.0);
            let mid = frame.add_node(mid[0], mid[1]);
            frame.fix(mid, &[0, 1, 2]);
            // Two half-stacks in series make one stack of K_pzt.
            let k = 2.0 * g.pzt_stiffness_n_per_um * 1000.0;
            frame.add_bar(seats[0], mid, k, m.pzt / 2.0, Part::Pzt as u16);
            frame.add_bar(mid, seats[1], k, m.pzt / 2.0, Part::Pzt as u16);
        } else {
            // Force-driven: the stack's elongation is free, but the mirrored half of the
            // bridge (and the base it is bolted to) keeps the pair centred on the PZT's
            // middle, as the anchored mid-point does with the stack in place.
            frame.add_centring(
                seats[0],
                seats[1],
                1e3 * g.pzt_stiffness_n_per_um * 1000.0,
                Part::Pzt as u16,
            );
        }
        let centre = at(0.0, o_out);
        let output = frame.add_node(centre[0], centre[1]);
        frame.point_masses.push((output, m.output_block, 0.0));
        let along = Section::rectangle(g.output_block_b1_mm, h, e, 0.0).stiffened(BLOCK_STIFFENING);
        for end in hinge_ends {
            frame.connect_beam(end, output, 1, along, Part::OutputBlock as u16);
        }
        let across =
            Section::rectangle(g.output_block_l3_mm, h, e, 0.0).stiffened(BLOCK_STIFFENING);
        let rod_root = frame.add_beam_to(
            output,
            at(0.0, rod_root_o),
            1,
            across,
            Part::OutputBlock as u16,
        );
        attach.push(frame.add_beam_to(
            rod_root,
            at(0.0, rod_root_o + g.push_rod_ld_mm),
            4,
            thin,
            Part::PushRod as u16,
        ));
        bridges.push(BridgeNodes {
            seats,
            pzt_dir,
            out_dir,
        });
    }

    // The carrier hub last.
    let carrier = frame.add_node(0.0, 0.0);
    frame
        .point_masses
        .push((carrier, m.carrier, g.carrier_inertia_t_mm2()));
    for node in corners.into_iter().chain(attach) {
        frame.connect_beam(carrier, node, 1, rigid, Part::Carrier as u16);
    }
    StageMesh {
        frame,
        carrier,
        x: bridges[0],
        y: bridges[1],
    }
}
