//! The SCPI subsystems the emulated board answers, in short or long form and any case:
//! the IEEE 488.2 common commands Red Pitaya's Python client uses (`*IDN?`, `*RST`,
//! `*CLS`, `*STB?`, `*ESR?`, `*ESE`, `*OPC`, `*OPC?`), the error queue (`SYST:ERR?`,
//! `SYST:ERR:NEXT?`, `SYST:ERR:COUN?`), `SOUR<n>:…`, `OUTPUT<n>:STATE`, `ACQ:…` and
//! `ACQ:SOUR<n>:DATA?`.
//!
//! A command the board cannot carry out pushes its error (IEEE 488.2 / SCPI-99 codes:
//! −113 undefined header, −222 data out of range, …) and sets its event bit. A query
//! that fails that way still answers, with an empty line: Red Pitaya's documentation
//! does not say what the board sends then, and an empty line lets a client's read
//! return at once and its `check_error` (`*STB?`, then `SYST:ERR:NEXT?`) find the error,
//! where silence would leave it waiting for its timeout.

use super::*;

impl Board {
    /// Handles one received line (`;`-separated commands); returns the replies.
    pub fn handle_line(&mut self, line: &str) -> Vec<Vec<u8>> {
        scpi::split_commands(line)
            .filter_map(scpi::parse)
            .filter_map(|p| self.handle(&p))
            .collect()
    }

    /// Handles one command; returns the reply bytes of a query.
    pub(crate) fn handle(&mut self, p: &Parsed) -> Option<Vec<u8>> {
        self.commands += 1;
        self.catch_up();
        let ch = p.channel.map(|c| usize::from(c.clamp(1, 2)) - 1);
        let arg = p.args.trim().to_ascii_uppercase();
        let number = || p.args.trim().parse::<f64>().ok();
        let text = |s: String| Some(s.into_bytes());
        macro_rules! bad {
            ($code:expr, $msg:expr) => {{
                self.push_error($code, $msg);
                return p.query.then(Vec::new);
            }};
        }
        match (p.header.as_str(), p.query) {
            ("*IDN", true) => text("REDPITAYA,INSTR2020,0,piezo-workbench emulator".into()),
            ("*RST", false) | ("GEN:RST", false) => {
                self.outputs = [Output::default(), Output::default()];
                self.note_levels();
                None
            }
            ("SYST:ERR", true) | ("SYST:ERR:NEXT", true) => {
                let (code, msg) = self.errors.pop_front().unwrap_or((0, "No error".into()));
                text(format!("{code},\"{msg}\""))
            }
            ("SYST:ERR:COUN", true) => text(self.errors.len().to_string()),
            ("*STB", true) => text(self.status_byte().to_string()),
            ("*ESR", true) => {
                let esr = self.esr;
                self.esr = 0;
                text(esr.to_string())
            }
            ("*ESE", false) => match number() {
                Some(v) if (0.0..=255.0).contains(&v) && v.fract() == 0.0 => {
                    self.ese = v as u8;
                    None
                }
                _ => bad!(-222, format!("*ESE {}: expected 0 to 255", p.args)),
            },
            ("*ESE", true) => text(self.ese.to_string()),
            ("*CLS", false) => {
                self.errors.clear();
                self.esr = 0;
                None
            }
            // Every command completes before the next is read.
            ("*OPC", false) => {
                self.esr |= ESR_OPERATION_COMPLETE;
                None
            }
            ("*OPC", true) => text("1".into()),
            ("ACQ:RST", false) => {
                self.armed = false;
                self.triggered = false;
                self.fill_at = None;
                None
            }
            ("ACQ:DEC", false) => match number() {
                Some(d) if (1.0..=65_536.0).contains(&d) && d.fract() == 0.0 => {
                    self.decimation = d as u32;
                    None
                }
                _ => bad!(-222, format!("ACQ:DEC {}: data out of range", p.args)),
            },
            ("ACQ:DEC", true) => text(self.decimation.to_string()),
            ("ACQ:DATA:FORM", false) => match arg.as_str() {
                "BIN" => {
                    self.binary = true;
                    None
                }
                "ASCII" => {
                    self.binary = false;
                    None
                }
                _ => bad!(
                    -224,
                    format!("ACQ:DATA:FORMAT {}: illegal parameter", p.args)
                ),
            },
            ("ACQ:DATA:FORM", true) => text(if self.binary { "BIN" } else { "ASCII" }.into()),
            ("ACQ:DATA:UNIT", false) => match arg.as_str() {
                "VOLTS" => None,
                _ => bad!(
                    -224,
                    format!("ACQ:DATA:UNITS {}: only VOLTS is emulated", p.args)
                ),
            },
            ("ACQ:DATA:UNIT", true) => text("VOLTS".into()),
            ("ACQ:DATA:BYTE:ORD", false) => match arg.as_str() {
                "BEND" => {
                    self.order = ByteOrder::Big;
                    None
                }
                "LEND" => {
                    self.order = ByteOrder::Little;
                    None
                }
                _ => bad!(
                    -224,
                    format!("ACQ:DATA:BYTE:ORDER {}: illegal parameter", p.args)
                ),
            },
            ("ACQ:TRIG:DLY", false) => None,
            ("ACQ:STAR", false) => {
                self.armed = true;
                self.triggered = false;
                self.fill_at = None;
                None
            }
            ("ACQ:STOP", false) => {
                self.armed = false;
                None
            }
            ("ACQ:TRIG", false) => {
                self.trigger_source = arg.clone();
                if arg == "NOW" && self.armed {
                    self.acquire(false);
                }
                None
            }
            ("ACQ:TRIG:STAT", true) => text(if self.triggered { "TD" } else { "WAIT" }.into()),
            ("ACQ:TRIG:FILL", true) => {
                let full = self.fill_at.is_some_and(|t| Instant::now() >= t);
                text(if full { "1" } else { "0" }.into())
            }
            ("ACQ:SOUR:DATA", true) => {
                let Some(c) = ch else {
                    bad!(-113, "ACQ:SOUR<n>:DATA? needs a channel")
                };
                if let Some(t) = self.fill_at {
                    let now = Instant::now();
                    if t > now {
                        std::thread::sleep(t - now);
                    }
                }
                let data = &self.buffers[c];
                if data.is_empty() {
                    bad!(-200, "no acquisition to read");
                }
                if self.binary {
                    let mut b = scpi::encode_block(data, self.order);
                    b.extend_from_slice(scpi::TERMINATOR);
                    Some(b)
                } else {
                    text(scpi::format_list(data))
                }
            }
            ("SOUR:VOLT:OFFS", true) => {
                let Some(c) = ch else {
                    bad!(-113, "SOUR<n>:VOLT:OFFS? needs a channel")
                };
                text(format!("{}", self.outputs[c].offset))
            }
            ("ACQ:SOUR:DATA:LAT:N", true) => {
                let Some(c) = ch else {
                    bad!(-113, "ACQ:SOUR<n>:DATA:LAT:N? needs a channel")
                };
                let Some(n) = number().filter(|n| *n >= 1.0 && *n <= SEGMENT_LEN as f64) else {
                    bad!(
                        -222,
                        format!(
                            "ACQ:SOUR<n>:DATA:LAT:N? {}: expected 1 to {SEGMENT_LEN}",
                            p.args
                        )
                    )
                };
                if !self.config.real_time {
                    // As fast as possible, the plant moves only while a host loop holds a
                    // level: by the wall time since the last read (at most 1 s).
                    let since = self
                        .last_read
                        .map_or(0.0, |t| t.elapsed().as_secs_f64().min(1.0));
                    self.hold(since);
                }
                self.last_read = Some(Instant::now());
                let keep = &self.recent[c];
                if keep.is_empty() {
                    bad!(-200, "no samples acquired yet");
                }
                let n = (n as usize).min(keep.len());
                let data: Vec<f32> = keep.iter().skip(keep.len() - n).copied().collect();
                if self.binary {
                    let mut b = scpi::encode_block(&data, self.order);
                    b.extend_from_slice(scpi::TERMINATOR);
                    Some(b)
                } else {
                    text(scpi::format_list(&data))
                }
            }
            ("SOUR:FUNC", false) => {
                if ch.is_none() {
                    bad!(-113, "SOUR<n>:FUNC needs a channel");
                }
                None
            }
            ("SOUR:VOLT", false)
            | ("SOUR:VOLT:OFFS", false)
            | ("SOUR:FREQ:FIX", false)
            | ("SOUR:BURS:NCYC", false) => {
                let (Some(c), Some(v)) = (ch, number()) else {
                    bad!(
                        -222,
                        format!("{} {}: needs a channel and a number", p.header, p.args)
                    )
                };
                let o = &mut self.outputs[c];
                match p.header.as_str() {
                    "SOUR:VOLT" => o.amplitude = v.clamp(0.0, 1.0),
                    "SOUR:VOLT:OFFS" => o.offset = v.clamp(-1.0, 1.0),
                    "SOUR:FREQ:FIX" => o.freq_hz = v.max(1e-3),
                    _ => o.cycles = v.max(1.0) as u32,
                }
                self.note_levels();
                None
            }
            ("SOUR:BURS:STAT", false) => {
                let Some(c) = ch else {
                    bad!(-113, "SOUR<n>:BURS:STAT needs a channel")
                };
                self.outputs[c].burst = arg == "BURST" || arg == "ON";
                None
            }
            ("SOUR:TRAC:DATA:DATA", false) => {
                let Some(c) = ch else {
                    bad!(-113, "SOUR<n>:TRAC:DATA:DATA needs a channel")
                };
                match scpi::parse_list(&p.args) {
                    Ok(v)
                        if !v.is_empty()
                            && v.len() <= SEGMENT_LEN
                            && v.iter().all(|x| x.abs() <= 1.0) =>
                    {
                        let n = v.len();
                        // Shorter tables are stretched over the buffer, as the board does.
                        self.outputs[c].table = (0..SEGMENT_LEN)
                            .map(|i| f64::from(v[i * n / SEGMENT_LEN]))
                            .collect();
                        self.outputs[c].played_last = None;
                        self.note_levels();
                        None
                    }
                    Ok(v) => bad!(
                        -222,
                        format!(
                            "waveform of {} values: expected 1 to {SEGMENT_LEN} values within ±1 V",
                            v.len()
                        )
                    ),
                    Err(e) => bad!(-222, format!("waveform: {e}")),
                }
            }
            ("SOUR:TRIG:INT", false) => {
                if let Some(i) = self
                    .faults
                    .iter()
                    .position(|f| *f == Fault::LoseNextTrigger)
                {
                    self.faults.remove(i);
                    return None;
                }
                if self.armed && self.trigger_source.starts_with("AWG") {
                    self.acquire(true);
                } else {
                    // Generator fired without an armed acquisition: the plant still moves.
                    let armed = self.armed;
                    self.acquire(true);
                    self.triggered = armed && self.triggered;
                }
                None
            }
            ("OUTP:STAT", false) => {
                let Some(c) = ch else {
                    bad!(-113, "OUTPUT<n>:STATE needs a channel")
                };
                self.outputs[c].enabled = arg == "ON" || arg == "1";
                if !self.outputs[c].enabled {
                    self.outputs[c].played_last = None;
                }
                self.note_levels();
                None
            }
            ("OUTP:STAT", true) => {
                let Some(c) = ch else {
                    bad!(-113, "OUTPUT<n>:STATE? needs a channel")
                };
                text(if self.outputs[c].enabled { "ON" } else { "OFF" }.into())
            }
            _ => {
                let q = if p.query { "?" } else { "" };
                bad!(-113, format!("undefined header {}{q}", p.header))
            }
        }
    }
}
