//! The stage: whatever turns X/Y drive voltages into measured X/Y positions.
//!
//! Owns the [`Stage`] trait that every experiment, the fitter's recorder and the control
//! loop run against, the block types that cross it, and the simulated stage
//! ([`sim::SimStage`]). A hardware driver implements the same trait. Nothing here
//! spawns threads or knows of the GUI.
//!
//! A stage is block oriented: the caller hands it a block of voltages at the stage's
//! sample rate and gets back one timestamped measurement per voltage sample. The
//! simulated stage accepts blocks of any length (a closed loop at 10 kHz over the
//! 50 kHz plant sends blocks of 5); a hardware link may cap the block length, which
//! [`Capabilities::max_block_len`] reports and [`run_waveform`] honours.

pub mod hysteretic;
pub mod pyrpl;
pub mod redpitaya;
pub mod sim;

pub use sim::{SimStage, SimStageConfig};

/// What a stage can do, so callers can plan blocks and loops.
#[derive(Debug, Clone, PartialEq)]
pub struct Capabilities {
    /// Sample rate of both the drive and the measurement, Hz.
    pub sample_rate_hz: f64,
    /// Whether the host can close a loop sample by sample (true for the simulated
    /// stage; false for a link that can only play and record whole segments).
    pub host_closed_loop: bool,
    /// The fastest control rate a host loop over [`Stage::hold`] can keep, Hz, if the
    /// link limits it (a networked board: one set and one read per tick).
    pub host_loop_max_rate_hz: Option<f64>,
    /// The longest block one call accepts, if limited.
    pub max_block_len: Option<usize>,
    /// The amplifier's output range, V: commands outside it are clamped.
    pub voltage_min_v: f64,
    /// The amplifier's output range, V: commands outside it are clamped.
    pub voltage_max_v: f64,
}

/// Timestamped measured positions, one per drive sample.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Measurement {
    /// Sample times on the stage's clock, s.
    pub t_s: Vec<f64>,
    /// Measured X position, µm.
    pub x_um: Vec<f64>,
    /// Measured Y position, µm.
    pub y_um: Vec<f64>,
}

impl Measurement {
    /// An empty measurement with room for `n` samples.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            t_s: Vec::with_capacity(n),
            x_um: Vec::with_capacity(n),
            y_um: Vec::with_capacity(n),
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }

    /// Removes every sample, keeping the allocation.
    pub fn clear(&mut self) {
        self.t_s.clear();
        self.x_um.clear();
        self.y_um.clear();
    }

    /// Appends another measurement's samples.
    pub fn extend_from(&mut self, other: &Measurement) {
        self.t_s.extend_from_slice(&other.t_s);
        self.x_um.extend_from_slice(&other.x_um);
        self.y_um.extend_from_slice(&other.y_um);
    }
}

/// One of the two axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    /// The X axis.
    X,
    /// The Y axis.
    Y,
}

crate::choice::named_choice!(Axis, "axis", &Axis::BOTH);

impl Axis {
    /// Both axes, X first.
    pub const BOTH: [Axis; 2] = [Axis::X, Axis::Y];

    /// Its index in an `[X, Y]` pair.
    pub fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
        }
    }

    /// The other axis.
    pub fn other(self) -> Axis {
        match self {
            Axis::X => Axis::Y,
            Axis::Y => Axis::X,
        }
    }

    /// "x" or "y".
    pub fn name(self) -> &'static str {
        match self {
            Axis::X => "x",
            Axis::Y => "y",
        }
    }
}

/// Why a stage refused or aborted a block. After any of these the stage has put its
/// actuators in the safe state (0 V).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StageError {
    /// The X and Y voltage blocks differ in length.
    #[error("voltage blocks differ in length: {x_len} X samples, {y_len} Y samples")]
    LengthMismatch {
        /// Samples in the X block.
        x_len: usize,
        /// Samples in the Y block.
        y_len: usize,
    },
    /// The block is longer than the stage accepts in one call.
    #[error("block of {len} samples is longer than this stage accepts ({max})")]
    BlockTooLong {
        /// Samples offered.
        len: usize,
        /// Samples accepted.
        max: usize,
    },
    /// A drive voltage was NaN or infinite; the stage went to 0 V.
    #[error(
        "drive voltage for {axis:?} at sample {index} is {value}, not a finite number; outputs set to 0 V"
    )]
    NonFiniteVoltage {
        /// The axis.
        axis: Axis,
        /// Index within the block.
        index: usize,
        /// The value.
        value: f64,
    },
    /// The plant's state became non-finite; the stage went to 0 V.
    #[error("the stage model diverged (non-finite state on {axis:?}); outputs set to 0 V")]
    Diverged {
        /// The axis.
        axis: Axis,
    },
    /// A fault of the hardware or its link.
    #[error("stage fault: {0}")]
    Fault(String),
    /// The caller asked to stop part-way through a block (Stop or Cancel); outputs set
    /// to 0 V.
    #[error("stopped on request; outputs set to 0 V")]
    Interrupted,
}

/// Anything that turns drive voltages into measured positions.
///
/// Implementations clamp voltages to their amplifier range, report every fault as a
/// [`StageError`], and leave the actuators at 0 V after any fault.
pub trait Stage: Send {
    /// A short human-readable name ("simulated", a board's identity, …).
    fn name(&self) -> String;

    /// What this stage can do.
    fn capabilities(&self) -> Capabilities;

    /// Applies one block of X/Y voltages (at the stage's sample rate) and replaces the
    /// contents of `out` with one measurement per sample.
    fn run_block(
        &mut self,
        x_v: &[f64],
        y_v: &[f64],
        out: &mut Measurement,
    ) -> Result<(), StageError>;

    /// Holds the voltages `(x_v, y_v)` for `samples` samples and returns the last
    /// measurement (x, y) in µm: what a control loop needs from one control period.
    /// The default goes through [`Stage::run_block`]; a stage may do it without
    /// building the whole block.
    fn hold(&mut self, x_v: f64, y_v: f64, samples: usize) -> Result<[f64; 2], StageError> {
        let mut out = Measurement::with_capacity(samples);
        self.run_block(&vec![x_v; samples], &vec![y_v; samples], &mut out)?;
        match (out.x_um.last(), out.y_um.last()) {
            (Some(&x), Some(&y)) => Ok([x, y]),
            _ => Err(StageError::Fault("the stage returned no samples".into())),
        }
    }

    /// Brings both actuators to 0 V without a jump and leaves them there.
    fn go_safe(&mut self) -> Result<(), StageError>;

    /// The voltages currently applied (after clamping), V.
    fn applied_voltage_v(&self) -> [f64; 2];
}

/// The X and Y blocks of one call must be equally long.
pub fn check_lengths(x_v: &[f64], y_v: &[f64]) -> Result<(), StageError> {
    if x_v.len() == y_v.len() {
        Ok(())
    } else {
        Err(StageError::LengthMismatch {
            x_len: x_v.len(),
            y_len: y_v.len(),
        })
    }
}

/// Every drive voltage of a block must be finite: the first that is not, as the error a
/// stage returns (after going to 0 V).
pub fn check_finite(x_v: &[f64], y_v: &[f64]) -> Result<(), StageError> {
    for (axis, block) in [(Axis::X, x_v), (Axis::Y, y_v)] {
        if let Some((index, &value)) = block.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(StageError::NonFiniteVoltage { axis, index, value });
        }
    }
    Ok(())
}

/// A borrowed or boxed stage is a stage: every call goes to the stage inside.
macro_rules! forward_stage {
    ($($ty:ty),*) => {$(
        impl<S: Stage + ?Sized> Stage for $ty {
            fn name(&self) -> String {
                (**self).name()
            }
            fn capabilities(&self) -> Capabilities {
                (**self).capabilities()
            }
            fn run_block(&mut self, x_v: &[f64], y_v: &[f64], out: &mut Measurement) -> Result<(), StageError> {
                (**self).run_block(x_v, y_v, out)
            }
            fn hold(&mut self, x_v: f64, y_v: f64, samples: usize) -> Result<[f64; 2], StageError> {
                (**self).hold(x_v, y_v, samples)
            }
            fn go_safe(&mut self) -> Result<(), StageError> {
                (**self).go_safe()
            }
            fn applied_voltage_v(&self) -> [f64; 2] {
                (**self).applied_voltage_v()
            }
        }
    )*};
}

forward_stage!(&mut S, Box<S>);

/// Plays a whole waveform through `stage`, splitting it into blocks the stage accepts,
/// and returns the concatenated measurement.
///
/// ```
/// use piezo_workbench::stage::{SimStage, SimStageConfig, Stage, run_waveform};
///
/// let mut stage = SimStage::new(SimStageConfig::default()).unwrap();
/// // 0.2 s ramp of X to 75 V at 50 kHz, Y at 0 V.
/// let x_v: Vec<f64> = (0..10_000).map(|i| 75.0 * i as f64 / 9_999.0).collect();
/// let m = run_waveform(&mut stage, &x_v, &vec![0.0; x_v.len()]).unwrap();
/// assert_eq!(m.len(), 10_000);
/// assert!(m.x_um[9_999] > 20.0 && m.x_um[9_999] < 35.0);
/// stage.go_safe().unwrap();
/// assert_eq!(stage.applied_voltage_v(), [0.0, 0.0]);
/// ```
pub fn run_waveform(
    stage: &mut dyn Stage,
    x_v: &[f64],
    y_v: &[f64],
) -> Result<Measurement, StageError> {
    check_lengths(x_v, y_v)?;
    let block = stage
        .capabilities()
        .max_block_len
        .unwrap_or(x_v.len().max(1));
    let mut all = Measurement::with_capacity(x_v.len());
    let mut part = Measurement::with_capacity(block.min(x_v.len()));
    for (xs, ys) in x_v.chunks(block.max(1)).zip(y_v.chunks(block.max(1))) {
        stage.run_block(xs, ys, &mut part)?;
        all.extend_from(&part);
    }
    Ok(all)
}
