//! What an optimiser minimises: a [`Problem`] with box [`Bounds`], and the Bouc–Wen
//! identification problem of SPEC §4 with its fast population cost.

use super::error::IdentifyError;
use rand::RngExt;
use rayon::prelude::*;

use super::initial_state::InitialState;
use crate::hysteresis::bouc_wen::{RELAX_SERIES_LIMIT, relax_powers};
#[cfg(doc)]
use crate::hysteresis::bouc_wen::{relax_series, side_step};
use crate::hysteresis::{BoucWenParams, Discretisation, exact_step_n1};

mod lanes;
mod space;
pub use lanes::{LANES, lanes_instruction_set};
pub(super) use lanes::{in_series, lane_side, lanes_general_step, largest_abs};
use lanes::{lane_series_step, mul_add, same_side};
pub use space::{BoundaryHandling, Bounds, FreeParams, Problem, sanitize};

/// The identification problem of SPEC §4: J = RMSE between a measured displacement
/// record and the Bouc–Wen model's response to the same voltage record.
///
/// The model starts in the state [`FreeParams::initial`] says: searched (the default),
/// at rest, or where a conditioned rig starts (SPEC §3: cycled over the record's voltage
/// range and brought down to its first voltage, [`BoucWenParams::conditioned_h_um`]).
#[derive(Debug)]
pub struct BoucWenProblem {
    u_v: Vec<f64>,
    du_v: Vec<f64>,
    /// [`relax_powers`] of each |Δu|, for the lane passes (they depend on the record alone).
    powers: Vec<[f64; 5]>,
    x_um: Vec<f64>,
    form: Discretisation,
    u_range_v: (f64, f64),
    free: FreeParams,
    bounds: Bounds,
    sums: std::sync::Mutex<Option<(f64, [f64; 5])>>,
}

/// Default search box, derived from the data so that sweeps of any scale fit without
/// hand-set bounds.
///
/// From the least-squares line `x ≈ s u + b` and the ranges U of u and X of x:
/// k ∈ [0.2 s, 2 s], α ∈ [−s, s], β ∈ [0, 20/U], γ ∈ [−20/U, 20/U],
/// x0 ∈ [b − X/4, b + X/4], h0 ∈ [−X/4, X/4], n ∈ [1, 3]. The hysteretic part then
/// ranges up to |α|/(β ± γ), which covers loops from a sliver to the whole stroke. The box
/// is where the search starts, not a wall: [`crate::identify::fit`] widens a bound the
/// best point ends on.
pub fn default_bounds(
    u_v: &[f64],
    x_um: &[f64],
    free: &FreeParams,
) -> Result<Bounds, IdentifyError> {
    let n = u_v.len().min(x_um.len());
    if n < 10 {
        return Err(IdentifyError::TooFewSamples(n));
    }
    let (mut su, mut sx, mut suu, mut sux) = (0.0, 0.0, 0.0, 0.0);
    for (&u, &x) in u_v.iter().zip(x_um) {
        su += u;
        sx += x;
        suu += u * u;
        sux += u * x;
    }
    let nf = n as f64;
    let var_u = suu - su * su / nf;
    let range = |v: &[f64]| {
        let (lo, hi) = v
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            });
        hi - lo
    };
    let u_range = range(u_v);
    let x_range = range(x_um);
    if !(var_u > 0.0 && u_range > 0.0) {
        return Err(IdentifyError::ConstantVoltage);
    }
    let slope = (sux - su * sx / nf) / var_u;
    let intercept = (sx - slope * su) / nf;
    let s = slope.abs().max(1e-12);
    let b = 20.0 / u_range;
    let mut lower = vec![0.2 * s, -s, 0.0, -b];
    let mut upper = vec![2.0 * s, s, b, b];
    if free.fit_x0 {
        let w = (0.25 * x_range).max(1e-9);
        lower.push(intercept - w);
        upper.push(intercept + w);
    }
    if free.initial == InitialState::Free {
        let w = (0.25 * x_range).max(1e-9);
        lower.push(-w);
        upper.push(w);
    }
    if free.fit_n {
        lower.push(1.0);
        upper.push(3.0);
    }
    if free.asymmetric {
        // δ U² up to twice the linear part's stroke s U, either way.
        let d = 2.0 * s / u_range;
        lower.push(-d);
        upper.push(d);
    }
    Bounds::new(lower, upper)
}

impl BoucWenProblem {
    /// A problem over a voltage record `u_v` and the displacement `x_um` measured for it.
    pub fn new(
        u_v: Vec<f64>,
        x_um: Vec<f64>,
        free: FreeParams,
        bounds: Bounds,
    ) -> Result<Self, IdentifyError> {
        if u_v.len() != x_um.len() {
            return Err(IdentifyError::LengthMismatch {
                voltage: u_v.len(),
                displacement: x_um.len(),
            });
        }
        if bounds.dim() != free.names().len() {
            return Err(IdentifyError::BoundsDims {
                dims: bounds.dim(),
                params: free.names().len(),
                names: free.names().join(", "),
            });
        }
        if let Some((i, v)) = u_v
            .iter()
            .chain(&x_um)
            .enumerate()
            .find(|(_, v)| !v.is_finite())
        {
            return Err(IdentifyError::NonFinite {
                index: i,
                value: *v,
            });
        }
        let mut du_v = Vec::with_capacity(u_v.len());
        let mut prev = u_v.first().copied().unwrap_or(0.0);
        for &u in &u_v {
            du_v.push(u - prev);
            prev = u;
        }
        let powers = du_v.iter().map(|du| relax_powers(du.abs())).collect();
        let u_range_v = u_v
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            });
        Ok(Self {
            u_v,
            du_v,
            powers,
            x_um,
            form: Discretisation::Exact,
            u_range_v,
            free,
            bounds,
            sums: std::sync::Mutex::new(None),
        })
    }

    /// The same record and model over another search box.
    pub fn rebounded(&self, bounds: Bounds) -> Result<Self, IdentifyError> {
        Ok(
            Self::new(self.u_v.clone(), self.x_um.clone(), self.free, bounds)?
                .with_discretisation(self.form),
        )
    }

    /// The same problem with the model stepped in `form` (exact by default).
    pub fn with_discretisation(mut self, form: Discretisation) -> Self {
        self.form = form;
        self
    }

    /// How the model is stepped.
    pub fn discretisation(&self) -> Discretisation {
        self.form
    }

    /// The model's state at the record's first sample, as the problem takes it
    /// ([`FreeParams::initial`]): the searched `h0_um`, 0 at rest, or conditioned over the
    /// record's voltage range and resting at its first voltage. `h0_um` is read only when
    /// h0 is searched.
    pub fn start_h_um(&self, p: &BoucWenParams, h0_um: Option<f64>) -> f64 {
        match self.free.initial {
            InitialState::Free => h0_um.unwrap_or(0.0),
            InitialState::Rest => 0.0,
            InitialState::Conditioned => self.conditioned_h_um(p),
        }
    }

    /// The conditioned state at the first sample (SPEC §3): cycled over the record's
    /// voltage range and brought down to its first voltage.
    pub fn conditioned_h_um(&self, p: &BoucWenParams) -> f64 {
        let first = self.u_v.first().copied().unwrap_or(0.0);
        p.conditioned_h_um(self.u_range_v.0, self.u_range_v.1, first)
    }

    /// The parameters and the model's starting state a search vector stands for.
    pub fn decode(&self, theta: &[f64]) -> (BoucWenParams, f64) {
        let p = self.free.params(theta);
        let h = self.start_h_um(&p, self.free.h0_um(theta));
        (p, h)
    }

    /// Which parameters are searched.
    pub fn free(&self) -> &FreeParams {
        &self.free
    }

    /// The voltage record, V.
    pub fn u_v(&self) -> &[f64] {
        &self.u_v
    }

    /// The measured displacement, µm.
    pub fn x_um(&self) -> &[f64] {
        &self.x_um
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.u_v.len()
    }

    /// Whether the record is empty.
    pub fn is_empty(&self) -> bool {
        self.u_v.is_empty()
    }

    /// Σu², Σu, Σu·x̃, Σx̃, Σx̃² with x̃ = x − `x0_um`: the data-only sums of the
    /// profiled least-squares fit, cached for the last offset asked for.
    pub fn data_sums(&self, x0_um: f64) -> [f64; 5] {
        if let Ok(cache) = self.sums.lock()
            && let Some((x0, sums)) = *cache
            && x0.to_bits() == x0_um.to_bits()
        {
            return sums;
        }
        let (mut suu, mut su, mut sux, mut sx, mut sxx) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for (&u, &x) in self.u_v.iter().zip(&self.x_um) {
            let xt = x - x0_um;
            suu += u * u;
            su += u;
            sux += u * xt;
            sx += xt;
            sxx += xt * xt;
        }
        let sums = [suu, su, sux, sx, sxx];
        if let Ok(mut cache) = self.sums.lock() {
            *cache = Some((x0_um, sums));
        }
        sums
    }

    /// RMSE of `L` parameter sets, each from its starting state `h_start_um`, in one pass
    /// over the data (n = 1 for all of them), on the CPU's vector units where it has them.
    ///
    /// Each lane runs the arithmetic of [`BoucWenParams::h_next_n1`] (or of the explicit
    /// step, for [`Discretisation::Paper`]), and takes its own route through a sample, so
    /// a candidate's cost is the same bit for bit whichever lane or batch it is in.
    ///
    /// Two passes, chosen at run time: twelve lanes of the exact step on AVX2 and FMA where
    /// the CPU reports them ([`super::avx2`]), with the step's multiply-adds fused (one
    /// rounding each, and a shorter h → h chain); anything else on the build's baseline
    /// ([`Self::rmse_lanes_n1_portable`]), unfused as in the serial step. The two differ
    /// only by rounding; a test holds them to 1e-12 relative.
    pub fn rmse_lanes_n1<const L: usize>(
        &self,
        p: &[BoucWenParams; L],
        h_start_um: &[f64; L],
    ) -> [f64; L] {
        #[cfg(target_arch = "x86_64")]
        if self.form == Discretisation::Exact
            && let Ok(params) = <&[BoucWenParams; super::avx2::LANES]>::try_from(p.as_slice())
            && let Ok(h0_um) = <&[f64; super::avx2::LANES]>::try_from(h_start_um.as_slice())
            && let Some(simd) = pulp::x86::V3::try_new()
        {
            let sse = super::avx2::sse(
                simd,
                super::avx2::ExactLanes {
                    u_v: &self.u_v,
                    du_v: &self.du_v,
                    powers: &self.powers,
                    x_um: &self.x_um,
                    params,
                    h0_um: *h0_um,
                },
            );
            return std::array::from_fn(|j| self.rmse_of_sse(sse[j]));
        }
        self.rmse_lanes_pass::<L, false>(p, h_start_um)
    }

    /// RMSE from a sum of squared errors over the record (non-finite → the worst cost).
    fn rmse_of_sse(&self, sse: f64) -> f64 {
        let n = self.u_v.len().max(1) as f64;
        sanitize((sse / n).sqrt())
    }

    /// [`Self::rmse_lanes_n1`]'s pass with the multiply-adds fused as the AVX2 pass
    /// fuses them, in portable code: the same bits, for the test that checks it.
    #[doc(hidden)]
    pub fn rmse_lanes_n1_fused<const L: usize>(
        &self,
        p: &[BoucWenParams; L],
        h_start_um: &[f64; L],
    ) -> [f64; L] {
        self.rmse_lanes_pass::<L, true>(p, h_start_um)
    }

    /// [`Self::rmse_lanes_n1`] compiled for the build's baseline instruction set only.
    pub fn rmse_lanes_n1_portable<const L: usize>(
        &self,
        p: &[BoucWenParams; L],
        h_start_um: &[f64; L],
    ) -> [f64; L] {
        self.rmse_lanes_pass::<L, false>(p, h_start_um)
    }

    /// The portable lane pass, fused (as the AVX2 pass) or not.
    fn rmse_lanes_pass<const L: usize, const FUSED: bool>(
        &self,
        p: &[BoucWenParams; L],
        h_start_um: &[f64; L],
    ) -> [f64; L] {
        let mut h: [f64; L] = *h_start_um;
        let mut sse = [0.0f64; L];
        let k: [f64; L] = std::array::from_fn(|j| p[j].k_um_per_v);
        let a: [f64; L] = std::array::from_fn(|j| p[j].alpha_um_per_v);
        let b: [f64; L] = std::array::from_fn(|j| p[j].beta_per_v);
        let g: [f64; L] = std::array::from_fn(|j| p[j].gamma_per_v);
        let x0: [f64; L] = std::array::from_fn(|j| p[j].x0_um);
        match self.form {
            Discretisation::Exact => {
                // As in `BoucWenParams::for_each_state_n1`: each lane keeps its slope
                // coefficients (a, c) while u keeps its direction and the lane's h its
                // side of 0, so a sample costs the relaxation and one update per lane;
                // a lane that reaches or crosses 0 takes the general step and re-derives
                // its side.
                //
                // The lanes step in lock-step without a branch per lane, so the compiler
                // puts them in vector registers: while every lane's |c v| is inside the
                // series (one comparison against the largest |c|) the relaxation's powers
                // of v are shared, and a sample where some lane reaches or crosses 0 is
                // redone lane by lane. Both give the bits of the lane-by-lane step.
                let mut dir = 0.0;
                let mut sa = [0.0f64; L];
                let mut nc = [0.0f64; L];
                let mut c_max = f64::NAN;
                // A pause (Δu = 0) takes the same arithmetic with v = 0, where R = 0 and
                // h stays as it is, so the loop has no branch but the rare turn.
                let record = self.u_v.iter().zip(&self.du_v).zip(&self.x_um);
                for (((&u, &du), &x), pw) in record.zip(&self.powers) {
                    let s = if du > 0.0 { 1.0 } else { -1.0 };
                    if du != 0.0 && s != dir {
                        dir = s;
                        for j in 0..L {
                            sa[j] = s * a[j];
                            nc[j] = -lane_side(h[j], sa[j], s, b[j], g[j]);
                        }
                        c_max = largest_abs(&nc);
                    }
                    let v = du * dir;
                    // |c_j v| ≤ c_max v (rounding is monotone), so every lane is in the
                    // series exactly when `relax` would take it (false for NaN).
                    let mut h1 = [0.0f64; L];
                    let mut turned = !in_series(c_max, v);
                    if !turned {
                        // |Δu|'s powers are v's (a pause's ±0 gives R = 0 either way).
                        for j in 0..L {
                            h1[j] = lane_series_step::<FUSED>(h[j], nc[j], sa[j], pw);
                            turned |= !same_side(h[j], h1[j]);
                        }
                    }
                    if turned {
                        let (mut h_each, mut nc_each) = (h, nc);
                        c_max = lanes_general_step::<L, FUSED>(
                            &mut h_each,
                            &mut nc_each,
                            (&sa, &a, &b, &g),
                            dir,
                            (v, pw),
                            du,
                        );
                        (h, nc) = (h_each, nc_each);
                    } else {
                        h = h1;
                    }
                    for j in 0..L {
                        let e = mul_add::<FUSED>(k[j], u, h[j] + (x0[j] - x));
                        sse[j] = mul_add::<FUSED>(e, e, sse[j]);
                    }
                }
            }
            Discretisation::Paper => {
                for ((&u, &du), &x) in self.u_v.iter().zip(&self.du_v).zip(&self.x_um) {
                    let adu = du.abs();
                    for j in 0..L {
                        h[j] = h[j] + a[j] * du - b[j] * adu * h[j] - g[j] * du * h[j].abs();
                        let e = k[j] * u + h[j] + x0[j] - x;
                        sse[j] += e * e;
                    }
                }
            }
        }
        std::array::from_fn(|j| self.rmse_of_sse(sse[j]))
    }

    /// The model's displacement over the record for `p` from the state `h_start_um`,
    /// stepped as the problem steps it, into `out` (as long as the record).
    pub fn model_into(&self, p: &BoucWenParams, h_start_um: f64, out: &mut [f64]) {
        let mut h = h_start_um;
        for ((o, &u), &du) in out.iter_mut().zip(&self.u_v).zip(&self.du_v) {
            h = match self.form {
                Discretisation::Exact => p.h_next(h, du),
                Discretisation::Paper => p.h_next_explicit(h, du),
            };
            *o = p.k_um_per_v * u + h + p.x0_um;
        }
    }

    /// RMSE of the asymmetric class, `x = k u + δ u² + h + x0`, from the state
    /// `h_start_um` (one candidate at a time, in the serial step).
    pub fn rmse_asymmetric(&self, p: &BoucWenParams, h_start_um: f64, delta_um_per_v2: f64) -> f64 {
        let mut h = h_start_um;
        let mut sse = 0.0;
        for ((&u, &du), &x) in self.u_v.iter().zip(&self.du_v).zip(&self.x_um) {
            h = p.h_next_in(self.form, h, du);
            let e = p.k_um_per_v * u + delta_um_per_v2 * u * u + h + p.x0_um - x;
            sse += e * e;
        }
        self.rmse_of_sse(sse)
    }

    /// RMSE of one parameter set (any n) from the state `h_start_um`.
    pub fn rmse(&self, p: &BoucWenParams, h_start_um: f64) -> f64 {
        if p.n == 1.0 {
            self.rmse_lanes_n1(&[*p], &[h_start_um])[0]
        } else {
            sanitize(p.rmse_um(&self.u_v, h_start_um, &self.x_um))
        }
    }
}

impl Problem for BoucWenProblem {
    fn bounds(&self) -> &Bounds {
        &self.bounds
    }

    fn cost(&self, x: &[f64]) -> f64 {
        let (p, h) = self.decode(x);
        if self.free.asymmetric {
            return self.rmse_asymmetric(&p, h, self.free.delta_um_per_v2(x));
        }
        self.rmse(&p, h)
    }

    fn costs(&self, xs: &[f64], out: &mut [f64]) {
        let dim = self.bounds.dim();
        if self.free.fit_n || self.free.asymmetric {
            out.par_iter_mut()
                .zip(xs.par_chunks(dim))
                .for_each(|(c, x)| *c = self.cost(x));
            return;
        }
        // n is fixed: four candidates per pass, groups spread over the threads.
        let n_fixed = self.free.n;
        out.par_chunks_mut(LANES)
            .zip(xs.par_chunks(dim * LANES))
            .for_each(|(c, x)| {
                let count = c.len();
                if n_fixed != 1.0 {
                    for (cj, xj) in c.iter_mut().zip(x.chunks(dim)) {
                        *cj = self.cost(xj);
                    }
                    return;
                }
                let decoded: [(BoucWenParams, f64); LANES] = std::array::from_fn(|j| {
                    self.decode(x.chunks(dim).nth(j.min(count - 1)).unwrap_or(&x[..dim]))
                });
                let r = self.rmse_lanes_n1(&decoded.map(|d| d.0), &decoded.map(|d| d.1));
                c.copy_from_slice(&r[..count]);
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// A record that turns, pauses, takes large steps (outside the series) and drives h
    /// across 0, and the problem over it.
    fn awkward_problem() -> BoucWenProblem {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(11);
        let mut u = vec![40.0];
        for i in 0..12_000 {
            let last = u[u.len() - 1];
            let du = match i % 9 {
                0 => 0.0,
                1 => rng.random_range(-30.0..30.0),
                _ => rng.random_range(-0.4..0.5),
            };
            u.push(f64::clamp(last + du, 0.0, 150.0));
        }
        let truth = BoucWenParams::REFERENCE;
        let mut x = vec![0.0; u.len()];
        truth.simulate_into(&u, 0.0, &mut x);
        for (i, xi) in x.iter_mut().enumerate() {
            *xi += 0.01 * ((i as f64) * 0.37).sin();
        }
        let free = FreeParams {
            initial: InitialState::Conditioned,
            ..FreeParams::default()
        };
        let bounds = Bounds::new(vec![-1.0; 5], vec![1.0; 5]).expect("bounds");
        BoucWenProblem::new(u, x, free, bounds).expect("problem")
    }

    /// A pass's worth of lanes: both loop directions, h started on both sides, |c| up to where a
    /// 30 V step leaves the series.
    fn lanes() -> [BoucWenParams; LANES] {
        let signs = [
            (0.06, 0.004),
            (-0.15, -0.005),
            (0.1, -0.009),
            (-0.05, 0.007),
        ];
        std::array::from_fn(|j| {
            let (alpha, gamma) = signs[j % 4];
            BoucWenParams {
                alpha_um_per_v: alpha,
                gamma_per_v: gamma,
                beta_per_v: [0.012, 0.03, 0.05][(j / 4) % 3],
                x0_um: 0.1 * j as f64,
                ..BoucWenParams::REFERENCE
            }
        })
    }

    #[test]
    fn the_vector_pass_agrees_with_the_portable_pass_and_with_one_lane_at_a_time() {
        let problem = awkward_problem();
        let p = lanes();
        let h = p.map(|q| problem.conditioned_h_um(&q));
        let fast = problem.rmse_lanes_n1(&p, &h);
        let portable = problem.rmse_lanes_n1_portable(&p, &h);
        let fused = problem.rmse_lanes_n1_fused(&p, &h);
        for j in 0..LANES {
            assert!(
                fast[j].is_finite() && fast[j] > 0.01,
                "lane {j}: {}",
                fast[j]
            );
            let rel = (fast[j] - portable[j]).abs() / portable[j];
            assert!(
                rel < 1e-12,
                "lane {j}: {} vs {} ({rel:e})",
                fast[j],
                portable[j]
            );
            // One candidate alone, in the baseline pass: the serial arithmetic.
            let alone = problem.rmse_lanes_n1_portable(&[p[j]], &[h[j]])[0];
            assert_eq!(alone.to_bits(), portable[j].to_bits(), "lane {j}");
        }
        if lanes_instruction_set() == "avx2+fma" {
            // The AVX2 pass is the fused portable pass, operation for operation.
            for j in 0..LANES {
                assert_eq!(fast[j].to_bits(), fused[j].to_bits(), "lane {j}");
            }
            // A lane's cost does not depend on its neighbours.
            let (mut shuffled, mut h_shuffled) = (p, h);
            shuffled.reverse();
            h_shuffled.reverse();
            let back = problem.rmse_lanes_n1(&shuffled, &h_shuffled);
            for j in 0..LANES {
                assert_eq!(back[LANES - 1 - j].to_bits(), fast[j].to_bits(), "lane {j}");
            }
        }
    }

    #[test]
    fn the_portable_pass_is_the_serial_model() {
        let problem = awkward_problem();
        for p in lanes() {
            let mut out = vec![0.0; problem.len()];
            let h = problem.conditioned_h_um(&p);
            problem.model_into(&p, h, &mut out);
            let sse: f64 = out
                .iter()
                .zip(problem.x_um())
                .map(|(m, x)| (m - x).powi(2))
                .sum();
            let serial = (sse / problem.len() as f64).sqrt();
            let lanes = problem.rmse_lanes_n1_portable(&[p], &[h])[0];
            assert!(
                (lanes - serial).abs() < 1e-12 * serial,
                "{lanes} vs {serial}"
            );
        }
    }
}
