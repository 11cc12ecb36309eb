//! The top bar: session (new, open, save, save as, recent), stage, run/stop, status.

use eframe::egui;

use super::app::WorkbenchApp;
use crate::control::{Shape, Trajectory};
use crate::worker::Command;

/// Draws the top bar.
pub fn ui(app: &mut WorkbenchApp, ui: &mut egui::Ui) {
    ui.horizontal(|ui| {
        ui.strong("Session");
        if ui.button("New").clicked() {
            app.new_session();
        }
        if ui.button("Open…").clicked()
            && let Some(path) = rfd::FileDialog::new()
                .add_filter("session", &["json"])
                .pick_file()
        {
            app.open_session(&path);
        }
        if ui.button("Save").clicked() {
            match app.view.session_path.clone() {
                Some(p) => {
                    app.save_session_to(&p);
                }
                None => save_as(app),
            }
        }
        if ui.button("Save as…").clicked() {
            save_as(app);
        }
        ui.menu_button("Recent", |ui| {
            if app.recent.is_empty() {
                ui.label("no recent sessions");
            }
            for p in app.recent.clone() {
                if ui.button(p.display().to_string()).clicked() {
                    app.open_session(&p);
                    ui.close();
                }
            }
        });
        if app.dirty_now {
            ui.label("* unsaved changes");
        }
        ui.separator();
        ui.strong("Stage");
        ui.label(app.view.stage_label.clone());
        if ui
            .button("Hardware...")
            .on_hover_text(
                "Connect to a Red Pitaya (or `piezo-workbench emulate`) and check the link",
            )
            .clicked()
        {
            app.hardware.open = true;
        }
        ui.separator();
        if app.stage_busy() {
            if ui.button("Stop").clicked() {
                app.view.send(Command::Stop);
            }
        } else if ui
            .button("Run circle")
            .on_hover_text("A 40 µm circle at 1 Hz with the session's controller")
            .clicked()
        {
            let t = Trajectory::new(
                Shape::Circle {
                    diameter_um: 40.0,
                    center_um: [27.0, 27.0],
                    freq_hz: 1.0,
                },
                5.0,
            );
            let mode = app.session.control.mode;
            let spec = crate::jobs::TrackSpec::new(&app.session, t, 40.0, mode);
            app.view.start_run(super::state::RunOwner::TopBar, spec);
        }
        if !app.view.trips.is_empty() && ui.button("Reset trip").clicked() {
            app.view.send(Command::Reset);
        }
        ui.separator();
        super::report_action::ui(app, ui);
        ui.separator();
        // One line, whatever the text: a long status is cut at the bar's end (the full
        // text in its tooltip and the log), so the panels below never move (issue 30).
        let mut status = app.view.status.clone();
        let dropped = app.dropped_batches();
        if dropped > 0 {
            status.push_str(&format!(" · {dropped} telemetry batches dropped"));
        }
        if let Some(last) = app.view.trips.last() {
            ui.add(
                egui::Label::new(egui::RichText::new(last).color(ui.visuals().warn_fg_color))
                    .truncate(),
            )
            .on_hover_text(last);
        }
        ui.add(egui::Label::new(&status).truncate())
            .on_hover_text(&status);
    });
}

fn save_as(app: &mut WorkbenchApp) {
    if let Some(path) = rfd::FileDialog::new()
        .add_filter("session", &["json"])
        .set_file_name("session.json")
        .save_file()
    {
        app.save_session_to(&path);
    }
}
