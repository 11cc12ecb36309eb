//! The airborne job: the synthetic image shift ([`crate::control::airborne`]) followed
//! through the gyro's latency by the predictor and the stage's loop. `track --trajectory
//! airborne` and the tracking panel's airborne run both build an [`AirborneSpec`] and run
//! it here.

use super::spec::{loop_spec, plan_loop};
use super::{JobError, Observer, SetupError, safe_end};
use crate::control::airborne::{
    Airborne, AirborneConfig, AirborneRun, AirborneTick, PredictorKind, run_airborne,
};
use crate::control::controller::common_travel_um;
use crate::control::{LoopSpec, Mode};
use crate::session::Session;
use crate::stage::Stage;

/// An airborne run: the loop, the preset's knobs, and where the motion is centred.
#[derive(Debug, Clone)]
pub struct AirborneSpec {
    /// The loop.
    pub setup: LoopSpec,
    /// The preset.
    pub config: AirborneConfig,
    /// Where the motion is centred, µm (mid-travel).
    pub centre_um: [f64; 2],
    /// The link's slew limit, V/s.
    pub link_slew_v_per_s: f64,
    /// Which predictor the reported run's reference comes from.
    pub predictor: PredictorKind,
    /// Whether a second run with the oracle predictor follows a learned one (on the same
    /// realisation of the motion), for `oracle_rms_um`.
    pub oracle_beside: bool,
}

impl AirborneSpec {
    /// The preset `config` under controller `mode` on the session's loop, centred in the
    /// models' travel; checked (models, a plant for the dynamic controllers, the preset's
    /// ranges at the session's rate).
    pub fn new(session: &Session, mode: Mode, config: AirborneConfig) -> Result<Self, SetupError> {
        let setup = loop_spec(session, mode)?;
        let travel = common_travel_um(&setup.models, 150.0).unwrap_or(50.0);
        let centre_um = [0.5 * travel; 2];
        Airborne::new(config, 1.0 / setup.control.control_rate_hz, centre_um)
            .map_err(SetupError::from)?;
        Ok(Self {
            setup,
            config,
            centre_um,
            link_slew_v_per_s: session.hardware.slew_v_per_s,
            predictor: PredictorKind::default(),
            oracle_beside: true,
        })
    }
}

/// Runs `spec` on `stage` (a host loop: the reference is predicted as it happens), each
/// tick to `observer`, which may stop it; ends at 0 V, and a stage that does not get
/// there fails the job.
///
/// With the learned predictor and [`AirborneSpec::oracle_beside`], the same loop then
/// runs again on the same realisation of the motion with the oracle predictor (from
/// 0 V, its ticks not observed), and its residual becomes `oracle_rms_um`: what knowing
/// the disturbance would have been worth, measured, not assumed.
pub fn run<S: Stage>(
    spec: &AirborneSpec,
    stage: &mut S,
    observer: &mut dyn Observer<AirborneTick>,
) -> Result<AirborneRun, JobError> {
    run_both(spec, stage, observer, &mut super::unobserved)
}

/// [`run`], with the oracle's run beside (when there is one) watched by
/// `oracle_observer`, which may stop it too (the job is then [`JobError::Stopped`]).
pub fn run_both<S: Stage>(
    spec: &AirborneSpec,
    stage: &mut S,
    observer: &mut dyn Observer<AirborneTick>,
    oracle_observer: &mut dyn Observer<AirborneTick>,
) -> Result<AirborneRun, JobError> {
    let mut stopped = false;
    let result = run_on(
        spec,
        spec.predictor,
        stage,
        &mut flagging(observer, &mut stopped),
    );
    let safe = stage.go_safe();
    let mut run = safe_end(result, safe)?;
    if spec.predictor == PredictorKind::Oracle {
        run.figures.oracle_rms_um = Some(run.figures.residual_rms_um);
    } else if spec.oracle_beside && !stopped {
        let mut oracle_stopped = false;
        let result = run_on(
            spec,
            PredictorKind::Oracle,
            stage,
            &mut flagging(oracle_observer, &mut oracle_stopped),
        );
        let safe = stage.go_safe();
        let oracle = safe_end(result, safe)?;
        if oracle_stopped {
            return Err(JobError::Stopped);
        }
        run.figures.oracle_rms_um = Some(oracle.figures.residual_rms_um);
    }
    Ok(run)
}

/// `observer`, noting in `stopped` whether it ever asked to stop.
fn flagging<'a>(
    observer: &'a mut dyn Observer<AirborneTick>,
    stopped: &'a mut bool,
) -> impl FnMut(&AirborneTick) -> std::ops::ControlFlow<()> + 'a {
    move |t| {
        let flow = observer.observe(t);
        *stopped |= flow.is_break();
        flow
    }
}

fn run_on<S: Stage>(
    spec: &AirborneSpec,
    predictor: PredictorKind,
    stage: &mut S,
    observer: &mut dyn Observer<AirborneTick>,
) -> Result<AirborneRun, JobError> {
    let caps = stage.capabilities();
    if !caps.host_closed_loop {
        return Err(SetupError::Unsupported(
            "the airborne preset needs a host loop (its reference is predicted as it happens)"
                .into(),
        )
        .into());
    }
    let plan = plan_loop(&spec.setup, &caps, spec.link_slew_v_per_s, true)?;
    let setup = LoopSpec {
        control: plan.control,
        ..spec.setup.clone()
    };
    let mut air = Airborne::new(
        spec.config,
        1.0 / setup.control.control_rate_hz,
        spec.centre_um,
    )
    .map_err(SetupError::from)?
    .with_predictor(predictor);
    let mut lp = setup.build(&mut *stage).map_err(SetupError::from)?;
    Ok(run_airborne(&mut lp, &mut air, &mut |t| {
        observer.observe(t).is_continue()
    }))
}
