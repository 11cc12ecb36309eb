//! The board hand-over: the session's loop of one axis planned for PyRPL's modules
//! ([`crate::board::plan`]), gated on the measured plant at the rate the board runs it,
//! and loaded with every register read back, for `track`/`experiment closed-loop` on a
//! `pyrpl://` stage, the worker and the hardware window alike.

use super::{JobError, SetupError};
use crate::board::plan::plan;
use crate::control::ControlConfig;
use crate::control::tuning::{GateError, gate};
use crate::plant::PlantModel;
use crate::session::Session;
use crate::stage::pyrpl::client::PyrplBoard;
use crate::stage::pyrpl::iir::{CLOCK_HZ, IirFormat};
use crate::stage::pyrpl::loader::BoardLoop;
use crate::stage::redpitaya::RedPitayaConfig;
use crate::stage::{Axis, StageError};

/// What to load, where.
#[derive(Debug, Clone)]
pub struct BoardLoadSpec {
    /// The board, `HOST:PORT`.
    pub address: String,
    /// The wiring around it (gains of the amplifier and sensor, limits).
    pub wiring: RedPitayaConfig,
    /// The loop, planned and checked, in board units.
    pub plan: BoardLoop,
    /// The session's control section at the board's rate (what the gate predicts).
    pub control: ControlConfig,
    /// The measured plant the gate predicts the loop on.
    pub plant: PlantModel,
}

/// What a load did.
#[derive(Debug, Clone, PartialEq)]
pub struct BoardLoaded {
    /// The board.
    pub address: String,
    /// Registers written and read back.
    pub registers: usize,
}

impl BoardLoadSpec {
    /// The session's `axis` loop for the board at `address` (`HOST:PORT`), its IIR at
    /// `loops` (the damping loop runs at 125 MHz / loops). Refused before any
    /// connection when the modules cannot run the structure, or when the loop at the
    /// board's rate is predicted unstable on the measured plant, or there is no plant
    /// to predict from: a board runs on its own, with no host detector to catch it.
    pub fn new(
        session: &Session,
        address: &str,
        axis: Axis,
        loops: u32,
    ) -> Result<Self, SetupError> {
        let wiring = session.hardware.clone();
        let plan = plan(
            &session.control,
            axis,
            &wiring,
            loops,
            &IirFormat::PYRPL,
            [wiring.amplifier_min_v, wiring.amplifier_max_v],
        )?;
        let mut control = session.control.clone();
        control.control_rate_hz = CLOCK_HZ / f64::from(plan.loops);
        let Some(plant) = session.plant.as_ref() else {
            return Err(SetupError::Gate(GateError::NoPlant));
        };
        let spec = Self {
            address: address.to_owned(),
            wiring,
            plan,
            control,
            plant: plant.clone(),
        };
        spec.gate()?;
        Ok(spec)
    }

    /// The gate on the spec's own loop at the board's rate and its plant: a spec changed
    /// or built by hand is checked again wherever it is run.
    pub fn gate(&self) -> Result<(), GateError> {
        gate(Some(&self.plant), &self.control).map(|_| ())
    }
}

/// Gates the loop, connects and loads it (it then runs on the board; the link is closed
/// after). A failure leaves the board disarmed, as the error says.
pub fn run(spec: &BoardLoadSpec) -> Result<BoardLoaded, JobError> {
    spec.gate().map_err(SetupError::from)?;
    let mut board = PyrplBoard::connect(&spec.address, spec.wiring.clone())?;
    board.load(&spec.plan)?;
    Ok(BoardLoaded {
        address: spec.address.clone(),
        registers: spec
            .plan
            .writes
            .iter()
            .chain(&spec.plan.outputs)
            .filter(|w| w.verify)
            .count(),
    })
}

/// Connects, loads the loop, runs `body` on the loaded board, and parks it (the
/// reference ramped to rest, then disarmed). When the load or `body` fails, the board
/// is disarmed; one that cannot be disarmed turns the error into
/// [`JobError::NotSafe`].
pub fn with_loaded<T>(
    spec: &BoardLoadSpec,
    body: impl FnOnce(&mut PyrplBoard, &BoardLoop) -> Result<T, JobError>,
) -> Result<T, JobError> {
    spec.gate().map_err(SetupError::from)?;
    let mut board = PyrplBoard::connect(&spec.address, spec.wiring.clone())?;
    let result = (|| {
        board.load(&spec.plan)?;
        let out = body(&mut board, &spec.plan)?;
        board.park()?;
        Ok(out)
    })();
    match result {
        Ok(out) => Ok(out),
        Err(e) => match board.disarm() {
            Ok(()) => Err(e),
            Err(d) => Err(JobError::NotSafe {
                safe: StageError::Fault(format!("disarming the board failed: {d}")),
                after: Some(Box::new(e)),
            }),
        },
    }
}
