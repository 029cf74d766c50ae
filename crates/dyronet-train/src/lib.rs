//! Training for dyronet (SPEC §4, issue 6).
//!
//! * [`loss`]: the YOLOX / StreamYOLO-TAL detection loss with SimOTA label assignment, on tch
//!   autograd (the trainer calls `.backward()` on [`loss::LossOutput::total`]).
//! * [`loss_verify`]: the loss parity check against a model fixture's `loss.*` data, shared by the
//!   golden tests and `dyronet verify`.

pub mod loss;
pub mod loss_verify;

pub use loss::{
    detection_loss, simota, Assignment, HeadOutputs, LossConfig, LossError, LossOutput, LossValues,
    TalParams, Targets,
};
