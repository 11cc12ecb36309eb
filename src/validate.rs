//! Range checks for configuration values, with the field's full path in every error.
//!
//! Session sections implement [`Validate`]; each pushes one [`FieldError`] per bad value,
//! so a user sees every problem in a file at once, each naming the field (as a dotted
//! path like `stage.x.pzt.stroke_um`), its value and what was expected.

use std::fmt;

/// One out-of-range or inconsistent value.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    /// Dotted path of the field inside the session, e.g. `stage.x.pzt.stroke_um`.
    pub field: String,
    /// The offending value, as written.
    pub value: String,
    /// What was expected instead.
    pub expected: String,
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "field `{}` = {} is invalid: expected {}",
            self.field, self.value, self.expected
        )
    }
}

impl std::error::Error for FieldError {}

/// Every problem found in one configuration, each naming its field.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ConfigErrors(pub Vec<FieldError>);

impl ConfigErrors {
    /// Ok when `errors` is empty.
    pub fn check(errors: Vec<FieldError>) -> Result<(), ConfigErrors> {
        if errors.is_empty() {
            Ok(())
        } else {
            Err(ConfigErrors(errors))
        }
    }

    /// The errors.
    pub fn iter(&self) -> std::slice::Iter<'_, FieldError> {
        self.0.iter()
    }

    /// How many.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

impl fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str("; ")?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ConfigErrors {}

/// Something whose values can be range-checked.
pub trait Validate {
    /// Pushes one error per bad value; `path` is this value's dotted path.
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>);

    /// All errors, with this value at the root path `path`.
    fn errors(&self, path: &str) -> Vec<FieldError> {
        let mut errors = Vec::new();
        self.validate(path, &mut errors);
        errors
    }
}

/// Joins a parent path and a field name.
pub fn join(path: &str, name: &str) -> String {
    if path.is_empty() {
        name.to_owned()
    } else {
        format!("{path}.{name}")
    }
}

/// Checks `min ≤ value ≤ max` (and finiteness), with `unit` for the message.
pub fn check_range(
    errors: &mut Vec<FieldError>,
    path: &str,
    name: &str,
    value: f64,
    min: f64,
    max: f64,
    unit: &str,
) {
    if !(value.is_finite() && value >= min && value <= max) {
        errors.push(FieldError {
            field: join(path, name),
            value: format!("{value}"),
            expected: format!("a number from {min} to {max}{}", unit_suffix(unit)),
        });
    }
}

/// Checks `min < value ≤ max` (strictly positive quantities such as stiffnesses).
pub fn check_positive(
    errors: &mut Vec<FieldError>,
    path: &str,
    name: &str,
    value: f64,
    max: f64,
    unit: &str,
) {
    if !(value.is_finite() && value > 0.0 && value <= max) {
        errors.push(FieldError {
            field: join(path, name),
            value: format!("{value}"),
            expected: format!(
                "a number greater than 0 and at most {max}{}",
                unit_suffix(unit)
            ),
        });
    }
}

fn unit_suffix(unit: &str) -> String {
    if unit.is_empty() {
        String::new()
    } else {
        format!(" {unit}")
    }
}
