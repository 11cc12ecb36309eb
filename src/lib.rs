//! # piezo-workbench
//!
//! The GUI-free core of a workbench for a two-axis piezo nanopositioning stage (the
//! optical-image-stabilisation platform of `../shared/SPEC.md`): its models, its
//! experiments, and the files it reads and writes.
//!
//! ## Crate map
//!
//! | module | owns |
//! |---|---|
//! | [`hysteresis`] | Bouc–Wen forward (stepper, batch) and exact inverse (SPEC §3) |
//! | [`stage`] | the [`stage::Stage`] trait and the simulated stage (SPEC §1, §6) |
//! | [`experiments`] | the paper's open-loop tests on any stage (SPEC §6) |
//! | [`identify`] | fitting Bouc–Wen to a sweep: HGAPSO, GA, PSO, DE, Nelder–Mead refinement (SPEC §4) |
//! | [`sweep`] | recorded-sweep CSV import: column detection by name and unit, strict errors |
//! | [`plant`] | the identified linear plant (modal model per axis) and its fit from measured points |
//! | [`control`] | PID, feedforward, composite, trajectories, metrics, safety, the loop (SPEC §5) |
//! | [`worker`] | the one owner of the stage, its links and every long job; commands in, events and telemetry out |
//! | [`filters`] | first-order and second-order discrete filters |
//! | [`geometry`] | the flexure mechanism: closed form (SPEC §2), planar beam FE, targets |
//! | [`session`] | the versioned session file, strict loading, atomic saving |
//! | [`drive_file`] | voltage waveforms from CSV, positions to CSV |
//! | [`validate`] | range checks that name the field, [`validate::ConfigErrors`] |
//! | [`choice`] | named enum choices with one parse and one error |
//! | [`atomic_file`] | write-then-rename file replacement |
//!
//! ## Data flow
//!
//! A [`session::Session`] holds the stage configuration → [`stage::SimStage::new`]
//! builds the plant → an experiment (or `simulate`) sends voltage blocks through
//! [`stage::Stage::run_block`] and gets timestamped positions back → results are
//! serialisable structs the CLI prints as tables or JSON.
//!
//! Only [`worker`] spawns threads or opens a link (the fitter's population cost uses
//! rayon, and the emulator serves connections on threads of its own); nothing here
//! imports a GUI toolkit. Errors are typed (`thiserror`) and say which file, field or
//! value is to blame.

pub mod atomic_file;
pub mod board;
pub mod choice;
pub mod control;
pub mod drive_file;
pub mod experiments;
pub mod filters;
pub mod geometry;
#[cfg(feature = "gui")]
pub mod gui;
pub mod hysteresis;
pub mod identify;
pub mod jobs;
pub(crate) mod lanes;
pub mod plant;
pub mod report;
pub mod session;
pub mod stage;
pub mod sweep;
pub mod validate;
pub mod worker;
