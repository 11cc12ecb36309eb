//! The shell: session handling, the worker, and the frame layout (top bar, panel
//! selector, the active panel, the telemetry strip). Events are routed in
//! [`super::state`]; each panel draws behind [`Panel`] with a [`PanelCx`].

use std::path::{Path, PathBuf};

use eframe::egui;

use super::geometry_panel::GeometryPanel;
use super::hardware_window::HardwareWindow;
use super::hysteresis_panel::HysteresisPanel;
use super::identification_panel::IdentificationPanel;
use super::panel::Panel;
use super::state::cx;
use super::telemetry_strip::TelemetryStrip;
use super::tracking_panel::TrackingPanel;
use super::tuning_panel::TuningPanel;
use super::view::ViewState;
use crate::session::Session;
use crate::stage::{SimStage, Stage};
use crate::worker::{Pacing, Worker, WorkerConfig};

/// The panels the selector offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PanelKind {
    /// Recorded sweeps and hysteresis loops.
    Hysteresis,
    /// Fitting Bouc–Wen.
    Identification,
    /// The flexure mechanism.
    Geometry,
    /// PID gains, step test, loop analysis.
    Tuning,
    /// Sine, circle and spiral tracking; A/B of the controllers.
    Tracking,
}

/// The whole app's state.
pub struct WorkbenchApp {
    /// The session being edited.
    pub session: Session,
    /// What the panels share: status, errors, the sweep on screen, the stage in use, the
    /// jobs in flight and the command queue.
    pub view: ViewState,
    saved_json: String,
    /// Recently opened or saved sessions, newest first.
    pub recent: Vec<PathBuf>,
    /// The active panel.
    pub panel: PanelKind,
    /// The hysteresis panel.
    pub hysteresis: HysteresisPanel,
    /// The identification panel.
    pub identification: IdentificationPanel,
    /// The geometry panel.
    pub geometry: GeometryPanel,
    /// The PID tuning panel.
    pub tuning: TuningPanel,
    /// The tracking panel.
    pub tracking: TrackingPanel,
    /// The hardware (link check) window.
    pub hardware: HardwareWindow,
    /// The telemetry strip.
    pub telemetry: TelemetryStrip,
    /// The top bar's report action.
    pub report: super::report_action::ReportAction,
    pub(super) worker: Worker,
    /// Whether the session differed from its file at the start of this frame (the
    /// comparison serialises the session, so it is done once per frame).
    pub(super) dirty_now: bool,
    title: String,
    recent_file: Option<PathBuf>,
}

impl WorkbenchApp {
    /// The app on the default session and a simulated stage; `ctx` is woken by the
    /// worker.
    pub fn new(ctx: egui::Context) -> Result<Self, String> {
        let session = Session::paper_platform().map_err(|e| e.to_string())?;
        let stage = SimStage::new(session.stage.clone()).map_err(|e| e.to_string())?;
        Self::on_stage(ctx, session, Box::new(stage))
    }

    /// The app on `session` with the runs going to `stage` (tests hand in a stage that
    /// stands in for a rig).
    pub fn on_stage(
        ctx: egui::Context,
        session: Session,
        stage: Box<dyn Stage>,
    ) -> Result<Self, String> {
        let simulated = stage.name().starts_with("simulated");
        let label = if simulated {
            "simulated (paper platform)".to_owned()
        } else {
            stage.name()
        };
        let worker = spawn_worker(stage, &session, ctx)?;
        let saved_json = session.to_json();
        let gains = [session.control.gains_x, session.control.gains_y];
        Ok(Self {
            view: ViewState::new(worker.job_ids(), label, simulated),
            session,
            saved_json,
            recent: Vec::new(),
            panel: PanelKind::Hysteresis,
            hysteresis: HysteresisPanel::default(),
            identification: IdentificationPanel::default(),
            geometry: GeometryPanel::default(),
            tuning: TuningPanel::new(gains),
            tracking: TrackingPanel::default(),
            hardware: HardwareWindow::default(),
            telemetry: TelemetryStrip::new(10.0),
            report: Default::default(),
            worker,
            dirty_now: false,
            title: String::new(),
            recent_file: None,
        })
    }

    /// Loads the example sweep (what the first screen shows).
    pub fn load_example(&mut self) {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("assets")
            .join("sweep-x-nested.csv");
        self.view.show_example(path);
    }

    /// Whether a job that drives the stage is in flight.
    pub fn stage_busy(&self) -> bool {
        self.view.stage_busy()
    }

    /// Keeps the recent-sessions list in `path` across runs (the desktop app uses the
    /// user's config folder; tests leave it off).
    pub fn with_recent_file(mut self, path: PathBuf) -> Self {
        if let Ok(text) = std::fs::read_to_string(&path) {
            self.recent = text
                .lines()
                .filter(|l| !l.trim().is_empty())
                .map(PathBuf::from)
                .take(8)
                .collect();
        }
        self.recent_file = Some(path);
        self
    }

    /// Whether the session differs from what was last opened or saved.
    pub fn dirty(&self) -> bool {
        self.session.to_json() != self.saved_json
    }

    /// Telemetry batches the worker had to drop.
    pub fn dropped_batches(&self) -> u64 {
        self.worker.dropped_batches()
    }

    /// Replaces the session with a fresh default one.
    pub fn new_session(&mut self) {
        match Session::paper_platform() {
            Ok(s) => {
                self.saved_json = s.to_json();
                self.session = s;
                self.view.session_path = None;
                self.after_session_change();
            }
            Err(e) => self.view.error = Some(e.to_string()),
        }
    }

    /// Opens a session file; on any error the current session stays and the error is
    /// shown.
    pub fn open_session(&mut self, path: &Path) -> bool {
        match Session::load(path) {
            Ok(s) => {
                self.saved_json = s.to_json();
                self.session = s;
                self.view.session_path = Some(path.to_owned());
                self.remember(path);
                self.view.error = None;
                self.after_session_change();
                self.view.status = format!("opened {}", path.display());
                true
            }
            Err(e) => {
                self.view.error = Some(format!("could not open the session: {e}"));
                false
            }
        }
    }

    /// Saves the session (atomically); on failure the previous file is intact and the
    /// error is shown.
    pub fn save_session_to(&mut self, path: &Path) -> bool {
        match self.session.save(path) {
            Ok(()) => {
                self.saved_json = self.session.to_json();
                self.view.session_path = Some(path.to_owned());
                self.remember(path);
                self.view.status = format!("saved {}", path.display());
                true
            }
            Err(e) => {
                self.view.error = Some(format!("could not save the session: {e}"));
                false
            }
        }
    }

    fn remember(&mut self, path: &Path) {
        self.recent.retain(|p| p != path);
        self.recent.insert(0, path.to_owned());
        self.recent.truncate(8);
        if let Some(file) = &self.recent_file {
            let text: String = self
                .recent
                .iter()
                .map(|p| format!("{}\n", p.display()))
                .collect();
            let written = file
                .parent()
                .map_or(Ok(()), std::fs::create_dir_all)
                .and_then(|()| crate::atomic_file::write(file, text.as_bytes()));
            if let Err(e) = written {
                self.view.status = format!(
                    "could not remember recent sessions in {}: {e}",
                    file.display()
                );
            }
        }
    }

    fn after_session_change(&mut self) {
        cx!(self).after_session_change();
    }

    /// Draws one frame into `ui` (the whole window): what eframe's `ui` calls, and what
    /// headless tests drive.
    pub fn show(&mut self, ui: &mut egui::Ui) {
        self.drain_events();
        // Drag and drop: a CSV dropped anywhere loads through the same path as the dialog.
        let dropped: Vec<PathBuf> = ui.ctx().input(|i| {
            i.raw
                .dropped_files
                .iter()
                .map(|f| f.path().to_path_buf())
                .filter(|p| !p.as_os_str().is_empty())
                .collect()
        });
        for path in dropped {
            cx!(self).request_sweep(path, None);
            self.panel = PanelKind::Hysteresis;
        }
        self.dirty_now = self.dirty();
        egui::Panel::top("top_bar").show(ui, |ui| super::top_bar::ui(self, ui));
        let (meta, sink) = (
            super::panel::export_metadata(&self.session, &self.view),
            self.view.export.clone(),
        );
        egui::Panel::bottom("telemetry")
            .exact_size(150.0)
            .show(ui, |ui| self.telemetry.ui(ui, &meta, &sink));
        egui::Panel::left("panel_selector")
            .exact_size(150.0)
            .show(ui, |ui| {
                ui.heading("Panels");
                ui.selectable_value(&mut self.panel, PanelKind::Hysteresis, "Hysteresis");
                ui.selectable_value(&mut self.panel, PanelKind::Identification, "Identification");
                ui.selectable_value(&mut self.panel, PanelKind::Geometry, "Geometry");
                ui.selectable_value(&mut self.panel, PanelKind::Tuning, "PID tuning");
                ui.selectable_value(&mut self.panel, PanelKind::Tracking, "Tracking");
            });
        egui::CentralPanel::default().show(ui, |ui| {
            if let Some(err) = self.view.error.clone() {
                ui.horizontal(|ui| {
                    ui.colored_label(ui.visuals().error_fg_color, format!("Error: {err}"));
                    if ui.button("Dismiss").clicked() {
                        self.view.error = None;
                    }
                });
                ui.separator();
            }
            let panel: &mut dyn Panel = match self.panel {
                PanelKind::Hysteresis => &mut self.hysteresis,
                PanelKind::Identification => &mut self.identification,
                PanelKind::Geometry => &mut self.geometry,
                PanelKind::Tuning => &mut self.tuning,
                PanelKind::Tracking => &mut self.tracking,
            };
            panel.ui(ui, &mut cx!(self));
        });
        let ctx = ui.ctx().clone();
        self.hardware.window(&ctx, &mut cx!(self));
        let title = format!(
            "piezo-workbench — {}{}",
            self.view
                .session_path
                .as_ref()
                .map_or_else(|| "default session".to_owned(), |p| p.display().to_string()),
            if self.dirty_now { " *" } else { "" }
        );
        if title != self.title {
            ui.ctx()
                .send_viewport_cmd(egui::ViewportCommand::Title(title.clone()));
            self.title = title;
        }
        if let Some(message) = self.view.export.take() {
            self.view.status = message;
        }
        for c in self.view.take_queued() {
            if !self.worker.send(c) {
                self.view.error = Some("the worker has stopped".into());
            }
        }
        if self.view.jobs.any(|_| true) {
            ui.ctx().request_repaint();
        }
    }
}

/// A worker over `stage`, with the loop at the rate the stage's link keeps.
fn spawn_worker(
    stage: Box<dyn Stage>,
    session: &Session,
    ctx: egui::Context,
) -> Result<Worker, String> {
    let models = [
        session.model.x.ok_or("the session has no X model")?,
        session.model.y.ok_or("the session has no Y model")?,
    ];
    let control = crate::control::link_rate_config(
        session.control.clone(),
        &stage.capabilities(),
        session.hardware.slew_v_per_s,
    );
    let mut config = WorkerConfig::new(control, models);
    config.pacing = Pacing::RealTime;
    config.plant = session.plant.clone();
    Worker::spawn(stage, config, Box::new(move || ctx.request_repaint())).map_err(|e| e.to_string())
}

impl eframe::App for WorkbenchApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        self.show(ui);
    }
}
