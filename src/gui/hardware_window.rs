//! The stage selector's hardware window: connect to a Red Pitaya (or the emulator) at an
//! address, and show its `*IDN?` reply, the link's measured round trip and throughput,
//! and what that means for control. The worker runs the check ([`Job::CheckLink`]: it
//! plays one segment at 0 V and leaves the outputs off) and keeps the connected board
//! for "Use this board".
//!
//! Its second part is the PyRPL link for closed-loop work: the session's X loop as the
//! board's modules would hold it (the IIR's designed against its rounded response, and
//! the margins on the measured plant both ways), and "Load loop onto board", which the
//! worker runs ([`Job::LoadBoardLoop`]: every register read back).

use eframe::egui;

use super::panel::PanelCx;
use super::state::JobOwner;
use crate::board::plan::{self as loader, BoardMargins};
use crate::stage::pyrpl::loader::BoardLoop;
use crate::stage::redpitaya::{LinkReport, RedPitayaConfig};
use crate::worker::{Job, JobId};

/// The PyRPL board's loop as planned for the window.
pub struct BoardView {
    /// The loop, checked.
    pub plan: BoardLoop,
    /// The margins on the session's measured plant, designed and rounded (None without
    /// a measured plant).
    pub margins: Option<BoardMargins>,
    /// The IIR's magnitude, designed and rounded: (log10 f, dB).
    pub designed_db: Vec<[f64; 2]>,
    /// The same, as the board holds it.
    pub quantised_db: Vec<[f64; 2]>,
    /// Rounded over designed, dB.
    pub difference_db: Vec<[f64; 2]>,
    /// Rounded over designed, degrees.
    pub difference_deg: Vec<[f64; 2]>,
}

/// The window's state.
pub struct HardwareWindow {
    /// Shown.
    pub open: bool,
    /// `HOST:PORT`.
    pub address: String,
    /// The last check's outcome (the worker holds the board it connected to).
    pub last: Option<Result<LinkReport, String>>,
    /// The check in flight.
    pub checking: Option<JobId>,
    /// The PyRPL board's `HOST:PORT`.
    pub pyrpl_address: String,
    /// The IIR's decimation from 125 MHz.
    pub loops: u32,
    /// The loop as planned for the board (or why it cannot go there).
    pub board: Option<Result<BoardView, String>>,
    /// The load in flight.
    pub loading: Option<JobId>,
    /// The last load's outcome.
    pub loaded: Option<Result<String, String>>,
}

impl Default for HardwareWindow {
    fn default() -> Self {
        Self {
            open: false,
            address: RedPitayaConfig::default().address,
            last: None,
            checking: None,
            pyrpl_address: format!("127.0.0.1:{}", crate::stage::pyrpl::monitor::DEFAULT_PORT),
            loops: 1000,
            board: None,
            loading: None,
            loaded: None,
        }
    }
}

/// Plans the session's X loop for the board (cheap: a few sections and a few hundred
/// frequencies, within a frame).
fn plan_board(p: &mut HardwareWindow, cx: &PanelCx<'_>) {
    use crate::stage::pyrpl::iir::{CLOCK_HZ, IirFormat};
    let hw = &cx.session.hardware;
    let planned = loader::plan(
        &cx.session.control,
        crate::stage::Axis::X,
        hw,
        p.loops,
        &IirFormat::PYRPL,
        [hw.amplifier_min_v, hw.amplifier_max_v],
    );
    p.board = Some(planned.map_err(|e| e.to_string()).map(|plan| {
        let margins = cx
            .session
            .plant
            .as_ref()
            .map(|pl| loader::predicted_margins(&plan, hw, &pl.x));
        let rate = CLOCK_HZ / f64::from(plan.loops);
        let (mut designed_db, mut quantised_db, mut difference_db, mut difference_deg) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        if let Some(q) = &plan.iir {
            let dt = q.dt_s;
            for i in 0..300 {
                let f = 1.0 * (0.45 * rate).powf(f64::from(i) / 299.0);
                let d = crate::stage::pyrpl::iir::sum_response(&q.designed, f, dt);
                let r = q.response(f);
                let x = f.log10();
                designed_db.push([x, 20.0 * d.norm().max(1e-30).log10()]);
                quantised_db.push([x, 20.0 * r.norm().max(1e-30).log10()]);
                difference_db.push([x, 20.0 * (r.norm() / d.norm()).log10()]);
                difference_deg.push([x, (r / d).arg().to_degrees()]);
            }
        }
        BoardView {
            plan,
            margins,
            designed_db,
            quantised_db,
            difference_db,
            difference_deg,
        }
    }));
}

/// Asks the worker to load the planned loop onto the board.
fn load_board(p: &mut HardwareWindow, cx: &mut PanelCx<'_>) {
    let Some(Ok(view)) = &p.board else { return };
    p.loaded = None;
    // The job layer plans the loop again from the session (the same plan the window
    // shows) and gates it on the measured plant at the board's rate.
    let spec = crate::jobs::board::BoardLoadSpec::new(
        cx.session,
        p.pyrpl_address.trim(),
        crate::stage::Axis::X,
        view.plan.loops,
    );
    match spec {
        Ok(spec) => {
            let id = cx.begin(JobOwner::BoardLoad, Job::LoadBoardLoop(Box::new(spec)));
            p.loading = Some(id);
        }
        Err(e) => {
            let message = format!("the loop was not sent: {e}");
            cx.view.log(message.clone());
            p.loaded = Some(Err(message));
        }
    }
}

/// The PyRPL part of the window.
fn board_section(p: &mut HardwareWindow, cx: &mut PanelCx<'_>, ui: &mut egui::Ui) {
    ui.heading("PyRPL board: the loop on the FPGA");
    ui.label(
        "For closed-loop work: the session's X loop runs on the board's PID and IIR modules \
         (pid0–2 and the IIR summed at X's DAC; see the README). The SCPI link above is for \
         open-loop work.",
    );
    ui.horizontal(|ui| {
        let label = ui.label("PyRPL address");
        ui.text_edit_singleline(&mut p.pyrpl_address)
            .labelled_by(label.id);
        let label = ui.label("loops");
        let changed = ui
            .add(egui::DragValue::new(&mut p.loops).range(5..=1023))
            .labelled_by(label.id)
            .on_hover_text("The IIR runs at 125 MHz / loops")
            .changed();
        if ui.button("Check loop").clicked() || changed {
            plan_board(p, cx);
        }
    });
    match &p.board {
        None => {
            ui.label("Press \"Check loop\" to see the loop as the board would hold it.");
        }
        Some(Err(e)) => {
            ui.colored_label(
                ui.visuals().error_fg_color,
                format!("Cannot go onto the board: {e}"),
            );
        }
        Some(Ok(v)) => {
            let plan = &v.plan;
            ui.label(format!(
                "kp {:.4}, ki {:.1} /s, setpoint weight {:.3}, PPF gain {:.4} (DAC counts per ADC count)",
                plan.kp, plan.ki_per_s, plan.setpoint_weight, plan.damping_gain
            ));
            if let Some(q) = &plan.iir {
                let moved = q.poles.iter().map(|x| x.moved).fold(0.0, f64::max);
                let radius = q.poles.iter().map(|x| x.radius).fold(0.0, f64::max);
                ui.label(format!(
                    "IIR: {} sections at {:.0} Hz; rounding moves a pole by {moved:.2e} at most (largest radius {radius:.9}); \
                     the response by {:.2e} dB and {:.2e}° at most",
                    q.quantised.len(),
                    1.0 / q.dt_s,
                    q.worst_gain_change_db,
                    q.worst_phase_change_deg
                ));
            } else {
                ui.label("No damping loop: the IIR stays off.");
            }
            match &v.margins {
                Some(m) => {
                    ui.label(format!(
                        "Margins at the plant input on the measured plant: designed {:.2} dB / {:.1}°, \
                         after rounding {:.2} dB / {:.1}°",
                        m.designed.gain_margin_db,
                        m.designed.phase_margin_deg,
                        m.quantised.gain_margin_db,
                        m.quantised.phase_margin_deg
                    ));
                }
                None => {
                    ui.label("No measured plant in the session: no margins to predict.");
                }
            }
            if !v.designed_db.is_empty() {
                use egui_plot::{Legend, Line, Plot, PlotPoints};
                let formatter = |m: egui_plot::GridMark, _: &std::ops::RangeInclusive<f64>| {
                    format!("{:.0}", 10f64.powf(m.value))
                };
                ui.columns(2, |cols| {
                    Plot::new("board_iir")
                        .height(180.0)
                        .legend(Legend::default())
                        .x_axis_label("frequency [Hz]")
                        .y_axis_label("IIR gain [dB]")
                        .x_axis_formatter(formatter)
                        .show(&mut cols[0], |pl| {
                            pl.line(Line::new(
                                "designed",
                                PlotPoints::from(v.designed_db.clone()),
                            ));
                            pl.line(Line::new(
                                "on the board",
                                PlotPoints::from(v.quantised_db.clone()),
                            ));
                        });
                    Plot::new("board_iir_difference")
                        .height(180.0)
                        .legend(Legend::default())
                        .x_axis_label("frequency [Hz]")
                        .y_axis_label("board / designed")
                        .x_axis_formatter(formatter)
                        .show(&mut cols[1], |pl| {
                            pl.line(Line::new(
                                "gain [dB]",
                                PlotPoints::from(v.difference_db.clone()),
                            ));
                            pl.line(Line::new(
                                "phase [°]",
                                PlotPoints::from(v.difference_deg.clone()),
                            ));
                        });
                });
            }
        }
    }
    ui.horizontal(|ui| {
        let busy = p.loading.is_some();
        let ready = matches!(p.board, Some(Ok(_)));
        if ui
            .add_enabled(ready && !busy, egui::Button::new(if busy { "Loading..." } else { "Load loop onto board" }))
            .on_hover_text("Disarms the board, writes every register, reads each back, then routes the modules to the DAC")
            .clicked()
        {
            load_board(p, cx);
        }
    });
    match &p.loaded {
        Some(Ok(m)) => {
            ui.label(m);
        }
        Some(Err(e)) => {
            ui.colored_label(ui.visuals().error_fg_color, format!("Not loaded: {e}"));
        }
        None => {}
    }
}

impl HardwareWindow {
    /// Whether a check is under way.
    pub fn checking(&self) -> bool {
        self.checking.is_some()
    }
}

/// Starts a check of the board at the window's address with the session's wiring.
fn check(p: &mut HardwareWindow, cx: &mut PanelCx<'_>) {
    let config = RedPitayaConfig {
        address: p.address.trim().to_owned(),
        ..cx.session.hardware.clone()
    };
    p.last = None;
    let id = cx.begin(JobOwner::Link, Job::CheckLink(Box::new(config)));
    p.checking = Some(id);
}

impl HardwareWindow {
    /// Draws the window if open.
    pub fn window(&mut self, ctx: &egui::Context, cx: &mut PanelCx<'_>) {
        window(self, cx, ctx);
    }
}

fn window(p: &mut HardwareWindow, cx: &mut PanelCx<'_>, ctx: &egui::Context) {
    let mut open = p.open;
    egui::Window::new("Hardware: Red Pitaya")
        .open(&mut open)
        .default_width(760.0)
        .show(ctx, |ui| {
        ui.horizontal(|ui| {
            let label = ui.label("Address");
            ui.text_edit_singleline(&mut p.address).labelled_by(label.id);
            let busy = p.checking();
            if ui.add_enabled(!busy, egui::Button::new(if busy { "Connecting..." } else { "Connect" })).clicked() {
                check(p, cx);
            }
        });
        ui.label("Wiring and scaling come from the session's `hardware` section.");
        match &p.last {
            Some(Ok(r)) => {
                ui.label(format!("IDN: {}", r.idn));
                ui.label(format!("Round trip: {:.2} ms", r.round_trip_ms));
                ui.label(format!(
                    "Throughput: {:.0} samples/s while playing and recording at {:.0} Hz ({:.0} % of real time)",
                    r.throughput_samples_per_s,
                    r.sample_rate_hz,
                    100.0 * r.throughput_samples_per_s / r.sample_rate_hz
                ));
                ui.label(format!(
                    "A host closed loop over this link can run at about {:.0} Hz (each tick one level set and two \
                     reads); open loop, feedforward and identification run segment by segment at the full rate. \
                     Gains tuned for 10 kHz must be checked at the link rate: `track --stage` prints the margins.",
                    r.host_loop_rate_hz
                ));
            }
            Some(Err(e)) => {
                ui.colored_label(ui.visuals().error_fg_color, format!("Link check failed: {e}"));
            }
            None => {
                ui.label("Not checked yet.");
            }
        }
        ui.separator();
        ui.horizontal(|ui| {
            if ui
                .add_enabled(
                    matches!(p.last, Some(Ok(_))) && !cx.view.stage_busy(),
                    egui::Button::new("Use this board"),
                )
                .on_hover_text("Runs, step tests and recordings go to the board; the loop runs at the link's rate")
                .clicked()
                && let Some(Ok(report)) = &p.last
            {
                let caps = report.capabilities.clone();
                // The hand-over gate: both axes' gains, at the rate the link keeps, must be
                // predicted stable on the session's measured plant.
                let config = crate::control::link_rate_config(
                    cx.session.control.clone(),
                    &caps,
                    cx.session.hardware.slew_v_per_s,
                );
                match crate::control::tuning::gate(cx.session.plant.as_ref(), &config) {
                    Ok(_) => {
                        cx.use_checked_board();
                        // The board is the worker's now; a new check connects again.
                        p.last = None;
                    }
                    Err(e) => cx.view.status = format!("not handed to the board: {e}"),
                }
            }
            if ui
                .add_enabled(!cx.view.on_simulated && !cx.view.stage_busy(), egui::Button::new("Back to the simulated stage"))
                .clicked()
            {
                cx.use_simulated_stage();
            }
        });
        ui.separator();
        board_section(p, cx, ui);
    });
    p.open = open;
}
