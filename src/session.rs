//! The session file: everything the user set, versioned, validated, saved atomically.
//!
//! A session is JSON with a `version` field. Loading reads the version first and
//! refuses files written by a newer workbench; then the file is deserialised strictly
//! (unknown fields are refused, so a mistyped name is an error rather than silently
//! ignored), with the full dotted path, line and column of any bad field; then every
//! value is range-checked and all problems are reported at once. Saving goes through
//! [`crate::atomic_file`], so a failed save leaves the previous file intact.
//!
//! The default session, `sessions/paper-platform.json`, is compiled into the binary so
//! the workbench runs with no files around it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic_file;
use crate::control::ControlConfig;
use crate::hysteresis::BoucWenParams;
use crate::hysteresis::class::{ClassModel, HysteresisClass};
use crate::stage::SimStageConfig;
use crate::validate::{ConfigErrors, FieldError, Validate};

/// The session format this build writes, and the newest it reads.
pub const SESSION_VERSION: u32 = 1;

/// The default session's text, as shipped in `sessions/paper-platform.json`.
pub const PAPER_PLATFORM_JSON: &str = include_str!("../sessions/paper-platform.json");

/// Everything a user set up: the stage model now; geometry, fitted model, gains and
/// trajectories join it as the workbench grows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Session {
    /// Format version of the file ([`SESSION_VERSION`]).
    pub version: u32,
    /// A name for people.
    pub name: String,
    /// Free text: where the numbers came from.
    #[serde(default)]
    pub notes: String,
    /// The simulated stage.
    pub stage: SimStageConfig,
    /// The identified hysteresis models that feedforward inverts.
    #[serde(default)]
    pub model: HysteresisModels,
    /// The controller: mode, gains, notch, limits, safety thresholds.
    #[serde(default)]
    pub control: ControlConfig,
    /// The recorded sweep the user loaded, by path and content hash.
    #[serde(default)]
    pub sweep: Option<SweepRef>,
    /// The flexure mechanism's parameters (the geometry editor's values).
    #[serde(default)]
    pub geometry: crate::geometry::Geometry,
    /// The real rig's wiring and scaling (Red Pitaya board, amplifiers, sensor).
    #[serde(default)]
    pub hardware: crate::stage::redpitaya::RedPitayaConfig,
    /// The plant as measured on the stage (`experiment sweep --save-session`): what the
    /// loop analysis, tuning and the detector use. `None` until measured.
    #[serde(default)]
    pub plant: Option<crate::plant::PlantModel>,
    /// A feedforward correction learned on one trajectory (`track --learn N
    /// --save-session`), replayed by `track --replay`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learned: Option<crate::control::learning::LearnedTable>,
}

/// A sweep file a session refers to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepRef {
    /// Where it was loaded from.
    pub path: PathBuf,
    /// SHA-256 of its bytes, lower-case hex, so a changed file is noticed.
    pub sha256: String,
}

impl SweepRef {
    /// Hashes the file at `path`.
    pub fn of_file(path: &Path) -> std::io::Result<Self> {
        let bytes = std::fs::read(path)?;
        Ok(Self {
            path: path.to_owned(),
            sha256: sha256_hex(&bytes),
        })
    }
}

/// SHA-256 of `bytes`, lower-case hex: how a session names a file's contents (its sweep,
/// a report's session).
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Bouc–Wen models per axis, as identified from recorded sweeps.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HysteresisModels {
    /// The X axis's model.
    #[serde(default)]
    pub x: Option<BoucWenParams>,
    /// The Y axis's model.
    #[serde(default)]
    pub y: Option<BoucWenParams>,
    /// Where the models came from (sweep file, method, seed, RMSE).
    #[serde(default)]
    pub source: String,
    /// Both axes' creep, measured on a held step (`experiment creep --save-session`);
    /// the dynamic feedforward compensates it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub creep: Option<crate::control::creep::CreepModels>,
    /// The hysteresis class the feedforward inverts: `bouc-wen` (the models above, the
    /// default) or a richer one whose per-axis models are `x_class`/`y_class`.
    #[serde(default, skip_serializing_if = "is_bouc_wen")]
    pub class: HysteresisClass,
    /// The X axis's model of the richer class.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x_class: Option<ClassModel>,
    /// The Y axis's model of the richer class.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y_class: Option<ClassModel>,
}

fn is_bouc_wen(c: &HysteresisClass) -> bool {
    *c == HysteresisClass::BoucWen
}

impl HysteresisModels {
    /// The richer class's models the feedforward inverts, per axis: each axis that has a
    /// model of the session's class uses it; the others (and every axis when the class
    /// is Bouc–Wen) invert `x`/`y`.
    pub fn class_models(&self) -> [Option<ClassModel>; 2] {
        let pick = |m: &Option<ClassModel>| {
            m.as_ref()
                .filter(|m| self.class != HysteresisClass::BoucWen && m.class() == self.class)
                .cloned()
        };
        [pick(&self.x_class), pick(&self.y_class)]
    }
}

impl Validate for HysteresisModels {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        for (name, model) in [("x", &self.x), ("y", &self.y)] {
            if let Some(p) = model
                && !p.is_valid()
            {
                errors.push(FieldError {
                    field: crate::validate::join(path, name),
                    value: format!("{p:?}"),
                    expected: "finite parameters with k_um_per_v > 0 and n ≥ 1".into(),
                });
            }
        }
        if let Some(c) = &self.creep {
            c.validate(&crate::validate::join(path, "creep"), errors);
        }
        for (name, model) in [("x_class", &self.x_class), ("y_class", &self.y_class)] {
            if let Some(m) = model {
                if !m.is_valid() {
                    errors.push(FieldError {
                        field: crate::validate::join(path, name),
                        value: format!("{m:?}"),
                        expected: "finite parameters (positive, increasing thresholds and non-negative weights for prandtl-ishlinskii; n = 1 for asymmetric-bouc-wen)".into(),
                    });
                } else if self.class != HysteresisClass::BoucWen && m.class() != self.class {
                    errors.push(FieldError {
                        field: crate::validate::join(path, name),
                        value: m.class().name().into(),
                        expected: format!("a model of the session's class `{}`", self.class.name()),
                    });
                }
            }
        }
    }
}

/// Why a session could not be loaded or saved. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The file could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
    /// The file is not valid JSON.
    #[error("{path}:{line}:{column}: not valid JSON: {message}")]
    Syntax {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// What the parser said.
        message: String,
    },
    /// The `version` field is missing or not a whole number.
    #[error("{path}: field `version` {problem}")]
    Version {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// The file comes from a newer workbench.
    #[error(
        "{path}: session version {found} was written by a newer piezo-workbench; this build reads versions up to {supported}"
    )]
    NewerVersion {
        /// The file.
        path: PathBuf,
        /// Its version.
        found: u64,
        /// The newest this build reads.
        supported: u32,
    },
    /// A field is missing, unknown or of the wrong type.
    #[error("{path}:{line}:{column}: field `{field}`: {message}")]
    Field {
        /// The file.
        path: PathBuf,
        /// Dotted path of the field.
        field: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// What is wrong.
        message: String,
    },
    /// Values are out of range.
    #[error("{path}: {errors}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Every bad value.
        errors: ConfigErrors,
    },
}

impl Session {
    /// The paper's platform, from the compiled-in default session.
    pub fn paper_platform() -> Result<Self, SessionError> {
        Self::from_json(
            PAPER_PLATFORM_JSON,
            Path::new("sessions/paper-platform.json"),
        )
    }

    /// Reads and validates a session file.
    pub fn load(path: &Path) -> Result<Self, SessionError> {
        let text = std::fs::read_to_string(path).map_err(|error| SessionError::Io {
            path: path.to_owned(),
            error,
        })?;
        Self::from_json(&text, path)
    }

    /// Parses and validates session text; `path` is only used in messages.
    pub fn from_json(text: &str, path: &Path) -> Result<Self, SessionError> {
        let path_buf = || path.to_owned();
        let value: serde_json::Value =
            serde_json::from_str(text).map_err(|e| SessionError::Syntax {
                path: path_buf(),
                line: e.line(),
                column: e.column(),
                message: strip_position(&e.to_string()),
            })?;
        let version = match value.get("version") {
            None => {
                return Err(SessionError::Version {
                    path: path_buf(),
                    problem: "is missing".into(),
                });
            }
            Some(v) => v.as_u64().ok_or_else(|| SessionError::Version {
                path: path_buf(),
                problem: format!("is {v}, expected a whole number such as {SESSION_VERSION}"),
            })?,
        };
        if version > u64::from(SESSION_VERSION) {
            return Err(SessionError::NewerVersion {
                path: path_buf(),
                found: version,
                supported: SESSION_VERSION,
            });
        }
        let mut de = serde_json::Deserializer::from_str(text);
        let session: Session = serde_path_to_error::deserialize(&mut de).map_err(|e| {
            let inner = e.inner();
            let (line, column) = (inner.line(), inner.column());
            let message = strip_position(&inner.to_string());
            let mut field = e.path().to_string();
            // serde reports a missing field at its parent; name the field itself.
            if let Some(name) = message
                .strip_prefix("missing field `")
                .and_then(|rest| rest.split('`').next())
            {
                field = if field == "." {
                    name.to_owned()
                } else {
                    format!("{field}.{name}")
                };
            }
            SessionError::Field {
                path: path_buf(),
                field,
                line,
                column,
                message,
            }
        })?;
        ConfigErrors::check(session.errors("")).map_err(|errors| SessionError::Invalid {
            path: path_buf(),
            errors,
        })?;
        Ok(session)
    }

    /// Carries the session's geometry into its simulated stage (strokes and modes scale
    /// with the models' predictions relative to the default geometry, which the stage was
    /// calibrated on; see [`crate::geometry::apply_to_stage`]).
    pub fn apply_geometry_to_stage(&mut self) -> Result<(), crate::geometry::FrameError> {
        let now = crate::geometry::analyse(&self.geometry)?;
        let reference = crate::geometry::analyse(&crate::geometry::Geometry::default())?;
        let defaults = Self::paper_platform()
            .map(|s| s.stage)
            .unwrap_or_else(|_| self.stage.clone());
        self.stage.x.pzt.stroke_um = defaults.x.pzt.stroke_um;
        self.stage.y.pzt.stroke_um = defaults.y.pzt.stroke_um;
        self.stage.x.mode.freq_hz = defaults.x.mode.freq_hz;
        self.stage.y.mode.freq_hz = defaults.y.mode.freq_hz;
        self.stage.rotation_mode.freq_hz = defaults.rotation_mode.freq_hz;
        crate::geometry::apply_to_stage(&mut self.stage, &now.report, &reference.report);
        Ok(())
    }

    /// The session as pretty JSON (fields in declaration order, so saved files diff well).
    pub fn to_json(&self) -> String {
        // Serialising plain structs of numbers and strings cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default() + "\n"
    }

    /// Saves atomically: on failure the previous file is intact.
    pub fn save(&self, path: &Path) -> Result<(), SessionError> {
        atomic_file::write(path, self.to_json().as_bytes()).map_err(|error| SessionError::Io {
            path: path.to_owned(),
            error,
        })
    }
}

impl Validate for Session {
    fn validate(&self, path: &str, errors: &mut Vec<FieldError>) {
        self.stage
            .validate(&crate::validate::join(path, "stage"), errors);
        self.geometry
            .validate(&crate::validate::join(path, "geometry"), errors);
        self.hardware
            .validate(&crate::validate::join(path, "hardware"), errors);
        if let Some(plant) = &self.plant {
            plant.validate(&crate::validate::join(path, "plant"), errors);
        }
    }
}

/// serde_json appends " at line L column C"; the workbench puts the position up front.
fn strip_position(message: &str) -> String {
    match message.rfind(" at line ") {
        Some(i) => message[..i].to_owned(),
        None => message.to_owned(),
    }
}
