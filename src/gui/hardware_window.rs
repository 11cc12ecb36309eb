//! The stage selector's hardware window: connect to a Red Pitaya (or the emulator) at an
//! address, and show its `*IDN?` reply, the link's measured round trip and throughput,
//! and what that means for control. The check runs on a job thread (connecting can take
//! the whole timeout), plays one segment at 0 V and leaves the outputs off.

use std::time::Instant;

use crossbeam_channel::{Receiver, bounded};
use eframe::egui;

use super::app::WorkbenchApp;
use crate::stage::redpitaya::{RedPitayaConfig, RedPitayaStage, SEGMENT_LEN};
use crate::stage::{Measurement, Stage};

/// What a link check found.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkReport {
    /// The board's identity.
    pub idn: String,
    /// Median `*IDN?` round trip, ms.
    pub round_trip_ms: f64,
    /// Samples per second through play + record.
    pub throughput_samples_per_s: f64,
    /// Sample rate of the segments, Hz.
    pub sample_rate_hz: f64,
    /// The fastest host loop the round trip allows, Hz.
    pub host_loop_rate_hz: f64,
}

/// What a check hands back: the figures and the connected board.
type CheckResult = Result<(LinkReport, Box<dyn Stage>), String>;

/// The window's state.
pub struct HardwareWindow {
    /// Shown.
    pub open: bool,
    /// `HOST:PORT`.
    pub address: String,
    /// The last check's outcome.
    pub last: Option<Result<LinkReport, String>>,
    /// The board the last check connected to, ready to take over the runs.
    pub board: Option<Box<dyn Stage>>,
    job: Option<Receiver<CheckResult>>,
}

impl Default for HardwareWindow {
    fn default() -> Self {
        Self {
            open: false,
            address: RedPitayaConfig::default().address,
            last: None,
            board: None,
            job: None,
        }
    }
}

impl HardwareWindow {
    /// Whether a check is under way.
    pub fn checking(&self) -> bool {
        self.job.is_some()
    }

    /// Starts a check of the board at `address` with the session's wiring.
    pub fn check(&mut self, wiring: &RedPitayaConfig, ctx: &egui::Context) {
        let config = RedPitayaConfig {
            address: self.address.trim().to_owned(),
            ..wiring.clone()
        };
        let (tx, rx) = bounded(1);
        let wake = ctx.clone();
        let spawned = std::thread::Builder::new()
            .name("piezo-link-check".into())
            .spawn(move || {
                let _ = tx.send(check_link(config));
                wake.request_repaint();
            });
        match spawned {
            Ok(_) => self.job = Some(rx),
            Err(e) => self.last = Some(Err(format!("could not start the check: {e}"))),
        }
    }

    fn poll(&mut self) {
        if let Some(rx) = &self.job
            && let Ok(r) = rx.try_recv()
        {
            self.job = None;
            match r {
                Ok((report, board)) => {
                    self.last = Some(Ok(report));
                    self.board = Some(board);
                }
                Err(e) => {
                    self.last = Some(Err(e));
                    self.board = None;
                }
            }
        }
    }
}

fn check_link(config: RedPitayaConfig) -> CheckResult {
    let mut stage = RedPitayaStage::connect(config).map_err(|e| e.to_string())?;
    let zeros = vec![0.0; SEGMENT_LEN];
    let mut m = Measurement::default();
    let t = Instant::now();
    stage
        .run_block(&zeros, &zeros, &mut m)
        .map_err(|e| e.to_string())?;
    let wall = t.elapsed().as_secs_f64();
    stage.go_safe().map_err(|e| e.to_string())?;
    let s = stage.stats().clone();
    let report = LinkReport {
        idn: stage.idn().trim().to_owned(),
        round_trip_ms: s.round_trip_ms,
        throughput_samples_per_s: SEGMENT_LEN as f64 / wall,
        sample_rate_hz: stage.capabilities().sample_rate_hz,
        host_loop_rate_hz: s.host_loop_rate_hz(),
    };
    Ok((report, Box::new(stage)))
}

/// Draws the window if open.
pub fn ui(app: &mut WorkbenchApp, ctx: &egui::Context) {
    app.hardware.poll();
    if app.hardware.checking() {
        ctx.request_repaint();
    }
    let mut open = app.hardware.open;
    egui::Window::new("Hardware: Red Pitaya").open(&mut open).show(ctx, |ui| {
        ui.horizontal(|ui| {
            let label = ui.label("Address");
            ui.text_edit_singleline(&mut app.hardware.address).labelled_by(label.id);
            let busy = app.hardware.checking();
            if ui.add_enabled(!busy, egui::Button::new(if busy { "Connecting..." } else { "Connect" })).clicked() {
                let wiring = app.session.hardware.clone();
                app.hardware.check(&wiring, ctx);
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
                .add_enabled(app.hardware.board.is_some() && !app.running, egui::Button::new("Use this board"))
                .on_hover_text("Runs, step tests and recordings go to the board; the loop runs at the link's rate")
                .clicked()
                && let Some(caps) = app.hardware.board.as_ref().map(|b| b.capabilities())
            {
                // The hand-over gate: both axes' gains, at the rate the link keeps, must be
                // predicted stable on the session's measured plant.
                let config = crate::control::link_rate_config(
                    app.session.control.clone(),
                    &caps,
                    app.session.hardware.slew_v_per_s,
                );
                match crate::control::tuning::gate(app.session.plant.as_ref(), &config) {
                    Ok(_) => {
                        if let Some(board) = app.hardware.board.take() {
                            app.use_stage(board, ctx);
                        }
                    }
                    Err(e) => app.status = format!("not handed to the board: {e}"),
                }
            }
            if ui
                .add_enabled(!app.on_simulated_stage() && !app.running, egui::Button::new("Back to the simulated stage"))
                .clicked()
            {
                app.use_simulated_stage(ctx);
            }
        });
    });
    app.hardware.open = open;
}
