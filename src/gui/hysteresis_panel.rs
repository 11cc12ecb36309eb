//! The hysteresis panel: load a recorded sweep (dialog, drag-and-drop, or a typed path,
//! with a column-mapping field when the header does not decide) or record one from the
//! stage; displacement against voltage with the measured loop, the session model's
//! loop and the residual; time plots.

use std::path::PathBuf;

use eframe::egui;
use egui_plot::{Legend, Line, Plot, PlotPoints};

use super::app::WorkbenchApp;
use super::plot::{export_csv, export_menu, min_max_decimate};
use super::state::JobOwner;
use crate::experiments::record::{RecordSettings, Shape};
use crate::stage::Axis;
use crate::sweep::Sweep;
use crate::worker::{Command, Job, JobId};

/// The panel's state.
pub struct HysteresisPanel {
    /// The loaded sweep and where it came from (`None` for a recording).
    pub sweep: Option<(Option<PathBuf>, Sweep)>,
    /// The axis shown.
    pub axis: Axis,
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
}

impl Default for HysteresisPanel {
    fn default() -> Self {
        Self {
            recording: None,
            progress: None,
            sweep: None,
            axis: Axis::X,
            path_text: String::new(),
            mapping_text: "t=1,u=2,x=3".into(),
            needs_mapping: false,
            loading: None,
            record: RecordSettings::default(),
            compensated: None,
        }
    }
}

impl HysteresisPanel {
    /// Takes an imported sweep.
    pub fn set_loaded(&mut self, path: PathBuf, sweep: Sweep) {
        self.axis = if sweep.x.is_some() { Axis::X } else { Axis::Y };
        self.path_text = path.display().to_string();
        self.sweep = Some((Some(path), sweep));
        self.needs_mapping = false;
        self.loading = None;
    }

    /// Takes a sweep recorded on the worker.
    pub fn set_recorded(&mut self, sweep: Sweep) {
        self.axis = if sweep.x.is_some() { Axis::X } else { Axis::Y };
        self.sweep = Some((None, sweep));
    }

    /// The voltage and displacement of the shown axis, if loaded.
    pub fn record_of_axis(&self) -> Option<(&[f64], &[f64])> {
        let (_, s) = self.sweep.as_ref()?;
        let a = s.axis(self.axis)?;
        Some((&a.voltage_v, &a.displacement_um))
    }

    /// Number of samples loaded.
    pub fn samples(&self) -> usize {
        self.sweep.as_ref().map_or(0, |(_, s)| s.len())
    }
}

/// Draws the panel.
pub fn ui(app: &mut WorkbenchApp, ui: &mut egui::Ui) {
    ui.heading("Hysteresis");
    ui.horizontal(|ui| {
        if ui.button("Load sweep…").clicked()
            && let Some(path) = rfd::FileDialog::new()
                .add_filter("CSV", &["csv", "txt", "tsv"])
                .pick_file()
        {
            app.request_sweep(path, None);
        }
        let label = ui.label("path");
        ui.add(egui::TextEdit::singleline(&mut app.hysteresis.path_text).desired_width(320.0))
            .labelled_by(label.id);
        if ui.button("Load path").clicked() {
            let typed = app.hysteresis.path_text.trim().to_owned();
            if typed.is_empty() {
                app.error = Some("type the path of a sweep CSV first, or use Load sweep…".into());
            } else {
                app.request_sweep(PathBuf::from(typed), None);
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
            app.request_sweep(path, None);
        }
        ui.label("(or drop a CSV on the window; right-click any plot to export it)");
    });
    if app.hysteresis.needs_mapping {
        ui.horizontal(|ui| {
            let label = ui.label("column mapping (1-based, e.g. t=1,u=2,x=3:nm)");
            ui.add(
                egui::TextEdit::singleline(&mut app.hysteresis.mapping_text).desired_width(200.0),
            )
            .labelled_by(label.id);
            if ui.button("Load with mapping").clicked() {
                let path = PathBuf::from(app.hysteresis.path_text.trim());
                let mapping = app.hysteresis.mapping_text.clone();
                app.request_sweep(path, Some(mapping));
            }
        });
    }
    ui.horizontal(|ui| {
        ui.label("Record from the stage:");
        let r = &mut app.hysteresis.record;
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
        if let Some(id) = app.hysteresis.recording {
            let (done_s, total_s) = app.hysteresis.progress.unwrap_or((0.0, 1.0));
            ui.add(
                egui::ProgressBar::new((done_s / total_s.max(1e-9)) as f32)
                    .desired_width(160.0)
                    .text(format!("{done_s:.1} / {total_s:.1} s")),
            );
            if ui.button("Stop recording").clicked() {
                app.queue(Command::Cancel(id));
            }
        } else if ui
            .add_enabled(!app.stage_busy(), egui::Button::new("Record"))
            .clicked()
        {
            let settings = app.hysteresis.record.clone();
            let id = app.begin(JobOwner::Record, Job::RecordSweep(settings));
            app.hysteresis.recording = Some(id);
        }
        let model = match app.hysteresis.record.axis {
            Axis::X => app.session.model.x,
            Axis::Y => app.session.model.y,
        };
        if ui
            .add_enabled(
                !app.stage_busy() && model.is_some(),
                egui::Button::new("Record compensated"),
            )
            .on_hover_text(
                "The same sweep driven through the inverse of the session's Bouc–Wen model",
            )
            .clicked()
            && let Some(model) = model
        {
            let settings = app.hysteresis.record.clone();
            let id = app.begin(
                JobOwner::Compensated,
                Job::RecordCompensated { settings, model },
            );
            app.hysteresis.recording = Some(id);
        }
    });
    if let Some(p) = &app.hysteresis.loading {
        ui.horizontal(|ui| {
            ui.spinner();
            ui.label(format!("importing {} …", p.display()));
        });
    }
    ui.separator();
    let Some((u, x)) = app.hysteresis.record_of_axis() else {
        ui.label("No sweep loaded. Load one of the examples in assets/ (sweep-x-nested.csv, sweep-y-sine.csv) or record one.");
        return;
    };
    let n = u.len();
    let model = match app.hysteresis.axis {
        Axis::X => app.session.model.x,
        Axis::Y => app.session.model.y,
    };
    let measured = min_max_decimate(u, x, 2000);
    let model_pts: Option<Vec<[f64; 2]>> = model.map(|p| {
        let mut xm = vec![0.0; n];
        p.simulate_into(u, crate::identify::synth::conditioned_start(&p, u), &mut xm);
        min_max_decimate(u, &xm, 2000)
    });
    let idx: Vec<f64> = (0..n).map(|i| i as f64).collect();
    let t: Vec<f64> = app
        .hysteresis
        .sweep
        .as_ref()
        .and_then(|(_, s)| s.t_s.clone())
        .unwrap_or(idx);
    let time_x = min_max_decimate(&t, x, 1500);
    let time_u = min_max_decimate(&t, u, 1500);
    ui.horizontal(|ui| {
        ui.label(format!(
            "{} samples, axis {}{}",
            n,
            app.hysteresis.axis.name().to_uppercase(),
            model
                .map(|_| ", with the session's model")
                .unwrap_or(", no model in the session")
        ));
        if ui.button("Export loop CSV…").clicked()
            && let Some(path) = rfd::FileDialog::new().set_file_name("loop.csv").save_file()
        {
            let meta = vec![
                ("session".to_owned(), app.session.name.clone()),
                ("model".to_owned(), format!("{model:?}")),
                (
                    "gains".to_owned(),
                    format!("{:?}", app.session.control.gains_x),
                ),
                (
                    "exported".to_owned(),
                    format!("{:?}", std::time::SystemTime::now()),
                ),
            ];
            let mut series: Vec<(&str, &[[f64; 2]])> = vec![("measured", &measured)];
            if let Some(m) = &model_pts {
                series.push(("model", m));
            }
            if let Err(e) = export_csv(&path, &meta, &series) {
                app.error = Some(format!("{}: {e}", path.display()));
            }
        }
    });
    let compensated: Option<Vec<[f64; 2]>> = app
        .hysteresis
        .compensated
        .as_ref()
        .and_then(|s| s.axis(app.hysteresis.axis))
        .map(|a| min_max_decimate(&a.voltage_v, &a.displacement_um, 2000));
    let height = (ui.available_height() - 10.0).max(200.0);
    let meta = app.export_metadata();
    let sink = app.export.clone();
    let mut loop_series: Vec<(&str, Vec<[f64; 2]>)> = vec![("measured", measured)];
    if let Some(m) = model_pts {
        loop_series.push(("Bouc–Wen model", m));
    }
    if let Some(c) = compensated {
        loop_series.push(("compensated (inverse Bouc–Wen)", c));
    }
    let time_series: Vec<(&str, Vec<[f64; 2]>)> =
        vec![("displacement [µm]", time_x), ("voltage [V]", time_u)];
    ui.columns(2, |cols| {
        let response = Plot::new("hysteresis_loop")
            .height(height)
            .legend(Legend::default())
            .x_axis_label("voltage [V]")
            .y_axis_label("displacement [µm]")
            .show(&mut cols[0], |p| {
                for (name, pts) in &loop_series {
                    p.line(Line::new(*name, PlotPoints::new(pts.clone())));
                }
            });
        export_menu(&response, "hysteresis_loop", &meta, &loop_series, &sink);
        let response = Plot::new("hysteresis_time")
            .height(height)
            .legend(Legend::default())
            .x_axis_label("t [s]")
            .show(&mut cols[1], |p| {
                for (name, pts) in &time_series {
                    p.line(Line::new(*name, PlotPoints::new(pts.clone())));
                }
            });
        export_menu(&response, "hysteresis_time", &meta, &time_series, &sink);
    });
}
