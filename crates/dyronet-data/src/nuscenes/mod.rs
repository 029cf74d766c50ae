//! nuScenes / nuScenes-H 3D annotations → 2D camera boxes (SPEC §5.8), and a converter that writes
//! them in the project's Argoverse-HD layout.
//!
//! * [`tables`]: the nuScenes table set of any version directory, with resolved references.
//! * [`geometry`]: quaternions, box corners, projection, convex hull ∩ canvas.
//! * [`export`]: the nuScenes devkit's 2D export rule
//!   (`python-sdk/nuscenes/scripts/export_2d_annotations_as_json.py`) record for record: camera
//!   keyframes only, the default visibility filter admits everything (also `''`), corners with
//!   depth `z <= 0` are discarded, the box is the min/max of (convex hull of the projected corners)
//!   ∩ the 1600×900 canvas, no other filter. Where the devkit crashes (a hull or intersection that
//!   degenerates to a point or a segment) the box is dropped and counted.
//! * [`convert`]: one camera's keyframes as Argoverse-HD-style sequences (one per scene, ordered by
//!   time), with the 23 nuScenes-H classes of SPEC §5.8 as category ids 0..22 and the frame rate
//!   the timestamps give.

pub mod geometry;
pub mod tables;

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Serialize;
use serde_json::{json, Value};

pub use geometry::{Box3, BoxOutcome, Quat, CANVAS};
pub use tables::NuScenes;

use crate::DataError;

/// The nuScenes-H 2D classes in SPEC §5.8's order (= category ids 0..22): (short name, nuScenes
/// category).
pub const CATEGORIES: [(&str, &str); 23] = [
    ("adult", "human.pedestrian.adult"),
    ("child", "human.pedestrian.child"),
    ("wheelchair", "human.pedestrian.wheelchair"),
    ("stroller", "human.pedestrian.stroller"),
    ("personal_mobility", "human.pedestrian.personal_mobility"),
    ("police_officer", "human.pedestrian.police_officer"),
    (
        "construction_worker",
        "human.pedestrian.construction_worker",
    ),
    ("animal", "animal"),
    ("car", "vehicle.car"),
    ("motorcycle", "vehicle.motorcycle"),
    ("bicycle", "vehicle.bicycle"),
    ("bus.bendy", "vehicle.bus.bendy"),
    ("bus.rigid", "vehicle.bus.rigid"),
    ("truck", "vehicle.truck"),
    ("construction", "vehicle.construction"),
    ("emergency.ambulance", "vehicle.emergency.ambulance"),
    ("emergency.police", "vehicle.emergency.police"),
    ("trailer", "vehicle.trailer"),
    ("barrier", "movable_object.barrier"),
    ("trafficcone", "movable_object.trafficcone"),
    ("pushable_pullable", "movable_object.pushable_pullable"),
    ("debris", "movable_object.debris"),
    ("bicycle_rack", "static_object.bicycle_rack"),
];

/// The category id (0..22) of a full nuScenes category name.
pub fn category_id(nuscenes_name: &str) -> Option<usize> {
    CATEGORIES.iter().position(|(_, n)| *n == nuscenes_name)
}

/// The visibility filter (`--visibilities` of the devkit script).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum Visibilities {
    /// Every annotation, including those with visibility `''`: what the devkit's default
    /// `['', '1', '2', '3', '4']` admits on nuScenes data.
    #[default]
    All,
    /// Only these visibility tokens (a string comparison; `""` is the empty token).
    Only(Vec<String>),
}

impl Visibilities {
    pub fn admits(&self, token: &str) -> bool {
        match self {
            Self::All => true,
            Self::Only(v) => v.iter().any(|t| t == token),
        }
    }

    /// `all`, or a comma-separated list of tokens such as `1,2,3,4`; `empty` (or `''`) names the
    /// empty token.
    pub fn parse(s: &str) -> Result<Self, String> {
        let s = s.trim();
        if s.eq_ignore_ascii_case("all") {
            return Ok(Self::All);
        }
        let mut v = Vec::new();
        for item in s.split(',') {
            let t = item.trim();
            match t {
                "empty" | "''" | "\"\"" => v.push(String::new()),
                "" => {
                    return Err(format!(
                        "{s:?}: empty item in the visibility list (write `empty` for annotations without a visibility, or `all`)"
                    ))
                }
                t => v.push(t.to_string()),
            }
        }
        Ok(Self::Only(v))
    }

    /// The tokens as a JSON value (`"all"` or a list).
    fn describe(&self) -> Value {
        match self {
            Self::All => json!("all"),
            Self::Only(v) => json!(v),
        }
    }
}

/// One annotation seen from one camera keyframe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projected {
    /// Row of the sample_data table.
    pub sample_data: usize,
    /// Row of the sample_annotation table.
    pub annotation: usize,
    /// The 8 box corners in the camera frame (corner order of the devkit's `Box.corners()`).
    pub corners_cam: [geometry::Vec3; 8],
    pub outcome: BoxOutcome,
}

/// The 3×3 intrinsic of a calibrated sensor, or an error naming it.
fn intrinsic(db: &NuScenes, cs: usize) -> Result<geometry::Mat3, DataError> {
    let c = &db.calibrated_sensor[cs];
    let k = &c.camera_intrinsic;
    if k.len() != 3 || k.iter().any(|r| r.len() != 3) {
        return Err(DataError::invalid(
            db.dir.join("calibrated_sensor.json").display().to_string(),
            format!(
                "row {cs} (token {:?}): camera_intrinsic must be 3x3 for a camera, got {k:?}",
                c.token
            ),
        ));
    }
    Ok([
        [k[0][0], k[0][1], k[0][2]],
        [k[1][0], k[1][1], k[1][2]],
        [k[2][0], k[2][1], k[2][2]],
    ])
}

/// Annotation `a` in camera keyframe `sd`: global → ego (the ego pose of `sd`) → camera, then
/// [`geometry::box_2d`] on the 1600×900 canvas.
pub fn project_annotation(db: &NuScenes, sd: usize, a: usize) -> Result<Projected, DataError> {
    let ann = &db.sample_annotation[a];
    let pose = &db.ego_pose[db.sd_pose[sd]];
    let cs_i = db.sd_cs[sd];
    let cs = &db.calibrated_sensor[cs_i];
    let k = intrinsic(db, cs_i)?;
    let b = Box3 {
        center: ann.translation,
        wlh: ann.size,
        orientation: Quat::new(ann.rotation),
    }
    .into_frame(&pose.translation, &Quat::new(pose.rotation))
    .into_frame(&cs.translation, &Quat::new(cs.rotation));
    let corners_cam = b.corners();
    Ok(Projected {
        sample_data: sd,
        annotation: a,
        corners_cam,
        outcome: geometry::box_2d(&corners_cam, &k, CANVAS),
    })
}

/// Whether sample_data row `sd` is a camera keyframe (of `channel`, when given).
pub fn is_camera_keyframe(db: &NuScenes, sd: usize, channel: Option<&str>) -> bool {
    let s = db.sd_sensor(sd);
    db.sample_data[sd].is_key_frame
        && s.modality == "camera"
        && channel.is_none_or(|c| s.channel == c)
}

/// The devkit's export: every camera keyframe (of `channel`, or all cameras) in sample_data table
/// order, with every annotation of its sample that passes `vis`, in sample_annotation table order.
/// Dropped boxes are included with their outcome; the devkit's records are the
/// [`BoxOutcome::Kept`] ones.
pub fn export(
    db: &NuScenes,
    channel: Option<&str>,
    vis: &Visibilities,
) -> Result<Vec<Projected>, DataError> {
    let mut out = Vec::new();
    for sd in 0..db.sample_data.len() {
        if !is_camera_keyframe(db, sd, channel) {
            continue;
        }
        for &a in &db.sample_anns[db.sd_sample[sd]] {
            if vis.admits(&db.sample_annotation[a].visibility_token) {
                out.push(project_annotation(db, sd, a)?);
            }
        }
    }
    Ok(out)
}

/// Where the converter puts the images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ImageMode {
    /// Symbolic links to the dataroot's files (a copy on systems without symlinks).
    #[default]
    Link,
    Copy,
    /// Write annotations only.
    None,
}

/// Options of [`convert`].
#[derive(Debug, Clone, PartialEq)]
pub struct ConvertOptions {
    /// The camera channel (the paper: `CAM_FRONT`).
    pub camera: String,
    pub visibilities: Visibilities,
    /// The annotation file's stem under `Argoverse-HD/annotations/`.
    pub split: String,
    /// Convert only these scenes (by name); `None` = all.
    pub scenes: Option<Vec<String>>,
    pub images: ImageMode,
    /// Replace an existing annotation file of the same split.
    pub force: bool,
}

impl Default for ConvertOptions {
    fn default() -> Self {
        Self {
            camera: "CAM_FRONT".into(),
            visibilities: Visibilities::All,
            split: "val".into(),
            scenes: None,
            images: ImageMode::Link,
            force: false,
        }
    }
}

/// Counts of annotations that did not become boxes.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct Drops {
    /// Rejected by the visibility filter.
    pub visibility: usize,
    /// All 8 corners at depth `z <= 0`.
    pub no_corner_in_front: usize,
    /// The hull of the projected corners misses the canvas.
    pub hull_outside_image: usize,
    /// Hull or intersection is a point or a segment (the devkit crashes on these).
    pub degenerate: usize,
    /// Kept by the rule but of a category outside SPEC §5.8's 23 (by nuScenes name).
    pub unmapped_category: BTreeMap<String, usize>,
}

/// What [`convert`] did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ConvertSummary {
    pub version: String,
    pub camera: String,
    pub split: String,
    /// The annotation file written.
    pub annotations: String,
    pub scenes: usize,
    pub frames: usize,
    pub boxes: usize,
    /// (id, short name, boxes), ids 0..22.
    pub boxes_per_category: Vec<(usize, String, usize)>,
    pub drops: Drops,
    /// The nominal frame rate written to the file (`fps`): the measured one rounded to a whole
    /// number when within 3 % of it.
    pub fps: Option<f64>,
    /// 1 / mean interval between consecutive frames of a scene.
    pub fps_measured: Option<f64>,
    pub frame_interval_ms_min: Option<f64>,
    pub frame_interval_ms_max: Option<f64>,
    pub images_written: usize,
    pub warnings: Vec<String>,
}

/// A timestamp as JSON: an integer when it is one (nuScenes), else the float (nuScenes-H rows).
fn ts_json(t: f64) -> Value {
    if t.fract() == 0.0 && t.abs() < 9.0e15 {
        json!(t as i64)
    } else {
        json!(t)
    }
}

/// The converted split in memory: the annotation file's JSON, the image copies to make
/// (dataroot-relative source, output path relative to the tracking root), and the summary.
#[derive(Debug, Clone)]
pub struct Converted {
    pub json: Value,
    pub images: Vec<(PathBuf, PathBuf)>,
    pub summary: ConvertSummary,
}

/// Convert a loaded table set (no file is written).
pub fn build(db: &NuScenes, opts: &ConvertOptions) -> Result<Converted, DataError> {
    let origin = db.dir.display().to_string();
    let cams = db.camera_channels();
    if !cams.contains(&opts.camera) {
        return Err(DataError::invalid(
            &origin,
            format!(
                "no camera channel {:?} in sensor.json (cameras: {})",
                opts.camera,
                cams.join(", ")
            ),
        ));
    }
    let mut warnings = Vec::new();
    // Scenes to convert.
    let wanted: Option<Vec<usize>> = match &opts.scenes {
        None => None,
        Some(names) => {
            let mut v = Vec::new();
            for n in names {
                let Some(i) = db.scene.iter().position(|s| s.name == *n) else {
                    let have: Vec<&str> =
                        db.scene.iter().map(|s| s.name.as_str()).take(12).collect();
                    return Err(DataError::invalid(
                        &origin,
                        format!(
                            "no scene named {n:?} in scene.json (scenes: {}{})",
                            have.join(", "),
                            if db.scene.len() > 12 { ", ..." } else { "" }
                        ),
                    ));
                };
                v.push(i);
            }
            Some(v)
        }
    };
    // Camera keyframes per scene, ordered by time.
    let mut frames_of: Vec<Vec<usize>> = vec![Vec::new(); db.scene.len()];
    for sd in 0..db.sample_data.len() {
        if is_camera_keyframe(db, sd, Some(&opts.camera)) {
            frames_of[db.sd_scene(sd)].push(sd);
        }
    }
    for f in &mut frames_of {
        f.sort_by(|&a, &b| {
            let (x, y) = (&db.sample_data[a], &db.sample_data[b]);
            x.timestamp
                .total_cmp(&y.timestamp)
                .then(x.token.cmp(&y.token))
        });
    }
    let mut scenes: Vec<usize> = (0..db.scene.len())
        .filter(|&s| wanted.as_ref().is_none_or(|w| w.contains(&s)))
        .collect();
    for &s in &scenes {
        if frames_of[s].is_empty() {
            warnings.push(format!(
                "scene {} has no {} keyframe: left out",
                db.scene[s].name, opts.camera
            ));
        }
    }
    scenes.retain(|&s| !frames_of[s].is_empty());
    scenes.sort_by(|&a, &b| {
        let (ta, tb) = (
            db.sample_data[frames_of[a][0]].timestamp,
            db.sample_data[frames_of[b][0]].timestamp,
        );
        ta.total_cmp(&tb)
            .then(db.scene[a].name.cmp(&db.scene[b].name))
    });

    let mut images = Vec::new();
    let mut annotations = Vec::new();
    let mut copies = Vec::new();
    let mut sequences = Vec::new();
    let mut seq_dirs = Vec::new();
    let mut drops = Drops::default();
    let mut per_cat = [0usize; 23];
    let mut tracks: HashMap<usize, usize> = HashMap::new();
    let mut intervals: Vec<f64> = Vec::new();
    let mut size_warned = false;
    for (sid, &s) in scenes.iter().enumerate() {
        let scene = &db.scene[s];
        let seq_dir = format!("{}/{}/{}", opts.split, scene.name, opts.camera);
        sequences.push(scene.name.clone());
        for (fid, &sd) in frames_of[s].iter().enumerate() {
            let rec = &db.sample_data[sd];
            if fid > 0 {
                intervals.push(rec.timestamp - db.sample_data[frames_of[s][fid - 1]].timestamp);
            }
            let (w, h) = if rec.width > 0.0 && rec.height > 0.0 {
                (rec.width, rec.height)
            } else {
                CANVAS
            };
            if (w, h) != CANVAS && !size_warned {
                size_warned = true;
                warnings.push(format!(
                    "sample_data {:?} is {w}x{h}; boxes are clipped to the devkit's fixed 1600x900 canvas",
                    rec.token
                ));
            }
            let name = Path::new(&rec.filename)
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| rec.filename.clone());
            let image_id = images.len();
            images.push(json!({
                "id": image_id,
                "width": w,
                "height": h,
                "sid": sid,
                "fid": fid,
                "name": name,
                "sample_data_token": rec.token,
                "sample_token": db.sample[db.sd_sample[sd]].token,
                "timestamp": ts_json(rec.timestamp),
                "nuscenes_filename": rec.filename,
            }));
            copies.push((
                PathBuf::from(&rec.filename),
                Path::new(&seq_dir).join(&name),
            ));
            for &a in &db.sample_anns[db.sd_sample[sd]] {
                let ann = &db.sample_annotation[a];
                if !opts.visibilities.admits(&ann.visibility_token) {
                    drops.visibility += 1;
                    continue;
                }
                let p = project_annotation(db, sd, a)?;
                let [x1, y1, x2, y2] = match p.outcome {
                    BoxOutcome::Kept(b) => b,
                    BoxOutcome::NoCornerInFront => {
                        drops.no_corner_in_front += 1;
                        continue;
                    }
                    BoxOutcome::HullOutsideImage => {
                        drops.hull_outside_image += 1;
                        continue;
                    }
                    BoxOutcome::Degenerate => {
                        drops.degenerate += 1;
                        continue;
                    }
                };
                let full = db.ann_category(a);
                let Some(cat) = category_id(full) else {
                    *drops.unmapped_category.entry(full.to_string()).or_default() += 1;
                    continue;
                };
                per_cat[cat] += 1;
                let next_track = tracks.len();
                let track = *tracks.entry(db.ann_instance[a]).or_insert(next_track);
                let (bw, bh) = (x2 - x1, y2 - y1);
                // Ids from 1: pycocotools (and so our evaluator, SPEC §6.1 rule 7) takes a match
                // with GT id 0 for "unmatched".
                annotations.push(json!({
                    "id": annotations.len() + 1,
                    "image_id": image_id,
                    "category_id": cat,
                    "bbox": [x1, y1, bw, bh],
                    "area": bw * bh,
                    "iscrowd": 0,
                    "track": track,
                    "nuscenes_category": full,
                    "sample_annotation_token": ann.token,
                    "instance_token": ann.instance_token,
                    "visibility_token": ann.visibility_token,
                    "num_lidar_pts": ann.num_lidar_pts,
                }));
            }
        }
        seq_dirs.push(seq_dir);
    }
    if drops.degenerate > 0 {
        warnings.push(format!(
            "{} box(es) dropped whose hull or intersection with the image is a point or a segment (the nuScenes devkit crashes on these)",
            drops.degenerate
        ));
    }
    if !drops.unmapped_category.is_empty() {
        warnings.push(format!(
            "{} box(es) dropped of categories outside the 23 nuScenes-H classes: {:?}",
            drops.unmapped_category.values().sum::<usize>(),
            drops.unmapped_category
        ));
    }
    // Frame rate: 1 / mean interval (microseconds) over all scenes, i.e. total time span / frame
    // steps. Not the median: nuScenes-H's interpolated sample_data timestamps alternate five steps
    // of ~90 ms with one of ~52 ms (they run from the camera's keyframe time to the next *sample*
    // time), while the mean is the 83.3 ms of 12 Hz.
    let mut iv = intervals.clone();
    iv.sort_by(f64::total_cmp);
    let mean = (!iv.is_empty()).then(|| iv.iter().sum::<f64>() / iv.len() as f64);
    let fps_measured = mean.filter(|m| *m > 0.0).map(|m| 1e6 / m);
    let fps = fps_measured.map(|f| {
        let r = f.round();
        if r > 0.0 && (f - r).abs() <= 0.03 * r {
            r
        } else {
            (f * 100.0).round() / 100.0
        }
    });
    if fps.is_none() {
        warnings.push(
            "no scene has two frames: the frame rate is unknown (no \"fps\" written)".to_string(),
        );
    }
    let categories: Vec<Value> = CATEGORIES
        .iter()
        .enumerate()
        .map(|(i, (short, full))| json!({"id": i, "name": short, "nuscenes_name": full}))
        .collect();
    let boxes = annotations.len();
    let summary = ConvertSummary {
        version: db.version.clone(),
        camera: opts.camera.clone(),
        split: opts.split.clone(),
        annotations: String::new(),
        scenes: sequences.len(),
        frames: images.len(),
        boxes,
        boxes_per_category: CATEGORIES
            .iter()
            .enumerate()
            .map(|(i, (s, _))| (i, s.to_string(), per_cat[i]))
            .collect(),
        drops,
        fps,
        fps_measured,
        frame_interval_ms_min: iv.first().map(|v| v / 1000.0),
        frame_interval_ms_max: iv.last().map(|v| v / 1000.0),
        images_written: 0,
        warnings,
    };
    let mut root = serde_json::Map::new();
    root.insert(
        "info".into(),
        json!({
            "description": format!(
                "nuScenes {} {} keyframes as 2D boxes (nuscenes-devkit export_2d_annotations_as_json rule), converted by dyronet data convert-nuscenes",
                db.version, opts.camera
            ),
            "nuscenes_version": db.version,
            "camera": opts.camera,
            "visibilities": opts.visibilities.describe(),
            "canvas": [CANVAS.0, CANVAS.1],
            "fps_measured": fps_measured,
            "drops": serde_json::to_value(&summary.drops).unwrap_or(Value::Null),
        }),
    );
    if let Some(f) = fps {
        root.insert("fps".into(), json!(f));
    }
    root.insert("images".into(), Value::Array(images));
    root.insert("annotations".into(), Value::Array(annotations));
    root.insert("categories".into(), Value::Array(categories));
    root.insert("sequences".into(), json!(sequences));
    root.insert("seq_dirs".into(), json!(seq_dirs));
    Ok(Converted {
        json: Value::Object(root),
        images: copies,
        summary,
    })
}

/// Load `<dataroot>/<version>`, convert it and write `<out>/Argoverse-HD/annotations/<split>.json`
/// plus the images under `<out>/Argoverse-1.1/tracking/<split>/<scene>/<camera>/`.
pub fn convert(
    dataroot: &Path,
    version: &str,
    out: &Path,
    opts: &ConvertOptions,
) -> Result<ConvertSummary, DataError> {
    let db = NuScenes::load(dataroot, version)?;
    let conv = build(&db, opts)?;
    let ann = crate::argoverse::Layout::argoverse(out, &opts.split);
    if ann.annotations.exists() && !opts.force {
        return Err(DataError::invalid(
            ann.annotations.display().to_string(),
            "exists already (use --force to replace it, or another --split)",
        ));
    }
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DataError::Io { path, source }
    };
    // Images first: a missing source is an error before anything is written.
    if opts.images != ImageMode::None {
        if let Some((src, _)) = conv
            .images
            .iter()
            .find(|(src, _)| !dataroot.join(src).is_file())
        {
            let n = conv
                .images
                .iter()
                .filter(|(s, _)| !dataroot.join(s).is_file())
                .count();
            return Err(DataError::invalid(
                dataroot.join(src).display().to_string(),
                format!(
                    "image file missing ({n} of {} frames' files are; use --images none to write the annotations only)",
                    conv.images.len()
                ),
            ));
        }
    }
    let mut summary = conv.summary;
    if opts.images != ImageMode::None {
        let abs_root = std::fs::canonicalize(dataroot).map_err(io(dataroot))?;
        for (src, dst) in &conv.images {
            let dst = ann.image_root.join(dst);
            if let Some(parent) = dst.parent() {
                std::fs::create_dir_all(parent).map_err(io(parent))?;
            }
            if dst.symlink_metadata().is_ok() {
                std::fs::remove_file(&dst).map_err(io(&dst))?;
            }
            let from = abs_root.join(src);
            match opts.images {
                ImageMode::Link => link(&from, &dst).map_err(io(&dst))?,
                _ => {
                    std::fs::copy(&from, &dst).map_err(io(&dst))?;
                }
            }
            summary.images_written += 1;
        }
    }
    if let Some(parent) = ann.annotations.parent() {
        std::fs::create_dir_all(parent).map_err(io(parent))?;
    }
    let f = std::fs::File::create(&ann.annotations).map_err(io(&ann.annotations))?;
    let mut w = std::io::BufWriter::new(f);
    serde_json::to_writer(&mut w, &conv.json)
        .map_err(std::io::Error::from)
        .and_then(|()| w.flush())
        .map_err(io(&ann.annotations))?;
    summary.annotations = ann.annotations.display().to_string();
    Ok(summary)
}

#[cfg(unix)]
fn link(from: &Path, to: &Path) -> std::io::Result<()> {
    std::os::unix::fs::symlink(from, to)
}

#[cfg(not(unix))]
fn link(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::copy(from, to).map(|_| ())
}
