//! `experiment closed-loop`: the loop measured in closed loop (T, S, the loop gain at the
//! plant input, a shaped step) beside what the measured plant predicts, on the host or on
//! a PyRPL board.

use super::super::figures::FiguresJson;
use super::*;

/// `experiment closed-loop`: the figures, measured beside what the session's measured
/// plant predicts for the same loop.
#[derive(Serialize)]
pub(super) struct ClosedLoopJson<'a> {
    controller: &'static str,
    #[serde(flatten)]
    measured: &'a piezo_workbench::control::response::LoopResponse,
    /// The same figures predicted on the session's measured plant (absent without one).
    predicted: Option<FiguresJson>,
    /// The margins of the physical loop measured by injection at the plant input (the
    /// same as `input_loop`, under the name `predicted` uses).
    plant_input: Option<piezo_workbench::control::tuning::LoopMargins>,
}

/// `experiment closed-loop --stage pyrpl://…`: the board's measurement beside the same
/// loop on the simulated stage (host side) and the prediction.
#[derive(Serialize)]
pub(super) struct BoardClosedLoopJson<'a> {
    controller: &'static str,
    stage: &'a str,
    #[serde(flatten)]
    measured: &'a piezo_workbench::control::response::LoopResponse,
    /// What went onto the board: gains in board units, the IIR's rounding.
    board: &'a piezo_workbench::stage::pyrpl::loader::BoardLoop,
    /// The same loop run by the host on the simulated stage at the session's rate.
    host_side: FiguresJson,
    /// The same figures predicted on the session's measured plant (absent without one).
    predicted: Option<FiguresJson>,
    /// The margins of the physical loop measured on the board at the plant input.
    plant_input: Option<piezo_workbench::control::tuning::LoopMargins>,
}

/// Loads the session's X loop onto the board, measures it there with the board's own
/// generators and scope, parks and disarms the board, and sets the figures beside the
/// same loop on the simulated stage.
pub(super) fn closed_loop_on_board(
    controller: LoopController,
    session_path: Option<&Path>,
    json: bool,
    url: &str,
    loops: u32,
) -> Result<()> {
    use piezo_workbench::board::response;
    use piezo_workbench::control::response::{ResponseSettings, mode_grid};
    use piezo_workbench::jobs::board::{BoardLoadSpec, with_loaded};
    use piezo_workbench::jobs::closed_loop::{ClosedLoopSpec, run};
    use piezo_workbench::stage::pyrpl::client;
    if let LoopController::Composite = controller {
        anyhow::bail!(
            "PyRPL's modules run the feedback loop only (feedforward needs the host): use --controller feedback"
        );
    }
    let session = load_session(session_path)?;
    let address = client::parse_url(url)?;
    let load = BoardLoadSpec::new(&session, &address, Axis::X, loops)?;
    let settings = ResponseSettings {
        extra_freqs_hz: session.plant.as_ref().map_or_else(Vec::new, |p| {
            mode_grid(&p.x, load.control.control_rate_hz, 15)
        }),
        ..ResponseSettings::default()
    };
    let measured = with_loaded(&load, |board, plan| {
        eprintln!("loaded the X loop onto {address}; measuring on the board");
        Ok(response::measure_on_board(
            board,
            plan,
            &settings,
            &mut |_| {},
        )?)
    })?;
    let plan = &load.plan;
    // The same loop on the simulated stage, run by the host.
    let spec = ClosedLoopSpec::new(&session, LoopController::Feedback, Axis::X)?;
    let mut stage = sim_stage(&session)?;
    let host_run = run(&spec, &mut stage)?;
    let host = &host_run.measured;
    let predicted = host_run.predicted.as_ref().map(FiguresJson::of);
    let host_side = FiguresJson::measured(host);
    let r = &measured;
    emit(
        json,
        &BoardClosedLoopJson {
            controller: controller.name(),
            stage: url,
            measured: r,
            board: plan,
            host_side,
            predicted,
            plant_input: r.input_loop,
        },
        &format!(
            "Closed loop on the board ({}, X axis), measured with the board's generators and scope",
            controller.name()
        ),
        &[
            row("bandwidth (−3 dB)", r.bandwidth_hz, 2, "Hz", ""),
            row("  same loop, host side", host.bandwidth_hz, 2, "Hz", ""),
            row("peak |T|", r.peak_t_db, 2, "dB", ""),
            row("max |S| (e/r)", r.ms_db, 2, "dB", ""),
            row(
                "gain margin, reference to output",
                r.gain_margin_db,
                2,
                "dB",
                "",
            ),
            row("  same loop, host side", host.gain_margin_db, 2, "dB", ""),
            row(
                "phase margin, reference to output",
                r.phase_margin_deg,
                1,
                "°",
                "",
            ),
            row(
                "gain margin at the plant input",
                r.input_loop.map_or(f64::NAN, |l| l.gain_margin_db),
                2,
                "dB",
                "",
            ),
            row(
                "IIR response change after rounding",
                plan.iir.as_ref().map_or(0.0, |q| q.worst_gain_change_db),
                6,
                "dB",
                "",
            ),
        ],
    )
}

/// Measures the session's loop in closed loop on the stage.
pub(super) fn closed_loop(
    controller: LoopController,
    session_path: Option<&Path>,
    json: bool,
    stage: &str,
    plot: Option<&Path>,
) -> Result<()> {
    use piezo_workbench::jobs::closed_loop::{ClosedLoopSpec, run};
    let session = load_session(session_path)?;
    let spec = ClosedLoopSpec::new(&session, controller, Axis::X)?;
    let mut stage = open_stage(stage, &session)?;
    let out = run(&spec, stage.as_mut())?;
    if let Some(path) = plot {
        let plant = session.plant.as_ref().ok_or_else(|| {
            anyhow::anyhow!(
                "--plot draws the prediction on the measured plant, and the session has none"
            )
        })?;
        let mut control = spec.setup.control.clone();
        control.control_rate_hz = out.control_rate_hz;
        let predicted = piezo_workbench::control::tuning::analyse(
            plant.axis(Axis::X),
            &control.design(Axis::X),
            out.control_rate_hz,
            400,
        );
        let figures =
            piezo_workbench::report::closed_loop_figures(&[(Axis::X, &out, &predicted)], None);
        super::super::draw(
            path,
            "closed_loop",
            "the closed loop measured over its prediction",
            figures,
            2,
        )?;
    }
    let r = &out.measured;
    let predicted = out.predicted.as_ref().map(FiguresJson::of);
    let step = r.step.as_ref();
    emit(
        json,
        &ClosedLoopJson {
            controller: controller.name(),
            measured: r,
            predicted,
            plant_input: r.input_loop,
        },
        &format!(
            "Closed loop ({}, X axis), measured by stepped sine on the reference",
            controller.name()
        ),
        &[
            row("bandwidth (−3 dB)", r.bandwidth_hz, 2, "Hz", ""),
            row("peak |T|", r.peak_t_db, 2, "dB", ""),
            row("max |S| (e/r)", r.ms_db, 2, "dB", ""),
            row(
                "max |S| at the plant input",
                r.input_loop.map_or(f64::NAN, |l| l.ms_db),
                2,
                "dB",
                "",
            ),
            row(
                "gain margin at the plant input",
                r.input_loop.map_or(f64::NAN, |l| l.gain_margin_db),
                2,
                "dB",
                "",
            ),
            row(
                "phase margin at the plant input",
                r.input_loop.map_or(f64::NAN, |l| l.phase_margin_deg),
                1,
                "°",
                "",
            ),
            row(
                "disk margin at the plant input",
                r.input_loop.map_or(f64::NAN, |l| l.disk_margin),
                3,
                "",
                "",
            ),
            row(
                "gain margin, reference to output",
                r.gain_margin_db,
                2,
                "dB",
                "",
            ),
            row(
                "phase margin, reference to output",
                r.phase_margin_deg,
                1,
                "°",
                "",
            ),
            row(
                "step rise",
                step.map_or(f64::NAN, |s| s.rise_time_s * 1e3),
                2,
                "ms",
                "",
            ),
            row(
                "step overshoot",
                step.map_or(f64::NAN, |s| s.overshoot_pct),
                1,
                "%",
                "",
            ),
            row(
                "step settling (2 %)",
                step.map_or(f64::NAN, |s| s.settling_time_s * 1e3),
                2,
                "ms",
                "",
            ),
        ],
    )
}
