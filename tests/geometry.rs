//! The mechanism models against the paper (SPEC §1–2) and against each other.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use piezo_workbench::geometry::{Geometry, ModeKind, analyse, closed_form};
use piezo_workbench::session::Session;

fn within(value: f64, target: f64, tolerance: f64) -> bool {
    (value - target).abs() <= tolerance * target.abs()
}

#[test]
fn default_closed_form_travel_matches_the_paper_within_3_percent() {
    let cf = closed_form(&Geometry::default());
    assert!(within(cf.travel_x_um, 54.09, 0.03), "X {}", cf.travel_x_um);
    assert!(within(cf.travel_y_um, 54.48, 0.03), "Y {}", cf.travel_y_um);
    // And the quick consistency check of SPEC §1: K_in of order 10–12 N/µm.
    assert!(cf.k_in_n_per_um > 9.0 && cf.k_in_n_per_um < 13.0);
}

#[test]
fn default_fe_statics_match_the_paper_fea() {
    let fem = analyse(&Geometry::default()).unwrap().report.fem;
    eprintln!(
        "FE amp {:?}, output {:?} µm, stress {} MPa",
        fem.amp, fem.output_150n_um, fem.max_stress_mpa
    );
    assert!(within(fem.amp[0], 3.22, 0.05), "amp X {}", fem.amp[0]);
    assert!(within(fem.amp[1], 3.27, 0.05), "amp Y {}", fem.amp[1]);
    assert!(
        within(fem.output_150n_um[0], 40.70, 0.05),
        "out X {}",
        fem.output_150n_um[0]
    );
    assert!(
        within(fem.output_150n_um[1], 41.74, 0.05),
        "out Y {}",
        fem.output_150n_um[1]
    );
    assert!(
        within(fem.max_stress_mpa, 82.28, 0.15),
        "stress {}",
        fem.max_stress_mpa
    );
    assert_eq!(
        fem.max_stress_part,
        piezo_workbench::geometry::Part::Hinge,
        "the paper finds it at the bridge hinges"
    );
}

#[test]
fn default_fe_modes_match_the_paper_fea_within_10_percent() {
    let fem = analyse(&Geometry::default()).unwrap().report.fem;
    eprintln!("FE modes {:?} {:?}", fem.modes_hz, fem.mode_kinds);
    for (f, paper) in fem.modes_hz.iter().zip([386.45, 458.78, 462.28]) {
        assert!(within(*f, paper, 0.10), "{f} Hz vs {paper} Hz");
    }
    assert_eq!(
        fem.mode_kinds[0],
        ModeKind::Rotation,
        "the first mode turns the carrier, as in the paper"
    );
    assert!(fem.mode_kinds[1..].contains(&ModeKind::Y));
}

#[test]
fn closed_form_and_fe_agree_within_5_percent_over_the_editor_range() {
    // Hinge thickness and length over the editor's whole range (0.5–2 mm, 2–8 mm).
    let mut worst_amp = (0.0, 0.0, 0.0);
    let mut worst_k = (0.0, 0.0, 0.0);
    for t in [0.5, 0.75, 1.0, 1.25, 1.5, 2.0] {
        for l in [2.0, 3.0, 4.0, 6.0, 8.0] {
            let g = Geometry {
                hinge_t_mm: t,
                hinge_l_mm: l,
                ..Geometry::default()
            };
            let r = analyse(&g).unwrap().report;
            let cf = r.closed_form;
            for (fe, theory) in [
                (r.fem.amp[0], cf.amp_loaded_x),
                (r.fem.amp[1], cf.amp_loaded_y),
            ] {
                let e = (fe - theory).abs() / theory;
                if e > worst_amp.0 {
                    worst_amp = (e, t, l);
                }
            }
            for (fe, theory) in [
                (r.fem.k_in_n_per_um[0], cf.k_in_loaded_x_n_per_um),
                (r.fem.k_in_n_per_um[1], cf.k_in_loaded_y_n_per_um),
            ] {
                let e = (fe - theory).abs() / theory;
                if e > worst_k.0 {
                    worst_k = (e, t, l);
                }
            }
        }
    }
    println!(
        "worst amplification difference {:.2} % at t = {} mm, l = {} mm; worst input stiffness {:.2} % at t = {} mm, l = {} mm",
        worst_amp.0 * 100.0,
        worst_amp.1,
        worst_amp.2,
        worst_k.0 * 100.0,
        worst_k.1,
        worst_k.2
    );
    assert!(worst_amp.0 < 0.05, "amplification {worst_amp:?}");
    assert!(worst_k.0 < 0.05, "input stiffness {worst_k:?}");
}

#[test]
fn thinner_hinges_give_more_travel_and_lower_modes() {
    let base = analyse(&Geometry::default()).unwrap().report;
    let thin = analyse(&Geometry {
        hinge_t_mm: 0.8,
        ..Geometry::default()
    })
    .unwrap()
    .report;
    // Thinner hinges soften the input more than they raise the lever: the PZT keeps more
    // of its stroke (Eq. 7), but guides and rods (thickness t) soften too.
    assert!(thin.closed_form.u_pzt_um > base.closed_form.u_pzt_um);
    assert!(thin.fem.modes_hz[0] < base.fem.modes_hz[0]);
    assert!(thin.closed_form.k_in_n_per_um < base.closed_form.k_in_n_per_um);
}

#[test]
fn targets_report_pass_and_margin() {
    let r = analyse(&Geometry::default()).unwrap().report;
    let names: Vec<&str> = r.targets.iter().map(|t| t.name).collect();
    for name in [
        "footprint_mm",
        "travel_x_um",
        "travel_y_um",
        "f1_hz",
        "coupling_pct",
    ] {
        assert!(names.contains(&name), "{name} missing from {names:?}");
    }
    assert!(r.targets.iter().all(|t| t.pass), "{:?}", r.targets);
    // A hinge so thick that the bridge barely amplifies fails the travel target, with a
    // negative margin.
    let stiff = analyse(&Geometry {
        hinge_t_mm: 2.0,
        ..Geometry::default()
    })
    .unwrap()
    .report;
    let travel = stiff
        .targets
        .iter()
        .find(|t| t.name == "travel_x_um")
        .unwrap();
    assert!(!travel.pass && travel.margin_pct < 0.0, "{travel:?}");
}

#[test]
fn default_geometry_leaves_the_calibrated_stage_alone_and_a_change_moves_it() {
    let mut session = Session::paper_platform().unwrap();
    let before = session.stage.clone();
    session.apply_geometry_to_stage().unwrap();
    assert_eq!(session.stage, before);

    session.geometry.hinge_l_mm = 4.0;
    session.apply_geometry_to_stage().unwrap();
    let r_new = analyse(&session.geometry).unwrap().report;
    let r_ref = analyse(&Geometry::default()).unwrap().report;
    let expected = before.x.pzt.stroke_um * r_new.travel_x_um / r_ref.travel_x_um;
    assert!((session.stage.x.pzt.stroke_um - expected).abs() < 1e-9);
    assert!(
        session.stage.x.mode.freq_hz < before.x.mode.freq_hz,
        "longer hinges lower the modes"
    );
    // Applying twice does not compound.
    let once = session.stage.clone();
    session.apply_geometry_to_stage().unwrap();
    assert_eq!(session.stage, once);
}

#[test]
fn set_by_name_or_symbol_checks_range() {
    let mut g = Geometry::default();
    g.set_assignment("t=0.8").unwrap();
    g.set_assignment("hinge_l_mm = 4").unwrap();
    assert_eq!((g.hinge_t_mm, g.hinge_l_mm), (0.8, 4.0));
    let e = g.set_assignment("thickness=1").unwrap_err().to_string();
    assert!(
        e.contains("thickness") && e.contains("hinge_t_mm (t)"),
        "{e}"
    );
    let e = g.set_assignment("t=7").unwrap_err().to_string();
    assert!(
        e.contains("hinge_t_mm") && e.contains("0.5") && e.contains("2"),
        "{e}"
    );
    assert!(g.set_assignment("t=abc").is_err());
    assert_eq!(g.hinge_t_mm, 0.8, "a refused value changes nothing");
}

#[test]
fn a_session_with_a_bad_geometry_value_names_the_field() {
    let mut text: serde_json::Value =
        serde_json::from_str(piezo_workbench::session::PAPER_PLATFORM_JSON).unwrap();
    text["geometry"] = serde_json::json!({ "hinge_t_mm": 9.0 });
    let err = Session::from_json(&text.to_string(), std::path::Path::new("bad.json"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("geometry.hinge_t_mm") && err.contains('9'),
        "{err}"
    );
    // A partial geometry fills the rest from the defaults.
    text["geometry"] = serde_json::json!({ "hinge_t_mm": 0.9 });
    let s = Session::from_json(&text.to_string(), std::path::Path::new("ok.json")).unwrap();
    assert_eq!(s.geometry.hinge_t_mm, 0.9);
    assert_eq!(s.geometry.hinge_l_mm, 3.0);
}
