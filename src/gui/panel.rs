//! The one seam between the shell and its panels: [`Panel`], drawn with a small
//! [`PanelCx`] that lends the session, the shared view state and the command queue. A
//! panel owns only its own state; what two panels share (the sweep on screen, the jobs
//! in flight, the status line) lives in [`ViewState`], and everything a panel wants done
//! goes to the worker through the context.

use std::path::PathBuf;

use eframe::egui;

use super::state::JobOwner;
use super::view::ViewState;
use crate::session::Session;
use crate::worker::{Command, Job, JobId, LoopSetup, StageChoice};

/// A part of the window the shell draws.
pub trait Panel {
    /// Draws the panel into `ui`.
    fn ui(&mut self, ui: &mut egui::Ui, cx: &mut PanelCx<'_>);
}

/// What a panel may touch besides its own state.
pub struct PanelCx<'a> {
    /// The session being edited.
    pub session: &'a mut Session,
    /// The state panels share, and the command queue.
    pub view: &'a mut ViewState,
}

impl PanelCx<'_> {
    /// Starts `job` for `owner`: the id is recorded so that the outcome comes back to
    /// the owner and stale events are dropped.
    pub fn begin(&mut self, owner: JobOwner, job: Job) -> JobId {
        self.view.begin(owner, job)
    }

    /// Queues a command for the end of the frame.
    pub fn send(&mut self, command: Command) {
        self.view.send(command);
    }

    /// Asks the worker to import a sweep file (the one path for the dialog, drag and
    /// drop, a typed path and the session's own sweep).
    pub fn request_sweep(&mut self, path: PathBuf, columns: Option<String>) {
        self.view.import(path, columns, None);
    }

    /// The metadata header of exported plot data: session, models, gains, time.
    pub fn export_metadata(&self) -> Vec<(String, String)> {
        export_metadata(self.session, self.view)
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
            Err(e) => self.view.error = Some(format!("could not change the stage: {e}")),
        }
    }

    /// Hands the runs to the board the last link check connected to: the worker moves the
    /// loop onto it, at the rate the link keeps.
    pub fn use_checked_board(&mut self) {
        self.use_stage(StageChoice::CheckedBoard);
    }

    /// Back to the simulated stage of the session.
    pub fn use_simulated_stage(&mut self) {
        self.use_simulated_stage_noting("runs go to the simulated stage".into());
    }

    fn use_simulated_stage_noting(&mut self, note: String) {
        self.view.stage_note = Some(note);
        self.use_stage(StageChoice::Simulated(Box::new(self.session.stage.clone())));
    }

    /// Carries the session's geometry into the simulated stage and moves the loop onto
    /// the new stage (a run in progress is stopped).
    pub fn apply_geometry_to_stage(&mut self) {
        if let Err(e) = self.session.apply_geometry_to_stage() {
            self.view.error = Some(format!("could not apply the geometry: {e}"));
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
        self.view.status = note.clone();
        self.use_simulated_stage_noting(note);
    }

    /// Re-sends what the worker must know of a session that was replaced (models, gains,
    /// controller) and reloads the session's own sweep.
    pub fn after_session_change(&mut self) {
        if let (Some(x), Some(y)) = (self.session.model.x, self.session.model.y) {
            self.send(Command::LoadModels([x, y]));
        }
        self.send(Command::LoadClassModels(Box::new(
            self.session.model.class_models(),
        )));
        let c = self.session.control.clone();
        self.send(Command::SetGains([c.gains_x, c.gains_y]));
        self.send(Command::SetMode(c.mode));
        if let Some(r) = self.session.sweep.clone() {
            // Reload the session's sweep; the hash is compared when it arrives.
            self.view.import(r.path.clone(), None, Some(r));
        }
    }
}

/// The metadata header of exported plot data: session, models, gains, time.
pub fn export_metadata(session: &Session, view: &ViewState) -> Vec<(String, String)> {
    let unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    vec![
        (
            "session".into(),
            format!(
                "{} ({})",
                session.name,
                view.session_path
                    .as_ref()
                    .map_or("unsaved".into(), |p| p.display().to_string())
            ),
        ),
        ("model x".into(), format!("{:?}", session.model.x)),
        ("model y".into(), format!("{:?}", session.model.y)),
        ("gains x".into(), format!("{:?}", session.control.gains_x)),
        ("gains y".into(), format!("{:?}", session.control.gains_y)),
        ("exported at (unix s)".into(), unix_s.to_string()),
    ]
}
