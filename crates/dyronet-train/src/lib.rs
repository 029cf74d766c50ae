//! Training (SPEC §4, §5.7, "what upstream actually does" F6/F10): the optimiser with YOLOX's
//! parameter groups, the learning-rate schedule, the EMA of the weights and checkpoints that are
//! written atomically and resume a run exactly.

pub mod ema;
pub mod optim;
pub mod schedule;
pub mod state;
