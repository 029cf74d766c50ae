//! Detector families on libtorch with the upstream checkpoint key layouts (SPEC §3).
//!
//! * [`yolox`]: CSPDarknet, PAFPN and the YOLOX / TAL head (same modules in every family).
//! * [`damo`]: DAMO-StreamNet (GiraffeNeckV2 with RepConv + deformable convolution);
//!   [`teacher`]: its distillation teacher, built through the [`zoo`].
//! * Raw outputs → [`yolox::decode`] → [`postprocess`] are three functions.

pub mod damo;
pub mod longshort;
pub mod postprocess;
pub mod scale;
pub mod streamyolo;
pub mod teacher;
pub mod verify;
pub mod yolox;
pub mod zoo;

pub use scale::Scale;
