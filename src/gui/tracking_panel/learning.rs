//! The tracking panel's learning view: each trial's figures as the learning runs.

use super::*;

/// The learning view: each trial's error against its number on a log axis, and the
/// learned correction of each stack's displacement against time.
pub(super) fn learning_view(p: &TrackingPanel, ui: &mut egui::Ui) {
    let (trials, of, table) = match (&p.learning, &p.learned) {
        (Some(l), _) => (l.trials.as_slice(), l.of, None),
        (None, Some(t)) => (t.iterations.as_slice(), t.iterations.len(), Some(t)),
        (None, None) => return,
    };
    ui.horizontal(|ui| {
        ui.strong("Learning (ILC)");
        match (trials.first(), trials.last()) {
            (Some(first), Some(last)) => ui.label(format!(
                "trial {} of {}: rms {:.4} µm (first {:.4} µm, {:.0} times lower), max {:.4} µm",
                trials.len(),
                of,
                last.e_rms_um,
                first.e_rms_um,
                first.e_rms_um / last.e_rms_um.max(1e-12),
                last.e_max_um
            )),
            _ => ui.label(format!("running the first of {of} trials")),
        };
        if table.is_some() {
            ui.label(if p.replaying {
                "the last run replayed this table"
            } else {
                "Run replays it on this trajectory and controller"
            });
        }
    });
    ui.columns(2, |cols| {
        let rms: Vec<[f64; 2]> = trials
            .iter()
            .enumerate()
            .map(|(i, t)| [i as f64, t.e_rms_um.max(1e-6).log10()])
            .collect();
        let max: Vec<[f64; 2]> = trials
            .iter()
            .enumerate()
            .map(|(i, t)| [i as f64, t.e_max_um.max(1e-6).log10()])
            .collect();
        Plot::new("ilc_error")
            .height(180.0)
            .legend(Legend::default())
            .x_axis_label("trial")
            .y_axis_label("error [µm] (log)")
            .y_axis_formatter(|m, _| decade_label(m.value))
            .show(&mut cols[0], |plot| {
                plot.line(egui_plot::Line::new("rms", egui_plot::PlotPoints::new(rms)));
                plot.line(egui_plot::Line::new("max", egui_plot::PlotPoints::new(max)));
            });
        if let Some(t) = table {
            let dt = 1.0 / t.control_rate_hz;
            let series = |v: &[f64]| -> egui_plot::PlotPoints<'static> {
                let t: Vec<f64> = (0..v.len()).map(|k| k as f64 * dt).collect();
                egui_plot::PlotPoints::new(min_max_decimate(&t, v, 2000))
            };
            Plot::new("ilc_correction")
                .height(180.0)
                .legend(Legend::default())
                .x_axis_label("t, s")
                .y_axis_label("learned correction, µm")
                .show(&mut cols[1], |plot| {
                    plot.line(egui_plot::Line::new("X", series(&t.correction_x_um)));
                    plot.line(egui_plot::Line::new("Y", series(&t.correction_y_um)));
                });
        } else {
            cols[1].label("The learned correction appears when learning ends.");
        }
    });
}
