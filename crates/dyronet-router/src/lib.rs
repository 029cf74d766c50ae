//! DyRoNet itself (SPEC §1.2–1.5, §2.3): the speed router on frame differences, the E² router
//! supervision, the model bank (K branches of any family and scale, optionally LoRA-adapted),
//! the dispatcher that runs only the routed branch per sample while keeping every branch's history,
//! and the MoE baseline's gate. Inference only: the crate does not depend on `dyronet-train` (the
//! DyRoNet trainer is `dyronet_train::dyronet`; running a bank over a split and evaluating every
//! strategy offline is `dyronet_runtime::evaluate`).
//!
//! * [`router`]: upstream `SpeedDetector` (keys `speed_detector.*`), input variants, batch rules.
//! * [`e2`]: E² targets from a loss matrix and latencies, the KL loss (paper and upstream forms).
//! * [`bank`]: the TOML bank file, branch loading through the detector zoo, upstream DyRoNet
//!   checkpoints with branch-indexed keys.
//! * [`stale`]: what a StreamYOLO branch does when its feature buffer misses frame t−1 (named by
//!   the bank file, applied by the dispatcher).
//! * [`dispatch`]: per-sequence raw-frame history, routing policies, streaming feature buffers.
//! * [`rules`]: the selection rules that look at frames (mean difference, smallest/largest
//!   branch, the upstream router feed), shared by the dispatcher, the offline evaluation and the
//!   live path.
//! * [`moe`]: the MoE gate and the combination of the branches' decoded outputs by its weights.

pub mod bank;
pub mod dispatch;
pub mod e2;
pub mod moe;
pub mod router;
pub mod rules;
pub mod stale;

pub use bank::{Bank, BankFile, Branch, Placement};
pub use dispatch::{Dispatcher, FrameIn, Mode, Policy, Routed};
pub use router::{BatchRule, FrameFeed, RouterConfig, RouterInput, SpeedRouter};
pub use stale::StaleBuffer;

/// Errors of the router crate; messages name the file, the field or the shape involved.
#[derive(Debug, thiserror::Error)]
pub enum RouterError {
    #[error("{0}")]
    Config(String),
    #[error("{0}")]
    Shape(String),
    #[error("{path}: {message}")]
    Bank { path: String, message: String },
    #[error(transparent)]
    Ckpt(#[from] dyronet_ckpt::CkptError),
    #[error(transparent)]
    Nn(#[from] dyronet_nn::NnError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error(transparent)]
    Detector(#[from] dyronet_detectors::DetectorError),
    /// A bank branch's checkpoint whose model spec cannot be detected.
    #[error("{path}: {source}")]
    Spec {
        path: String,
        source: dyronet_detectors::DetectorError,
    },
}
