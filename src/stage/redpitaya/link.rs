//! The SCPI link: one TCP stream with line and IEEE-block reads under a deadline, what
//! it measured ([`LinkStats`]), and the link check the hardware window runs
//! ([`check_link`]).

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use serde::Serialize;

use super::{HOST_LOOP_MAX_HZ, RedPitayaConfig, RedPitayaStage, SEGMENT_LEN, scpi};
use crate::stage::{Measurement, Stage, StageError};

/// What the link measured.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LinkStats {
    /// Median `*IDN?` round trip at connection, ms.
    pub round_trip_ms: f64,
    /// Segments played and recorded.
    pub segments: u64,
    /// Drive samples sent.
    pub samples: u64,
    /// Wall time spent in segments, s.
    pub segment_wall_s: f64,
    /// Reconnections after faults.
    pub reconnects: u64,
    /// Host-loop ticks (one level set and one read each).
    pub host_ticks: u64,
    /// Wall time over those ticks, s.
    pub host_wall_s: f64,
}

impl LinkStats {
    /// Samples per wall second through the link (play + record), or 0 before any.
    pub fn throughput_samples_per_s(&self) -> f64 {
        if self.segment_wall_s > 0.0 {
            self.samples as f64 / self.segment_wall_s
        } else {
            0.0
        }
    }

    /// The fastest host closed loop the link allows: one level set and two reads per
    /// tick with half the period spare, and never above [`HOST_LOOP_MAX_HZ`] (a loopback
    /// emulator answers in microseconds; a board over Ethernet in about a millisecond).
    pub fn host_loop_rate_hz(&self) -> f64 {
        if self.round_trip_ms > 0.0 {
            (1000.0 / (4.0 * self.round_trip_ms)).min(HOST_LOOP_MAX_HZ)
        } else {
            0.0
        }
    }

    /// The host loop's achieved rate, Hz (0 before any tick).
    pub fn host_loop_achieved_hz(&self) -> f64 {
        if self.host_wall_s > 0.0 {
            self.host_ticks as f64 / self.host_wall_s
        } else {
            0.0
        }
    }
}

pub(super) struct Link {
    stream: TcpStream,
    pending: Vec<u8>,
    pub(super) timeout: Duration,
}

impl Link {
    pub(super) fn open(address: &str, timeout: Duration) -> Result<Self, StageError> {
        let addrs: Vec<SocketAddr> = address
            .to_socket_addrs()
            .map_err(|e| StageError::Fault(format!("cannot resolve `{address}`: {e}")))?
            .collect();
        let mut last = None;
        for a in addrs {
            match TcpStream::connect_timeout(&a, timeout) {
                Ok(stream) => {
                    let _ = stream.set_nodelay(true);
                    stream
                        .set_read_timeout(Some(timeout))
                        .and_then(|()| stream.set_write_timeout(Some(timeout)))
                        .map_err(|e| StageError::Fault(format!("socket options: {e}")))?;
                    return Ok(Self {
                        stream,
                        pending: Vec::new(),
                        timeout,
                    });
                }
                Err(e) => last = Some(e),
            }
        }
        Err(StageError::Fault(format!(
            "cannot connect to the Red Pitaya at {address}: {}",
            last.map_or("no address".to_owned(), |e| e.to_string())
        )))
    }

    pub(super) fn send(&mut self, lines: &[String]) -> Result<(), StageError> {
        let mut bytes = Vec::new();
        for l in lines {
            bytes.extend_from_slice(l.as_bytes());
            bytes.extend_from_slice(scpi::TERMINATOR);
        }
        self.stream.write_all(&bytes).map_err(|e| {
            StageError::Fault(format!(
                "sending `{}`: {e}",
                lines.first().map_or("", |s| s.as_str())
            ))
        })
    }

    /// Reads more bytes into `pending`; errors name what was awaited.
    pub(super) fn fill(&mut self, what: &str, deadline: Instant) -> Result<(), StageError> {
        if Instant::now() > deadline {
            return Err(StageError::Fault(format!(
                "no reply to `{what}` within {} ms",
                self.timeout.as_millis()
            )));
        }
        let mut buf = [0u8; 65_536];
        match self.stream.read(&mut buf) {
            Ok(0) => Err(StageError::Fault(format!(
                "the board closed the connection while waiting for `{what}`"
            ))),
            Ok(n) => {
                self.pending.extend_from_slice(&buf[..n]);
                Ok(())
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                Err(StageError::Fault(format!(
                    "no reply to `{what}` within {} ms",
                    self.timeout.as_millis()
                )))
            }
            Err(e) => Err(StageError::Fault(format!(
                "reading the reply to `{what}`: {e}"
            ))),
        }
    }

    pub(super) fn read_line(&mut self, what: &str) -> Result<String, StageError> {
        let deadline = Instant::now() + self.timeout;
        loop {
            if let Some(i) = self.pending.windows(2).position(|w| w == scpi::TERMINATOR) {
                let line: Vec<u8> = self.pending.drain(..i + 2).take(i).collect();
                return String::from_utf8(line)
                    .map_err(|_| StageError::Fault(format!("the reply to `{what}` is not text")));
            }
            self.fill(what, deadline)?;
        }
    }

    pub(super) fn query(&mut self, q: &str) -> Result<String, StageError> {
        self.send(&[q.to_owned()])?;
        self.read_line(q)
    }

    pub(super) fn read_block(&mut self, what: &str) -> Result<Vec<u8>, StageError> {
        let deadline = Instant::now() + self.timeout;
        loop {
            match scpi::block_header(&self.pending)
                .map_err(|e| StageError::Fault(format!("reply to `{what}`: {e}")))?
            {
                Some((h, len)) if self.pending.len() >= h + len => {
                    let payload = self.pending[h..h + len].to_vec();
                    self.pending.drain(..h + len);
                    // The block is followed by the line terminator.
                    while self.pending.len() < 2 {
                        self.fill(what, deadline)?;
                    }
                    if &self.pending[..2] == scpi::TERMINATOR {
                        self.pending.drain(..2);
                    }
                    return Ok(payload);
                }
                _ => self.fill(what, deadline)?,
            }
        }
    }
}

/// What a link check found.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkReport {
    /// The board's identity.
    pub idn: String,
    /// Median `*IDN?` round trip, ms.
    pub round_trip_ms: f64,
    /// Samples per second through play + record.
    pub throughput_samples_per_s: f64,
    /// Sample rate of the segments, Hz.
    pub sample_rate_hz: f64,
    /// The fastest host loop the round trip allows, Hz.
    pub host_loop_rate_hz: f64,
    /// What the board can do (for the hand-over gate at the link's loop rate).
    pub capabilities: crate::stage::Capabilities,
}

/// Connects, plays one segment at 0 V, measures the link, and hands back the figures and
/// the connected board (its outputs at 0 V).
pub fn check_link(config: RedPitayaConfig) -> Result<(LinkReport, RedPitayaStage), StageError> {
    let mut stage = RedPitayaStage::connect(config)?;
    let zeros = vec![0.0; SEGMENT_LEN];
    let mut m = Measurement::default();
    let t = Instant::now();
    stage.run_block(&zeros, &zeros, &mut m)?;
    let wall = t.elapsed().as_secs_f64();
    stage.go_safe()?;
    let s = stage.stats().clone();
    let report = LinkReport {
        idn: stage.idn().trim().to_owned(),
        round_trip_ms: s.round_trip_ms,
        throughput_samples_per_s: SEGMENT_LEN as f64 / wall,
        sample_rate_hz: stage.capabilities().sample_rate_hz,
        host_loop_rate_hz: s.host_loop_rate_hz(),
        capabilities: stage.capabilities(),
    };
    Ok((report, stage))
}
