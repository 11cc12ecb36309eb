//! The closed-loop step test: shaped as the auto-tuner judges a design (the default: a
//! raised-cosine rise of the tuner's length under the structure's feedback alone, with
//! the tuner's predicted step on the measured plant drawn and tabled beside the measured
//! one), or hard (a jump under the session's controller, which through a feedforward
//! rings the resonance: not what the tuner promises anything about).

use eframe::egui;

use crate::control::autotune::StepPrediction;

use super::TuningPanel;
use crate::control::{Mode, Shape, Trajectory};
use crate::gui::panel::PanelCx;
use crate::gui::state::RunOwner;

/// Which step the test runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepKind {
    /// The tuner's shaped step under the feedback alone.
    Shaped,
    /// A jump under the session's controller.
    Hard,
}

impl StepKind {
    fn label(self) -> &'static str {
        match self {
            StepKind::Shaped => "shaped (as the tuner judges)",
            StepKind::Hard => "hard",
        }
    }
}

pub use crate::jobs::step::PredictedStep;

/// When the step starts after the path's start, s; how long it is held after, s.
const AT_S: f64 = 0.1;
const HOLD_S: f64 = 0.2;

/// Starts the step test the panel's choice describes.
pub fn start_step_test(p: &mut TuningPanel, cx: &mut PanelCx<'_>) {
    let [from_um, to_um] = p.step_um;
    let stroke = (to_um - from_um).abs().max(1.0);
    let (trajectory, mode) = match p.step_kind {
        StepKind::Hard => (
            Trajectory::new(
                Shape::Step {
                    from_um,
                    to_um,
                    at_s: AT_S,
                },
                HOLD_S,
            ),
            cx.session.control.mode,
        ),
        StepKind::Shaped => (
            crate::jobs::step::ShapedStep {
                from_um,
                to_um,
                at_s: AT_S,
                hold_s: HOLD_S,
            }
            .trajectory(),
            Mode::Feedback,
        ),
    };
    p.step_predicted = match p.step_kind {
        StepKind::Shaped => predicted(cx, from_um, to_um),
        StepKind::Hard => None,
    };
    let spec = crate::jobs::TrackSpec::new(cx.session, trajectory, stroke, mode);
    cx.view.start_run(RunOwner::StepTest, spec);
}

/// The tuner's prediction on the session's measured plant for both axes, if measured.
fn predicted(cx: &PanelCx<'_>, from_um: f64, to_um: f64) -> Option<[PredictedStep; 2]> {
    let step = crate::jobs::step::ShapedStep {
        from_um,
        to_um,
        at_s: AT_S,
        hold_s: HOLD_S,
    };
    step.predicted(cx.session.plant.as_ref()?, &cx.session.control)
}

/// The step test's controls and figures.
pub fn step_section(p: &mut TuningPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    ui.strong("Step test (closed loop)");
    ui.horizontal(|ui| {
        let label = ui.label("Step from");
        ui.add(
            egui::DragValue::new(&mut p.step_um[0])
                .range(0.0..=50.0)
                .suffix(" µm"),
        )
        .labelled_by(label.id);
        let label = ui.label("Step to");
        ui.add(
            egui::DragValue::new(&mut p.step_um[1])
                .range(0.0..=50.0)
                .suffix(" µm"),
        )
        .labelled_by(label.id);
        egui::ComboBox::from_label("Step kind")
            .selected_text(p.step_kind.label())
            .show_ui(ui, |ui| {
                for k in [StepKind::Shaped, StepKind::Hard] {
                    ui.selectable_value(&mut p.step_kind, k, k.label());
                }
            });
        if ui
            .add_enabled(!cx.view.stage_busy(), egui::Button::new("Step test"))
            .clicked()
        {
            start_step_test(p, cx);
        }
    });
    let Some(m) = &p.step_metrics else {
        ui.label("no step test yet");
        return;
    };
    let predicted = p.step_predicted.as_ref();
    egui::Grid::new("step_metrics")
        .num_columns(if predicted.is_some() { 5 } else { 3 })
        .striped(true)
        .show(ui, |ui| {
            let mut heads = vec!["", "X", "Y"];
            if predicted.is_some() {
                heads.extend(["X predicted", "Y predicted"]);
            }
            for h in heads {
                ui.strong(h);
            }
            ui.end_row();
            let mut row = |name: &str, v: [f64; 2], pred: Option<[f64; 2]>, unit: &str| {
                ui.label(name);
                ui.label(format!("{:.3} {unit}", v[0]));
                ui.label(format!("{:.3} {unit}", v[1]));
                if predicted.is_some() {
                    for k in 0..2 {
                        ui.label(pred.map_or("—".into(), |p| format!("{:.3} {unit}", p[k])));
                    }
                }
                ui.end_row();
            };
            let pick = |f: &dyn Fn(&StepPrediction) -> f64| {
                predicted.map(|p| [f(&p[0].figures), f(&p[1].figures)])
            };
            row(
                "rise time",
                [1e3 * m[0].rise_time_s, 1e3 * m[1].rise_time_s],
                None,
                "ms",
            );
            row(
                "overshoot",
                [m[0].overshoot_pct, m[1].overshoot_pct],
                pick(&|f| f.overshoot_pct),
                "%",
            );
            row(
                "settling (2 %)",
                [1e3 * m[0].settling_time_s, 1e3 * m[1].settling_time_s],
                pick(&|f| 1e3 * f.settling_s),
                "ms",
            );
            row(
                "steady-state error",
                [
                    1e3 * m[0].steady_state_error_um,
                    1e3 * m[1].steady_state_error_um,
                ],
                None,
                "nm",
            );
        });
}
