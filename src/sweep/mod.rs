//! Recorded sweeps: voltage and displacement records from a stage, read from CSV.
//!
//! The importer finds the time, voltage and displacement columns by their header names
//! and units, in any order — `Time [s]`, `t_ms`, `voltage_V`, `U_x (V)`,
//! `Displacement (um)`, `y_nm`, … — or takes an explicit 1-based mapping for files
//! without a header (`t=2,u=4,x=3`; units then default to s, V and µm, or are given as
//! `x=3:nm`). It handles comma, semicolon or tab separators (sniffed from the first
//! line; a semicolon file may use decimal commas), a UTF-8 byte-order mark, CRLF line
//! ends and trailing blank lines, and files with both axes (a voltage and a
//! displacement column for each of X and Y). Values are converted to s, V and µm.
//!
//! It never guesses silently: every error names the file, the line and the column and
//! says what was expected; a bad cell (text, NaN, ∞, an empty cell) is an error, never
//! a zero; time must increase. When the header does not settle which column is which
//! (two candidates for one role), the error lists the candidates so the user (or the
//! GUI's mapping dialog) can give an explicit mapping. Rows are read one at a time, so
//! a file of several million rows streams with memory for the parsed numbers only.

use std::fmt;
use std::io::Read;
use std::path::{Path, PathBuf};

use crate::stage::Axis;

mod columns;
pub use columns::{ColumnMap, MappingError, Role};
use columns::{map_from_header, role_names};
mod import;
pub use import::{import, import_reader, write};
mod units;
pub use units::{Quantity, Unit};

/// One recorded axis: the drive voltage and the measured displacement.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AxisRecord {
    /// Drive voltage, V.
    pub voltage_v: Vec<f64>,
    /// Measured displacement, µm.
    pub displacement_um: Vec<f64>,
}

/// A recorded sweep, in s, V and µm.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Sweep {
    /// Sample times, s, strictly increasing (absent if the file had no time column).
    pub t_s: Option<Vec<f64>>,
    /// The X record (or the only axis of a one-axis file).
    pub x: Option<AxisRecord>,
    /// The Y record.
    pub y: Option<AxisRecord>,
}

impl Sweep {
    /// The record of `axis`, if the file had it.
    pub fn axis(&self, axis: Axis) -> Option<&AxisRecord> {
        match axis {
            Axis::X => self.x.as_ref(),
            Axis::Y => self.y.as_ref(),
        }
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.x
            .as_ref()
            .or(self.y.as_ref())
            .map_or(0, |a| a.voltage_v.len())
    }

    /// Whether the sweep has no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// How to read a sweep file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImportOptions {
    /// An explicit mapping; without one the header decides.
    pub columns: Option<ColumnMap>,
}

/// Why a sweep could not be imported. Every variant names the file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SweepError {
    /// The file could not be opened or read.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        message: String,
    },
    /// No rows at all.
    #[error("{path}: the file is empty: expected a header line and data rows")]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// A header but no data.
    #[error("{path}: only a header, no data rows")]
    HeaderOnly {
        /// The file.
        path: PathBuf,
    },
    /// The file is not text.
    #[error("{path}:{line}: not UTF-8 text (is this a binary file?)")]
    NotText {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
    },
    /// The first line is numbers and no mapping was given.
    #[error("{path}:1: no header line: name the columns with --columns, e.g. t=1,u=2,x=3")]
    NoHeader {
        /// The file.
        path: PathBuf,
    },
    /// A role has no column.
    #[error(
        "{path}:1: no {role} column: found {found}; name it in the header (e.g. `{example}`) or map it with --columns"
    )]
    Missing {
        /// The file.
        path: PathBuf,
        /// The missing role.
        role: String,
        /// The header as read.
        found: String,
        /// A header name that would be recognised.
        example: &'static str,
    },
    /// Several columns could play one role.
    #[error(
        "{path}:1: cannot tell which column is the {role}: {candidates}; map it with --columns"
    )]
    Ambiguous {
        /// The file.
        path: PathBuf,
        /// The role.
        role: String,
        /// The candidate columns.
        candidates: String,
    },
    /// A mapped column does not exist.
    #[error(
        "{path}:{line}: the mapping names column {column} ({role}) but the row has {cells} cells"
    )]
    NoSuchColumn {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// 1-based column.
        column: usize,
        /// The role.
        role: String,
        /// Cells in the row.
        cells: usize,
    },
    /// A row has fewer or more cells than the header.
    #[error("{path}:{line}: row has {cells} cells, expected {expected}")]
    RowLength {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// Cells found.
        cells: usize,
        /// Cells expected.
        expected: usize,
    },
    /// A cell is not a finite number.
    #[error("{path}:{line}: column {column} ({name}) is {value:?}: expected a finite number")]
    BadCell {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// 1-based column.
        column: usize,
        /// The column's header (or role).
        name: String,
        /// The cell as written.
        value: String,
    },
    /// Time does not increase.
    #[error(
        "{path}:{line}: column {column} (time) is {value} s, not after the previous row's {previous} s: expected increasing time"
    )]
    TimeNotIncreasing {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// 1-based column.
        column: usize,
        /// This row's time, s.
        value: f64,
        /// The previous row's time, s.
        previous: f64,
    },
    /// The CSV structure is broken in another way.
    #[error("{path}:{line}: {message}")]
    Csv {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// What is wrong.
        message: String,
    },
    /// A voltage column without its displacement (or the reverse).
    #[error("{path}:1: {axis} has a {have} column but no {missing} column")]
    HalfAxis {
        /// The file.
        path: PathBuf,
        /// The axis.
        axis: String,
        /// The column found.
        have: &'static str,
        /// The column missing.
        missing: &'static str,
    },
}

#[cfg(test)]
mod tests {
    use super::columns::read_header;
    use super::*;

    #[test]
    fn header_cells_are_read_by_name_and_unit() {
        let q = |s: &str| read_header(s);
        assert_eq!(q("Time [s]").quantity, Some(Quantity::Time));
        assert_eq!(q("t_ms").unit.map(|u| u.to_base), Some(1e-3));
        assert_eq!(q("voltage_V").quantity, Some(Quantity::Voltage));
        assert_eq!(
            q("Displacement (um)").quantity,
            Some(Quantity::Displacement)
        );
        assert_eq!(q("Displacement (µm)").unit.map(|u| u.to_base), Some(1.0));
        assert_eq!(q("y_nm").axis, Some(Axis::Y));
        assert_eq!(q("y_nm").quantity, Some(Quantity::Displacement));
        assert_eq!(q("x_v").quantity, Some(Quantity::Voltage));
        assert_eq!(q("U_x (V)").axis, Some(Axis::X));
        assert_eq!(q("Disp Y [mm]").unit.map(|u| u.to_base), Some(1e3));
        assert_eq!(q("voltage [um]").quantity, None);
        assert_eq!(q("comment").quantity, None);
    }

    #[test]
    fn column_maps_parse_and_refuse_nonsense() {
        let m = ColumnMap::parse("t=2,u=4,x=3:nm").unwrap();
        assert_eq!(m.columns.len(), 3);
        assert_eq!(m.columns[2].1, 2);
        assert_eq!(m.columns[2].2.to_base, 1e-3);
        assert!(
            ColumnMap::parse("t=0")
                .unwrap_err()
                .to_string()
                .contains("start at 1")
        );
        assert!(
            ColumnMap::parse("q=1")
                .unwrap_err()
                .to_string()
                .contains("unknown column key")
        );
        assert!(
            ColumnMap::parse("u=1,x=1")
                .unwrap_err()
                .to_string()
                .contains("mapped to both")
        );
        assert!(
            ColumnMap::parse("u=1:nm")
                .unwrap_err()
                .to_string()
                .contains("not a unit")
        );
    }
}
