//! Headless UI tests of the shell and the hysteresis and identification panels, driven
//! by label through the AccessKit tree (egui_kittest); no screenshots.

#![cfg(feature = "gui")]
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::time::Duration;

use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use piezo_workbench::gui::{PanelKind, WorkbenchApp};

mod support;
use support::step_until;

fn harness() -> Harness<'static, WorkbenchApp> {
    let app = WorkbenchApp::new(eframe::egui::Context::default()).unwrap();
    Harness::builder()
        .with_size([1400.0, 900.0])
        .build_ui_state(|ui, app: &mut WorkbenchApp| app.show(ui), app)
}

fn asset(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("assets")
        .join(name)
}

/// Types the example's path and clicks "Load path", as a user would; the import runs on
/// the worker, so this steps frames until it arrives.
fn load_example(h: &mut Harness<'static, WorkbenchApp>) {
    h.state_mut().hysteresis.path_text = asset("sweep-x-nested.csv").display().to_string();
    h.step();
    h.get_by_label("Load path").click();
    assert!(
        step_until(h, Duration::from_secs(20), |a| a.view.sweep.samples() > 0
            || a.view.error.is_some()),
        "the sweep did not arrive"
    );
    h.step();
}

#[test]
fn a_file_the_header_cannot_map_asks_for_a_mapping_and_loads_with_it() {
    let mut h = harness();
    h.step();
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("raw.csv");
    let mut text = String::new();
    for i in 0..500 {
        text.push_str(&format!(
            "{},{},{}\n",
            i as f64 * 1e-3,
            i as f64 * 0.2,
            i as f64 * 0.07
        ));
    }
    std::fs::write(&raw, text).unwrap();
    h.state_mut().hysteresis.path_text = raw.display().to_string();
    h.step();
    h.get_by_label("Load path").click();
    assert!(
        step_until(&mut h, Duration::from_secs(10), |a| a
            .hysteresis
            .needs_mapping),
        "{:?}",
        h.state().view.error
    );
    assert!(h.state().view.error.as_ref().unwrap().contains("no header"));
    h.step();
    h.get_by_label("Load with mapping").click();
    assert!(
        step_until(&mut h, Duration::from_secs(10), |a| a.view.sweep.samples()
            == 500),
        "{:?}",
        h.state().view.error
    );
}

#[test]
fn the_shell_opens_with_the_default_session() {
    let mut h = harness();
    h.step();
    assert_eq!(h.state().session.name, "paper platform");
    assert!(!h.state().dirty());
    // The selector entry and the active panel's heading.
    assert_eq!(h.query_all_by_label("Hysteresis").count(), 2);
    h.get_by_label("Identification");
    h.get_by_label("Open…");
    h.get_by_label("Save as…");
    h.get_by_label("simulated (paper platform)");
    h.get_by_label("Telemetry");
}

#[test]
fn loading_a_csv_through_the_dialog_code_path_fills_the_hysteresis_plot() {
    let mut h = harness();
    h.step();
    load_example(&mut h);
    let app = h.state();
    assert_eq!(
        app.view.sweep.samples(),
        20_000,
        "error: {:?}",
        app.view.error
    );
    let r = app.session.sweep.as_ref().unwrap();
    assert_eq!(r.path, asset("sweep-x-nested.csv"));
    assert_eq!(r.sha256.len(), 64);
    assert!(app.dirty(), "loading a sweep changes the session");
    h.get_by_label_contains("20000 samples, axis X");
}

#[test]
fn an_identification_run_streams_progress_and_cancel_ends_it() {
    let mut h = harness();
    h.step();
    load_example(&mut h);
    h.state_mut().panel = PanelKind::Identification;
    {
        let s = &mut h.state_mut().identification.settings;
        s.stop.max_generations = 100_000;
        s.stop.stall_generations = usize::MAX;
    }
    h.step();
    h.get_by_label("Start fit").click();
    assert!(
        step_until(&mut h, Duration::from_secs(20), |a| a
            .identification
            .history
            .len()
            >= 3),
        "no progress streamed"
    );
    assert!(h.state().identification.running());
    h.get_by_label("Cancel").click();
    assert!(
        step_until(&mut h, Duration::from_secs(20), |a| !a
            .identification
            .running()),
        "cancel did not end the run"
    );
    assert_eq!(h.state().identification.outcome, "cancelled");
    let last = h.state().identification.history.last().unwrap().generation;
    assert!((2..100_000).contains(&last));
}

#[test]
fn applying_a_fit_changes_the_session() {
    let mut h = harness();
    h.step();
    load_example(&mut h);
    let before = h.state().session.model.x;
    h.state_mut().panel = PanelKind::Identification;
    h.state_mut().identification.settings.seed = 7;
    h.step();
    h.get_by_label("Start fit").click();
    assert!(
        step_until(&mut h, Duration::from_secs(30), |a| a
            .identification
            .result
            .is_some()),
        "the fit did not finish"
    );
    h.step();
    // The result shows each parameter's standard error and the identifiability verdict.
    assert!(
        h.query_by_label_contains("standard errors (residual σ")
            .is_some(),
        "no standard errors shown"
    );
    let u = h
        .state()
        .identification
        .result
        .as_ref()
        .unwrap()
        .uncertainty
        .clone()
        .unwrap();
    let verdict = if u.identifiable {
        "every parameter is determined by this record".to_owned()
    } else {
        format!("not identifiable: {}", u.warnings[0])
    };
    assert!(
        h.query_by_label(&verdict).is_some(),
        "no verdict `{verdict}` shown"
    );
    h.get_by_label("Apply to session").click();
    h.step();
    let app = h.state();
    let after = app.session.model.x.unwrap();
    assert_ne!(Some(after), before);
    assert_eq!(after, app.identification.result.as_ref().unwrap().params);
    assert!(app.dirty());
}

/// The identification panel fits every hysteresis class to the loaded record on the
/// worker and lists them side by side; "Use for feedforward" stores a class in the
/// session (issue 29).
#[test]
fn comparing_classes_lists_every_class_and_one_can_be_chosen_for_the_feedforward() {
    use piezo_workbench::hysteresis::class::HysteresisClass;
    let mut h = harness();
    h.step();
    load_example(&mut h);
    h.state_mut().panel = PanelKind::Identification;
    h.step();
    h.get_by_label("Compare classes").click();
    assert!(
        step_until(&mut h, Duration::from_secs(60), |a| a
            .identification
            .classes
            .len()
            == 3),
        "the comparison did not finish"
    );
    h.step();
    for class in HysteresisClass::ALL {
        assert!(
            h.query_by_label(class.name()).is_some(),
            "{} not listed",
            class.name()
        );
    }
    let rows = h.state().identification.classes.clone();
    assert!(
        rows.iter()
            .all(|r| r.rmse_um.is_finite() && r.rmse_um > 0.0),
        "{rows:?}"
    );
    // Choose Prandtl–Ishlinskii (the last row) for the X feedforward.
    let buttons = h.query_all_by_label("Use for feedforward").count();
    assert_eq!(buttons, 3);
    h.query_all_by_label("Use for feedforward")
        .last()
        .unwrap()
        .click();
    h.step();
    let m = &h.state().session.model;
    assert_eq!(m.class, HysteresisClass::PrandtlIshlinskii);
    assert_eq!(
        m.x_class.as_ref().map(|c| c.class()),
        Some(HysteresisClass::PrandtlIshlinskii)
    );
}

#[test]
fn opening_a_bad_session_shows_its_error_and_keeps_the_current_session() {
    let mut h = harness();
    h.step();
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("broken-session.json");
    std::fs::write(&bad, "{\"version\": 1, \"name\": 5}").unwrap();
    let before = h.state().session.clone();
    assert!(!h.state_mut().open_session(&bad));
    h.step();
    let app = h.state();
    assert_eq!(app.session, before);
    let err = app.view.error.clone().unwrap();
    assert!(
        err.contains("broken-session.json") && err.contains("`name`"),
        "{err}"
    );
    h.get_by_label("Dismiss");
}

#[test]
fn save_then_open_restores_the_session_exactly() {
    let mut h = harness();
    h.step();
    load_example(&mut h);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.json");
    {
        let app = h.state_mut();
        app.session.control.gains_x.kp_v_per_um = 0.031;
        app.session.name = "bench A".into();
    }
    let edited = h.state().session.clone();
    assert!(h.state_mut().save_session_to(&path));
    assert!(!h.state().dirty());
    h.state_mut().new_session();
    assert_ne!(h.state().session, edited);
    assert!(h.state_mut().open_session(&path));
    h.step();
    assert_eq!(h.state().session, edited);
    assert_eq!(h.state().recent.first(), Some(&path));
}

#[test]
fn recording_a_compensated_sweep_overlays_it_on_the_loop() {
    let mut h = harness();
    h.step();
    load_example(&mut h);
    h.get_by_label("Record compensated").click();
    assert!(
        step_until(&mut h, Duration::from_secs(20), |a| a
            .hysteresis
            .compensated
            .is_some()),
        "no compensated sweep: {:?}",
        h.state().view.error
    );
    let c = h.state().hysteresis.compensated.as_ref().unwrap();
    assert_eq!(c.len(), 20_000);
}

#[test]
fn recent_sessions_persist_across_restarts_when_a_recent_file_is_set() {
    let dir = tempfile::tempdir().unwrap();
    let recent = dir.path().join("cfg").join("recent-sessions.txt");
    let session = dir.path().join("a.json");
    let mut app = WorkbenchApp::new(eframe::egui::Context::default())
        .unwrap()
        .with_recent_file(recent.clone());
    assert!(app.save_session_to(&session));
    drop(app);
    let again = WorkbenchApp::new(eframe::egui::Context::default())
        .unwrap()
        .with_recent_file(recent);
    assert_eq!(again.recent, vec![session]);
}

/// The top bar stays one line whatever the status says (issue 30): a status longer than
/// the window is cut, not wrapped, so the panels below do not move while the user is
/// about to click; the full text is still the label's.
#[test]
fn a_long_status_does_not_wrap_the_top_bar_or_move_the_panels() {
    let mut h = harness();
    h.step();
    let before = h.get_by_label("Panels").rect();
    let long = "a status that goes on and on ".repeat(20);
    h.state_mut().view.status = long.clone();
    h.step();
    h.step();
    let after = h.get_by_label("Panels").rect();
    assert_eq!(
        before.min.y, after.min.y,
        "the panels moved: {before:?} → {after:?}"
    );
    assert!(h.query_by_label_contains("a status that goes on").is_some());
}
