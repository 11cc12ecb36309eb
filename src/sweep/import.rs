//! Reading a sweep file (delimiter and decimal-comma sniffing, strict number parsing with
//! the line and column of any bad cell) and writing one.

use super::*;

/// Picks the separator the first line uses most: comma, semicolon or tab.
pub(super) fn sniff_delimiter(first_line: &[u8]) -> u8 {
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

pub(super) fn parse_number(raw: &str, decimal_comma: bool) -> Option<f64> {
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

pub(super) fn record_mut(sweep: &mut Sweep, axis: Axis) -> &mut AxisRecord {
    let slot = match axis {
        Axis::X => &mut sweep.x,
        Axis::Y => &mut sweep.y,
    };
    slot.get_or_insert_with(AxisRecord::default)
}
