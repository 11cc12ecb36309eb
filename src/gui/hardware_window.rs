//! The stage selector's hardware window: connect to a Red Pitaya (or the emulator) at an
//! address, and show its `*IDN?` reply, the link's measured round trip and throughput,
//! and what that means for control. The worker runs the check ([`Job::CheckLink`]: it
//! plays one segment at 0 V and leaves the outputs off) and keeps the connected board
//! for "Use this board".

use eframe::egui;

use super::app::WorkbenchApp;
use super::state::JobOwner;
use crate::stage::redpitaya::{LinkReport, RedPitayaConfig};
use crate::worker::{Job, JobId};

/// The window's state.
pub struct HardwareWindow {
    /// Shown.
    pub open: bool,
    /// `HOST:PORT`.
    pub address: String,
    /// The last check's outcome (the worker holds the board it connected to).
    pub last: Option<Result<LinkReport, String>>,
    /// The check in flight.
    pub checking: Option<JobId>,
}

impl Default for HardwareWindow {
    fn default() -> Self {
        Self {
            open: false,
            address: RedPitayaConfig::default().address,
            last: None,
            checking: None,
        }
    }
}

impl HardwareWindow {
    /// Whether a check is under way.
    pub fn checking(&self) -> bool {
        self.checking.is_some()
    }
}

/// Starts a check of the board at the window's address with the session's wiring.
fn check(app: &mut WorkbenchApp) {
    let config = RedPitayaConfig {
        address: app.hardware.address.trim().to_owned(),
        ..app.session.hardware.clone()
    };
    app.hardware.last = None;
    let id = app.begin(JobOwner::Link, Job::CheckLink(Box::new(config)));
    app.hardware.checking = Some(id);
}

/// Draws the window if open.
pub fn ui(app: &mut WorkbenchApp, ctx: &egui::Context) {
    let mut open = app.hardware.open;
    egui::Window::new("Hardware: Red Pitaya").open(&mut open).show(ctx, |ui| {
        ui.horizontal(|ui| {
            let label = ui.label("Address");
            ui.text_edit_singleline(&mut app.hardware.address).labelled_by(label.id);
            let busy = app.hardware.checking();
            if ui.add_enabled(!busy, egui::Button::new(if busy { "Connecting..." } else { "Connect" })).clicked() {
                check(app);
            }
        });
        ui.label("Wiring and scaling come from the session's `hardware` section.");
        match &app.hardware.last {
            Some(Ok(r)) => {
                ui.label(format!("IDN: {}", r.idn));
                ui.label(format!("Round trip: {:.2} ms", r.round_trip_ms));
                ui.label(format!(
                    "Throughput: {:.0} samples/s while playing and recording at {:.0} Hz ({:.0} % of real time)",
                    r.throughput_samples_per_s,
                    r.sample_rate_hz,
                    100.0 * r.throughput_samples_per_s / r.sample_rate_hz
                ));
                ui.label(format!(
                    "A host closed loop over this link can run at about {:.0} Hz (each tick one level set and two \
                     reads); open loop, feedforward and identification run segment by segment at the full rate. \
                     Gains tuned for 10 kHz must be checked at the link rate: `track --stage` prints the margins.",
                    r.host_loop_rate_hz
                ));
            }
            Some(Err(e)) => {
                ui.colored_label(ui.visuals().error_fg_color, format!("Link check failed: {e}"));
            }
            None => {
                ui.label("Not checked yet.");
            }
        }
        ui.separator();
        ui.horizontal(|ui| {
            if ui
                .add_enabled(
                    matches!(app.hardware.last, Some(Ok(_))) && !app.stage_busy(),
                    egui::Button::new("Use this board"),
                )
                .on_hover_text("Runs, step tests and recordings go to the board; the loop runs at the link's rate")
                .clicked()
                && let Some(Ok(report)) = &app.hardware.last
            {
                let caps = report.capabilities.clone();
                // The hand-over gate: both axes' gains, at the rate the link keeps, must be
                // predicted stable on the session's measured plant.
                let config = crate::control::link_rate_config(
                    app.session.control.clone(),
                    &caps,
                    app.session.hardware.slew_v_per_s,
                );
                match crate::control::tuning::gate(app.session.plant.as_ref(), &config) {
                    Ok(_) => {
                        app.use_checked_board();
                        // The board is the worker's now; a new check connects again.
                        app.hardware.last = None;
                    }
                    Err(e) => app.status = format!("not handed to the board: {e}"),
                }
            }
            if ui
                .add_enabled(!app.on_simulated_stage() && !app.stage_busy(), egui::Button::new("Back to the simulated stage"))
                .clicked()
            {
                app.use_simulated_stage();
            }
        });
    });
    app.hardware.open = open;
}
