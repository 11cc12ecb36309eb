//! A planar Euler–Bernoulli frame: the finite-element half of the geometry check (SPEC §2.5).
//!
//! Each node has three degrees of freedom (`ux`, `uy`, `θz`). Beams carry axial force and
//! in-plane bending with the standard two-node Euler–Bernoulli stiffness (exact for end
//! loads) and the consistent mass matrix, rotated to the global frame. Bars (axial springs
//! with a lumped mass, used for the piezo stacks) and point masses with rotary inertia
//! complete the set. Units are N, mm, t (tonne) and s throughout, so stiffness is in N/mm,
//! stress in MPa, and `K/M` comes out in 1/s².
//!
//! Matrices are assembled sparse (`nalgebra-sparse`) and factorised once by Cholesky; the
//! lowest modes come from subspace iteration on that factor with a Rayleigh–Ritz step, so
//! a model of a few hundred degrees of freedom solves in well under a millisecond per
//! load case. Number the nodes chain by chain with shared hubs last and the factor keeps
//! almost no fill-in.

use nalgebra::{DMatrix, DVector, SymmetricEigen};
use nalgebra_sparse::{CooMatrix, CscMatrix, factorization::CscCholesky};
use thiserror::Error;
mod solver;
use solver::Assembled;
pub use solver::FrameSolver;

/// A 6×6 element matrix (two nodes × three DOF).
type Matrix6 = [[f64; 6]; 6];

/// Degrees of freedom per node.
pub const DOF_PER_NODE: usize = 3;

/// What went wrong solving a frame.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum FrameError {
    /// The stiffness matrix is not positive definite: some part can move freely.
    #[error("the structure is not held: it has a free rigid-body motion or a zero-stiffness part")]
    Mechanism,
    /// An element's two nodes coincide.
    #[error("element {element} has zero length")]
    ZeroLength {
        /// Index of the element.
        element: usize,
    },
    /// The eigen iteration did not settle.
    #[error("the mode solver did not converge in {iterations} iterations")]
    NoConvergence {
        /// Iterations tried.
        iterations: usize,
    },
    /// Fewer free degrees of freedom than modes asked for.
    #[error("{wanted} modes asked for but only {available} degrees of freedom are free")]
    TooFewDofs {
        /// Modes requested.
        wanted: usize,
        /// Free degrees of freedom.
        available: usize,
    },
}

/// A beam's cross-section and material.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Section {
    /// Young's modulus, N/mm² (MPa).
    pub modulus_mpa: f64,
    /// Area, mm².
    pub area_mm2: f64,
    /// Second moment of area about the out-of-plane axis, mm⁴.
    pub inertia_mm4: f64,
    /// Distance from the neutral axis to the outer fibre, mm (for stress).
    pub half_depth_mm: f64,
    /// Mass per unit length, t/mm.
    pub mass_per_mm_t: f64,
}

impl Section {
    /// A solid rectangle `depth_mm` deep in the plane and `width_mm` wide out of it.
    pub fn rectangle(
        depth_mm: f64,
        width_mm: f64,
        modulus_mpa: f64,
        density_t_per_mm3: f64,
    ) -> Self {
        let area_mm2 = depth_mm * width_mm;
        Self {
            modulus_mpa,
            area_mm2,
            inertia_mm4: width_mm * depth_mm.powi(3) / 12.0,
            half_depth_mm: depth_mm / 2.0,
            mass_per_mm_t: density_t_per_mm3 * area_mm2,
        }
    }

    /// The same section `factor` times stiffer and massless: a block treated as rigid
    /// whose mass is carried by a point mass instead.
    pub fn stiffened(self, factor: f64) -> Self {
        Self {
            modulus_mpa: self.modulus_mpa * factor,
            mass_per_mm_t: 0.0,
            ..self
        }
    }
}

/// One element between two nodes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ElementKind {
    /// An Euler–Bernoulli beam.
    Beam(Section),
    /// An axial spring (pin-jointed), with its mass shared between its two nodes.
    Bar {
        /// Axial stiffness, N/mm.
        stiffness_n_per_mm: f64,
        /// Total mass, t.
        mass_t: f64,
    },
    /// A symmetry tie: holds the *mean* displacement of its two nodes along the line
    /// joining them, while leaving their relative motion free (energy
    /// `½ k ((u₁ + u₂)·d)²`). It stands for a mirrored half of a mechanism that keeps a
    /// force-driven pair of points centred.
    Centring {
        /// Penalty stiffness, N/mm.
        stiffness_n_per_mm: f64,
    },
}

/// An element and the two nodes it joins.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Element {
    /// Start and end node.
    pub nodes: [usize; 2],
    /// What it is.
    pub kind: ElementKind,
    /// A caller's label (which part of the mechanism it belongs to).
    pub part: u16,
}

/// A planar frame: nodes, elements, point masses and supports.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Frame {
    /// Node positions, mm.
    pub nodes: Vec<[f64; 2]>,
    /// Elements.
    pub elements: Vec<Element>,
    /// Point masses: node, mass (t), rotary inertia (t·mm²).
    pub point_masses: Vec<(usize, f64, f64)>,
    /// Fixed degrees of freedom, by global index `3·node + dof`.
    pub fixed: Vec<bool>,
}

/// Axial force and bending moments at an element's two ends, and the largest stress.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ElementForces {
    /// Axial force, N, tension positive.
    pub axial_n: f64,
    /// Bending moment at the start and end node, N·mm.
    pub moment_nmm: [f64; 2],
    /// Largest |axial + bending| fibre stress over the element, MPa (for a beam with only
    /// axial and in-plane bending stress this is also its von Mises stress).
    pub max_stress_mpa: f64,
}

/// One mode: its frequency and its shape (global displacement vector, largest
/// translation scaled to 1).
#[derive(Debug, Clone, PartialEq)]
pub struct Mode {
    /// Natural frequency, Hz.
    pub freq_hz: f64,
    /// Mode shape, 3 values per node.
    pub shape: Vec<f64>,
}

impl Frame {
    /// Adds a node and returns its index.
    pub fn add_node(&mut self, x_mm: f64, y_mm: f64) -> usize {
        self.nodes.push([x_mm, y_mm]);
        self.fixed.extend([false; DOF_PER_NODE]);
        self.nodes.len() - 1
    }

    /// Adds a beam from node `a` to a new node at `to`, split into `divisions` elements;
    /// returns the end node.
    pub fn add_beam_to(
        &mut self,
        a: usize,
        to: [f64; 2],
        divisions: usize,
        section: Section,
        part: u16,
    ) -> usize {
        let end = self.add_node(to[0], to[1]);
        self.connect_beam(a, end, divisions, section, part);
        end
    }

    /// Joins two existing nodes with a beam split into `divisions` elements.
    pub fn connect_beam(
        &mut self,
        a: usize,
        b: usize,
        divisions: usize,
        section: Section,
        part: u16,
    ) {
        let divisions = divisions.max(1);
        let (from, to) = (self.nodes[a], self.nodes[b]);
        let mut previous = a;
        for i in 1..divisions {
            let f = i as f64 / divisions as f64;
            let node = self.add_node(
                from[0] + f * (to[0] - from[0]),
                from[1] + f * (to[1] - from[1]),
            );
            self.elements.push(Element {
                nodes: [previous, node],
                kind: ElementKind::Beam(section),
                part,
            });
            previous = node;
        }
        self.elements.push(Element {
            nodes: [previous, b],
            kind: ElementKind::Beam(section),
            part,
        });
    }

    /// Ties the mean displacement of two nodes along the line joining them.
    pub fn add_centring(&mut self, a: usize, b: usize, stiffness_n_per_mm: f64, part: u16) {
        self.elements.push(Element {
            nodes: [a, b],
            kind: ElementKind::Centring { stiffness_n_per_mm },
            part,
        });
    }

    /// Joins two nodes with an axial spring.
    pub fn add_bar(&mut self, a: usize, b: usize, stiffness_n_per_mm: f64, mass_t: f64, part: u16) {
        self.elements.push(Element {
            nodes: [a, b],
            kind: ElementKind::Bar {
                stiffness_n_per_mm,
                mass_t,
            },
            part,
        });
    }

    /// Fixes degrees of freedom of a node (`0` = ux, `1` = uy, `2` = θz).
    pub fn fix(&mut self, node: usize, dofs: &[usize]) {
        for &d in dofs {
            self.fixed[DOF_PER_NODE * node + d] = true;
        }
    }

    /// Total number of degrees of freedom.
    pub fn dof_count(&self) -> usize {
        DOF_PER_NODE * self.nodes.len()
    }

    fn geometry(&self, e: usize) -> Result<(f64, f64, f64), FrameError> {
        let [a, b] = self.elements[e].nodes;
        let (dx, dy) = (
            self.nodes[b][0] - self.nodes[a][0],
            self.nodes[b][1] - self.nodes[a][1],
        );
        let length = dx.hypot(dy);
        if length.is_nan() || length <= 1e-12 {
            return Err(FrameError::ZeroLength { element: e });
        }
        Ok((length, dx / length, dy / length))
    }

    /// Global 6×6 stiffness and mass matrices of element `e`.
    fn element_matrices(&self, e: usize) -> Result<(Matrix6, Matrix6), FrameError> {
        let (l, c, s) = self.geometry(e)?;
        let (k_local, m_local) = match self.elements[e].kind {
            ElementKind::Beam(sec) => (beam_stiffness(&sec, l), beam_mass(&sec, l)),
            ElementKind::Bar {
                stiffness_n_per_mm,
                mass_t,
            } => {
                let mut k = [[0.0; 6]; 6];
                k[0][0] = stiffness_n_per_mm;
                k[3][3] = stiffness_n_per_mm;
                k[0][3] = -stiffness_n_per_mm;
                k[3][0] = -stiffness_n_per_mm;
                let mut m = [[0.0; 6]; 6];
                for d in [0, 1, 3, 4] {
                    m[d][d] = mass_t / 2.0;
                }
                (k, m)
            }
            ElementKind::Centring { stiffness_n_per_mm } => {
                let mut k = [[0.0; 6]; 6];
                for i in [0, 3] {
                    for j in [0, 3] {
                        k[i][j] = stiffness_n_per_mm;
                    }
                }
                (k, [[0.0; 6]; 6])
            }
        };
        Ok((rotate(&k_local, c, s), rotate(&m_local, c, s)))
    }

    /// Assembles the free-DOF stiffness and mass matrices; returns them with the map from
    /// global DOF to free index.
    fn assemble(&self) -> Result<Assembled, FrameError> {
        let n = self.dof_count();
        let mut free_index = vec![usize::MAX; n];
        let mut free = 0;
        for (g, fixed) in self.fixed.iter().enumerate() {
            if !fixed {
                free_index[g] = free;
                free += 1;
            }
        }
        let mut k = CooMatrix::new(free, free);
        let mut m = CooMatrix::new(free, free);
        for e in 0..self.elements.len() {
            let (ke, me) = self.element_matrices(e)?;
            let [a, b] = self.elements[e].nodes;
            let dofs = element_dofs(a, b);
            for (i, &gi) in dofs.iter().enumerate() {
                let fi = free_index[gi];
                if fi == usize::MAX {
                    continue;
                }
                for (j, &gj) in dofs.iter().enumerate() {
                    let fj = free_index[gj];
                    if fj == usize::MAX {
                        continue;
                    }
                    if ke[i][j] != 0.0 {
                        k.push(fi, fj, ke[i][j]);
                    }
                    if me[i][j] != 0.0 {
                        m.push(fi, fj, me[i][j]);
                    }
                }
            }
        }
        for &(node, mass_t, inertia_t_mm2) in &self.point_masses {
            for (d, value) in [(0, mass_t), (1, mass_t), (2, inertia_t_mm2)] {
                let fi = free_index[DOF_PER_NODE * node + d];
                if fi != usize::MAX && value != 0.0 {
                    m.push(fi, fi, value);
                }
            }
        }
        let stiffness = CscMatrix::from(&k);
        let factor = CscCholesky::factor(&stiffness).map_err(|_| FrameError::Mechanism)?;
        Ok(Assembled {
            free_index,
            free,
            stiffness,
            mass: CscMatrix::from(&m),
            factor,
        })
    }

    /// Prepares the frame for solving: assembles and factorises once.
    pub fn solver(&self) -> Result<FrameSolver, FrameError> {
        Ok(FrameSolver {
            assembled: self.assemble()?,
        })
    }

    /// Forces and the largest stress in every element for displacement `u`.
    pub fn element_forces(&self, u: &[f64]) -> Result<Vec<ElementForces>, FrameError> {
        (0..self.elements.len())
            .map(|e| {
                let (l, c, s) = self.geometry(e)?;
                let [a, b] = self.elements[e].nodes;
                let dofs = element_dofs(a, b);
                // Global → local displacements.
                let g: Vec<f64> = dofs.iter().map(|&d| u[d]).collect();
                let local = [
                    c * g[0] + s * g[1],
                    -s * g[0] + c * g[1],
                    g[2],
                    c * g[3] + s * g[4],
                    -s * g[3] + c * g[4],
                    g[5],
                ];
                Ok(match self.elements[e].kind {
                    ElementKind::Beam(sec) => {
                        let k = beam_stiffness(&sec, l);
                        let f: Vec<f64> = (0..6)
                            .map(|i| (0..6).map(|j| k[i][j] * local[j]).sum())
                            .collect();
                        // End forces on the element: f[3] is the axial force at the end node,
                        // f[2] and f[5] the end moments (sagging positive at the end).
                        let axial_n = f[3];
                        let moment_nmm = [-f[2], f[5]];
                        let sigma_axial = axial_n / sec.area_mm2;
                        let sigma_bending = moment_nmm[0].abs().max(moment_nmm[1].abs())
                            * sec.half_depth_mm
                            / sec.inertia_mm4;
                        ElementForces {
                            axial_n,
                            moment_nmm,
                            max_stress_mpa: sigma_axial.abs() + sigma_bending,
                        }
                    }
                    ElementKind::Bar {
                        stiffness_n_per_mm, ..
                    } => ElementForces {
                        axial_n: stiffness_n_per_mm * (local[3] - local[0]),
                        moment_nmm: [0.0; 2],
                        max_stress_mpa: 0.0,
                    },
                    ElementKind::Centring { .. } => ElementForces {
                        axial_n: 0.0,
                        moment_nmm: [0.0; 2],
                        max_stress_mpa: 0.0,
                    },
                })
            })
            .collect()
    }
}

fn element_dofs(a: usize, b: usize) -> [usize; 6] {
    let (a, b) = (DOF_PER_NODE * a, DOF_PER_NODE * b);
    [a, a + 1, a + 2, b, b + 1, b + 2]
}

/// Local Euler–Bernoulli stiffness (axial + bending), DOF order (u1, v1, θ1, u2, v2, θ2).
fn beam_stiffness(sec: &Section, l: f64) -> [[f64; 6]; 6] {
    let ea = sec.modulus_mpa * sec.area_mm2 / l;
    let ei = sec.modulus_mpa * sec.inertia_mm4;
    let (k1, k2, k3, k4) = (
        12.0 * ei / l.powi(3),
        6.0 * ei / l.powi(2),
        4.0 * ei / l,
        2.0 * ei / l,
    );
    [
        [ea, 0.0, 0.0, -ea, 0.0, 0.0],
        [0.0, k1, k2, 0.0, -k1, k2],
        [0.0, k2, k3, 0.0, -k2, k4],
        [-ea, 0.0, 0.0, ea, 0.0, 0.0],
        [0.0, -k1, -k2, 0.0, k1, -k2],
        [0.0, k2, k4, 0.0, -k2, k3],
    ]
}

/// Local consistent mass (axial linear, bending cubic Hermite).
fn beam_mass(sec: &Section, l: f64) -> [[f64; 6]; 6] {
    let m = sec.mass_per_mm_t * l;
    let a = m / 6.0;
    let b = m / 420.0;
    [
        [2.0 * a, 0.0, 0.0, a, 0.0, 0.0],
        [0.0, 156.0 * b, 22.0 * l * b, 0.0, 54.0 * b, -13.0 * l * b],
        [
            0.0,
            22.0 * l * b,
            4.0 * l * l * b,
            0.0,
            13.0 * l * b,
            -3.0 * l * l * b,
        ],
        [a, 0.0, 0.0, 2.0 * a, 0.0, 0.0],
        [0.0, 54.0 * b, 13.0 * l * b, 0.0, 156.0 * b, -22.0 * l * b],
        [
            0.0,
            -13.0 * l * b,
            -3.0 * l * l * b,
            0.0,
            -22.0 * l * b,
            4.0 * l * l * b,
        ],
    ]
}

/// `Tᵀ A T` for the planar rotation with direction cosines (c, s).
fn rotate(a: &[[f64; 6]; 6], c: f64, s: f64) -> [[f64; 6]; 6] {
    let mut t = [[0.0; 6]; 6];
    for base in [0, 3] {
        t[base][base] = c;
        t[base][base + 1] = s;
        t[base + 1][base] = -s;
        t[base + 1][base + 1] = c;
        t[base + 2][base + 2] = 1.0;
    }
    let mut at = [[0.0; 6]; 6];
    for i in 0..6 {
        for j in 0..6 {
            at[i][j] = (0..6).map(|k| a[i][k] * t[k][j]).sum();
        }
    }
    let mut out = [[0.0; 6]; 6];
    for i in 0..6 {
        for j in 0..6 {
            out[i][j] = (0..6).map(|k| t[k][i] * at[k][j]).sum();
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const E: f64 = 71_000.0;
    const RHO: f64 = 2.81e-9;

    fn cantilever(divisions: usize, length: f64, section: Section) -> (Frame, usize) {
        let mut frame = Frame::default();
        let root = frame.add_node(0.0, 0.0);
        frame.fix(root, &[0, 1, 2]);
        let tip = frame.add_beam_to(root, [length, 0.0], divisions, section, 0);
        (frame, tip)
    }

    #[test]
    fn cantilever_tip_deflection_matches_pl3_over_3ei() {
        let section = Section::rectangle(1.0, 6.25, E, RHO);
        let (frame, tip) = cantilever(20, 30.0, section);
        let u = frame.solver().unwrap().solve(&[(tip, [0.0, 1.0, 0.0])]);
        let expected = 30.0_f64.powi(3) / (3.0 * E * section.inertia_mm4);
        let error = (u[3 * tip + 1] - expected).abs() / expected;
        assert!(
            error < 0.005,
            "tip {} vs {expected}: {error}",
            u[3 * tip + 1]
        );
    }

    #[test]
    fn inclined_cantilever_is_the_same_beam_rotated() {
        let section = Section::rectangle(1.0, 6.25, E, RHO);
        let mut frame = Frame::default();
        let root = frame.add_node(0.0, 0.0);
        frame.fix(root, &[0, 1, 2]);
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let tip = frame.add_beam_to(root, [20.0 * c, 20.0 * s], 8, section, 0);
        // A load perpendicular to the beam.
        let u = frame.solver().unwrap().solve(&[(tip, [-s, c, 0.0])]);
        let along_normal = -s * u[3 * tip] + c * u[3 * tip + 1];
        let expected = 20.0_f64.powi(3) / (3.0 * E * section.inertia_mm4);
        assert!((along_normal - expected).abs() / expected < 1e-9);
    }

    #[test]
    fn fixed_guided_beam_stiffness_is_12ei_over_l3() {
        let section = Section::rectangle(1.0, 6.25, E, RHO);
        let (mut frame, tip) = cantilever(16, 17.0, section);
        frame.fix(tip, &[2]);
        let u = frame.solver().unwrap().solve(&[(tip, [0.0, 1.0, 0.0])]);
        let stiffness = 1.0 / u[3 * tip + 1];
        let expected = 12.0 * E * section.inertia_mm4 / 17.0_f64.powi(3);
        let error = (stiffness - expected).abs() / expected;
        assert!(error < 0.005, "{stiffness} vs {expected}");
    }

    #[test]
    fn cantilever_first_bending_frequency_matches_textbook() {
        let section = Section::rectangle(1.0, 6.25, E, RHO);
        let length = 30.0;
        let (frame, _) = cantilever(24, length, section);
        let modes = frame.solver().unwrap().modes(3).unwrap();
        let ei = E * section.inertia_mm4;
        let expected = 1.875_104_f64.powi(2) * (ei / section.mass_per_mm_t).sqrt()
            / (std::f64::consts::TAU * length * length);
        let error = (modes[0].freq_hz - expected).abs() / expected;
        assert!(error < 0.005, "{} Hz vs {expected} Hz", modes[0].freq_hz);
        // The second bending mode: β₂L = 4.694.
        let second = 4.694_091_f64.powi(2) * (ei / section.mass_per_mm_t).sqrt()
            / (std::f64::consts::TAU * length * length);
        assert!((modes[1].freq_hz - second).abs() / second < 0.005);
    }

    #[test]
    fn axial_bar_stress_is_force_over_area() {
        let section = Section::rectangle(2.0, 5.0, E, RHO);
        let (frame, tip) = cantilever(3, 10.0, section);
        let u = frame.solver().unwrap().solve(&[(tip, [100.0, 0.0, 0.0])]);
        let forces = frame.element_forces(&u).unwrap();
        for f in forces {
            assert!((f.axial_n - 100.0).abs() < 1e-9);
            assert!((f.max_stress_mpa - 10.0).abs() < 1e-9);
        }
    }

    #[test]
    fn cantilever_root_moment_gives_bending_stress() {
        let section = Section::rectangle(1.0, 6.25, E, RHO);
        let (frame, tip) = cantilever(4, 10.0, section);
        let u = frame.solver().unwrap().solve(&[(tip, [0.0, 2.0, 0.0])]);
        let forces = frame.element_forces(&u).unwrap();
        // Root moment 20 N·mm → σ = 6 M / (h t²) = 19.2 MPa.
        let expected = 6.0 * 20.0 / (6.25 * 1.0);
        assert!((forces[0].max_stress_mpa - expected).abs() / expected < 1e-9);
    }

    #[test]
    fn centring_tie_holds_the_mean_and_frees_the_difference() {
        let section = Section::rectangle(1.0, 6.25, E, RHO);
        let mut frame = Frame::default();
        // Two cantilevers pointing at each other along x; their tips are tied.
        let a = frame.add_node(0.0, 0.0);
        let b = frame.add_node(20.0, 0.0);
        frame.fix(a, &[0, 1, 2]);
        frame.fix(b, &[0, 1, 2]);
        let ta = frame.add_beam_to(a, [8.0, 0.0], 2, section, 0);
        let tb = frame.add_beam_to(b, [12.0, 0.0], 2, section, 0);
        frame.add_centring(ta, tb, 1e9, 0);
        let solver = frame.solver().unwrap();
        // Equal and opposite pulls: the tie takes nothing.
        let u = solver.solve(&[(ta, [-10.0, 0.0, 0.0]), (tb, [10.0, 0.0, 0.0])]);
        let free = 10.0 * 8.0 / (E * section.area_mm2);
        assert!((u[3 * ta] + free).abs() / free < 1e-6);
        // A common pull: the tie holds the mean (a penalty: what is left is the load over
        // the tie's stiffness, 2e-5 of the free motion here).
        let u = solver.solve(&[(ta, [10.0, 0.0, 0.0]), (tb, [10.0, 0.0, 0.0])]);
        assert!(
            (u[3 * ta] + u[3 * tb]).abs() / 2.0 < 1e-4 * free,
            "{} vs {free}",
            u[3 * ta] + u[3 * tb]
        );
    }

    #[test]
    fn unsupported_frame_is_a_mechanism() {
        let section = Section::rectangle(1.0, 6.25, E, RHO);
        let mut frame = Frame::default();
        let a = frame.add_node(0.0, 0.0);
        frame.add_beam_to(a, [10.0, 0.0], 2, section, 0);
        assert!(matches!(frame.solver(), Err(FrameError::Mechanism)));
    }
}
