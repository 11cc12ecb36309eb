//! The tracking panel's run views: the x–y and error plots of a run, the figures table,
//! and the A/B comparison.

use super::*;

/// Desired and actual paths in the plane, thinned.
pub(super) fn xy_series(trace: &[Sample]) -> Vec<(&'static str, Vec<[f64; 2]>)> {
    vec![
        ("desired", thin(trace).map(|s| s.reference_um).collect()),
        ("actual", thin(trace).map(|s| s.measured_um).collect()),
    ]
}

pub(super) fn xy_plot(ui: &mut egui::Ui, id: &str, series: &SeriesCache<TraceKey>, height: f32) {
    Plot::new(id)
        .data_aspect(1.0)
        .height(height)
        .legend(Legend::default())
        .x_axis_label("x [µm]")
        .y_axis_label("y [µm]")
        .show(ui, |p| series.draw(p));
}

/// At most ~4000 evenly spaced samples of a trace.
pub(super) fn thin(trace: &[Sample]) -> impl Iterator<Item = &Sample> {
    trace.iter().step_by(trace.len().div_ceil(4000).max(1))
}

/// The tracking error of each axis against time, decimated.
pub(super) fn error_series(trace: &[Sample]) -> Vec<(&'static str, Vec<[f64; 2]>)> {
    let t: Vec<f64> = trace.iter().map(|s| s.t_s).collect();
    let ex: Vec<f64> = trace.iter().map(|s| s.error_um[0]).collect();
    let ey: Vec<f64> = trace.iter().map(|s| s.error_um[1]).collect();
    vec![
        ("error x", min_max_decimate(&t, &ex, 800)),
        ("error y", min_max_decimate(&t, &ey, 800)),
    ]
}

pub(super) fn error_plot(ui: &mut egui::Ui, series: &SeriesCache<TraceKey>) {
    Plot::new("tracking_error")
        .height(220.0)
        .legend(Legend::default())
        .x_axis_label("t [s]")
        .y_axis_label("error [µm]")
        .show(ui, |p| series.draw(p));
}

pub(super) fn metrics_table(ui: &mut egui::Ui, results: &[TrackResult]) {
    egui::Grid::new("tracking_metrics")
        .num_columns(7)
        .striped(true)
        .show(ui, |ui| {
            for h in [
                "controller",
                "max X [µm]",
                "max Y [µm]",
                "RMS X [µm]",
                "RMS Y [µm]",
                "% of range",
                "radial max [µm]",
            ] {
                ui.strong(h);
            }
            ui.end_row();
            for r in results {
                let m = &r.metrics;
                ui.label(r.mode.name());
                ui.label(format!("{:.3}", m.max_err_x_um));
                ui.label(format!("{:.3}", m.max_err_y_um));
                ui.label(format!("{:.3}", m.rms_err_x_um));
                ui.label(format!("{:.3}", m.rms_err_y_um));
                ui.label(format!("{:.2}", m.err_pct_x.max(m.err_pct_y)));
                ui.label(
                    m.radial_max_um
                        .map_or("—".to_owned(), |r| format!("{r:.3}")),
                );
                ui.end_row();
            }
        });
}

pub(super) fn ab_view(p: &mut TrackingPanel, ui: &mut egui::Ui) {
    ui.label(if p.ab_running() {
        format!(
            "A/B: {} of {} done, running {}",
            p.ab.len(),
            AB_MODES.len(),
            p.ab_queue.front().map_or("", |m| m.name())
        )
    } else {
        "A/B: the same trajectory under each controller, each from rest".to_owned()
    });
    for i in 0..AB_MODES.len() {
        let (trace, key): (&[Sample], TraceKey) = match p.ab.get(i) {
            Some(r) => (&r.trace, TraceKey::Finished(Arc::as_ptr(&r.trace) as usize)),
            None if p.ab.len() == i => (&p.live, TraceKey::Live(p.live.len())),
            None => (&[], TraceKey::Live(0)),
        };
        p.ab_caches[i].update(key, || xy_series(trace));
    }
    let caches = &p.ab_caches;
    ui.columns(AB_MODES.len(), |cols| {
        for (i, col) in cols.iter_mut().enumerate() {
            col.strong(AB_MODES[i].name());
            xy_plot(col, &format!("ab_xy_{i}"), &caches[i], 260.0);
        }
    });
    ui.separator();
    metrics_table(ui, &p.ab);
    if !p.ab_running() && ui.button("Back to single runs").clicked() {
        p.ab.clear();
    }
}
