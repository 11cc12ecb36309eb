//! The sweep importer: what it refuses (each with the file, line and column), and what
//! it reads.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use piezo_workbench::stage::Axis;
use piezo_workbench::sweep::{ColumnMap, ImportOptions, Sweep, SweepError, import, import_reader};

fn read(bytes: &[u8]) -> Result<Sweep, SweepError> {
    import_reader(bytes, Path::new("sweep.csv"), &ImportOptions::default())
}

fn read_mapped(bytes: &[u8], map: &str) -> Result<Sweep, SweepError> {
    let options = ImportOptions {
        columns: Some(ColumnMap::parse(map).unwrap()),
    };
    import_reader(bytes, Path::new("sweep.csv"), &options)
}

fn message(r: Result<Sweep, SweepError>) -> String {
    r.unwrap_err().to_string()
}

#[test]
fn an_empty_file_is_refused() {
    let m = message(read(b""));
    assert!(m.starts_with("sweep.csv: the file is empty"), "{m}");
    assert!(message(read(b"\n\n  \n")).contains("empty"));
}

#[test]
fn a_header_only_is_refused() {
    let m = message(read(b"time_s,voltage_V,displacement_um\n"));
    assert_eq!(m, "sweep.csv: only a header, no data rows");
}

#[test]
fn a_text_cell_is_refused_with_line_and_column() {
    let m = message(read(b"t_s,u_v,x_um\n0,1,2\n0.1,one,2\n"));
    assert_eq!(
        m,
        "sweep.csv:3: column 2 (\"u_v\") is \"one\": expected a finite number"
    );
}

#[test]
fn a_short_row_is_refused() {
    let m = message(read(b"t_s,u_v,x_um\n0,1,2\n0.1,2\n"));
    assert_eq!(m, "sweep.csv:3: row has 2 cells, expected 3");
}

#[test]
fn nan_and_infinity_are_refused_never_zeroed() {
    let m = message(read(b"t_s,u_v,x_um\n0,1,2\n0.1,2,NaN\n"));
    assert!(
        m.contains("sweep.csv:3: column 3") && m.contains("\"NaN\""),
        "{m}"
    );
    let m = message(read(b"t_s,u_v,x_um\n0,1,inf\n"));
    assert!(m.contains("sweep.csv:2: column 3"), "{m}");
    let m = message(read(b"t_s,u_v,x_um\n0,,2\n"));
    assert!(
        m.contains("sweep.csv:2: column 2") && m.contains("\"\""),
        "{m}"
    );
}

#[test]
fn time_going_backwards_is_refused() {
    let m = message(read(b"t_s,u_v,x_um\n0,1,2\n0.2,1,2\n0.1,1,2\n"));
    assert!(
        m.starts_with("sweep.csv:4: column 1 (time) is 0.1 s, not after the previous row's 0.2 s"),
        "{m}"
    );
    assert!(message(read(b"t_s,u_v,x_um\n0,1,2\n0,1,2\n")).contains("sweep.csv:3"));
}

#[test]
fn a_missing_voltage_column_is_refused_naming_what_was_found() {
    let m = message(read(b"time_s,displacement_um\n0,1\n"));
    assert!(m.starts_with("sweep.csv:1: no voltage column"), "{m}");
    assert!(m.contains("\"time_s\"") && m.contains("voltage_V"), "{m}");
}

#[test]
fn binary_junk_is_refused() {
    let junk: Vec<u8> = (0..2048u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    let err = read(&junk).unwrap_err();
    assert!(
        matches!(
            err,
            SweepError::NotText { .. }
                | SweepError::Missing { .. }
                | SweepError::NoHeader { .. }
                | SweepError::Csv { .. }
        ),
        "{err:?}"
    );
    let m = err.to_string();
    assert!(m.starts_with("sweep.csv"), "{m}");
    let m = message(read(b"\x00\x01\x02\xff\xfe,\x00\n\x01,\x02\n"));
    assert!(m.starts_with("sweep.csv:1"), "{m}");
}

#[test]
fn bom_and_crlf_load() {
    let s =
        read(b"\xEF\xBB\xBFTime [s],Voltage (V),Displacement (um)\r\n0,0,0.5\r\n0.001,1.5,1.0\r\n")
            .unwrap();
    assert_eq!(s.t_s.as_deref(), Some(&[0.0, 0.001][..]));
    let x = s.axis(Axis::X).unwrap();
    assert_eq!(x.voltage_v, vec![0.0, 1.5]);
    assert_eq!(x.displacement_um, vec![0.5, 1.0]);
}

#[test]
fn semicolons_with_decimal_commas_load() {
    let s = read(b"t_ms;u_V;x_nm\n0;0,5;100\n1;1,5;250,5\n").unwrap();
    assert_eq!(s.t_s.as_deref(), Some(&[0.0, 0.001][..]));
    let x = s.x.unwrap();
    assert_eq!(x.voltage_v, vec![0.5, 1.5]);
    assert!((x.displacement_um[1] - 0.2505).abs() < 1e-15);
}

#[test]
fn tabs_and_trailing_blank_lines_load() {
    let s = read(b"time\tvoltage_V\tposition_um\n0\t1\t2\n1\t2\t3\n\n\n").unwrap();
    assert_eq!(s.len(), 2);
}

#[test]
fn no_header_with_an_explicit_mapping_loads_in_any_column_order() {
    let s = read_mapped(b"9,0.0,5.5,1.0\n9,0.1,6.5,2.0\n", "t=2,u=4,x=3").unwrap();
    assert_eq!(s.t_s.unwrap(), vec![0.0, 0.1]);
    let x = s.x.unwrap();
    assert_eq!(x.voltage_v, vec![1.0, 2.0]);
    assert_eq!(x.displacement_um, vec![5.5, 6.5]);
    let s = read_mapped(b"1,2000\n2,3000\n", "u=1,x=2:nm").unwrap();
    assert_eq!(s.x.unwrap().displacement_um, vec![2.0, 3.0]);
}

#[test]
fn no_header_without_a_mapping_asks_for_one() {
    let m = message(read(b"0,1,2\n1,2,3\n"));
    assert!(
        m.contains("no header line") && m.contains("--columns"),
        "{m}"
    );
}

#[test]
fn a_mapped_column_past_the_row_is_refused() {
    let m = message(read_mapped(b"1,2\n", "u=1,x=3"));
    assert!(m.contains("column 3") && m.contains("2 cells"), "{m}");
}

#[test]
fn units_convert_to_seconds_volts_and_micrometres() {
    let s =
        read("Displacement [mm],Zeit [ms],U [mV]\n0.001,0,500\n0.002,2,1500\n".as_bytes()).unwrap();
    let x = s.x.unwrap();
    assert_eq!(x.displacement_um, vec![1.0, 2.0]);
    assert_eq!(x.voltage_v, vec![0.5, 1.5]);
    assert_eq!(s.t_s.unwrap(), vec![0.0, 0.002]);
    let s = read("t [µs],u_V,d [μm]\n0,1,2\n5,1,2\n".as_bytes()).unwrap();
    let t = s.t_s.unwrap();
    assert!((t[1] - 5e-6).abs() < 1e-20, "{t:?}");
}

#[test]
fn two_axis_files_load_both_axes() {
    let s = read(b"t_s,x_um,y_um,x_v,y_v\n0,1,2,10,20\n0.1,3,4,30,40\n").unwrap();
    assert_eq!(s.x.as_ref().unwrap().voltage_v, vec![10.0, 30.0]);
    assert_eq!(s.y.as_ref().unwrap().displacement_um, vec![2.0, 4.0]);
    let s = read(b"Time [s],Ux [V],Uy [V],Disp X [um],Disp Y [um]\n0,1,2,3,4\n").unwrap();
    assert_eq!(s.y.unwrap().voltage_v, vec![2.0]);
}

#[test]
fn an_undecidable_header_lists_the_candidates() {
    let m = message(read(b"t_s,voltage_V,drive_V,x_um\n0,1,2,3\n"));
    assert!(m.contains("cannot tell which column"), "{m}");
    assert!(
        m.contains("column 2") && m.contains("column 3") && m.contains("--columns"),
        "{m}"
    );
}

#[test]
fn a_voltage_without_its_displacement_is_refused() {
    let m = message(read(b"t_s,x_v,y_v,x_um\n0,1,2,3\n"));
    assert!(
        m.contains("Y has a voltage column but no displacement column"),
        "{m}"
    );
}

#[test]
fn a_missing_file_names_the_path() {
    let m = import(Path::new("/no/such/sweep.csv"), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(m.starts_with("/no/such/sweep.csv:"), "{m}");
}

#[test]
fn a_long_file_streams() {
    let mut text = String::from("t_s,u_v,x_um\n");
    for i in 0..300_000 {
        use std::fmt::Write;
        let _ = writeln!(
            text,
            "{},{},{}",
            i as f64 * 1e-4,
            (i % 1000) as f64 * 0.1,
            (i % 1000) as f64 * 0.036
        );
    }
    let s = read(text.as_bytes()).unwrap();
    assert_eq!(s.len(), 300_000);
}
