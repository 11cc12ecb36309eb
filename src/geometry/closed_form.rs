//! The paper's closed-form compliance model of the mechanism (SPEC §2.1–2.4).
//!
//! ## The limb, by Castigliano
//!
//! One limb of the bridge (SPEC §2.2) runs along the input direction `a`: a leaf hinge
//! (length `l`, thickness `t`) on one line, a connecting block (length `l2` along `a`,
//! depth `b2`) that rises by the hinge offset `t_d`, and a second hinge on the offset line.
//! Both ends translate without rotating (the input block slides, the output block is held
//! square by the limb on its other side). With `F_in` along `a` and `F_out` across it, the
//! end moments make the bending moment
//!
//! * from `F_in`: `M = F_in (y(s) − t_d/2)`, where `y(s)` is the local offset of the
//!   centre line — `−t_d/2` on the first hinge, `+t_d/2` on the second and linear over the
//!   block (the end moment is fixed by zero net end rotation; symmetry puts it at the
//!   mid offset);
//! * from `F_out`: `M = F_out (s − L/2)`, antisymmetric about the limb's middle
//!   (`L = 2 l + l2`), as in any guided–guided beam.
//!
//! Castigliano's second theorem, `c_ij = ∫ M_i M_j /(E I) ds + ∫ N_i N_j /(E A) ds`, with
//! `I = h t³/12` on the hinges and `h b2³/12` on the block, gives
//!
//! ```text
//! c11 = (2 l t² + 6 l t_d²)/(E h t³) + (l2 b2² + l2 t_d²)/(E h b2³)
//! c12 = c21 = 6 l (l + l2) t_d/(E h t³) + l2² t_d/(E h b2³)
//! c22 = (8 l³ + 12 l² l2 + 6 l l2²)/(E h t³) + l2³/(E h b2³)
//! ```
//!
//! (the cross term on a hinge is `∫ (∓t_d/2)(s − L/2) ds`, which sums to `t_d l (l+l2)/2`
//! over the two hinges; on the block it is `t_d l2²/12`). These are SPEC §2.2's
//! corrected forms. [`limb_compliance_by_assembly`] derives the same matrix the other way
//! the issue allows — summing the hinge and block compliances of SPEC §2.1 transformed to
//! the limb's end with nalgebra and condensing out the end rotation — and a test holds the
//! two together.
//!
//! ## The stage (SPEC §2.4)
//!
//! The PZT force passes through two limbs in series, the PZT elongation is twice a limb's
//! input motion and the output block rides on two limbs: `K_in = 1/(2 c11)`,
//! `Amp = c21/(2 c11)`, `K_out = 2 c11/(c11 c22 − c12²)`. Guides and the other axis'
//! push rod load the output with `K_p = 4/C_g + 12 E I/l_d³`. Eq. 7 gives the PZT's loaded
//! stroke, Eq. 8 the travel.
//!
//! ## First frequency (Eqs. 9–10)
//!
//! Written in the output coordinate (the input coordinate differs by the constant factor
//! `2 Amp` in both `K` and `M`, so `f1` is the same). Stiffness: the bridge's output
//! stiffness with the PZT as a spring (condensing the limb pair with `F_in = −2 K_pzt u_in`
//! gives `K_o = 2/(c22 − 2 K_pzt c12²/(1 + 2 K_pzt c11))`) plus `K_p`. Mass, from the
//! kinetic energy `T = ½ Σ m v²` of the moving parts with each part's velocity as a
//! fraction of the output's: carrier, own push rod and output block at 1; limb blocks at
//! ½ (the middle of a guided–guided limb); input blocks at `1/(2 Amp)`; the PZT as a bar
//! whose ends move at `±1/(2 Amp)` (`m/3`); guide segments that bend with 13/35 of their
//! mass (guided beam), those that translate with all of it; the other axis' push rod
//! bending with 13/35 of its mass. This neglects the carrier's rotation (the FE model has
//! it).

use nalgebra::Matrix3;
use serde::Serialize;

use super::Geometry;

/// Compliance of one leaf hinge (SPEC §2.1, Eq. 2) in its own frame: `[dx, dy, θ] = C ·
/// [Fx, Fy, M]` at the free end of a hinge of length `l` along x, fixed at the other end.
pub fn hinge_compliance(l_mm: f64, t_mm: f64, h_mm: f64, e_mpa: f64) -> Matrix3<f64> {
    let eht3 = e_mpa * h_mm * t_mm.powi(3);
    Matrix3::new(
        l_mm / (e_mpa * h_mm * t_mm),
        0.0,
        0.0,
        0.0,
        4.0 * l_mm.powi(3) / eht3,
        6.0 * l_mm.powi(2) / eht3,
        0.0,
        6.0 * l_mm.powi(2) / eht3,
        12.0 * l_mm / eht3,
    )
}

/// The adjoint that carries a compliance at a point `(px, py)` with the element rotated
/// by `angle_rad` to the reference point at the origin: displacement at the origin under
/// a load at the origin, for an element whose free end is at `p`.
fn adjoint(px: f64, py: f64, angle_rad: f64) -> Matrix3<f64> {
    let (c, s) = (angle_rad.cos(), angle_rad.sin());
    // Rotation of forces/displacements from the element frame to global, then a
    // translation: a force F at the origin is F plus a moment (p × F) at p.
    let rotation = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
    let translation = Matrix3::new(1.0, 0.0, -py, 0.0, 1.0, px, 0.0, 0.0, 1.0);
    translation * rotation
}

/// One limb's 2×2 compliance `[[c11, c12], [c21, c22]]` by assembling the compliances of
/// its three pieces (SPEC §2.1) in series, transformed to the limb's output end, then
/// condensing out the end rotation (the end is held square). Pieces: hinge on `y = 0`, the
/// block inclined from `(l, 0)` to `(l + l2, t_d)`, hinge on `y = t_d`.
pub fn limb_compliance_by_assembly(g: &Geometry) -> [[f64; 2]; 2] {
    let e = g.modulus_mpa();
    let (l, t, h, l2, b2, td) = (
        g.hinge_l_mm,
        g.hinge_t_mm,
        g.width_h_mm,
        g.block_l2_mm,
        g.block_b2_mm,
        g.hinge_offset_td_mm,
    );
    let block_len = l2.hypot(td);
    let block_angle = td.atan2(l2);
    let end = [2.0 * l + l2, td];
    // (element compliance at its own free end, that end's position, the element angle)
    let pieces = [
        (hinge_compliance(l, t, h, e), [l, 0.0], 0.0),
        (
            hinge_compliance(block_len, b2, h, e),
            [l + l2, td],
            block_angle,
        ),
        (hinge_compliance(l, t, h, e), end, 0.0),
    ];
    let mut c = Matrix3::zeros();
    for (ce, p, angle) in pieces {
        // A load at the limb's end reaches this piece's free end as the same force plus
        // the moment of its lever arm; the displacement back at the limb's end picks up
        // the piece's rotation times the same arm.
        let ad = adjoint(end[0] - p[0], end[1] - p[1], angle);
        c += ad * ce * ad.transpose();
    }
    // Hold the end square: θ = 0 ⇒ M = −(c_θF / c_θθ) F; condense.
    let mut r = [[0.0; 2]; 2];
    for i in 0..2 {
        for j in 0..2 {
            r[i][j] = c[(i, j)] - c[(i, 2)] * c[(2, j)] / c[(2, 2)];
        }
    }
    r
}

/// The closed-form results (SPEC §2), in N, mm and µm as named.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClosedForm {
    /// Limb compliance c11 (input), mm/N.
    pub c11_mm_per_n: f64,
    /// Limb compliance c12 = c21 (cross), mm/N.
    pub c12_mm_per_n: f64,
    /// Limb compliance c22 (output), mm/N.
    pub c22_mm_per_n: f64,
    /// Input stiffness `1/(2 c11)`, N/µm (Eq. 5).
    pub k_in_n_per_um: f64,
    /// Output stiffness with the PZT blocked, N/µm.
    pub k_out_n_per_um: f64,
    /// Unloaded amplification `c21/(2 c11)`.
    pub amp: f64,
    /// Guide compliance along x, mm/N (Eq. 6).
    pub c_gx_mm_per_n: f64,
    /// Guide compliance along y, mm/N.
    pub c_gy_mm_per_n: f64,
    /// Load on the X output: four guides plus the Y push rod, N/mm.
    pub k_px_n_per_mm: f64,
    /// Load on the Y output, N/mm.
    pub k_py_n_per_mm: f64,
    /// The PZT's loaded stroke (Eq. 7), µm.
    pub u_pzt_um: f64,
    /// Travel along X at full stroke (Eq. 8), µm.
    pub travel_x_um: f64,
    /// Travel along Y, µm.
    pub travel_y_um: f64,
    /// Amplification with the X output loaded by `K_px`.
    pub amp_loaded_x: f64,
    /// Amplification with the Y output loaded by `K_py`.
    pub amp_loaded_y: f64,
    /// Input stiffness with the X output loaded (force over PZT elongation), N/µm.
    pub k_in_loaded_x_n_per_um: f64,
    /// Input stiffness with the Y output loaded, N/µm.
    pub k_in_loaded_y_n_per_um: f64,
    /// X output under a 150 N input force, µm.
    pub output_150n_x_um: f64,
    /// Y output under a 150 N input force, µm.
    pub output_150n_y_um: f64,
    /// Equivalent stiffness of the X mode at the output, N/mm (Eq. 9).
    pub k_eq_x_n_per_mm: f64,
    /// Equivalent mass of the X mode at the output, g.
    pub m_eq_x_g: f64,
    /// X-mode frequency (Eq. 10), Hz.
    pub f1_x_hz: f64,
    /// Y-mode frequency, Hz.
    pub f1_y_hz: f64,
    /// The lower of the two, Hz.
    pub f1_hz: f64,
}

/// The input force the paper's static results are quoted at, N.
pub const REFERENCE_FORCE_N: f64 = 150.0;

/// Evaluates the closed-form model.
pub fn closed_form(g: &Geometry) -> ClosedForm {
    let e = g.modulus_mpa();
    let (l, t, h, l2, b2, td) = (
        g.hinge_l_mm,
        g.hinge_t_mm,
        g.width_h_mm,
        g.block_l2_mm,
        g.block_b2_mm,
        g.hinge_offset_td_mm,
    );
    let eht3 = e * h * t.powi(3);
    let ehb3 = e * h * b2.powi(3);
    // SPEC §2.2.
    let c11 = (2.0 * l * t * t + 6.0 * l * td * td) / eht3 + (l2 * b2 * b2 + l2 * td * td) / ehb3;
    let c12 = 6.0 * l * (l + l2) * td / eht3 + l2 * l2 * td / ehb3;
    let c22 = (8.0 * l.powi(3) + 12.0 * l * l * l2 + 6.0 * l * l2 * l2) / eht3 + l2.powi(3) / ehb3;
    // SPEC §2.4.
    let k_in = 1.0 / (2.0 * c11);
    let amp = c12 / (2.0 * c11);
    let k_out = 2.0 * c11 / (c11 * c22 - c12 * c12);
    // SPEC §2.3, Eq. 6 — guide and push-rod thickness equal to the hinge thickness t.
    let (la, lb, lc, ld) = (
        g.guide_la_mm,
        g.guide_lb_mm,
        g.guide_lc_mm,
        g.push_rod_ld_mm,
    );
    let i = h * t.powi(3) / 12.0;
    let a = h * t;
    let c_gx = la.powi(3) / (3.0 * e * i)
        + lb / (e * a)
        + lb * lc * lc / (e * i)
        + lc.powi(3) / (3.0 * e * i);
    let c_gy = la / (e * a) + la * lb * lb / (e * i) + lb.powi(3) / (3.0 * e * i) + lc / (e * a);
    let rod_lateral = 12.0 * e * i / ld.powi(3);
    let k_px = 4.0 / c_gx + rod_lateral;
    let k_py = 4.0 / c_gy + rod_lateral;
    // Eq. 7 and Eq. 8 (stiffness in N/mm; K_pzt given in N/µm).
    let k_pzt = g.pzt_stiffness_n_per_um * 1000.0;
    let u_pzt_um = k_pzt / (k_pzt + k_in) * g.pzt_stroke_um;
    let travel = |k_p: f64| amp * u_pzt_um * k_out / (k_out + k_p);
    // Loaded response to a force F on the limb pair: the output spring takes K_p u_out,
    // shared by the two limbs.
    let loaded = |k_p: f64| {
        let f = REFERENCE_FORCE_N;
        let u_out = c12 * f / (1.0 + c22 * k_p / 2.0);
        let u_in = c11 * f - c12 * k_p * u_out / 2.0;
        (
            u_out / (2.0 * u_in),
            f / (2.0 * u_in) / 1000.0,
            u_out * 1000.0,
        )
    };
    let (amp_x, k_in_x, out_x) = loaded(k_px);
    let (amp_y, k_in_y, out_y) = loaded(k_py);
    // Eqs. 9–10 in the output coordinate (see the module docs).
    let k_o = 2.0 / (c22 - 2.0 * k_pzt * c12 * c12 / (1.0 + 2.0 * k_pzt * c11));
    let m = g.masses_t();
    let guided = 13.0 / 35.0;
    let input_ratio = 1.0 / (2.0 * amp);
    let bridge_mass = m.carrier
        + m.push_rod
        + m.output_block
        + 2.0 * 0.25 * m.limb_block
        + 2.0 * m.input_block * input_ratio.powi(2)
        + m.pzt / 3.0 * input_ratio.powi(2);
    // X motion: segment a (along y) bends, b (along x) translates, c translates.
    let m_x =
        bridge_mass + 4.0 * (guided * m.guide_a + m.guide_b + m.guide_c) + guided * m.push_rod;
    // Y motion: a barely moves (axial), b bends, c translates.
    let m_y = bridge_mass + 4.0 * (guided * m.guide_b + m.guide_c) + guided * m.push_rod;
    let freq = |k: f64, mass: f64| (k / mass).sqrt() / std::f64::consts::TAU;
    let f1_x = freq(k_o + k_px, m_x);
    let f1_y = freq(k_o + k_py, m_y);
    ClosedForm {
        c11_mm_per_n: c11,
        c12_mm_per_n: c12,
        c22_mm_per_n: c22,
        k_in_n_per_um: k_in / 1000.0,
        k_out_n_per_um: k_out / 1000.0,
        amp,
        c_gx_mm_per_n: c_gx,
        c_gy_mm_per_n: c_gy,
        k_px_n_per_mm: k_px,
        k_py_n_per_mm: k_py,
        u_pzt_um,
        travel_x_um: travel(k_px),
        travel_y_um: travel(k_py),
        amp_loaded_x: amp_x,
        amp_loaded_y: amp_y,
        k_in_loaded_x_n_per_um: k_in_x,
        k_in_loaded_y_n_per_um: k_in_y,
        output_150n_x_um: out_x,
        output_150n_y_um: out_y,
        k_eq_x_n_per_mm: k_o + k_px,
        m_eq_x_g: m_x * 1e6,
        f1_x_hz: f1_x,
        f1_y_hz: f1_y,
        f1_hz: f1_x.min(f1_y),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_geometry_reproduces_spec_2_4() {
        let cf = closed_form(&Geometry::default());
        // SPEC §2.4: K_in ≈ 10.3 N/µm, Amp ≈ 3.38, K_px ≈ 112, K_py ≈ 95 N/mm, travel
        // ≈ 54.10 × 54.61 µm.
        assert!(
            (cf.k_in_n_per_um - 10.27).abs() < 0.05,
            "{}",
            cf.k_in_n_per_um
        );
        assert!((cf.amp - 3.378).abs() < 0.005, "{}", cf.amp);
        assert!((cf.k_px_n_per_mm - 111.8).abs() < 0.5);
        assert!((cf.k_py_n_per_mm - 94.8).abs() < 0.5);
        assert!((cf.travel_x_um - 54.10).abs() < 0.05, "{}", cf.travel_x_um);
        assert!((cf.travel_y_um - 54.61).abs() < 0.05, "{}", cf.travel_y_um);
        // The loaded response at 150 N that SPEC §2.4 quotes for a beam model.
        assert!((cf.amp_loaded_x - 3.17).abs() < 0.01);
        assert!((cf.amp_loaded_y - 3.20).abs() < 0.01);
        assert!((cf.output_150n_x_um - 41.44).abs() < 0.05);
        assert!((cf.output_150n_y_um - 42.47).abs() < 0.05);
    }

    #[test]
    fn assembled_limb_compliance_matches_castigliano() {
        for (t, l, td) in [
            (1.0, 3.0, 0.9),
            (0.5, 2.0, 0.5),
            (2.0, 8.0, 2.0),
            (0.7, 6.0, 1.5),
        ] {
            let g = Geometry {
                hinge_t_mm: t,
                hinge_l_mm: l,
                hinge_offset_td_mm: td,
                ..Geometry::default()
            };
            let cf = closed_form(&g);
            let r = limb_compliance_by_assembly(&g);
            let close = |a: f64, b: f64| (a - b).abs() / b.abs() < 0.01;
            assert!(
                close(r[0][0], cf.c11_mm_per_n),
                "c11 {} vs {}",
                r[0][0],
                cf.c11_mm_per_n
            );
            assert!(
                close(r[0][1].abs(), cf.c12_mm_per_n),
                "c12 {} vs {}",
                r[0][1],
                cf.c12_mm_per_n
            );
            assert!(
                close(r[1][1], cf.c22_mm_per_n),
                "c22 {} vs {}",
                r[1][1],
                cf.c22_mm_per_n
            );
            assert!((r[0][1] - r[1][0]).abs() < 1e-15, "reciprocity");
        }
    }

    #[test]
    fn limb_ratio_tends_to_lever_arm_for_thin_hinges() {
        // SPEC §2.2: one limb's c21/c11 → (l + l2)/t_d as t → 0.
        let g = Geometry {
            hinge_t_mm: 0.01,
            ..Geometry::default()
        };
        let cf = closed_form(&g);
        let ratio = cf.c12_mm_per_n / cf.c11_mm_per_n;
        let limit = (g.hinge_l_mm + g.block_l2_mm) / g.hinge_offset_td_mm;
        assert!((ratio - limit).abs() / limit < 0.01, "{ratio} vs {limit}");
    }

    #[test]
    fn hinge_compliance_is_eq_2() {
        let c = hinge_compliance(3.0, 1.0, 6.25, 71_000.0);
        assert!((c[(1, 1)] - 4.0 * 27.0 / (71_000.0 * 6.25)).abs() < 1e-15);
        assert!((c[(1, 2)] - c[(2, 1)]).abs() < 1e-18);
        let axial = c * nalgebra::Vector3::new(1.0, 0.0, 0.0);
        assert!((axial[0] - 3.0 / (71_000.0 * 6.25)).abs() < 1e-18);
    }
}
