//! Scale presets as data (SPEC §3.6).

/// Depth and width multipliers of a preset, and whether its k×k convs are depthwise-separable.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scale {
    pub depth: f64,
    pub width: f64,
    /// YOLOX's `depthwise=True` (YOLOX-Nano): the 3×3 convs of the stages, bottlenecks, PAFPN
    /// down-sampling and head become `DWConv` (`dconv` + `pconv`).
    pub depthwise: bool,
}

impl Scale {
    /// A preset with plain convs.
    pub const fn new(depth: f64, width: f64) -> Self {
        Self {
            depth,
            width,
            depthwise: false,
        }
    }

    /// The fixtures' "nano" (width 0.25, plain convs; not YOLOX-Nano, SPEC §3.6).
    pub const NANO_FIXTURE: Self = Self::new(0.33, 0.25);
    /// YOLOX-Nano: depth 0.33, width 0.25, depthwise-separable convs.
    pub const NANO: Self = Self {
        depthwise: true,
        ..Self::new(0.33, 0.25)
    };
    /// YOLOX-Tiny: depth 0.33, width 0.375.
    pub const TINY: Self = Self::new(0.33, 0.375);
    pub const S: Self = Self::new(0.33, 0.50);
    pub const M: Self = Self::new(0.67, 0.75);
    pub const L: Self = Self::new(1.0, 1.0);

    /// The named presets, one table: (name, scale).
    pub const PRESETS: [(&'static str, Self); 5] = [
        ("nano", Self::NANO),
        ("tiny", Self::TINY),
        ("s", Self::S),
        ("m", Self::M),
        ("l", Self::L),
    ];

    /// The preset called `name` (case-insensitive: nano, tiny, s, m, l).
    pub fn preset(name: &str) -> Option<Self> {
        Self::PRESETS
            .iter()
            .find(|(n, _)| n.eq_ignore_ascii_case(name))
            .map(|(_, s)| *s)
    }

    /// The preset name of this scale, if it is one (`None` for custom scales such as the fixtures'
    /// plain-conv nano).
    pub fn name(self) -> Option<&'static str> {
        Self::PRESETS
            .iter()
            .find(|(_, s)| *s == self)
            .map(|(n, _)| *n)
    }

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
