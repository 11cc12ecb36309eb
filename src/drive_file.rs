//! Voltage waveforms in, measured positions out, as CSV (for `simulate`).
//!
//! The input has a header naming its columns: `x_v` and `y_v` (case-insensitive; a
//! missing one means 0 V on that axis, but at least one must be present) and
//! optionally `t_s`. Without `t_s` each row is one stage sample. With `t_s` (strictly
//! increasing, starting at or after 0) each row's voltages hold until the next row's
//! time, and the stage runs from 0 to the last time on its own sample grid. Every bad
//! cell is an error naming the file, line and column; nothing becomes a silent zero.

use std::path::{Path, PathBuf};

use crate::atomic_file;
use crate::stage::Measurement;

/// A drive waveform for both axes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Drive {
    /// Row times, s, if the file had them.
    pub t_s: Option<Vec<f64>>,
    /// X voltages, V.
    pub x_v: Vec<f64>,
    /// Y voltages, V.
    pub y_v: Vec<f64>,
}

/// Why a drive file could not be read or a positions file written.
#[derive(Debug, thiserror::Error)]
pub enum DriveFileError {
    /// The file could not be opened, read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
    /// The CSV structure is broken (for example a row with too few cells).
    #[error("{path}:{line}: {message}")]
    Csv {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// What is wrong.
        message: String,
    },
    /// The header names no voltage column.
    #[error(
        "{path}:1: no voltage column: expected a header with `x_v` and/or `y_v` (and optionally `t_s`), found {found:?}"
    )]
    NoVoltageColumn {
        /// The file.
        path: PathBuf,
        /// The header cells.
        found: Vec<String>,
    },
    /// A cell is not a finite number.
    #[error("{path}:{line}: column `{column}` is {value:?}, expected a finite number")]
    BadCell {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// Column name.
        column: String,
        /// The cell as written.
        value: String,
    },
    /// Time does not increase.
    #[error("{path}:{line}: `t_s` = {value} does not increase (previous row: {previous})")]
    TimeNotIncreasing {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// This row's time.
        value: f64,
        /// The previous row's time.
        previous: f64,
    },
    /// No data rows.
    #[error("{path}: no data rows after the header")]
    Empty {
        /// The file.
        path: PathBuf,
    },
}

impl Drive {
    /// Reads a drive file.
    pub fn read(path: &Path) -> Result<Self, DriveFileError> {
        let p = || path.to_owned();
        let mut reader = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .from_path(path)
            .map_err(|e| csv_error(path, e))?;
        let headers: Vec<String> = reader
            .headers()
            .map_err(|e| csv_error(path, e))?
            .iter()
            .map(|h| h.trim_start_matches('\u{feff}').to_ascii_lowercase())
            .collect();
        let find = |name: &str| headers.iter().position(|h| h == name);
        let (ti, yi) = (find("t_s"), find("y_v"));
        // A one-axis file may call its voltage `u_v` or `voltage_v`.
        let xi = find("x_v")
            .or_else(|| find("u_v"))
            .or_else(|| find("voltage_v"));
        if xi.is_none() && yi.is_none() {
            return Err(DriveFileError::NoVoltageColumn {
                path: p(),
                found: headers,
            });
        }
        let mut drive = Drive {
            t_s: ti.map(|_| Vec::new()),
            ..Drive::default()
        };
        let mut record = csv::StringRecord::new();
        loop {
            match reader.read_record(&mut record) {
                Ok(false) => break,
                Ok(true) => {}
                Err(e) => return Err(csv_error(path, e)),
            }
            let line = record.position().map_or(0, |pos| pos.line());
            let cell = |idx: Option<usize>, name: &str| -> Result<f64, DriveFileError> {
                let Some(i) = idx else { return Ok(0.0) };
                let raw = record.get(i).unwrap_or("");
                match raw.parse::<f64>() {
                    Ok(v) if v.is_finite() => Ok(v),
                    _ => Err(DriveFileError::BadCell {
                        path: p(),
                        line,
                        column: name.to_owned(),
                        value: raw.to_owned(),
                    }),
                }
            };
            let x = cell(xi, "x_v")?;
            let y = cell(yi, "y_v")?;
            if let Some(times) = drive.t_s.as_mut() {
                let t = cell(ti, "t_s")?;
                let previous = times.last().copied().unwrap_or(f64::NEG_INFINITY);
                if t <= previous || t < 0.0 {
                    return Err(DriveFileError::TimeNotIncreasing {
                        path: p(),
                        line,
                        value: t,
                        previous,
                    });
                }
                times.push(t);
            }
            drive.x_v.push(x);
            drive.y_v.push(y);
        }
        if drive.x_v.is_empty() {
            return Err(DriveFileError::Empty { path: p() });
        }
        Ok(drive)
    }

    /// The voltages on the stage's sample grid: as-is without times, else each row held
    /// (zero-order) until the next row's time, from t = 0 to the last row's time.
    pub fn resampled(&self, sample_rate_hz: f64) -> (Vec<f64>, Vec<f64>) {
        let Some(times) = &self.t_s else {
            return (self.x_v.clone(), self.y_v.clone());
        };
        let t_end = times.last().copied().unwrap_or(0.0);
        let n = (t_end * sample_rate_hz).floor() as usize + 1;
        let mut x = Vec::with_capacity(n);
        let mut y = Vec::with_capacity(n);
        let mut row = 0;
        for i in 0..n {
            let t = i as f64 / sample_rate_hz;
            while row + 1 < times.len() && times[row + 1] <= t {
                row += 1;
            }
            // Before the first row's time, hold the first row's values.
            x.push(self.x_v[row]);
            y.push(self.y_v[row]);
        }
        (x, y)
    }
}

/// Writes `t_s,x_v,y_v,x_um,y_um` atomically.
pub fn write_positions(
    path: &Path,
    x_v: &[f64],
    y_v: &[f64],
    m: &Measurement,
) -> Result<(), DriveFileError> {
    let mut text = String::with_capacity(64 * m.len() + 32);
    text.push_str("t_s,x_v,y_v,x_um,y_um\n");
    for i in 0..m.len() {
        use std::fmt::Write as _;
        let _ = writeln!(
            text,
            "{},{},{},{},{}",
            m.t_s[i], x_v[i], y_v[i], m.x_um[i], m.y_um[i]
        );
    }
    atomic_file::write(path, text.as_bytes()).map_err(|error| DriveFileError::Io {
        path: path.to_owned(),
        error,
    })
}

fn csv_error(path: &Path, e: csv::Error) -> DriveFileError {
    let line = e.position().map_or(0, |p| p.line());
    match e.into_kind() {
        csv::ErrorKind::Io(error) => DriveFileError::Io {
            path: path.to_owned(),
            error,
        },
        kind => DriveFileError::Csv {
            path: path.to_owned(),
            line,
            message: match kind {
                csv::ErrorKind::UnequalLengths {
                    expected_len, len, ..
                } => {
                    format!("row has {len} cells, expected {expected_len} like the header")
                }
                csv::ErrorKind::Utf8 { .. } => "not UTF-8 text".into(),
                other => format!("{other:?}"),
            },
        },
    }
}
