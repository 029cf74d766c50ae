//! Learning-rate schedules (SPEC §5.7, F6). Iteration `i` (0-based, global) trains with `lr(i)`;
//! YOLOX sets `lr(i + 1)` after step `i`, and its warm-up starts from 0, so both agree.

use serde::{Deserialize, Serialize};

/// Which schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScheduleKind {
    /// The paper's: quadratic warm-up from 0 to lr0, then cosine to `min_lr_ratio · lr0`
    /// (`yoloxwarmcos` with `no_aug_epochs = 0`). Project default.
    WarmCos,
    /// Upstream's effective schedule (`no_aug_epochs = max_epoch`, F6): quadratic warm-up, then
    /// a constant `min_lr_ratio · lr0`.
    UpstreamConstant,
}

/// A schedule over `total` iterations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LrSchedule {
    pub kind: ScheduleKind,
    /// Base learning rate (lr per image × batch size).
    pub lr0: f64,
    /// Warm-up iterations W (one epoch by default).
    pub warmup: u64,
    /// Total iterations T.
    pub total: u64,
    /// lr_min = ratio · lr0 (0.05).
    pub min_lr_ratio: f64,
}

impl LrSchedule {
    /// `lr(i)` by the formula of SPEC §5.7 (`yolox_warm_cos_lr`, warm-up lr start 0).
    pub fn lr(&self, i: u64) -> f64 {
        let (w, t) = (self.warmup as f64, self.total as f64);
        let na = match self.kind {
            ScheduleKind::WarmCos => 0.0,
            ScheduleKind::UpstreamConstant => t,
        };
        let lr_min = self.min_lr_ratio * self.lr0;
        let i = i as f64;
        if self.warmup > 0 && i <= w {
            self.lr0 * (i / w).powi(2)
        } else if i >= t - na {
            lr_min
        } else {
            let span = (t - w - na).max(1.0);
            lr_min
                + 0.5 * (self.lr0 - lr_min) * (1.0 + (std::f64::consts::PI * (i - w) / span).cos())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(kind: ScheduleKind) -> LrSchedule {
        LrSchedule {
            kind,
            lr0: 0.01,
            warmup: 10,
            total: 110,
            min_lr_ratio: 0.05,
        }
    }

    #[test]
    fn warm_cos_shape() {
        let s = s(ScheduleKind::WarmCos);
        assert_eq!(s.lr(0), 0.0);
        assert!((s.lr(5) - 0.01 * 0.25).abs() < 1e-15);
        assert!((s.lr(10) - 0.01).abs() < 1e-15);
        // Half-way through the cosine: the mean of lr0 and lr_min.
        assert!((s.lr(60) - (0.01 + 0.0005) / 2.0).abs() < 1e-12);
        assert!((s.lr(110) - 0.0005).abs() < 1e-15);
        for i in 10..110 {
            assert!(s.lr(i + 1) <= s.lr(i) + 1e-18, "not decreasing at {i}");
        }
    }

    #[test]
    fn upstream_is_warmup_then_constant() {
        let s = s(ScheduleKind::UpstreamConstant);
        assert!((s.lr(10) - 0.01).abs() < 1e-15);
        for i in 11..200 {
            assert!((s.lr(i) - 0.0005).abs() < 1e-15);
        }
    }
}
