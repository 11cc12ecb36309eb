//! Running the airborne preset through a loop: the predictor shaped for the loop, the
//! internal model at the motion's lines under the dynamic controller, and the residual
//! and its bound as the ticks arrive.

use super::*;

/// Shapes `air`'s reference predictor for the loop (see [`Airborne::shape_for_stage`]),
/// from the loop's measured plant, its dynamic inverses (under a dynamic controller) and
/// its slew limit; returns the penalty weight, or `None` without a measured plant.
pub fn shape_for_loop<S: Stage>(lp: &ClosedLoop<S>, air: &mut Airborne) -> Option<f64> {
    let plant = lp.plant()?;
    let band_hz = [&plant.x, &plant.y]
        .iter()
        .filter_map(|a| a.measured.freq_hz.last().copied())
        .fold(f64::INFINITY, f64::min);
    let dc = plant
        .x
        .dc_gain_um_per_v
        .abs()
        .min(plant.y.dc_gain_um_per_v.abs());
    if dc.is_nan() || dc <= 0.0 {
        return None;
    }
    let inverses: Vec<&DynamicInverse> = if lp.mode().is_dynamic() {
        lp.dynamic().into_iter().flatten().collect()
    } else {
        Vec::new()
    };
    let advance_s = inverses.iter().map(|d| d.advance_s()).fold(0.0, f64::max);
    let drive = |f: f64| {
        inverses
            .iter()
            .map(|d| d.response(f).norm())
            .fold(1.0, f64::max)
    };
    Some(air.shape_for_stage(&StageLimits {
        band_hz,
        advance_s,
        drive_um_per_um: &drive,
        volts_per_um: 1.0 / dc,
        step_limit_v: lp.config().slew_v_per_s * lp.dt_s(),
    }))
}

/// How many seconds of readings the learned predictor's lines are taken from before
/// the internal model is put at them (a window that resolves the rotor's harmonics).
pub const LINES_TRAINING_S: f64 = 1.0;

/// Both axes' lines as one list: lines within 2 % of each other are one (their mean).
fn merged_lines(lines: &[Vec<f64>; 2]) -> Vec<f64> {
    let mut all: Vec<f64> = lines.iter().flatten().copied().collect();
    all.sort_by(f64::total_cmp);
    let mut out: Vec<(f64, usize)> = Vec::new();
    for f in all {
        match out.last_mut() {
            Some((m, n)) if (f - *m / *n as f64).abs() <= 0.02 * f => {
                *m += f;
                *n += 1;
            }
            _ => out.push((f, 1)),
        }
    }
    out.into_iter().map(|(m, n)| m / n as f64).collect()
}

/// One tick of an airborne run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AirborneTick {
    /// The loop's sample (its reference is the predictor's estimate).
    pub sample: Sample,
    /// The true image shift at the sample's time, µm.
    pub shift_um: [f64; 2],
    /// The true shift minus the stage's position, µm.
    pub residual_um: [f64; 2],
    /// The bound's residual at the tick (a perfect stage in this loop), µm; zero in the
    /// ramp-in.
    pub bound_um: [f64; 2],
    /// Whether the tick is past the ramp-in (and so counts).
    pub measured: bool,
}

/// What an airborne run gives: the loop's record (tracking of the predicted reference)
/// and the residual's figures.
#[derive(Debug, Clone, PartialEq)]
pub struct AirborneRun {
    /// The loop's figures (against the predicted reference), trips and warnings.
    pub record: RunRecord,
    /// The residual against the true shift, and the bound.
    pub figures: AirborneFigures,
    /// The reference predictor's penalty weight, where it was shaped for the stage.
    pub penalty_weight: Option<f64>,
    /// The learned predictor's lines at each of its designs (empty for the oracle).
    pub learned_lines: Vec<LineEstimate>,
    /// The lines the internal model was put at, Hz, and when, s after the run's start.
    pub internal_lines: Option<(f64, Vec<f64>)>,
}

/// Runs the preset through a loop: each tick the loop follows the predictor's estimate
/// for every horizon it asks for (the dynamic feedforward's advance among them), and
/// the residual is the true shift minus the measured position. Each tick goes to `sink`
/// and none is kept; the run stops early when `sink` returns `false` (a cancel).
pub fn run_airborne<S: Stage>(
    lp: &mut ClosedLoop<S>,
    air: &mut Airborne,
    sink: &mut dyn FnMut(&AirborneTick) -> bool,
) -> AirborneRun {
    let penalty_weight = shape_for_loop(lp, air);
    let dt = lp.dt_s();
    let t0 = lp.time_s();
    let start_um = lp.measured_um();
    let mut residuals = AirborneAccumulator::new(air.config().pixel_um);
    residuals.set_predictor(air.predictor());
    residuals.set_period(dt);
    residuals.set_gyro_corner(air.gyro_corner_hz());
    let mut tracking = TrackingAccumulator::new(air.config().drift_um.max(1.0), None, None);
    let ramp_ticks = (air.ramp_in_s() / dt).round() as usize;
    let stroke_um = 2.0 * air.config().drift_um.max(1.0);
    let mut warnings = Vec::new();
    // Under the dynamic controller the spectrum's lines get an internal model: the
    // oracle's from the settings at the start, the learned predictor's once it has
    // [`LINES_TRAINING_S`] of readings.
    let mut internal: Option<(InternalModel, Watch)> = None;
    let mut internal_lines = None;
    let mut designs_seen = 0;
    let mut bank_due = lp.mode() == Mode::Dynamic && lp.plant().is_some();
    for k in 0..air.ticks() {
        air.read_gyro_to(k);
        if bank_due {
            let lines = match air.learned() {
                None => Some(air.lines_hz()),
                Some(p) if p.window_s() >= LINES_TRAINING_S => {
                    Some(merged_lines(&p.current_lines_hz()))
                }
                Some(_) => None,
            };
            if let (Some(lines), Some(plant)) = (lines, lp.plant()) {
                bank_due = false;
                let lowest_hz = lines.iter().copied().fold(f64::INFINITY, f64::min);
                if lowest_hz.is_finite() {
                    internal_lines = Some((k as f64 * dt, lines.clone()));
                    let im =
                        InternalModel::at_lines(plant, &lp.config().designs(), true, dt, &lines);
                    if im.is_active() {
                        // The watch's stroke: the oracle's from the settings, the
                        // learned path's from the gyro's readings so far.
                        let stroke_um = air
                            .learned()
                            .map_or(stroke_um, |p| (2.0 * p.peak_um()).max(2.0));
                        internal = Some((im, Watch::new(lowest_hz, dt, stroke_um)));
                    } else {
                        warnings.push(
                            "no internal model at the motion's lines: this loop leaves a lightly damped mode in the correction path (it peaks over 20 dB on the measured model); a damping structure (irc, ppf) takes one"
                                .to_owned(),
                        );
                    }
                }
            }
        }
        // The learned lines move with the rotor and the structure: each new design
        // retunes the oscillators to them.
        let designs = air.learned().map_or(0, |p| p.designs());
        if designs != designs_seen {
            designs_seen = designs;
            if let (Some((im, _)), Some(p), Some(plant)) =
                (internal.as_mut(), air.learned(), lp.plant())
            {
                im.retune(
                    plant,
                    &lp.config().designs(),
                    true,
                    dt,
                    k as f64 * dt,
                    &merged_lines(&p.current_lines_hz()),
                );
            }
        }
        let air: &Airborne = air;
        let now = k as f64 * dt;
        let c = internal
            .as_ref()
            .map_or([0.0, 0.0], |(im, _)| im.correction(now));
        let mut s = lp.tick_planned(&|ahead| air.reference_um(k, ahead, start_um), c);
        if let Some((im, watch)) = &mut internal {
            im.update(now, s.error_um);
            if let Some((rms, best)) = watch.push(s.error_um, s.reference_um) {
                internal = None;
                warnings.push(format!(
                    "the internal model at the motion's lines diverged (a period's rms error {rms:.3} µm where its best period would give {best:.3} µm) and was switched off at {:.3} s",
                    s.t_s - t0
                ));
            }
        }
        s.t_s -= t0;
        // The sample's measurement is the position at the tick's end: tick k + 1.
        let shift_um = air.shift_um(k + 1);
        let residual_um = [
            shift_um[0] - s.measured_um[0],
            shift_um[1] - s.measured_um[1],
        ];
        let measured = k + 1 >= ramp_ticks;
        let mut bound_um = [0.0, 0.0];
        if measured {
            let (bound, instant) = air.bound_residuals_um(k + 1);
            bound_um = bound;
            residuals.push(residual_um, bound, instant);
            let raw = air.raw_shift_um(k + 1);
            residuals.push_unfiltered([raw[0] - s.measured_um[0], raw[1] - s.measured_um[1]]);
            tracking.push(s.t_s - air.ramp_in_s(), s.reference_um, s.measured_um);
        }
        let go_on = sink(&AirborneTick {
            sample: s,
            shift_um,
            residual_um,
            bound_um,
            measured,
        });
        if !go_on {
            break;
        }
    }
    AirborneRun {
        record: RunRecord {
            samples: Vec::new(),
            metrics: tracking.finish(),
            trips: lp
                .tripped()
                .map(|r| vec![r.to_string()])
                .unwrap_or_default(),
            warnings,
            mode: lp.mode(),
        },
        figures: residuals.finish(),
        // The learned predictor chose its own at its last design.
        penalty_weight: match air.learned() {
            Some(p) => p.penalty_weights().into_iter().flatten().reduce(f64::max),
            None => penalty_weight,
        },
        learned_lines: air
            .learned()
            .map(|p| p.lines().to_vec())
            .unwrap_or_default(),
        internal_lines,
    }
}
