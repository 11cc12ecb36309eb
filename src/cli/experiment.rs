//! `experiment`, `simulate` and `record`: open-loop work on the simulated stage.

use std::path::Path;

use anyhow::{Context, Result};
use piezo_workbench::drive_file::{Drive, write_positions};
use piezo_workbench::experiments::record::{RecordSettings, record_sweep};
use piezo_workbench::experiments::{hysteresis_loop, staircase, sweep, travel};
use piezo_workbench::stage::{Stage, run_waveform};

use super::table::{Row, emit, row};
use super::{load_session, open_stage, sim_stage};

/// Which open-loop test.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum Which {
    /// 150 V on one axis: travel and cross-axis coupling.
    Travel,
    /// 2 V stepped-sine sweep 0.1–500 Hz: resonances.
    Sweep,
    /// 0–3 V staircase: resolution.
    Staircase,
    /// 0–130 V sine at 0.5 Hz: hysteresis loop width.
    Loop,
}

/// Runs one of the paper's open-loop tests.
pub fn experiment(which: Which, session: Option<&Path>, json: bool, stage: &str) -> Result<()> {
    let session = load_session(session)?;
    let mut stage = open_stage(stage, &session)?;
    let result = run_experiment(which, stage.as_mut(), json);
    let safe = stage.go_safe();
    result?;
    safe.context("returning the stage to 0 V")?;
    Ok(())
}

fn run_experiment(which: Which, stage: &mut dyn Stage, json: bool) -> Result<()> {
    match which {
        Which::Travel => {
            let r =
                travel::run(stage, &travel::TravelSettings::default()).context("travel test")?;
            emit(
                json,
                &r,
                "Travel and coupling at 150 V (one axis driven, the other at 0 V)",
                &[
                    row("travel X", r.travel_x_um, 2, "µm", "53.76"),
                    row("travel Y", r.travel_y_um, 2, "µm", "53.92"),
                    row("coupling X→Y", r.coupling_x_pct, 2, "%", "2.28"),
                    row("coupling Y→X", r.coupling_y_pct, 2, "%", "1.98"),
                ],
            )
        }
        Which::Sweep => {
            let r =
                sweep::run(stage, &sweep::SweepSettings::default()).context("frequency sweep")?;
            let paper = ["356.96", "422.37", "424.00"];
            let rows: Vec<Row> = r
                .modes_hz
                .iter()
                .enumerate()
                .map(|(i, &f)| {
                    row(
                        ["mode 1", "mode 2", "mode 3"][i.min(2)],
                        f,
                        2,
                        "Hz",
                        paper[i.min(2)],
                    )
                })
                .collect();
            emit(
                json,
                &r,
                "Resonances found in a 2 V stepped-sine sweep, 0.1–500 Hz",
                &rows,
            )
        }
        Which::Staircase => {
            let r = staircase::run(stage, &staircase::StaircaseSettings::default())
                .context("staircase test")?;
            emit(
                json,
                &r,
                "Resolution from a 0–3 V staircase (6σ of plateau fluctuation)",
                &[
                    row("resolution", r.resolution_nm, 1, "nm", "30"),
                    row("resolution X", r.resolution_x_nm, 1, "nm", ""),
                    row("resolution Y", r.resolution_y_nm, 1, "nm", ""),
                    row("largest p-p", r.peak_to_peak_nm, 1, "nm", ""),
                    row("step X", r.step_x_nm, 1, "nm", ""),
                    row("step Y", r.step_y_nm, 1, "nm", ""),
                ],
            )
        }
        Which::Loop => {
            let r = hysteresis_loop::run(stage, &hysteresis_loop::LoopSettings::default())
                .context("loop test")?;
            emit(
                json,
                &r,
                "Open-loop hysteresis, 0–130 V sine at 0.5 Hz",
                &[
                    row("loop width", r.loop_width_pct, 2, "%", ""),
                    row("width X", r.x.width_um, 2, "µm", ""),
                    row("width Y", r.y.width_um, 2, "µm", ""),
                    row("range X", r.x.range_um, 2, "µm", ""),
                    row("range Y", r.y.range_um, 2, "µm", ""),
                ],
            )
        }
    }
}

/// Runs a voltage file through the simulated stage.
pub fn simulate(session: Option<&Path>, input: &Path, out: &Path) -> Result<()> {
    let session = load_session(session)?;
    let mut stage = sim_stage(&session)?;
    let drive = Drive::read(input)?;
    let (x_v, y_v) = drive.resampled(stage.capabilities().sample_rate_hz);
    let m = run_waveform(&mut stage, &x_v, &y_v).context("running the drive through the stage")?;
    stage.go_safe().context("returning the stage to 0 V")?;
    write_positions(out, &x_v, &y_v, &m)?;
    eprintln!("wrote {} samples to {}", m.len(), out.display());
    Ok(())
}

/// Records an identification sweep from the simulated stage.
pub fn record(session: Option<&Path>, settings: &RecordSettings, out: &Path) -> Result<()> {
    let session = load_session(session)?;
    let mut stage = sim_stage(&session)?;
    let sweep = record_sweep(&mut stage, settings).context("recording the sweep")?;
    piezo_workbench::sweep::write(out, &sweep)?;
    eprintln!("wrote {} rows to {}", sweep.len(), out.display());
    Ok(())
}
