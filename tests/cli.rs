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

#[test]
fn fit_json_has_the_documented_keys_and_recovers_a_synthetic_model() {
    let dir = tempfile::tempdir().unwrap();
    let volts = dir.path().join("volts.csv");
    let mut text = String::from("t_s,u_v\n");
    for i in 0..20_000 {
        let t = i as f64 / 10_000.0;
        text.push_str(&format!(
            "{t},{}\n",
            65.0 * (1.0 - (2.0 * std::f64::consts::PI * 0.5 * t).cos())
        ));
    }
    std::fs::write(&volts, text).unwrap();
    let sweep = dir.path().join("sweep.csv");
    let run = workbench(&[
        "synth",
        "--params",
        "k=0.36,alpha=0.06,beta=0.008,gamma=0.004",
        "--input",
        volts.to_str().unwrap(),
        "--noise-um",
        "0.01",
        "--seed",
        "3",
        "--out",
        sweep.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let session = dir.path().join("fitted.json");
    let out = dir.path().join("model.csv");
    let v = json(&[
        "fit",
        sweep.to_str().unwrap(),
        "--json",
        "--seed",
        "4",
        "--save-session",
        session.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    for key in ["k", "alpha", "beta", "gamma", "n", "x0"] {
        assert!(v["params"][key].is_f64(), "params.{key} missing in {v}");
    }
    for key in ["rmse_um", "wall_s"] {
        assert!(v[key].as_f64().unwrap() > 0.0, "{key} in {v}");
    }
    for key in ["evaluations", "generations", "seed"] {
        assert!(v[key].as_u64().is_some(), "{key} in {v}");
    }
    assert_eq!(v["method"], "hgapso");
    assert_eq!(v["seed"], 4);
    assert!(
        (v["params"]["k"].as_f64().unwrap() - 0.36).abs() < 0.36 * 0.02,
        "{v}"
    );
    assert!(v["rmse_um"].as_f64().unwrap() < 0.0105, "{v}");
    // The model went into the session, and the comparison file has every row.
    let saved = piezo_workbench::session::Session::load(&session).unwrap();
    assert!((saved.model.x.unwrap().alpha_um_per_v - 0.06).abs() < 0.06 * 0.02);
    let rows = std::fs::read_to_string(&out).unwrap().lines().count();
    assert_eq!(rows, 20_001);
}

#[test]
fn fit_reads_a_headerless_file_with_columns_and_refuses_bad_options() {
    let dir = tempfile::tempdir().unwrap();
    let sweep = dir.path().join("raw.csv");
    let mut text = String::new();
    let p = piezo_workbench::hysteresis::BoucWenParams::REFERENCE;
    let u: Vec<f64> = (0..4000)
        .map(|i| 65.0 * (1.0 - (i as f64 * 3e-3).cos()))
        .collect();
    // The model from its conditioned start, as the fitter assumes (SPEC §3).
    let x = piezo_workbench::identify::synth::synthetic_displacement(&p, &u, 0.0, 0);
    for i in 0..u.len() {
        // Columns: junk, time, displacement in nm, voltage.
        text.push_str(&format!("7,{},{},{}\n", i as f64 * 1e-4, x[i] * 1e3, u[i]));
    }
    std::fs::write(&sweep, text).unwrap();
    let v = json(&[
        "fit",
        sweep.to_str().unwrap(),
        "--columns",
        "t=2,u=4,x=3:nm",
        "--json",
        "--method",
        "de",
    ]);
    assert_eq!(v["method"], "de");
    assert!(v["rmse_um"].as_f64().unwrap() < 1e-3, "{v}");
    let run = workbench(&["fit", sweep.to_str().unwrap()]);
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("--columns"));
    let run = workbench(&[
        "fit",
        sweep.to_str().unwrap(),
        "--columns",
        "t=2,u=4,x=3",
        "--bounds",
        "kappa=0:1",
    ]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("unknown parameter `kappa`") && err.contains("k, alpha, beta, gamma"),
        "{err}"
    );
}

#[test]
fn the_shipped_example_sweeps_load_and_fit() {
    for (file, axis) in [
        ("assets/sweep-x-nested.csv", "x"),
        ("assets/sweep-y-sine.csv", "y"),
    ] {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/").to_owned() + file;
        let v = json(&["fit", &path, "--axis", axis, "--json"]);
        // Recorded from the simulated stage: the classical model leaves a few hundred nm
        // of unmodelled level asymmetry, creep, convexity and rate dependence, far
        // above the 4.3 nm sensor noise.
        let rmse = v["rmse_um"].as_f64().unwrap();
        assert!(rmse > 0.2 && rmse < 0.7, "{file}: {v}");
        assert!(
            (v["params"]["alpha"].as_f64().unwrap() + 0.15).abs() < 0.03,
            "{file}: {v}"
        );
    }
}

#[test]
fn bench_quick_reports_every_landed_figure_as_finite_and_positive() {
    let v = json(&["bench", "--quick", "--json"]);
    for key in [
        "bw_serial_ns_per_sample",
        "bw_population_ns_per_sample_candidate",
        "fit_default_wall_s",
        "fit_default_evaluations",
        "fit_default_rmse_over_sigma",
        "stage_realtime_factor",
        "closed_loop_realtime_factor",
        "geometry_recompute_ms",
    ] {
        let f = &v[key];
        for stat in ["median", "min", "max"] {
            let x = f[stat]
                .as_f64()
                .unwrap_or_else(|| panic!("{key}.{stat} missing in {v}"));
            assert!(x.is_finite() && x > 0.0, "{key}.{stat} = {x}");
        }
        assert!(f["runs"].as_u64().unwrap() >= 3, "{key}");
        assert!(
            f["min"].as_f64() <= f["median"].as_f64() && f["median"].as_f64() <= f["max"].as_f64(),
            "{key}: {f}"
        );
    }
    assert!(v["bw_population_threads"].as_u64().unwrap() >= 1);
    if cfg!(feature = "gui") {
        for panel in ["hysteresis", "identification"] {
            let f = v["gui_frame_ms"][panel]["median"]
                .as_f64()
                .unwrap_or_else(|| panic!("gui_frame_ms.{panel} in {v}"));
            assert!(f.is_finite() && f > 0.0);
        }
    }
    assert!(v["machine"]["cores"].as_u64().unwrap() >= 1);
    assert!(
        v["machine"]["cpu_model"]
            .as_str()
            .is_some_and(|s| !s.is_empty())
    );
    // The fit in the benchmark reaches the noise floor, as the fitter's tests require.
    assert!(
        v["fit_default_rmse_over_sigma"]["max"].as_f64().unwrap() <= 1.05,
        "{v}"
    );
}

#[test]
fn a_closed_pipe_on_stdout_is_not_a_panic() {
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_piezo-workbench"))
        .args(["experiment", "staircase"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Close our end before the program writes its table (as `| head -0` would).
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(out.status.success(), "{err}");
}

#[test]
fn track_json_has_the_documented_keys_and_writes_every_tick() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run.csv");
    let v = json(&[
        "track",
        "--trajectory",
        "circle",
        "--cycles",
        "1",
        "--controller",
        "composite",
        "--json",
        "--out",
        out.to_str().unwrap(),
    ]);
    for key in [
        "max_err_x_um",
        "max_err_y_um",
        "rms_err_x_um",
        "rms_err_y_um",
        "err_pct_x",
        "err_pct_y",
        "e_rms_pct_x",
        "e_rms_pct_y",
        "radial_max_um",
    ] {
        let x = v[key].as_f64().unwrap_or_else(|| panic!("{key} in {v}"));
        assert!(x.is_finite() && x >= 0.0, "{key} = {x}");
    }
    assert_eq!(v["trips"], serde_json::json!([]));
    assert!(v["radial_max_um"].as_f64().unwrap() < 1.0, "{v}");
    let text = std::fs::read_to_string(&out).unwrap();
    // 0.25 s ramp-in + one 1 Hz revolution + 0.25 s lead-out at 10 kHz, after two
    // header lines.
    assert_eq!(text.lines().count(), 15_000 + 2);
    let sine = json(&[
        "track",
        "--trajectory",
        "sine",
        "--controller",
        "ff",
        "--json",
    ]);
    assert!(sine.get("radial_max_um").is_none(), "{sine}");
    let e = sine["max_err_x_um"].as_f64().unwrap();
    assert!((1.5..=3.0).contains(&e), "ff max error {e}");
}

#[test]
fn geometry_json_has_the_documented_keys() {
    let v = json(&["geometry", "--json"]);
    for key in [
        "amp",
        "k_in_n_per_um",
        "k_out_n_per_um",
        "travel_x_um",
        "travel_y_um",
        "f1_hz",
    ] {
        let x = v[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} missing in {v}"));
        assert!(x.is_finite() && x > 0.0, "{key} = {x}");
    }
    let fem = &v["fem"];
    assert_eq!(
        fem["amp"].as_array().map(Vec::len),
        Some(2),
        "fem.amp is [X, Y]: {fem}"
    );
    for key in ["travel_x_um", "travel_y_um", "max_stress_mpa"] {
        assert!(
            fem[key].as_f64().is_some_and(|x| x > 0.0),
            "fem.{key} in {fem}"
        );
    }
    let modes = fem["modes_hz"].as_array().unwrap();
    assert_eq!(modes.len(), 3);
    assert!(
        modes.windows(2).all(|w| w[0].as_f64() <= w[1].as_f64()),
        "ascending: {modes:?}"
    );
    let targets = v["targets"].as_array().unwrap();
    assert!(targets.len() >= 4);
    for t in targets {
        assert!(
            t["name"].is_string()
                && t["value"].is_f64()
                && t["limit"].is_f64()
                && t["pass"].is_boolean(),
            "{t}"
        );
    }
    assert!((v["travel_x_um"].as_f64().unwrap() - 54.09).abs() < 0.03 * 54.09);
}

#[test]
fn geometry_set_changes_the_result_and_bad_names_list_the_valid_ones() {
    let base = json(&["geometry", "--json"]);
    let thin = json(&[
        "geometry",
        "--set",
        "t=0.8",
        "--set",
        "hinge_l_mm=3.5",
        "--json",
    ]);
    assert!(thin["k_in_n_per_um"].as_f64() < base["k_in_n_per_um"].as_f64());
    assert_eq!(thin["geometry"]["hinge_t_mm"].as_f64(), Some(0.8));

    let out = workbench(&["geometry", "--set", "hinge_width=3"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("hinge_width")
            && err.contains("hinge_t_mm (t)")
            && err.contains("push_rod_ld_mm"),
        "{err}"
    );
    assert!(!err.contains("panicked"));

    let out = workbench(&["geometry", "--set", "t=5"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("hinge_t_mm") && err.contains("5") && err.contains("0.5 to 2"),
        "{err}"
    );
}

#[test]
fn geometry_save_session_applies_to_the_stage() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("long-hinges.json");
    let p = path.to_str().unwrap();
    json(&[
        "geometry",
        "--set",
        "l=4",
        "--save-session",
        p,
        "--apply-to-stage",
        "--json",
    ]);
    let saved = piezo_workbench::session::Session::load(&path).unwrap();
    let default = piezo_workbench::session::Session::paper_platform().unwrap();
    assert_eq!(saved.geometry.hinge_l_mm, 4.0);
    assert!(saved.stage.x.pzt.stroke_um != default.stage.x.pzt.stroke_um);
    assert!(saved.stage.x.mode.freq_hz < default.stage.x.mode.freq_hz);
    // The saved session runs: its travel follows the new geometry.
    let travel = json(&["experiment", "travel", "--session", p, "--json"]);
    assert!(travel["travel_x_um"].as_f64().unwrap() > 0.0);
}

/// Kills the emulator process however the test ends.
struct Killed(std::process::Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `piezo-workbench emulate` on a free loopback port; returns it and its address.
fn spawn_emulator() -> (Killed, String) {
    use std::io::BufRead;
    let mut child = Command::new(env!("CARGO_BIN_EXE_piezo-workbench"))
        .args(["emulate", "--bind", "127.0.0.1:0", "--fast"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("{line}"))
        .to_owned();
    (Killed(child), addr)
}

#[test]
fn experiment_and_track_run_on_the_emulated_red_pitaya_with_the_same_json() {
    let (_emulator, addr) = spawn_emulator();
    let url = format!("redpitaya://{addr}");
    let hw = json(&["experiment", "travel", "--stage", &url, "--json"]);
    let sim = json(&["experiment", "travel", "--json"]);
    for key in [
        "travel_x_um",
        "travel_y_um",
        "coupling_x_pct",
        "coupling_y_pct",
    ] {
        let (a, b) = (hw[key].as_f64().unwrap(), sim[key].as_f64().unwrap());
        assert!((a - b).abs() < 0.1, "{key}: {a} vs {b}");
    }
    // A fresh board for tracking: the travel runs left the plant creeping, which a model
    // fitted from rest does not know about (as on a real stage).
    let (_fresh, addr) = spawn_emulator();
    let url = format!("redpitaya://{addr}");
    let hw = json(&[
        "track",
        "--trajectory",
        "sine",
        "--controller",
        "ff",
        "--cycles",
        "1",
        "--stage",
        &url,
        "--json",
    ]);
    let sim = json(&[
        "track",
        "--trajectory",
        "sine",
        "--controller",
        "ff",
        "--cycles",
        "1",
        "--json",
    ]);
    let keys: Vec<&String> = sim.as_object().unwrap().keys().collect();
    assert_eq!(
        hw.as_object().unwrap().keys().collect::<Vec<_>>(),
        keys,
        "same JSON keys either way"
    );
    let (a, b) = (
        hw["max_err_x_um"].as_f64().unwrap(),
        sim["max_err_x_um"].as_f64().unwrap(),
    );
    assert!(
        a > 0.0 && (a - b).abs() < 0.3 * b.max(0.5),
        "ff max error {a} via the board vs {b} simulated"
    );
    // PID over the link: the loop runs at the rate the link keeps, and says so.
    let out = workbench(&[
        "track",
        "--trajectory",
        "sine",
        "--controller",
        "pid",
        "--cycles",
        "1",
        "--stage",
        &url,
        "--json",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("host loop over the link at") && err.contains("phase margin"),
        "{err}"
    );
    let pid: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(pid.as_object().unwrap().keys().collect::<Vec<_>>(), keys);
    let e = pid["max_err_x_um"].as_f64().unwrap();
    assert!(e > 0.0 && e < 10.0, "PID over the link: max error {e} µm");
    let out = workbench(&["experiment", "travel", "--stage", "redpitaya://127.0.0.1:1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot connect"));
}

/// `track --out` streams every tick to the file and keeps none in memory; its figures
/// are those of the same run without `--out`, and the file holds every tick.
#[test]
fn track_out_streams_every_tick_with_the_same_figures() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.csv");
    let args = [
        "track",
        "--trajectory",
        "circle",
        "--controller",
        "composite",
        "--cycles",
        "1",
        "--json",
    ];
    let plain = json(&args);
    let mut with_out = args.to_vec();
    with_out.extend(["--out", path.to_str().unwrap()]);
    let streamed = json(&with_out);
    assert_eq!(plain, streamed);
    let text = std::fs::read_to_string(&path).unwrap();
    let rows = text.lines().filter(|l| !l.starts_with('#')).count() - 1;
    // 0.25 s ramp-in, one 1 s cycle and a 0.25 s lead-out at 10 kHz.
    assert_eq!(rows, 15_000);
    assert_eq!(plain["samples"].as_u64(), Some(10_000));
}

#[test]
fn experiment_closed_loop_json_has_the_documented_keys() {
    let v = json(&["experiment", "closed-loop", "--json"]);
    for key in [
        "bandwidth_hz",
        "peak_t_db",
        "ms_db",
        "gain_margin_db",
        "phase_margin_deg",
    ] {
        assert!(v[key].as_f64().is_some_and(f64::is_finite), "{key} in {v}");
    }
    for key in ["rise_time_s", "overshoot_pct", "settling_time_s"] {
        assert!(v["step"][key].as_f64().is_some(), "step.{key} in {v}");
    }
    assert_eq!(v["trips"], serde_json::json!([]));
    assert_eq!(v["controller"], "feedback");
    // Measured over predicted: the session's plant predicts the same loop.
    let (m, p) = (
        v["bandwidth_hz"].as_f64().unwrap(),
        v["predicted"]["bandwidth_hz"].as_f64().unwrap(),
    );
    assert!(
        (m / p - 1.0).abs() < 0.1,
        "measured {m} Hz, predicted {p} Hz"
    );
    assert!(v["points"].as_array().unwrap().len() >= 40);
}

/// `tune` prints the keys issue 15 names, writes the tuned structure into the session
/// and the controller's sections to a file, and the tuned session then tracks under
/// `--controller feedback`.
#[test]
fn tune_writes_the_structure_and_its_sections_and_the_loop_runs() {
    let dir = tempfile::tempdir().unwrap();
    let session = dir.path().join("tuned.json");
    let export = dir.path().join("controller.json");
    let out = workbench(&[
        "tune",
        "--controller",
        "ppf",
        "--objective",
        "bandwidth",
        "--save-session",
        session.to_str().unwrap(),
        "--export",
        export.to_str().unwrap(),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "controller",
        "gains",
        "predicted",
        "robust",
        "active_constraint",
        "wall_s",
    ] {
        assert!(v.get(key).is_some(), "no `{key}` in {v}");
    }
    assert_eq!(v["controller"], "ppf");
    for key in [
        "bandwidth_hz",
        "gain_margin_db",
        "phase_margin_deg",
        "ms_db",
    ] {
        assert!(v["predicted"][key].is_f64(), "predicted.{key}: {v}");
    }
    assert!(v["predicted"]["bandwidth_hz"].as_f64().unwrap() > 100.0);
    // The constraints hold at the plant input: margins on the measured plant, Ms over
    // the family and its gain span.
    let input = &v["predicted"]["plant_input"];
    assert!(
        input["gain_margin_db"].as_f64().unwrap() >= 6.0 - 1e-9,
        "{v}"
    );
    assert!(
        input["phase_margin_deg"].as_f64().unwrap() >= 45.0 - 1e-9,
        "{v}"
    );
    assert!(input["ms_db"].as_f64().unwrap() <= 6.0 + 1e-9, "{v}");
    assert!(
        v["robust"]["span_ms_db"].as_f64().unwrap() <= 8.0 + 1e-9,
        "{v}"
    );
    assert_eq!(v["robust"]["span_stable"], true, "{v}");
    for axis in v["axes"].as_array().unwrap() {
        let free = axis["bandwidth_without_gain_span_hz"].as_f64().unwrap();
        assert!(
            free >= axis["predicted"]["bandwidth_hz"].as_f64().unwrap(),
            "{v}"
        );
    }
    assert!(v["gains"]["x"]["damping"]["kind"] == "ppf", "{v}");
    // The session holds the structure; the export holds a section per axis.
    let text = std::fs::read_to_string(&session).unwrap();
    let s: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(s["control"]["structure"], "ppf");
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&export).unwrap()).unwrap();
    assert_eq!(e["structure"], "ppf");
    assert_eq!(
        e["axes"][0]["damping"]["sections"]
            .as_array()
            .unwrap()
            .len(),
        1
    );
    let out = workbench(&[
        "track",
        "--session",
        session.to_str().unwrap(),
        "--trajectory",
        "sine",
        "--controller",
        "feedback",
        "--cycles",
        "1",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let t: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(t["trips"].as_array().is_none_or(|a| a.is_empty()), "{t}");
}

#[test]
fn track_airborne_streams_its_run_to_out_with_the_residual_and_the_bound() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("air.csv");
    let o = out.to_str().unwrap();
    let v = json(&[
        "track",
        "--trajectory",
        "airborne",
        "--controller",
        "composite",
        "--duration-s",
        "0.5",
        "--out",
        o,
        "--json",
    ]);
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines().filter(|l| !l.starts_with('#'));
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (x, shift, residual) = (col("x_um"), col("shift_x_um"), col("residual_x_um"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|c| c.parse().unwrap()).collect())
        .collect();
    // Every tick of the ramp-in (0.25 s) and the run (0.5 s) at 10 kHz.
    assert_eq!(rows.len(), 7500);
    // The residual is the true shift minus the position, to the file's rounding.
    for r in &rows {
        assert!((r[shift] - r[x] - r[residual]).abs() < 2e-5, "{r:?}");
    }
    // The file's residual after the ramp-in gives the JSON's rms (the worse axis).
    let rms = |c: usize| {
        let past: Vec<f64> = rows.iter().skip(2499).map(|r| r[c]).collect();
        (past.iter().map(|v| v * v).sum::<f64>() / past.len() as f64).sqrt()
    };
    let file_rms = rms(residual).max(rms(col("residual_y_um")));
    let reported = v["residual_rms_um"].as_f64().unwrap();
    assert!(
        (file_rms / reported - 1.0).abs() < 1e-3,
        "{file_rms} vs {reported}"
    );
}

/// `--gyro rate`: the stabiliser integrates a rate gyro with a leak and is answerable
/// for the shift above its corner; the unfiltered residual (the 0.2 Hz, ±20 µm drift it
/// leaves to the pointing system) is reported beside it.
#[test]
fn track_airborne_with_a_rate_gyro_reports_the_residual_above_the_corner_and_unfiltered() {
    let run = |extra: &[&str]| {
        let mut a = vec![
            "track",
            "--trajectory",
            "airborne",
            "--controller",
            "composite",
            "--duration-s",
            "2",
            "--json",
        ];
        a.extend_from_slice(extra);
        json(&a)
    };
    let rate = run(&["--gyro", "rate", "--gyro-corner-hz", "1"]);
    assert_eq!(rate["gyro_corner_hz"].as_f64(), Some(1.0), "{rate}");
    let above = rate["residual_rms_um"].as_f64().unwrap();
    let unfiltered = rate["residual_unfiltered_rms_um"].as_f64().unwrap();
    // The drift's 14 µm rms is nearly all below 1 Hz.
    assert!(unfiltered > 5.0 && unfiltered < 20.0, "{rate}");
    assert!(above < 0.1 * unfiltered, "{rate}");
    // The displacement gyro reports neither.
    let displacement = run(&[]);
    assert!(
        displacement.get("gyro_corner_hz").is_none(),
        "{displacement}"
    );
    assert!(displacement.get("residual_unfiltered_rms_um").is_none());
    assert_eq!(displacement["predictor"], "learned");
}

/// A session with PPF damping of the given ratio on both axes, written to `dir`.
fn ppf_session(dir: &std::path::Path, damping_ratio: f64) -> String {
    let path = dir.join("ppf.json");
    piezo_workbench::session::Session::paper_platform()
        .unwrap()
        .save(&path)
        .unwrap();
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    v["control"]["structure"] = "ppf".into();
    for key in ["damping_x", "damping_y"] {
        v["control"][key] = serde_json::json!({
            "kind": "ppf", "freq_hz": 420.0, "damping_ratio": damping_ratio, "gain_v_per_um": 1.0
        });
    }
    std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    path.to_string_lossy().into_owned()
}

#[test]
fn board_rounds_the_damping_loop_to_the_boards_fixed_point_and_refuses_an_unstable_one() {
    let dir = tempfile::tempdir().unwrap();
    let session = ppf_session(dir.path(), 0.3);
    let v = json(&["board", "--session", &session, "--json"]);
    assert_eq!(v["loops"], 1023);
    assert!(
        (v["module_rate_hz"].as_f64().unwrap() - 125e6 / 1023.0).abs() < 1e-6,
        "{v}"
    );
    for axis in v["axes"].as_array().unwrap() {
        // The resonant low-pass splits into a constant path and one section.
        assert_eq!(axis["quantised"].as_array().unwrap().len(), 2, "{axis}");
        assert_eq!(axis["poles"].as_array().unwrap().len(), 2, "{axis}");
        for p in axis["poles"].as_array().unwrap() {
            assert!(p["radius"].as_f64().unwrap() < 1.0, "{p}");
            assert!(p["moved"].as_f64().unwrap() < 1e-7, "{p}");
        }
        assert!(
            axis["worst_gain_change_db"].as_f64().unwrap() < 0.01,
            "{axis}"
        );
        // Stored integers are the designed values in steps of 2^-29.
        let b0 = axis["designed"][1]["b1"].as_f64().unwrap();
        let stored = axis["stored"][1][1].as_i64().unwrap();
        assert!((stored as f64 / 2f64.powi(29) - b0).abs() <= 0.5 / 2f64.powi(29));
        // The whole loop's margins on the measured plant, before and after rounding.
        let m = &axis["margins"];
        let (d, q) = (
            m["designed"]["gain_margin_db"].as_f64().unwrap(),
            m["quantised"]["gain_margin_db"].as_f64().unwrap(),
        );
        assert!(d.is_finite() && (d - q).abs() < 0.01, "{m}");
        assert!(
            m["quantised"]["phase_margin_deg"]
                .as_f64()
                .unwrap()
                .is_finite(),
            "{m}"
        );
    }
    // Nearly undamped at 25 MHz: rounding puts the poles on the unit circle.
    let bad = ppf_session(dir.path(), 2e-6);
    let out = workbench(&["board", "--session", &bad, "--loops", "5"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("would not be stable on the board"), "{err}");
    // A structure without damping is told so.
    let out = workbench(&["board"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("no damping block"));
}

/// Issue 29 on the command line: `fit --json` has the start and class keys; a record's
/// richer class stored with `--save-session` is what `track` inverts, on the feedforward
/// block path and the host loop, on a quasi-static stage of that class
/// (`--stage class:SESSION.json`); `--compare` lists every class.
#[test]
fn a_fitted_class_is_stored_and_inverted_by_track_on_a_stage_of_that_class() {
    let record = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/records/not-bouc-wen.csv"
    );
    let v = json(&["fit", record, "--seed", "1", "--json"]);
    for key in [
        "h0_um",
        "h0_std_err_um",
        "h0_range_um",
        "initial_state",
        "effective_samples",
        "hac_lag",
        "effect_10pct",
        "model",
    ] {
        assert!(!v[key].is_null(), "{key} missing in {v}");
    }
    assert_eq!(v["model"], "bouc-wen");
    let c = json(&["fit", record, "--compare", "--json"]);
    let classes = c["classes"].as_array().unwrap();
    assert_eq!(classes.len(), 3);
    let dir = tempfile::tempdir().unwrap();
    let base = concat!(env!("CARGO_MANIFEST_DIR"), "/sessions/paper-platform.json");
    let bw = dir.path().join("bw.json");
    let pi = dir.path().join("pi.json");
    std::fs::copy(base, &bw).unwrap();
    std::fs::copy(base, &pi).unwrap();
    let (bw_s, pi_s) = (bw.to_str().unwrap(), pi.to_str().unwrap());
    json(&["fit", record, "--save-session", bw_s, "--json"]);
    json(&["fit", record, "--save-session", pi_s, "--json"]);
    let p = json(&[
        "fit",
        record,
        "--model",
        "prandtl-ishlinskii",
        "--save-session",
        pi_s,
        "--json",
    ]);
    assert_eq!(p["model"], "prandtl-ishlinskii");
    assert_eq!(
        p["params"]["weights_um_per_v"].as_array().unwrap().len(),
        12
    );
    let stored: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&pi).unwrap()).unwrap();
    assert_eq!(stored["model"]["class"], "prandtl-ishlinskii");
    assert_eq!(stored["model"]["x_class"]["class"], "prandtl-ishlinskii");
    let stage = format!("class:{pi_s}");
    for controller in ["ff", "composite"] {
        let run = |session: &str| {
            let v = json(&[
                "track",
                "--session",
                session,
                "--stage",
                &stage,
                "--trajectory",
                "sine",
                "--amplitude-um",
                "40",
                "--freq-hz",
                "0.5",
                "--cycles",
                "1",
                "--axes",
                "x",
                "--controller",
                controller,
                "--json",
            ]);
            v["metrics"]["rms_err_x_um"]
                .as_f64()
                .unwrap_or_else(|| v["rms_err_x_um"].as_f64().unwrap())
        };
        let (with_bw, with_pi) = (run(bw_s), run(pi_s));
        println!(
            "{controller}: Bouc–Wen inverse {with_bw:.4} µm rms, Prandtl–Ishlinskii {with_pi:.4} µm"
        );
        assert!(
            with_pi < 0.2 * with_bw,
            "{controller}: {with_pi} vs {with_bw}"
        );
    }
}

#[test]
fn plot_draws_the_commands_one_plot_as_svg_or_png_and_refuses_other_formats() {
    let dir = tempfile::tempdir().unwrap();
    let svg = dir.path().join("closed-loop.svg");
    let out = workbench(&["experiment", "closed-loop", "--plot", svg.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&svg).unwrap();
    let doc = roxmltree::Document::parse(&text).unwrap();
    assert!(doc.root_element().has_tag_name("svg"));
    assert!(text.contains("|T| = |y/r|") && text.contains("predicted"));

    let record = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/records/bipolar-sine.csv"
    );
    let png = dir.path().join("fit.png");
    let out = workbench(&["fit", record, "--plot", png.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");

    let bad = dir.path().join("loop.pdf");
    let out = workbench(&["experiment", "closed-loop", "--plot", bad.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("loop.pdf") && err.contains(".svg or .png"),
        "{err}"
    );
    let out = workbench(&["experiment", "travel", "--plot", svg.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--plot draws"),
        "{err}"
    );
}
