//! The designed damping loop as PyRPL's IIR module runs it: parallel sections with
//! first-order numerators, at `125 MHz / loops`, with coefficients rounded to the board's
//! fixed point, checked before anything is sent.
//!
//! The board's section `i` computes `y_i[n] = b0 x[n] + b1 x[n−1] − a1 y_i[n−1] −
//! a2 y_i[n−2]` and the module outputs `Σ y_i` (PyRPL's `red_pitaya_iir_block.v`, whose
//! difference equation is written with the denominator's signs inverted; the words it
//! reads hold `−a1` and `−a2`). A designed section with a second-order numerator is split
//! by polynomial division into a constant path and a section with a first-order one, so
//! the sum is exactly the designed filter before rounding.
//!
//! Rounding moves the poles: a lightly damped pole at a high module rate sits within a
//! few rounding steps of the unit circle. [`quantise`] refuses a set whose rounded poles
//! are not strictly inside it (Jury's conditions on the rounded `a1`, `a2`), or whose
//! coefficients do not fit the board's range, and reports the designed against the
//! rounded poles and response.

use nalgebra::Complex;
use serde::Serialize;

use crate::filters::Section;

/// PyRPL's module clock, Hz: the IIR runs at this rate divided by `loops`.
pub const CLOCK_HZ: f64 = 125e6;

/// The fewest `loops` the IIR module runs correctly at (PyRPL's `_minloops`).
pub const MIN_LOOPS: u32 = 5;

/// The most `loops` its 10-bit register holds (PyRPL's `_maxloops`).
pub const MAX_LOOPS: u32 = 1023;

/// How a board stores IIR coefficients: `bits`-bit two's complement with `shift`
/// fractional bits, at most `stages` parallel sections.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct IirFormat {
    /// Bits per coefficient (the board's IIRBITS, register 0x200).
    pub bits: u32,
    /// Fractional bits (IIRSHIFT, register 0x204).
    pub shift: u32,
    /// Parallel sections (IIRSTAGES, register 0x208).
    pub stages: usize,
}

impl IirFormat {
    /// The parameters of PyRPL's `red_pitaya_iir_block.v`: 32 bits, 29 fractional, 14
    /// sections. A real board reports its own; confirm them on the installed bitstream.
    pub const PYRPL: Self = Self {
        bits: 32,
        shift: 29,
        stages: 14,
    };

    /// One rounding step.
    pub fn resolution(&self) -> f64 {
        (-(self.shift as f64)).exp2()
    }

    /// The range of representable values, [lo, hi].
    pub fn range(&self) -> (f64, f64) {
        let top = ((self.bits - 1) as f64).exp2();
        (-top * self.resolution(), (top - 1.0) * self.resolution())
    }

    /// The integer the board stores for `value`, if it fits.
    pub fn quantise(&self, value: f64) -> Option<i64> {
        let (lo, hi) = self.range();
        let q = (value / self.resolution()).round();
        (value.is_finite() && value >= lo && value <= hi).then_some(q as i64)
    }

    /// The value of a stored integer.
    pub fn value(&self, stored: i64) -> f64 {
        stored as f64 * self.resolution()
    }
}

/// One of the board's parallel sections (scipy's signs: `a1`, `a2` as in `1 + a1 z⁻¹ +
/// a2 z⁻²`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BoardSection {
    /// Numerator b0.
    pub b0: f64,
    /// Numerator b1.
    pub b1: f64,
    /// Denominator a1.
    pub a1: f64,
    /// Denominator a2.
    pub a2: f64,
}

impl BoardSection {
    /// The section's response at `freq_hz` for sample period `dt_s`.
    pub fn response(&self, freq_hz: f64, dt_s: f64) -> Complex<f64> {
        let z1 = Complex::from_polar(1.0, -std::f64::consts::TAU * freq_hz * dt_s);
        let z2 = z1 * z1;
        (self.b0 + self.b1 * z1) / (1.0 + self.a1 * z1 + self.a2 * z2)
    }

    /// The poles: the roots of `z² + a1 z + a2` (two at 0 for a constant path).
    pub fn poles(&self) -> [Complex<f64>; 2] {
        let disc = Complex::new(self.a1 * self.a1 - 4.0 * self.a2, 0.0).sqrt();
        [(-self.a1 + disc) / 2.0, (-self.a1 - disc) / 2.0]
    }

    /// Whether both poles lie strictly inside the unit circle (Jury: `|a2| < 1` and
    /// `|a1| < 1 + a2`).
    pub fn is_stable(&self) -> bool {
        self.a2.abs() < 1.0 && self.a1.abs() < 1.0 + self.a2
    }
}

/// Why a loop cannot go onto the board.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IirError {
    /// More parallel sections than the bitstream has.
    #[error("the loop needs {needed} parallel IIR sections; the board has {available}")]
    TooManySections {
        /// Sections needed.
        needed: usize,
        /// Sections the board has.
        available: usize,
    },
    /// A coefficient outside the fixed-point range.
    #[error("IIR section {section}: {name} = {value} does not fit the board's range [{lo}, {hi}]")]
    OutOfRange {
        /// Which section.
        section: usize,
        /// Which coefficient.
        name: &'static str,
        /// Its value.
        value: f64,
        /// The range's ends.
        lo: f64,
        /// The range's ends.
        hi: f64,
    },
    /// Rounding puts a pole on or outside the unit circle.
    #[error(
        "IIR section {section}: after rounding to the board's fixed point a pole lies at radius {radius} (designed {designed_radius}); the loop would not be stable on the board"
    )]
    Unstable {
        /// Which section.
        section: usize,
        /// The rounded pole's radius.
        radius: f64,
        /// The designed pole's radius.
        designed_radius: f64,
    },
    /// A designed section the parallel form cannot hold.
    #[error(
        "a designed section with numerator b2 = {b2} over a constant denominator has no parallel form with first-order numerators"
    )]
    NoParallelForm {
        /// The offending b2.
        b2: f64,
    },
    /// A `loops` outside what the module runs at.
    #[error("IIR loops = {loops} is outside {MIN_LOOPS}..={MAX_LOOPS}")]
    Loops {
        /// The value asked for.
        loops: u32,
    },
}

/// The parallel form of one designed section: sections with first-order numerators
/// whose sum is the section's transfer function.
pub fn parallel_of(section: &Section) -> Result<Vec<BoardSection>, IirError> {
    let [b0, b1, b2] = section.b;
    let [a0, a1, a2] = section.a;
    let (b0, b1, b2, a1, a2) = (b0 / a0, b1 / a0, b2 / a0, a1 / a0, a2 / a0);
    if b2 == 0.0 {
        return Ok(vec![BoardSection { b0, b1, a1, a2 }]);
    }
    if a2 != 0.0 {
        // b(z⁻¹)/a(z⁻¹) = d + ((b0 − d) + (b1 − d a1) z⁻¹)/a(z⁻¹), d = b2/a2.
        let d = b2 / a2;
        return Ok(vec![
            BoardSection {
                b0: d,
                b1: 0.0,
                a1: 0.0,
                a2: 0.0,
            },
            BoardSection {
                b0: b0 - d,
                b1: b1 - d * a1,
                a1,
                a2,
            },
        ]);
    }
    if a1 != 0.0 {
        // (b0 + b1 z⁻¹ + b2 z⁻²)/(1 + a1 z⁻¹) = q0 + q1 z⁻¹ + (b0 − q0)/(1 + a1 z⁻¹).
        let q1 = b2 / a1;
        let q0 = (b1 - q1) / a1;
        return Ok(vec![
            BoardSection {
                b0: q0,
                b1: q1,
                a1: 0.0,
                a2: 0.0,
            },
            BoardSection {
                b0: b0 - q0,
                b1: 0.0,
                a1,
                a2: 0.0,
            },
        ]);
    }
    Err(IirError::NoParallelForm { b2 })
}

/// A designed pole and where rounding puts it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoleShift {
    /// Which section.
    pub section: usize,
    /// The designed pole (re, im).
    pub designed: [f64; 2],
    /// The rounded pole (re, im).
    pub quantised: [f64; 2],
    /// Their distance.
    pub moved: f64,
    /// The rounded pole's radius (below 1: stable).
    pub radius: f64,
}

/// A set of sections as the board will hold them, and what rounding did to them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Quantised {
    /// The format used.
    pub format: IirFormat,
    /// The module's sample period, s.
    pub dt_s: f64,
    /// The designed sections.
    pub designed: Vec<BoardSection>,
    /// The stored integers per section: b0, b1, a1, a2 (scipy's signs).
    pub stored: Vec<[i64; 4]>,
    /// The sections the stored integers give.
    pub quantised: Vec<BoardSection>,
    /// Every pole with a nonzero coefficient behind it, designed against rounded.
    pub poles: Vec<PoleShift>,
    /// The largest change of the summed response over the checked frequencies, dB.
    pub worst_gain_change_db: f64,
    /// The largest change of its phase there, degrees.
    pub worst_phase_change_deg: f64,
}

impl Quantised {
    /// The summed response of the rounded sections.
    pub fn response(&self, freq_hz: f64) -> Complex<f64> {
        sum_response(&self.quantised, freq_hz, self.dt_s)
    }

    /// The words PyRPL's IIR module reads from 0x8000: eight per section, `b0`, `b1`,
    /// `−a1`, `−a2`, each as its low then its high 32-bit word, and zeros up to the
    /// board's `stages`.
    pub fn words(&self) -> Vec<u32> {
        let mut words = vec![0u32; 8 * self.format.stages];
        for (i, q) in self.stored.iter().enumerate() {
            let board = [q[0], q[1], -q[2], -q[3]];
            for (k, v) in board.iter().enumerate() {
                let (lo, hi) = split_word(*v, self.format.bits);
                words[8 * i + 2 * k] = lo;
                words[8 * i + 2 * k + 1] = hi;
            }
        }
        words
    }
}

/// The summed response of parallel sections.
pub fn sum_response(sections: &[BoardSection], freq_hz: f64, dt_s: f64) -> Complex<f64> {
    sections.iter().map(|s| s.response(freq_hz, dt_s)).sum()
}

/// A `bits`-bit two's complement value as its low and high 32-bit words.
fn split_word(v: i64, bits: u32) -> (u32, u32) {
    let mask = if bits >= 64 {
        u64::MAX
    } else {
        (1u64 << bits) - 1
    };
    let u = (v as u64) & mask;
    ((u & 0xFFFF_FFFF) as u32, (u >> 32) as u32)
}

/// The value of a `bits`-bit two's complement number stored as two 32-bit words.
pub fn join_word(lo: u32, hi: u32, bits: u32) -> i64 {
    let u = (u64::from(hi) << 32) | u64::from(lo);
    let shift = 64 - bits.min(64);
    ((u << shift) as i64) >> shift
}

/// The sections a board's coefficient words hold (the inverse of [`Quantised::words`]),
/// as stored integers in scipy's signs.
pub fn stored_from_words(words: &[u32], format: &IirFormat) -> Vec<[i64; 4]> {
    words
        .chunks_exact(8)
        .map(|w| {
            let v = |k: usize| join_word(w[2 * k], w[2 * k + 1], format.bits);
            [v(0), v(1), -v(2), -v(3)]
        })
        .collect()
}

/// Rounds `sections` (at module period `dt_s`) to `format`, refusing a set that does
/// not fit or whose rounded poles are not strictly inside the unit circle, and
/// compares the rounded sum with the designed one at `check_freqs_hz`.
pub fn quantise(
    sections: &[BoardSection],
    format: &IirFormat,
    dt_s: f64,
    check_freqs_hz: &[f64],
) -> Result<Quantised, IirError> {
    if sections.len() > format.stages {
        return Err(IirError::TooManySections {
            needed: sections.len(),
            available: format.stages,
        });
    }
    let (lo, hi) = format.range();
    let mut stored = Vec::with_capacity(sections.len());
    let mut quantised = Vec::with_capacity(sections.len());
    let mut poles = Vec::new();
    for (i, s) in sections.iter().enumerate() {
        let mut q = [0i64; 4];
        for (k, (name, value)) in [("b0", s.b0), ("b1", s.b1), ("a1", s.a1), ("a2", s.a2)]
            .into_iter()
            .enumerate()
        {
            // The board holds −a1 and −a2: their range is the negated one.
            let stored_value = if k >= 2 { -value } else { value };
            q[k] = match format.quantise(stored_value) {
                Some(v) => {
                    if k >= 2 {
                        -v
                    } else {
                        v
                    }
                }
                None => {
                    return Err(IirError::OutOfRange {
                        section: i,
                        name,
                        value,
                        lo,
                        hi,
                    });
                }
            };
        }
        let r = BoardSection {
            b0: format.value(q[0]),
            b1: format.value(q[1]),
            a1: format.value(q[2]),
            a2: format.value(q[3]),
        };
        let designed_radius = s.poles().iter().map(|p| p.norm()).fold(0.0, f64::max);
        if !r.is_stable() {
            let radius = r.poles().iter().map(|p| p.norm()).fold(0.0, f64::max);
            return Err(IirError::Unstable {
                section: i,
                radius,
                designed_radius,
            });
        }
        // A second-order section's poles are the roots of z² + a1 z + a2; a
        // first-order one's is −a1 (rounding keeps a zero coefficient zero).
        let order = if s.a2 != 0.0 {
            2
        } else if s.a1 != 0.0 {
            1
        } else {
            0
        };
        let first = |a1: f64| [Complex::new(-a1, 0.0), Complex::new(0.0, 0.0)];
        let (d, rq) = if order == 2 {
            (s.poles(), r.poles())
        } else {
            (first(s.a1), first(r.a1))
        };
        for j in 0..order {
            poles.push(PoleShift {
                section: i,
                designed: [d[j].re, d[j].im],
                quantised: [rq[j].re, rq[j].im],
                moved: (d[j] - rq[j]).norm(),
                radius: rq[j].norm(),
            });
        }
        stored.push(q);
        quantised.push(r);
    }
    let (mut worst_db, mut worst_deg) = (0.0f64, 0.0f64);
    for &f in check_freqs_hz {
        let (d, r) = (
            sum_response(sections, f, dt_s),
            sum_response(&quantised, f, dt_s),
        );
        if d.norm() > 0.0 && r.norm() > 0.0 {
            worst_db = worst_db.max((20.0 * (r.norm() / d.norm()).log10()).abs());
            worst_deg = worst_deg.max((r / d).arg().to_degrees().abs());
        }
    }
    Ok(Quantised {
        format: *format,
        dt_s,
        designed: sections.to_vec(),
        stored,
        quantised,
        poles,
        worst_gain_change_db: worst_db,
        worst_phase_change_deg: worst_deg,
    })
}

/// The module period for `loops`, s, if the module runs at it.
pub fn module_period_s(loops: u32) -> Result<f64, IirError> {
    if (MIN_LOOPS..=MAX_LOOPS).contains(&loops) {
        Ok(f64::from(loops) / CLOCK_HZ)
    } else {
        Err(IirError::Loops { loops })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filters::Biquad;

    #[test]
    fn words_hold_the_boards_fixed_point_and_read_back() {
        let f = IirFormat::PYRPL;
        assert_eq!(f.range(), (-4.0, 4.0 - f.resolution()));
        assert_eq!(split_word(f.quantise(1.0).unwrap(), 32), (0x2000_0000, 0));
        assert_eq!(split_word(f.quantise(-1.0).unwrap(), 32), (0xE000_0000, 0));
        assert_eq!(join_word(0xE000_0000, 0, 32), -(1 << 29));
        assert_eq!(f.quantise(4.0), None);
        let s = BoardSection {
            b0: 1e-3,
            b1: -2.5e-4,
            a1: -1.999,
            a2: 0.9991,
        };
        let q = quantise(&[s], &f, 1e-5, &[100.0]).unwrap();
        let words = q.words();
        assert_eq!(words.len(), 8 * 14);
        // The board holds −a1 and −a2.
        assert_eq!(join_word(words[4], words[5], 32), -q.stored[0][2]);
        assert_eq!(stored_from_words(&words, &f)[0], q.stored[0]);
        for (v, qv) in [s.b0, s.b1, s.a1, s.a2].iter().zip(q.stored[0]) {
            assert!((f.value(qv) - v).abs() <= 0.5 * f.resolution());
        }
    }

    #[test]
    fn the_parallel_form_is_the_designed_section() {
        let dt = 1.0 / 125e3;
        for b in [
            Biquad::resonant_low_pass(420.0, 0.05, dt),
            Biquad::notch(357.0, 0.3, dt),
        ] {
            let parts = parallel_of(&Section::of(&b)).unwrap();
            assert_eq!(parts.len(), 2);
            for f in [1.0, 100.0, 420.0, 5000.0] {
                let (mag, phase) = b.response(f, dt);
                let h = sum_response(&parts, f, dt);
                let designed = Complex::from_polar(mag, phase);
                assert!(
                    (h - designed).norm() < 1e-9 * (1.0 + mag),
                    "{f} Hz: {h} vs {designed}"
                );
            }
        }
        // A section over a first-order denominator.
        let s = Section {
            b: [0.5, 0.2, 0.1],
            a: [1.0, -0.9, 0.0],
        };
        let parts = parallel_of(&s).unwrap();
        let z1: Complex<f64> = Complex::from_polar(1.0, -0.3);
        let h: Complex<f64> = (0.5 + 0.2 * z1 + 0.1 * z1 * z1) / (1.0 - 0.9 * z1);
        assert!((sum_response(&parts, 0.3 / std::f64::consts::TAU, 1.0) - h).norm() < 1e-12);
    }

    #[test]
    fn a_lightly_damped_resonance_at_the_top_rate_is_refused_and_a_sane_one_is_kept() {
        let f = IirFormat::PYRPL;
        // At 25 MHz a 400 Hz pole with ζ = 2e-6 sits ζωT = 2e-10 inside the unit
        // circle: rounding a2 (steps of 1.9e-9) puts it on the circle.
        let dt = module_period_s(MIN_LOOPS).unwrap();
        let bad = parallel_of(&Section::of(&Biquad::resonant_low_pass(400.0, 2e-6, dt))).unwrap();
        match quantise(&bad, &f, dt, &[100.0]) {
            Err(IirError::Unstable {
                radius,
                designed_radius,
                ..
            }) => {
                assert!(
                    radius >= 1.0 && designed_radius < 1.0,
                    "{radius} {designed_radius}"
                );
            }
            other => panic!("not refused: {other:?}"),
        }
        // At 122 kHz (loops 1023) with the damping a PPF uses, rounding moves the poles
        // by some 1e-8 of the unit disc and the response by far less than 0.01 dB.
        let dt = module_period_s(MAX_LOOPS).unwrap();
        let good = parallel_of(&Section::of(&Biquad::resonant_low_pass(400.0, 0.3, dt))).unwrap();
        let q = quantise(&good, &f, dt, &[10.0, 100.0, 400.0, 1000.0]).unwrap();
        assert_eq!(q.poles.len(), 2);
        for p in &q.poles {
            assert!(p.radius < 1.0 && p.moved < 1e-7, "{p:?}");
        }
        assert!(
            q.worst_gain_change_db < 0.01 && q.worst_phase_change_deg < 0.1,
            "{q:?}"
        );
        assert!(matches!(
            module_period_s(4),
            Err(IirError::Loops { loops: 4 })
        ));
    }

    #[test]
    fn a_coefficient_outside_the_range_is_refused_with_its_name_and_value() {
        let s = BoardSection {
            b0: 5.0,
            b1: 0.0,
            a1: 0.0,
            a2: 0.0,
        };
        let err = quantise(&[s], &IirFormat::PYRPL, 1e-5, &[]).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("b0 = 5") && text.contains("section 0"),
            "{text}"
        );
        let too_many = vec![s; 15];
        assert!(matches!(
            quantise(&too_many, &IirFormat::PYRPL, 1e-5, &[]),
            Err(IirError::TooManySections {
                needed: 15,
                available: 14
            })
        ));
    }
}
