//! The Argoverse-HD layout (SPEC §5.1–5.3) and the dataset checker behind `dyronet data check`.
//!
//! Layout: `<root>/Argoverse-HD/annotations/{train,val}.json` (+ `test-meta.json`), images at
//! `<root>/Argoverse-1.1/tracking/<seq_dirs[sid]>/<name>`. Plain COCO video sets with `sid`/`fid`
//! work too: images are then found through `file_name` under an image root.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Serialize;

use crate::{json, CocoGt, DataError};

/// The Argoverse-HD class names, ids 0..7 (SPEC §5.2).
pub const CLASSES: [&str; 8] = [
    "person",
    "bicycle",
    "car",
    "motorcycle",
    "bus",
    "truck",
    "traffic_light",
    "stop_sign",
];

/// Where a split's annotation file and images live.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    pub annotations: PathBuf,
    /// Root the per-image relative paths are joined to.
    pub image_root: PathBuf,
}

impl Layout {
    /// The Argoverse-HD layout under `root` for `split` (`train`, `val`, `test-meta`, ...).
    pub fn argoverse(root: &Path, split: &str) -> Self {
        Self {
            annotations: root
                .join("Argoverse-HD")
                .join("annotations")
                .join(format!("{split}.json")),
            image_root: root.join("Argoverse-1.1").join("tracking"),
        }
    }

    /// An annotation file anywhere, with the images under `ROOT/Argoverse-1.1/tracking`.
    pub fn under_root(annotations: &Path, root: &Path) -> Self {
        Self {
            annotations: annotations.to_path_buf(),
            ..Self::argoverse(root, "")
        }
    }

    /// The file of image `i`: `image_root/seq_dirs[sid]/name` (Argoverse-HD), else
    /// `image_root/file_name` (plain COCO). `None` when the entry names no file.
    pub fn image_path(&self, gt: &CocoGt, i: usize) -> Option<PathBuf> {
        let im = &gt.images[i];
        if let (Some(dirs), Some(sid), Some(name)) = (&gt.seq_dirs, im.sid, &im.name) {
            let dir = dirs.get(usize::try_from(sid).ok()?)?;
            return Some(self.image_root.join(dir).join(name));
        }
        im.file_name.as_ref().map(|f| self.image_root.join(f))
    }
}

/// What the checker found: statistics, and every problem (the check fails when any exists).
#[derive(Debug, Clone, Default, Serialize)]
pub struct CheckReport {
    pub annotations: String,
    pub sequences: usize,
    pub frames: usize,
    pub boxes: usize,
    pub crowd_boxes: usize,
    /// Category name → box count, in id order.
    pub boxes_per_class: BTreeMap<String, usize>,
    pub boxes_per_frame_mean: f64,
    pub boxes_per_frame_max: usize,
    /// Share of boxes whose area is below 1 % of the frame (the paper's appendix definition).
    pub small_share_1pct: f64,
    /// Share of boxes with area < 32² (COCO "small").
    pub coco_small_share: f64,
    pub images_checked_on_disk: usize,
    pub images_decoded: usize,
    /// Problems, grouped by kind; each entry names the file and entry.
    pub problems: BTreeMap<String, Vec<String>>,
    /// Problems not listed because a kind had more than [`CheckOptions::max_listed`].
    pub problems_not_listed: BTreeMap<String, usize>,
    /// Warnings (not failures), grouped by kind, listed as problems are: boxes partly outside the
    /// image unless [`CheckOptions::strict`].
    pub warnings: BTreeMap<String, Vec<String>>,
    pub warnings_not_listed: BTreeMap<String, usize>,
}

impl CheckReport {
    pub fn problem_count(&self) -> usize {
        self.problems.values().map(Vec::len).sum::<usize>()
            + self.problems_not_listed.values().sum::<usize>()
    }

    /// Warnings of every kind, listed or not.
    pub fn warning_count(&self) -> usize {
        self.warnings.values().map(Vec::len).sum::<usize>()
            + self.warnings_not_listed.values().sum::<usize>()
    }

    fn push(&mut self, kind: &str, max: usize, msg: String) {
        push_listed(
            &mut self.problems,
            &mut self.problems_not_listed,
            kind,
            max,
            msg,
        );
    }

    fn warn(&mut self, kind: &str, max: usize, msg: String) {
        push_listed(
            &mut self.warnings,
            &mut self.warnings_not_listed,
            kind,
            max,
            msg,
        );
    }
}

fn push_listed(
    listed: &mut BTreeMap<String, Vec<String>>,
    not_listed: &mut BTreeMap<String, usize>,
    kind: &str,
    max: usize,
    msg: String,
) {
    let v = listed.entry(kind.to_string()).or_default();
    if v.len() < max {
        v.push(msg);
    } else {
        *not_listed.entry(kind.to_string()).or_default() += 1;
    }
}

/// Options of [`check`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckOptions {
    /// Check that every image file exists.
    pub files: bool,
    /// Decode every image fully (catches unreadable and truncated files, and size mismatches).
    pub decode: bool,
    /// Boxes may extend this many pixels beyond the image before they count as partly outside.
    pub box_tolerance_px: f64,
    /// Boxes partly outside the image are problems instead of warnings. (Real annotations have
    /// them routinely: objects entering the frame, truncated vehicles.) A box entirely outside the
    /// image is always a problem.
    pub strict: bool,
    /// At most this many messages per problem kind are listed.
    pub max_listed: usize,
}

impl Default for CheckOptions {
    fn default() -> Self {
        Self {
            files: true,
            decode: false,
            box_tolerance_px: 0.0,
            strict: false,
            max_listed: 20,
        }
    }
}

/// The kind of a box that extends past the image edge (a warning unless [`CheckOptions::strict`]).
pub const PARTLY_OUTSIDE: &str = "box partly outside the image";

/// Read the annotation file without failing on the problems the checker reports itself.
pub fn read_unvalidated(path: &Path) -> Result<CocoGt, DataError> {
    json::read(path)
}

/// The frame rate an annotation file states in its top-level `"fps"` (written by
/// `dyronet data convert-nuscenes`; Argoverse-HD files have none and are 30 FPS). Only that key is
/// kept while the file is parsed.
pub fn stated_fps(path: &Path) -> Result<Option<f64>, DataError> {
    #[derive(serde::Deserialize)]
    struct Head {
        #[serde(default)]
        fps: Option<f64>,
    }
    let h: Head = json::read(path)?;
    match h.fps {
        Some(f) if !(f.is_finite() && f > 0.0) => Err(DataError::invalid(
            path.display().to_string(),
            format!("\"fps\": {f} is not a positive frame rate"),
        )),
        f => Ok(f),
    }
}

/// Check a split. Statistics are always computed; problems are collected (not just the first).
/// `progress` is called with (done, total) while image files are checked.
pub fn check(
    layout: &Layout,
    opts: &CheckOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<CheckReport, DataError> {
    let gt = read_unvalidated(&layout.annotations)?;
    Ok(check_gt(&gt, layout, opts, progress))
}

/// [`check`] on already-parsed annotations (`layout.annotations` only names them in messages).
pub fn check_gt(
    gt: &CocoGt,
    layout: &Layout,
    opts: &CheckOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> CheckReport {
    let file = layout.annotations.display().to_string();
    let mut r = CheckReport {
        annotations: file.clone(),
        ..CheckReport::default()
    };
    let max = opts.max_listed;

    // Images: ids = positions, sid in range, contiguous sequences in fid order.
    let n_seq = gt.sequences.as_ref().map_or(0, Vec::len);
    r.sequences = n_seq;
    r.frames = gt.images.len();
    let mut seen_ids = std::collections::HashSet::new();
    let mut seq_done = vec![false; n_seq];
    let mut prev: Option<(i64, i64)> = None; // (sid, fid) of the previous image
    for (i, im) in gt.images.iter().enumerate() {
        let at = format!("{file}: images[{i}] (id {})", im.id);
        if !seen_ids.insert(im.id) {
            r.push(
                "duplicate image id",
                max,
                format!("{at}: the id appears more than once"),
            );
        }
        if im.id != i as i64 {
            r.push(
                "id is not the list position",
                max,
                format!(
                    "{at}: id {} at position {i} (upstream code indexes images by id)",
                    im.id
                ),
            );
        }
        if im.width.is_none_or(|w| w <= 0.0) || im.height.is_none_or(|h| h <= 0.0) {
            r.push(
                "missing image size",
                max,
                format!("{at}: needs positive \"width\" and \"height\""),
            );
        }
        let (Some(sid), Some(fid)) = (im.sid, im.fid) else {
            r.push(
                "missing sid/fid",
                max,
                format!("{at}: needs \"sid\" and \"fid\" (a video set)"),
            );
            prev = None;
            continue;
        };
        if sid < 0 || sid as usize >= n_seq {
            r.push(
                "sid out of range",
                max,
                format!("{at}: sid {sid} but there are {n_seq} sequences"),
            );
            prev = None;
            continue;
        }
        match prev {
            Some((ps, pf)) if ps == sid => {
                if fid != pf + 1 {
                    r.push(
                        "frames out of fid order",
                        max,
                        format!("{at}: fid {fid} follows fid {pf} in sequence {sid}"),
                    );
                }
            }
            _ => {
                if seq_done[sid as usize] {
                    r.push(
                        "sequence not contiguous",
                        max,
                        format!("{at}: sequence {sid} resumes here after other sequences"),
                    );
                } else if fid != 0 {
                    r.push(
                        "frames out of fid order",
                        max,
                        format!("{at}: sequence {sid} starts with fid {fid}, not 0"),
                    );
                }
                seq_done[sid as usize] = true;
            }
        }
        prev = Some((sid, fid));
    }
    if let Some(d) = &gt.seq_dirs {
        if d.len() != n_seq {
            r.push(
                "seq_dirs mismatch",
                max,
                format!("{file}: {} seq_dirs for {n_seq} sequences", d.len()),
            );
        }
    }

    // Categories and boxes.
    let mut cat_name: BTreeMap<i64, String> = BTreeMap::new();
    for c in &gt.categories {
        if cat_name.insert(c.id, c.name.clone()).is_some() {
            r.push(
                "duplicate category id",
                max,
                format!("{file}: category id {} is declared twice", c.id),
            );
        }
    }
    let pos: std::collections::HashMap<i64, usize> = gt
        .images
        .iter()
        .enumerate()
        .map(|(i, im)| (im.id, i))
        .collect();
    let mut per_frame = vec![0usize; gt.images.len()];
    let mut per_class: BTreeMap<i64, usize> = BTreeMap::new();
    let (mut small1, mut coco_small) = (0usize, 0usize);
    let mut ann_ids = std::collections::HashSet::new();
    let tol = opts.box_tolerance_px;
    for (j, a) in gt.annotations.iter().enumerate() {
        let at = format!(
            "{file}: annotations[{j}] (id {}, image {})",
            a.id, a.image_id
        );
        if !ann_ids.insert(a.id) {
            r.push(
                "duplicate annotation id",
                max,
                format!("{at}: the id appears more than once"),
            );
        }
        if !cat_name.contains_key(&a.category_id) {
            r.push(
                "unknown category",
                max,
                format!("{at}: category_id {} is not declared", a.category_id),
            );
        }
        let Some(&p) = pos.get(&a.image_id) else {
            r.push(
                "unknown image",
                max,
                format!("{at}: image_id {} is not in images", a.image_id),
            );
            continue;
        };
        let [x, y, w, h] = a.bbox;
        if ![x, y, w, h].iter().all(|v| v.is_finite()) {
            r.push("non-finite box", max, format!("{at}: bbox {:?}", a.bbox));
            continue;
        }
        if w <= 0.0 || h <= 0.0 {
            r.push(
                "non-positive box size",
                max,
                format!("{at}: bbox {:?} has width or height <= 0", a.bbox),
            );
        }
        let im = &gt.images[p];
        let (iw, ih) = (
            im.width.unwrap_or(f64::INFINITY),
            im.height.unwrap_or(f64::INFINITY),
        );
        if x >= iw || y >= ih || x + w <= 0.0 || y + h <= 0.0 {
            r.push(
                "box outside the image",
                max,
                format!(
                    "{at}: bbox {:?} lies entirely outside the {iw}x{ih} image",
                    a.bbox
                ),
            );
        } else if x < -tol || y < -tol || x + w > iw + tol || y + h > ih + tol {
            let msg = format!("{at}: bbox {:?} extends past the {iw}x{ih} image", a.bbox);
            if opts.strict {
                r.push(PARTLY_OUTSIDE, max, msg);
            } else {
                r.warn(PARTLY_OUTSIDE, max, msg);
            }
        }
        if a.area.is_none() {
            r.push(
                "missing area",
                max,
                format!("{at}: no \"area\" (COCOeval needs it)"),
            );
        }
        r.boxes += 1;
        r.crowd_boxes += usize::from(a.iscrowd);
        per_frame[p] += 1;
        *per_class.entry(a.category_id).or_default() += 1;
        let area = w.max(0.0) * h.max(0.0);
        if area < 0.01 * iw * ih {
            small1 += 1;
        }
        if area < 1024.0 {
            coco_small += 1;
        }
    }
    r.boxes_per_class = per_class
        .iter()
        .map(|(id, n)| {
            (
                cat_name
                    .get(id)
                    .map_or_else(|| format!("id {id}"), |s| format!("{id} {s}")),
                *n,
            )
        })
        .collect();
    for (id, name) in &cat_name {
        r.boxes_per_class.entry(format!("{id} {name}")).or_insert(0);
    }
    r.boxes_per_frame_mean = if per_frame.is_empty() {
        0.0
    } else {
        r.boxes as f64 / per_frame.len() as f64
    };
    r.boxes_per_frame_max = per_frame.iter().copied().max().unwrap_or(0);
    r.small_share_1pct = if r.boxes == 0 {
        0.0
    } else {
        small1 as f64 / r.boxes as f64
    };
    r.coco_small_share = if r.boxes == 0 {
        0.0
    } else {
        coco_small as f64 / r.boxes as f64
    };

    // Image files (parallel): existence, and with `decode` a full decode and size check.
    if opts.files || opts.decode {
        let total = gt.images.len();
        let done = std::sync::atomic::AtomicUsize::new(0);
        let issues: Vec<(String, String)> = (0..total)
            .into_par_iter()
            .filter_map(|i| {
                let k = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                if k.is_multiple_of(256) || k == total {
                    progress(k, total);
                }
                let im = &gt.images[i];
                let at = format!("images[{i}] (id {})", im.id);
                let Some(path) = layout.image_path(gt, i) else {
                    return Some((
                        "image without a path".into(),
                        format!("{file}: {at}: no seq_dirs/sid/name or file_name"),
                    ));
                };
                let bytes = match std::fs::read(&path) {
                    Ok(b) => b,
                    Err(e) => {
                        return Some((
                            "missing image file".into(),
                            format!("{}: {e} ({at})", path.display()),
                        ))
                    }
                };
                if !opts.decode {
                    return None;
                }
                match decode_dims(&bytes) {
                    Err(e) => Some((
                        "unreadable image".into(),
                        format!("{}: {e} ({at})", path.display()),
                    )),
                    Ok((w, h))
                        if Some(f64::from(w)) != im.width || Some(f64::from(h)) != im.height =>
                    {
                        Some((
                            "image size mismatch".into(),
                            format!(
                                "{}: decoded {w}x{h}, annotations say {:?}x{:?} ({at})",
                                path.display(),
                                im.width,
                                im.height
                            ),
                        ))
                    }
                    Ok(_) => None,
                }
            })
            .collect();
        r.images_checked_on_disk = total;
        if opts.decode {
            r.images_decoded = total;
        }
        for (kind, msg) in issues {
            r.push(&kind, max, msg);
        }
    }
    r
}

/// Fully decode an image and return its (width, height). A JPEG must also end with its EOI marker:
/// lenient decoders fill a truncated scan with grey instead of failing.
pub fn decode_dims(bytes: &[u8]) -> Result<(u32, u32), String> {
    let is_jpeg = bytes.starts_with(&[0xFF, 0xD8]);
    if is_jpeg {
        let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |p| p + 1);
        if end < 2 || bytes[end - 2..end] != [0xFF, 0xD9] {
            return Err("truncated JPEG (no end-of-image marker)".into());
        }
    }
    let img = image::load_from_memory(bytes).map_err(|e| e.to_string())?;
    Ok((img.width(), img.height()))
}
