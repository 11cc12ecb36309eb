//! A plot as data: panels of named series over labelled axes, drawn by `plotters` to SVG
//! (text, for the report's page and `DIR/NAME.svg`) or PNG (`DIR/NAME.png`), and written
//! as the CSV behind it (`DIR/NAME.csv`), so every picture comes with its numbers.
//!
//! The figure is described once, here, and every back end draws the same description:
//! the report, `--plot` on the CLI's commands and the tests all go through [`Figure`].

use std::fmt::Write as _;
use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// A polyline through the points, in order (NaN breaks it).
    Line,
    /// A dashed polyline (a prediction, a limit).
    Dashed,
    /// A small circle at each point (measured points).
    Points,
}

/// One named series of (x, y) points.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Its name in the legend and the CSV.
    pub label: String,
    /// The points, in the panel's units.
    pub points: Vec<(f64, f64)>,
    /// How it is drawn.
    pub style: Style,
}

impl Series {
    /// A series drawn as a line.
    pub fn line(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            label: label.into(),
            points,
            style: Style::Line,
        }
    }

    /// A series drawn as a dashed line.
    pub fn dashed(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            label: label.into(),
            points,
            style: Style::Dashed,
        }
    }

    /// A series drawn as points.
    pub fn points(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            label: label.into(),
            points,
            style: Style::Points,
        }
    }
}

/// A vertical mark at `x` with a note (a crossover, a margin's frequency).
#[derive(Debug, Clone, PartialEq)]
pub struct Mark {
    /// Where, in the panel's x units.
    pub x: f64,
    /// What it marks.
    pub note: String,
}

/// One set of axes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Panel {
    /// The panel's caption.
    pub title: String,
    /// The x axis's quantity and unit, e.g. "frequency, Hz".
    pub x_label: String,
    /// The y axis's quantity and unit.
    pub y_label: String,
    /// A logarithmic x axis (frequency plots).
    pub x_log: bool,
    /// Equal scales on both axes (a path in the plane).
    pub equal_aspect: bool,
    /// The series.
    pub series: Vec<Series>,
    /// Vertical marks.
    pub marks: Vec<Mark>,
}

impl Panel {
    /// A panel against frequency on a log axis (a Bode plot's half, |T|, a spectrum).
    pub fn frequency(title: impl Into<String>, y_label: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            x_label: "frequency, Hz".into(),
            y_label: y_label.into(),
            x_log: true,
            ..Self::default()
        }
    }

    /// The panel with these series.
    pub fn with(mut self, series: Vec<Series>) -> Self {
        self.series = series;
        self
    }

    /// The panel with these marks.
    pub fn marked(mut self, marks: Vec<Mark>) -> Self {
        self.marks = marks;
        self
    }
}

/// A figure: panels in a grid, row by row.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// The file stem (`NAME.svg`, `NAME.png`, `NAME.csv`): lower case, no spaces.
    pub name: String,
    /// What it shows, for the page.
    pub title: String,
    /// Panels per row.
    pub columns: usize,
    /// The panels.
    pub panels: Vec<Panel>,
}

/// Why a figure could not be drawn or written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The drawing back end failed.
    #[error("drawing {name}: {message}")]
    Draw {
        /// The figure.
        name: String,
        /// The back end's words.
        message: String,
    },
    /// A file could not be written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        error: std::io::Error,
    },
    /// The file name asks for a format this does not write.
    #[error("{path}: a plot is written as .svg or .png, not `{extension}`")]
    Format {
        /// The file.
        path: String,
        /// Its extension.
        extension: String,
    },
}

/// Pixel size of one panel.
const PANEL_W: u32 = 560;
const PANEL_H: u32 = 340;

/// The series' colours, in order (Tableau's ten, which stay apart for colour-blind
/// readers better than a rainbow).
const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// The font plotters lays text out with: egui's own Ubuntu Light, registered once (no
/// system fonts are needed, so the report draws the same on a bare machine).
fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TrueType font shipped in the crate; a failure would only
        // leave text undrawn, which `draw` then reports.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        );
    });
}

impl Figure {
    /// One figure of every panel of `figures`, `columns` to a row: what `--plot` writes
    /// where a command's report would draw two.
    pub fn merge(name: &str, title: &str, figures: Vec<Figure>, columns: usize) -> Figure {
        Figure {
            name: name.into(),
            title: title.into(),
            columns,
            panels: figures.into_iter().flat_map(|f| f.panels).collect(),
        }
    }

    /// The figure's pixel size.
    pub fn size(&self) -> (u32, u32) {
        let cols = self.columns.clamp(1, self.panels.len().max(1));
        let rows = self.panels.len().div_ceil(cols).max(1);
        (PANEL_W * cols as u32, PANEL_H * rows as u32)
    }

    /// The figure as SVG text.
    pub fn svg(&self) -> Result<String, PlotError> {
        let mut out = String::new();
        {
            let root = SVGBackend::with_string(&mut out, self.size()).into_drawing_area();
            self.draw(&root)?;
            root.present().map_err(|e| self.error(e))?;
        }
        Ok(out)
    }

    /// Writes the figure as PNG at `path`.
    pub fn write_png(&self, path: &Path) -> Result<(), PlotError> {
        {
            let root = BitMapBackend::new(path, self.size()).into_drawing_area();
            self.draw(&root)?;
            root.present().map_err(|e| self.error(e))?;
        }
        Ok(())
    }

    /// Writes the figure as SVG or PNG, by `path`'s extension (through a temporary file,
    /// so a failed write leaves any previous file whole).
    pub fn write(&self, path: &Path) -> Result<(), PlotError> {
        let io = |error| PlotError::Io {
            path: path.display().to_string(),
            error,
        };
        if check_format(path)? == "svg" {
            return crate::atomic_file::write(path, self.svg()?.as_bytes()).map_err(io);
        }
        let tmp = path.with_extension("png.partial.png");
        self.write_png(&tmp)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// The data behind the figure: one row per point,
    /// `panel,series,x_quantity,x,y_quantity,y`, with full precision.
    pub fn csv(&self) -> String {
        let mut out = format!("# piezo-workbench plot {}: {}\n", self.name, self.title);
        out.push_str("panel,series,x_quantity,x,y_quantity,y\n");
        for p in &self.panels {
            for s in &p.series {
                for &(x, y) in &s.points {
                    let _ = writeln!(
                        out,
                        "{},{},{},{:?},{},{:?}",
                        csv_field(&p.title),
                        csv_field(&s.label),
                        csv_field(&p.x_label),
                        x,
                        csv_field(&p.y_label),
                        y
                    );
                }
            }
        }
        out
    }

    /// Writes `DIR/NAME.svg`, `DIR/NAME.png` and `DIR/NAME.csv`; returns the SVG text.
    pub fn write_all(&self, dir: &Path) -> Result<String, PlotError> {
        let svg = self.svg()?;
        let io = |path: &Path| {
            let path = path.display().to_string();
            move |error| PlotError::Io { path, error }
        };
        let svg_path = dir.join(format!("{}.svg", self.name));
        crate::atomic_file::write(&svg_path, svg.as_bytes()).map_err(io(&svg_path))?;
        self.write(&dir.join(format!("{}.png", self.name)))?;
        let csv_path = dir.join(format!("{}.csv", self.name));
        crate::atomic_file::write(&csv_path, self.csv().as_bytes()).map_err(io(&csv_path))?;
        Ok(svg)
    }

    fn error(&self, e: impl std::fmt::Display) -> PlotError {
        PlotError::Draw {
            name: self.name.clone(),
            message: e.to_string(),
        }
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError>
    where
        DB::ErrorType: 'static,
    {
        register_font();
        root.fill(&WHITE).map_err(|e| self.error(e))?;
        let cols = self.columns.clamp(1, self.panels.len().max(1));
        let rows = self.panels.len().div_ceil(cols).max(1);
        let areas = root.split_evenly((rows, cols));
        for (panel, area) in self.panels.iter().zip(areas.iter()) {
            draw_panel(panel, area).map_err(|e| self.error(e))?;
        }
        Ok(())
    }
}

/// The plot format `path` names (`svg` or `png`), or why it names none: what a command
/// checks before it runs, so a bad `--plot` does not waste a measurement.
pub fn check_format(path: &Path) -> Result<String, PlotError> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    match extension.as_str() {
        "svg" | "png" => Ok(extension),
        _ => Err(PlotError::Format {
            path: path.display().to_string(),
            extension,
        }),
    }
}

/// Quotes a CSV field that holds a comma or a quote.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// The x value as drawn: log10 on a log axis.
fn x_of(panel: &Panel, x: f64) -> f64 {
    if panel.x_log { x.log10() } else { x }
}

/// The finite range of `values`, widened a little (and made non-empty).
fn range(values: impl Iterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 * (1.0 + lo.abs()) {
        let w = 0.5 * (1.0 + lo.abs() * 0.1);
        return (lo - w, hi + w);
    }
    let m = pad * (hi - lo);
    (lo - m, hi + m)
}

/// A tick label: 10^v on a log axis, else the value with the step's digits.
fn tick(v: f64, log: bool, step: f64) -> String {
    if log {
        let x = 10f64.powf(v);
        let digits = (-x.log10().floor()).max(0.0) as usize;
        if x >= 1000.0 {
            format!("{}k", tick_number(x / 1000.0, 0))
        } else {
            tick_number(x, digits)
        }
    } else {
        let digits = (-step.log10().floor()).max(0.0) as usize;
        tick_number(v, digits)
    }
}

fn tick_number(v: f64, digits: usize) -> String {
    let t = format!("{v:.digits$}");
    // "-0" and "-0.0" read as 0.
    if t.trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        "0".into()
    } else {
        t
    }
}

/// About `n` round ticks (1, 2 or 5 × 10^k apart) across `lo..hi`, and their step.
fn linear_ticks(lo: f64, hi: f64, n: usize) -> (Vec<f64>, f64) {
    let raw = (hi - lo) / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    ((first..=last).map(|k| k as f64 * step).collect(), step)
}

/// The corner of the plot with the fewest points near it, for the legend.
fn legend_corner(panel: &Panel, x: (f64, f64), y: (f64, f64)) -> SeriesLabelPosition {
    let corners = [
        (SeriesLabelPosition::UpperRight, 1.0, 1.0),
        (SeriesLabelPosition::UpperLeft, 0.0, 1.0),
        (SeriesLabelPosition::LowerRight, 1.0, 0.0),
        (SeriesLabelPosition::LowerLeft, 0.0, 0.0),
    ];
    let mut counts = [0usize; 4];
    for s in &panel.series {
        for &(px, py) in &s.points {
            let u = (x_of(panel, px) - x.0) / (x.1 - x.0);
            let v = (py - y.0) / (y.1 - y.0);
            for (k, c) in corners.iter().enumerate() {
                if (u - c.1).abs() < 0.3 && (v - c.2).abs() < 0.25 {
                    counts[k] += 1;
                }
            }
        }
    }
    let best = (0..4).min_by_key(|&k| counts[k]).unwrap_or(0);
    corners[best].0.clone()
}

fn draw_panel<DB: DrawingBackend>(
    panel: &Panel,
    area: &DrawingArea<DB, Shift>,
) -> Result<(), Box<dyn std::error::Error + 'static>>
where
    DB::ErrorType: 'static,
{
    let xs = || {
        panel
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| x_of(panel, p.0)))
    };
    let ys = || {
        panel
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.1))
    };
    let (mut x0, mut x1) = range(xs(), if panel.x_log { 0.0 } else { 0.02 });
    let (mut y0, mut y1) = range(ys(), 0.06);
    if panel.equal_aspect {
        // Equal µm per pixel on both axes: widen the narrower span about its centre.
        let (w, h) = (f64::from(PANEL_W - 90), f64::from(PANEL_H - 80));
        let per_px = ((x1 - x0) / w).max((y1 - y0) / h);
        let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
        (x0, x1) = (cx - 0.5 * per_px * w, cx + 0.5 * per_px * w);
        (y0, y1) = (cy - 0.5 * per_px * h, cy + 0.5 * per_px * h);
    }
    let log = panel.x_log;
    // Digits enough for ticks finer than the labels plotters picks (it may halve them).
    let (_, x_step) = linear_ticks(x0, x1, 20);
    let (_, y_step) = linear_ticks(y0, y1, 16);
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(36)
        .y_label_area_size(62)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    // On a log axis only the decades are labelled (and 2 and 5 within a short span);
    // the grid keeps its lines between them.
    let short = x1 - x0 < 2.5;
    let x_fmt = move |v: &f64| {
        if !log {
            return tick(*v, false, x_step);
        }
        let frac = v - v.round();
        let mantissa = 10f64.powf(v - v.floor());
        let round_mantissa = [2.0, 5.0].iter().any(|m: &f64| (mantissa - m).abs() < 0.02);
        if frac.abs() < 1e-6 || (short && round_mantissa) {
            tick(*v, true, 1.0)
        } else {
            String::new()
        }
    };
    let y_fmt = move |v: &f64| tick(*v, false, y_step);
    let x_count = if log {
        ((x1 - x0).ceil() as usize * if short { 3 } else { 1 }).clamp(2, 12) + 1
    } else {
        8
    };
    chart
        .configure_mesh()
        .x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .x_labels(x_count)
        .y_labels(7)
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&y_fmt)
        .label_style(("sans-serif", 12))
        .light_line_style(RGBColor(240, 240, 240))
        .draw()?;
    for (k, mark) in panel.marks.iter().enumerate() {
        let x = x_of(panel, mark.x);
        if !x.is_finite() || x < x0 || x > x1 {
            continue;
        }
        let grey = RGBColor(120, 120, 120);
        chart.draw_series(DashedLineSeries::new(
            [(x, y0), (x, y1)],
            4,
            3,
            grey.stroke_width(1),
        ))?;
        // A note near the right edge is set to the left of its line.
        let note_w = 6.5 * mark.note.chars().count() as f64 * (x1 - x0) / f64::from(PANEL_W - 90);
        let at = if x + note_w > x1 {
            x - note_w - 0.01 * (x1 - x0)
        } else {
            x + 0.005 * (x1 - x0)
        };
        chart.draw_series(std::iter::once(Text::new(
            mark.note.clone(),
            (at, y1 - (0.04 + 0.07 * k as f64) * (y1 - y0)),
            ("sans-serif", 12).into_font().color(&grey),
        )))?;
    }
    for (i, s) in panel.series.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        // Dense traces are drawn one pixel wide: they read better, and plotters' bitmap
        // back end draws a steep two-pixel segment past its ends.
        let width = if s.style == Style::Points || s.points.len() > 800 {
            1
        } else {
            2
        };
        let style = colour.stroke_width(width);
        let pts: Vec<(f64, f64)> = s.points.iter().map(|&(x, y)| (x_of(panel, x), y)).collect();
        let drawn = match s.style {
            Style::Points => chart.draw_series(
                pts.iter()
                    .filter(|p| p.0.is_finite() && p.1.is_finite())
                    .map(|&p| Circle::new(p, 2, style)),
            )?,
            Style::Line | Style::Dashed => {
                // NaN breaks the line into runs, each drawn on its own.
                let runs: Vec<Vec<(f64, f64)>> = pts
                    .split(|p| !(p.0.is_finite() && p.1.is_finite()))
                    .filter(|r| r.len() > 1)
                    .map(<[(f64, f64)]>::to_vec)
                    .collect();
                let dashed = s.style == Style::Dashed;
                let mut last = None;
                for run in runs {
                    last = Some(if dashed {
                        chart.draw_series(DashedLineSeries::new(run, 6, 4, style))?
                    } else {
                        chart.draw_series(LineSeries::new(run, style))?
                    });
                }
                match last {
                    Some(a) => a,
                    None => continue,
                }
            }
        };
        let points = s.style == Style::Points;
        drawn.label(s.label.clone()).legend(move |(x, y)| {
            // The legend's swatch is drawn as the series is: a dot for points.
            let swatch: DynElement<'static, DB, (i32, i32)> = if points {
                Circle::new((x + 9, y), 3, colour.filled()).into_dyn()
            } else {
                PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(2)).into_dyn()
            };
            swatch
        });
    }
    if panel.series.len() > 1 {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(200, 200, 200))
            .label_font(("sans-serif", 12))
            .position(legend_corner(panel, (x0, x1), (y0, y1)))
            .draw()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figure() -> Figure {
        let f: Vec<f64> = (0..50).map(|i| 10f64.powf(i as f64 / 10.0)).collect();
        Figure {
            name: "bode".into(),
            title: "a test".into(),
            columns: 1,
            panels: vec![Panel {
                title: "magnitude".into(),
                x_label: "frequency, Hz".into(),
                y_label: "|G|, dB".into(),
                x_log: true,
                series: vec![
                    Series::line("model", f.iter().map(|&f| (f, -f.log10() * 20.0)).collect()),
                    Series::points(
                        "measured, x",
                        f.iter().map(|&f| (f, -f.log10() * 19.0)).collect(),
                    ),
                ],
                marks: vec![Mark {
                    x: 100.0,
                    note: "crossover".into(),
                }],
                ..Panel::default()
            }],
        }
    }

    #[test]
    fn a_figure_draws_as_svg_with_its_text_and_writes_its_points_as_csv() {
        let fig = figure();
        let svg = fig.svg().unwrap();
        assert!(svg.starts_with("<svg"), "{}", &svg[..40]);
        assert!(svg.contains("magnitude") && svg.contains("crossover"));
        let csv = fig.csv();
        let mut reader = csv::ReaderBuilder::new()
            .comment(Some(b'#'))
            .from_reader(csv.as_bytes());
        let rows: Vec<csv::StringRecord> = reader.records().map(|r| r.unwrap()).collect();
        assert_eq!(rows.len(), 100);
        // The second series' tenth point, at full precision, its quoted names whole.
        let row = &rows[59];
        assert_eq!(&row[0], "magnitude");
        assert_eq!(&row[1], "measured, x");
        assert_eq!(&row[2], "frequency, Hz");
        assert_eq!(row[3].parse::<f64>().unwrap(), 10f64.powf(0.9));
        assert!((row[5].parse::<f64>().unwrap() + 0.9 * 19.0).abs() < 1e-9);
    }

    #[test]
    fn a_png_is_written_and_an_unknown_extension_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let fig = figure();
        let png = dir.path().join("b.png");
        fig.write(&png).unwrap();
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        let e = fig
            .write(&dir.path().join("b.pdf"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("b.pdf") && e.contains(".svg or .png"), "{e}");
    }
}
