//! The synthetic driving world: determinism, layout, labels, and the motion signal the router
//! depends on. Worlds are tiny (a few sequences at 150x240) so the suite stays fast.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use dyronet_data::synth::{self, jpeg, render, world, SynthConfig, SynthError};
use dyronet_data::CocoGt;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dyronet-synth-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn small(seed: u64) -> SynthConfig {
    SynthConfig {
        sequences: 2,
        frames: 20,
        width: 240,
        height: 150,
        seed,
        split_ratio: 0.5,
        jpeg_quality: 85,
    }
}

fn make(cfg: &SynthConfig, name: &str) -> (PathBuf, synth::SynthSummary) {
    let root = tmp(name);
    let s = synth::generate(cfg, &root, false, &|_| {}).unwrap_or_else(|e| panic!("{e}"));
    (root, s)
}

/// Every file under `root`, relative path -> bytes.
fn tree(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("read_dir") {
            let p = e.expect("entry").path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).expect("prefix").to_path_buf();
                out.insert(rel, std::fs::read(&p).expect("read"));
            }
        }
    }
    out
}

#[test]
fn same_seed_same_bytes_different_seed_different() {
    let (a, _) = make(&small(11), "det-a");
    let (b, _) = make(&small(11), "det-b");
    let (c, _) = make(&small(12), "det-c");
    let (ta, tb, tc) = (tree(&a), tree(&b), tree(&c));
    assert_eq!(ta.len(), 2 + 2 * 20, "two annotation files and 40 frames");
    assert!(ta == tb, "same seed must give identical files");
    let ja = &ta[Path::new("Argoverse-HD/annotations/val.json")];
    let jc = &tc[Path::new("Argoverse-HD/annotations/val.json")];
    assert_ne!(ja, jc, "a different seed must give a different world");
    let imgs_a: BTreeSet<&Vec<u8>> = ta.values().collect();
    assert!(
        tc.values().all(|v| !imgs_a.contains(v)),
        "no frame may repeat across seeds"
    );
    for d in [a, b, c] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn annotation_files_read_back_in_the_argoverse_layout() {
    let (root, summary) = make(&small(3), "layout");
    let mut frames = 0;
    for split in ["train", "val"] {
        let path = synth::annotation_path(&root, split);
        let gt = CocoGt::read(&path).unwrap_or_else(|e| panic!("{e}"));
        let names: Vec<(i64, &str)> = gt
            .categories
            .iter()
            .map(|c| (c.id, c.name.as_str()))
            .collect();
        let want: Vec<(i64, &str)> = synth::CATEGORIES
            .iter()
            .enumerate()
            .map(|(i, n)| (i as i64, *n))
            .collect();
        assert_eq!(names, want);
        let seqs = gt.sequences.as_ref().expect("sequences");
        let dirs = gt.seq_dirs.as_ref().expect("seq_dirs");
        assert_eq!(seqs.len(), 1);
        assert_eq!(dirs[0], format!("{split}/{}/ring_front_center", seqs[0]));
        let mut next_fid: BTreeMap<i64, i64> = BTreeMap::new();
        for (pos, im) in gt.images.iter().enumerate() {
            assert_eq!(im.id, pos as i64, "image id = list position");
            assert!(im.file_name.is_none());
            let sid = im.sid.expect("sid");
            let fid = im.fid.expect("fid");
            let want = next_fid.entry(sid).or_insert(0);
            assert_eq!(fid, *want, "fids contiguous and in order");
            *want += 1;
            assert_eq!((im.width, im.height), (Some(240.0), Some(150.0)));
            let name = im.name.as_deref().expect("name");
            assert!(
                name.starts_with("ring_front_center_") && name.ends_with(".jpg"),
                "{name}"
            );
            let file = synth::tracking_root(&root)
                .join(&dirs[sid as usize])
                .join(name);
            let img = image::open(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            assert_eq!((img.width(), img.height()), (240, 150));
            for k in [
                "ego_speed_mps",
                "yaw_rate_dps",
                "motion_state",
                "weather",
                "time_of_day",
            ] {
                assert!(im.extra.contains_key(k), "image {pos} lacks {k}");
            }
            let st = im.extra["motion_state"].as_str().expect("state");
            assert!(world::MotionState::parse(st).is_some(), "{st}");
        }
        for a in &gt.annotations {
            let [x, y, w, h] = a.bbox;
            assert!(w >= 2.0 && h >= 2.0, "tiny box {:?}", a.bbox);
            assert!(
                x >= 0.0 && y >= 0.0 && x + w <= 240.0 && y + h <= 150.0,
                "box outside the frame {:?}",
                a.bbox
            );
            assert_eq!(a.area, Some(w * h));
            assert!(!a.iscrowd);
            assert!(a.track.is_some());
            assert!(
                a.id >= 1,
                "annotation ids start at 1 (pycocotools' id-0 quirk)"
            );
        }
        frames += gt.images.len();
    }
    assert_eq!(frames, 40);
    assert_eq!(summary.frames, 40);
    let _ = std::fs::remove_dir_all(root);
}

#[test]
fn output_root_must_be_empty_unless_forced() {
    let root = tmp("force");
    std::fs::create_dir_all(&root).expect("mkdir");
    std::fs::write(root.join("keep.txt"), "x").expect("write");
    let err = synth::generate(&small(1), &root, false, &|_| {}).expect_err("non-empty");
    assert!(matches!(err, SynthError::NotEmpty(_)), "{err}");
    assert!(err.to_string().contains("--force"), "{err}");
    synth::generate(&small(1), &root, true, &|_| {}).unwrap_or_else(|e| panic!("{e}"));
    assert!(
        root.join("keep.txt").exists(),
        "--force only replaces the generated folders"
    );
    let bad = SynthConfig {
        frames: 0,
        ..small(1)
    };
    assert!(matches!(
        synth::generate(&bad, &tmp("bad"), false, &|_| {}),
        Err(SynthError::Config(_))
    ));
    let _ = std::fs::remove_dir_all(root);
}

/// The moderately sized world the statistics tests share (in memory, no files).
fn medium_world() -> Vec<world::Sequence> {
    let cfg = SynthConfig {
        sequences: 6,
        frames: 240,
        width: 192,
        height: 120,
        seed: 5,
        ..SynthConfig::default()
    };
    synth::plan(&cfg)
        .iter()
        .map(|p| world::Sequence::generate(p.seed, cfg.frames, p.weather, p.time))
        .collect()
}

#[test]
fn every_motion_state_class_and_condition_appears_and_small_objects_dominate() {
    let seqs = medium_world();
    let mut states = BTreeSet::new();
    let mut classes: BTreeMap<i64, usize> = BTreeMap::new();
    let mut conditions = BTreeSet::new();
    let (mut small, mut total) = (0usize, 0usize);
    let (w, h) = (480, 300);
    for seq in &seqs {
        conditions.insert((seq.weather.name(), seq.time.name()));
        for e in &seq.ego {
            states.insert(e.state);
        }
        for fid in (0..seq.ego.len()).step_by(12) {
            let (_, labels) = render::render_frame(seq, fid, w, h);
            for l in labels {
                *classes.entry(l.category).or_default() += 1;
                // COCO "small" (area < 32^2) at the rendered size.
                if l.bbox[2] * l.bbox[3] < 1024.0 {
                    small += 1;
                }
                total += 1;
            }
        }
    }
    assert_eq!(states.len(), 3, "{states:?}");
    assert_eq!(conditions.len(), 6, "{conditions:?}");
    assert_eq!(
        classes.keys().copied().collect::<Vec<_>>(),
        (0..8).collect::<Vec<_>>(),
        "{classes:?}"
    );
    let share = small as f64 / total as f64;
    println!("boxes {total}, small share {share:.3} at {h}x{w}, per class {classes:?}");
    assert!(share > 0.7, "small share {share:.3}");
}

#[test]
fn frame_difference_grows_with_ego_motion() {
    // Mean absolute difference to the previous rendered frame, by the motion state (and speed
    // band) of the later frame: what DyRoNet's router reads.
    let seqs = medium_world();
    let (w, h) = (192, 120);
    let mut acc: BTreeMap<&str, (f64, usize)> = BTreeMap::new();
    for seq in &seqs {
        let mut prev: Option<Vec<u8>> = None;
        for fid in 0..seq.ego.len() {
            let (cv, _) = render::render_frame(seq, fid, w, h);
            if let Some(p) = &prev {
                let d: u64 = p
                    .iter()
                    .zip(&cv.rgb)
                    .map(|(&a, &b)| (a as i32 - b as i32).unsigned_abs() as u64)
                    .sum();
                let d = d as f64 / p.len() as f64;
                let e = seq.ego[fid];
                let key = match e.state {
                    world::MotionState::Stop => "stop",
                    world::MotionState::Turning => "turning",
                    world::MotionState::Straight if e.speed < 8.0 => "straight_slow",
                    world::MotionState::Straight => "straight_fast",
                };
                let s = acc.entry(key).or_default();
                s.0 += d;
                s.1 += 1;
                if e.state == world::MotionState::Straight {
                    let s = acc.entry("straight").or_default();
                    s.0 += d;
                    s.1 += 1;
                }
            }
            prev = Some(cv.rgb);
        }
    }
    let m: BTreeMap<&str, f64> = acc.iter().map(|(k, (s, n))| (*k, s / *n as f64)).collect();
    println!(
        "mean frame difference by state: {m:?} (frames {:?})",
        acc.iter().map(|(k, v)| (*k, v.1)).collect::<Vec<_>>()
    );
    assert!(m["stop"] < m["straight"], "{m:?}");
    assert!(m["straight"] < m["turning"], "{m:?}");
    assert!(m["straight_slow"] < m["straight_fast"], "{m:?}");
    assert!(m["stop"] * 1.5 < m["turning"], "{m:?}");
}

#[test]
fn one_box_per_object_and_frame() {
    let seqs = medium_world();
    let seq = &seqs[0];
    let (_, labels) = render::render_frame(seq, 10, 192, 120);
    let tracks: BTreeSet<i64> = labels.iter().map(|l| l.track).collect();
    assert_eq!(tracks.len(), labels.len(), "one box per object and frame");
}

#[test]
fn jpeg_encoder_round_trips_a_rendered_frame() {
    let seqs = medium_world();
    let (cv, _) = render::render_frame(&seqs[1], 30, 192, 120);
    let mut out = Vec::new();
    jpeg::encode_rgb(&cv.rgb, 192, 120, 90, &mut out);
    let img = image::load_from_memory(&out).expect("decode").to_rgb8();
    let mse: f64 = img
        .as_raw()
        .iter()
        .zip(&cv.rgb)
        .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
        .sum::<f64>()
        / cv.rgb.len() as f64;
    let psnr = 10.0 * (255.0f64.powi(2) / mse).log10();
    assert!(psnr > 28.0, "PSNR {psnr:.1} dB");
}

/// Timing of the stages (run with `--ignored --nocapture` in release).
#[test]
#[ignore]
fn timing_breakdown() {
    use std::time::Instant;
    for (weather, time) in [
        (world::Weather::Sunny, world::TimeOfDay::Day),
        (world::Weather::Rainy, world::TimeOfDay::Night),
    ] {
        let seq = world::Sequence::generate(7, 120, weather, time);
        let (mut tr, mut tj, mut bytes) = (f64::MAX, f64::MAX, 0);
        for f in 0..60 {
            let t = Instant::now();
            let c = render::render_frame(&seq, f, 960, 600).0;
            tr = tr.min(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let mut out = Vec::new();
            jpeg::encode_rgb(&c.rgb, 960, 600, 88, &mut out);
            tj = tj.min(t.elapsed().as_secs_f64());
            bytes += out.len();
        }
        println!(
            "{weather:?} {time:?}: render {:.2} ms, jpeg {:.2} ms (fastest of 60), {} KiB/frame",
            tr * 1e3,
            tj * 1e3,
            bytes / 60 / 1024
        );
    }
    let _ = SynthConfig::default();
    let _ = synth::CATEGORIES;
}

#[test]
#[ignore]
fn jpeg_flat_timing() {
    let rgb = vec![100u8; 960 * 600 * 3];
    let mut best = f64::MAX;
    for _ in 0..30 {
        let t = std::time::Instant::now();
        let mut out = Vec::new();
        jpeg::encode_rgb(&rgb, 960, 600, 88, &mut out);
        best = best.min(t.elapsed().as_secs_f64());
    }
    println!("flat jpeg {:.2} ms", best * 1e3);
}
