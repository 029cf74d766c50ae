//! `dyronet data convert-nuscenes` on the nuScenes-H fixture, then `data check`, `eval coco` and
//! `eval stream` (which takes the frame rate from the converted file) on its output.

mod common;
use common::*;
use std::path::{Path, PathBuf};

use dyronet_data::fixtures;
use serde_json::{json, Value};

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dyronet-cli-nusc-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

fn p(p: &Path) -> &str {
    p.to_str().expect("utf8 path")
}

#[test]
fn convert_nuscenes_then_check_and_evaluate() {
    let case = fixtures::root().join("nuscenes_2d");
    let manifest = case.join("manifest.json");
    assert!(
        manifest.is_file(),
        "fixture {} is missing; set DYRONET_FIXTURES",
        manifest.display()
    );
    let m = read_json(&manifest);
    let version = m["h_version"].as_str().expect("h_version");
    let want_boxes = m["record_counts"]["h12_default_cam_front.json"]
        .as_u64()
        .expect("count");
    let want_frames = m["record_counts"]["h12_cam_front_frames.json"]
        .as_u64()
        .expect("frame count");
    let want_scenes = m["scenes"].as_array().expect("scenes").len();
    // What the devkit dropped, from its own per-box diagnostics (CAM_FRONT, the default camera).
    let diagnostics = read_json(&case.join("diagnostics.json"));
    let status_count = |status: &str| {
        diagnostics
            .as_array()
            .expect("diagnostics")
            .iter()
            .filter(|d| d["channel"] == "CAM_FRONT" && d["status"] == status)
            .count()
    };
    let no_front = status_count("dropped_no_corner_in_front");
    let outside = status_count("dropped_hull_outside_image");
    assert_eq!(
        status_count("kept") as u64,
        want_boxes,
        "the fixture's diagnostics and record counts agree"
    );
    // The frame rate: the mean interval of the exported CAM_FRONT frames, scene by scene.
    let frames_file = read_json(&case.join("expected/h12_cam_front_frames.json"));
    let want_fps = fixtures::export_frame_rate(frames_file.as_array().expect("frames"))
        .unwrap_or_else(|e| panic!("{e}"));
    // Boxes where the devkit crashes (a degenerate hull): the manifest's coverage counts them.
    let degenerate = m["coverage"]["crash_configs"]
        .as_u64()
        .expect("crash_configs");
    let dir = tmpdir("convert");
    let out = dir.join("out");
    let dataroot = case.join("dataroot");
    let args = [
        "data",
        "convert-nuscenes",
        "--dataroot",
        p(&dataroot),
        "--version",
        version,
        "--out",
        p(&out),
    ];
    let o = dyronet(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    assert!(
        s.contains(&format!(
            "scenes {want_scenes}  frames {want_frames}  boxes {want_boxes}"
        )),
        "{s}"
    );
    assert!(s.contains(&format!("frame rate {want_fps} Hz")), "{s}");
    assert!(
        s.contains(&format!(
            "dropped: {no_front} no corner in front, {outside} hull outside the image, {degenerate} degenerate"
        )),
        "{s}"
    );
    // A second run refuses to overwrite, --force replaces.
    let o = dyronet(&args);
    assert!(
        !o.status.success() && stderr(&o).contains("--force"),
        "{}",
        stderr(&o)
    );
    let mut forced = args.to_vec();
    forced.push("--force");
    assert!(dyronet(&forced).status.success());

    // The dataset checker accepts it, images decoded.
    let o = dyronet(&["data", "check", "--root", p(&out), "--decode"]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    assert!(
        stdout(&o).contains("OK: no problems found"),
        "{}",
        stdout(&o)
    );

    // COCO AP of the ground truth against itself is 1.
    let ann = out.join("Argoverse-HD/annotations/val.json");
    let gt = read_json(&ann);
    let dets: Vec<Value> = gt["annotations"]
        .as_array()
        .expect("annotations")
        .iter()
        .map(|a| json!({"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"], "score": 1.0}))
        .collect();
    let dets_path = dir.join("dets.json");
    std::fs::write(&dets_path, serde_json::to_string(&dets).expect("json")).expect("write");
    let res = dir.join("coco.json");
    let o = dyronet(&[
        "eval",
        "coco",
        "--gt",
        p(&ann),
        "--dets",
        p(&dets_path),
        "--json",
        p(&res),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(read_json(&res)["stats"][0].as_f64(), Some(1.0));

    // Streaming: output j (the boxes of frame j) is ready exactly at j / fps s. At the file's
    // frame rate (12 FPS on nuScenes-H) every frame is paired with its own boxes (sAP 1);
    // assuming 30 FPS would pair frames with older outputs.
    let images = gt["images"].as_array().expect("images");
    let seqs = gt["sequences"].as_array().expect("sequences");
    let mut results = serde_json::Map::new();
    for (sid, name) in seqs.iter().enumerate() {
        let frames: Vec<usize> = images
            .iter()
            .enumerate()
            .filter(|(_, im)| im["sid"].as_u64() == Some(sid as u64))
            .map(|(i, _)| i)
            .collect();
        let mut outs = Vec::new();
        for &i in &frames {
            let boxes: Vec<&Value> = gt["annotations"]
                .as_array()
                .expect("annotations")
                .iter()
                .filter(|a| a["image_id"].as_u64() == Some(i as u64))
                .collect();
            let ltrb: Vec<[f64; 4]> = boxes
                .iter()
                .map(|a| {
                    let b: Vec<f64> = a["bbox"]
                        .as_array()
                        .expect("bbox")
                        .iter()
                        .map(|v| v.as_f64().expect("number"))
                        .collect();
                    [b[0], b[1], b[0] + b[2], b[1] + b[3]]
                })
                .collect();
            outs.push(json!({
                "bboxes_ltrb": ltrb,
                "scores": vec![1.0; boxes.len()],
                "labels": boxes.iter().map(|a| a["category_id"].clone()).collect::<Vec<_>>(),
            }));
        }
        let n = frames.len();
        results.insert(
            name.as_str().expect("name").to_string(),
            json!({
                "timestamps": (0..n).map(|j| j as f64 / want_fps).collect::<Vec<_>>(),
                "input_fidx": (0..n).collect::<Vec<_>>(),
                "results": outs,
            }),
        );
    }
    let stream_path = dir.join("results.json");
    std::fs::write(&stream_path, Value::Object(results).to_string()).expect("write");
    let sres = dir.join("stream.json");
    let o = dyronet(&[
        "eval",
        "stream",
        "--annotations",
        p(&ann),
        "--results",
        p(&stream_path),
        "--json",
        p(&sres),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r = read_json(&sres);
    assert_eq!(r["fps"].as_f64(), Some(want_fps));
    assert_eq!(r["stats"][0].as_f64(), Some(1.0), "{r}");
    let o = dyronet(&[
        "eval",
        "stream",
        "--annotations",
        p(&ann),
        "--results",
        p(&stream_path),
        "--fps",
        "30",
        "--json",
        p(&sres),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r = read_json(&sres);
    assert_eq!(r["fps"].as_f64(), Some(30.0));
    assert!(r["stats"][0].as_f64().expect("AP") < 0.9, "{r}");

    // Bad input is named.
    let o = dyronet(&[
        "data",
        "convert-nuscenes",
        "--dataroot",
        p(&dataroot),
        "--version",
        "v0-none",
        "--out",
        p(&out),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("v0-none") && stderr(&o).contains(version),
        "{}",
        stderr(&o)
    );
    let o = dyronet(&[
        "data",
        "convert-nuscenes",
        "--dataroot",
        p(&dataroot),
        "--version",
        version,
        "--visibilities",
        "1,,2",
        "--out",
        p(&out),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("empty item"),
        "{}",
        stderr(&o)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
