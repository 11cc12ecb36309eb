//! Why a trajectory cannot be run.

/// Why a trajectory cannot be run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    /// A number is out of range.
    #[error("trajectory `{name}` = {value}: expected {expected}")]
    Setting {
        /// The setting.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What is expected.
        expected: &'static str,
    },
    /// The points of a point trajectory do not make a path.
    #[error("{0}")]
    Points(&'static str),
    /// The kind is not a planned path (the airborne preset is seen only as it happens).
    #[error("the {0} reference is not a planned path")]
    NotPlanned(&'static str),
    /// A points file could not be read.
    #[error("{}{}: {message}", path.display(), line.map(|l| format!(":{l}")).unwrap_or_default())]
    File {
        /// The file.
        path: std::path::PathBuf,
        /// The line, where one is to blame.
        line: Option<u64>,
        /// What is wrong.
        message: String,
    },
}
