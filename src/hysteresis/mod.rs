//! Hysteresis models of the piezo actuator, forward and inverse.
//!
//! Owns the classical Bouc–Wen model of SPEC §3 in the three forms the workbench needs
//! (and, beside it, a generalised Prandtl–Ishlinskii model with its analytic inverse,
//! [`prandtl_ishlinskii`]):
//! a stateful stepper for the real-time loop, an allocation-free batch function for the
//! identification cost, and the exact inverse used by feedforward. Knows nothing of the
//! stage, the GUI or threads.

pub mod bouc_wen;
pub mod class;
pub mod prandtl_ishlinskii;

pub use bouc_wen::{
    BoucWen, BoucWenInverse, BoucWenParams, CONDITIONING_CYCLES, Discretisation, InverseError,
    exact_step_n1,
};
