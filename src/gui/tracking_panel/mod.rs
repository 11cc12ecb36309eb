//! The tracking panel: sine, triangle, circle, spiral and ramp settings, the controller,
//! the XY plot at equal aspect (desired and actual), error against time, the metrics
//! table, an A/B view that runs every controller on the same trajectory (from rest each
//! time, as fast as the machine allows) and shows them side by side, and learning (ILC on
//! the simulated twin, a worker job): error against trial on a log axis and the learned
//! correction, the table stored in the session; and the airborne image-shift preset
//! (synthetic, every knob adjustable; a worker job on the simulated twin): the residual
//! against the bound over time, their spectra and the share of time above 0.1 px.

use std::collections::VecDeque;
use std::sync::Arc;

use eframe::egui;
use egui_plot::{Legend, Plot};

use super::panel::{Panel, PanelCx};
use super::plot::{SeriesCache, min_max_decimate};
use super::state::{JobOwner, RunOwner};
use crate::control::airborne::{AirborneConfig, AirborneReport};
use crate::control::controller::common_travel_um;
use crate::control::learning::{Iteration, LearnedTable};
use crate::control::metrics::TrackingMetrics;
use crate::control::trajectory::{Kind, standard};
use crate::control::{Mode, Sample, Trajectory};
use crate::worker::{AirborneSetup, Command, Job, JobId, LearnSetup, Pacing};

mod airborne;
mod creep;
mod learning;
mod views;
use airborne::{airborne_knobs, airborne_view, decade_label};
pub use creep::CreepRow;
use creep::creep_row;
use learning::learning_view;
use views::{ab_view, error_plot, error_series, metrics_table, xy_plot, xy_series};

/// One finished run.
#[derive(Debug, Clone)]
pub struct TrackResult {
    /// The controller.
    pub mode: Mode,
    /// Its figures.
    pub metrics: TrackingMetrics,
    /// Its ticks after the ramp-in (thinned).
    pub trace: Arc<Vec<Sample>>,
}

/// The panel's state.
pub struct TrackingPanel {
    /// Which path.
    pub kind: Kind,
    /// Stroke (sine) or diameter (circle, spiral), µm.
    pub amplitude_um: f64,
    /// Frequency, Hz.
    pub freq_hz: f64,
    /// Cycles.
    pub cycles: f64,
    /// The controller for a single run.
    pub mode: Mode,
    /// The last single run.
    pub last: Option<TrackResult>,
    /// Ticks of the run in progress, from telemetry.
    pub live: Vec<Sample>,
    /// A/B results in run order.
    pub ab: Vec<TrackResult>,
    /// A/B runs still to go.
    pub ab_queue: VecDeque<Mode>,
    /// Why the last run did not finish, if it did not.
    pub failure: Option<String>,
    /// The single-run plots' series, for the trace they were built from.
    xy_cache: SeriesCache<TraceKey>,
    error_cache: SeriesCache<TraceKey>,
    ab_caches: [SeriesCache<TraceKey>; AB_MODES.len()],
    /// Learning updates the next "Learn" runs.
    pub learn_iterations: usize,
    /// The learning job running, and its trials so far.
    pub learning: Option<Learning>,
    /// The last learned table.
    pub learned: Option<LearnedTable>,
    /// Whether the last run replayed the session's learned table.
    pub replaying: bool,
    /// The airborne preset's knobs.
    pub air: AirborneConfig,
    /// The airborne run's predictor (learned from the gyro, or the oracle).
    pub air_predictor: crate::control::airborne::PredictorKind,
    /// The airborne job running and its share done.
    pub airborne_job: Option<(JobId, f64)>,
    /// The last airborne run's report.
    pub airborne: Option<AirborneReport>,
    /// The creep identification row.
    pub creep: CreepRow,
}

/// A learning job in flight.
#[derive(Debug, Clone)]
pub struct Learning {
    /// The job.
    pub job: crate::worker::JobId,
    /// Trials planned.
    pub of: usize,
    /// Trials done, in order.
    pub trials: Vec<Iteration>,
}

/// Which trace a plot shows: a finished run's (by its allocation: a trace never changes
/// once finished) or the live one (by its length, which grows every frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TraceKey {
    Finished(usize),
    Live(usize),
}

impl Default for TrackingPanel {
    fn default() -> Self {
        Self {
            kind: Kind::Circle,
            amplitude_um: 40.0,
            freq_hz: 5.0,
            cycles: 3.0,
            mode: Mode::Composite,
            last: None,
            live: Vec::new(),
            ab: Vec::new(),
            learn_iterations: 10,
            learning: None,
            learned: None,
            replaying: false,
            air: AirborneConfig::default(),
            air_predictor: Default::default(),
            airborne_job: None,
            airborne: None,
            creep: CreepRow::default(),
            ab_queue: VecDeque::new(),
            failure: None,
            xy_cache: SeriesCache::default(),
            error_cache: SeriesCache::default(),
            ab_caches: Default::default(),
        }
    }
}

/// The four controllers the A/B view compares, in order.
pub const AB_MODES: [Mode; 6] = Mode::ALL;

impl TrackingPanel {
    /// Whether an A/B sequence is under way.
    pub fn ab_running(&self) -> bool {
        !self.ab_queue.is_empty()
    }
}

/// The trajectory the settings describe, centred in the session models' travel.
pub fn trajectory(p: &TrackingPanel, cx: &PanelCx<'_>) -> Result<Trajectory, String> {
    let models = [cx.session.model.x, cx.session.model.y];
    let travel = common_travel_um(models.iter().flatten(), 150.0).unwrap_or(50.0);
    standard(
        p.kind,
        p.amplitude_um,
        Some(p.freq_hz),
        Some(p.cycles),
        travel,
    )
    .map_err(|e| e.to_string())
}

fn start(p: &mut TrackingPanel, cx: &mut PanelCx<'_>, mode: Mode, owner: RunOwner) {
    match trajectory(p, cx) {
        Ok(t) => {
            p.live.clear();
            p.failure = None;
            cx.send(Command::SetMode(mode));
            let stroke = p.amplitude_um;
            // The session's learned table replays on the run it was learned for.
            let rate = cx.session.control.control_rate_hz;
            let corrections = cx
                .session
                .learned
                .as_ref()
                .filter(|l| l.matches(&t, mode, rate))
                .map(|l| Arc::new(l.corrections()));
            p.replaying = corrections.is_some();
            let spec = crate::jobs::TrackSpec::new(cx.session, t, stroke, mode).map(|mut s| {
                s.corrections = corrections;
                s
            });
            cx.view.start_run(owner, spec);
        }
        Err(e) => p.failure = Some(e),
    }
}

/// Starts a single run with the panel's controller.
pub fn start_single(p: &mut TrackingPanel, cx: &mut PanelCx<'_>) {
    let mode = p.mode;
    cx.session.control.mode = mode;
    start(p, cx, mode, RunOwner::Tracking);
}

/// Starts the A/B sequence: four runs from rest, as fast as possible.
pub fn start_ab(p: &mut TrackingPanel, cx: &mut PanelCx<'_>) {
    p.ab.clear();
    p.ab_queue = AB_MODES.into_iter().collect();
    cx.send(Command::SetPacing(Pacing::AsFastAsPossible));
    next_ab(p, cx);
}

/// Runs the next A/B controller, or ends the sequence.
pub fn next_ab(p: &mut TrackingPanel, cx: &mut PanelCx<'_>) {
    match p.ab_queue.front().copied() {
        Some(mode) => {
            cx.send(Command::Reset);
            start(p, cx, mode, RunOwner::Ab);
        }
        None => {
            cx.send(Command::SetPacing(Pacing::RealTime));
            let mode = cx.session.control.mode;
            cx.send(Command::SetMode(mode));
        }
    }
}

/// Takes a finished A/B run and moves on.
impl TrackingPanel {
    /// Takes a finished A/B run and moves on.
    pub fn on_ab_done(&mut self, cx: &mut PanelCx<'_>, result: Option<TrackResult>) {
        on_ab_done(self, cx, result);
    }
}

fn on_ab_done(p: &mut TrackingPanel, cx: &mut PanelCx<'_>, result: Option<TrackResult>) {
    if let Some(mode) = p.ab_queue.pop_front() {
        match result {
            Some(r) => p.ab.push(r),
            None => p.failure = Some(format!("the {} run did not finish", mode.name())),
        }
    }
    next_ab(p, cx);
}

impl TrackingPanel {
    /// A learning trial finished.
    pub fn on_trial(&mut self, trial: usize, of: usize, iteration: Iteration) {
        if let Some(l) = &mut self.learning {
            l.of = of;
            if l.trials.len() == trial {
                l.trials.push(iteration);
            }
        }
    }
}

/// Starts learning the panel's trajectory under its controller on the simulated twin.
pub fn start_learning(p: &mut TrackingPanel, cx: &mut PanelCx<'_>) {
    let setup = (|| -> Result<LearnSetup, String> {
        let trajectory = trajectory(p, cx)?;
        let track = crate::jobs::TrackSpec::new(cx.session, trajectory, p.amplitude_um, p.mode)
            .map_err(|e| e.to_string())?;
        let spec = crate::jobs::learn::LearnSpec::new(track, p.learn_iterations)
            .map_err(|e| e.to_string())?;
        Ok(LearnSetup {
            stage: cx.session.stage.clone(),
            spec,
        })
    })();
    match setup {
        Ok(setup) => {
            p.failure = None;
            let of = setup.spec.iterations + 1;
            let job = cx.begin(JobOwner::Learn, Job::Learn(Box::new(setup)));
            p.learning = Some(Learning {
                job,
                of,
                trials: Vec::new(),
            });
        }
        Err(e) => p.failure = Some(e),
    }
}

/// Starts the airborne preset under the panel's controller on the simulated twin.
pub fn start_airborne(p: &mut TrackingPanel, cx: &mut PanelCx<'_>) {
    let spec = match crate::jobs::airborne::AirborneSpec::new(cx.session, p.mode, p.air) {
        Ok(mut spec) => {
            spec.predictor = p.air_predictor;
            spec
        }
        Err(e) => {
            p.failure = Some(e.to_string());
            return;
        }
    };
    let setup = AirborneSetup {
        stage: cx.session.stage.clone(),
        spec,
    };
    p.failure = None;
    let job = cx.begin(JobOwner::Airborne, Job::Airborne(Box::new(setup)));
    p.airborne_job = Some((job, 0.0));
}

impl Panel for TrackingPanel {
    fn ui(&mut self, ui: &mut egui::Ui, cx: &mut PanelCx<'_>) {
        draw(self, cx, ui);
    }
}

/// Draws the panel.
fn draw(p: &mut TrackingPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    ui.heading("Tracking");
    ui.horizontal_wrapped(|ui| {
        let p = &mut *p;
        for k in [
            Kind::Sine,
            Kind::Triangle,
            Kind::Circle,
            Kind::Spiral,
            Kind::Ramp,
            Kind::Airborne,
        ] {
            ui.selectable_value(&mut p.kind, k, k.name());
        }
        if p.kind == Kind::Airborne {
            egui::ComboBox::from_label("Controller")
                .selected_text(p.mode.name())
                .show_ui(ui, |ui| {
                    for m in AB_MODES {
                        ui.selectable_value(&mut p.mode, m, m.name());
                    }
                });
            return;
        }
        let amplitude_name = if matches!(p.kind, Kind::Sine | Kind::Triangle | Kind::Ramp) {
            "Stroke"
        } else {
            "Diameter"
        };
        let label = ui.label(amplitude_name);
        ui.add(
            egui::DragValue::new(&mut p.amplitude_um)
                .range(1.0..=50.0)
                .suffix(" µm"),
        )
        .labelled_by(label.id);
        let label = ui.label("Frequency");
        ui.add(
            egui::DragValue::new(&mut p.freq_hz)
                .range(0.05..=100.0)
                .speed(0.05)
                .suffix(" Hz"),
        )
        .labelled_by(label.id);
        let label = ui.label("Cycles");
        ui.add(
            egui::DragValue::new(&mut p.cycles)
                .range(0.5..=50.0)
                .speed(0.1),
        )
        .labelled_by(label.id);
        egui::ComboBox::from_label("Controller")
            .selected_text(p.mode.name())
            .show_ui(ui, |ui| {
                for m in AB_MODES {
                    ui.selectable_value(&mut p.mode, m, m.name());
                }
            });
    });
    if p.kind == Kind::Airborne {
        airborne_knobs(&mut p.air, &mut p.air_predictor, ui);
        ui.horizontal(|ui| {
            let running = p.airborne_job;
            let busy = cx.view.running() || p.ab_running() || running.is_some();
            if ui
                .add_enabled(!busy, egui::Button::new("Run"))
                .on_hover_text(
                    "the preset on the simulated twin, from rest, as fast as the machine allows",
                )
                .clicked()
            {
                start_airborne(p, cx);
            }
            if let Some((job, share)) = running {
                ui.add(
                    egui::ProgressBar::new(share as f32)
                        .desired_width(160.0)
                        .show_percentage(),
                );
                if ui.button("Cancel").clicked() {
                    cx.send(Command::Cancel(job));
                }
            }
            if let Some(f) = &p.failure {
                ui.colored_label(ui.visuals().error_fg_color, f);
            }
        });
        ui.separator();
        airborne_view(p, ui);
        return;
    }
    ui.horizontal(|ui| {
        let busy = cx.view.running() || p.ab_running();
        if ui.add_enabled(!busy, egui::Button::new("Run")).clicked() {
            start_single(p, cx);
        }
        if ui
            .add_enabled(!busy, egui::Button::new("Run A/B"))
            .clicked()
        {
            start_ab(p, cx);
        }
        if ui.add_enabled(busy, egui::Button::new("Stop")).clicked() {
            p.ab_queue.clear();
            cx.send(Command::Stop);
            cx.send(Command::SetPacing(Pacing::RealTime));
        }
        ui.separator();
        let label = ui.label("Learning iterations");
        ui.add(egui::DragValue::new(&mut p.learn_iterations).range(1..=50))
            .labelled_by(label.id);
        let learning = p.learning.as_ref().map(|l| l.job);
        if ui
            .add_enabled(!busy && learning.is_none(), egui::Button::new("Learn"))
            .on_hover_text(
                "ILC on the simulated twin: each trial from rest, the correction stored in the session",
            )
            .clicked()
        {
            start_learning(p, cx);
        }
        if let Some(job) = learning
            && ui.button("Cancel learning").clicked()
        {
            cx.send(Command::Cancel(job));
        }
        if let Some(f) = &p.failure {
            ui.colored_label(ui.visuals().error_fg_color, f);
        }
    });
    let busy = cx.view.running() || p.ab_running() || p.learning.is_some();
    creep_row(p, cx, busy, ui);
    ui.separator();
    if p.learning.is_some() || p.learned.is_some() {
        learning_view(p, ui);
        ui.separator();
    }
    if !p.ab.is_empty() || p.ab_running() {
        ab_view(p, ui);
        return;
    }
    let (trace, key): (&[Sample], TraceKey) = match (&p.last, cx.view.running()) {
        (Some(r), false) => (&r.trace, TraceKey::Finished(Arc::as_ptr(&r.trace) as usize)),
        _ => (&p.live, TraceKey::Live(p.live.len())),
    };
    p.xy_cache.update(key, || xy_series(trace));
    p.error_cache.update(key, || error_series(trace));
    let (xy, errors, last) = (&p.xy_cache, &p.error_cache, &p.last);
    ui.columns(2, |cols| {
        xy_plot(&mut cols[0], "tracking_xy", xy, 520.0);
        let ui = &mut cols[1];
        error_plot(ui, errors);
        ui.separator();
        match last {
            Some(r) => metrics_table(ui, std::slice::from_ref(r)),
            None => {
                ui.label("no finished run yet");
            }
        }
    });
}
