//! `dyronet eval dyronet`: every routing strategy of the paper on one bank, offline-proxy COCO
//! stats through `dyronet-eval`, selection statistics, latency per frame including the router,
//! and the table of the paper's Tab. "inference time".
//!
//! Every branch runs once over the validation frames through the [`Dispatcher`] (fixed policy,
//! so each branch gets its own correct history); its decoded outputs and its mean forward time
//! per frame are kept. A strategy is then a choice per frame (or, for MoE, a weight vector per
//! frame): its detections are the chosen branch's (or the weighted mixture's) decoded outputs
//! after postprocessing, and its latency per frame is the decision cost (router / gate / mean
//! difference, measured) plus the chosen branch's mean forward time (every branch for MoE).
//! The oracle's per-frame losses come through [`FrameLosses`] (the training loss lives in
//! `dyronet-train`, which this crate does not depend on).

use std::time::Instant;

use dyronet_data::Detection;
use dyronet_router::bank::Bank;
use dyronet_router::dispatch::{Dispatcher, FrameIn, Mode, Policy};
use dyronet_router::moe::moe_combine;
pub use dyronet_router::moe::Gate;
use dyronet_router::router::SpeedRouter;
use dyronet_router::rules::{mean_diff_choice, smallest_largest, RouterHistory};
use dyronet_router::RouterError;
use dyronet_stream::{random_branch, StrategyKind, StrategySpec};
use serde::Serialize;
use tch::Tensor;

use crate::frameset::{motion_state, prev_position, FrameSet};
use crate::offline::{frame_detections, proxy_summary};
use crate::selection::Selection;

/// A routing strategy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strategy {
    Router,
    Fixed(usize),
    Random { seed: u64 },
    Moe,
    MeanDiff,
    Oracle,
}

impl Strategy {
    /// `router | fixed:K | random[:SEED] | moe | mean-diff | oracle` in the one strategy
    /// grammar ([`StrategySpec`]); `fixed:K` takes an index or a name among `names`.
    pub fn parse(s: &str, names: &[String]) -> Result<Self, RouterError> {
        let cfg = |e: dyronet_stream::StreamError| RouterError::Config(e.to_string());
        let kinds = [
            StrategyKind::Router,
            StrategyKind::Fixed,
            StrategyKind::Random,
            StrategyKind::MeanDiff,
            StrategyKind::Moe,
            StrategyKind::Oracle,
        ];
        let context = "the offline evaluation (`eval dyronet`)";
        Ok(
            match StrategySpec::parse_supported(s, &kinds, context).map_err(cfg)? {
                StrategySpec::Router => Self::Router,
                StrategySpec::Fixed(b) => Self::Fixed(b.resolve(names).map_err(cfg)?),
                StrategySpec::Random { seed } => Self::Random { seed },
                StrategySpec::MeanDiff => Self::MeanDiff,
                StrategySpec::Moe => Self::Moe,
                StrategySpec::Oracle => Self::Oracle,
                StrategySpec::Table(_)
                | StrategySpec::StateTable(_)
                | StrategySpec::StreamingOracle { .. } => {
                    return Err(RouterError::Config(format!(
                        "internal: {s} passed the offline evaluation's check"
                    )))
                }
            },
        )
    }

    pub fn name(self) -> String {
        match self {
            Self::Router => "router".into(),
            Self::Fixed(k) => format!("fixed:{k}"),
            Self::Random { seed } => format!("random:{seed}"),
            Self::Moe => "moe".into(),
            Self::MeanDiff => "mean-diff".into(),
            Self::Oracle => "oracle".into(),
        }
    }

    /// Every strategy for a bank of `k` branches (router only with router weights, MoE only with
    /// a gate).
    pub fn all(k: usize, router: bool, gate: bool, seed: u64) -> Vec<Self> {
        let mut v: Vec<Self> = (0..k).map(Self::Fixed).collect();
        v.push(Self::Random { seed });
        v.push(Self::MeanDiff);
        if router {
            v.push(Self::Router);
        }
        if gate {
            v.push(Self::Moe);
        }
        v.push(Self::Oracle);
        v
    }
}

/// The result of one strategy.
#[derive(Debug, Clone, Serialize)]
pub struct StrategyResult {
    pub strategy: String,
    /// Mean milliseconds per frame: decision + branch(es).
    pub latency_ms: f64,
    /// Mean milliseconds per frame of the decision alone (router, gate, mean difference).
    pub decision_ms: f64,
    /// COCO stats (offline proxy, clean rule).
    pub stats: [f64; 12],
    pub selection: serde_json::Value,
    /// Mean per-frame SP loss of what the strategy ran (the oracle's own criterion); with losses.
    pub mean_loss: Option<f64>,
    /// The branch chosen on each evaluated frame, in image order (MoE: the gate's argmax).
    pub choices: Vec<usize>,
}

/// Everything `dyronet eval dyronet` reports.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub frames: usize,
    pub branches: Vec<String>,
    /// Mean forward milliseconds per frame of each branch (through the dispatcher).
    pub branch_ms: Vec<f64>,
    pub router_ms: Option<f64>,
    /// Router time as a fraction of the fastest branch's forward time.
    pub router_overhead: Option<f64>,
    pub results: Vec<StrategyResult>,
}

/// The per-frame SP losses of every branch, which the oracle strategy minimises and the
/// `mean_loss` column averages. The loss is the training loss, so its implementation lives above
/// this crate (`dyronet_train::oracle::SpLosses`).
pub trait FrameLosses {
    /// `m[i][k]`: the loss of branch `k` on image position `i` of `val`, for the first `n`
    /// positions; calls `step(units)` as frames are done (`n` units per branch in all).
    fn frame_losses(
        &self,
        bank: &Bank,
        val: &FrameSet,
        n: usize,
        step: &dyn Fn(usize),
    ) -> Result<Vec<Vec<f32>>, RouterError>;
}

/// Evaluate `strategies` on the first `limit` frames of `val` (0 = all), calling
/// `progress(done, total)` as the work goes: one unit per frame of each network pass (every
/// branch, the router, the gate, the oracle's losses) and per strategy scored. `loss_source` is
/// needed by the oracle strategy (and fills the `mean_loss` column);
/// `dyronet_train::oracle::evaluate` passes the training loss.
pub fn evaluate_with(
    bank: &Bank,
    val: &FrameSet,
    limit: usize,
    strategies: &[Strategy],
    gate: Option<&Gate>,
    loss_source: Option<&dyn FrameLosses>,
    progress: &dyn Fn(usize, usize),
) -> Result<EvalReport, RouterError> {
    let k = bank.k();
    let n = if limit == 0 {
        val.len()
    } else {
        limit.min(val.len())
    };
    if n == 0 {
        return Err(RouterError::Config("no validation frames".into()));
    }
    let has = |s: Strategy| strategies.contains(&s);
    let total = k * n
        + usize::from(has(Strategy::Router) && bank.router.is_some()) * n
        + usize::from(has(Strategy::Moe) && gate.is_some()) * n
        + usize::from(has(Strategy::Oracle)) * k * n
        + strategies.len();
    let done = std::cell::Cell::new(0usize);
    let step = |units: usize| {
        done.set(done.get() + units);
        progress(done.get().min(total), total);
    };
    let mut cat_ids: Vec<i64> = val.gt.categories.iter().map(|c| c.id).collect();
    cat_ids.sort_unstable();
    let nc = bank.num_classes() as usize;
    let frame = |i: usize| val.stack(&[(i, false)]);
    let new_seq = |i: usize| i == 0 || prev_position(val, i) == i;
    // (sequence index, frame index) of each image: the key of the random strategy's draw.
    let mut seq_frame = vec![(0usize, 0usize); val.gt.images.len()];
    for (sid, seq) in val
        .gt
        .frames_by_sequence("validation annotations")
        .map_err(|e| RouterError::Config(e.to_string()))?
        .iter()
        .enumerate()
    {
        for (fi, &img) in seq.iter().enumerate() {
            seq_frame[img] = (sid, fi);
        }
    }

    // 1. Every branch on every frame through the dispatcher.
    let mut decoded: Vec<Vec<Tensor>> = Vec::with_capacity(k);
    let mut branch_ms = Vec::with_capacity(k);
    for br in 0..k {
        let mut d = Dispatcher::new(bank, Policy::Fixed(br), Mode::Offline)?;
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            let r = d.step(vec![FrameIn {
                stream: 0,
                frame: frame(i),
                new_sequence: new_seq(i),
            }])?;
            out.extend(r.into_iter().map(|x| x.decoded));
            step(1);
        }
        branch_ms.push(d.stats.branch_s / n as f64 * 1e3);
        decoded.push(out);
    }

    // 2. Decisions that need a network: router probabilities, gate weights, mean differences.
    // The router's time is its own work (one resize, the forward): the frame's decode and
    // u8 → f32 copy are the loader's, the probabilities' host copy the report's.
    let run_net = |net: &SpeedRouter| -> Result<(Vec<Vec<f32>>, f64), RouterError> {
        let mut spent = 0.0;
        let mut probs = Vec::with_capacity(n);
        // Every frame is routed: the kept frames are the true previous frames.
        let mut hist = RouterHistory::for_router(net);
        for i in 0..n {
            let x = frame(i);
            if new_seq(i) {
                hist.clear();
            }
            let t0 = Instant::now();
            let o = hist.route(net, &x);
            spent += t0.elapsed().as_secs_f64();
            probs.push(Vec::<f32>::try_from(o.probs.view(-1))?);
            step(1);
        }
        Ok((probs, spent / n as f64 * 1e3))
    };
    let router = match &bank.router {
        Some(r) if strategies.contains(&Strategy::Router) => Some(run_net(&r.net)?),
        _ => None,
    };
    let gated = match gate {
        Some(g) if strategies.contains(&Strategy::Moe) => Some(run_net(&g.net)?),
        _ => None,
    };
    if strategies.contains(&Strategy::Router) && router.is_none() {
        return Err(RouterError::Config(
            "strategy router: the bank has no router weights".into(),
        ));
    }
    if strategies.contains(&Strategy::Moe) && gated.is_none() {
        return Err(RouterError::Config(
            "strategy moe: no gate (train one with a \"moe\" phase, or give --moe-gate FILE)"
                .into(),
        ));
    }
    let params: Vec<i64> = bank.branches.iter().map(|b| b.num_params()).collect();
    let (smallest, largest) = smallest_largest(&params);

    // 3. Per-frame losses of every branch (oracle and the loss column).
    let losses: Option<Vec<Vec<f32>>> = if strategies.contains(&Strategy::Oracle) {
        let f = loss_source.ok_or_else(|| {
            RouterError::Config(
                "strategy oracle: no per-frame losses given (dyronet_train::oracle::SpLosses)"
                    .into(),
            )
        })?;
        Some(f.frame_losses(bank, val, n, &step)?)
    } else {
        None
    };

    // 4. Each strategy.
    let mut results = Vec::new();
    for &s in strategies {
        let mut sel = Selection::new(k);
        let mut dets: Vec<Detection> = Vec::new();
        let mut decision_ms = 0.0;
        let mut branch_total = 0.0;
        let mut loss_sum = 0.0;
        let mut choices = Vec::with_capacity(n);
        let t_md = Instant::now();
        let md: Vec<usize> = if s == Strategy::MeanDiff {
            (0..n)
                .map(|i| {
                    mean_diff_choice(&frame(i), &frame(prev_position(val, i)), smallest, largest)
                })
                .collect()
        } else {
            Vec::new()
        };
        if s == Strategy::MeanDiff {
            decision_ms = t_md.elapsed().as_secs_f64() / n as f64 * 1e3;
        }
        for i in 0..n {
            let motion = motion_state(val, i);
            let (out, choice) = match s {
                Strategy::Moe => {
                    let (w, ms) = gated
                        .as_ref()
                        .ok_or_else(|| RouterError::Config("internal: gate missing".into()))?;
                    decision_ms = *ms;
                    branch_total += branch_ms.iter().sum::<f64>();
                    let parts: Vec<Tensor> =
                        (0..k).map(|b| decoded[b][i].shallow_clone()).collect();
                    let c = argmax(&w[i]);
                    (moe_combine(&parts, &w[i])?, c)
                }
                _ => {
                    let c = match s {
                        Strategy::Fixed(b) => {
                            if b >= k {
                                return Err(RouterError::Config(format!(
                                    "fixed:{b}: the bank has {k} branches"
                                )));
                            }
                            b
                        }
                        Strategy::Random { seed } => {
                            let (sid, fi) = seq_frame[i];
                            random_branch(seed, sid, fi, k)
                        }
                        Strategy::MeanDiff => md[i],
                        Strategy::Router => {
                            let (p, ms) = router.as_ref().ok_or_else(|| {
                                RouterError::Config("internal: router missing".into())
                            })?;
                            decision_ms = *ms;
                            argmax(&p[i])
                        }
                        Strategy::Oracle => losses.as_ref().map_or(0, |l| argmin(&l[i])),
                        Strategy::Moe => 0,
                    };
                    branch_total += branch_ms[c];
                    (decoded[c][i].shallow_clone(), c)
                }
            };
            sel.add(choice, motion.as_deref());
            choices.push(choice);
            if let Some(l) = &losses {
                loss_sum += f64::from(l[i][choice]);
            }
            dets.extend(
                frame_detections(&out, val, i, &cat_ids, nc, 0.01, 0.65)
                    .map_err(RouterError::Config)?,
            );
        }
        let summary = proxy_summary(val, n, &dets).map_err(RouterError::Config)?;
        results.push(StrategyResult {
            strategy: s.name(),
            latency_ms: decision_ms + branch_total / n as f64,
            decision_ms,
            stats: summary.stats,
            selection: sel.to_json(),
            mean_loss: losses
                .as_ref()
                .filter(|_| s != Strategy::Moe)
                .map(|_| loss_sum / n as f64),
            choices,
        });
        step(1);
    }
    let router_ms = router.as_ref().map(|r| r.1);
    let fastest = branch_ms.iter().copied().fold(f64::INFINITY, f64::min);
    Ok(EvalReport {
        frames: n,
        branches: bank.branches.iter().map(|b| b.name.clone()).collect(),
        branch_ms,
        router_ms,
        router_overhead: router_ms.map(|r| r / fastest),
        results,
    })
}

fn argmax(v: &[f32]) -> usize {
    let mut b = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[b] {
            b = i;
        }
    }
    b
}

fn argmin(v: &[f32]) -> usize {
    let mut b = 0;
    for (i, &x) in v.iter().enumerate() {
        if x < v[b] {
            b = i;
        }
    }
    b
}

impl EvalReport {
    /// The table in the layout of the paper's Tab. "inference time" (AP columns in %), with the
    /// share of frames per branch.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<12} {:>10} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>9}  share per branch ({})\n",
            "strategy",
            "latency ms",
            "AP",
            "AP50",
            "AP75",
            "APs",
            "APm",
            "APl",
            "mean loss",
            self.branches.join(", ")
        );
        for r in &self.results {
            let st = |i: usize| 100.0 * r.stats[i];
            let share: Vec<String> = r.selection["share"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .map(|v| format!("{:.2}", v.as_f64().unwrap_or(0.0)))
                        .collect()
                })
                .unwrap_or_default();
            s.push_str(&format!(
                "{:<12} {:>10.2} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>9}  {}\n",
                r.strategy,
                r.latency_ms,
                st(0),
                st(1),
                st(2),
                st(3),
                st(4),
                st(5),
                r.mean_loss.map_or("-".into(), |l| format!("{l:.3}")),
                if r.strategy == "moe" {
                    "all (weights)".to_string()
                } else {
                    share.join(" / ")
                }
            ));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strategy_names_parse_back() {
        let names: Vec<String> = ["a", "b", "c"].iter().map(|s| s.to_string()).collect();
        for s in Strategy::all(3, true, true, 7) {
            assert_eq!(Strategy::parse(&s.name(), &names).expect("parse"), s);
        }
        assert_eq!(
            Strategy::parse("random", &names).expect("random"),
            Strategy::Random { seed: 0 }
        );
        assert_eq!(
            Strategy::parse("fixed:b", &names).expect("name"),
            Strategy::Fixed(1)
        );
        assert!(Strategy::parse("fixed:x", &names).is_err());
        assert!(Strategy::parse("largest", &names).is_err());
        assert!(Strategy::parse("table:t.json", &names).is_err());
    }
}
