//! The loop a PyRPL board runs: the session's controller planned as the board's modules
//! hold it ([`plan`]: gains in board units, the damping filter as rounded IIR sections,
//! the register writes, the margins predicted on the measured plant), and the
//! closed-loop measurement and tracking run on the board-side loop ([`response`]).
//!
//! A layer above both the stage (the board's link, registers and loader live in
//! [`crate::stage::pyrpl`], which knows nothing of the controller) and control.

pub mod plan;
pub mod pyrpl_export;
pub mod response;
