//! The offline next-frame proxy (SPEC §6.4): predictions made on input frame `i` are scored as the
//! ground truth of the next frame. This is the protocol behind the numbers StreamYOLO, LongShortNet,
//! DAMO-StreamNet and DyRoNet report.

use std::collections::BTreeSet;

use dyronet_data::{CocoGt, DataError, Detection};
use serde::Serialize;

use crate::EvalError;

/// The ids `DyRoNet:exps/evaluators/onex_stream_evaluator.py` skips (the last two images of
/// Argoverse-HD val).
pub const UPSTREAM_SKIP_IDS: [i64; 2] = [15060, 15061];

/// How predictions keyed by their input image are re-keyed to the scored image.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ProxyRule {
    /// Upstream `convert_to_coco_format`, quirks included: ids in `skip_ids` dropped; inputs whose
    /// next image has `fid == 0` (last frame of a sequence) dropped; inputs with `fid == 0` append
    /// nothing (an indentation bug); otherwise keyed to `id + 1`. Requires ids = list positions.
    Upstream { skip_ids: Vec<i64> },
    /// As `Upstream`, but `fid == 0` inputs are keyed to themselves (the evident intent; SPEC's
    /// `offline_proxy_fixed`).
    FidZeroToSelf { skip_ids: Vec<i64> },
    /// Every frame that has a predecessor in its sequence gets the predictions made on that
    /// predecessor; predictions on a sequence's last frame are dropped. Uses `sid` and the file order
    /// of the frames, not the ids.
    Clean,
}

impl ProxyRule {
    /// The upstream skip set restricted to the ids that exist in `gt`.
    pub fn default_skip_ids(gt: &CocoGt) -> Vec<i64> {
        let ids: BTreeSet<i64> = gt.images.iter().map(|i| i.id).collect();
        UPSTREAM_SKIP_IDS
            .iter()
            .copied()
            .filter(|i| ids.contains(i))
            .collect()
    }
}

/// Counts of the re-keying.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct ProxyReport {
    pub num_predictions: usize,
    pub num_submitted: usize,
    pub dropped_skip_id: usize,
    pub dropped_last_frame: usize,
    /// Upstream only: predictions on `fid == 0` inputs that the indentation bug loses.
    pub dropped_fid0: usize,
    /// Number of distinct images that receive at least one prediction.
    pub images_receiving: usize,
}

/// Re-key `preds` (COCO results keyed by the *input* image id) to the scored image.
pub fn rekey(
    gt: &CocoGt,
    preds: &[Detection],
    rule: &ProxyRule,
) -> Result<(Vec<Detection>, ProxyReport), EvalError> {
    let n = gt.images.len();
    let mut target: Vec<Option<usize>> = vec![None; n];
    let mut report = ProxyReport {
        num_predictions: preds.len(),
        ..ProxyReport::default()
    };
    // Why an input position yields nothing (for the report).
    #[derive(Clone, Copy)]
    enum Why {
        Skip,
        Last,
        Fid0,
    }
    let mut why: Vec<Option<Why>> = vec![None; n];
    match rule {
        ProxyRule::Upstream { skip_ids } | ProxyRule::FidZeroToSelf { skip_ids } => {
            let fid0_to_self = matches!(rule, ProxyRule::FidZeroToSelf { .. });
            for (i, im) in gt.images.iter().enumerate() {
                if im.id != i as i64 {
                    return Err(EvalError::Invalid(format!(
                        "images[{i}] has id {}: the upstream proxy rule needs image ids equal to their list position (use the clean rule)",
                        im.id
                    )));
                }
                if im.fid.is_none() {
                    return Err(EvalError::Invalid(format!(
                        "images[{i}] has no \"fid\": the proxy needs frame indices"
                    )));
                }
            }
            for &s in skip_ids {
                if s < 0 || s as usize >= n {
                    return Err(EvalError::Invalid(format!(
                        "skip id {s} is not an image id of the annotations (0..{n})"
                    )));
                }
            }
            let skip: BTreeSet<i64> = skip_ids.iter().copied().collect();
            for i in 0..n {
                let next_is_start = gt.images.get(i + 1).is_none_or(|nx| nx.fid == Some(0));
                if skip.contains(&(i as i64)) {
                    why[i] = Some(Why::Skip);
                } else if next_is_start {
                    // Upstream indexes images[i + 1]; the file's last image is treated as a sequence end.
                    why[i] = Some(Why::Last);
                } else if gt.images[i].fid == Some(0) {
                    if fid0_to_self {
                        target[i] = Some(i);
                    } else {
                        why[i] = Some(Why::Fid0);
                    }
                } else {
                    target[i] = Some(i + 1);
                }
            }
        }
        ProxyRule::Clean => {
            for frames in gt.frames_by_sequence("annotations")? {
                for w in frames.windows(2) {
                    target[w[0]] = Some(w[1]);
                }
                if let Some(&last) = frames.last() {
                    why[last] = Some(Why::Last);
                }
            }
        }
    }
    let pos = dyronet_data::coco::image_positions(gt);
    let mut out = Vec::with_capacity(preds.len());
    let mut receiving = vec![false; n];
    for (j, p) in preds.iter().enumerate() {
        let Some(&i) = pos.get(&p.image_id) else {
            return Err(EvalError::Data(DataError::invalid(
                "predictions",
                format!("[{j}]: image_id {} is not an annotated image", p.image_id),
            )));
        };
        match target[i] {
            Some(t) => {
                receiving[t] = true;
                out.push(Detection {
                    image_id: gt.images[t].id,
                    ..*p
                });
            }
            None => match why[i] {
                Some(Why::Skip) => report.dropped_skip_id += 1,
                Some(Why::Fid0) => report.dropped_fid0 += 1,
                _ => report.dropped_last_frame += 1,
            },
        }
    }
    report.num_submitted = out.len();
    report.images_receiving = receiving.iter().filter(|&&b| b).count();
    Ok((out, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use dyronet_data::{Category, Image};

    fn video() -> CocoGt {
        // Two sequences, ids deliberately not list positions.
        let mk = |id: i64, sid: i64, fid: i64| Image {
            id,
            width: None,
            height: None,
            file_name: None,
            sid: Some(sid),
            fid: Some(fid),
            name: None,
            extra: Default::default(),
        };
        CocoGt {
            images: vec![
                mk(50, 0, 0),
                mk(51, 0, 1),
                mk(52, 0, 2),
                mk(7, 1, 0),
                mk(8, 1, 1),
            ],
            annotations: vec![],
            categories: vec![Category {
                id: 0,
                name: "a".into(),
            }],
            sequences: Some(vec!["s0".into(), "s1".into()]),
            seq_dirs: None,
        }
    }

    fn pred(image_id: i64, score: f64) -> Detection {
        Detection {
            image_id,
            category_id: 0,
            bbox: [0.0, 0.0, 1.0, 1.0],
            score,
        }
    }

    #[test]
    fn clean_rule_keys_to_the_next_frame_of_the_same_sequence() {
        let gt = video();
        let preds: Vec<Detection> = gt
            .images
            .iter()
            .map(|im| pred(im.id, im.id as f64 / 100.0))
            .collect();
        let (out, rep) = rekey(&gt, &preds, &ProxyRule::Clean).expect("rekey");
        let got: Vec<(i64, f64)> = out.iter().map(|d| (d.image_id, d.score)).collect();
        assert_eq!(got, vec![(51, 0.50), (52, 0.51), (8, 0.07)]);
        assert_eq!(rep.dropped_last_frame, 2);
        assert_eq!(rep.images_receiving, 3);
    }

    #[test]
    fn upstream_rule_needs_positional_ids() {
        let gt = video();
        let err = rekey(&gt, &[], &ProxyRule::Upstream { skip_ids: vec![] })
            .expect_err("ids are not positions");
        assert!(err.to_string().contains("list position"), "{err}");
    }

    #[test]
    fn upstream_rule_loses_fid0_and_fid1_frames() {
        let mut gt = video();
        for (i, im) in gt.images.iter_mut().enumerate() {
            im.id = i as i64;
        }
        let preds: Vec<Detection> = (0..5).map(|i| pred(i, 0.5)).collect();
        let (out, rep) =
            rekey(&gt, &preds, &ProxyRule::Upstream { skip_ids: vec![] }).expect("rekey");
        // Input 0 (fid 0): lost; 1 -> 2; 2: last of seq 0; 3 (fid 0): lost; 4: last image.
        assert_eq!(out.iter().map(|d| d.image_id).collect::<Vec<_>>(), vec![2]);
        assert_eq!((rep.dropped_fid0, rep.dropped_last_frame), (2, 2));
        let (out, _) =
            rekey(&gt, &preds, &ProxyRule::FidZeroToSelf { skip_ids: vec![1] }).expect("rekey");
        assert_eq!(
            out.iter().map(|d| d.image_id).collect::<Vec<_>>(),
            vec![0, 3]
        );
        assert!(rekey(&gt, &preds, &ProxyRule::Upstream { skip_ids: vec![99] }).is_err());
    }
}
