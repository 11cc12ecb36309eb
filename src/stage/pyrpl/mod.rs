//! The loop on the board (issue 16): what it takes to run the designed damping loop on a
//! Red Pitaya's FPGA under PyRPL's bitstream.
//!
//! PyRPL's FPGA design runs its modules at 125 MHz; the IIR module is a **sum** of up to
//! `IIRSTAGES` second-order sections, each with a first-order numerator, decimated by
//! `loops` (5 … 1023) from 125 MHz, with coefficients in `IIRBITS`-bit two's complement
//! fixed point with `IIRSHIFT` fractional bits (32, 29 and 14 in PyRPL's
//! `red_pitaya_iir_block.v`; the board reports its own at registers 0x200, 0x204 and
//! 0x208, and a loader must use those).
//!
//! So far:
//! - [`iir`] turns the designed loop's sections into the board's parallel sections,
//!   quantises them as the board stores them, refuses what would not fit or be stable
//!   after rounding, and reports the quantised loop against the designed one;
//! - [`monitor`] speaks PyRPL's monitor protocol (register reads and writes over TCP),
//!   as a client and as a server over any register map.
//!
//! - [`registers`] holds where the modules sit and how their registers scale;
//! - [`board`] runs PyRPL's PID and IIR modules in their fixed-point arithmetic behind
//!   that register map, and [`rig`] closes them on the simulated stage through the
//!   session's wiring: the board side of `emulate --pyrpl`.
//!
//! The `pyrpl://` stage builds on them.

pub mod board;
pub mod client;
pub mod emulator;
pub mod iir;
pub mod loader;
pub mod monitor;
pub mod registers;
pub mod rig;
pub mod stage;
