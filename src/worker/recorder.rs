//! The recorder: the last N seconds of telemetry in a ring buffer, exportable as CSV.

use std::collections::VecDeque;
use std::io::Write as _;
use std::path::Path;

use crate::control::Sample;

/// A bounded history of control ticks.
#[derive(Debug, Clone)]
pub struct Recorder {
    samples: VecDeque<Sample>,
    capacity: usize,
}

impl Recorder {
    /// Keeps the last `seconds` at `rate_hz` ticks per second.
    pub fn new(seconds: f64, rate_hz: f64) -> Self {
        let capacity = ((seconds * rate_hz).ceil() as usize).max(1);
        Self {
            samples: VecDeque::with_capacity(capacity),
            capacity,
        }
    }

    /// Adds a tick, dropping the oldest when full.
    pub fn push(&mut self, s: Sample) {
        if self.samples.len() == self.capacity {
            self.samples.pop_front();
        }
        self.samples.push_back(s);
    }

    /// Ticks held.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The most ticks it holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The ticks, oldest first.
    pub fn iter(&self) -> impl Iterator<Item = &Sample> {
        self.samples.iter()
    }

    /// Forgets everything.
    pub fn clear(&mut self) {
        self.samples.clear();
    }

    /// Writes the history as CSV (atomically), returning the rows written.
    pub fn export_csv(&self, path: &Path, header_comment: &str) -> std::io::Result<usize> {
        write_samples_csv(path, header_comment, self.samples.iter())
    }
}

/// The column header of a samples CSV.
pub const SAMPLES_CSV_HEADER: &str = "t_s,ref_x_um,ref_y_um,x_um,y_um,x_v,y_v,err_x_um,err_y_um";

/// One tick as a row of a samples CSV.
pub fn write_sample_row(w: &mut impl std::io::Write, s: &Sample) -> std::io::Result<()> {
    write_sample_fields(w, s)?;
    writeln!(w)
}

/// One tick's [`SAMPLES_CSV_HEADER`] fields, without the line's end (a run that adds
/// columns of its own writes them after).
pub fn write_sample_fields(w: &mut impl std::io::Write, s: &Sample) -> std::io::Result<()> {
    write!(
        w,
        "{:.6},{:.5},{:.5},{:.5},{:.5},{:.4},{:.4},{:.5},{:.5}",
        s.t_s,
        s.reference_um[0],
        s.reference_um[1],
        s.measured_um[0],
        s.measured_um[1],
        s.voltage_v[0],
        s.voltage_v[1],
        s.error_um[0],
        s.error_um[1]
    )
}

/// Writes control ticks as CSV — [`SAMPLES_CSV_HEADER`] after `#` comment lines —
/// atomically; returns the rows written. The one format for the recorder and for
/// `track --out` (which streams the same rows with [`write_sample_row`]).
pub fn write_samples_csv<'a>(
    path: &Path,
    header_comment: &str,
    samples: impl Iterator<Item = &'a Sample>,
) -> std::io::Result<usize> {
    let mut text = Vec::new();
    for line in header_comment.lines() {
        writeln!(text, "# {line}")?;
    }
    writeln!(text, "{SAMPLES_CSV_HEADER}")?;
    let mut rows = 0;
    for s in samples {
        write_sample_row(&mut text, s)?;
        rows += 1;
    }
    crate::atomic_file::write(path, &text)?;
    Ok(rows)
}
