//! The stage selector's hardware window: connect to a Red Pitaya (or the emulator) at an
//! address, and show its `*IDN?` reply, the link's measured round trip and throughput,
//! and what that means for control. The worker runs the check ([`Job::CheckLink`]: it
//! plays one segment at 0 V and leaves the outputs off) and keeps the connected board
//! for "Use this board".

use eframe::egui;

use super::panel::PanelCx;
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
fn check(p: &mut HardwareWindow, cx: &mut PanelCx<'_>) {
    let config = RedPitayaConfig {
        address: p.address.trim().to_owned(),
        ..cx.session.hardware.clone()
    };
    p.last = None;
    let id = cx.begin(JobOwner::Link, Job::CheckLink(Box::new(config)));
    p.checking = Some(id);
}

impl HardwareWindow {
    /// Draws the window if open.
    pub fn window(&mut self, ctx: &egui::Context, cx: &mut PanelCx<'_>) {
        window(self, cx, ctx);
    }
}

fn window(p: &mut HardwareWindow, cx: &mut PanelCx<'_>, ctx: &egui::Context) {
    let mut open = p.open;
    egui::Window::new("Hardware: Red Pitaya").open(&mut open).show(ctx, |ui| {
        ui.horizontal(|ui| {
            let label = ui.label("Address");
            ui.text_edit_singleline(&mut p.address).labelled_by(label.id);
            let busy = p.checking();
            if ui.add_enabled(!busy, egui::Button::new(if busy { "Connecting..." } else { "Connect" })).clicked() {
                check(p, cx);
            }
        });
        ui.label("Wiring and scaling come from the session's `hardware` section.");
        match &p.last {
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
                    matches!(p.last, Some(Ok(_))) && !cx.view.stage_busy(),
                    egui::Button::new("Use this board"),
                )
                .on_hover_text("Runs, step tests and recordings go to the board; the loop runs at the link's rate")
                .clicked()
                && let Some(Ok(report)) = &p.last
            {
                let caps = report.capabilities.clone();
                // The hand-over gate: both axes' gains, at the rate the link keeps, must be
                // predicted stable on the session's measured plant.
                let config = crate::control::link_rate_config(
                    cx.session.control.clone(),
                    &caps,
                    cx.session.hardware.slew_v_per_s,
                );
                match crate::control::tuning::gate(cx.session.plant.as_ref(), &config) {
                    Ok(_) => {
                        cx.use_checked_board();
                        // The board is the worker's now; a new check connects again.
                        p.last = None;
                    }
                    Err(e) => cx.view.status = format!("not handed to the board: {e}"),
                }
            }
            if ui
                .add_enabled(!cx.view.on_simulated && !cx.view.stage_busy(), egui::Button::new("Back to the simulated stage"))
                .clicked()
            {
                cx.use_simulated_stage();
            }
        });
    });
    p.open = open;
}
