//! The shell: session handling, the worker, event routing, and the frame layout (top
//! bar, panel selector, the active panel, the telemetry strip).

use std::path::{Path, PathBuf};

use eframe::egui;

use super::geometry_panel::GeometryPanel;
use super::hysteresis_panel::HysteresisPanel;
use super::identification_panel::IdentificationPanel;
use super::telemetry_strip::TelemetryStrip;
use super::tracking_panel::{TrackResult, TrackingPanel};
use super::tuning_panel::TuningPanel;
use crate::control::{Mode, Trajectory};
use crate::session::Session;
use crate::stage::SimStage;
use crate::worker::{Command, Event, Pacing, Worker, WorkerConfig};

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

/// Which panel started the run in progress (the worker runs one at a time).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunOwner {
    /// The tuning panel's step test.
    StepTest,
    /// A single tracking run.
    Tracking,
    /// One run of the A/B sequence.
    Ab,
}

/// The whole app's state.
pub struct WorkbenchApp {
    /// The session being edited.
    pub session: Session,
    /// Where it was opened from or saved to.
    pub session_path: Option<PathBuf>,
    saved_json: String,
    /// Recently opened or saved sessions, newest first.
    pub recent: Vec<PathBuf>,
    /// The last error shown to the user (file problems, refused commands).
    pub error: Option<String>,
    /// A one-line status.
    pub status: String,
    /// Trip reasons seen this session.
    pub trips: Vec<String>,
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
    pub hardware: super::hardware_window::HardwareWindow,
    /// Who started the run in progress, and under which controller.
    pub run_owner: Option<(RunOwner, Mode)>,
    /// The telemetry strip.
    pub telemetry: TelemetryStrip,
    /// Whether a trajectory is running on the worker.
    pub running: bool,
    /// Where plot exports report back.
    pub export: super::plot::ExportSink,
    /// What the runs go to ("simulated (paper platform)" or a board's name).
    pub stage_label: String,
    worker: Worker,
    queued: Vec<Command>,
    title: String,
    recent_file: Option<PathBuf>,
    restoring: Option<crate::session::SweepRef>,
}

impl WorkbenchApp {
    /// The app on the default session and a simulated stage; `ctx` is woken by the
    /// worker.
    pub fn new(ctx: egui::Context) -> Result<Self, String> {
        let session = Session::paper_platform().map_err(|e| e.to_string())?;
        let worker = spawn_worker(&session, ctx)?;
        let saved_json = session.to_json();
        let gains = [session.control.gains_x, session.control.gains_y];
        Ok(Self {
            session,
            session_path: None,
            saved_json,
            recent: Vec::new(),
            error: None,
            status: "simulated stage ready".into(),
            trips: Vec::new(),
            panel: PanelKind::Hysteresis,
            hysteresis: HysteresisPanel::default(),
            identification: IdentificationPanel::default(),
            geometry: GeometryPanel::default(),
            tuning: TuningPanel::new(gains),
            tracking: TrackingPanel::default(),
            hardware: super::hardware_window::HardwareWindow::default(),
            run_owner: None,
            telemetry: TelemetryStrip::new(10.0),
            running: false,
            export: super::plot::ExportSink::default(),
            stage_label: "simulated (paper platform)".into(),
            worker,
            queued: Vec::new(),
            title: String::new(),
            recent_file: None,
            restoring: None,
        })
    }

    /// Asks the worker to import a sweep file (the one path for the dialog, drag and
    /// drop, a typed path and the session's own sweep).
    pub fn request_sweep(&mut self, path: PathBuf, columns: Option<String>) {
        self.hysteresis.loading = Some(path.clone());
        self.queue(Command::LoadSweep { path, columns });
    }

    /// Starts a run for `owner` (the worker runs one at a time; a new one replaces it).
    pub fn start_run(&mut self, owner: RunOwner, trajectory: Trajectory, stroke_um: f64) {
        let mode = match owner {
            RunOwner::Tracking => self.tracking.mode,
            RunOwner::Ab => self
                .tracking
                .ab_queue
                .front()
                .copied()
                .unwrap_or(self.session.control.mode),
            RunOwner::StepTest => self.session.control.mode,
        };
        self.run_owner = Some((owner, mode));
        self.running = true;
        self.queue(Command::Start {
            trajectory,
            stroke_um,
        });
    }

    /// Whether runs go to the simulated stage.
    pub fn on_simulated_stage(&self) -> bool {
        self.stage_label.starts_with("simulated")
    }

    /// Hands the runs to another stage (a connected board): the worker restarts on it,
    /// its loop at the rate the link keeps.
    pub fn use_stage(&mut self, stage: Box<dyn crate::stage::Stage>, ctx: &egui::Context) {
        let name = stage.name();
        let caps = stage.capabilities();
        match spawn_worker_on(
            stage,
            self.session.control.clone(),
            &self.session,
            ctx.clone(),
        ) {
            Ok(w) => {
                self.worker = w;
                self.queued.clear();
                self.running = false;
                self.run_owner = None;
                self.after_session_change();
                let rate = crate::control::link_rate_config(
                    self.session.control.clone(),
                    &caps,
                    self.session.hardware.slew_v_per_s,
                )
                .control_rate_hz;
                self.stage_label = name;
                self.status = format!(
                    "runs now go to {} — host loop at {rate:.0} Hz",
                    self.stage_label
                );
            }
            Err(e) => self.error = Some(format!("could not start the loop on the board: {e}")),
        }
    }

    /// Back to the simulated stage of the session.
    pub fn use_simulated_stage(&mut self, ctx: &egui::Context) {
        match spawn_worker(&self.session, ctx.clone()) {
            Ok(w) => {
                self.worker = w;
                self.queued.clear();
                self.running = false;
                self.run_owner = None;
                self.after_session_change();
                self.stage_label = "simulated (paper platform)".into();
                self.status = "runs go to the simulated stage".into();
            }
            Err(e) => self.error = Some(format!("could not restart the simulated stage: {e}")),
        }
    }

    /// Carries the session's geometry into the simulated stage and restarts the worker
    /// on the new stage (it is at rest between runs; a run in progress is stopped).
    pub fn apply_geometry_to_stage(&mut self, ctx: &egui::Context) {
        if let Err(e) = self.session.apply_geometry_to_stage() {
            self.error = Some(format!("could not apply the geometry: {e}"));
            return;
        }
        match spawn_worker(&self.session, ctx.clone()) {
            Ok(w) => {
                // Dropping the old worker ramps its stage to 0 V and joins its thread.
                self.worker = w;
                self.stage_label = "simulated (paper platform)".into();
                self.queued.clear();
                self.running = false;
                self.run_owner = None;
                self.after_session_change();
                let s = &self.session.stage;
                self.status = format!(
                    "stage updated from the geometry: strokes {:.2} / {:.2} µm, modes {:.1} / {:.1} / {:.1} Hz{}",
                    s.x.pzt.stroke_um,
                    s.y.pzt.stroke_um,
                    s.rotation_mode.freq_hz,
                    s.x.mode.freq_hz,
                    s.y.mode.freq_hz,
                    if self.session.plant.is_some() {
                        " — the session's plant was measured on the stage before: measure it again (PID tuning, \"Measure plant\")"
                    } else {
                        ""
                    }
                );
            }
            Err(e) => self.error = Some(format!("could not restart the stage: {e}")),
        }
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

    /// Queues a command for the end of the frame.
    pub fn queue(&mut self, command: Command) {
        self.queued.push(command);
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
                self.session_path = None;
                self.after_session_change();
            }
            Err(e) => self.error = Some(e.to_string()),
        }
    }

    /// Opens a session file; on any error the current session stays and the error is
    /// shown.
    pub fn open_session(&mut self, path: &Path) -> bool {
        match Session::load(path) {
            Ok(s) => {
                self.saved_json = s.to_json();
                self.session = s;
                self.session_path = Some(path.to_owned());
                self.remember(path);
                self.error = None;
                self.after_session_change();
                self.status = format!("opened {}", path.display());
                true
            }
            Err(e) => {
                self.error = Some(format!("could not open the session: {e}"));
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
                self.session_path = Some(path.to_owned());
                self.remember(path);
                self.status = format!("saved {}", path.display());
                true
            }
            Err(e) => {
                self.error = Some(format!("could not save the session: {e}"));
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
                self.status = format!(
                    "could not remember recent sessions in {}: {e}",
                    file.display()
                );
            }
        }
    }

    fn after_session_change(&mut self) {
        if let (Some(x), Some(y)) = (self.session.model.x, self.session.model.y) {
            self.queue(Command::LoadModels([x, y]));
        }
        let c = self.session.control.clone();
        self.queue(Command::SetGains([c.gains_x, c.gains_y]));
        self.queue(Command::SetMode(c.mode));
        if let Some(r) = self.session.sweep.clone() {
            // Reload the session's sweep; the hash is compared when it arrives.
            self.restoring = Some(r.clone());
            self.request_sweep(r.path, None);
        }
    }

    /// Drains worker events and routes them; called before drawing.
    pub fn drain_events(&mut self) {
        while let Ok(batch) = self.worker.telemetry().try_recv() {
            self.telemetry.push(&batch);
            self.tuning.push(&batch);
            if batch.run_id != 0
                && matches!(self.run_owner, Some((RunOwner::Tracking | RunOwner::Ab, _)))
                && self.tracking.live.len() < 2_000_000
            {
                self.tracking.live.extend_from_slice(&batch.samples);
            }
        }
        while let Ok(event) = self.worker.events().try_recv() {
            match event {
                Event::Started { run_id } => {
                    self.running = true;
                    self.status = format!("run {run_id} started");
                }
                Event::Completed {
                    run_id,
                    metrics,
                    step,
                    trace,
                } => {
                    self.running = false;
                    // A run that finished without tripping: its gains are stable.
                    self.tuning.last_stable =
                        [self.session.control.gains_x, self.session.control.gains_y];
                    match self.run_owner.take() {
                        Some((RunOwner::StepTest, _)) => {
                            self.tuning.step_metrics = step;
                        }
                        Some((RunOwner::Tracking, mode)) => {
                            self.tracking.last = Some(TrackResult {
                                mode,
                                metrics: metrics.clone(),
                                trace: trace.clone(),
                            });
                        }
                        Some((RunOwner::Ab, mode)) => {
                            let result = TrackResult {
                                mode,
                                metrics: metrics.clone(),
                                trace: trace.clone(),
                            };
                            super::tracking_panel::on_ab_done(self, Some(result));
                        }
                        None => {}
                    }
                    self.status = format!(
                        "run {run_id} done: max error {:.3} / {:.3} µm{}",
                        metrics.max_err_x_um,
                        metrics.max_err_y_um,
                        metrics
                            .radial_max_um
                            .map(|r| format!(", radial {r:.3} µm"))
                            .unwrap_or_default()
                    );
                }
                Event::Stopped { run_id } => {
                    self.running = false;
                    self.end_foreign_run();
                    self.status = format!("run {run_id} stopped");
                }
                Event::Tripped { reason, at_s, .. } => {
                    self.running = false;
                    self.tuning.trip = Some(format!("{reason} (at {at_s:.3} s)"));
                    if let Some((RunOwner::Ab, _)) = self.run_owner.take() {
                        super::tracking_panel::on_ab_done(self, None);
                    }
                    let text = format!("TRIP at {at_s:.3} s: {reason}");
                    self.status = text.clone();
                    self.trips.push(text);
                }
                Event::Failed { message, .. } => {
                    self.running = false;
                    self.end_foreign_run();
                    self.error = Some(message);
                }
                Event::PlantProgress(p) => self.tuning.measuring = Some(p),
                Event::PlantMeasured(plant) => {
                    super::tuning_panel::on_plant_measured(self, *plant);
                }
                Event::PlantFailed(message) => {
                    self.tuning.measuring = None;
                    self.status = format!("plant not measured: {message}");
                }
                Event::Panicked { message } => {
                    self.error = Some(format!("worker panic (stage at 0 V): {message}"))
                }
                Event::SweepRecorded(sweep) => {
                    self.hysteresis.set_recorded(*sweep);
                    self.status = "sweep recorded from the stage".into();
                }
                Event::SweepLoaded {
                    path,
                    sha256,
                    sweep,
                } => {
                    if let Some(r) = self.restoring.take()
                        && r.path == path
                        && r.sha256 != sha256
                    {
                        self.error = Some(format!(
                            "{} changed since the session was saved (SHA-256 differs)",
                            path.display()
                        ));
                    }
                    self.status = format!("loaded {} ({} rows)", path.display(), sweep.len());
                    self.session.sweep = Some(crate::session::SweepRef {
                        path: path.clone(),
                        sha256,
                    });
                    self.hysteresis.set_loaded(path, *sweep);
                }
                Event::SweepLoadFailed {
                    path,
                    message,
                    needs_mapping,
                } => {
                    self.hysteresis.loading = None;
                    self.hysteresis.needs_mapping = needs_mapping;
                    self.hysteresis.path_text = path.display().to_string();
                    self.error = Some(message);
                }
                Event::CompensatedRecorded(sweep) => {
                    self.hysteresis.compensated = Some(*sweep);
                    self.status = "compensated sweep recorded (inverse Bouc–Wen drive)".into();
                }
                Event::RecordFailed(m) => self.error = Some(format!("recording failed: {m}")),
                Event::FitStarted { .. }
                | Event::FitProgress(_)
                | Event::FitCompleted { .. }
                | Event::FitCancelled { .. }
                | Event::FitFailed { .. } => {
                    if let Some(message) = self.identification.on_event(event) {
                        self.status = message;
                    }
                }
                Event::StepIdentified { axis, id } => {
                    super::tuning_panel::on_identified(self, axis, id);
                    self.status =
                        format!("step response of {axis:?}: ringing {:.1} Hz", id.ringing_hz);
                }
                Event::StepIdentifyFailed(m) => {
                    self.tuning.identifying = false;
                    self.error = Some(format!("open-loop step test: {m}"));
                }
                Event::ResetDone => self.status = "trip cleared; stage at rest".into(),
                Event::Exported { path, rows } => {
                    self.status = format!("wrote {rows} rows to {}", path.display())
                }
                Event::ExportFailed { path, message } => {
                    self.error = Some(format!("{}: {message}", path.display()))
                }
                Event::GainsApplied { gains, .. } => self.tuning.worker_gains = gains,
                Event::ModeChanged(_)
                | Event::NotchApplied(_)
                | Event::ModelsLoaded
                | Event::Paused(_)
                | Event::ShutDown => {}
            }
        }
    }

    /// A run ended without finishing (stopped, refused): an A/B sequence ends with it.
    fn end_foreign_run(&mut self) {
        if let Some((RunOwner::Ab, _)) = self.run_owner.take() {
            self.tracking.ab_queue.clear();
            self.queue(Command::SetPacing(Pacing::RealTime));
        }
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
            self.request_sweep(path, None);
            self.panel = PanelKind::Hysteresis;
        }
        egui::Panel::top("top_bar").show(ui, |ui| super::top_bar::ui(self, ui));
        let (meta, sink) = (self.export_metadata(), self.export.clone());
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
            if let Some(err) = self.error.clone() {
                ui.horizontal(|ui| {
                    ui.colored_label(ui.visuals().error_fg_color, format!("Error: {err}"));
                    if ui.button("Dismiss").clicked() {
                        self.error = None;
                    }
                });
                ui.separator();
            }
            match self.panel {
                PanelKind::Hysteresis => super::hysteresis_panel::ui(self, ui),
                PanelKind::Identification => super::identification_panel::ui(self, ui),
                PanelKind::Geometry => super::geometry_panel::ui(self, ui),
                PanelKind::Tuning => super::tuning_panel::ui(self, ui),
                PanelKind::Tracking => super::tracking_panel::ui(self, ui),
            }
        });
        let ctx = ui.ctx().clone();
        super::hardware_window::ui(self, &ctx);
        let title = format!(
            "piezo-workbench — {}{}",
            self.session_path
                .as_ref()
                .map_or_else(|| "default session".to_owned(), |p| p.display().to_string()),
            if self.dirty() { " *" } else { "" }
        );
        if title != self.title {
            ui.ctx()
                .send_viewport_cmd(egui::ViewportCommand::Title(title.clone()));
            self.title = title;
        }
        if let Some(message) = self.export.take() {
            self.status = message;
        }
        for c in self.queued.drain(..) {
            if !self.worker.send(c) {
                self.error = Some("the worker has stopped".into());
            }
        }
        if self.running || self.identification.running() || self.hysteresis.loading.is_some() {
            ui.ctx().request_repaint();
        }
    }

    /// The metadata header of exported plot data: session, models, gains, time.
    pub fn export_metadata(&self) -> Vec<(String, String)> {
        let unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        vec![
            (
                "session".into(),
                format!(
                    "{} ({})",
                    self.session.name,
                    self.session_path
                        .as_ref()
                        .map_or("unsaved".into(), |p| p.display().to_string())
                ),
            ),
            ("model x".into(), format!("{:?}", self.session.model.x)),
            ("model y".into(), format!("{:?}", self.session.model.y)),
            (
                "gains x".into(),
                format!("{:?}", self.session.control.gains_x),
            ),
            (
                "gains y".into(),
                format!("{:?}", self.session.control.gains_y),
            ),
            ("exported at (unix s)".into(), unix_s.to_string()),
        ]
    }
}

fn spawn_worker(session: &Session, ctx: egui::Context) -> Result<Worker, String> {
    let stage = SimStage::new(session.stage.clone()).map_err(|e| format!("{e:?}"))?;
    spawn_worker_on(Box::new(stage), session.control.clone(), session, ctx)
}

/// A worker over any stage, with the loop at the rate the stage's link keeps.
fn spawn_worker_on(
    stage: Box<dyn crate::stage::Stage>,
    control: crate::control::ControlConfig,
    session: &Session,
    ctx: egui::Context,
) -> Result<Worker, String> {
    let models = [
        session
            .model
            .x
            .ok_or("the default session has no X model")?,
        session
            .model
            .y
            .ok_or("the default session has no Y model")?,
    ];
    let control = crate::control::link_rate_config(
        control,
        &stage.capabilities(),
        session.hardware.slew_v_per_s,
    );
    let mut config = WorkerConfig::new(control, models);
    config.pacing = Pacing::RealTime;
    config.plant = session.plant.clone();
    Worker::spawn(
        Box::new(stage),
        config,
        Box::new(move || ctx.request_repaint()),
    )
    .map_err(|e| e.to_string())
}

impl eframe::App for WorkbenchApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        self.show(ui);
    }
}
