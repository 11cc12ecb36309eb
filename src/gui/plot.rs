//! Plot helpers: min/max decimation so long records stay smooth, and export of the
//! visible data to CSV with a metadata header.

use std::fmt::Write as _;
use std::path::Path;

/// Reduces `(x, y)` to at most about `2 · buckets` points, keeping each bucket's minimum
/// and maximum in their original order, so peaks and loops survive decimation.
pub fn min_max_decimate(x: &[f64], y: &[f64], buckets: usize) -> Vec<[f64; 2]> {
    let n = x.len().min(y.len());
    if n <= 2 * buckets.max(1) {
        return (0..n).map(|i| [x[i], y[i]]).collect();
    }
    let per = n.div_ceil(buckets);
    let mut out = Vec::with_capacity(2 * buckets + 2);
    let mut start = 0;
    while start < n {
        let end = (start + per).min(n);
        let (mut lo, mut hi) = (start, start);
        for i in start..end {
            if y[i] < y[lo] {
                lo = i;
            }
            if y[i] > y[hi] {
                hi = i;
            }
        }
        let (a, b) = if lo <= hi { (lo, hi) } else { (hi, lo) };
        out.push([x[a], y[a]]);
        if b != a {
            out.push([x[b], y[b]]);
        }
        start = end;
    }
    out
}

/// Writes named series (each a list of points) as CSV: a `#` metadata header, then
/// `series,x,y` rows. Atomic.
pub fn export_csv(
    path: &Path,
    metadata: &[(String, String)],
    series: &[(&str, &[[f64; 2]])],
) -> std::io::Result<()> {
    let mut text = String::new();
    for (k, v) in metadata {
        let _ = writeln!(text, "# {k}: {v}");
    }
    text.push_str("series,x,y\n");
    for (name, points) in series {
        for p in *points {
            let _ = writeln!(text, "{name},{},{}", p[0], p[1]);
        }
    }
    crate::atomic_file::write(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_the_extremes() {
        let x: Vec<f64> = (0..100_000).map(|i| i as f64).collect();
        let mut y: Vec<f64> = x.iter().map(|v| (v * 1e-3).sin()).collect();
        y[54_321] = 10.0;
        let d = min_max_decimate(&x, &y, 500);
        assert!(d.len() <= 1002);
        assert!(d.iter().any(|p| p[1] == 10.0));
    }
}
