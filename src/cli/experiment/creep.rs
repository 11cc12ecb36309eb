//! `experiment creep`: a held step's creep measured and its model fitted, stored with
//! `--save-session`.

use super::*;

/// What `experiment creep --json` prints.
#[derive(serde::Serialize)]
pub(super) struct CreepJson<'a> {
    step_um: f64,
    hold_s: f64,
    drift_pct_x: f64,
    drift_pct_y: f64,
    compensated_drift_pct_x: f64,
    compensated_drift_pct_y: f64,
    creep: &'a piezo_workbench::control::creep::CreepModels,
}

/// `experiment creep`: a shaped step from rest held under the dynamic feedforward (without
/// creep compensation) on the stage; the position after it is fitted per axis
/// ([`piezo_workbench::control::creep::fit`]) and, with `--save-session`, stored as the
/// session's `model.creep`.
pub(super) fn creep(
    session_path: Option<&Path>,
    json: bool,
    stage: &str,
    step_um: f64,
    hold_s: f64,
    save_session: Option<&Path>,
) -> Result<()> {
    use piezo_workbench::control::creep::{CreepModels, fit};
    use piezo_workbench::control::{ClosedLoop, Mode, Shape, Trajectory, run_trajectory_into};
    let session = load_session(session_path)?;
    let models = super::super::track::session_models(&session)?;
    if session.plant.is_none() {
        anyhow::bail!(
            "the creep test holds a step under the dynamic feedforward, which inverts the measured plant: measure it first with `experiment sweep --save-session FILE`"
        );
    }
    // A shaped step (20 ms at constant velocity with 5 ms blends), which the dynamic
    // feedforward follows without ringing; the record starts as it lands.
    let (pass_s, blend_s) = (0.02, 0.005);
    let traj = Trajectory::new(
        Shape::Ramp {
            from_um: 0.0,
            to_um: step_um,
            pass_s,
            blend_s,
            hold_s,
        },
        1.0,
    );
    traj.validate()?;
    // Three holds, each from rest on a fresh stage: without compensation (the creep
    // itself), with the first fit compensated (what it left, fitted again and added: the
    // hysteresis inverse's small reversal as the compensation eases the drive off is
    // part of the path), and with the sum (the figure reported).
    let dt = 1.0 / session.control.control_rate_hz;
    let t_step = traj.ramp_in_s + pass_s + blend_s;
    let hold = |creep: Option<&CreepModels>| -> Result<(Vec<f64>, [Vec<f64>; 2])> {
        let mut config = session.control.clone();
        config.mode = Mode::DynamicFeedforward;
        let mut stage = open_stage(stage, &session)?;
        let record = {
            let mut lp =
                ClosedLoop::measured(&mut stage, config, models, session.plant.clone(), creep)?;
            // 100 samples per decade of time after the step, each the mean of its ticks.
            let mut bins: Vec<(f64, [f64; 2], usize)> = Vec::new();
            let r = run_trajectory_into(&mut lp, &traj, step_um, &mut |s| {
                let t = s.t_s - t_step;
                if t <= 0.0 {
                    return;
                }
                let bin = (100.0 * (t / 1e-3).max(1.0).log10()).floor();
                match bins.last_mut() {
                    Some((b, sum, n)) if *b == bin => {
                        sum[0] += s.measured_um[0];
                        sum[1] += s.measured_um[1];
                        *n += 1;
                    }
                    _ => bins.push((bin, s.measured_um, 1)),
                }
            });
            if !r.trips.is_empty() {
                anyhow::bail!("the creep test tripped: {}", r.trips.join("; "));
            }
            bins
        };
        stage.go_safe().context("returning the stage to 0 V")?;
        // Each bin's time: the middle of its ticks (the bins are contiguous from the step).
        let mut t_first = 0.0;
        let (mut t, mut x, mut y) = (Vec::new(), Vec::new(), Vec::new());
        for (_, sum, n) in &record {
            let n = *n as f64;
            t.push(t_first + 0.5 * n * dt);
            t_first += n * dt;
            x.push(sum[0] / n);
            y.push(sum[1] / n);
        }
        Ok((t, [x, y]))
    };
    let drift = |t: &[f64], v: &[f64]| {
        let from = t.iter().position(|&ti| ti >= 0.5).unwrap_or(0);
        100.0 * (v[v.len() - 1] - v[from]).abs() / step_um
    };
    let source = format!(
        "a {step_um} µm step held {hold_s} s under dynamic feedforward, fitted and refined once ({}), {}",
        session.name,
        piezo_workbench::plant::utc_now_rfc3339()
    );
    let (t0, raw) = hold(None)?;
    let first = CreepModels {
        x: fit(&t0, &raw[0])?,
        y: fit(&t0, &raw[1])?,
        source: source.clone(),
    };
    let (t1, left) = hold(Some(&first))?;
    // The compensation's efficiency e: the share of the creep the first fit took out.
    // The compensation eases the drive off on the hysteresis inverse's reversal branch,
    // whose slope the model (fitted to full loops) gets wrong by several %, so e is not
    // 1. What the first fit left is fitted and added scaled by 1/e, a Newton step rather
    // than a fixed-point one, so that a gain error does not leave (1 − e)² behind.
    let signed = |t: &[f64], v: &[f64]| {
        let from = t.iter().position(|&ti| ti >= 0.5).unwrap_or(0);
        v[v.len() - 1] - v[from]
    };
    let add = |a: &piezo_workbench::control::creep::CreepModel,
               b: piezo_workbench::control::creep::CreepModel,
               e: f64| {
        let mut m = a.clone();
        for (w, r) in m.weight.iter_mut().zip(&b.weight) {
            *w += r / e;
        }
        m.fit_rms_um = b.fit_rms_um;
        m
    };
    let efficiency = |axis: usize| {
        let (d0, d1) = (signed(&t0, &raw[axis]), signed(&t1, &left[axis]));
        let e = if d0.abs() > 1e-9 { 1.0 - d1 / d0 } else { 1.0 };
        e.clamp(0.5, 1.5)
    };
    let models = CreepModels {
        x: add(&first.x, fit(&t1, &left[0])?, efficiency(0)),
        y: add(&first.y, fit(&t1, &left[1])?, efficiency(1)),
        source,
    };
    let (t2, held) = hold(Some(&models))?;
    let view = CreepJson {
        step_um,
        hold_s,
        drift_pct_x: drift(&t0, &raw[0]),
        drift_pct_y: drift(&t0, &raw[1]),
        compensated_drift_pct_x: drift(&t2, &held[0]),
        compensated_drift_pct_y: drift(&t2, &held[1]),
        creep: &models,
    };
    let mut rows = vec![
        row(
            "drift X (0.5 s to end)",
            view.drift_pct_x,
            3,
            "% of step",
            "",
        ),
        row(
            "drift Y (0.5 s to end)",
            view.drift_pct_y,
            3,
            "% of step",
            "",
        ),
        row(
            "compensated drift X",
            view.compensated_drift_pct_x,
            3,
            "% of step",
            "≤ 0.1",
        ),
        row(
            "compensated drift Y",
            view.compensated_drift_pct_y,
            3,
            "% of step",
            "≤ 0.1",
        ),
        row("fit residual X", models.x.fit_rms_um * 1e3, 1, "nm rms", ""),
        row("fit residual Y", models.y.fit_rms_um * 1e3, 1, "nm rms", ""),
    ];
    for (name, m) in [("X", &models.x), ("Y", &models.y)] {
        for (tau, w) in m.tau_s.iter().zip(&m.weight) {
            rows.push(row(
                format!("{name} weight at τ = {tau:.3} s"),
                100.0 * w,
                3,
                "%",
                "",
            ));
        }
    }
    emit(
        json,
        &view,
        "Creep of a held step under dynamic feedforward",
        &rows,
    )?;
    if let Some(path) = save_session {
        let mut target = if path.exists() {
            piezo_workbench::session::Session::load(path)?
        } else {
            session.clone()
        };
        target.model.creep = Some(models);
        target.save(path)?;
        eprintln!("saved the creep model to {}", path.display());
    }
    Ok(())
}
