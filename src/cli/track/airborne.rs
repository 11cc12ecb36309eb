//! `track --trajectory airborne`: the airborne job ([`piezo_workbench::jobs::airborne`]),
//! printed, or streamed to `--out`.

use super::*;
use piezo_workbench::choice::Choice;
use piezo_workbench::control::airborne::{AirborneConfig, GyroKind, PredictorKind, RateGyro};

/// `track --trajectory airborne`'s own flags: what moves in the preset, and which
/// predictor the stage follows.
#[derive(Debug, Clone, clap::Args)]
pub struct AirborneArgs {
    /// Airborne: the rotor speed's slow random wander, ± %.
    #[arg(long, default_value_t = 2.0)]
    pub rotor_wander_pct: f64,
    /// Airborne: the structural line's drift over the run (− to +), %.
    #[arg(long, default_value_t = 5.0)]
    pub line_drift_pct: f64,
    /// Airborne: the random band's rms from half time, times its setting.
    #[arg(long, default_value_t = 2.0)]
    pub gust_factor: f64,
    /// Airborne: nothing moves (no rotor wander, line drift or gust).
    #[arg(long)]
    pub stationary: bool,
    /// Airborne: the predictor the stage follows (learned from the gyro alone, or the
    /// oracle told the preset's settings).
    #[arg(long, value_name = "PREDICTOR", value_parser = choice::<PredictorKind>(), default_value = "learned")]
    pub predictor: PredictorKind,
    /// Airborne: what the gyro measures (the image shift, or angular rate with noise,
    /// bias and random walk, integrated with a leak).
    #[arg(long, value_name = "GYRO", value_parser = choice::<GyroKind>(), default_value = "displacement")]
    pub gyro: GyroKind,
    /// Airborne, `--gyro rate`: the integrator's leak (high-pass) corner, Hz.
    #[arg(long, default_value_t = 1.0)]
    pub gyro_corner_hz: f64,
}

impl AirborneArgs {
    /// The preset's settings these flags give, on top of `base`.
    pub fn config(&self, base: AirborneConfig) -> AirborneConfig {
        let c = AirborneConfig {
            rotor_wander_pct: self.rotor_wander_pct,
            line_drift_pct: self.line_drift_pct,
            gust_factor: self.gust_factor,
            gyro: self.gyro,
            rate_gyro: RateGyro {
                corner_hz: self.gyro_corner_hz,
                ..RateGyro::default()
            },
            ..base
        };
        if self.stationary { c.stationary() } else { c }
    }
}

/// Runs the airborne preset once, handing each tick to a sink that may stop it.
pub(super) type AirborneRunner<'a> = dyn FnMut(
        &mut dyn FnMut(&piezo_workbench::control::airborne::AirborneTick) -> bool,
    ) -> Result<piezo_workbench::control::airborne::AirborneRun>
    + 'a;

/// `track --trajectory airborne --out FILE`: the run streamed to `path` as it goes (the
/// samples' columns, then the true shift, the residual and the bound's residual per
/// axis), written atomically.
pub(super) fn airborne_to_file(
    path: &Path,
    args: &TrackArgs,
    run_with: &mut AirborneRunner<'_>,
) -> Result<piezo_workbench::control::airborne::AirborneRun> {
    use piezo_workbench::worker::recorder::{SAMPLES_CSV_HEADER, write_sample_fields};
    let header = [
        format!(
            "# piezo-workbench track, airborne preset (synthetic), controller {}",
            args.mode.name()
        ),
        format!(
            "{SAMPLES_CSV_HEADER},shift_x_um,shift_y_um,residual_x_um,residual_y_um,bound_x_um,bound_y_um"
        ),
    ];
    stream_csv(path, &header, |rows| {
        run_with(&mut |t| {
            rows.row(|mut w| {
                write_sample_fields(&mut w, &t.sample)?;
                writeln!(
                    w,
                    ",{:.5},{:.5},{:.5},{:.5},{:.5},{:.5}",
                    t.shift_um[0],
                    t.shift_um[1],
                    t.residual_um[0],
                    t.residual_um[1],
                    t.bound_um[0],
                    t.bound_um[1]
                )
            })
        })
    })
}

/// `track --trajectory airborne`: the synthetic image shift
/// ([`piezo_workbench::control::airborne`]) followed through the gyro's latency by the
/// predictor and the stage's loop; the residual is the true shift minus the stage's
/// position, the bound what a perfect stage fed the same predictor would leave.
pub(super) fn airborne(session: &Session, args: &TrackArgs, json: bool, stage: &str) -> Result<()> {
    use piezo_workbench::control::airborne::{AirborneRun, AirborneTick};
    use piezo_workbench::jobs::airborne::AirborneSpec;
    let config = args.air.config(AirborneConfig {
        seed: args.seed.unwrap_or(1),
        duration_s: args.duration_s.unwrap_or(10.0),
        pixel_um: args.pixel_um,
        ..AirborneConfig::default()
    });
    let mut spec = AirborneSpec::new(session, args.mode, config)?;
    spec.predictor = args.air.predictor;
    let mut st = open_stage(stage, session)?;
    let mut recorder = piezo_workbench::control::airborne::AirborneRecorder::default();
    let drawing = args.plot.is_some();
    let mut run_with = |sink: &mut dyn FnMut(&AirborneTick) -> bool| -> Result<AirborneRun> {
        Ok(piezo_workbench::jobs::airborne::run(
            &spec,
            &mut st,
            &mut |t: &AirborneTick| {
                if drawing {
                    recorder.push(t, piezo_workbench::control::airborne::RAMP_IN_S);
                }
                if sink(t) {
                    ControlFlow::Continue(())
                } else {
                    ControlFlow::Break(())
                }
            },
        )?)
    };
    let run = match args.out.as_deref() {
        None => run_with(&mut |_| true)?,
        Some(path) => airborne_to_file(path, args, &mut run_with)?,
    };
    if let Some(path) = &args.plot {
        let dt = 1.0 / spec.setup.control.control_rate_hz;
        let figures = piezo_workbench::report::airborne_figures(&recorder.report(&run, dt));
        super::super::draw(
            path,
            "airborne",
            "the residual against the bound, and their spectra",
            figures,
            2,
        )?;
    }
    let f = &run.figures;
    eprintln!(
        "airborne (synthetic) seed {}, {} s, {} predictor: residual {:.3} µm rms{}{}",
        config.seed,
        config.duration_s,
        f.predictor.name(),
        f.residual_rms_um,
        f.oracle_rms_um
            .map(|o| format!(" (the oracle predictor's {o:.3} µm)"))
            .unwrap_or_default(),
        f.convergence_s
            .map(|c| format!(", converged in {c:.2} s"))
            .unwrap_or_default()
    );
    eprintln!(
        "  {:.3} µm peak ({:.4} px rms at {} µm); bound {:.3} µm rms (a perfect stage in this loop fed the oracle; {:.3} µm for a loop that takes no time)",
        run.figures.residual_peak_um,
        run.figures.residual_px_rms,
        config.pixel_um,
        run.figures.bound_rms_um,
        run.figures.bound_instant_rms_um
    );
    if let (Some(c), Some(u)) = (f.gyro_corner_hz, f.residual_unfiltered_rms_um) {
        eprintln!(
            "  rate gyro, integrated with a leak at {c} Hz: the residual above it {:.3} µm rms, unfiltered {u:.3} µm rms (below the corner is the pointing system's)",
            f.residual_rms_um
        );
    }
    if let Some(w) = run.penalty_weight {
        eprintln!("  the reference predictor's penalty weight: {w}");
    }
    if let Some((t, lines)) = &run.internal_lines {
        let list: Vec<String> = lines.iter().map(|f| format!("{f:.2}")).collect();
        eprintln!(
            "  the internal model's lines ({} at {t:.2} s): {} Hz",
            f.predictor.name(),
            list.join(", ")
        );
    }
    if let Some(last) = run.learned_lines.last() {
        let list: Vec<String> = last.lines_hz[0].iter().map(|f| format!("{f:.2}")).collect();
        eprintln!(
            "  the learned predictor's lines at the end (X, {} designs): {} Hz",
            run.learned_lines.len(),
            list.join(", ")
        );
    }
    report(
        args,
        json,
        &run.record,
        None,
        None,
        Some(run.figures),
        Vec::new(),
    )
}
