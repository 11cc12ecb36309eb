//! The report's closed-loop part: the session's loop measured on the stage (T and S,
//! the loop at the plant input by injection) beside its prediction on the measured
//! plant, and the tuner's shaped step measured beside its prediction.

use serde_json::json;

use super::loop_parts::plant_of;
use super::{Figure, Panel, Section, Series, Table, num};
use crate::control::Sample;
use crate::control::tuning::LoopAnalysis;
use crate::jobs::JobError;
use crate::jobs::closed_loop::{ClosedLoopOutput, ClosedLoopSpec, LoopController};
use crate::jobs::step::{PredictedStep, ShapedStep};
use crate::session::Session;
use crate::stage::{Axis, Stage};

const AXES: [Axis; 2] = [Axis::X, Axis::Y];

/// A measured shaped step: (t, position) of `axis` from the kept ticks, in the path's
/// time (the ramp-in from rest, `ramp_in_s`, left out), as the prediction is.
fn step_trace(samples: &[Sample], axis: Axis, ramp_in_s: f64) -> Vec<(f64, f64)> {
    let i = axis.index();
    samples
        .iter()
        .filter(|s| s.t_s >= ramp_in_s)
        .map(|s| (s.t_s - ramp_in_s, s.measured_um[i]))
        .collect()
}

/// "measured / predicted", each to `digits` decimals.
fn pair(measured: f64, predicted: f64, digits: usize) -> String {
    format!("{} / {}", num(measured, digits), num(predicted, digits))
}

/// The window a step plot shows: 5 ms before the rise to 30 ms after (the rise is 2 ms;
/// the hold that follows is flat).
fn step_window(trace: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let at = ShapedStep::default().at_s;
    trace
        .iter()
        .copied()
        .filter(|p| p.0 >= at - 0.005 && p.0 <= at + 0.03)
        .collect()
}

/// The part of a predicted curve a plot of measured points shows: from half the lowest
/// measured frequency up.
fn from_hz(freq_hz: &[f64], v: &[f64], lo_hz: f64) -> Vec<(f64, f64)> {
    freq_hz
        .iter()
        .copied()
        .zip(v.iter().copied())
        .filter(|p| p.0 >= lo_hz)
        .collect()
}

/// |T| and |S| measured (points) over predicted (lines) for each axis measured, and the
/// shaped step measured beside the prediction.
pub fn closed_loop_figures(
    axes: &[(Axis, &ClosedLoopOutput, &LoopAnalysis)],
    step: Option<(&[Sample], f64, &[PredictedStep; 2])>,
) -> Vec<Figure> {
    let mut t_panels = Vec::new();
    let mut s_panels = Vec::new();
    for (a, measured, p) in axes {
        let m = &measured.measured.points;
        let lo = 0.5 * m.first().map_or(0.0, |q| q.freq_hz);
        let name = a.name().to_uppercase();
        t_panels.push(
            Panel::frequency(format!("{name}: |T| = |y/r|"), "|T|, dB").with(vec![
                Series::points("measured", m.iter().map(|q| (q.freq_hz, q.t_db)).collect()),
                Series::line("predicted", from_hz(&p.freq_hz, &p.t_db, lo)),
            ]),
        );
        s_panels.push(
            Panel::frequency(format!("{name}: |S| = |e/r|"), "|S|, dB").with(vec![
                Series::points("measured", m.iter().map(|q| (q.freq_hz, q.s_db)).collect()),
                Series::line("predicted", from_hz(&p.freq_hz, &p.s_db, lo)),
            ]),
        );
    }
    let mut figures = vec![Figure {
        name: "closed_loop".into(),
        title: "The closed loop measured on the stage over its prediction on the measured plant"
            .into(),
        columns: axes.len().max(1),
        panels: t_panels.into_iter().chain(s_panels).collect(),
    }];
    if let Some((samples, ramp_in_s, pred)) = step {
        figures.push(Figure {
            name: "step".into(),
            title: "The shaped step under the feedback alone, measured beside the prediction"
                .into(),
            columns: 2,
            panels: AXES
                .iter()
                .enumerate()
                .map(|(k, &a)| Panel {
                    title: format!("{}: shaped step", a.name().to_uppercase()),
                    x_label: "time from the path's start, s".into(),
                    y_label: "position, µm".into(),
                    series: vec![
                        Series::line("measured", step_window(&step_trace(samples, a, ramp_in_s))),
                        Series::dashed(
                            "predicted",
                            step_window(
                                &pred[k]
                                    .trace
                                    .iter()
                                    .map(|p| (p[0], p[1]))
                                    .collect::<Vec<_>>(),
                            ),
                        ),
                    ],
                    ..Panel::default()
                })
                .collect(),
        });
    }
    figures
}

pub(super) fn closed_loop(session: &Session, stage: &mut dyn Stage) -> Result<Section, JobError> {
    let plant = plant_of(session, "the report's closed-loop part")?;
    let mut outputs = Vec::new();
    for a in AXES {
        let spec = ClosedLoopSpec::new(session, LoopController::Feedback, a)?;
        outputs.push(crate::jobs::closed_loop::run(&spec, stage)?);
    }
    let measured: [ClosedLoopOutput; 2] = [outputs[0].clone(), outputs[1].clone()];
    let mut control = session.control.clone();
    control.control_rate_hz = measured[0].control_rate_hz;
    let predicted = AXES.map(|a| {
        crate::control::tuning::analyse(
            plant.axis(a),
            &control.design(a),
            control.control_rate_hz,
            400,
        )
    });
    let step = ShapedStep::default();
    let run = crate::jobs::track::run(
        &step.spec(session)?,
        &mut &mut *stage,
        &mut crate::jobs::unobserved,
    )?;
    let samples = run.record.samples;
    let ramp_in_s = step.trajectory().ramp_in_s;
    let predicted_step = step.predicted(&plant, &control);
    let mut rows = Vec::new();
    let mut axes_json = serde_json::Map::new();
    for (k, a) in AXES.iter().enumerate() {
        let m = &measured[k].measured;
        let p = &predicted[k].figures;
        let input = m.input_loop;
        let trace = step_trace(&samples, *a, ramp_in_s);
        let (t, y): (Vec<f64>, Vec<f64>) = trace.iter().copied().unzip();
        let step_m =
            crate::control::metrics::step(&t, &y, step.from_um, step.to_um, step.at_s, 2.0);
        let step_p = predicted_step.as_ref().map(|s| s[k].figures);
        rows.push(vec![
            a.name().to_uppercase(),
            pair(m.bandwidth_hz, p.bandwidth_hz, 1),
            pair(
                input.map_or(f64::NAN, |i| i.gain_margin_db),
                p.plant_input.gain_margin_db,
                2,
            ),
            pair(
                input.map_or(f64::NAN, |i| i.phase_margin_deg),
                p.plant_input.phase_margin_deg,
                1,
            ),
            pair(input.map_or(f64::NAN, |i| i.ms_db), p.plant_input.ms_db, 2),
            pair(
                step_m.as_ref().map_or(f64::NAN, |s| s.overshoot_pct),
                step_p.as_ref().map_or(f64::NAN, |s| s.overshoot_pct),
                2,
            ),
            format!(
                "{} / {}",
                num(
                    step_m
                        .as_ref()
                        .map_or(f64::NAN, |s| s.settling_time_s * 1e3),
                    2
                ),
                num(step_p.as_ref().map_or(f64::NAN, |s| s.settling_s * 1e3), 2)
            ),
        ]);
        axes_json.insert(
            a.name().to_uppercase(),
            json!({
                "measured": m,
                "predicted": {
                    "bandwidth_hz": p.bandwidth_hz,
                    "plant_input": p.plant_input,
                    "freq_hz": predicted[k].freq_hz,
                    "t_db": predicted[k].t_db,
                    "s_db": predicted[k].s_db,
                    "plotted_from_hz": 0.5 * m.points.first().map_or(0.0, |q| q.freq_hz),
                },
                "step_measured": step_m,
                "step_predicted": step_p.map(|s| json!({"overshoot_pct": s.overshoot_pct, "settling_s": s.settling_s})),
            }),
        );
    }
    let step_figs = predicted_step
        .as_ref()
        .map(|p| (samples.as_slice(), ramp_in_s, p));
    Ok(Section {
        part: super::Part::ClosedLoop,
        title: "Closed loop".into(),
        tables: vec![Table {
            caption: "Measured / predicted: the loop at the plant input by injection, T and S by a stepped sine on the reference, and the tuner's shaped 5 µm step (2 % band)".into(),
            header: [
                "axis",
                "bandwidth, Hz",
                "GM, dB",
                "PM, °",
                "Ms, dB",
                "step overshoot, %",
                "step settling, ms",
            ]
            .map(String::from)
            .to_vec(),
            rows,
        }],
        // The gate's note is the same for both axes' runs: once.
        notes: {
            let mut notes: Vec<String> = measured.iter().flat_map(|m| m.notes.clone()).collect();
            notes.dedup();
            notes
        },
        figures: closed_loop_figures(
            &[
                (Axis::X, &measured[0], &predicted[0]),
                (Axis::Y, &measured[1], &predicted[1]),
            ],
            step_figs,
        ),
        json: json!({ "axes": axes_json, "control_rate_hz": control.control_rate_hz }),
    })
}
