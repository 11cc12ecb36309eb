//! The airborne preset's motion: its lines (the drift, the rotor and its harmonics, the
//! structural line), their slow wander, the band-limited random motion and its gust, and
//! the gyro's reading of it; and the spectrum the oracle predictor is told.
//!
//! ## What moves (each a setting, seeded, on by default; `stationary` turns all off)
//!
//! - **Rotor wander** ([`AirborneConfig::rotor_wander_pct`], 2 %): the rotor's speed is
//!   `f_r (1 + w(t))`, with `w` white noise through a first-order low-pass at
//!   [`WANDER_CORNER_HZ`], scaled so its extreme over the record is the setting. The
//!   harmonics follow the rotor's phase.
//! - **Line drift** ([`AirborneConfig::line_drift_pct`], 5 %): the structural line's
//!   frequency moves linearly from −5 % to +5 % of its setting over the record (payload
//!   and airspeed changing through a manoeuvre).
//! - **Gust** ([`AirborneConfig::gust_factor`], 2): from halfway through the measured run
//!   the random band's rms is that many times what it was before. The setting
//!   `random_rms_um` stays the rms over the record, so the first half is at
//!   `√(2 / (1 + g²))` of it and the second at `g` times that (0.63 and 1.26 × for g = 2):
//!   the same power as a stationary run, moved into a step.
//!
//! The wander's noise comes from its own stream of the seed, so a stationary preset is
//! the same realisation, tick for tick, as before these settings existed.

use super::*;

/// The rotor wander's low-pass corner, Hz: a speed that wanders over seconds.
pub const WANDER_CORNER_HZ: f64 = 0.2;

/// How many lines the oracle spreads a wandering line's power over.
const SPREAD_LINES: usize = 9;

/// The realised motion and the gyro's reading of it, per tick from `history` ticks
/// before the run.
pub(super) struct Realisation {
    /// The motion about the centre, µm.
    pub(super) motion_um: Vec<[f64; 2]>,
    /// The gyro's reading, µm (latency and noise; for a rate gyro, the stabiliser's
    /// leaky integral of its rate).
    pub(super) gyro_um: Vec<[f64; 2]>,
    /// For a rate gyro, the shift the stabiliser is responsible for: the motion through
    /// the integrator's leak, µm.
    pub(super) target_um: Option<Vec<[f64; 2]>>,
    /// The oracle's spectrum: the lines as the settings give them (a wandering line's
    /// power spread over its range) and the random band (its power averaged over the
    /// gust).
    pub(super) spectrum: Spectrum,
}

/// One line of the motion: amplitude µm, nominal frequency Hz, phase at the record's
/// start, and which of the motion's lines it is.
#[derive(Clone, Copy)]
struct Line {
    amplitude_um: f64,
    freq_hz: f64,
    phase: f64,
    kind: LineKind,
}

#[derive(Clone, Copy, PartialEq)]
enum LineKind {
    Drift,
    /// The rotor's harmonic number (1 the rotor itself).
    Rotor(u8),
    Structure,
}

/// Realises `config` at period `dt_s` over `ticks` ticks, the first `history` of them
/// before the run (the ramp-in and the measured part follow).
pub(super) fn realise(
    config: &AirborneConfig,
    dt_s: f64,
    history: usize,
    ticks: usize,
    ramp_in_s: f64,
) -> Result<Realisation, AirborneError> {
    let [lo_hz, hi_hz] = config.random_band_hz;
    let latency_ticks = config.latency_s / dt_s;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(config.seed);
    let phase = Uniform::new(0.0, 2.0 * PI).map_err(|_| AirborneError::Predictor)?;
    let lines = |rng: &mut Xoshiro256PlusPlus| -> Vec<Line> {
        let line = |amplitude_um, freq_hz, kind, rng: &mut Xoshiro256PlusPlus| Line {
            amplitude_um,
            freq_hz,
            phase: phase.sample(rng),
            kind,
        };
        let mut v = vec![
            line(config.drift_um, config.drift_hz, LineKind::Drift, rng),
            line(config.rotor_um, config.rotor_hz, LineKind::Rotor(1), rng),
            line(
                config.rotor_um * config.rotor_harmonics[0],
                2.0 * config.rotor_hz,
                LineKind::Rotor(2),
                rng,
            ),
            line(
                config.rotor_um * config.rotor_harmonics[1],
                3.0 * config.rotor_hz,
                LineKind::Rotor(3),
                rng,
            ),
            line(config.line_um, config.line_hz, LineKind::Structure, rng),
        ];
        v.retain(|l| l.amplitude_um != 0.0);
        v
    };
    let axis_lines = [lines(&mut rng), lines(&mut rng)];
    // Band-limited noise per axis: from half way through the measured run the gust
    // multiplies it, and then the whole record is scaled to the setting's rms (so the
    // setting stays the run's rms, and the gust moves its power into the second half).
    let gust_tick = history + ((ramp_in_s + 0.5 * config.duration_s) / dt_s).round() as usize;
    let band = || {
        (
            high_pass(lo_hz, dt_s),
            Biquad::resonant_low_pass(hi_hz, std::f64::consts::FRAC_1_SQRT_2, dt_s),
        )
    };
    let mut noise = [vec![0.0; ticks], vec![0.0; ticks]];
    for n in &mut noise {
        let (mut hp, mut lp) = band();
        // Settle the filters first.
        for _ in 0..(2.0 / (lo_hz * dt_s)) as usize {
            let w: f64 = StandardNormal.sample(&mut rng);
            lp.step(hp.step(w));
        }
        // The gust scales the white noise that drives the band, so the motion stays
        // smooth through it (the band's filters carry the change over a few periods).
        for (i, v) in n.iter_mut().enumerate() {
            let w: f64 = StandardNormal.sample(&mut rng);
            let w = if i >= gust_tick {
                w * config.gust_factor
            } else {
                w
            };
            *v = lp.step(hp.step(w));
        }
        let rms = (n.iter().map(|v| v * v).sum::<f64>() / ticks as f64).sqrt();
        let k = if rms > 0.0 {
            config.random_rms_um / rms
        } else {
            0.0
        };
        n.iter_mut().for_each(|v| *v *= k);
    }
    // The rotor's and the structural line's frequency per tick, as shares of their
    // settings, and the phase each has turned through since the record's start.
    let wander = rotor_wander(config, dt_s, ticks);
    // (A line that does not move turns by its frequency times the time, computed so, tick
    // for tick as before the settings existed.)
    let mut rotor_turns: Vec<f64> = (0..ticks)
        .map(|k| config.rotor_hz * k as f64 * dt_s)
        .collect();
    let mut line_turns: Vec<f64> = (0..ticks)
        .map(|k| config.line_hz * k as f64 * dt_s)
        .collect();
    let span = (ticks.max(2) - 1) as f64;
    for k in 1..ticks {
        if config.rotor_wander_pct != 0.0 {
            rotor_turns[k] = rotor_turns[k - 1] + config.rotor_hz * (1.0 + wander[k - 1]) * dt_s;
        }
        if config.line_drift_pct != 0.0 {
            let drift = 0.01 * config.line_drift_pct * (2.0 * (k - 1) as f64 / span - 1.0);
            line_turns[k] = line_turns[k - 1] + config.line_hz * (1.0 + drift) * dt_s;
        }
    }
    let t0 = -(history as f64) * dt_s;
    let motion_at = |axis: usize, t: f64, k: usize| {
        axis_lines[axis]
            .iter()
            .map(|l| {
                let angle = match l.kind {
                    LineKind::Drift => 2.0 * PI * l.freq_hz * t,
                    LineKind::Rotor(h) => {
                        2.0 * PI * (f64::from(h) * rotor_turns[k] + l.freq_hz * t0)
                    }
                    LineKind::Structure => 2.0 * PI * (line_turns[k] + l.freq_hz * t0),
                };
                l.amplitude_um * (angle + l.phase).sin()
            })
            .sum::<f64>()
            + noise[axis][k]
    };
    let motion_um: Vec<[f64; 2]> = (0..ticks)
        .map(|k| {
            let t = t0 + k as f64 * dt_s;
            [motion_at(0, t, k), motion_at(1, t, k)]
        })
        .collect();
    // The motion `latency` late (linear between ticks).
    let late_um: Vec<[f64; 2]> = (0..ticks)
        .map(|k| {
            let x = k as f64 - latency_ticks;
            let i = x.floor().max(0.0) as usize;
            let w = x - x.floor();
            let at = |axis: usize| {
                let a = motion_um[i.min(ticks - 1)][axis];
                let b = motion_um[(i + 1).min(ticks - 1)][axis];
                a + w * (b - a)
            };
            [at(0), at(1)]
        })
        .collect();
    // The displacement gyro: that plus its noise.
    let gyro_um: Vec<[f64; 2]> = late_um
        .iter()
        .map(|l| {
            let n0: f64 = StandardNormal.sample(&mut rng);
            let n1: f64 = StandardNormal.sample(&mut rng);
            [
                l[0] + config.gyro_noise_um * n0,
                l[1] + config.gyro_noise_um * n1,
            ]
        })
        .collect();
    // The rate gyro instead: the stabiliser's integral of its rate, and the shift it is
    // responsible for (the same leak on the true shift).
    let (gyro_um, target_um) = match config.gyro {
        GyroKind::Displacement => (gyro_um, None),
        GyroKind::Rate => {
            let (readings, target) =
                config
                    .rate_gyro
                    .integrate(config.seed, dt_s, &motion_um, &late_um);
            (readings, Some(target))
        }
    };
    Ok(Realisation {
        motion_um,
        gyro_um,
        target_um,
        spectrum: oracle_spectrum(config, dt_s, &axis_lines[0]),
    })
}

/// The rotor's speed offset per tick as a share of its setting: white noise from the
/// seed's own stream through a first-order low-pass at [`WANDER_CORNER_HZ`], scaled so
/// its extreme over the record is [`AirborneConfig::rotor_wander_pct`].
fn rotor_wander(config: &AirborneConfig, dt_s: f64, ticks: usize) -> Vec<f64> {
    if config.rotor_wander_pct == 0.0 {
        return vec![0.0; ticks];
    }
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(config.seed ^ 0x5EED_0F0A_77E2_0001);
    let a = (-2.0 * PI * WANDER_CORNER_HZ * dt_s).exp();
    let mut state = 0.0;
    let w: Vec<f64> = (0..ticks)
        .map(|_| {
            let n: f64 = StandardNormal.sample(&mut rng);
            state = a * state + (1.0 - a) * n;
            state
        })
        .collect();
    let extreme = w.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let k = if extreme > 0.0 {
        0.01 * config.rotor_wander_pct / extreme
    } else {
        0.0
    };
    w.into_iter().map(|v| v * k).collect()
}

/// The spectrum the oracle predictor is told: the lines of the settings (the drift's
/// and each other line's amplitude; a wandering line's power spread evenly over
/// [`SPREAD_LINES`] lines across its range), and the random band at the setting's power
/// (its average over the gust).
fn oracle_spectrum(config: &AirborneConfig, dt_s: f64, lines: &[Line]) -> Spectrum {
    let [lo_hz, hi_hz] = config.random_band_hz;
    let mut spread = Vec::new();
    for l in lines {
        let share = match l.kind {
            LineKind::Drift => 0.0,
            LineKind::Rotor(_) => 0.01 * config.rotor_wander_pct,
            LineKind::Structure => 0.01 * config.line_drift_pct,
        };
        if share == 0.0 {
            spread.push((l.amplitude_um, l.freq_hz));
            continue;
        }
        let a = l.amplitude_um / (SPREAD_LINES as f64).sqrt();
        for j in 0..SPREAD_LINES {
            let x = 2.0 * j as f64 / (SPREAD_LINES - 1) as f64 - 1.0;
            spread.push((a, l.freq_hz * (1.0 + share * x)));
        }
    }
    Spectrum {
        lines: spread,
        noise: noise_power(lo_hz, hi_hz, dt_s, config.random_rms_um),
        dt_s,
    }
}
