//! The branch-selection rules that look at the frames, in one copy for the dispatcher, the
//! offline evaluation (`dyronet_runtime::evaluate`) and the live path (`dyronet_runtime::live`).
//!
//! * [`smallest_largest`]: the mean-difference rule's two branches, by parameter count (ties keep
//!   index order: the first of the smallest, the last of the largest).
//! * [`mean_diff`] / [`mean_diff_choice`]: 𝔼\[ΔI_t\] sign (SPEC §2.3): m = the mean of ΔI_t over
//!   3·H·W in f64, |m| < 1e-6 → 0; the largest branch when m > 0, else the smallest.
//! * [`route_frame`]: the router on one frame (one resize per frame, the reference's kept).
//! * [`Bank::upstream_input`]: the router input of `feed = "upstream"` (upstream's exact slicing
//!   of the 6-channel tensor, or of the (x0, x1) tuple for LongShortNet / DAMO-StreamNet banks).

use dyronet_detectors::zoo::Family;
use tch::{Kind, Tensor};

use crate::bank::Bank;
use crate::router::{upstream_router_input, RouterOutput, SpeedRouter, UpstreamInput};
use crate::RouterError;

/// The router on one frame with the paper feed, as every path runs it: the frame resized to
/// 100×100 once, the input formed at 100×100 against the kept resizes of the earlier frames
/// (`refs_resized`, most recent first: the reference frame for diff, the camera frames
/// I_{t−1} … I_{t−N} for diff-stack:N; empty at a sequence start: the frame itself, ΔI = 0).
/// Returns the output and this frame's resize, to keep for the frames after it.
pub fn route_frame(
    net: &SpeedRouter,
    frame: &Tensor,
    refs_resized: &[Tensor],
) -> (RouterOutput, Tensor) {
    tch::no_grad(|| {
        let now = net.resize(frame);
        (net.forward_history(&now, refs_resized), now.shallow_clone())
    })
}

/// The kept 100×100 resizes of the last frames of one stream routed frame after frame (every
/// frame routed: the previous routed frame is the true previous frame), most recent first, as
/// many as the router's input needs.
#[derive(Debug, Default)]
pub struct RouterHistory {
    ring: std::collections::VecDeque<Tensor>,
    cap: usize,
}

impl RouterHistory {
    pub fn for_router(net: &SpeedRouter) -> Self {
        Self {
            ring: Default::default(),
            cap: net.config.input.history(),
        }
    }

    /// Forget every frame (a new sequence).
    pub fn clear(&mut self) {
        self.ring.clear();
    }

    /// The kept resizes, most recent first.
    pub fn refs(&self) -> Vec<Tensor> {
        self.ring.iter().map(Tensor::shallow_clone).collect()
    }

    /// Keep `resized` as the most recent frame.
    pub fn push(&mut self, resized: Tensor) {
        self.ring.push_front(resized);
        self.ring.truncate(self.cap.max(1));
    }

    /// Route `frame` against the kept frames ([`route_frame`]) and keep its resize.
    pub fn route(&mut self, net: &SpeedRouter, frame: &Tensor) -> RouterOutput {
        let (out, now) = route_frame(net, frame, &self.refs());
        self.push(now);
        out
    }
}

/// The smallest and the largest branch by parameter count.
pub fn smallest_largest(params: &[i64]) -> (usize, usize) {
    let k = params.len();
    let smallest = (0..k).min_by_key(|&i| (params[i], i)).unwrap_or(0);
    let largest = (0..k).max_by_key(|&i| (params[i], i)).unwrap_or(0);
    (smallest, largest)
}

/// The mean of ΔI_t = `x − prev` in f64, snapped to 0 below 1e-6 in magnitude.
pub fn mean_diff(x: &Tensor, prev: &Tensor) -> f64 {
    let m = (x - prev).mean(Kind::Double).double_value(&[]);
    if m.abs() < 1e-6 {
        0.0
    } else {
        m
    }
}

/// The mean-difference rule: `largest` when [`mean_diff`] is > 0, else `smallest`.
pub fn mean_diff_choice(x: &Tensor, prev: &Tensor, smallest: usize, largest: usize) -> usize {
    if mean_diff(x, prev) > 0.0 {
        largest
    } else {
        smallest
    }
}

impl Bank {
    /// Whether the upstream router feed takes the (x0, x1) tuple (a LongShortNet or
    /// DAMO-StreamNet branch in the bank) rather than the 6-channel tensor.
    pub fn tuple_feed(&self) -> bool {
        self.branches.iter().any(|b| {
            matches!(
                b.detector.spec.family,
                Family::LongShortNet | Family::DamoStreamNet
            )
        })
    }

    /// The router input of `feed = "upstream"` for frame `x` (`[1, 3, H, W]`) and its past
    /// frames `past` = [t−1, t−2, …] (at least one; the tuple form takes three, repeating the
    /// oldest one given).
    pub fn upstream_input(&self, x: &Tensor, past: &[Tensor]) -> Result<Tensor, RouterError> {
        let at = |j: usize| -> Tensor {
            past.get(j)
                .or_else(|| past.last())
                .unwrap_or(x)
                .shallow_clone()
        };
        if self.tuple_feed() {
            // (x0 = I_t, x1 = [I_{t−1}, I_{t−2}, I_{t−3}]) at evaluation.
            let long: Vec<Tensor> = (0..3).map(at).collect();
            upstream_router_input(UpstreamInput::Tuple(x, &Tensor::cat(&long, 1)))
        } else {
            upstream_router_input(UpstreamInput::Tensor(&Tensor::cat(
                &[x.shallow_clone(), at(0)],
                1,
            )))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn smallest_and_largest_keep_index_order_on_ties() {
        assert_eq!(smallest_largest(&[5, 3, 9, 3, 9]), (1, 4));
        assert_eq!(smallest_largest(&[]), (0, 0));
    }

    #[test]
    fn mean_diff_snaps_tiny_means_and_picks_by_sign() {
        let z = Tensor::zeros([1, 3, 4, 4], (Kind::Float, Device::Cpu));
        let up = &z + 1.0;
        assert_eq!(mean_diff(&z, &z), 0.0);
        assert_eq!(mean_diff(&(&z + 1e-7), &z), 0.0);
        assert_eq!(mean_diff_choice(&up, &z, 0, 1), 1);
        assert_eq!(mean_diff_choice(&z, &up, 0, 1), 0);
        assert_eq!(mean_diff_choice(&z, &z, 0, 1), 0);
    }

    #[test]
    fn router_history_keeps_the_last_frames_most_recent_first() {
        use crate::router::{RouterConfig, RouterInput};
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let net = SpeedRouter::new(
            &vs.root(),
            RouterConfig {
                k: 2,
                input: RouterInput::DiffStack(2),
                antialias: false,
            },
        );
        let frames: Vec<Tensor> = (0..4)
            .map(|i| {
                Tensor::rand([1, 3, 20, 30], (Kind::Float, tch::Device::Cpu)) * 255.0 + f64::from(i)
            })
            .collect();
        let mut h = RouterHistory::for_router(&net);
        let mut got = Vec::new();
        for f in &frames {
            got.push(h.route(&net, f).probs);
        }
        assert_eq!(h.refs().len(), 2, "as many kept as the input needs");
        // Frame 3 against frames 2 and 1, built by hand from the resizes.
        let r = |i: usize| net.resize(&frames[i]);
        let want =
            tch::no_grad(|| net.forward_resized(Tensor::cat(&[r(3) - r(2), r(2) - r(1)], 1)));
        assert_eq!(
            Vec::<f32>::try_from(got[3].view(-1)).expect("p"),
            Vec::<f32>::try_from(want.probs.view(-1)).expect("p")
        );
        // Frame 1: frame 0 repeats as frame -1 (ΔI_{t-1} = 0).
        let want =
            tch::no_grad(|| net.forward_resized(Tensor::cat(&[r(1) - r(0), r(0) - r(0)], 1)));
        assert_eq!(
            Vec::<f32>::try_from(got[1].view(-1)).expect("p"),
            Vec::<f32>::try_from(want.probs.view(-1)).expect("p")
        );
        // A new sequence forgets the kept frames: frame 3 alone is ΔI = 0 everywhere.
        h.clear();
        let o = h.route(&net, &frames[3]);
        let want = tch::no_grad(|| {
            net.forward_resized(Tensor::zeros(
                [1, 6, 100, 100],
                (Kind::Float, tch::Device::Cpu),
            ))
        });
        assert_eq!(
            Vec::<f32>::try_from(o.probs.view(-1)).expect("p"),
            Vec::<f32>::try_from(want.probs.view(-1)).expect("p")
        );
    }
}
