//! The tracking panel's airborne section: the preset's knobs (labelled synthetic) and
//! the run's residual, its spectrum and the bound.

use super::*;

/// The airborne preset's knobs, labelled synthetic.
pub(super) fn airborne_knobs(
    c: &mut AirborneConfig,
    predictor: &mut crate::control::airborne::PredictorKind,
    ui: &mut egui::Ui,
) {
    ui.label(
        "Airborne image shift: a SYNTHETIC preset (not a flight record). The stage sees it only through a gyro with latency, so it can be neither previewed nor learned.",
    );
    let knob = |ui: &mut egui::Ui,
                name: &str,
                v: &mut f64,
                range: std::ops::RangeInclusive<f64>,
                speed: f64,
                suffix: &str| {
        let label = ui.label(name);
        ui.add(
            egui::DragValue::new(v)
                .range(range)
                .speed(speed)
                .suffix(suffix.to_owned()),
        )
        .labelled_by(label.id);
    };
    ui.horizontal_wrapped(|ui| {
        let label = ui.label("Seed");
        ui.add(egui::DragValue::new(&mut c.seed))
            .labelled_by(label.id);
        knob(ui, "Duration", &mut c.duration_s, 0.5..=60.0, 0.1, " s");
        knob(ui, "Drift", &mut c.drift_um, 0.0..=25.0, 0.1, " µm");
        knob(ui, "at", &mut c.drift_hz, 0.01..=5.0, 0.01, " Hz");
        knob(ui, "Rotor", &mut c.rotor_um, 0.0..=10.0, 0.05, " µm");
        knob(ui, "at", &mut c.rotor_hz, 1.0..=200.0, 0.1, " Hz");
        knob(
            ui,
            "2nd harmonic share",
            &mut c.rotor_harmonics[0],
            0.0..=1.0,
            0.01,
            "",
        );
        knob(
            ui,
            "3rd harmonic share",
            &mut c.rotor_harmonics[1],
            0.0..=1.0,
            0.01,
            "",
        );
    });
    ui.horizontal_wrapped(|ui| {
        knob(ui, "Line", &mut c.line_um, 0.0..=5.0, 0.01, " µm");
        knob(ui, "at", &mut c.line_hz, 1.0..=1000.0, 0.5, " Hz");
        knob(
            ui,
            "Random",
            &mut c.random_rms_um,
            0.0..=2.0,
            0.005,
            " µm rms",
        );
        knob(
            ui,
            "from",
            &mut c.random_band_hz[0],
            0.1..=1000.0,
            0.5,
            " Hz",
        );
        knob(ui, "to", &mut c.random_band_hz[1], 1.0..=2000.0, 1.0, " Hz");
        let mut latency_ms = c.latency_s * 1e3;
        knob(ui, "Gyro latency", &mut latency_ms, 0.0..=20.0, 0.01, " ms");
        c.latency_s = latency_ms * 1e-3;
        knob(
            ui,
            "Gyro noise",
            &mut c.gyro_noise_um,
            1e-4..=1.0,
            0.0005,
            " µm rms",
        );
        knob(ui, "Pixel pitch", &mut c.pixel_um, 0.1..=50.0, 0.1, " µm");
    });
    ui.horizontal_wrapped(|ui| {
        knob(
            ui,
            "Rotor wander",
            &mut c.rotor_wander_pct,
            0.0..=20.0,
            0.1,
            " %",
        );
        knob(
            ui,
            "Line drift",
            &mut c.line_drift_pct,
            0.0..=20.0,
            0.1,
            " %",
        );
        knob(ui, "Gust", &mut c.gust_factor, 0.0..=10.0, 0.05, "×");
        if ui
            .button("Stationary")
            .on_hover_text("no rotor wander, no line drift, no gust")
            .clicked()
        {
            *c = c.stationary();
        }
        use crate::choice::Choice;
        use crate::control::airborne::PredictorKind;
        let label = ui.label("Predictor");
        egui::ComboBox::from_id_salt("airborne_predictor")
            .selected_text(predictor.name())
            .show_ui(ui, |ui| {
                for k in PredictorKind::ALL {
                    ui.selectable_value(predictor, *k, k.name())
                        .on_hover_text(k.help());
                }
            })
            .response
            .labelled_by(label.id);
    });
    if c.random_band_hz[1] < c.random_band_hz[0] {
        c.random_band_hz[1] = c.random_band_hz[0];
    }
}

/// The airborne view: the figures, the residual and the bound against time (with the
/// ±0.1 px lines), and their spectra (the measured residual over the bound: what the
/// stage adds to what the latency costs).
pub(super) fn airborne_view(p: &TrackingPanel, ui: &mut egui::Ui) {
    let Some(r) = &p.airborne else {
        ui.label("no airborne run yet: Run starts one");
        return;
    };
    let f = &r.figures;
    let pixel = p.air.pixel_um;
    ui.horizontal_wrapped(|ui| {
        ui.strong("Airborne (synthetic)");
        ui.label(format!(
            "residual {:.3} µm rms ({:.4} px), {:.3} µm peak; bound {:.3} µm rms ({:.2}x); above 0.1 px {:.2} % of the time",
            f.residual_rms_um,
            f.residual_px_rms,
            f.residual_peak_um,
            f.bound_rms_um,
            f.residual_rms_um / f.bound_rms_um.max(1e-12),
            f.above_tenth_px_pct
        ));
        if let Some(l) = r.penalty_weight {
            ui.label(format!("predictor penalty {l}"));
        }
    });
    {
        use crate::choice::Choice;
        ui.horizontal_wrapped(|ui| {
            ui.label(format!("predictor: {}", f.predictor.name()));
            if let Some(o) = f.oracle_rms_um {
                ui.label(format!(
                    "the oracle's, same run: {o:.3} µm rms (learned / oracle {:.2})",
                    f.residual_rms_um / o.max(1e-12)
                ));
            }
            if let Some(c) = f.convergence_s {
                ui.label(format!("converged in {c:.2} s"));
            }
        });
    }
    for n in &r.notes {
        ui.colored_label(ui.visuals().warn_fg_color, n);
    }
    ui.columns(2, |cols| {
        let t: Vec<f64> = r.trace.iter().map(|v| v[0]).collect();
        let col = |i: usize| -> Vec<f64> { r.trace.iter().map(|v| v[i]).collect() };
        let (rx, ry, bx) = (col(1), col(2), col(3));
        let (t0, t1) = (
            t.first().copied().unwrap_or(0.0),
            t.last().copied().unwrap_or(1.0),
        );
        Plot::new("airborne_residual")
            .height(300.0)
            .legend(Legend::default())
            .x_axis_label("t after the ramp-in [s]")
            .y_axis_label("residual [µm]")
            .show(&mut cols[0], |plot| {
                for (name, v) in [
                    ("residual x", &rx),
                    ("residual y", &ry),
                    ("bound x (perfect stage)", &bx),
                ] {
                    plot.line(egui_plot::Line::new(
                        name,
                        egui_plot::PlotPoints::new(min_max_decimate(&t, v, 1500)),
                    ));
                }
                if !r.oracle_trace.is_empty() {
                    let to: Vec<f64> = r.oracle_trace.iter().map(|v| v[0]).collect();
                    let ox: Vec<f64> = r.oracle_trace.iter().map(|v| v[1]).collect();
                    plot.line(egui_plot::Line::new(
                        "residual x, oracle predictor",
                        egui_plot::PlotPoints::new(min_max_decimate(&to, &ox, 1500)),
                    ));
                }
                for sign in [1.0, -1.0] {
                    let y = sign * 0.1 * pixel;
                    plot.line(
                        egui_plot::Line::new(
                            "0.1 px",
                            egui_plot::PlotPoints::new(vec![[t0, y], [t1, y]]),
                        )
                        .style(egui_plot::LineStyle::dashed_loose()),
                    );
                }
            });
        let log = |v: f64| v.max(1e-6).log10();
        let stage: Vec<[f64; 2]> = r
            .spectrum
            .iter()
            .map(|b| [log(b.freq_hz), log(b.stage_um)])
            .collect();
        let bound: Vec<[f64; 2]> = r
            .spectrum
            .iter()
            .map(|b| [log(b.freq_hz), log(b.bound_um)])
            .collect();
        Plot::new("airborne_spectrum")
            .height(300.0)
            .legend(Legend::default())
            .x_axis_label("frequency [Hz] (log)")
            .y_axis_label("rms per band [µm] (log)")
            .x_axis_formatter(|m, _| decade_label(m.value))
            .y_axis_formatter(|m, _| decade_label(m.value))
            .show(&mut cols[1], |plot| {
                plot.line(egui_plot::Line::new(
                    "residual (measured)",
                    egui_plot::PlotPoints::new(stage),
                ));
                plot.line(egui_plot::Line::new(
                    "bound (perfect stage)",
                    egui_plot::PlotPoints::new(bound),
                ));
            });
    });
    if !r.lines.is_empty() {
        lines_view(&r.lines, ui);
    }
}

/// The learned predictor's lines against time: each design's peaks (X and Y), so the
/// user sees the rotor wander and the structural line drift as it found them.
fn lines_view(lines: &[crate::control::airborne::LineEstimate], ui: &mut egui::Ui) {
    let points = |axis: usize| -> Vec<[f64; 2]> {
        lines
            .iter()
            .flat_map(|l| l.lines_hz[axis].iter().map(move |f| [l.t_s, *f]))
            .collect()
    };
    Plot::new("airborne_lines")
        .height(200.0)
        .legend(Legend::default())
        .x_axis_label("t from the run's start [s]")
        .y_axis_label("line found by the learned predictor [Hz]")
        .show(ui, |plot| {
            for (name, axis) in [("lines x", 0), ("lines y", 1)] {
                plot.points(
                    egui_plot::Points::new(name, egui_plot::PlotPoints::new(points(axis)))
                        .radius(2.0),
                );
            }
        });
}

/// A log axis's label: the value at each whole decade (`2` → `100`), nothing between.
pub(super) fn decade_label(log10: f64) -> String {
    let k = log10.round();
    if (log10 - k).abs() > 1e-6 {
        return String::new();
    }
    format!("{}", 10f64.powi(k as i32))
}
