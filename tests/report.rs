//! The report (issue 33), made once on the shipped session and the simulated stage: the
//! page parses, every SVG is well-formed XML, every PNG is a PNG, and every plot's CSV is
//! the data of the job it came from, as `report.json` carries it.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::Path;

use piezo_workbench::control::airborne::AirborneConfig;
use piezo_workbench::report::{ReportSpec, run, write};
use piezo_workbench::session::Session;
use piezo_workbench::stage::{Axis, SimStage};
use serde_json::Value;

/// A plot's CSV as (panel, series) → points.
fn plot_csv(dir: &Path, name: &str) -> BTreeMap<(String, String), Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(dir.join(format!("{name}.csv"))).unwrap();
    let mut reader = csv::ReaderBuilder::new()
        .comment(Some(b'#'))
        .from_reader(text.as_bytes());
    assert_eq!(
        reader.headers().unwrap().iter().collect::<Vec<_>>(),
        ["panel", "series", "x_quantity", "x", "y_quantity", "y"]
    );
    let mut out: BTreeMap<(String, String), Vec<(f64, f64)>> = BTreeMap::new();
    for r in reader.records() {
        let r = r.unwrap();
        out.entry((r[0].to_string(), r[1].to_string()))
            .or_default()
            .push((r[3].parse().unwrap(), r[5].parse().unwrap()));
    }
    out
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("not an array: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// `series` equals the points `expected`, to the last digit the CSV carries.
fn same(series: &[(f64, f64)], expected: &[(f64, f64)], what: &str) {
    assert_eq!(series.len(), expected.len(), "{what}: point count");
    assert!(!series.is_empty(), "{what}: no points");
    for (i, (a, b)) in series.iter().zip(expected).enumerate() {
        let close = |p: f64, q: f64| (p - q).abs() <= 1e-12 * (1.0 + q.abs());
        assert!(
            close(a.0, b.0) && close(a.1, b.1),
            "{what}, point {i}: the CSV has {a:?}, the job {b:?}"
        );
    }
}

#[test]
fn the_report_parses_and_every_plot_is_the_data_of_its_job() {
    let session = Session::paper_platform().unwrap();
    let mut spec = ReportSpec::all(session.clone(), None);
    // A 2 s airborne run keeps the suite quick; the page is the same otherwise.
    spec.airborne = AirborneConfig {
        duration_s: 2.0,
        ..AirborneConfig::default()
    };
    let mut stage = SimStage::new(session.stage.clone()).unwrap();
    let report = run(&spec, &mut stage, &mut piezo_workbench::jobs::unobserved).unwrap();
    assert!(report.skipped.is_empty(), "{:?}", report.skipped);
    let dir = tempfile::tempdir().unwrap();
    let written = write(&report, dir.path()).unwrap();
    let dir = dir.path();

    // The page: well-formed, one section per part, one inline SVG per plot.
    let page = std::fs::read_to_string(&written.index).unwrap();
    assert_eq!(page.len(), written.index_bytes);
    // `<!DOCTYPE html>` is the page's only declaration.
    let options = roxmltree::ParsingOptions {
        allow_dtd: true,
        ..roxmltree::ParsingOptions::default()
    };
    let doc = roxmltree::Document::parse_with_options(&page, options).unwrap();
    let sections: Vec<_> = doc
        .descendants()
        .filter(|n| n.has_tag_name("section"))
        .collect();
    let ids: Vec<&str> = sections.iter().filter_map(|s| s.attribute("id")).collect();
    assert_eq!(
        ids,
        [
            "plant",
            "fit",
            "tune",
            "closed-loop",
            "tracking",
            "airborne"
        ]
    );
    let inline = doc.descendants().filter(|n| n.has_tag_name("svg")).count();
    assert_eq!(inline, written.plots.len());
    assert!(page.contains("<td>session SHA-256</td>"));
    assert!(!page.contains("<script"), "the page needs no scripts");

    // Every plot: a well-formed SVG, a PNG, and a CSV.
    assert_eq!(written.plots.len(), 10, "{:?}", written.plots);
    for name in &written.plots {
        let svg = std::fs::read_to_string(dir.join(format!("{name}.svg"))).unwrap();
        let doc = roxmltree::Document::parse(&svg).unwrap_or_else(|e| panic!("{name}.svg: {e}"));
        assert!(doc.root_element().has_tag_name("svg"), "{name}.svg");
        let png = std::fs::read(dir.join(format!("{name}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name}.png");
        assert!(!plot_csv(dir, name).is_empty(), "{name}.csv");
    }

    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    let parts = &json["parts"];

    // The plant: the measured points are the session's, in dB.
    let plant = plot_csv(dir, "plant");
    let m = &parts["plant"]["plant"]["x"]["measured"];
    let f = floats(&m["freq_hz"]);
    let g = floats(&m["magnitude_um_per_v"]);
    let expected: Vec<(f64, f64)> = f
        .iter()
        .zip(&g)
        .map(|(&f, &g)| (f, 20.0 * g.log10()))
        .collect();
    same(
        &plant[&("X drive to X sensor: magnitude".into(), "measured".into())],
        &expected,
        "plant X magnitude",
    );
    let stored = session.plant.as_ref().unwrap();
    assert_eq!(f, stored.x.measured.freq_hz, "the session's own points");

    // The tune: the loop at the plant input, and its margins those the gate predicts.
    let tune = plot_csv(dir, "tune_loop");
    let ax = &parts["tune"]["axes"]["Y"];
    let expected: Vec<(f64, f64)> = floats(&ax["freq_hz"])
        .into_iter()
        .zip(floats(&ax["l_db"]))
        .collect();
    same(
        &tune[&("Y: |L| at the plant input".into(), "L = K_y·G".into())],
        &expected,
        "tune Y |L|",
    );
    let gate = piezo_workbench::control::tuning::analyse(
        &stored.y,
        &session.control.design(Axis::Y),
        session.control.control_rate_hz,
        400,
    );
    let gm = ax["plant_input"]["gain_margin_db"].as_f64().unwrap();
    assert_eq!(gm, gate.figures.plant_input.gain_margin_db);
    assert!(
        gm > 3.0 && gm < 30.0,
        "the shipped PID's plant-input GM: {gm} dB"
    );

    // The closed loop: measured |T| points, and the predicted curve from where it is drawn.
    let cl = plot_csv(dir, "closed_loop");
    let ax = &parts["closed-loop"]["axes"]["X"];
    let points = ax["measured"]["points"].as_array().unwrap();
    let expected: Vec<(f64, f64)> = points
        .iter()
        .map(|p| (p["freq_hz"].as_f64().unwrap(), p["t_db"].as_f64().unwrap()))
        .collect();
    same(
        &cl[&("X: |T| = |y/r|".into(), "measured".into())],
        &expected,
        "closed loop X |T| measured",
    );
    let from = ax["predicted"]["plotted_from_hz"].as_f64().unwrap();
    let expected: Vec<(f64, f64)> = floats(&ax["predicted"]["freq_hz"])
        .into_iter()
        .zip(floats(&ax["predicted"]["s_db"]))
        .filter(|p| p.0 >= from)
        .collect();
    same(
        &cl[&("X: |S| = |e/r|".into(), "predicted".into())],
        &expected,
        "closed loop X |S| predicted",
    );
    let bw = ax["measured"]["bandwidth_hz"].as_f64().unwrap();
    let bw_pred = ax["predicted"]["bandwidth_hz"].as_f64().unwrap();
    assert!(
        (bw / bw_pred - 1.0).abs() < 0.1,
        "measured {bw} Hz against predicted {bw_pred} Hz"
    );

    // The tracking: each controller's path is the run's reference and position.
    let path = plot_csv(dir, "tracking_path");
    let mut rms = Vec::new();
    for run in parts["tracking"]["runs"].as_array().unwrap() {
        let c = run["controller"].as_str().unwrap();
        let pairs = |key: &str| -> Vec<(f64, f64)> {
            run[key]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| (p[0].as_f64().unwrap(), p[1].as_f64().unwrap()))
                .collect()
        };
        same(
            &path[&(format!("{c}: path"), "desired".into())],
            &pairs("reference_um"),
            &format!("{c} desired"),
        );
        same(
            &path[&(format!("{c}: path"), "actual".into())],
            &pairs("measured_um"),
            &format!("{c} actual"),
        );
        rms.push(run["metrics"]["rms_err_x_um"].as_f64().unwrap());
    }
    // On the shipped PID, feedback alone lags the circle; the feedforwards follow it.
    assert_eq!(rms.len(), 3, "feedback, composite and dynamic");
    assert!(
        rms[0] > 0.5 && rms[0] < 5.0,
        "feedback's rms error {} µm",
        rms[0]
    );
    assert!(rms[1] < 0.5 * rms[0] && rms[2] < 0.5 * rms[0], "{rms:?}");

    // The airborne part: the residual's trace and the spectra.
    let air = plot_csv(dir, "airborne_residual");
    let trace = parts["airborne"]["trace"].as_array().unwrap();
    let expected: Vec<(f64, f64)> = trace
        .iter()
        .map(|r| (r[0].as_f64().unwrap(), r[1].as_f64().unwrap()))
        .collect();
    same(
        &air[&("residual on X".into(), "stage".into())],
        &expected,
        "airborne residual",
    );
    let spectra = plot_csv(dir, "airborne_spectra");
    let bands = parts["airborne"]["spectrum"].as_array().unwrap();
    let expected: Vec<(f64, f64)> = bands
        .iter()
        .map(|b| {
            (
                b["freq_hz"].as_f64().unwrap(),
                b["bound_um"].as_f64().unwrap(),
            )
        })
        .collect();
    same(
        &spectra[&("rms per band".into(), "bound".into())],
        &expected,
        "airborne bound spectrum",
    );

    // The fit: the record's loop and the model's.
    let fit = plot_csv(dir, "fit_loop");
    let p = &parts["fit"];
    let v = floats(&p["voltage_v"]);
    let model: Vec<(f64, f64)> = v.iter().copied().zip(floats(&p["model_um"])).collect();
    same(
        &fit[&("displacement against drive".into(), "model".into())],
        &model,
        "fit model",
    );
    let rmse = p["rmse_um"].as_f64().unwrap();
    assert!(rmse > 0.0 && rmse < 1.0, "fit rms {rmse} µm");
}

#[test]
fn a_part_the_session_cannot_make_is_skipped_unless_named() {
    let mut session = Session::paper_platform().unwrap();
    session.plant = None;
    let mut stage = SimStage::new(session.stage.clone()).unwrap();
    let mut spec = ReportSpec::all(session.clone(), None);
    spec.parts = vec![piezo_workbench::report::Part::Tune];
    let report = run(&spec, &mut stage, &mut piezo_workbench::jobs::unobserved).unwrap();
    assert!(report.sections.is_empty());
    assert_eq!(report.skipped.len(), 1);
    assert!(
        report.skipped[0].1.contains("measured plant"),
        "{}",
        report.skipped[0].1
    );
    spec.strict = true;
    let e = run(&spec, &mut stage, &mut piezo_workbench::jobs::unobserved).unwrap_err();
    assert!(e.to_string().contains("plant"), "{e}");
}
