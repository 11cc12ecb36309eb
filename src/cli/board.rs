//! `board`: the session's designed damping loop as PyRPL's IIR module would hold it —
//! re-discretised at the module's rate, split into parallel sections, rounded to the
//! board's fixed point — with the designed against the rounded poles and response.
//! Nothing is sent to a board: this is the check a loader makes before it writes.

use anyhow::{Result, anyhow};
use piezo_workbench::stage::Axis;
use piezo_workbench::stage::pyrpl::iir::{self, IirFormat, Quantised};
use serde::Serialize;

use super::table::{Row, emit, row};
use super::{JsonOpt, SessionOpt};

/// `board` arguments.
#[derive(Debug, clap::Args)]
pub struct BoardArgs {
    #[command(flatten)]
    pub session: SessionOpt,
    /// The IIR module's decimation from 125 MHz (5 … 1023): it runs at 125 MHz / loops.
    #[arg(long, default_value_t = 1023)]
    pub loops: u32,
    /// Coefficient bits (the board's IIRBITS; PyRPL's bitstream: 32).
    #[arg(long, default_value_t = IirFormat::PYRPL.bits)]
    pub bits: u32,
    /// Fractional bits (IIRSHIFT; PyRPL's bitstream: 29).
    #[arg(long, default_value_t = IirFormat::PYRPL.shift)]
    pub shift: u32,
    #[command(flatten)]
    pub json: JsonOpt,
}

#[derive(Serialize)]
struct AxisReport {
    axis: &'static str,
    /// The damping block's own gain (V/µm for PPF, 1 for IRC), applied outside the IIR.
    damping_gain: f64,
    #[serde(flatten)]
    quantised: Quantised,
    /// The whole loop (PI and damping, as the loader lays it onto the modules) broken at
    /// the plant input, on the session's measured plant, with the IIR designed and
    /// rounded (absent without a measured plant, or for a loop the modules cannot run:
    /// `margins_note` says which).
    margins: Option<piezo_workbench::board::plan::BoardMargins>,
    /// Why `margins` is absent.
    #[serde(skip_serializing_if = "Option::is_none")]
    margins_note: Option<String>,
}

#[derive(Serialize)]
struct BoardReport {
    structure: &'static str,
    loops: u32,
    module_rate_hz: f64,
    axes: Vec<AxisReport>,
}

impl BoardArgs {
    /// Runs the check and prints the report.
    pub fn run(&self) -> Result<()> {
        let session = self.session.load()?;
        let format = IirFormat {
            bits: self.bits,
            shift: self.shift,
            ..IirFormat::PYRPL
        };
        if !(2..=64).contains(&format.bits) || format.shift >= format.bits {
            return Err(anyhow!(
                "--bits {} --shift {}: need 2 ≤ bits ≤ 64 and shift < bits",
                format.bits,
                format.shift
            ));
        }
        let mut axes = Vec::new();
        let mut rows: Vec<Row> = Vec::new();
        let mut dt_s = 0.0;
        for (name, axis) in [("x", Axis::X), ("y", Axis::Y)] {
            let design = session.control.design(axis);
            let (sections, dt) =
                piezo_workbench::board::plan::damping_sections(&design, self.loops)?;
            dt_s = dt;
            if sections.is_empty() {
                return Err(anyhow!(
                    "the session's {} structure has no damping block to put on the board's IIR",
                    session.control.structure.name()
                ));
            }
            let mut freqs = vec![10.0, 100.0, 1000.0];
            if let Some(plant) = &session.plant {
                let m = if axis == Axis::X { &plant.x } else { &plant.y };
                freqs.extend(m.modes.iter().map(|mode| mode.freq_hz));
            }
            let q = iir::quantise(&sections, &format, dt, &freqs)
                .map_err(|e| anyhow!("axis {name}: {e}"))?;
            let moved = q.poles.iter().map(|p| p.moved).fold(0.0, f64::max);
            let radius = q.poles.iter().map(|p| p.radius).fold(0.0, f64::max);
            rows.push(row(
                format!("{name}: sections"),
                q.quantised.len() as f64,
                0,
                "",
                "",
            ));
            rows.push(row(
                format!("{name}: largest pole shift"),
                moved,
                12,
                "",
                "",
            ));
            rows.push(row(
                format!("{name}: largest pole radius"),
                radius,
                12,
                "",
                "",
            ));
            rows.push(row(
                format!("{name}: response change"),
                q.worst_gain_change_db,
                6,
                "dB",
                "",
            ));
            rows.push(row(
                format!("{name}: phase change"),
                q.worst_phase_change_deg,
                6,
                "°",
                "",
            ));
            let hw = &session.hardware;
            let (margins, margins_note) = match (
                piezo_workbench::board::plan::plan(
                    &session.control,
                    axis,
                    hw,
                    self.loops,
                    &format,
                    [hw.amplifier_min_v, hw.amplifier_max_v],
                ),
                &session.plant,
            ) {
                (Ok(plan), Some(plant)) => {
                    let m = piezo_workbench::board::plan::predicted_margins(
                        &plan,
                        hw,
                        plant.axis(axis),
                    );
                    for (what, l) in [("designed", m.designed), ("rounded", m.quantised)] {
                        rows.push(row(
                            format!("{name}: gain margin at the plant input, {what}"),
                            l.gain_margin_db,
                            3,
                            "dB",
                            "",
                        ));
                        rows.push(row(
                            format!("{name}: phase margin at the plant input, {what}"),
                            l.phase_margin_deg,
                            2,
                            "°",
                            "",
                        ));
                        rows.push(row(
                            format!("{name}: Ms at the plant input, {what}"),
                            l.ms_db,
                            2,
                            "dB",
                            "",
                        ));
                        rows.push(row(
                            format!("{name}: disk margin at the plant input, {what}"),
                            l.disk_margin,
                            3,
                            "",
                            "",
                        ));
                    }
                    (Some(m), None)
                }
                (Ok(_), None) => (None, Some("the session has no measured plant".to_owned())),
                (Err(e), _) => (None, Some(e.to_string())),
            };
            axes.push(AxisReport {
                axis: name,
                damping_gain: piezo_workbench::control::export::export_axis(name, &design, dt)
                    .damping
                    .gain,
                quantised: q,
                margins,
                margins_note,
            });
        }
        let report = BoardReport {
            structure: session.control.structure.name(),
            loops: self.loops,
            module_rate_hz: 1.0 / dt_s,
            axes,
        };
        emit(
            self.json.json,
            &report,
            &format!(
                "{} damping on the board's IIR at {:.0} Hz (loops {})",
                report.structure, report.module_rate_hz, self.loops
            ),
            &rows,
        )
    }
}
