//! The oracle strategy's criterion for the offline evaluation of a bank: the per-frame SP loss of
//! every branch (the family's detection loss, [`crate::loss`]), plugged into
//! [`dyronet_runtime::evaluate`] as its [`FrameLosses`]. [`evaluate`] and
//! [`evaluate_with_progress`] are `dyronet eval dyronet`'s entry points: every strategy, the
//! oracle and the `mean_loss` column included.

use dyronet_router::bank::{scale_label, Bank};
use dyronet_router::RouterError;
use dyronet_runtime::evaluate::{evaluate_with, EvalReport, FrameLosses, Gate, Strategy};
use dyronet_runtime::frameset::FrameSet;

use crate::dyronet::{branch_loss_config, per_sample_losses, TrainData};

/// Per-frame SP losses with the family's loss (original TAL parameters), in batches of 8 frames.
#[derive(Debug, Clone, Copy, Default)]
pub struct SpLosses;

impl FrameLosses for SpLosses {
    fn frame_losses(
        &self,
        bank: &Bank,
        val: &FrameSet,
        n: usize,
        step: &dyn Fn(usize),
    ) -> Result<Vec<Vec<f32>>, RouterError> {
        let k = bank.k();
        let data = TrainData::new(val, bank)?;
        let mut m = vec![vec![0f32; k]; n];
        for (br, b) in bank.branches.iter().enumerate() {
            let lc = branch_loss_config(
                b.detector.spec.family,
                &scale_label(b.detector.spec.scale),
                b.detector.spec.num_classes,
                "original",
            );
            for start in (0..n).step_by(8) {
                let items: Vec<(usize, bool)> =
                    (start..(start + 8).min(n)).map(|i| (i, false)).collect();
                let l = per_sample_losses(&b.detector.model, &data.batch(br, &items), &lc)?;
                for (j, &(i, _)) in items.iter().enumerate() {
                    m[i][br] = l[j];
                }
                step(items.len());
            }
        }
        Ok(m)
    }
}

/// Evaluate `strategies` on the first `limit` frames of `val` (0 = all), the oracle's losses by
/// [`SpLosses`].
pub fn evaluate(
    bank: &Bank,
    val: &FrameSet,
    limit: usize,
    strategies: &[Strategy],
    gate: Option<&Gate>,
) -> Result<EvalReport, RouterError> {
    evaluate_with_progress(bank, val, limit, strategies, gate, &|_, _| {})
}

/// [`evaluate`], calling `progress(done, total)` as the work goes: one unit per frame of each
/// network pass (every branch, the router, the gate, the oracle's losses) and per strategy scored.
pub fn evaluate_with_progress(
    bank: &Bank,
    val: &FrameSet,
    limit: usize,
    strategies: &[Strategy],
    gate: Option<&Gate>,
    progress: &dyn Fn(usize, usize),
) -> Result<EvalReport, RouterError> {
    evaluate_with(
        bank,
        val,
        limit,
        strategies,
        gate,
        Some(&SpLosses),
        progress,
    )
}
