//! The lock-step kernel: the exact n = 1 step for [`LANES`] candidates at a time, the
//! scalar form the AVX2 pass (`identify::avx2`) mirrors.

use super::*;

/// Candidates advanced together in one pass over the data: their recurrences are
/// independent, so interleaving them hides the serial h → h latency of each.
pub const LANES: usize = 12;

#[cfg(target_arch = "x86_64")]
const _: () = assert!(
    LANES == crate::identify::avx2::LANES,
    "the AVX2 pass takes LANES at a time"
);

/// The slope coefficient c of a lane with state `h` and `a = s α`: `β + s γ` on the
/// positive side of 0 (or at 0 moving up), `β − s γ` on the negative side.
#[inline(always)]
pub(in crate::identify) fn lane_side(h: f64, a: f64, s: f64, b: f64, g: f64) -> f64 {
    if h > 0.0 || (h == 0.0 && a >= 0.0) {
        b + s * g
    } else {
        b - s * g
    }
}

/// The largest |c| over the lanes, NaN if any is NaN (so no lane takes the series).
#[inline(always)]
pub(in crate::identify) fn largest_abs<const L: usize>(c: &[f64; L]) -> f64 {
    if c.iter().any(|cj| cj.is_nan()) {
        f64::NAN
    } else {
        c.iter().fold(0.0f64, |m, &cj| m.max(cj.abs()))
    }
}

/// Whether every lane, whose |c| is at most `c_max`, is inside the series for a step of
/// `v` (false for NaN).
#[inline(always)]
pub(in crate::identify) fn in_series(c_max: f64, v: f64) -> bool {
    c_max * v < RELAX_SERIES_LIMIT
}

/// Whether a step from `h` to `h1` stayed strictly on one side of 0 (false for NaN).
#[inline(always)]
pub(in crate::identify) fn same_side(h: f64, h1: f64) -> bool {
    h * h1 > 0.0
}

/// `a b + c`, fused into one rounding where `FUSED` (the vector copy, on a CPU with
/// FMA), else a multiply and an add.
#[inline(always)]
pub(in crate::identify) fn mul_add<const FUSED: bool>(a: f64, b: f64, c: f64) -> f64 {
    if FUSED { a.mul_add(b, c) } else { a * b + c }
}

/// One lane's exact step on its side of 0 inside the series: [`side_step`]'s
/// `h (1 − c R) + a R` with `nc = −c`, `R` by [`relax_series`]'s arithmetic on the
/// powers `pw` of v, in multiply-adds.
#[inline(always)]
pub(in crate::identify) fn lane_series_step<const FUSED: bool>(
    h: f64,
    nc: f64,
    sa: f64,
    pw: &[f64; 5],
) -> f64 {
    let r = mul_add::<FUSED>(
        nc,
        mul_add::<FUSED>(
            nc,
            mul_add::<FUSED>(nc, mul_add::<FUSED>(nc, pw[4], pw[3]), pw[2]),
            pw[1],
        ),
        pw[0],
    );
    mul_add::<FUSED>(h, mul_add::<FUSED>(nc, r, 1.0), sa * r)
}

/// One sample for lanes of which some are outside the series or reach or cross 0: each
/// lane takes its own route, so its bits do not depend on the lanes beside it. A lane
/// inside the series that stays on its side keeps [`lane_series_step`]'s result; any
/// other takes `exact_step_n1` and re-derives its side. (So a lane pass agrees with the
/// serial step to rounding, not bit for bit: the series is arranged differently.) Out of line and by value, so the
/// lock-step loop keeps its lanes in registers. Returns the new largest |c|.
#[cold]
#[inline(never)]
pub(in crate::identify) fn lanes_general_step<const L: usize, const FUSED: bool>(
    h: &mut [f64; L],
    nc: &mut [f64; L],
    (sa, a, b, g): (&[f64; L], &[f64; L], &[f64; L], &[f64; L]),
    s: f64,
    (v, pw): (f64, &[f64; 5]),
    du: f64,
) -> f64 {
    if du == 0.0 {
        return largest_abs(nc);
    }
    for j in 0..L {
        if (nc[j] * v).abs() < RELAX_SERIES_LIMIT {
            let h1 = lane_series_step::<FUSED>(h[j], nc[j], sa[j], pw);
            if h[j] * h1 > 0.0 {
                h[j] = h1;
                continue;
            }
        }
        h[j] = exact_step_n1(a[j], b[j], g[j], h[j], du);
        nc[j] = -lane_side(h[j], sa[j], s, b[j], g[j]);
    }
    largest_abs(nc)
}

/// The instruction set [`BoucWenProblem::rmse_lanes_n1`] runs on here: `"avx2+fma"`
/// where the CPU has them, else `"baseline"`.
pub fn lanes_instruction_set() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    if pulp::x86::V3::try_new().is_some() {
        return "avx2+fma";
    }
    "baseline"
}
