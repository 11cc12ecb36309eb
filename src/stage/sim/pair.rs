//! Both axes' models in two lanes: every state and coefficient of [`AxisModel`] as a
//! `[X, Y]` pair, stepped together so the compiler can put the two axes in one vector
//! register (issue 18: the plant was 80 % of the closed loop's time).
//!
//! The arithmetic is [`AxisModel::step`]'s, operation for operation and in the same
//! order (Rust does not fuse or reorder floating-point operations), so a pair gives the
//! bits the two axes gave one at a time; a test holds them to that. The exact Bouc–Wen
//! step runs branch-free in both lanes while both stay inside the relaxation's series
//! and on their side of h = 0; a lane that leaves either takes `exact_step_n1` itself.

use super::AxisModel;
use crate::filters::flush_tiny;
use crate::hysteresis::bouc_wen::{RELAX_SERIES_LIMIT, side_step};
use crate::hysteresis::{BoucWenParams, exact_step_n1};

/// The creep chain's longest length (the configuration allows up to 8 decades).
pub(super) const MAX_CREEP: usize = 8;

/// `f64::clamp` without its check that `lo ≤ hi` (the configuration guarantees it),
/// so the two lanes compile to selects: the same value for every input.
#[inline(always)]
fn clamp(x: f64, lo: f64, hi: f64) -> f64 {
    if x < lo {
        lo
    } else if x > hi {
        hi
    } else {
        x
    }
}

/// One second-order section per lane, direct form I (as [`crate::filters::Biquad`]).
#[derive(Debug, Clone, Copy, Default)]
struct BiquadPair {
    b0: [f64; 2],
    b1: [f64; 2],
    b2: [f64; 2],
    a1: [f64; 2],
    a2: [f64; 2],
    x1: [f64; 2],
    x2: [f64; 2],
    y1: [f64; 2],
    y2: [f64; 2],
}

impl BiquadPair {
    fn of(x: &crate::filters::Biquad, y: &crate::filters::Biquad) -> Self {
        let (cx, cy) = (x.coefficients(), y.coefficients());
        let (sx, sy) = (x.state(), y.state());
        Self {
            b0: [cx[0], cy[0]],
            b1: [cx[1], cy[1]],
            b2: [cx[2], cy[2]],
            a1: [cx[3], cy[3]],
            a2: [cx[4], cy[4]],
            x1: [sx[0], sy[0]],
            x2: [sx[1], sy[1]],
            y1: [sx[2], sy[2]],
            y2: [sx[3], sy[3]],
        }
    }

    #[inline(always)]
    fn step(&mut self, x: [f64; 2]) -> [f64; 2] {
        let mut y = [0.0; 2];
        for j in 0..2 {
            y[j] = self.b0[j] * x[j] + self.b1[j] * self.x1[j] + self.b2[j] * self.x2[j]
                - self.a1[j] * self.y1[j]
                - self.a2[j] * self.y2[j];
        }
        self.x2 = self.x1;
        self.x1 = x;
        self.y2 = self.y1;
        self.y1 = y;
        y
    }

    fn flush(&mut self) {
        for v in [&mut self.x1, &mut self.x2, &mut self.y1, &mut self.y2] {
            *v = v.map(flush_tiny);
        }
    }
}

/// Both axes' models, lane 0 X and lane 1 Y.
#[derive(Debug, Clone, Copy)]
pub(super) struct AxisPair {
    min_v: [f64; 2],
    max_v: [f64; 2],
    slew_v_per_sample: [f64; 2],
    noise_gain_um: [f64; 2],
    cmd_v: [f64; 2],
    amp_a: [f64; 2],
    amp_y: [f64; 2],
    bw: [BoucWenParams; 2],
    k: [f64; 2],
    alpha: [f64; 2],
    beta: [f64; 2],
    gamma: [f64; 2],
    /// Both axes have n = 1 (the exact step; else each lane takes `h_next`).
    exact_n1: bool,
    quadratic: [f64; 2],
    rate_gain: [f64; 2],
    inv_rate_corner: [f64; 2],
    level_slope: [f64; 2],
    inv_max_v: [f64; 2],
    rate_a: [f64; 2],
    rate_y: [f64; 2],
    u_prev_v: [f64; 2],
    h_um: [f64; 2],
    creep_weight: [f64; 2],
    /// Creep lags per lane; a lane with fewer decades than the other has lags with a = 0
    /// and y = 0 past its own, which add exactly 0.
    creep_a: [[f64; 2]; MAX_CREEP],
    creep_y: [[f64; 2]; MAX_CREEP],
    creep_len: usize,
    x_rest_um: [f64; 2],
    own: BiquadPair,
    rot: BiquadPair,
    rot_share: [f64; 2],
    sample_rate_hz: f64,
}

impl AxisPair {
    /// The pair of two axis models (their states as they are).
    pub(super) fn of(x: &AxisModel, y: &AxisModel) -> Self {
        let m = [x, y];
        let each = |f: fn(&AxisModel) -> f64| [f(x), f(y)];
        let creep_len = x.creep.len().max(y.creep.len()).min(MAX_CREEP);
        let mut creep_a = [[0.0; 2]; MAX_CREEP];
        let mut creep_y = [[0.0; 2]; MAX_CREEP];
        for (j, axis) in m.iter().enumerate() {
            for (i, c) in axis.creep.iter().take(MAX_CREEP).enumerate() {
                creep_a[i][j] = c.coefficient();
                creep_y[i][j] = c.value();
            }
        }
        Self {
            min_v: each(|a| a.min_v),
            max_v: each(|a| a.max_v),
            slew_v_per_sample: each(|a| a.slew_v_per_sample),
            noise_gain_um: each(|a| a.small_signal_um_per_v * a.noise_v_rms),
            cmd_v: each(|a| a.cmd_v),
            amp_a: each(|a| a.amp.coefficient()),
            amp_y: each(|a| a.amp.value()),
            bw: [x.bw, y.bw],
            k: each(|a| a.bw.k_um_per_v),
            alpha: each(|a| a.bw.alpha_um_per_v),
            beta: each(|a| a.bw.beta_per_v),
            gamma: each(|a| a.bw.gamma_per_v),
            exact_n1: x.bw.n == 1.0 && y.bw.n == 1.0,
            quadratic: each(|a| a.quadratic_um_per_v2),
            rate_gain: each(|a| a.rate_gain),
            inv_rate_corner: each(|a| a.inv_rate_corner_s_per_v),
            level_slope: each(|a| a.alpha_level_slope),
            inv_max_v: each(|a| a.inv_max_v),
            rate_a: each(|a| a.rate.coefficient()),
            rate_y: each(|a| a.rate.value()),
            u_prev_v: each(|a| a.u_prev_v),
            h_um: each(|a| a.h_um),
            creep_weight: each(|a| a.creep_weight),
            creep_a,
            creep_y,
            creep_len,
            x_rest_um: each(|a| a.x_rest_um),
            own: BiquadPair::of(&x.own_mode, &y.own_mode),
            rot: BiquadPair::of(&x.rot_mode, &y.rot_mode),
            rot_share: each(|a| a.rot_share),
            sample_rate_hz: x.sample_rate_hz,
        }
    }

    /// `samples` plant samples for both axes at one command, the first being the
    /// stage's sample `first_sample` (whose clock decides the flushes), with the
    /// amplifiers' standard normal draws from `noise`; returns the last sample's
    /// displacements ([`Self::step`]).
    ///
    /// The loop runs on a copy held in locals, so its states stay in registers: in
    /// place, every call the loop might make (the noise's rare slow path, the exact
    /// step's crossing branch) made the compiler keep them in memory (issue 18).
    #[inline(always)]
    pub(super) fn run(
        &mut self,
        command_v: [f64; 2],
        samples: usize,
        first_sample: u64,
        mut noise: impl FnMut() -> [f64; 2],
    ) -> [f64; 2] {
        let pair = self;
        let mut out = [0.0; 2];
        for i in 0..samples as u64 {
            if (first_sample + i) % 64 == 63 {
                pair.flush();
            }
            out = pair.step(command_v, noise());
        }
        out
    }

    /// One plant sample for both axes: command voltages and the amplifiers' standard
    /// normal draws in, each axis's mechanical displacement out ([`AxisModel::step`]).
    #[inline(always)]
    pub(super) fn step(&mut self, command_v: [f64; 2], amp_noise: [f64; 2]) -> [f64; 2] {
        let mut u = [0.0; 2];
        let mut du = [0.0; 2];
        let mut alpha = [0.0; 2];
        for j in 0..2 {
            let target = clamp(command_v[j], self.min_v[j], self.max_v[j]);
            self.cmd_v[j] += clamp(
                target - self.cmd_v[j],
                -self.slew_v_per_sample[j],
                self.slew_v_per_sample[j],
            );
            self.amp_y[j] += self.amp_a[j] * (self.cmd_v[j] - self.amp_y[j]);
            u[j] = clamp(self.amp_y[j], self.min_v[j], self.max_v[j]);
            du[j] = u[j] - self.u_prev_v[j];
            self.u_prev_v[j] = u[j];
            self.rate_y[j] += self.rate_a[j] * (du[j] * self.sample_rate_hz - self.rate_y[j]);
            let r = self.rate_y[j].abs() * self.inv_rate_corner[j];
            let rate_factor = 1.0 + self.rate_gain[j] * r / (1.0 + r);
            let level_factor = 1.0 + self.level_slope[j] * (2.0 * u[j] * self.inv_max_v[j] - 1.0);
            alpha[j] = self.alpha[j] * rate_factor * level_factor;
        }
        self.h_um = if self.exact_n1 {
            self.exact_step(alpha, du)
        } else {
            std::array::from_fn(|j| {
                BoucWenParams {
                    alpha_um_per_v: alpha[j],
                    ..self.bw[j]
                }
                .h_next(self.h_um[j], du[j])
            })
        };
        let mut x_qs = [0.0; 2];
        let mut creep_in = [0.0; 2];
        for j in 0..2 {
            let x_inst = self.k[j] * u[j] + self.quadratic[j] * u[j] * u[j] + self.h_um[j];
            creep_in[j] = self.creep_weight[j] * x_inst;
            x_qs[j] = x_inst - self.x_rest_um[j];
        }
        for i in 0..self.creep_len {
            for j in 0..2 {
                let c = &mut self.creep_y[i][j];
                *c += self.creep_a[i][j] * (creep_in[j] - *c);
                x_qs[j] += *c;
            }
        }
        for j in 0..2 {
            x_qs[j] += self.noise_gain_um[j] * amp_noise[j];
        }
        let own = self.own.step(x_qs);
        let rot = self.rot.step(x_qs);
        std::array::from_fn(|j| (1.0 - self.rot_share[j]) * own[j] + self.rot_share[j] * rot[j])
    }

    /// [`exact_step_n1`] in both lanes: branch-free while both are inside the series and
    /// stay on their side of 0, else lane by lane.
    #[inline(always)]
    fn exact_step(&self, alpha: [f64; 2], du: [f64; 2]) -> [f64; 2] {
        const THIRD: f64 = 1.0 / 3.0;
        let h = self.h_um;
        let mut h1 = [0.0; 2];
        let mut fast = true;
        for j in 0..2 {
            let (s, v) = if du[j] > 0.0 {
                (1.0, du[j])
            } else {
                (-1.0, -du[j])
            };
            let a = s * alpha[j];
            let pos = h[j] > 0.0 || (h[j] == 0.0 && a >= 0.0);
            let sg = s * self.gamma[j];
            let c = if pos {
                self.beta[j] + sg
            } else {
                self.beta[j] - sg
            };
            // `relax`'s series, written out as it is there.
            let x = c * v;
            let r = v * (1.0 - 0.5 * x * (1.0 - THIRD * x * (1.0 - 0.25 * x * (1.0 - 0.2 * x))));
            let stepped = side_step(h[j], a, c, r);
            fast &= x.abs() < RELAX_SERIES_LIMIT && h[j] * stepped >= 0.0;
            // A pause leaves h as it is (exactly: −0 stays −0).
            h1[j] = if du[j] == 0.0 { h[j] } else { stepped };
        }
        if fast {
            return h1;
        }
        std::array::from_fn(|j| exact_step_n1(alpha[j], self.beta[j], self.gamma[j], h[j], du[j]))
    }

    /// Flushes vanishing filter states to zero (no subnormal arithmetic at rest).
    #[inline(always)]
    fn flush(&mut self) {
        self.amp_y = self.amp_y.map(flush_tiny);
        self.rate_y = self.rate_y.map(flush_tiny);
        for c in &mut self.creep_y[..self.creep_len] {
            *c = c.map(flush_tiny);
        }
        self.own.flush();
        self.rot.flush();
        self.h_um = self.h_um.map(flush_tiny);
    }

    /// The voltage lane `j`'s amplifier applies, V.
    pub(super) fn applied_v(&self, j: usize) -> f64 {
        self.amp_y[j].clamp(self.min_v[j], self.max_v[j])
    }

    /// Whether lane `j`'s states are finite.
    pub(super) fn is_finite(&self, j: usize) -> bool {
        self.h_um[j].is_finite()
            && self.amp_y[j].is_finite()
            && self.creep_y[..self.creep_len]
                .iter()
                .all(|c| c[j].is_finite())
    }

    /// Lane `j`'s Bouc–Wen parameters (with the derived k).
    pub(super) fn bouc_wen(&self, j: usize) -> BoucWenParams {
        self.bw[j]
    }

    /// Puts lane `j`'s command and amplifier at 0 V.
    pub(super) fn zero_amplifier(&mut self, j: usize) {
        self.cmd_v[j] = 0.0;
        self.amp_y[j] = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::sim::SimStageConfig;

    /// Drives a pair and the two axis models one at a time with the same commands and
    /// noise, and requires the same bits from both at every sample.
    fn same_bits(config: &SimStageConfig, samples: usize) {
        let fs = config.sample_rate_hz;
        let mut x = AxisModel::new(&config.x, &config.rotation_mode, fs);
        let mut y = AxisModel::new(&config.y, &config.rotation_mode, fs);
        let mut pair = AxisPair::of(&x, &y);
        let mut crossings = 0;
        let mut h_prev = pair.h_um;
        for i in 0..samples {
            let t = i as f64 / fs;
            // A slow sweep over the whole range with jumps (slew-limited), pauses and
            // rail clipping, different on each axis.
            let cx = if (i / 3000) % 5 == 4 {
                160.0
            } else {
                75.0 + 80.0 * (2.0 * std::f64::consts::PI * 3.0 * t).sin()
            };
            let cy = if (i / 700) % 3 == 0 {
                20.0
            } else {
                140.0 * ((i / 50) % 2) as f64
            };
            let noise = [
                ((i * 7919) % 1000) as f64 / 500.0 - 1.0,
                ((i * 104_729) % 997) as f64 / 498.5 - 1.0,
            ];
            let both = pair.step([cx, cy], noise);
            let one = [x.step(cx, noise[0]), y.step(cy, noise[1])];
            assert_eq!(both[0].to_bits(), one[0].to_bits(), "x at sample {i}");
            assert_eq!(both[1].to_bits(), one[1].to_bits(), "y at sample {i}");
            assert_eq!(pair.h_um[0].to_bits(), x.h_um.to_bits(), "h_x at {i}");
            assert_eq!(pair.h_um[1].to_bits(), y.h_um.to_bits(), "h_y at {i}");
            crossings += (0..2).filter(|&j| h_prev[j] * pair.h_um[j] < 0.0).count();
            h_prev = pair.h_um;
        }
        assert!(crossings > 0, "the drive never took h across 0");
    }

    #[test]
    fn both_axes_in_two_lanes_give_the_bits_of_each_axis_alone() {
        let config = SimStageConfig::default();
        same_bits(&config, 60_000);
        // Different creep chains (the shorter one padded) and an axis with n ≠ 1.
        let mut other = config.clone();
        other.y.pzt.creep_decades = 2;
        other.x.pzt.n = 1.5;
        same_bits(&other, 20_000);
    }
}
