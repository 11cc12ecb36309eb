//! The auto-tuner: for a chosen feedback structure, the parameters that maximise the
//! closed-loop bandwidth (or minimise the error over a reference band) subject to
//! margins of the loop the amplifier and the stage close — on the session's measured
//! plant, and robustly on a family of plants around it: each mode moved by ±10 %, every
//! damping ratio scaled by 0.5–2 (a payload changes both: Fleming & Leang, *Design,
//! Modeling and Control of Nanopositioning Systems*, ch. 2 and 9), and the plant's gain
//! anywhere in ×0.7–1.4 (the small-signal slope of a stack moves by about ±40 % with
//! stroke and position, between a minor loop and the large-signal branch).
//!
//! The constraints, all on `L = K_y·G` broken at the plant input (Skogestad &
//! Postlethwaite §2.4, what the tuner reports as `plant_input`):
//! - on the measured plant: gain margin ≥ 6 dB, phase margin ≥ 45°, Ms = max |1/(1 + L)|
//!   ≤ 6 dB, and the damping loop alone (tracking open) with the same gain and phase
//!   margins;
//! - on every plant of the family, at every gain of the span: stable (Nyquist) with
//!   Ms ≤ 8 dB;
//! - everywhere, the reference-to-output peak |T| ≤ 1 dB, a guard on the step's
//!   overshoot that the margins of a two-degree-of-freedom loop do not bound;
//! - for a damping structure, on the measured plant, the input-disturbance response
//!   |G·S|/|G(0)| peaking at most 17 dB: a damping loop must damp, and the internal
//!   model and the learning, which run on that path, need it under 20 dB (3 dB left for
//!   their own, finer grids).
//!
//! The search: each structure's parameters are mapped to a unit box, in logarithmic
//! coordinates scaled by what the measured plant says (its DC gain, its dominant mode),
//! never by constants of the default stage. Nelder–Mead runs from a fixed set of starts
//! (a seeded low-discrepancy design), on a penalised cost; the best is polished and then
//! checked on fine grids. Everything is deterministic: the same plant gives the same
//! design.

use std::f64::consts::PI;
use std::time::Instant;

use rand::{RngExt, SeedableRng};
use serde::Serialize;

use super::controller::ControlConfig;
use super::feedback::{AxisDesign, Damping, MAX_NOTCHES, NotchConfig, Structure};
use super::pid::PidGains;
use super::tuning::{LoopFigures, MODE_GRID_POINTS, PlantGrid};
use crate::identify::refine::NelderMead;
use crate::plant::{AxisPlant, PlantModel};

mod search;
mod step;
use search::{Space, band_error, family, grids, judge};
pub use step::{STEP_WINDOW_S, StepPrediction, StepSpec, predicted_step, predicted_step_trace};

/// What the tuner optimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    /// The largest closed-loop −3 dB bandwidth on the measured plant.
    #[default]
    Bandwidth,
    /// The least integrated |e/r| = |1 − T| over the reference band (log-spaced).
    Iae,
}

impl Objective {
    /// Both.
    pub const ALL: [Objective; 2] = [Objective::Bandwidth, Objective::Iae];

    /// The CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Objective::Bandwidth => "bandwidth",
            Objective::Iae => "iae",
        }
    }
}

crate::choice::named_choice!(Objective, "objective", &Objective::ALL);

/// The constraints (the module's doc says where each is read).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Constraints {
    /// Least gain margin at the plant input on the measured plant, dB.
    pub gain_margin_db: f64,
    /// Least phase margin at the plant input on the measured plant, degrees.
    pub phase_margin_deg: f64,
    /// Largest max |1/(1 + L)| at the plant input on the measured plant, dB.
    pub ms_db: f64,
    /// Largest max |1/(1 + L)| at the plant input on every plant of the family and every
    /// gain of the span, dB.
    pub family_ms_db: f64,
    /// Largest peak |T| (reference to output) on every plant of the family, dB.
    pub peak_t_db: f64,
    /// For a damping structure (IRC, PPF), the largest peak of |G·S|/|G(0)| on the
    /// measured plant, dB: the modes damped, not only kept stable (the internal model
    /// and the learning run on that path and need it under 20 dB; 17 dB leaves them 3).
    pub input_disturbance_peak_db: f64,
}

impl Default for Constraints {
    fn default() -> Self {
        Self {
            gain_margin_db: 6.0,
            phase_margin_deg: 45.0,
            ms_db: 6.0,
            family_ms_db: 8.0,
            peak_t_db: 1.0,
            input_disturbance_peak_db: 17.0,
        }
    }
}

/// The family of plants the constraints must hold on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Family {
    /// Each mode's frequency is scaled by 1 − this and 1 + this (and kept).
    pub freq_spread: f64,
    /// Every damping ratio is scaled by this range's ends (and kept).
    pub damping_scale: (f64, f64),
    /// The plant's gain (all of it: DC gain, feedthrough and every mode) anywhere in
    /// this range, on every member: what hysteresis does to the stack's small-signal
    /// slope. (1, 1) for none.
    pub dc_gain_span: (f64, f64),
}

impl Default for Family {
    fn default() -> Self {
        Self {
            freq_spread: 0.10,
            damping_scale: (0.5, 2.0),
            dc_gain_span: (0.7, 1.4),
        }
    }
}

impl Family {
    /// The gain span as the walk reads it (`None` when it is only the nominal gain).
    pub(crate) fn span(&self) -> Option<(f64, f64)> {
        let (lo, hi) = self.dc_gain_span;
        (lo != 1.0 || hi != 1.0).then_some((lo.min(hi), lo.max(hi)))
    }
}

/// How to tune.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TuneSettings {
    /// The structure.
    pub structure: Structure,
    /// The objective.
    pub objective: Objective,
    /// The constraints.
    pub constraints: Constraints,
    /// The plant family.
    pub family: Family,
    /// The step the design should take on the measured plant (`None`: no step
    /// constraint). When no design meets it together with the margins, the tuner says
    /// so and returns the best design that meets the margins alone.
    pub step: Option<StepSpec>,
    /// The reference band of the `iae` objective, Hz.
    pub iae_band_hz: (f64, f64),
    /// Nelder–Mead starts.
    pub starts: usize,
    /// Cost evaluations per start.
    pub evaluations_per_start: usize,
}

impl Default for TuneSettings {
    fn default() -> Self {
        Self {
            structure: Structure::Irc,
            objective: Objective::Bandwidth,
            constraints: Constraints::default(),
            family: Family::default(),
            step: Some(StepSpec::default()),
            iae_band_hz: (1.0, 100.0),
            starts: 16,
            evaluations_per_start: 220,
        }
    }
}

/// Why tuning failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TuneError {
    /// No measured plant.
    #[error(
        "the session has no measured plant to tune on: measure it first (`piezo-workbench experiment sweep --save-session FILE`, or \"Measure plant\" in the PID-tuning panel)"
    )]
    NoPlant,
    /// The plant has no modes (a notch or damping loop has nothing to act on).
    #[error(
        "the {axis} plant has no identified mode, so a {structure} design has nothing to act on"
    )]
    NoModes {
        /// Axis name.
        axis: &'static str,
        /// Structure name.
        structure: &'static str,
    },
    /// Nothing met the constraints.
    #[error(
        "no {structure} design for {axis} meets the constraints on every plant of the family (closest: {closest})"
    )]
    Infeasible {
        /// Axis name.
        axis: &'static str,
        /// Structure name.
        structure: &'static str,
        /// What the best candidate missed.
        closest: String,
    },
    /// Cancelled.
    #[error("tuning was cancelled")]
    Cancelled,
}

/// The worst figures over the family (the measured plant included).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Robust {
    /// Plants checked.
    pub plants: usize,
    /// Whether every one is stable.
    pub all_stable: bool,
    /// Least gain margin, dB.
    pub gain_margin_db: f64,
    /// Least phase margin, degrees.
    pub phase_margin_deg: f64,
    /// Largest Ms, dB.
    pub ms_db: f64,
    /// Largest peak |T|, dB.
    pub peak_t_db: f64,
    /// Least and largest bandwidth, Hz.
    pub bandwidth_hz: (f64, f64),
    /// The worst margins of the physical loop (`L = K_y·G`, broken at the plant input)
    /// over the family, figure by figure.
    pub plant_input: crate::control::tuning::LoopMargins,
    /// Whether every member stays stable at every plant gain of the family's span.
    pub span_stable: bool,
    /// The largest max |1/(1 + g·L)| over the members and the span's ends, dB.
    pub span_ms_db: f64,
}

/// One axis's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AxisTune {
    /// The design.
    pub design: AxisDesign,
    /// Its figures on the measured plant.
    pub predicted: LoopFigures,
    /// The objective's value on the measured plant (Hz for bandwidth, mean |e/r| for iae).
    pub objective_value: f64,
    /// Its worst figures over the family.
    pub robust: Robust,
    /// The step it takes on the measured plant's model (if a step spec was given).
    pub step: Option<StepPrediction>,
    /// The constraint nearest its limit, and on which plant (or the parameter at its
    /// bound when no constraint is within 5 %).
    pub active_constraint: String,
    /// The bandwidth on the measured plant of the best design found without the
    /// family's gain span, Hz: what the span costs (a search from this design and the
    /// box's centre with the span left out). The design's own bandwidth where the span
    /// binds nothing (its constraints have more than 5 % slack).
    pub bandwidth_without_gain_span_hz: f64,
    /// Cost evaluations.
    pub evaluations: usize,
}

/// Both axes' results.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Tuned {
    /// The structure.
    pub structure: Structure,
    /// The objective.
    pub objective: Objective,
    /// X and Y.
    pub axes: [AxisTune; 2],
    /// Wall-clock time, s.
    pub wall_s: f64,
}

impl Robust {
    /// The worse of two sets (the two axes, say): least margins, largest peaks, and the
    /// span of both bandwidth ranges.
    pub fn worst_with(&self, o: &Robust) -> Robust {
        Robust {
            plants: self.plants + o.plants,
            all_stable: self.all_stable && o.all_stable,
            gain_margin_db: self.gain_margin_db.min(o.gain_margin_db),
            phase_margin_deg: self.phase_margin_deg.min(o.phase_margin_deg),
            ms_db: self.ms_db.max(o.ms_db),
            peak_t_db: self.peak_t_db.max(o.peak_t_db),
            bandwidth_hz: (
                self.bandwidth_hz.0.min(o.bandwidth_hz.0),
                self.bandwidth_hz.1.max(o.bandwidth_hz.1),
            ),
            plant_input: self.plant_input.worse(&o.plant_input),
            span_stable: self.span_stable && o.span_stable,
            span_ms_db: self.span_ms_db.max(o.span_ms_db),
        }
    }
}

impl Tuned {
    /// The worst over both axes and every plant of their families.
    pub fn robust(&self) -> Robust {
        self.axes[0].robust.worst_with(&self.axes[1].robust)
    }

    /// The axis with the lower predicted bandwidth: the one that limits the stage, and
    /// whose active constraint is the one to report.
    pub fn worse_axis(&self) -> &AxisTune {
        let [x, y] = &self.axes;
        if x.predicted.bandwidth_hz <= y.predicted.bandwidth_hz {
            x
        } else {
            y
        }
    }

    /// Puts the designs into a control section.
    pub fn apply(&self, control: &mut ControlConfig) {
        control.set_designs(
            self.structure,
            [self.axes[0].design.clone(), self.axes[1].design.clone()],
        );
    }
}

/// Tunes one axis on its measured plant. `cancelled` is polled between evaluations;
/// `progress` hears the share done (0–1).
pub fn tune_axis(
    axis: &'static str,
    plant: &AxisPlant,
    control_rate_hz: f64,
    settings: &TuneSettings,
    cancelled: &dyn Fn() -> bool,
    progress: &mut dyn FnMut(f64),
) -> Result<AxisTune, TuneError> {
    let structure = settings.structure;
    if structure != Structure::Pid && plant.modes.is_empty() {
        return Err(TuneError::NoModes {
            axis,
            structure: structure.name(),
        });
    }
    let dt_s = 1.0 / control_rate_hz;
    let space = Space::new(structure, plant, dt_s);
    let members = family(plant, &settings.family);
    let coarse = grids(&members, control_rate_hz, false);
    let c = settings.constraints;
    let objective = settings.objective;
    let band = settings.iae_band_hz;
    // Margins first (cost ≥ 10 while any is missed), then the step (5 + its shortfall),
    // then the objective (below 5).
    let cost_on = |grids: &[PlantGrid],
                   step: Option<&StepSpec>,
                   span: Option<(f64, f64)>,
                   x: &[f64]|
     -> f64 {
        let d = space.design(x);
        let v = judge(&d, grids, &c, span, true);
        if v.violation > 0.0 {
            return 10.0 + v.violation;
        }
        if let Some(spec) = step {
            // On every plant of the family, like the margins: the step must not depend
            // on the modes staying where they were measured.
            // Each shortfall counts by its log ratio, so that a far miss still has a
            // slope; a loop too slow to reach 90 % in the window costs more the slower
            // it is, so the search climbs toward faster loops instead of sitting on a
            // plateau.
            let miss: f64 = members
                .iter()
                .map(|m| match predicted_step(&m.plant, &d, dt_s, spec) {
                    Some(p) => {
                        (p.overshoot_pct / spec.overshoot_pct).max(1.0).ln()
                            + (p.settling_s.min(STEP_WINDOW_S) / spec.settling_s)
                                .max(1.0)
                                .ln()
                    }
                    None => 6.0 + 2.0 / (1.0 + v.nominal.bandwidth_hz.max(0.0) * STEP_WINDOW_S),
                })
                .sum::<f64>()
                / members.len() as f64;
            if miss > 0.0 {
                // Into [5, 9.9): above every design that meets it, below every margin miss.
                return 5.0 + 4.9 * miss / (1.0 + miss);
            }
        }
        match objective {
            Objective::Bandwidth => -v.nominal.bandwidth_hz.max(1e-6).ln(),
            Objective::Iae => band_error(&grids[0], &d, band).max(1e-12).ln(),
        }
    };
    // Starts: the centre, then a seeded design over the box.
    let dim = space.params.len();
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(0x7475_6e65);
    let mut starts = vec![space.centre()];
    while starts.len() < settings.starts.max(1) {
        starts.push((0..dim).map(|_| rng.random::<f64>()).collect());
    }
    let nm = NelderMead {
        max_evaluations: settings.evaluations_per_start,
        x_tolerance: 1e-4,
        f_tolerance: 1e-7,
        initial_step: 0.15,
    };
    let fine = grids(&members, control_rate_hz, true);
    let mut evaluations = 0;
    // With a step spec, a second pass without it if no design meets it. `share` is the
    // part of the progress bar the search fills.
    let mut search = |span: Option<(f64, f64)>,
                      starts: &[Vec<f64>],
                      share: (f64, f64),
                      evaluations: &mut usize|
     -> Result<Vec<f64>, TuneError> {
        let passes: Vec<Option<&StepSpec>> = match &settings.step {
            Some(spec) => vec![Some(spec), None],
            None => vec![None],
        };
        let total = (starts.len() + 2) * passes.len();
        let mut done = 0;
        let mut tell =
            |done: usize| progress(share.0 + (share.1 - share.0) * done as f64 / total as f64);
        let mut found = None;
        for step in passes {
            let mut best: Option<(Vec<f64>, f64)> = None;
            for s in starts {
                if cancelled() {
                    return Err(TuneError::Cancelled);
                }
                let (x, f, n) = nm.minimise(s, |x| cost_on(&coarse, step, span, x));
                *evaluations += n;
                if best.as_ref().is_none_or(|b| f < b.1) {
                    best = Some((x, f));
                }
                done += 1;
                tell(done);
            }
            let Some((x, _)) = best else {
                return Err(TuneError::Cancelled);
            };
            // Polish on the fine grids, which the constraints are finally checked on:
            // the coarse grid can miss a crossing by a few per cent.
            if cancelled() {
                return Err(TuneError::Cancelled);
            }
            let polish = NelderMead {
                initial_step: 0.03,
                ..nm
            };
            let (mut x, mut fx, n) = polish.minimise(&x, |x| cost_on(&fine, step, span, x));
            *evaluations += n;
            if fx >= 5.0 {
                // Still outside: once more from there, with a larger simplex.
                let (x2, f2, n) = nm.minimise(&x, |x| cost_on(&fine, step, span, x));
                *evaluations += n;
                if f2 < fx {
                    (x, fx) = (x2, f2);
                }
            }
            done += 2;
            tell(done);
            let met = fx < 5.0;
            found = Some(x);
            if met {
                break;
            }
        }
        found.ok_or(TuneError::Cancelled)
    };
    let span = settings.family.span();
    let share = if span.is_some() { 0.9 } else { 1.0 };
    let x = search(span, &starts, (0.0, share), &mut evaluations)?;
    let design = space.design(&x);
    let verdict = judge(&design, &fine, &c, span, false);
    if verdict.violation > 0.0 {
        let (s, name, i) = verdict.tightest;
        return Err(TuneError::Infeasible {
            axis,
            structure: structure.name(),
            closest: format!(
                "{name} misses by {:.0} % on {}",
                -100.0 * s,
                members[i].name
            ),
        });
    }
    // What the gain span costs: where it binds, the search without it, from the design
    // (which meets every constraint that is left, so the answer is never below its
    // bandwidth) and from the box's centre.
    let bandwidth_without_gain_span_hz = if verdict.span_slack < 0.05 {
        let from = [x.clone(), space.centre()];
        let free = search(None, &from, (share, 1.0), &mut evaluations)?;
        let free_hz = judge(&space.design(&free), &fine, &c, None, false)
            .nominal
            .bandwidth_hz;
        free_hz.max(verdict.nominal.bandwidth_hz)
    } else {
        verdict.nominal.bandwidth_hz
    };
    progress(1.0);
    let step = settings
        .step
        .as_ref()
        .and_then(|spec| predicted_step(plant, &design, dt_s, spec));
    let (s, name, i) = verdict.tightest;
    let active_constraint = if step.is_some_and(|p| !p.meets_spec) {
        format!(
            "step spec not met by any design within the margins (this one: {:.1} % overshoot, {:.1} ms); margins: {name} ({})",
            step.map_or(f64::NAN, |p| p.overshoot_pct),
            step.map_or(f64::NAN, |p| p.settling_s * 1e3),
            members[i].name
        )
    } else if let (Some(p), Some(spec)) = (step, settings.step.as_ref())
        && (1.0 - p.overshoot_pct / spec.overshoot_pct).min(1.0 - p.settling_s / spec.settling_s)
            < s.min(0.05)
    {
        if p.overshoot_pct / spec.overshoot_pct > p.settling_s / spec.settling_s {
            "step_overshoot (measured plant)".to_owned()
        } else {
            "step_settling (measured plant)".to_owned()
        }
    } else if s < 0.05 {
        format!("{name} ({})", members[i].name)
    } else if let Some(p) = space
        .params
        .iter()
        .zip(&x)
        .find(|(_, x)| **x <= 1e-3 || **x >= 1.0 - 1e-3)
    {
        format!("none: {} at the bound of its range", p.0.name)
    } else {
        format!("none within 5 % (nearest: {name} on {})", members[i].name)
    };
    let objective_value = match objective {
        Objective::Bandwidth => verdict.nominal.bandwidth_hz,
        Objective::Iae => band_error(&fine[0], &design, band),
    };
    Ok(AxisTune {
        design,
        predicted: verdict.nominal,
        objective_value,
        robust: verdict.robust,
        step,
        active_constraint,
        bandwidth_without_gain_span_hz,
        evaluations,
    })
}

/// Tunes both axes on the session's measured plant at `control.control_rate_hz`, the two
/// axes side by side on two threads.
pub fn tune(
    plant: Option<&PlantModel>,
    control: &ControlConfig,
    settings: &TuneSettings,
    cancelled: &(dyn Fn() -> bool + Sync),
    progress: &mut (dyn FnMut(f64) + Send),
) -> Result<Tuned, TuneError> {
    let plant = plant.ok_or(TuneError::NoPlant)?;
    let t0 = Instant::now();
    let rate = control.control_rate_hz;
    // Each axis reports its own share; the caller hears their mean.
    let shares = std::sync::Mutex::new(([0.0f64; 2], progress));
    let report = |axis: usize, p: f64| {
        if let Ok(mut g) = shares.lock() {
            let (s, progress) = &mut *g;
            s[axis] = p;
            let mean = 0.5 * (s[0] + s[1]);
            progress(mean);
        }
    };
    let (x, y) = rayon::join(
        || {
            tune_axis("X", &plant.x, rate, settings, cancelled, &mut |p| {
                report(0, p)
            })
        },
        || {
            tune_axis("Y", &plant.y, rate, settings, cancelled, &mut |p| {
                report(1, p)
            })
        },
    );
    Ok(Tuned {
        structure: settings.structure,
        objective: settings.objective,
        axes: [x?, y?],
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::PlantMode;

    fn plant() -> AxisPlant {
        AxisPlant {
            dc_gain_um_per_v: 0.3,
            feedthrough_um_per_v: 0.003,
            modes: vec![
                PlantMode {
                    freq_hz: 357.0,
                    damping_ratio: 0.012,
                    residue_um_per_v: 0.017,
                },
                PlantMode {
                    freq_hz: 422.0,
                    damping_ratio: 0.015,
                    residue_um_per_v: 0.28,
                },
            ],
            delay_s: 46e-6,
            fit_rms_db: 0.0,
            measured: Default::default(),
        }
    }

    #[test]
    fn the_family_has_every_corner_and_the_measured_plant_first() {
        let f = family(&plant(), &Family::default());
        assert_eq!(f.len(), 27);
        assert_eq!(f[0].name, "measured plant");
        assert_eq!(f[0].plant, plant());
        let lowest = f
            .iter()
            .map(|m| m.plant.modes[1].damping_ratio)
            .fold(f64::INFINITY, f64::min);
        assert!((lowest - 0.0075).abs() < 1e-12);
    }

    #[test]
    fn a_point_of_the_box_becomes_the_design_it_says() {
        let s = Space::new(Structure::Irc, &plant(), 1e-4);
        let d = s.design(&[0.5, 0.5, 0.5, 0.5, 1.0]);
        let Some(Damping::Irc {
            gain_per_s,
            feedthrough_um_per_v,
        }) = d.damping
        else {
            panic!("not an IRC design: {d:?}");
        };
        assert!(feedthrough_um_per_v > 0.3);
        assert!(gain_per_s * feedthrough_um_per_v * 1e-4 < 0.95);
    }
}
