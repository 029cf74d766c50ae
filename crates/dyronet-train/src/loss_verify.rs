//! Loss parity with a model fixture's `loss.*` data (SPEC §4; fixtures README "Loss fixtures"),
//! shared by the golden tests and `dyronet verify`.
//!
//! Two sources of head outputs are checked against every stored value:
//! * `[stored head]`: the loss alone on the stored `loss.head_train_outputs` / `loss.origin_preds`
//!   (the `bn_eval` head outputs, upstream's own numbers): the SimOTA assignment must be identical
//!   (fg mask, matched GT, classes exactly, IoUs to 1e-6) and every `bn_eval` loss component within
//!   1e-4 relative. Same inputs, same operations: no tie is accepted here;
//! * `[model]`: the fixture's model rebuilt from its checkpoint and run on `loss.input*` in train
//!   mode with BatchNorm on running statistics (`bn_eval`): head outputs within the `verify`
//!   element tolerance ([`ATOL`] + [`RTOL`]·|upstream|, carried through decode), assignments
//!   identical **up to evidenced near-ties** (below; IoUs within 1e-4 relative), components within
//!   1e-4 relative; and with BatchNorm on batch statistics (`bn_train`, no stored head outputs or
//!   assignment): components within 1e-4 relative, likewise up to evidenced near-ties.
//!
//! # Near-ties of the assignment
//!
//! SimOTA is not a continuous function of the head outputs. It takes three discrete decisions:
//! 1. **dynamic k**: `k_g = max(1, ⌊Σ top-10 IoU of GT g⌋)`, which flips where the sum crosses an
//!    integer;
//! 2. **top-k**: GT g selects its `k_g` lowest-cost candidates, which flips where the k-th and the
//!    (k+1)-th cost are near-equal;
//! 3. **conflict**: an anchor selected by several GTs goes to the argmin of its cost column, which
//!    flips where two costs of that column are near-equal.
//!
//! Through the model our head outputs equal upstream's only within the element tolerance above,
//! which the check of `loss.head_train_outputs` establishes first (if it fails, no tie is accepted).
//! So upstream's head outputs lie within that tolerance of ours, element by element, and every
//! decision quantity is re-derived here (`Evidence`) as an interval holding both our value and
//! upstream's: the IoU and the cost of every (GT, candidate) pair by interval arithmetic over the
//! box edges and logits (each is monotone in every one of its inputs), widened by the float32
//! rounding of computing it; Σ top-10 IoU between the top-10 sums of the IoU bounds. The
//! candidates and the "in box and in centre" prior depend on the anchors and the GT alone and are
//! exact. From the intervals each GT's membership of each candidate is certain-in, certain-out or
//! undetermined (by the cost ranking, or only by k), and each candidate anchor gets the set of
//! outcomes the tolerance allows (background, a GT that alone selects it, or a conflict winner
//! among the GTs whose costs overlap the column's minimum). A difference between our assignment and
//! the fixture's at an anchor is **accepted iff the fixture's outcome is in that set**; it is then
//! reported with the decision that tied. Every other difference fails, and our own outcome must be
//! in the set at every candidate (a self-check of the evidence, reported per call as
//! `near_ties`).
//!
//! # Losses when the assignments differ
//!
//! With a different assignment the loss is a different function of the head outputs: its value
//! may legitimately move by far more than the head tolerance (one more foreground anchor changes
//! the normalisation). The loss code runs SimOTA itself, so it cannot be handed the fixture's
//! assignment; instead `reference_loss` restates the loss formula in plain f64 for a given
//! assignment (the TAL weights drop out of the values: Σŵℓ = Σℓ by their normalisation), and the
//! compared value is **ours + Δ** with Δ = reference(our head, fixture's assignment) −
//! reference(our head, our assignment): what our loss gives with upstream's assignment. The
//! reference must reproduce our components at our assignment within the component tolerance (the
//! `reference_loss` check, present whenever Δ is used), so Δ is a change of the loss under test.
//! For `bn_train` neither head outputs nor an assignment are stored: the evidence is taken with
//! the same element tolerance around our own outputs (the premise the `bn_eval` run verifies),
//! and where our own decisions are tied, the fixture's components must equal ours + Δ of one of
//! the assignments the ties allow (at most [`MAX_ALTERNATIVES`] enumerated, the one used is
//! named in the note). Where nothing is tied the components are compared as they are.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use dyronet_ckpt::Checkpoint;
use dyronet_detectors::verify::{tensor, Check, Report, VerifyError, ATOL, RTOL};
use dyronet_detectors::zoo::{Detector, Model};
use serde_json::Value;
use tch::{Device, Kind, Tensor};

use crate::loss::{
    detection_loss, pairwise_iou, HeadOutputs, ImageAssignment, LossConfig, LossOutput, TalParams,
    Targets,
};

/// Relative tolerance of every loss component.
pub const COMPONENT_REL_TOL: f64 = 1e-4;
/// Absolute tolerance of the matched IoUs when the loss runs on the stored head outputs.
pub const STORED_IOU_TOL: f64 = 1e-6;
/// Most alternative `bn_train` assignments tried when our own decisions are tied.
pub const MAX_ALTERNATIVES: usize = 4096;
/// Float32 unit roundoff 2⁻²⁴: one correctly rounded float32 operation is off by at most this
/// fraction of its result.
const U: f64 = f32::EPSILON as f64 / 2.0;
/// The loss components in the manifest's names, in the order of [`Components`].
const COMPONENT_KEYS: [&str; 6] = [
    "total_loss",
    "iou_loss",
    "conf_loss",
    "cls_loss",
    "l1_loss",
    "num_fg",
];
/// One value per [`COMPONENT_KEYS`] entry.
type Components = [f64; 6];
/// An assignment of one image: foreground anchor → its GT index.
type Assign = BTreeMap<usize, usize>;

// ---------------------------------------------------------------------------------------------
// Near-tie evidence of SimOTA's decisions.

/// A closed interval `[lo, hi]`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Iv {
    lo: f64,
    hi: f64,
}

impl Iv {
    fn new(lo: f64, hi: f64) -> Self {
        Self { lo, hi }
    }

    /// Widened by `e` on both sides.
    fn widen(self, e: f64) -> Self {
        Self::new(self.lo - e, self.hi + e)
    }
}

impl std::fmt::Display for Iv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "[{:.6}, {:.6}]", self.lo, self.hi)
    }
}

/// Whether GT g selects candidate n among its k lowest costs, given the intervals.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Member {
    In,
    Out,
    /// Undetermined by the cost ranking: the candidate's cost overlaps the k-th / (k+1)-th.
    CostTie,
    /// Determined for each possible k, but k itself is tied (Σ top-10 IoU at an integer).
    KTie,
}

impl Member {
    fn uncertain(self) -> bool {
        matches!(self, Member::CostTie | Member::KTie)
    }
}

/// The decision of SimOTA at which ours and the fixture's assignment may legitimately differ.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum TieKind {
    /// `k = ⌊Σ top-10 IoU⌋` of a GT, the sum within tolerance of an integer.
    DynamicK,
    /// The k-th and (k+1)-th lowest costs of a GT within tolerance of each other.
    TopK,
    /// Two GT costs of a conflicting anchor within tolerance of each other.
    Conflict,
}

impl TieKind {
    fn name(self) -> &'static str {
        match self {
            TieKind::DynamicK => "dynamic k",
            TieKind::TopK => "top-k cost",
            TieKind::Conflict => "conflict argmin",
        }
    }
}

/// One image's SimOTA inputs as plain numbers.
struct ImageInputs<'a> {
    nc: usize,
    /// `[A][5 + C]`: our decoded boxes, objectness and class logits.
    preds: &'a [f64],
    /// Same layout: how far upstream's value may lie from ours (zeros: only rounding).
    tol: &'a [f64],
    /// `[A][2]` grid cell, `[A]` stride.
    grid: &'a [f32],
    strides: &'a [f32],
    /// `[G][4]` cxcywh and `[G]` classes.
    gt: &'a [f32],
    gt_cls: &'a [i64],
    center_radius: f64,
}

/// SimOTA's decision quantities of one image as intervals that hold our value and upstream's.
#[derive(Debug)]
struct Evidence {
    /// Candidate anchors, ascending (exact: geometry only).
    cand: Vec<usize>,
    /// `[g][n]`: cost of GT g at candidate n.
    cost: Vec<Vec<Iv>>,
    /// `[g]`: Σ top-min(10, n) IoU.
    k_sum: Vec<Iv>,
    /// `[g]`: the possible k (after `max(1, ·)` and `min(·, n)`).
    k: Vec<(usize, usize)>,
    /// `[g][n]`.
    member: Vec<Vec<Member>>,
}

/// The outcomes a candidate anchor can have within tolerance.
#[derive(Debug, Default, PartialEq)]
struct Outcomes {
    /// No GT may select it.
    background: bool,
    /// GTs that may be its only selector.
    sole: BTreeSet<usize>,
    /// Where two or more GTs may select it: the GTs whose cost may be the column's minimum.
    conflict: BTreeSet<usize>,
}

impl Outcomes {
    fn allows(&self, o: Option<usize>) -> bool {
        match o {
            None => self.background,
            Some(g) => self.sole.contains(&g) || self.conflict.contains(&g),
        }
    }

    fn len(&self) -> usize {
        usize::from(self.background) + self.sole.union(&self.conflict).count()
    }

    fn all(&self) -> Vec<Option<usize>> {
        let mut v: Vec<Option<usize>> = Vec::new();
        if self.background {
            v.push(None);
        }
        v.extend(self.sole.union(&self.conflict).map(|&g| Some(g)));
        v
    }
}

fn outcome_name(o: Option<usize>) -> String {
    o.map_or_else(|| "background".to_string(), |g| format!("GT {g}"))
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// `binary_cross_entropy` of probability `p` against a 0/1 target, logs clamped at −100 as in
/// libtorch.
fn bce_prob(p: f64, target_one: bool) -> f64 {
    if target_one {
        -p.ln().max(-100.0)
    } else {
        -(1.0 - p).ln().max(-100.0)
    }
}

/// `[l, r]` edges of a box with centre `c ± dc` and size `s ± ds`, each widened by the rounding of
/// `c ∓ s/2` in float32.
fn edges(c: f64, dc: f64, s: f64, ds: f64) -> (Iv, Iv) {
    let l = Iv::new(c - dc - (s + ds) / 2.0, c + dc - (s - ds).max(0.0) / 2.0);
    let r = Iv::new(c - dc + (s - ds).max(0.0) / 2.0, c + dc + (s + ds) / 2.0);
    let round = |e: Iv| e.widen(U * e.lo.abs().max(e.hi.abs()));
    (round(l), round(r))
}

/// IoU (`pairwise_iou`, no epsilon) of a predicted box `p ± t` and a GT box `g`, all cxcywh.
fn iou_interval(p: &[f64], t: &[f64], g: &[f32]) -> Iv {
    let g: Vec<f64> = g.iter().map(|&v| f64::from(v)).collect();
    let mut inter = Iv::new(1.0, 1.0);
    for d in 0..2 {
        let (pl, pr) = edges(p[d], t[d], p[d + 2], t[d + 2]);
        let (gl, gr) = edges(g[d], 0.0, g[d + 2], 0.0);
        let w = Iv::new(
            pr.lo.min(gr.lo) - pl.hi.max(gl.hi),
            pr.hi.min(gr.hi) - pl.lo.max(gl.lo),
        );
        let w = w.widen(U * w.lo.abs().max(w.hi.abs()));
        // area_i = Π(br − tl) · [tl < br in both dimensions].
        inter = Iv::new(inter.lo * w.lo.max(0.0), inter.hi * w.hi.max(0.0));
    }
    let inter = Iv::new(inter.lo * (1.0 - U), inter.hi * (1.0 + U));
    let area_p = Iv::new(
        (p[2] - t[2]).max(0.0) * (p[3] - t[3]).max(0.0) * (1.0 - U),
        (p[2] + t[2]) * (p[3] + t[3]) * (1.0 + U),
    );
    let area_g = g[2] * g[3];
    let area_g = Iv::new(area_g * (1.0 - U), area_g * (1.0 + U));
    let union_lo = (area_p.lo + area_g.lo - inter.hi) * (1.0 - 2.0 * U);
    let union_hi = (area_p.hi + area_g.hi - inter.lo) * (1.0 + 2.0 * U);
    let lo = if union_hi > 0.0 {
        (inter.lo / union_hi * (1.0 - U)).max(0.0)
    } else {
        0.0
    };
    let hi = if union_lo > 0.0 {
        inter.hi / union_lo * (1.0 + U)
    } else {
        f64::INFINITY
    };
    Iv::new(lo, hi.min(1.0 + 4.0 * U))
}

/// SimOTA's cost of a candidate for a GT of class `cls`: Σ_c BCE(√(σ(x_c)·σ(o)), onehot) +
/// 3·(−ln(IoU + 1e−8)) + 1e5·¬(in box ∧ in centre), from the logits `x ± t` (objectness first)
/// and the IoU interval, widened by its float32 rounding.
fn cost_interval(logits: &[f64], tol: &[f64], cls: i64, iou: Iv, in_both: bool) -> Iv {
    let (o, dobj) = (logits[0], tol[0]);
    let (so_lo, so_hi) = (sigmoid(o - dobj), sigmoid(o + dobj));
    let (mut cls_lo, mut cls_hi) = (0.0, 0.0);
    let nc = logits.len() - 1;
    for c in 0..nc {
        let (x, dx) = (logits[1 + c], tol[1 + c]);
        // p = √(σ(x)·σ(o)) is increasing in both; σ, ·, √ round by ≤ 4 U relative.
        let p_lo = (sigmoid(x - dx) * so_lo).sqrt() * (1.0 - 4.0 * U);
        let p_hi = ((sigmoid(x + dx) * so_hi).sqrt() * (1.0 + 4.0 * U)).min(1.0);
        let one = c as i64 == cls;
        // −ln p falls with p, −ln(1 − p) rises; each log rounds by ≤ U (1 + |value|).
        let (a, b) = if one {
            (bce_prob(p_hi, true), bce_prob(p_lo, true))
        } else {
            (bce_prob(p_lo, false), bce_prob(p_hi, false))
        };
        cls_lo += a - U * (1.0 + a.abs());
        cls_hi += b + U * (1.0 + b.abs());
    }
    // −ln(IoU + 1e−8) falls with the IoU.
    let ic_lo = -(iou.hi + 1e-8).ln();
    let ic_hi = -(iou.lo + 1e-8).ln();
    let ic = Iv::new(ic_lo, ic_hi).widen(2.0 * U * (1.0 + ic_lo.abs().max(ic_hi.abs())));
    let penalty = if in_both { 0.0 } else { 100000.0 };
    let lo = cls_lo + 3.0 * ic.lo + penalty;
    let hi = cls_hi + 3.0 * ic.hi + penalty;
    // The sum over classes (≤ C roundings of a partial sum ≤ cls_hi), the two additions.
    let round = nc as f64 * U * cls_hi.abs()
        + 2.0 * U * (cls_hi + 3.0 * ic.hi).abs()
        + U * (3.0 * ic.hi).abs()
        + U * hi.abs();
    Iv::new(lo, hi).widen(round)
}

/// Membership of every candidate in every GT's selection, from the cost intervals `[g][n]` and
/// the possible k of each GT: surely in if fewer than k_min others may cost as little (index order
/// breaks exact ties either way), surely out if k_max others surely cost less.
fn members(cost: &[Vec<Iv>], k: &[(usize, usize)]) -> Vec<Vec<Member>> {
    cost.iter()
        .zip(k)
        .map(|(row, &(kmin, kmax))| {
            row.iter()
                .enumerate()
                .map(|(i, c)| {
                    let (mut sure, mut maybe) = (0usize, 0usize);
                    for (j, o) in row.iter().enumerate() {
                        if j != i {
                            sure += usize::from(o.hi < c.lo);
                            maybe += usize::from(o.lo <= c.hi);
                        }
                    }
                    if maybe < kmin {
                        Member::In
                    } else if sure >= kmax {
                        Member::Out
                    } else if (kmin..=kmax).any(|kk| sure < kk && kk <= maybe) {
                        Member::CostTie
                    } else {
                        Member::KTie
                    }
                })
                .collect()
        })
        .collect()
}

impl Evidence {
    /// The evidence of one image, or `None` when SimOTA has no candidate (empty assignment on
    /// both sides: nothing can tie).
    fn new(inp: &ImageInputs) -> Option<Self> {
        let ch = 5 + inp.nc;
        let a_n = inp.strides.len();
        let g_n = inp.gt_cls.len();
        if g_n == 0 {
            return None;
        }
        // get_in_boxes_info in the same float32 operations as the loss (exact on both sides).
        let cr = inp.center_radius as f32;
        let mut in_box = vec![vec![false; a_n]; g_n];
        let mut in_ctr = vec![vec![false; a_n]; g_n];
        for a in 0..a_n {
            let s = inp.strides[a];
            let xc = inp.grid[2 * a] * s + s * 0.5;
            let yc = inp.grid[2 * a + 1] * s + s * 0.5;
            for g in 0..g_n {
                let b = &inp.gt[4 * g..4 * g + 4];
                let (cx, cy, w, h) = (b[0], b[1], b[2], b[3]);
                let m = [
                    xc - (cx - w * 0.5),
                    yc - (cy - h * 0.5),
                    (cx + w * 0.5) - xc,
                    (cy + h * 0.5) - yc,
                ];
                in_box[g][a] = m.iter().copied().fold(f32::INFINITY, f32::min) > 0.0;
                let rs = s * cr;
                let m = [
                    xc - (cx - rs),
                    yc - (cy - rs),
                    (cx + rs) - xc,
                    (cy + rs) - yc,
                ];
                in_ctr[g][a] = m.iter().copied().fold(f32::INFINITY, f32::min) > 0.0;
            }
        }
        let cand: Vec<usize> = (0..a_n)
            .filter(|&a| (0..g_n).any(|g| in_box[g][a] || in_ctr[g][a]))
            .collect();
        let n = cand.len();
        if n == 0 {
            return None;
        }
        let mut cost = vec![Vec::with_capacity(n); g_n];
        let mut k_sum = Vec::with_capacity(g_n);
        let mut k = Vec::with_capacity(g_n);
        for g in 0..g_n {
            let mut ious = Vec::with_capacity(n);
            for &a in &cand {
                let row = &inp.preds[a * ch..(a + 1) * ch];
                let tol = &inp.tol[a * ch..(a + 1) * ch];
                let iou = iou_interval(&row[..4], &tol[..4], &inp.gt[4 * g..4 * g + 4]);
                let both = in_box[g][a] && in_ctr[g][a];
                cost[g].push(cost_interval(
                    &row[4..],
                    &tol[4..],
                    inp.gt_cls[g],
                    iou,
                    both,
                ));
                ious.push(iou);
            }
            // Σ of the top-min(10, n) values is increasing in every value; the float32 sum of ≤ 10
            // terms rounds by ≤ 10 U of the sum.
            let top = |f: fn(&Iv) -> f64| {
                let mut v: Vec<f64> = ious.iter().map(f).collect();
                v.sort_by(|a, b| b.total_cmp(a));
                v.iter().take(n.min(10)).sum::<f64>()
            };
            let (lo, hi) = (top(|i| i.lo), top(|i| i.hi));
            let s = Iv::new(lo, hi).widen(10.0 * U * hi.abs());
            let kk = |x: f64| (x.floor().max(1.0) as usize).min(n);
            k.push((kk(s.lo), kk(s.hi)));
            k_sum.push(s);
        }
        let member = members(&cost, &k);
        Some(Self {
            cand,
            cost,
            k_sum,
            k,
            member,
        })
    }

    fn num_gt(&self) -> usize {
        self.cost.len()
    }

    /// The outcomes candidate `n` (an index into `cand`) can have.
    fn outcomes(&self, n: usize) -> Outcomes {
        let g_n = self.num_gt();
        let sure: Vec<usize> = (0..g_n)
            .filter(|&g| self.member[g][n] == Member::In)
            .collect();
        let maybe: Vec<usize> = (0..g_n)
            .filter(|&g| self.member[g][n].uncertain())
            .collect();
        let mut o = Outcomes {
            background: sure.is_empty(),
            ..Outcomes::default()
        };
        match sure.len() {
            0 => o.sole.extend(maybe.iter().copied()),
            1 => {
                o.sole.insert(sure[0]);
            }
            _ => {}
        }
        if sure.len() + maybe.len() >= 2 {
            // cost[:, multi].min(0) runs over every GT of the column.
            let min_hi = (0..g_n)
                .map(|g| self.cost[g][n].hi)
                .fold(f64::INFINITY, f64::min);
            o.conflict
                .extend((0..g_n).filter(|&g| self.cost[g][n].lo <= min_hi));
        }
        o
    }

    /// Which decision explains an accepted difference at candidate `n`, with its numbers.
    fn explain(&self, n: usize, ours: Option<usize>, theirs: Option<usize>) -> (TieKind, String) {
        let o = self.outcomes(n);
        if let (Some(g), Some(h)) = (ours, theirs) {
            if o.conflict.contains(&g) && o.conflict.contains(&h) {
                return (
                    TieKind::Conflict,
                    format!(
                        "cost GT {g} {} vs GT {h} {}",
                        self.cost[g][n], self.cost[h][n]
                    ),
                );
            }
        }
        // The GTs whose membership may flip, those named first.
        let mut gs: Vec<usize> = [ours, theirs].into_iter().flatten().collect();
        gs.extend(0..self.num_gt());
        let pick = |m: Member| gs.iter().copied().find(|&g| self.member[g][n] == m);
        if let Some(g) = pick(Member::CostTie) {
            let (kmin, kmax) = self.k[g];
            let k = if kmin == kmax {
                format!("k = {kmin}")
            } else {
                format!("k ∈ {kmin}..={kmax}")
            };
            (
                TieKind::TopK,
                format!("GT {g} cost {} at its {k} boundary", self.cost[g][n]),
            )
        } else if let Some(g) = pick(Member::KTie) {
            let (kmin, kmax) = self.k[g];
            (
                TieKind::DynamicK,
                format!("GT {g} Σ top-10 IoU {} (k {kmin} or {kmax})", self.k_sum[g]),
            )
        } else {
            // Unreachable for an accepted difference (some decision must be open); kept total.
            (TieKind::Conflict, "no open decision".to_string())
        }
    }

    /// The decisions the tolerance leaves open: the number of GTs with an undetermined k, and
    /// each candidate with more than one possible outcome, described.
    fn open_decisions(&self) -> (usize, Vec<String>) {
        let ks = self.k.iter().filter(|(a, b)| a != b).count();
        let mut open = Vec::new();
        for (n, &a) in self.cand.iter().enumerate() {
            let o = self.outcomes(n);
            if o.len() < 2 {
                continue;
            }
            let names: Vec<String> = o.all().into_iter().map(outcome_name).collect();
            let mut why = Vec::new();
            for g in 0..self.num_gt() {
                match self.member[g][n] {
                    Member::CostTie => why.push(format!(
                        "GT {g} top-k cost {} (k {}..={})",
                        self.cost[g][n], self.k[g].0, self.k[g].1
                    )),
                    Member::KTie => {
                        why.push(format!("GT {g} dynamic k: Σ top-10 IoU {}", self.k_sum[g]))
                    }
                    Member::In | Member::Out => {}
                }
            }
            if o.conflict.len() > 1 {
                let c: Vec<String> = o
                    .conflict
                    .iter()
                    .map(|&g| format!("GT {g} {}", self.cost[g][n]))
                    .collect();
                why.push(format!("conflict argmin: {}", c.join(" / ")));
            }
            open.push(format!(
                "anchor {a}: {} ({})",
                names.join(" or "),
                why.join(", ")
            ));
        }
        (ks, open)
    }
}

/// One anchor where our assignment and the fixture's differ.
#[derive(Debug, Clone)]
struct Difference {
    anchor: usize,
    ours: Option<usize>,
    theirs: Option<usize>,
    /// `Some`: accepted, with the tied decision; `None`: a failure (`detail` says why).
    verdict: Option<TieKind>,
    detail: String,
}

impl Difference {
    fn describe(&self) -> String {
        format!(
            "anchor {}: ours {}, fixture {}: {}",
            self.anchor,
            outcome_name(self.ours),
            outcome_name(self.theirs),
            self.detail
        )
    }
}

/// The differences between our assignment and the fixture's, each accepted only where `ev`
/// (`None`: no tolerance, nothing accepted) shows a near-tie at exactly that decision.
fn compare_assignment(ev: Option<&Evidence>, ours: &Assign, theirs: &Assign) -> Vec<Difference> {
    let anchors: BTreeSet<usize> = ours.keys().chain(theirs.keys()).copied().collect();
    let mut out = Vec::new();
    for a in anchors {
        let (o, t) = (ours.get(&a).copied(), theirs.get(&a).copied());
        if o == t {
            continue;
        }
        let (verdict, detail) = match ev {
            None => (None, "identical inputs: no tie is accepted".to_string()),
            Some(ev) => match ev.cand.binary_search(&a) {
                Err(_) => (
                    None,
                    "not a SimOTA candidate (outside every GT's box and centre region)".into(),
                ),
                Ok(_) if t.is_some_and(|g| g >= ev.num_gt()) => (
                    None,
                    format!("the fixture's GT index is out of 0..{}", ev.num_gt()),
                ),
                Ok(n) => {
                    let oc = ev.outcomes(n);
                    if !oc.allows(o) {
                        (
                            None,
                            "our own outcome is outside the evidence (inconsistent)".into(),
                        )
                    } else if !oc.allows(t) {
                        let allowed: Vec<String> = oc.all().into_iter().map(outcome_name).collect();
                        (
                            None,
                            format!("no near-tie: within tolerance only {}", allowed.join(", ")),
                        )
                    } else {
                        let (kind, why) = ev.explain(n, o, t);
                        (Some(kind), why)
                    }
                }
            },
        };
        out.push(Difference {
            anchor: a,
            ours: o,
            theirs: t,
            verdict,
            detail,
        });
    }
    out
}

/// Anchors of candidates where our outcome is outside the evidence (must be none).
/// The `near_ties` check of one SimOTA call: passes when our own assignment lies inside the
/// evidence; the note lists the open decisions (and, given, how many differences were accepted).
fn near_tie_report(ev: &Evidence, ours: &Assign, accepted: Option<usize>) -> (bool, String) {
    let bad = self_check(ev, ours);
    let (ks, open) = ev.open_decisions();
    let mut note = format!(
        "{ks} of {} GTs with k undetermined, {} of {} candidates with more than one possible \
         outcome within tolerance",
        ev.num_gt(),
        open.len(),
        ev.cand.len()
    );
    if !open.is_empty() {
        note += &format!(": {}", open.join("; "));
    }
    if let Some(n) = accepted {
        note += &format!("; {n} difference(s) accepted");
    }
    if !bad.is_empty() {
        note += &format!(
            "; our own assignment outside the evidence: {}",
            bad.join("; ")
        );
    }
    (bad.is_empty(), note)
}

fn self_check(ev: &Evidence, ours: &Assign) -> Vec<String> {
    let mut bad: Vec<String> = ours
        .keys()
        .filter(|a| ev.cand.binary_search(a).is_err())
        .map(|a| format!("anchor {a}: ours foreground but not a candidate"))
        .collect();
    for (n, &a) in ev.cand.iter().enumerate() {
        let o = ours.get(&a).copied();
        if !ev.outcomes(n).allows(o) {
            bad.push(format!("anchor {a}: ours {}", outcome_name(o)));
        }
    }
    bad
}

/// A summary of accepted ties, e.g. `2 near-ties accepted (dynamic k 1, top-k cost 1): …`.
fn tie_summary(diffs: &[&Difference]) -> String {
    let mut kinds: BTreeMap<TieKind, usize> = BTreeMap::new();
    for d in diffs {
        if let Some(k) = d.verdict {
            *kinds.entry(k).or_default() += 1;
        }
    }
    let n: usize = kinds.values().sum();
    let by: Vec<String> = kinds
        .iter()
        .map(|(k, c)| format!("{} {c}", k.name()))
        .collect();
    let each: Vec<String> = diffs
        .iter()
        .filter(|d| d.verdict.is_some())
        .map(|d| d.describe())
        .collect();
    format!(
        "{n} near-tie{} accepted ({}): {}",
        if n == 1 { "" } else { "s" },
        by.join(", "),
        each.join("; ")
    )
}

// ---------------------------------------------------------------------------------------------
// The loss formula for a given assignment.

/// Head outputs as plain numbers.
struct PlainHead {
    a: usize,
    ch: usize,
    /// `[B][A][5 + C]`.
    preds: Vec<f64>,
    /// `[B][A][4]`.
    origin: Vec<f64>,
    /// `[A][2]`, `[A]`.
    grid: Vec<f32>,
    strides: Vec<f32>,
}

fn doubles(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(
        &t.flatten(0, -1)
            .to_device(Device::Cpu)
            .to_kind(Kind::Double),
    )
    .unwrap_or_default()
}

fn floats(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(&t.flatten(0, -1).to_device(Device::Cpu).to_kind(Kind::Float))
        .unwrap_or_default()
}

impl PlainHead {
    fn new(h: &HeadOutputs) -> Self {
        let s = h.preds.size();
        Self {
            a: s[1] as usize,
            ch: s[2] as usize,
            preds: doubles(&h.preds),
            origin: doubles(&h.origin_preds),
            grid: floats(&h.grid),
            strides: floats(&h.strides),
        }
    }

    fn batch(&self) -> usize {
        self.preds.len() / (self.a * self.ch).max(1)
    }

    /// `[A][5 + C]` of image `b`.
    fn image(&self, b: usize) -> &[f64] {
        &self.preds[b * self.a * self.ch..(b + 1) * self.a * self.ch]
    }
}

/// The future GT of an image that has some (one SimOTA call).
struct ImageGt {
    image: usize,
    /// `[G][4]` cxcywh.
    boxes: Vec<f32>,
    classes: Vec<i64>,
}

/// The GT of every image with GT, in the order of `out.images` (the SimOTA calls).
fn image_gts(out: &LossOutput, future: &Tensor) -> Vec<ImageGt> {
    out.images
        .iter()
        .map(|img| {
            let rows = future.get(img.image as i64).narrow(0, 0, img.num_gt);
            ImageGt {
                image: img.image,
                boxes: floats(&rows.narrow(1, 1, 4)),
                classes: floats(&rows.select(1, 0))
                    .iter()
                    .map(|&c| c as i64)
                    .collect(),
            }
        })
        .collect()
}

/// Our assignment of one image.
fn our_assign(img: &ImageAssignment) -> Assign {
    let fg = floats(&img.assignment.fg_mask.nonzero().squeeze_dim(1));
    let gt = floats(&img.assignment.matched_gt);
    fg.iter()
        .zip(&gt)
        .map(|(&a, &g)| (a as usize, g as usize))
        .collect()
}

/// IoU of two cxcywh boxes as `pairwise_iou` / `iou_loss` compute it: (no epsilon, + 1e−16).
fn iou_pair(p: &[f64], g: &[f64]) -> (f64, f64) {
    let mut inter = 1.0;
    for d in 0..2 {
        let tl = (p[d] - p[d + 2] / 2.0).max(g[d] - g[d + 2] / 2.0);
        let br = (p[d] + p[d + 2] / 2.0).min(g[d] + g[d + 2] / 2.0);
        inter *= if tl < br { br - tl } else { 0.0 };
    }
    let union = p[2] * p[3] + g[2] * g[3] - inter;
    (inter / union, inter / (union + 1e-16))
}

/// `binary_cross_entropy_with_logits`.
fn bce_logits(x: f64, t: f64) -> f64 {
    x.max(0.0) - x * t + (-x.abs()).exp().ln_1p()
}

/// The loss components (manifest names, [`COMPONENT_KEYS`] order) of `head` under the assignment
/// `asg` (one per `gts` entry), in f64: `reg_weight·Σ(1 − IoU²)/N`, `Σ_all BCE(obj, fg)/N`,
/// `Σ_fg BCE(cls, onehot·IoU)/N`, `Σ_fg |origin − l1 target|/N` with N = max(#fg, 1), and
/// #fg/#GT. The TAL weights are left out: they change gradients, not values (Σŵℓ = Σℓ).
fn reference_loss(
    head: &PlainHead,
    gts: &[ImageGt],
    asg: &[Assign],
    cfg: &LossConfig,
) -> Components {
    let (a_n, ch) = (head.a, head.ch);
    let nc = ch - 5;
    let num_gt: usize = gts.iter().map(|g| g.classes.len()).sum();
    let num_fg: usize = asg.iter().map(BTreeMap::len).sum();
    let norm = num_fg.max(1) as f64;
    let mut fg = vec![false; head.batch() * a_n];
    let (mut iou_s, mut cls_s, mut l1_s) = (0.0, 0.0, 0.0);
    for (img, m) in gts.iter().zip(asg) {
        let b = img.image;
        for (&a, &g) in m {
            fg[b * a_n + a] = true;
            let row = &head.image(b)[a * ch..(a + 1) * ch];
            let gb: Vec<f64> = img.boxes[4 * g..4 * g + 4]
                .iter()
                .map(|&v| f64::from(v))
                .collect();
            let (iou, iou_eps) = iou_pair(&row[..4], &gb);
            iou_s += 1.0 - iou_eps * iou_eps;
            for c in 0..nc {
                let t = if c as i64 == img.classes[g] { iou } else { 0.0 };
                cls_s += bce_logits(row[5 + c], t);
            }
            let s = f64::from(head.strides[a]);
            let (gx, gy) = (f64::from(head.grid[2 * a]), f64::from(head.grid[2 * a + 1]));
            let target = [
                gb[0] / s - gx,
                gb[1] / s - gy,
                (gb[2] / s + 1e-8).ln(),
                (gb[3] / s + 1e-8).ln(),
            ];
            let o = &head.origin[(b * a_n + a) * 4..(b * a_n + a) * 4 + 4];
            l1_s += o
                .iter()
                .zip(&target)
                .map(|(x, t)| (x - t).abs())
                .sum::<f64>();
        }
    }
    let obj_s: f64 = (0..fg.len())
        .map(|i| bce_logits(head.preds[i * ch + 4], if fg[i] { 1.0 } else { 0.0 }))
        .sum();
    let iou = cfg.reg_weight * iou_s / norm;
    let (obj, cls) = (obj_s / norm, cls_s / norm);
    let l1 = if cfg.use_l1 { l1_s / norm } else { 0.0 };
    [
        iou + obj + cls + l1,
        iou,
        obj,
        cls,
        l1,
        num_fg as f64 / num_gt.max(1) as f64,
    ]
}

// ---------------------------------------------------------------------------------------------
// The checks.

/// What a fixture says about the loss.
#[derive(Debug)]
pub enum LossCheck {
    /// The manifest has no `loss` entry.
    Absent,
    /// The manifest says the loss is not covered (e.g. DAMO-StreamNet needs its teacher).
    NotCovered(String),
    Checked(Report),
}

/// One `manifest.loss.variants` entry, e.g. `bn_eval__l1_on`.
#[derive(Debug)]
struct Variant<'a> {
    name: &'a str,
    bn_eval: bool,
    use_l1: bool,
    values: &'a Value,
}

impl Variant<'_> {
    /// The manifest's components in [`COMPONENT_KEYS`] order.
    fn want(&self) -> Result<Components, VerifyError> {
        let mut w = [0.0; 6];
        for (slot, key) in w.iter_mut().zip(COMPONENT_KEYS) {
            *slot = self.values[key].as_f64().ok_or_else(|| {
                fixture_err(format!(
                    "manifest loss.variants.{}.{key} missing",
                    self.name
                ))
            })?;
        }
        Ok(w)
    }
}

fn fixture_err(m: impl Into<String>) -> VerifyError {
    VerifyError::Fixture(m.into())
}

fn variants(loss: &Value) -> Result<Vec<Variant<'_>>, VerifyError> {
    let vs = loss["variants"]
        .as_object()
        .ok_or_else(|| fixture_err("manifest loss has no variants object"))?;
    vs.iter()
        .map(|(name, values)| {
            let (bn, l1) = name.split_once("__").ok_or_else(|| {
                fixture_err(format!(
                    "loss variant {name:?} is not <bn_eval|bn_train>__<l1_on|l1_off>"
                ))
            })?;
            let bn_eval = match bn {
                "bn_eval" => true,
                "bn_train" => false,
                _ => {
                    return Err(fixture_err(format!(
                        "loss variant {name:?}: unknown BN mode"
                    )))
                }
            };
            let use_l1 = match l1 {
                "l1_on" => true,
                "l1_off" => false,
                _ => {
                    return Err(fixture_err(format!(
                        "loss variant {name:?}: unknown L1 mode"
                    )))
                }
            };
            Ok(Variant {
                name,
                bn_eval,
                use_l1,
                values,
            })
        })
        .collect()
}

/// Our components in [`COMPONENT_KEYS`] order.
fn our_components(out: &LossOutput) -> Components {
    let g = out.values();
    [g.total, g.iou, g.obj, g.cls, g.l1, g.fg_per_gt]
}

/// `|ours − want| ≤ COMPONENT_REL_TOL·|want| + 1e−7`, with the abs and rel errors.
fn component_cmp(ours: f64, want: f64) -> (f64, f64, bool) {
    let d = (ours - want).abs();
    let rel = if want == 0.0 { d } else { d / want.abs() };
    (d, rel, d <= COMPONENT_REL_TOL * want.abs() + 1e-7)
}

fn all_within(ours: &Components, want: &Components) -> bool {
    ours.iter().zip(want).all(|(&a, &b)| component_cmp(a, b).2)
}

/// What the assignment comparison of one run found.
struct AssignRun {
    /// Per SimOTA call: ours and the fixture's.
    ours: Vec<Assign>,
    theirs: Vec<Assign>,
    /// Some call differs.
    differ: bool,
    /// Every difference was accepted as a near-tie.
    all_accepted: bool,
    /// Accepted near-ties.
    ties: usize,
}

struct Checker<'a> {
    tf: &'a Checkpoint,
    checks: Vec<Check>,
    compared: BTreeSet<String>,
}

impl Checker<'_> {
    fn push(&mut self, key: &str, tag: &str, abs: f64, rel: f64, ok: bool, note: Option<String>) {
        self.compared.insert(key.to_string());
        self.checks.push(Check {
            name: format!("{key} {tag}"),
            max_abs_err: abs,
            max_rel_err: rel,
            ok,
            note,
        });
    }

    fn stored(&self, key: &str) -> Result<Vec<f32>, VerifyError> {
        self.tf
            .get(key)
            .map(|t| t.to_f32())
            .ok_or_else(|| fixture_err(format!("tensors file has no {key}")))
    }

    /// Element-wise: max abs / rel error, ok iff every |a − b| ≤ abs_tol + rel_tol·|b|.
    fn values(
        &mut self,
        key: &str,
        tag: &str,
        ours: &[f64],
        abs_tol: f64,
        rel_tol: f64,
    ) -> Result<(), VerifyError> {
        let tol: Vec<f64> = self
            .stored(key)?
            .iter()
            .map(|&b| abs_tol + rel_tol * f64::from(b).abs())
            .collect();
        self.values_within(key, tag, ours, &tol)
    }

    /// `ours` against the stored values, element by element within `tol`; returns whether ok.
    fn values_within(
        &mut self,
        key: &str,
        tag: &str,
        ours: &[f64],
        tol: &[f64],
    ) -> Result<(), VerifyError> {
        let want = self.stored(key)?;
        if want.len() != ours.len() || tol.len() != ours.len() {
            self.push(
                key,
                tag,
                f64::INFINITY,
                f64::INFINITY,
                false,
                Some(format!("{} values, expected {}", ours.len(), want.len())),
            );
            return Ok(());
        }
        let (mut abs, mut rel, mut bad) = (0f64, 0f64, 0usize);
        for ((&a, &b), &t) in ours.iter().zip(&want).zip(tol) {
            let b = f64::from(b);
            let d = (a - b).abs();
            abs = abs.max(d);
            rel = rel.max(if b == 0.0 { d } else { d / b.abs() });
            if d > t || d.is_nan() {
                bad += 1;
            }
        }
        let note = (bad > 0).then(|| format!("{bad} of {} differ", want.len()));
        self.push(key, tag, abs, rel, bad == 0, note);
        Ok(())
    }

    /// Our SimOTA results against the fixture's, call by call. With `evidence` (one entry per
    /// call) a difference is accepted where the evidence shows a near-tie at that decision;
    /// without, the assignment must be identical. The matched IoUs of the fixture's foreground
    /// anchors are compared with ours (for an anchor matched differently: our IoU of its box
    /// with the fixture's GT) within `iou_abs + iou_rel·|IoU|`.
    #[allow(clippy::too_many_arguments)]
    fn assignments(
        &mut self,
        out: &LossOutput,
        calls: &[Value],
        tag: &str,
        iou_abs: f64,
        iou_rel: f64,
        head: &HeadOutputs,
        gts: &[ImageGt],
        evidence: Option<&[Option<Evidence>]>,
    ) -> Result<AssignRun, VerifyError> {
        let ok = out.images.len() == calls.len();
        self.push(
            "loss.simota",
            tag,
            0.0,
            0.0,
            ok,
            (!ok).then(|| {
                format!(
                    "{} images with GT, the fixture has {} SimOTA calls",
                    out.images.len(),
                    calls.len()
                )
            }),
        );
        let mut run = AssignRun {
            ours: Vec::new(),
            theirs: Vec::new(),
            differ: false,
            all_accepted: ok,
            ties: 0,
        };
        for (j, ((img, call), gt)) in out.images.iter().zip(calls).zip(gts).enumerate() {
            let a = &img.assignment;
            let p = format!("loss.simota.call{j}");
            let ours = our_assign(img);
            let mask = self.stored(&format!("{p}.fg_mask"))?;
            let fix_gt = self.stored(&format!("{p}.matched_gt_inds"))?;
            let fg: Vec<usize> = (0..mask.len()).filter(|&i| mask[i] != 0.0).collect();
            let theirs: Assign = fg
                .iter()
                .zip(&fix_gt)
                .map(|(&a, &g)| (a, g as usize))
                .collect();
            let consistent = fg.len() == fix_gt.len()
                && fix_gt
                    .iter()
                    .all(|&g| g >= 0.0 && (g as usize) < gt.classes.len());
            let ev = evidence.and_then(|e| e.get(j)).and_then(Option::as_ref);
            let diffs = compare_assignment(ev, &ours, &theirs);
            let fg_d: Vec<&Difference> = diffs
                .iter()
                .filter(|d| d.ours.is_none() || d.theirs.is_none())
                .collect();
            let gt_d: Vec<&Difference> = diffs
                .iter()
                .filter(|d| d.ours.is_some() && d.theirs.is_some())
                .collect();
            let accepted = diffs.iter().filter(|d| d.verdict.is_some()).count();
            let rejected = diffs.len() - accepted;
            run.differ |= !diffs.is_empty();
            run.all_accepted &= rejected == 0 && consistent;
            run.ties += accepted;
            let note = |ds: &[&Difference]| -> Option<String> {
                let bad: Vec<String> = ds
                    .iter()
                    .filter(|d| d.verdict.is_none())
                    .map(|d| d.describe())
                    .collect();
                let good = ds
                    .iter()
                    .any(|d| d.verdict.is_some())
                    .then(|| tie_summary(ds));
                let bad = (!bad.is_empty()).then(|| format!("differ: {}", bad.join("; ")));
                let v: Vec<String> = [bad, good].into_iter().flatten().collect();
                (!v.is_empty()).then(|| v.join("; "))
            };
            let fg_ok = fg_d.iter().all(|d| d.verdict.is_some());
            if let Some(n) = call["num_fg"].as_i64() {
                // The fixture's count must be its mask's; ours may differ by accepted fg ties only.
                let ok = n == fg.len() as i64 && (n == a.num_fg || fg_ok);
                let note = if n != fg.len() as i64 {
                    Some(format!(
                        "the manifest says {n}, the fixture's fg_mask has {}",
                        fg.len()
                    ))
                } else if n != a.num_fg {
                    Some(format!(
                        "{} foreground anchors, expected {n}{}",
                        a.num_fg,
                        if fg_ok {
                            " (the accepted near-ties of fg_mask)"
                        } else {
                            ""
                        }
                    ))
                } else {
                    None
                };
                self.push(
                    &format!("{p}.num_fg"),
                    tag,
                    (n - a.num_fg).abs() as f64,
                    0.0,
                    ok,
                    note,
                );
            }
            self.push(
                &format!("{p}.fg_mask"),
                tag,
                fg_d.len() as f64,
                0.0,
                fg_ok && mask.len() == head.preds.size()[1] as usize,
                note(&fg_d),
            );
            let gt_ok = consistent && gt_d.iter().all(|d| d.verdict.is_some());
            let gt_note = if consistent {
                note(&gt_d)
            } else {
                Some(format!(
                    "{} indices for {} foreground anchors, GT indices must be in 0..{}",
                    fix_gt.len(),
                    fg.len(),
                    gt.classes.len()
                ))
            };
            self.push(
                &format!("{p}.matched_gt_inds"),
                tag,
                gt_d.len() as f64,
                0.0,
                gt_ok,
                gt_note,
            );
            // Classes: where ours and the fixture agree on the GT, our class; elsewhere the class
            // of the fixture's GT in the targets.
            let our_cls: BTreeMap<usize, f64> = ours
                .keys()
                .copied()
                .zip(floats(&a.classes).iter().map(|&c| f64::from(c)))
                .collect();
            let our_iou: BTreeMap<usize, f64> = ours
                .keys()
                .copied()
                .zip(floats(&a.pred_ious).iter().map(|&c| f64::from(c)))
                .collect();
            let gt_t = Tensor::from_slice(&gt.boxes).reshape([-1, 4]);
            let iou_all = floats(&pairwise_iou(
                &gt_t,
                &head.preds.get(gt.image as i64).narrow(1, 0, 4),
            ));
            let n_a = mask.len();
            let (mut cls, mut ious) = (Vec::new(), Vec::new());
            for (&an, &g) in &theirs {
                let same = ours.get(&an) == Some(&g);
                let of_gt = gt.classes.get(g).map_or(-1.0, |&c| c as f64);
                cls.push(if same { our_cls[&an] } else { of_gt });
                ious.push(if same {
                    our_iou[&an]
                } else {
                    iou_all
                        .get(g * n_a + an)
                        .map_or(f64::NAN, |&v| f64::from(v))
                });
            }
            self.values(&format!("{p}.gt_matched_classes"), tag, &cls, 0.0, 0.0)?;
            self.values(&format!("{p}.pred_ious"), tag, &ious, iou_abs, iou_rel)?;
            if let Some(ev) = ev {
                let (ok, note) = near_tie_report(ev, &ours, Some(accepted));
                self.push(&format!("{p}.near_ties"), tag, 0.0, 0.0, ok, Some(note));
            }
            run.ours.push(ours);
            run.theirs.push(theirs);
        }
        Ok(run)
    }

    /// Every component of `v` against `ours`, or — with `corr` = (Δ, why) — against ours + Δ.
    fn components(
        &mut self,
        v: &Variant,
        ours: &Components,
        tag: &str,
        corr: Option<(&Components, &str)>,
    ) -> Result<(), VerifyError> {
        let want = v.want()?;
        for (i, key) in COMPONENT_KEYS.iter().enumerate() {
            let delta = corr.map_or(0.0, |(d, _)| d[i]);
            let got = ours[i] + delta;
            let (d, rel, ok) = component_cmp(got, want[i]);
            let note = match corr {
                Some((_, why)) => Some(format!(
                    "{why}: ours {} + Δ {delta:+.6e} = {got} vs {}",
                    ours[i], want[i]
                )),
                None => (!ok).then(|| format!("{got} vs {}", want[i])),
            };
            self.checks.push(Check {
                name: format!("{}.{key} {tag}", v.name),
                max_abs_err: d,
                max_rel_err: rel,
                ok,
                note,
            });
        }
        Ok(())
    }

    /// The f64 restatement at our own assignment reproduces our components (what makes its Δ a
    /// change of the loss under test).
    fn reference(&mut self, v: &Variant, ours: &Components, reference: &Components, tag: &str) {
        let (mut abs, mut rel, mut ok) = (0f64, 0f64, true);
        for (&r, &o) in reference.iter().zip(ours) {
            let (d, r, k) = component_cmp(r, o);
            abs = abs.max(d);
            rel = rel.max(r);
            ok &= k;
        }
        self.checks.push(Check {
            name: format!("{}.reference_loss {tag}", v.name),
            max_abs_err: abs,
            max_rel_err: rel,
            ok,
            note: (!ok).then(|| format!("reference {reference:?} vs ours {ours:?}")),
        });
    }
}

/// Forward the fixture's loss batch through the model in training form.
fn head_outputs(
    det: &Detector,
    input: &dyn Fn(&str) -> Result<Tensor, VerifyError>,
    train: bool,
) -> Result<HeadOutputs, VerifyError> {
    let (raw, strides) = tch::no_grad(|| -> Result<_, VerifyError> {
        Ok(match &det.model {
            Model::Yolox(m) => (
                m.forward_all(&input("loss.input")?, train).raw,
                m.head.strides,
            ),
            Model::StreamYolo(m) => (
                m.forward_offline(&input("loss.input")?, train).raw,
                m.head.strides,
            ),
            Model::LongShortNet(m) => (
                m.forward(
                    &input("loss.input.short")?,
                    &input("loss.input.long")?,
                    train,
                )
                .raw,
                m.head.strides,
            ),
            Model::DamoStreamNet(m) => (
                m.forward(
                    &input("loss.input.short")?,
                    &input("loss.input.long")?,
                    train,
                )
                .raw,
                m.head.strides,
            ),
        })
    })?;
    HeadOutputs::from_raw(&raw, &strides).map_err(|e| fixture_err(e.to_string()))
}

/// The evidence of every SimOTA call of `out`, with upstream's head outputs within `tol`
/// (`[B][A][5 + C]`) of `head`'s.
fn evidence_of(
    head: &PlainHead,
    tol: &[f64],
    gts: &[ImageGt],
    center_radius: f64,
) -> Vec<Option<Evidence>> {
    let stride = head.a * head.ch;
    gts.iter()
        .map(|g| {
            Evidence::new(&ImageInputs {
                nc: head.ch - 5,
                preds: head.image(g.image),
                tol: &tol[g.image * stride..(g.image + 1) * stride],
                grid: &head.grid,
                strides: &head.strides,
                gt: &g.boxes,
                gt_cls: &g.classes,
                center_radius,
            })
        })
        .collect()
}

/// An open decision of our own assignment: (call, anchor, the outcomes the tolerance allows).
type OpenDecision = (usize, usize, Vec<Option<usize>>);

/// The first of the `combos` assignments the open decisions `alts` allow (each taking one of its
/// outcomes; ours changed in at least one) under which ours + Δ matches `want`, with Δ and the
/// changes made.
#[allow(clippy::too_many_arguments)]
fn find_alternative(
    head: &PlainHead,
    gts: &[ImageGt],
    ours_asg: &[Assign],
    alts: &[OpenDecision],
    cfg: &LossConfig,
    combos: usize,
    ours: &Components,
    want: &Components,
) -> Option<(Components, Vec<String>)> {
    let at_ours = reference_loss(head, gts, ours_asg, cfg);
    for idx in 0..combos {
        let mut i = idx;
        let mut alt = ours_asg.to_vec();
        let mut changed = Vec::new();
        for (j, a, o) in alts {
            let pick = o[i % o.len()];
            i /= o.len();
            match pick {
                Some(g) => alt[*j].insert(*a, g),
                None => alt[*j].remove(a),
            };
            if ours_asg[*j].get(a).copied() != pick {
                changed.push(format!("call {j} anchor {a} → {}", outcome_name(pick)));
            }
        }
        if changed.is_empty() {
            continue;
        }
        let at = reference_loss(head, gts, &alt, cfg);
        let delta: Components = std::array::from_fn(|k| at[k] - at_ours[k]);
        let got: Components = std::array::from_fn(|k| ours[k] + delta[k]);
        if all_within(&got, want) {
            return Some((delta, changed));
        }
    }
    None
}

/// Check the loss data of the fixture in `dir` (manifest `m`) with its weights file `weights`.
pub fn verify_loss(dir: &Path, m: &Value, weights: &str) -> Result<LossCheck, VerifyError> {
    let loss = &m["loss"];
    if loss.is_null() {
        return Ok(LossCheck::Absent);
    }
    if let Some(s) = loss.as_str() {
        return Ok(LossCheck::NotCovered(s.to_string()));
    }
    let family = m["family"]
        .as_str()
        .ok_or_else(|| fixture_err("manifest has no family"))?
        .to_string();
    let nc = m["num_classes"]
        .as_i64()
        .ok_or_else(|| fixture_err("manifest has no num_classes"))?;
    let tal = match family.as_str() {
        "yolox" => None,
        "streamyolo" | "longshortnet" => {
            let t = &m["tal"];
            let f = |k: &str| {
                t[k].as_f64()
                    .ok_or_else(|| fixture_err(format!("manifest tal.{k} missing")))
            };
            Some(TalParams {
                gamma: f("gamma")?,
                ignore_thr: f("ignore_thr")?,
                ignore_value: f("ignore_value")?,
            })
        }
        other => {
            return Err(fixture_err(format!(
                "family {other:?}: its loss is not built (yolox, streamyolo, longshortnet)"
            )))
        }
    };
    let calls = loss["simota_calls"]
        .as_array()
        .ok_or_else(|| fixture_err("manifest loss has no simota_calls"))?;
    let variants = variants(loss)?;

    let tf_name = m["tensors_file"]
        .as_str()
        .ok_or_else(|| fixture_err("manifest has no tensors_file"))?;
    let tf = dyronet_ckpt::read(&dir.join(tf_name))?;
    // Everything the manifest's loss entry implies must be stored.
    let mut required: Vec<String> =
        vec!["loss.head_train_outputs".into(), "loss.origin_preds".into()];
    required.extend(
        match family.as_str() {
            "yolox" => vec!["loss.input", "loss.targets"],
            "streamyolo" => vec!["loss.input", "loss.targets.future", "loss.targets.current"],
            _ => vec![
                "loss.input.short",
                "loss.input.long",
                "loss.targets.future",
                "loss.targets.current",
            ],
        }
        .into_iter()
        .map(String::from),
    );
    for j in 0..calls.len() {
        for k in [
            "fg_mask",
            "matched_gt_inds",
            "pred_ious",
            "gt_matched_classes",
        ] {
            required.push(format!("loss.simota.call{j}.{k}"));
        }
    }
    let missing: Vec<&str> = required
        .iter()
        .map(String::as_str)
        .filter(|k| tf.get(k).is_none())
        .collect();
    if !missing.is_empty() {
        return Err(fixture_err(format!(
            "{}: the manifest lists loss data but {tf_name} lacks {}",
            dir.display(),
            missing.join(", ")
        )));
    }
    let input = |k: &str| -> Result<Tensor, VerifyError> {
        tf.get(k)
            .map(tensor)
            .ok_or_else(|| fixture_err(format!("tensors file has no {k}")))
    };
    let targets = || -> Result<Targets, VerifyError> {
        Ok(if tal.is_some() {
            Targets {
                future: input("loss.targets.future")?,
                current: Some(input("loss.targets.current")?),
            }
        } else {
            Targets {
                future: input("loss.targets")?,
                current: None,
            }
        })
    };
    let future = targets()?.future;
    let cfg = |use_l1: bool| match tal {
        Some(p) => LossConfig::tal(nc, p),
        None => LossConfig::yolox(nc, use_l1),
    };
    let run = |h: &HeadOutputs, use_l1: bool| -> Result<LossOutput, VerifyError> {
        let t = targets()?;
        tch::no_grad(|| detection_loss(h, &t, &cfg(use_l1))).map_err(|e| fixture_err(e.to_string()))
    };
    let mut ck = Checker {
        tf: &tf,
        checks: Vec::new(),
        compared: BTreeSet::new(),
    };

    // 1. The loss alone on the stored bn_eval head outputs: identical inputs, no tie accepted.
    let preds = input("loss.head_train_outputs")?;
    let ps = preds.size();
    let hw = m["input_size_hw"]
        .as_array()
        .and_then(|v| Some((v.first()?.as_i64()?, v.get(1)?.as_i64()?)))
        .ok_or_else(|| fixture_err("manifest input_size_hw must be [h, w]"))?;
    let strides = [8i64, 16, 32];
    let level_hw: Vec<(i64, i64)> = strides
        .iter()
        .map(|s| ((hw.0 + s - 1) / s, (hw.1 + s - 1) / s))
        .collect();
    if level_hw.iter().map(|(h, w)| h * w).sum::<i64>() != ps[1] {
        return Err(fixture_err(format!(
            "loss.head_train_outputs has {} anchors, input {}x{} gives {level_hw:?}",
            ps[1], hw.0, hw.1
        )));
    }
    let stored = HeadOutputs::from_tensors(preds, input("loss.origin_preds")?, &level_hw, &strides)
        .map_err(|e| fixture_err(e.to_string()))?;
    let tag = "[stored head]";
    let mut first = true;
    for v in variants.iter().filter(|v| v.bn_eval) {
        let out = run(&stored, v.use_l1)?;
        ck.components(v, &our_components(&out), tag, None)?;
        if first {
            first = false;
            let gts = image_gts(&out, &future);
            ck.assignments(&out, calls, tag, STORED_IOU_TOL, 0.0, &stored, &gts, None)?;
            for img in &out.images {
                if let Some(t) = &img.tal_iou {
                    ck.values(
                        &format!("loss.tal_iou_per_gt.b{}", img.image),
                        tag,
                        &doubles(t),
                        1e-6,
                        0.0,
                    )?;
                }
            }
        }
    }

    // 2. The model, BN on running statistics, then on batch statistics.
    let ckpt = dyronet_ckpt::read(&dir.join(weights))?;
    let (det, _) = Detector::from_checkpoint(&ckpt, true, Device::Cpu)?;
    if det.spec.family.name() != family {
        return Err(fixture_err(format!(
            "{weights} is a {} checkpoint, the manifest says {family}",
            det.spec.family.name()
        )));
    }
    let tag = "[model]";
    let h = head_outputs(&det, &input, false)?;
    // The training outputs are decoded boxes (objectness and class logits): the tolerance of the
    // undecoded values carried through decode.
    let want = input("loss.head_train_outputs")?;
    let tol = doubles(&dyronet_detectors::yolox::decoded_tolerance(
        &want, &level_hw, &strides, ATOL, RTOL,
    ));
    ck.values_within("loss.head_train_outputs", tag, &doubles(&h.preds), &tol)?;
    // Upstream's head outputs lie within `tol` of ours only if this check passed: the premise of
    // every near-tie.
    let head_ok = ck.checks.last().is_some_and(|c| c.ok);
    ck.values(
        "loss.origin_preds",
        tag,
        &doubles(&h.origin_preds),
        ATOL,
        RTOL,
    )?;
    let plain = PlainHead::new(&h);
    let mut asg: Option<(AssignRun, Vec<ImageGt>)> = None;
    for v in variants.iter().filter(|v| v.bn_eval) {
        let out = run(&h, v.use_l1)?;
        let c = cfg(v.use_l1);
        if asg.is_none() {
            let gts = image_gts(&out, &future);
            let ev = head_ok.then(|| evidence_of(&plain, &tol, &gts, c.center_radius));
            let r = ck.assignments(&out, calls, tag, 0.0, 1e-4, &h, &gts, ev.as_deref())?;
            asg = Some((r, gts));
        }
        let ours = our_components(&out);
        match &asg {
            Some((r, gts)) if r.differ && r.all_accepted => {
                // Compare what our loss gives with the fixture's assignment.
                let at_ours = reference_loss(&plain, gts, &r.ours, &c);
                ck.reference(v, &ours, &at_ours, tag);
                let at_theirs = reference_loss(&plain, gts, &r.theirs, &c);
                let delta: Components = std::array::from_fn(|i| at_theirs[i] - at_ours[i]);
                let why = format!(
                    "assignment differs by {} accepted near-tie(s), Δ = the fixture's assignment",
                    r.ties
                );
                ck.components(v, &ours, tag, Some((&delta, &why)))?;
            }
            _ => ck.components(v, &ours, tag, None)?,
        }
    }
    if variants.iter().any(|v| !v.bn_eval) {
        let tag = "[model, BN batch statistics]";
        let h = head_outputs(&det, &input, true)?;
        let plain = PlainHead::new(&h);
        // No stored head outputs here: the same element tolerance around ours.
        let tol = doubles(&dyronet_detectors::yolox::decoded_tolerance(
            &h.preds, &level_hw, &strides, ATOL, RTOL,
        ));
        let mut open: Option<(Vec<ImageGt>, Vec<Assign>, Vec<OpenDecision>)> = None;
        for v in variants.iter().filter(|v| !v.bn_eval) {
            let out = run(&h, v.use_l1)?;
            let c = cfg(v.use_l1);
            let (gts, ours_asg, alts) = open.get_or_insert_with(|| {
                let gts = image_gts(&out, &future);
                let ev = evidence_of(&plain, &tol, &gts, c.center_radius);
                let ours: Vec<Assign> = out.images.iter().map(our_assign).collect();
                // Candidates whose outcome the tolerance leaves open: (call, anchor, outcomes).
                let mut alts = Vec::new();
                for (j, e) in ev.iter().enumerate() {
                    if let Some(e) = e {
                        for (n, &a) in e.cand.iter().enumerate() {
                            let o = e.outcomes(n);
                            if o.len() > 1 {
                                alts.push((j, a, o.all()));
                            }
                        }
                    }
                }
                for (j, e) in ev.iter().enumerate() {
                    if let Some(e) = e {
                        let (ok, note) = near_tie_report(e, &ours[j], None);
                        let key = format!("loss.simota.call{j}.near_ties");
                        ck.push(&key, tag, 0.0, 0.0, ok, Some(note));
                    }
                }
                (gts, ours, alts)
            });
            let ours = our_components(&out);
            let want = v.want()?;
            if all_within(&ours, &want) || alts.is_empty() {
                ck.components(v, &ours, tag, None)?;
                continue;
            }
            // Our own decisions are tied: the fixture's values must be those of one of the
            // assignments the ties allow.
            let at_ours = reference_loss(&plain, gts, ours_asg, &c);
            ck.reference(v, &ours, &at_ours, tag);
            let combos = alts
                .iter()
                .try_fold(1usize, |n, (_, _, o)| n.checked_mul(o.len()))
                .filter(|&n| n <= MAX_ALTERNATIVES);
            let Some(combos) = combos else {
                ck.components(v, &ours, tag, None)?;
                let n = ck.checks.len();
                for c in ck.checks[n - COMPONENT_KEYS.len()..].iter_mut() {
                    if !c.ok {
                        let was = c.note.take().unwrap_or_default();
                        c.note = Some(format!(
                            "{was}; {} open decisions: more than {MAX_ALTERNATIVES} assignments \
                             to try",
                            alts.len()
                        ));
                    }
                }
                continue;
            };
            let found = find_alternative(&plain, gts, ours_asg, alts, &c, combos, &ours, &want);
            match found {
                Some((delta, changed)) => {
                    let why = format!(
                        "our decisions are near-tied; Δ = the assignment with {}",
                        changed.join(", ")
                    );
                    ck.components(v, &ours, tag, Some((&delta, &why)))?;
                }
                None => ck.components(v, &ours, tag, None)?,
            }
        }
    }

    let not_compared = tf
        .tensors
        .iter()
        .map(|(k, _)| k.as_str())
        .filter(|k| {
            k.starts_with("loss.")
                && !k.starts_with("loss.input")
                && !k.starts_with("loss.targets")
                && !ck.compared.contains(*k)
        })
        .map(str::to_string)
        .collect();
    Ok(LossCheck::Checked(Report {
        fixture: dir.display().to_string(),
        family: format!("{family} loss"),
        weights: weights.to_string(),
        checks: ck.checks,
        not_compared,
        inference: None,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::{anchors, simota};
    use dyronet_nn::seeded::Seeded;

    /// Evidence over candidates 10, 11, … from cost intervals `[g][n]` and the possible k.
    fn evidence(cost: &[&[(f64, f64)]], k: &[(usize, usize)]) -> Evidence {
        let cost: Vec<Vec<Iv>> = cost
            .iter()
            .map(|r| r.iter().map(|&(lo, hi)| Iv::new(lo, hi)).collect())
            .collect();
        Evidence {
            cand: (0..cost[0].len()).map(|i| 10 + i).collect(),
            member: members(&cost, k),
            k_sum: vec![Iv::new(0.0, 0.0); cost.len()],
            k: k.to_vec(),
            cost,
        }
    }

    fn assign(pairs: &[(usize, usize)]) -> Assign {
        pairs.iter().copied().collect()
    }

    /// (anchor, verdict) of every difference.
    fn verdicts(
        ev: Option<&Evidence>,
        ours: &Assign,
        theirs: &Assign,
    ) -> Vec<(usize, Option<TieKind>)> {
        compare_assignment(ev, ours, theirs)
            .into_iter()
            .map(|d| (d.anchor, d.verdict))
            .collect()
    }

    /// k = 2; candidates 11 and 12 cost within tolerance of each other at the 2nd/3rd place.
    #[test]
    fn a_top_k_cost_tie_is_accepted_only_between_the_tied_candidates() {
        let ev = evidence(
            &[&[(1.0, 1.01), (2.0, 2.01), (2.005, 2.02), (50.0, 50.1)]],
            &[(2, 2)],
        );
        assert_eq!(ev.member[0][0], Member::In);
        assert_eq!(ev.member[0][1], Member::CostTie);
        assert_eq!(ev.member[0][3], Member::Out);
        let ours = assign(&[(10, 0), (11, 0)]);
        assert_eq!(
            verdicts(Some(&ev), &ours, &assign(&[(10, 0), (12, 0)])),
            [(11, Some(TieKind::TopK)), (12, Some(TieKind::TopK))]
        );
        // Candidate 13 is 48 above the boundary: no tie, whatever else is accepted.
        assert_eq!(
            verdicts(Some(&ev), &ours, &assign(&[(10, 0), (13, 0)])),
            [(11, Some(TieKind::TopK)), (13, None)]
        );
        // Candidate 10 is surely selected.
        assert_eq!(
            verdicts(Some(&ev), &ours, &assign(&[(11, 0), (12, 0)])),
            [(10, None), (12, Some(TieKind::TopK))]
        );
    }

    /// k ∈ {1, 2} (Σ top-10 IoU at 2), costs far apart: the 2nd candidate may go either way, the
    /// 1st is always selected and the 3rd never.
    #[test]
    fn a_dynamic_k_tie_moves_only_the_kth_candidate() {
        let costs: &[(f64, f64)] = &[(1.0, 1.0), (5.0, 5.0), (9.0, 9.0)];
        let ev = evidence(&[costs], &[(1, 2)]);
        assert_eq!(ev.member[0], [Member::In, Member::KTie, Member::Out]);
        let ours = assign(&[(10, 0)]);
        assert_eq!(
            verdicts(Some(&ev), &ours, &assign(&[(10, 0), (11, 0)])),
            [(11, Some(TieKind::DynamicK))]
        );
        assert_eq!(
            verdicts(Some(&ev), &ours, &assign(&[(10, 0), (12, 0)])),
            [(12, None)]
        );
        assert_eq!(
            verdicts(Some(&ev), &ours, &assign(&[(11, 0)])),
            [(10, None), (11, Some(TieKind::DynamicK))]
        );
        // With k settled nothing moves.
        let ev = evidence(&[costs], &[(1, 1)]);
        assert_eq!(
            verdicts(Some(&ev), &ours, &assign(&[(10, 0), (11, 0)])),
            [(11, None)]
        );
    }

    /// Both GTs surely select the one candidate: it goes to either only if their costs overlap.
    #[test]
    fn a_conflict_goes_either_way_only_with_overlapping_costs() {
        let ours = assign(&[(10, 0)]);
        let theirs = assign(&[(10, 1)]);
        let ev = evidence(&[&[(3.0, 3.01)], &[(3.005, 3.02)]], &[(1, 1), (1, 1)]);
        assert_eq!(
            verdicts(Some(&ev), &ours, &theirs),
            [(10, Some(TieKind::Conflict))]
        );
        let ev = evidence(&[&[(3.0, 3.01)], &[(4.0, 4.01)]], &[(1, 1), (1, 1)]);
        assert_eq!(verdicts(Some(&ev), &ours, &theirs), [(10, None)]);
        // Background is impossible where a GT surely selects the anchor.
        assert_eq!(verdicts(Some(&ev), &ours, &assign(&[])), [(10, None)]);
    }

    #[test]
    fn without_evidence_or_candidate_nothing_is_accepted() {
        let ev = evidence(&[&[(1.0, 1.01), (1.0, 1.01)]], &[(1, 1)]);
        let ours = assign(&[(10, 0)]);
        assert_eq!(
            verdicts(Some(&ev), &ours, &assign(&[(11, 0)])),
            [(10, Some(TieKind::TopK)), (11, Some(TieKind::TopK))]
        );
        assert_eq!(
            verdicts(None, &ours, &assign(&[(11, 0)])),
            [(10, None), (11, None)]
        );
        // Anchor 99 is no candidate; GT 3 does not exist.
        assert_eq!(
            verdicts(Some(&ev), &ours, &assign(&[(10, 0), (99, 0)])),
            [(99, None)]
        );
        assert_eq!(
            verdicts(Some(&ev), &ours, &assign(&[(10, 3)])),
            [(10, None)]
        );
        assert!(compare_assignment(Some(&ev), &ours, &ours).is_empty());
    }

    /// Two images on a 4×4 (stride 8) and a 2×2 (stride 16) level, 3 classes: head outputs with
    /// boxes near their anchors, and 3 + 2 GTs.
    fn random_case(seed: u64) -> (HeadOutputs, Targets) {
        // A fixed stream (not libtorch's process-global generator).
        let mut r = Seeded::new(seed);
        let (b, nc) = (2i64, 3i64);
        let (grid, strides) = anchors(&[(4, 4), (2, 2)], &[8, 16], Device::Cpu);
        let a = 20;
        let raw: Vec<f32> = (0..b * a * 4).map(|_| r.range(-0.5, 0.5) as f32).collect();
        let raw = Tensor::from_slice(&raw).reshape([b, a, 4]);
        let xy = (raw.narrow(2, 0, 2) + grid.unsqueeze(0)) * strides.view([1, -1, 1]);
        let wh = (raw.narrow(2, 2, 2) + 0.5).exp() * strides.view([1, -1, 1]);
        let logits: Vec<f32> = (0..b * a * (1 + nc))
            .map(|_| r.range(-3.0, 3.0) as f32)
            .collect();
        let logits = Tensor::from_slice(&logits).reshape([b, a, 1 + nc]);
        let mut fut = vec![0f32; (b * 4 * 5) as usize];
        for (img, n) in [(0usize, 3usize), (1, 2)] {
            for g in 0..n {
                let row = &mut fut[(img * 4 + g) * 5..][..5];
                row[0] = (g % 3) as f32;
                row[1] = r.range(6.0, 26.0) as f32;
                row[2] = r.range(6.0, 26.0) as f32;
                row[3] = r.range(6.0, 20.0) as f32;
                row[4] = r.range(6.0, 20.0) as f32;
            }
        }
        let h = HeadOutputs {
            preds: Tensor::cat(&[xy, wh, logits], 2),
            origin_preds: raw,
            grid,
            strides,
        };
        let future = Tensor::from_slice(&fut).reshape([b, 4, 5]);
        (
            h,
            Targets {
                current: Some(future.copy()),
                future,
            },
        )
    }

    /// Our float32 SimOTA always lies inside the evidence (only rounding, and the verify
    /// tolerance): the intervals hold our own values.
    #[test]
    fn the_evidence_holds_our_own_assignment() {
        let mut open = 0;
        for seed in 0..40 {
            let (h, t) = random_case(seed);
            let out = detection_loss(&h, &t, &LossConfig::yolox(3, true)).expect("loss");
            let plain = PlainHead::new(&h);
            let gts = image_gts(&out, &t.future);
            let rounding = vec![0.0; plain.preds.len()];
            let tol = doubles(&dyronet_detectors::yolox::decoded_tolerance(
                &h.preds,
                &[(4, 4), (2, 2)],
                &[8, 16],
                ATOL,
                RTOL,
            ));
            for tol in [&rounding, &tol] {
                let ev = evidence_of(&plain, tol, &gts, 2.5);
                for (e, img) in ev.iter().zip(&out.images) {
                    let e = e.as_ref().expect("candidates");
                    let bad = self_check(e, &our_assign(img));
                    assert!(bad.is_empty(), "seed {seed}: {bad:?}");
                    open += e.open_decisions().1.len();
                }
            }
        }
        eprintln!("{open} open decisions over 40 cases");
    }

    /// The simota_by_hand case: every prediction equals the GT (IoU 1), so Σ top-10 IoU = 10
    /// exactly, an integer: k may be 9 or 10, and only the 10th-cheapest candidate may move.
    #[test]
    fn an_integer_top_10_sum_is_a_dynamic_k_tie() {
        let (grid, strides) = anchors(&[(4, 4)], &[8], Device::Cpu);
        let gt = [12f32, 12.0, 16.0, 16.0];
        let mut preds = Vec::new();
        for i in 0..16 {
            preds.extend_from_slice(&gt.map(f64::from));
            preds.extend_from_slice(&[0.0, f64::from(i as f32 / 4.0), 0.0]);
        }
        let tol = vec![0.0; preds.len()];
        let (grid, strides) = (floats(&grid), floats(&strides));
        let ev = Evidence::new(&ImageInputs {
            nc: 2,
            preds: &preds,
            tol: &tol,
            grid: &grid,
            strides: &strides,
            gt: &gt,
            gt_cls: &[0],
            center_radius: 2.5,
        })
        .expect("candidates");
        assert_eq!(ev.k, [(9, 10)]);
        // simota selects anchor 5 (the only one in box and centre) and 7..=15.
        let ours: Assign = [5, 7, 8, 9, 10, 11, 12, 13, 14, 15]
            .iter()
            .map(|&a| (a, 0))
            .collect();
        let got = simota(
            &Tensor::from_slice(&gt).reshape([1, 4]),
            &Tensor::from_slice(&[0f32]),
            &Tensor::from_slice(&gt).reshape([1, 4]).repeat([16, 1]),
            &Tensor::zeros([16, 1], (Kind::Float, Device::Cpu)),
            &Tensor::stack(
                &[
                    Tensor::from_slice(&(0..16).map(|i| i as f32 / 4.0).collect::<Vec<_>>()),
                    Tensor::zeros([16], (Kind::Float, Device::Cpu)),
                ],
                1,
            ),
            &Tensor::from_slice(&grid).reshape([16, 2]),
            &Tensor::from_slice(&strides),
            2.5,
        );
        let fg: Vec<usize> = floats(&got.fg_mask.nonzero().squeeze_dim(1))
            .iter()
            .map(|&a| a as usize)
            .collect();
        assert_eq!(fg, ours.keys().copied().collect::<Vec<_>>());
        assert!(self_check(&ev, &ours).is_empty());
        let without = |a: usize| {
            let mut m = ours.clone();
            m.remove(&a);
            m
        };
        assert_eq!(
            verdicts(Some(&ev), &ours, &without(7)),
            [(7, Some(TieKind::DynamicK))]
        );
        assert_eq!(verdicts(Some(&ev), &ours, &without(15)), [(15, None)]);
        assert_eq!(verdicts(Some(&ev), &ours, &without(5)), [(5, None)]);
    }

    /// The f64 restatement of the loss reproduces `detection_loss` at its own assignment, for the
    /// plain and the TAL head, with and without L1.
    #[test]
    fn the_reference_loss_reproduces_the_loss() {
        for seed in 0..8 {
            let (h, t) = random_case(100 + seed);
            for cfg in [
                LossConfig::yolox(3, false),
                LossConfig::yolox(3, true),
                LossConfig::tal(3, TalParams::DYRONET_UPSTREAM),
            ] {
                let out = detection_loss(&h, &t, &cfg).expect("loss");
                let gts = image_gts(&out, &t.future);
                let asg: Vec<Assign> = out.images.iter().map(our_assign).collect();
                let r = reference_loss(&PlainHead::new(&h), &gts, &asg, &cfg);
                let ours = our_components(&out);
                assert!(
                    all_within(&r, &ours),
                    "seed {seed} {cfg:?}: {r:?} vs {ours:?}"
                );
            }
        }
    }

    /// Where our decision is open, the fixture's values are matched by the assignment the tie
    /// allows, and only by it.
    #[test]
    fn the_tied_alternative_is_found() {
        let (h, t) = random_case(7);
        let cfg = LossConfig::yolox(3, true);
        let out = detection_loss(&h, &t, &cfg).expect("loss");
        let plain = PlainHead::new(&h);
        let gts = image_gts(&out, &t.future);
        let ours_asg: Vec<Assign> = out.images.iter().map(our_assign).collect();
        let ours = our_components(&out);
        // Upstream dropped our last foreground anchor of image 0.
        let (&a, &g) = ours_asg[0].iter().last().expect("a foreground anchor");
        let mut theirs = ours_asg.clone();
        theirs[0].remove(&a);
        let at_ours = reference_loss(&plain, &gts, &ours_asg, &cfg);
        let at_theirs = reference_loss(&plain, &gts, &theirs, &cfg);
        let want: Components = std::array::from_fn(|k| ours[k] + at_theirs[k] - at_ours[k]);
        assert!(
            !all_within(&ours, &want),
            "the change must show in the values"
        );
        let alts = vec![(0, a, vec![Some(g), None])];
        let found = find_alternative(&plain, &gts, &ours_asg, &alts, &cfg, 2, &ours, &want);
        let (_, changed) = found.expect("the tied alternative");
        assert_eq!(changed, [format!("call 0 anchor {a} → background")]);
        // An open decision elsewhere does not explain it.
        let other = (0..20)
            .find(|x| !ours_asg[1].contains_key(x))
            .expect("a background anchor");
        let alts = vec![(1, other, vec![None, Some(0)])];
        assert!(find_alternative(&plain, &gts, &ours_asg, &alts, &cfg, 2, &ours, &want).is_none());
    }
}
