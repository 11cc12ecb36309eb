//! The editable parameters: name, symbol, unit, valid range and accessors of each, and
//! lookup by name (what the CLI's `--set` and the geometry panel use).

use super::*;

/// One editable parameter: its name, symbol, unit, valid range and accessors.
#[derive(Clone, Copy)]
pub struct ParamSpec {
    /// Field name (the `--set` name and the session key).
    pub name: &'static str,
    /// The paper's symbol, also accepted by `--set`.
    pub symbol: &'static str,
    /// Unit for display.
    pub unit: &'static str,
    /// Smallest valid value.
    pub min: f64,
    /// Largest valid value.
    pub max: f64,
    /// What it is.
    pub help: &'static str,
    /// Reads the value.
    pub get: fn(&Geometry) -> f64,
    /// Writes the value.
    pub set: fn(&mut Geometry, f64),
}

impl std::fmt::Debug for ParamSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} ({}) [{}, {}] {}",
            self.name, self.symbol, self.min, self.max, self.unit
        )
    }
}

macro_rules! params {
    ($( $field:ident, $symbol:literal, $unit:literal, $min:literal, $max:literal, $help:literal; )*) => {
        /// Every editable parameter, in display order.
        pub const PARAMS: &[ParamSpec] = &[
            $( ParamSpec {
                name: stringify!($field),
                symbol: $symbol,
                unit: $unit,
                min: $min,
                max: $max,
                help: $help,
                get: |g| g.$field,
                set: |g, v| g.$field = v,
            }, )*
        ];
    };
}

params! {
    hinge_t_mm, "t", "mm", 0.5, 2.0, "leaf hinge thickness";
    hinge_l_mm, "l", "mm", 2.0, 8.0, "leaf hinge length";
    width_h_mm, "h", "mm", 3.0, 15.0, "out-of-plane width";
    hinge_offset_td_mm, "t_d", "mm", 0.3, 3.0, "offset between a limb's hinges";
    block_l2_mm, "l2", "mm", 2.0, 15.0, "limb block length";
    block_b2_mm, "b2", "mm", 2.0, 12.0, "limb block depth";
    input_block_b0_mm, "b0", "mm", 6.0, 25.0, "input block depth";
    input_block_l1_mm, "l1", "mm", 2.0, 15.0, "input block length";
    output_block_b1_mm, "b1", "mm", 1.0, 8.0, "output block depth";
    output_block_l3_mm, "l3", "mm", 1.0, 10.0, "output block length";
    guide_la_mm, "l_a", "mm", 5.0, 50.0, "guide segment a";
    guide_lb_mm, "l_b", "mm", 5.0, 50.0, "guide segment b";
    guide_lc_mm, "l_c", "mm", 1.0, 15.0, "guide segment c";
    push_rod_ld_mm, "l_d", "mm", 5.0, 40.0, "push-rod length";
    carrier_size_mm, "s", "mm", 20.0, 70.0, "carrier side";
    carrier_mass_g, "m_c", "g", 10.0, 1000.0, "moving mass on the carrier";
    carrier_gyration_mm, "r_g", "mm", 3.0, 40.0, "carrier radius of gyration";
    frame_wall_mm, "w", "mm", 2.0, 30.0, "frame wall";
    modulus_gpa, "E", "GPa", 40.0, 220.0, "Young's modulus";
    density_g_per_cm3, "rho", "g/cm³", 1.0, 9.0, "density";
    yield_mpa, "sigma_y", "MPa", 50.0, 2000.0, "yield strength";
    pzt_stiffness_n_per_um, "K_pzt", "N/µm", 5.0, 500.0, "PZT stiffness";
    pzt_stroke_um, "u_max", "µm", 1.0, 100.0, "PZT free stroke";
    pzt_length_mm, "L_pzt", "mm", 5.0, 40.0, "PZT length";
    pzt_width_mm, "w_pzt", "mm", 2.0, 10.0, "PZT width";
    pzt_mass_g, "m_pzt", "g", 0.1, 50.0, "PZT mass";
}

/// A bad `--set` or parameter value.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ParamError {
    /// No parameter has this name or symbol.
    #[error("unknown geometry parameter `{name}`; valid names: {valid}")]
    Unknown {
        /// What was given.
        name: String,
        /// Every valid name with its symbol.
        valid: String,
    },
    /// Outside the valid range.
    #[error(
        "geometry parameter `{name}` = {value} is out of range: expected {min} to {max} {unit}"
    )]
    OutOfRange {
        /// The parameter.
        name: &'static str,
        /// What was given.
        value: f64,
        /// Smallest valid value.
        min: f64,
        /// Largest valid value.
        max: f64,
        /// Its unit.
        unit: &'static str,
    },
    /// Not `NAME=VALUE` with a number.
    #[error("`{text}` is not NAME=VALUE with a number")]
    Syntax {
        /// What was given.
        text: String,
    },
}

/// Finds a parameter by field name or paper symbol (case-insensitive).
pub fn param(name: &str) -> Result<&'static ParamSpec, ParamError> {
    PARAMS
        .iter()
        .find(|p| p.name.eq_ignore_ascii_case(name) || p.symbol.eq_ignore_ascii_case(name))
        .ok_or_else(|| ParamError::Unknown {
            name: name.to_owned(),
            valid: PARAMS
                .iter()
                .map(|p| format!("{} ({})", p.name, p.symbol))
                .collect::<Vec<_>>()
                .join(", "),
        })
}
