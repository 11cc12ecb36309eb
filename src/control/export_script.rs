//! The designed loop as a script for the tools engineers check controllers in:
//! python-control (`.py`) and MATLAB (`.m`). Each script builds the session's measured
//! plant (the modal model, its delay as a Padé approximant of order 4), discretises it
//! with a zero-order hold at the control rate, builds the feedback path `K_y(z)` of each
//! axis from exactly the difference equations the workbench runs
//! ([`super::export`]'s blocks), and prints the classical and disk margins of the loop
//! broken at the plant input beside the workbench's own prediction.
//!
//! Conventions, stated in every script's header: negative feedback
//! `u = K_r·r − K_y·y`; the loop is broken at the plant input, `L = K_y·G`;
//! `G` in µm/V, `K_y` in V/µm; the plant delay includes the sensor's conversion.

use std::fmt::Write as _;

use super::controller::ControlConfig;
use super::export::{AxisExport, export_axis};
use super::tuning::{LoopMargins, analyse};
use crate::plant::{AxisPlant, PlantModel};
use crate::stage::Axis;

/// Which tool the script is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScriptLanguage {
    /// python-control with numpy.
    PythonControl,
    /// MATLAB with the Control System Toolbox (`diskmargin` needs the Robust Control
    /// Toolbox; the script computes the balanced disk margin itself too).
    Matlab,
}

/// The script for `control` on `plant`.
pub fn script(control: &ControlConfig, plant: &PlantModel, language: ScriptLanguage) -> String {
    let dt = 1.0 / control.control_rate_hz;
    let mut out = String::new();
    let c = match language {
        ScriptLanguage::PythonControl => "#",
        ScriptLanguage::Matlab => "%",
    };
    let _ = writeln!(
        out,
        "{c} piezo-workbench: the {} loop of the session's control section on its measured plant.",
        control.structure.name()
    );
    let _ = writeln!(
        out,
        "{c} Conventions: negative feedback u = K_r*r - K_y*y; the loop is broken at the plant input,\n{c} L = K_y*G (Skogestad & Postlethwaite sec. 2.4); G in um/V, K_y in V/um; control rate {} Hz;\n{c} the plant is the session's modal model, its delay a Pade approximant of order 4, held by a ZOH.\n{c} Disk margin: the balanced one, alpha = 2/max|S - T| (Seiler, Packard & Gahinet 2020).",
        control.control_rate_hz
    );
    match language {
        ScriptLanguage::PythonControl => {
            out.push_str("import numpy as np\nimport control as ct\n\n");
            let _ = writeln!(out, "T = {:?}", dt);
            out.push_str(
                "def section(b, a):\n    return ct.tf(list(b), list(a), T)\n\n\
                 def disk_margin(L):\n    f = np.logspace(-3, np.log10(0.4999 / T), 20000)\n    l = np.array([complex(L(np.exp(2j * np.pi * fi * T))) for fi in f])\n    return 2.0 / np.max(np.abs((1.0 - l) / (1.0 + l)))\n\n",
            );
        }
        ScriptLanguage::Matlab => {
            let _ = writeln!(out, "T = {:?};", dt);
            // Octave keeps tf, c2d and freqresp in its control package, which must be
            // loaded; MATLAB has no pkg and skips the line.
            out.push_str("if exist('OCTAVE_VERSION', 'builtin'), pkg load control; end\n");
            out.push_str("s = tf('s');\nzi = tf([1], [1 0], T);  % z^-1\n\n");
        }
    }
    for (axis, plant) in [(Axis::X, &plant.x), (Axis::Y, &plant.y)] {
        let design = control.design(axis);
        let e = export_axis(axis.name(), &design, dt);
        let predicted = analyse(plant, &design, control.control_rate_hz, 400)
            .figures
            .plant_input;
        axis_block(&mut out, axis.name(), &e, plant, dt, &predicted, language);
    }
    out
}

/// One axis: plant, controller, loop, margins.
fn axis_block(
    out: &mut String,
    name: &str,
    e: &AxisExport,
    plant: &AxisPlant,
    dt_s: f64,
    predicted: &LoopMargins,
    language: ScriptLanguage,
) {
    let py = language == ScriptLanguage::PythonControl;
    let (c, end) = if py { ("#", "") } else { ("%", ";") };
    let _ = writeln!(out, "\n{c} ---- axis {name} ----");
    // The plant: G(s) = D + sum r w^2 / (s^2 + 2 zeta w s + w^2), times the delay.
    let mut g = format!("{:?}", plant.feedthrough_um_per_v);
    for m in &plant.modes {
        let w = 2.0 * std::f64::consts::PI * m.freq_hz;
        if py {
            let _ = write!(
                g,
                " + ct.tf([{:?}], [1.0, {:?}, {:?}])",
                m.residue_um_per_v * w * w,
                2.0 * m.damping_ratio * w,
                w * w
            );
        } else {
            let _ = write!(
                g,
                " + {:?}/(s^2 + {:?}*s + {:?})",
                m.residue_um_per_v * w * w,
                2.0 * m.damping_ratio * w,
                w * w
            );
        }
    }
    let t = &e.tracking;
    if py {
        let _ = writeln!(out, "G_{name} = {g}");
        let _ = writeln!(
            out,
            "num, den = ct.pade({:?}, 4)\nG_{name} = G_{name} * ct.tf(num, den)\nGd_{name} = ct.sample_system(G_{name}, T, 'zoh')",
            plant.delay_s
        );
        let _ = writeln!(
            out,
            "PIy_{name} = {:?} + {:?} * ct.tf([1.0, 0.0], [1.0, -1.0], T) + {:?} * ct.tf([1.0, -1.0], [1.0, {:?}], T)",
            t.kp_v_per_um,
            t.ki_t_v_per_um,
            t.kd_v_s_per_um * (1.0 - t.derivative_pole) / dt_s,
            -t.derivative_pole
        );
    } else {
        let (pade_num, pade_den) = pade_coefficients(plant.delay_s, 4);
        let _ = writeln!(out, "G_{name} = {g};");
        let _ = writeln!(
            out,
            "{c} The delay's Pade approximant of order 4, written out (Octave's control package has no pade).\nnum = [{}]; den = [{}];\nG_{name} = G_{name} * tf(num, den);\nGd_{name} = c2d(G_{name}, T, 'zoh');",
            join_numbers(&pade_num),
            join_numbers(&pade_den)
        );
        let _ = writeln!(
            out,
            "PIy_{name} = {:?} + {:?}/(1 - zi) + {:?}*(1 - zi)/(1 - {:?}*zi);",
            t.kp_v_per_um,
            t.ki_t_v_per_um,
            t.kd_v_s_per_um * (1.0 - t.derivative_pole) / dt_s,
            t.derivative_pole
        );
    }
    let section = |s: &crate::filters::Section| {
        if py {
            format!("section({:?}, {:?})", s.b, s.a)
        } else {
            format!(
                "tf([{:?} {:?} {:?}], [{:?} {:?} {:?}], T)",
                s.b[0], s.b[1], s.b[2], s.a[0], s.a[1], s.a[2]
            )
        }
    };
    let ky = match e.damping.input {
        "w_plus_y" => format!("{} * (PIy_{name} - 1)", section(&e.damping.sections[0])),
        "y" => format!(
            "PIy_{name} - {:?} * {}",
            e.damping.gain,
            section(&e.damping.sections[0])
        ),
        _ => {
            let mut k = format!("PIy_{name}");
            for n in &e.notches {
                let _ = write!(k, " * {}", section(n));
            }
            k
        }
    };
    let _ = writeln!(out, "Ky_{name} = {ky}{end}");
    let _ = writeln!(out, "L_{name} = Ky_{name} * Gd_{name}{end}");
    let _ = writeln!(
        out,
        "{c} The workbench predicts at the plant input: GM {:.2} dB, PM {:.2} deg, Ms {:.2} dB, disk margin {:.4}",
        predicted.gain_margin_db,
        predicted.phase_margin_deg,
        predicted.ms_db,
        predicted.disk_margin
    );
    if py {
        let _ = writeln!(
            out,
            "gm, pm, sm, wpc, wgc, wms = ct.stability_margins(L_{name})\nprint('{name}: GM %.2f dB, PM %.2f deg, Ms %.2f dB, disk margin %.4f (workbench: {:.2} dB, {:.2} deg, {:.2} dB, {:.4})' % (20 * np.log10(gm), pm, -20 * np.log10(sm), disk_margin(L_{name})))",
            predicted.gain_margin_db,
            predicted.phase_margin_deg,
            predicted.ms_db,
            predicted.disk_margin
        );
    } else {
        let _ = writeln!(
            out,
            "f = logspace(-3, log10(0.4999/T), 20000);\nl = squeeze(freqresp(L_{name}, 2*pi*f));\nmag = abs(l); ph = unwrap(angle(l))*180/pi;\n{c} GM: at each crossing of an odd multiple of 180 deg, the gain change that reaches |L| = 1 (the smallest);\n{c} PM: at each gain crossover, the phase's distance from the nearest odd multiple of 180 deg (the smallest).\nk = find(floor((ph(1:end-1) + 180)/360) ~= floor((ph(2:end) + 180)/360));\n[~, i] = min(abs(log10(mag(k + 1)))); Gm_db = -20*log10(mag(k(i) + 1));\nj = find((mag(1:end-1) >= 1) ~= (mag(2:end) >= 1));\nd = mod(ph(j + 1) + 180, 360); Pm = min(min(d, 360 - d));\nMs = max(abs(1./(1 + l)));\nalpha = 2/max(abs((1 - l)./(1 + l)));\nfprintf('{name}: GM %.2f dB, PM %.2f deg, Ms %.2f dB, disk margin %.4f (workbench: {:.2} dB, {:.2} deg, {:.2} dB, {:.4})\\n', Gm_db, Pm, 20*log10(Ms), alpha);\ntry\n    [Gm, Pm] = margin(L_{name});\n    fprintf('{name}: margin(): GM %.2f dB, PM %.2f deg\\n', 20*log10(Gm), Pm);\n    dm = diskmargin(L_{name});\n    fprintf('{name}: diskmargin(): %.4f\\n', dm.DiskMargin);\ncatch\nend",
            predicted.gain_margin_db,
            predicted.phase_margin_deg,
            predicted.ms_db,
            predicted.disk_margin
        );
    }
}

/// The Padé approximant of `e^{−sτ}` of order `n`, numerator and denominator in
/// descending powers of s: `Σ c_k (∓sτ)^k` with `c_k = (2n−k)! n! / ((2n)! k! (n−k)!)`
/// (Franklin, Powell & Emami-Naeini, *Feedback Control of Dynamic Systems*, §5.6.3).
fn pade_coefficients(tau_s: f64, n: usize) -> (Vec<f64>, Vec<f64>) {
    let fact = |m: usize| (1..=m).map(|i| i as f64).product::<f64>();
    let c = |k: usize| fact(2 * n - k) * fact(n) / (fact(2 * n) * fact(k) * fact(n - k));
    let num = (0..=n)
        .rev()
        .map(|k| c(k) * (-tau_s).powi(k as i32))
        .collect();
    let den = (0..=n).rev().map(|k| c(k) * tau_s.powi(k as i32)).collect();
    (num, den)
}

/// Numbers separated by spaces, each to full precision.
fn join_numbers(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x:?}"))
        .collect::<Vec<_>>()
        .join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The written-out Padé approximant is e^{−sτ}'s to many digits well inside its band,
    /// and its order-1 case is the textbook (1 − sτ/2)/(1 + sτ/2).
    #[test]
    fn the_pade_coefficients_approximate_the_delay() {
        let (n1, d1) = pade_coefficients(2.0, 1);
        assert_eq!((n1, d1), (vec![-1.0, 1.0], vec![1.0, 1.0]));
        let tau = 46e-6;
        let (num, den) = pade_coefficients(tau, 4);
        let w = 2.0 * std::f64::consts::PI * 1000.0;
        let poly = |c: &[f64]| {
            c.iter().fold(nalgebra::Complex::new(0.0, 0.0), |acc, &k| {
                acc * nalgebra::Complex::new(0.0, w) + k
            })
        };
        let h = poly(&num) / poly(&den);
        let exact = nalgebra::Complex::new(0.0, -w * tau).exp();
        assert!((h - exact).norm() < 1e-12, "{h} against {exact}");
    }

    /// Both scripts state their conventions, build both axes' plant, controller and
    /// loop, and carry the workbench's own prediction to compare with.
    #[test]
    fn the_scripts_state_their_conventions_and_build_both_loops() {
        let s = crate::session::Session::paper_platform().unwrap();
        let plant = s.plant.as_ref().unwrap();
        let design = s.control.design(Axis::X);
        let predicted = analyse(&plant.x, &design, s.control.control_rate_hz, 400)
            .figures
            .plant_input;
        for (language, margin_call) in [
            (ScriptLanguage::PythonControl, "ct.stability_margins(L_x)"),
            (ScriptLanguage::Matlab, "margin(L_x)"),
        ] {
            let text = script(&s.control, plant, language);
            assert!(text.contains("u = K_r*r - K_y*y"), "{text}");
            assert!(text.contains("L = K_y*G"), "{text}");
            assert!(text.contains("control rate 10000 Hz"), "{text}");
            for name in ["x", "y"] {
                for part in ["Gd_", "PIy_", "Ky_", "L_"] {
                    assert!(text.contains(&format!("{part}{name} =")), "{part}{name}");
                }
            }
            assert!(text.contains(margin_call), "{text}");
            assert!(
                text.contains(&format!(
                    "GM {:.2} dB, PM {:.2} deg",
                    predicted.gain_margin_db, predicted.phase_margin_deg
                )),
                "{text}"
            );
        }
    }
}
