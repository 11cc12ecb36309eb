//! The simulated two-axis stage: the virtual twin of the paper's rig (SPEC §1, §6).
//!
//! Per axis, in signal order:
//!
//! 1. **Amplifier**: the command is clamped to 0–150 V, slew limited, and passed
//!    through a first-order low-pass (a voltage amplifier driving the stack's
//!    capacitance has a finite bandwidth). Its output noise is added as a small-signal
//!    disturbance (see 4).
//! 2. **PZT** (output expressed in stage-output µm: the bridge's amplification and the
//!    guides' load are folded into the gains):
//!    - Bouc–Wen hysteresis, SPEC §3, stepped exactly ([`crate::hysteresis`]). A
//!      voltage-driven stack lags its drive, so its loop runs **counter-clockwise** in
//!      the voltage–displacement plane: the rising branch lies below the falling one
//!      (SPEC §3, "Direction"; Fleming & Leang, *Design, Modeling and Control of
//!      Nanopositioning Systems*, ch. 11, show the same for every stack they measure).
//!      That is the model with α < 0 and γ < 0: the defaults (α = −0.15 µm/V,
//!      β = 0.015 /V, γ = −0.005 /V, n = 1, with the level asymmetry below) give a loop
//!      about 12 % of the range wide at 0–130 V, typical of an open-loop soft-PZT stack.
//!      Validation accepts either direction.
//!    - **conditioning and zero**: at start-up the stack is taken through
//!      [`CONDITIONING_CYCLES`](crate::hysteresis::CONDITIONING_CYCLES) slow full cycles and left at 0 V until creep has settled,
//!      and the sensor is zeroed there, as on a rig: 0 µm is the 0 V rest position, which
//!      lies on the falling branch (so a trajectory from 0 µm starts where 0 V leaves
//!      the stage).
//!    - **effects the classical model does not capture**, each physically motivated:
//!      * *convexity*: a small quadratic term `q u²` (the piezo coefficient of soft PZT
//!        rises with field strength, so the stroke curve bends upward);
//!      * *rate dependence*: the hysteresis gain α grows with the drive rate,
//!        `α (1 + g r/(1 + r))` with `r = |u̇_f|/u̇_c`, with u̇ low-passed over a few ms (domain-wall
//!        motion lags the field, so loops widen at higher frequency while the classical
//!        model is rate independent);
//!      * *level asymmetry*: α grows with the drive level, so loops are wider near the
//!        top of the range than near 0 V (the domain-switching share of the strain
//!        rises with field), which a constant-α model cannot follow;
//!      * *creep*: logarithmic creep approximated by a Prony chain of first-order lags
//!        with time constants one decade apart, each adding `c` (per decade) of the
//!        instantaneous displacement (slow domain relaxation: after a step, the
//!        displacement keeps growing by about c per decade of time).
//!
//!    The linear gain k is derived so that a 0 → 150 V ramp from rest gives exactly
//!    `stroke_um` of instantaneous (pre-creep) displacement; the geometry model can set
//!    that stroke.
//! 3. **Mechanism**: a sum of two unit-DC-gain modes: the axis's own translational mode
//!    (422.37 Hz X, 424.00 Hz Y) and the carrier's rotational mode (356.96 Hz), which
//!    the sensor sees with a small participation factor because the laser spot is not
//!    on the rotation centre. Damping ratios are typical of a monolithic aluminium
//!    flexure stage (ζ ≈ 0.01–0.02).
//! 4. **Amplifier noise** enters as `(k + α) · n_u` ahead of the mechanism — the
//!    small-signal linearisation. Feeding white voltage noise into the Bouc–Wen state
//!    itself would act as a dither that erases hysteresis within a second, which a
//!    real stack (whose capacitance filters the noise) does not show.
//! 5. **Cross-axis coupling**: each measured axis sees a fixed share of the other
//!    axis's mechanical motion (2.28 % X→Y, 1.98 % Y→X, the paper's measured values),
//!    dynamic because it acts on the modal response.
//! 6. **Sensor**: white noise and quantisation at 50 kHz (the paper's laser heads),
//!    giving the paper's 30 nm (6σ) resolution.
//!
//! Fixed-step at the configured rate (50 kHz by default). The amplifier's noise is
//! band-limited by the amplifier itself: it is drawn once every D samples (D keeps at
//! least three draws per period of the amplifier's bandwidth, 5 at the defaults) and held,
//! each draw with `1/√D` of `noise_v_rms`, so its density in band is that of white noise
//! of `noise_v_rms` per sample. The draws come from a seeded xoshiro256++ generator, one
//! pair an interval, in a fixed order. The sensor noise of sample i comes from a small
//! generator keyed by (seed, i), so it is drawn only for the samples that are read (a host
//! loop that holds a voltage for five samples reads one: issue 18) and still does not
//! depend on how the samples are read. A given seed gives the same output bit for bit on
//! every run. How the samples are computed, and what that changes (nothing beyond
//! rounding, and the creep term's hold over the same interval), is the `pair` module's doc.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::{SplitMix64, Xoshiro256PlusPlus};

use super::{Axis, Capabilities, Measurement, Stage, StageError};
use crate::filters::{Biquad, FirstOrderLowPass};
use crate::hysteresis::BoucWenParams;
use crate::validate::{ConfigErrors, Validate};
mod config;
mod pair;
pub use config::{
    AmplifierConfig, AxisConfig, ModeConfig, PztConfig, SensorConfig, SimStageConfig,
};

/// The dynamic state of one axis.
#[derive(Debug, Clone)]
struct AxisModel {
    min_v: f64,
    max_v: f64,
    slew_v_per_sample: f64,
    noise_v_rms: f64,
    cmd_v: f64,
    amp: FirstOrderLowPass,
    amp_bandwidth_hz: f64,
    bw: BoucWenParams,
    quadratic_um_per_v2: f64,
    rate_gain: f64,
    inv_rate_corner_s_per_v: f64,
    alpha_level_slope: f64,
    inv_max_v: f64,
    rate: FirstOrderLowPass,
    /// The last applied voltage (the reference step's; the pair carries du instead).
    #[cfg(test)]
    u_prev_v: f64,
    h_um: f64,
    creep_weight: f64,
    creep: Vec<FirstOrderLowPass>,
    x_rest_um: f64,
    small_signal_um_per_v: f64,
    own_mode: Biquad,
    rot_mode: Biquad,
    rot_share: f64,
    sample_rate_hz: f64,
}

impl AxisModel {
    fn new(cfg: &AxisConfig, rotation: &ModeConfig, sample_rate_hz: f64) -> Self {
        let dt_s = 1.0 / sample_rate_hz;
        // One quasi-static conditioning pass gives both the gain and the rest state.
        let states = cfg.pzt.conditioned_states(cfg.amplifier.max_v);
        let k = cfg.pzt.k_from_states(cfg.amplifier.max_v, states);
        let h_rest = states.0;
        // Conditioned and left at 0 V long enough for creep to settle: the stack's
        // state is h_rest, every creep term at its equilibrium, and the sensor is zeroed
        // there (the mechanism sees displacement relative to that rest).
        let creep_weight = cfg.pzt.creep_pct_per_decade / 100.0;
        let creep_rest = creep_weight * h_rest;
        let creep = (0..cfg.pzt.creep_decades)
            .map(|j| {
                let tau_s = cfg.pzt.creep_tau_min_s * 10f64.powi(j as i32);
                FirstOrderLowPass::with_time_constant(tau_s, dt_s, creep_rest)
            })
            .collect();
        let x_rest_um = h_rest + creep_rest * f64::from(cfg.pzt.creep_decades);
        Self {
            min_v: cfg.amplifier.min_v,
            max_v: cfg.amplifier.max_v,
            slew_v_per_sample: cfg.amplifier.slew_v_per_s * dt_s,
            noise_v_rms: cfg.amplifier.noise_v_rms,
            cmd_v: 0.0,
            amp: FirstOrderLowPass::new(cfg.amplifier.bandwidth_hz, dt_s, 0.0),
            amp_bandwidth_hz: cfg.amplifier.bandwidth_hz,
            bw: cfg.pzt.bouc_wen(k),
            quadratic_um_per_v2: cfg.pzt.quadratic_um_per_v2,
            rate_gain: cfg.pzt.rate_gain,
            inv_rate_corner_s_per_v: 1.0 / cfg.pzt.rate_corner_v_per_s,
            alpha_level_slope: cfg.pzt.alpha_level_slope,
            inv_max_v: 1.0 / cfg.amplifier.max_v,
            rate: FirstOrderLowPass::with_time_constant(cfg.pzt.rate_tau_s, dt_s, 0.0),
            #[cfg(test)]
            u_prev_v: 0.0,
            h_um: h_rest,
            creep_weight,
            creep,
            x_rest_um,
            small_signal_um_per_v: k + cfg.pzt.alpha_um_per_v,
            own_mode: Biquad::resonant_low_pass(cfg.mode.freq_hz, cfg.mode.damping_ratio, dt_s),
            rot_mode: Biquad::resonant_low_pass(rotation.freq_hz, rotation.damping_ratio, dt_s),
            rot_share: cfg.rotation_participation,
            sample_rate_hz,
        }
    }

    /// One plant sample: command voltage and a standard-normal draw (amplifier noise)
    /// in, mechanical displacement out: the model as the module's doc states it. The
    /// stage runs it in [`pair::AxisPair`], both axes at once in a form that costs
    /// fewer operations; this one stays as the reference its test compares against.
    #[cfg(test)]
    fn step(&mut self, command_v: f64, amp_noise: f64) -> f64 {
        let target = command_v.clamp(self.min_v, self.max_v);
        self.cmd_v += (target - self.cmd_v).clamp(-self.slew_v_per_sample, self.slew_v_per_sample);
        let u = self.amp.step(self.cmd_v).clamp(self.min_v, self.max_v);
        let du = u - self.u_prev_v;
        self.u_prev_v = u;
        let rate_v_per_s = self.rate.step(du * self.sample_rate_hz);
        // A smooth saturation r/(1 + r): as physical as tanh here and much cheaper.
        let r = rate_v_per_s.abs() * self.inv_rate_corner_s_per_v;
        let rate_factor = 1.0 + self.rate_gain * r / (1.0 + r);
        // Level asymmetry: the loop is wider near the top of the range than near 0 V.
        let level_factor = 1.0 + self.alpha_level_slope * (2.0 * u * self.inv_max_v - 1.0);
        let p = &self.bw;
        let scaled = BoucWenParams {
            alpha_um_per_v: p.alpha_um_per_v * rate_factor * level_factor,
            ..*p
        };
        self.h_um = scaled.h_next(self.h_um, du);
        let x_inst = p.k_um_per_v * u + self.quadratic_um_per_v2 * u * u + self.h_um;
        let creep_in = self.creep_weight * x_inst;
        let mut x_qs = x_inst - self.x_rest_um;
        for c in &mut self.creep {
            x_qs += c.step(creep_in);
        }
        x_qs += self.small_signal_um_per_v * self.noise_v_rms * amp_noise;
        (1.0 - self.rot_share) * self.own_mode.step(x_qs)
            + self.rot_share * self.rot_mode.step(x_qs)
    }
}

/// The simulated stage. Build it from a validated [`SimStageConfig`].
#[derive(Debug, Clone)]
pub struct SimStage {
    config: SimStageConfig,
    axes: pair::AxisPair,
    coupling_x_to_y: f64,
    coupling_y_to_x: f64,
    noise_x_um: f64,
    noise_y_um: f64,
    quantum_x_um: f64,
    quantum_y_um: f64,
    inv_quantum_x: f64,
    inv_quantum_y: f64,
    rng: Xoshiro256PlusPlus,
    /// The sensor noise's key (from the seed; see [`SimStage::read`]).
    sensor_key: u64,
    sample: u64,
    dt_s: f64,
}

/// Separates the sensor noise's key from the amplifier stream's seed.
const SENSOR_STREAM: u64 = 0x5345_4e53_4f52_2d6e;

/// SplitMix64's output mix (Steele, Lea and Flood 2014): a bijection of u64 whose
/// outputs for neighbouring inputs look independent.
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn inv_or_zero(v: f64) -> f64 {
    if v > 0.0 { 1.0 / v } else { 0.0 }
}

/// Duration of the smooth ramp to 0 V when the stage goes to its safe state, s.
pub const SAFE_RAMP_S: f64 = 0.05;

impl SimStage {
    /// A stage at rest at 0 V, with the noise generator seeded from `config.seed`.
    ///
    /// Returns every configuration error at once if `config` is invalid.
    pub fn new(config: SimStageConfig) -> Result<Self, ConfigErrors> {
        ConfigErrors::check(config.errors("stage"))?;
        let fs = config.sample_rate_hz;
        Ok(Self {
            axes: Self::axes(&config),
            coupling_x_to_y: config.coupling_x_to_y_pct / 100.0,
            coupling_y_to_x: config.coupling_y_to_x_pct / 100.0,
            noise_x_um: config.x.sensor.noise_nm_rms * 1e-3,
            noise_y_um: config.y.sensor.noise_nm_rms * 1e-3,
            quantum_x_um: config.x.sensor.quantum_nm * 1e-3,
            quantum_y_um: config.y.sensor.quantum_nm * 1e-3,
            inv_quantum_x: inv_or_zero(config.x.sensor.quantum_nm * 1e-3),
            inv_quantum_y: inv_or_zero(config.y.sensor.quantum_nm * 1e-3),
            rng: Xoshiro256PlusPlus::seed_from_u64(config.seed),
            sensor_key: mix64(config.seed ^ SENSOR_STREAM),
            sample: 0,
            dt_s: 1.0 / fs,
            config,
        })
    }

    /// Both axes at rest, as built from `config`.
    fn axes(config: &SimStageConfig) -> pair::AxisPair {
        let fs = config.sample_rate_hz;
        pair::AxisPair::of(&[
            &AxisModel::new(&config.x, &config.rotation_mode, fs),
            &AxisModel::new(&config.y, &config.rotation_mode, fs),
        ])
    }

    /// The configuration this stage was built from.
    pub fn config(&self) -> &SimStageConfig {
        &self.config
    }

    /// The Bouc–Wen parameters of one axis's actuator (with the derived k), as the
    /// classical model sees it: what an ideal identification would find, ignoring the
    /// effects the model does not capture.
    pub fn nominal_bouc_wen(&self, axis: Axis) -> BoucWenParams {
        match axis {
            Axis::X => self.axes.bouc_wen(0),
            Axis::Y => self.axes.bouc_wen(1),
        }
    }

    /// The stage clock: time of the next sample, s.
    pub fn time_s(&self) -> f64 {
        self.sample as f64 * self.dt_s
    }

    #[inline(always)]
    fn quantise(value: f64, inv_quantum: f64, quantum: f64) -> f64 {
        // Round to nearest (ties to even) by the 1.5·2^52 trick: exact for |v| < 2^51
        // and a plain add/subtract, where `f64::round` is a library call on baseline
        // x86-64. Readings beyond ±2^51 quanta do not occur.
        const MAGIC: f64 = 6_755_399_441_055_744.0;
        if quantum > 0.0 {
            ((value * inv_quantum + MAGIC) - MAGIC) * quantum
        } else {
            value
        }
    }

    /// Advances one sample and returns each axis's mechanical displacement, µm (what
    /// [`Self::read`] turns into the sensors' readings of that sample).
    #[inline(always)]
    fn advance(&mut self, ux_v: f64, uy_v: f64) -> [f64; 2] {
        self.advance_for(ux_v, uy_v, 1)
    }

    /// [`Self::advance`] `samples` times at one command (at least once); returns the
    /// last sample's displacements.
    #[inline(always)]
    fn advance_for(&mut self, ux_v: f64, uy_v: f64, samples: usize) -> [f64; 2] {
        let rng = &mut self.rng;
        // Flushing follows the stage's own clock, not the position in a block, so the
        // output does not depend on how a waveform is cut into blocks.
        let motion = self.axes.run(
            crate::lanes::F2::new([ux_v, uy_v]),
            samples,
            self.sample,
            || crate::lanes::F2::new([StandardNormal.sample(rng), StandardNormal.sample(rng)]),
        );
        self.sample += samples as u64;
        motion.get()
    }

    /// The sensors' readings (x, y), µm, of the sample just advanced, whose mechanical
    /// displacements are `motion`: cross-coupling, sensor noise and quantisation. The
    /// noise is drawn from a generator seeded by the sample's index, so a sample that
    /// is not read costs no draw and one that is gets the same noise however it is read.
    #[inline(always)]
    fn read(&self, [xm, ym]: [f64; 2]) -> (f64, f64) {
        let mut sensor = SplitMix64::seed_from_u64(mix64(self.sensor_key ^ self.sample));
        let sx: f64 = StandardNormal.sample(&mut sensor);
        let sy: f64 = StandardNormal.sample(&mut sensor);
        let x_true = xm + self.coupling_y_to_x * ym;
        let y_true = ym + self.coupling_x_to_y * xm;
        (
            Self::quantise(
                x_true + self.noise_x_um * sx,
                self.inv_quantum_x,
                self.quantum_x_um,
            ),
            Self::quantise(
                y_true + self.noise_y_um * sy,
                self.inv_quantum_y,
                self.quantum_y_um,
            ),
        )
    }

    /// After a block: a plant whose state is no longer finite is a fault on that axis
    /// (the stage is reset to rest at 0 V).
    #[inline(always)]
    fn check_diverged(&mut self) -> Result<(), StageError> {
        match self.axes.diverged_lane() {
            None => Ok(()),
            Some(j) => {
                let axis = if j == 0 { Axis::X } else { Axis::Y };
                Err(self.fault_to_safe(StageError::Diverged { axis }))
            }
        }
    }

    fn fault_to_safe(&mut self, err: StageError) -> StageError {
        // Best effort: a non-finite plant cannot be ramped, so reset it to rest at 0 V.
        // A ramp that fails (its own fault) leaves the same reset to rest.
        if self.axes.diverged_lane().is_some() || self.go_safe().is_err() {
            self.axes = Self::axes(&self.config);
        }
        err
    }
}

impl Stage for SimStage {
    fn name(&self) -> String {
        "simulated stage".into()
    }

    fn capabilities(&self) -> Capabilities {
        Capabilities {
            sample_rate_hz: self.config.sample_rate_hz,
            host_closed_loop: true,
            host_loop_max_rate_hz: None,
            max_block_len: None,
            voltage_min_v: self
                .config
                .x
                .amplifier
                .min_v
                .max(self.config.y.amplifier.min_v),
            voltage_max_v: self
                .config
                .x
                .amplifier
                .max_v
                .min(self.config.y.amplifier.max_v),
        }
    }

    fn run_block(
        &mut self,
        x_v: &[f64],
        y_v: &[f64],
        out: &mut Measurement,
    ) -> Result<(), StageError> {
        out.clear();
        super::check_lengths(x_v, y_v)?;
        if let Err(e) = super::check_finite(x_v, y_v) {
            return Err(self.fault_to_safe(e));
        }
        out.t_s.reserve(x_v.len());
        out.x_um.reserve(x_v.len());
        out.y_um.reserve(x_v.len());
        for (&ux, &uy) in x_v.iter().zip(y_v) {
            let t = self.time_s();
            let motion = self.advance(ux, uy);
            let (x, y) = self.read(motion);
            out.t_s.push(t);
            out.x_um.push(x);
            out.y_um.push(y);
        }
        if let Err(e) = self.check_diverged() {
            out.clear();
            return Err(e);
        }
        Ok(())
    }

    fn hold(&mut self, x_v: f64, y_v: f64, samples: usize) -> Result<[f64; 2], StageError> {
        for (axis, value) in [(Axis::X, x_v), (Axis::Y, y_v)] {
            if !value.is_finite() {
                return Err(self.fault_to_safe(StageError::NonFiniteVoltage {
                    axis,
                    index: 0,
                    value,
                }));
            }
        }
        // Only the last sample is read.
        let mut last = [0.0, 0.0];
        if samples > 0 {
            let motion = self.advance_for(x_v, y_v, samples);
            let (x, y) = self.read(motion);
            last = [x, y];
        }
        self.check_diverged()?;
        Ok(last)
    }

    fn go_safe(&mut self) -> Result<(), StageError> {
        let [x0, y0] = self.applied_voltage_v();
        let n = (SAFE_RAMP_S * self.config.sample_rate_hz).ceil() as usize;
        for i in 1..=n {
            // Raised-cosine ramp: zero slope at both ends, so no mode is kicked.
            let s = 0.5 * (1.0 + (std::f64::consts::PI * i as f64 / n as f64).cos());
            self.advance(x0 * s, y0 * s);
        }
        // Hold 0 V until the amplifier has settled there (bounded: 10 ms at most), then
        // take its last nanovolts as zero so the safe state is exactly 0 V.
        let settle = (0.01 * self.config.sample_rate_hz).ceil() as usize;
        for _ in 0..settle {
            if self.applied_voltage_v().iter().all(|v| v.abs() <= 1e-9) {
                break;
            }
            self.advance(0.0, 0.0);
        }
        self.axes.zero_amplifier(0);
        self.axes.zero_amplifier(1);
        Ok(())
    }

    fn applied_voltage_v(&self) -> [f64; 2] {
        [self.axes.applied_v(0), self.axes.applied_v(1)]
    }
}
