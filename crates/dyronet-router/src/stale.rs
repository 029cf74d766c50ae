//! [`StaleBuffer`]: the rule for a StreamYOLO feature buffer that does not hold frame t−1 (SPEC
//! §6.3 item 5). Its own module: the bank file names it (`stale_buffer`) and the dispatcher applies
//! it: both import it here, so the bank does not import the dispatcher (which imports the bank).

use crate::RouterError;

/// What a StreamYOLO branch does when its feature buffer does not hold frame t−1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StaleBuffer {
    /// Recompute the support features from the stored raw frame t−1 (exact; default).
    #[default]
    Recompute,
    /// Use the current frame as its own support (cheaper, SPEC §6.3).
    CurrentFrame,
}

impl StaleBuffer {
    pub fn parse(s: &str) -> Result<Self, RouterError> {
        match s {
            "recompute" => Ok(Self::Recompute),
            "current-frame" => Ok(Self::CurrentFrame),
            _ => Err(RouterError::Config(format!(
                "stale_buffer {s:?}: expected recompute or current-frame"
            ))),
        }
    }
}
