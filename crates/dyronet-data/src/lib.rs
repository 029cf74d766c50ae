//! COCO / Argoverse-HD annotation and result types, JSON loading with precise error messages, and
//! validation. Framework-free.
//!
//! * [`coco`]: ground truth (`images`, `annotations`, `categories`, plus the Argoverse-HD fields
//!   `sequences`, `seq_dirs`, per-image `sid`/`fid`/`name`) and COCO detection results.
//! * [`streaming`]: the per-sequence timestamped output file of a streaming run (SPEC §7.2).
//! * [`json`]: reading JSON files so that a syntax or schema error names the file, line and column.
//! * [`nuscenes`]: nuScenes / nuScenes-H 3D annotations → 2D camera boxes (the devkit export rule) in
//!   the Argoverse-HD layout.

pub mod argoverse;
pub mod coco;
pub mod error;
pub mod fixtures;
pub mod json;
pub mod loader;
pub mod nuscenes;
pub mod preprocess;
pub mod samples;
pub mod streaming;
pub mod synth;

pub use coco::{Annotation, Category, CocoGt, Detection, Image};
pub use error::DataError;
pub use streaming::{SequenceOutputs, StreamOutput, StreamResults};
