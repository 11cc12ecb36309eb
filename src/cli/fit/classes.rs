//! `fit --model`/`--compare`: the richer hysteresis classes — a class stored in the
//! session, the Prandtl–Ishlinskii report, and every class side by side.

use super::*;

/// Stores the fit in the session: classic Bouc–Wen in `model.x`/`model.y` (and the
/// session's class back to Bouc–Wen), a richer class in `model.x_class`/`model.y_class`
/// with `model.class` naming it (the Bouc–Wen model, where the session has one, stays
/// for the tools that need that class).
pub(super) fn save_class_model(
    path: &Path,
    args: &FitArgs,
    fit: &ClassFit,
    bouc_wen: Option<&FitResult>,
) -> Result<()> {
    let mut session = if path.exists() {
        Session::load(path)?
    } else {
        Session::paper_platform()?
    };
    let class_model = fit.class_model();
    if class_model.is_none()
        && let Some(r) = bouc_wen
    {
        match args.axis {
            Axis::X => session.model.x = Some(r.params),
            Axis::Y => session.model.y = Some(r.params),
        }
    }
    match args.axis {
        Axis::X => session.model.x_class = class_model,
        Axis::Y => session.model.y_class = class_model,
    }
    session.model.class = fit.class();
    // Keep the other axis's part of the provenance.
    let this = format!(
        "{}: {} fitted to {} by {} (seed {}), RMSE {:.2} nm",
        args.axis.name().to_uppercase(),
        fit.class().name(),
        args.sweep.display(),
        args.method.name(),
        args.seed,
        fit.rmse_um() * 1e3
    );
    let other_prefix = format!("{}:", args.axis.other().name().to_uppercase());
    let other: Vec<&str> = session
        .model
        .source
        .split("; ")
        .filter(|p| p.starts_with(&other_prefix))
        .collect();
    session.model.source = match args.axis {
        Axis::X => std::iter::once(this.as_str())
            .chain(other)
            .collect::<Vec<_>>()
            .join("; "),
        Axis::Y => other
            .into_iter()
            .chain(std::iter::once(this.as_str()))
            .collect::<Vec<_>>()
            .join("; "),
    };
    session.save(path)?;
    eprintln!(
        "saved the {} model to {}",
        args.axis.name().to_uppercase(),
        path.display()
    );
    Ok(())
}

/// The Prandtl–Ishlinskii fit's JSON.
#[derive(Serialize)]
pub(super) struct PiJson<'a> {
    model: &'static str,
    params: &'a piezo_workbench::hysteresis::prandtl_ishlinskii::PrandtlIshlinskii,
    rmse_um: f64,
    parameter_count: usize,
    evaluations: usize,
    wall_s: f64,
    initial_state: &'static str,
    /// The plays' states at the first sample, V.
    z0_v: &'a [f64],
    /// Where the free start found the stack at rest, V.
    rest_v: Option<f64>,
    /// Whether every branch rises with the voltage over the record (the inverse is
    /// unique).
    monotone: bool,
    method: &'static str,
    seed: u64,
    axis: &'static str,
    samples: usize,
    sweep: &'a str,
    warnings: Vec<String>,
}

pub(super) fn print_pi(
    args: &FitArgs,
    r: &PiFit,
    parameter_count: usize,
    samples: usize,
) -> Result<()> {
    let mut warnings = Vec::new();
    if !r.monotone {
        warnings.push(
            "a branch falls with rising voltage somewhere in the record's range: the inverse is not unique there".to_owned(),
        );
    }
    let json = PiJson {
        model: HysteresisClass::PrandtlIshlinskii.name(),
        params: &r.model,
        rmse_um: r.rmse_um,
        parameter_count,
        evaluations: r.evaluations,
        wall_s: r.wall_s,
        initial_state: args.initial_state.name(),
        z0_v: &r.z0_v,
        rest_v: r.rest_v,
        monotone: r.monotone,
        method: args.method.name(),
        seed: args.seed,
        axis: args.axis.name(),
        samples,
        sweep: args.sweep.to_str().unwrap_or(""),
        warnings,
    };
    let mut rows = vec![
        row("a1 (linear)", r.model.linear_um_per_v, 6, "µm/V", ""),
        row(
            "a2 (quadratic)",
            r.model.quadratic_um_per_v2 * 1e3,
            6,
            "nm/V²",
            "",
        ),
        row("x0", r.model.x0_um, 4, "µm", ""),
    ];
    for (t, w) in r.model.thresholds_v.iter().zip(&r.model.weights_um_per_v) {
        rows.push(row(format!("w at r = {t:.1} V"), *w, 6, "µm/V", ""));
    }
    rows.push(row("RMSE", r.rmse_um * 1e3, 2, "nm", ""));
    rows.push(row("wall time", r.wall_s * 1e3, 1, "ms", ""));
    emit(
        args.json.json,
        &json,
        &format!(
            "Prandtl–Ishlinskii fit of {} ({} axis, {} samples)",
            args.sweep.display(),
            args.axis.name().to_uppercase(),
            samples
        ),
        &rows,
    )
}

/// One class of the comparison.
#[derive(Serialize)]
pub(super) struct ClassRowJson {
    model: &'static str,
    rmse_um: f64,
    parameter_count: usize,
    wall_s: f64,
    /// RMSE relative to classic Bouc–Wen's on the same record.
    relative_to_bouc_wen: f64,
}

#[derive(Serialize)]
pub(super) struct CompareJson<'a> {
    sweep: &'a str,
    axis: &'static str,
    samples: usize,
    initial_state: &'static str,
    seed: u64,
    classes: Vec<ClassRowJson>,
}

/// Every class on the record, side by side.
pub(super) fn compare(args: &FitArgs, record: &AxisRecord, settings: &FitSettings) -> Result<()> {
    let fits = piezo_workbench::identify::classes::compare(
        &record.voltage_v,
        &record.displacement_um,
        settings,
    )
    .map_err(|e| anyhow!("{}: {e}", args.sweep.display()))?;
    let base = fits
        .iter()
        .find(|f| f.class() == HysteresisClass::BoucWen)
        .map_or(f64::NAN, ClassFit::rmse_um);
    let classes: Vec<ClassRowJson> = fits
        .iter()
        .map(|f| ClassRowJson {
            model: f.class().name(),
            rmse_um: f.rmse_um(),
            parameter_count: f.parameter_count(),
            wall_s: f.wall_s(),
            relative_to_bouc_wen: f.rmse_um() / base,
        })
        .collect();
    let rows: Vec<_> = classes
        .iter()
        .map(|c| {
            row(
                format!(
                    "{} ({} parameters, {:.0} ms)",
                    c.model,
                    c.parameter_count,
                    c.wall_s * 1e3
                ),
                c.rmse_um * 1e3,
                2,
                "nm",
                "",
            )
        })
        .collect();
    let json = CompareJson {
        sweep: args.sweep.to_str().unwrap_or(""),
        axis: args.axis.name(),
        samples: record.voltage_v.len(),
        initial_state: args.initial_state.name(),
        seed: args.seed,
        classes,
    };
    emit(
        args.json.json,
        &json,
        &format!("Hysteresis classes on {} (RMSE)", args.sweep.display()),
        &rows,
    )
}
