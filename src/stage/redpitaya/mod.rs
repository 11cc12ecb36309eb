//! A Red Pitaya STEMlab running its standard SCPI server as the stage's DAC/ADC: fast
//! outputs OUT1/OUT2 drive the X/Y voltage amplifiers, fast inputs IN1/IN2 read the
//! displacement sensor's analog outputs. [`RedPitayaStage`] drives it behind the same
//! [`Stage`] trait as the simulated stage; [`emulator`] serves the same command subset
//! from the simulated stage so that the driver is tested end to end over a real socket.
//!
//! ## How a block runs
//!
//! The SCPI server cannot do per-sample round trips, so the driver is block oriented: a
//! block of drive voltages is cut into segments of at most [`SEGMENT_LEN`] samples
//! (the generator's table length; a short last segment is padded with its last value).
//! Per segment it loads both generator tables (`SOUR<n>:TRAC:DATA:DATA`, ASCII volts at
//! the DAC), arms the acquisition (`ACQ:START`, `ACQ:TRIG AWG_PE`), fires both generators
//! (`SOUR:TRIG:INT`, one burst of one cycle), waits for the trigger (`ACQ:TRIG:STAT?` →
//! `TD`) and the full buffer (`ACQ:TRIG:FILL?` → `1`), and fetches both input buffers in
//! binary (`ACQ:SOUR<n>:DATA?`, IEEE block of f32 volts). The generator's table rate
//! equals the acquisition rate, `125 MHz / ACQ:DEC` (2500 → 50 kHz, the simulated
//! stage's rate), so sample *i* of the table lines up with sample *i* of the buffer.
//!
//! ## Safety
//!
//! Before anything is sent the driver checks every amplifier voltage of a segment against
//! the amplifier range and slew limit (including the step from the voltage already
//! applied) and refuses the block if one is outside. Every read has a timeout. On any
//! error, timeout or disconnect it drops the link, reconnects, ramps both outputs from
//! the last applied voltage to 0 V within the slew limit, turns them off, and reports why;
//! [`RedPitayaStage::reconnect`] brings it back. The default analog mapping (amplifier =
//! 150 V/V × DAC, no offset) makes "output off" (0 V at the DAC) also 0 V at the stack.

pub mod config;
pub mod emulator;
pub mod link;
pub mod scpi;

use std::time::{Duration, Instant};

use super::{Capabilities, Measurement, Stage, StageError};
use config::OVERRUN_TICKS;
pub use config::{BASE_CLOCK_HZ, HOST_LOOP_MAX_HZ, RedPitayaConfig, SEGMENT_LEN, parse_url};
use link::Link;
pub use link::{LinkReport, LinkStats, check_link};
pub use scpi::ByteOrder;

/// The Red Pitaya behind the [`Stage`] trait.
pub struct RedPitayaStage {
    config: RedPitayaConfig,
    link: Option<Link>,
    idn: String,
    applied_v: [f64; 2],
    t_s: f64,
    stats: LinkStats,
    last_fault: Option<String>,
    outputs_on: bool,
    /// Holding levels through the generator offset (host loop), over a played zero table.
    offset_mode: bool,
    last_tick: Option<Instant>,
    next_due: Option<Instant>,
    overruns: u32,
}

impl RedPitayaStage {
    /// Connects, identifies the board, measures the round trip and configures generator
    /// and acquisition; fails with a clear error if the board reports a configuration
    /// error (`SYST:ERR?`).
    pub fn connect(config: RedPitayaConfig) -> Result<Self, StageError> {
        crate::validate::ConfigErrors::check(crate::validate::Validate::errors(
            &config, "hardware",
        ))
        .map_err(|errors| {
            StageError::Fault(format!("invalid Red Pitaya configuration: {errors}"))
        })?;
        let mut stage = Self {
            config,
            link: None,
            idn: String::new(),
            applied_v: [0.0; 2],
            t_s: 0.0,
            stats: LinkStats::default(),
            last_fault: None,
            outputs_on: false,
            offset_mode: false,
            last_tick: None,
            next_due: None,
            overruns: 0,
        };
        stage.open_and_configure([0.0; 2])?;
        Ok(stage)
    }

    fn open_and_configure(&mut self, hold_v: [f64; 2]) -> Result<(), StageError> {
        let timeout = Duration::from_millis(self.config.timeout_ms);
        let mut link = Link::open(&self.config.address, timeout)?;
        let mut trips = Vec::new();
        for _ in 0..5 {
            let t = Instant::now();
            self.idn = link.query("*IDN?")?;
            trips.push(t.elapsed().as_secs_f64() * 1e3);
        }
        trips.sort_by(f64::total_cmp);
        self.stats.round_trip_ms = trips[trips.len() / 2];
        // A host loop may have left a level on the generator offset: walk it to 0 within
        // the slew limit before anything else touches the outputs.
        let mut hold_v = hold_v;
        let step_dac = 0.5 * self.config.slew_v_per_s
            / self.config.sample_rate_hz()
            / self.config.amplifier_gain_v_per_v;
        for (k, out) in [self.config.out_x, self.config.out_y]
            .into_iter()
            .enumerate()
        {
            let reply = link.query(&format!("SOUR{out}:VOLT:OFFS?"))?;
            let mut offs: f64 = reply.trim().parse().map_err(|_| {
                StageError::Fault(format!(
                    "unexpected reply `{}` to SOUR{out}:VOLT:OFFS?",
                    reply.trim()
                ))
            })?;
            if offs != 0.0 {
                while offs.abs() > 0.0 {
                    offs = if offs.abs() <= step_dac {
                        0.0
                    } else {
                        offs - step_dac * offs.signum()
                    };
                    link.send(&[format!("SOUR{out}:VOLT:OFFS {offs:.6}")])?;
                    std::thread::sleep(Duration::from_micros(50));
                }
                hold_v[k] = 0.0;
            }
        }
        self.offset_mode = false;
        self.applied_v = hold_v;
        let c = &self.config;
        let table_hz = c.sample_rate_hz() / SEGMENT_LEN as f64;
        let mut lines = vec!["ACQ:RST".to_owned()];
        for (out, v) in [(c.out_x, hold_v[0]), (c.out_y, hold_v[1])] {
            let level = table_text(&[c.dac_v(v)]);
            lines.extend([
                format!("SOUR{out}:FUNC ARBITRARY"),
                format!("SOUR{out}:VOLT 1"),
                format!("SOUR{out}:VOLT:OFFS 0"),
                format!("SOUR{out}:FREQ:FIX {table_hz}"),
                format!("SOUR{out}:BURS:STAT BURST"),
                format!("SOUR{out}:BURS:NCYC 1"),
                // A table at the level already applied, so enabling the output is no step.
                format!("SOUR{out}:TRAC:DATA:DATA {level}"),
                format!("OUTPUT{out}:STATE ON"),
            ]);
        }
        lines.extend([
            format!("ACQ:DEC {}", c.decimation),
            "ACQ:DATA:FORMAT BIN".to_owned(),
            "ACQ:DATA:UNITS VOLTS".to_owned(),
            format!(
                "ACQ:DATA:BYTE:ORDER {}",
                if c.byte_order == ByteOrder::Big {
                    "BEND"
                } else {
                    "LEND"
                }
            ),
            format!("ACQ:TRIG:DLY {}", SEGMENT_LEN / 2),
        ]);
        link.send(&lines)?;
        let err = link.query("SYST:ERR?")?;
        if !err.trim_start().starts_with('0') {
            return Err(StageError::Fault(format!(
                "the board reported a configuration error: {err}"
            )));
        }
        self.link = Some(link);
        self.outputs_on = true;
        Ok(())
    }

    /// The board's `*IDN?` reply.
    pub fn idn(&self) -> &str {
        &self.idn
    }

    /// What the link measured.
    pub fn stats(&self) -> &LinkStats {
        &self.stats
    }

    /// Why the last fault happened, if one did.
    pub fn last_fault(&self) -> Option<&str> {
        self.last_fault.as_deref()
    }

    /// Connects again after a fault (outputs start at 0 V).
    pub fn reconnect(&mut self) -> Result<(), StageError> {
        self.link = None;
        self.stats.reconnects += 1;
        self.open_and_configure(self.applied_v)
    }

    fn link(&mut self) -> Result<&mut Link, StageError> {
        self.link.as_mut().ok_or_else(|| {
            StageError::Fault("not connected to the Red Pitaya (reconnect first)".into())
        })
    }

    /// Plays one segment (≤ [`SEGMENT_LEN`] samples, already checked) and records it.
    fn segment(
        &mut self,
        x_v: &[f64],
        y_v: &[f64],
        out: &mut Measurement,
    ) -> Result<(), StageError> {
        let n = x_v.len();
        let started = Instant::now();
        let c = self.config.clone();
        let pad = |v: &[f64]| -> Vec<f64> {
            let last = v.last().copied().unwrap_or(0.0);
            v.iter()
                .copied()
                .chain(std::iter::repeat_n(last, SEGMENT_LEN - v.len()))
                .map(|a| c.dac_v(a))
                .collect()
        };
        let (dx, dy) = (pad(x_v), pad(y_v));
        let turn_on = !self.outputs_on;
        let link = self.link()?;
        let mut lines = vec![
            format!("SOUR{}:TRAC:DATA:DATA {}", c.out_x, table_text(&dx)),
            format!("SOUR{}:TRAC:DATA:DATA {}", c.out_y, table_text(&dy)),
        ];
        if turn_on {
            // The table starts where the output rests (0 V), so enabling it is no step.
            lines.push(format!("OUTPUT{}:STATE ON", c.out_x));
            lines.push(format!("OUTPUT{}:STATE ON", c.out_y));
        }
        link.send(&lines)?;
        link.send(&[
            "ACQ:START".to_owned(),
            "ACQ:TRIG AWG_PE".to_owned(),
            "SOUR:TRIG:INT".to_owned(),
        ])?;
        let deadline = Instant::now() + link.timeout;
        loop {
            let s = link.query("ACQ:TRIG:STAT?")?;
            match s.trim() {
                "TD" => break,
                "WAIT" if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(1)),
                "WAIT" => {
                    return Err(StageError::Fault(format!(
                        "the acquisition never triggered (ACQ:TRIG:STAT? still WAIT after {} ms): trigger lost",
                        c.timeout_ms
                    )));
                }
                other => {
                    return Err(StageError::Fault(format!(
                        "unexpected reply `{other}` to ACQ:TRIG:STAT?"
                    )));
                }
            }
        }
        let fill_deadline = Instant::now()
            + link.timeout
            + Duration::from_secs_f64(SEGMENT_LEN as f64 / c.sample_rate_hz());
        loop {
            let s = link.query("ACQ:TRIG:FILL?")?;
            match s.trim() {
                "1" => break,
                "0" if Instant::now() < fill_deadline => {
                    std::thread::sleep(Duration::from_millis(2))
                }
                "0" => {
                    return Err(StageError::Fault(
                        "the acquisition buffer never filled".into(),
                    ));
                }
                other => {
                    return Err(StageError::Fault(format!(
                        "unexpected reply `{other}` to ACQ:TRIG:FILL?"
                    )));
                }
            }
        }
        let mut channels = Vec::with_capacity(2);
        for input in [c.in_x, c.in_y] {
            let q = format!("ACQ:SOUR{input}:DATA?");
            link.send(std::slice::from_ref(&q))?;
            let payload = link.read_block(&q)?;
            let samples = scpi::decode_samples(&payload, c.byte_order)
                .map_err(|e| StageError::Fault(e.to_string()))?;
            if samples.len() < n {
                return Err(StageError::Fault(format!(
                    "{q} returned {} samples, expected {SEGMENT_LEN}",
                    samples.len()
                )));
            }
            channels.push(samples);
        }
        let dt = 1.0 / c.sample_rate_hz();
        for i in 0..n {
            out.t_s.push(self.t_s + i as f64 * dt);
            out.x_um.push(c.position_um(f64::from(channels[0][i])));
            out.y_um.push(c.position_um(f64::from(channels[1][i])));
        }
        self.t_s += SEGMENT_LEN as f64 * dt;
        self.applied_v = [x_v[n - 1], y_v[n - 1]];
        self.outputs_on = true;
        self.stats.segments += 1;
        self.stats.samples += n as u64;
        self.stats.segment_wall_s += started.elapsed().as_secs_f64();
        Ok(())
    }

    /// One host-loop tick: the level goes on the generator offset (over a zero table played
    /// from rest, so the output is offset alone), the tick is paced to `samples` at the
    /// stage's rate, then the newest sample of each input is read.
    fn offset_tick(
        &mut self,
        x_v: f64,
        y_v: f64,
        samples: usize,
        paced: bool,
    ) -> Result<[f64; 2], StageError> {
        let c = self.config.clone();
        if !self.offset_mode && self.applied_v != [0.0; 2] {
            return Err(StageError::Fault(format!(
                "a host loop starts from rest, but the outputs hold {:.2} / {:.2} V: go_safe first",
                self.applied_v[0], self.applied_v[1]
            )));
        }
        if !self.offset_mode {
            // Enter from rest: play one zero table so the held sample is 0 and the output
            // is the offset alone.
            let mut sink = Measurement::default();
            let zeros = vec![0.0; 1];
            self.segment(&zeros, &zeros, &mut sink)?;
            self.offset_mode = true;
        }
        let link = self
            .link
            .as_mut()
            .ok_or_else(|| StageError::Fault("not connected to the Red Pitaya".into()))?;
        link.send(&[
            format!("SOUR{}:VOLT:OFFS {:.6}", c.out_x, c.dac_v(x_v)),
            format!("SOUR{}:VOLT:OFFS {:.6}", c.out_y, c.dac_v(y_v)),
        ])?;
        let period = Duration::from_secs_f64(samples as f64 / c.sample_rate_hz());
        if paced {
            // A fixed schedule: each tick is due one period after the last one was, so
            // sleep jitter does not accumulate into a slower loop.
            let now = Instant::now();
            let due = match self.next_due {
                Some(d) if d + period > now => d,
                _ => now,
            };
            if due > now {
                std::thread::sleep(due - now);
            }
            self.next_due = Some(due + period);
        }
        let mut position = [0.0; 2];
        for (k, input) in [c.in_x, c.in_y].into_iter().enumerate() {
            let q = format!("ACQ:SOUR{input}:DATA:LAT:N? 1");
            link.send(std::slice::from_ref(&q))?;
            let payload = link.read_block(&q)?;
            let v = scpi::decode_samples(&payload, c.byte_order)
                .map_err(|e| StageError::Fault(e.to_string()))?;
            let last = v
                .last()
                .ok_or_else(|| StageError::Fault(format!("{q} returned no sample")))?;
            position[k] = c.position_um(f64::from(*last));
        }
        let end = Instant::now();
        if let Some(t) = self.last_tick.filter(|_| paced) {
            let took = end - t;
            self.stats.host_ticks += 1;
            self.stats.host_wall_s += took.as_secs_f64();
            self.overruns = if took > 2 * period {
                self.overruns + 1
            } else {
                0
            };
            if self.overruns >= OVERRUN_TICKS {
                self.overruns = 0;
                return Err(StageError::Fault(format!(
                    "the link cannot keep the {:.0} Hz host loop: {OVERRUN_TICKS} ticks in a row took over twice their {:.2} ms (last {:.2} ms)",
                    1.0 / period.as_secs_f64(),
                    period.as_secs_f64() * 1e3,
                    took.as_secs_f64() * 1e3
                )));
            }
        }
        self.last_tick = paced.then_some(end);
        self.applied_v = [x_v, y_v];
        self.t_s += samples as f64 / c.sample_rate_hz();
        Ok(position)
    }

    /// After a fault: a fresh link, a ramp to 0 V within the slew limit, outputs off.
    fn fail_safe(&mut self, cause: StageError) -> StageError {
        self.last_fault = Some(cause.to_string());
        self.link = None;
        match self.reconnect().and_then(|()| self.ramp_to_zero_and_off()) {
            Ok(()) => cause,
            Err(e) => StageError::Fault(format!(
                "{cause}; and the outputs could not be confirmed at 0 V: {e}"
            )),
        }
    }

    fn ramp_to_zero_and_off(&mut self) -> Result<(), StageError> {
        let c = self.config.clone();
        if self.offset_mode {
            // Walk the offset level down within the slew limit, one tick at a time.
            let step = 0.5 * c.slew_v_per_s / c.sample_rate_hz();
            while self.applied_v != [0.0; 2] {
                let next = self.applied_v.map(|v| {
                    if v.abs() <= step {
                        0.0
                    } else {
                        v - step * v.signum()
                    }
                });
                self.offset_tick(next[0], next[1], 1, false)?;
            }
            self.offset_mode = false;
            self.last_tick = None;
            self.next_due = None;
        }
        let step = 0.5 * c.slew_v_per_s / c.sample_rate_hz();
        let ramp = |from: f64| -> Vec<f64> {
            let n = ((from.abs() / step).ceil() as usize).max(1);
            (1..=n)
                .map(|i| from * (1.0 - i as f64 / n as f64))
                .collect()
        };
        let (rx, ry) = (ramp(self.applied_v[0]), ramp(self.applied_v[1]));
        let n = rx.len().max(ry.len());
        let extend = |mut v: Vec<f64>| {
            v.resize(n, 0.0);
            v
        };
        let (rx, ry) = (extend(rx), extend(ry));
        if self.applied_v == [0.0; 2] && !self.outputs_on {
            return Ok(());
        }
        let mut sink = Measurement::default();
        let needs_ramp = self.applied_v != [0.0; 2];
        if needs_ramp {
            for (xs, ys) in rx.chunks(SEGMENT_LEN).zip(ry.chunks(SEGMENT_LEN)) {
                self.segment(xs, ys, &mut sink)?;
                sink.clear();
            }
        }
        let (ox, oy) = (c.out_x, c.out_y);
        let link = self.link()?;
        link.send(&[
            format!("OUTPUT{ox}:STATE OFF"),
            format!("OUTPUT{oy}:STATE OFF"),
        ])?;
        let err = link.query("SYST:ERR?")?;
        if !err.trim_start().starts_with('0') {
            return Err(StageError::Fault(format!("turning the outputs off: {err}")));
        }
        self.applied_v = [0.0; 2];
        self.outputs_on = false;
        Ok(())
    }
}

/// A generator table as the SCPI server takes it: comma-separated volts.
fn table_text(dac_v: &[f64]) -> String {
    let mut s = String::with_capacity(dac_v.len() * 9);
    for (i, v) in dac_v.iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        s.push_str(&format!("{:.5}", v.clamp(-1.0, 1.0)));
    }
    s
}

impl Stage for RedPitayaStage {
    fn name(&self) -> String {
        format!("Red Pitaya {} ({})", self.config.address, self.idn.trim())
    }

    fn capabilities(&self) -> Capabilities {
        Capabilities {
            sample_rate_hz: self.config.sample_rate_hz(),
            host_closed_loop: true,
            host_loop_max_rate_hz: Some(self.stats.host_loop_rate_hz()),
            max_block_len: None,
            voltage_min_v: self.config.amplifier_min_v,
            voltage_max_v: self.config.amplifier_max_v,
        }
    }

    fn run_block(
        &mut self,
        x_v: &[f64],
        y_v: &[f64],
        out: &mut Measurement,
    ) -> Result<(), StageError> {
        out.clear();
        super::check_lengths(x_v, y_v)?;
        if x_v.is_empty() {
            return Ok(());
        }
        if self.offset_mode && self.applied_v != [0.0; 2] {
            return Err(StageError::Fault(format!(
                "a host loop is holding {:.2} / {:.2} V: bring it to rest (go_safe) before playing blocks",
                self.applied_v[0], self.applied_v[1]
            )));
        }
        if self.offset_mode {
            self.offset_mode = false;
            self.last_tick = None;
            self.next_due = None;
        }
        // Refuse before sending anything.
        let c = &self.config;
        c.check_waveform(super::Axis::X, self.applied_v[0], x_v)?;
        c.check_waveform(super::Axis::Y, self.applied_v[1], y_v)?;
        if self.link.is_none() {
            return Err(StageError::Fault(format!(
                "not connected to the Red Pitaya{} (reconnect first)",
                self.last_fault
                    .as_ref()
                    .map_or(String::new(), |f| format!("; last fault: {f}"))
            )));
        }
        let mut segment = Measurement::with_capacity(SEGMENT_LEN);
        for (xs, ys) in x_v.chunks(SEGMENT_LEN).zip(y_v.chunks(SEGMENT_LEN)) {
            segment.clear();
            if let Err(e) = self.segment(xs, ys, &mut segment) {
                out.clear();
                return Err(self.fail_safe(e));
            }
            out.extend_from(&segment);
        }
        Ok(())
    }

    fn hold(&mut self, x_v: f64, y_v: f64, samples: usize) -> Result<[f64; 2], StageError> {
        // A level change is a step at the DAC: it must fit one sample's slew.
        self.config
            .check_waveform(super::Axis::X, self.applied_v[0], &[x_v])?;
        self.config
            .check_waveform(super::Axis::Y, self.applied_v[1], &[y_v])?;
        if self.link.is_none() {
            return Err(StageError::Fault(
                "not connected to the Red Pitaya (reconnect first)".into(),
            ));
        }
        match self.offset_tick(x_v, y_v, samples.max(1), true) {
            Ok(p) => Ok(p),
            Err(e) => Err(self.fail_safe(e)),
        }
    }

    fn go_safe(&mut self) -> Result<(), StageError> {
        if self.link.is_none() {
            self.reconnect()?;
        }
        match self.ramp_to_zero_and_off() {
            Ok(()) => Ok(()),
            Err(e) => Err(self.fail_safe(e)),
        }
    }

    fn applied_voltage_v(&self) -> [f64; 2] {
        self.applied_v
    }
}
