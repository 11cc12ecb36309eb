//! The report: one self-contained page a colleague can open, with the session's
//! provenance and, per part, the plots (inline SVG) and the tables of what was measured
//! (issue 33). Each plot is also written as `NAME.svg`, `NAME.png` and the `NAME.csv`
//! behind it, and `report.json` holds every part's figures and the data its plots draw.
//!
//! The report runs its measurements through the job layer ([`crate::jobs`]): the
//! figures on the page are the figures `experiment`, `fit`, `tune` and `track` print for
//! the same session and stage. `--plot` on those commands draws the same [`Figure`]s.
//!
//! Depends on: jobs, control, experiments, identify, plant, session. Knows nothing of
//! threads or egui.

mod closed_loop;
mod html;
mod loop_parts;
pub mod plot;
mod run_parts;

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use serde::Serialize;

pub use closed_loop::closed_loop_figures;
pub use loop_parts::{plant_figure, sweep_figure, tune_figure};
pub use plot::{Figure, Mark, Panel, PlotError, Series, Style, check_format};
pub use run_parts::{airborne_figures, fit_figures, track_figures};

use crate::choice::Choice;
use crate::jobs::{JobError, Observer};
use crate::session::Session;
use crate::stage::Stage;

/// One part of the report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Part {
    /// The session's measured plant over its fitted model, per path.
    Plant,
    /// A hysteresis record made on the stage, fitted.
    Fit,
    /// The session's feedback design on the measured plant: the loop at the plant input.
    Tune,
    /// That loop measured on the stage beside its prediction, and its shaped step.
    ClosedLoop,
    /// A circle under each controller the session can run.
    Tracking,
    /// The airborne preset: the residual against the bound, and their spectra.
    Airborne,
}

impl Choice for Part {
    const WHAT: &'static str = "report part";
    const ALL: &'static [Self] = &[
        Part::Plant,
        Part::Fit,
        Part::Tune,
        Part::ClosedLoop,
        Part::Tracking,
        Part::Airborne,
    ];
    fn name(self) -> &'static str {
        match self {
            Part::Plant => "plant",
            Part::Fit => "fit",
            Part::Tune => "tune",
            Part::ClosedLoop => "closed-loop",
            Part::Tracking => "tracking",
            Part::Airborne => "airborne",
        }
    }
    fn help(self) -> &'static str {
        match self {
            Part::Plant => "the measured plant over the fitted model",
            Part::Fit => "a hysteresis record, fitted",
            Part::Tune => "the feedback design's loop at the plant input",
            Part::ClosedLoop => "the loop measured beside its prediction, and the step",
            Part::Tracking => "a circle under each controller",
            Part::Airborne => "the airborne preset's residual and spectra",
        }
    }
}

/// What to report on.
#[derive(Debug, Clone)]
pub struct ReportSpec {
    /// The session.
    pub session: Session,
    /// Where it was read from (for the provenance; `None` for the built-in one).
    pub session_path: Option<PathBuf>,
    /// The parts, in the order they appear.
    pub parts: Vec<Part>,
    /// Whether the parts were asked for by name: then a part the session cannot make is
    /// an error; otherwise it is skipped with a note.
    pub strict: bool,
    /// The airborne part's preset (the moving one, 10 s, seed 1 by default).
    pub airborne: crate::control::airborne::AirborneConfig,
}

impl ReportSpec {
    /// Every part, skipping those the session cannot make.
    pub fn all(session: Session, session_path: Option<PathBuf>) -> Self {
        Self {
            session,
            session_path,
            parts: Part::ALL.to_vec(),
            strict: false,
            airborne: crate::control::airborne::AirborneConfig::default(),
        }
    }
}

/// Where the report is: which part, and how far into it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReportProgress {
    /// The part running.
    pub part: Part,
    /// Its place among the parts (0-based), and how many there are.
    pub index: usize,
    /// How many parts.
    pub of: usize,
}

/// One part, made.
#[derive(Debug, Clone)]
pub struct Section {
    /// The part.
    pub part: Part,
    /// Its heading.
    pub title: String,
    /// Tables: (caption, header, rows).
    pub tables: Vec<Table>,
    /// Lines of text under the heading (what ran, on what).
    pub notes: Vec<String>,
    /// The plots.
    pub figures: Vec<Figure>,
    /// The job's output and the data the plots draw, as `report.json` carries it.
    pub json: serde_json::Value,
}

/// A table of figures.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Table {
    /// What it holds.
    pub caption: String,
    /// Column names.
    pub header: Vec<String>,
    /// Rows, as text.
    pub rows: Vec<Vec<String>>,
}

/// Where the figures came from.
#[derive(Debug, Clone, Serialize)]
pub struct Provenance {
    /// The session file, or "built-in paper platform".
    pub session: String,
    /// SHA-256 of the session as it was reported on (its JSON).
    pub session_sha256: String,
    /// The stage the jobs ran on.
    pub stage: String,
    /// When the plant was measured, on what and how (absent without a plant).
    pub plant: Option<crate::plant::Provenance>,
    /// The workbench's version.
    pub workbench: String,
    /// When the report was made, UTC.
    pub generated_utc: String,
}

/// A made report.
#[derive(Debug, Clone)]
pub struct Report {
    /// Where the figures came from.
    pub provenance: Provenance,
    /// The parts made.
    pub sections: Vec<Section>,
    /// The parts skipped, and why.
    pub skipped: Vec<(Part, String)>,
}

/// Makes every part `spec` asks for, on `stage`, in order; the observer hears each part
/// as it starts and may stop the report there ([`JobError::Stopped`]). A part the
/// session cannot make (no plant, no model) is skipped with its reason unless the parts
/// were named ([`ReportSpec::strict`]); a part that fails fails the report.
pub fn run(
    spec: &ReportSpec,
    stage: &mut dyn Stage,
    observer: &mut dyn Observer<ReportProgress>,
) -> Result<Report, JobError> {
    let session = &spec.session;
    let json = serde_json::to_vec(session).unwrap_or_default();
    let provenance = Provenance {
        session: spec.session_path.as_ref().map_or_else(
            || "built-in paper platform".to_string(),
            |p| p.display().to_string(),
        ),
        session_sha256: crate::session::sha256_hex(&json),
        stage: stage.name(),
        plant: session.plant.as_ref().map(|p| p.provenance.clone()),
        workbench: env!("CARGO_PKG_VERSION").to_string(),
        generated_utc: crate::plant::utc_now_rfc3339(),
    };
    let mut sections = Vec::new();
    let mut skipped = Vec::new();
    for (index, &part) in spec.parts.iter().enumerate() {
        let progress = ReportProgress {
            part,
            index,
            of: spec.parts.len(),
        };
        if observer.observe(&progress) == ControlFlow::Break(()) {
            return Err(JobError::Stopped);
        }
        match make(part, spec, stage) {
            Ok(section) => sections.push(section),
            Err(JobError::Setup(e)) if !spec.strict => skipped.push((part, e.to_string())),
            Err(e) => return Err(e),
        }
    }
    Ok(Report {
        provenance,
        sections,
        skipped,
    })
}

fn make(part: Part, spec: &ReportSpec, stage: &mut dyn Stage) -> Result<Section, JobError> {
    let session = &spec.session;
    match part {
        Part::Plant => loop_parts::plant(session),
        Part::Fit => run_parts::fit(session, stage),
        Part::Tune => loop_parts::tune(session),
        Part::ClosedLoop => closed_loop::closed_loop(session, stage),
        Part::Tracking => run_parts::tracking(session, stage),
        Part::Airborne => run_parts::airborne(session, spec.airborne, stage),
    }
}

/// What [`write`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Written {
    /// `DIR/index.html`.
    pub index: PathBuf,
    /// Its size, bytes.
    pub index_bytes: usize,
    /// Every plot's stem (`DIR/NAME.svg`, `.png`, `.csv`).
    pub plots: Vec<String>,
}

/// Why the report could not be written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// A plot failed.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// A file failed.
    #[error("{path}: {error}")]
    Io {
        /// The file or folder.
        path: String,
        /// Why.
        error: std::io::Error,
    },
}

/// Writes `report` into `dir` (made if missing): `index.html`, each plot's SVG, PNG and
/// CSV, and `report.json`. Every file goes through a temporary, so a failed write leaves
/// any previous report's file whole.
pub fn write(report: &Report, dir: &Path) -> Result<Written, WriteError> {
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |error| WriteError::Io { path, error }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut svgs = Vec::new();
    let mut plots = Vec::new();
    for section in &report.sections {
        let mut drawn = Vec::new();
        for figure in &section.figures {
            drawn.push(figure.write_all(dir)?);
            plots.push(figure.name.clone());
        }
        svgs.push(drawn);
    }
    let page = html::page(report, &svgs);
    let index = dir.join("index.html");
    crate::atomic_file::write(&index, page.as_bytes()).map_err(io(&index))?;
    let json = serde_json::json!({
        "provenance": report.provenance,
        "parts": report
            .sections
            .iter()
            .map(|s| (s.part.name().to_string(), s.json.clone()))
            .collect::<serde_json::Map<_, _>>(),
        "skipped": report
            .skipped
            .iter()
            .map(|(p, why)| serde_json::json!({"part": p.name(), "why": why}))
            .collect::<Vec<_>>(),
        "plots": plots,
    });
    let json_path = dir.join("report.json");
    let text = serde_json::to_string_pretty(&json).unwrap_or_default();
    crate::atomic_file::write(&json_path, text.as_bytes()).map_err(io(&json_path))?;
    Ok(Written {
        index,
        index_bytes: page.len(),
        plots,
    })
}

/// At most `n` evenly spaced items of `v` (every item when it has fewer): a plot of a
/// million ticks draws no better than one of a few thousand.
pub fn thin<T: Copy>(v: &[T], n: usize) -> Vec<T> {
    thin_indices(v.len(), n).map(|i| v[i]).collect()
}

/// The indices [`thin`] keeps of `len` items: all of them, or `n` evenly spaced from the
/// first to the last.
pub fn thin_indices(len: usize, n: usize) -> impl Iterator<Item = usize> {
    let all = len <= n || n < 2;
    let keep = if all { len } else { n };
    (0..keep).map(move |i| if all { i } else { i * (len - 1) / (n - 1) })
}

/// A number for a table: `digits` decimals, "—" when not finite.
pub(crate) fn num(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else if v.is_nan() {
        "—".into()
    } else if v > 0.0 {
        "∞".into()
    } else {
        "−∞".into()
    }
}
