//! Scale presets as data (SPEC §3.6).

/// Depth and width multipliers of a preset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scale {
    pub depth: f64,
    pub width: f64,
}

impl Scale {
    pub const NANO_FIXTURE: Self = Self {
        depth: 0.33,
        width: 0.25,
    };
    pub const S: Self = Self {
        depth: 0.33,
        width: 0.50,
    };
    pub const M: Self = Self {
        depth: 0.67,
        width: 0.75,
    };
    pub const L: Self = Self {
        depth: 1.0,
        width: 1.0,
    };

    /// Base channels `int(64 w)`.
    pub fn base(self) -> i64 {
        (64.0 * self.width) as i64
    }

    /// `max(round(3 d), 1)` (Python's round; 3d is never exactly .5 here).
    pub fn n1(self) -> usize {
        ((3.0 * self.depth).round() as usize).max(1)
    }

    /// PAFPN CSP depth `round(3 d)`.
    pub fn n_fpn(self) -> usize {
        (3.0 * self.depth).round() as usize
    }

    /// `int(c * w)` for the PAFPN / head channel counts.
    pub fn ch(self, c: f64) -> i64 {
        (c * self.width) as i64
    }
}
