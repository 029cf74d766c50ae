//! Training (SPEC §4, §5.7, "what upstream actually does" F6/F10).
//!
//! * [`loss`]: the YOLOX / StreamYOLO-TAL detection loss with SimOTA label assignment, on tch
//!   autograd (the trainer calls `.backward()` on [`loss::LossOutput::total`]).
//! * [`loss_verify`]: the loss parity check against a model fixture's `loss.*` data, shared by the
//!   golden tests and `dyronet verify`.
//! * [`optim`], [`schedule`], [`ema`], [`state`]: SGD with YOLOX's parameter groups, the
//!   learning-rate schedule, the EMA of the weights, snapshots written atomically that resume a
//!   run exactly.
//! * [`config`], [`data`], [`evaluate`], [`trainer`]: the detector trainer behind
//!   `dyronet train detector` (the split in memory is `dyronet_runtime::FrameSet`, re-exported by
//!   [`data`]).
//! * [`dyronet`]: the DyRoNet trainer behind `dyronet train dyronet`: alternating router / branch
//!   epochs over a `dyronet_router` bank with E² targets, the MoE gate baseline, the export.
//! * [`oracle`]: the per-frame SP losses of every branch that the oracle strategy of
//!   `dyronet_runtime::evaluate` needs, and `dyronet eval dyronet`'s evaluation with them.
//! * [`distill`]: DAMO-StreamNet's distillation terms against the StreamYOLO-L teacher (§4.6).
//! * [`multiscale`]: SPEC §5.7's multi-scale draw, the batch resize and the label scaling.
//! * [`runlog`]: TensorBoard event files and `results.csv` in a run directory.
//!
//! This crate sits above `dyronet-router` and `dyronet-runtime` (neither depends on it).

pub mod config;
pub mod data;
pub mod distill;
pub mod dyronet;
pub mod ema;
pub mod evaluate;
pub mod loss;
pub mod loss_verify;
pub mod multiscale;
pub mod optim;
pub mod oracle;
pub mod runlog;
pub mod schedule;
pub mod state;
pub mod trainer;

pub use loss::{
    detection_loss, simota, Assignment, HeadOutputs, LossConfig, LossError, LossOutput, LossValues,
    TalParams, Targets,
};
