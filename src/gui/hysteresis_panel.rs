//! The hysteresis panel: load a recorded sweep (dialog, drag-and-drop, or a typed path,
//! with a column-mapping field when the header does not decide) or record one from the
//! stage; displacement against voltage with the measured loop, the session model's
//! loop and the residual; time plots.

use std::path::PathBuf;

use eframe::egui;
use egui_plot::{Legend, Plot};

use super::panel::{Panel, PanelCx};
use super::plot::{SeriesCache, export_csv, export_menu, min_max_decimate};
use super::state::JobOwner;
use crate::experiments::record::{RecordSettings, Shape};
use crate::hysteresis::BoucWenParams;
use crate::stage::Axis;
use crate::sweep::Sweep;
use crate::worker::{Command, Job, JobId};

/// What the loop plot's series depend on: the sweep's version, the axis, the model and
/// whether a compensated record is shown.
type LoopKey = (u64, Axis, Option<BoucWenParams>, u64);

/// The panel's state (the sweep on screen is the view's, shared with identification).
pub struct HysteresisPanel {
    /// A path typed by hand.
    pub path_text: String,
    /// A column mapping for files the header does not settle.
    pub mapping_text: String,
    /// Whether the last load asked for a mapping.
    pub needs_mapping: bool,
    /// The file being imported on the worker, if any.
    pub loading: Option<PathBuf>,
    /// The record in flight.
    pub recording: Option<JobId>,
    /// Its progress: stage seconds played and in all.
    pub progress: Option<(f64, f64)>,
    /// Recording settings.
    pub record: RecordSettings,
    /// The last compensated sweep (driven through the inverse model).
    pub compensated: Option<Sweep>,
    /// Bumped when `compensated` changes.
    pub compensated_version: u64,
    loop_cache: SeriesCache<LoopKey>,
    time_cache: SeriesCache<(u64, Axis)>,
}

impl Default for HysteresisPanel {
    fn default() -> Self {
        Self {
            recording: None,
            progress: None,
            path_text: String::new(),
            mapping_text: "t=1,u=2,x=3".into(),
            needs_mapping: false,
            loading: None,
            record: RecordSettings::default(),
            compensated: None,
            compensated_version: 0,
            loop_cache: SeriesCache::default(),
            time_cache: SeriesCache::default(),
        }
    }
}

impl Panel for HysteresisPanel {
    fn ui(&mut self, ui: &mut egui::Ui, cx: &mut PanelCx<'_>) {
        draw(self, cx, ui);
    }
}

/// Draws the panel.
fn draw(p: &mut HysteresisPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    ui.heading("Hysteresis");
    ui.horizontal(|ui| {
        if ui.button("Load sweep…").clicked()
            && let Some(path) = rfd::FileDialog::new()
                .add_filter("CSV", &["csv", "txt", "tsv"])
                .pick_file()
        {
            cx.request_sweep(path, None);
        }
        let label = ui.label("path");
        ui.add(egui::TextEdit::singleline(&mut p.path_text).desired_width(320.0))
            .labelled_by(label.id);
        if ui.button("Load path").clicked() {
            let typed = p.path_text.trim().to_owned();
            if typed.is_empty() {
                cx.view.error =
                    Some("type the path of a sweep CSV first, or use Load sweep…".into());
            } else {
                cx.request_sweep(PathBuf::from(typed), None);
            }
        }
        if ui
            .button("Load example")
            .on_hover_text("assets/sweep-x-nested.csv, recorded from the simulated stage")
            .clicked()
        {
            let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("assets")
                .join("sweep-x-nested.csv");
            cx.request_sweep(path, None);
        }
        ui.label("(or drop a CSV on the window; right-click any plot to export it)");
    });
    if p.needs_mapping {
        ui.horizontal(|ui| {
            let label = ui.label("column mapping (1-based, e.g. t=1,u=2,x=3:nm)");
            ui.add(egui::TextEdit::singleline(&mut p.mapping_text).desired_width(200.0))
                .labelled_by(label.id);
            if ui.button("Load with mapping").clicked() {
                let path = PathBuf::from(p.path_text.trim());
                let mapping = p.mapping_text.clone();
                cx.request_sweep(path, Some(mapping));
            }
        });
    }
    ui.horizontal(|ui| {
        ui.label("Record from the stage:");
        let r = &mut p.record;
        egui::ComboBox::from_label("axis")
            .selected_text(r.axis.name().to_uppercase())
            .show_ui(ui, |ui| {
                ui.selectable_value(&mut r.axis, Axis::X, "X");
                ui.selectable_value(&mut r.axis, Axis::Y, "Y");
            });
        egui::ComboBox::from_label("shape")
            .selected_text(format!("{:?}", r.shape))
            .show_ui(ui, |ui| {
                ui.selectable_value(&mut r.shape, Shape::Sine, "Sine");
                ui.selectable_value(&mut r.shape, Shape::Triangle, "Triangle");
                ui.selectable_value(&mut r.shape, Shape::Nested, "Nested");
            });
        let l = ui.label("amplitude");
        ui.add(
            egui::DragValue::new(&mut r.amplitude_v)
                .range(1.0..=150.0)
                .suffix(" V"),
        )
        .labelled_by(l.id);
        let l = ui.label("frequency");
        ui.add(
            egui::DragValue::new(&mut r.freq_hz)
                .range(0.01..=50.0)
                .speed(0.01)
                .suffix(" Hz"),
        )
        .labelled_by(l.id);
        let l = ui.label("cycles");
        ui.add(
            egui::DragValue::new(&mut r.cycles)
                .range(0.5..=20.0)
                .speed(0.1),
        )
        .labelled_by(l.id);
        if let Some(id) = p.recording {
            let (done_s, total_s) = p.progress.unwrap_or((0.0, 1.0));
            ui.add(
                egui::ProgressBar::new((done_s / total_s.max(1e-9)) as f32)
                    .desired_width(160.0)
                    .text(format!("{done_s:.1} / {total_s:.1} s")),
            );
            if ui.button("Stop recording").clicked() {
                cx.send(Command::Cancel(id));
            }
        } else if ui
            .add_enabled(!cx.view.stage_busy(), egui::Button::new("Record"))
            .clicked()
        {
            let settings = p.record.clone();
            let spec = crate::jobs::record::RecordSpec {
                settings,
                compensate: None,
            };
            let id = cx.begin(JobOwner::Record, Job::Record(Box::new(spec)));
            p.recording = Some(id);
        }
        let model = match p.record.axis {
            Axis::X => cx.session.model.x,
            Axis::Y => cx.session.model.y,
        };
        if ui
            .add_enabled(
                !cx.view.stage_busy() && model.is_some(),
                egui::Button::new("Record compensated"),
            )
            .on_hover_text(
                "The same sweep driven through the inverse of the session's Bouc–Wen model",
            )
            .clicked()
            && let Some(model) = model
        {
            let settings = p.record.clone();
            let spec = crate::jobs::record::RecordSpec {
                settings,
                compensate: Some(model),
            };
            let id = cx.begin(JobOwner::Compensated, Job::Record(Box::new(spec)));
            p.recording = Some(id);
        }
    });
    if let Some(path) = cx.view.importing() {
        ui.horizontal(|ui| {
            ui.spinner();
            ui.label(format!("importing {} …", path.display()));
        });
    }
    ui.separator();
    plots(p, cx, ui);
}

/// The loop (voltage against displacement, with the session's model and any compensated
/// record) and the time traces of the sweep on screen.
fn plots(p: &mut HysteresisPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    let sweep = &cx.view.sweep;
    let Some((u, x)) = sweep.record_of_axis() else {
        ui.label("No sweep loaded. Load one of the examples in assets/ (sweep-x-nested.csv, sweep-y-sine.csv) or record one.");
        return;
    };
    let axis = sweep.axis;
    let n = u.len();
    let model = match axis {
        Axis::X => cx.session.model.x,
        Axis::Y => cx.session.model.y,
    };
    let compensated = &p.compensated;
    p.loop_cache
        .update((sweep.version, axis, model, p.compensated_version), || {
            let mut series = vec![("measured", min_max_decimate(u, x, 2000))];
            if let Some(m) = model {
                let mut xm = vec![0.0; n];
                m.simulate_into(u, crate::identify::synth::conditioned_start(&m, u), &mut xm);
                series.push(("Bouc–Wen model", min_max_decimate(u, &xm, 2000)));
            }
            if let Some(a) = compensated.as_ref().and_then(|s| s.axis(axis)) {
                series.push((
                    "compensated (inverse Bouc–Wen)",
                    min_max_decimate(&a.voltage_v, &a.displacement_um, 2000),
                ));
            }
            series
        });
    p.time_cache.update((sweep.version, axis), || {
        let t: Vec<f64> = sweep
            .data
            .as_ref()
            .and_then(|(_, s)| s.t_s.clone())
            .unwrap_or_else(|| (0..n).map(|i| i as f64).collect());
        vec![
            ("displacement [µm]", min_max_decimate(&t, x, 1500)),
            ("voltage [V]", min_max_decimate(&t, u, 1500)),
        ]
    });
    ui.horizontal(|ui| {
        ui.label(format!(
            "{} samples, axis {}{}",
            n,
            axis.name().to_uppercase(),
            model
                .map(|_| ", with the session's model")
                .unwrap_or(", no model in the session")
        ));
        if ui.button("Export loop CSV…").clicked()
            && let Some(path) = rfd::FileDialog::new().set_file_name("loop.csv").save_file()
        {
            let meta = vec![
                ("session".to_owned(), cx.session.name.clone()),
                ("model".to_owned(), format!("{model:?}")),
                (
                    "gains".to_owned(),
                    format!("{:?}", cx.session.control.gains_x),
                ),
                (
                    "exported".to_owned(),
                    format!("{:?}", std::time::SystemTime::now()),
                ),
            ];
            let series: Vec<(&str, &[[f64; 2]])> = p
                .loop_cache
                .series()
                .iter()
                .filter(|(name, _)| !name.starts_with("compensated"))
                .map(|(name, pts)| {
                    (
                        if *name == "measured" {
                            "measured"
                        } else {
                            "model"
                        },
                        pts.as_slice(),
                    )
                })
                .collect();
            if let Err(e) = export_csv(&path, &meta, &series) {
                cx.view.error = Some(format!("{}: {e}", path.display()));
            }
        }
    });
    let height = (ui.available_height() - 10.0).max(200.0);
    let meta = cx.export_metadata();
    let sink = cx.view.export.clone();
    ui.columns(2, |cols| {
        let response = Plot::new("hysteresis_loop")
            .height(height)
            .legend(Legend::default())
            .x_axis_label("voltage [V]")
            .y_axis_label("displacement [µm]")
            .show(&mut cols[0], |plot| p.loop_cache.draw(plot));
        export_menu(
            &response,
            "hysteresis_loop",
            &meta,
            p.loop_cache.series(),
            &sink,
        );
        let response = Plot::new("hysteresis_time")
            .height(height)
            .legend(Legend::default())
            .x_axis_label("t [s]")
            .show(&mut cols[1], |plot| p.time_cache.draw(plot));
        export_menu(
            &response,
            "hysteresis_time",
            &meta,
            p.time_cache.series(),
            &sink,
        );
    });
}
