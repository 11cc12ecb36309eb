//! The plant's sample loop, written once over [`Lanes`]: both axes in the two lanes of
//! an SSE2 register ([`F2`], what the stage runs), or one axis in an `f64` (what its
//! test compares against).
//!
//! It is the model of [`AxisModel`] in a form that costs fewer floating-point
//! operations a sample (issue 18: the plant was most of the closed loop's time, and its
//! loop was bound by the processor's two floating-point ports):
//!
//! - constants folded: the drive-rate filter runs in units of its corner, the level
//!   factor is `α₀ + α₁ u`, the stroke `u (k + q u)`;
//! - the two mechanical modes' bilinear sections share their input and its history
//!   (their numerators are `g (1 + 2z⁻¹ + z⁻²)`), and carry their participation in
//!   their gains;
//! - the exact Bouc–Wen step's side of h = 0 is carried from the last step instead of
//!   being read from h, so h → h is one multiply and one add; a step whose h is not on
//!   that side, that would cross 0, or that leaves the relaxation's series goes lane by
//!   lane through [`exact_step_n1`], which also sets the side anew;
//! - a slower clock of D samples ([`Plant::slow_every`]) carries what varies slowly:
//!   - the creep lags (time constants of 0.1 s and more by default) update once an
//!     interval with the mean of their input over it, each with the exact coefficient
//!     for that interval, `1 − (1 − a)^D`. D is at most a thousandth of the fastest
//!     lag's time constant, so the held creep term differs from a sample-by-sample
//!     chain by a fraction of a nanometre, under the sensor's 2 nm quantum.
//!   - the amplifier's noise is drawn once an interval and held. The amplifier's own
//!     bandwidth limits its noise: D keeps the clock at three times that bandwidth or
//!     more, and each draw has `1/√D` of the white noise's rms, so the noise density
//!     in the band is the same. It also means two normal draws an interval instead of
//!     2D, a quarter of the plant's time before.
//!
//! A test holds this to the model as [`AxisModel::step`] writes it, sample by sample.

use super::AxisModel;
use crate::hysteresis::bouc_wen::RELAX_SERIES_LIMIT;
use crate::hysteresis::{BoucWenParams, exact_step_n1};
use crate::lanes::{F2, Lanes};

/// The creep chain's longest length (the configuration allows up to 8 decades).
pub(super) const MAX_CREEP: usize = 8;

/// The slower clock's interval, at most, in samples.
const MAX_SLOW_EVERY: u32 = 8;

/// Every coefficient of the model, per lane.
#[derive(Debug, Clone, Copy)]
struct Coefficients<L> {
    min_v: L,
    max_v: L,
    slew_v_per_sample: L,
    neg_slew_v_per_sample: L,
    amp_a: L,
    /// The rate filter in units of its corner: `r ← r·keep + input·Δu`.
    rate_keep: L,
    rate_input: L,
    rate_gain: L,
    /// α at 0 V and its slope with the drive: the level asymmetry.
    alpha_0: L,
    alpha_per_v: L,
    beta: L,
    gamma: L,
    k: L,
    quadratic: L,
    /// Each creep lag's coefficient over the update interval (0 past a lane's chain).
    creep_a: [L; MAX_CREEP],
    /// The creep weight over the interval's length: its mean input times the weight.
    creep_input_scale: L,
    /// The displacement at rest, subtracted with the creep term.
    neg_x_rest_um: L,
    /// A standard normal draw's displacement, µm: the small-signal gain times the
    /// held noise's rms.
    noise_gain_um: L,
    /// The two modes: gain (with the participation), a1, a2.
    own: [L; 3],
    rot: [L; 3],
}

/// Every state of the model, per lane.
#[derive(Debug, Clone, Copy)]
struct State<L> {
    cmd_v: L,
    amp_y: L,
    /// The filtered drive rate over its corner.
    rate_r: L,
    h_um: L,
    /// The side of h = 0 the last fast step stayed on: −0 where negative, +0 where
    /// positive (a sign to flip γ and h with).
    side: L,
    /// γ with the side's sign.
    side_gamma: L,
    creep_y: [L; MAX_CREEP],
    /// The sum of the creep input since the last update.
    creep_input_sum: L,
    /// The creep term (with the rest displacement taken off) held since then.
    creep_um: L,
    /// The amplifier's noise held since then, as displacement, µm.
    noise_um: L,
    /// The two together: what the held terms add to each sample, µm.
    held_um: L,
    /// Samples to the slower clock's next tick.
    countdown: u32,
    x1: L,
    x2: L,
    own_y1: L,
    own_y2: L,
    rot_y1: L,
    rot_y2: L,
}

impl<L: Lanes> State<L> {
    /// Flushes vanishing filter states to zero (no subnormal arithmetic at rest), as
    /// [`crate::filters::flush_tiny`] does.
    #[inline(always)]
    fn flush<const N: usize>(&mut self) {
        let flush = |v: &mut L| *v = L::select(v.abs().lt(L::splat(1e-200)), L::splat(0.0), *v);
        for v in [
            &mut self.amp_y,
            &mut self.rate_r,
            &mut self.x1,
            &mut self.x2,
            &mut self.own_y1,
            &mut self.own_y2,
            &mut self.rot_y1,
            &mut self.rot_y2,
            &mut self.h_um,
        ] {
            flush(v);
        }
        for c in &mut self.creep_y[..N] {
            flush(c);
        }
    }
}

/// The model over lanes `L` (see the module's doc).
#[derive(Debug, Clone, Copy)]
pub(super) struct Plant<L> {
    c: Coefficients<L>,
    s: State<L>,
    creep_len: usize,
    /// The slower clock's interval D, samples.
    slow_every: u32,
    bw: [BoucWenParams; 2],
    /// Every lane has n = 1 (the exact step; else each lane takes `h_next`).
    exact_n1: bool,
}

/// Both axes, lane 0 X and lane 1 Y: what the stage runs.
pub(super) type AxisPair = Plant<F2>;

impl<L: Lanes> Plant<L> {
    /// The model of `axes` (one per lane, their states as they are).
    pub(super) fn of(axes: &[&AxisModel]) -> Self {
        assert_eq!(axes.len(), L::WIDTH, "one axis per lane");
        let each = |f: &dyn Fn(&AxisModel) -> f64| L::from_fn(|j| f(axes[j]));
        let creep_len = axes
            .iter()
            .map(|a| a.creep.len())
            .max()
            .unwrap_or(0)
            .min(MAX_CREEP);
        // The slower clock: at most a thousandth of the fastest creep lag's time
        // constant (−1/ln(1 − a) samples), and at least three ticks per period of the
        // amplifier's bandwidth.
        let fastest_a = axes
            .iter()
            .flat_map(|a| a.creep.iter().map(|c| c.coefficient()))
            .fold(0.0, f64::max);
        let creep_limit = if fastest_a > 0.0 {
            -1.0 / (1.0 - fastest_a).ln() / 1000.0
        } else {
            f64::INFINITY
        };
        let noise_limit = axes
            .iter()
            .map(|a| a.sample_rate_hz / (3.0 * a.amp_bandwidth_hz))
            .fold(f64::INFINITY, f64::min);
        let slow_every = (creep_limit.min(noise_limit).floor().max(1.0) as u32).min(MAX_SLOW_EVERY);
        let lag = |j: usize, i: usize| axes[j].creep.get(i);
        let creep_a = std::array::from_fn(|i| {
            L::from_fn(|j| {
                lag(j, i).map_or(0.0, |c| {
                    1.0 - (1.0 - c.coefficient()).powi(slow_every as i32)
                })
            })
        });
        let creep_y: [L; MAX_CREEP] =
            std::array::from_fn(|i| L::from_fn(|j| lag(j, i).map_or(0.0, |c| c.value())));
        let creep_um = L::from_fn(|j| {
            axes[j].creep.iter().map(|c| c.value()).sum::<f64>() - axes[j].x_rest_um
        });
        // A mode's bilinear section: b = g (1, 2, 1), scaled by its participation.
        let section = |j: usize, rot: bool| {
            let a = axes[j];
            let (m, share) = if rot {
                (&a.rot_mode, a.rot_share)
            } else {
                (&a.own_mode, 1.0 - a.rot_share)
            };
            let c = m.coefficients();
            let state = m.state();
            ([share * c[0], c[3], c[4]], state, share)
        };
        let sections =
            |rot: bool| -> [L; 3] { std::array::from_fn(|i| L::from_fn(|j| section(j, rot).0[i])) };
        let history = |rot: bool, i: usize| {
            L::from_fn(|j| {
                let (_, state, share) = section(j, rot);
                if i < 2 { state[i] } else { share * state[i] }
            })
        };
        Self {
            c: Coefficients {
                min_v: each(&|a| a.min_v),
                max_v: each(&|a| a.max_v),
                slew_v_per_sample: each(&|a| a.slew_v_per_sample),
                neg_slew_v_per_sample: each(&|a| -a.slew_v_per_sample),
                amp_a: each(&|a| a.amp.coefficient()),
                rate_keep: each(&|a| 1.0 - a.rate.coefficient()),
                rate_input: each(&|a| {
                    a.rate.coefficient() * a.sample_rate_hz * a.inv_rate_corner_s_per_v
                }),
                rate_gain: each(&|a| a.rate_gain),
                alpha_0: each(&|a| a.bw.alpha_um_per_v * (1.0 - a.alpha_level_slope)),
                alpha_per_v: each(&|a| {
                    a.bw.alpha_um_per_v * 2.0 * a.alpha_level_slope * a.inv_max_v
                }),
                beta: each(&|a| a.bw.beta_per_v),
                gamma: each(&|a| a.bw.gamma_per_v),
                k: each(&|a| a.bw.k_um_per_v),
                quadratic: each(&|a| a.quadratic_um_per_v2),
                creep_a,
                creep_input_scale: each(&|a| a.creep_weight / f64::from(slow_every)),
                neg_x_rest_um: each(&|a| -a.x_rest_um),
                noise_gain_um: each(&|a| {
                    a.small_signal_um_per_v * a.noise_v_rms / f64::from(slow_every).sqrt()
                }),
                own: sections(false),
                rot: sections(true),
            },
            s: State {
                cmd_v: each(&|a| a.cmd_v),
                amp_y: each(&|a| a.amp.value()),
                rate_r: each(&|a| a.rate.value() * a.inv_rate_corner_s_per_v),
                h_um: each(&|a| a.h_um),
                side: each(&|a| if a.h_um < 0.0 { -0.0 } else { 0.0 }),
                side_gamma: each(&|a| {
                    if a.h_um < 0.0 {
                        -a.bw.gamma_per_v
                    } else {
                        a.bw.gamma_per_v
                    }
                }),
                creep_y,
                creep_input_sum: L::splat(0.0),
                creep_um,
                noise_um: L::splat(0.0),
                held_um: creep_um,
                countdown: 0,
                // Both sections have the same input, so its history is the own mode's.
                x1: history(false, 0),
                x2: history(false, 1),
                own_y1: history(false, 2),
                own_y2: history(false, 3),
                rot_y1: history(true, 2),
                rot_y2: history(true, 3),
            },
            creep_len,
            slow_every,
            bw: std::array::from_fn(|j| axes[j.min(axes.len() - 1)].bw),
            exact_n1: axes.iter().all(|a| a.bw.n == 1.0),
        }
    }

    /// `samples` plant samples at one command, the first being the stage's sample
    /// `first_sample` (whose clock decides the flushes), with the amplifiers' standard
    /// normal draws from `noise`, one per tick of the slower clock in order; returns the
    /// last sample's displacements (0 for no samples).
    ///
    /// The loop is compiled for the creep chain's length and runs on the states held in
    /// locals, between the slower clock's ticks: a call inside it would force every
    /// state out of the registers (issue 18).
    #[inline(always)]
    pub(super) fn run(
        &mut self,
        command_v: L,
        samples: usize,
        first_sample: u64,
        noise: impl FnMut() -> L,
    ) -> L {
        match self.creep_len {
            0 => self.run_with::<0>(command_v, samples, first_sample, noise),
            1 => self.run_with::<1>(command_v, samples, first_sample, noise),
            2 => self.run_with::<2>(command_v, samples, first_sample, noise),
            3 => self.run_with::<3>(command_v, samples, first_sample, noise),
            4 => self.run_with::<4>(command_v, samples, first_sample, noise),
            5 => self.run_with::<5>(command_v, samples, first_sample, noise),
            6 => self.run_with::<6>(command_v, samples, first_sample, noise),
            7 => self.run_with::<7>(command_v, samples, first_sample, noise),
            _ => self.run_with::<MAX_CREEP>(command_v, samples, first_sample, noise),
        }
    }

    #[inline(always)]
    fn run_with<const N: usize>(
        &mut self,
        command_v: L,
        samples: usize,
        first_sample: u64,
        mut noise: impl FnMut() -> L,
    ) -> L {
        let Self {
            c,
            s: stored,
            slow_every,
            bw,
            exact_n1,
            ..
        } = self;
        let s = stored;
        let target = command_v.clamp(c.min_v, c.max_v);
        let mut out = L::splat(0.0);
        let mut done = 0;
        while done < samples {
            if s.countdown == 0 {
                // The interval's start: its noise.
                s.noise_um = c.noise_gain_um * noise();
                s.held_um = s.creep_um + s.noise_um;
                s.countdown = *slow_every;
            }
            let n = (samples - done).min(s.countdown as usize);
            for i in done..done + n {
                if (first_sample + i as u64) % 64 == 63 {
                    s.flush::<N>();
                }
                out = step::<L, N>(c, s, target, *exact_n1, bw);
            }
            done += n;
        }
        out
    }

    /// The voltage lane `j`'s amplifier applies, V.
    pub(super) fn applied_v(&self, j: usize) -> f64 {
        self.s
            .amp_y
            .lane(j)
            .clamp(self.c.min_v.lane(j), self.c.max_v.lane(j))
    }

    /// The first lane whose states are not finite, if any: in one pass, since the stage
    /// asks after every block (x·0 is ±0 for a finite x and NaN for any other).
    #[inline(always)]
    pub(super) fn diverged_lane(&self) -> Option<usize> {
        let s = &self.s;
        let zero = L::splat(0.0);
        let sum =
            s.h_um * zero + s.amp_y * zero + s.creep_um * zero + s.own_y1 * zero + s.rot_y1 * zero;
        let finite = sum.abs().lt(L::splat(1.0));
        if L::all(finite) {
            return None;
        }
        let flags = L::select(finite, L::splat(1.0), zero);
        (0..L::WIDTH).find(|&j| flags.lane(j) != 1.0)
    }

    /// Lane `j`'s Bouc–Wen parameters (with the derived k).
    pub(super) fn bouc_wen(&self, j: usize) -> BoucWenParams {
        self.bw[j]
    }

    /// Puts lane `j`'s command and amplifier at 0 V.
    pub(super) fn zero_amplifier(&mut self, j: usize) {
        let zero_at = |v: L| L::from_fn(|i| if i == j { 0.0 } else { v.lane(i) });
        self.s.cmd_v = zero_at(self.s.cmd_v);
        self.s.amp_y = zero_at(self.s.amp_y);
    }

    /// Lane `j`'s hysteresis state, µm.
    #[cfg(test)]
    fn h_um(&self, j: usize) -> f64 {
        self.s.h_um.lane(j)
    }
}

/// The end of the slower clock's interval: the creep lags take the mean of their input
/// over it.
#[inline(always)]
fn creep_tick<L: Lanes, const N: usize>(c: &Coefficients<L>, s: &mut State<L>) {
    let input = s.creep_input_sum * c.creep_input_scale;
    let mut creep = c.neg_x_rest_um;
    for (y, &a) in s.creep_y[..N].iter_mut().zip(&c.creep_a[..N]) {
        *y = *y + a * (input - *y);
        creep = creep + *y;
    }
    s.creep_um = creep;
    s.held_um = creep + s.noise_um;
    s.creep_input_sum = L::splat(0.0);
}

/// One plant sample: the clamped command in, the mechanical displacement out.
#[inline(always)]
fn step<L: Lanes, const N: usize>(
    c: &Coefficients<L>,
    s: &mut State<L>,
    target: L,
    exact_n1: bool,
    bw: &[BoucWenParams; 2],
) -> L {
    // The amplifier: rails (the target is clamped), slew limit, bandwidth. Its output
    // moves by du toward a command inside the rails, so it stays inside them (as
    // [`AxisModel::step`]'s clamp of it says) and du is the step itself.
    s.cmd_v = s.cmd_v + (target - s.cmd_v).clamp(c.neg_slew_v_per_sample, c.slew_v_per_sample);
    let du = c.amp_a * (s.cmd_v - s.amp_y);
    s.amp_y = s.amp_y + du;
    let u = s.amp_y;
    // α with the level asymmetry and the rate dependence `1 + g r/(1 + r)`.
    s.rate_r = s.rate_r * c.rate_keep + c.rate_input * du;
    let r = s.rate_r.abs();
    let alpha_level = c.alpha_0 + c.alpha_per_v * u;
    let alpha = alpha_level + alpha_level * (c.rate_gain * r / (L::splat(1.0) + r));
    s.h_um = if exact_n1 {
        exact_step(c, s, alpha, du)
    } else {
        general_step(bw, alpha, s.h_um, du)
    };
    let x_inst = u * (c.k + c.quadratic * u) + s.h_um;
    // Creep and the amplifier's noise, held over the slower clock's interval; at its
    // last sample the creep lags take the interval's mean input.
    s.creep_input_sum = s.creep_input_sum + x_inst;
    s.countdown -= 1;
    if s.countdown == 0 {
        creep_tick::<L, N>(c, s);
    }
    let x_qs = x_inst + s.held_um;
    // The two modes, sharing their input's history.
    let w = x_qs + s.x1 + s.x1 + s.x2;
    let [g, a1, a2] = c.own;
    let own = g * w - a2 * s.own_y2 - a1 * s.own_y1;
    let [g, a1, a2] = c.rot;
    let rot = g * w - a2 * s.rot_y2 - a1 * s.rot_y1;
    s.x2 = s.x1;
    s.x1 = x_qs;
    s.own_y2 = s.own_y1;
    s.own_y1 = own;
    s.rot_y2 = s.rot_y1;
    s.rot_y1 = rot;
    own + rot
}

/// The exact n = 1 step ([`exact_step_n1`]) on the side the last step stayed on, in
/// every lane at once; lane by lane where a lane is not on it, would cross h = 0, or
/// leaves the relaxation's series.
#[inline(always)]
fn exact_step<L: Lanes>(c: &Coefficients<L>, s: &mut State<L>, alpha: L, du: L) -> L {
    let (zero, one) = (L::splat(0.0), L::splat(1.0));
    let h = s.h_um;
    // The direction's sign: −0 where falling (a pause steps nothing either way).
    let falling = L::sign_unless(du.gt(zero));
    let v = du.abs();
    let a = alpha.xor_sign(falling);
    let cc = c.beta + s.side_gamma.xor_sign(falling);
    let x = cc * v;
    // R(v) = (1 − e^(−c v))/c by its series, which holds to 5e-12 relative here.
    let r = v
        * (one
            + x * (L::splat(-0.5)
                + x * (L::splat(1.0 / 6.0)
                    + x * (L::splat(-1.0 / 24.0) + x * L::splat(1.0 / 120.0)))));
    let stepped = h * (one - cc * r) + a * r;
    // On the side, strictly, before and after; inside the series.
    let kept = h.xor_sign(s.side).min(stepped.xor_sign(s.side)).gt(zero);
    if L::all(L::and(kept, x.abs().lt(L::splat(RELAX_SERIES_LIMIT)))) {
        return stepped;
    }
    let h1 = exact_lanes(c.beta, c.gamma, alpha, h, du);
    s.side = L::select(h1.lt(zero), L::splat(-0.0), zero);
    s.side_gamma = c.gamma.xor_sign(s.side);
    h1
}

/// [`exact_step_n1`] lane by lane.
#[cold]
#[inline(never)]
fn exact_lanes<L: Lanes>(beta: L, gamma: L, alpha: L, h: L, du: L) -> L {
    L::from_fn(|j| {
        exact_step_n1(
            alpha.lane(j),
            beta.lane(j),
            gamma.lane(j),
            h.lane(j),
            du.lane(j),
        )
    })
}

/// The Bouc–Wen step for n ≠ 1, lane by lane.
#[inline(never)]
fn general_step<L: Lanes>(bw: &[BoucWenParams; 2], alpha: L, h: L, du: L) -> L {
    L::from_fn(|j| {
        BoucWenParams {
            alpha_um_per_v: alpha.lane(j),
            ..bw[j]
        }
        .h_next(h.lane(j), du.lane(j))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::sim::SimStageConfig;

    /// A drive that sweeps the whole range with jumps (slew-limited), pauses and rail
    /// clipping, different on each axis.
    fn drive(i: usize, fs: f64) -> ([f64; 2], [f64; 2]) {
        let t = i as f64 / fs;
        let cx = if (i / 3000) % 5 == 4 {
            160.0
        } else {
            75.0 + 80.0 * (2.0 * std::f64::consts::PI * 3.0 * t).sin()
        };
        let cy = if (i / 700).is_multiple_of(3) {
            20.0
        } else {
            140.0 * ((i / 50) % 2) as f64
        };
        let noise = [
            ((i * 7919) % 1000) as f64 / 500.0 - 1.0,
            ((i * 104_729) % 997) as f64 / 498.5 - 1.0,
        ];
        ([cx, cy], noise)
    }

    /// Drives the pair and each axis alone (an `f64` lane) with the same commands and
    /// noise and requires the same bits from both at every sample, flushes included.
    /// And holds a quiet pair to the model as [`AxisModel::step`] writes it without
    /// noise (per-sample creep, the sections as the filters crate runs them, the side
    /// read from h) within `tolerance_um`, over a drive that takes h across 0.
    fn check(config: &SimStageConfig, samples: usize, tolerance_um: f64) {
        let fs = config.sample_rate_hz;
        let mut x = AxisModel::new(&config.x, &config.rotation_mode, fs);
        let mut y = AxisModel::new(&config.y, &config.rotation_mode, fs);
        let mut pair = AxisPair::of(&[&x, &y]);
        let mut quiet = pair;
        let mut one = [Plant::<f64>::of(&[&x]), Plant::<f64>::of(&[&y])];
        let mut crossings = 0;
        let mut h_prev = [pair.h_um(0), pair.h_um(1)];
        let mut worst: f64 = 0.0;
        let mut draws = 0;
        for i in 0..samples {
            let (command, noise) = drive(i, fs);
            let both = pair.run(F2::new(command), 1, i as u64, || {
                draws += 1;
                F2::new(noise)
            });
            for j in 0..2 {
                let alone = one[j].run(command[j], 1, i as u64, || noise[j]);
                assert_eq!(both.lane(j).to_bits(), alone.to_bits(), "axis {j} at {i}");
                assert_eq!(pair.h_um(j).to_bits(), one[j].h_um(0).to_bits());
            }
            let calm = quiet.run(F2::new(command), 1, i as u64, || F2::splat(0.0));
            let reference = [x.step(command[0], 0.0), y.step(command[1], 0.0)];
            for j in 0..2 {
                worst = worst.max((calm.lane(j) - reference[j]).abs());
            }
            let h = [pair.h_um(0), pair.h_um(1)];
            crossings += (0..2).filter(|&j| h_prev[j] * h[j] < 0.0).count();
            h_prev = h;
        }
        assert!(crossings > 0, "the drive never took h across 0");
        let every = pair.slow_every as usize;
        assert_eq!(
            draws,
            samples.div_ceil(every),
            "one draw per {every} samples"
        );
        println!("{worst:e} µm from the model as written");
        assert!(worst < tolerance_um, "{worst} µm from the model as written");
    }

    #[test]
    fn both_axes_in_two_lanes_are_each_axis_alone_and_the_model_as_written() {
        // The creep term held over its update interval differs from a per-sample chain
        // by its change over that interval, at most a 1/1000 of the fastest lag's
        // relaxation: a fraction of a nanometre under this drive's 140 V jumps, where
        // the sensor's quantum is 2 nm and its noise 4.3 nm.
        let config = SimStageConfig::default();
        check(&config, 60_000, 5e-4);
        // Different creep chains (the shorter one padded) and an axis with n ≠ 1.
        let mut other = config.clone();
        other.y.pzt.creep_decades = 2;
        other.x.pzt.n = 1.5;
        check(&other, 20_000, 5e-4);
        // Fast creep, so updated every sample, at a higher rate: rounding only.
        let mut fast = config.clone();
        fast.x.pzt.creep_tau_min_s = 0.002;
        fast.y.pzt.creep_tau_min_s = 0.002;
        fast.sample_rate_hz = 100_000.0;
        check(&fast, 20_000, 1e-9);
    }
}
