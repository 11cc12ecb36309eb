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

/// The physical quantity of a column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantity {
    /// Time.
    Time,
    /// Drive voltage.
    Voltage,
    /// Measured displacement.
    Displacement,
}

/// A column's unit, with its factor to the workbench's units (s, V, µm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Unit {
    /// The quantity the unit measures.
    pub quantity: Quantity,
    /// Multiply a value in this unit by this to get s, V or µm.
    pub to_base: f64,
    /// How the unit is written.
    pub symbol: &'static str,
}

const UNITS: &[(&str, Quantity, f64)] = &[
    ("s", Quantity::Time, 1.0),
    ("sec", Quantity::Time, 1.0),
    ("ms", Quantity::Time, 1e-3),
    ("us", Quantity::Time, 1e-6),
    ("µs", Quantity::Time, 1e-6),
    ("μs", Quantity::Time, 1e-6),
    ("v", Quantity::Voltage, 1.0),
    ("volt", Quantity::Voltage, 1.0),
    ("volts", Quantity::Voltage, 1.0),
    ("mv", Quantity::Voltage, 1e-3),
    ("um", Quantity::Displacement, 1.0),
    ("µm", Quantity::Displacement, 1.0),
    ("μm", Quantity::Displacement, 1.0),
    ("micron", Quantity::Displacement, 1.0),
    ("microns", Quantity::Displacement, 1.0),
    ("nm", Quantity::Displacement, 1e-3),
    ("mm", Quantity::Displacement, 1e3),
    ("m", Quantity::Displacement, 1e6),
];

impl Unit {
    /// Looks up a unit symbol (case-insensitive; `um`, `µm` and `μm` are all microns).
    pub fn parse(symbol: &str) -> Option<Unit> {
        let lower = symbol.trim().to_lowercase();
        UNITS
            .iter()
            .find(|(s, _, _)| *s == lower)
            .map(|&(s, quantity, to_base)| Unit {
                quantity,
                to_base,
                symbol: s,
            })
    }

    fn default_for(quantity: Quantity) -> Unit {
        let symbol = match quantity {
            Quantity::Time => "s",
            Quantity::Voltage => "v",
            Quantity::Displacement => "um",
        };
        Unit {
            quantity,
            to_base: 1.0,
            symbol,
        }
    }
}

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

/// The role a column plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// Time.
    Time,
    /// Voltage of an axis.
    Voltage(Axis),
    /// Displacement of an axis.
    Displacement(Axis),
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Role::Time => write!(f, "time"),
            Role::Voltage(a) => write!(f, "{} voltage", a.name().to_uppercase()),
            Role::Displacement(a) => write!(f, "{} displacement", a.name().to_uppercase()),
        }
    }
}

/// An explicit column mapping: 1-based column numbers, each with its unit.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ColumnMap {
    /// (role, 0-based column, unit) for each mapped column.
    pub columns: Vec<(Role, usize, Unit)>,
}

impl ColumnMap {
    /// Parses `t=2,u=4,x=3` (single axis) or `t=1,ux=2,x=3,uy=4,y=5` (two axes), each
    /// number optionally followed by `:UNIT` (`x=3:nm`). Units default to s, V, µm.
    pub fn parse(spec: &str) -> Result<Self, String> {
        let mut columns: Vec<(Role, usize, Unit)> = Vec::new();
        for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (key, value) = part
                .split_once('=')
                .ok_or_else(|| format!("`{part}`: expected KEY=COLUMN, e.g. u=2"))?;
            let role = match key.trim().to_lowercase().as_str() {
                "t" => Role::Time,
                "u" | "ux" => Role::Voltage(Axis::X),
                "uy" => Role::Voltage(Axis::Y),
                "x" => Role::Displacement(Axis::X),
                "y" => Role::Displacement(Axis::Y),
                other => {
                    return Err(format!(
                        "unknown column key `{other}`: expected t, u (or ux), x, uy or y"
                    ));
                }
            };
            let (number, unit) = match value.split_once(':') {
                Some((n, u)) => (n, Some(u)),
                None => (value, None),
            };
            let column: usize = number
                .trim()
                .parse()
                .ok()
                .filter(|&c: &usize| c >= 1)
                .ok_or_else(|| format!("`{part}`: column numbers start at 1, got `{number}`"))?;
            let quantity = match role {
                Role::Time => Quantity::Time,
                Role::Voltage(_) => Quantity::Voltage,
                Role::Displacement(_) => Quantity::Displacement,
            };
            let unit = match unit {
                None => Unit::default_for(quantity),
                Some(u) => match Unit::parse(u) {
                    Some(unit) if unit.quantity == quantity => unit,
                    _ => return Err(format!("`{part}`: `{u}` is not a unit of {role}")),
                },
            };
            if columns.iter().any(|(r, _, _)| *r == role) {
                return Err(format!("{role} is mapped twice"));
            }
            if let Some((other, _, _)) = columns.iter().find(|(_, c, _)| *c == column - 1) {
                return Err(format!(
                    "column {column} is mapped to both {other} and {role}"
                ));
            }
            columns.push((role, column - 1, unit));
        }
        Ok(Self { columns })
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

/// Words that name a quantity in a header.
fn quantity_word(token: &str) -> Option<Quantity> {
    match token {
        "t" | "time" | "timestamp" | "zeit" | "sec" | "seconds" => Some(Quantity::Time),
        "u" | "voltage" | "volt" | "volts" | "drive" | "input" | "command" | "cmd" | "spannung" => {
            Some(Quantity::Voltage)
        }
        "displacement" | "disp" | "position" | "pos" | "output" | "sensor" | "measured" | "d" => {
            Some(Quantity::Displacement)
        }
        _ => None,
    }
}

/// What a header cell says: its quantity, axis and unit, each if it can tell.
#[derive(Debug, Clone, Copy, PartialEq)]
struct HeaderInfo {
    quantity: Option<Quantity>,
    axis: Option<Axis>,
    unit: Option<Unit>,
}

/// Reads a header cell such as `Time [s]`, `voltage_V`, `U_x (V)`, `x_um`, `Disp Y [nm]`.
fn read_header(cell: &str) -> HeaderInfo {
    let lower = cell.trim().to_lowercase();
    // A unit in brackets wins: "Time [ms]", "Displacement (um)".
    let mut unit = None;
    let mut name = lower.clone();
    for (open, close) in [('[', ']'), ('(', ')'), ('{', '}')] {
        if let (Some(a), Some(b)) = (lower.find(open), lower.rfind(close))
            && a < b
        {
            unit = unit.or_else(|| Unit::parse(&lower[a + 1..b]));
            name = format!("{} {}", &lower[..a], &lower[b + 1..]);
        }
    }
    let tokens: Vec<&str> = name
        .split(|c: char| !(c.is_alphanumeric() || c == 'µ' || c == 'μ'))
        .filter(|t| !t.is_empty())
        .collect();
    let mut quantity = None;
    let mut axis = None;
    for &t in &tokens {
        if let Some(q) = quantity_word(t) {
            quantity = quantity.or(Some(q));
            continue;
        }
        match t {
            "x" => axis = axis.or(Some(Axis::X)),
            "y" => axis = axis.or(Some(Axis::Y)),
            // Glued forms: ux, uy, vx, vy (voltage), dx, dy (displacement).
            "ux" | "vx" => {
                quantity = quantity.or(Some(Quantity::Voltage));
                axis = axis.or(Some(Axis::X));
            }
            "uy" | "vy" => {
                quantity = quantity.or(Some(Quantity::Voltage));
                axis = axis.or(Some(Axis::Y));
            }
            "dx" => {
                quantity = quantity.or(Some(Quantity::Displacement));
                axis = axis.or(Some(Axis::X));
            }
            "dy" => {
                quantity = quantity.or(Some(Quantity::Displacement));
                axis = axis.or(Some(Axis::Y));
            }
            _ => {
                if unit.is_none() {
                    unit = Unit::parse(t);
                }
            }
        }
    }
    // A unit alone names the quantity: "x_um" is a displacement, "x_v" a voltage.
    if quantity.is_none() {
        quantity = unit.map(|u| u.quantity);
    }
    // A bare "x" or "y" with nothing else is that axis's displacement.
    if quantity.is_none() && axis.is_some() && tokens.len() == 1 {
        quantity = Some(Quantity::Displacement);
    }
    // A unit that contradicts the name ("voltage [um]") makes the cell unreadable.
    if let (Some(q), Some(u)) = (quantity, unit)
        && q != u.quantity
    {
        return HeaderInfo {
            quantity: None,
            axis,
            unit: None,
        };
    }
    HeaderInfo {
        quantity,
        axis,
        unit,
    }
}

/// Decides each column's role from the header.
fn map_from_header(path: &Path, header: &[String]) -> Result<ColumnMap, SweepError> {
    let infos: Vec<HeaderInfo> = header.iter().map(|h| read_header(h)).collect();
    let found = header
        .iter()
        .enumerate()
        .map(|(i, h)| format!("{}: {h:?}", i + 1))
        .collect::<Vec<_>>()
        .join(", ");
    let candidates = |q: Quantity| -> Vec<usize> {
        infos
            .iter()
            .enumerate()
            .filter(|(_, info)| info.quantity == Some(q))
            .map(|(i, _)| i)
            .collect()
    };
    let describe = |cols: &[usize]| {
        cols.iter()
            .map(|&i| format!("column {} ({:?})", i + 1, header[i]))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut columns = Vec::new();
    let unit_of = |i: usize, q: Quantity| infos[i].unit.unwrap_or(Unit::default_for(q));

    let times = candidates(Quantity::Time);
    match times.as_slice() {
        [] => {}
        [i] => columns.push((Role::Time, *i, unit_of(*i, Quantity::Time))),
        many => {
            return Err(SweepError::Ambiguous {
                path: path.to_owned(),
                role: "time".into(),
                candidates: describe(many),
            });
        }
    }
    for (q, make, example) in [
        (
            Quantity::Voltage,
            Role::Voltage as fn(Axis) -> Role,
            "voltage_V",
        ),
        (
            Quantity::Displacement,
            Role::Displacement as fn(Axis) -> Role,
            "Displacement (um)",
        ),
    ] {
        let cols = candidates(q);
        match cols.as_slice() {
            [] => {
                return Err(SweepError::Missing {
                    path: path.to_owned(),
                    role: match q {
                        Quantity::Voltage => "voltage".into(),
                        _ => "displacement".into(),
                    },
                    found: found.clone(),
                    example,
                });
            }
            // One column: the X axis unless its header says Y.
            [i] => {
                let axis = infos[*i].axis.unwrap_or(Axis::X);
                columns.push((make(axis), *i, unit_of(*i, q)));
            }
            many => {
                for axis in Axis::BOTH {
                    let of_axis: Vec<usize> = many
                        .iter()
                        .copied()
                        .filter(|&i| infos[i].axis == Some(axis))
                        .collect();
                    match of_axis.as_slice() {
                        [] => {}
                        [i] => columns.push((make(axis), *i, unit_of(*i, q))),
                        more => {
                            return Err(SweepError::Ambiguous {
                                path: path.to_owned(),
                                role: make(axis).to_string(),
                                candidates: describe(more),
                            });
                        }
                    }
                }
                let placed = columns
                    .iter()
                    .filter(|(r, _, _)| *r == make(Axis::X) || *r == make(Axis::Y))
                    .count();
                if placed < many.len() {
                    return Err(SweepError::Ambiguous {
                        path: path.to_owned(),
                        role: make(Axis::X).to_string(),
                        candidates: describe(many),
                    });
                }
            }
        }
    }
    Ok(ColumnMap { columns })
}

/// Picks the separator the first line uses most: comma, semicolon or tab.
fn sniff_delimiter(first_line: &[u8]) -> u8 {
    let count = |d: u8| first_line.iter().filter(|&&b| b == d).count();
    let candidates = [
        (b',', count(b',')),
        (b';', count(b';')),
        (b'\t', count(b'\t')),
    ];
    candidates
        .iter()
        .max_by_key(|(_, n)| *n)
        .filter(|(_, n)| *n > 0)
        .map_or(b',', |(d, _)| *d)
}

fn parse_number(raw: &str, decimal_comma: bool) -> Option<f64> {
    let s = raw.trim();
    let v = if decimal_comma && s.contains(',') && !s.contains('.') {
        s.replace(',', ".").parse::<f64>().ok()?
    } else {
        s.parse::<f64>().ok()?
    };
    v.is_finite().then_some(v)
}

/// Reads a sweep file.
pub fn import(path: &Path, options: &ImportOptions) -> Result<Sweep, SweepError> {
    let file = std::fs::File::open(path).map_err(|e| SweepError::Io {
        path: path.to_owned(),
        message: e.to_string(),
    })?;
    import_reader(std::io::BufReader::new(file), path, options)
}

/// Reads a sweep from any reader; `path` is only used in messages.
pub fn import_reader<R: Read>(
    mut reader: R,
    path: &Path,
    options: &ImportOptions,
) -> Result<Sweep, SweepError> {
    let p = || path.to_owned();
    // Look at the start to sniff the separator and drop a byte-order mark.
    let mut head = Vec::with_capacity(8192);
    reader
        .by_ref()
        .take(8192)
        .read_to_end(&mut head)
        .map_err(|e| SweepError::Io {
            path: p(),
            message: e.to_string(),
        })?;
    let start = if head.starts_with(&[0xEF, 0xBB, 0xBF]) {
        3
    } else {
        0
    };
    let body = &head[start..];
    let first_line_end = body.iter().position(|&b| b == b'\n').unwrap_or(body.len());
    let delimiter = sniff_delimiter(&body[..first_line_end]);
    let decimal_comma = delimiter == b';';
    let chained = std::io::Cursor::new(body.to_vec()).chain(reader);
    let mut csv = csv::ReaderBuilder::new()
        .delimiter(delimiter)
        .has_headers(false)
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(chained);

    let mut record = csv::StringRecord::new();
    let read =
        |csv: &mut csv::Reader<_>, record: &mut csv::StringRecord| -> Result<bool, SweepError> {
            csv.read_record(record).map_err(|e| {
                let line = e.position().map_or(0, |pos| pos.line());
                match e.kind() {
                    csv::ErrorKind::Utf8 { .. } => SweepError::NotText { path: p(), line },
                    csv::ErrorKind::Io(io) => SweepError::Io {
                        path: p(),
                        message: io.to_string(),
                    },
                    other => SweepError::Csv {
                        path: p(),
                        line,
                        message: format!("{other:?}"),
                    },
                }
            })
        };
    // The first non-blank record: a header, or the first data row.
    let mut first = None;
    while read(&mut csv, &mut record)? {
        if record.iter().any(|c| !c.is_empty()) {
            first = Some(record.clone());
            break;
        }
    }
    let Some(first) = first else {
        return Err(SweepError::Empty { path: p() });
    };
    if first
        .iter()
        .any(|c| c.chars().any(|ch| ch.is_control() && ch != '\t'))
    {
        return Err(SweepError::NotText {
            path: p(),
            line: first.position().map_or(1, |pos| pos.line()),
        });
    }
    let first_is_numbers = first
        .iter()
        .all(|c| parse_number(c, decimal_comma).is_some());
    let (map, names, header_cells, pending) = match (&options.columns, first_is_numbers) {
        (Some(map), true) => {
            let names = role_names(map, None);
            (map.clone(), names, None, Some(first))
        }
        (Some(map), false) => {
            let header: Vec<String> = first.iter().map(str::to_owned).collect();
            let names = role_names(map, Some(&header));
            (map.clone(), names, Some(header.len()), None)
        }
        (None, true) => return Err(SweepError::NoHeader { path: p() }),
        (None, false) => {
            let header: Vec<String> = first.iter().map(str::to_owned).collect();
            let map = map_from_header(path, &header)?;
            let names = role_names(&map, Some(&header));
            (map, names, Some(header.len()), None)
        }
    };
    for axis in Axis::BOTH {
        let has_u = map
            .columns
            .iter()
            .any(|(r, _, _)| *r == Role::Voltage(axis));
        let has_x = map
            .columns
            .iter()
            .any(|(r, _, _)| *r == Role::Displacement(axis));
        if has_u != has_x {
            return Err(SweepError::HalfAxis {
                path: p(),
                axis: axis.name().to_uppercase(),
                have: if has_u { "voltage" } else { "displacement" },
                missing: if has_u { "displacement" } else { "voltage" },
            });
        }
    }
    if !map
        .columns
        .iter()
        .any(|(r, _, _)| matches!(r, Role::Voltage(_)))
    {
        return Err(SweepError::Missing {
            path: p(),
            role: "voltage".into(),
            found: "no voltage column in the mapping".into(),
            example: "u=2",
        });
    }

    let mut sweep = Sweep {
        t_s: map
            .columns
            .iter()
            .any(|(r, _, _)| *r == Role::Time)
            .then(Vec::new),
        x: map
            .columns
            .iter()
            .any(|(r, _, _)| *r == Role::Voltage(Axis::X))
            .then(AxisRecord::default),
        y: map
            .columns
            .iter()
            .any(|(r, _, _)| *r == Role::Voltage(Axis::Y))
            .then(AxisRecord::default),
    };
    let mut handle = |rec: &csv::StringRecord| -> Result<(), SweepError> {
        let line = rec.position().map_or(0, |pos| pos.line());
        if let Some(expected) = header_cells
            && rec.len() != expected
        {
            return Err(SweepError::RowLength {
                path: p(),
                line,
                cells: rec.len(),
                expected,
            });
        }
        for (k, &(role, col, unit)) in map.columns.iter().enumerate() {
            let Some(raw) = rec.get(col) else {
                return Err(SweepError::NoSuchColumn {
                    path: p(),
                    line,
                    column: col + 1,
                    role: role.to_string(),
                    cells: rec.len(),
                });
            };
            let value = parse_number(raw, decimal_comma).ok_or_else(|| SweepError::BadCell {
                path: p(),
                line,
                column: col + 1,
                name: names[k].clone(),
                value: raw.to_owned(),
            })? * unit.to_base;
            match role {
                Role::Time => {
                    if let Some(t) = sweep.t_s.as_mut() {
                        if let Some(&previous) = t.last()
                            && value <= previous
                        {
                            return Err(SweepError::TimeNotIncreasing {
                                path: p(),
                                line,
                                column: col + 1,
                                value,
                                previous,
                            });
                        }
                        t.push(value);
                    }
                }
                Role::Voltage(a) => record_mut(&mut sweep, a).voltage_v.push(value),
                Role::Displacement(a) => record_mut(&mut sweep, a).displacement_um.push(value),
            }
        }
        Ok(())
    };
    if let Some(row) = pending {
        handle(&row)?;
    }
    while read(&mut csv, &mut record)? {
        if record.iter().all(str::is_empty) {
            // A blank line: allowed (trailing blank lines are common), never a zero row.
            continue;
        }
        handle(&record)?;
    }
    if sweep.is_empty() {
        return Err(SweepError::HeaderOnly { path: p() });
    }
    Ok(sweep)
}

/// Writes a sweep as `t_s,x_v,x_um[,y_v,y_um]` (the importer reads it back), atomically.
pub fn write(path: &Path, sweep: &Sweep) -> Result<(), SweepError> {
    use std::fmt::Write as _;
    let mut text = String::with_capacity(48 * sweep.len() + 64);
    let axes: Vec<&AxisRecord> = [sweep.x.as_ref(), sweep.y.as_ref()]
        .into_iter()
        .flatten()
        .collect();
    let mut header: Vec<&str> = Vec::new();
    if sweep.t_s.is_some() {
        header.push("t_s");
    }
    if sweep.x.is_some() {
        header.extend(["x_v", "x_um"]);
    }
    if sweep.y.is_some() {
        header.extend(["y_v", "y_um"]);
    }
    text.push_str(&header.join(","));
    text.push('\n');
    for i in 0..sweep.len() {
        let mut cells: Vec<String> = Vec::with_capacity(5);
        // µs, 0.1 mV and 0.1 nm: finer than any rig's converters, and short lines.
        if let Some(t) = &sweep.t_s {
            cells.push(format!("{:.6}", t[i]));
        }
        for a in &axes {
            cells.push(format!("{:.4}", a.voltage_v[i]));
            cells.push(format!("{:.4}", a.displacement_um[i]));
        }
        let _ = writeln!(text, "{}", cells.join(","));
    }
    crate::atomic_file::write(path, text.as_bytes()).map_err(|e| SweepError::Io {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

fn record_mut(sweep: &mut Sweep, axis: Axis) -> &mut AxisRecord {
    let slot = match axis {
        Axis::X => &mut sweep.x,
        Axis::Y => &mut sweep.y,
    };
    slot.get_or_insert_with(AxisRecord::default)
}

fn role_names(map: &ColumnMap, header: Option<&[String]>) -> Vec<String> {
    map.columns
        .iter()
        .map(|(role, col, _)| match header.and_then(|h| h.get(*col)) {
            Some(name) => format!("{name:?}"),
            None => role.to_string(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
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
        assert!(ColumnMap::parse("t=0").unwrap_err().contains("start at 1"));
        assert!(
            ColumnMap::parse("q=1")
                .unwrap_err()
                .contains("unknown column key")
        );
        assert!(
            ColumnMap::parse("u=1,x=1")
                .unwrap_err()
                .contains("mapped to both")
        );
        assert!(
            ColumnMap::parse("u=1:nm")
                .unwrap_err()
                .contains("not a unit")
        );
    }
}
