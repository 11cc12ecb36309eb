//! `bench`: the headline speed figures in one run, as a table or JSON (issue 9).
//!
//! Every figure is measured `runs` times after a warm-up and reported as median, min
//! and max. Figures whose feature has not landed yet are absent, not zero.

use std::time::Instant;

use anyhow::{Result, anyhow};
use piezo_workbench::control::{ClosedLoop, ControlConfig, Mode, Shape, Trajectory};
use piezo_workbench::hysteresis::BoucWenParams;
use piezo_workbench::identify::synth::reference_sweep;
use piezo_workbench::identify::{FitSettings, Problem, fit, problem_for};
use piezo_workbench::stage::{Measurement, SimStage, SimStageConfig, Stage};
use rand::SeedableRng;
use serde::Serialize;

/// What `benches/bw_reference.c` measured (best of its runs).
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct CReference {
    /// The same exact n = 1 loop, one candidate, ns per sample.
    pub c_serial_ns_per_sample: f64,
    /// Eight candidates in lock-step, one thread, ns per sample per candidate.
    pub c_lanes_ns_per_sample_candidate: f64,
    /// How it was built: the baseline instruction set, as this binary is.
    #[serde(default)]
    pub build: String,
}

/// The C reference's source, built at run time only where `cc` exists.
const C_REFERENCE_SOURCE: &str = include_str!("../../benches/bw_reference.c");

/// Builds and runs the C reference; `None` (with a note on stderr) where it cannot.
fn c_reference() -> Option<CReference> {
    let dir = std::env::temp_dir().join(format!("piezo-bench-{}", std::process::id()));
    let run = || -> Result<CReference> {
        std::fs::create_dir_all(&dir)?;
        let src = dir.join("bw_reference.c");
        let bin = dir.join("bw_reference");
        std::fs::write(&src, C_REFERENCE_SOURCE)?;
        let flags = ["-O3"];
        let built = std::process::Command::new("cc")
            .args(flags)
            .arg("-o")
            .arg(&bin)
            .arg(&src)
            .arg("-lm")
            .output()?;
        if !built.status.success() {
            return Err(anyhow!(
                "cc failed: {}",
                String::from_utf8_lossy(&built.stderr)
            ));
        }
        let out = std::process::Command::new(&bin).output()?;
        let mut r: CReference = serde_json::from_slice(&out.stdout)?;
        r.build = format!("cc {}", flags.join(" "));
        Ok(r)
    };
    let r = run();
    let _ = std::fs::remove_dir_all(&dir);
    match r {
        Ok(r) => Some(r),
        Err(e) => {
            eprintln!("bench: no C reference ({e})");
            None
        }
    }
}

/// Median, min and max of repeated runs.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Figure {
    /// Median.
    pub median: f64,
    /// Smallest.
    pub min: f64,
    /// Largest.
    pub max: f64,
    /// Runs measured (after the warm-up).
    pub runs: usize,
}

impl Figure {
    fn of(mut values: Vec<f64>) -> Self {
        values.sort_by(f64::total_cmp);
        let n = values.len();
        let median = if n % 2 == 1 {
            values[n / 2]
        } else {
            0.5 * (values[n / 2 - 1] + values[n / 2])
        };
        Self {
            median,
            min: values[0],
            max: values[n - 1],
            runs: n,
        }
    }
}

/// The machine the figures come from.
#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    /// Logical cores available to this process.
    pub cores: usize,
    /// CPU model, from /proc/cpuinfo where there is one.
    pub cpu_model: String,
    /// `release` or `debug`.
    pub build_profile: &'static str,
    /// Whether the GUI feature is compiled in.
    pub gui_feature: bool,
}

/// The whole report; keys are issue 9's.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The machine.
    pub machine: Machine,
    /// Quick mode (fewer runs, shorter records).
    pub quick: bool,
    /// Bouc–Wen batch, one parameter set, 40 000 samples, ns per sample.
    pub bw_serial_ns_per_sample: Figure,
    /// The fitter's cost over 48 candidates on the same sweep, ns per sample per
    /// candidate of wall time, on `bw_population_threads` threads.
    pub bw_population_ns_per_sample_candidate: Figure,
    /// Threads the population cost used.
    pub bw_population_threads: usize,
    /// The instruction set the population cost ran on: `avx2+fma` where the CPU has
    /// them (detected at run time), else `baseline`.
    pub bw_population_instruction_set: &'static str,
    /// Default HGAPSO fit of the reference sweep: wall time, s.
    pub fit_default_wall_s: Figure,
    /// Its cost evaluations.
    pub fit_default_evaluations: Figure,
    /// Its RMSE over the noise σ = 0.01 µm.
    pub fit_default_rmse_over_sigma: Figure,
    /// Simulated stage alone, both axes, every effect on, 50 kHz: simulated seconds per
    /// wall second.
    pub stage_realtime_factor: Figure,
    /// Composite control at 10 kHz over the 50 kHz stage, both axes, as fast as possible
    /// on one core: simulated seconds per wall second.
    pub closed_loop_realtime_factor: Figure,
    /// A full geometry recompute — closed form, FE static load cases and the three
    /// lowest modes — of the default mechanism, ms.
    pub geometry_recompute_ms: Figure,
    /// The auto-tuner (`tune --controller irc`, both axes, 27 plants each) on the
    /// default session's measured plant: wall time, s.
    pub tune_wall_s: Figure,
    /// One learning iteration (`track --learn`) on the 10 µm, 180 Hz sine (36 cycles,
    /// 0.7 s with its lead-in and lead-out, 7 000 ticks) under the dynamic controller:
    /// the trial on a fresh simulated stage plus the update, ms.
    pub ilc_iteration_ms: Figure,
    /// The plain C loops of `benches/bw_reference.c`, built and run in this run where a
    /// C compiler is there (absent otherwise): the reference for the two figures above.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub c_reference: Option<CReference>,
    /// CPU time to build one frame of each panel with full buffers, headless, ms.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gui_frame_ms: Option<std::collections::BTreeMap<&'static str, Figure>>,
}

/// Frame time per panel from the GUI's own bench hook ([`piezo_workbench::gui::bench`]).
#[cfg(feature = "gui")]
fn gui_frames(runs: usize) -> Result<std::collections::BTreeMap<&'static str, Figure>> {
    let frames = piezo_workbench::gui::bench::frame_times(runs).map_err(|e| anyhow!(e))?;
    Ok(frames
        .into_iter()
        .map(|(name, ms)| (name, Figure::of(ms)))
        .collect())
}

fn measure(runs: usize, mut f: impl FnMut() -> f64) -> Figure {
    f(); // warm-up
    Figure::of((0..runs).map(|_| f()).collect())
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|text| {
            text.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_owned())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_owned())
}

/// `bench`: the headline speed figures.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[command(flatten)]
    pub json: super::JsonOpt,
    /// Fewer, shorter runs (under ten seconds).
    #[arg(long)]
    pub quick: bool,
    /// Instead of speed: every tracking goal on every stage of the family (modes ±10 %,
    /// damping halved), each re-measured and re-tuned — the sweep the test suite keeps
    /// one stage of (minutes).
    #[arg(long, conflicts_with = "quick")]
    pub robustness: bool,
}

impl BenchArgs {
    /// Measures and prints.
    pub fn run(&self) -> Result<()> {
        if self.robustness {
            return super::robustness::run(self.json.json);
        }
        print(&run(self.quick)?, self.json.json)
    }
}

/// Measures everything.
pub fn run(quick: bool) -> Result<Report> {
    let runs = if quick { 3 } else { 9 };
    let (u, x) = reference_sweep();

    let p = BoucWenParams::REFERENCE;
    let mut out = vec![0.0; u.len()];
    let reps = if quick { 20 } else { 100 };
    let bw_serial = measure(runs, || {
        let t = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(p.simulate_into(std::hint::black_box(&u), 0.0, &mut out));
        }
        t.elapsed().as_secs_f64() * 1e9 / (reps * u.len()) as f64
    });

    let settings = FitSettings::default();
    let problem = problem_for(&u, &x, &settings)?;
    let dim = problem.bounds().dim();
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
    let mut population = vec![0.0; 48 * dim];
    for row in population.chunks_mut(dim) {
        problem.bounds().sample(&mut rng, row);
    }
    let mut costs = vec![0.0; 48];
    let pop_reps = if quick { 3 } else { 10 };
    let bw_population = measure(runs, || {
        let t = Instant::now();
        for _ in 0..pop_reps {
            problem.costs(std::hint::black_box(&population), &mut costs);
        }
        t.elapsed().as_secs_f64() * 1e9 / (pop_reps * 48 * u.len()) as f64
    });

    let mut fits = Vec::new();
    for seed in 0..=runs as u64 {
        let s = FitSettings {
            seed: seed + 1,
            ..settings.clone()
        };
        let r = fit(&problem, &s, &mut [], None)?;
        fits.push(r);
    }
    fits.remove(0); // warm-up
    let fit_wall = Figure::of(fits.iter().map(|r| r.wall_s).collect());
    let fit_evals = Figure::of(fits.iter().map(|r| r.evaluations as f64).collect());
    let fit_rmse = Figure::of(fits.iter().map(|r| r.rmse_um / 0.01).collect());

    let mut stage = SimStage::new(SimStageConfig::default()).map_err(|e| anyhow!("{e:?}"))?;
    let fs = stage.capabilities().sample_rate_hz;
    let n = if quick { 50_000 } else { 250_000 };
    let xv: Vec<f64> = (0..n)
        .map(|i| 60.0 * (1.0 - (i as f64 * 6.3e-5).cos()))
        .collect();
    let yv: Vec<f64> = (0..n)
        .map(|i| 60.0 * (1.0 - (i as f64 * 4.1e-5).sin()))
        .collect();
    let mut m = Measurement::with_capacity(n);
    let stage_rt = measure(runs, || {
        let t = Instant::now();
        let _ = stage.run_block(&xv, &yv, &mut m);
        (n as f64 / fs) / t.elapsed().as_secs_f64()
    });

    let session = piezo_workbench::session::Session::paper_platform()?;
    let models = [
        session
            .model
            .x
            .ok_or_else(|| anyhow!("the default session has no X model"))?,
        session
            .model
            .y
            .ok_or_else(|| anyhow!("the default session has no Y model"))?,
    ];
    let mut cl_stage = SimStage::new(session.stage.clone()).map_err(|e| anyhow!("{e:?}"))?;
    let config = ControlConfig {
        mode: Mode::Composite,
        ..session.control.clone()
    };
    let mut lp = ClosedLoop::new(&mut cl_stage, config, models)?;
    let circle = Trajectory::new(
        Shape::Circle {
            diameter_um: 40.0,
            center_um: [27.0, 27.0],
            freq_hz: 1.0,
        },
        1000.0,
    );
    let ticks = if quick { 5_000 } else { 20_000 };
    let mut tick = 0usize;
    let closed_loop = measure(runs, || {
        let t = Instant::now();
        for _ in 0..ticks {
            lp.tick(circle.reference(tick as f64 * lp.dt_s()));
            tick += 1;
        }
        (ticks as f64 * lp.dt_s()) / t.elapsed().as_secs_f64()
    });
    if let Some(reason) = lp.tripped() {
        return Err(anyhow!("the benchmark's closed loop tripped: {reason}"));
    }

    let geometry = piezo_workbench::geometry::Geometry::default();
    let geo_reps = if quick { 20 } else { 100 };
    let mut geometry_error = None;
    let geometry_recompute_ms = measure(runs, || {
        let t = Instant::now();
        for _ in 0..geo_reps {
            if let Err(e) = piezo_workbench::geometry::analyse(std::hint::black_box(&geometry)) {
                geometry_error = Some(e);
            }
        }
        t.elapsed().as_secs_f64() * 1e3 / geo_reps as f64
    });
    if let Some(e) = geometry_error {
        return Err(anyhow!("the geometry benchmark failed: {e}"));
    }

    let session = piezo_workbench::session::Session::paper_platform()?;
    let tune_settings = piezo_workbench::control::autotune::TuneSettings::default();
    let mut tune_error = None;
    // A run of tens of seconds warms every cache in its first second: the quick mode
    // times one run cold, the full mode three after a warm-up.
    let mut tune_once = || {
        let t = Instant::now();
        if let Err(e) = piezo_workbench::control::autotune::tune(
            session.plant.as_ref(),
            &session.control,
            &tune_settings,
            &|| false,
            &mut |_| {},
        ) {
            tune_error = Some(e);
        }
        t.elapsed().as_secs_f64()
    };
    let tune_wall_s = if quick {
        Figure::of(vec![tune_once()])
    } else {
        measure(3, tune_once)
    };
    if let Some(e) = tune_error {
        return Err(anyhow!("the tuner benchmark failed: {e}"));
    }

    let ilc_iteration_ms = ilc_iteration(&session, runs)?;

    #[cfg(feature = "gui")]
    let gui_frame_ms = Some(gui_frames(runs)?);
    #[cfg(not(feature = "gui"))]
    let gui_frame_ms = None;

    Ok(Report {
        machine: Machine {
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            cpu_model: cpu_model(),
            build_profile: if cfg!(debug_assertions) {
                "debug"
            } else {
                "release"
            },
            gui_feature: cfg!(feature = "gui"),
        },
        quick,
        bw_serial_ns_per_sample: bw_serial,
        bw_population_ns_per_sample_candidate: bw_population,
        bw_population_threads: rayon::current_num_threads(),
        bw_population_instruction_set: piezo_workbench::identify::problem::lanes_instruction_set(),
        fit_default_wall_s: fit_wall,
        fit_default_evaluations: fit_evals,
        fit_default_rmse_over_sigma: fit_rmse,
        stage_realtime_factor: stage_rt,
        closed_loop_realtime_factor: closed_loop,
        geometry_recompute_ms,
        tune_wall_s,
        ilc_iteration_ms,
        c_reference: c_reference(),
        gui_frame_ms,
    })
}

/// Prints the report.
pub fn print(report: &Report, json: bool) -> Result<()> {
    if json {
        outln!("{}", serde_json::to_string_pretty(report)?)?;
        return Ok(());
    }
    let m = &report.machine;
    outln!(
        "piezo-workbench bench{} — {} cores, {}, {} build",
        if report.quick { " --quick" } else { "" },
        m.cores,
        m.cpu_model,
        m.build_profile
    )?;
    let line = |name: &str, unit: &str, f: &Figure| {
        outln!(
            "  {name:<44} {:>12.4} {unit:<10} (min {:.4}, max {:.4}, {} runs)",
            f.median,
            f.min,
            f.max,
            f.runs
        )
    };
    line(
        "Bouc–Wen batch, 40 000 samples",
        "ns/sample",
        &report.bw_serial_ns_per_sample,
    )?;
    line(
        &format!(
            "population cost, 48 candidates, {} threads, {}",
            report.bw_population_threads, report.bw_population_instruction_set
        ),
        "ns/s/cand",
        &report.bw_population_ns_per_sample_candidate,
    )?;
    line(
        "default HGAPSO fit: wall time",
        "s",
        &report.fit_default_wall_s,
    )?;
    line(
        "default HGAPSO fit: evaluations",
        "",
        &report.fit_default_evaluations,
    )?;
    line(
        "default HGAPSO fit: RMSE / σ",
        "",
        &report.fit_default_rmse_over_sigma,
    )?;
    line(
        "simulated stage, both axes, 50 kHz",
        "× real time",
        &report.stage_realtime_factor,
    )?;
    line(
        "composite loop, 10 kHz over the 50 kHz stage",
        "× real time",
        &report.closed_loop_realtime_factor,
    )?;
    line(
        "geometry recompute (closed form + FE + 3 modes)",
        "ms",
        &report.geometry_recompute_ms,
    )?;
    line(
        "auto-tune, IRC, both axes, 27 plants each",
        "s",
        &report.tune_wall_s,
    )?;
    line(
        "ILC iteration, 180 Hz sine, 7 000 ticks",
        "ms",
        &report.ilc_iteration_ms,
    )?;
    if let Some(c) = &report.c_reference {
        outln!(
            "  {:<44} {:>12.4} {:<10} (lanes: {:.4} ns/s/cand, one thread; {})",
            "C reference, same loop",
            c.c_serial_ns_per_sample,
            "ns/sample",
            c.c_lanes_ns_per_sample_candidate,
            c.build
        )?;
    }
    if let Some(frames) = &report.gui_frame_ms {
        for (panel, f) in frames {
            line(&format!("GUI frame, {panel} panel, full buffers"), "ms", f)?;
        }
    }
    Ok(())
}

/// [`Report::ilc_iteration_ms`]: trials of the learning run, each from rest on a fresh
/// simulated stage, and the update between them.
fn ilc_iteration(session: &piezo_workbench::session::Session, runs: usize) -> Result<Figure> {
    use piezo_workbench::control::controller::common_travel_um;
    use piezo_workbench::control::learning::{Learner, LearningConfig};
    use piezo_workbench::control::run_trajectory_with;
    use piezo_workbench::control::trajectory::{Kind, standard};
    let models = super::track::session_models(session)?;
    let plant = session
        .plant
        .as_ref()
        .ok_or_else(|| anyhow!("the default session has no measured plant"))?;
    let travel = common_travel_um(&models, 150.0).unwrap_or(50.0);
    let traj = standard(Kind::Sine, 10.0, Some(180.0), Some(36.0), travel)?;
    let config = ControlConfig {
        mode: Mode::Dynamic,
        ..session.control.clone()
    };
    let dt = 1.0 / config.control_rate_hz;
    let ticks = (traj.duration_s() / dt).round() as usize;
    let learner = Learner::new(
        plant,
        &config.designs(),
        Mode::Dynamic,
        dt,
        ticks,
        &LearningConfig::default(),
    );
    let mut corrections = vec![[0.0; 2]; ticks];
    let mut failure = None;
    let figure = measure(runs, || {
        let t = Instant::now();
        let mut errors = Vec::with_capacity(ticks);
        let trial = SimStage::new(session.stage.clone())
            .map_err(|e| anyhow!("{e:?}"))
            .and_then(|mut stage| {
                let mut lp = ClosedLoop::new(&mut stage, config.clone(), models)?;
                lp.set_plant(session.plant.clone());
                Ok(run_trajectory_with(
                    &mut lp,
                    &traj,
                    10.0,
                    &corrections,
                    &mut |s| errors.push(s.error_um),
                ))
            });
        match trial {
            Ok(_) => learner.update(&mut corrections, &errors),
            Err(e) => failure = Some(e),
        }
        t.elapsed().as_secs_f64() * 1e3
    });
    match failure {
        Some(e) => Err(e),
        None => Ok(figure),
    }
}
