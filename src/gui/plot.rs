//! Plot helpers: min/max decimation so long records stay smooth, and export of the
//! visible data to CSV with a metadata header.

use std::fmt::Write as _;

use eframe::egui;
use std::path::Path;

/// Reduces `(x, y)` to at most about `2 · buckets` points, keeping each bucket's minimum
/// and maximum in their original order, so peaks and loops survive decimation.
pub fn min_max_decimate(x: &[f64], y: &[f64], buckets: usize) -> Vec<[f64; 2]> {
    let n = x.len().min(y.len());
    if n <= 2 * buckets.max(1) {
        return (0..n).map(|i| [x[i], y[i]]).collect();
    }
    let per = n.div_ceil(buckets);
    let mut out = Vec::with_capacity(2 * buckets + 2);
    let mut start = 0;
    while start < n {
        let end = (start + per).min(n);
        let (mut lo, mut hi) = (start, start);
        for i in start..end {
            if y[i] < y[lo] {
                lo = i;
            }
            if y[i] > y[hi] {
                hi = i;
            }
        }
        let (a, b) = if lo <= hi { (lo, hi) } else { (hi, lo) };
        out.push([x[a], y[a]]);
        if b != a {
            out.push([x[b], y[b]]);
        }
        start = end;
    }
    out
}

/// Writes named series (each a list of points) as CSV: a `#` metadata header, then
/// `series,x,y` rows. Atomic.
pub fn export_csv(
    path: &Path,
    metadata: &[(String, String)],
    series: &[(&str, &[[f64; 2]])],
) -> std::io::Result<()> {
    let mut text = String::new();
    for (k, v) in metadata {
        let _ = writeln!(text, "# {k}: {v}");
    }
    text.push_str("series,x,y\n");
    for (name, points) in series {
        for p in *points {
            let _ = writeln!(text, "{name},{},{}", p[0], p[1]);
        }
    }
    crate::atomic_file::write(path, text.as_bytes())
}

/// Named plot series kept between frames: rebuilt only when their key (data versions,
/// the axis, the model) changes, and drawn borrowed, so a frame that changes nothing
/// decimates and copies nothing.
pub struct SeriesCache<K> {
    key: Option<K>,
    series: Vec<(&'static str, Vec<[f64; 2]>)>,
    points: Vec<Vec<egui_plot::PlotPoint>>,
}

impl<K> Default for SeriesCache<K> {
    fn default() -> Self {
        Self {
            key: None,
            series: Vec::new(),
            points: Vec::new(),
        }
    }
}

impl<K: PartialEq> SeriesCache<K> {
    /// Brings the series up to date with `key`, calling `build` only if it changed.
    pub fn update(
        &mut self,
        key: K,
        build: impl FnOnce() -> Vec<(&'static str, Vec<[f64; 2]>)>,
    ) -> &Self {
        if self.key.as_ref() != Some(&key) {
            self.series = build();
            self.points = self
                .series
                .iter()
                .map(|(_, pts)| {
                    pts.iter()
                        .map(|p| egui_plot::PlotPoint::new(p[0], p[1]))
                        .collect()
                })
                .collect();
            self.key = Some(key);
        }
        self
    }

    /// The series, for export.
    pub fn series(&self) -> &[(&'static str, Vec<[f64; 2]>)] {
        &self.series
    }

    /// Draws every series as a line, borrowing the cached points.
    pub fn draw<'a>(&'a self, plot: &mut egui_plot::PlotUi<'a>) {
        for ((name, _), points) in self.series.iter().zip(&self.points) {
            plot.line(egui_plot::Line::new(
                *name,
                egui_plot::PlotPoints::Borrowed(points),
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_the_extremes() {
        let x: Vec<f64> = (0..100_000).map(|i| i as f64).collect();
        let mut y: Vec<f64> = x.iter().map(|v| (v * 1e-3).sin()).collect();
        y[54_321] = 10.0;
        let d = min_max_decimate(&x, &y, 500);
        assert!(d.len() <= 1002);
        assert!(d.iter().any(|p| p[1] == 10.0));
    }
}

/// Where plot exports report back (the screenshot callback runs after the frame).
#[derive(Clone, Default)]
pub struct ExportSink(std::sync::Arc<std::sync::Mutex<Option<String>>>);

impl ExportSink {
    /// Stores a message for the status line.
    pub fn set(&self, message: String) {
        if let Ok(mut m) = self.0.lock() {
            *m = Some(message);
        }
    }

    /// Takes the last message, once.
    pub fn take(&self) -> Option<String> {
        self.0.lock().ok().and_then(|mut m| m.take())
    }
}

/// Adds "Export visible data as CSV…" and "Export plot as PNG…" to a plot's context
/// menu (right click). Only the points inside the visible x range are written, with a
/// metadata header.
pub fn export_menu(
    response: &egui_plot::PlotResponse<()>,
    name: &str,
    metadata: &[(String, String)],
    series: &[(&'static str, Vec<[f64; 2]>)],
    sink: &ExportSink,
) {
    let bounds = response.transform.bounds();
    let (x_min, x_max) = (bounds.min()[0], bounds.max()[0]);
    let rect = response.response.rect;
    response.response.context_menu(|ui| {
        if ui.button("Export visible data as CSV…").clicked() {
            ui.close();
            if let Some(path) = rfd::FileDialog::new()
                .set_file_name(format!("{name}.csv"))
                .save_file()
            {
                let visible: Vec<(&str, Vec<[f64; 2]>)> = series
                    .iter()
                    .map(|(n, pts)| {
                        (
                            *n,
                            pts.iter()
                                .copied()
                                .filter(|p| p[0] >= x_min && p[0] <= x_max)
                                .collect(),
                        )
                    })
                    .collect();
                let refs: Vec<(&str, &[[f64; 2]])> =
                    visible.iter().map(|(n, p)| (*n, p.as_slice())).collect();
                let mut meta = metadata.to_vec();
                meta.push(("plot".into(), name.to_owned()));
                meta.push(("visible x range".into(), format!("{x_min} .. {x_max}")));
                sink.set(match export_csv(&path, &meta, &refs) {
                    Ok(()) => format!("wrote {}", path.display()),
                    Err(e) => format!("could not write {}: {e}", path.display()),
                });
            }
        }
        if ui.button("Export plot as PNG…").clicked() {
            ui.close();
            if let Some(path) = rfd::FileDialog::new()
                .set_file_name(format!("{name}.png"))
                .save_file()
            {
                let sink = sink.clone();
                let ppp = ui.ctx().pixels_per_point();
                ui.ctx()
                    .send_viewport_cmd(egui::ViewportCommand::Screenshot(
                        egui::ScreenshotCallback::new(move |image| {
                            let region = image.region(&rect, Some(ppp));
                            sink.set(match write_png(&path, &region) {
                                Ok(()) => format!("wrote {}", path.display()),
                                Err(e) => format!("could not write {}: {e}", path.display()),
                            });
                        }),
                    ));
            }
        }
    });
}

/// Encodes an RGBA image as PNG, atomically.
pub fn write_png(path: &Path, image: &egui::ColorImage) -> Result<(), String> {
    let [w, h] = image.size;
    let mut bytes = Vec::with_capacity(w * h * 4);
    for c in &image.pixels {
        bytes.extend_from_slice(&c.to_srgba_unmultiplied());
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w as u32, h as u32);
        enc.set_color(png::ColorType::Rgba);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(|e| e.to_string())?;
        writer.write_image_data(&bytes).map_err(|e| e.to_string())?;
    }
    crate::atomic_file::write(path, &out).map_err(|e| e.to_string())
}
