//! Streaming perception runtime (SPEC §6.3), framework-free.
//!
//! * [`clock`]: the [`Clock`] trait, with [`SimClock`] (f64 seconds accumulated exactly as the sAP
//!   toolkit does: `t += r`, `t = k / fps`, `fc = t * fps`) and [`WallClock`].
//! * [`runtime`]: per-branch [`RuntimeModel`]s (constant, empirical samples drawn like numpy's
//!   legacy `np.random.choice`, explicit sequences), with `perf_factor`.
//! * [`schedule`]: the toolkit's scheduling regimes ([`Schedule`]): latest available frame with
//!   busy skipping, det-stride, the dynamic "shrinking-tail" rule, infinite GPUs.
//! * [`policy`]: the [`Policy`] trait that picks a branch per frame, with fixed, seeded random,
//!   table (oracle), per-state ([`StatePolicy`]: a branch per motion state) and callback policies; [`strategy`]: the one strategy grammar
//!   ([`StrategySpec`]) and the frame-keyed random choice every command shares.
//! * [`profile`]: the typed, versioned latency profile ([`LatencyProfile`]) that
//!   `dyronet bench latency` writes and the simulated clock charges.
//! * [`sim`]: simulation from cached per-frame detections of every branch ([`simulate`]),
//!   producing the streaming results file (`dyronet_data::StreamResults`) that the sAP evaluator
//!   reads, plus a per-frame trace; and [`sim::run_realtime`], the real-time loop over any clock.
//! * [`oracle`]: the streaming oracle ([`streaming_oracle`]): with hindsight, a branch per
//!   window of frames, searched through the same simulator and scored by a per-window stand-in
//!   of sAP (an estimate of a router's headroom, not a bound).
//! * [`rng`]: numpy-compatible MT19937 `RandomState` (legacy seeding, `randint`) and numpy's
//!   pairwise `mean`, so that empirical draws and the dynamic rule's mean match upstream bit for bit.

pub mod cache;
pub mod clock;
pub mod oracle;
pub mod policy;
pub mod profile;
pub mod rng;
pub mod runtime;
pub mod schedule;
pub mod sim;
pub mod strategy;

pub use cache::DetectionCache;
pub use clock::{Clock, SimClock, WallClock};
pub use oracle::{
    streaming_oracle, streaming_oracle_cached, streaming_oracle_with, Continuation, OracleOptions,
    OracleProgress, OracleStats, StreamingOracle,
};
pub use policy::{
    image_states, FixedPolicy, FnPolicy, FrameContext, FrameFeatures, NoFeatures, Policy,
    RandomPolicy, StatePolicy, StateTable, TablePolicy, MOTION_STATE_FIELD,
};
pub use profile::{
    BranchLatency, Decision, Derivation, ForwardMode, LatencyProfile, Preset, Timing,
};
pub use runtime::{RuntimeModel, RuntimeSampler, RuntimeSource};
pub use schedule::Schedule;
pub use sim::{
    run_realtime, simulate, simulate_with, CacheSource, CachedBranch, DrawState, Outcome,
    OutputSource, RealtimeOptions, SequenceTrace, SimOptions, Simulation, Step, Timed,
};
pub use strategy::{random_branch, BranchRef, StrategyKind, StrategySpec, STRATEGY_FORMS};

/// Every way building or running a streaming simulation can fail.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    #[error(transparent)]
    Data(#[from] dyronet_data::DataError),
    #[error("{0}")]
    Invalid(String),
    #[error("runtime of branch \"{branch}\": {message}")]
    Runtime { branch: String, message: String },
    #[error("policy {policy}: {message}")]
    Policy { policy: String, message: String },
}

impl StreamError {
    pub fn invalid(message: impl Into<String>) -> Self {
        Self::Invalid(message.into())
    }
}
