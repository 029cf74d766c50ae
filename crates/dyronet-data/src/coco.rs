//! COCO detection ground truth (with the Argoverse-HD extensions) and COCO detection results.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;

use dyronet_geom::Ltwh;
use serde::{Deserialize, Serialize};

use crate::{json, DataError};

/// One image entry. Argoverse-HD has no `file_name`; it has `sid`, `fid` and `name` (SPEC §5.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub id: i64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file_name: Option<String>,
    /// Index into `sequences` / `seq_dirs`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sid: Option<i64>,
    /// 0-based frame index within the sequence.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fid: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Any other fields, kept as they are (the synthetic world writes per-frame metadata such as
    /// `ego_speed_mps`, `yaw_rate_dps`, `motion_state`, `weather`, `time_of_day`).
    #[serde(flatten, default, skip_serializing_if = "serde_json::Map::is_empty")]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// One ground-truth box.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Annotation {
    pub id: i64,
    pub image_id: i64,
    pub category_id: i64,
    /// `[x, y, w, h]` in image pixels.
    pub bbox: [f64; 4],
    /// Required: COCOeval's area ranges use this field, not `w * h` (SPEC §6.1).
    #[serde(default)]
    pub area: Option<f64>,
    /// Missing means 0 (pycocotools would fail; SPEC §6.1 project decision).
    #[serde(default, deserialize_with = "json::flag::deserialize")]
    pub iscrowd: bool,
    /// Informational only: COCOeval overwrites it with `iscrowd`.
    #[serde(
        default,
        deserialize_with = "json::flag::deserialize_opt",
        skip_serializing_if = "Option::is_none"
    )]
    pub ignore: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub track: Option<i64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Category {
    pub id: i64,
    #[serde(default)]
    pub name: String,
}

/// A COCO ground-truth file. Extra top-level keys (`info`, `licenses`, `coco_subset`, `coco_mapping`,
/// `max_seq_len`, ...) are accepted and ignored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoGt {
    pub images: Vec<Image>,
    #[serde(default)]
    pub annotations: Vec<Annotation>,
    pub categories: Vec<Category>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sequences: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seq_dirs: Option<Vec<String>>,
}

/// One COCO detection result (SPEC §7.1). Extra keys such as `segmentation` are ignored.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    pub image_id: i64,
    pub category_id: i64,
    /// `[x, y, w, h]` in image pixels, unclipped.
    pub bbox: [f64; 4],
    pub score: f64,
}

impl Detection {
    pub fn ltwh(&self) -> Ltwh {
        Ltwh::from_array(self.bbox)
    }
}

impl CocoGt {
    /// Read and validate a ground-truth file.
    pub fn read(path: &Path) -> Result<Self, DataError> {
        let gt: Self = json::read(path)?;
        gt.validate(&path.display().to_string())?;
        Ok(gt)
    }

    /// Parse and validate ground truth from a string; `origin` names it in messages.
    pub fn from_json_str(origin: &str, text: &str) -> Result<Self, DataError> {
        let gt: Self = json::from_str(Path::new(origin), text)?;
        gt.validate(origin)?;
        Ok(gt)
    }

    /// Check the invariants the evaluator relies on. `origin` names the file in messages.
    ///
    /// Rejected: duplicate image, annotation or category ids (they silently corrupt pycocotools'
    /// index), annotations on undeclared images or categories, a missing `area`, non-finite numbers,
    /// negative box sizes, and (when `sequences` is present) an image `sid` out of range.
    pub fn validate(&self, origin: &str) -> Result<(), DataError> {
        let err = |m: String| Err(DataError::invalid(origin, m));
        let mut img_ids = HashSet::with_capacity(self.images.len());
        for (i, im) in self.images.iter().enumerate() {
            if !img_ids.insert(im.id) {
                return err(format!("images[{i}]: duplicate image id {}", im.id));
            }
        }
        let mut cat_ids = HashSet::new();
        for (i, c) in self.categories.iter().enumerate() {
            if !cat_ids.insert(c.id) {
                return err(format!("categories[{i}]: duplicate category id {}", c.id));
            }
        }
        let mut ann_ids = HashSet::with_capacity(self.annotations.len());
        for (i, a) in self.annotations.iter().enumerate() {
            let at = || format!("annotations[{i}] (id {})", a.id);
            if !ann_ids.insert(a.id) {
                return err(format!("{}: duplicate annotation id", at()));
            }
            if !img_ids.contains(&a.image_id) {
                return err(format!(
                    "{}: image_id {} is not in images",
                    at(),
                    a.image_id
                ));
            }
            if !cat_ids.contains(&a.category_id) {
                return err(format!(
                    "{}: category_id {} is not in categories",
                    at(),
                    a.category_id
                ));
            }
            let b = Ltwh::from_array(a.bbox);
            if !b.is_finite() {
                return err(format!("{}: bbox {:?} is not finite", at(), a.bbox));
            }
            if b.w < 0.0 || b.h < 0.0 {
                return err(format!(
                    "{}: bbox {:?} has a negative width or height",
                    at(),
                    a.bbox
                ));
            }
            match a.area {
                None => {
                    return err(format!(
                        "{}: missing \"area\" (COCOeval's area ranges need it)",
                        at()
                    ))
                }
                Some(ar) if !ar.is_finite() => {
                    return err(format!("{}: area {ar} is not finite", at()))
                }
                Some(_) => {}
            }
        }
        if let Some(seqs) = &self.sequences {
            for (i, im) in self.images.iter().enumerate() {
                if let Some(sid) = im.sid {
                    if sid < 0 || sid as usize >= seqs.len() {
                        return err(format!(
                            "images[{i}] (id {}): sid {sid} is out of range (there are {} sequences)",
                            im.id,
                            seqs.len()
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// The images of every sequence, as positions into `images`, **in file order** (the sAP
    /// evaluators never sort by `fid`). Requires `sequences` and a `sid` on every image.
    pub fn frames_by_sequence(&self, origin: &str) -> Result<Vec<Vec<usize>>, DataError> {
        let Some(seqs) = &self.sequences else {
            return Err(DataError::invalid(
                origin,
                "no \"sequences\" list: this is not a video (Argoverse-HD style) annotation file",
            ));
        };
        let mut out = vec![Vec::new(); seqs.len()];
        for (i, im) in self.images.iter().enumerate() {
            let Some(sid) = im.sid else {
                return Err(DataError::invalid(
                    origin,
                    format!("images[{i}] (id {}): missing \"sid\"", im.id),
                ));
            };
            // validate() has checked the range.
            let sid = usize::try_from(sid)
                .map_err(|_| DataError::invalid(origin, format!("images[{i}]: negative sid")))?;
            out.get_mut(sid)
                .ok_or_else(|| {
                    DataError::invalid(
                        origin,
                        format!("images[{i}] (id {}): sid {sid} out of range", im.id),
                    )
                })?
                .push(i);
        }
        Ok(out)
    }

    /// Category id → name, in id order.
    pub fn category_names(&self) -> BTreeMap<i64, String> {
        self.categories
            .iter()
            .map(|c| (c.id, c.name.clone()))
            .collect()
    }
}

/// Read a COCO results file (a JSON list of [`Detection`]).
pub fn read_detections(path: &Path) -> Result<Vec<Detection>, DataError> {
    json::read(path)
}

/// Why a detection was rejected by [`check_detections`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DropReason {
    UnknownImage,
    UnknownCategory,
    NonFinite,
    NegativeSize,
}

impl DropReason {
    pub fn describe(self) -> &'static str {
        match self {
            Self::UnknownImage => "image_id is not a ground-truth image",
            Self::UnknownCategory => "category_id is not a ground-truth category",
            Self::NonFinite => "bbox or score is NaN or infinite",
            Self::NegativeSize => "bbox has a negative width or height",
        }
    }
}

/// Counts of detections dropped in lenient mode, by reason.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct DropReport {
    pub dropped: BTreeMap<DropReason, usize>,
}

impl DropReport {
    pub fn total(&self) -> usize {
        self.dropped.values().sum()
    }
}

/// Validate detections against the ground truth.
///
/// Strict (`lenient = false`): the first bad detection is an error naming its position, its content
/// and the reason. Lenient: bad detections are removed and counted. `origin` names the results file.
pub fn check_detections(
    gt: &CocoGt,
    dets: &mut Vec<Detection>,
    lenient: bool,
    origin: &str,
) -> Result<DropReport, DataError> {
    let images: HashSet<i64> = gt.images.iter().map(|i| i.id).collect();
    let cats: HashSet<i64> = gt.categories.iter().map(|c| c.id).collect();
    let classify = |d: &Detection| -> Option<DropReason> {
        let b = d.ltwh();
        if !b.is_finite() || !d.score.is_finite() {
            Some(DropReason::NonFinite)
        } else if b.w < 0.0 || b.h < 0.0 {
            Some(DropReason::NegativeSize)
        } else if !images.contains(&d.image_id) {
            Some(DropReason::UnknownImage)
        } else if !cats.contains(&d.category_id) {
            Some(DropReason::UnknownCategory)
        } else {
            None
        }
    };
    let mut report = DropReport::default();
    if !lenient {
        if let Some((i, d, r)) = dets
            .iter()
            .enumerate()
            .find_map(|(i, d)| classify(d).map(|r| (i, d, r)))
        {
            return Err(DataError::invalid(
                origin,
                format!(
                    "detection [{i}] {{image_id: {}, category_id: {}, bbox: {:?}, score: {}}}: {} (use --lenient to drop and count such entries)",
                    d.image_id,
                    d.category_id,
                    d.bbox,
                    d.score,
                    r.describe()
                ),
            ));
        }
        return Ok(report);
    }
    dets.retain(|d| match classify(d) {
        Some(r) => {
            *report.dropped.entry(r).or_default() += 1;
            false
        }
        None => true,
    });
    Ok(report)
}

/// Map image id → position in `images`.
pub fn image_positions(gt: &CocoGt) -> HashMap<i64, usize> {
    gt.images
        .iter()
        .enumerate()
        .map(|(i, im)| (im.id, i))
        .collect()
}
