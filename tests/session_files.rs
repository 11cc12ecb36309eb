//! Session files: the default loads, bad files fail with errors that name the file and
//! the field, newer versions are refused, and a failed save keeps the previous file.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use piezo_workbench::atomic_file;
use piezo_workbench::session::{PAPER_PLATFORM_JSON, SESSION_VERSION, Session, SessionError};
use piezo_workbench::stage::SimStageConfig;

fn edited(edit: impl FnOnce(&mut serde_json::Value)) -> String {
    let mut v: serde_json::Value = serde_json::from_str(PAPER_PLATFORM_JSON).unwrap();
    edit(&mut v);
    serde_json::to_string_pretty(&v).unwrap()
}

fn load_text(text: &str) -> Result<Session, SessionError> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.json");
    std::fs::write(&path, text).unwrap();
    Session::load(&path)
}

#[test]
fn the_shipped_default_session_is_the_calibrated_paper_platform() {
    let s = Session::paper_platform().unwrap();
    assert_eq!(s.version, SESSION_VERSION);
    assert_eq!(s.stage, SimStageConfig::default());
    // And the file on disk is the one compiled in.
    let on_disk = Session::load(Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/sessions/paper-platform.json"
    )))
    .unwrap();
    assert_eq!(on_disk, s);
}

#[test]
fn a_missing_field_is_named_with_its_path_and_the_file() {
    let text = edited(|v| {
        v["stage"]["x"]["pzt"]
            .as_object_mut()
            .unwrap()
            .remove("stroke_um");
    });
    let err = load_text(&text).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, SessionError::Field { .. }), "{err:?}");
    assert!(msg.contains("bad.json"), "{msg}");
    assert!(msg.contains("stage.x.pzt.stroke_um"), "{msg}");
    assert!(msg.contains("missing field"), "{msg}");
}

#[test]
fn a_field_of_the_wrong_type_is_named_with_its_line() {
    let text = edited(|v| v["stage"]["y"]["mode"]["freq_hz"] = serde_json::json!("four hundred"));
    let err = load_text(&text).unwrap_err();
    let msg = err.to_string();
    let SessionError::Field { field, line, .. } = &err else {
        panic!("{err:?}")
    };
    assert_eq!(field, "stage.y.mode.freq_hz");
    let expected_line = text
        .lines()
        .position(|l| l.contains("four hundred"))
        .unwrap()
        + 1;
    assert_eq!(*line, expected_line, "{msg}");
    assert!(msg.contains("invalid type"), "{msg}");
}

#[test]
fn a_mistyped_field_name_is_refused_not_ignored() {
    let text = edited(|v| {
        let pzt = v["stage"]["x"]["pzt"].as_object_mut().unwrap();
        let stroke = pzt.remove("stroke_um").unwrap();
        pzt.insert("stroke_mu".into(), stroke);
    });
    let msg = load_text(&text).unwrap_err().to_string();
    assert!(msg.contains("stroke_mu"), "{msg}");
    assert!(msg.contains("unknown field"), "{msg}");
}

#[test]
fn a_negative_stiffness_like_value_is_out_of_range_with_its_value() {
    let text = edited(|v| {
        v["stage"]["x"]["pzt"]["stroke_um"] = serde_json::json!(-53.0);
        v["stage"]["rotation_mode"]["damping_ratio"] = serde_json::json!(-0.01);
    });
    let err = load_text(&text).unwrap_err();
    let SessionError::Invalid { errors, .. } = &err else {
        panic!("{err:?}")
    };
    assert_eq!(errors.len(), 2, "{err}");
    let msg = err.to_string();
    assert!(msg.contains("bad.json"), "{msg}");
    assert!(
        msg.contains("stage.x.pzt.stroke_um") && msg.contains("-53"),
        "{msg}"
    );
    assert!(
        msg.contains("stage.rotation_mode.damping_ratio") && msg.contains("-0.01"),
        "{msg}"
    );
}

#[test]
fn a_newer_version_is_refused_clearly() {
    let text = edited(|v| v["version"] = serde_json::json!(SESSION_VERSION + 1));
    let err = load_text(&text).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(err, SessionError::NewerVersion { found, .. } if found == u64::from(SESSION_VERSION) + 1)
    );
    assert!(msg.contains("newer piezo-workbench"), "{msg}");
}

#[test]
fn a_missing_version_and_broken_json_are_errors_not_panics() {
    let text = edited(|v| {
        v.as_object_mut().unwrap().remove("version");
    });
    assert!(
        load_text(&text)
            .unwrap_err()
            .to_string()
            .contains("`version` is missing")
    );
    let err = load_text("{ \"version\": 1, ").unwrap_err();
    assert!(
        matches!(err, SessionError::Syntax { line: 1, .. }),
        "{err:?}"
    );
    let err = load_text("\u{0}\u{1}binary junk").unwrap_err();
    assert!(matches!(err, SessionError::Syntax { .. }), "{err:?}");
    let err = Session::load(Path::new("/nonexistent/dir/s.json")).unwrap_err();
    assert!(err.to_string().contains("/nonexistent/dir/s.json"), "{err}");
}

#[test]
fn save_then_load_restores_the_session_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.json");
    let mut s = Session::paper_platform().unwrap();
    s.stage.x.pzt.stroke_um = 49.123456789;
    s.stage.seed = 99;
    s.save(&path).unwrap();
    assert_eq!(Session::load(&path).unwrap(), s);
}

#[test]
fn a_save_that_fails_part_way_leaves_the_previous_file_intact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.json");
    let original = Session::paper_platform().unwrap();
    original.save(&path).unwrap();
    let before = std::fs::read(&path).unwrap();

    // Half the new contents, then an injected write error.
    let result = atomic_file::write_with(&path, |file| {
        use std::io::Write;
        file.write_all(b"{ \"version\": 1, \"name\": \"half")?;
        Err(std::io::Error::other("injected write error"))
    });
    assert_eq!(result.unwrap_err().to_string(), "injected write error");
    assert_eq!(
        std::fs::read(&path).unwrap(),
        before,
        "previous file changed"
    );
    // No temporary file is left behind.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("s.json")]);
    assert_eq!(Session::load(&path).unwrap(), original);
}

#[test]
fn saving_into_a_missing_directory_fails_with_the_path() {
    let s = Session::paper_platform().unwrap();
    let err = s.save(Path::new("/nonexistent/dir/s.json")).unwrap_err();
    assert!(err.to_string().contains("/nonexistent/dir/s.json"), "{err}");
}
