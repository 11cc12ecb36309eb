//! Two `f64` lanes in one SSE2 register on x86-64 (baseline there, so no run-time
//! detection is needed; `safe_arch` keeps the intrinsics' `unsafe` inside itself) and
//! as a plain pair elsewhere. Issue 18: the simulated stage's plant steps both axes at
//! once in these (lane 0 X, lane 1 Y), from code written once over [`Lanes`] whose
//! `f64` instance is one axis; the safety detector runs a band's two filters in them.
//!
//! Every operation gives, lane by lane, the bits its scalar counterpart gives:
//! IEEE add, subtract, multiply and divide are exact-rounded in both, nothing is fused,
//! and [`F2::clamp`] is the `if x < lo { lo } else if x > hi { hi } else { x }` of the
//! scalar model, signed zeros and NaN included.

#[cfg(target_arch = "x86_64")]
use safe_arch::{
    add_m128d, bitand_m128d, bitandnot_m128d, bitor_m128d, bitxor_m128d, cmp_gt_mask_m128d,
    cmp_lt_mask_m128d, div_m128d, m128d, max_m128d, min_m128d, move_mask_m128d, mul_m128d,
    set_splat_m128d, sub_m128d,
};
use std::ops::{Add, Div, Mul, Sub};

/// Two lanes of `f64`.
#[cfg(target_arch = "x86_64")]
#[derive(Debug, Clone, Copy)]
pub(crate) struct F2(m128d);

/// Two lanes of `f64`.
#[cfg(not(target_arch = "x86_64"))]
#[derive(Debug, Clone, Copy)]
pub(crate) struct F2([f64; 2]);

/// A lane-wise comparison's result: all bits set in a lane where it held.
#[cfg(target_arch = "x86_64")]
#[derive(Debug, Clone, Copy)]
pub(crate) struct M2(m128d);

/// A lane-wise comparison's result.
#[cfg(not(target_arch = "x86_64"))]
#[derive(Debug, Clone, Copy)]
pub(crate) struct M2([bool; 2]);

#[cfg(target_arch = "x86_64")]
impl F2 {
    /// Both lanes `v`.
    #[inline(always)]
    pub(crate) fn splat(v: f64) -> Self {
        Self(set_splat_m128d(v))
    }

    /// Lane 0 `v[0]`, lane 1 `v[1]`.
    #[inline(always)]
    pub(crate) fn new(v: [f64; 2]) -> Self {
        Self(m128d::from_array(v))
    }

    /// The lanes as an array.
    #[inline(always)]
    pub(crate) fn get(self) -> [f64; 2] {
        self.0.to_array()
    }

    /// `|x|` per lane (the sign bit cleared, as `f64::abs`).
    #[inline(always)]
    pub(crate) fn abs(self) -> Self {
        Self(bitandnot_m128d(set_splat_m128d(-0.0), self.0))
    }

    /// `x` with its sign bit flipped where `signs`' is set (`signs` holds ±0).
    #[inline(always)]
    pub(crate) fn xor_sign(self, signs: Self) -> Self {
        Self(bitxor_m128d(self.0, signs.0))
    }

    /// `if a < b { a } else { b }` per lane.
    #[inline(always)]
    pub(crate) fn min(self, other: Self) -> Self {
        Self(min_m128d(self.0, other.0))
    }

    /// `if x < lo { lo } else if x > hi { hi } else { x }` per lane (for `lo ≤ hi`).
    #[inline(always)]
    pub(crate) fn clamp(self, lo: Self, hi: Self) -> Self {
        // MAXPD a, b gives `a > b ? a : b` and MINPD `a < b ? a : b`: with the bound
        // first, an equal or NaN x comes back as it is.
        Self(min_m128d(hi.0, max_m128d(lo.0, self.0)))
    }

    /// Lanes where `self < other`.
    #[inline(always)]
    pub(crate) fn lt(self, other: Self) -> M2 {
        M2(cmp_lt_mask_m128d(self.0, other.0))
    }

    /// Lanes where `self > other`.
    #[inline(always)]
    pub(crate) fn gt(self, other: Self) -> M2 {
        M2(cmp_gt_mask_m128d(self.0, other.0))
    }
}

#[cfg(target_arch = "x86_64")]
impl M2 {
    /// `if m { a } else { b }` per lane.
    #[inline(always)]
    pub(crate) fn select(self, a: F2, b: F2) -> F2 {
        F2(bitor_m128d(
            bitand_m128d(self.0, a.0),
            bitandnot_m128d(self.0, b.0),
        ))
    }

    /// Both conditions.
    #[inline(always)]
    pub(crate) fn and(self, other: Self) -> Self {
        Self(bitand_m128d(self.0, other.0))
    }

    /// Whether it held in both lanes.
    #[inline(always)]
    pub(crate) fn all(self) -> bool {
        move_mask_m128d(self.0) == 0b11
    }

    /// −0 where it did not hold, +0 where it did: a sign to flip values with.
    #[inline(always)]
    pub(crate) fn sign_unless(self) -> F2 {
        F2(bitandnot_m128d(self.0, set_splat_m128d(-0.0)))
    }
}

#[cfg(target_arch = "x86_64")]
macro_rules! lane_op {
    ($trait:ident, $method:ident, $intrinsic:ident) => {
        impl $trait for F2 {
            type Output = F2;
            #[inline(always)]
            fn $method(self, other: F2) -> F2 {
                F2($intrinsic(self.0, other.0))
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
lane_op!(Add, add, add_m128d);
#[cfg(target_arch = "x86_64")]
lane_op!(Sub, sub, sub_m128d);
#[cfg(target_arch = "x86_64")]
lane_op!(Mul, mul, mul_m128d);
#[cfg(target_arch = "x86_64")]
lane_op!(Div, div, div_m128d);

#[cfg(not(target_arch = "x86_64"))]
impl F2 {
    /// Both lanes `v`.
    #[inline(always)]
    pub(crate) fn splat(v: f64) -> Self {
        Self([v, v])
    }

    /// Lane 0 `v[0]`, lane 1 `v[1]`.
    #[inline(always)]
    pub(crate) fn new(v: [f64; 2]) -> Self {
        Self(v)
    }

    /// The lanes as an array.
    #[inline(always)]
    pub(crate) fn get(self) -> [f64; 2] {
        self.0
    }

    /// `|x|` per lane.
    #[inline(always)]
    pub(crate) fn abs(self) -> Self {
        Self(self.0.map(f64::abs))
    }

    /// `x` with its sign bit flipped where `signs`' is set (`signs` holds ±0).
    #[inline(always)]
    pub(crate) fn xor_sign(self, signs: Self) -> Self {
        Self(std::array::from_fn(|j| {
            f64::from_bits(self.0[j].to_bits() ^ signs.0[j].to_bits())
        }))
    }

    /// `if a < b { a } else { b }` per lane.
    #[inline(always)]
    pub(crate) fn min(self, other: Self) -> Self {
        Self(std::array::from_fn(|j| {
            if self.0[j] < other.0[j] {
                self.0[j]
            } else {
                other.0[j]
            }
        }))
    }

    /// `if x < lo { lo } else if x > hi { hi } else { x }` per lane.
    #[inline(always)]
    pub(crate) fn clamp(self, lo: Self, hi: Self) -> Self {
        Self(std::array::from_fn(|j| {
            let x = self.0[j];
            if x < lo.0[j] {
                lo.0[j]
            } else if x > hi.0[j] {
                hi.0[j]
            } else {
                x
            }
        }))
    }

    /// Lanes where `self < other`.
    #[inline(always)]
    pub(crate) fn lt(self, other: Self) -> M2 {
        M2(std::array::from_fn(|j| self.0[j] < other.0[j]))
    }

    /// Lanes where `self > other`.
    #[inline(always)]
    pub(crate) fn gt(self, other: Self) -> M2 {
        M2(std::array::from_fn(|j| self.0[j] > other.0[j]))
    }
}

#[cfg(not(target_arch = "x86_64"))]
impl M2 {
    /// `if m { a } else { b }` per lane.
    #[inline(always)]
    pub(crate) fn select(self, a: F2, b: F2) -> F2 {
        F2(std::array::from_fn(
            |j| if self.0[j] { a.0[j] } else { b.0[j] },
        ))
    }

    /// Both conditions.
    #[inline(always)]
    pub(crate) fn and(self, other: Self) -> Self {
        Self([self.0[0] && other.0[0], self.0[1] && other.0[1]])
    }

    /// Whether it held in both lanes.
    #[inline(always)]
    pub(crate) fn all(self) -> bool {
        self.0[0] && self.0[1]
    }

    /// −0 where it did not hold, +0 where it did: a sign to flip values with.
    #[inline(always)]
    pub(crate) fn sign_unless(self) -> F2 {
        F2(self.0.map(|m| if m { 0.0 } else { -0.0 }))
    }
}

#[cfg(not(target_arch = "x86_64"))]
macro_rules! lane_op {
    ($trait:ident, $method:ident, $op:tt) => {
        impl $trait for F2 {
            type Output = F2;
            #[inline(always)]
            fn $method(self, other: F2) -> F2 {
                F2([self.0[0] $op other.0[0], self.0[1] $op other.0[1]])
            }
        }
    };
}

#[cfg(not(target_arch = "x86_64"))]
lane_op!(Add, add, +);
#[cfg(not(target_arch = "x86_64"))]
lane_op!(Sub, sub, -);
#[cfg(not(target_arch = "x86_64"))]
lane_op!(Mul, mul, *);
#[cfg(not(target_arch = "x86_64"))]
lane_op!(Div, div, /);

impl F2 {
    /// Lane `j`.
    #[inline(always)]
    pub(crate) fn lane(self, j: usize) -> f64 {
        self.get()[j]
    }
}

/// What the plant's step needs of its lanes: one axis ([`f64`], the reference its test
/// compares against) or both ([`F2`]), with the same arithmetic.
pub(crate) trait Lanes:
    Copy
    + std::fmt::Debug
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
{
    /// A comparison's result per lane.
    type Mask: Copy;
    /// How many lanes.
    const WIDTH: usize;
    /// Every lane `v`.
    fn splat(v: f64) -> Self;
    /// Lane `j` is `f(j)`.
    fn from_fn(f: impl FnMut(usize) -> f64) -> Self;
    /// Lane `j`.
    fn lane(self, j: usize) -> f64;
    /// `|x|`.
    fn abs(self) -> Self;
    /// The sign bit flipped where `signs` has it set.
    fn xor_sign(self, signs: Self) -> Self;
    /// `if a < b { a } else { b }`.
    fn min(self, other: Self) -> Self;
    /// `if x < lo { lo } else if x > hi { hi } else { x }`.
    fn clamp(self, lo: Self, hi: Self) -> Self;
    /// `self < other`.
    fn lt(self, other: Self) -> Self::Mask;
    /// `self > other`.
    fn gt(self, other: Self) -> Self::Mask;
    /// `if m { a } else { b }`.
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;
    /// Both.
    fn and(a: Self::Mask, b: Self::Mask) -> Self::Mask;
    /// Whether `m` holds in every lane.
    fn all(m: Self::Mask) -> bool;
    /// −0 where `m` does not hold, +0 where it does.
    fn sign_unless(m: Self::Mask) -> Self;
}

impl Lanes for F2 {
    type Mask = M2;
    const WIDTH: usize = 2;
    #[inline(always)]
    fn splat(v: f64) -> Self {
        F2::splat(v)
    }
    #[inline(always)]
    fn from_fn(mut f: impl FnMut(usize) -> f64) -> Self {
        F2::new([f(0), f(1)])
    }
    #[inline(always)]
    fn lane(self, j: usize) -> f64 {
        F2::lane(self, j)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        F2::abs(self)
    }
    #[inline(always)]
    fn xor_sign(self, signs: Self) -> Self {
        F2::xor_sign(self, signs)
    }
    #[inline(always)]
    fn min(self, other: Self) -> Self {
        F2::min(self, other)
    }
    #[inline(always)]
    fn clamp(self, lo: Self, hi: Self) -> Self {
        F2::clamp(self, lo, hi)
    }
    #[inline(always)]
    fn lt(self, other: Self) -> M2 {
        F2::lt(self, other)
    }
    #[inline(always)]
    fn gt(self, other: Self) -> M2 {
        F2::gt(self, other)
    }
    #[inline(always)]
    fn select(m: M2, a: Self, b: Self) -> Self {
        m.select(a, b)
    }
    #[inline(always)]
    fn and(a: M2, b: M2) -> M2 {
        a.and(b)
    }
    #[inline(always)]
    fn all(m: M2) -> bool {
        m.all()
    }
    #[inline(always)]
    fn sign_unless(m: M2) -> Self {
        m.sign_unless()
    }
}

impl Lanes for f64 {
    type Mask = bool;
    const WIDTH: usize = 1;
    #[inline(always)]
    fn splat(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn from_fn(mut f: impl FnMut(usize) -> f64) -> Self {
        f(0)
    }
    #[inline(always)]
    fn lane(self, _: usize) -> f64 {
        self
    }
    #[inline(always)]
    fn abs(self) -> Self {
        f64::abs(self)
    }
    #[inline(always)]
    fn xor_sign(self, signs: Self) -> Self {
        f64::from_bits(self.to_bits() ^ signs.to_bits())
    }
    #[inline(always)]
    fn min(self, other: Self) -> Self {
        if self < other { self } else { other }
    }
    #[inline(always)]
    fn clamp(self, lo: Self, hi: Self) -> Self {
        if self < lo {
            lo
        } else if self > hi {
            hi
        } else {
            self
        }
    }
    #[inline(always)]
    fn lt(self, other: Self) -> bool {
        self < other
    }
    #[inline(always)]
    fn gt(self, other: Self) -> bool {
        self > other
    }
    #[inline(always)]
    fn select(m: bool, a: Self, b: Self) -> Self {
        if m { a } else { b }
    }
    #[inline(always)]
    fn and(a: bool, b: bool) -> bool {
        a && b
    }
    #[inline(always)]
    fn all(m: bool) -> bool {
        m
    }
    #[inline(always)]
    fn sign_unless(m: bool) -> Self {
        if m { 0.0 } else { -0.0 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lanes give the scalar model's bits, on the values where vector instructions
    /// most easily differ from it: signed zeros, NaN, infinities and equal bounds.
    #[test]
    fn every_lane_operation_gives_the_scalar_bits() {
        let values = [
            0.0,
            -0.0,
            1.5,
            -2.25,
            150.0,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e-300,
            -7.0e12,
        ];
        let scalar_clamp = |x: f64, lo: f64, hi: f64| {
            if x < lo {
                lo
            } else if x > hi {
                hi
            } else {
                x
            }
        };
        let same = |a: f64, b: f64| a.to_bits() == b.to_bits();
        for &a in &values {
            for &b in &values {
                let (x, y) = (F2::new([a, b]), F2::new([b, a]));
                let pairs = [(a, b), (b, a)];
                for j in 0..2 {
                    let (p, q) = pairs[j];
                    assert!(same((x + y).lane(j), p + q), "{p} + {q}");
                    assert!(same((x - y).lane(j), p - q), "{p} - {q}");
                    assert!(same((x * y).lane(j), p * q), "{p} * {q}");
                    assert!(same((x / y).lane(j), p / q), "{p} / {q}");
                    assert!(same(x.abs().lane(j), p.abs()), "|{p}|");
                    assert!(same(x.min(y).lane(j), Lanes::min(p, q)), "min {p} {q}");
                    assert!(same(x.min(y).lane(j), if p < q { p } else { q }));
                    let signs = F2::new([-0.0, 0.0]);
                    let flipped = if j == 0 { -p } else { p };
                    assert!(same(x.xor_sign(signs).lane(j), flipped), "±{p}");
                    let pick = |m: M2| m.select(F2::splat(1.0), F2::splat(0.0)).lane(j) == 1.0;
                    assert_eq!(pick(x.lt(y)), p < q, "{p} < {q}");
                    assert_eq!(pick(x.gt(y)), p > q, "{p} > {q}");
                    assert!(!pick(x.lt(y).and(x.gt(y))));
                    let sign = x.gt(y).sign_unless().lane(j);
                    assert!(same(sign, if p > q { 0.0 } else { -0.0 }), "sign {p} > {q}");
                    assert_eq!(pick(y.gt(x).and(y.gt(x))), q > p);
                }
                for (lo, hi) in [(0.0, 150.0), (-0.0, 0.0), (0.0, 0.0), (-2.25, 1.5)] {
                    let c = x.clamp(F2::splat(lo), F2::splat(hi));
                    assert!(same(c.lane(0), scalar_clamp(a, lo, hi)), "clamp {a}");
                    assert!(same(c.lane(1), scalar_clamp(b, lo, hi)), "clamp {b}");
                }
            }
        }
        assert!(F2::splat(1.0).lt(F2::new([2.0, 3.0])).all());
        assert!(!F2::splat(1.0).lt(F2::new([2.0, 0.0])).all());
    }
}
