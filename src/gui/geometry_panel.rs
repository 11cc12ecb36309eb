//! The geometry panel: the mechanism's parameters as labelled drag values, a drawing of
//! the planar model with its deformed shape at 150 N and its first three mode shapes
//! (scaled, optionally animated), closed-form and FE results side by side, the Table 1
//! targets, and "Apply to stage".
//!
//! A full recompute takes about a millisecond, so it runs inline while a value is
//! dragged; should one ever take longer than [`SLOW_MS`], the following ones go to the
//! worker as [`Job::AnalyseGeometry`] (newest geometry wins: one in flight at a time, the
//! latest asked for next) so that frames keep coming.

use std::time::Instant;

use eframe::egui;

use super::panel::{Panel, PanelCx};
use super::state::JobOwner;
use crate::geometry::frame::ElementKind;
use crate::geometry::{Analysis, FrameError, Geometry, PARAMS, Part};
use crate::worker::{Job, JobId};

/// Recompute time above which the panel moves recomputes off the GUI thread, ms.
pub const SLOW_MS: f64 = 8.0;

/// What the drawing shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GeometryView {
    /// Deformed under 150 N on both PZTs.
    Load,
    /// Mode shape 0, 1 or 2.
    Mode(usize),
}

/// The panel's state.
pub struct GeometryPanel {
    /// The latest analysis.
    pub analysis: Option<Analysis>,
    /// The geometry it belongs to.
    pub computed_for: Option<Geometry>,
    /// Why the latest recompute failed, if it did.
    pub error: Option<String>,
    /// How long the latest recompute took, ms.
    pub compute_ms: f64,
    /// Recomputes so far.
    pub recomputes: usize,
    /// What the drawing shows.
    pub view: GeometryView,
    /// Animate the shape.
    pub animate: bool,
    /// The off-thread recompute in flight, and the geometry it is for.
    pub job: Option<(JobId, Geometry)>,
}

impl Default for GeometryPanel {
    fn default() -> Self {
        Self {
            analysis: None,
            computed_for: None,
            error: None,
            compute_ms: 0.0,
            recomputes: 0,
            view: GeometryView::Load,
            animate: false,
            job: None,
        }
    }
}

impl GeometryPanel {
    /// Takes a finished analysis of `g`.
    pub fn store(&mut self, g: Geometry, result: Result<Analysis, FrameError>, ms: f64) {
        self.compute_ms = ms;
        self.recomputes += 1;
        self.computed_for = Some(g);
        match result {
            Ok(a) => {
                self.analysis = Some(a);
                self.error = None;
            }
            Err(e) => self.error = Some(format!("the FE model could not be solved: {e}")),
        }
    }

    /// What to do to bring the analysis up to date with `g`: nothing, analyse inline,
    /// or ask the worker (when recomputes are slow and none is in flight).
    fn plan(&self, g: &Geometry) -> Refresh {
        if self.computed_for.as_ref() == Some(g) || self.job.is_some() {
            Refresh::Wait
        } else if self.compute_ms > SLOW_MS {
            Refresh::Worker
        } else {
            Refresh::Inline
        }
    }
}

enum Refresh {
    Wait,
    Inline,
    Worker,
}

/// Brings the analysis up to date with the session's geometry (inline, or on the worker
/// when slow).
fn refresh(p: &mut GeometryPanel, cx: &mut PanelCx<'_>) {
    let g = cx.session.geometry;
    match p.plan(&g) {
        Refresh::Wait => {}
        Refresh::Inline => {
            let t = Instant::now();
            let result = crate::geometry::analyse(&g);
            p.store(g, result, t.elapsed().as_secs_f64() * 1e3);
        }
        Refresh::Worker => {
            let id = cx.begin(JobOwner::Geometry, Job::AnalyseGeometry(Box::new(g)));
            p.job = Some((id, g));
        }
    }
}

impl Panel for GeometryPanel {
    fn ui(&mut self, ui: &mut egui::Ui, cx: &mut PanelCx<'_>) {
        draw(self, cx, ui);
    }
}

/// Draws the panel.
fn draw(p: &mut GeometryPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    refresh(p, cx);
    ui.horizontal(|ui| {
        ui.heading("Geometry");
        ui.label(format!(
            "recompute {:.2} ms ({} so far)",
            p.compute_ms, p.recomputes
        ));
        if ui
            .button("Apply to stage")
            .on_hover_text(
                "Scale the simulated stage's strokes and modes by this geometry's predictions \
                 (relative to the default geometry the stage was calibrated on)",
            )
            .clicked()
        {
            cx.apply_geometry_to_stage();
        }
        if ui.button("Reset geometry").clicked() {
            cx.session.geometry = Geometry::default();
        }
    });
    if let Some(e) = &p.error {
        ui.colored_label(ui.visuals().error_fg_color, e);
    }
    ui.separator();
    ui.horizontal_top(|ui| {
        ui.vertical(|ui| {
            ui.set_width(330.0);
            egui::ScrollArea::vertical()
                .id_salt("geometry_params")
                .show(ui, |ui| parameters(cx, ui));
        });
        ui.separator();
        let side = (ui.available_width() * 0.5)
            .min(ui.available_height() - 40.0)
            .max(200.0);
        ui.vertical(|ui| {
            ui.set_width(side);
            drawing(p, ui, side);
        });
        ui.separator();
        ui.vertical(|ui| {
            egui::ScrollArea::vertical()
                .id_salt("geometry_results")
                .show(ui, |ui| results(p, ui));
        });
    });
}

fn parameters(cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    egui::Grid::new("geometry_grid")
        .num_columns(2)
        .striped(true)
        .show(ui, |ui| {
            for p in PARAMS {
                let label = ui.label(format!("{} ({})", p.help, p.symbol));
                let mut value = (p.get)(&cx.session.geometry);
                let speed = (p.max - p.min) / 400.0;
                let response = ui
                    .add(
                        egui::DragValue::new(&mut value)
                            .range(p.min..=p.max)
                            .speed(speed)
                            .max_decimals(3)
                            .suffix(format!(" {}", p.unit)),
                    )
                    .labelled_by(label.id)
                    .on_hover_text(format!("{}: {} to {} {}", p.name, p.min, p.max, p.unit));
                if response.changed() {
                    (p.set)(&mut cx.session.geometry, value);
                }
                ui.end_row();
            }
        });
}

fn part_color(part: Part) -> egui::Color32 {
    match part {
        Part::Hinge => egui::Color32::from_rgb(230, 90, 60),
        Part::LimbBlock | Part::InputBlock | Part::OutputBlock => {
            egui::Color32::from_rgb(120, 150, 200)
        }
        Part::PushRod => egui::Color32::from_rgb(200, 170, 60),
        Part::Guide => egui::Color32::from_rgb(110, 190, 120),
        Part::Carrier => egui::Color32::from_rgb(170, 170, 190),
        Part::Pzt => egui::Color32::from_rgb(190, 110, 200),
    }
}

fn drawing(p: &mut GeometryPanel, ui: &mut egui::Ui, side: f32) {
    let panel = &mut *p;
    ui.horizontal_wrapped(|ui| {
        ui.selectable_value(&mut panel.view, GeometryView::Load, "150 N load");
        let names = ["Mode 1", "Mode 2", "Mode 3"];
        for (i, name) in names.iter().enumerate() {
            ui.selectable_value(&mut panel.view, GeometryView::Mode(i), *name);
        }
        ui.checkbox(&mut panel.animate, "Animate");
    });
    let Some(a) = &panel.analysis else {
        ui.label("no analysis yet");
        return;
    };
    let (mesh, u, caption) = match panel.view {
        GeometryView::Load => (
            &a.static_mesh,
            a.static_displacement.as_slice(),
            "deformed at 150 N input on both axes".to_owned(),
        ),
        GeometryView::Mode(i) => match a.modes.get(i) {
            Some(m) => (
                &a.modal_mesh,
                m.shape.as_slice(),
                format!(
                    "mode {} at {:.1} Hz ({:?})",
                    i + 1,
                    m.freq_hz,
                    a.report
                        .fem
                        .mode_kinds
                        .get(i)
                        .copied()
                        .unwrap_or(crate::geometry::ModeKind::Local)
                ),
            ),
            None => return,
        },
    };
    let frame = &mesh.frame;
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in &frame.nodes {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1.0);
    let max_u = u
        .chunks(3)
        .map(|c| c[0].hypot(c[1]))
        .fold(0.0, f64::max)
        .max(1e-12);
    let mut exaggeration = 0.06 * span / max_u;
    if panel.animate {
        let t = ui.input(|i| i.time);
        exaggeration *= (std::f64::consts::TAU * 0.5 * t).sin();
        ui.ctx().request_repaint();
    }
    ui.label(format!(
        "{caption}; displacements × {:.0}",
        exaggeration.abs()
    ));
    let (response, painter) = ui.allocate_painter(egui::vec2(side, side), egui::Sense::hover());
    let rect = response.rect.shrink(20.0);
    let scale = rect.width().min(rect.height()) as f64 / span;
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let to_screen = |p: [f64; 2]| {
        egui::pos2(
            rect.center().x + ((p[0] - centre[0]) * scale) as f32,
            rect.center().y - ((p[1] - centre[1]) * scale) as f32,
        )
    };
    painter.rect_filled(response.rect, 4.0, ui.visuals().extreme_bg_color);
    // The carrier's corner nodes (the far ends of its rigid star that meet the guides).
    let half = a.report.geometry.carrier_size_mm / 2.0;
    let pzt_width_mm = a.report.geometry.pzt_width_mm;
    let corners: Vec<usize> = frame
        .elements
        .iter()
        .filter(|e| Part::from_label(e.part) == Part::Carrier)
        .map(|e| e.nodes[1])
        .filter(|&n| {
            let p = frame.nodes[n];
            (p[0].abs() - half).abs() < 1e-6 && (p[1].abs() - half).abs() < 1e-6
        })
        .collect();
    for (deformed, alpha) in [(false, 60u8), (true, 255u8)] {
        let at = |n: usize| {
            let p = frame.nodes[n];
            if deformed {
                [
                    p[0] + exaggeration * u[3 * n],
                    p[1] + exaggeration * u[3 * n + 1],
                ]
            } else {
                p
            }
        };
        let mut quad: Vec<[f64; 2]> = corners.iter().map(|&n| at(n)).collect();
        let mid = quad
            .iter()
            .fold([0.0, 0.0], |m, p| [m[0] + p[0] / 4.0, m[1] + p[1] / 4.0]);
        quad.sort_by(|p, q| {
            (p[1] - mid[1])
                .atan2(p[0] - mid[0])
                .total_cmp(&(q[1] - mid[1]).atan2(q[0] - mid[0]))
        });
        let c = part_color(Part::Carrier);
        painter.add(egui::Shape::convex_polygon(
            quad.into_iter().map(to_screen).collect(),
            egui::Color32::from_rgba_unmultiplied(c.r(), c.g(), c.b(), alpha / 2),
            egui::Stroke::new(
                1.5,
                egui::Color32::from_rgba_unmultiplied(c.r(), c.g(), c.b(), alpha),
            ),
        ));
        for e in &frame.elements {
            if Part::from_label(e.part) == Part::Carrier {
                continue;
            }
            let width = match e.kind {
                ElementKind::Beam(s) => (2.0 * s.half_depth_mm * scale).clamp(1.0, 14.0) as f32,
                ElementKind::Bar { .. } => (pzt_width_mm * scale).clamp(2.0, 14.0) as f32,
                ElementKind::Centring { .. } => continue,
            };
            let [a_node, b_node] = e.nodes;
            let c = part_color(Part::from_label(e.part));
            let color = egui::Color32::from_rgba_unmultiplied(c.r(), c.g(), c.b(), alpha);
            painter.line_segment(
                [to_screen(at(a_node)), to_screen(at(b_node))],
                egui::Stroke::new(width, color),
            );
        }
    }
}

fn results(p: &mut GeometryPanel, ui: &mut egui::Ui) {
    let Some(a) = &p.analysis else {
        return;
    };
    let r = &a.report;
    let cf = &r.closed_form;
    let fem = &r.fem;
    ui.strong(format!(
        "FE amplification X = {:.3}, Y = {:.3}",
        fem.amp[0], fem.amp[1]
    ));
    egui::Grid::new("geometry_results_grid")
        .num_columns(4)
        .striped(true)
        .show(ui, |ui| {
            for h in ["quantity", "closed form", "FE", "paper"] {
                ui.strong(h);
            }
            ui.end_row();
            let mut row =
                |name: &str, cf: Option<f64>, fe: Option<f64>, decimals: usize, paper: &str| {
                    ui.label(name);
                    let f =
                        |v: Option<f64>| v.map_or("—".to_owned(), |v| format!("{v:.decimals$}"));
                    ui.label(f(cf));
                    ui.label(f(fe));
                    ui.label(paper);
                    ui.end_row();
                };
            row(
                "amplification X (loaded)",
                Some(cf.amp_loaded_x),
                Some(fem.amp[0]),
                3,
                "3.22 (FEA)",
            );
            row(
                "amplification Y (loaded)",
                Some(cf.amp_loaded_y),
                Some(fem.amp[1]),
                3,
                "3.27 (FEA)",
            );
            row("amplification, unloaded", Some(cf.amp), None, 3, "");
            row(
                "input stiffness X [N/µm]",
                Some(cf.k_in_loaded_x_n_per_um),
                Some(fem.k_in_n_per_um[0]),
                2,
                "",
            );
            row(
                "input stiffness Y [N/µm]",
                Some(cf.k_in_loaded_y_n_per_um),
                Some(fem.k_in_n_per_um[1]),
                2,
                "",
            );
            row(
                "output X at 150 N [µm]",
                Some(cf.output_150n_x_um),
                Some(fem.output_150n_um[0]),
                2,
                "40.70",
            );
            row(
                "output Y at 150 N [µm]",
                Some(cf.output_150n_y_um),
                Some(fem.output_150n_um[1]),
                2,
                "41.74",
            );
            row(
                "travel X [µm]",
                Some(cf.travel_x_um),
                Some(fem.travel_x_um),
                2,
                "54.09",
            );
            row(
                "travel Y [µm]",
                Some(cf.travel_y_um),
                Some(fem.travel_y_um),
                2,
                "54.48",
            );
            row(
                "output stiffness [N/µm]",
                Some(cf.k_out_n_per_um),
                None,
                3,
                "",
            );
            let paper = ["386.45", "458.78", "462.28"];
            // Eq. 10's f1 is a translation mode: it sits next to the first FE mode that
            // translates the carrier (the FE's first mode may be the rotation).
            let first_translation = fem.mode_kinds.iter().position(|k| {
                matches!(
                    k,
                    crate::geometry::ModeKind::X | crate::geometry::ModeKind::Y
                )
            });
            for (i, f) in fem.modes_hz.iter().enumerate() {
                let cf_f = (Some(i) == first_translation).then_some(cf.f1_hz);
                let kind = fem.mode_kinds.get(i).map_or("", |k| match k {
                    crate::geometry::ModeKind::X => "X",
                    crate::geometry::ModeKind::Y => "Y",
                    crate::geometry::ModeKind::Rotation => "rotation",
                    crate::geometry::ModeKind::Local => "local",
                });
                row(
                    &format!("mode {} ({kind}) [Hz]", i + 1),
                    cf_f,
                    Some(*f),
                    1,
                    paper.get(i).copied().unwrap_or(""),
                );
            }
            row(
                "max stress at 150 N [MPa]",
                None,
                Some(fem.max_stress_mpa),
                1,
                "82.28",
            );
            row(
                "coupling X->Y [%]",
                None,
                Some(fem.coupling_x_to_y_pct),
                2,
                "2.28 (meas.)",
            );
            row(
                "coupling Y->X [%]",
                None,
                Some(fem.coupling_y_to_x_pct),
                2,
                "1.98 (meas.)",
            );
        });
    ui.separator();
    ui.strong("Design targets (Table 1)");
    egui::Grid::new("geometry_targets")
        .num_columns(5)
        .striped(true)
        .show(ui, |ui| {
            for h in ["target", "value", "limit", "", "margin"] {
                ui.strong(h);
            }
            ui.end_row();
            for t in &r.targets {
                ui.label(t.name);
                ui.label(format!("{:.2}", t.value));
                ui.label(format!(
                    "{} {:.2}",
                    if t.kind == "min" { ">=" } else { "<=" },
                    t.limit
                ));
                if t.pass {
                    ui.colored_label(egui::Color32::from_rgb(90, 180, 90), "pass");
                } else {
                    ui.colored_label(ui.visuals().error_fg_color, "FAIL");
                }
                ui.label(format!("{:+.1} %", t.margin_pct));
                ui.end_row();
            }
        });
    ui.label(format!(
        "FE model: {} nodes, {} elements, {} free DOF; closed form per SPEC §2, FE per §2.5.",
        fem.nodes, fem.elements, fem.dofs
    ));
}
