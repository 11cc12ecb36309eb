//! `bench --robustness`: every tracking goal on every stage of the family the goals must
//! hold on — the shipped stage, and the same with every mode at ×0.9 or ×1.1 and every
//! damping ratio halved — each re-measured (`experiment sweep`) and re-tuned (`tune
//! --controller ppf`) with nothing set by hand, then run through the same commands a
//! user types. The test suite keeps one representative stage of each goal
//! (`tests/fast_tracking.rs`); this sweep is the whole family, too slow for every
//! `cargo test` (minutes).
//!
//! Prints a table (or `--json`) of each goal's figure against its limit, and fails if
//! any goal is missed.

use std::path::Path;
use std::process::Command;

use anyhow::{Context, Result, anyhow};
use serde::Serialize;
use serde_json::Value;

/// One goal on one stage.
#[derive(Debug, Clone, Serialize)]
pub struct GoalResult {
    /// The stage ("default", "minus", "plus").
    pub stage: String,
    /// The goal.
    pub goal: &'static str,
    /// The figure.
    pub value: f64,
    /// Its limit.
    pub limit: f64,
    /// Whether the figure is to stay at most (true) or at least (false) the limit.
    pub at_most: bool,
    /// Whether it holds.
    pub holds: bool,
}

/// Runs this binary with `args` and parses its JSON.
fn json(args: &[&str]) -> Result<Value> {
    let exe = std::env::current_exe().context("locating this binary")?;
    let out = Command::new(exe)
        .args(args)
        .output()
        .with_context(|| format!("running {}", args.join(" ")))?;
    if !out.status.success() {
        return Err(anyhow!(
            "`piezo-workbench {}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    serde_json::from_slice(&out.stdout).with_context(|| format!("{}: not JSON", args.join(" ")))
}

fn f(v: &Value, key: &str) -> Result<f64> {
    v[key]
        .as_f64()
        .ok_or_else(|| anyhow!("{key} missing from {v}"))
}

/// Every mode's frequency times `k`, every damping ratio halved.
fn scale_mode(mode: &mut Value, k: f64) -> Result<()> {
    let freq = f(mode, "freq_hz")?;
    let zeta = f(mode, "damping_ratio")?;
    mode["freq_hz"] = (freq * k).into();
    mode["damping_ratio"] = (0.5 * zeta).into();
    Ok(())
}

/// The family: each stage's session, re-measured and re-tuned, under `dir`.
fn stages(dir: &Path) -> Result<Vec<(String, String)>> {
    let shipped: Value = serde_json::from_str(piezo_workbench::session::PAPER_PLATFORM_JSON)?;
    let mut out = Vec::new();
    for (name, scale) in [("default", None), ("minus", Some(0.9)), ("plus", Some(1.1))] {
        let measured = dir.join(format!("{name}.json"));
        let m = measured.to_string_lossy().into_owned();
        let mut s = shipped.clone();
        if let Some(k) = scale {
            for axis in ["x", "y"] {
                scale_mode(&mut s["stage"][axis]["mode"], k)?;
            }
            scale_mode(&mut s["stage"]["rotation_mode"], k)?;
            std::fs::write(&measured, s.to_string())?;
            json(&[
                "experiment",
                "sweep",
                "--session",
                &m,
                "--save-session",
                &m,
                "--json",
            ])?;
        } else {
            std::fs::write(&measured, s.to_string())?;
        }
        let tuned = dir.join(format!("{name}-ppf.json"));
        let t = tuned.to_string_lossy().into_owned();
        json(&[
            "tune",
            "--controller",
            "ppf",
            "--session",
            &m,
            "--save-session",
            &t,
            "--json",
        ])?;
        eprintln!("stage {name}: measured and tuned");
        out.push((name.to_owned(), t));
    }
    Ok(out)
}

/// `track` with the common flags.
fn track(
    session: &str,
    kind: &str,
    a: &str,
    f_hz: &str,
    cycles: &str,
    c: &str,
    extra: &[&str],
) -> Result<Value> {
    let mut args = vec![
        "track",
        "--trajectory",
        kind,
        "--amplitude-um",
        a,
        "--freq-hz",
        f_hz,
        "--cycles",
        cycles,
        "--controller",
        c,
        "--session",
        session,
        "--json",
    ];
    args.extend_from_slice(extra);
    json(&args)
}

/// Every goal on `session` (stage `name`), appended to `out`.
fn goals(name: &str, session: &str, dir: &Path, out: &mut Vec<GoalResult>) -> Result<()> {
    let mut push = |goal: &'static str, value: f64, limit: f64, at_most: bool| {
        let holds = if at_most {
            value <= limit
        } else {
            value >= limit
        };
        eprintln!(
            "  {name:>7} {goal}: {value:.4} ({} {limit}) {}",
            if at_most { "≤" } else { "≥" },
            if holds { "ok" } else { "MISSED" }
        );
        out.push(GoalResult {
            stage: name.to_owned(),
            goal,
            value,
            limit,
            at_most,
            holds,
        });
    };
    let v = track(session, "sine", "48", "36", "12", "dynamic", &[])?;
    push(
        "sine 48 µm 36 Hz, max error %",
        f(&v, "err_pct_x")?.max(f(&v, "err_pct_y")?),
        1.0,
        true,
    );
    let v = track(
        session,
        "sine",
        "48",
        "36",
        "30",
        "dynamic",
        &["--axes", "x"],
    )?;
    push(
        "single-axis sine 36 Hz, cross-axis %",
        f(&v, "cross_axis_pct")?,
        0.2,
        true,
    );
    let creep = dir.join(format!("{name}-creep.json"));
    let c = creep.to_string_lossy().into_owned();
    json(&[
        "experiment",
        "creep",
        "--session",
        session,
        "--save-session",
        &c,
        "--json",
    ])?;
    let v = track(
        &c,
        "ramp",
        "40",
        "40",
        "1",
        "dynamic-ff",
        &["--hold-s", "100"],
    )?;
    push(
        "40 µm step held 100 s, drift %",
        f(&v, "drift_pct")?,
        0.1,
        true,
    );
    let fb = track(session, "sine", "10", "180", "36", "feedback", &[])?;
    let learned = track(
        session,
        "sine",
        "10",
        "180",
        "36",
        "dynamic",
        &["--learn", "20"],
    )?;
    let fb_rms = f(&fb, "rms_err_x_um")?.max(f(&fb, "rms_err_y_um")?);
    let learned_rms = f(&learned, "rms_err_x_um")?.max(f(&learned, "rms_err_y_um")?);
    push(
        "learning 180 Hz, feedback / learned rms",
        fb_rms / learned_rms,
        50.0,
        false,
    );
    for kind in ["circle", "spiral"] {
        let v = track(
            session,
            kind,
            "40",
            "36",
            "36",
            "dynamic",
            &["--learn", "10"],
        )?;
        let goal = if kind == "circle" {
            "learned circle 36 Hz, radial max µm"
        } else {
            "learned spiral 36 Hz, radial max µm"
        };
        push(goal, f(&v, "radial_max_um")?, 0.12, true);
    }
    // The airborne preset as it is by default (moving, the learned predictor), and the
    // stationary preset with the oracle (the previous wave's goals).
    for (names, extra) in [
        (
            [
                "airborne (moving, learned) residual rms µm",
                "airborne (moving, learned) residual peak µm",
                "airborne (moving, learned) residual / bound",
                "airborne (moving, learned) convergence s",
            ],
            &[][..],
        ),
        (
            [
                "airborne (stationary, oracle) residual rms µm",
                "airborne (stationary, oracle) residual peak µm",
                "airborne (stationary, oracle) residual / bound",
                "",
            ],
            &["--stationary", "--predictor", "oracle"][..],
        ),
    ] {
        let mut args = vec![
            "track",
            "--trajectory",
            "airborne",
            "--controller",
            "dynamic",
            "--seed",
            "1",
            "--duration-s",
            "10",
            "--session",
            session,
            "--json",
        ];
        args.extend_from_slice(extra);
        let v = json(&args)?;
        let (rms, peak, bound) = (
            f(&v, "residual_rms_um")?,
            f(&v, "residual_peak_um")?,
            f(&v, "bound_rms_um")?,
        );
        push(names[0], rms, 0.23, true);
        push(names[1], peak, 0.46, true);
        push(names[2], rms / bound, 1.5, true);
        if !names[3].is_empty() {
            push(names[3], f(&v, "convergence_s")?, 2.0, true);
        }
    }
    Ok(())
}

/// Runs the sweep and prints it; an error if any goal is missed.
pub fn run(json_out: bool) -> Result<()> {
    let dir = std::env::temp_dir().join(format!("piezo-robustness-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut results = Vec::new();
    let swept = stages(&dir).and_then(|stages| {
        stages
            .iter()
            .try_for_each(|(name, session)| goals(name, session, &dir, &mut results))
    });
    // The scratch sessions go whether or not the sweep finished.
    if let Err(e) = std::fs::remove_dir_all(&dir) {
        eprintln!("warning: leaving {}: {e}", dir.display());
    }
    swept?;
    if json_out {
        println!("{}", serde_json::to_string_pretty(&results)?);
    } else {
        println!(
            "{:<8} {:<44} {:>10} {:>8}  holds",
            "stage", "goal", "figure", "limit"
        );
        for r in &results {
            println!(
                "{:<8} {:<44} {:>10.4} {}{:>7}  {}",
                r.stage,
                r.goal,
                r.value,
                if r.at_most { "≤" } else { "≥" },
                r.limit,
                if r.holds { "yes" } else { "NO" }
            );
        }
    }
    let missed = results.iter().filter(|r| !r.holds).count();
    if missed > 0 {
        return Err(anyhow!("{missed} of {} goals missed", results.len()));
    }
    Ok(())
}
