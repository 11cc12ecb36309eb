//! The report's run parts: a hysteresis record fitted, a circle under each controller,
//! and the airborne preset.

use serde_json::json;

use super::{Figure, Panel, Section, Series, Table, num, thin, thin_indices};
use crate::choice::Choice;
use crate::control::airborne::{
    AirborneConfig, AirborneRecorder, AirborneReport, AirborneTick, RAMP_IN_S,
};
use crate::control::trajectory::{Axes, Kind};
use crate::control::{Mode, Sample};
use crate::experiments::record::RecordSettings;
use crate::identify::FitSettings;
use crate::identify::classes::{ClassFit, HysteresisClass};
use crate::jobs::fit::FitSpec;
use crate::jobs::record::RecordSpec;
use crate::jobs::{JobError, SetupError, TrackRequest, TrackSpec};
use crate::session::Session;
use crate::stage::Stage;

/// Points a time trace keeps on a plot and in the JSON behind it.
const TRACE_POINTS: usize = 3000;

/// The record against the fitted model (displacement against voltage) and the residual
/// against time (or sample, without times).
pub fn fit_figures(
    voltage_v: &[f64],
    measured_um: &[f64],
    model_um: &[f64],
    t_s: Option<&[f64]>,
) -> Vec<Figure> {
    let n = voltage_v.len().min(measured_um.len()).min(model_um.len());
    let idx: Vec<usize> = thin_indices(n, TRACE_POINTS).collect();
    let time = |i: usize| t_s.and_then(|t| t.get(i).copied()).unwrap_or(i as f64);
    vec![
        Figure {
            name: "fit_loop".into(),
            title: "The record's loop against the fitted model".into(),
            columns: 1,
            panels: vec![Panel {
                title: "displacement against drive".into(),
                x_label: "drive, V".into(),
                y_label: "displacement, µm".into(),
                series: vec![
                    Series::points(
                        "measured",
                        idx.iter()
                            .map(|&i| (voltage_v[i], measured_um[i]))
                            .collect(),
                    ),
                    Series::line(
                        "model",
                        idx.iter().map(|&i| (voltage_v[i], model_um[i])).collect(),
                    ),
                ],
                ..Panel::default()
            }],
        },
        Figure {
            name: "fit_residual".into(),
            title: "Measured minus model".into(),
            columns: 1,
            panels: vec![Panel {
                title: "residual".into(),
                x_label: if t_s.is_some() { "time, s" } else { "sample" }.into(),
                y_label: "residual, µm".into(),
                series: vec![Series::line(
                    "measured − model",
                    idx.iter()
                        .map(|&i| (time(i), measured_um[i] - model_um[i]))
                        .collect(),
                )],
                ..Panel::default()
            }],
        },
    ]
}

pub(super) fn fit(_session: &Session, stage: &mut dyn Stage) -> Result<Section, JobError> {
    let settings = RecordSettings::default();
    let record = crate::jobs::record::run(
        &RecordSpec {
            settings: settings.clone(),
            compensate: None,
        },
        stage,
    )?;
    let axis = record.axis(settings.axis).ok_or_else(|| {
        SetupError::Unsupported("the record came back without the axis it drove".into())
    })?;
    let class = HysteresisClass::BoucWen;
    let spec = FitSpec::new(
        axis.voltage_v.clone(),
        axis.displacement_um.clone(),
        class,
        FitSettings::default(),
    )?;
    let fitted = crate::jobs::fit::run(&spec, &mut |_: &crate::identify::Progress<'_>| {
        std::ops::ControlFlow::Continue(())
    })?;
    let model = fitted.model_over(&axis.voltage_v);
    let figures = fit_figures(
        &axis.voltage_v,
        &axis.displacement_um,
        &model,
        record.t_s.as_deref(),
    );
    let mut rows = Vec::new();
    let mut notes = vec![format!(
        "A {:.0} V, {} Hz, {} cycle record of {} at {:.0} Hz, made on the stage now; {} fitted by the fit job's defaults (seed {}).",
        settings.amplitude_v,
        settings.freq_hz,
        settings.cycles,
        settings.axis.name().to_uppercase(),
        settings.record_rate_hz,
        class.name(),
        FitSettings::default().seed
    )];
    let mut params_json = serde_json::Map::new();
    if let ClassFit::BoucWen(r) = &fitted {
        let p = r.params;
        let values = [
            ("k", p.k_um_per_v, "µm/V"),
            ("alpha", p.alpha_um_per_v, "µm/V"),
            ("beta", p.beta_per_v, "1/V"),
            ("gamma", p.gamma_per_v, "1/V"),
            ("n", p.n, ""),
            ("x0", p.x0_um, "µm"),
        ];
        for (name, v, unit) in values {
            let se = r.uncertainty.as_ref().and_then(|u| {
                u.names
                    .iter()
                    .position(|m| *m == name)
                    .map(|i| u.std_err[i])
            });
            rows.push(vec![
                name.to_string(),
                format!("{v:.6}"),
                se.map_or_else(|| "fixed".into(), |s| format!("{s:.2e}")),
                unit.to_string(),
            ]);
            params_json.insert(name.into(), json!({"value": v, "std_err": se}));
        }
        match &r.uncertainty {
            Some(u) => {
                notes.push(if u.identifiable {
                    "Identifiable: every searched parameter is determined on its own by this record.".into()
                } else {
                    "Not identifiable on this record: see the warnings.".into()
                });
                notes.extend(u.warnings.iter().cloned());
            }
            None => notes.push("No uncertainty could be computed for this fit.".into()),
        }
    }
    let identifiable = match &fitted {
        ClassFit::BoucWen(r) => r.uncertainty.as_ref().map(|u| u.identifiable),
        ClassFit::PrandtlIshlinskii(_) => None,
    };
    let idx: Vec<usize> = thin_indices(model.len(), TRACE_POINTS).collect();
    Ok(Section {
        part: super::Part::Fit,
        title: "Fit".into(),
        tables: vec![Table {
            caption: format!(
                "{} parameters with their standard errors; rms of the residual {:.4} µm",
                class.name(),
                fitted.rmse_um()
            ),
            header: ["parameter", "value", "standard error", "unit"]
                .map(String::from)
                .to_vec(),
            rows,
        }],
        notes,
        figures,
        json: json!({
            "class": class.name(),
            "rmse_um": fitted.rmse_um(),
            "params": params_json,
            "identifiable": identifiable,
            "voltage_v": idx.iter().map(|&i| axis.voltage_v[i]).collect::<Vec<_>>(),
            "measured_um": idx.iter().map(|&i| axis.displacement_um[i]).collect::<Vec<_>>(),
            "model_um": idx.iter().map(|&i| model[i]).collect::<Vec<_>>(),
        }),
    })
}

/// Per controller run: the path (desired against actual, equal scales) and the error
/// against time, as small multiples side by side.
pub fn track_figures(runs: &[(Mode, Vec<Sample>)]) -> Vec<Figure> {
    let cols = runs.len().max(1);
    let path = runs
        .iter()
        .map(|(mode, s)| {
            let s = thin(s, TRACE_POINTS);
            Panel {
                title: format!("{}: path", mode.name()),
                x_label: "X, µm".into(),
                y_label: "Y, µm".into(),
                equal_aspect: true,
                series: vec![
                    Series::dashed(
                        "desired",
                        s.iter()
                            .map(|q| (q.reference_um[0], q.reference_um[1]))
                            .collect(),
                    ),
                    Series::line(
                        "actual",
                        s.iter()
                            .map(|q| (q.measured_um[0], q.measured_um[1]))
                            .collect(),
                    ),
                ],
                ..Panel::default()
            }
        })
        .collect();
    let error = runs
        .iter()
        .map(|(mode, s)| {
            let s = thin(s, TRACE_POINTS);
            Panel {
                title: format!("{}: error", mode.name()),
                x_label: "time, s".into(),
                y_label: "reference − measured, µm".into(),
                series: vec![
                    Series::line("X", s.iter().map(|q| (q.t_s, q.error_um[0])).collect()),
                    Series::line("Y", s.iter().map(|q| (q.t_s, q.error_um[1])).collect()),
                ],
                ..Panel::default()
            }
        })
        .collect();
    vec![
        Figure {
            name: "tracking_path".into(),
            title: "Desired against actual, per controller".into(),
            columns: cols,
            panels: path,
        },
        Figure {
            name: "tracking_error".into(),
            title: "Tracking error against time, per controller".into(),
            columns: cols,
            panels: error,
        },
    ]
}

pub(super) fn tracking(session: &Session, stage: &mut dyn Stage) -> Result<Section, JobError> {
    let mut modes = vec![Mode::Feedback, Mode::Composite];
    if session.plant.is_some() {
        modes.push(Mode::Dynamic);
    }
    let mut runs = Vec::new();
    let mut rows = Vec::new();
    let mut runs_json = Vec::new();
    let diameter_um = 20.0;
    let mut freq = f64::NAN;
    for mode in modes {
        let request = TrackRequest {
            kind: Kind::Circle,
            amplitude_um: diameter_um,
            freq_hz: None,
            cycles: None,
            mode,
            axes: Axes::Both,
            hold_s: None,
        };
        let mut spec = TrackSpec::from_request(session, &request)?;
        spec.keep_samples = true;
        freq = spec.trajectory.freq_hz().unwrap_or(f64::NAN);
        let run = crate::jobs::track::run(&spec, &mut &mut *stage, &mut crate::jobs::unobserved)?;
        // The figures are over the path: the approach from rest is left out here too.
        let ramp_in_s = spec.trajectory.ramp_in_s;
        let kept: Vec<Sample> = run
            .record
            .samples
            .iter()
            .filter(|q| q.t_s >= ramp_in_s)
            .copied()
            .collect();
        let m = &run.record.metrics;
        rows.push(vec![
            mode.name().to_string(),
            num(m.rms_err_x_um, 4),
            num(m.rms_err_y_um, 4),
            num(m.max_err_x_um, 4),
            num(m.max_err_y_um, 4),
            run.record.trips.join("; "),
        ]);
        // Thinned once: the plots draw these same samples (their own thinning then
        // keeps every one).
        let s = thin(&kept, TRACE_POINTS);
        runs_json.push(json!({
            "controller": mode.name(),
            "metrics": m,
            "trips": run.record.trips,
            "t_s": s.iter().map(|q| q.t_s).collect::<Vec<_>>(),
            "reference_um": s.iter().map(|q| q.reference_um).collect::<Vec<_>>(),
            "measured_um": s.iter().map(|q| q.measured_um).collect::<Vec<_>>(),
            "error_um": s.iter().map(|q| q.error_um).collect::<Vec<_>>(),
        }));
        runs.push((mode, s));
    }
    Ok(Section {
        part: super::Part::Tracking,
        title: "Tracking".into(),
        tables: vec![Table {
            caption: format!(
                "A {diameter_um} µm circle at {freq:.0} Hz under each controller (figures after the ramp-in)"
            ),
            header: [
                "controller",
                "rms X, µm",
                "rms Y, µm",
                "max X, µm",
                "max Y, µm",
                "trips",
            ]
            .map(String::from)
            .to_vec(),
            rows,
        }],
        notes: Vec::new(),
        figures: track_figures(&runs),
        json: json!({ "runs": runs_json }),
    })
}

/// The residual against the bound over time (X), and both spectra.
pub fn airborne_figures(report: &AirborneReport) -> Vec<Figure> {
    vec![
        Figure {
            name: "airborne_residual".into(),
            title: "The image's residual motion against the bound (X)".into(),
            columns: 1,
            panels: vec![Panel {
                title: "residual on X".into(),
                x_label: "time after the ramp-in, s".into(),
                y_label: "residual, µm".into(),
                series: vec![
                    Series::line("stage", report.trace.iter().map(|r| (r[0], r[1])).collect()),
                    Series::line("bound", report.trace.iter().map(|r| (r[0], r[3])).collect()),
                ],
                ..Panel::default()
            }],
        },
        Figure {
            name: "airborne_spectra".into(),
            title: "The residual's and the bound's spectra in log-spaced bands".into(),
            columns: 1,
            panels: vec![
                Panel::frequency("rms per band", "rms in the band, µm").with(vec![
                    Series::line(
                        "stage",
                        report
                            .spectrum
                            .iter()
                            .map(|b| (b.freq_hz, b.stage_um))
                            .collect(),
                    ),
                    Series::line(
                        "bound",
                        report
                            .spectrum
                            .iter()
                            .map(|b| (b.freq_hz, b.bound_um))
                            .collect(),
                    ),
                ]),
            ],
        },
    ]
}

pub(super) fn airborne(
    session: &Session,
    config: AirborneConfig,
    stage: &mut dyn Stage,
) -> Result<Section, JobError> {
    let spec = crate::jobs::airborne::AirborneSpec::new(session, Mode::Dynamic, config)?;
    let dt = 1.0 / spec.setup.control.control_rate_hz;
    let mut recorder = AirborneRecorder::default();
    let run = crate::jobs::airborne::run(&spec, &mut &mut *stage, &mut |t: &AirborneTick| {
        recorder.push(t, RAMP_IN_S);
        std::ops::ControlFlow::Continue(())
    })?;
    let report = recorder.report(&run, dt);
    let f = &report.figures;
    Ok(Section {
        part: super::Part::Airborne,
        title: "Airborne".into(),
        tables: vec![Table {
            caption: format!(
                "The airborne preset (seed {}, {} s, moving) under dynamic, {} predictor",
                spec.config.seed,
                spec.config.duration_s,
                f.predictor.name()
            ),
            header: ["figure", "value"].map(String::from).to_vec(),
            rows: vec![
                vec!["residual rms, µm".into(), num(f.residual_rms_um, 4)],
                vec!["residual peak, µm".into(), num(f.residual_peak_um, 4)],
                vec!["bound rms, µm".into(), num(f.bound_rms_um, 4)],
                vec![
                    "oracle predictor's rms, µm".into(),
                    num(f.oracle_rms_um.unwrap_or(f64::NAN), 4),
                ],
                vec![
                    "convergence, s".into(),
                    num(f.convergence_s.unwrap_or(f64::NAN), 2),
                ],
            ],
        }],
        notes: report.notes.clone(),
        figures: airborne_figures(&report),
        json: json!({ "figures": f, "trace": report.trace, "spectrum": report.spectrum }),
    })
}
