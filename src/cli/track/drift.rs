//! The drift of a held step (`drift_pct`), taken as the ticks arrive.

use super::*;

/// The drift of a held step: the mean position over [`DRIFT_WINDOW_S`] from
/// [`DRIFT_FROM_S`] after the step, against the mean over the hold's last window, as %
/// of the step (the worse axis).
pub(super) struct Drift {
    step_um: f64,
    from_s: f64,
    end_s: f64,
    start: ([f64; 2], usize),
    last: std::collections::VecDeque<[f64; 2]>,
    window: usize,
}

/// When the drift's first window starts after the step, s (its ringing is over).
pub(super) const DRIFT_FROM_S: f64 = 0.5;

/// How long each window the drift averages is, s.
pub(super) const DRIFT_WINDOW_S: f64 = 0.01;

impl Drift {
    /// A watch for a step (or a ramp, a shaped step) held at least a second past
    /// [`DRIFT_FROM_S`] after it lands.
    pub(super) fn of(t: &Trajectory) -> Option<Self> {
        let (step_um, lands_s) = match t.shape {
            Shape::Step {
                from_um,
                to_um,
                at_s,
            } => ((to_um - from_um).abs(), at_s),
            Shape::Ramp {
                from_um,
                to_um,
                pass_s,
                blend_s,
                ..
            } => ((to_um - from_um).abs(), pass_s + blend_s),
            _ => return None,
        };
        (t.path_duration_s() - lands_s > DRIFT_FROM_S + 1.0).then(|| Self {
            step_um,
            from_s: t.ramp_in_s + lands_s + DRIFT_FROM_S,
            end_s: t.ramp_in_s + t.path_duration_s(),
            start: ([0.0; 2], 0),
            last: std::collections::VecDeque::new(),
            window: 0,
        })
    }

    pub(super) fn push(&mut self, s: &Sample) {
        if s.t_s < self.from_s || s.t_s > self.end_s + 1e-12 {
            return;
        }
        if s.t_s < self.from_s + DRIFT_WINDOW_S {
            self.start.0[0] += s.measured_um[0];
            self.start.0[1] += s.measured_um[1];
            self.start.1 += 1;
            self.window = self.start.1;
        }
        self.last.push_back(s.measured_um);
        if self.last.len() > self.window.max(1) {
            self.last.pop_front();
        }
    }

    pub(super) fn pct(&self) -> Option<f64> {
        let n = self.start.1;
        if n == 0 || self.last.len() < n || self.step_um <= 0.0 {
            return None;
        }
        let end = self
            .last
            .iter()
            .fold([0.0; 2], |a, m| [a[0] + m[0], a[1] + m[1]]);
        let d = |i: usize| (end[i] - self.start.0[i]).abs() / n as f64;
        Some(100.0 * d(0).max(d(1)) / self.step_um)
    }
}
