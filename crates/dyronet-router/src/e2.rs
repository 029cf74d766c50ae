//! E² router supervision (SPEC §1.5, §2.2 F3/F4, §2.3, §4.7): which branch a sample should have
//! been routed to, and the router's loss against it.
//!
//! For a batch of B samples and K branches the caller supplies
//! * a **loss matrix** `v_sp [B][K]`: branch k's streaming-perception loss on sample b (computed by
//!   the training code with the branches in inference mode, SPEC F14), and
//! * **times** `v_time`: a per-branch latency table in seconds (the project default, SPEC F4; see
//!   [`time_matrix_from_table`]) or upstream's per-sample wall-clock matrix `[B][K]`.
//!
//! Target: `c_b = argmin_k softmax(v_time_b / τ)_k · v_sp_{b,k}` (ties → the first index), the
//! one-hot of `c_b` is `f^{E²}`; loss: `KL(f ‖ p) = −log p_{b,c_b}` averaged over the batch.
//!
//! **Why the unit of τ matters.** The softmax is not scale-invariant: `softmax(t/τ)` with times in
//! seconds and τ = 1 s (the paper's formula, upstream's code) gives weights within ~1 % of uniform
//! per 10 ms of latency difference, so the target is essentially `argmin v_sp` and latency hardly
//! counts. The same latencies in milliseconds with τ = 1 would make the weight of the slower
//! branch vanish (`e^{−Δms}`), and the target would always be the fastest branch. τ is therefore
//! given in seconds and is the knob that sets how much a branch's latency is worth against its
//! loss: τ = 1 s reproduces the paper; smaller τ favours fast branches more strongly.

use tch::{Kind, Tensor};

use crate::RouterError;

/// How the E² loss is computed from the router output (SPEC F3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum KlVariant {
    /// `KL(onehot ‖ p) = mean_b(−log p_{b,c_b})` on the log-softmax of the logits (the paper's
    /// intent; project default).
    #[default]
    Paper,
    /// Upstream's `KLDivLoss(reduction="batchmean", log_target=True)(probs, one_hot)`: the
    /// probabilities read as log-probabilities and the one-hot as log-targets, i.e.
    /// `Σ_{b,j} e^{y_bj}(y_bj − p_bj) / B = (e − 1)·mean_b(1 − p_{b,c_b})` (not a divergence, but
    /// what upstream trained).
    UpstreamProbabilities,
}

/// The E² targets of a batch.
#[derive(Debug, Clone, PartialEq)]
pub struct E2Targets {
    /// `softmax(v_time_b / τ)` per sample `[B][K]`.
    pub time_weights: Vec<Vec<f32>>,
    /// `v_sp ⊙ time_weights` `[B][K]` (upstream's `L * softmax(T)`).
    pub weighted: Vec<Vec<f32>>,
    /// `c_b`, the argmin of each row of `weighted` (ties → first index).
    pub index: Vec<usize>,
}

impl E2Targets {
    /// The one-hot targets `[B, K]` as float32 (upstream's supervision tensor).
    pub fn one_hot(&self) -> Tensor {
        let k = self.weighted.first().map_or(0, Vec::len) as i64;
        let idx: Vec<i64> = self.index.iter().map(|&c| c as i64).collect();
        Tensor::from_slice(&idx).one_hot(k).to_kind(Kind::Float)
    }
}

/// Broadcast a per-branch latency table (seconds) to the `[B][K]` time matrix.
pub fn time_matrix_from_table(latency_s: &[f64], batch: usize) -> Vec<Vec<f32>> {
    vec![latency_s.iter().map(|&t| t as f32).collect(); batch]
}

/// Softmax of one row in float32 (max-subtracted, as torch computes it).
fn softmax_row(x: &[f32]) -> Vec<f32> {
    let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = x.iter().map(|&v| (v - m).exp()).collect();
    let s: f32 = e.iter().sum();
    e.into_iter().map(|v| v / s).collect()
}

/// Index of the smallest value (ties → the first index; NaN never wins).
fn argmin_first(x: &[f32]) -> usize {
    let mut best = 0;
    for (j, &v) in x.iter().enumerate() {
        if v < x[best] || x[best].is_nan() {
            best = j;
        }
    }
    best
}

/// The E² targets: `argmin_k softmax(time_b / τ)_k · loss_{b,k}`.
///
/// `loss` and `time` are `[B][K]` (use [`time_matrix_from_table`] for a latency table); τ in
/// seconds (> 0; 1.0 is the paper). Errors on ragged or mismatched shapes.
pub fn targets(
    loss: &[Vec<f32>],
    time_s: &[Vec<f32>],
    tau_s: f64,
) -> Result<E2Targets, RouterError> {
    check_matrix("loss", loss)?;
    check_matrix("time", time_s)?;
    if loss.len() != time_s.len() || loss[0].len() != time_s[0].len() {
        return Err(RouterError::Shape(format!(
            "E²: loss matrix is {}×{}, time matrix {}×{}",
            loss.len(),
            loss[0].len(),
            time_s.len(),
            time_s[0].len()
        )));
    }
    if !(tau_s > 0.0 && tau_s.is_finite()) {
        return Err(RouterError::Config(format!(
            "E²: τ = {tau_s} s must be positive"
        )));
    }
    let tau = tau_s as f32;
    let mut out = E2Targets {
        time_weights: Vec::new(),
        weighted: Vec::new(),
        index: Vec::new(),
    };
    for (l, t) in loss.iter().zip(time_s) {
        let scaled: Vec<f32> = t.iter().map(|&v| v / tau).collect();
        let w = softmax_row(&scaled);
        let weighted: Vec<f32> = l.iter().zip(&w).map(|(a, b)| a * b).collect();
        out.index.push(argmin_first(&weighted));
        out.time_weights.push(w);
        out.weighted.push(weighted);
    }
    Ok(out)
}

fn check_matrix(what: &str, m: &[Vec<f32>]) -> Result<(), RouterError> {
    let k = m.first().map_or(0, Vec::len);
    if m.is_empty() || k == 0 || m.iter().any(|r| r.len() != k) {
        return Err(RouterError::Shape(format!(
            "E²: the {what} matrix must be a non-empty B×K matrix (rows of {:?} entries)",
            m.iter().map(Vec::len).collect::<Vec<_>>()
        )));
    }
    Ok(())
}

/// How many frames after t the output of a branch with latency `latency_s` is first used in
/// streaming at `fps`: `⌈latency·fps⌉` (an output finishing exactly on a frame boundary counts for
/// that frame; a relative 1e-9 slack absorbs the rounding of `latency·fps`).
pub fn streaming_offset(latency_s: f64, fps: f64) -> usize {
    let x = latency_s.max(0.0) * fps;
    (x - 1e-9 * x.max(1.0)).ceil().max(0.0) as usize
}

/// The **streaming-aware** E² target (project option `e2.target = "streaming-aware"`).
///
/// The paper scores every branch against the GT of frame t, but in streaming a branch with
/// latency ℓ_k finishes after frame t and its output is matched to frame
/// `t + streaming_offset(ℓ_k, fps)`. Here `loss_at_offset[b][k]` must be branch k's SP loss on
/// sample b computed against the ground truth of that frame (the caller runs the branch on frame
/// t's input and scores it on the later frame's labels; use [`streaming_offset`] for the offsets).
/// With `tau_s = Some(τ)` the latency table still weights the losses as in [`targets`]; with
/// `None` the losses alone decide (the latency already enters through the offset).
pub fn streaming_aware_targets(
    loss_at_offset: &[Vec<f32>],
    latency_s: &[f64],
    tau_s: Option<f64>,
) -> Result<E2Targets, RouterError> {
    check_matrix("loss", loss_at_offset)?;
    if latency_s.len() != loss_at_offset[0].len() {
        return Err(RouterError::Shape(format!(
            "E²: {} latencies for {} branches",
            latency_s.len(),
            loss_at_offset[0].len()
        )));
    }
    match tau_s {
        Some(tau) => targets(
            loss_at_offset,
            &time_matrix_from_table(latency_s, loss_at_offset.len()),
            tau,
        ),
        None => {
            let k = latency_s.len();
            Ok(E2Targets {
                time_weights: vec![vec![1.0; k]; loss_at_offset.len()],
                weighted: loss_at_offset.to_vec(),
                index: loss_at_offset.iter().map(|r| argmin_first(r)).collect(),
            })
        }
    }
}

/// The router loss against targets `c_b`, differentiable in `logits [B, K]` (the Linear output).
pub fn loss(logits: &Tensor, target: &[usize], kl: KlVariant) -> Result<Tensor, RouterError> {
    let size = logits.size();
    if size.len() != 2 || size[0] as usize != target.len() || size[0] == 0 {
        return Err(RouterError::Shape(format!(
            "E² loss: logits {size:?} for {} targets",
            target.len()
        )));
    }
    let k = size[1];
    if let Some(&bad) = target.iter().find(|&&c| c as i64 >= k) {
        return Err(RouterError::Shape(format!(
            "E² loss: target index {bad} with K = {k}"
        )));
    }
    let idx = Tensor::from_slice(&target.iter().map(|&c| c as i64).collect::<Vec<_>>())
        .to_device(logits.device());
    let b = size[0] as f64;
    Ok(match kl {
        KlVariant::Paper => -logits
            .log_softmax(1, Kind::Float)
            .gather(1, &idx.unsqueeze(1), false)
            .mean(Kind::Float),
        KlVariant::UpstreamProbabilities => {
            let p = logits.softmax(1, Kind::Float);
            let y = idx.one_hot(k).to_kind(Kind::Float);
            (y.exp() * (&y - p)).sum(Kind::Float) / b
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets() {
        assert_eq!(streaming_offset(0.0, 30.0), 0);
        assert_eq!(streaming_offset(0.02, 30.0), 1);
        // 0.1 · 30 = 3.0000000000000004: still frame t + 3.
        assert_eq!(streaming_offset(0.1, 30.0), 3);
        assert_eq!(streaming_offset(0.101, 30.0), 4);
        assert_eq!(streaming_offset(1.0 / 30.0, 30.0), 1);
    }

    #[test]
    fn tau_in_seconds_vs_milliseconds() {
        // 20 ms vs 40 ms, the slower branch 10 % better: at τ = 1 s the loss decides…
        let loss = vec![vec![1.0f32, 0.9]];
        let t = targets(&loss, &[vec![0.020, 0.040]], 1.0).expect("targets");
        assert_eq!(t.index, vec![1]);
        // …the same latencies with τ = 1 ms make the fast branch win.
        let t = targets(&loss, &[vec![0.020, 0.040]], 0.001).expect("targets");
        assert_eq!(t.index, vec![0]);
    }

    #[test]
    fn shape_errors() {
        assert!(targets(&[vec![1.0, 2.0]], &[vec![1.0]], 1.0).is_err());
        assert!(targets(&[], &[], 1.0).is_err());
        assert!(targets(&[vec![1.0]], &[vec![1.0]], 0.0).is_err());
        let logits = Tensor::zeros([2, 3], (Kind::Float, tch::Device::Cpu));
        assert!(loss(&logits, &[0], KlVariant::Paper).is_err());
        assert!(loss(&logits, &[0, 3], KlVariant::Paper).is_err());
    }

    #[test]
    fn streaming_aware_without_time_is_the_plain_argmin() {
        let l = vec![vec![0.5f32, 0.4, 0.4], vec![0.1, 0.2, 0.3]];
        let t = streaming_aware_targets(&l, &[0.01, 0.02, 0.03], None).expect("targets");
        assert_eq!(t.index, vec![1, 0]);
    }
}
