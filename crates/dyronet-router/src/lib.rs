//! DyRoNet itself (SPEC §1.2–1.5, §2.3): the speed router on frame differences, the E² router
//! supervision, the model bank (K branches of any family and scale, optionally LoRA-adapted) and
//! the dispatcher that runs only the routed branch per sample while keeping every branch's history.
//!
//! * [`router`]: upstream `SpeedDetector` (keys `speed_detector.*`), input variants, batch rules.
//! * [`e2`]: E² targets from a loss matrix and latencies, the KL loss (paper and upstream forms).
//! * [`bank`]: the TOML bank file, branch loading through the detector zoo, upstream DyRoNet
//!   checkpoints with branch-indexed keys.
//! * [`dispatch`]: per-sequence raw-frame history, routing policies, streaming feature buffers.
//! * [`train`]: alternating router / branch training with E² targets, the MoE gate baseline.
//! * [`evaluate`]: every routing strategy on a bank, COCO stats, selection, latency, the table.

pub mod bank;
pub mod dispatch;
pub mod e2;
pub mod evaluate;
pub mod router;
pub mod stale;
pub mod train;

pub use bank::{Bank, BankFile, Branch};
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
}
