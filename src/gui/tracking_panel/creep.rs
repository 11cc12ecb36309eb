//! The tracking panel's creep row: the session's creep model, and its identification on
//! the simulated twin ([`crate::jobs::creep`]): three holds of a shaped step under the
//! dynamic feedforward, the drift fitted, refined once, and stored in the session for
//! every later run to compensate.

use super::*;
use crate::jobs::creep::{CreepOutput, CreepProgress, CreepSpec, HOLDS};
use crate::worker::CreepSetup;

/// The creep identification's state in the panel.
#[derive(Debug, Clone)]
pub struct CreepRow {
    /// The step, µm.
    pub step_um: f64,
    /// How long each hold lasts, s.
    pub hold_s: f64,
    /// The job in flight and where it is.
    pub job: Option<(JobId, Option<CreepProgress>)>,
    /// The last identification's figures.
    pub last: Option<CreepOutput>,
    /// Why the last one did not start or finish.
    pub failure: Option<String>,
}

impl Default for CreepRow {
    fn default() -> Self {
        Self {
            step_um: 40.0,
            hold_s: 100.0,
            job: None,
            last: None,
            failure: None,
        }
    }
}

/// Starts the identification on the simulated twin.
fn start(p: &mut TrackingPanel, cx: &mut PanelCx<'_>) {
    match CreepSpec::new(cx.session, p.creep.step_um, p.creep.hold_s) {
        Ok(spec) => {
            p.creep.failure = None;
            let setup = CreepSetup {
                stage: cx.session.stage.clone(),
                spec,
            };
            let id = cx.begin(JobOwner::Creep, Job::Creep(Box::new(setup)));
            p.creep.job = Some((id, None));
        }
        Err(e) => p.creep.failure = Some(e.to_string()),
    }
}

/// The row: the model in use, the knobs, the button, and the last result.
pub(super) fn creep_row(
    p: &mut TrackingPanel,
    cx: &mut PanelCx<'_>,
    busy: bool,
    ui: &mut egui::Ui,
) {
    ui.horizontal_wrapped(|ui| {
        ui.strong("Creep");
        match &cx.session.model.creep {
            Some(c) => ui.label(format!(
                "compensated by the session's model ({} + {} time constants)",
                c.x.tau_s.len(),
                c.y.tau_s.len()
            )),
            None => ui.label("not compensated: the session has no creep model"),
        }
        .on_hover_text(
            cx.session
                .model
                .creep
                .as_ref()
                .map_or("", |c| c.source.as_str()),
        );
        let label = ui.label("Step");
        ui.add(
            egui::DragValue::new(&mut p.creep.step_um)
                .range(1.0..=50.0)
                .suffix(" µm"),
        )
        .labelled_by(label.id);
        let label = ui.label("Hold");
        ui.add(
            egui::DragValue::new(&mut p.creep.hold_s)
                .range(1.0..=300.0)
                .suffix(" s"),
        )
        .labelled_by(label.id);
        match p.creep.job {
            Some((id, progress)) => {
                let (share, text) = match progress {
                    Some(g) => (
                        (g.hold as f64 + g.held_s / g.hold_s.max(1e-9)) / HOLDS as f64,
                        format!("hold {} of {HOLDS}: {:.0} / {:.0} s", g.hold + 1, g.held_s, g.hold_s),
                    ),
                    None => (0.0, "starting".to_owned()),
                };
                ui.add(
                    egui::ProgressBar::new(share as f32)
                        .desired_width(260.0)
                        .text(text),
                );
                if ui.button("Cancel creep").clicked() {
                    cx.send(Command::Cancel(id));
                }
            }
            None => {
                if ui
                    .add_enabled(!busy, egui::Button::new("Measure creep"))
                    .on_hover_text(
                        "On the simulated twin: a shaped step held under the dynamic feedforward three times (uncompensated, with the first fit, with the refined one); the fitted model becomes the session's",
                    )
                    .clicked()
                {
                    start(p, cx);
                }
            }
        }
        if let Some(c) = &p.creep.last {
            ui.label(format!(
                "last: drift X {:.3} / Y {:.3} % of the step, compensated {:.3} / {:.3} %",
                c.drift_pct[0], c.drift_pct[1], c.compensated_drift_pct[0], c.compensated_drift_pct[1]
            ));
        }
        if let Some(f) = &p.creep.failure {
            ui.colored_label(ui.visuals().error_fg_color, f);
        }
    });
}
