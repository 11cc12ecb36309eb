//! The worker's trajectory runs: a track job started on the loop (planned, gated and
//! configured by the job layer), stepped a telemetry batch at a time, and its telemetry
//! handed to the GUI without dropping what the channel has no room for yet.

use super::*;

impl State {
    /// Starts a track job on the loop: the spec is planned for the stage in use (its
    /// rate and the gate: predicted-unstable gains never reach the stage), the loop is
    /// put in the state the spec describes, and the job layer's stepper runs it.
    pub(super) fn start_run(&mut self, id: JobId, mut spec: Box<crate::jobs::TrackSpec>) -> bool {
        self.stop_run();
        if self.lp.tripped().is_some() {
            return self.finish(
                id,
                Outcome::failed_in("run", "the loop is tripped: reset it first"),
            );
        }
        let caps = self.lp.stage_mut().capabilities();
        let plan = match spec.plan(&caps) {
            Ok(plan) => plan,
            Err(e) => return self.finish(id, Outcome::error(e)),
        };
        if let Err(e) = self.lp.configure(&spec.planned(&plan)) {
            return self.finish(id, Outcome::error(crate::jobs::SetupError::from(e)));
        }
        spec.trajectory.start_um = self.hold_um;
        let stepper = TrajectoryRun::new(
            &self.lp,
            &spec.trajectory,
            spec.stroke_um,
            spec.corrections.is_some(),
        );
        let samples = Vec::with_capacity(stepper.ticks().min(2_000_000));
        self.run = Some(Run {
            id,
            stepper,
            paused: false,
            samples,
            spec,
            notes: plan.notes,
        });
        self.reset_pacing();
        self.emit(Event::Started { id })
    }
}

impl State {
    /// Runs one telemetry batch of ticks and publishes it.
    pub(super) fn step_batch(&mut self) {
        let mut batch = Vec::with_capacity(self.batch_ticks);
        let run = self.run.as_ref().map(|r| r.id);
        for _ in 0..self.batch_ticks {
            // A running trajectory is planned: the loop may read it ahead (the dynamic
            // modes' preview) and pairs each sample with the reference at its instant.
            let sample = match self.run.as_mut() {
                Some(r) if !r.paused => {
                    self.hold_um = r.stepper.next_reference_um();
                    let c = r.spec.correction(r.stepper.tick());
                    r.stepper.step(&mut self.lp, c)
                }
                _ => self.lp.tick(self.hold_um),
            };
            self.recorder.push(sample);
            if let Some(r) = self.run.as_mut() {
                r.samples.push(sample);
            }
            batch.push(sample);
            if let Some(reason) = self.lp.tripped().cloned() {
                let at_s = self.lp.tripped_at_s().unwrap_or(0.0);
                self.publish(run, batch);
                self.run = None;
                self.hold_um = [0.0, 0.0];
                if let Some(id) = run {
                    self.finish(id, Outcome::Tripped { reason, at_s });
                }
                return;
            }
            if self.run.as_ref().is_some_and(|r| r.stepper.done()) {
                break;
            }
        }
        self.publish(run, batch);
        if self.run.as_ref().is_some_and(|r| r.stepper.done())
            && let Some(r) = self.run.take()
        {
            let (step, trace) = run_step_and_trace(&r);
            // The figures the stepper computed as the ticks came, as `track` reports them.
            let record = r.stepper.finish(&self.lp);
            let mut notes = r.notes;
            notes.extend(record.warnings);
            self.finish(
                r.id,
                Outcome::Done(Output::Run {
                    metrics: record.metrics,
                    step,
                    trace: Arc::new(trace),
                    notes,
                }),
            );
        }
        if self.pacing == Pacing::RealTime {
            let sim_elapsed = self.lp.time_s() - self.sim_start_s;
            let wall_elapsed = self.wall_start.elapsed().as_secs_f64();
            if sim_elapsed > wall_elapsed {
                std::thread::sleep(Duration::from_secs_f64(
                    (sim_elapsed - wall_elapsed).min(0.1),
                ));
            }
        }
    }

    /// Hands a batch to the GUI. What the channel has no room for waits and is merged
    /// with what follows (per run), so a GUI that falls behind — a frame that takes long,
    /// a run as fast as possible — still gets every tick. Only past the recorder's length
    /// of waiting ticks do the oldest go, and they are counted as dropped batches.
    pub(super) fn publish(&mut self, run: Option<JobId>, samples: Vec<Sample>) {
        let gains = self.lp.gains();
        match self.pending.back_mut() {
            Some(b) if b.run == run => {
                b.samples.extend(samples);
                b.gains = gains;
            }
            _ => self.pending.push_back(TelemetryBatch {
                run,
                samples,
                gains,
                dropped_total: 0,
            }),
        }
        self.flush_telemetry();
        let limit = self.recorder.capacity();
        let mut waiting: usize = self.pending.iter().map(|b| b.samples.len()).sum();
        while waiting > limit {
            let Some(front) = self.pending.front_mut() else {
                break;
            };
            let excess = (waiting - limit).min(front.samples.len());
            front.samples.drain(..excess);
            waiting -= excess;
            self.dropped.fetch_add(1, Ordering::Relaxed);
            if front.samples.is_empty() {
                self.pending.pop_front();
            }
        }
    }

    /// Sends the waiting telemetry the channel has room for, oldest first.
    pub(super) fn flush_telemetry(&mut self) {
        let mut sent = false;
        while let Some(mut b) = self.pending.pop_front() {
            b.dropped_total = self.dropped.load(Ordering::Relaxed);
            match self.telemetry.try_send(b) {
                Ok(()) => sent = true,
                Err(TrySendError::Full(b)) => {
                    self.pending.push_front(b);
                    break;
                }
                // Nobody is listening any more.
                Err(TrySendError::Disconnected(_)) => {
                    self.pending.clear();
                    break;
                }
            }
        }
        if sent {
            (self.reporter.wake)();
        }
    }
}

/// Step figures (for a step trajectory) and the thinned trace of a finished run.
pub(super) fn run_step_and_trace(r: &Run) -> (Option<[StepMetrics; 2]>, Vec<Sample>) {
    let first = r.samples.first().map_or(0.0, |s| s.t_s);
    let trajectory = r.stepper.trajectory();
    let t0 = first + trajectory.ramp_in_s;
    let path: Vec<Sample> = r
        .samples
        .iter()
        .filter(|s| s.t_s >= t0 && trajectory.on_path(s.t_s - first + 1e-12))
        .copied()
        .collect();
    let step = match trajectory.shape {
        Shape::Step {
            from_um,
            to_um,
            at_s,
        }
        | Shape::ShapedStep {
            from_um,
            to_um,
            at_s,
            ..
        } => {
            let t: Vec<f64> = path.iter().map(|s| s.t_s - t0).collect();
            let axis = |k: usize| {
                let y: Vec<f64> = path.iter().map(|s| s.measured_um[k]).collect();
                crate::control::metrics::step(&t, &y, from_um, to_um, at_s, 2.0)
            };
            axis(0).zip(axis(1)).map(|(x, y)| [x, y])
        }
        _ => None,
    };
    let stride = path.len().div_ceil(TRACE_POINTS).max(1);
    let trace = path.iter().step_by(stride).copied().collect();
    (step, trace)
}
