//! The tuning rules: the open-loop step test and the gains read from it, and the
//! resonance-limited PI on the measured plant at a chosen gain margin.

use super::*;

/// What an open-loop step test found.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepIdentification {
    /// Static gain, µm/V.
    pub gain_um_per_v: f64,
    /// Ringing frequency, Hz.
    pub ringing_hz: f64,
    /// Damping ratio from the logarithmic decrement.
    pub damping_ratio: f64,
}

/// Why a step test read nothing.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TuningError {
    /// The stage faulted or was stopped (it is at 0 V).
    #[error(transparent)]
    Stage(#[from] StageError),
    /// No oscillation to read a resonance from.
    #[error("the step response shows no ringing to read a resonance from")]
    NoRinging,
    /// Too little of it to read the damping.
    #[error("too few ringing peaks to read the damping")]
    TooFewPeaks,
}

/// Samples a step test plays at `fs`: 0.5 s bias ramp, 0.3 s hold, 0.2 s step.
pub fn step_test_samples(fs: f64) -> usize {
    (0.5 * fs) as usize + (0.3 * fs) as usize + (0.2 * fs) as usize
}

/// Runs a small open-loop step on one axis (bias, settle, step, record) and reads K,
/// f_r and ζ from the response.
pub fn step_test(
    stage: &mut dyn Stage,
    axis: Axis,
    bias_v: f64,
    step_v: f64,
) -> Result<StepIdentification, TuningError> {
    let fs = stage.capabilities().sample_rate_hz;
    let n_bias = (0.5 * fs) as usize;
    let n_hold = (0.3 * fs) as usize;
    let n_step = (0.2 * fs) as usize;
    let mut drive: Vec<f64> = (0..n_bias)
        .map(|i| bias_v * 0.5 * (1.0 - (PI * i as f64 / n_bias as f64).cos()))
        .collect();
    drive.extend(std::iter::repeat_n(bias_v, n_hold));
    drive.extend(std::iter::repeat_n(bias_v + step_v, n_step));
    let zeros = vec![0.0; drive.len()];
    let m = match axis {
        Axis::X => run_waveform(stage, &drive, &zeros),
        Axis::Y => run_waveform(stage, &zeros, &drive),
    }?;
    stage.go_safe()?;
    let y = match axis {
        Axis::X => &m.x_um,
        Axis::Y => &m.y_um,
    };
    let before = &y[n_bias + n_hold - (0.05 * fs) as usize..n_bias + n_hold];
    let after = &y[n_bias + n_hold..];
    let y0 = before.iter().sum::<f64>() / before.len() as f64;
    let tail = &after[after.len() - (0.05 * fs) as usize..];
    let y1 = tail.iter().sum::<f64>() / tail.len() as f64;
    let gain_um_per_v = (y1 - y0) / step_v;
    // Ringing about the final value in the first 30 ms: zero crossings give the
    // period, successive positive peaks the decrement. Later the slower-decaying share
    // of a second mode (the carrier's rotation) beats with the first and the decrement
    // stops meaning one mode's damping.
    let ring: Vec<f64> = after[..(0.03 * fs) as usize]
        .iter()
        .map(|v| v - y1)
        .collect();
    let crossings: Vec<usize> = (1..ring.len())
        .filter(|&i| ring[i - 1] < 0.0 && ring[i] >= 0.0)
        .collect();
    if crossings.len() < 3 {
        return Err(TuningError::NoRinging);
    }
    let periods =
        (crossings[crossings.len() - 1] - crossings[0]) as f64 / (crossings.len() - 1) as f64;
    let ringing_hz = fs / periods;
    let peaks: Vec<f64> = crossings
        .windows(2)
        .map(|w| {
            ring[w[0]..w[1]]
                .iter()
                .cloned()
                .fold(f64::NEG_INFINITY, f64::max)
        })
        .filter(|p| *p > 0.0)
        .collect();
    if peaks.len() < 2 {
        return Err(TuningError::TooFewPeaks);
    }
    let cycles = (peaks.len() - 1) as f64;
    let delta = (peaks[0] / peaks[peaks.len() - 1]).ln() / cycles;
    let damping_ratio = delta / (4.0 * PI * PI + delta * delta).sqrt();
    Ok(StepIdentification {
        gain_um_per_v,
        ringing_hz,
        damping_ratio,
    })
}

/// The resonance-limited rule above, for gain margin `gm`.
pub fn gains_from_step(id: &StepIdentification, gm: f64) -> PidGains {
    let share = std::f64::consts::SQRT_2 * gm * id.gain_um_per_v;
    let wr = 2.0 * PI * id.ringing_hz;
    PidGains {
        kp_v_per_um: 2.0 * id.damping_ratio / share,
        ki_v_per_um_s: 2.0 * id.damping_ratio * wr / share,
        kd_v_s_per_um: 0.0,
        tf_s: PidGains::default().tf_s,
        setpoint_weight: 1.0,
    }
}

/// The resonance-limited rule for a measured multi-mode plant: at each mode the plant's
/// gain is |G(jωᵢ)| (the measured model's, not a guess from K/2ζ); Kp and Ki share the
/// budget in quadrature there, `Kp = 1/(√2·GM·|G(jωᵢ)|)`, `Ki = ωᵢ·Kp`, and the mode that
/// allows the least wins. For one mode, |G(jω_r)| ≈ K/(2ζ) and this is the step rule.
/// `None` without modes.
pub fn gains_from_plant(plant: &AxisPlant, gm: f64) -> Option<PidGains> {
    plant
        .modes
        .iter()
        .map(|m| {
            let g = plant.response(m.freq_hz);
            let mag = g.0.hypot(g.1).max(1e-12);
            let kp = 1.0 / (std::f64::consts::SQRT_2 * gm * mag);
            (kp, 2.0 * PI * m.freq_hz * kp)
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(kp, ki)| PidGains {
            kp_v_per_um: kp,
            ki_v_per_um_s: ki,
            kd_v_s_per_um: 0.0,
            tf_s: PidGains::default().tf_s,
            setpoint_weight: 1.0,
        })
}
