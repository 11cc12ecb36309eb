//! `tune`: the auto-tuner on the session's measured plant, and the controller export.

use std::path::PathBuf;

use anyhow::{Context, Result};
use piezo_workbench::control::Structure;
use piezo_workbench::control::autotune::{Constraints, Family, Objective, Robust, TuneSettings};
use piezo_workbench::control::feedback::AxisDesign;
use piezo_workbench::jobs::tune::TuneSpec;
use serde::Serialize;

use super::figures::FiguresJson;
use super::table::{emit, row};
use super::{JsonOpt, SessionOpt, choice};

/// `tune` arguments.
#[derive(Debug, clap::Args)]
pub struct TuneArgs {
    /// The feedback structure to design.
    #[arg(long, value_parser = choice::<Structure>(), default_value = "irc")]
    pub controller: Structure,
    /// What to optimise.
    #[arg(long, value_parser = choice::<Objective>(), default_value = "bandwidth")]
    pub objective: Objective,
    #[command(flatten)]
    pub session: SessionOpt,
    /// Write the session with the tuned controller here (the session's other sections
    /// unchanged; the previous file survives a failed write).
    #[arg(long)]
    pub save_session: Option<PathBuf>,
    /// Also write the designed controller, in the format its extension names: .json
    /// (second-order sections plus gains), .pyrpl.json (PyRPL's IIR and PID set-up), .py
    /// (a python-control script), .m (a MATLAB script).
    #[arg(long)]
    pub export: Option<PathBuf>,
    /// `--export FILE.pyrpl.json`: the IIR's decimation from 125 MHz (the damping block
    /// runs at 125 MHz / loops).
    #[arg(long, default_value_t = 1000)]
    pub loops: u32,
    /// Also draw the designed loop at the plant input on the measured plant (Bode, with
    /// the margins marked) to this .svg or .png.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    #[command(flatten)]
    pub json: JsonOpt,
}

#[derive(Serialize)]
struct AxisJson<'a> {
    predicted: FiguresJson,
    robust: &'a Robust,
    active_constraint: &'a str,
    step: Option<piezo_workbench::control::autotune::StepPrediction>,
    objective_value: f64,
    bandwidth_without_gain_span_hz: f64,
    evaluations: usize,
}

#[derive(Serialize)]
struct Gains<'a> {
    x: &'a AxisDesign,
    y: &'a AxisDesign,
}

#[derive(Serialize)]
struct TuneJson<'a> {
    controller: &'static str,
    objective: &'static str,
    gains: Gains<'a>,
    /// The worse axis's figures on the measured plant.
    predicted: FiguresJson,
    /// The worst over both axes and every plant of the family.
    robust: Robust,
    active_constraint: String,
    constraints: Constraints,
    family: Family,
    wall_s: f64,
    axes: [AxisJson<'a>; 2],
}

impl TuneArgs {
    /// Runs it.
    pub fn run(&self) -> Result<()> {
        let mut session = self.session.load()?;
        let settings = TuneSettings {
            structure: self.controller,
            objective: self.objective,
            ..TuneSettings::default()
        };
        if let Some(path) = &self.plot {
            piezo_workbench::report::check_format(path)?;
        }
        let spec = TuneSpec::new(&session, settings.clone())?;
        let tuned =
            piezo_workbench::jobs::tune::run(&spec, &mut piezo_workbench::jobs::unobserved)?;
        let [x, y] = &tuned.axes;
        let worse = tuned.worse_axis();
        let robust = tuned.robust();
        let pred = FiguresJson::worse_of(&x.predicted, &y.predicted);
        let pred_input = x.predicted.plant_input.worse(&y.predicted.plant_input);
        tuned.apply(&mut session.control);
        if let Some(path) = &self.plot {
            let plant = session
                .plant
                .as_ref()
                .ok_or_else(|| anyhow::anyhow!("--plot: the session has no measured plant"))?;
            let (figure, _, _) = piezo_workbench::report::tune_figure(plant, &session.control);
            super::draw(
                path,
                "tune_loop",
                "the designed loop at the plant input",
                vec![figure],
                2,
            )?;
        }
        if let Some(path) = &self.export {
            use piezo_workbench::control::export_script::{ScriptLanguage, script};
            let name = path.to_string_lossy().to_lowercase();
            enum Format {
                Sections,
                Pyrpl,
                Script(ScriptLanguage),
            }
            let format = if name.ends_with(".py") {
                Format::Script(ScriptLanguage::PythonControl)
            } else if name.ends_with(".m") {
                Format::Script(ScriptLanguage::Matlab)
            } else if name.ends_with(".pyrpl.json") {
                Format::Pyrpl
            } else if name.ends_with(".json") {
                Format::Sections
            } else {
                anyhow::bail!(
                    "--export {}: the format is chosen by the extension: .json (second-order sections), .pyrpl.json (PyRPL's IIR and PID set-up), .py (a python-control script) or .m (a MATLAB script)",
                    path.display()
                );
            };
            let text = match format {
                Format::Pyrpl => serde_json::to_string_pretty(
                    &piezo_workbench::board::pyrpl_export::export(
                        &session.control,
                        &session.hardware,
                        self.loops,
                    )
                    .with_context(|| format!("--export {}", path.display()))?,
                )?,
                Format::Sections => {
                    serde_json::to_string_pretty(&piezo_workbench::control::export::export(
                        &session.control,
                        (
                            session.stage.x.amplifier.min_v,
                            session.stage.x.amplifier.max_v,
                        ),
                    ))?
                }
                Format::Script(language) => {
                    let Some(plant) = session.plant.as_ref() else {
                        anyhow::bail!(
                            "--export: the script builds the measured plant, and the session has none"
                        );
                    };
                    script(&session.control, plant, language)
                }
            };
            piezo_workbench::atomic_file::write(path, text.as_bytes())
                .with_context(|| format!("writing the controller to {}", path.display()))?;
            eprintln!("wrote the controller to {}", path.display());
        }
        if let Some(path) = &self.save_session {
            let mut target = if path.exists() {
                piezo_workbench::session::Session::load(path)?
            } else {
                session.clone()
            };
            target.control.take_feedback(&session.control);
            target.save(path)?;
            eprintln!("saved the tuned controller to {}", path.display());
        }
        let out = TuneJson {
            controller: self.controller.name(),
            objective: self.objective.name(),
            gains: Gains {
                x: &x.design,
                y: &y.design,
            },
            predicted: pred,
            robust: robust.clone(),
            active_constraint: worse.active_constraint.clone(),
            constraints: settings.constraints,
            family: settings.family,
            wall_s: tuned.wall_s,
            axes: [x, y].map(|a| AxisJson {
                predicted: FiguresJson::of(&a.predicted),
                robust: &a.robust,
                active_constraint: &a.active_constraint,
                step: a.step,
                objective_value: a.objective_value,
                bandwidth_without_gain_span_hz: a.bandwidth_without_gain_span_hz,
                evaluations: a.evaluations,
            }),
        };
        emit(
            self.json.json,
            &out,
            &format!(
                "Auto-tuned {} ({}), on the measured plant and {} plants around it",
                self.controller.label(),
                self.objective.name(),
                robust.plants
            ),
            &[
                row("bandwidth X", x.predicted.bandwidth_hz, 1, "Hz", ""),
                row("bandwidth Y", y.predicted.bandwidth_hz, 1, "Hz", ""),
                row(
                    "worst bandwidth (family)",
                    robust.bandwidth_hz.0,
                    1,
                    "Hz",
                    "",
                ),
                row(
                    "without the gain span X",
                    x.bandwidth_without_gain_span_hz,
                    1,
                    "Hz",
                    "",
                ),
                row(
                    "without the gain span Y",
                    y.bandwidth_without_gain_span_hz,
                    1,
                    "Hz",
                    "",
                ),
                row(
                    "plant input: gain margin",
                    pred_input.gain_margin_db,
                    2,
                    "dB",
                    "≥ 6",
                ),
                row(
                    "plant input: phase margin",
                    pred_input.phase_margin_deg,
                    1,
                    "°",
                    "≥ 45",
                ),
                row("plant input: Ms", pred_input.ms_db, 2, "dB", "≤ 6"),
                row(
                    "plant input: disk margin",
                    pred_input.disk_margin,
                    3,
                    "",
                    "",
                ),
                row(
                    "family and gain span: worst Ms",
                    robust.span_ms_db,
                    2,
                    "dB",
                    "≤ 8",
                ),
                row(
                    "family and gain span: stable",
                    if robust.span_stable { 1.0 } else { 0.0 },
                    0,
                    "",
                    "1",
                ),
                row("worst peak |T|", robust.peak_t_db, 2, "dB", "≤ 1"),
                row(
                    "family: worst gain margin at the plant input",
                    robust.plant_input.gain_margin_db,
                    2,
                    "dB",
                    "",
                ),
                row(
                    "family: worst phase margin at the plant input",
                    robust.plant_input.phase_margin_deg,
                    1,
                    "°",
                    "",
                ),
                row(
                    "step overshoot X (model)",
                    x.step.map_or(f64::NAN, |s| s.overshoot_pct),
                    1,
                    "%",
                    "≤ 5",
                ),
                row(
                    "step settling X (model)",
                    x.step.map_or(f64::NAN, |s| s.settling_s * 1e3),
                    2,
                    "ms",
                    "≤ 5",
                ),
                row("wall time", tuned.wall_s, 2, "s", ""),
            ],
        )?;
        if !self.json.json {
            eprintln!("active constraint: {}", worse.active_constraint);
        }
        Ok(())
    }
}
