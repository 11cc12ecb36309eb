//! What the tuner searches over and judges by: the family of plants around the
//! measured one, each structure's parameter space (unit box to design), the frequency
//! grids, and the verdict of a design on every plant.

use super::*;

/// A plant of the family, with its name.
pub(super) struct Member {
    pub(super) name: String,
    pub(super) plant: AxisPlant,
}

/// The measured plant and the family around it: every combination of each mode at
/// (1 − s, 1, 1 + s) × its frequency (all modes together when there are more than three),
/// times every damping ratio at (lo, 1, hi) × its value.
pub(super) fn family(plant: &AxisPlant, fam: &Family) -> Vec<Member> {
    let n = plant.modes.len();
    // 1 first: the first member is the measured plant itself.
    let scales = [1.0, 1.0 - fam.freq_spread, 1.0 + fam.freq_spread];
    let mut freq_combos: Vec<Vec<f64>> = Vec::new();
    if n <= 3 {
        for code in 0..3usize.pow(n as u32) {
            let mut c = code;
            freq_combos.push(
                (0..n)
                    .map(|_| {
                        let s = scales[c % 3];
                        c /= 3;
                        s
                    })
                    .collect(),
            );
        }
    } else {
        freq_combos.extend(scales.iter().map(|&s| vec![s; n]));
    }
    let mut out = Vec::new();
    for zs in [1.0, fam.damping_scale.0, fam.damping_scale.1] {
        for fs in &freq_combos {
            let mut p = plant.clone();
            for (m, s) in p.modes.iter_mut().zip(fs) {
                m.freq_hz *= s;
                m.damping_ratio *= zs;
            }
            let name = if fs.iter().all(|s| *s == 1.0) && zs == 1.0 {
                "measured plant".to_owned()
            } else {
                let f: Vec<String> = fs.iter().map(|s| format!("{s:.2}")).collect();
                format!("modes ×[{}], damping ×{zs}", f.join(", "))
            };
            out.push(Member { name, plant: p });
        }
    }
    out
}

/// A parameter of a structure's search box: name and log10 range.
pub(super) struct Param {
    pub(super) name: &'static str,
    pub(super) lo: f64,
    pub(super) hi: f64,
}

impl Param {
    pub(super) fn at(&self, x: f64) -> f64 {
        10f64.powf(self.lo.log10() + x.clamp(0.0, 1.0) * (self.hi.log10() - self.lo.log10()))
    }
}

/// Which of a plant's modes matter most to a loop: by their peak gain |rᵢ|/(2ζᵢ).
pub(super) fn dominant_modes(plant: &AxisPlant) -> Vec<crate::plant::PlantMode> {
    let mut m = plant.modes.clone();
    m.sort_by(|a, b| {
        let ga = a.residue_um_per_v.abs() / (2.0 * a.damping_ratio);
        let gb = b.residue_um_per_v.abs() / (2.0 * b.damping_ratio);
        gb.total_cmp(&ga)
    });
    m
}

/// The search box of a structure, and how a point of it becomes a design.
pub(super) struct Space {
    pub(super) structure: Structure,
    pub(super) params: Vec<Param>,
    g0: f64,
    pub(super) dt_s: f64,
    pub(super) modes: Vec<crate::plant::PlantMode>,
}

impl Space {
    pub(super) fn new(structure: Structure, plant: &AxisPlant, dt_s: f64) -> Self {
        let p = |name, lo, hi| Param { name, lo, hi };
        let nyq = 0.5 / dt_s;
        let params = match structure {
            // Integral crossover ki·G0/2π and proportional share kp·G0.
            Structure::Pid => vec![p("ki", 0.1, 0.2 * nyq), p("kp", 1e-3, 3.0)],
            Structure::PidNotch => vec![
                p("ki", 0.1, 0.2 * nyq),
                p("kp", 1e-3, 3.0),
                p("notch_damping", 0.02, 1.0),
            ],
            // Feedthrough share d/G0 − 1, damping pole kTd, tracking crossover and share
            // on the damped plant (DC gain G0/(d − G0)).
            Structure::Irc => vec![
                p("feedthrough", 0.05, 10.0),
                p("damping_gain", 1e-3, 0.95),
                p("ki", 1.0, 0.2 * nyq),
                p("kp", 1e-3, 3.0),
            ],
            // Filter frequency over the dominant mode's, its damping, ΓG0, then the
            // tracking crossover and share on the damped plant (DC gain G0/(1 − ΓG0)).
            Structure::Ppf => vec![
                p("filter_freq", 0.5, 2.0),
                p("filter_damping", 0.05, 1.5),
                p("gain", 0.01, 0.95),
                p("ki", 1.0, 0.2 * nyq),
                p("kp", 1e-3, 3.0),
            ],
        };
        let mut params = params;
        // How the reference enters the proportional term: it shapes the step, not the
        // loop.
        params.push(p("setpoint_weight", 0.01, 1.0));
        Self {
            structure,
            params,
            g0: plant.dc_gain_um_per_v.abs().max(1e-9),
            dt_s,
            modes: dominant_modes(plant),
        }
    }

    pub(super) fn design(&self, x: &[f64]) -> AxisDesign {
        let v: Vec<f64> = self.params.iter().zip(x).map(|(p, x)| p.at(*x)).collect();
        // The last coordinate of every box is the setpoint weight.
        let b = v.last().copied().unwrap_or(1.0);
        let pi = |ki_hz: f64, kp_share: f64, dc: f64| PidGains {
            kp_v_per_um: kp_share / dc,
            ki_v_per_um_s: 2.0 * PI * ki_hz / dc,
            kd_v_s_per_um: 0.0,
            tf_s: PidGains::default().tf_s,
            setpoint_weight: b,
        };
        match self.structure {
            Structure::Pid => AxisDesign::pid(pi(v[0], v[1], self.g0)),
            Structure::PidNotch => AxisDesign {
                structure: Structure::PidNotch,
                gains: pi(v[0], v[1], self.g0),
                notches: self
                    .modes
                    .iter()
                    .take(MAX_NOTCHES)
                    .map(|m| NotchConfig {
                        freq_hz: crate::control::safety::folded_hz(m.freq_hz, 1.0 / self.dt_s),
                        damping_ratio: v[2],
                    })
                    .collect(),
                damping: None,
            },
            Structure::Irc => {
                let d = self.g0 * (1.0 + v[0]);
                let k = v[1] / (self.dt_s * d);
                let dc = self.g0 / (d - self.g0);
                AxisDesign {
                    structure: Structure::Irc,
                    gains: pi(v[2], v[3], dc),
                    notches: Vec::new(),
                    damping: Some(Damping::Irc {
                        gain_per_s: k,
                        feedthrough_um_per_v: d,
                    }),
                }
            }
            Structure::Ppf => {
                let f_m = self.modes.first().map_or(0.1 / self.dt_s, |m| m.freq_hz);
                let gamma = v[2] / self.g0;
                let dc = self.g0 / (1.0 - v[2]);
                AxisDesign {
                    structure: Structure::Ppf,
                    gains: pi(v[3], v[4], dc),
                    notches: Vec::new(),
                    damping: Some(Damping::Ppf {
                        freq_hz: (v[0] * f_m).min(0.45 / self.dt_s),
                        damping_ratio: v[1],
                        gain_v_per_um: gamma,
                    }),
                }
            }
        }
    }

    /// A starting point: mid-box in the log coordinates except where the literature
    /// gives a better guess (a notch or PPF filter on the mode).
    pub(super) fn centre(&self) -> Vec<f64> {
        let mut x = vec![0.5; self.params.len()];
        if let Some(b) = x.last_mut() {
            *b = 1.0; // start on the error, the classical form
        }
        if self.structure == Structure::Ppf {
            x[0] = 0.5; // ω_f = ω_m (log-centre of 0.5–2)
        }
        x
    }
}

/// Grids of every member, coarse (the search) or fine (the check).
pub(super) fn grids(members: &[Member], control_rate_hz: f64, fine: bool) -> Vec<PlantGrid> {
    members
        .iter()
        .map(|m| {
            if fine {
                PlantGrid::new(&m.plant, control_rate_hz, 400, MODE_GRID_POINTS)
            } else {
                PlantGrid::new(&m.plant, control_rate_hz, 240, 40)
            }
        })
        .collect()
}

/// One candidate's verdict.
pub(super) struct Verdict {
    pub(super) nominal: LoopFigures,
    pub(super) robust: Robust,
    /// Summed normalised violations (0 when feasible).
    pub(super) violation: f64,
    /// (slack, constraint, plant) of the tightest constraint.
    pub(super) tightest: (f64, &'static str, usize),
    /// The least slack of the gain span's own constraints (its stability, and its Ms
    /// where the nominal gain's Ms is not already the larger): whether the span binds.
    pub(super) span_slack: f64,
}

/// `lean`: the search's fast path (the reference-to-output margins in `robust` and the
/// disk margins come out NaN or infinite; no constraint reads them).
pub(super) fn judge(
    design: &AxisDesign,
    grids: &[PlantGrid],
    c: &Constraints,
    span: Option<(f64, f64)>,
    lean: bool,
) -> Verdict {
    let mut violation = 0.0;
    let mut robust = Robust {
        plants: grids.len(),
        all_stable: true,
        gain_margin_db: f64::INFINITY,
        phase_margin_deg: f64::INFINITY,
        ms_db: f64::NEG_INFINITY,
        peak_t_db: f64::NEG_INFINITY,
        bandwidth_hz: (f64::INFINITY, f64::NEG_INFINITY),
        plant_input: crate::control::tuning::LoopMargins {
            gain_margin_db: f64::INFINITY,
            phase_margin_deg: f64::INFINITY,
            ms_db: f64::NEG_INFINITY,
            disk_margin: f64::INFINITY,
            disk_gain_margin_db: f64::INFINITY,
            disk_phase_margin_deg: f64::INFINITY,
        },
        span_stable: true,
        span_ms_db: f64::NEG_INFINITY,
    };
    let mut tightest = (f64::INFINITY, "stability", 0);
    let mut span_slack = f64::INFINITY;
    let mut nominal = None;
    let or_180 = |p: f64| if p.is_nan() { 180.0 } else { p };
    for (i, g) in grids.iter().enumerate() {
        let f = g.figures_spanned(design, span, lean);
        if i == 0 {
            nominal = Some(f);
        }
        let input = &f.plant_input;
        // Every member: Ms at the plant input, over the gain span, and the reference's
        // peak |T|.
        let mut slacks = vec![
            (
                (c.family_ms_db - f.span_ms_db) / c.family_ms_db,
                "gain_span_ms",
            ),
            ((c.peak_t_db - f.peak_t_db) / c.family_ms_db, "peak_t"),
        ];
        if i == 0 {
            // The measured plant: the physical loop's margins, and the damping loop's.
            slacks.extend([
                (
                    (input.gain_margin_db - c.gain_margin_db) / c.gain_margin_db,
                    "gain_margin",
                ),
                (
                    (or_180(input.phase_margin_deg) - c.phase_margin_deg) / c.phase_margin_deg,
                    "phase_margin",
                ),
                ((c.ms_db - input.ms_db) / c.ms_db, "ms"),
                (
                    (f.damping_gain_margin_db - c.gain_margin_db) / c.gain_margin_db,
                    "damping_gain_margin",
                ),
                (
                    (or_180(f.damping_phase_margin_deg) - c.phase_margin_deg) / c.phase_margin_deg,
                    "damping_phase_margin",
                ),
            ]);
            if design.damping.is_some() {
                slacks.push((
                    (c.input_disturbance_peak_db - f.input_disturbance_peak_db)
                        / c.input_disturbance_peak_db,
                    "input_disturbance_peak",
                ));
            }
        }
        if !f.stable {
            violation += 1.0;
            robust.all_stable = false;
            tightest = (-1.0, "stability", i);
        } else if !f.span_stable {
            violation += 1.0;
            tightest = (-1.0, "gain_span_stability", i);
            span_slack = -1.0;
        }
        if span.is_some() && f.span_ms_db > f.plant_input.ms_db {
            span_slack = span_slack.min((c.family_ms_db - f.span_ms_db) / c.family_ms_db);
        }
        for (s, name) in slacks {
            let s = if s.is_nan() { -1.0 } else { s };
            if s < 0.0 {
                violation += -s;
            }
            if s < tightest.0 {
                tightest = (s, name, i);
            }
        }
        robust.gain_margin_db = robust.gain_margin_db.min(f.gain_margin_db);
        robust.phase_margin_deg = robust.phase_margin_deg.min(or_180(f.phase_margin_deg));
        robust.ms_db = robust.ms_db.max(f.ms_db);
        robust.peak_t_db = robust.peak_t_db.max(f.peak_t_db);
        robust.bandwidth_hz.0 = robust.bandwidth_hz.0.min(f.bandwidth_hz);
        robust.bandwidth_hz.1 = robust.bandwidth_hz.1.max(f.bandwidth_hz);
        robust.plant_input = robust.plant_input.worse(&f.plant_input);
        robust.span_stable &= f.span_stable;
        robust.span_ms_db = robust.span_ms_db.max(f.span_ms_db);
    }
    Verdict {
        nominal: nominal.unwrap_or(LoopFigures::NONE),
        robust,
        violation,
        tightest,
        span_slack,
    }
}

/// The mean |1 − T| over `band` on the grid's points inside it.
pub(super) fn band_error(grid: &PlantGrid, design: &AxisDesign, band: (f64, f64)) -> f64 {
    let (sum, n) = grid.error_in_band(design, band);
    if n == 0 { f64::NAN } else { sum / n as f64 }
}
