//! The tuning panel's plots: live step and error traces, the loop's Bode plot (measured
//! points over the plant model, with the controller and the open loop), and the predicted
//! margins.

use super::*;

/// A tick label of a log-frequency axis (the axis holds log10 f), in Hz.
pub(super) fn log_freq_label(
    mark: egui_plot::GridMark,
    _range: &std::ops::RangeInclusive<f64>,
) -> String {
    let f = 10f64.powf(mark.value);
    if f < 1.0 {
        format!("{f:.1}")
    } else {
        format!("{f:.0}")
    }
}

/// The lowest frequency the frequency plots show, Hz.
pub(super) const PLOT_LOW_HZ: f64 = 0.1;

pub(super) fn plots(p: &mut TuningPanel, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    plant_controls(p, cx, ui);
    let axis = p.axis;
    // The loop analysis reads the plant measured on the stage (the session's `plant`),
    // never the simulated stage's configuration.
    let Some(plant) = cx.session.plant.as_ref().map(|p| p.axis(axis).clone()) else {
        ui.label(
            "No measured plant in this session, so there are no margins or Bode plot to show. \
             Measure it on the stage with \"Measure plant\" above (or \
             `piezo-workbench experiment sweep --save-session FILE`).",
        );
        return;
    };
    let control = cx.session.control.clone();
    let a = p.analysis(&control, &plant, axis);
    let measured = &plant.measured;
    let meas_db: Vec<[f64; 2]> = (0..measured.len())
        .filter(|&i| measured.freq_hz[i] > 0.0)
        .map(|i| {
            [
                measured.freq_hz[i].log10(),
                20.0 * measured.magnitude_um_per_v[i].max(1e-12).log10(),
            ]
        })
        .collect();
    // Unwrapped like the model's phase, so the two lie on each other past −180°.
    let mut prev_deg = 0.0;
    let meas_phase: Vec<[f64; 2]> = (0..measured.len())
        .filter(|&i| measured.freq_hz[i] > 0.0)
        .map(|i| {
            let mut p = measured.phase_deg[i];
            while p - prev_deg > 180.0 {
                p -= 360.0;
            }
            while p - prev_deg < -180.0 {
                p += 360.0;
            }
            prev_deg = p;
            [measured.freq_hz[i].log10(), p]
        })
        .collect();
    // The analysis starts at 1 mHz for its Nyquist count; the plots start at 0.1 Hz.
    let lo = a
        .freq_hz
        .iter()
        .position(|f| *f >= PLOT_LOW_HZ)
        .unwrap_or(0);
    let model_resp: Vec<(f64, (f64, f64))> = a.freq_hz[lo..]
        .iter()
        .map(|&f| (f, plant.response(f)))
        .collect();
    let model_db: Vec<[f64; 2]> = model_resp
        .iter()
        .map(|(f, g)| [f.log10(), 20.0 * g.0.hypot(g.1).max(1e-12).log10()])
        .collect();
    let mut prev = 0.0;
    let model_phase: Vec<[f64; 2]> = model_resp
        .iter()
        .map(|(f, g)| {
            let mut p = g.1.atan2(g.0).to_degrees();
            while p - prev > 180.0 {
                p -= 360.0;
            }
            while p - prev < -180.0 {
                p += 360.0;
            }
            prev = p;
            [f.log10(), p]
        })
        .collect();
    ui.label(format!(
        "Plant measured {} on {}: {} modes, fit error {:.2} dB rms, points {:.1}–{:.0} Hz (the model beyond is extrapolated)",
        cx.session
            .plant
            .as_ref()
            .map_or("", |p| p.provenance.measured_at_utc.as_str()),
        cx.session
            .plant
            .as_ref()
            .map_or("", |p| p.provenance.stage.as_str()),
        plant.modes.len(),
        plant.fit_rms_db,
        measured.freq_hz.first().copied().unwrap_or(0.0),
        measured.freq_hz.last().copied().unwrap_or(0.0)
    ));
    ui.label(format!(
        "Reference to output: gain margin {:.1} dB, phase margin {:.1}°, crossover {:.1} Hz, bandwidth {:.1} Hz{}",
        a.figures.gain_margin_db,
        a.figures.phase_margin_deg,
        a.figures.crossover_hz,
        a.figures.bandwidth_hz,
        if a.figures.stable {
            ""
        } else {
            " — UNSTABLE"
        }
    ));
    let m = &a.figures.plant_input;
    ui.label(format!(
        "At the plant input (L = K_y·G): gain margin {:.1} dB, phase margin {:.1}°, Ms {:.2} dB, disk margin {:.2} (±{:.1} dB, ±{:.1}° together)",
        m.gain_margin_db,
        m.phase_margin_deg,
        m.ms_db,
        m.disk_margin,
        m.disk_gain_margin_db,
        m.disk_phase_margin_deg
    ))
    .on_hover_text(
        "The loop the amplifier and the stage close, broken at the plant input with everything else closed (Skogestad & Postlethwaite §2.4); the disk margin is the balanced one, 2/max|S − T| (Seiler, Packard & Gahinet 2020)",
    );
    let log_f: Vec<f64> = a.freq_hz[lo..].iter().map(|f| f.log10()).collect();
    let height = (ui.available_height() / 6.0).max(70.0);
    structure::ts_plot(p, &a, ui, height);
    let formatter = log_freq_label;
    Plot::new("bode_mag")
        .height(height)
        .x_axis_formatter(formatter)
        .y_axis_label("dB")
        // The resonance is on the right, the low-frequency plateau high: the bottom
        // left is free for the legend.
        .legend(Legend::default().position(egui_plot::Corner::LeftBottom))
        .show(ui, |p| {
            p.line(Line::new("plant model", PlotPoints::new(model_db.clone())));
            p.line(Line::new(
                "|L| = |K_y·G| at the plant input (model)",
                PlotPoints::new(
                    log_f
                        .iter()
                        .zip(&a.magnitude_db[lo..])
                        .map(|(x, y)| [*x, *y])
                        .collect(),
                ),
            ));
            // Measured over predicted: the points on top.
            p.points(
                egui_plot::Points::new("plant measured [dB µm/V]", meas_db.clone()).radius(2.0),
            );
        });
    Plot::new("bode_phase")
        .height(height)
        .x_axis_formatter(formatter)
        .x_axis_label("f [Hz]")
        .y_axis_label("phase [deg]")
        // The resonance is on the right, the low-frequency plateau high: the bottom
        // left is free for the legend.
        .legend(Legend::default().position(egui_plot::Corner::LeftBottom))
        .show(ui, |p| {
            p.line(Line::new(
                "plant model",
                PlotPoints::new(model_phase.clone()),
            ));
            p.line(Line::new(
                "phase of L at the plant input (model)",
                PlotPoints::new(
                    log_f
                        .iter()
                        .zip(&a.phase_deg[lo..])
                        .map(|(x, y)| [*x, *y])
                        .collect(),
                ),
            ));
            p.points(egui_plot::Points::new("plant measured", meas_phase.clone()).radius(2.0));
        });
    let k = if axis == Axis::X { 0 } else { 1 };
    let buckets = 800;
    // The step plot: the last step test alone, not older telemetry.
    if let Some(trace) = &p.step_trace {
        let t: Vec<f64> = trace.iter().map(|s| s.t_s).collect();
        let col = |f: &dyn Fn(&Sample) -> f64| trace.iter().map(f).collect::<Vec<f64>>();
        let reference = min_max_decimate(&t, &col(&|s| s.reference_um[k]), buckets);
        let position = min_max_decimate(&t, &col(&|s| s.measured_um[k]), buckets);
        ui.label("Last step test");
        Plot::new("tuning_step")
            .height(height)
            .legend(Legend::default().position(egui_plot::Corner::RightBottom))
            .y_axis_label("µm")
            .show(ui, |pl| {
                pl.line(Line::new("reference", PlotPoints::new(reference)));
                pl.line(Line::new("position", PlotPoints::new(position)));
                // The tuner's prediction on the measured plant, on the path's clock.
                if let Some(pred) = &p.step_predicted {
                    let t0 = trace.first().map_or(0.0, |s| s.t_s);
                    let shifted: Vec<[f64; 2]> =
                        pred[k].trace.iter().map(|q| [t0 + q[0], q[1]]).collect();
                    pl.line(Line::new("predicted (tuner)", PlotPoints::new(shifted)));
                }
            });
    }
    // Live plots.
    let live = &p.live;
    let t: Vec<f64> = live.iter().map(|s| s.t_s).collect();
    let col = |f: &dyn Fn(&Sample) -> f64| live.iter().map(f).collect::<Vec<f64>>();
    let position = min_max_decimate(&t, &col(&|s| s.measured_um[k]), buckets);
    let reference = min_max_decimate(&t, &col(&|s| s.reference_um[k]), buckets);
    let error = min_max_decimate(&t, &col(&|s| s.error_um[k]), buckets);
    let voltage = min_max_decimate(&t, &col(&|s| s.voltage_v[k]), buckets);
    Plot::new("tuning_live_position")
        .height(height)
        .legend(Legend::default())
        .y_axis_label("µm (live)")
        .show(ui, |p| {
            p.line(Line::new("reference", PlotPoints::new(reference)));
            p.line(Line::new("position", PlotPoints::new(position)));
        });
    Plot::new("tuning_live_error")
        .height(height)
        .legend(Legend::default())
        .y_axis_label("µm / V")
        .x_axis_label("t [s]")
        .show(ui, |p| {
            p.line(Line::new("error [µm]", PlotPoints::new(error)));
            p.line(Line::new(
                "voltage / 10 [V]",
                PlotPoints::new(
                    voltage
                        .iter()
                        .map(|v| [v[0], v[1] / 10.0])
                        .collect::<Vec<_>>(),
                ),
            ));
        });
}
