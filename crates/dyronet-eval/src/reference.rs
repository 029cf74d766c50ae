//! A plain transliteration of pycocotools' `COCOeval.evaluate()` / `accumulate()` (bbox), kept as
//! close to the Python as Rust allows: per (image, category, area) records, a full concatenation and
//! stable sort per (category, area, maxDet), per-threshold loops. It is slow and exists to test
//! [`crate::coco::CocoIndex::evaluate`] against on random inputs.

use std::collections::HashMap;

use dyronet_data::{CocoGt, Detection};
use dyronet_geom::{coco_iou, Ltwh};

use crate::coco::CocoEvaluation;
use crate::params::Params;

/// (bbox, area field, iscrowd, id) of a GT; (bbox, score, id) of a detection.
type GtRec = (Ltwh, f64, bool, i64);
type DtRec = (Ltwh, f64, i64);

struct EvalImg {
    dt_scores: Vec<f64>,
    /// T×D matched GT id (0 = unmatched).
    dtm: Vec<Vec<i64>>,
    /// T×D
    dt_ig: Vec<Vec<bool>>,
    gt_ig: Vec<bool>,
}

/// pycocotools, line by line. Detections of undeclared images / categories are dropped.
pub fn evaluate(gt: &CocoGt, dets: &[Detection], p: &Params) -> CocoEvaluation {
    let mut img_ids: Vec<i64> = gt.images.iter().map(|i| i.id).collect();
    img_ids.sort_unstable();
    img_ids.dedup();
    let mut cat_ids: Vec<i64> = gt.categories.iter().map(|c| c.id).collect();
    cat_ids.sort_unstable();
    cat_ids.dedup();
    // _prepare
    let mut gts: HashMap<(i64, i64), Vec<GtRec>> = HashMap::new();
    for a in &gt.annotations {
        gts.entry((a.image_id, a.category_id)).or_default().push((
            Ltwh::from_array(a.bbox),
            a.area.unwrap_or(0.0),
            a.iscrowd,
            a.id,
        ));
    }
    let mut dts: HashMap<(i64, i64), Vec<DtRec>> = HashMap::new();
    for (j, d) in dets.iter().enumerate() {
        if img_ids.binary_search(&d.image_id).is_ok()
            && cat_ids.binary_search(&d.category_id).is_ok()
        {
            // loadRes: id = 1..n
            dts.entry((d.image_id, d.category_id)).or_default().push((
                d.ltwh(),
                d.score,
                j as i64 + 1,
            ));
        }
    }
    let max_det = p.max_det();
    let empty_g = Vec::new();
    let empty_d = Vec::new();
    // evaluateImg for catId in catIds, areaRng, imgId
    let mut eval_imgs: Vec<Option<EvalImg>> = Vec::new();
    for &c in &cat_ids {
        for rng in &p.area_rngs {
            for &i in &img_ids {
                let g = gts.get(&(i, c)).unwrap_or(&empty_g);
                let d = dts.get(&(i, c)).unwrap_or(&empty_d);
                if g.is_empty() && d.is_empty() {
                    eval_imgs.push(None);
                    continue;
                }
                // computeIoU: dt sorted (stable) by -score, cut to maxDets[-1]
                let mut dsorted: Vec<usize> = (0..d.len()).collect();
                dsorted.sort_by(|&a, &b| {
                    (-d[a].1)
                        .partial_cmp(&-d[b].1)
                        .unwrap_or(std::cmp::Ordering::Equal)
                });
                dsorted.truncate(max_det);
                let ious: Vec<Vec<f64>> = dsorted
                    .iter()
                    .map(|&di| g.iter().map(|gg| coco_iou(d[di].0, gg.0, gg.2)).collect())
                    .collect();
                let g_ignore: Vec<bool> = g
                    .iter()
                    .map(|gg| gg.2 || gg.1 < rng.lo || gg.1 > rng.hi)
                    .collect();
                let mut gtind: Vec<usize> = (0..g.len()).collect();
                gtind.sort_by_key(|&x| g_ignore[x]);
                let gsorted: Vec<usize> = gtind.clone();
                let gt_ig: Vec<bool> = gsorted.iter().map(|&x| g_ignore[x]).collect();
                let iscrowd: Vec<bool> = gsorted.iter().map(|&x| g[x].2).collect();
                let nt = p.iou_thrs.len();
                let nd = dsorted.len();
                let ng = gsorted.len();
                let mut gtm = vec![vec![0i64; ng]; nt];
                let mut dtm = vec![vec![0i64; nd]; nt];
                let mut dt_ig = vec![vec![false; nd]; nt];
                if !ious.is_empty() && ng > 0 {
                    for (tind, &t) in p.iou_thrs.iter().enumerate() {
                        for (dind, &di) in dsorted.iter().enumerate() {
                            let mut iou = t.min(1.0 - 1e-10);
                            let mut m: i64 = -1;
                            for gind in 0..ng {
                                if gtm[tind][gind] > 0 && !iscrowd[gind] {
                                    continue;
                                }
                                if m > -1 && !gt_ig[m as usize] && gt_ig[gind] {
                                    break;
                                }
                                let v = ious[dind][gsorted[gind]];
                                if v < iou {
                                    continue;
                                }
                                iou = v;
                                m = gind as i64;
                            }
                            if m == -1 {
                                continue;
                            }
                            let m = m as usize;
                            dt_ig[tind][dind] = gt_ig[m];
                            dtm[tind][dind] = g[gsorted[m]].3;
                            gtm[tind][m] = d[di].2;
                        }
                    }
                }
                for (dind, &di) in dsorted.iter().enumerate() {
                    let a = d[di].0.area();
                    let out = a < rng.lo || a > rng.hi;
                    for tind in 0..nt {
                        dt_ig[tind][dind] = dt_ig[tind][dind] || (dtm[tind][dind] == 0 && out);
                    }
                }
                eval_imgs.push(Some(EvalImg {
                    dt_scores: dsorted.iter().map(|&di| d[di].1).collect(),
                    dtm,
                    dt_ig,
                    gt_ig,
                }));
            }
        }
    }
    // accumulate
    let (nt, nr, nk, na, nm) = (
        p.iou_thrs.len(),
        p.rec_thrs.len(),
        cat_ids.len(),
        p.area_rngs.len(),
        p.max_dets.len(),
    );
    let ni = img_ids.len();
    let mut precision = vec![-1.0; nt * nr * nk * na * nm];
    let mut recall = vec![-1.0; nt * nk * na * nm];
    let mut num_detections = 0;
    for v in dts.values() {
        num_detections += v.len();
    }
    for k in 0..nk {
        for a in 0..na {
            for (m, &md) in p.max_dets.iter().enumerate() {
                let e: Vec<&EvalImg> = (0..ni)
                    .filter_map(|i| eval_imgs[(k * na + a) * ni + i].as_ref())
                    .collect();
                if e.is_empty() {
                    continue;
                }
                let mut scores = Vec::new();
                let mut cols: Vec<(usize, usize)> = Vec::new();
                for (ei, x) in e.iter().enumerate() {
                    for d in 0..x.dt_scores.len().min(md) {
                        scores.push(x.dt_scores[d]);
                        cols.push((ei, d));
                    }
                }
                let mut inds: Vec<usize> = (0..scores.len()).collect();
                inds.sort_by(|&x, &y| {
                    (-scores[x])
                        .partial_cmp(&-scores[y])
                        .unwrap_or(std::cmp::Ordering::Equal)
                });
                let npig = e
                    .iter()
                    .map(|x| x.gt_ig.iter().filter(|&&b| !b).count())
                    .sum::<usize>();
                if npig == 0 {
                    continue;
                }
                for t in 0..nt {
                    let mut tp_sum = Vec::new();
                    let mut fp_sum = Vec::new();
                    let (mut tp, mut fp) = (0.0f64, 0.0f64);
                    for &ix in &inds {
                        let (ei, d) = cols[ix];
                        let matched = e[ei].dtm[t][d] != 0;
                        let ig = e[ei].dt_ig[t][d];
                        if matched && !ig {
                            tp += 1.0;
                        }
                        if !matched && !ig {
                            fp += 1.0;
                        }
                        tp_sum.push(tp);
                        fp_sum.push(fp);
                    }
                    let nd = tp_sum.len();
                    let rc: Vec<f64> = tp_sum.iter().map(|&x| x / npig as f64).collect();
                    let mut pr: Vec<f64> = tp_sum
                        .iter()
                        .zip(&fp_sum)
                        .map(|(&x, &y)| x / (y + x + f64::EPSILON))
                        .collect();
                    recall[((t * nk + k) * na + a) * nm + m] =
                        if nd > 0 { rc[nd - 1] } else { 0.0 };
                    for i in (1..nd).rev() {
                        if pr[i] > pr[i - 1] {
                            pr[i - 1] = pr[i];
                        }
                    }
                    let mut q = vec![0.0; nr];
                    for (ri, &r) in p.rec_thrs.iter().enumerate() {
                        let pi = rc.partition_point(|&x| x < r);
                        if pi >= nd {
                            break;
                        }
                        q[ri] = pr[pi];
                    }
                    for (ri, &v) in q.iter().enumerate() {
                        precision[(((t * nr + ri) * nk + k) * na + a) * nm + m] = v;
                    }
                }
            }
        }
    }
    CocoEvaluation {
        params: p.clone(),
        cat_ids,
        num_images: ni,
        num_detections,
        precision,
        recall,
    }
}
