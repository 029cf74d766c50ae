//! nuScenes → 2D: parity with the nuscenes-devkit's own exports (`../shared/fixtures/nuscenes_2d`),
//! per-box parity with its diagnostics (corners, drops), the converted Argoverse-HD split through
//! the dataset checker, and broken table sets.
//!
//! Cases are discovered: every directory `nuscenes_2d*` under the fixtures root with a
//! `manifest.json`; every export file its manifest lists whose name says what it is
//! (`h12_*` = the nuScenes-H version, `kf2hz_*` = the plain one; `default` or `vis_<tokens>`;
//! `_cam_front` = CAM_FRONT only).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use dyronet_data::argoverse::{check, CheckOptions, Layout};
use dyronet_data::fixtures;
use dyronet_data::nuscenes::{
    self, build, convert, export, BoxOutcome, ConvertOptions, NuScenes, Visibilities,
};
use serde_json::Value;

const TOL: f64 = 1e-6;

fn whole_rate<'a>(frames: impl Iterator<Item = &'a Value>) -> f64 {
    fixtures::export_frame_rate(frames).unwrap_or_else(|e| panic!("{e}"))
}

fn cases() -> Vec<PathBuf> {
    let root = fixtures::root();
    let rd = std::fs::read_dir(&root).unwrap_or_else(|e| {
        panic!(
            "fixtures root {} is missing ({e}); set DYRONET_FIXTURES",
            root.display()
        )
    });
    let mut v: Vec<PathBuf> = rd
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("nuscenes_2d"))
                && p.join("manifest.json").is_file()
        })
        .collect();
    v.sort();
    assert!(
        !v.is_empty(),
        "no nuscenes_2d* fixture with a manifest.json under {}",
        root.display()
    );
    v
}

fn read_json(p: &Path) -> Value {
    let t = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&t).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn s(v: &Value) -> &str {
    v.as_str().unwrap_or_else(|| panic!("not a string: {v}"))
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

struct ExportFile {
    path: PathBuf,
    version: String,
    vis: Visibilities,
    channel: Option<&'static str>,
    count: usize,
}

/// The devkit exports a manifest lists, with what its file name says about them.
fn export_files(case: &Path) -> Vec<ExportFile> {
    let m = read_json(&case.join("manifest.json"));
    let counts = m["record_counts"]
        .as_object()
        .unwrap_or_else(|| panic!("{}: no record_counts", case.display()));
    let mut out = Vec::new();
    for (name, count) in counts {
        let Some(stem) = name.strip_suffix(".json") else {
            continue;
        };
        let (version, rest) = if let Some(r) = stem.strip_prefix("h12_") {
            (s(&m["h_version"]), r)
        } else if let Some(r) = stem.strip_prefix("kf2hz_") {
            (s(&m["base_version"]), r)
        } else {
            continue;
        };
        let (rest, channel) = match rest.strip_suffix("_cam_front") {
            Some(r) => (r, Some("CAM_FRONT")),
            None => (rest, None),
        };
        let vis = if rest == "default" {
            Visibilities::All
        } else if let Some(d) = rest.strip_prefix("vis_") {
            if !d.chars().all(|c| c.is_ascii_digit()) {
                continue;
            }
            Visibilities::Only(d.chars().map(String::from).collect())
        } else {
            continue;
        };
        out.push(ExportFile {
            path: case.join("expected").join(name),
            version: version.to_string(),
            vis,
            channel,
            count: count.as_u64().unwrap_or(u64::MAX) as usize,
        });
    }
    out
}

fn load(case: &Path, version: &str) -> NuScenes {
    NuScenes::load(&case.join("dataroot"), version).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn every_devkit_export_is_reproduced_record_for_record() {
    for case in cases() {
        let files = export_files(&case);
        let m = read_json(&case.join("manifest.json"));
        for v in [s(&m["h_version"]), s(&m["base_version"])] {
            assert!(
                files.iter().any(|e| e.version == v),
                "{}: no export of version {v} in the manifest",
                case.display()
            );
        }
        let mut dbs: HashMap<String, NuScenes> = HashMap::new();
        for ef in &files {
            let db = dbs
                .entry(ef.version.clone())
                .or_insert_with(|| load(&case, &ef.version));
            let want = read_json(&ef.path);
            let want = want.as_array().expect("a list of records");
            assert_eq!(want.len(), ef.count, "{}", ef.path.display());
            let got: Vec<_> = export(db, ef.channel, &ef.vis)
                .unwrap_or_else(|e| panic!("{e}"))
                .into_iter()
                .filter_map(|p| match p.outcome {
                    BoxOutcome::Kept(b) => Some((p, b)),
                    _ => None,
                })
                .collect();
            // Same records in the same order (sample_data table order, then annotation order).
            assert_eq!(
                got.len(),
                want.len(),
                "{}: {} records, devkit {}",
                ef.path.display(),
                got.len(),
                want.len()
            );
            let mut worst = 0.0f64;
            for (i, ((p, b), w)) in got.iter().zip(want).enumerate() {
                let sd = &db.sample_data[p.sample_data];
                let a = &db.sample_annotation[p.annotation];
                let at = format!("{} [{i}]", ef.path.display());
                assert_eq!(sd.token, s(&w["sample_data_token"]), "{at}");
                assert_eq!(a.token, s(&w["sample_annotation_token"]), "{at}");
                assert_eq!(sd.filename, s(&w["filename"]), "{at}");
                assert_eq!(
                    db.ann_category(p.annotation),
                    s(&w["category_name"]),
                    "{at}"
                );
                assert_eq!(a.visibility_token, s(&w["visibility_token"]), "{at}");
                assert_eq!(a.instance_token, s(&w["instance_token"]), "{at}");
                assert_eq!(Some(a.num_lidar_pts), w["num_lidar_pts"].as_i64(), "{at}");
                let wb = w["bbox_corners"].as_array().expect("bbox_corners");
                for k in 0..4 {
                    let d = (b[k] - f(&wb[k])).abs();
                    worst = worst.max(d);
                    assert!(d <= TOL, "{at}: bbox {b:?} vs devkit {wb:?}");
                }
            }
            eprintln!(
                "{}: {} records, max |bbox - devkit| = {worst:.2e} px",
                ef.path.display(),
                got.len()
            );
        }
    }
}

#[test]
fn every_box_matches_the_diagnostics_corners_and_drop_reason() {
    for case in cases() {
        let m = read_json(&case.join("manifest.json"));
        let db = load(&case, s(&m["h_version"]));
        let sd_of: HashMap<&str, usize> = db
            .sample_data
            .iter()
            .enumerate()
            .map(|(i, r)| (r.token.as_str(), i))
            .collect();
        let ann_of: HashMap<&str, usize> = db
            .sample_annotation
            .iter()
            .enumerate()
            .map(|(i, r)| (r.token.as_str(), i))
            .collect();
        let diag = read_json(&case.join("diagnostics.json"));
        let diag = diag.as_array().expect("list");
        let channels: std::collections::BTreeSet<&str> =
            diag.iter().map(|d| s(&d["channel"])).collect();
        // The diagnostics hold every frame x annotation of their channel(s), whatever the visibility.
        let mut expected_pairs = 0;
        for c in &channels {
            expected_pairs += export(&db, Some(c), &Visibilities::All)
                .expect("export")
                .len();
        }
        assert_eq!(diag.len(), expected_pairs, "{}", case.display());
        let mut statuses: HashMap<String, usize> = HashMap::new();
        for (i, d) in diag.iter().enumerate() {
            let at = format!("diagnostics[{i}] ({})", s(&d["role"]));
            let sd = sd_of[s(&d["sample_data_token"])];
            let a = ann_of[s(&d["sample_annotation_token"])];
            let p = nuscenes::project_annotation(&db, sd, a).expect("project");
            for (k, c) in d["corners_cam"]
                .as_array()
                .expect("corners")
                .iter()
                .enumerate()
            {
                for j in 0..3 {
                    let want = f(&c[j]);
                    assert!(
                        (p.corners_cam[k][j] - want).abs() <= 1e-9 * want.abs().max(1.0),
                        "{at}: corner {k} {:?} vs {c}",
                        p.corners_cam[k]
                    );
                }
            }
            let in_front: Vec<u64> = (0..8u64)
                .filter(|&k| p.corners_cam[k as usize][2] > 0.0)
                .collect();
            let want_front: Vec<u64> = d["in_front"]
                .as_array()
                .expect("in_front")
                .iter()
                .filter_map(Value::as_u64)
                .collect();
            assert_eq!(in_front, want_front, "{at}");
            assert_eq!(p.outcome.label(), s(&d["status"]), "{at}");
            *statuses.entry(p.outcome.label().to_string()).or_default() += 1;
            if let BoxOutcome::Kept(b) = p.outcome {
                let wb = d["bbox_corners"].as_array().expect("bbox");
                for k in 0..4 {
                    assert!((b[k] - f(&wb[k])).abs() <= TOL, "{at}: {b:?} vs {wb:?}");
                }
                // Not the clamp of the corner min/max where the fixture says they differ.
                let naive = d["naive_clip_bbox"].as_array().expect("naive");
                let differs = (0..4).any(|k| (b[k] - f(&naive[k])).abs() > 1.0);
                assert_eq!(
                    differs,
                    f(&d["naive_minus_devkit_maxabs"]) > 1.0,
                    "{at}: {b:?} vs naive {naive:?}"
                );
            }
        }
        let cov = &m["coverage"];
        assert_eq!(
            statuses.get("kept").copied(),
            cov["kept_front"].as_u64().map(|v| v as usize)
        );
        assert_eq!(
            statuses.get("dropped_no_corner_in_front").copied(),
            cov["dropped_no_corner_front"].as_u64().map(|v| v as usize)
        );
        assert_eq!(
            statuses.get("dropped_hull_outside_image").copied(),
            cov["dropped_outside_front"].as_u64().map(|v| v as usize)
        );
        assert_eq!(statuses.get("dropped_degenerate"), None);
    }
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dyronet-nuscenes-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

/// The short name SPEC §5.8 gives a nuScenes category: the full name without its group prefix.
fn short_name(full: &str) -> &str {
    for p in [
        "human.pedestrian.",
        "vehicle.",
        "movable_object.",
        "static_object.",
    ] {
        if let Some(r) = full.strip_prefix(p) {
            return r;
        }
    }
    full
}

/// SPEC §5.8's table, ids 0..22.
const SPEC_CLASSES: [&str; 23] = [
    "adult",
    "child",
    "wheelchair",
    "stroller",
    "personal_mobility",
    "police_officer",
    "construction_worker",
    "animal",
    "car",
    "motorcycle",
    "bicycle",
    "bus.bendy",
    "bus.rigid",
    "truck",
    "construction",
    "emergency.ambulance",
    "emergency.police",
    "trailer",
    "barrier",
    "trafficcone",
    "pushable_pullable",
    "debris",
    "bicycle_rack",
];

#[test]
fn converted_splits_pass_the_checker_and_keep_every_cam_front_record() {
    for case in cases() {
        let m = read_json(&case.join("manifest.json"));
        let dataroot = case.join("dataroot");
        for (n, ef) in export_files(&case).into_iter().enumerate() {
            let out = tmp(&format!("conv-{n}"));
            let opts = ConvertOptions {
                visibilities: ef.vis.clone(),
                split: "val".into(),
                ..ConvertOptions::default()
            };
            let sum =
                convert(&dataroot, &ef.version, &out, &opts).unwrap_or_else(|e| panic!("{e}"));
            let layout = Layout::argoverse(&out, "val");
            let opts_c = CheckOptions {
                decode: true,
                ..CheckOptions::default()
            };
            let r = check(&layout, &opts_c, &|_, _| {}).expect("check");
            assert_eq!(r.problem_count(), 0, "{:?}", r.problems);
            assert_eq!(r.images_decoded, sum.frames);

            let gt = read_json(&layout.annotations);
            // Categories: SPEC §5.8 order.
            let cats = gt["categories"].as_array().expect("categories");
            let names: Vec<&str> = cats.iter().map(|c| s(&c["name"])).collect();
            assert_eq!(names, SPEC_CLASSES);
            for (i, c) in cats.iter().enumerate() {
                assert_eq!(c["id"].as_u64(), Some(i as u64));
            }
            // Frames: the expected CAM_FRONT frame list, scenes in time order, fid 0.. per scene.
            let images = gt["images"].as_array().expect("images");
            let frames = read_json(&case.join("expected/h12_cam_front_frames.json"));
            let frames = frames.as_array().expect("frames");
            let seqs: Vec<&str> = gt["sequences"]
                .as_array()
                .expect("sequences")
                .iter()
                .map(s)
                .collect();
            eprintln!(
                "{}: {} frames, {:?} boxes, fps {:?}",
                ef.path.display(),
                images.len(),
                gt["annotations"].as_array().map(Vec::len),
                gt["fps"]
            );
            // `eval stream` reads the stated rate.
            assert_eq!(
                dyronet_data::argoverse::stated_fps(&layout.annotations).expect("fps"),
                gt["fps"].as_f64()
            );
            if ef.version == s(&m["h_version"]) {
                assert_eq!(images.len(), frames.len());
                for (im, fr) in images.iter().zip(frames) {
                    assert_eq!(s(&im["sample_data_token"]), s(&fr["sample_data_token"]));
                    let sid = im["sid"].as_u64().expect("sid") as usize;
                    assert_eq!(seqs[sid], s(&fr["scene_name"]));
                    assert_eq!(im["width"].as_f64(), fr["width"].as_f64());
                }
                assert_eq!(
                    gt["fps"].as_f64(),
                    Some(whole_rate(frames.iter())),
                    "{}",
                    ef.path.display()
                );
            } else {
                // Plain nuScenes: the 2 Hz keyframes only.
                let kf = frames
                    .iter()
                    .filter(|f| s(&f["filename"]).starts_with("samples/"))
                    .count();
                assert_eq!(images.len(), kf);
                let keyframes = frames
                    .iter()
                    .filter(|f| s(&f["filename"]).starts_with("samples/"));
                assert_eq!(
                    gt["fps"].as_f64(),
                    Some(whole_rate(keyframes)),
                    "{}",
                    ef.path.display()
                );
            }
            let mut fid_prev: Option<(u64, u64)> = None;
            for im in images {
                let (sid, fid) = (
                    im["sid"].as_u64().expect("sid"),
                    im["fid"].as_u64().expect("fid"),
                );
                match fid_prev {
                    Some((ps, pf)) if ps == sid => assert_eq!(fid, pf + 1),
                    _ => assert_eq!(fid, 0),
                }
                fid_prev = Some((sid, fid));
            }
            // Boxes: exactly the devkit's CAM_FRONT records (all-camera exports are filtered by
            // the file path, `samples/CAM_FRONT/...`), ltwh of its corners.
            let want = read_json(&ef.path);
            let want: Vec<&Value> = want
                .as_array()
                .expect("records")
                .iter()
                .filter(|r| s(&r["filename"]).split('/').nth(1) == Some("CAM_FRONT"))
                .collect();
            if ef.channel == Some("CAM_FRONT") {
                assert_eq!(want.len(), ef.count);
            }
            let anns = gt["annotations"].as_array().expect("annotations");
            assert_eq!(anns.len(), want.len(), "{}", ef.path.display());
            assert_eq!(sum.boxes, want.len());
            // Annotation ids 1.. (a GT id 0 never counts as matched in COCOeval).
            for (j, a) in anns.iter().enumerate() {
                assert_eq!(a["id"].as_u64(), Some(j as u64 + 1));
            }
            let mut by_key: HashMap<(&str, &str), &Value> = HashMap::new();
            for a in anns {
                let im = &images[a["image_id"].as_u64().expect("image_id") as usize];
                let key = (
                    s(&im["sample_data_token"]),
                    s(&a["sample_annotation_token"]),
                );
                assert!(by_key.insert(key, a).is_none(), "duplicate {key:?}");
            }
            for w in &want {
                let key = (s(&w["sample_data_token"]), s(&w["sample_annotation_token"]));
                let a = by_key
                    .get(&key)
                    .unwrap_or_else(|| panic!("{}: record {key:?} missing", ef.path.display()));
                let c = w["bbox_corners"].as_array().expect("corners");
                let (x1, y1, x2, y2) = (f(&c[0]), f(&c[1]), f(&c[2]), f(&c[3]));
                let b = a["bbox"].as_array().expect("bbox");
                for (g, e) in b.iter().zip([x1, y1, x2 - x1, y2 - y1]) {
                    assert!((f(g) - e).abs() <= TOL, "{key:?}: {b:?} vs {c:?}");
                }
                assert!(
                    (f(&a["area"]) - (x2 - x1) * (y2 - y1)).abs() <= 1e-6 * f(&a["area"]).max(1.0)
                );
                let full = s(&w["category_name"]);
                assert_eq!(s(&a["nuscenes_category"]), full);
                let id = a["category_id"].as_u64().expect("category_id") as usize;
                assert_eq!(SPEC_CLASSES[id], short_name(full), "{key:?}");
            }
            // The summary counts what the file holds.
            let total: usize = sum.boxes_per_category.iter().map(|c| c.2).sum();
            assert_eq!(total, want.len());
            assert_eq!(sum.images_written, sum.frames);
            let _ = std::fs::remove_dir_all(&out);
        }
    }
}

/// A writable copy of one version directory.
fn copy_version(case: &Path, version: &str, dst: &Path) -> PathBuf {
    let to = dst.join(version);
    std::fs::create_dir_all(&to).expect("mkdir");
    for e in std::fs::read_dir(case.join("dataroot").join(version)).expect("read_dir") {
        let e = e.expect("entry");
        std::fs::copy(e.path(), to.join(e.file_name())).expect("copy");
    }
    to
}

fn edit_table(dir: &Path, table: &str, edit: impl FnOnce(&mut Vec<Value>)) {
    let p = dir.join(format!("{table}.json"));
    let mut v: Vec<Value> = serde_json::from_value(read_json(&p)).expect("list");
    edit(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).expect("json")).expect("write");
}

fn load_err(root: &Path, version: &str) -> String {
    match NuScenes::load(root, version) {
        Ok(_) => panic!("loading {} should fail", root.join(version).display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn broken_tables_give_errors_naming_table_and_token() {
    let case = &cases()[0];
    let m = read_json(&case.join("manifest.json"));
    let version = s(&m["base_version"]);
    let root = tmp("broken");

    // A missing version directory lists the versions there.
    let e = load_err(&case.join("dataroot"), "v9.9-none");
    assert!(e.contains("v9.9-none") && e.contains(version), "{e}");

    // A missing table file.
    let dir = copy_version(case, version, &root);
    std::fs::remove_file(dir.join("sample_annotation.json")).expect("rm");
    let e = load_err(&root, version);
    assert!(
        e.contains("sample_annotation.json") && e.contains("missing"),
        "{e}"
    );

    // A dangling reference: the table, the row's token and the missing token are named.
    let dir = copy_version(case, version, &root);
    let mut row_token = String::new();
    edit_table(&dir, "sample_data", |v| {
        row_token = s(&v[3]["token"]).to_string();
        v[3]["calibrated_sensor_token"] = Value::from("deadbeefdeadbeef");
    });
    let e = load_err(&root, version);
    assert!(
        e.contains("sample_data.json")
            && e.contains(&row_token)
            && e.contains("deadbeefdeadbeef")
            && e.contains("calibrated_sensor"),
        "{e}"
    );
    let dir = copy_version(case, version, &root);
    edit_table(&dir, "sample_annotation", |v| {
        v[5]["instance_token"] = Value::from("no-such-instance");
    });
    let e = load_err(&root, version);
    assert!(
        e.contains("sample_annotation.json")
            && e.contains("no-such-instance")
            && e.contains("`instance`"),
        "{e}"
    );

    // Bad JSON: file, line and column.
    let dir = copy_version(case, version, &root);
    let p = dir.join("ego_pose.json");
    let text = std::fs::read_to_string(&p).expect("read");
    std::fs::write(&p, &text[..text.len() / 2]).expect("write");
    let e = load_err(&root, version);
    assert!(e.contains("ego_pose.json:"), "{e}");

    // A missing field names the file and the field.
    let dir = copy_version(case, version, &root);
    edit_table(&dir, "sample_data", |v| {
        if let Some(o) = v[0].as_object_mut() {
            o.remove("filename");
        }
    });
    let e = load_err(&root, version);
    assert!(
        e.contains("sample_data.json") && e.contains("filename"),
        "{e}"
    );

    // Extra fields are fine (nuScenes-H rows carry several).
    let dir = copy_version(case, version, &root);
    edit_table(&dir, "scene", |v| {
        v[0]["something_new"] = serde_json::json!({"a": [1, 2]});
    });
    NuScenes::load(&root, version).unwrap_or_else(|e| panic!("{e}"));

    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn degenerate_boxes_are_dropped_and_counted() {
    let case = &cases()[0];
    let m = read_json(&case.join("manifest.json"));
    let version = s(&m["base_version"]);
    let root = tmp("degenerate");
    let dir = copy_version(case, version, &root);
    // The first CAM_FRONT record of the plain export becomes a zero-size box: its 8 corners
    // project to one point inside the image, where the devkit crashes.
    let want = read_json(&case.join("expected/kf2hz_default.json"));
    let first = want
        .as_array()
        .expect("records")
        .iter()
        .find(|r| s(&r["filename"]).contains("CAM_FRONT"))
        .expect("a CAM_FRONT record");
    let token = s(&first["sample_annotation_token"]).to_string();
    edit_table(&dir, "sample_annotation", |v| {
        for a in v.iter_mut() {
            if a["token"] == token.as_str() {
                a["size"] = serde_json::json!([0.0, 0.0, 0.0]);
            }
        }
    });
    let db = NuScenes::load(&root, version).expect("load");
    let conv = build(&db, &ConvertOptions::default()).expect("build");
    assert_eq!(conv.summary.drops.degenerate, 1);
    assert!(
        conv.summary
            .warnings
            .iter()
            .any(|w| w.contains("devkit crashes")),
        "{:?}",
        conv.summary.warnings
    );
    let anns = conv.json["annotations"].as_array().expect("annotations");
    assert!(anns
        .iter()
        .all(|a| a["sample_annotation_token"] != token.as_str()));
    // The intrinsic of a camera must be 3x3.
    edit_table(&dir, "calibrated_sensor", |v| {
        for c in v.iter_mut() {
            if c["camera_intrinsic"]
                .as_array()
                .is_some_and(|k| k.len() == 3)
            {
                c["camera_intrinsic"] = serde_json::json!([[1.0, 0.0], [0.0, 1.0]]);
            }
        }
    });
    let db = NuScenes::load(&root, version).expect("load");
    let e = build(&db, &ConvertOptions::default())
        .expect_err("bad intrinsic")
        .to_string();
    assert!(
        e.contains("calibrated_sensor.json") && e.contains("camera_intrinsic"),
        "{e}"
    );
    // An unknown camera or scene is named with what exists.
    let e = build(
        &db,
        &ConvertOptions {
            camera: "CAM_SIDE".into(),
            ..ConvertOptions::default()
        },
    )
    .expect_err("camera")
    .to_string();
    assert!(e.contains("CAM_SIDE") && e.contains("CAM_FRONT"), "{e}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn stated_fps_is_optional_and_must_be_positive() {
    let d = tmp("fps");
    let p = d.join("a.json");
    std::fs::write(&p, r#"{"images": [], "categories": []}"#).expect("write");
    assert_eq!(dyronet_data::argoverse::stated_fps(&p).expect("read"), None);
    std::fs::write(&p, r#"{"fps": -3, "images": []}"#).expect("write");
    let e = dyronet_data::argoverse::stated_fps(&p)
        .expect_err("negative")
        .to_string();
    assert!(e.contains("a.json") && e.contains("fps"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn visibility_lists_parse() {
    assert_eq!(Visibilities::parse("all"), Ok(Visibilities::All));
    assert_eq!(
        Visibilities::parse("1, 2,3,4"),
        Ok(Visibilities::Only(vec![
            "1".into(),
            "2".into(),
            "3".into(),
            "4".into()
        ]))
    );
    assert_eq!(
        Visibilities::parse("empty,4"),
        Ok(Visibilities::Only(vec![String::new(), "4".into()]))
    );
    assert!(Visibilities::parse("1,,2").is_err());
    assert!(Visibilities::All.admits(""));
    assert!(!Visibilities::Only(vec!["1".into()]).admits(""));
}
