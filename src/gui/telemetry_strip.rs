//! The live telemetry strip at the bottom: the last seconds of measured and reference
//! positions and the drive voltage.
//!
//! A long signal on a plot a thousand pixels wide has to be reduced, and the reduction
//! must not invent shapes: a 36 Hz circle at 10 kHz has a period of 278 ticks, and any
//! fixed chunking of the samples beats against it (the earlier strip, which joined each
//! 250-sample chunk's minimum and maximum in time order, drew sawtooth ramps that were not
//! in the data). The strip therefore draws, per pixel column of what is visible, the
//! column's minimum and maximum as one vertical stroke, as plotting tools for long signals
//! do: the envelope is exact at the screen's resolution and nothing aliases. Where a
//! column holds no more than two samples they are drawn as they are. Every sample is
//! kept (bounded by the strip's length); only what is drawn is thinned. A summary per
//! [`SUMMARY`] samples, built once as data arrives, serves wide columns, so a frame over
//! ten seconds of 50 kHz data touches tens of thousands of values, not millions.

use std::collections::VecDeque;

use eframe::egui;
use egui_plot::{Legend, Line, Plot, PlotPoints};

use crate::worker::TelemetryBatch;

/// Samples per stored summary (a column of at least [`SUMMARY_FROM`] samples is built from
/// summaries).
const SUMMARY: usize = 16;

/// Samples per column from which columns are built from the summaries.
const SUMMARY_FROM: usize = 4 * SUMMARY;

/// Names of the traces.
const TRACES: [&str; 4] = ["x [µm]", "y [µm]", "reference x [µm]", "voltage x / 3 [V]"];

/// The extremes of a run of samples.
#[derive(Clone, Copy, Debug)]
struct Summary {
    min: [f64; 4],
    max: [f64; 4],
}

/// A bounded history of the loop's ticks, drawn as a per-pixel min/max envelope.
pub struct TelemetryStrip {
    capacity: usize,
    t: VecDeque<f64>,
    v: VecDeque<[f64; 4]>,
    /// One per [`SUMMARY`] samples of `t`/`v`: summary `j` covers samples
    /// `SUMMARY·j .. SUMMARY·(j + 1)`.
    summaries: VecDeque<Summary>,
}

impl TelemetryStrip {
    /// Keeps `seconds` of ticks at 10 kHz.
    pub fn new(seconds: f64) -> Self {
        Self::with_capacity((seconds * 10_000.0) as usize)
    }

    /// Keeps the last `capacity` samples.
    pub fn with_capacity(capacity: usize) -> Self {
        let capacity = capacity.max(SUMMARY);
        Self {
            capacity,
            t: VecDeque::with_capacity(capacity + SUMMARY),
            v: VecDeque::with_capacity(capacity + SUMMARY),
            summaries: VecDeque::with_capacity(capacity / SUMMARY + 2),
        }
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// The time span held, s.
    pub fn span_s(&self) -> f64 {
        match (self.t.front(), self.t.back()) {
            (Some(a), Some(b)) => b - a,
            _ => 0.0,
        }
    }

    pub(super) fn push_sample(&mut self, t: f64, v: [f64; 4]) {
        self.t.push_back(t);
        self.v.push_back(v);
        // A full run of SUMMARY samples past the last summary gets its own.
        let covered = SUMMARY * self.summaries.len();
        if self.t.len() - covered == SUMMARY {
            let mut s = Summary {
                min: [f64::INFINITY; 4],
                max: [f64::NEG_INFINITY; 4],
            };
            for k in covered..covered + SUMMARY {
                for i in 0..4 {
                    s.min[i] = s.min[i].min(self.v[k][i]);
                    s.max[i] = s.max[i].max(self.v[k][i]);
                }
            }
            self.summaries.push_back(s);
        }
        // Past the capacity the oldest summary goes, with its samples.
        while self.t.len() > self.capacity + SUMMARY && self.summaries.pop_front().is_some() {
            self.t.drain(..SUMMARY);
            self.v.drain(..SUMMARY);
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

    /// The four traces over `[t0, t1]` reduced to `columns` pixel columns: per column its
    /// minimum and maximum at the column's centre (a vertical stroke), ordered to join
    /// the previous column's end; a column of at most two samples keeps them as they
    /// are. At most `2 · columns` points per trace.
    pub fn envelope(&self, t0: f64, t1: f64, columns: usize) -> [Vec<[f64; 2]>; 4] {
        let mut out: [Vec<[f64; 2]>; 4] = Default::default();
        let columns = columns.max(1);
        if self.t.is_empty() || t1.partial_cmp(&t0) != Some(std::cmp::Ordering::Greater) {
            return out;
        }
        let lo = self.t.partition_point(|&t| t < t0);
        let hi = self.t.partition_point(|&t| t <= t1);
        if hi <= lo {
            return out;
        }
        let width = (t1 - t0) / columns as f64;
        let column_of = |t: f64| (((t - t0) / width) as usize).min(columns - 1);
        let per_column = (hi - lo) as f64 / columns as f64;
        for o in &mut out {
            o.reserve(2 * columns);
        }
        // Extremes per column, from the summaries where columns are wide.
        let mut min = vec![[f64::INFINITY; 4]; columns];
        let mut max = vec![[f64::NEG_INFINITY; 4]; columns];
        let mut count = vec![0usize; columns];
        let mut take = |t: f64, lo_v: [f64; 4], hi_v: [f64; 4], n: usize| {
            let c = column_of(t);
            count[c] += n;
            for i in 0..4 {
                min[c][i] = min[c][i].min(lo_v[i]);
                max[c][i] = max[c][i].max(hi_v[i]);
            }
        };
        let mut k = lo;
        while k < hi {
            // A stored summary that lies whole inside the range and inside one column
            // stands for its samples; any other sample counts alone.
            let whole = per_column >= SUMMARY_FROM as f64
                && k.is_multiple_of(SUMMARY)
                && k / SUMMARY < self.summaries.len()
                && k + SUMMARY <= hi
                && column_of(self.t[k]) == column_of(self.t[k + SUMMARY - 1]);
            if whole {
                let sm = &self.summaries[k / SUMMARY];
                take(self.t[k], sm.min, sm.max, SUMMARY);
                k += SUMMARY;
            } else {
                take(self.t[k], self.v[k], self.v[k], 1);
                k += 1;
            }
        }
        for c in 0..columns {
            if count[c] == 0 {
                continue;
            }
            let x = t0 + (c as f64 + 0.5) * width;
            for (i, o) in out.iter_mut().enumerate() {
                let (a, b) = (min[c][i], max[c][i]);
                // Start where the last column ended, so that the join is short.
                let last = o.last().map_or(a, |p| p[1]);
                if (last - a).abs() <= (last - b).abs() {
                    o.push([x, a]);
                    o.push([x, b]);
                } else {
                    o.push([x, b]);
                    o.push([x, a]);
                }
            }
        }
        // Sparse columns: the samples themselves.
        if per_column <= 2.0 {
            for o in &mut out {
                o.clear();
            }
            for k in lo..hi {
                for (i, o) in out.iter_mut().enumerate() {
                    o.push([self.t[k], self.v[k][i]]);
                }
            }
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
        ui.horizontal(|ui| {
            ui.strong("Telemetry");
            ui.label(format!(
                "{} samples over the last {:.1} s (drawn as their min/max per pixel column)",
                self.len(),
                self.span_s()
            ));
        });
        let columns = (ui.available_width().max(1.0) * ui.pixels_per_point()) as usize;
        let (first, last) = (
            self.t.front().copied().unwrap_or(0.0),
            self.t.back().copied().unwrap_or(0.0),
        );
        let mut series: Vec<(&str, Vec<[f64; 2]>)> = Vec::new();
        let response = Plot::new("telemetry_strip")
            .legend(Legend::default())
            .x_axis_label("t [s]")
            .y_axis_label("position [µm]")
            .show(ui, |p| {
                // The visible range (last frame's), or everything while the plot follows
                // the data.
                let (t0, t1) = if p.auto_bounds().x {
                    (first, last)
                } else {
                    let b = p.plot_bounds();
                    (b.min()[0], b.max()[0])
                };
                let traces = self.envelope(t0, t1, columns);
                for (name, s) in TRACES.iter().zip(traces) {
                    p.line(Line::new(*name, PlotPoints::new(s.clone())));
                    series.push((name, s));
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
        assert!(s.len() <= 100_000 + SUMMARY);
        let (t0, t1) = (s.t[0], s.t[s.len() - 1]);
        let [x, ..] = s.envelope(t0, t1, 1400);
        assert!(x.len() <= 2 * 1400);
        let max = x.iter().map(|p| p[1]).fold(f64::MIN, f64::max);
        assert!((max - 47.0).abs() < 1e-3, "{max}");
    }

    /// The issue-30 case: 10 s of a 36 Hz circle at 10 kHz (a period of 278 ticks) on a
    /// 1400-pixel strip. Every stroke is vertical (no ramps drawn between samples), every
    /// sample lies inside its column's stroke, and every stroke's ends are samples of the
    /// column (the envelope is exact, neither thinned nor invented) — for columns built
    /// from the samples and from the summaries alike.
    #[test]
    fn the_envelope_of_a_fast_circle_is_exact_per_column_and_draws_no_ramps() {
        let rate = 10_000.0;
        let f = 36.0;
        let mut s = TelemetryStrip::with_capacity(100_000);
        for k in 0..100_000 {
            let t = k as f64 / rate;
            let a = std::f64::consts::TAU * f * t;
            s.push_sample(
                t,
                [27.0 + 20.0 * a.cos(), 27.0 + 20.0 * a.sin(), 27.0, 10.0],
            );
        }
        let (t0, t1) = (s.t[0], s.t[s.len() - 1]);
        for columns in [1400, 60] {
            let [x, ..] = s.envelope(t0, t1, columns);
            assert!(x.len() <= 2 * columns, "{} points", x.len());
            let width = (t1 - t0) / columns as f64;
            for pair in x.chunks(2) {
                assert_eq!(pair[0][0], pair[1][0], "a stroke is vertical");
                let c = (((pair[0][0] - t0) / width) as usize).min(columns - 1);
                let (lo, hi) = (pair[0][1].min(pair[1][1]), pair[0][1].max(pair[1][1]));
                let inside: Vec<f64> = (0..s.len())
                    .filter(|&k| (((s.t[k] - t0) / width) as usize).min(columns - 1) == c)
                    .map(|k| s.v[k][0])
                    .collect();
                let (a, b) = inside
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                        (a.min(v), b.max(v))
                    });
                assert!(
                    (a - lo).abs() <= 1e-12 && (b - hi).abs() <= 1e-12,
                    "{columns} columns, column {c}: stroke {lo}..{hi}, samples {a}..{b}"
                );
            }
        }
        // Zoomed in to 20 ms: few samples per column, drawn as they are.
        let [x, ..] = s.envelope(5.0, 5.02, 1400);
        assert_eq!(x.len(), 201);
    }
}
