//! The evaluation truth of dyronet: COCO bbox AP identical to pycocotools, streaming AP (sAP)
//! with the streaming toolkit's pairing rule, and the offline next-frame proxy. Framework-free.
//!
//! * [`coco`]: [`CocoIndex`] prepares ground truth once; [`CocoIndex::evaluate`] = `evaluate()` +
//!   `accumulate()` ([`CocoIndex::evaluate_images`] and [`ImageEvaluation::accumulate`] apart);
//!   [`summary::Summary`] = `summarize()`.
//! * [`stream`]: pairing of timestamped outputs with frames, diagnostics, sAP.
//! * [`proxy`]: the offline next-frame proxy (upstream-faithful and clean rules).
//! * [`bootstrap`]: paired bootstrap intervals over clips of stat differences between strategies,
//!   and the stats of a subset of frames ([`ImageEvaluation`] accumulated over multisets of images).
//! * [`stats`]: mean/std, ranks with average ties, Pearson and Spearman (scipy's definitions).
//! * [`factors`]: the appendix's factor analysis (per-clip factors against per-clip sAP).
//! * [`reference`]: a plain, loop-for-loop transliteration of pycocotools used to test the fast path.

pub mod bootstrap;
pub mod coco;
pub mod factors;
pub mod params;
pub mod proxy;
pub mod reference;
pub mod stats;
pub mod stream;
pub mod summary;

pub use coco::{CocoEvaluation, CocoIndex, DetArea, ImageEvaluation};
pub use params::Params;
pub use summary::Summary;

/// Evaluation errors (input problems are reported by `dyronet_data` before we get here).
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("invalid parameters: {0}")]
    Params(String),
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Data(#[from] dyronet_data::DataError),
}

/// Evaluate `dets` against `gt` with the default parameters and summarise: the one-call API.
pub fn evaluate_coco(
    gt: &dyronet_data::CocoGt,
    dets: &[dyronet_data::Detection],
) -> Result<(CocoEvaluation, Summary), EvalError> {
    let index = CocoIndex::new(gt)?;
    let e = index.evaluate(dets);
    let s = Summary::from_eval(&e);
    Ok((e, s))
}
