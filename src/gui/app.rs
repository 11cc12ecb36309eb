//! The shell: session handling, the worker, event routing, and the frame layout (top
//! bar, panel selector, the active panel, the telemetry strip).

use std::path::{Path, PathBuf};

use eframe::egui;

use super::geometry_panel::GeometryPanel;
use super::hysteresis_panel::HysteresisPanel;
use super::identification_panel::IdentificationPanel;
use super::state::{JobOwner, Jobs, RunOwner};
use super::telemetry_strip::TelemetryStrip;
use super::tracking_panel::TrackingPanel;
use super::tuning_panel::TuningPanel;
use crate::control::Trajectory;
use crate::session::Session;
use crate::stage::{SimStage, Stage};
use crate::worker::{Command, Job, JobId, LoopSetup, Pacing, StageChoice, Worker, WorkerConfig};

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
    /// The jobs in flight and what each is for.
    pub jobs: Jobs,
    /// The telemetry strip.
    pub telemetry: TelemetryStrip,
    /// Whether a trajectory is running on the worker.
    pub running: bool,
    /// Where plot exports report back.
    pub export: super::plot::ExportSink,
    /// What the runs go to ("simulated (paper platform)" or a board's name).
    pub stage_label: String,
    /// Whether the runs go to the simulated stage.
    pub on_simulated: bool,
    /// The status line to show once a stage change arrives.
    stage_note: Option<String>,
    pub(super) worker: Worker,
    queued: Vec<Command>,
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
            jobs: Jobs::default(),
            telemetry: TelemetryStrip::new(10.0),
            running: false,
            export: super::plot::ExportSink::default(),
            stage_label: label,
            on_simulated: simulated,
            stage_note: None,
            worker,
            queued: Vec::new(),
            title: String::new(),
            recent_file: None,
        })
    }

    /// Starts `job` for `owner`: the id is recorded so that the outcome comes back to
    /// the owner and stale events are dropped.
    pub fn begin(&mut self, owner: JobOwner, job: Job) -> JobId {
        let id = self.worker.new_job_id();
        self.jobs.insert(id, owner);
        self.queue(Command::Begin { id, job });
        id
    }

    /// Queues a command for the end of the frame.
    pub fn send(&mut self, command: Command) {
        self.queue(command);
    }

    /// Whether a job that drives the stage is in flight (a run, record, step test or
    /// plant sweep): the stage has one owner at a time.
    pub fn stage_busy(&self) -> bool {
        self.running
            || self.jobs.any(|o| {
                matches!(
                    o,
                    JobOwner::Run(..)
                        | JobOwner::Record
                        | JobOwner::Compensated
                        | JobOwner::StepTest(_)
                        | JobOwner::Plant
                        | JobOwner::UseStage
                )
            })
    }

    /// Asks the worker to import a sweep file (the one path for the dialog, drag and
    /// drop, a typed path and the session's own sweep).
    pub fn request_sweep(&mut self, path: PathBuf, columns: Option<String>) {
        self.import(path, columns, None);
    }

    fn import(
        &mut self,
        path: PathBuf,
        columns: Option<String>,
        restoring: Option<crate::session::SweepRef>,
    ) {
        self.hysteresis.loading = Some(path.clone());
        self.begin(
            JobOwner::Import { restoring },
            Job::ImportSweep { path, columns },
        );
    }

    /// Loads the example sweep (what the first screen shows).
    pub fn load_example(&mut self) {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("assets")
            .join("sweep-x-nested.csv");
        self.request_sweep(path, None);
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
            RunOwner::StepTest | RunOwner::TopBar => self.session.control.mode,
        };
        // The worker stops the run it replaces; its events no longer matter here.
        if let Some((old, ..)) = self.jobs.run() {
            self.jobs.remove(old);
        }
        self.running = true;
        self.begin(
            JobOwner::Run(owner, mode),
            Job::Track {
                trajectory,
                stroke_um,
            },
        );
    }

    /// Whether runs go to the simulated stage.
    pub fn on_simulated_stage(&self) -> bool {
        self.on_simulated
    }

    /// The loop the session describes, for a change of stage.
    fn loop_setup(&self) -> Result<LoopSetup, String> {
        let models = [
            self.session.model.x.ok_or("the session has no X model")?,
            self.session.model.y.ok_or("the session has no Y model")?,
        ];
        Ok(LoopSetup {
            control: self.session.control.clone(),
            models,
            plant: self.session.plant.clone(),
            link_slew_v_per_s: self.session.hardware.slew_v_per_s,
        })
    }

    fn use_stage(&mut self, stage: StageChoice) {
        match self.loop_setup() {
            Ok(setup) => {
                self.begin(
                    JobOwner::UseStage,
                    Job::UseStage {
                        stage,
                        setup: Box::new(setup),
                    },
                );
            }
            Err(e) => self.error = Some(format!("could not change the stage: {e}")),
        }
    }

    /// Hands the runs to the board the last link check connected to: the worker moves the
    /// loop onto it, at the rate the link keeps.
    pub fn use_checked_board(&mut self) {
        self.use_stage(StageChoice::CheckedBoard);
    }

    /// Back to the simulated stage of the session.
    pub fn use_simulated_stage(&mut self) {
        self.stage_note = Some("runs go to the simulated stage".into());
        self.use_stage(StageChoice::Simulated(Box::new(self.session.stage.clone())));
    }

    /// The worker moved the loop to another stage.
    pub(super) fn stage_in_use(&mut self, name: String, simulated: bool, rate_hz: f64) {
        self.on_simulated = simulated;
        self.running = false;
        if simulated {
            self.stage_label = "simulated (paper platform)".into();
            self.status = self
                .stage_note
                .take()
                .unwrap_or_else(|| "runs go to the simulated stage".into());
        } else {
            self.stage_label = name;
            self.status = format!(
                "runs now go to {} — host loop at {rate_hz:.0} Hz",
                self.stage_label
            );
        }
    }

    /// Carries the session's geometry into the simulated stage and moves the loop onto
    /// the new stage (a run in progress is stopped).
    pub fn apply_geometry_to_stage(&mut self) {
        if let Err(e) = self.session.apply_geometry_to_stage() {
            self.error = Some(format!("could not apply the geometry: {e}"));
            return;
        }
        let s = &self.session.stage;
        let note = format!(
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
        self.status = note.clone();
        self.use_simulated_stage();
        self.stage_note = Some(note);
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
            self.import(r.path.clone(), None, Some(r));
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
        if self.running || self.jobs.any(|_| true) {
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
