//! The live/offline path that runs a bank on frames (the crate map's `dyronet-runtime`): it sits
//! between the model bank and dispatcher of `dyronet-router` and the binary, and does not depend
//! on `dyronet-train`.
//!
//! * [`frames`]: the frames of a split per sequence and the on-demand loader of the live path.
//! * [`live`]: the live output source (the branch's real streaming forward with the buffer it
//!   really has, SPEC §6.3 (1).5), the frame-looking strategies and the one policy builder.
//! * [`profiler`]: the latency profile (SPEC §6.6) of a bank's branches and decision rules, as
//!   the live path runs them, into `dyronet_stream::LatencyProfile`.
//! * [`realtime`]: the real-time loop over a split on the wall clock.
//! * [`frameset`]: an Argoverse-HD-layout split with every frame decoded once and letterboxed to
//!   the network input, plus the per-frame facts a router run reads (`motion_state`, frame t−1).
//! * [`offline`]: the detections of one decoded head output in original-image pixels, and the
//!   offline-proxy COCO summary (SPEC §6.4, clean rule) of such detections.
//! * [`selection`]: the share of frames per branch, overall and per `motion_state`.
//! * [`evaluate`]: every routing strategy on a bank, COCO stats, selection, latency, the table
//!   (`dyronet eval dyronet`); the oracle's per-frame losses come from the caller
//!   ([`evaluate::FrameLosses`]; `dyronet_train::oracle` supplies the training loss).
//! * [`video`]: video files as a frame source and sink through the system's `ffmpeg` program.

pub mod evaluate;
pub mod frames;
pub mod frameset;
pub mod live;
pub mod offline;
pub mod profiler;
pub mod realtime;
pub mod selection;
pub mod video;

pub use evaluate::{EvalReport, FrameLosses, Strategy, StrategyResult};
pub use frameset::FrameSet;
pub use selection::Selection;

/// Errors of the runtime crate; messages name the file, the frame or the branch involved.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// A split, an annotation file or a frame that cannot be read.
    #[error("{0}")]
    Frames(String),
    /// A strategy, an option or a bank that does not fit the run.
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Stream(#[from] dyronet_stream::StreamError),
    #[error(transparent)]
    Router(#[from] dyronet_router::RouterError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}
