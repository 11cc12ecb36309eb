//! The live telemetry strip at the bottom: the last seconds of measured and reference
//! positions, min/max-decimated so 10 s of 10 kHz ticks draw smoothly.

use std::collections::VecDeque;

use eframe::egui;
use egui_plot::{Legend, Line, Plot, PlotPoints};

use super::plot::min_max_decimate;
use crate::worker::TelemetryBatch;

/// A bounded history of the loop's ticks.
pub struct TelemetryStrip {
    t_s: VecDeque<f64>,
    x_um: VecDeque<f64>,
    y_um: VecDeque<f64>,
    ref_x_um: VecDeque<f64>,
    capacity: usize,
}

impl TelemetryStrip {
    /// Keeps `seconds` of 10 kHz ticks.
    pub fn new(seconds: f64) -> Self {
        let capacity = (seconds * 10_000.0) as usize;
        Self {
            t_s: VecDeque::with_capacity(capacity),
            x_um: VecDeque::with_capacity(capacity),
            y_um: VecDeque::with_capacity(capacity),
            ref_x_um: VecDeque::with_capacity(capacity),
            capacity,
        }
    }

    /// Ticks held.
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }

    /// Appends a batch, dropping the oldest ticks beyond the capacity.
    pub fn push(&mut self, batch: &TelemetryBatch) {
        for s in &batch.samples {
            if self.t_s.len() == self.capacity {
                self.t_s.pop_front();
                self.x_um.pop_front();
                self.y_um.pop_front();
                self.ref_x_um.pop_front();
            }
            self.t_s.push_back(s.t_s);
            self.x_um.push_back(s.measured_um[0]);
            self.y_um.push_back(s.measured_um[1]);
            self.ref_x_um.push_back(s.reference_um[0]);
        }
    }

    /// Fills the strip with synthetic ticks (for frame-time benchmarks).
    pub fn fill_synthetic(&mut self) {
        for i in 0..self.capacity {
            let t = i as f64 * 1e-4;
            self.t_s.push_back(t);
            self.x_um
                .push_back(27.0 + 20.0 * (std::f64::consts::TAU * t).cos());
            self.y_um
                .push_back(27.0 + 20.0 * (std::f64::consts::TAU * t).sin());
            self.ref_x_um
                .push_back(27.0 + 20.0 * (std::f64::consts::TAU * t).cos());
        }
    }

    /// Draws the strip.
    pub fn ui(&mut self, ui: &mut egui::Ui) {
        ui.horizontal(|ui| {
            ui.strong("Telemetry");
            ui.label(format!(
                "{} ticks, last {:.1} s",
                self.t_s.len(),
                self.t_s.len() as f64 * 1e-4
            ));
        });
        let (t, _) = self.t_s.as_slices();
        let t: Vec<f64> = if self.t_s.as_slices().1.is_empty() {
            t.to_vec()
        } else {
            self.t_s.iter().copied().collect()
        };
        let series = |v: &VecDeque<f64>| {
            let v: Vec<f64> = v.iter().copied().collect();
            min_max_decimate(&t, &v, 800)
        };
        let (x, y, r) = (
            series(&self.x_um),
            series(&self.y_um),
            series(&self.ref_x_um),
        );
        Plot::new("telemetry_strip")
            .legend(Legend::default())
            .x_axis_label("t [s]")
            .y_axis_label("position [µm]")
            .show(ui, |p| {
                p.line(Line::new("x [µm]", PlotPoints::new(x)));
                p.line(Line::new("y [µm]", PlotPoints::new(y)));
                p.line(Line::new("reference x [µm]", PlotPoints::new(r)));
            });
    }
}
