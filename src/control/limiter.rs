//! The one place every commanded voltage goes through: clamp to the amplifier's range,
//! then limit the slew rate. Open loop, feedforward, PID, composite, ramps to the safe
//! state — every path calls [`VoltageLimiter::apply`], so no path can command a voltage
//! outside 0–150 V or a faster change than the slew limit.

/// Clamp and slew limit for one axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoltageLimiter {
    min_v: f64,
    max_v: f64,
    max_step_v: f64,
    last_v: f64,
}

impl VoltageLimiter {
    /// Limits to `[min_v, max_v]` and `slew_v_per_s` at control period `dt_s`, starting
    /// from `start_v`.
    pub fn new(min_v: f64, max_v: f64, slew_v_per_s: f64, dt_s: f64, start_v: f64) -> Self {
        Self {
            min_v,
            max_v,
            max_step_v: (slew_v_per_s * dt_s).abs(),
            last_v: start_v.clamp(min_v, max_v),
        }
    }

    /// The limited voltage for a request; a non-finite request holds the last voltage
    /// (the caller's safety logic trips on it separately).
    #[inline]
    pub fn apply(&mut self, request_v: f64) -> f64 {
        let target = if request_v.is_finite() {
            request_v.clamp(self.min_v, self.max_v)
        } else {
            self.last_v
        };
        let v = self.last_v + (target - self.last_v).clamp(-self.max_step_v, self.max_step_v);
        self.last_v = v.clamp(self.min_v, self.max_v);
        self.last_v
    }

    /// Whether the last output sits on a rail.
    pub fn saturated(&self) -> bool {
        self.last_v <= self.min_v || self.last_v >= self.max_v
    }

    /// The last output, V.
    pub fn last_v(&self) -> f64 {
        self.last_v
    }

    /// The range, V.
    pub fn range_v(&self) -> (f64, f64) {
        (self.min_v, self.max_v)
    }

    /// Largest change per control period, V.
    pub fn max_step_v(&self) -> f64 {
        self.max_step_v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clamps_and_slews() {
        let mut l = VoltageLimiter::new(0.0, 150.0, 1000.0, 1e-3, 0.0);
        assert_eq!(l.apply(500.0), 1.0);
        for _ in 0..200 {
            l.apply(500.0);
        }
        assert_eq!(l.last_v(), 150.0);
        assert!(l.saturated());
        assert_eq!(l.apply(f64::NAN), 150.0);
        assert_eq!(l.apply(-1e9), 149.0);
    }
}
