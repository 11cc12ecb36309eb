//! `report`: the session's parts run through the job layer and written as one
//! self-contained page with its plots, their data and `report.json`.

use std::ops::ControlFlow;
use std::path::PathBuf;

use anyhow::{Context as _, Result};
use indicatif::{ProgressBar, ProgressStyle};
use piezo_workbench::choice::Choice;
use piezo_workbench::report::{Part, ReportProgress, ReportSpec};
use serde::Serialize;

use super::{JsonOpt, SessionOpt, StageOpt, choice, open_stage};

/// `report` arguments.
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    #[command(flatten)]
    session: SessionOpt,
    #[command(flatten)]
    stage: StageOpt,
    /// The parts, comma-separated, in the page's order (default: every part the session
    /// can make; a named part it cannot make is an error).
    #[arg(long, value_delimiter = ',', value_parser = choice::<Part>())]
    what: Vec<Part>,
    /// The folder written: index.html, NAME.svg/.png/.csv per plot, report.json.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    json: JsonOpt,
}

#[derive(Serialize)]
struct Summary {
    index: String,
    index_bytes: usize,
    parts: Vec<&'static str>,
    skipped: Vec<String>,
    plots: Vec<String>,
    wall_s: f64,
}

impl ReportArgs {
    /// Runs the parts and writes the page.
    pub fn run(&self) -> Result<()> {
        let started = std::time::Instant::now();
        let session = self.session.load()?;
        let mut spec = ReportSpec::all(session, self.session.session.clone());
        if !self.what.is_empty() {
            spec.parts = self.what.clone();
            spec.strict = true;
        }
        let mut stage = open_stage(&self.stage.stage, &spec.session)?;
        let bar = ProgressBar::new(spec.parts.len() as u64);
        bar.set_style(
            ProgressStyle::with_template("report [{bar:30}] {pos}/{len} parts  {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        let report =
            piezo_workbench::report::run(&spec, &mut *stage, &mut |p: &ReportProgress| {
                bar.set_position(p.index as u64);
                bar.set_message(p.part.name());
                ControlFlow::Continue(())
            })?;
        bar.finish_and_clear();
        let written = piezo_workbench::report::write(&report, &self.out)
            .with_context(|| format!("writing the report into {}", self.out.display()))?;
        let summary = Summary {
            index: written.index.display().to_string(),
            index_bytes: written.index_bytes,
            parts: report.sections.iter().map(|s| s.part.name()).collect(),
            skipped: report
                .skipped
                .iter()
                .map(|(p, why)| format!("{}: {why}", p.name()))
                .collect(),
            plots: written.plots,
            wall_s: started.elapsed().as_secs_f64(),
        };
        if self.json.json {
            outln!("{}", serde_json::to_string_pretty(&summary)?)?;
        } else {
            outln!(
                "wrote {} ({} bytes) in {:.1} s: parts {}; plots {}",
                summary.index,
                summary.index_bytes,
                summary.wall_s,
                summary.parts.join(", "),
                summary.plots.join(", ")
            )?;
            for s in &summary.skipped {
                outln!("skipped {s}")?;
            }
        }
        Ok(())
    }
}
