//! The synthetic driving world: determinism, layout, labels, and the motion signal the router
//! depends on. Worlds are tiny (a few sequences at 150x240) so the suite stays fast.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use dyronet_data::synth::{self, jpeg, render, world, ScheduleMode, SynthConfig, SynthError};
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
        schedule: ScheduleMode::Varying,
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
    assert_eq!(
        ta.len(),
        3 + 2 * 20,
        "two annotation files, synth.json and 40 frames"
    );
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
fn medium_world(schedule: ScheduleMode) -> Vec<world::Sequence> {
    let cfg = SynthConfig {
        sequences: 6,
        frames: 240,
        width: 192,
        height: 120,
        seed: 5,
        schedule,
        ..SynthConfig::default()
    };
    synth::plan(&cfg)
        .iter()
        .map(|p| world::Sequence::generate(p.seed, cfg.frames, p.weather, p.time, schedule))
        .collect()
}

#[test]
fn every_motion_state_class_and_condition_appears_and_small_objects_dominate() {
    for mode in ScheduleMode::ALL {
        every_state_class_and_condition(mode);
    }
}

fn every_state_class_and_condition(mode: ScheduleMode) {
    let seqs = medium_world(mode);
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
    println!("{mode}: boxes {total}, small share {share:.3} at {h}x{w}, per class {classes:?}");
    assert!(share > 0.7, "small share {share:.3}");
}

#[test]
fn frame_difference_grows_with_ego_motion() {
    for mode in ScheduleMode::ALL {
        frame_difference_by_state(mode);
    }
}

fn frame_difference_by_state(mode: ScheduleMode) {
    // Mean absolute difference to the previous rendered frame, by the motion state (and speed
    // band) of the later frame: what DyRoNet's router reads.
    let seqs = medium_world(mode);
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
        "{mode}: mean frame difference by state: {m:?} (frames {:?})",
        acc.iter().map(|(k, v)| (*k, v.1)).collect::<Vec<_>>()
    );
    assert!(m["stop"] < m["straight"], "{mode}: {m:?}");
    assert!(m["straight"] < m["turning"], "{mode}: {m:?}");
    assert!(m["straight_slow"] < m["straight_fast"], "{mode}: {m:?}");
    assert!(m["stop"] * 1.5 < m["turning"], "{mode}: {m:?}");
}

#[test]
fn one_box_per_object_and_frame() {
    let seqs = medium_world(ScheduleMode::Varying);
    let seq = &seqs[0];
    let (_, labels) = render::render_frame(seq, 10, 192, 120);
    let tracks: BTreeSet<i64> = labels.iter().map(|l| l.track).collect();
    assert_eq!(tracks.len(), labels.len(), "one box per object and frame");
}

#[test]
fn jpeg_encoder_round_trips_a_rendered_frame() {
    let seqs = medium_world(ScheduleMode::Varying);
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

/// FNV-1a, 64 bit: a digest of bytes for pinning a world.
fn fnv1a(h: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *h ^= b as u64;
        *h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// The classic schedule is the generator as it was before the schedule modes existed. The
/// digests below were written down by running the same computation on the code of commit e9fffa4
/// (the last one before `ScheduleMode`, whose `Sequence::generate` had no schedule argument and
/// whose `SynthConfig` had no `schedule` field), on x86_64 Linux; they pin the old world, they are
/// not computed by the code under test. (A different libm's `sin`/`cos` could in principle move a
/// pixel, and with it the image digest, on another platform.)
#[test]
fn classic_schedule_is_the_world_before_the_modes() {
    let cfg = SynthConfig {
        schedule: ScheduleMode::Classic,
        ..small(11)
    };
    let (root, _) = make(&cfg, "classic-pin");
    let files = tree(&root);
    let digest = |b: &[u8]| {
        let mut h = FNV_OFFSET;
        fnv1a(&mut h, b);
        h
    };
    let train = &files[Path::new("Argoverse-HD/annotations/train.json")];
    let val = &files[Path::new("Argoverse-HD/annotations/val.json")];
    assert_eq!((train.len(), digest(train)), (48382, 0x598d_aefb_2bf3_e110));
    assert_eq!((val.len(), digest(val)), (45913, 0x5cd9_8bc2_0a83_64ec));
    // Every frame, in path order.
    let mut images = FNV_OFFSET;
    for (p, b) in &files {
        if p.extension().is_some_and(|e| e == "jpg") {
            fnv1a(&mut images, b);
        }
    }
    assert_eq!(images, 0x71e7_0122_51b3_f8df);
    let _ = std::fs::remove_dir_all(root);
    // The ego schedules (position, speed, yaw rate, pitch as f32 bits, the state) and the object
    // counts of a longer world and of the demo's world (seed 2026, 4 x 120 frames).
    for (seed, sequences, frames, want) in [
        (5u64, 6usize, 300usize, 0x332f_cb6f_0185_775fu64),
        (2026, 4, 120, 0xd698_bcff_7b08_b0e4),
    ] {
        let cfg = SynthConfig {
            sequences,
            frames,
            seed,
            schedule: ScheduleMode::Classic,
            ..SynthConfig::default()
        };
        let mut h = FNV_OFFSET;
        for p in synth::plan(&cfg) {
            let seq = world::Sequence::generate(p.seed, frames, p.weather, p.time, cfg.schedule);
            for e in &seq.ego {
                for v in [e.s, e.speed, e.yaw_rate, e.pitch] {
                    fnv1a(&mut h, &v.to_bits().to_le_bytes());
                }
                fnv1a(&mut h, e.state.name().as_bytes());
            }
            fnv1a(&mut h, &(seq.objects.len() as u64).to_le_bytes());
        }
        assert_eq!(h, want, "classic ego schedule of seed {seed}");
    }
}

#[test]
fn synth_json_records_how_the_world_was_made() {
    for mode in ScheduleMode::ALL {
        let cfg = SynthConfig {
            schedule: mode,
            ..small(4)
        };
        let (root, summary) = make(&cfg, &format!("info-{mode}"));
        let text = std::fs::read_to_string(synth::info_path(&root)).expect("synth.json");
        let v: serde_json::Value = serde_json::from_str(&text).expect("json");
        assert_eq!(v["schedule"], mode.name(), "{text}");
        assert_eq!(v["generator"], "dyronet data synth");
        assert_eq!(v["seed"], 4);
        assert_eq!(
            (v["sequences"].as_u64(), v["frames"].as_u64()),
            (Some(2), Some(20))
        );
        assert_eq!(
            (v["width"].as_u64(), v["height"].as_u64()),
            (Some(240), Some(150))
        );
        assert_eq!(summary.schedule, mode.name());
        assert_eq!(ScheduleMode::parse(mode.name()), Some(mode));
        let _ = std::fs::remove_dir_all(root);
    }
    assert_eq!(SynthConfig::default().schedule, ScheduleMode::Varying);
    assert_eq!(ScheduleMode::parse("fast"), None);
}

/// Per sequence of an annotation file: (motion state, ego speed) of each frame, in fid order.
fn ego_tracks(gt: &CocoGt) -> Vec<Vec<(String, f64)>> {
    let n = gt.sequences.as_ref().map_or(0, Vec::len);
    let mut out = vec![Vec::new(); n];
    for im in &gt.images {
        let sid = im.sid.expect("sid") as usize;
        assert_eq!(im.fid, Some(out[sid].len() as i64), "fids in order");
        let state = im.extra["motion_state"]
            .as_str()
            .expect("state")
            .to_string();
        let speed = im.extra["ego_speed_mps"].as_f64().expect("speed");
        out[sid].push((state, speed));
    }
    out
}

/// The demo's scale (4 sequences x 120 frames, i.e. 4 s clips; tiny images, the schedule does not
/// depend on the size): read back from the written annotations, every varying clip shows two
/// motion states or a speed range of 8 m/s or more, and its speed changes within the limits. The
/// classic schedule at this scale holds one state at one speed per clip (why the demo moved).
#[test]
fn varying_clips_at_the_demo_scale_change_state_within_acceleration_limits() {
    // Per-frame change of the 3-decimal speeds, times 30 FPS: the rounding adds up to 0.06 m/s².
    let tol = 0.07;
    let (max_up, max_down) = (world::VARYING_ACCEL.1 as f64, world::VARYING_BRAKE.1 as f64);
    assert!(max_up <= 3.0 && max_down <= 5.0);
    let (mut clips, mut changes, mut wide, mut stops_and_fast) = (0, 0, 0, 0);
    let mut classic_constant = 0;
    for seed in [2026u64, 1, 7, 42, 99] {
        for mode in ScheduleMode::ALL {
            let cfg = SynthConfig {
                sequences: 4,
                frames: 120,
                width: 96,
                height: 64,
                seed,
                split_ratio: 0.0,
                jpeg_quality: 80,
                schedule: mode,
            };
            let (root, _) = make(&cfg, &format!("demo-scale-{seed}-{mode}"));
            // Like the demo's: one train sequence (each split gets one), three val.
            let mut tracks = Vec::new();
            for split in ["train", "val"] {
                let gt = CocoGt::read(&synth::annotation_path(&root, split)).expect("read");
                tracks.extend(ego_tracks(&gt));
            }
            let _ = std::fs::remove_dir_all(root);
            assert_eq!(tracks.len(), 4);
            for (sid, t) in tracks.iter().enumerate() {
                assert_eq!(t.len(), 120);
                let states: BTreeSet<&str> = t.iter().map(|(s, _)| s.as_str()).collect();
                let lo = t.iter().map(|x| x.1).fold(f64::MAX, f64::min);
                let hi = t.iter().map(|x| x.1).fold(f64::MIN, f64::max);
                let what = format!("seed {seed} {mode} sequence {sid}: {states:?}, {lo}..{hi} m/s");
                if mode == ScheduleMode::Classic {
                    // The demo's world under the classic schedule: one state, one speed, per clip.
                    if seed == 2026 {
                        assert!(states.len() == 1 && hi - lo < 1e-9, "{what}");
                    }
                    classic_constant += usize::from(states.len() == 1 && hi - lo < 1e-9);
                    continue;
                }
                clips += 1;
                assert!(states.len() >= 2 || hi - lo >= 8.0, "{what}");
                for w in t.windows(2) {
                    let a = (w[1].1 - w[0].1) * 30.0;
                    assert!(
                        a <= max_up + tol && a >= -max_down - tol,
                        "{what}: {a:.2} m/s² between {:?} and {:?}",
                        w[0],
                        w[1]
                    );
                }
                changes += t.windows(2).filter(|w| w[0].0 != w[1].0).count();
                wide += usize::from(hi - lo >= 4.0);
                stops_and_fast += usize::from(states.contains("stop") && hi >= 6.0);
            }
        }
    }
    println!(
        "{clips} varying clips: {changes} state changes, {wide} with a 4 m/s speed range, \
         {stops_and_fast} from a stop to 6 m/s or back; {classic_constant} constant classic clips"
    );
    // Speeds differ a lot within most clips, and stops meet real speed.
    assert!(changes >= clips, "{changes} state changes in {clips} clips");
    assert!(
        wide * 2 >= clips,
        "{wide} of {clips} clips with a 4 m/s speed range"
    );
    assert!(stops_and_fast >= 3, "{stops_and_fast}");
}

/// While the varying ego stands, a vehicle that moves on its own is labelled in the frame, so a
/// stop's frame difference is traffic, not only sensor noise. Every stopped frame of 120 clips of
/// 4 s (the first four are the demo's world) and of the sequence with seed 8, whose own traffic
/// leaves no moving vehicle in view during its stop (the generator adds a car to the next lane).
#[test]
fn varying_stops_have_moving_traffic_in_view() {
    let (w, h) = (256, 160);
    let cfg = SynthConfig {
        sequences: 120,
        frames: 120,
        seed: 2026,
        schedule: ScheduleMode::Varying,
        ..SynthConfig::default()
    };
    let mut clips: Vec<(u64, world::Weather, world::TimeOfDay)> = synth::plan(&cfg)
        .iter()
        .map(|p| (p.seed, p.weather, p.time))
        .collect();
    clips.push((8, world::Weather::Sunny, world::TimeOfDay::Day));
    let (mut stopped, mut with_stop) = (0, 0);
    for (i, &(seed, weather, time)) in clips.iter().enumerate() {
        let seq = world::Sequence::generate(seed, cfg.frames, weather, time, cfg.schedule);
        with_stop += usize::from(seq.ego.iter().any(|e| e.state == world::MotionState::Stop));
        for (fid, e) in seq.ego.iter().enumerate() {
            if e.state != world::MotionState::Stop {
                continue;
            }
            stopped += 1;
            let t = fid as f32 / world::FPS;
            let (_, labels) = render::render_frame(&seq, fid, w, h);
            let moving = labels.iter().any(|l| {
                let o = seq
                    .objects
                    .iter()
                    .find(|o| o.track == l.track)
                    .expect("a label's object");
                let (a, b) = (o.pose(t, e.s), o.pose(t + 1.0 / world::FPS, e.s));
                let vehicle = matches!(
                    o.kind,
                    world::Kind::Car
                        | world::Kind::Truck
                        | world::Kind::Bus
                        | world::Kind::Motorcycle
                        | world::Kind::Bicycle
                );
                vehicle && (a.s - b.s).abs() + (a.d - b.d).abs() > 1e-3
            });
            assert!(
                moving,
                "clip {i} (seed {seed}) frame {fid}: stopped, {} boxes, no moving vehicle among them",
                labels.len()
            );
        }
    }
    println!("{stopped} stopped frames in {with_stop} clips with a stop");
    assert!(
        stopped >= 300 && with_stop >= 20,
        "{stopped} stopped frames, {with_stop} clips"
    );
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
        let seq = world::Sequence::generate(7, 120, weather, time, ScheduleMode::Varying);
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
