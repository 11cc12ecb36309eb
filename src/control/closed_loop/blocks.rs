//! Runs on a stage that only plays and records whole blocks (a hardware link): the
//! open-loop controllers' voltages computed ahead, and the link's rate for a host loop.

use super::*;

/// The controller configuration for a host loop over a stage whose link limits the loop
/// rate (`caps.host_loop_max_rate_hz`): the control rate drops to the fastest whole
/// divisor of the stage's rate under that limit, and the voltage slew to what keeps each
/// tick's step within one sample of `link_slew_v_per_s` (a level change is a step at the
/// DAC). Unchanged when the stage keeps any rate.
pub fn link_rate_config(
    mut config: ControlConfig,
    caps: &crate::stage::Capabilities,
    link_slew_v_per_s: f64,
) -> ControlConfig {
    if let Some(max_hz) = caps.host_loop_max_rate_hz
        && max_hz >= 1.0
        && config.control_rate_hz > max_hz
    {
        let rate = caps.sample_rate_hz / (caps.sample_rate_hz / max_hz).ceil();
        config.control_rate_hz = rate;
        config.slew_v_per_s = config
            .slew_v_per_s
            .min(0.9 * link_slew_v_per_s / caps.sample_rate_hz * rate);
    }
    config
}

/// The figures of a run's ticks over the path (after the ramp-in).
fn record_of(
    samples: Vec<Sample>,
    trajectory: &Trajectory,
    stroke_um: f64,
    trips: Vec<String>,
    mode: Mode,
) -> RunRecord {
    let path: Vec<Sample> = samples
        .iter()
        .filter(|s| trajectory.on_path(s.t_s))
        .copied()
        .collect();
    let t: Vec<f64> = path.iter().map(|s| s.t_s - trajectory.ramp_in_s).collect();
    let col = |f: &dyn Fn(&Sample) -> f64| path.iter().map(f).collect::<Vec<f64>>();
    let (rx, ry) = (col(&|s| s.reference_um[0]), col(&|s| s.reference_um[1]));
    let (mx, my) = (col(&|s| s.measured_um[0]), col(&|s| s.measured_um[1]));
    let metrics = tracking(
        &t,
        [&rx, &ry],
        [&mx, &my],
        stroke_um,
        trajectory.center_um(),
        trajectory.freq_hz(),
    );
    RunRecord {
        samples,
        metrics,
        trips,
        warnings: Vec::new(),
        mode,
    }
}

/// Runs a trajectory open loop or under feedforward (static, or dynamic on the measured
/// `plant` with the measured `creep` compensated) on a stage that can only play and
/// record whole blocks (a hardware link): the controller's voltages are computed ahead at
/// the control rate (neither mode uses the measurement), held for each control period,
/// played through [`crate::stage::run_waveform`], and the measurement at the end of each
/// period becomes that tick's sample — the same figures [`run_trajectory`] gives.
// Issue 30 gathers these into one track job spec; until then each is its own argument.
#[allow(clippy::too_many_arguments)]
pub fn run_trajectory_blocks(
    stage: &mut dyn Stage,
    config: &ControlConfig,
    models: [BoucWenParams; 2],
    plant: Option<&crate::plant::PlantModel>,
    creep: Option<&crate::control::creep::CreepModels>,
    classes: &[Option<crate::hysteresis::class::ClassModel>; 2],
    trajectory: &Trajectory,
    stroke_um: f64,
) -> Result<RunRecord, LoopError> {
    if config.mode.uses_feedback() {
        return Err(LoopError::NeedsHostLoop {
            mode: config.mode.name(),
        });
    }
    let caps = stage.capabilities();
    let ratio = caps.sample_rate_hz / config.control_rate_hz;
    if (ratio - ratio.round()).abs() > 1e-9 || ratio < 1.0 {
        return Err(LoopError::Rates {
            plant_hz: caps.sample_rate_hz,
            control_hz: config.control_rate_hz,
        });
    }
    let per_tick = ratio.round() as usize;
    let rails = (caps.voltage_min_v, caps.voltage_max_v);
    let mut axes = [
        AxisController::new(models[0], config.design(Axis::X), config, rails),
        AxisController::new(models[1], config.design(Axis::Y), config, rails),
    ];
    let dt = 1.0 / config.control_rate_hz;
    let mut coupling = IDENTITY;
    if let Some(p) = plant {
        for (a, axis) in axes.iter_mut().zip([Axis::X, Axis::Y]) {
            a.set_dynamic(DynamicInverse::new(p.axis(axis), dt).ok());
        }
        coupling = decoupling(p);
    }
    if let Some(c) = creep {
        axes[0].set_creep(Some(crate::control::creep::CreepInverse::new(&c.x, dt)));
        axes[1].set_creep(Some(crate::control::creep::CreepInverse::new(&c.y, dt)));
    }
    for (a, class) in axes.iter_mut().zip(classes) {
        a.set_class(class.clone());
    }
    let ticks = (trajectory.duration_s() / dt).round() as usize;
    let mut refs = Vec::with_capacity(ticks);
    let (mut xv, mut yv) = (
        Vec::with_capacity(ticks * per_tick),
        Vec::with_capacity(ticks * per_tick),
    );
    for k in 0..ticks {
        let now = k as f64 * dt;
        let plan = |d: f64| trajectory.reference(now + d);
        // Neither mode reads the measurement: the reference stands in for it.
        let v = planned_step(
            &mut axes,
            config.mode,
            &coupling,
            dt,
            &plan,
            [0.0, 0.0],
            plan(0.0),
        );
        xv.extend(std::iter::repeat_n(v[0], per_tick));
        yv.extend(std::iter::repeat_n(v[1], per_tick));
        // The sample pairs the measurement at the end of the tick with the reference
        // at that instant.
        refs.push((plan(dt), v));
    }
    let m = crate::stage::run_waveform(stage, &xv, &yv)?;
    let samples = refs
        .iter()
        .enumerate()
        .map(|(k, (r, v))| {
            let i = ((k + 1) * per_tick - 1).min(m.len().saturating_sub(1));
            let y = [m.x_um[i], m.y_um[i]];
            Sample {
                t_s: (k + 1) as f64 * dt,
                reference_um: *r,
                measured_um: y,
                voltage_v: *v,
                error_um: [r[0] - y[0], r[1] - y[1]],
            }
        })
        .collect();
    Ok(record_of(
        samples,
        trajectory,
        stroke_um,
        Vec::new(),
        config.mode,
    ))
}
