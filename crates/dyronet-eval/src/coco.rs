//! COCO bbox evaluation, identical to pycocotools' `COCOeval` (SPEC §6.1).
//!
//! [`CocoIndex`] is the prepared ground truth (built once, reusable across many result sets, which
//! is what streaming sweeps need). [`CocoIndex::evaluate`] runs `evaluate()` + `accumulate()` and
//! returns the `precision` / `recall` arrays; [`crate::summary`] turns them into the 12 stats.
//!
//! The algorithm is pycocotools' own, reorganised for speed without changing any arithmetic:
//! detections are grouped per (category, image) with a stable counting sort, matched with one bit
//! per IoU threshold, and the accumulation sorts each category once (the order restricted to the
//! top-m of each image is the order of the top-m subset, because the sort key is a total order).

use std::collections::HashMap;

use dyronet_data::{CocoGt, Detection};
use dyronet_geom::{coco_iou, Ltwh};
use rayon::prelude::*;
use serde::Serialize;

use crate::params::Params;
use crate::EvalError;

/// `np.spacing(1)`.
const EPS: f64 = f64::EPSILON;

#[derive(Debug, Clone, Copy)]
struct GtBox {
    bbox: Ltwh,
    /// The annotation's `area` field (used for the area ranges).
    area: f64,
    crowd: bool,
    id: i64,
}

/// Prepared ground truth: GT grouped per (category, image) in file order, images and categories
/// sorted by id as `COCOeval` sorts `imgIds` and `catIds`.
#[derive(Debug, Clone)]
pub struct CocoIndex {
    params: Params,
    img_ids: Vec<i64>,
    img_pos: HashMap<i64, usize>,
    cat_ids: Vec<i64>,
    cat_pos: HashMap<i64, usize>,
    /// Offsets into `gts` for key `k * n_img + i`.
    gt_start: Vec<usize>,
    gts: Vec<GtBox>,
    /// Non-ignored GT count per (category, area range): `npig` of `accumulate`.
    npig: Vec<usize>,
}

/// `precision` (T×R×K×A×M) and `recall` (T×K×A×M) exactly as `COCOeval.eval` holds them, in
/// numpy C order, with −1 where a cell is undefined.
#[derive(Debug, Clone, Serialize)]
pub struct CocoEvaluation {
    pub params: Params,
    pub cat_ids: Vec<i64>,
    pub num_images: usize,
    /// Detections that took part (after dropping those of undeclared categories / images).
    pub num_detections: usize,
    #[serde(skip)]
    pub precision: Vec<f64>,
    #[serde(skip)]
    pub recall: Vec<f64>,
}

impl CocoEvaluation {
    pub fn dims(&self) -> (usize, usize, usize, usize, usize) {
        let p = &self.params;
        (
            p.iou_thrs.len(),
            p.rec_thrs.len(),
            self.cat_ids.len(),
            p.area_rngs.len(),
            p.max_dets.len(),
        )
    }

    #[inline]
    pub fn precision_at(&self, t: usize, r: usize, k: usize, a: usize, m: usize) -> f64 {
        let (_, nr, nk, na, nm) = self.dims();
        self.precision[(((t * nr + r) * nk + k) * na + a) * nm + m]
    }

    #[inline]
    pub fn recall_at(&self, t: usize, k: usize, a: usize, m: usize) -> f64 {
        let (_, _, nk, na, nm) = self.dims();
        self.recall[((t * nk + k) * na + a) * nm + m]
    }
}

impl CocoIndex {
    /// Prepare `gt` (already validated by [`CocoGt::validate`]) with the default parameters.
    pub fn new(gt: &CocoGt) -> Result<Self, EvalError> {
        Self::with_params(gt, Params::default())
    }

    pub fn with_params(gt: &CocoGt, params: Params) -> Result<Self, EvalError> {
        params.check().map_err(EvalError::Params)?;
        let mut img_ids: Vec<i64> = gt.images.iter().map(|i| i.id).collect();
        img_ids.sort_unstable();
        img_ids.dedup();
        let mut cat_ids: Vec<i64> = gt.categories.iter().map(|c| c.id).collect();
        cat_ids.sort_unstable();
        cat_ids.dedup();
        let img_pos: HashMap<i64, usize> =
            img_ids.iter().enumerate().map(|(i, &id)| (id, i)).collect();
        let cat_pos: HashMap<i64, usize> =
            cat_ids.iter().enumerate().map(|(i, &id)| (id, i)).collect();
        let n_img = img_ids.len();
        let n_keys = cat_ids.len() * n_img;

        // Stable counting sort of the annotations by (category, image): file order within a key.
        let mut keys = Vec::with_capacity(gt.annotations.len());
        for (j, a) in gt.annotations.iter().enumerate() {
            let (Some(&i), Some(&k)) = (img_pos.get(&a.image_id), cat_pos.get(&a.category_id))
            else {
                return Err(EvalError::Invalid(format!(
                    "annotations[{j}] (id {}) refers to an undeclared image or category",
                    a.id
                )));
            };
            keys.push(k * n_img + i);
        }
        let mut gt_start = vec![0usize; n_keys + 1];
        for &key in &keys {
            gt_start[key + 1] += 1;
        }
        for x in 0..n_keys {
            gt_start[x + 1] += gt_start[x];
        }
        let mut fill = gt_start.clone();
        let placeholder = GtBox {
            bbox: Ltwh::default(),
            area: 0.0,
            crowd: false,
            id: 0,
        };
        let mut gts = vec![placeholder; keys.len()];
        for (a, &key) in gt.annotations.iter().zip(&keys) {
            let area = a
                .area
                .ok_or_else(|| EvalError::Invalid(format!("annotation id {} has no area", a.id)))?;
            gts[fill[key]] = GtBox {
                bbox: Ltwh::from_array(a.bbox),
                area,
                crowd: a.iscrowd,
                id: a.id,
            };
            fill[key] += 1;
        }
        let n_area = params.area_rngs.len();
        let mut npig = vec![0usize; cat_ids.len() * n_area];
        for k in 0..cat_ids.len() {
            for g in &gts[gt_start[k * n_img]..gt_start[(k + 1) * n_img]] {
                for (a, rng) in params.area_rngs.iter().enumerate() {
                    // `ignore` := iscrowd (COCOeval._prepare overwrites any `ignore` field).
                    if !g.crowd && !rng.excludes(g.area) {
                        npig[k * n_area + a] += 1;
                    }
                }
            }
        }
        Ok(Self {
            params,
            img_ids,
            img_pos,
            cat_ids,
            cat_pos,
            gt_start,
            gts,
            npig,
        })
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    pub fn cat_ids(&self) -> &[i64] {
        &self.cat_ids
    }

    pub fn num_images(&self) -> usize {
        self.img_ids.len()
    }

    /// Whether `image_id` is a ground-truth image.
    pub fn has_image(&self, image_id: i64) -> bool {
        self.img_pos.contains_key(&image_id)
    }

    /// `evaluate()` + `accumulate()`. Detections whose image or category is not in the ground truth
    /// are dropped, as pycocotools' prepare step drops unknown categories (validate first with
    /// [`dyronet_data::coco::check_detections`] to turn them into errors). An empty list is
    /// evaluated as "no detections" (SPEC §6.1 project decision; pycocotools raises).
    pub fn evaluate(&self, dets: &[Detection]) -> CocoEvaluation {
        self.evaluate_with(dets, DetArea::F64)
    }

    /// [`Self::evaluate`] with a choice of how a detection's area (for the area ranges) is formed.
    pub fn evaluate_with(&self, dets: &[Detection], det_area: DetArea) -> CocoEvaluation {
        self.evaluate_images(dets, det_area).accumulate()
    }

    /// The position of `image_id` in the index's image order (ids sorted, as `COCOeval` sorts
    /// `imgIds`): where [`ImageEvaluation::accumulate_multiset`] reads its count.
    pub fn image_position(&self, image_id: i64) -> Option<usize> {
        self.img_pos.get(&image_id).copied()
    }

    /// The image ids in the index's image order (sorted).
    pub fn image_ids(&self) -> &[i64] {
        &self.img_ids
    }

    /// pycocotools' `evaluate()` alone: every (image, category, area range) matched at every IoU
    /// threshold. Nothing in it depends on other images, so the result can be accumulated over any
    /// multiset of the images ([`ImageEvaluation::accumulate_multiset`]) without matching again.
    /// Detections are filtered as [`Self::evaluate`] filters them.
    pub fn evaluate_images(&self, dets: &[Detection], det_area: DetArea) -> ImageEvaluation {
        let n_img = self.img_ids.len();
        let n_cat = self.cat_ids.len();

        // Group the detections per (category, image), stable in file order.
        let mut det_key: Vec<u32> = Vec::with_capacity(dets.len());
        let mut det_start = vec![0u32; n_cat * n_img + 1];
        for d in dets {
            let key = match (
                self.img_pos.get(&d.image_id),
                self.cat_pos.get(&d.category_id),
            ) {
                (Some(&i), Some(&k)) => (k * n_img + i) as u32,
                _ => u32::MAX,
            };
            if key != u32::MAX {
                det_start[key as usize + 1] += 1;
            }
            det_key.push(key);
        }
        for x in 0..n_cat * n_img {
            det_start[x + 1] += det_start[x];
        }
        let num_detections = det_start[n_cat * n_img] as usize;
        let mut order = vec![0u32; num_detections];
        {
            let mut fill = det_start.clone();
            for (j, &key) in det_key.iter().enumerate() {
                if key != u32::MAX {
                    order[fill[key as usize] as usize] = j as u32;
                    fill[key as usize] += 1;
                }
            }
        }
        drop(det_key);

        let cats: Vec<CategoryImages> = (0..n_cat)
            .into_par_iter()
            .map(|k| {
                let lo = det_start[k * n_img] as usize;
                let hi = det_start[(k + 1) * n_img] as usize;
                self.evaluate_category(
                    k,
                    dets,
                    &order[lo..hi],
                    &det_start[k * n_img..=(k + 1) * n_img],
                    det_area,
                )
            })
            .collect();
        ImageEvaluation {
            params: self.params.clone(),
            cat_ids: self.cat_ids.clone(),
            num_images: n_img,
            num_detections,
            cats,
        }
    }

    /// Matching for category `k`, every image. `order` lists the category's detections grouped by
    /// image (file order within an image); `starts` are the category's per-image offsets into the
    /// global grouping (`starts[0]` is where `order` begins).
    fn evaluate_category(
        &self,
        k: usize,
        dets: &[Detection],
        order: &[u32],
        starts: &[u32],
        det_area: DetArea,
    ) -> CategoryImages {
        let n_img = self.img_ids.len();
        let base = starts[0] as usize;
        let max_det = self.params.max_det();
        let p = &self.params;
        let (nt, na) = (p.iou_thrs.len(), p.area_rngs.len());
        let full = all_thresholds(nt);

        // Per kept detection slot (image order, then score order within the image).
        let mut slot_score: Vec<f64> = Vec::with_capacity(order.len());
        let mut slot_rank: Vec<u32> = Vec::with_capacity(order.len());
        let mut slot_img: Vec<u32> = Vec::with_capacity(order.len());
        // Per area range, per slot: (true-positive bits, ignored bits), one bit per IoU threshold.
        let mut masks: Vec<Vec<(u16, u16)>> = vec![Vec::with_capacity(order.len()); na];
        // Per area range: (image position, non-ignored GT count) of the images with any.
        let mut npig_img: Vec<Vec<(u32, u32)>> = vec![Vec::new(); na];

        let mut sorted: Vec<u32> = Vec::new();
        let mut ious: Vec<f64> = Vec::new();
        let mut gt_ig: Vec<bool> = Vec::new();
        let mut gt_order: Vec<usize> = Vec::new();
        let mut gt_used: Vec<bool> = Vec::new();
        let mut row_max: Vec<f64> = Vec::new();
        let mut tp_bits: Vec<u16> = Vec::new();
        let mut ig_bits: Vec<u16> = Vec::new();
        // Matching thresholds, pycocotools: `iou = min([t, 1 - 1e-10])`.
        let thr: Vec<f64> = p.iou_thrs.iter().map(|&t| t.min(1.0 - 1e-10)).collect();

        for i in 0..n_img {
            let g = &self.gts[self.gt_start[k * n_img + i]..self.gt_start[k * n_img + i + 1]];
            let d_lo = starts[i] as usize - base;
            let d_hi = starts[i + 1] as usize - base;
            if g.is_empty() && d_lo == d_hi {
                continue;
            }
            for (a, rng) in p.area_rngs.iter().enumerate() {
                let n = g
                    .iter()
                    .filter(|gb| !gb.crowd && !rng.excludes(gb.area))
                    .count();
                if n > 0 {
                    npig_img[a].push((i as u32, n as u32));
                }
            }
            // computeIoU: stable sort by descending score, keep the first maxDets[-1].
            sorted.clear();
            sorted.extend_from_slice(&order[d_lo..d_hi]);
            sorted.sort_by(|&a, &b| desc(dets[a as usize].score, dets[b as usize].score));
            sorted.truncate(max_det);
            let nd = sorted.len();
            let ng = g.len();
            ious.clear();
            row_max.clear();
            for &di in &sorted {
                let db = dets[di as usize].ltwh();
                let mut mx = 0.0f64;
                ious.extend(g.iter().map(|gb| {
                    let v = coco_iou(db, gb.bbox, gb.crowd);
                    mx = mx.max(v);
                    v
                }));
                row_max.push(mx);
            }
            // A detection whose best IoU is below a threshold matches nothing at it (every GT fails
            // `iou >= best`), so it cannot consume a GT either: skip it there.
            let any_match = row_max.iter().any(|&m| m >= thr[0]);
            for (rank, &di) in sorted.iter().enumerate() {
                slot_score.push(dets[di as usize].score);
                slot_rank.push(rank as u32);
                slot_img.push(i as u32);
            }
            for (a, rng) in p.area_rngs.iter().enumerate() {
                // evaluateImg: `_ignore` = ignore (= iscrowd) or area outside the range; GTs
                // stable-sorted so that non-ignored come first.
                gt_ig.clear();
                gt_ig.extend(g.iter().map(|gb| gb.crowd || rng.excludes(gb.area)));
                gt_order.clear();
                gt_order.extend((0..ng).filter(|&j| !gt_ig[j]));
                gt_order.extend((0..ng).filter(|&j| gt_ig[j]));
                let out = &mut masks[a];
                tp_bits.clear();
                tp_bits.resize(nd, 0);
                ig_bits.clear();
                ig_bits.resize(nd, 0);
                if any_match {
                    for (t, &t_iou) in thr.iter().enumerate() {
                        gt_used.clear();
                        gt_used.resize(ng, false);
                        for d in 0..nd {
                            if row_max[d] < t_iou {
                                continue;
                            }
                            let row = &ious[d * ng..(d + 1) * ng];
                            let mut best = t_iou;
                            let mut m: Option<usize> = None;
                            for &gj in &gt_order {
                                if gt_used[gj] && !g[gj].crowd {
                                    continue;
                                }
                                if let Some(mj) = m {
                                    if !gt_ig[mj] && gt_ig[gj] {
                                        break;
                                    }
                                }
                                if row[gj] < best {
                                    continue;
                                }
                                best = row[gj];
                                m = Some(gj);
                            }
                            if let Some(mj) = m {
                                gt_used[mj] = true;
                                if gt_ig[mj] {
                                    ig_bits[d] |= 1 << t;
                                }
                                // dtMatches holds the GT's id; id 0 reads as "unmatched" (quirk).
                                if g[mj].id != 0 {
                                    tp_bits[d] |= 1 << t;
                                }
                            }
                        }
                    }
                }
                for (d, &di) in sorted.iter().enumerate() {
                    let det_out = rng.excludes(det_area.of(&dets[di as usize]));
                    let mut ig = ig_bits[d];
                    if det_out {
                        // dtIg |= (dtm == 0) & outside-range
                        ig |= !tp_bits[d] & full;
                    }
                    let tp = tp_bits[d] & !ig;
                    out.push((tp, ig));
                }
            }
        }

        // accumulate's order: one stable order per category (score descending, then concatenation
        // order, i.e. image order, then rank within the image).
        let mut by_score: Vec<(f64, u32)> = slot_score
            .iter()
            .enumerate()
            .map(|(j, &sc)| (sc, j as u32))
            .collect();
        by_score.sort_unstable_by(|a, b| desc(a.0, b.0).then(a.1.cmp(&b.1)));

        // Gather once into accumulation order, per area range. A detection ignored at every
        // threshold changes no count (it is neither a TP nor an FP anywhere) and is left out.
        // So are the detections after the last true positive (and its tie group): no multiset
        // of the images has a true positive there, and false positives after the last true
        // positive change neither the recall nor the precision envelope at any true positive.
        let entries: Vec<Vec<Entry>> = masks
            .iter()
            .map(|ma| {
                let mut out: Vec<Entry> = Vec::with_capacity(by_score.len());
                let mut prev: Option<(f64, u32)> = None;
                for &(sc, s) in &by_score {
                    let (tp, ig) = ma[s as usize];
                    if tp == 0 && ig == full {
                        continue;
                    }
                    let img = slot_img[s as usize];
                    if let (Some((ps, pi)), Some(last)) = (prev, out.last_mut()) {
                        if pi == img && desc(ps, sc) == std::cmp::Ordering::Equal {
                            last.rank_tie |= TIE_NEXT;
                        }
                    }
                    debug_assert!(slot_rank[s as usize] < TIE_NEXT);
                    out.push(Entry {
                        img,
                        rank_tie: slot_rank[s as usize],
                        tp,
                        ig,
                    });
                    prev = Some((sc, img));
                }
                let mut end = out.iter().rposition(|e| e.tp != 0).map_or(0, |j| j + 1);
                while end > 0 && end < out.len() && out[end - 1].tie_next() {
                    end += 1;
                }
                out.truncate(end);
                out.shrink_to_fit();
                out
            })
            .collect();
        let npig = (0..na).map(|a| self.npig[k * na + a] as u64).collect();
        CategoryImages {
            entries,
            npig_img,
            npig,
        }
    }
}

/// The bits of the first `nt` IoU thresholds.
#[inline]
fn all_thresholds(nt: usize) -> u16 {
    ((1u32 << nt) - 1) as u16
}

/// Marks an [`Entry`] whose successor in the same list is a detection of the same image with the
/// same score (a tie within one image, which a duplicated image interleaves: see
/// [`ImageEvaluation::accumulate_multiset`]).
const TIE_NEXT: u32 = 1 << 31;

/// One detection slot of one (category, area range), in accumulation order.
#[derive(Debug, Clone, Copy)]
struct Entry {
    /// Image position (index order).
    img: u32,
    /// Rank within its (image, category) in score order (for the maxDets cut), | [`TIE_NEXT`].
    rank_tie: u32,
    /// True-positive and ignored bits, one per IoU threshold.
    tp: u16,
    ig: u16,
}

impl Entry {
    #[inline]
    fn rank(self) -> usize {
        (self.rank_tie & !TIE_NEXT) as usize
    }

    #[inline]
    fn tie_next(self) -> bool {
        self.rank_tie & TIE_NEXT != 0
    }
}

/// The per-image evaluation of one category.
#[derive(Debug, Clone)]
struct CategoryImages {
    /// Per area range: the detections in full-data accumulation order (score descending, then
    /// image order, then rank), those ignored at every threshold and those after the last true
    /// positive (and its tie group) left out.
    entries: Vec<Vec<Entry>>,
    /// Per area range: (image position, non-ignored GT count) of the images with any.
    npig_img: Vec<Vec<(u32, u32)>>,
    /// Per area range: the non-ignored GT count of all images.
    npig: Vec<u64>,
}

/// pycocotools' `evaluate()` of one result set against a [`CocoIndex`]: per image, category and
/// area range the true-positive / ignored flags of every kept detection at every IoU threshold
/// (`evalImgs`), held in accumulation order. [`Self::accumulate`] is `accumulate()` over all
/// images; [`Self::accumulate_multiset`] accumulates over any multiset of them (bootstrap
/// replicates, subsets) without matching again.
#[derive(Debug, Clone)]
pub struct ImageEvaluation {
    params: Params,
    cat_ids: Vec<i64>,
    num_images: usize,
    num_detections: usize,
    cats: Vec<CategoryImages>,
}

/// Reused buffers of the accumulation.
#[derive(Debug, Default)]
pub(crate) struct Scratch {
    /// Per IoU threshold: the false-positive count at each true positive, in order.
    events: Vec<Vec<u64>>,
    group: Vec<(u16, u16)>,
    precision: Vec<f64>,
    recall: Vec<f64>,
}

impl ImageEvaluation {
    pub fn params(&self) -> &Params {
        &self.params
    }

    pub fn cat_ids(&self) -> &[i64] {
        &self.cat_ids
    }

    /// The images of the index, in its order (sorted ids): the length of a multiset's counts.
    pub fn num_images(&self) -> usize {
        self.num_images
    }

    /// Detections that took part (see [`CocoEvaluation::num_detections`]).
    pub fn num_detections(&self) -> usize {
        self.num_detections
    }

    /// pycocotools' `accumulate()` over every image once: exactly [`CocoIndex::evaluate_with`].
    pub fn accumulate(&self) -> CocoEvaluation {
        self.accumulate_impl(None, None, None)
    }

    /// `accumulate()` over the multiset of images in which image position `i` (the index's order,
    /// [`CocoIndex::image_position`]) appears `counts[i]` times: what pycocotools gives on an
    /// annotation file (and results) where every image is copied `counts[i]` times under new ids
    /// that sort as (position, copy), i.e. the copies of an image follow it. An image counted 0
    /// times takes no part (pycocotools with `params.imgIds` set to the others); all counts 1 is
    /// [`Self::accumulate`], bit for bit.
    ///
    /// The order rule matters only for detections with equal scores: accumulation sorts by score
    /// (stable) over the concatenation of the images, so equal scores are taken image by image in
    /// position order, copy by copy, and in rank order within a copy (a tie inside one image is
    /// interleaved across its copies: `a b a b`, not `a a b b`). A GT whose annotation id is 0
    /// never counts as matched (pycocotools' quirk), in every copy.
    ///
    /// `num_detections` of the result is that of the whole result set (not weighted).
    pub fn accumulate_multiset(&self, counts: &[u32]) -> Result<CocoEvaluation, EvalError> {
        self.check_counts(counts)?;
        Ok(self.accumulate_impl(Some(counts), None, None))
    }

    pub(crate) fn check_counts(&self, counts: &[u32]) -> Result<(), EvalError> {
        if counts.len() != self.num_images {
            return Err(EvalError::Invalid(format!(
                "a multiset of images needs one count per image of the index ({}), got {}",
                self.num_images,
                counts.len()
            )));
        }
        Ok(())
    }

    /// The accumulation; `counts` already checked. Without `scratch` the cells run on rayon; with
    /// it, one after the other in this thread (callers that parallelise over replicates). With
    /// `only_max_det`, only the cells of that maxDets value are computed (the others stay −1:
    /// the AP stats at maxDets 100 need no other).
    pub(crate) fn accumulate_impl(
        &self,
        counts: Option<&[u32]>,
        scratch: Option<&mut Scratch>,
        only_max_det: Option<usize>,
    ) -> CocoEvaluation {
        let p = &self.params;
        let n_cat = self.cat_ids.len();
        let (nt, nr, na, nm) = (
            p.iou_thrs.len(),
            p.rec_thrs.len(),
            p.area_rngs.len(),
            p.max_dets.len(),
        );
        let mut precision = vec![-1.0; nt * nr * n_cat * na * nm];
        let mut recall = vec![-1.0; nt * n_cat * na * nm];
        let mut put = |k: usize, a: usize, m: usize, prec: &[f64], rec: &[f64]| {
            for t in 0..nt {
                recall[((t * n_cat + k) * na + a) * nm + m] = rec[t];
                for r in 0..nr {
                    precision[(((t * nr + r) * n_cat + k) * na + a) * nm + m] = prec[t * nr + r];
                }
            }
        };
        let n_cells = n_cat * na * nm;
        let wanted = |m: usize| only_max_det.is_none_or(|md| p.max_dets[m] == md);
        if let Some(s) = scratch {
            for c in 0..n_cells {
                let (k, a, m) = (c / (na * nm), (c / nm) % na, c % nm);
                if wanted(m) && self.cell(k, a, m, counts, s) {
                    put(k, a, m, &s.precision, &s.recall);
                }
            }
        } else {
            let cells: Vec<Option<Cell>> = (0..n_cells)
                .into_par_iter()
                .map_init(Scratch::default, |s, c| {
                    let (k, a, m) = (c / (na * nm), (c / nm) % na, c % nm);
                    (wanted(m) && self.cell(k, a, m, counts, s)).then(|| Cell {
                        precision: s.precision.clone(),
                        recall: s.recall.clone(),
                    })
                })
                .collect();
            for (c, cell) in cells.iter().enumerate() {
                if let Some(cell) = cell {
                    put(
                        c / (na * nm),
                        (c / nm) % na,
                        c % nm,
                        &cell.precision,
                        &cell.recall,
                    );
                }
            }
        }
        CocoEvaluation {
            params: self.params.clone(),
            cat_ids: self.cat_ids.clone(),
            num_images: self.num_images,
            num_detections: self.num_detections,
            precision,
            recall,
        }
    }

    /// One (category, area, maxDet) cell into `s.precision` / `s.recall`; false where it is
    /// undefined (no non-ignored GT in the multiset: the cell stays −1).
    fn cell(&self, k: usize, a: usize, m: usize, counts: Option<&[u32]>, s: &mut Scratch) -> bool {
        let cat = &self.cats[k];
        let npig = match counts {
            None => cat.npig[a],
            Some(c) => cat.npig_img[a]
                .iter()
                .map(|&(i, n)| u64::from(c[i as usize]) * u64::from(n))
                .sum(),
        };
        if npig == 0 {
            return false;
        }
        let p = &self.params;
        let (nt, nr) = (p.iou_thrs.len(), p.rec_thrs.len());
        s.precision.clear();
        s.precision.resize(nt * nr, 0.0);
        s.recall.clear();
        s.recall.resize(nt, 0.0);
        let (entries, md) = (&cat.entries[a], p.max_dets[m]);
        match counts {
            None => accumulate_cell(entries, |_| 1, md, npig, &p.rec_thrs, nt, s),
            Some(c) => accumulate_cell(entries, |i| c[i], md, npig, &p.rec_thrs, nt, s),
        }
        true
    }
}

/// One (category, area, maxDet) cell of `accumulate`, for every IoU threshold at once: fills
/// `s.recall` (T) and `s.precision` (T×R, pre-zeroed).
///
/// `entries` are the detections in full-data accumulation order; those of rank `>= max_det`
/// within their image are skipped, and an entry of image `i` stands for `weight(i)` copies,
/// taken in the order [`ImageEvaluation::accumulate_multiset`] states.
/// pycocotools builds `rc = cumTP / npig` and `pr = cumTP / (cumFP + cumTP + eps)`, makes `pr`
/// non-increasing from the right and reads it at the first index whose `rc` reaches each recall
/// threshold. Equivalently, and in one pass: `rc` only rises at true positives and `pr` only falls
/// after a false positive, so the envelope at a true positive is the maximum `pr` over the true
/// positives from there on, and each recall threshold in `(rc_prev, rc]` of a true positive reads
/// that envelope. Ignored detections repeat the previous `(rc, pr)` and change nothing. Every `rc`
/// and `pr` comes from the same integer counts through the same float operations, so the values
/// are pycocotools' bit for bit (the property tests compare against [`crate::reference`]).
fn accumulate_cell(
    entries: &[Entry],
    weight: impl Fn(usize) -> u32,
    max_det: usize,
    npig: u64,
    rec_thrs: &[f64],
    nt: usize,
    s: &mut Scratch,
) {
    let nr = rec_thrs.len();
    let full = all_thresholds(nt);
    s.events.resize_with(nt, Vec::new);
    for ev in &mut s.events {
        ev.clear();
    }
    let events = &mut s.events;
    let mut fp = FpCounts::default();
    // `fp.all` of the loop, in a register.
    let mut fp_all = 0u64;
    let mut j = 0;
    while j < entries.len() {
        let e = entries[j];
        let w = weight(e.img as usize);
        if e.tie_next() && w > 1 {
            // A tie group of one image with copies: copy by copy, rank order within a copy.
            let start = j;
            while entries[j].tie_next() {
                j += 1;
            }
            j += 1;
            s.group.clear();
            s.group.extend(
                entries[start..j]
                    .iter()
                    .filter(|x| x.rank() < max_det)
                    .map(|x| (x.tp, x.ig)),
            );
            fp.all = fp_all;
            for _ in 0..w {
                for &(tpm, igm) in &s.group {
                    fp.take(tpm, igm, 1, full, events);
                }
            }
            fp_all = fp.all;
            continue;
        }
        j += 1;
        // Branch-free for the common entries: a false positive at every threshold (weight 0
        // for an image not drawn or a rank past the cut).
        let w = if e.rank() < max_det { u64::from(w) } else { 0 };
        if e.tp | e.ig == 0 {
            fp_all += w;
        } else if w != 0 {
            fp.all = fp_all;
            fp.take(e.tp, e.ig, w, full, events);
            fp_all = fp.all;
        }
    }
    let npig_f = npig as f64;
    for (t, ev) in events.iter().enumerate().take(nt) {
        let prec = &mut s.precision[t * nr..(t + 1) * nr];
        if ev.is_empty() && fp_all + fp.part[t] == 0 {
            s.recall[t] = 0.0;
            continue;
        }
        let rc_last = ev.len() as f64 / npig_f;
        s.recall[t] = rc_last;
        let mut j = rec_thrs.partition_point(|&r| r <= rc_last);
        let mut env = 0.0f64;
        for e in (1..=ev.len()).rev() {
            if j == 0 {
                break;
            }
            let tpf = e as f64;
            let pr = tpf / ((ev[e - 1] as f64 + tpf) + EPS);
            if pr > env {
                env = pr;
            }
            let rc_prev = (e - 1) as f64 / npig_f;
            while j > 0 && rec_thrs[j - 1] > rc_prev {
                prec[j - 1] = env;
                j -= 1;
            }
        }
        // Thresholds at or below the recall before the first true positive (r = 0) read index 0,
        // whose envelope is the global maximum.
        while j > 0 {
            prec[j - 1] = env;
            j -= 1;
        }
    }
}

/// The false-positive counts of an accumulation: at every threshold so far (the common
/// low-score case), and per threshold those of the detections that are false positives at some
/// thresholds only.
#[derive(Debug, Default)]
struct FpCounts {
    all: u64,
    part: [u64; 16],
}

impl FpCounts {
    /// Take `w` consecutive copies of a detection with TP bits `tpm` and ignored bits `igm`: count
    /// its false positives, and at each threshold where it is a true positive record the
    /// false-positive count once per copy.
    #[inline]
    fn take(&mut self, tpm: u16, igm: u16, w: u64, full: u16, events: &mut [Vec<u64>]) {
        let fpm = !tpm & !igm & full;
        if fpm == full {
            self.all += w;
            return;
        }
        let mut b = fpm;
        while b != 0 {
            let t = b.trailing_zeros() as usize;
            b &= b - 1;
            self.part[t] += w;
        }
        let mut b = tpm & full;
        while b != 0 {
            let t = b.trailing_zeros() as usize;
            b &= b - 1;
            let c = self.all + self.part[t];
            events[t].extend(std::iter::repeat_n(c, w as usize));
        }
    }
}

/// How a detection's area is computed for the area-range test.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DetArea {
    /// `w * h` in f64: pycocotools' `loadRes` on a JSON results list.
    #[default]
    F64,
    /// `w * h` rounded to f32: what `loadRes` computes when the sAP evaluators hand it float32
    /// numpy boxes (`ann['area'] = bb[2] * bb[3]` on a float32 array).
    F32,
}

impl DetArea {
    #[inline]
    #[allow(clippy::cast_possible_truncation)]
    pub fn of(self, d: &Detection) -> f64 {
        match self {
            Self::F64 => d.bbox[2] * d.bbox[3],
            Self::F32 => f64::from(d.bbox[2] as f32 * d.bbox[3] as f32),
        }
    }
}

/// Descending order as numpy's `argsort(-score)` sees it: `-0.0 == 0.0`, scores are finite.
#[inline]
fn desc(a: f64, b: f64) -> std::cmp::Ordering {
    b.partial_cmp(&a).unwrap_or(std::cmp::Ordering::Equal)
}

#[derive(Debug, Clone)]
struct Cell {
    /// T×R
    precision: Vec<f64>,
    /// T
    recall: Vec<f64>,
}
