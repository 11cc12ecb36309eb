//! `track --stage pyrpl://…`: a sine on the board-side loop, beside the same loop run by
//! the host on the simulated stage.

use super::*;

/// `track --stage pyrpl://…`: a sine on the board-side loop (the session's X loop loaded
/// onto the board), beside the same loop run by the host on the simulated stage.
pub(super) fn track_on_board(
    session: &Session,
    args: &TrackArgs,
    json: bool,
    url: &str,
) -> Result<()> {
    use piezo_workbench::board::response;
    use piezo_workbench::jobs::board::{BoardLoadSpec, with_loaded};
    use piezo_workbench::stage::pyrpl::client;
    if args.kind != Kind::Sine || args.mode != piezo_workbench::control::Mode::Feedback {
        return Err(anyhow!(
            "on a PyRPL board, `track` runs a sine under the board-side feedback loop: use --trajectory sine --controller feedback"
        ));
    }
    let models = session_models(session)?;
    let planned = trajectory(args, &models)?;
    let freq_hz = planned.freq_hz().unwrap_or(0.5);
    // The sine's centre: halfway between its extremes over the path.
    let (lo, hi) = (0..=2000)
        .map(|i| planned.reference(planned.duration_s() * f64::from(i) / 2000.0)[0])
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
            (lo.min(x), hi.max(x))
        });
    let centre_um = 0.5 * (lo + hi);
    let cycles = args.cycles.unwrap_or(3.0);
    let address = client::parse_url(url)?;
    let load = BoardLoadSpec::new(session, &address, piezo_workbench::stage::Axis::X, 1000)?;
    let on_board = with_loaded(&load, |board, plan| {
        Ok(response::track_sine_on_board(
            board,
            plan,
            freq_hz,
            args.amplitude_um,
            centre_um,
            cycles,
        )?)
    })?;
    let plan = &load.plan;
    // The same loop, run by the host on the simulated stage, X only.
    let host_args = TrackArgs {
        axes: piezo_workbench::control::trajectory::Axes::X,
        ..args.clone()
    };
    let host = run(
        session,
        &host_args,
        &mut StageSource::fresh("sim"),
        false,
        &[],
        &mut |_| {},
    )?;
    #[derive(serde::Serialize)]
    struct Report<'a> {
        stage: &'a str,
        controller: &'static str,
        board: response::BoardTracking,
        host_side: &'a piezo_workbench::control::metrics::TrackingMetrics,
        loaded: &'a piezo_workbench::stage::pyrpl::loader::BoardLoop,
    }
    let m = &host.metrics;
    emit(
        json,
        &Report {
            stage: url,
            controller: "feedback",
            board: on_board,
            host_side: m,
            loaded: plan,
        },
        &format!(
            "{:.0} µm sine at {} Hz on the board-side loop (X), beside the host's loop on the simulated stage",
            args.amplitude_um, freq_hz
        ),
        &[
            row("RMS error, board", on_board.rms_err_um, 3, "µm", ""),
            row("RMS error, host side", m.rms_err_x_um, 3, "µm", ""),
            row("max error, board", on_board.max_err_um, 3, "µm", ""),
            row("max error, host side", m.max_err_x_um, 3, "µm", ""),
            row("phase lag, board", on_board.phase_lag_deg, 2, "°", ""),
            row(
                "phase lag, host side",
                m.phase_lag_x_deg.unwrap_or(f64::NAN),
                2,
                "°",
                "",
            ),
        ],
    )
}
