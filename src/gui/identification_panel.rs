//! The identification panel: method and budget, start and cancel, a progress bar, and
//! live while the fit runs — best and mean cost per generation on a log axis, diversity,
//! parameter traces, the population projected on (α, β), and the best model's loop over
//! the measured one. One click applies the result to the session's feedforward model.

use eframe::egui;
use egui_plot::{Legend, Line, Plot, PlotPoints, Points};

use super::panel::{Panel, PanelCx};
use super::plot::{export_menu, min_max_decimate};
use super::state::JobOwner;
use crate::hysteresis::BoucWenParams;
use crate::identify::{FitResult, FitSettings, InitialState, Method};
use crate::stage::Axis;
use crate::worker::messages::ClassSummary;
use crate::worker::{Command, FitProgress, Job, JobId};

/// The panel's state.
#[derive(Default)]
pub struct IdentificationPanel {
    /// Fit settings (method, seed, population, budget).
    pub settings: FitSettings,
    /// The running job, if any.
    pub job: Option<JobId>,
    /// Progress per generation of the current or last fit.
    pub history: Vec<FitProgress>,
    /// The last finished result.
    pub result: Option<FitResult>,
    /// How the last fit ended.
    pub outcome: String,
    /// The class comparison running, if any.
    pub comparing: Option<JobId>,
    /// The last class comparison, on the record it ran on.
    pub classes: Vec<ClassSummary>,
    /// The measured and model loops, decimated, and what they were drawn for (the sweep's
    /// version, the axis, the model): the model is simulated over the record only when
    /// one of those changes, not every frame.
    loops: Option<((u64, Axis, BoucWenParams), Loops)>,
}

/// The measured and the model loop, decimated.
type Loops = (Vec<[f64; 2]>, Vec<[f64; 2]>);

impl IdentificationPanel {
    /// Whether a fit is running.
    pub fn running(&self) -> bool {
        self.job.is_some()
    }
}

impl Panel for IdentificationPanel {
    fn ui(&mut self, ui: &mut egui::Ui, cx: &mut PanelCx<'_>) {
        draw(self, cx, ui);
    }
}

/// Draws the panel.
fn draw(p: &mut IdentificationPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    ui.heading("Identification");
    let have_data = cx.view.sweep.record_of_axis().is_some();
    ui.horizontal(|ui| {
        let s = &mut p.settings;
        egui::ComboBox::from_label("method")
            .selected_text(s.method.name())
            .show_ui(ui, |ui| {
                for m in Method::ALL {
                    ui.selectable_value(&mut s.method, m, m.name());
                }
            });
        let l = ui.label("population");
        ui.add(egui::DragValue::new(&mut s.population).range(4..=1000))
            .labelled_by(l.id);
        let l = ui.label("generations");
        ui.add(egui::DragValue::new(&mut s.stop.max_generations).range(1..=100_000))
            .labelled_by(l.id);
        let l = ui.label("seed");
        ui.add(egui::DragValue::new(&mut s.seed)).labelled_by(l.id);
        ui.checkbox(&mut s.refine, "refine (Levenberg–Marquardt)");
        ui.checkbox(&mut s.free.fit_x0, "fit x0");
        egui::ComboBox::from_label("initial state")
            .selected_text(s.free.initial.name())
            .show_ui(ui, |ui| {
                for i in InitialState::ALL {
                    ui.selectable_value(&mut s.free.initial, i, i.name());
                }
            })
            .response
            .on_hover_text(
                "free: the state at the first sample is searched (h0); rest: h = 0 (a virgin stack); conditioned: cycled over the record's range (SPEC §3)",
            );
        ui.checkbox(&mut s.strict_bounds, "strict bounds")
            .on_hover_text("keep the search box as a wall instead of widening a bound the best point ends on");
        if p.running() {
            if ui.button("Cancel").clicked()
                && let Some(id) = p.job
            {
                cx.send(Command::Cancel(id));
            }
        } else if ui
            .add_enabled(have_data, egui::Button::new("Start fit"))
            .clicked()
            && let Some((u, x)) = cx.view.sweep.record_of_axis()
        {
            let class = if p.settings.free.asymmetric {
                crate::identify::classes::HysteresisClass::AsymmetricBoucWen
            } else {
                crate::identify::classes::HysteresisClass::BoucWen
            };
            let spec = match crate::jobs::fit::FitSpec::new(
                u.to_vec(),
                x.to_vec(),
                class,
                p.settings.clone(),
            ) {
                Ok(spec) => spec,
                Err(e) => {
                    p.outcome = format!("cannot fit: {e}");
                    cx.view.log(p.outcome.clone());
                    return;
                }
            };
            let job = Job::Fit(Box::new(spec));
            p.history.clear();
            p.outcome = "running".into();
            // A new fit supersedes the one running: its events are dropped from now on.
            if let Some(old) = p.job.take() {
                cx.view.jobs.remove(old);
            }
            let id = cx.begin(JobOwner::Fit, job);
            p.job = Some(id);
        }
        let apply = p.result.as_ref().map(|r| r.params);
        if ui
            .add_enabled(apply.is_some(), egui::Button::new("Apply to session"))
            .clicked()
            && let Some(p) = apply
        {
            match cx.view.sweep.axis {
                Axis::X => cx.session.model.x = Some(p),
                Axis::Y => cx.session.model.y = Some(p),
            }
            if let (Some(x), Some(y)) = (cx.session.model.x, cx.session.model.y) {
                cx.send(Command::LoadModels([x, y]));
            }
            cx.view.status = format!(
                "applied the fit to the {} feedforward model",
                cx.view.sweep.axis.name().to_uppercase()
            );
        }
    });
    if !have_data {
        ui.label("Load or record a sweep in the Hysteresis panel first.");
    }
    classes_view(p, cx, ui, have_data);
    let budget = p.settings.stop.max_generations.max(1);
    let h = &p.history;
    let generation = h.last().map_or(0, |p| p.generation);
    ui.add(
        egui::ProgressBar::new(generation as f32 / budget as f32).text(format!(
            "generation {generation} / {budget} · {}",
            p.outcome
        )),
    );
    if let (false, Some(r)) = (p.running(), p.result.as_ref()) {
        let p = r.params;
        ui.label(format!(
            "result after refinement: RMSE {:.2} nm (global search {:.2} nm) · k {:.5} µm/V · α {:.5} µm/V · β {:.5} 1/V · γ {:.5} 1/V · n {:.2} · x0 {:.4} µm · h0 {:.4} µm ({})",
            r.rmse_um * 1e3,
            r.global_rmse_um * 1e3,
            p.k_um_per_v,
            p.alpha_um_per_v,
            p.beta_per_v,
            p.gamma_per_v,
            p.n,
            p.x0_um,
            r.h0_um,
            r.initial_state.name()
        ));
        if let Some(u) = &r.uncertainty {
            uncertainty_view(ui, u, &p, r.h0_um);
        }
        for w in &r.bound_warnings {
            ui.colored_label(ui.visuals().warn_fg_color, format!("search box: {w}"));
        }
    } else if let Some(last) = h.last() {
        ui.label(format!(
            "best {:.2} nm · mean {:.2} nm · diversity {:.4} · {} evaluations · k {:.5} α {:.5} β {:.5} γ {:.5}",
            last.best_cost * 1e3,
            last.mean_cost * 1e3,
            last.diversity,
            last.evaluations,
            last.best.k_um_per_v,
            last.best.alpha_um_per_v,
            last.best.beta_per_v,
            last.best.gamma_per_v
        ));
    }
    let gens: Vec<f64> = h.iter().map(|p| p.generation as f64).collect();
    let log = |f: &dyn Fn(&FitProgress) -> f64| -> Vec<[f64; 2]> {
        h.iter()
            .zip(&gens)
            .map(|(p, g)| [*g, f(p).max(1e-12).log10()])
            .collect()
    };
    let best = log(&|p| p.best_cost);
    let mean = log(&|p| p.mean_cost);
    let diversity: Vec<[f64; 2]> = h
        .iter()
        .zip(&gens)
        .map(|(p, g)| [*g, p.diversity])
        .collect();
    let trace = |f: &dyn Fn(&BoucWenParams) -> f64| -> Vec<[f64; 2]> {
        let first = h.first().map_or(1.0, |p| f(&p.best).abs().max(1e-12));
        h.iter()
            .zip(&gens)
            .map(|(p, g)| [*g, f(&p.best) / first])
            .collect()
    };
    let population: Vec<[f64; 2]> = h
        .last()
        .map(|p| p.population_alpha_beta.clone())
        .unwrap_or_default();
    let sweep = &cx.view.sweep;
    // Before any fit, the session's model is drawn over the sweep.
    let session_model = match sweep.axis {
        Axis::X => cx.session.model.x,
        Axis::Y => cx.session.model.y,
    };
    // While a fit runs, its best so far; once done, the refined result from the state it
    // found at the first sample (the others from the conditioned one).
    let finished = p
        .result
        .as_ref()
        .filter(|_| !p.running())
        .map(|r| (r.params, Some(r.h0_um)));
    let model = finished
        .or(h.last().map(|p| (p.best, None)))
        .or(session_model.map(|m| (m, None)));
    let key = model.map(|(m, _)| (sweep.version, sweep.axis, m));
    if key.is_some() && p.loops.as_ref().map(|(k, _)| *k) != key {
        p.loops = key.zip(model).and_then(|(k, (m, h0))| {
            let (u, x) = sweep.record_of_axis()?;
            let mut xm = vec![0.0; u.len()];
            let h0 = h0.unwrap_or_else(|| crate::identify::synth::conditioned_start(&m, u));
            m.simulate_into(u, h0, &mut xm);
            Some((
                k,
                (min_max_decimate(u, x, 1500), min_max_decimate(u, &xm, 1500)),
            ))
        });
    }
    let model_loop: Option<Loops> = match (&p.loops, key) {
        (Some((k, loops)), Some(want)) if *k == want => Some(loops.clone()),
        _ => None,
    };
    let height = ((ui.available_height() - 20.0) / 2.0).max(150.0);
    let meta = cx.export_metadata();
    let sink = cx.view.export.clone();
    let lines = |p: &mut egui_plot::PlotUi<'_>, series: &[(&str, Vec<[f64; 2]>)]| {
        for (name, pts) in series {
            p.line(Line::new(*name, PlotPoints::new(pts.clone())));
        }
    };
    let cost = vec![
        ("log10 best RMSE [µm]", best),
        ("log10 mean RMSE [µm]", mean),
    ];
    let params = vec![
        ("k / k0", trace(&|b| b.k_um_per_v)),
        ("α / α0", trace(&|b| b.alpha_um_per_v)),
        ("β / β0", trace(&|b| b.beta_per_v)),
        ("γ / γ0", trace(&|b| b.gamma_per_v)),
    ];
    let div = vec![("diversity", diversity)];
    let pop = vec![("population (α, β)", population)];
    let fit_loop: Vec<(&str, Vec<[f64; 2]>)> = match model_loop {
        Some((measured, model)) => {
            let name = if h.is_empty() && p.result.is_none() {
                "session model"
            } else {
                "best model"
            };
            vec![("measured", measured), (name, model)]
        }
        None => Vec::new(),
    };
    ui.columns(3, |cols| {
        let r = Plot::new("fit_cost")
            .height(height)
            .legend(Legend::default())
            .x_axis_label("generation")
            .y_axis_label("RMSE [µm]")
            .y_axis_formatter(|m, _| {
                let v = 10f64.powf(m.value);
                if (0.01..1000.0).contains(&v) {
                    format!("{v:.3}")
                } else {
                    format!("{v:.2e}")
                }
            })
            .show(&mut cols[0], |p| lines(p, &cost));
        export_menu(&r, "fit_cost", &meta, &cost, &sink);
        let r = Plot::new("fit_params")
            .height(height)
            .legend(Legend::default())
            .x_axis_label("generation")
            .y_axis_label("best / first")
            .show(&mut cols[1], |p| lines(p, &params));
        export_menu(&r, "fit_params", &meta, &params, &sink);
        let r = Plot::new("fit_diversity")
            .height(height)
            .x_axis_label("generation")
            .y_axis_label("diversity")
            .show(&mut cols[2], |p| lines(p, &div));
        export_menu(&r, "fit_diversity", &meta, &div, &sink);
    });
    ui.columns(2, |cols| {
        let r = Plot::new("fit_population")
            .height(height)
            .x_axis_label("α [µm/V]")
            .y_axis_label("β [1/V]")
            .show(&mut cols[0], |p| {
                for (name, pts) in &pop {
                    p.points(Points::new(*name, PlotPoints::new(pts.clone())).radius(2.5));
                }
            });
        export_menu(&r, "fit_population", &meta, &pop, &sink);
        let r = Plot::new("fit_loop")
            .height(height)
            .legend(Legend::default())
            .x_axis_label("voltage [V]")
            .y_axis_label("displacement [µm]")
            .show(&mut cols[1], |p| lines(p, &fit_loop));
        export_menu(&r, "fit_loop", &meta, &fit_loop, &sink);
    });
}

/// Each searched parameter with its standard error, and what the record cannot tell
/// apart (the fit's identifiability flag).
fn uncertainty_view(
    ui: &mut egui::Ui,
    u: &crate::identify::Uncertainty,
    p: &BoucWenParams,
    h0_um: f64,
) {
    let value = |name: &str| match name {
        "k" => p.k_um_per_v,
        "alpha" => p.alpha_um_per_v,
        "beta" => p.beta_per_v,
        "gamma" => p.gamma_per_v,
        "n" => p.n,
        "h0" => h0_um,
        _ => p.x0_um,
    };
    let text: Vec<String> = u
        .names
        .iter()
        .zip(&u.std_err)
        .map(|(n, se)| format!("{n} {:.5} ± {se:.2e}", value(n)))
        .collect();
    ui.label(format!(
        "standard errors (residual σ {:.2} nm, allowing for its correlation: {:.0} effective samples, Bartlett lag {}): {}",
        u.sigma_um * 1e3,
        u.effective_samples,
        u.hac_lag,
        text.join(" · ")
    ));
    if u.identifiable {
        ui.label("every parameter is determined by this record");
    } else {
        for w in &u.warnings {
            ui.colored_label(ui.visuals().warn_fg_color, format!("not identifiable: {w}"));
        }
    }
}

/// The hysteresis classes side by side on the loaded record: RMSE, parameter count and
/// fit time, with "Use for feedforward" to store a class in the session.
fn classes_view(
    p: &mut IdentificationPanel,
    cx: &mut PanelCx<'_>,
    ui: &mut egui::Ui,
    have_data: bool,
) {
    ui.horizontal(|ui| {
        if p.comparing.is_some() {
            ui.spinner();
            ui.label("fitting every class…");
            if ui.button("Cancel comparison").clicked()
                && let Some(id) = p.comparing
            {
                cx.send(Command::Cancel(id));
            }
        } else if ui
            .add_enabled(have_data, egui::Button::new("Compare classes"))
            .on_hover_text("fit Bouc–Wen, asymmetric Bouc–Wen and Prandtl–Ishlinskii to this record with the settings above")
            .clicked()
            && let Some((u, x)) = cx.view.sweep.record_of_axis()
        {
            let job = Job::CompareClasses {
                voltage_v: u.to_vec(),
                displacement_um: x.to_vec(),
                settings: p.settings.clone(),
            };
            p.classes.clear();
            p.comparing = Some(cx.begin(JobOwner::Classes, job));
        }
        let active = cx.session.model.class;
        ui.label(format!("feedforward class in the session: {}", active.name()));
    });
    if p.classes.is_empty() {
        return;
    }
    let base = p
        .classes
        .iter()
        .find(|c| c.class == crate::hysteresis::class::HysteresisClass::BoucWen)
        .map_or(f64::NAN, |c| c.rmse_um);
    let mut chosen = None;
    egui::Grid::new("class_comparison")
        .striped(true)
        .num_columns(6)
        .show(ui, |ui| {
            for h in ["class", "RMSE [nm]", "vs Bouc–Wen", "parameters", "fit time [ms]", ""] {
                ui.strong(h);
            }
            ui.end_row();
            for c in &p.classes {
                ui.label(c.class.name());
                ui.label(format!("{:.2}", c.rmse_um * 1e3));
                ui.label(format!("{:+.0} %", 100.0 * (c.rmse_um / base - 1.0)));
                ui.label(c.parameter_count.to_string());
                ui.label(format!("{:.0}", c.wall_s * 1e3));
                if ui
                    .button("Use for feedforward")
                    .on_hover_text("store this class's model for this axis in the session; the feedforward inverts it")
                    .clicked()
                {
                    chosen = Some(c.clone());
                }
                ui.end_row();
            }
        });
    if let Some(c) = chosen {
        let axis = cx.view.sweep.axis;
        let m = &mut cx.session.model;
        match axis {
            Axis::X => m.x_class = c.model.clone(),
            Axis::Y => m.y_class = c.model.clone(),
        }
        m.class = c.class;
        let models = m.class_models();
        cx.send(Command::LoadClassModels(Box::new(models)));
        cx.view.status = format!(
            "the {} feedforward now inverts the {} model",
            axis.name().to_uppercase(),
            c.class.name()
        );
    }
}
