//! `track --out`: every tick streamed to a CSV as the run goes, written atomically (the
//! file appears only when the run is over and every row was written).

use super::*;

/// Runs with every tick streamed to `path` as CSV (atomically: the file appears only
/// when the run is over and written; a failed run or write leaves what was there).
pub(super) fn run_to_file(
    session: &Session,
    args: &TrackArgs,
    stage: &mut StageSource<'_>,
    keep: bool,
    corrections: &[[f64; 2]],
    path: &Path,
    observe: &mut dyn FnMut(&Sample),
) -> Result<RunRecord> {
    use piezo_workbench::worker::recorder::{SAMPLES_CSV_HEADER, write_sample_row};
    let header = [
        format!("# piezo-workbench track, controller {}", args.mode.name()),
        SAMPLES_CSV_HEADER.to_owned(),
    ];
    // The trips are known only at the end; they are in the printed figures.
    stream_csv(path, &header, |rows| {
        run(session, args, stage, keep, corrections, &mut |s| {
            observe(s);
            rows.row(|mut w| write_sample_row(&mut w, s));
        })
    })
}

/// A CSV being streamed: rows go to the file until one fails to write, and that error
/// is kept (the run may go on; the file will not be kept).
pub(super) struct RowWriter<'a> {
    w: &'a mut dyn std::io::Write,
    error: Option<std::io::Error>,
}

impl RowWriter<'_> {
    /// Writes one row unless an earlier one failed; whether all rows so far were
    /// written.
    pub(super) fn row(
        &mut self,
        write: impl FnOnce(&mut dyn std::io::Write) -> std::io::Result<()>,
    ) -> bool {
        if self.error.is_none()
            && let Err(e) = write(&mut *self.w)
        {
            self.error = Some(e);
        }
        self.error.is_none()
    }
}

/// Runs `run` with its rows streamed to `path` after the `header` lines, written
/// atomically: the file appears only when the run is over and every row was written; a
/// failed run or write leaves what was there.
pub(super) fn stream_csv<T>(
    path: &Path,
    header: &[String],
    run: impl FnOnce(&mut RowWriter<'_>) -> Result<T>,
) -> Result<T> {
    use std::io::Write as _;
    let mut outcome: Option<Result<T>> = None;
    let written = piezo_workbench::atomic_file::write_with(path, |file| {
        let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
        for line in header {
            writeln!(w, "{line}")?;
        }
        let mut rows = RowWriter {
            w: &mut w,
            error: None,
        };
        let result = run(&mut rows);
        if let Some(e) = rows.error.take() {
            return Err(e);
        }
        let failed = result.is_err();
        outcome = Some(result);
        if failed {
            return Err(std::io::Error::other("the run failed"));
        }
        w.flush()
    });
    match (outcome, written) {
        (Some(Err(e)), _) => Err(e),
        (Some(Ok(r)), Ok(())) => Ok(r),
        (_, Err(e)) => Err(anyhow!("{}: {e}", path.display())),
        (None, Ok(())) => Err(anyhow!("{}: the run did not start", path.display())),
    }
}
