//! The learned predictor's spectral helpers: tapered power spectra by FFT and the
//! lines found in them (see [`super::learned`]).

use rustfft::num_complex::Complex as C;

use super::learned::{LINE_PROMINENCE_DB, MAX_LINES, MIN_LINE_HZ};

const PI_F: f64 = std::f64::consts::PI;

/// The frequency of FFT bin `b` of `nfft` (its magnitude: the negative half mirrored).
pub(super) fn bin_hz(b: usize, nfft: usize, df: f64) -> f64 {
    b.min(nfft - b) as f64 * df
}

/// `|FFT(x · taper)|²` on `nfft` bins, and the taper's `Σ w²`.
pub(super) fn tapered_power(
    x: &[f64],
    nfft: usize,
    fft: &dyn rustfft::Fft<f64>,
    taper: fn(usize, usize) -> f64,
) -> (Vec<f64>, f64) {
    let n = x.len();
    let mut norm = 0.0;
    let mut buf: Vec<C<f64>> = (0..nfft)
        .map(|i| {
            if i < n {
                let w = taper(i, n);
                norm += w * w;
                C::new(x[i] * w, 0.0)
            } else {
                C::new(0.0, 0.0)
            }
        })
        .collect();
    fft.process(&mut buf);
    (buf.iter().map(|v| v.norm_sqr()).collect(), norm.max(1e-300))
}

pub(super) fn hann(i: usize, n: usize) -> f64 {
    (PI_F * (i as f64 + 0.5) / n as f64).sin().powi(2)
}

pub(super) fn blackman_harris(i: usize, n: usize) -> f64 {
    let x = 2.0 * PI_F * (i as f64 + 0.5) / n as f64;
    0.35875 - 0.48829 * x.cos() + 0.14128 * (2.0 * x).cos() - 0.01168 * (3.0 * x).cos()
}

/// The median power of log-spaced bands 10 % wide (at least `least` bins: six of the
/// taper's main lobes, so a line never fills its band) from bin `first` up, as a
/// function of the bin (the band it falls in).
fn band_medians(power: &[f64], first: usize, least: usize) -> impl Fn(usize) -> f64 {
    let mut edges = vec![first];
    while let Some(&e) = edges.last() {
        let next = ((e as f64 * 1.1).ceil() as usize).max(e + least.max(8));
        if next >= power.len() {
            break;
        }
        edges.push(next);
    }
    edges.push(power.len());
    let medians: Vec<f64> = edges
        .windows(2)
        .map(|w| {
            let mut v = power[w[0]..w[1]].to_vec();
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(0.0)
        })
        .collect();
    move |b: usize| {
        let i = edges.partition_point(|&e| e <= b).saturating_sub(1);
        medians.get(i).or(medians.last()).copied().unwrap_or(0.0)
    }
}

/// The spectrum's lines: local maxima over the Blackman–Harris main lobe that stand
/// [`LINE_PROMINENCE_DB`] over the median of the 10 % band they are in, above
/// [`MIN_LINE_HZ`]; the
/// [`MAX_LINES`] strongest, by frequency.
pub(super) fn peaks(power: &[f64], df: f64, nyquist_hz: f64, padding: f64) -> Vec<f64> {
    let half = power.len() / 2;
    let top = ((0.9 * nyquist_hz) / df) as usize;
    let first = (MIN_LINE_HZ / df).ceil() as usize;
    let prominence = 10f64.powf(LINE_PROMINENCE_DB / 10.0);
    let mut found: Vec<(f64, f64)> = Vec::new();
    // The main lobe's half-width: 4 bins of the window's own resolution.
    let width = (4.0 * padding).ceil() as usize;
    // The floor: the median of bands 10 % wide or six main lobes (a line's few bins do
    // not move it), computed once.
    let floor = band_medians(
        &power[..half.max(1)],
        first.max(1),
        (48.0 * padding) as usize,
    );
    for b in first.max(width)..top.min(half.saturating_sub(width)) {
        let p = power[b];
        if p <= 0.0 || p < prominence * floor(b) {
            continue;
        }
        if (b - width..=b + width).any(|j| j != b && power[j] > p) {
            continue;
        }
        let (a, c) = (power[b - 1].max(1e-300).ln(), power[b + 1].max(1e-300).ln());
        let m = p.ln();
        let denom = a - 2.0 * m + c;
        let shift = if denom < 0.0 {
            (0.5 * (a - c) / denom).clamp(-0.5, 0.5)
        } else {
            0.0
        };
        found.push(((b as f64 + shift) * df, p));
    }
    found.sort_by(|a, b| b.1.total_cmp(&a.1));
    found.truncate(MAX_LINES);
    let mut f: Vec<f64> = found.into_iter().map(|(f, _)| f).collect();
    f.sort_by(f64::total_cmp);
    f
}
