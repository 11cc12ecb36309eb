//! Tracking at image-stabilisation speeds, on the shipped session's measured plant with
//! the IRC loop the tuner designs for it: dynamic feedforward and learning, run as a
//! user would (the real binary).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

fn json(args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_piezo-workbench"))
        .args(args)
        .output()
        .expect("the binary runs");
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("stdout is JSON")
}

/// The shipped session with the IRC loop `tune` designs for its measured plant.
fn irc_session(dir: &Path) -> String {
    let path = dir.join("irc.json");
    let p = path.to_str().unwrap().to_owned();
    json(&[
        "tune",
        "--controller",
        "irc",
        "--session",
        "sessions/paper-platform.json",
        "--save-session",
        &p,
        "--json",
    ]);
    p
}

fn f(v: &serde_json::Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} missing: {v}"))
}

#[test]
fn learning_at_180_hz_cuts_the_feedback_error_fifty_fold_monotonically_and_replays() {
    let dir = tempfile::tempdir().unwrap();
    let session = irc_session(dir.path());
    let sine = |controller: &str, extra: &[&str]| {
        let mut args = vec![
            "track",
            "--trajectory",
            "sine",
            "--amplitude-um",
            "10",
            "--freq-hz",
            "180",
            "--cycles",
            "36",
            "--controller",
            controller,
            "--session",
            &session,
            "--json",
        ];
        args.extend_from_slice(extra);
        json(&args)
    };
    let feedback = sine("feedback", &[]);
    let learned_path = dir.path().join("learned.json");
    let learned_str = learned_path.to_str().unwrap();
    let learned = sine("dynamic", &["--learn", "20", "--save-session", learned_str]);
    let iterations: Vec<f64> = learned["iterations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| f(i, "e_rms_um"))
        .collect();
    assert!(iterations.len() <= 21, "{iterations:?}");
    let fb = f(&feedback, "rms_err_x_um").max(f(&feedback, "rms_err_y_um"));
    let final_rms = f(&learned, "rms_err_x_um").max(f(&learned, "rms_err_y_um"));
    // The goal: ≥ 50× below feedback alone, ≤ 1 % of the 10 µm stroke.
    assert!(
        fb / final_rms >= 50.0,
        "feedback {fb} µm, learned {final_rms} µm"
    );
    assert!(f(&learned, "e_rms_pct_x") <= 1.0, "{learned}");
    assert!(f(&learned, "e_rms_pct_y") <= 1.0, "{learned}");
    // Monotone: every trial at most 2 % above the best before it (the sensor's noise
    // floor is reached within a few trials; the learner stops on a larger rise).
    let mut best = f64::INFINITY;
    for (j, e) in iterations.iter().enumerate() {
        assert!(*e <= 1.02 * best, "trial {j} rose: {iterations:?}");
        best = best.min(*e);
    }
    // Learn once, replay: the stored table alone gives the learned figure (fresh noise).
    let replay = json(&[
        "track",
        "--trajectory",
        "sine",
        "--amplitude-um",
        "10",
        "--freq-hz",
        "180",
        "--cycles",
        "36",
        "--controller",
        "dynamic",
        "--session",
        learned_str,
        "--replay",
        "--json",
    ]);
    let replayed = f(&replay, "rms_err_x_um").max(f(&replay, "rms_err_y_um"));
    assert!(
        replayed <= 1.5 * final_rms,
        "replayed {replayed} µm, learned {final_rms} µm"
    );
}

#[test]
fn dynamic_feedforward_beats_the_static_inverse_at_speed() {
    // No loop: the inverse of the measured dynamics against the hysteresis inverse alone
    // (the rest is the hysteresis model's own error, which only feedback or learning
    // remove: the 0.5 Hz anchor of static feedforward is 4.65 %).
    for (freq, amplitude) in [("90", "20"), ("180", "10")] {
        let run = |controller: &str| {
            json(&[
                "track",
                "--trajectory",
                "sine",
                "--amplitude-um",
                amplitude,
                "--freq-hz",
                freq,
                "--cycles",
                "12",
                "--controller",
                controller,
                "--session",
                "sessions/paper-platform.json",
                "--json",
            ])
        };
        let (ff, dynamic) = (run("ff"), run("dynamic-ff"));
        let rms = |v: &serde_json::Value| f(v, "rms_err_x_um").max(f(v, "rms_err_y_um"));
        assert!(
            rms(&dynamic) < 0.85 * rms(&ff),
            "{freq} Hz: dynamic-ff {} µm rms, ff {} µm rms",
            rms(&dynamic),
            rms(&ff)
        );
    }
}

#[test]
fn dynamic_modes_refuse_a_session_without_a_measured_plant() {
    let dir = tempfile::tempdir().unwrap();
    let mut s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string("sessions/paper-platform.json").unwrap())
            .unwrap();
    s.as_object_mut().unwrap().remove("plant");
    let path = dir.path().join("no-plant.json");
    std::fs::write(&path, s.to_string()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_piezo-workbench"))
        .args([
            "track",
            "--trajectory",
            "sine",
            "--controller",
            "dynamic-ff",
            "--session",
            path.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("experiment sweep --save-session"), "{err}");
}
