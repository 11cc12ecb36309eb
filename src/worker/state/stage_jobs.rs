//! The worker's stage jobs (a record, a step test, a plant or loop measurement), played
//! through the watched stage from rest to 0 V, and the move to another stage.

use super::*;

impl State {
    /// Runs a stage job from rest through [`Watched`]; ends at 0 V.
    pub(super) fn stage_job(&mut self, id: JobId, job: Job) -> Outcome {
        use crate::jobs::JobError;
        if let Err(safe) = self.lp.stage_mut().go_safe() {
            return Outcome::error(JobError::NotSafe { safe, after: None });
        }
        let name = job.name();
        let fs = self.lp.stage_mut().capabilities().sample_rate_hz;
        let total = match &job {
            Job::RecordSweep(s) | Job::RecordCompensated { settings: s, .. } => {
                (s.cycles / s.freq_hz * fs).round() as usize
            }
            Job::StepTest { .. } => crate::control::tuning::step_test_samples(fs),
            Job::MeasureLoop(s) => {
                (crate::control::response::planned_ticks(s, self.lp.dt_s()) as f64
                    * self.lp.dt_s()
                    * fs) as usize
            }
            _ => 0,
        };
        // A closed-loop measurement runs the loop as it is now, on the watched stage.
        let loop_setup = (
            self.lp.config().clone(),
            self.lp.models(),
            self.lp.plant().cloned(),
        );
        let commands = self.commands.clone();
        let reporter = self.reporter.clone();
        let mut watch = Watch::new(id, &commands, &reporter, total);
        let failed = |e: &dyn std::fmt::Display| JobError::failed(name, e.to_string());
        let result: Result<Output, JobError> = {
            let mut stage = Watched::new(self.lp.stage_mut(), &mut watch);
            match job {
                Job::RecordSweep(s) => crate::experiments::record::record_sweep(&mut stage, &s)
                    .map(|w| Output::Recorded(Box::new(w)))
                    .map_err(|e| failed(&e)),
                Job::RecordCompensated { settings, model } => {
                    crate::experiments::record::record_compensated(&mut stage, &settings, &model)
                        .map(|w| Output::Compensated(Box::new(w)))
                        .map_err(|e| failed(&e))
                }
                Job::StepTest {
                    axis,
                    bias_v,
                    step_v,
                } => crate::control::tuning::step_test(&mut stage, axis, bias_v, step_v)
                    .map(|s| Output::StepIdentified { axis, id: s })
                    .map_err(|e| failed(&e)),
                Job::MeasureLoop(settings) => {
                    let (mut config, models, plant) = loop_setup;
                    // The feedback loop alone, so that what is measured is what the
                    // panel predicts (with feedforward, y/r is not the loop's T).
                    config.mode = crate::control::Mode::Feedback;
                    match ClosedLoop::new(&mut stage, config, models) {
                        Ok(mut lp) => {
                            lp.set_plant(plant);
                            let r = crate::control::response::measure(&mut lp, &settings);
                            match lp.tripped() {
                                Some(reason) => Err(failed(&format!("the loop tripped: {reason}"))),
                                None => Ok(Output::Loop(Box::new(r))),
                            }
                        }
                        Err(e) => Err(crate::jobs::SetupError::from(e).into()),
                    }
                }
                Job::MeasurePlant(settings) => {
                    let mut observe = |p| {
                        reporter.emit(Event::Progress {
                            id,
                            progress: Progress::Plant(p),
                        });
                        std::ops::ControlFlow::Continue(())
                    };
                    crate::experiments::sweep::run_observed(&mut stage, &settings, &mut observe)
                        .map(|m| Output::Plant(Box::new(m.plant)))
                        .map_err(|e| failed(&e))
                }
                other => Err(failed(&format!("{} is not a stage job", other.name()))),
            }
        };
        let safe = self.lp.stage_mut().go_safe();
        self.deferred.extend(watch.deferred.drain(..));
        let played_s = watch.played as f64 / fs;
        match crate::jobs::safe_end(result, safe) {
            Err(e) if e.is_unsafe() => Outcome::error(e),
            _ if watch.stopped => Outcome::Stopped { played_s },
            Ok(output) => Outcome::Done(output),
            Err(e) => Outcome::error(e),
        }
    }
}

impl State {
    /// Rebuilds the loop on another stage, at the rate its link keeps.
    pub(super) fn use_stage(&mut self, choice: StageChoice, setup: LoopSetup) -> Outcome {
        let (stage, simulated): (Box<dyn Stage>, bool) = match choice {
            StageChoice::Simulated(config) => match SimStage::new(*config) {
                Ok(s) => (Box::new(s), true),
                Err(e) => {
                    return Outcome::failed_in("stage change", format!("the simulated stage: {e}"));
                }
            },
            StageChoice::CheckedBoard => {
                let board = self.checked_board.lock().ok().and_then(|mut b| b.take());
                match board {
                    Some(b) => (b, false),
                    None => {
                        return Outcome::failed_in(
                            "stage change",
                            "no board is connected: check the link first",
                        );
                    }
                }
            }
        };
        let caps = stage.capabilities();
        let control =
            crate::control::link_rate_config(setup.control, &caps, setup.link_slew_v_per_s);
        let rate = control.control_rate_hz;
        // The gate at the rate the loop will run: gains that the measured plant predicts
        // unstable over this link never reach its stage.
        if control.mode.uses_feedback()
            && let Err(e) = crate::jobs::spec::gate_loop(setup.plant.as_ref(), &control, true)
        {
            return Outcome::error(crate::jobs::SetupError::Gate(e));
        }
        let name = stage.name();
        match ClosedLoop::new(stage, control, setup.models) {
            Ok(mut lp) => {
                lp.set_plant(setup.plant);
                // The stage left behind goes to 0 V first; one that cannot is kept (and
                // said), so that it is not dropped while driven.
                if let Err(safe) = self.lp.stage_mut().go_safe() {
                    return Outcome::error(crate::jobs::JobError::NotSafe { safe, after: None });
                }
                self.lp = lp;
                self.batch_ticks = ((self.batch_s * rate).round() as usize).max(1);
                self.recorder = Recorder::new(self.recorder_s, rate);
                self.hold_um = [0.0, 0.0];
                self.reset_pacing();
                Outcome::Done(Output::StageInUse {
                    name,
                    simulated,
                    control_rate_hz: rate,
                })
            }
            Err(e) => Outcome::failed_in("stage change", format!("the loop on {name}: {e}")),
        }
    }
}
