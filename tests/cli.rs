//! The command line, run as a user would: the real binary, its JSON keys and its errors.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

fn workbench(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_piezo-workbench"))
        .args(args)
        .output()
        .expect("the binary runs")
}

fn json(args: &[&str]) -> serde_json::Value {
    let out = workbench(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("stdout is JSON")
}

#[test]
fn experiment_travel_json_has_the_documented_keys() {
    let v = json(&["experiment", "travel", "--json"]);
    for key in [
        "travel_x_um",
        "travel_y_um",
        "coupling_x_pct",
        "coupling_y_pct",
    ] {
        let x = v[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} missing in {v}"));
        assert!(x.is_finite() && x > 0.0, "{key} = {x}");
    }
    assert!((v["travel_x_um"].as_f64().unwrap() - 53.76).abs() < 1.0);
}

#[test]
fn experiment_staircase_and_loop_json_have_their_keys() {
    let v = json(&["experiment", "staircase", "--json"]);
    assert!(v["resolution_nm"].as_f64().unwrap() > 0.0, "{v}");
    let v = json(&["experiment", "loop", "--json"]);
    assert!(v["loop_width_pct"].as_f64().unwrap() > 0.0, "{v}");
}

#[test]
fn experiment_table_output_is_readable() {
    let out = workbench(&["experiment", "travel"]);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("travel X") && text.contains("µm") && text.contains("53.76"),
        "{text}"
    );
}

#[test]
fn a_bad_session_file_is_a_clear_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("broken.json");
    std::fs::write(&path, "{\"version\": 1, \"name\": 3}").unwrap();
    let out = workbench(&["experiment", "travel", "--session", path.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("broken.json") && err.contains("`name`"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn simulate_runs_a_voltage_file_through_the_stage() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("volts.csv");
    let out = dir.path().join("pos.csv");
    // 0.2 s of a 150 V step on X held from t = 0.1 s, Y at 0 V, given with times.
    std::fs::write(&input, "t_s,x_v,y_v\n0,0,0\n0.1,150,0\n0.3,150,0\n").unwrap();
    let session = concat!(env!("CARGO_MANIFEST_DIR"), "/sessions/paper-platform.json");
    let run = workbench(&[
        "simulate",
        "--session",
        session,
        "--input",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("t_s,x_v,y_v,x_um,y_um"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|c| c.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 15_001, "0 to 0.3 s at 50 kHz");
    let last = rows.last().unwrap();
    assert_eq!(last[1], 150.0);
    // A step (not a ramp) rings, but after 0.2 s it sits near full travel; Y shows the
    // 2.28 % coupling.
    assert!(last[3] > 48.0 && last[3] < 58.0, "x = {}", last[3]);
    assert!(last[4] > 0.8 && last[4] < 1.6, "y = {}", last[4]);
}

#[test]
fn simulate_names_the_bad_cell() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("volts.csv");
    std::fs::write(&input, "x_v,y_v\n1,2\n3,abc\n").unwrap();
    let out = dir.path().join("pos.csv");
    let run = workbench(&[
        "simulate",
        "--input",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!run.status.success());
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("volts.csv:3") && err.contains("y_v") && err.contains("abc"),
        "{err}"
    );
    assert!(!out.exists());
}
