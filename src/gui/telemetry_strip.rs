//! The live telemetry strip at the bottom: the last seconds of measured and reference
//! positions and the drive voltage.
//!
//! Drawing must stay cheap with full buffers (10 s of 50 kHz data on four traces is two
//! million points), so the strip keeps, besides a bounded raw history, a min/max summary
//! per fixed chunk of samples, built once as data arrives; a frame draws the summaries
//! (a few thousand points per trace) without touching the raw data.

use std::collections::VecDeque;

use eframe::egui;
use egui_plot::{Legend, Line, Plot, PlotPoints};

use crate::worker::TelemetryBatch;

/// Samples per summary chunk.
const CHUNK: usize = 250;

/// Names of the traces.
const TRACES: [&str; 4] = ["x [µm]", "y [µm]", "reference x [µm]", "voltage x / 3 [V]"];

#[derive(Default)]
struct Chunk {
    n: usize,
    t_first: f64,
    t_last: f64,
    min: [(f64, f64); 4],
    max: [(f64, f64); 4],
}

/// A bounded history of the loop's ticks, with per-chunk min/max summaries.
pub struct TelemetryStrip {
    capacity: usize,
    len: usize,
    chunks: VecDeque<Chunk>,
    open: Chunk,
}

impl TelemetryStrip {
    /// Keeps `seconds` of ticks at 10 kHz.
    pub fn new(seconds: f64) -> Self {
        Self::with_capacity((seconds * 10_000.0) as usize)
    }

    /// Keeps the last `capacity` samples.
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(CHUNK),
            len: 0,
            chunks: VecDeque::with_capacity(capacity / CHUNK + 2),
            open: Chunk::default(),
        }
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub(super) fn push_sample(&mut self, t: f64, v: [f64; 4]) {
        let c = &mut self.open;
        if c.n == 0 {
            c.t_first = t;
            c.min = v.map(|y| (t, y));
            c.max = v.map(|y| (t, y));
        }
        for i in 0..4 {
            if v[i] < c.min[i].1 {
                c.min[i] = (t, v[i]);
            }
            if v[i] > c.max[i].1 {
                c.max[i] = (t, v[i]);
            }
        }
        c.t_last = t;
        c.n += 1;
        self.len += 1;
        if c.n == CHUNK {
            let full = std::mem::take(&mut self.open);
            self.chunks.push_back(full);
            while self.len > self.capacity {
                if let Some(old) = self.chunks.pop_front() {
                    self.len -= old.n;
                } else {
                    break;
                }
            }
        }
    }

    /// Appends a batch, dropping the oldest data beyond the capacity.
    pub fn push(&mut self, batch: &TelemetryBatch) {
        for s in &batch.samples {
            self.push_sample(
                s.t_s,
                [
                    s.measured_um[0],
                    s.measured_um[1],
                    s.reference_um[0],
                    s.voltage_v[0] / 3.0,
                ],
            );
        }
    }

    fn series(&self, i: usize) -> Vec<[f64; 2]> {
        let mut out = Vec::with_capacity(2 * self.chunks.len() + 2);
        for c in self
            .chunks
            .iter()
            .chain(std::iter::once(&self.open).filter(|c| c.n > 0))
        {
            let (a, b) = if c.min[i].0 <= c.max[i].0 {
                (c.min[i], c.max[i])
            } else {
                (c.max[i], c.min[i])
            };
            out.push([a.0, a.1]);
            out.push([b.0, b.1]);
        }
        out
    }

    /// Draws the strip; its context menu exports the visible data or the plot.
    pub fn ui(
        &mut self,
        ui: &mut egui::Ui,
        metadata: &[(String, String)],
        sink: &super::plot::ExportSink,
    ) {
        let span = match (self.chunks.front(), self.chunks.back()) {
            (Some(a), Some(b)) => b.t_last - a.t_first,
            _ => 0.0,
        };
        ui.horizontal(|ui| {
            ui.strong("Telemetry");
            ui.label(format!("{} samples over the last {span:.1} s", self.len));
        });
        let series: Vec<(&str, Vec<[f64; 2]>)> =
            (0..4).map(|i| (TRACES[i], self.series(i))).collect();
        let response = Plot::new("telemetry_strip")
            .legend(Legend::default())
            .x_axis_label("t [s]")
            .y_axis_label("position [µm]")
            .show(ui, |p| {
                for (name, s) in &series {
                    p.line(Line::new(*name, PlotPoints::new(s.clone())));
                }
            });
        super::plot::export_menu(&response, "telemetry", metadata, &series, sink);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_strip_stays_bounded_and_keeps_the_extremes() {
        let mut s = TelemetryStrip::with_capacity(100_000);
        crate::gui::bench::fill_strip(&mut s, 10.0, 50_000.0);
        assert!(s.len() <= 100_000 + CHUNK);
        let x = s.series(0);
        assert!(x.len() <= 2 * (100_000 / CHUNK + 2));
        let max = x.iter().map(|p| p[1]).fold(f64::MIN, f64::max);
        assert!((max - 47.0).abs() < 1e-3, "{max}");
    }
}
