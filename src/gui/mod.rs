//! The desktop workbench: the only module that imports eframe, egui and egui_plot.
//!
//! One file per panel. Panels read the app's state and queue [`crate::worker::Command`]s;
//! every long piece of work is a worker [`crate::worker::Job`] whose id the app records
//! with its owner ([`state`]), so its outcome returns to the panel that asked and stale
//! events are dropped. The app drains worker events before drawing and sends the queued
//! commands at the end of the frame. The GUI starts no thread and opens no link: the
//! worker owns the stage, the board's link and every job, and wakes the GUI through a
//! closure.

mod app;
pub mod bench;
pub mod geometry_panel;
pub mod hardware_window;
mod hysteresis_panel;
mod identification_panel;
pub mod panel;
mod plot;
mod report_action;
pub mod state;
pub mod telemetry_strip;
mod top_bar;
pub mod tracking_panel;
pub mod tuning_panel;
pub mod view;

pub use app::{PanelKind, WorkbenchApp};
pub use panel::{Panel, PanelCx};
pub use state::{JobOwner, RunOwner};
pub use telemetry_strip::TelemetryStrip;
pub use view::{SweepView, ViewState};

use eframe::egui;

/// The app icon, 64 × 64 RGBA from `assets/icon.rgba`.
pub fn icon() -> egui::IconData {
    egui::IconData {
        rgba: include_bytes!("../../assets/icon.rgba").to_vec(),
        width: 64,
        height: 64,
    }
}

/// `$XDG_CONFIG_HOME/piezo-workbench`, else `~/.config/piezo-workbench`.
fn config_dir() -> Option<std::path::PathBuf> {
    let base = std::env::var_os("XDG_CONFIG_HOME")
        .map(std::path::PathBuf::from)
        .or_else(|| {
            std::env::var_os("HOME").map(|h| std::path::PathBuf::from(h).join(".config"))
        })?;
    Some(base.join("piezo-workbench"))
}

/// Opens the workbench window on the default session and the simulated stage.
pub fn run() -> Result<(), String> {
    let options = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_title("piezo-workbench")
            .with_inner_size([1400.0, 900.0])
            .with_maximized(true)
            .with_min_inner_size([900.0, 600.0])
            .with_icon(icon()),
        renderer: eframe::Renderer::Glow,
        ..Default::default()
    };
    eframe::run_native(
        "piezo-workbench",
        options,
        Box::new(|cc| {
            let mut app = WorkbenchApp::new(cc.egui_ctx.clone())
                .map_err(|e| -> Box<dyn std::error::Error + Send + Sync> { e.into() })?;
            if let Some(dir) = config_dir() {
                app = app.with_recent_file(dir.join("recent-sessions.txt"));
            }
            // The first screen shows something real: the example sweep and the loop the
            // session's model draws over it.
            app.load_example();
            Ok(Box::new(app))
        }),
    )
    .map_err(|e| e.to_string())
}
