//! The sAP toolkit's scheduling regimes (SPEC §6.3, "three latency regimes").

use std::fmt;
use std::str::FromStr;

use serde::Serialize;

/// How frames are scheduled onto the detector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum Schedule {
    /// One device (`sAP:det/srt_det.py`): the detector always takes the latest available frame;
    /// frames that arrive while it is busy are skipped; when it is faster than a frame it idles
    /// until the next one arrives.
    ///
    /// * `det_stride`: process every `det_stride`-th *candidate* frame (1 = all).
    /// * `dynamic`: the "shrinking-tail" rule: with ρ = mean runtime × fps > 1, skip a candidate
    ///   frame when ρ < ⌊(fc − k) + ρ⌋ (waiting for the next frame finishes no later).
    SingleGpu { det_stride: usize, dynamic: bool },
    /// Infinitely many devices (`sAP:det/srt_det_inf.py`): every frame starts when it arrives
    /// and finishes after its own runtime; outputs are ordered by finishing time (stable).
    InfiniteGpu,
}

impl Default for Schedule {
    fn default() -> Self {
        Self::latest()
    }
}

impl Schedule {
    /// Latest available frame, every candidate processed.
    pub const fn latest() -> Self {
        Self::SingleGpu {
            det_stride: 1,
            dynamic: false,
        }
    }
}

impl fmt::Display for Schedule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::SingleGpu {
                det_stride: 1,
                dynamic: false,
            } => write!(f, "latest"),
            Self::SingleGpu {
                det_stride,
                dynamic: false,
            } => write!(f, "stride:{det_stride}"),
            Self::SingleGpu {
                det_stride: 1,
                dynamic: true,
            } => write!(f, "dynamic"),
            Self::SingleGpu {
                det_stride,
                dynamic: true,
            } => write!(f, "dynamic+stride:{det_stride}"),
            Self::InfiniteGpu => write!(f, "infinite"),
        }
    }
}

impl FromStr for Schedule {
    type Err = String;

    /// `latest`, `stride:N`, `dynamic`, `dynamic+stride:N` or `infinite`.
    fn from_str(s: &str) -> Result<Self, String> {
        let stride = |n: &str| -> Result<usize, String> {
            match n.parse::<usize>() {
                Ok(v) if v >= 1 => Ok(v),
                _ => Err(format!("stride must be an integer >= 1, got \"{n}\"")),
            }
        };
        match s {
            "latest" => Ok(Self::latest()),
            "dynamic" => Ok(Self::SingleGpu {
                det_stride: 1,
                dynamic: true,
            }),
            "infinite" => Ok(Self::InfiniteGpu),
            _ => {
                if let Some(n) = s.strip_prefix("stride:") {
                    Ok(Self::SingleGpu {
                        det_stride: stride(n)?,
                        dynamic: false,
                    })
                } else if let Some(n) = s.strip_prefix("dynamic+stride:") {
                    Ok(Self::SingleGpu {
                        det_stride: stride(n)?,
                        dynamic: true,
                    })
                } else {
                    Err(format!(
                        "unknown scheduler \"{s}\": expected latest, stride:N, dynamic, dynamic+stride:N or infinite"
                    ))
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_and_display_round_trip() {
        for s in [
            "latest",
            "stride:3",
            "dynamic",
            "dynamic+stride:2",
            "infinite",
        ] {
            let p: Schedule = s.parse().expect(s);
            assert_eq!(p.to_string(), s);
        }
        assert_eq!("stride:1".parse::<Schedule>(), Ok(Schedule::latest()));
        assert!("stride:0".parse::<Schedule>().is_err());
        assert!("fast".parse::<Schedule>().is_err());
    }
}
