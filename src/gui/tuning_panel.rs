//! The PID tuning panel: gains, derivative filter and notch as labelled drag values that
//! reach the running loop at once; a closed-loop step test with its figures; the
//! step-response tuning rule (an open-loop step on the worker, then the resonance-limited
//! rule of `control::tuning`); the loop's Bode plot with margins and bandwidth from the
//! linear plant model; live plots of reference, position, error and voltage; and the last
//! stable gains, one click away after a trip.

use std::collections::VecDeque;

use eframe::egui;
use egui_plot::{Legend, Line, Plot, PlotPoints};

use super::app::WorkbenchApp;
use super::plot::min_max_decimate;
use super::state::{JobOwner, RunOwner};
use crate::control::metrics::StepMetrics;
use crate::control::tuning::{LoopAnalysis, StepIdentification, analyse, gains_from_step};
use crate::control::{ControlConfig, NotchConfig, PidGains, Sample, Shape, Trajectory};
use crate::experiments::sweep::SweepProgress;
use crate::plant::AxisPlant;
use crate::stage::Axis;
use crate::worker::{Command, Job, TelemetryBatch};

/// Seconds of live telemetry the panel keeps.
const LIVE_S: f64 = 2.0;

/// The panel's state.
pub struct TuningPanel {
    /// Which axis the gain fields edit.
    pub axis: Axis,
    /// Edit X and Y together.
    pub both_axes: bool,
    /// Step test: from, to (µm).
    pub step_um: [f64; 2],
    /// The last step test's figures (X, Y).
    pub step_metrics: Option<[StepMetrics; 2]>,
    /// Gain margin the tuning rule aims for.
    pub gain_margin: f64,
    /// What the last open-loop step test found, and the rule's gains.
    pub identified: Option<(Axis, StepIdentification, PidGains)>,
    /// An open-loop step test is running on the worker.
    pub identifying: bool,
    /// What the resonance-limited rule gives on the measured plant (axis, gains).
    pub from_plant: Option<(Axis, PidGains)>,
    /// Gains that last ran without tripping.
    pub last_stable: [PidGains; 2],
    /// The last trip's reason, until cleared.
    pub trip: Option<String>,
    /// The gains the worker last reported in effect (X, Y).
    pub worker_gains: [PidGains; 2],
    /// A plant measurement on the worker: where it is (share done, axis, frequency).
    pub measuring: Option<SweepProgress>,
    /// The open-loop step test's progress: stage seconds played and in all.
    pub step_progress: Option<(f64, f64)>,
    pub(super) live: VecDeque<Sample>,
    pub(super) live_capacity: usize,
    bode: Option<(PidGains, Option<NotchConfig>, AxisPlant, LoopAnalysis)>,
}

impl TuningPanel {
    /// A panel whose "last stable" gains start as `gains`.
    pub fn new(gains: [PidGains; 2]) -> Self {
        Self {
            axis: Axis::X,
            both_axes: true,
            step_um: [20.0, 25.0],
            step_metrics: None,
            gain_margin: 2.5,
            identified: None,
            identifying: false,
            from_plant: None,
            last_stable: gains,
            trip: None,
            worker_gains: gains,
            measuring: None,
            step_progress: None,
            live: VecDeque::new(),
            live_capacity: (LIVE_S * 10_000.0) as usize,
            bode: None,
        }
    }

    /// Takes a telemetry batch into the live plots.
    pub fn push(&mut self, batch: &TelemetryBatch) {
        self.worker_gains = batch.gains;
        for s in &batch.samples {
            if self.live.len() == self.live_capacity {
                self.live.pop_front();
            }
            self.live.push_back(*s);
        }
    }

    /// The loop analysis for the edited axis, recomputed only when gains or notch change.
    pub fn analysis(
        &mut self,
        control: &ControlConfig,
        plant: &AxisPlant,
        gains: PidGains,
    ) -> LoopAnalysis {
        if let Some((g, n, p, a)) = &self.bode
            && *g == gains
            && *n == control.notch
            && p == plant
        {
            return a.clone();
        }
        let a = analyse(plant, &gains, control, 300);
        self.bode = Some((gains, control.notch, plant.clone(), a.clone()));
        a
    }
}

fn gains_of(app: &WorkbenchApp, axis: Axis) -> PidGains {
    match axis {
        Axis::X => app.session.control.gains_x,
        Axis::Y => app.session.control.gains_y,
    }
}

/// Sets gains in the session and on the running loop.
pub fn apply_gains(app: &mut WorkbenchApp, gains: [PidGains; 2]) {
    app.session.control.gains_x = gains[0];
    app.session.control.gains_y = gains[1];
    app.queue(Command::SetGains(gains));
}

/// Goes back to the last gains that ran without a trip and clears the trip.
pub fn restore_last_stable(app: &mut WorkbenchApp) {
    let g = app.tuning.last_stable;
    apply_gains(app, g);
    app.queue(Command::Reset);
    app.tuning.trip = None;
    app.status = "back to the last stable gains; stage at rest".into();
}

/// Starts the closed-loop step test in the session's controller mode.
pub fn start_step_test(app: &mut WorkbenchApp) {
    let [from_um, to_um] = app.tuning.step_um;
    let trajectory = Trajectory::new(
        Shape::Step {
            from_um,
            to_um,
            at_s: 0.1,
        },
        0.2,
    );
    app.start_run(
        RunOwner::StepTest,
        trajectory,
        (to_um - from_um).abs().max(1.0),
    );
}

/// Draws the panel.
pub fn ui(app: &mut WorkbenchApp, ui: &mut egui::Ui) {
    ui.horizontal(|ui| {
        ui.heading("PID tuning");
        let mut mode = app.session.control.mode;
        egui::ComboBox::from_label("Controller")
            .selected_text(mode.name())
            .show_ui(ui, |ui| {
                for m in crate::control::Mode::ALL {
                    ui.selectable_value(&mut mode, m, m.name());
                }
            });
        if mode != app.session.control.mode {
            app.session.control.mode = mode;
            app.queue(Command::SetMode(mode));
        }
        ui.label("(step tests run under this controller; a step through feedforward rings the resonance)");
    });
    if let Some(reason) = app.tuning.trip.clone() {
        ui.horizontal(|ui| {
            ui.colored_label(ui.visuals().error_fg_color, format!("Tripped: {reason}"));
            if ui.button("Back to last stable gains").clicked() {
                restore_last_stable(app);
            }
        });
    }
    ui.separator();
    ui.columns(2, |cols| {
        controls(app, &mut cols[0]);
        plots(app, &mut cols[1]);
    });
}

fn controls(app: &mut WorkbenchApp, ui: &mut egui::Ui) {
    ui.horizontal(|ui| {
        ui.label("Edit");
        ui.selectable_value(&mut app.tuning.axis, Axis::X, "X");
        ui.selectable_value(&mut app.tuning.axis, Axis::Y, "Y");
        ui.checkbox(&mut app.tuning.both_axes, "same gains on both axes");
    });
    let axis = app.tuning.axis;
    let mut g = gains_of(app, axis);
    let mut changed = false;
    egui::Grid::new("pid_gains").num_columns(2).show(ui, |ui| {
        let field =
            |ui: &mut egui::Ui, name: &str, value: &mut f64, speed: f64, max: f64, unit: &str| {
                let label = ui.label(name);
                let r = ui
                    .add(
                        egui::DragValue::new(value)
                            .speed(speed)
                            .range(0.0..=max)
                            .max_decimals(6)
                            .suffix(format!(" {unit}")),
                    )
                    .labelled_by(label.id);
                ui.end_row();
                r.changed()
            };
        changed |= field(ui, "Kp", &mut g.kp_v_per_um, 0.001, 100.0, "V/µm");
        changed |= field(ui, "Ki", &mut g.ki_v_per_um_s, 1.0, 1e6, "V/(µm·s)");
        changed |= field(ui, "Kd", &mut g.kd_v_s_per_um, 1e-6, 1.0, "V·s/µm");
        changed |= field(ui, "Derivative filter Tf", &mut g.tf_s, 1e-5, 0.1, "s");
    });
    if changed {
        let mut both = [app.session.control.gains_x, app.session.control.gains_y];
        match (app.tuning.both_axes, axis) {
            (true, _) => both = [g, g],
            (false, Axis::X) => both[0] = g,
            (false, Axis::Y) => both[1] = g,
        }
        apply_gains(app, both);
    }
    ui.separator();
    let mut notch = app.session.control.notch;
    let mut enabled = notch.is_some();
    let mut n = notch.unwrap_or(NotchConfig {
        freq_hz: 422.0,
        damping_ratio: 0.3,
    });
    let mut notch_changed = ui.checkbox(&mut enabled, "Notch").changed();
    egui::Grid::new("pid_notch").num_columns(2).show(ui, |ui| {
        let label = ui.label("Notch frequency");
        notch_changed |= ui
            .add_enabled(
                enabled,
                egui::DragValue::new(&mut n.freq_hz)
                    .range(10.0..=4000.0)
                    .suffix(" Hz"),
            )
            .labelled_by(label.id)
            .changed();
        ui.end_row();
        let label = ui.label("Notch damping");
        notch_changed |= ui
            .add_enabled(
                enabled,
                egui::DragValue::new(&mut n.damping_ratio)
                    .range(0.01..=2.0)
                    .speed(0.01),
            )
            .labelled_by(label.id)
            .changed();
        ui.end_row();
    });
    if notch_changed {
        notch = enabled.then_some(n);
        app.session.control.notch = notch;
        app.queue(Command::SetNotch(notch));
    }
    ui.horizontal(|ui| {
        ui.label("Last stable:");
        let s = app.tuning.last_stable[match axis {
            Axis::X => 0,
            Axis::Y => 1,
        }];
        ui.label(format!(
            "Kp {:.4}, Ki {:.1}, Kd {:.2e}",
            s.kp_v_per_um, s.ki_v_per_um_s, s.kd_v_s_per_um
        ));
    });
    if ui.button("Restore last stable gains").clicked() {
        restore_last_stable(app);
    }
    ui.label(format!(
        "Gains in effect on the worker: Kp {:.4}, Ki {:.1}",
        app.tuning.worker_gains[0].kp_v_per_um, app.tuning.worker_gains[0].ki_v_per_um_s
    ));
    ui.separator();
    ui.strong("Step test (closed loop)");
    ui.horizontal(|ui| {
        let label = ui.label("Step from");
        ui.add(
            egui::DragValue::new(&mut app.tuning.step_um[0])
                .range(0.0..=50.0)
                .suffix(" µm"),
        )
        .labelled_by(label.id);
        let label = ui.label("Step to");
        ui.add(
            egui::DragValue::new(&mut app.tuning.step_um[1])
                .range(0.0..=50.0)
                .suffix(" µm"),
        )
        .labelled_by(label.id);
        if ui
            .add_enabled(!app.stage_busy(), egui::Button::new("Step test"))
            .clicked()
        {
            start_step_test(app);
        }
    });
    match &app.tuning.step_metrics {
        Some(m) => {
            egui::Grid::new("step_metrics")
                .num_columns(3)
                .striped(true)
                .show(ui, |ui| {
                    for h in ["", "X", "Y"] {
                        ui.strong(h);
                    }
                    ui.end_row();
                    let mut row = |name: &str, v: [f64; 2], scale: f64, unit: &str| {
                        ui.label(name);
                        ui.label(format!("{:.3} {unit}", v[0] * scale));
                        ui.label(format!("{:.3} {unit}", v[1] * scale));
                        ui.end_row();
                    };
                    row("rise time", [m[0].rise_time_s, m[1].rise_time_s], 1e3, "ms");
                    row(
                        "overshoot",
                        [m[0].overshoot_pct, m[1].overshoot_pct],
                        1.0,
                        "%",
                    );
                    row(
                        "settling (2 %)",
                        [m[0].settling_time_s, m[1].settling_time_s],
                        1e3,
                        "ms",
                    );
                    row(
                        "steady-state error",
                        [m[0].steady_state_error_um, m[1].steady_state_error_um],
                        1e3,
                        "nm",
                    );
                });
        }
        None => {
            ui.label("no step test yet");
        }
    }
    ui.separator();
    ui.strong("Tuning rule (resonance-limited PI at a gain margin)");
    ui.horizontal(|ui| {
        let label = ui.label("Gain margin");
        ui.add(
            egui::DragValue::new(&mut app.tuning.gain_margin)
                .range(1.2..=10.0)
                .speed(0.05),
        )
        .labelled_by(label.id);
        // From the measured plant: |G| at each of its modes, as the model reads it.
        let plant_rule = app.session.plant.as_ref().and_then(|p| {
            crate::control::tuning::gains_from_plant(p.axis(axis), app.tuning.gain_margin)
        });
        if ui
            .add_enabled(
                plant_rule.is_some(),
                egui::Button::new("Tune from measured plant"),
            )
            .on_disabled_hover_text("measure the plant first")
            .clicked()
            && let Some(g) = plant_rule
        {
            app.tuning.from_plant = Some((axis, g));
        }
        if app.tuning.identifying {
            let (done_s, total_s) = app.tuning.step_progress.unwrap_or((0.0, 1.0));
            ui.add(
                egui::ProgressBar::new((done_s / total_s.max(1e-9)) as f32)
                    .desired_width(120.0)
                    .text("Identifying..."),
            );
            if ui.button("Stop step test").clicked() {
                app.queue(Command::Stop);
            }
        } else if ui
            .add_enabled(
                !app.stage_busy(),
                egui::Button::new("Tune from step response"),
            )
            .clicked()
        {
            app.tuning.identifying = true;
            app.begin(
                JobOwner::StepTest(axis),
                Job::StepTest {
                    axis,
                    bias_v: 60.0,
                    step_v: 3.0,
                },
            );
        }
    });
    if let Some((a, gains)) = app.tuning.from_plant {
        let analysis =
            app.session.plant.as_ref().map(|p| {
                crate::control::tuning::analyse(p.axis(a), &gains, &app.session.control, 300)
            });
        ui.label(format!(
            "{a:?}, from the measured plant: Kp {:.4}, Ki {:.1} -> predicted GM {:.1} dB, bandwidth {:.1} Hz",
            gains.kp_v_per_um,
            gains.ki_v_per_um_s,
            analysis.as_ref().map_or(f64::NAN, |x| x.gain_margin_db),
            analysis.as_ref().map_or(f64::NAN, |x| x.bandwidth_hz)
        ));
        if ui.button("Use the plant rule's gains").clicked() {
            apply_rule_gains(app, a, gains);
        }
    }
    if let Some((a, id, gains)) = app.tuning.identified {
        ui.label(format!(
            "{a:?}: gain {:.3} µm/V, ringing {:.1} Hz, ζ {:.4} -> Kp {:.4}, Ki {:.1}",
            id.gain_um_per_v,
            id.ringing_hz,
            id.damping_ratio,
            gains.kp_v_per_um,
            gains.ki_v_per_um_s
        ));
        if ui.button("Use these gains").clicked() {
            apply_rule_gains(app, a, gains);
        }
    }
}

/// Puts a tuning rule's gains for `axis` on the loop (on both axes if they share gains).
fn apply_rule_gains(app: &mut WorkbenchApp, axis: Axis, gains: PidGains) {
    let both = if app.tuning.both_axes {
        [gains, gains]
    } else {
        let mut b = [app.session.control.gains_x, app.session.control.gains_y];
        b[if axis == Axis::X { 0 } else { 1 }] = gains;
        b
    };
    apply_gains(app, both);
}

/// Recomputes the rule's gains when a step identification arrives.
pub fn on_identified(app: &mut WorkbenchApp, axis: Axis, id: StepIdentification) {
    app.tuning.identifying = false;
    let gains = gains_from_step(&id, app.tuning.gain_margin);
    app.tuning.identified = Some((axis, id, gains));
}

/// "Measure plant": the frequency-response sweep on the worker, with progress and
/// Cancel. The result becomes the session's `plant` (see [`on_plant_measured`]).
fn plant_controls(app: &mut WorkbenchApp, ui: &mut egui::Ui) {
    ui.horizontal(|ui| {
        match app.tuning.measuring {
            Some(p) => {
                ui.add(
                    egui::ProgressBar::new(p.fraction as f32)
                        .desired_width(240.0)
                        .text(format!("{} axis, {:.1} Hz", p.axis.name().to_uppercase(), p.freq_hz)),
                );
                if ui.button("Cancel").clicked() {
                    app.queue(Command::Stop);
                }
            }
            None => {
                if ui
                    .add_enabled(!app.stage_busy(), egui::Button::new("Measure plant"))
                    .on_hover_text(
                        "2 V stepped sine 0.1–500 Hz on each axis, on the stage in use; the fitted modal model becomes the session's plant",
                    )
                    .clicked()
                {
                    app.tuning.measuring = Some(SweepProgress {
                        axis: Axis::X,
                        freq_hz: 0.0,
                        fraction: 0.0,
                    });
                    app.begin(JobOwner::Plant, Job::MeasurePlant(Box::default()));
                }
            }
        }
    });
}

/// A plant measurement arrived: it becomes the session's plant.
pub fn on_plant_measured(app: &mut WorkbenchApp, plant: crate::plant::PlantModel) {
    app.tuning.measuring = None;
    app.status = format!(
        "plant measured on {}: modes {} Hz",
        plant.provenance.stage,
        plant
            .x
            .modes
            .iter()
            .chain(&plant.y.modes)
            .map(|m| format!("{:.1}", m.freq_hz))
            .collect::<Vec<_>>()
            .join(", ")
    );
    app.session.plant = Some(plant);
    app.tuning.bode = None;
}

fn plots(app: &mut WorkbenchApp, ui: &mut egui::Ui) {
    plant_controls(app, ui);
    let axis = app.tuning.axis;
    let gains = gains_of(app, axis);
    // The loop analysis reads the plant measured on the stage (the session's `plant`),
    // never the simulated stage's configuration.
    let Some(plant) = app.session.plant.as_ref().map(|p| p.axis(axis).clone()) else {
        ui.label(
            "No measured plant in this session, so there are no margins or Bode plot to show. \
             Measure it on the stage with \"Measure plant\" above (or \
             `piezo-workbench experiment sweep --save-session FILE`).",
        );
        return;
    };
    let control = app.session.control.clone();
    let a = app.tuning.analysis(&control, &plant, gains);
    let measured = &plant.measured;
    let meas_db: Vec<[f64; 2]> = (0..measured.len())
        .filter(|&i| measured.freq_hz[i] > 0.0)
        .map(|i| {
            [
                measured.freq_hz[i].log10(),
                20.0 * measured.magnitude_um_per_v[i].max(1e-12).log10(),
            ]
        })
        .collect();
    // Unwrapped like the model's phase, so the two lie on each other past −180°.
    let mut prev_deg = 0.0;
    let meas_phase: Vec<[f64; 2]> = (0..measured.len())
        .filter(|&i| measured.freq_hz[i] > 0.0)
        .map(|i| {
            let mut p = measured.phase_deg[i];
            while p - prev_deg > 180.0 {
                p -= 360.0;
            }
            while p - prev_deg < -180.0 {
                p += 360.0;
            }
            prev_deg = p;
            [measured.freq_hz[i].log10(), p]
        })
        .collect();
    let model_resp: Vec<(f64, (f64, f64))> =
        a.freq_hz.iter().map(|&f| (f, plant.response(f))).collect();
    let model_db: Vec<[f64; 2]> = model_resp
        .iter()
        .map(|(f, g)| [f.log10(), 20.0 * g.0.hypot(g.1).max(1e-12).log10()])
        .collect();
    let mut prev = 0.0;
    let model_phase: Vec<[f64; 2]> = model_resp
        .iter()
        .map(|(f, g)| {
            let mut p = g.1.atan2(g.0).to_degrees();
            while p - prev > 180.0 {
                p -= 360.0;
            }
            while p - prev < -180.0 {
                p += 360.0;
            }
            prev = p;
            [f.log10(), p]
        })
        .collect();
    ui.label(format!(
        "Plant measured {} on {}: {} modes, fit error {:.2} dB rms, points {:.1}–{:.0} Hz (the model beyond is extrapolated)",
        app.session
            .plant
            .as_ref()
            .map_or("", |p| p.provenance.measured_at_utc.as_str()),
        app.session
            .plant
            .as_ref()
            .map_or("", |p| p.provenance.stage.as_str()),
        plant.modes.len(),
        plant.fit_rms_db,
        measured.freq_hz.first().copied().unwrap_or(0.0),
        measured.freq_hz.last().copied().unwrap_or(0.0)
    ));
    ui.label(format!(
        "Gain margin {:.1} dB, phase margin {:.1}°, crossover {:.1} Hz, bandwidth {:.1} Hz{}",
        a.gain_margin_db,
        a.phase_margin_deg,
        a.crossover_hz,
        a.bandwidth_hz,
        if a.stable { "" } else { " — UNSTABLE" }
    ));
    let log_f: Vec<f64> = a.freq_hz.iter().map(|f| f.log10()).collect();
    let height = (ui.available_height() / 5.0).max(80.0);
    let formatter = |mark: egui_plot::GridMark, _range: &std::ops::RangeInclusive<f64>| {
        let f = 10f64.powf(mark.value);
        if f < 1.0 {
            format!("{f:.1}")
        } else {
            format!("{f:.0}")
        }
    };
    Plot::new("bode_mag")
        .height(height)
        .x_axis_formatter(formatter)
        .y_axis_label("dB")
        // The resonance is on the right, the low-frequency plateau high: the bottom
        // left is free for the legend.
        .legend(Legend::default().position(egui_plot::Corner::LeftBottom))
        .show(ui, |p| {
            p.line(Line::new("plant model", PlotPoints::new(model_db.clone())));
            p.line(Line::new(
                "loop gain |L| (model)",
                PlotPoints::new(
                    log_f
                        .iter()
                        .zip(&a.magnitude_db)
                        .map(|(x, y)| [*x, *y])
                        .collect(),
                ),
            ));
            // Measured over predicted: the points on top.
            p.points(
                egui_plot::Points::new("plant measured [dB µm/V]", meas_db.clone()).radius(2.0),
            );
        });
    Plot::new("bode_phase")
        .height(height)
        .x_axis_formatter(formatter)
        .x_axis_label("f [Hz]")
        .y_axis_label("phase [deg]")
        // The resonance is on the right, the low-frequency plateau high: the bottom
        // left is free for the legend.
        .legend(Legend::default().position(egui_plot::Corner::LeftBottom))
        .show(ui, |p| {
            p.line(Line::new(
                "plant model",
                PlotPoints::new(model_phase.clone()),
            ));
            p.line(Line::new(
                "loop phase (model)",
                PlotPoints::new(
                    log_f
                        .iter()
                        .zip(&a.phase_deg)
                        .map(|(x, y)| [*x, *y])
                        .collect(),
                ),
            ));
            p.points(egui_plot::Points::new("plant measured", meas_phase.clone()).radius(2.0));
        });
    // Live plots.
    let k = if axis == Axis::X { 0 } else { 1 };
    let live = &app.tuning.live;
    let t: Vec<f64> = live.iter().map(|s| s.t_s).collect();
    let col = |f: &dyn Fn(&Sample) -> f64| live.iter().map(f).collect::<Vec<f64>>();
    let buckets = 800;
    let reference = min_max_decimate(&t, &col(&|s| s.reference_um[k]), buckets);
    let position = min_max_decimate(&t, &col(&|s| s.measured_um[k]), buckets);
    let error = min_max_decimate(&t, &col(&|s| s.error_um[k]), buckets);
    let voltage = min_max_decimate(&t, &col(&|s| s.voltage_v[k]), buckets);
    Plot::new("tuning_live_position")
        .height(height)
        .legend(Legend::default())
        .y_axis_label("µm")
        .show(ui, |p| {
            p.line(Line::new("reference", PlotPoints::new(reference)));
            p.line(Line::new("position", PlotPoints::new(position)));
        });
    Plot::new("tuning_live_error")
        .height(height)
        .legend(Legend::default())
        .y_axis_label("µm / V")
        .x_axis_label("t [s]")
        .show(ui, |p| {
            p.line(Line::new("error [µm]", PlotPoints::new(error)));
            p.line(Line::new(
                "voltage / 10 [V]",
                PlotPoints::new(
                    voltage
                        .iter()
                        .map(|v| [v[0], v[1] / 10.0])
                        .collect::<Vec<_>>(),
                ),
            ));
        });
}
