//! Video in and out: the synthetic world written to a video by `dyronet data to-video`, read
//! back by `dyronet detect --video`: the same frame count, and the detections of
//! `detect --frames` on the same frames within the codec's loss; `--save-video` probes to the
//! same frame count and size. Needs the system's ffmpeg (fails saying so when missing).

mod common;
use common::*;
use std::path::{Path, PathBuf};

use dyronet_data::fixtures;
use dyronet_geom::matching::{compare, Detection, Rules};
use dyronet_runtime::video;

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dyronet-video-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

fn need_ffmpeg() {
    if let Err(e) = video::ffmpeg().and_then(|_| video::ffprobe()) {
        panic!("this test needs the ffmpeg program: {e}");
    }
}

/// Detections of a `detect --out` file per image id, as matching sets (xyxy), at least `min`.
fn by_image(p: &Path, min: f64, atol: f64) -> std::collections::BTreeMap<i64, Vec<Detection>> {
    let mut m: std::collections::BTreeMap<i64, Vec<Detection>> = Default::default();
    for d in read_json(p).as_array().expect("array") {
        let score = d["score"].as_f64().expect("score");
        if score < min {
            continue;
        }
        let b: Vec<f64> = d["bbox"]
            .as_array()
            .expect("bbox")
            .iter()
            .map(|v| v.as_f64().expect("f"))
            .collect();
        m.entry(d["image_id"].as_i64().expect("id"))
            .or_default()
            .push(Detection::new(
                d["category_id"].as_i64().expect("cat"),
                [b[0], b[1], b[0] + b[2], b[1] + b[3]],
                score,
                atol,
                0.0,
            ));
    }
    m
}

#[test]
fn synthetic_world_through_a_video() {
    need_ffmpeg();
    let dir = tmpdir("world");
    let root = dir.join("world");
    ok(&[
        "data",
        "synth",
        "--out",
        s(&root),
        "--sequences",
        "2",
        "--frames",
        "12",
        "--size",
        "64x96",
        "--split-ratio",
        "0",
        "--force",
    ]);
    // The val sequence's frames as images (the --frames source) and as a lossless video.
    let ann = root.join("Argoverse-HD/annotations/val.json");
    let gt = dyronet_data::CocoGt::read(&ann).expect("gt");
    let f = dyronet_runtime::frames::SplitFrames::of(&gt, &ann, &root).expect("frames");
    let frames_dir = dir.join("frames");
    std::fs::create_dir_all(&frames_dir).expect("dir");
    for (i, (_, p)) in f.seqs[0].iter().enumerate() {
        let ext = p.extension().expect("ext").to_string_lossy().into_owned();
        std::fs::copy(p, frames_dir.join(format!("{i:06}.{ext}"))).expect("copy");
    }
    let n = f.seqs[0].len();
    assert_eq!(n, 12);
    let vid = dir.join("seq0.mkv");
    ok(&[
        "data",
        "to-video",
        "--root",
        s(&root),
        "--split",
        "val",
        "--sequence",
        "0",
        "--out",
        s(&vid),
        "--fps",
        "30",
        "--lossless",
    ]);
    let info = video::probe(&vid).expect("probe");
    assert_eq!(
        (info.frames, info.width, info.height),
        (n, 96, 64),
        "{info:?}"
    );
    assert!((info.fps - 30.0).abs() < 1e-9, "{info:?}");
    let back: Vec<_> = video::VideoReader::open(&vid)
        .expect("open")
        .collect::<Result<Vec<_>, _>>()
        .expect("read");
    assert_eq!(back.len(), n);
    // Pixels: the decoded images against the video's frames.
    let mut max_px = 0u8;
    for ((_, p), v) in f.seqs[0].iter().zip(&back) {
        let img = dyronet_data::preprocess::decode_file(p).expect("decode");
        assert_eq!((img.width, img.height), (v.width, v.height));
        for (x, y) in img.data.iter().zip(&v.data) {
            max_px = max_px.max(x.abs_diff(*y));
        }
    }
    eprintln!("lossless video: max pixel difference {max_px}");
    assert!(max_px <= 4, "max pixel difference {max_px}");

    let w = fixtures::root().join("streamyolo_nano/streamyolo_nano.safetensors");
    assert!(w.is_file(), "fixture {} is missing", w.display());
    let common = ["--weights", s(&w), "--size", "64x96", "--conf", "0.05"];
    let dets_img = dir.join("dets_frames.json");
    let dets_vid = dir.join("dets_video.json");
    let saved = dir.join("annotated.mp4");
    let mut a: Vec<&str> = vec!["detect", "--frames", s(&frames_dir), "--out", s(&dets_img)];
    a.extend(common);
    ok(&a);
    let mut b: Vec<&str> = vec![
        "detect",
        "--video",
        s(&vid),
        "--out",
        s(&dets_vid),
        "--save-video",
        s(&saved),
        "--draw-conf",
        "0.05",
    ];
    b.extend(common);
    ok(&b);
    // Within the codec's loss: boxes within 2 px, scores within 0.05 (atol on every value), and
    // the detections near the score threshold or NMS-tied may differ (the Rules' ties).
    let (want, ours) = (by_image(&dets_img, 0.0, 2.0), by_image(&dets_vid, 0.0, 2.0));
    let rules = Rules {
        score_threshold: Some(0.05),
        ordered: false,
        iou_tol: 0.05,
        ..Rules::default()
    };
    let mut boxes = 0;
    for id in 0..n as i64 {
        let (w, o) = (
            want.get(&id).cloned().unwrap_or_default(),
            ours.get(&id).cloned().unwrap_or_default(),
        );
        boxes += w.len();
        let r = compare(&o, &w, &rules);
        r.assert_ok(&format!("frame {id}: detect --video vs --frames"));
    }
    eprintln!("compared {boxes} detections over {n} frames");
    assert!(boxes > 0, "the model detected something to compare");
    let si = video::probe(&saved).expect("probe saved");
    assert_eq!((si.frames, si.width, si.height), (n, 96, 64), "{si:?}");
    assert!((si.fps - 30.0).abs() < 1e-9, "{si:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn missing_ffmpeg_is_a_clear_error() {
    let dir = tmpdir("missing");
    let vid = dir.join("in.mp4");
    std::fs::write(&vid, b"not a video").expect("write");
    let w = fixtures::root().join("streamyolo_nano/streamyolo_nano.safetensors");
    let out = dir.join("o.json");
    let o = command()
        .env("DYRONET_FFMPEG", "/nonexistent/ffmpeg")
        .args([
            "detect",
            "--weights",
            s(&w),
            "--size",
            "64x96",
            "--video",
            s(&vid),
        ])
        .args(["--out", s(&out)])
        .output()
        .expect("run");
    let e = stderr(&o);
    assert!(!o.status.success(), "{e}");
    assert!(
        e.contains("ffmpeg not found") && e.contains("apt-get install ffmpeg"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A synthetic world of `seqs` val sequences × `frames` frames at `size` in DIR/world, and its first
/// sequence written by `data to-video` as a lossless 15 fps video DIR/clip.mkv.
fn lossless_clip(dir: &Path, seqs: usize, frames: usize, size: &str) -> (PathBuf, PathBuf) {
    let root = dir.join("world");
    let (seqs, frames) = (seqs.to_string(), frames.to_string());
    ok(&[
        "data",
        "synth",
        "--out",
        s(&root),
        "--sequences",
        &seqs,
        "--frames",
        &frames,
        "--size",
        size,
        "--split-ratio",
        "0",
        "--force",
        "--quiet",
    ]);
    let vid = dir.join("clip.mkv");
    ok(&[
        "data",
        "to-video",
        "--root",
        s(&root),
        "--split",
        "val",
        "--sequence",
        "0",
        "--out",
        s(&vid),
        "--fps",
        "15",
        "--lossless",
    ]);
    (root, vid)
}

#[test]
fn stream_run_streams_a_video_at_its_own_rate() {
    need_ffmpeg();
    let dir = tmpdir("stream");
    // 15 fps: a rate other than the annotations' 30, so the run must take the file's.
    let (root, vid) = lossless_clip(&dir, 2, 12, "64x96");
    let fx = fixtures::root();
    let bank = dir.join("bank.toml");
    std::fs::write(
        &bank,
        format!(
            "[[branch]]\nname = \"nano\"\nfamily = \"streamyolo\"\nscale = \"0.33x0.25\"\nweights = {:?}\n\n\
             [[branch]]\nname = \"lsn\"\nfamily = \"longshortnet\"\nscale = \"0.33x0.25\"\nweights = {:?}\n",
            fx.join("streamyolo_nano/streamyolo_nano.pth"),
            fx.join("longshortnet_nano/longshortnet_nano.pth"),
        ),
    )
    .expect("bank");
    // 50 ms per frame: inside 1/15 s, so every frame of the video is processed; at 30 fps
    // every other frame would be skipped.
    let run = |src: &[&str], out: &Path| {
        let mut a = vec![
            "stream",
            "run",
            "--bank",
            s(&bank),
            "--strategy",
            "fixed:0",
            "--runtime",
            "0.05",
            "--size",
            "64x96",
            "--out",
            s(out),
            "--quiet",
        ];
        a.extend_from_slice(src);
        ok(&a);
        let v = read_json(out);
        let m = v.as_object().expect("object");
        assert_eq!(
            m.len(),
            1,
            "one sequence: {:?}",
            m.keys().collect::<Vec<_>>()
        );
        m.values().next().expect("seq").clone()
    };
    let from_video = run(&["--video", s(&vid)], &dir.join("video.json"));
    let from_split = run(
        &["--root", s(&root), "--split", "val", "--fps", "15"],
        &dir.join("split.json"),
    );
    let fidx: Vec<i64> = from_video["input_fidx"]
        .as_array()
        .expect("fidx")
        .iter()
        .map(|v| v.as_i64().expect("i"))
        .collect();
    assert_eq!(fidx, (0..12).collect::<Vec<_>>(), "every frame, in order");
    assert_eq!(from_video["timestamps"], from_split["timestamps"]);
    assert_eq!(from_video["input_fidx"], from_split["input_fidx"]);
    let ts = from_video["timestamps"].as_array().expect("ts");
    assert!(
        (ts[1].as_f64().expect("t") - (1.0 / 15.0 + 0.05)).abs() < 1e-9,
        "{ts:?}"
    );
    let rules = Rules {
        score_threshold: Some(0.05),
        ordered: false,
        iou_tol: 0.05,
        ..Rules::default()
    };
    let (v, f) = (
        stream_outputs(&from_video, 2.0, 0.0),
        stream_outputs(&from_split, 2.0, 0.0),
    );
    assert_eq!(v.len(), f.len());
    let mut boxes = 0;
    for (k, (a, b)) in v.iter().zip(&f).enumerate() {
        boxes += b.iter().filter(|d| d.score >= 0.05).count();
        compare(a, b, &rules).assert_ok(&format!("output {k}: --video vs --root"));
    }
    assert!(boxes > 0, "something to compare");
    // --save-video draws the video's own frames, at its rate.
    let drawn = dir.join("drawn.mp4");
    ok(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--video",
        s(&vid),
        "--strategy",
        "fixed:0",
        "--runtime",
        "0.05",
        "--size",
        "64x96",
        "--out",
        s(&dir.join("d.json")),
        "--quiet",
        "--save-video",
        s(&drawn),
    ]);
    let di = video::probe(&drawn).expect("probe drawn");
    assert_eq!((di.frames, di.width, di.height), (12, 96, 64), "{di:?}");
    assert!((di.fps - 15.0).abs() < 1e-9, "{di:?}");
    // A video has no annotations: --evaluate is refused with the reason.
    let o = dyronet(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--video",
        s(&vid),
        "--strategy",
        "fixed:0",
        "--runtime",
        "0.05",
        "--size",
        "64x96",
        "--out",
        s(&dir.join("e.json")),
        "--evaluate",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("a video has none"), "{}", stderr(&o));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `demo --video`: the bundled bank's router on a video made by the project, at the video's own
/// rate; the annotated video has every frame, with the caption bands drawn over the picture.
#[test]
fn demo_routes_ones_own_video() {
    need_ffmpeg();
    let dir = tmpdir("demo");
    let (_, vid) = lossless_clip(&dir, 1, 10, "160x256");
    let out = dir.join("demo");
    let o = dyronet(&[
        "demo",
        "--video",
        s(&vid),
        "--out",
        s(&out),
        "--quick",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("routed by the bank's router under the edge latency profile"),
        "{}",
        stdout(&o)
    );
    let res = read_json(&out.join("video_results.json"));
    let m = res.as_object().expect("object");
    assert_eq!(m.len(), 1);
    let seq = m.values().next().expect("seq");
    let n_out = seq["input_fidx"].as_array().expect("fidx").len();
    assert!((1..=10).contains(&n_out), "{n_out} outputs");
    let drawn = out.join("video.mp4");
    let di = video::probe(&drawn).expect("probe");
    assert_eq!((di.frames, di.width, di.height), (10, 256, 160), "{di:?}");
    assert!((di.fps - 15.0).abs() < 1e-9, "{di:?}");
    // The bottom caption band darkens the picture under it; the middle rows are the picture.
    let (mut src, mut dr) = (
        video::VideoReader::open(&vid).expect("open"),
        video::VideoReader::open(&drawn).expect("open"),
    );
    let (a, b) = (
        src.next_frame().expect("f").expect("frame"),
        dr.next_frame().expect("f").expect("frame"),
    );
    let row_mean = |img: &dyronet_data::preprocess::BgrImage, y: usize| {
        let r = &img.data[y * img.width * 3..(y + 1) * img.width * 3];
        r.iter().map(|&v| f64::from(v)).sum::<f64>() / r.len() as f64
    };
    let (y_band, y_mid) = (158, 80);
    assert!(
        row_mean(&b, y_band) < 0.6 * row_mean(&a, y_band),
        "caption band: {} vs source {}",
        row_mean(&b, y_band),
        row_mean(&a, y_band)
    );
    assert!(
        (row_mean(&b, y_mid) - row_mean(&a, y_mid)).abs() < 0.25 * row_mean(&a, y_mid),
        "picture rows: {} vs {}",
        row_mean(&b, y_mid),
        row_mean(&a, y_mid)
    );
    let o = dyronet(&[
        "demo",
        "--video",
        s(&dir.join("none.mp4")),
        "--out",
        s(&out),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no such file"), "{}", stderr(&o));
    let _ = std::fs::remove_dir_all(&dir);
}
