//! `geometry`: the mechanism's closed-form and FE results and the design targets.

use std::path::PathBuf;

use anyhow::{Context, Result};
use piezo_workbench::geometry::{self, Geometry};

use super::table::{print_table, row};
use super::{JsonOpt, SessionOpt};

/// `geometry`: the mechanism's closed-form and FE results and the design targets.
#[derive(Debug, clap::Args)]
pub struct GeometryArgs {
    #[command(flatten)]
    pub session: SessionOpt,
    /// Change a parameter, by field name or paper symbol: `--set t=0.8`.
    #[arg(long = "set", value_name = "NAME=VALUE")]
    pub set: Vec<String>,
    #[command(flatten)]
    pub json: JsonOpt,
    /// Write the session, with the changed geometry, to this file.
    #[arg(long)]
    pub save_session: Option<PathBuf>,
    /// With --save-session: carry the geometry into the stage (strokes, modes).
    #[arg(long, requires = "save_session")]
    pub apply_to_stage: bool,
}

/// Runs the analysis and prints it.
pub fn run(args: &GeometryArgs) -> Result<()> {
    let mut session = args.session.load()?;
    let mut g: Geometry = session.geometry;
    for assignment in &args.set {
        g.set_assignment(assignment)?;
    }
    let analysis = geometry::analyse(&g).context("solving the FE model")?;
    let r = &analysis.report;
    if let Some(out) = args.save_session.as_deref() {
        session.geometry = g;
        if args.apply_to_stage {
            session
                .apply_geometry_to_stage()
                .context("carrying the geometry into the stage")?;
        }
        session.save(out)?;
        eprintln!("wrote session {}", out.display());
    }
    if args.json.json {
        outln!("{}", serde_json::to_string_pretty(r)?)?;
        return Ok(());
    }
    let cf = &r.closed_form;
    let fem = &r.fem;
    print_table(
        "Closed form (SPEC §2)",
        &[
            row("amplification", cf.amp, 3, "", ""),
            row("amplification, loaded X", cf.amp_loaded_x, 3, "", ""),
            row("amplification, loaded Y", cf.amp_loaded_y, 3, "", ""),
            row("input stiffness K_in", cf.k_in_n_per_um, 2, "N/µm", "~12"),
            row("output stiffness K_out", cf.k_out_n_per_um, 3, "N/µm", ""),
            row("guide load K_px", cf.k_px_n_per_mm, 1, "N/mm", ""),
            row("guide load K_py", cf.k_py_n_per_mm, 1, "N/mm", ""),
            row("PZT loaded stroke", cf.u_pzt_um, 2, "µm", ""),
            row("travel X", cf.travel_x_um, 2, "µm", "54.09"),
            row("travel Y", cf.travel_y_um, 2, "µm", "54.48"),
            row("f1 X (Eq. 10)", cf.f1_x_hz, 1, "Hz", ""),
            row("f1 Y (Eq. 10)", cf.f1_y_hz, 1, "Hz", ""),
        ],
    )?;
    outln!()?;
    let mut rows = vec![
        row("amplification X", fem.amp[0], 3, "", "3.22"),
        row("amplification Y", fem.amp[1], 3, "", "3.27"),
        row("output X at 150 N", fem.output_150n_um[0], 2, "µm", "40.70"),
        row("output Y at 150 N", fem.output_150n_um[1], 2, "µm", "41.74"),
        row("max stress at 150 N", fem.max_stress_mpa, 2, "MPa", "82.28"),
        row("travel X", fem.travel_x_um, 2, "µm", ""),
        row("travel Y", fem.travel_y_um, 2, "µm", ""),
        row("coupling X→Y", fem.coupling_x_to_y_pct, 3, "%", ""),
        row("coupling Y→X", fem.coupling_y_to_x_pct, 3, "%", ""),
        row(
            "stress at full stroke",
            fem.max_stress_full_stroke_mpa,
            1,
            "MPa",
            "",
        ),
    ];
    let paper = ["386.45", "458.78", "462.28"];
    let names = ["mode 1", "mode 2", "mode 3"];
    for (i, f) in fem.modes_hz.iter().enumerate().take(3) {
        rows.push(row(names[i], *f, 2, "Hz", paper[i]));
    }
    print_table(
        &format!(
            "Planar beam FE ({} nodes, {} elements, {} DOF)",
            fem.nodes, fem.elements, fem.dofs
        ),
        &rows,
    )?;
    outln!()?;
    outln!("Design targets (SPEC Table 1)")?;
    for t in &r.targets {
        outln!(
            "  {:<24} {:>10.3} {} {:>8.2}  {}  margin {:+.1} %",
            t.name,
            t.value,
            if t.kind == "min" { "≥" } else { "≤" },
            t.limit,
            if t.pass { "pass" } else { "FAIL" },
            t.margin_pct
        )?;
    }
    Ok(())
}
