//! `experiment closed-loop`: the loop measured in closed loop (T, S, the loop gain at the
//! plant input, a shaped step) beside what the measured plant predicts, on the host or on
//! a PyRPL board.

use super::*;

/// `experiment closed-loop`: the figures, measured beside what the session's measured
/// plant predicts for the same loop.
#[derive(Serialize)]
pub(super) struct ClosedLoopJson<'a> {
    controller: &'static str,
    #[serde(flatten)]
    measured: &'a piezo_workbench::control::response::LoopResponse,
    /// The same figures predicted on the session's measured plant (absent without one).
    predicted: Option<PredictedJson>,
}

#[derive(Serialize)]
pub(super) struct PredictedJson {
    bandwidth_hz: f64,
    gain_margin_db: f64,
    phase_margin_deg: f64,
    ms_db: f64,
    peak_t_db: f64,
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
    host_side: PredictedJson,
    /// The same figures predicted on the session's measured plant (absent without one).
    predicted: Option<PredictedJson>,
}

impl PredictedJson {
    /// The X loop of `config` predicted on the session's measured plant (None without
    /// one).
    pub(super) fn on_plant(
        session: &piezo_workbench::session::Session,
        config: &piezo_workbench::control::ControlConfig,
    ) -> Option<Self> {
        session.plant.as_ref().map(|plant| {
            let a = piezo_workbench::control::tuning::analyse(
                &plant.x,
                &config.design(Axis::X),
                config.control_rate_hz,
                400,
            );
            Self {
                bandwidth_hz: a.figures.bandwidth_hz,
                gain_margin_db: a.figures.gain_margin_db,
                phase_margin_deg: a.figures.phase_margin_deg,
                ms_db: a.figures.ms_db,
                peak_t_db: a.figures.peak_t_db,
            }
        })
    }

    pub(super) fn measured(r: &piezo_workbench::control::response::LoopResponse) -> Self {
        Self {
            bandwidth_hz: r.bandwidth_hz,
            gain_margin_db: r.gain_margin_db,
            phase_margin_deg: r.phase_margin_deg,
            ms_db: r.ms_db,
            peak_t_db: r.peak_t_db,
        }
    }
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
    use piezo_workbench::board::{plan as loader, response};
    use piezo_workbench::control::response::{ResponseSettings, measure, mode_grid};
    use piezo_workbench::control::{ClosedLoop, Mode};
    use piezo_workbench::stage::pyrpl::{client, iir::IirFormat};
    if let LoopController::Composite = controller {
        anyhow::bail!(
            "PyRPL's modules run the feedback loop only (feedforward needs the host): use --controller feedback"
        );
    }
    let session = load_session(session_path)?;
    let address = client::parse_url(url)?;
    let hw = &session.hardware;
    let plan = loader::plan(
        &session.control,
        Axis::X,
        hw,
        loops,
        &IirFormat::PYRPL,
        [hw.amplifier_min_v, hw.amplifier_max_v],
    )?;
    let mut board = client::PyrplBoard::connect(&address, hw.clone())?;
    let extra = |rate_hz: f64| {
        session
            .plant
            .as_ref()
            .map_or_else(Vec::new, |p| mode_grid(&p.x, rate_hz, 15))
    };
    let settings = ResponseSettings {
        extra_freqs_hz: extra(piezo_workbench::stage::pyrpl::iir::CLOCK_HZ / f64::from(loops)),
        ..ResponseSettings::default()
    };
    let measured = (|| -> Result<_> {
        board.load(&plan)?;
        eprintln!("loaded the X loop onto {address}; measuring on the board");
        let r = response::measure_on_board(&mut board, &plan, &settings, &mut |_| {})?;
        board.park()?;
        Ok(r)
    })();
    let measured = match measured {
        Ok(r) => r,
        Err(e) => {
            return Err(match board.disarm() {
                Ok(()) => e,
                Err(d) => e.context(format!(
                    "disarming the board failed too ({d}): its outputs may still be driven"
                )),
            });
        }
    };
    // The same loop on the simulated stage, run by the host.
    let models = super::super::track::session_models(&session)?;
    let mut stage = sim_stage(&session)?;
    let config = piezo_workbench::control::ControlConfig {
        mode: Mode::Feedback,
        ..session.control.clone()
    };
    let host = {
        let mut lp = ClosedLoop::new(&mut stage, config.clone(), models)?;
        lp.set_plant(session.plant.clone());
        measure(
            &mut lp,
            &ResponseSettings {
                extra_freqs_hz: extra(config.control_rate_hz),
                ..ResponseSettings::default()
            },
        )
    };
    let predicted = PredictedJson::on_plant(&session, &config);
    let host_side = PredictedJson::measured(&host);
    let r = &measured;
    emit(
        json,
        &BoardClosedLoopJson {
            controller: controller.name(),
            stage: url,
            measured: r,
            board: &plan,
            host_side,
            predicted,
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
            row("gain margin", r.gain_margin_db, 2, "dB", ""),
            row("  same loop, host side", host.gain_margin_db, 2, "dB", ""),
            row("phase margin", r.phase_margin_deg, 1, "°", ""),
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
) -> Result<()> {
    use piezo_workbench::control::response::{ResponseSettings, measure};
    use piezo_workbench::control::{ClosedLoop, Mode};
    let session = load_session(session_path)?;
    let models = super::super::track::session_models(&session)?;
    let mut stage = open_stage(stage, &session)?;
    let mut config = piezo_workbench::control::link_rate_config(
        session.control.clone(),
        &stage.capabilities(),
        session.hardware.slew_v_per_s,
    );
    config.mode = match controller {
        LoopController::Feedback => Mode::Feedback,
        LoopController::Composite => Mode::Composite,
    };
    let predicted = PredictedJson::on_plant(&session, &config);
    let config_rate = config.control_rate_hz;
    let result = (|| -> Result<_> {
        let settings = ResponseSettings {
            extra_freqs_hz: session.plant.as_ref().map_or_else(Vec::new, |p| {
                piezo_workbench::control::response::mode_grid(&p.x, config_rate, 15)
            }),
            ..ResponseSettings::default()
        };
        let mut lp = ClosedLoop::new(&mut stage, config.clone(), models)?;
        lp.set_plant(session.plant.clone());
        let mut r = measure(&mut lp, &settings);
        if config.mode == Mode::Composite {
            // With feedforward, y/r is not the feedback loop's T, so T/(1 − T) says
            // nothing of its margins: they come from the same loop measured without
            // feedforward (the injection at the plant input holds either way).
            lp.set_mode(Mode::Feedback);
            let fb = measure(&mut lp, &settings);
            r.gain_margin_db = fb.gain_margin_db;
            r.phase_margin_deg = fb.phase_margin_deg;
            r.trips.extend(fb.trips);
        }
        Ok(r)
    })();
    let safe = stage.go_safe();
    let r = result?;
    safe.context("returning the stage to 0 V")?;
    let step = r.step.as_ref();
    emit(
        json,
        &ClosedLoopJson {
            controller: controller.name(),
            measured: &r,
            predicted,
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
            row("gain margin", r.gain_margin_db, 2, "dB", ""),
            row("phase margin", r.phase_margin_deg, 1, "°", ""),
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
