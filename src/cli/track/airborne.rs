//! `track --trajectory airborne`: the airborne job ([`piezo_workbench::jobs::airborne`]),
//! printed, or streamed to `--out`.

use super::*;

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
    use piezo_workbench::control::airborne::{AirborneConfig, AirborneRun, AirborneTick};
    use piezo_workbench::jobs::airborne::AirborneSpec;
    let config = AirborneConfig {
        seed: args.seed.unwrap_or(1),
        duration_s: args.duration_s.unwrap_or(10.0),
        pixel_um: args.pixel_um,
        ..AirborneConfig::default()
    };
    let spec = AirborneSpec::new(session, args.mode, config)?;
    let mut st = open_stage(stage, session)?;
    let mut run_with = |sink: &mut dyn FnMut(&AirborneTick) -> bool| -> Result<AirborneRun> {
        Ok(piezo_workbench::jobs::airborne::run(
            &spec,
            &mut st,
            &mut |t: &AirborneTick| {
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
    eprintln!(
        "airborne (synthetic) seed {}, {} s: residual {:.3} µm rms, {:.3} µm peak ({:.4} px rms at {} µm); bound {:.3} µm rms (a perfect stage in this loop; {:.3} µm for a loop that takes no time)",
        config.seed,
        config.duration_s,
        run.figures.residual_rms_um,
        run.figures.residual_peak_um,
        run.figures.residual_px_rms,
        config.pixel_um,
        run.figures.bound_rms_um,
        run.figures.bound_instant_rms_um
    );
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
