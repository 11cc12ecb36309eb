//! The GUI's bench hook: frame times per panel with full buffers, headless (what
//! `piezo-workbench bench` reports as `gui_frame_ms`). The synthetic fills live here, not
//! on the panels' types.

use std::collections::{BTreeMap, VecDeque};
use std::time::Instant;

use eframe::egui;

use super::{PanelKind, TelemetryStrip, WorkbenchApp};
use crate::control::Sample;
use crate::hysteresis::BoucWenParams;
use crate::identify::synth::reference_sweep;
use crate::sweep::{AxisRecord, Sweep};
use crate::worker::FitProgress;

/// Fills the strip with `seconds` of a 1 Hz circle at `rate_hz`.
pub fn fill_strip(strip: &mut TelemetryStrip, seconds: f64, rate_hz: f64) {
    let n = (seconds * rate_hz) as usize;
    for i in 0..n {
        let t = i as f64 / rate_hz;
        let a = std::f64::consts::TAU * t;
        strip.push_sample(
            t,
            [
                27.0 + 20.0 * a.cos(),
                27.0 + 20.0 * a.sin(),
                27.0 + 20.0 * a.cos(),
                30.0 + 20.0 * a.cos(),
            ],
        );
    }
}

/// Fills the tuning panel's live buffer with a 1 Hz circle at 10 kHz.
fn fill_tuning(panel: &mut super::tuning_panel::TuningPanel) {
    let live: &mut VecDeque<Sample> = &mut panel.live;
    for i in 0..panel.live_capacity {
        let t = i as f64 * 1e-4;
        let a = std::f64::consts::TAU * t;
        let r = [27.0 + 20.0 * a.cos(), 27.0 + 20.0 * a.sin()];
        let m = [r[0] + 0.1 * (7.0 * a).sin(), r[1] + 0.1 * (5.0 * a).cos()];
        live.push_back(Sample {
            t_s: t,
            reference_um: r,
            measured_um: m,
            voltage_v: [r[0] * 2.7, r[1] * 2.7],
            error_um: [r[0] - m[0], r[1] - m[1]],
        });
    }
}

/// One warm-up, then `runs` values.
fn measure(runs: usize, f: &mut dyn FnMut() -> f64) -> Vec<f64> {
    f();
    (0..runs).map(|_| f()).collect()
}

/// Frame time per panel, with 10 s of 50 kHz data on the four telemetry traces, the
/// 40 000-sample reference sweep loaded, a 200-generation fit history, 2 s of live
/// tuning telemetry, a finished run's 6 000-point trace (four of them in the A/B view),
/// and for `geometry_drag` a geometry change — a full recompute — in every frame.
pub fn frame_times(runs: usize) -> Result<BTreeMap<&'static str, Vec<f64>>, String> {
    let ctx = egui::Context::default();
    let mut app = WorkbenchApp::new(ctx.clone())?;
    app.telemetry = TelemetryStrip::with_capacity(500_000);
    fill_strip(&mut app.telemetry, 10.0, 50_000.0);
    let (u, x) = reference_sweep();
    let t: Vec<f64> = (0..u.len()).map(|i| i as f64 * 1e-4).collect();
    app.view.sweep.set(
        None,
        Sweep {
            t_s: Some(t),
            x: Some(AxisRecord {
                voltage_v: u,
                displacement_um: x,
            }),
            y: None,
        },
    );
    let p = BoucWenParams::REFERENCE;
    app.identification.history = (0..200)
        .map(|g| FitProgress {
            generation: g,
            evaluations: 48 + 60 * g,
            best_cost: 1.0 / (1.0 + g as f64),
            mean_cost: 2.0 / (1.0 + g as f64),
            diversity: 0.3 / (1.0 + g as f64),
            best: p,
            population_alpha_beta: (0..48).map(|i| [0.06 + 1e-3 * i as f64, 0.008]).collect(),
        })
        .collect();
    fill_tuning(&mut app.tuning);
    let trace: Vec<crate::control::Sample> = (0..crate::worker::TRACE_POINTS)
        .map(|i| {
            let t = i as f64 * 1e-4;
            let a = std::f64::consts::TAU * 5.0 * t;
            let r = [27.0 + 20.0 * a.cos(), 27.0 + 20.0 * a.sin()];
            let m = [r[0] + 0.2 * (3.0 * a).sin(), r[1] + 0.2 * (2.0 * a).cos()];
            crate::control::Sample {
                t_s: t,
                reference_um: r,
                measured_um: m,
                voltage_v: [2.7 * r[0], 2.7 * r[1]],
                error_um: [r[0] - m[0], r[1] - m[1]],
            }
        })
        .collect();
    let metrics = crate::control::metrics::TrackingMetrics {
        max_err_x_um: 0.2,
        max_err_y_um: 0.2,
        rms_err_x_um: 0.14,
        rms_err_y_um: 0.14,
        err_pct_x: 0.5,
        err_pct_y: 0.5,
        phase_lag_x_deg: None,
        phase_lag_y_deg: None,
        radial_max_um: Some(0.3),
        radial_rms_um: Some(0.2),
        samples: trace.len(),
    };
    let result = |mode| crate::gui::tracking_panel::TrackResult {
        mode,
        metrics: metrics.clone(),
        trace: std::sync::Arc::new(trace.clone()),
    };
    app.tracking.last = Some(result(crate::control::Mode::Composite));
    let input = || egui::RawInput {
        screen_rect: Some(egui::Rect::from_min_size(
            egui::Pos2::ZERO,
            egui::vec2(1400.0, 900.0),
        )),
        ..Default::default()
    };
    let mut out = BTreeMap::new();
    for (name, panel) in [
        ("hysteresis", PanelKind::Hysteresis),
        ("identification", PanelKind::Identification),
        ("geometry", PanelKind::Geometry),
        ("geometry_drag", PanelKind::Geometry),
        ("tuning", PanelKind::Tuning),
        ("tracking", PanelKind::Tracking),
        ("tracking_ab", PanelKind::Tracking),
    ] {
        app.panel = panel;
        if name == "tracking_ab" {
            app.tracking.ab = crate::control::Mode::ALL.into_iter().map(result).collect();
        }
        let mut drag = 0usize;
        let frame = measure(runs, &mut || {
            if name == "geometry_drag" {
                // A value dragged: every frame recomputes the mechanism.
                drag += 1;
                app.session.geometry.hinge_t_mm = 1.0 + 1e-3 * (drag % 50) as f64;
            }
            let t = Instant::now();
            let mut out = ctx.run_ui(input(), |ui| app.show(ui));
            let ms = t.elapsed().as_secs_f64() * 1e3;
            // No renderer here: the font atlas updates are not needed.
            out.textures_delta.clear();
            ms
        });
        out.insert(name, frame);
    }
    Ok(out)
}
