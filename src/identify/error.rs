//! Why an identification could not be set up or run.

/// Why an identification could not be set up or run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IdentifyError {
    /// The box has unequal or no sides.
    #[error("bounds need as many lower as upper values (got {lower} and {upper})")]
    BoundsShape {
        /// Lower values given.
        lower: usize,
        /// Upper values given.
        upper: usize,
    },
    /// One side of the box is empty or not finite.
    #[error("bound {index}: [{lower}, {upper}] is not a finite, non-empty interval")]
    BoundInterval {
        /// Which parameter.
        index: usize,
        /// Its lower bound.
        lower: f64,
        /// Its upper bound.
        upper: f64,
    },
    /// The box does not match the parameters searched.
    #[error("bounds have {dims} dimensions but {params} parameters are searched ({names})")]
    BoundsDims {
        /// Dimensions of the box.
        dims: usize,
        /// Parameters searched.
        params: usize,
        /// Their names.
        names: String,
    },
    /// Too short a record.
    #[error("a sweep needs at least 10 samples to fit, got {0}")]
    TooFewSamples(usize),
    /// The drive never moves.
    #[error("the voltage record is constant: nothing to identify")]
    ConstantVoltage,
    /// Voltage and displacement differ in length.
    #[error("voltage and displacement records differ in length ({voltage} and {displacement})")]
    LengthMismatch {
        /// Voltage samples.
        voltage: usize,
        /// Displacement samples.
        displacement: usize,
    },
    /// A sample is NaN or infinite.
    #[error("sample {index} is {value}, not a finite number")]
    NonFinite {
        /// Index over voltage then displacement.
        index: usize,
        /// The value.
        value: f64,
    },
    /// A least-squares system has no unique solution on this record.
    #[error("{0} are singular on this record: it does not excite the model's terms apart")]
    Singular(&'static str),
    /// A stop rule is out of range.
    #[error("{rule} must be {expected}, got {value}")]
    StopRule {
        /// The rule's name.
        rule: &'static str,
        /// What is expected.
        expected: &'static str,
        /// The value.
        value: f64,
    },
}
