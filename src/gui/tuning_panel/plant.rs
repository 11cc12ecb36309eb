//! The tuning panel's plant measurement: "Measure plant" on the worker with progress and
//! Cancel; the result becomes the session's `plant`.

use super::*;

/// "Measure plant": the frequency-response sweep on the worker, with progress and
/// Cancel. The result becomes the session's `plant` (see [`on_plant_measured`]).
pub(super) fn plant_controls(p: &mut TuningPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    ui.horizontal(|ui| {
        match p.measuring {
            Some(p) => {
                ui.add(
                    egui::ProgressBar::new(p.fraction as f32)
                        .desired_width(240.0)
                        .text(format!("{} axis, {:.1} Hz", p.axis.name().to_uppercase(), p.freq_hz)),
                );
                if ui.button("Cancel").clicked() {
                    cx.send(Command::Stop);
                }
            }
            None => {
                if ui
                    .add_enabled(!cx.view.stage_busy(), egui::Button::new("Measure plant"))
                    .on_hover_text(
                        "2 V stepped sine 0.1–500 Hz on each axis, on the stage in use; the fitted modal model becomes the session's plant",
                    )
                    .clicked()
                {
                    p.measuring = Some(SweepProgress {
                        axis: Axis::X,
                        freq_hz: 0.0,
                        fraction: 0.0,
                    });
                    cx.begin(JobOwner::Plant, Job::MeasurePlant(Box::default()));
                }
            }
        }
    });
}
