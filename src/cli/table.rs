//! Readable result tables for the terminal.

use anyhow::Result;
use serde::Serialize;

/// One row of a result table.
pub struct Row {
    /// What it is.
    pub quantity: std::borrow::Cow<'static, str>,
    /// The value, formatted.
    pub value: String,
    /// Its unit.
    pub unit: &'static str,
    /// The paper's figure, if any.
    pub paper: &'static str,
}

/// A row with `decimals` digits after the point.
pub fn row(
    quantity: impl Into<std::borrow::Cow<'static, str>>,
    value: f64,
    decimals: usize,
    unit: &'static str,
    paper: &'static str,
) -> Row {
    Row {
        quantity: quantity.into(),
        value: format!("{value:.decimals$}"),
        unit,
        paper,
    }
}

/// Prints a titled table.
pub fn print_table(title: &str, rows: &[Row]) -> std::io::Result<()> {
    outln!("{title}")?;
    let w = rows
        .iter()
        .map(|r| r.quantity.chars().count())
        .max()
        .unwrap_or(8)
        .max(8);
    let v = rows.iter().map(|r| r.value.len()).max().unwrap_or(5).max(5);
    outln!(
        "  {:<w$}  {:>v$}  {:<6}  paper",
        "quantity",
        "value",
        "unit"
    )?;
    for r in rows {
        outln!(
            "  {:<w$}  {:>v$}  {:<6}  {}",
            r.quantity,
            r.value,
            r.unit,
            r.paper
        )?;
    }
    Ok(())
}

/// JSON on stdout with `json`, else the table.
pub fn emit<T: Serialize>(json: bool, result: &T, title: &str, rows: &[Row]) -> Result<()> {
    if json {
        outln!("{}", serde_json::to_string_pretty(result)?)?;
    } else {
        print_table(title, rows)?;
    }
    Ok(())
}
