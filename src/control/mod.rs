//! Control and tracking (SPEC §5): PID, inverse Bouc–Wen feedforward and the composite
//! controller, trajectories, tracking metrics, the instability detector, and the loop
//! that runs them over any [`crate::stage::Stage`]. Single-threaded and deterministic;
//! the worker thread drives it live.

pub mod airborne;
pub mod autotune;
pub mod closed_loop;
pub mod controller;
pub mod creep;
pub mod export;
pub mod export_script;
pub mod feedback;
pub mod internal_model;
pub mod inverse;
pub mod learning;
pub mod limiter;
pub mod loop_spec;
pub mod metrics;
pub mod pid;
pub mod response;
pub mod safety;
pub mod trajectory;
pub mod tuning;

pub use closed_loop::{
    ClosedLoop, LoopError, RunRecord, Sample, TrajectoryRun, link_rate_config, run_trajectory,
    run_trajectory_blocks, run_trajectory_into, run_trajectory_with,
};
pub use controller::{ControlConfig, Mode};
pub use feedback::{AxisDesign, Damping, NotchConfig, Structure};
pub use loop_spec::LoopSpec;
pub use pid::PidGains;
pub use safety::{SafetyConfig, TripReason};
pub use trajectory::{Shape, Trajectory, TrajectoryError};
pub use tuning::TuningError;
