//! The top bar's "Report…": the session's report ([`crate::report`]) written into a
//! folder the user picks, run on the worker (a fresh copy of the simulated twin) with
//! its progress in the bar and a Cancel, the same job as `piezo-workbench report`.

use eframe::egui;

use super::app::WorkbenchApp;
use super::state::JobOwner;
use crate::report::{ReportProgress, ReportSpec};
use crate::worker::{Command, Job, JobId, ReportDone, ReportSetup};

/// The report action's state.
#[derive(Debug, Default)]
pub struct ReportAction {
    /// The report being made, and the part it is on.
    pub job: Option<(JobId, Option<ReportProgress>)>,
    /// The last report written.
    pub last: Option<ReportDone>,
}

/// The button, or the running report's progress and Cancel.
pub fn ui(app: &mut WorkbenchApp, ui: &mut egui::Ui) {
    if let Some((id, progress)) = app.report.job {
        let text = match progress {
            Some(p) => format!(
                "report: {} ({}/{})",
                crate::choice::Choice::name(p.part),
                p.index + 1,
                p.of
            ),
            None => "report: starting".into(),
        };
        ui.label(text);
        if ui.button("Cancel report").clicked() {
            app.view.send(Command::Cancel(id));
        }
        return;
    }
    let clicked = ui
        .button("Report…")
        .on_hover_text(
            "Write a report of the session (plant, fit, tune, closed loop, tracking, airborne) into a folder: one page with its plots, their SVG, PNG and CSV files and report.json, as `piezo-workbench report` does; run on a fresh copy of the simulated twin",
        )
        .clicked();
    if clicked && let Some(dir) = rfd::FileDialog::new().pick_folder() {
        start(app, dir);
    }
}

/// Starts the report into `dir`.
pub fn start(app: &mut WorkbenchApp, dir: std::path::PathBuf) {
    let spec = ReportSpec::all(app.session.clone(), app.view.session_path.clone());
    let setup = ReportSetup {
        stage: app.session.stage.clone(),
        spec,
        dir,
    };
    let id = app
        .view
        .begin(JobOwner::Report, Job::Report(Box::new(setup)));
    app.report.job = Some((id, None));
}
