//! The report's plant and tune parts: the measured plant over its model, and the
//! feedback design's loop at the plant input on that plant.

use serde_json::json;

use super::{Figure, Mark, Panel, Section, Series, Table, num};
use crate::control::ControlConfig;
use crate::control::tuning::{LoopAnalysis, MODE_GRID_POINTS, PlantGrid};
use crate::jobs::{JobError, SetupError};
use crate::plant::{AxisPlant, FrequencyPoints, PlantModel};
use crate::session::Session;
use crate::stage::Axis;

const AXES: [Axis; 2] = [Axis::X, Axis::Y];

/// Phases unwrapped along the list (no jump over 180°), degrees.
fn unwrap_deg(phases: impl IntoIterator<Item = f64>) -> Vec<f64> {
    let mut out: Vec<f64> = Vec::new();
    for p in phases {
        let mut q = p;
        if let Some(&prev) = out.last() {
            while q - prev > 180.0 {
                q -= 360.0;
            }
            while q - prev < -180.0 {
                q += 360.0;
            }
        }
        out.push(q);
    }
    out
}

fn db(m: f64) -> f64 {
    20.0 * m.log10()
}

/// Measured points as (f, |G| dB).
fn magnitude_db(m: &FrequencyPoints) -> Vec<(f64, f64)> {
    m.freq_hz
        .iter()
        .zip(&m.magnitude_um_per_v)
        .map(|(&f, &g)| (f, db(g)))
        .collect()
}

pub(super) fn plant_of(session: &Session, what: &str) -> Result<PlantModel, SetupError> {
    session.plant.clone().ok_or_else(|| {
        SetupError::Unsupported(format!(
            "{what} draws the session's measured plant, and the session has none: measure it with `piezo-workbench experiment sweep --save-session FILE`"
        ))
    })
}

/// The model's (f, |G| dB, ∠G degrees unwrapped) at 300 log-spaced points over `lo..hi`.
fn model_curve(axis: &AxisPlant, lo_hz: f64, hi_hz: f64) -> Vec<(f64, f64, f64)> {
    let n = 300;
    let f: Vec<f64> = (0..n)
        .map(|i| lo_hz * (hi_hz / lo_hz).powf(i as f64 / (n - 1) as f64))
        .collect();
    let g: Vec<(f64, f64)> = f.iter().map(|&f| axis.response(f)).collect();
    let ph = unwrap_deg(g.iter().map(|g| g.1.atan2(g.0).to_degrees()));
    f.iter()
        .zip(&g)
        .zip(ph)
        .map(|((&f, g), p)| (f, db(g.0.hypot(g.1)), p))
        .collect()
}

/// The measured plant over its fitted model: magnitude and phase, X and Y side by side.
/// The measured points are the session's `plant.{x,y}.measured` (their phase unwrapped
/// from the first point), the model is the fitted modal model with its delay.
pub fn plant_figure(plant: &PlantModel) -> Figure {
    plant_figure_with(plant, None)
}

/// The measured plant of a sweep: [`plant_figure`] with the cross paths (X drive to Y
/// sensor, Y drive to X sensor) as a third row, measured points only (the model's
/// coupling is static).
pub fn sweep_figure(result: &crate::experiments::sweep::SweepResult) -> Figure {
    let cross = |r: &crate::experiments::sweep::FrequencyResponse| FrequencyPoints {
        freq_hz: r.freq_hz.clone(),
        magnitude_um_per_v: r.cross_magnitude_um_per_v.clone(),
        phase_deg: r.cross_phase_deg.clone(),
    };
    plant_figure_with(&result.plant, Some([cross(&result.x), cross(&result.y)]))
}

fn plant_figure_with(plant: &PlantModel, cross: Option<[FrequencyPoints; 2]>) -> Figure {
    let mut mags = Vec::new();
    let mut phases = Vec::new();
    for a in AXES {
        let axis = plant.axis(a);
        let m = &axis.measured;
        let (lo, hi) = match (m.freq_hz.first(), m.freq_hz.last()) {
            (Some(&lo), Some(&hi)) if hi > lo => (lo, hi),
            _ => (1.0, 1000.0),
        };
        let model = model_curve(axis, lo, hi);
        let measured_ph = unwrap_deg(m.phase_deg.iter().copied());
        // The model's phase taken to the measured points' branch at the first point.
        let shift = match (measured_ph.first(), model.first()) {
            (Some(p), Some(q)) => 360.0 * ((p - q.2) / 360.0).round(),
            _ => 0.0,
        };
        let name = a.name().to_uppercase();
        mags.push(
            Panel::frequency(
                format!("{name} drive to {name} sensor: magnitude"),
                "|G|, dB re 1 µm/V",
            )
            .with(vec![
                Series::points("measured", magnitude_db(m)),
                Series::line("model", model.iter().map(|p| (p.0, p.1)).collect()),
            ])
            .marked(
                axis.modes
                    .iter()
                    .map(|md| Mark {
                        x: md.freq_hz,
                        note: format!("{:.0} Hz", md.freq_hz),
                    })
                    .collect(),
            ),
        );
        phases.push(
            Panel::frequency(
                format!("{name} drive to {name} sensor: phase"),
                "phase of G, degrees",
            )
            .with(vec![
                Series::points(
                    "measured",
                    m.freq_hz.iter().copied().zip(measured_ph).collect(),
                ),
                Series::line("model", model.iter().map(|p| (p.0, p.2 + shift)).collect()),
            ]),
        );
    }
    let cross_panels = cross.into_iter().flat_map(|paths| {
        let names = [("X", "Y"), ("Y", "X")];
        paths.into_iter().zip(names).map(|(m, (from, to))| {
            Panel::frequency(
                format!("{from} drive to {to} sensor: magnitude"),
                "|G|, dB re 1 µm/V",
            )
            .with(vec![Series::points("measured", magnitude_db(&m))])
        })
    });
    Figure {
        name: "plant".into(),
        title: "The measured plant over the fitted modal model".into(),
        columns: 2,
        panels: mags.into_iter().chain(phases).chain(cross_panels).collect(),
    }
}

pub(super) fn plant(session: &Session) -> Result<Section, JobError> {
    let plant = plant_of(session, "the report's plant part")?;
    let mut rows = Vec::new();
    for a in AXES {
        let axis = plant.axis(a);
        let modes: Vec<String> = axis
            .modes
            .iter()
            .map(|m| format!("{:.1} Hz, ζ {:.4}", m.freq_hz, m.damping_ratio))
            .collect();
        rows.push(vec![
            a.name().to_uppercase(),
            num(axis.dc_gain_um_per_v, 4),
            modes.join("; "),
            num(axis.delay_s * 1e6, 1),
            num(axis.fit_rms_db, 2),
            axis.measured.len().to_string(),
        ]);
    }
    let p = &plant.provenance;
    Ok(Section {
        part: super::Part::Plant,
        title: "Plant".into(),
        tables: vec![Table {
            caption: format!(
                "The fitted modal model per path; coupling X→Y {:.2} %, Y→X {:.2} %",
                plant.coupling_x_to_y_pct, plant.coupling_y_to_x_pct
            ),
            header: [
                "path",
                "DC gain, µm/V",
                "modes",
                "delay, µs",
                "fit rms, dB",
                "points",
            ]
            .map(String::from)
            .to_vec(),
            rows,
        }],
        notes: vec![format!(
            "Measured {} on {} ({}).",
            p.measured_at_utc, p.stage, p.method
        )],
        figures: vec![plant_figure(&plant)],
        json: json!({ "plant": plant }),
    })
}

/// Where the loop's Bode plot starts, Hz.
const SHOWN_FROM_HZ: f64 = 0.1;

/// One axis's loop at the plant input on the measured plant, and its full analysis.
struct AxisLoop {
    freq_hz: Vec<f64>,
    l_db: Vec<f64>,
    l_deg: Vec<f64>,
    analysis: LoopAnalysis,
}

fn axis_loop(plant: &AxisPlant, control: &ControlConfig, axis: Axis) -> AxisLoop {
    let grid = PlantGrid::new(plant, control.control_rate_hz, 400, MODE_GRID_POINTS);
    let design = control.design(axis);
    let l = grid.input_loop(&design);
    AxisLoop {
        freq_hz: l.iter().map(|p| p.0).collect(),
        l_db: l.iter().map(|p| db(p.1.norm())).collect(),
        l_deg: unwrap_deg(l.iter().map(|p| p.1.arg().to_degrees())),
        analysis: grid.analyse(&design),
    }
}

/// Where the margins sit on the curve: the first gain crossover (PM) and the phase
/// crossover nearest to 0 dB (GM).
fn margin_marks(lp: &AxisLoop) -> (Option<f64>, Option<f64>) {
    let mut gain_x = None;
    let mut phase_x: Option<(f64, f64)> = None;
    for i in 1..lp.freq_hz.len() {
        let (a, b) = (lp.l_db[i - 1], lp.l_db[i]);
        if gain_x.is_none() && a >= 0.0 && b < 0.0 {
            gain_x = Some(lp.freq_hz[i]);
        }
        let (p, q) = (lp.l_deg[i - 1], lp.l_deg[i]);
        // A crossing of any odd multiple of 180°.
        if ((p - 180.0) / 360.0).floor() != ((q - 180.0) / 360.0).floor() {
            let gm = -lp.l_db[i];
            if phase_x.is_none_or(|(_, best)| gm.abs() < best.abs()) {
                phase_x = Some((lp.freq_hz[i], gm));
            }
        }
    }
    (gain_x, phase_x.map(|p| p.0))
}

/// The feedback design's loop `L = K_y·G` at the plant input on the measured plant:
/// magnitude and phase per axis, with the gain crossover (PM) and the phase crossover
/// (GM) marked, and the margins' table.
pub fn tune_figure(
    plant: &PlantModel,
    control: &ControlConfig,
) -> (Figure, Table, serde_json::Value) {
    let mut mags = Vec::new();
    let mut phases = Vec::new();
    let mut rows = Vec::new();
    let mut axes_json = serde_json::Map::new();
    for a in AXES {
        let lp = axis_loop(plant.axis(a), control, a);
        let m = lp.analysis.figures.plant_input;
        let (pm_at, gm_at) = margin_marks(&lp);
        let name = a.name().to_uppercase();
        let mut marks = Vec::new();
        if let Some(x) = pm_at {
            marks.push(Mark {
                x,
                note: format!("PM {}°", num(m.phase_margin_deg, 1)),
            });
        }
        if let Some(x) = gm_at {
            marks.push(Mark {
                x,
                note: format!("GM {} dB", num(m.gain_margin_db, 1)),
            });
        }
        // The grid starts at 1 mHz for the Nyquist count; the plot from 0.1 Hz.
        let shown: Vec<usize> = (0..lp.freq_hz.len())
            .filter(|&i| lp.freq_hz[i] >= SHOWN_FROM_HZ)
            .collect();
        let pts = |v: &[f64]| shown.iter().map(|&i| (lp.freq_hz[i], v[i])).collect();
        let pick = |v: &[f64]| shown.iter().map(|&i| v[i]).collect::<Vec<f64>>();
        mags.push(
            Panel::frequency(format!("{name}: |L| at the plant input"), "|K_y·G|, dB")
                .with(vec![Series::line("L = K_y·G", pts(&lp.l_db))])
                .marked(marks.clone()),
        );
        phases.push(
            Panel::frequency(
                format!("{name}: phase of L at the plant input"),
                "phase of K_y·G, degrees",
            )
            .with(vec![Series::line("L = K_y·G", pts(&lp.l_deg))])
            .marked(marks),
        );
        let f = &lp.analysis.figures;
        rows.push(vec![
            name.clone(),
            control.design(a).structure.name().to_string(),
            num(m.gain_margin_db, 2),
            num(m.phase_margin_deg, 1),
            num(m.ms_db, 2),
            num(m.disk_margin, 3),
            num(f.bandwidth_hz, 1),
            if f.stable { "yes" } else { "no" }.into(),
        ]);
        axes_json.insert(
            name,
            json!({
                "plant_input": m,
                "bandwidth_hz": f.bandwidth_hz,
                "stable": f.stable,
                "freq_hz": pick(&lp.freq_hz),
                "l_db": pick(&lp.l_db),
                "l_deg": pick(&lp.l_deg),
            }),
        );
    }
    let figure = Figure {
        name: "tune_loop".into(),
        title: "The loop the amplifier closes, broken at the plant input, on the measured plant"
            .into(),
        columns: 2,
        panels: mags.into_iter().chain(phases).collect(),
    };
    let table = Table {
        caption: format!(
            "Predicted margins at the plant input (Skogestad & Postlethwaite §2.4), at {:.0} Hz",
            control.control_rate_hz
        ),
        header: [
            "axis",
            "structure",
            "GM, dB",
            "PM, °",
            "Ms, dB",
            "disk margin",
            "bandwidth, Hz",
            "stable",
        ]
        .map(String::from)
        .to_vec(),
        rows,
    };
    (figure, table, serde_json::Value::Object(axes_json))
}

pub(super) fn tune(session: &Session) -> Result<Section, JobError> {
    let plant = plant_of(session, "the report's tune part")?;
    let (figure, table, axes) = tune_figure(&plant, &session.control);
    Ok(Section {
        part: super::Part::Tune,
        title: "Tune".into(),
        tables: vec![table],
        notes: vec![
            "The session's feedback design, analysed on the session's measured plant (the loop's zero-order hold and the plant's delay included)."
                .into(),
        ],
        figures: vec![figure],
        json: json!({ "axes": axes, "control_rate_hz": session.control.control_rate_hz }),
    })
}
