//! `fit` and `synth`: identification from the command line.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use indicatif::{ProgressBar, ProgressStyle};
use piezo_workbench::drive_file::Drive;
use piezo_workbench::hysteresis::BoucWenParams;
use piezo_workbench::identify::synth::synthetic_displacement_in;
use piezo_workbench::identify::{
    Bounds, FitResult, FitSettings, FreeParams, InitialState, Method, Progress,
};
use piezo_workbench::session::Session;
use piezo_workbench::stage::Axis;
use piezo_workbench::sweep::{AxisRecord, ColumnMap, ImportOptions, Sweep};
use serde::Serialize;

use super::table::{emit, row};
use super::{JsonOpt, choice};
use piezo_workbench::hysteresis::Discretisation;
use piezo_workbench::hysteresis::class::HysteresisClass;
use piezo_workbench::identify::classes::ClassFit;
use piezo_workbench::identify::prandtl_ishlinskii::PiFit;
use piezo_workbench::jobs::fit::FitSpec;

mod classes;
mod synth;
use classes::{compare, print_pi, save_class_model};
pub use synth::synth;

/// `fit`: the Bouc–Wen model fitted to a recorded sweep.
#[derive(Debug, clap::Args)]
pub struct FitArgs {
    /// The sweep (CSV; columns found by header name and unit).
    pub sweep: PathBuf,
    /// The axis to fit.
    #[arg(long, value_parser = choice::<Axis>(), default_value = "x")]
    pub axis: Axis,
    /// Explicit 1-based columns for files without a header, e.g. t=2,u=4,x=3 (or x=3:nm).
    #[arg(long)]
    pub columns: Option<String>,
    /// Global optimiser.
    #[arg(long, value_parser = choice::<Method>(), default_value = "hgapso")]
    pub method: Method,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Most generations of the global search.
    #[arg(long)]
    pub generations: Option<usize>,
    /// Population size.
    #[arg(long)]
    pub population: Option<usize>,
    /// Fit the offset x0 (the default: a conditioned rig is zeroed at rest, where the
    /// model's h is not 0); kept for scripts that pass it.
    #[arg(long, conflicts_with = "fix_x0")]
    pub fit_x0: bool,
    /// Hold x0 at 0 instead of fitting it.
    #[arg(long)]
    pub fix_x0: bool,
    /// Fit the exponent n too.
    #[arg(long)]
    pub fit_n: bool,
    /// How the model is stepped: `exact` (rate independent) or `paper` (SPEC §3's
    /// explicit step, for comparison with the paper).
    #[arg(long, value_parser = choice::<Discretisation>(), default_value = "exact")]
    pub discretisation: Discretisation,
    /// Override the search box, e.g. k=0.1:1,alpha=-0.5:0.5.
    #[arg(long)]
    pub bounds: Option<String>,
    /// Keep the search box as a wall (by default a bound the best point ends on is
    /// widened and the fit run again, at most twice).
    #[arg(long)]
    pub strict_bounds: bool,
    /// The hysteretic state at the first sample: `free` (searched as h0), `rest` (h = 0,
    /// a virgin stack) or `conditioned` (cycled over the record's range, SPEC §3).
    #[arg(long, value_parser = choice::<InitialState>(), default_value = "free")]
    pub initial_state: InitialState,
    /// The hysteresis class: `bouc-wen` (SPEC §3), `asymmetric-bouc-wen` (with a δ·u²
    /// input term) or `prandtl-ishlinskii` (twelve play operators and a quadratic input
    /// function).
    #[arg(long, value_parser = choice::<HysteresisClass>(), default_value = "bouc-wen")]
    pub model: HysteresisClass,
    /// Fit every class and list them side by side (RMSE, parameter count, wall time).
    #[arg(long, conflicts_with_all = ["save_session", "out"])]
    pub compare: bool,
    #[command(flatten)]
    pub json: JsonOpt,
    /// Store the fitted model in this session file (created from the default if absent).
    #[arg(long)]
    pub save_session: Option<PathBuf>,
    /// Write t, u, measured, model and residual to this CSV.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also draw the record against the fitted model and the residual to this .svg or
    /// .png.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// `synth`: a synthetic sweep from the discrete Bouc–Wen model.
#[derive(Debug, clap::Args)]
pub struct SynthArgs {
    /// Model, e.g. k=0.36,alpha=0.06,beta=0.008,gamma=0.004 (n, x0 optional).
    #[arg(long)]
    pub params: String,
    /// Voltage CSV (`u_v` or `x_v`, optionally `t_s`).
    #[arg(long)]
    pub input: PathBuf,
    /// Gaussian noise, µm rms.
    #[arg(long, default_value_t = 0.0)]
    pub noise_um: f64,
    /// Seed of the noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// How the model is stepped: `exact` or `paper` (SPEC §3's explicit step).
    #[arg(long, value_parser = choice::<Discretisation>(), default_value = "exact")]
    pub discretisation: Discretisation,
    /// Where to write `t_s,x_v,x_um`.
    #[arg(long)]
    pub out: PathBuf,
}

impl SynthArgs {
    /// Writes the sweep.
    pub fn run(&self) -> Result<()> {
        synth(
            &self.params,
            &self.input,
            self.noise_um,
            self.seed,
            self.discretisation,
            &self.out,
        )
    }
}

#[derive(Serialize)]
struct ParamsJson {
    k: f64,
    alpha: f64,
    beta: f64,
    gamma: f64,
    n: f64,
    x0: f64,
    /// The asymmetric class's δ, µm/V² (absent for classic Bouc–Wen).
    #[serde(skip_serializing_if = "Option::is_none")]
    delta: Option<f64>,
}

#[derive(Serialize)]
struct FitJson<'a> {
    /// The hysteresis class fitted.
    model: &'static str,
    params: ParamsJson,
    rmse_um: f64,
    evaluations: usize,
    generations: usize,
    wall_s: f64,
    method: &'static str,
    /// How the model was stepped (`exact` or `paper`).
    discretisation: &'static str,
    seed: u64,
    axis: &'static str,
    samples: usize,
    global_rmse_um: f64,
    refine_evaluations: usize,
    termination: piezo_workbench::identify::Termination,
    bounds: std::collections::BTreeMap<&'static str, [f64; 2]>,
    sweep: &'a str,
    /// Standard error of each searched parameter (their units as in `params`).
    std_err: StdErrJson,
    /// Correlations of the searched parameters, in the order of `correlation_params`
    /// (that of `params`, the fixed ones left out).
    correlation: Vec<Vec<f64>>,
    /// The rows and columns of `correlation`.
    correlation_params: Vec<&'static str>,
    /// The hysteretic state at the first sample, µm (searched, or as assumed).
    h0_um: f64,
    /// Its standard error, µm (absent unless searched).
    h0_std_err_um: Option<f64>,
    /// The range of states the fitted model can reach, µm.
    h0_range_um: [f64; 2],
    /// How the first sample's state was taken: free, rest or conditioned.
    initial_state: &'static str,
    /// Residual standard deviation, µm.
    sigma_um: Option<f64>,
    /// Independent residuals' worth of samples the record holds (its length for white
    /// residuals), from the residual's autocorrelation.
    effective_samples: Option<f64>,
    /// The Bartlett kernel's lag behind the standard errors, samples.
    hac_lag: Option<usize>,
    /// The classical standard errors (right only for white residuals), for comparison.
    std_err_white: StdErrJson,
    /// Variance inflation factor of each searched parameter.
    vif: std::collections::BTreeMap<&'static str, f64>,
    /// What 10 % of each searched parameter does to the model with the others refitted
    /// (rms, as a share of the record's range): what `identifiable` rests on.
    effect_10pct: std::collections::BTreeMap<&'static str, f64>,
    /// Condition number of the scaled normal matrix.
    condition: Option<f64>,
    /// Whether every searched parameter is determined on its own by this record.
    identifiable: Option<bool>,
    /// What is not, in words.
    warnings: Vec<String>,
}

/// Standard errors, in the order and units of `params`; fixed parameters are absent.
#[derive(Serialize, Default)]
struct StdErrJson {
    #[serde(skip_serializing_if = "Option::is_none")]
    k: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    alpha: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    beta: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    gamma: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    n: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    x0: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    h0: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    delta: Option<f64>,
}

/// The fit's uncertainty in the JSON's shapes: standard errors by name, and the
/// correlation matrix reordered to the order of `params`.
fn uncertainty_json(
    u: Option<&piezo_workbench::identify::Uncertainty>,
) -> (StdErrJson, Vec<Vec<f64>>, Vec<&'static str>) {
    let Some(u) = u else {
        return (StdErrJson::default(), Vec::new(), Vec::new());
    };
    let order: Vec<usize> = ["k", "alpha", "beta", "gamma", "n", "x0", "h0", "delta"]
        .iter()
        .filter_map(|n| u.names.iter().position(|m| m == n))
        .collect();
    let std_err = std_err_json(&u.names, &u.std_err);
    let correlation = order
        .iter()
        .map(|&i| order.iter().map(|&j| u.correlation[i][j]).collect())
        .collect();
    (
        std_err,
        correlation,
        order.iter().map(|&i| u.names[i]).collect(),
    )
}

/// Standard errors by name.
fn std_err_json(names: &[&str], values: &[f64]) -> StdErrJson {
    let se = |name: &str| names.iter().position(|m| *m == name).map(|i| values[i]);
    StdErrJson {
        k: se("k"),
        alpha: se("alpha"),
        beta: se("beta"),
        gamma: se("gamma"),
        n: se("n"),
        x0: se("x0"),
        h0: se("h0"),
        delta: se("delta"),
    }
}

fn parse_bounds(spec: &str, free: &FreeParams, defaults: &Bounds) -> Result<Bounds> {
    let names = free.names();
    let mut lower = defaults.lower().to_vec();
    let mut upper = defaults.upper().to_vec();
    for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (name, range) = part
            .split_once('=')
            .ok_or_else(|| anyhow!("--bounds `{part}`: expected NAME=LO:HI"))?;
        let i = names
            .iter()
            .position(|n| *n == name.trim())
            .ok_or_else(|| {
                anyhow!(
                    "--bounds: unknown parameter `{name}`; the searched parameters are {}",
                    names.join(", ")
                )
            })?;
        let (lo, hi) = range
            .split_once(':')
            .ok_or_else(|| anyhow!("--bounds `{part}`: expected LO:HI"))?;
        lower[i] = lo
            .trim()
            .parse()
            .with_context(|| format!("--bounds `{part}`: `{lo}` is not a number"))?;
        upper[i] = hi
            .trim()
            .parse()
            .with_context(|| format!("--bounds `{part}`: `{hi}` is not a number"))?;
    }
    Bounds::new(lower, upper).map_err(|e| anyhow!("--bounds: {e}"))
}

/// Fits a Bouc–Wen model to one axis of a recorded sweep.
pub fn run_fit(args: &FitArgs) -> Result<()> {
    if let Some(path) = &args.plot {
        piezo_workbench::report::check_format(path)?;
    }
    let options = ImportOptions {
        columns: args
            .columns
            .as_deref()
            .map(ColumnMap::parse)
            .transpose()
            .map_err(|e| anyhow!("--columns: {e}"))?,
    };
    let sweep = piezo_workbench::sweep::import(&args.sweep, &options)?;
    let record = sweep.axis(args.axis).ok_or_else(|| {
        anyhow!(
            "{}: has no {} axis (voltage and displacement columns)",
            args.sweep.display(),
            args.axis.name().to_uppercase()
        )
    })?;
    let mut settings = FitSettings {
        method: args.method,
        seed: args.seed,
        free: FreeParams {
            fit_x0: !args.fix_x0,
            fit_n: args.fit_n,
            initial: args.initial_state,
            ..FreeParams::default()
        },
        discretisation: args.discretisation,
        strict_bounds: args.strict_bounds,
        ..FitSettings::default()
    };
    if let Some(g) = args.generations {
        if g == 0 {
            bail!("--generations must be at least 1");
        }
        settings.stop.max_generations = g;
    }
    if let Some(p) = args.population {
        if p < 4 {
            bail!("--population must be at least 4, got {p}");
        }
        settings.population = p;
    }
    if let Some(spec) = &args.bounds {
        let defaults = piezo_workbench::identify::problem::default_bounds(
            &record.voltage_v,
            &record.displacement_um,
            &settings.free,
        )
        .map_err(|e| anyhow!("{}: {e}", args.sweep.display()))?;
        settings.bounds = Some(parse_bounds(spec, &settings.free, &defaults)?);
    }
    if args.compare {
        return compare(args, record, &settings);
    }
    settings.free.asymmetric = args.model == HysteresisClass::AsymmetricBoucWen;
    if settings.free.asymmetric
        && let Some(b) = &settings.bounds
        && b.dim() != settings.free.names().len()
    {
        let defaults = piezo_workbench::identify::problem::default_bounds(
            &record.voltage_v,
            &record.displacement_um,
            &settings.free,
        )
        .map_err(|e| anyhow!("{}: {e}", args.sweep.display()))?;
        let spec = args.bounds.as_deref().unwrap_or("");
        settings.bounds = Some(parse_bounds(spec, &settings.free, &defaults)?);
    }
    let spec = FitSpec::new(
        record.voltage_v.clone(),
        record.displacement_um.clone(),
        args.model,
        settings.clone(),
    )
    .map_err(|e| anyhow!("{}: {e}", args.sweep.display()))?;
    let bar = ProgressBar::new(settings.stop.max_generations as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} generations  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(args.method.name());
    let fitted = piezo_workbench::jobs::fit::run(&spec, &mut |p: &Progress<'_>| {
        bar.set_position(p.generation as u64);
        bar.set_message(format!(
            "best {:.5} µm, mean {:.4} µm, diversity {:.3}",
            p.best_cost, p.mean_cost, p.diversity
        ));
        ControlFlow::Continue(())
    })
    .map_err(|e| anyhow!("{}: {e}", args.sweep.display()))?;
    bar.finish_and_clear();
    if let Some(out) = &args.out {
        let model = fitted.model_over(&record.voltage_v);
        write_model_vs_measured(out, sweep.t_s.as_deref(), record, &model)?;
    }
    if let Some(path) = &args.plot {
        let model = fitted.model_over(&record.voltage_v);
        let figures = piezo_workbench::report::fit_figures(
            &record.voltage_v,
            &record.displacement_um,
            &model,
            sweep.t_s.as_deref(),
        );
        super::draw(
            path,
            "fit",
            "the record against the fitted model, and the residual",
            figures,
            2,
        )?;
    }
    let result = match &fitted {
        ClassFit::BoucWen(r) => Some(r.as_ref().clone()),
        ClassFit::PrandtlIshlinskii(_) => None,
    };
    if let Some(path) = &args.save_session {
        save_class_model(path, args, &fitted, result.as_ref())?;
    }
    match (&fitted, &result) {
        (_, Some(r)) => print_fit(args, r, record.voltage_v.len()),
        (ClassFit::PrandtlIshlinskii(r), None) => {
            print_pi(args, r, fitted.parameter_count(), record.voltage_v.len())
        }
        (ClassFit::BoucWen(_), None) => bail!("internal: a Bouc–Wen fit without its result"),
    }
}

fn print_fit(args: &FitArgs, r: &FitResult, samples: usize) -> Result<()> {
    let p = r.params;
    let (std_err, correlation, correlation_params) = uncertainty_json(r.uncertainty.as_ref());
    let unc = r.uncertainty.as_ref();
    let json = FitJson {
        h0_std_err_um: std_err.h0,
        std_err,
        correlation,
        correlation_params,
        h0_um: r.h0_um,
        h0_range_um: [r.h0_range_um.0, r.h0_range_um.1],
        initial_state: r.initial_state.name(),
        sigma_um: unc.map(|u| u.sigma_um),
        effective_samples: unc.map(|u| u.effective_samples),
        hac_lag: unc.map(|u| u.hac_lag),
        std_err_white: unc
            .map(|u| std_err_json(&u.names, &u.std_err_white))
            .unwrap_or_default(),
        vif: unc
            .map(|u| u.names.iter().copied().zip(u.vif.iter().copied()).collect())
            .unwrap_or_default(),
        effect_10pct: unc
            .map(|u| {
                u.names
                    .iter()
                    .copied()
                    .zip(u.effect_10pct.iter().copied())
                    .collect()
            })
            .unwrap_or_default(),
        condition: unc.map(|u| u.condition),
        identifiable: unc.map(|u| u.identifiable),
        warnings: unc
            .map(|u| u.warnings.clone())
            .unwrap_or_default()
            .into_iter()
            .chain(r.bound_warnings.iter().cloned())
            .collect(),
        model: args.model.name(),
        params: ParamsJson {
            k: p.k_um_per_v,
            alpha: p.alpha_um_per_v,
            beta: p.beta_per_v,
            gamma: p.gamma_per_v,
            n: p.n,
            x0: p.x0_um,
            delta: r.names.contains(&"delta").then_some(r.delta_um_per_v2),
        },
        rmse_um: r.rmse_um,
        evaluations: r.evaluations,
        generations: r.generations,
        wall_s: r.wall_s,
        method: r.method.name(),
        discretisation: args.discretisation.name(),
        seed: r.seed,
        axis: args.axis.name(),
        samples,
        global_rmse_um: r.global_rmse_um,
        refine_evaluations: r.refine_evaluations,
        termination: r.termination,
        bounds: r
            .names
            .iter()
            .copied()
            .zip(r.bounds.iter().map(|&(a, b)| [a, b]))
            .collect(),
        sweep: args.sweep.to_str().unwrap_or(""),
    };
    emit(
        args.json.json,
        &json,
        &format!(
            "Bouc–Wen fit of {} ({} axis, {} samples)",
            args.sweep.display(),
            args.axis.name().to_uppercase(),
            samples
        ),
        &[
            row("k", p.k_um_per_v, 6, "µm/V", ""),
            row("alpha", p.alpha_um_per_v, 6, "µm/V", ""),
            row("beta", p.beta_per_v, 6, "1/V", ""),
            row("gamma", p.gamma_per_v, 6, "1/V", ""),
            row("n", p.n, 4, "", ""),
            row("x0", p.x0_um, 4, "µm", ""),
            row("h0", r.h0_um, 4, "µm", ""),
            row("RMSE", r.rmse_um * 1e3, 2, "nm", ""),
            row("evaluations", r.evaluations as f64, 0, "", ""),
            row("generations", r.generations as f64, 0, "", ""),
            row("wall time", r.wall_s * 1e3, 1, "ms", ""),
        ],
    )
}

fn write_model_vs_measured(
    out: &Path,
    t_s: Option<&[f64]>,
    record: &AxisRecord,
    model: &[f64],
) -> Result<()> {
    use std::fmt::Write as _;
    let mut text = String::from("t_s,u_v,measured_um,model_um,residual_um\n");
    for i in 0..model.len() {
        let t = t_s.map_or(i as f64, |t| t[i]);
        let m = record.displacement_um[i];
        let _ = writeln!(
            text,
            "{t},{},{m},{},{}",
            record.voltage_v[i],
            model[i],
            m - model[i]
        );
    }
    piezo_workbench::atomic_file::write(out, text.as_bytes())
        .with_context(|| format!("writing {}", out.display()))
}
