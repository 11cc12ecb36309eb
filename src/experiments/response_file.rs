//! A measured frequency response as files other tools read: CSV with magnitude, phase and
//! the complex gain per path, and a Touchstone 2-port (`.s2p`) of the drive-to-sensor
//! gains, as network-analyser software exchanges them.

use std::fmt::Write as _;
use std::path::Path;

use super::sweep::{FrequencyResponse, SweepResult};

/// The four drive-to-sensor paths, as (name, driven axis's response, cross path).
fn paths(r: &SweepResult) -> [(&'static str, &FrequencyResponse, bool); 4] {
    [
        ("x_to_x", &r.x, false),
        ("x_to_y", &r.x, true),
        ("y_to_y", &r.y, false),
        ("y_to_x", &r.y, true),
    ]
}

/// (|H| µm/V, ∠H degrees) of point `i` of a path.
fn point(f: &FrequencyResponse, cross: bool, i: usize) -> (f64, f64) {
    if cross {
        (f.cross_magnitude_um_per_v[i], f.cross_phase_deg[i])
    } else {
        (f.magnitude_um_per_v[i], f.phase_deg[i])
    }
}

/// The CSV text: one row per measured point and path,
/// `path,freq_hz,mag_db,phase_deg,re,im` (dB re 1 µm/V; re, im in µm/V).
pub fn csv(r: &SweepResult) -> String {
    let mut out = String::from(
        "# piezo-workbench stepped-sine sweep: drive voltage -> measured position, per path (x_to_y: X driven, Y's sensor); mag_db in dB re 1 um/V; re, im in um/V\npath,freq_hz,mag_db,phase_deg,re,im\n",
    );
    for (name, f, cross) in paths(r) {
        for i in 0..f.freq_hz.len() {
            let (m, p) = point(f, cross, i);
            let (re, im) = (m * p.to_radians().cos(), m * p.to_radians().sin());
            let _ = writeln!(
                out,
                "{name},{:?},{:?},{:?},{:?},{:?}",
                f.freq_hz[i],
                20.0 * m.log10(),
                p,
                re,
                im
            );
        }
    }
    out
}

/// The Touchstone 1.0 2-port text: port 1 is X, port 2 is Y; "S"ij is the gain from the
/// drive of port j to the sensor of port i, µm/V, as magnitude and angle. These are
/// transfer functions, not scattering parameters (the header says so); only the
/// frequencies both axes were measured at are written, since a 2-port line needs all
/// four paths.
pub fn touchstone(r: &SweepResult) -> String {
    let mut out = String::from(
        "! piezo-workbench stepped-sine sweep as a 2-port: port 1 = X, port 2 = Y.\n\
         ! Sij = drive of port j (V) -> sensor of port i (um), magnitude in um/V and angle in degrees.\n\
         ! These are drive-to-sensor transfer functions, not scattering parameters; R is nominal.\n\
         ! Only the frequencies measured on both axes are listed.\n\
         # HZ S MA R 1\n",
    );
    // A frequency both the coarse grid and a zoom measured is written once (the first
    // measurement): Touchstone's frequencies increase strictly.
    let mut last = f64::NEG_INFINITY;
    for (i, &f) in r.x.freq_hz.iter().enumerate() {
        if f <= last {
            continue;
        }
        let Some(j) = r.y.freq_hz.iter().position(|&g| g == f) else {
            continue;
        };
        last = f;
        let s11 = point(&r.x, false, i);
        let s21 = point(&r.x, true, i);
        let s12 = point(&r.y, true, j);
        let s22 = point(&r.y, false, j);
        let _ = writeln!(
            out,
            "{f:?} {:?} {:?} {:?} {:?} {:?} {:?} {:?} {:?}",
            s11.0, s11.1, s21.0, s21.1, s12.0, s12.1, s22.0, s22.1
        );
    }
    out
}

/// Writes `r` to `path` as Touchstone (`.s2p`) or CSV (anything else), atomically.
pub fn write(path: &Path, r: &SweepResult) -> std::io::Result<()> {
    let is_s2p = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("s2p"));
    let text = if is_s2p { touchstone(r) } else { csv(r) };
    crate::atomic_file::write(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiments::sweep::Coupling;

    fn response(own: f64, cross: f64) -> FrequencyResponse {
        FrequencyResponse {
            freq_hz: vec![1.0, 10.0, 100.0],
            magnitude_um_per_v: vec![own, own, 0.1 * own],
            phase_deg: vec![0.0, -10.0, -170.0],
            cross_magnitude_um_per_v: vec![cross, cross, cross],
            cross_phase_deg: vec![180.0, 170.0, 90.0],
        }
    }

    fn result() -> SweepResult {
        SweepResult {
            modes_hz: Vec::new(),
            peaks: Vec::new(),
            plant: crate::session::Session::paper_platform()
                .unwrap()
                .plant
                .unwrap(),
            coupling: Coupling {
                x_to_y_pct: 2.0,
                y_to_x_pct: 1.0,
            },
            x: response(0.3, 0.006),
            y: response(0.25, 0.003),
        }
    }

    /// Every point of every path is a row, its dB, phase and complex gain agreeing; the
    /// Touchstone file has one line of eight numbers per frequency, in S11 S21 S12 S22
    /// order, and the extension picks it.
    #[test]
    fn both_files_carry_every_path() {
        let r = result();
        let text = csv(&r);
        let rows: Vec<Vec<&str>> = text
            .lines()
            .filter(|l| !l.starts_with('#'))
            .skip(1)
            .map(|l| l.split(',').collect())
            .collect();
        assert_eq!(rows.len(), 12);
        let y_to_x: Vec<&Vec<&str>> = rows.iter().filter(|r| r[0] == "y_to_x").collect();
        assert_eq!(y_to_x.len(), 3);
        let num = |s: &str| s.parse::<f64>().unwrap();
        let r1 = y_to_x[1];
        assert_eq!(num(r1[1]), 10.0);
        assert!((num(r1[2]) - 20.0 * 0.003f64.log10()).abs() < 1e-12);
        assert!((num(r1[4]) - 0.003 * 170f64.to_radians().cos()).abs() < 1e-15);
        assert!((num(r1[5]) - 0.003 * 170f64.to_radians().sin()).abs() < 1e-15);
        let s2p = touchstone(&r);
        let lines: Vec<Vec<f64>> = s2p
            .lines()
            .filter(|l| !l.starts_with('!') && !l.starts_with('#'))
            .map(|l| l.split_whitespace().map(num).collect())
            .collect();
        assert_eq!(lines.len(), 3);
        // At 100 Hz: S11 = X own, S21 = X → Y, S12 = Y → X, S22 = Y own.
        assert_eq!(
            lines[2],
            vec![100.0, 0.03, -170.0, 0.006, 90.0, 0.003, 90.0, 0.025, -170.0]
        );
        assert!(s2p.contains("# HZ S MA R 1"));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("plant.S2P");
        write(&path, &r).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), s2p);
        let path = dir.path().join("plant.csv");
        write(&path, &r).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), text);
    }

    /// A frequency measured twice (a coarse point a zoom lands on, as the real sweep
    /// does at 355 and 421 Hz) is one Touchstone line: readers such as scikit-rf want
    /// strictly increasing frequencies. The CSV keeps both measurements.
    #[test]
    fn a_frequency_measured_twice_is_one_touchstone_line() {
        let mut r = result();
        for f in [&mut r.x, &mut r.y] {
            f.freq_hz.insert(2, 10.0);
            f.magnitude_um_per_v.insert(2, 0.2);
            f.phase_deg.insert(2, -12.0);
            f.cross_magnitude_um_per_v.insert(2, 0.001);
            f.cross_phase_deg.insert(2, 160.0);
        }
        let freqs: Vec<f64> = touchstone(&r)
            .lines()
            .filter(|l| !l.starts_with('!') && !l.starts_with('#'))
            .map(|l| l.split_whitespace().next().unwrap().parse().unwrap())
            .collect();
        assert_eq!(freqs, [1.0, 10.0, 100.0]);
        assert_eq!(
            csv(&r)
                .lines()
                .filter(|l| l.starts_with("x_to_x,10.0,"))
                .count(),
            2
        );
    }
}
