//! The one strategy grammar of every command (`--strategy`, `--policy`, `strategies = [...]`) and
//! the seeded random choice that every command draws the same way.
//!
//! ```text
//! router          the speed router's argmax on ΔI_t
//! fixed:K         always branch K (an index, or a branch name)
//! random[:SEED]   a uniform branch per frame, keyed by (sequence, frame) and SEED (default 0)
//! mean-diff       E[ΔI_t] sign: the largest branch when the mean frame difference is > 0, else the smallest
//! moe             every branch runs; outputs mixed by the gate's softmax before NMS
//! oracle          the branch with the lowest loss against the ground truth (offline evaluation)
//! streaming-oracle[:W]
//!                 with hindsight, a branch per window of W frames (default 4) searched through the
//!                 streaming simulator (crate::oracle; simulated streaming runs)
//! table:FILE      a branch per image id from a JSON file (cached-detection simulation)
//! state-table:FILE
//!                 a branch per state of the frame (its annotation's "motion_state") from a JSON
//!                 file (crate::policy::StateTable): a policy told the ego's motion state
//! ```
//!
//! Each command accepts the subset it can run ([`StrategySpec::check_supported`]) and says which
//! forms those are when it gets another one.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use dyronet_data::samples::SplitMix64;

use crate::StreamError;

/// A branch named by index or by name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BranchRef {
    Index(usize),
    Name(String),
}

impl BranchRef {
    /// The index of this branch among `names`.
    pub fn resolve(&self, names: &[String]) -> Result<usize, StreamError> {
        let bad = |m: String| StreamError::Policy {
            policy: format!("fixed:{self}"),
            message: m,
        };
        match self {
            Self::Index(i) if *i < names.len() => Ok(*i),
            Self::Index(i) => Err(bad(format!(
                "branch {i} does not exist: there are {} branches (0..{}: {})",
                names.len(),
                names.len().saturating_sub(1),
                names.join(", ")
            ))),
            Self::Name(n) => names.iter().position(|b| b == n).ok_or_else(|| {
                bad(format!(
                    "no branch \"{n}\" (branches: {})",
                    names.join(", ")
                ))
            }),
        }
    }
}

impl fmt::Display for BranchRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Index(i) => write!(f, "{i}"),
            Self::Name(n) => write!(f, "{n}"),
        }
    }
}

/// The kind of a strategy, without its arguments (what a command supports).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StrategyKind {
    Router,
    Fixed,
    Random,
    MeanDiff,
    Moe,
    Oracle,
    StreamingOracle,
    Table,
    StateTable,
}

impl StrategyKind {
    /// The form of this kind in the grammar.
    pub fn form(self) -> &'static str {
        match self {
            Self::Router => "router",
            Self::Fixed => "fixed:K",
            Self::Random => "random[:SEED]",
            Self::MeanDiff => "mean-diff",
            Self::Moe => "moe",
            Self::Oracle => "oracle",
            Self::StreamingOracle => "streaming-oracle[:W]",
            Self::Table => "table:FILE.json",
            Self::StateTable => "state-table:FILE.json",
        }
    }
}

/// A parsed strategy.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StrategySpec {
    Router,
    Fixed(BranchRef),
    Random {
        seed: u64,
    },
    MeanDiff,
    Moe,
    Oracle,
    /// The streaming oracle with windows of `window` frames ([`crate::oracle`]).
    StreamingOracle {
        window: usize,
    },
    Table(PathBuf),
    /// A branch per state of the frame ([`crate::policy::StateTable`]).
    StateTable(PathBuf),
}

/// Every form of the grammar, for messages.
pub const STRATEGY_FORMS: &str = "router, fixed:K (a branch index or name), random, random:SEED, mean-diff, moe, oracle, streaming-oracle, streaming-oracle:W (frames per decision, >= 1), table:FILE.json or state-table:FILE.json";

impl StrategySpec {
    /// Parse one strategy; the error lists every valid form.
    pub fn parse(s: &str) -> Result<Self, StreamError> {
        let bad = |why: &str| {
            StreamError::invalid(format!("strategy \"{s}\": {why}expected {STRATEGY_FORMS}"))
        };
        let s = s.trim();
        Ok(match s {
            "router" => Self::Router,
            "random" => Self::Random { seed: 0 },
            "mean-diff" => Self::MeanDiff,
            "moe" => Self::Moe,
            "oracle" => Self::Oracle,
            "streaming-oracle" => Self::StreamingOracle {
                window: crate::oracle::DEFAULT_WINDOW,
            },
            _ => match s.split_once(':') {
                Some(("fixed", "")) => return Err(bad("no branch after \"fixed:\"; ")),
                Some(("fixed", k)) => Self::Fixed(match k.parse::<usize>() {
                    Ok(i) => BranchRef::Index(i),
                    Err(_) => BranchRef::Name(k.to_string()),
                }),
                Some(("random", seed)) => Self::Random {
                    seed: seed
                        .parse()
                        .map_err(|_| bad("the seed must be an integer in 0..2^64; "))?,
                },
                Some(("streaming-oracle", w)) => match w.parse::<usize>() {
                    Ok(window) if window >= 1 => Self::StreamingOracle { window },
                    _ => {
                        return Err(bad(
                            "the window of streaming-oracle:W must be an integer >= 1 (frames per decision); ",
                        ))
                    }
                },
                Some(("table", "")) => return Err(bad("no file after \"table:\"; ")),
                Some(("table", f)) => Self::Table(PathBuf::from(f)),
                Some(("state-table", "")) => return Err(bad("no file after \"state-table:\"; ")),
                Some(("state-table", f)) => Self::StateTable(PathBuf::from(f)),
                _ => return Err(bad("")),
            },
        })
    }

    /// [`Self::parse`], then [`Self::check_supported`].
    pub fn parse_supported(
        s: &str,
        supported: &[StrategyKind],
        context: &str,
    ) -> Result<Self, StreamError> {
        let spec = Self::parse(s)?;
        spec.check_supported(supported, context)?;
        Ok(spec)
    }

    pub fn kind(&self) -> StrategyKind {
        match self {
            Self::Router => StrategyKind::Router,
            Self::Fixed(_) => StrategyKind::Fixed,
            Self::Random { .. } => StrategyKind::Random,
            Self::MeanDiff => StrategyKind::MeanDiff,
            Self::Moe => StrategyKind::Moe,
            Self::Oracle => StrategyKind::Oracle,
            Self::StreamingOracle { .. } => StrategyKind::StreamingOracle,
            Self::Table(_) => StrategyKind::Table,
            Self::StateTable(_) => StrategyKind::StateTable,
        }
    }

    /// Fail unless this strategy's kind is among `supported`; `context` names the command
    /// (`"stream simulate (cached detections, no frames)"`).
    pub fn check_supported(
        &self,
        supported: &[StrategyKind],
        context: &str,
    ) -> Result<(), StreamError> {
        if supported.contains(&self.kind()) {
            return Ok(());
        }
        let forms: Vec<&str> = supported.iter().map(|k| k.form()).collect();
        // The two oracles are different things; say which one this is.
        let which = match self.kind() {
            StrategyKind::Oracle => "; oracle is the offline evaluation's per-frame oracle (the branch with the lowest loss on each frame, `eval dyronet`); the oracle of simulated streaming runs is streaming-oracle[:W] (`stream run`, `stream simulate`)",
            StrategyKind::StreamingOracle => "; streaming-oracle is the hindsight search of simulated streaming runs (`stream run`, `stream simulate`); the offline evaluation's per-frame oracle (`eval dyronet`) is oracle",
            _ => "",
        };
        Err(StreamError::invalid(format!(
            "strategy \"{self}\" is not available in {context}: it takes {}{which}",
            forms.join(", ")
        )))
    }

    /// Whether the strategy looks at the frames (and so is charged the decision's runtime).
    pub fn looks_at_frames(&self) -> bool {
        matches!(self, Self::Router | Self::MeanDiff | Self::Moe)
    }
}

impl fmt::Display for StrategySpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Router => write!(f, "router"),
            Self::Fixed(b) => write!(f, "fixed:{b}"),
            Self::Random { seed } => write!(f, "random:{seed}"),
            Self::MeanDiff => write!(f, "mean-diff"),
            Self::Moe => write!(f, "moe"),
            Self::Oracle => write!(f, "oracle"),
            Self::StreamingOracle { window } => write!(f, "streaming-oracle:{window}"),
            Self::Table(p) => write!(f, "table:{}", p.display()),
            Self::StateTable(p) => write!(f, "state-table:{}", p.display()),
        }
    }
}

impl FromStr for StrategySpec {
    type Err = StreamError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::parse(s)
    }
}

/// The random strategy's branch for frame `frame` of sequence `sequence` (their indices): a
/// uniform draw in `0..k` from SplitMix64 seeded by a hash of (seed, sequence, frame). Keyed by
/// the frame, not by the number of calls, so the same seed gives the same branch for the same
/// frame in every command (the dispatcher's stream number plays the sequence's part), whichever
/// frames a schedule skips. `k` must be > 0.
pub fn random_branch(seed: u64, sequence: usize, frame: usize, k: usize) -> usize {
    let mut h = SplitMix64::new(seed);
    let a = h.next_u64();
    let mut h = SplitMix64::new(a ^ (sequence as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93));
    let b = h.next_u64();
    let mut h = SplitMix64::new(b ^ (frame as u64).wrapping_mul(0xA076_1D64_78BD_642F));
    h.below(k.max(1) as u64) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_form_parses_and_prints_back() {
        for s in [
            "router",
            "fixed:0",
            "fixed:nano",
            "random:7",
            "mean-diff",
            "moe",
            "oracle",
            "streaming-oracle:4",
            "streaming-oracle:1",
            "streaming-oracle:30",
            "table:t.json",
            "state-table:s.json",
        ] {
            let p = StrategySpec::parse(s).expect(s);
            assert_eq!(p.to_string(), s);
            assert_eq!(StrategySpec::parse(&p.to_string()).expect(s), p);
        }
        assert_eq!(
            StrategySpec::parse("streaming-oracle").expect("default window"),
            StrategySpec::StreamingOracle { window: 4 }
        );
        assert_eq!(
            StrategySpec::parse("streaming-oracle:7").expect("7"),
            StrategySpec::StreamingOracle { window: 7 }
        );
        for bad in [
            "streaming-oracle:0",
            "streaming-oracle:",
            "streaming-oracle:-2",
            "streaming-oracle:x",
            "streaming-oracle:2.5",
            "streaming_oracle",
            "stream-oracle",
        ] {
            let e = StrategySpec::parse(bad).expect_err(bad).to_string();
            assert!(e.contains(STRATEGY_FORMS), "{bad}: {e}");
            if bad.starts_with("streaming-oracle:") {
                assert!(e.contains("integer >= 1"), "{bad}: {e}");
            }
        }
        assert_eq!(
            StrategySpec::parse("random").expect("random"),
            StrategySpec::Random { seed: 0 }
        );
        for bad in [
            "",
            "fixed:",
            "random:x",
            "rooter",
            "table:",
            "fixed",
            "state-table:",
            "state-table",
        ] {
            let e = StrategySpec::parse(bad).expect_err(bad).to_string();
            assert!(e.contains(STRATEGY_FORMS), "{bad}: {e}");
        }
    }

    #[test]
    fn fixed_resolves_by_index_or_name_with_clear_errors() {
        let names = vec!["nano".to_string(), "tiny".to_string()];
        let r = |s: &str| match StrategySpec::parse(s).expect(s) {
            StrategySpec::Fixed(b) => b.resolve(&names),
            _ => unreachable!(),
        };
        assert_eq!(r("fixed:1").expect("1"), 1);
        assert_eq!(r("fixed:tiny").expect("tiny"), 1);
        let e = r("fixed:2").expect_err("2").to_string();
        assert!(e.contains("2 branches") && e.contains("nano, tiny"), "{e}");
        let e = r("fixed:small").expect_err("small").to_string();
        assert!(e.contains("no branch \"small\""), "{e}");
    }

    #[test]
    fn unsupported_kind_lists_the_command_forms() {
        let e = StrategySpec::Router
            .check_supported(
                &[StrategyKind::Fixed, StrategyKind::Random],
                "stream simulate",
            )
            .expect_err("router")
            .to_string();
        assert!(
            e.contains("stream simulate") && e.contains("fixed:K, random[:SEED]"),
            "{e}"
        );
    }

    #[test]
    fn the_two_oracles_are_told_apart() {
        let offline = [StrategyKind::Fixed, StrategyKind::Oracle];
        let e = StrategySpec::StreamingOracle { window: 4 }
            .check_supported(&offline, "the offline evaluation (`eval dyronet`)")
            .expect_err("streaming in offline")
            .to_string();
        assert!(
            e.contains("streaming-oracle:4")
                && e.contains("fixed:K, oracle")
                && e.contains("hindsight search of simulated streaming runs")
                && e.contains("`eval dyronet`) is oracle"),
            "{e}"
        );
        let streaming = [StrategyKind::Fixed, StrategyKind::StreamingOracle];
        let e = StrategySpec::Oracle
            .check_supported(&streaming, "`stream run`")
            .expect_err("offline in streaming")
            .to_string();
        assert!(
            e.contains("fixed:K, streaming-oracle[:W]")
                && e.contains("lowest loss on each frame")
                && e.contains("is streaming-oracle[:W]"),
            "{e}"
        );
        assert!(StrategySpec::StreamingOracle { window: 2 }
            .check_supported(&streaming, "`stream run`")
            .is_ok());
        assert!(!StrategySpec::StreamingOracle { window: 2 }.looks_at_frames());
    }

    #[test]
    fn random_is_keyed_by_frame_and_uniform() {
        // The same (seed, sequence, frame) always gives the same branch, whatever else was drawn.
        assert_eq!(random_branch(3, 1, 17, 3), random_branch(3, 1, 17, 3));
        let draws: Vec<usize> = (0..3000).map(|f| random_branch(3, 0, f, 3)).collect();
        for b in 0..3 {
            let n = draws.iter().filter(|&&x| x == b).count();
            assert!((850..1150).contains(&n), "branch {b}: {n} / 3000");
        }
        // Seeds and sequences give other draws.
        let other: Vec<usize> = (0..3000).map(|f| random_branch(4, 0, f, 3)).collect();
        let seq1: Vec<usize> = (0..3000).map(|f| random_branch(3, 1, f, 3)).collect();
        let same = |a: &[usize], b: &[usize]| a.iter().zip(b).filter(|(x, y)| x == y).count();
        assert!(same(&draws, &other) < 1300, "seed 3 vs 4 agree too often");
        assert!(
            same(&draws, &seq1) < 1300,
            "sequence 0 vs 1 agree too often"
        );
        assert!((0..50).all(|f| random_branch(9, 2, f, 1) == 0));
    }
}
