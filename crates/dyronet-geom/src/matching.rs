//! Comparing two detection sets that come from float computations equal only up to rounding.
//!
//! Two runs of the same detector on different CPU kernels (AVX-512 against AVX2, oneDNN against a
//! plain loop), or a computation and its reference, agree on every tensor only within a tolerance.
//! After the score threshold, the argmax over classes and NMS that tolerance turns into discrete
//! differences: two near-tied detections sort either way, a candidate whose score lies at the
//! threshold is kept by one run and not the other, a box whose IoU with a kept box lies at the NMS
//! threshold is suppressed by one run only, two near-tied class confidences pick different classes.
//!
//! [`compare`] matches the two sets as sets (same class, box and score within the carried
//! tolerance), then accepts an unmatched entry only where one of those ties explains it, with the
//! evidence the sets themselves hold:
//!
//! * **order**: with [`Rules::ordered`], two matched pairs may be in the other order only if their
//!   scores are within tolerance of each other;
//! * **score threshold**: an entry present on one side only whose score is within its tolerance of
//!   [`Rules::score_threshold`];
//! * **NMS**: an entry present on one side only that the other side's NMS would have suppressed
//!   with a near-tie: a box of the other side (same class unless class-agnostic) overlaps it with
//!   IoU above the threshold minus [`Rules::iou_tol`] and scores at least as high within tolerance,
//!   and either the IoU is within `iou_tol` of the threshold, or the two scores are within
//!   tolerance, or that box is itself unmatched (a chain of the same tie);
//! * **class**: an entry of each side with the same box and score within tolerance and different
//!   classes (two class confidences tied, argmax picks either).
//!
//! An NMS score tie needs two *different* boxes: a partner within [`SAME_BOX`] tolerance units is
//! the same detection with values out of tolerance, a failure. The sets hold neither the class
//! confidences nor the suppressed candidates, so class ties and NMS ties together are accepted at
//! most [`Rules::max_ties`] + [`Rules::max_tie_share`]·n times (n the larger set): ties are rare
//! events, and a systematic error dressed as ties fails. Entries at the score threshold are
//! evidenced by their own score and are not counted.
//!
//! Everything else is a failure with its entries named. Exact equality is for exact computations;
//! this helper is for the others, and every test and `dyronet verify` use it.

use crate::{iou_xyxy, Xyxy};

/// Tolerance of one detection's values: `|ours − want| ≤ max(tol_ours, tol_want)` per value.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DetTol {
    pub bbox: [f64; 4],
    pub score: f64,
    /// One per [`Detection::extra`] value.
    pub extra: Vec<f64>,
}

impl DetTol {
    /// `atol + rtol·|v|` for every value of `d`.
    pub fn relative(d: &Detection, atol: f64, rtol: f64) -> Self {
        let t = |v: f64| atol + rtol * v.abs();
        Self {
            bbox: d.bbox.map(t),
            score: t(d.score),
            extra: d.extra.iter().map(|&v| t(v)).collect(),
        }
    }
}

/// One detection: class, corner box `(x1, y1, x2, y2)`, the score NMS and the threshold use, and
/// further values compared once matched (objectness and class confidence of a YOLOX row, say).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Detection {
    pub class: i64,
    pub bbox: [f64; 4],
    pub score: f64,
    pub extra: Vec<f64>,
    pub tol: DetTol,
}

impl Detection {
    /// A detection with tolerance `atol + rtol·|v|` on each value.
    pub fn new(class: i64, bbox: [f64; 4], score: f64, atol: f64, rtol: f64) -> Self {
        let mut d = Self {
            class,
            bbox,
            score,
            extra: Vec::new(),
            tol: DetTol::default(),
        };
        d.tol = DetTol::relative(&d, atol, rtol);
        d
    }

    fn xyxy(&self) -> Xyxy {
        Xyxy::new(self.bbox[0], self.bbox[1], self.bbox[2], self.bbox[3])
    }
}

/// How the sets were made: what a tie may explain.
#[derive(Debug, Clone, PartialEq)]
pub struct Rules {
    /// Candidates with `score ≥` this were kept (YOLOX: obj·cls ≥ conf).
    pub score_threshold: Option<f64>,
    /// NMS IoU threshold (a box is suppressed by a kept one when IoU > this).
    pub nms_iou: Option<f64>,
    /// NMS over all classes instead of per class.
    pub class_agnostic: bool,
    /// How far an IoU may be off through the boxes' own tolerance.
    pub iou_tol: f64,
    /// The sets are in score order (NMS order); inverted pairs must be near-tied.
    pub ordered: bool,
    /// Class and NMS ties accepted: this many plus [`Rules::max_tie_share`] of the larger set.
    pub max_ties: usize,
    pub max_tie_share: f64,
}

/// Two boxes closer than this many tolerance units (per value) are the same detection.
pub const SAME_BOX: f64 = 10.0;

impl Default for Rules {
    /// YOLOX's post-processing as dyronet runs it: conf 0.01, class-aware NMS at 0.65, sets in
    /// score order, IoU tolerance 1e-3, ties at most 2 + 5 % of the detections.
    fn default() -> Self {
        Self {
            score_threshold: Some(0.01),
            nms_iou: Some(0.65),
            class_agnostic: false,
            iou_tol: 1e-3,
            ordered: true,
            max_ties: 2,
            max_tie_share: 0.05,
        }
    }
}

/// Which set an entry belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    Ours,
    Want,
}

/// Why an unmatched entry is accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tie {
    ScoreThreshold,
    Nms,
}

/// The outcome of [`compare`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MatchReport {
    /// Pairs `(ours, want)` matched with the same class.
    pub matched: Vec<(usize, usize)>,
    /// Pairs `(ours, want)` of the same box and score with different classes.
    pub class_ties: Vec<(usize, usize)>,
    /// Entries present on one side only and the tie that explains each.
    pub one_sided: Vec<(Side, usize, Tie)>,
    /// Matched pairs in the other order whose scores are near-tied.
    pub near_tied_swaps: usize,
    pub max_abs_err: f64,
    pub max_rel_err: f64,
    /// What no tie explains (empty when the sets agree).
    pub failures: Vec<String>,
}

impl MatchReport {
    pub fn ok(&self) -> bool {
        self.failures.is_empty()
    }

    /// How many differences a tie explained (swapped pairs, one-sided entries, class ties).
    pub fn tolerated(&self) -> usize {
        self.near_tied_swaps + self.one_sided.len() + self.class_ties.len()
    }

    /// One line: the failures, or what was tolerated.
    pub fn summary(&self) -> String {
        if !self.ok() {
            return self.failures.join("; ");
        }
        let mut parts = vec![format!("{} matched", self.matched.len())];
        if self.near_tied_swaps > 0 {
            parts.push(format!(
                "{} near-tied pairs in the other order",
                self.near_tied_swaps
            ));
        }
        let n = |t: Tie| self.one_sided.iter().filter(|e| e.2 == t).count();
        if n(Tie::ScoreThreshold) > 0 {
            parts.push(format!("{} at the score threshold", n(Tie::ScoreThreshold)));
        }
        if n(Tie::Nms) > 0 {
            parts.push(format!("{} NMS near-ties", n(Tie::Nms)));
        }
        if !self.class_ties.is_empty() {
            parts.push(format!("{} class ties", self.class_ties.len()));
        }
        parts.join(", ")
    }

    /// Panics with `what` and the failures unless the sets agree.
    pub fn assert_ok(&self, what: &str) {
        assert!(self.ok(), "{what}: {}", self.summary());
    }
}

fn close(a: f64, b: f64, ta: f64, tb: f64) -> bool {
    (a - b).abs() <= ta.max(tb)
}

fn same_values(a: &Detection, b: &Detection) -> bool {
    (0..4).all(|c| close(a.bbox[c], b.bbox[c], a.tol.bbox[c], b.tol.bbox[c]))
        && close(a.score, b.score, a.tol.score, b.tol.score)
        && a.extra.len() == b.extra.len()
        && (0..a.extra.len()).all(|c| {
            let t = |d: &Detection| d.tol.extra.get(c).copied().unwrap_or(0.0);
            close(a.extra[c], b.extra[c], t(a), t(b))
        })
}

/// How far apart two detections are, in units of their tolerance (for picking the closest).
fn distance(a: &Detection, b: &Detection) -> f64 {
    let mut worst: f64 = 0.0;
    let mut add = |x: f64, y: f64, t: f64| {
        worst = worst.max((x - y).abs() / t.max(f64::MIN_POSITIVE));
    };
    for c in 0..4 {
        add(a.bbox[c], b.bbox[c], a.tol.bbox[c].max(b.tol.bbox[c]));
    }
    add(a.score, b.score, a.tol.score.max(b.tol.score));
    worst
}

fn describe(side: Side, i: usize, d: &Detection) -> String {
    let s = match side {
        Side::Ours => "ours",
        Side::Want => "expected",
    };
    format!(
        "{s}[{i}] class {} score {:.6} box [{:.3}, {:.3}, {:.3}, {:.3}]",
        d.class, d.score, d.bbox[0], d.bbox[1], d.bbox[2], d.bbox[3]
    )
}

/// Compare `ours` with `want` under `rules` (see the module doc).
pub fn compare(ours: &[Detection], want: &[Detection], rules: &Rules) -> MatchReport {
    let mut r = MatchReport::default();
    for (i, d) in ours.iter().enumerate() {
        if !(d.bbox.iter().all(|v| v.is_finite()) && d.score.is_finite()) {
            r.failures
                .push(format!("{} is not finite", describe(Side::Ours, i, d)));
        }
    }
    let mut ours_of_want: Vec<Option<usize>> = vec![None; want.len()];
    let mut used = vec![false; ours.len()];
    // 1. Same class, values within tolerance; the same position first, else the closest.
    for (j, w) in want.iter().enumerate() {
        let fits = |i: usize| !used[i] && ours[i].class == w.class && same_values(&ours[i], w);
        let pick = if j < ours.len() && fits(j) {
            Some(j)
        } else {
            (0..ours.len())
                .filter(|&i| fits(i))
                .min_by(|&a, &b| distance(&ours[a], w).total_cmp(&distance(&ours[b], w)))
        };
        if let Some(i) = pick {
            used[i] = true;
            ours_of_want[j] = Some(i);
            r.matched.push((i, j));
        }
    }
    // 2. Class ties: same values, different class.
    let mut unmatched_want: Vec<usize> = (0..want.len())
        .filter(|&j| ours_of_want[j].is_none())
        .collect();
    unmatched_want.retain(|&j| {
        let w = &want[j];
        let pick = (0..ours.len())
            .filter(|&i| !used[i] && same_values(&ours[i], w))
            .min_by(|&a, &b| distance(&ours[a], w).total_cmp(&distance(&ours[b], w)));
        match pick {
            Some(i) => {
                used[i] = true;
                r.class_ties.push((i, j));
                false
            }
            None => true,
        }
    });
    let unmatched_ours: Vec<usize> = (0..ours.len()).filter(|&i| !used[i]).collect();
    // 3. One-sided entries: explained by the score threshold or an NMS near-tie.
    let is_unmatched = |side: Side, i: usize| match side {
        Side::Ours => unmatched_ours.contains(&i),
        Side::Want => unmatched_want.contains(&i),
    };
    let explain = |side: Side, e: &Detection| -> Option<Tie> {
        if let Some(t) = rules.score_threshold {
            if (e.score - t).abs() <= e.tol.score {
                return Some(Tie::ScoreThreshold);
            }
        }
        let thr = rules.nms_iou?;
        let (other, other_side) = match side {
            Side::Ours => (want, Side::Want),
            Side::Want => (ours, Side::Ours),
        };
        other
            .iter()
            .enumerate()
            .any(|(k, d)| {
                if !rules.class_agnostic && d.class != e.class {
                    return false;
                }
                let iou = iou_xyxy(d.xyxy(), e.xyxy());
                let tied_score = close(d.score, e.score, d.tol.score, e.tol.score);
                let different_box = distance(d, e) > SAME_BOX;
                iou > thr - rules.iou_tol
                    && (d.score >= e.score || tied_score)
                    && ((iou - thr).abs() <= rules.iou_tol
                        || (tied_score && different_box)
                        || (is_unmatched(other_side, k) && different_box))
            })
            .then_some(Tie::Nms)
    };
    for (side, list, set) in [
        (Side::Ours, &unmatched_ours, ours),
        (Side::Want, &unmatched_want, want),
    ] {
        for &i in list {
            match explain(side, &set[i]) {
                Some(t) => r.one_sided.push((side, i, t)),
                None => r.failures.push(format!(
                    "{} has no counterpart{}",
                    describe(side, i, &set[i]),
                    match side {
                        Side::Ours => " in the expected set",
                        Side::Want => " in ours",
                    }
                )),
            }
        }
    }
    let ties = r.class_ties.len() + r.one_sided.iter().filter(|e| e.2 == Tie::Nms).count();
    let budget = rules.max_ties as f64 + rules.max_tie_share * ours.len().max(want.len()) as f64;
    if ties as f64 > budget {
        r.failures.push(format!(
            "{ties} class or NMS ties among {} detections (at most {budget:.1} are accepted): \
             {} class ties{}",
            ours.len().max(want.len()),
            r.class_ties.len(),
            r.class_ties
                .iter()
                .take(3)
                .map(|&(i, j)| format!(
                    ", {} vs class {}",
                    describe(Side::Ours, i, &ours[i]),
                    want[j].class
                ))
                .collect::<String>()
        ));
    }
    // 4. Order: inverted matched pairs must be near-tied in score.
    if rules.ordered {
        let mut pairs: Vec<(usize, usize)> = r.matched.clone();
        pairs.extend(&r.class_ties);
        pairs.sort_by_key(|p| p.1);
        for (x, &(i1, j1)) in pairs.iter().enumerate() {
            for &(i2, j2) in &pairs[x + 1..] {
                if i1 > i2 {
                    let (a, b) = (&want[j1], &want[j2]);
                    if close(a.score, b.score, a.tol.score, b.tol.score) {
                        r.near_tied_swaps += 1;
                    } else {
                        r.failures.push(format!(
                            "out of order: {} before {}, but ours has them the other way",
                            describe(Side::Want, j1, a),
                            describe(Side::Want, j2, b)
                        ));
                    }
                }
            }
        }
    }
    for &(i, j) in r.matched.iter().chain(&r.class_ties) {
        let (a, b) = (&ours[i], &want[j]);
        let vals = a
            .bbox
            .iter()
            .zip(&b.bbox)
            .chain(std::iter::once((&a.score, &b.score)))
            .chain(a.extra.iter().zip(&b.extra));
        for (x, y) in vals {
            let e = (x - y).abs();
            r.max_abs_err = r.max_abs_err.max(e);
            r.max_rel_err = r.max_rel_err.max(e / (y.abs() + 1e-6));
        }
    }
    r
}

/// Row-wise argmax of `ours` against `want` (`[rows, k]` row-major scores, logits or
/// probabilities that agree within `tol` per element): each row's argmax must be the same unless
/// the two competing entries are within `2·tol` of each other **in both** (a near-tie, either
/// argmax is right). Returns the number of rows decided by a near-tie, or which rows disagree.
pub fn argmax_agreement(ours: &[f64], want: &[f64], k: usize, tol: f64) -> Result<usize, String> {
    if ours.len() != want.len() || k == 0 || !ours.len().is_multiple_of(k) {
        return Err(format!(
            "shapes differ: {} vs {} values in rows of {k}",
            ours.len(),
            want.len()
        ));
    }
    let first_max = |row: &[f64]| {
        let mut best = 0;
        for (j, &x) in row.iter().enumerate() {
            if x > row[best] {
                best = j;
            }
        }
        best
    };
    let mut ties = 0;
    let mut bad = Vec::new();
    for (r, (o, w)) in ours.chunks_exact(k).zip(want.chunks_exact(k)).enumerate() {
        let (a, b) = (first_max(o), first_max(w));
        if a == b {
            continue;
        }
        if (o[a] - o[b]).abs() <= 2.0 * tol && (w[a] - w[b]).abs() <= 2.0 * tol {
            ties += 1;
        } else {
            bad.push(format!(
                "row {r}: argmax {a} ({:.6} vs {:.6}) where expected {b} ({:.6} vs {:.6})",
                o[a], o[b], w[b], w[a]
            ));
        }
    }
    if bad.is_empty() {
        Ok(ties)
    } else {
        Err(bad.join("; "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(class: i64, x: f64, score: f64) -> Detection {
        Detection::new(class, [x, 10.0, x + 20.0, 30.0], score, 1e-3, 1e-4)
    }

    fn rules() -> Rules {
        Rules::default()
    }

    #[test]
    fn identical_sets_match() {
        let a = vec![det(1, 0.0, 0.9), det(2, 50.0, 0.5)];
        let r = compare(&a, &a, &rules());
        assert!(r.ok(), "{}", r.summary());
        assert_eq!(r.matched, vec![(0, 0), (1, 1)]);
    }

    #[test]
    fn a_value_beyond_tolerance_fails() {
        let a = vec![det(1, 0.0, 0.9)];
        let mut b = a.clone();
        b[0].bbox[2] += 0.01;
        let r = compare(&a, &b, &rules());
        assert!(!r.ok());
        assert_eq!(r.failures.len(), 2, "{:?}", r.failures);
    }

    #[test]
    fn near_tied_swap_is_accepted_and_a_real_swap_is_not() {
        let a = vec![det(1, 0.0, 0.5), det(2, 50.0, 0.5 - 1e-5)];
        let b = vec![a[1].clone(), a[0].clone()];
        let r = compare(&a, &b, &rules());
        assert!(r.ok(), "{}", r.summary());
        assert_eq!(r.near_tied_swaps, 1);
        let a = vec![det(1, 0.0, 0.9), det(2, 50.0, 0.5)];
        let b = vec![a[1].clone(), a[0].clone()];
        assert!(!compare(&a, &b, &rules()).ok());
        let unordered = Rules {
            ordered: false,
            ..rules()
        };
        assert!(compare(&a, &b, &unordered).ok());
    }

    #[test]
    fn entry_at_the_score_threshold_may_be_missing() {
        let a = vec![det(1, 0.0, 0.9), det(2, 50.0, 0.010_000_5)];
        let r = compare(&a, &a[..1], &rules());
        assert!(r.ok(), "{}", r.summary());
        assert_eq!(r.one_sided, vec![(Side::Ours, 1, Tie::ScoreThreshold)]);
        let a = vec![det(1, 0.0, 0.9), det(2, 50.0, 0.02)];
        assert!(!compare(&a, &a[..1], &rules()).ok());
    }

    #[test]
    fn nms_near_ties() {
        // Two same-class boxes with IoU 0.8 and near-tied scores: either one survives NMS.
        let x = det(3, 0.0, 0.6);
        let y = det(3, 2.2, 0.6 - 1e-5);
        let r = compare(std::slice::from_ref(&x), std::slice::from_ref(&y), &rules());
        assert!(r.ok(), "{}", r.summary());
        assert_eq!(r.one_sided.len(), 2);
        // The same with scores far apart: a real difference.
        let y = det(3, 2.2, 0.4);
        assert!(!compare(std::slice::from_ref(&x), &[y], &rules()).ok());
        // IoU at the threshold: one run suppresses the lower box, the other keeps it.
        let hi = det(4, 0.0, 0.9);
        let w = 20.0 * (1.0 - 0.65) / (1.0 + 0.65); // shift giving IoU = 0.65 exactly
        let lo = det(4, w, 0.3);
        let iou = iou_xyxy(hi.xyxy(), lo.xyxy());
        assert!((iou - 0.65).abs() < 1e-9, "{iou}");
        let r = compare(&[hi.clone(), lo], std::slice::from_ref(&hi), &rules());
        assert!(r.ok(), "{}", r.summary());
        // Clearly above the threshold, the lower box cannot be present on one side only.
        let lo = det(4, 1.0, 0.3);
        assert!(!compare(&[hi.clone(), lo], &[hi], &rules()).ok());
        // Another class never suppresses under class-aware NMS.
        let r = compare(&[x], &[det(5, 2.2, 0.6 - 1e-5)], &rules());
        assert!(!r.ok());
    }

    #[test]
    fn class_ties_are_bounded() {
        let a = vec![det(6, 0.0, 0.7), det(1, 50.0, 0.5)];
        let mut b = a.clone();
        b[0].class = 4;
        let r = compare(&a, &b, &rules());
        assert!(r.ok(), "{}", r.summary());
        assert_eq!(r.class_ties, vec![(0, 0)]);
        b[1].class = 2;
        let strict = Rules {
            max_ties: 1,
            max_tie_share: 0.0,
            ..rules()
        };
        assert!(compare(&a, &b, &rules()).ok());
        assert!(!compare(&a, &b, &strict).ok());
        // Every class shifted: a systematic error, not ties.
        let a: Vec<Detection> = (0..20).map(|k| det(k, 30.0 * k as f64, 0.9)).collect();
        let b: Vec<Detection> = a
            .iter()
            .map(|d| Detection {
                class: d.class + 1,
                ..d.clone()
            })
            .collect();
        assert!(!compare(&a, &b, &rules()).ok());
    }

    #[test]
    fn argmax_agrees_or_is_near_tied() {
        let want = [0.1, 0.5, 0.4, 0.9, 0.05, 0.05];
        assert_eq!(argmax_agreement(&want, &want, 3, 1e-5), Ok(0));
        // Row 0 near-tied (0.5 vs 0.5 + 1e-6): either argmax.
        let a = [0.1, 0.5, 0.5 + 1e-6, 0.9, 0.05, 0.05];
        let b = [0.1, 0.5 + 1e-6, 0.5, 0.9, 0.05, 0.05];
        assert_eq!(argmax_agreement(&a, &b, 3, 1e-5), Ok(1));
        // A clear difference fails and names the row.
        let c = [0.1, 0.4, 0.5, 0.9, 0.05, 0.05];
        let e = argmax_agreement(&c, &want, 3, 1e-5).expect_err("differs");
        assert!(e.starts_with("row 0"), "{e}");
        assert!(argmax_agreement(&want[..3], &want, 3, 1e-5).is_err());
    }

    #[test]
    fn missing_and_extra_entries_fail() {
        let a = vec![det(1, 0.0, 0.9), det(2, 50.0, 0.5)];
        assert!(!compare(&a, &a[..1], &rules()).ok());
        assert!(!compare(&a[..1], &a, &rules()).ok());
        let mut nan = a.clone();
        nan[0].score = f64::NAN;
        assert!(!compare(&nan, &a, &rules()).ok());
    }
}
