//! The reductions behind every loop figure: margins, Ms and the disk margin of one loop
//! gain, and the walk over a frequency grid that reads the tracking, damping and
//! plant-input loops at once, one point at a time.

use std::f64::consts::PI;

use nalgebra::Complex;
use serde::Serialize;

use super::LoopFigures;

/// The margins of one loop gain, reduced one point at a time. Magnitudes are kept
/// squared and turned into decibels only where a figure is read (a crossing, the end):
/// the tuner pushes millions of points, and a square root and a logarithm per point
/// were most of its time.
#[derive(Default, Clone, Copy)]
struct Margins {
    started: bool,
    last_f: f64,
    last_l: Complex<f64>,
    /// |L|² at the last point.
    last_m2: f64,
    gm_db: Option<f64>,
    pm_deg: Option<f64>,
    crossover_hz: Option<f64>,
    /// The least |1 + L|² so far (Ms is its inverse).
    min_return_m2: f64,
    /// The largest |S − T|² = |1 − L|²/|1 + L|² so far (the balanced disk margin is
    /// 2/|S − T| at its peak), kept by [`Margins::push_with_disk`] only: the tuner's
    /// tracking and damping loops report no disk margin and skip its division.
    max_balanced2: f64,
}

impl Margins {
    /// Adds a point. Returns where L crossed the negative real axis since the last point
    /// (its real part there), or where it starts on it: the points that decide the gain
    /// margin, and the Nyquist count of g·L as the gain g moves (the walk's gain span).
    fn push(&mut self, f: f64, l: Complex<f64>) -> Option<f64> {
        let mut crossing = None;
        let return_m2 = (l + 1.0).norm_sqr();
        let m2 = l.norm_sqr();
        if !self.started {
            self.started = true;
            self.min_return_m2 = return_m2;
        } else {
            // Gain crossover (|L| = 1 where |L|² = 1; the log-linear interpolation is the
            // same on squared magnitudes).
            let (m0, m1) = (self.last_m2, m2);
            if (m0 >= 1.0) != (m1 >= 1.0) && m0 > 0.0 && m1 > 0.0 {
                let x = m0.ln() / (m0.ln() - m1.ln());
                let (p0, mut p1) = (self.last_l.arg(), l.arg());
                if p1 - p0 > PI {
                    p1 -= 2.0 * PI;
                } else if p0 - p1 > PI {
                    p1 += 2.0 * PI;
                }
                let ph = p0 + x * (p1 - p0);
                let ph = (ph + PI).rem_euclid(2.0 * PI) - PI;
                let pm = 180.0 - ph.abs().to_degrees();
                self.pm_deg = Some(self.pm_deg.map_or(pm, |v: f64| v.min(pm)));
                if self.crossover_hz.is_none() {
                    self.crossover_hz = Some(self.last_f + x * (f - self.last_f));
                }
            }
            // Phase crossover: L crosses the negative real axis.
            let (a, b) = (self.last_l, l);
            if (a.im >= 0.0) != (b.im >= 0.0) {
                let x = a.im / (a.im - b.im);
                let re = a.re + x * (b.re - a.re);
                if re < 0.0 {
                    let gm = (20.0 * (-re).log10()).abs();
                    self.gm_db = Some(self.gm_db.map_or(gm, |v: f64| v.min(gm)));
                    crossing = Some(re);
                }
            }
            self.min_return_m2 = self.min_return_m2.min(return_m2);
        }
        // A loop that starts on the negative real axis (positive feedback at DC) has a
        // phase crossover there.
        if !self.started_before(f) && (-l).arg().abs() < 0.02 {
            let gm = (20.0 * (-l.re).log10()).abs();
            self.gm_db = Some(self.gm_db.map_or(gm, |v: f64| v.min(gm)));
            crossing = Some(l.re);
        }
        self.last_f = f;
        self.last_l = l;
        self.last_m2 = m2;
        crossing
    }

    /// Max |S| = max 1/|1 + L|, dB.
    fn ms_db(&self) -> f64 {
        if self.started {
            -10.0 * self.min_return_m2.log10()
        } else {
            0.0
        }
    }

    /// [`Margins::push`], keeping |S − T| for the disk margin too.
    fn push_with_disk(&mut self, f: f64, l: Complex<f64>) -> Option<f64> {
        let crossing = self.push(f, l);
        let balanced2 = (Complex::new(1.0, 0.0) - l).norm_sqr() / (l + 1.0).norm_sqr();
        self.max_balanced2 = self.max_balanced2.max(balanced2);
        crossing
    }

    /// The balanced disk margin α = 2 / max |S − T| (Blight, Dailey & Gangsaas 1994;
    /// Seiler, Packard & Gahinet 2020, skew σ = 0): the loop stays stable for every
    /// simultaneous gain and phase change f with |(f − 1)/(f + 1)| < α/2.
    fn disk_margin(&self) -> f64 {
        if self.started {
            2.0 / self.max_balanced2.sqrt()
        } else {
            f64::NAN
        }
    }

    /// What the point-by-point reduction found, as a loop's margins.
    fn margins(&self) -> LoopMargins {
        let alpha = self.disk_margin();
        let (gain, phase) = disk_gain_phase(alpha);
        LoopMargins {
            gain_margin_db: self.gain_margin_db(),
            phase_margin_deg: self.phase_margin_deg(),
            ms_db: if self.started { self.ms_db() } else { f64::NAN },
            disk_margin: alpha,
            disk_gain_margin_db: gain,
            disk_phase_margin_deg: phase,
        }
    }

    /// Whether a point came before `f` (false for the first point).
    fn started_before(&self, f: f64) -> bool {
        self.last_f != 0.0 && self.last_f != f
    }

    fn gain_margin_db(&self) -> f64 {
        self.gm_db.unwrap_or(f64::INFINITY)
    }

    fn phase_margin_deg(&self) -> f64 {
        self.pm_deg.unwrap_or(f64::NAN)
    }
}

/// The running reductions over a frequency grid: margins, bandwidth, peaks and the
/// Nyquist count, one point at a time.
///
/// Three loop gains matter, all from the controller `u = K_r r − K_y y` and plant G:
/// - the **tracking loop** `L_t = T/(1 − T) = G K_r/(1 + G (K_y − K_r))`: the loop the
///   reference sees, with any damping loop closed (Fleming & Leang ch. 9 design the
///   tracking loop on the damped plant this way); its S = 1/(1 + L_t) is e/r, and its
///   margins are what a measurement of T gives. The constraints apply to it.
/// - the **damping loop** `L_d = G (K_y − K_r)`, broken at the plant input with the
///   tracking loop open (zero for a PID without derivative): its margins are checked too.
/// - the **input loop** `L = G K_y`, broken at the plant input with everything closed:
///   its Nyquist count decides stability, and its max |S| is reported (`input_ms_db`).
#[derive(Default)]
pub(super) struct Walk {
    started: bool,
    last_f: f64,
    last_l: Complex<f64>,
    /// |T|² at the last point.
    last_t2: f64,
    /// 1 + L at the last point.
    last_return: Complex<f64>,
    /// Net turns the phase of 1 + L has wrapped through ±π (counter-clockwise
    /// positive): its unwrapped phase is its raw phase at the last point plus 2π times
    /// this. Counted from the sign of Im and of the cross product of successive points,
    /// which is where the step-by-step unwrap (each step taken the short way round)
    /// passes ±π, without an arctangent per point.
    wraps: i64,
    tracking: Margins,
    damping: Margins,
    input: Margins,
    bandwidth_hz: Option<f64>,
    /// The largest |T|² so far.
    peak_t2: f64,
    bad: bool,
    /// The span of plant gain (lo, hi) the input loop is also read over, as g·L: the
    /// small-signal slope of a piezo stack moves with stroke and position (issue 31:
    /// about ±40 % between a minor loop and the large-signal branch), and a loop tuned on
    /// one slope must survive the others. `None`: the nominal gain only.
    span: Option<(f64, f64)>,
    /// The least |1 + g·L|² at the span's two ends so far.
    span_min_return_m2: f64,
    /// Whether L crossed the negative real axis inside [−1/lo, −1/hi]: there the
    /// Nyquist count of g·L changes for some g in the span.
    span_crossed: bool,
    /// Only what the tuner's constraints read: no tracking-loop margins (its figures
    /// come out NaN) and no disk margin. The tuner's search pushes millions of points;
    /// its final check reads everything.
    lean: bool,
}

/// |T|² at −3 dB.
const MINUS_3_DB_SQUARED: f64 = 0.501_187_233_627_272_2;

impl Walk {
    /// A walk that also reads the input loop over the plant gains `lo..=hi` (see
    /// [`Walk::span`]).
    pub(super) fn spanned(span: Option<(f64, f64)>, lean: bool) -> Self {
        Self {
            span,
            span_min_return_m2: f64::INFINITY,
            lean,
            ..Self::default()
        }
    }

    /// Whether the point `re` of the negative real axis is −1/g for a g in the span.
    fn in_span(&self, re: f64) -> bool {
        self.span
            .is_some_and(|(lo, hi)| re < 0.0 && re >= -1.0 / lo && re <= -1.0 / hi)
    }

    /// Adds a point: the reference path G·K_r and the loop L = G·K_y. Returns (T, S).
    pub(super) fn push(
        &mut self,
        f: f64,
        gr: Complex<f64>,
        l: Complex<f64>,
    ) -> (Complex<f64>, Complex<f64>) {
        let one_plus = l + 1.0;
        let t = gr / one_plus;
        let ld = l - gr;
        let s = (ld + 1.0) / one_plus;
        let t2 = t.norm_sqr();
        if !l.re.is_finite() || !l.im.is_finite() || !gr.re.is_finite() || !gr.im.is_finite() {
            self.bad = true;
        }
        self.damping.push(f, ld);
        let crossing = if self.lean {
            self.input.push(f, l)
        } else {
            self.tracking.push(f, gr / (ld + 1.0));
            self.input.push_with_disk(f, l)
        };
        if crossing.is_some_and(|re| self.in_span(re)) {
            self.span_crossed = true;
        }
        if let Some((lo, hi)) = self.span {
            let ends = (l * lo + 1.0).norm_sqr().min((l * hi + 1.0).norm_sqr());
            self.span_min_return_m2 = self.span_min_return_m2.min(ends);
        }
        if !self.started {
            self.started = true;
            self.peak_t2 = t2;
        } else {
            let a = self.last_return;
            let cross = a.re * one_plus.im - a.im * one_plus.re;
            if a.im >= 0.0 && one_plus.im < 0.0 && cross > 0.0 {
                // From the upper half-plane to the lower one, counter-clockwise: through π.
                self.wraps += 1;
            } else if a.im < 0.0 && one_plus.im >= 0.0 && cross < 0.0 {
                // Back through π, clockwise.
                self.wraps -= 1;
            }
            if self.bandwidth_hz.is_none()
                && self.last_t2 >= MINUS_3_DB_SQUARED
                && t2 < MINUS_3_DB_SQUARED
            {
                let (last_db, t_db) = (10.0 * self.last_t2.log10(), 10.0 * t2.log10());
                let x = (last_db + 3.0) / (last_db - t_db);
                self.bandwidth_hz =
                    Some((self.last_f.ln() + x * (f.ln() - self.last_f.ln())).exp());
            }
            self.peak_t2 = self.peak_t2.max(t2);
        }
        self.last_f = f;
        self.last_l = l;
        self.last_t2 = t2;
        self.last_return = one_plus;
        (t, s)
    }

    pub(super) fn finish(self, f_max: f64) -> LoopFigures {
        // The Nyquist count. With every open-loop pole inside the unit circle but the
        // integrators' at z = 1 (the contour goes around them on the outside), the
        // closed loop is stable when the phase of 1 + L, unwrapped from ω → 0⁺ (where an
        // integrating loop's phase is its integrator's) to Nyquist, ends where it started
        // counting: the start's own angle and the detour around z = 1 make up the rest
        // (twice the start angle, the contour's two halves being mirror images).
        let unwrapped = self.last_return.arg() + 2.0 * PI * self.wraps as f64;
        let winding = (unwrapped / PI).round();
        let stable = self.started && !self.bad && winding == 0.0 && self.last_l.re > -1.0;
        // g·L has L's Nyquist count around −1/g; as g moves over the span, that count
        // changes only where −1/g meets the curve, on the real axis: inside the sweep (a
        // crossing) or at its Nyquist end.
        let (span_stable, span_ms_db) = match self.span {
            Some((_, hi)) => (
                stable
                    && !self.span_crossed
                    && (self.last_l.re >= 0.0 || hi * self.last_l.re > -1.0),
                self.input
                    .ms_db()
                    .max(-10.0 * self.span_min_return_m2.log10()),
            ),
            None => (stable, self.input.ms_db()),
        };
        // An unstable loop has no margin: its gain margin is given negative, so that
        // "GM < 0" keeps meaning unstable.
        let gm = if self.lean {
            f64::NAN
        } else {
            self.tracking.gain_margin_db()
        };
        LoopFigures {
            gain_margin_db: if stable { gm } else { -gm.abs() },
            phase_margin_deg: self.tracking.phase_margin_deg(),
            crossover_hz: self.tracking.crossover_hz.unwrap_or(f64::NAN),
            bandwidth_hz: self.bandwidth_hz.unwrap_or(
                if self.started && self.last_t2 >= MINUS_3_DB_SQUARED {
                    f_max
                } else {
                    f64::NAN
                },
            ),
            peak_t_db: if self.started {
                10.0 * self.peak_t2.log10()
            } else {
                0.0
            },
            ms_db: if self.lean {
                f64::NAN
            } else {
                self.tracking.ms_db()
            },
            damping_gain_margin_db: self.damping.gain_margin_db(),
            damping_phase_margin_deg: self.damping.phase_margin_deg(),
            input_ms_db: self.input.ms_db(),
            plant_input: {
                let mut m = self.input.margins();
                // An unstable loop has no margin (as for the tracking loop).
                if !stable {
                    m.gain_margin_db = -m.gain_margin_db.abs();
                }
                m
            },
            stable,
            span_stable,
            span_ms_db,
            // The walk sees L and G·K_r, not G: the grid fills it in.
            input_disturbance_peak_db: f64::NAN,
        }
    }
}

/// Margins and Ms of a loop known only as points of L (a measurement), by the same
/// reductions as [`PlantGrid::analyse`].
pub fn figures_of_loop(points: &[(f64, Complex<f64>)]) -> LoopMargins {
    let mut m = Margins::default();
    for &(f, l) in points {
        m.push_with_disk(f, l);
    }
    m.margins()
}

/// The gain (dB, the upper end: the range is symmetric in dB) and phase (degrees) the
/// balanced disk margin `alpha` guarantees together: gains in
/// [(1 − α/2)/(1 + α/2), (1 + α/2)/(1 − α/2)] and phases within ±2·atan(α/2).
pub fn disk_gain_phase(alpha: f64) -> (f64, f64) {
    let h = 0.5 * alpha;
    let gain_db = if h < 1.0 {
        20.0 * ((1.0 + h) / (1.0 - h)).log10()
    } else {
        f64::INFINITY
    };
    (gain_db, (2.0 * h.atan()).to_degrees())
}

/// The margins of one loop gain (measured, or predicted on the measured plant).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LoopMargins {
    /// Gain margin, dB (see [`LoopFigures::gain_margin_db`]).
    pub gain_margin_db: f64,
    /// Phase margin, degrees.
    pub phase_margin_deg: f64,
    /// Max |1/(1 + L)|, dB.
    pub ms_db: f64,
    /// The balanced disk margin α = 2 / max |S − T| (S = 1/(1 + L), T = L/(1 + L)):
    /// stable for any simultaneous gain-and-phase change inside the disk it defines.
    pub disk_margin: f64,
    /// The gain change, dB, the disk allows in either direction (with no phase change).
    pub disk_gain_margin_db: f64,
    /// The phase change, degrees, the disk allows (with no gain change).
    pub disk_phase_margin_deg: f64,
}

impl LoopMargins {
    /// No margins (nothing to reduce).
    pub const NONE: LoopMargins = LoopMargins {
        gain_margin_db: f64::NAN,
        phase_margin_deg: f64::NAN,
        ms_db: f64::NAN,
        disk_margin: f64::NAN,
        disk_gain_margin_db: f64::NAN,
        disk_phase_margin_deg: f64::NAN,
    };

    /// Figure by figure, the worse of two loops' margins (each figure its own worst).
    pub fn worse(&self, o: &LoopMargins) -> LoopMargins {
        LoopMargins {
            gain_margin_db: self.gain_margin_db.min(o.gain_margin_db),
            phase_margin_deg: self.phase_margin_deg.min(o.phase_margin_deg),
            ms_db: self.ms_db.max(o.ms_db),
            disk_margin: self.disk_margin.min(o.disk_margin),
            disk_gain_margin_db: self.disk_gain_margin_db.min(o.disk_gain_margin_db),
            disk_phase_margin_deg: self.disk_phase_margin_deg.min(o.disk_phase_margin_deg),
        }
    }
}
