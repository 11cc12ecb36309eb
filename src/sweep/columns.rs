//! Column roles and the mapping from a file's columns to them: an explicit `t=1,u=2,x=3`
//! mapping, or one read from the header by name and unit.

use super::*;

pub(super) fn role_names(map: &ColumnMap, header: Option<&[String]>) -> Vec<String> {
    map.columns
        .iter()
        .map(|(role, col, _)| match header.and_then(|h| h.get(*col)) {
            Some(name) => format!("{name:?}"),
            None => role.to_string(),
        })
        .collect()
}

/// Words that name a quantity in a header.
pub(super) fn quantity_word(token: &str) -> Option<Quantity> {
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
pub(super) struct HeaderInfo {
    pub(super) quantity: Option<Quantity>,
    pub(super) axis: Option<Axis>,
    pub(super) unit: Option<Unit>,
}

/// Reads a header cell such as `Time [s]`, `voltage_V`, `U_x (V)`, `x_um`, `Disp Y [nm]`.
pub(super) fn read_header(cell: &str) -> HeaderInfo {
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
pub(super) fn map_from_header(path: &Path, header: &[String]) -> Result<ColumnMap, SweepError> {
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

/// Why a column mapping (`t=1,u=2,x=3`) could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MappingError {
    /// A part is not `KEY=COLUMN`.
    #[error("`{0}`: expected KEY=COLUMN, e.g. u=2")]
    NotKeyValue(String),
    /// An unknown key.
    #[error("unknown column key `{0}`: expected t, u (or ux), x, uy or y")]
    UnknownKey(String),
    /// A column number that is not 1 or more.
    #[error("`{part}`: column numbers start at 1, got `{number}`")]
    Column {
        /// The part.
        part: String,
        /// The number given.
        number: String,
    },
    /// A unit of the wrong quantity.
    #[error("`{part}`: `{unit}` is not a unit of {role}")]
    Unit {
        /// The part.
        part: String,
        /// The unit given.
        unit: String,
        /// The role it was given for.
        role: Role,
    },
    /// A role mapped twice.
    #[error("{0} is mapped twice")]
    Twice(Role),
    /// A column mapped to two roles.
    #[error("column {column} is mapped to both {first} and {second}")]
    SameColumn {
        /// The column, 1-based.
        column: usize,
        /// The first role.
        first: Role,
        /// The second role.
        second: Role,
    },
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
    pub fn parse(spec: &str) -> Result<Self, MappingError> {
        let mut columns: Vec<(Role, usize, Unit)> = Vec::new();
        for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (key, value) = part
                .split_once('=')
                .ok_or_else(|| MappingError::NotKeyValue(part.to_owned()))?;
            let role = match key.trim().to_lowercase().as_str() {
                "t" => Role::Time,
                "u" | "ux" => Role::Voltage(Axis::X),
                "uy" => Role::Voltage(Axis::Y),
                "x" => Role::Displacement(Axis::X),
                "y" => Role::Displacement(Axis::Y),
                other => {
                    return Err(MappingError::UnknownKey(other.to_owned()));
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
                .ok_or_else(|| MappingError::Column {
                    part: part.to_owned(),
                    number: number.to_owned(),
                })?;
            let quantity = match role {
                Role::Time => Quantity::Time,
                Role::Voltage(_) => Quantity::Voltage,
                Role::Displacement(_) => Quantity::Displacement,
            };
            let unit = match unit {
                None => Unit::default_for(quantity),
                Some(u) => match Unit::parse(u) {
                    Some(unit) if unit.quantity == quantity => unit,
                    _ => {
                        return Err(MappingError::Unit {
                            part: part.to_owned(),
                            unit: u.to_owned(),
                            role,
                        });
                    }
                },
            };
            if columns.iter().any(|(r, _, _)| *r == role) {
                return Err(MappingError::Twice(role));
            }
            if let Some((other, _, _)) = columns.iter().find(|(_, c, _)| *c == column - 1) {
                return Err(MappingError::SameColumn {
                    column,
                    first: *other,
                    second: role,
                });
            }
            columns.push((role, column - 1, unit));
        }
        Ok(Self { columns })
    }
}
