//! The worker's stage jobs (a record, a step test, a plant or loop measurement), played
//! through the watched stage from rest to 0 V, and the move to another stage.

use super::*;

impl State {
    /// Runs a stage job from rest through [`Watched`]; ends at 0 V.
    pub(super) fn stage_job(&mut self, id: JobId, job: Job) -> Outcome {
        use crate::jobs::JobError;
        // From rest: a stage still driven goes to 0 V first (one at rest is left as it
        // is, so that the job starts where the command line's would).
        let at_rest = self.lp.stage_mut().applied_voltage_v() == [0.0, 0.0];
        if !at_rest && let Err(safe) = self.lp.stage_mut().go_safe() {
            return Outcome::error(JobError::NotSafe { safe, after: None });
        }
        let name = job.name();
        let fs = self.lp.stage_mut().capabilities().sample_rate_hz;
        let total = match &job {
            Job::Record(spec) => {
                (spec.settings.cycles / spec.settings.freq_hz * fs).round() as usize
            }
            Job::StepTest { .. } => crate::control::tuning::step_test_samples(fs),
            Job::MeasureLoop(spec) => (spec.planned_s(self.lp.dt_s()) * fs) as usize,
            _ => 0,
        };
        let commands = self.commands.clone();
        let reporter = self.reporter.clone();
        let mut watch = Watch::new(id, &commands, &reporter, total);
        let failed = |e: &dyn std::fmt::Display| JobError::failed(name, e.to_string());
        let result: Result<Output, JobError> = {
            let mut stage = Watched::new(self.lp.stage_mut(), &mut watch);
            match job {
                Job::Record(spec) => crate::jobs::record::run(&spec, &mut stage).map(|w| {
                    if spec.compensate.is_some() {
                        Output::Compensated(Box::new(w))
                    } else {
                        Output::Recorded(Box::new(w))
                    }
                }),
                Job::StepTest {
                    axis,
                    bias_v,
                    step_v,
                } => crate::control::tuning::step_test(&mut stage, axis, bias_v, step_v)
                    .map(|s| Output::StepIdentified { axis, id: s })
                    .map_err(|e| failed(&e)),
                Job::MeasureLoop(spec) => crate::jobs::closed_loop::run(&spec, &mut stage)
                    .map(|out| Output::Loop(Box::new(out))),
                Job::MeasurePlant(spec) => {
                    let mut observe = |p: &crate::experiments::sweep::SweepProgress| {
                        reporter.emit(Event::Progress {
                            id,
                            progress: Progress::Plant(*p),
                        });
                        std::ops::ControlFlow::Continue(())
                    };
                    crate::jobs::sweep::run(&spec, &mut stage, &mut observe)
                        .map(|m| Output::Plant(Box::new(m.plant)))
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
