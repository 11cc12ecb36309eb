//! The PID tuning panel: gains and derivative filter as labelled drag values that reach
//! the running loop at once; the feedback structure (PID, notches, IRC or PPF damping)
//! with the auto-tuner, T and S measured over predicted, and the controller export
//! (`structure.rs`); a closed-loop step test with its figures; the
//! step-response tuning rule (an open-loop step on the worker, then the resonance-limited
//! rule of `control::tuning`); the loop's Bode plot with margins and bandwidth from the
//! linear plant model; live plots of reference, position, error and voltage; and the last
//! stable gains, one click away after a trip.

use std::collections::VecDeque;

use eframe::egui;
use egui_plot::{Legend, Line, Plot, PlotPoints};

use super::panel::{Panel, PanelCx};
use super::plot::min_max_decimate;
use super::state::JobOwner;
use crate::control::metrics::StepMetrics;
use crate::control::tuning::{LoopAnalysis, StepIdentification, analyse, gains_from_step};
use crate::control::{AxisDesign, ControlConfig, PidGains, Sample};
use crate::experiments::sweep::SweepProgress;
use crate::plant::AxisPlant;
use crate::stage::Axis;
use crate::worker::{Command, Job, TelemetryBatch};
mod plots;
use plots::*;
mod plant;
use plant::*;
mod step;
pub use step::{PredictedStep, StepKind, start_step_test};
mod structure;
pub use structure::{StructureState, on_tuned};

/// Seconds of live telemetry the panel keeps.
const LIVE_S: f64 = 2.0;

/// The panel's state.
pub struct TuningPanel {
    /// Which axis the gain fields edit.
    pub axis: Axis,
    /// Edit X and Y together.
    pub both_axes: bool,
    /// Step test: from, to (µm).
    pub step_um: [f64; 2],
    /// The last step test's figures (X, Y).
    pub step_metrics: Option<[StepMetrics; 2]>,
    /// Which step the test runs: shaped as the tuner judges (the default) or hard.
    pub step_kind: StepKind,
    /// What the tuner's model predicts for the last shaped step (X, Y), if the session
    /// has a measured plant.
    pub step_predicted: Option<[PredictedStep; 2]>,
    /// Gain margin the tuning rule aims for.
    pub gain_margin: f64,
    /// What the last open-loop step test found, and the rule's gains.
    pub identified: Option<(Axis, StepIdentification, PidGains)>,
    /// An open-loop step test is running on the worker.
    pub identifying: bool,
    /// What the resonance-limited rule gives on the measured plant (axis, gains).
    pub from_plant: Option<(Axis, PidGains)>,
    /// Gains that last ran without tripping.
    pub last_stable: [PidGains; 2],
    /// The last trip's reason, until cleared.
    pub trip: Option<String>,
    /// The gains the worker last reported in effect (X, Y).
    pub worker_gains: [PidGains; 2],
    /// A plant measurement on the worker: where it is (share done, axis, frequency).
    pub measuring: Option<SweepProgress>,
    /// The open-loop step test's progress: stage seconds played and in all.
    pub step_progress: Option<(f64, f64)>,
    /// The feedback structure section.
    pub structure: StructureState,
    /// The last closed-loop step test's trace (the step plot shows it, not the live
    /// telemetry).
    pub step_trace: Option<std::sync::Arc<Vec<Sample>>>,
    pub(super) live: VecDeque<Sample>,
    pub(super) live_capacity: usize,
    bode: Option<(AxisDesign, f64, AxisPlant, LoopAnalysis)>,
}

impl TuningPanel {
    /// A panel whose "last stable" gains start as `gains`.
    pub fn new(gains: [PidGains; 2]) -> Self {
        Self {
            axis: Axis::X,
            both_axes: true,
            step_um: [20.0, 25.0],
            step_metrics: None,
            step_kind: StepKind::Shaped,
            step_predicted: None,
            gain_margin: 2.5,
            identified: None,
            identifying: false,
            from_plant: None,
            last_stable: gains,
            trip: None,
            worker_gains: gains,
            measuring: None,
            step_progress: None,
            structure: StructureState::default(),
            step_trace: None,
            live: VecDeque::new(),
            live_capacity: (LIVE_S * 10_000.0) as usize,
            bode: None,
        }
    }

    /// Takes a telemetry batch into the live plots.
    pub fn push(&mut self, batch: &TelemetryBatch) {
        self.worker_gains = batch.gains;
        for s in &batch.samples {
            if self.live.len() == self.live_capacity {
                self.live.pop_front();
            }
            self.live.push_back(*s);
        }
    }

    /// The loop analysis for the edited axis, recomputed only when its design changes.
    pub fn analysis(
        &mut self,
        control: &ControlConfig,
        plant: &AxisPlant,
        axis: Axis,
    ) -> LoopAnalysis {
        let design = control.design(axis);
        let rate = control.control_rate_hz;
        if let Some((d, r, p, a)) = &self.bode
            && *d == design
            && *r == rate
            && p == plant
        {
            return a.clone();
        }
        let a = analyse(plant, &design, rate, 300);
        self.bode = Some((design, rate, plant.clone(), a.clone()));
        a
    }
}

fn gains_of(cx: &PanelCx<'_>, axis: Axis) -> PidGains {
    match axis {
        Axis::X => cx.session.control.gains_x,
        Axis::Y => cx.session.control.gains_y,
    }
}

/// Sets gains in the session and on the running loop.
pub fn apply_gains(cx: &mut PanelCx<'_>, gains: [PidGains; 2]) {
    cx.session.control.gains_x = gains[0];
    cx.session.control.gains_y = gains[1];
    cx.send(Command::SetGains(gains));
}

/// Goes back to the last gains that ran without a trip and clears the trip.
pub fn restore_last_stable(p: &mut TuningPanel, cx: &mut PanelCx<'_>) {
    let g = p.last_stable;
    apply_gains(cx, g);
    cx.send(Command::Reset);
    p.trip = None;
    cx.view.status = "back to the last stable gains; stage at rest".into();
}

impl Panel for TuningPanel {
    fn ui(&mut self, ui: &mut egui::Ui, cx: &mut PanelCx<'_>) {
        draw(self, cx, ui);
    }
}

/// Draws the panel.
fn draw(p: &mut TuningPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    ui.horizontal(|ui| {
        ui.heading("PID tuning");
        let mut mode = cx.session.control.mode;
        egui::ComboBox::from_label("Controller")
            .selected_text(mode.name())
            .show_ui(ui, |ui| {
                for m in crate::control::Mode::ALL {
                    ui.selectable_value(&mut mode, m, m.name());
                }
            });
        if mode != cx.session.control.mode {
            cx.session.control.mode = mode;
            cx.send(Command::SetMode(mode));
        }
        ui.label("(the hard step test runs under this controller; the shaped one under its feedback, as the tuner judges it)");
    });
    if let Some(reason) = p.trip.clone() {
        ui.horizontal(|ui| {
            ui.colored_label(ui.visuals().error_fg_color, format!("Tripped: {reason}"));
            if ui.button("Back to last stable gains").clicked() {
                restore_last_stable(p, cx);
            }
        });
    }
    ui.separator();
    ui.columns(2, |cols| {
        controls(p, cx, &mut cols[0]);
        plots(p, cx, &mut cols[1]);
    });
}

fn controls(p: &mut TuningPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    ui.horizontal(|ui| {
        ui.label("Edit");
        ui.selectable_value(&mut p.axis, Axis::X, "X");
        ui.selectable_value(&mut p.axis, Axis::Y, "Y");
        ui.checkbox(&mut p.both_axes, "same gains on both axes");
    });
    let axis = p.axis;
    let mut g = gains_of(cx, axis);
    let mut changed = false;
    egui::Grid::new("pid_gains").num_columns(2).show(ui, |ui| {
        let field =
            |ui: &mut egui::Ui, name: &str, value: &mut f64, speed: f64, max: f64, unit: &str| {
                let label = ui.label(name);
                let r = ui
                    .add(
                        egui::DragValue::new(value)
                            .speed(speed)
                            .range(0.0..=max)
                            .max_decimals(6)
                            .suffix(format!(" {unit}")),
                    )
                    .labelled_by(label.id);
                ui.end_row();
                r.changed()
            };
        changed |= field(ui, "Kp", &mut g.kp_v_per_um, 0.001, 100.0, "V/µm");
        changed |= field(ui, "Ki", &mut g.ki_v_per_um_s, 1.0, 1e6, "V/(µm·s)");
        changed |= field(ui, "Kd", &mut g.kd_v_s_per_um, 1e-6, 1.0, "V·s/µm");
        changed |= field(ui, "Derivative filter Tf", &mut g.tf_s, 1e-5, 0.1, "s");
    });
    if changed {
        let mut both = [cx.session.control.gains_x, cx.session.control.gains_y];
        match (p.both_axes, axis) {
            (true, _) => both = [g, g],
            (false, Axis::X) => both[0] = g,
            (false, Axis::Y) => both[1] = g,
        }
        apply_gains(cx, both);
    }
    ui.separator();
    structure::section(p, cx, ui);
    ui.separator();
    ui.horizontal(|ui| {
        ui.label("Last stable:");
        let s = p.last_stable[match axis {
            Axis::X => 0,
            Axis::Y => 1,
        }];
        ui.label(format!(
            "Kp {:.4}, Ki {:.1}, Kd {:.2e}",
            s.kp_v_per_um, s.ki_v_per_um_s, s.kd_v_s_per_um
        ));
    });
    if ui.button("Restore last stable gains").clicked() {
        restore_last_stable(p, cx);
    }
    ui.label(format!(
        "Gains in effect on the worker: Kp {:.4}, Ki {:.1}",
        p.worker_gains[0].kp_v_per_um, p.worker_gains[0].ki_v_per_um_s
    ));
    ui.separator();
    step::step_section(p, cx, ui);
    ui.separator();
    ui.strong("Tuning rule (resonance-limited PI at a gain margin)");
    ui.horizontal(|ui| {
        let label = ui.label("Gain margin");
        ui.add(
            egui::DragValue::new(&mut p.gain_margin)
                .range(1.2..=10.0)
                .speed(0.05),
        )
        .labelled_by(label.id);
        // From the measured plant: |G| at each of its modes, as the model reads it.
        let margin = p.gain_margin;
        let plant_rule =
            cx.session.plant.as_ref().and_then(|plant| {
                crate::control::tuning::gains_from_plant(plant.axis(axis), margin)
            });
        if ui
            .add_enabled(
                plant_rule.is_some(),
                egui::Button::new("Tune from measured plant"),
            )
            .on_disabled_hover_text("measure the plant first")
            .clicked()
            && let Some(g) = plant_rule
        {
            p.from_plant = Some((axis, g));
        }
        if p.identifying {
            let (done_s, total_s) = p.step_progress.unwrap_or((0.0, 1.0));
            ui.add(
                egui::ProgressBar::new((done_s / total_s.max(1e-9)) as f32)
                    .desired_width(120.0)
                    .text("Identifying..."),
            );
            if ui.button("Stop step test").clicked() {
                cx.send(Command::Stop);
            }
        } else if ui
            .add_enabled(
                !cx.view.stage_busy(),
                egui::Button::new("Tune from step response"),
            )
            .clicked()
        {
            p.identifying = true;
            cx.begin(
                JobOwner::StepTest(axis),
                Job::StepTest {
                    axis,
                    bias_v: 60.0,
                    step_v: 3.0,
                },
            );
        }
    });
    if let Some((a, gains)) = p.from_plant {
        let analysis = cx.session.plant.as_ref().map(|p| {
            crate::control::tuning::analyse(
                p.axis(a),
                &AxisDesign::pid(gains),
                cx.session.control.control_rate_hz,
                300,
            )
        });
        ui.label(format!(
            "{a:?}, from the measured plant: Kp {:.4}, Ki {:.1} -> predicted GM {:.1} dB, bandwidth {:.1} Hz",
            gains.kp_v_per_um,
            gains.ki_v_per_um_s,
            analysis.as_ref().map_or(f64::NAN, |x| x.figures.gain_margin_db),
            analysis.as_ref().map_or(f64::NAN, |x| x.figures.bandwidth_hz)
        ));
        if ui.button("Use the plant rule's gains").clicked() {
            apply_rule_gains(p, cx, a, gains);
        }
    }
    if let Some((a, id, gains)) = p.identified {
        ui.label(format!(
            "{a:?}: gain {:.3} µm/V, ringing {:.1} Hz, ζ {:.4} -> Kp {:.4}, Ki {:.1}",
            id.gain_um_per_v,
            id.ringing_hz,
            id.damping_ratio,
            gains.kp_v_per_um,
            gains.ki_v_per_um_s
        ));
        if ui.button("Use these gains").clicked() {
            apply_rule_gains(p, cx, a, gains);
        }
    }
}

/// Puts a tuning rule's gains for `axis` on the loop (on both axes if they share gains).
fn apply_rule_gains(p: &mut TuningPanel, cx: &mut PanelCx<'_>, axis: Axis, gains: PidGains) {
    let both = if p.both_axes {
        [gains, gains]
    } else {
        let mut b = [cx.session.control.gains_x, cx.session.control.gains_y];
        b[if axis == Axis::X { 0 } else { 1 }] = gains;
        b
    };
    apply_gains(cx, both);
}

impl TuningPanel {
    /// Recomputes the rule's gains when a step identification arrives.
    pub fn on_identified(&mut self, axis: Axis, id: StepIdentification) {
        self.identifying = false;
        let gains = gains_from_step(&id, self.gain_margin);
        self.identified = Some((axis, id, gains));
    }

    /// A plant measurement arrived: it becomes the session's plant.
    pub fn on_plant_measured(&mut self, cx: &mut PanelCx<'_>, plant: crate::plant::PlantModel) {
        on_plant_measured(self, cx, plant);
    }
}

/// A plant measurement arrived: it becomes the session's plant.
fn on_plant_measured(p: &mut TuningPanel, cx: &mut PanelCx<'_>, plant: crate::plant::PlantModel) {
    p.measuring = None;
    cx.view.status = format!(
        "plant measured on {}: modes {} Hz",
        plant.provenance.stage,
        plant
            .x
            .modes
            .iter()
            .chain(&plant.y.modes)
            .map(|m| format!("{:.1}", m.freq_hz))
            .collect::<Vec<_>>()
            .join(", ")
    );
    cx.session.plant = Some(plant);
    p.bode = None;
}
