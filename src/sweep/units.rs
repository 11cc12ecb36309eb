//! Physical quantities and units a header may name, and their scale to the workbench's
//! units (V, µm, s).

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

pub(super) const UNITS: &[(&str, Quantity, f64)] = &[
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

    pub(super) fn default_for(quantity: Quantity) -> Unit {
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
