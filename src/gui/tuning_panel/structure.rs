//! The tuning panel's feedback structure: which one runs (PID, PID with notches, IRC or
//! PPF damping with PI tracking), its parameters editable live, the auto-tuner with its
//! objective, constraints, progress and cancel, the closed-loop measurement, T and S
//! measured over predicted, and the export of the designed controller.

use super::*;
use crate::control::autotune::{Objective, TuneSettings, Tuned};
use crate::control::response::LoopResponse;
use crate::control::{Damping, Structure};
use crate::worker::JobId;

/// What the structure section keeps between frames.
#[derive(Default)]
pub struct StructureState {
    /// The structure the auto-tuner designs.
    pub chosen: Structure,
    /// Its objective.
    pub objective: Objective,
    /// The auto-tune's share done, while it runs.
    pub tuning: Option<f64>,
    /// The auto-tune job.
    pub tune_job: Option<JobId>,
    /// The closed-loop measurement's share done, while it runs.
    pub measuring: Option<f64>,
    /// The last closed-loop measurement.
    pub measured: Option<LoopResponse>,
    /// The last auto-tune's result.
    pub tuned: Option<Tuned>,
    /// The feedback that ran before the last change, one click away.
    pub previous: Option<ControlConfig>,
}

/// The auto-tuner's result arrived: it becomes the session's feedback and runs.
pub fn on_tuned(p: &mut TuningPanel, cx: &mut PanelCx<'_>, t: Tuned) {
    p.structure.tune_job = None;
    let mut control = cx.session.control.clone();
    t.apply(&mut control);
    let [x, y] = &t.axes;
    cx.view.status = format!(
        "auto-tuned {}: predicted bandwidth {:.1} / {:.1} Hz, worst Ms at the plant input {:.2} dB over {} plants and the gain span ({:.1} s); active: {}",
        t.structure.name(),
        x.predicted.bandwidth_hz,
        y.predicted.bandwidth_hz,
        t.robust().span_ms_db,
        x.robust.plants,
        t.wall_s,
        t.worse_axis().active_constraint
    );
    set_feedback(p, cx, control);
    // Each axis was tuned on its own plant: an edit of one must not overwrite the other.
    p.both_axes = false;
    p.structure.tuned = Some(t);
}

/// Puts a feedback design in the session and on the running loop, keeping the one it
/// replaces one click away.
pub fn set_feedback(p: &mut TuningPanel, cx: &mut PanelCx<'_>, control: ControlConfig) {
    p.structure.previous = Some(cx.session.control.clone());
    cx.session.control.take_feedback(&control);
    p.bode = None;
    cx.send(Command::SetFeedback(Box::new(cx.session.control.clone())));
}

/// Draws the section.
pub(super) fn section(p: &mut TuningPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    ui.strong("Feedback structure");
    let in_effect = cx.session.control.structure;
    ui.label(format!("Running: {}", in_effect.label()));
    ui.horizontal(|ui| {
        let label = ui.label("Design");
        egui::ComboBox::from_id_salt("structure_choice")
            .selected_text(p.structure.chosen.label())
            .show_ui(ui, |ui| {
                for s in Structure::ALL {
                    ui.selectable_value(&mut p.structure.chosen, s, s.label());
                }
            })
            .response
            .labelled_by(label.id);
        egui::ComboBox::from_label("Objective")
            .selected_text(match p.structure.objective {
                Objective::Bandwidth => "max bandwidth",
                Objective::Iae => "min error 1–100 Hz",
            })
            .show_ui(ui, |ui| {
                ui.selectable_value(
                    &mut p.structure.objective,
                    Objective::Bandwidth,
                    "max bandwidth",
                );
                ui.selectable_value(
                    &mut p.structure.objective,
                    Objective::Iae,
                    "min error 1–100 Hz",
                );
            });
    });
    ui.label(
        "Constraints on the loop broken at the plant input: on the measured plant gain margin \
         ≥ 6 dB, phase margin ≥ 45°, Ms ≤ 6 dB; on 26 plants around it (modes ±10 %, damping \
         ×0.5–2), each at plant gain ×0.7–1.4, stable with Ms ≤ 8 dB; peak |T| ≤ 1 dB; for \
         IRC and PPF |G·S|/|G(0)| ≤ 17 dB (the modes damped); and a 5 µm step settled (2 %) \
         in 5 ms with ≤ 5 % overshoot where any design can.",
    );
    ui.horizontal(|ui| {
        if let Some(share) = p.structure.tuning {
            ui.add(
                egui::ProgressBar::new(share as f32)
                    .desired_width(160.0)
                    .text("Auto-tuning..."),
            );
            if ui.button("Cancel auto-tune").clicked()
                && let Some(id) = p.structure.tune_job
            {
                cx.send(Command::Cancel(id));
            }
        } else {
            let settings = TuneSettings {
                structure: p.structure.chosen,
                objective: p.structure.objective,
                ..TuneSettings::default()
            };
            let spec = crate::jobs::tune::TuneSpec::new(cx.session, settings);
            if ui
                .add_enabled(spec.is_ok(), egui::Button::new("Auto-tune"))
                .on_disabled_hover_text("measure the plant first")
                .clicked()
                && let Ok(spec) = spec
            {
                p.structure.tuning = Some(0.0);
                p.structure.tune_job = Some(cx.begin(JobOwner::Tune, Job::Tune(Box::new(spec))));
            }
        }
        if ui
            .add_enabled(
                p.structure.previous.is_some(),
                egui::Button::new("Back to the previous feedback"),
            )
            .clicked()
            && let Some(prev) = p.structure.previous.take()
        {
            cx.session.control.take_feedback(&prev);
            p.bode = None;
            cx.send(Command::SetFeedback(Box::new(cx.session.control.clone())));
        }
    });
    if let Some(t) = &p.structure.tuned {
        let [x, y] = &t.axes;
        let robust = t.robust();
        let input = x.predicted.plant_input.worse(&y.predicted.plant_input);
        ui.label(format!(
            "Last auto-tune ({}, {}): bandwidth X {:.1} Hz, Y {:.1} Hz ({:.1} / {:.1} Hz without the gain span); at the plant input on the measured plant: GM {:.1} dB, PM {:.1}°, Ms {:.2} dB; over the family and the gain span: Ms {:.2} dB, {}; active: {}",
            t.structure.name(),
            t.objective.name(),
            x.predicted.bandwidth_hz,
            y.predicted.bandwidth_hz,
            x.bandwidth_without_gain_span_hz,
            y.bandwidth_without_gain_span_hz,
            input.gain_margin_db,
            input.phase_margin_deg,
            input.ms_db,
            robust.span_ms_db,
            if robust.span_stable { "all stable" } else { "NOT all stable" },
            t.worse_axis().active_constraint
        ));
        if let Some(step) = x.step {
            ui.label(format!(
                "5 µm step on the model (X): overshoot {:.1} %, settling (2 %) {:.2} ms — {}",
                step.overshoot_pct,
                step.settling_s * 1e3,
                if step.meets_spec {
                    "meets the spec (≤ 5 %, ≤ 5 ms) on every plant of the family"
                } else {
                    "the spec (≤ 5 %, ≤ 5 ms) could not be met within the margins"
                }
            ));
        }
    }
    parameters(p, cx, ui);
    ui.horizontal(|ui| {
        if let Some(share) = p.structure.measuring {
            ui.add(
                egui::ProgressBar::new(share as f32)
                    .desired_width(160.0)
                    .text("Measuring the loop..."),
            );
            if ui.button("Stop measurement").clicked() {
                cx.send(Command::Stop);
            }
        } else if ui
            .add_enabled(
                !cx.view.stage_busy(),
                egui::Button::new("Measure closed loop"),
            )
            .on_hover_text("The feedback loop alone (no feedforward): T and S by a stepped sine on the reference, the loop gain by injection, and a shaped 5 µm step")
            .clicked()
        {
            // The feedback loop alone, so that what is measured is what the panel
            // predicts (with feedforward, y/r is not the loop's T).
            use crate::jobs::closed_loop::{ClosedLoopSpec, LoopController};
            match ClosedLoopSpec::new(cx.session, LoopController::Feedback, p.axis) {
                Ok(spec) => {
                    p.structure.measuring = Some(0.0);
                    cx.begin(JobOwner::LoopMeasurement, Job::MeasureLoop(Box::new(spec)));
                }
                Err(e) => cx.view.log(format!("cannot measure the closed loop: {e}")),
            }
        }
        if ui.button("Export controller...").clicked() {
            export_dialog(cx);
        }
    });
    if let Some(m) = &p.structure.measured {
        let step = m.step.as_ref();
        ui.label(format!(
            "Measured: bandwidth {:.1} Hz, peak |T| {:.2} dB, max |S| {:.2} dB, GM {:.1} dB, PM {:.1}°; step rise {:.2} ms, overshoot {:.1} %, settling (2 %) {:.2} ms",
            m.bandwidth_hz,
            m.peak_t_db,
            m.ms_db,
            m.gain_margin_db,
            m.phase_margin_deg,
            step.map_or(f64::NAN, |s| s.rise_time_s * 1e3),
            step.map_or(f64::NAN, |s| s.overshoot_pct),
            step.map_or(f64::NAN, |s| s.settling_time_s * 1e3),
        ));
    }
}

/// The running structure's own parameters, for the edited axis.
fn parameters(p: &mut TuningPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    let axis = p.axis;
    let mut control = cx.session.control.clone();
    let (notches, damping) = match axis {
        Axis::X => (&mut control.notches_x, &mut control.damping_x),
        Axis::Y => (&mut control.notches_y, &mut control.damping_y),
    };
    let mut changed = false;
    let mut field = |ui: &mut egui::Ui,
                     name: &str,
                     v: &mut f64,
                     range: std::ops::RangeInclusive<f64>,
                     unit: &str| {
        let label = ui.label(name);
        let speed = (v.abs() * 0.01).max(1e-6);
        changed |= ui
            .add(
                egui::DragValue::new(v)
                    .range(range)
                    .speed(speed)
                    .max_decimals(6)
                    .suffix(format!(" {unit}")),
            )
            .labelled_by(label.id)
            .changed();
        ui.end_row();
    };
    egui::Grid::new("structure_params")
        .num_columns(2)
        .show(ui, |ui| match control.structure {
            Structure::Pid => {}
            Structure::PidNotch => {
                for (i, n) in notches.iter_mut().enumerate() {
                    field(
                        ui,
                        &format!("Notch {} frequency", i + 1),
                        &mut n.freq_hz,
                        1.0..=5000.0,
                        "Hz",
                    );
                    field(
                        ui,
                        &format!("Notch {} damping", i + 1),
                        &mut n.damping_ratio,
                        0.01..=2.0,
                        "",
                    );
                }
            }
            Structure::Irc | Structure::Ppf => match damping {
                Some(Damping::Irc {
                    gain_per_s,
                    feedthrough_um_per_v,
                }) => {
                    field(ui, "IRC gain k", gain_per_s, 0.0..=1e6, "1/s");
                    field(
                        ui,
                        "IRC feedthrough d",
                        feedthrough_um_per_v,
                        1e-4..=100.0,
                        "µm/V",
                    );
                }
                Some(Damping::Ppf {
                    freq_hz,
                    damping_ratio,
                    gain_v_per_um,
                }) => {
                    field(ui, "PPF frequency", freq_hz, 1.0..=5000.0, "Hz");
                    field(ui, "PPF damping", damping_ratio, 0.01..=5.0, "");
                    field(ui, "PPF gain Γ", gain_v_per_um, 0.0..=1000.0, "V/µm");
                }
                None => {
                    ui.label("no damping loop designed: auto-tune it");
                    ui.end_row();
                }
            },
        });
    if changed {
        set_feedback(p, cx, control);
    }
}

/// Asks where to write the controller's sections, and writes them.
fn export_dialog(cx: &mut PanelCx<'_>) {
    let Some(path) = rfd::FileDialog::new()
        .set_file_name("controller.json")
        .add_filter("JSON", &["json"])
        .save_file()
    else {
        return;
    };
    let amp = &cx.session.stage.x.amplifier;
    let e = crate::control::export::export(&cx.session.control, (amp.min_v, amp.max_v));
    let written = serde_json::to_string_pretty(&e)
        .map_err(|e| e.to_string())
        .and_then(|text| {
            crate::atomic_file::write(&path, text.as_bytes()).map_err(|e| e.to_string())
        });
    match written {
        Ok(()) => cx.view.status = format!("wrote the controller's sections to {}", path.display()),
        Err(e) => cx.view.error = Some(format!("{}: {e}", path.display())),
    }
}

/// T and S: predicted (lines, on the measured plant) under measured (points).
pub(super) fn ts_plot(p: &TuningPanel, a: &LoopAnalysis, ui: &mut egui::Ui, height: f32) {
    let log = |f: f64| f.log10();
    let shown = |(f, v): (&f64, &f64)| (*f >= PLOT_LOW_HZ).then(|| [log(*f), *v]);
    let t: Vec<[f64; 2]> = a.freq_hz.iter().zip(&a.t_db).filter_map(shown).collect();
    let s: Vec<[f64; 2]> = a.freq_hz.iter().zip(&a.s_db).filter_map(shown).collect();
    let formatter = log_freq_label;
    Plot::new("loop_ts")
        .height(height)
        .y_axis_label("|T|, |S| [dB]")
        .x_axis_formatter(formatter)
        .include_y(-40.0)
        .include_y(10.0)
        .legend(Legend::default().position(egui_plot::Corner::LeftBottom))
        .show(ui, |plot| {
            plot.line(Line::new("|T| predicted", PlotPoints::new(t)));
            plot.line(Line::new("|S| predicted", PlotPoints::new(s)));
            if let Some(m) = &p.structure.measured {
                let mt: Vec<[f64; 2]> = m.points.iter().map(|q| [log(q.freq_hz), q.t_db]).collect();
                let ms: Vec<[f64; 2]> = m.points.iter().map(|q| [log(q.freq_hz), q.s_db]).collect();
                plot.points(egui_plot::Points::new("|T| measured", mt).radius(2.5));
                plot.points(egui_plot::Points::new("|S| measured", ms).radius(2.5));
            }
        });
}
