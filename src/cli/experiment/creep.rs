//! `experiment creep`: a held step's creep measured and its model fitted, stored with
//! `--save-session`.

use super::*;
use piezo_workbench::jobs::JobError;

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
    use piezo_workbench::jobs::creep::{CreepSpec, run};
    let session = load_session(session_path)?;
    let spec = CreepSpec::new(&session, step_um, hold_s)?;
    let out = run(
        &spec,
        &mut |_| {
            open_stage(stage, &session)
                .map_err(|e| JobError::failed("creep test", format!("{e:#}")))
        },
        &mut piezo_workbench::jobs::unobserved,
    )?;
    let models = &out.models;
    let view = CreepJson {
        step_um,
        hold_s,
        drift_pct_x: out.drift_pct[0],
        drift_pct_y: out.drift_pct[1],
        compensated_drift_pct_x: out.compensated_drift_pct[0],
        compensated_drift_pct_y: out.compensated_drift_pct[1],
        creep: models,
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
        target.model.creep = Some(out.models.clone());
        target.save(path)?;
        eprintln!("saved the creep model to {}", path.display());
    }
    Ok(())
}
