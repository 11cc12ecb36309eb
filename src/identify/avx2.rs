//! The population cost's exact n = 1 pass written for AVX2 and FMA: twelve candidates in
//! three 256-bit vectors, stepped in lock-step over the record (issue 18).
//!
//! [`pulp::x86::V3`] is the proof that the CPU has the instructions (detected at run
//! time); its `vectorize` runs this module's pass compiled with them, and keeps the `unsafe`
//! `target_feature` call inside the crate. The arithmetic is that of
//! [`super::problem`]'s lane pass with its multiply-adds fused, operation for operation,
//! so the two give the same bits (a test checks it); a sample where a lane leaves the
//! series or reaches 0 goes to that pass's lane-by-lane step.

use pulp::x86::V3;
use pulp::{Simd, WithSimd, bytemuck, f64x4, m64x4};

use super::problem::{in_series, lane_side, lanes_general_step, largest_abs};
use crate::hysteresis::BoucWenParams;
#[cfg(doc)]
use crate::hysteresis::bouc_wen::relax_powers;

/// Vectors per pass.
const VECTORS: usize = 3;

/// Candidates per pass: three vectors of four. Twelve lanes leave the FMA units
/// enough independent work to cover the h → h chain's latency; a fitter's population
/// of 48 makes four passes, two for each of two cores.
pub const LANES: usize = 4 * VECTORS;

/// What one pass reads: the record and each lane's parameters and starting state.
pub struct ExactLanes<'a> {
    /// Input voltage, V.
    pub u_v: &'a [f64],
    /// Its increments, V (the first 0).
    pub du_v: &'a [f64],
    /// [`relax_powers`] of each |Δu|.
    pub powers: &'a [[f64; 5]],
    /// Measured displacement, µm.
    pub x_um: &'a [f64],
    /// Each lane's parameters.
    pub params: &'a [BoucWenParams; LANES],
    /// Each lane's starting h, µm.
    pub h0_um: [f64; LANES],
}

/// Each lane's sum of squared errors over the record, on AVX2 and FMA.
pub fn sse(simd: V3, lanes: ExactLanes<'_>) -> [f64; LANES] {
    struct Op<'a>(V3, ExactLanes<'a>);
    impl WithSimd for Op<'_> {
        type Output = [f64; LANES];
        #[inline(always)]
        fn with_simd<S: Simd>(self, _: S) -> [f64; LANES] {
            pass(self.0, self.1)
        }
    }
    Simd::vectorize(simd, Op(simd, lanes))
}

#[inline(always)]
fn split(x: [f64; LANES]) -> [f64x4; VECTORS] {
    std::array::from_fn(|i| f64x4(x[4 * i], x[4 * i + 1], x[4 * i + 2], x[4 * i + 3]))
}

#[inline(always)]
fn join(x: [f64x4; VECTORS]) -> [f64; LANES] {
    std::array::from_fn(|j| {
        let v = x[j / 4];
        [v.0, v.1, v.2, v.3][j % 4]
    })
}

#[inline(always)]
fn pass(simd: V3, l: ExactLanes<'_>) -> [f64; LANES] {
    let lane = |f: fn(&BoucWenParams) -> f64| -> [f64; LANES] { l.params.map(|p| f(&p)) };
    let a = lane(|p| p.alpha_um_per_v);
    let b = lane(|p| p.beta_per_v);
    let g = lane(|p| p.gamma_per_v);
    let k = split(lane(|p| p.k_um_per_v));
    let x0 = split(lane(|p| p.x0_um));
    let zero = simd.splat_f64x4(0.0);
    let one = simd.splat_f64x4(1.0);
    let mut h = split(l.h0_um);
    let mut sse = [zero; VECTORS];
    let mut sa_s = [0.0f64; LANES];
    let mut nc_s = [0.0f64; LANES];
    let mut sa = [zero; VECTORS];
    let mut nc = [zero; VECTORS];
    let mut dir = 0.0;
    let mut c_max = f64::NAN;
    for (((&u, &du), &x), pw_raw) in l.u_v.iter().zip(l.du_v).zip(l.x_um).zip(l.powers) {
        let s = if du > 0.0 { 1.0 } else { -1.0 };
        if du != 0.0 && s != dir {
            dir = s;
            let hs = join(h);
            for j in 0..LANES {
                sa_s[j] = s * a[j];
                nc_s[j] = -lane_side(hs[j], sa_s[j], s, b[j], g[j]);
            }
            c_max = largest_abs(&nc_s);
            (sa, nc) = (split(sa_s), split(nc_s));
        }
        let v = du * dir;
        let mut turned = !in_series(c_max, v);
        let mut h1 = h;
        if !turned {
            // |Δu|'s powers are v's: v = |Δu| (and ±0 for a pause gives R = 0 either way).
            let pw = pw_raw.map(|p| simd.splat_f64x4(p));
            let mut bad: m64x4 = bytemuck::cast([0u64; 4]);
            for i in 0..VECTORS {
                let fma = |x, y, z| simd.mul_add_f64x4(x, y, z);
                let r = fma(
                    nc[i],
                    fma(nc[i], fma(nc[i], fma(nc[i], pw[4], pw[3]), pw[2]), pw[1]),
                    pw[0],
                );
                h1[i] = fma(h[i], fma(nc[i], r, one), simd.mul_f64x4(sa[i], r));
                bad = simd.or_m64x4(
                    bad,
                    simd.cmp_not_gt_f64x4(simd.mul_f64x4(h[i], h1[i]), zero),
                );
            }
            let bits: [u64; 4] = bytemuck::cast(bad);
            turned = (bits[0] | bits[1] | bits[2] | bits[3]) != 0;
        }
        if turned {
            let mut hs = join(h);
            c_max = lanes_general_step::<LANES, true>(
                &mut hs,
                &mut nc_s,
                (&sa_s, &a, &b, &g),
                dir,
                (v, pw_raw),
                du,
            );
            (h, nc) = (split(hs), split(nc_s));
        } else {
            h = h1;
        }
        let us = simd.splat_f64x4(u);
        let xs = simd.splat_f64x4(x);
        for i in 0..VECTORS {
            let offset = simd.add_f64x4(h[i], simd.sub_f64x4(x0[i], xs));
            let e = simd.mul_add_f64x4(k[i], us, offset);
            sse[i] = simd.mul_add_f64x4(e, e, sse[i]);
        }
    }
    join(sse)
}
