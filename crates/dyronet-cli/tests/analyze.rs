//! `dyronet analyze frame-diff` and `dyronet analyze factors` on a tiny synthetic world.

mod common;
use common::*;
use std::path::{Path, PathBuf};

use dyronet_data::argoverse::Layout;
use dyronet_data::preprocess::decode_file;
use dyronet_data::CocoGt;
use serde_json::{json, Value};

fn fails(args: &[&str]) -> String {
    let o = dyronet(args);
    assert!(!o.status.success(), "dyronet {args:?} should fail");
    stderr(&o)
}

/// A world of 3 val sequences (plus one train) x 8 frames at 64x96.
fn world(name: &str) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("dyronet-analyze-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let root = dir.join("world");
    ok(&[
        "data",
        "synth",
        "--out",
        s(&root),
        "--sequences",
        "4",
        "--frames",
        "8",
        "--size",
        "64x96",
        "--split-ratio",
        "0",
        "--force",
    ]);
    (dir, root)
}

fn val_ann(root: &Path) -> PathBuf {
    root.join("Argoverse-HD/annotations/val.json")
}

/// Mean of I_t - I_(t-1) and of |I_t - I_(t-1)| over every byte of two decoded frames.
fn direct_diff(cur: &Path, prev: &Path) -> (f64, f64) {
    let a = decode_file(cur).expect("decode");
    let b = decode_file(prev).expect("decode");
    assert_eq!(a.data.len(), b.data.len());
    let (mut sum, mut abs) = (0f64, 0f64);
    for (&x, &y) in a.data.iter().zip(&b.data) {
        let d = f64::from(x) - f64::from(y);
        sum += d;
        abs += d.abs();
    }
    let n = a.data.len() as f64;
    (sum / n, abs / n)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn frame_diff_curves_match_a_direct_computation() {
    let (dir, root) = world("fd");
    let out = dir.join("fd");
    let o = ok(&[
        "analyze",
        "frame-diff",
        "--root",
        s(&root),
        "--out",
        s(&out),
    ]);
    let text = stdout(&o);
    assert!(text.contains("signed mean frame difference"), "{text}");
    assert!(text.contains("mean absolute frame difference"), "{text}");
    assert!(text.contains("per motion state"), "{text}");
    let j = read_json(&out.join("frame_diff.json"));
    assert_eq!(j["sizes"], json!(["full", "200x200", "100x100", "50x50"]));

    let gt = CocoGt::read(&val_ann(&root)).expect("gt");
    let layout = Layout::argoverse(&root, "val");
    let frames = gt.frames_by_sequence("val").expect("frames");
    let seqs = j["sequences"].as_array().expect("sequences");
    assert_eq!(seqs.len(), frames.len());
    assert_eq!(seqs.len(), 3);
    for (sid, sq) in seqs.iter().enumerate() {
        assert_eq!(sq["frames"], 8);
        let curves = sq["curves"].as_array().expect("curves");
        assert_eq!(curves.len(), 4);
        for c in curves {
            assert_eq!(c["signed"].as_array().expect("signed").len(), 7);
            assert_eq!(c["abs"].as_array().expect("abs").len(), 7);
            // |mean| <= mean |.|, every abs value is non-negative.
            for (sv, av) in c["signed"]
                .as_array()
                .expect("a")
                .iter()
                .zip(c["abs"].as_array().expect("a"))
            {
                assert!(f(sv).abs() <= f(av) + 1e-12 && f(av) >= 0.0);
            }
        }
        assert_eq!(curves[0]["size"], "full");
        for t in [1usize, 5] {
            let cur = layout.image_path(&gt, frames[sid][t]).expect("path");
            let prev = layout.image_path(&gt, frames[sid][t - 1]).expect("path");
            let (ms, ma) = direct_diff(&cur, &prev);
            let got_s = f(&curves[0]["signed"][t - 1]);
            let got_a = f(&curves[0]["abs"][t - 1]);
            assert!(
                (got_s - ms).abs() < 1e-9,
                "seq {sid} t {t}: {got_s} vs {ms}"
            );
            assert!(
                (got_a - ma).abs() < 1e-9,
                "seq {sid} t {t}: {got_a} vs {ma}"
            );
        }
        // The synthetic world records motion state and ego speed per frame t >= 1.
        assert_eq!(sq["motion_state"].as_array().expect("motion").len(), 7);
        assert_eq!(sq["ego_speed_mps"].as_array().expect("speed").len(), 7);
    }
    let states = j["by_motion_state"].as_array().expect("by state");
    let counted: u64 = states
        .iter()
        .map(|s| s["frames"].as_u64().expect("n"))
        .sum();
    assert_eq!(counted, 3 * 7);
    for c in j["speed_correlation"].as_array().expect("corr") {
        assert_eq!(c["frames"], 21);
        for k in ["pearson", "spearman"] {
            if let Some(v) = c[k].as_f64() {
                assert!((-1.0..=1.0).contains(&v), "{k} {v}");
            }
        }
    }
    for png in ["frame_diff.png", "frame_diff_abs.png"] {
        let img = image::open(out.join(png)).expect("png").to_rgb8();
        assert!(img.width() >= 800 && img.height() >= 4 * 250, "{png}");
    }

    // A subset: the same numbers for the same sequence and size.
    let out2 = dir.join("fd2");
    ok(&[
        "analyze",
        "frame-diff",
        "--root",
        s(&root),
        "--sequences",
        "1",
        "--sizes",
        "50,full",
        "--out",
        s(&out2),
    ]);
    let j2 = read_json(&out2.join("frame_diff.json"));
    let sq = &j2["sequences"][0];
    assert_eq!(sq["sid"], 1);
    assert_eq!(sq["curves"].as_array().expect("curves").len(), 2);
    assert_eq!(sq["curves"][0]["size"], "50x50");
    assert_eq!(sq["curves"][0]["signed"], seqs[1]["curves"][3]["signed"]);
    assert_eq!(sq["curves"][1]["abs"], seqs[1]["curves"][0]["abs"]);

    // Bad input names what is wrong.
    let e = fails(&[
        "analyze",
        "frame-diff",
        "--root",
        s(&root),
        "--sequences",
        "7",
        "--out",
        s(&out2),
    ]);
    assert!(e.contains("val.json") && e.contains("3 sequences"), "{e}");
    let e = fails(&[
        "analyze",
        "frame-diff",
        "--root",
        s(&root),
        "--sizes",
        "full,0",
        "--out",
        s(&out2),
    ]);
    assert!(e.contains("--sizes") && e.contains("\"0\""), "{e}");
    let e = fails(&[
        "analyze",
        "frame-diff",
        "--root",
        s(&dir),
        "--out",
        s(&out2),
    ]);
    assert!(e.contains("annotations") && e.contains("val.json"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A streaming results file: for each listed sequence, one output per frame finished exactly at
/// that frame's time (so paired with it), holding every `keep`-th ground-truth box of the frame.
fn results_from_gt(gt: &Value, seqs: &[(usize, usize)]) -> Value {
    let names = gt["sequences"].as_array().expect("sequences");
    let mut out = serde_json::Map::new();
    for &(sid, keep) in seqs {
        let images: Vec<&Value> = gt["images"]
            .as_array()
            .expect("images")
            .iter()
            .filter(|im| im["sid"] == sid)
            .collect();
        let mut results = Vec::new();
        for im in &images {
            let anns: Vec<&Value> = gt["annotations"]
                .as_array()
                .expect("annotations")
                .iter()
                .filter(|a| a["image_id"] == im["id"])
                .enumerate()
                .filter(|(k, _)| k % keep == 0)
                .map(|(_, a)| a)
                .collect();
            let boxes: Vec<Value> = anns
                .iter()
                .map(|a| {
                    let b: Vec<f64> = (0..4).map(|i| f(&a["bbox"][i])).collect();
                    json!([b[0], b[1], b[0] + b[2], b[1] + b[3]])
                })
                .collect();
            results.push(json!({
                "bboxes_ltrb": boxes,
                "scores": vec![0.9; anns.len()],
                "labels": anns.iter().map(|a| a["category_id"].clone()).collect::<Vec<_>>(),
            }));
        }
        let n = images.len();
        out.insert(
            names[sid].as_str().expect("name").to_string(),
            json!({
                "timestamps": (0..n).map(|i| i as f64 / 30.0).collect::<Vec<_>>(),
                "input_fidx": (0..n).collect::<Vec<_>>(),
                "results": results,
            }),
        );
    }
    Value::Object(out)
}

/// Average 1-based ranks (ties share their mean rank).
fn ranks(v: &[f64]) -> Vec<f64> {
    v.iter()
        .map(|&x| {
            let below = v.iter().filter(|&&y| y < x).count() as f64;
            let equal = v.iter().filter(|&&y| y == x).count() as f64;
            below + (equal + 1.0) / 2.0
        })
        .collect()
}

fn pearson(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = x.iter().map(|a| (a - mx) * (a - mx)).sum();
    let syy: f64 = y.iter().map(|b| (b - my) * (b - my)).sum();
    sxy / (sxx * syy).sqrt()
}

#[test]
fn factors_give_per_clip_sap_and_the_rank_correlation() {
    let (dir, root) = world("factors");
    let ann = val_ann(&root);
    let gt_json = read_json(&ann);
    let names: Vec<String> = gt_json["sequences"]
        .as_array()
        .expect("sequences")
        .iter()
        .map(|v| v.as_str().expect("name").to_string())
        .collect();
    assert_eq!(names.len(), 3);
    // "perfect": clip 0 every box, clip 1 every other box, clip 2 no outputs at all.
    let r1 = dir.join("perfect.json");
    std::fs::write(
        &r1,
        results_from_gt(&gt_json, &[(0, 1), (1, 2)]).to_string(),
    )
    .expect("write");
    // "third": every third box of every clip.
    let r2 = dir.join("third.json");
    std::fs::write(
        &r2,
        results_from_gt(&gt_json, &[(0, 3), (1, 3), (2, 3)]).to_string(),
    )
    .expect("write");
    let out = dir.join("factors");
    let o = ok(&[
        "analyze",
        "factors",
        "--root",
        s(&root),
        "--results",
        &format!("perfect={}", s(&r1)),
        "--results",
        s(&r2),
        "--out",
        s(&out),
    ]);
    let text = stdout(&o);
    assert!(text.contains("per-clip factors"), "{text}");
    assert!(text.contains("weather + time of day"), "{text}");
    // The toolkit's warning about the clip without outputs.
    assert!(stderr(&o).contains("all-miss"), "{}", stderr(&o));
    let j = read_json(&out.join("factors.json"));
    let clips = j["clips"].as_array().expect("clips");
    assert_eq!(clips.len(), names.len());

    let gt = CocoGt::read(&ann).expect("gt");
    let frames = gt.frames_by_sequence("val").expect("frames");
    for (sid, c) in clips.iter().enumerate() {
        assert_eq!(c["name"], names[sid].as_str());
        assert_eq!(c["frames"], 8);
        // Objects per frame and the small share, counted here from the annotation file.
        let ids: Vec<i64> = frames[sid].iter().map(|&i| gt.images[i].id).collect();
        let counts: Vec<f64> = ids
            .iter()
            .map(|id| gt.annotations.iter().filter(|a| a.image_id == *id).count() as f64)
            .collect();
        let mean = counts.iter().sum::<f64>() / 8.0;
        let var = counts.iter().map(|c| (c - mean) * (c - mean)).sum::<f64>() / 8.0;
        assert!((f(&c["objects_per_frame_mean"]) - mean).abs() < 1e-12);
        assert!((f(&c["objects_per_frame_var"]) - var).abs() < 1e-9);
        let anns: Vec<_> = gt
            .annotations
            .iter()
            .filter(|a| ids.contains(&a.image_id))
            .collect();
        let small = anns
            .iter()
            .filter(|a| a.area.expect("area") < 1024.0)
            .count() as f64;
        assert!((f(&c["small_share"]) - small / anns.len() as f64).abs() < 1e-12);
        // The synthetic world records weather, time of day and motion state.
        for k in ["weather", "time_of_day", "motion_state"] {
            assert_ne!(c[k], "n/a", "{k}");
        }
    }
    // Perfect outputs on clip 0: sAP 1; clip 2 has no outputs in "perfect": all-miss, sAP 0.
    assert!((f(&clips[0]["sap"]["perfect"]) - 1.0).abs() < 1e-12);
    let half = f(&clips[1]["sap"]["perfect"]);
    assert!(half > 0.0 && half < 1.0, "{half}");
    assert_eq!(f(&clips[2]["sap"]["perfect"]), 0.0);
    assert_eq!(clips[2]["no_outputs"], json!(["perfect"]));
    assert_eq!(clips[0]["no_outputs"], json!([]));

    // Per-clip sAP equals `dyronet eval stream` on an annotation file holding only that clip.
    let mut one = gt.clone();
    let keep: Vec<usize> = frames[1].clone();
    one.images = keep.iter().map(|&i| gt.images[i].clone()).collect();
    for im in &mut one.images {
        im.sid = Some(0);
    }
    let ids: Vec<i64> = one.images.iter().map(|im| im.id).collect();
    one.annotations.retain(|a| ids.contains(&a.image_id));
    one.sequences = Some(vec![names[1].clone()]);
    one.seq_dirs = gt.seq_dirs.as_ref().map(|d| vec![d[1].clone()]);
    let one_path = dir.join("clip1.json");
    std::fs::write(&one_path, serde_json::to_string(&one).expect("ser")).expect("write");
    let mut r1_one = read_json(&r1);
    r1_one
        .as_object_mut()
        .expect("map")
        .retain(|k, _| k == &names[1]);
    let r1_one_path = dir.join("perfect_clip1.json");
    std::fs::write(&r1_one_path, r1_one.to_string()).expect("write");
    let ev = dir.join("ev.json");
    ok(&[
        "eval",
        "stream",
        "--annotations",
        s(&one_path),
        "--results",
        s(&r1_one_path),
        "--json",
        s(&ev),
        "-q",
    ]);
    assert_eq!(f(&read_json(&ev)["stats"][0]), half);
    // The whole-split sAP is `dyronet eval stream` on the split.
    ok(&[
        "eval",
        "stream",
        "--annotations",
        s(&ann),
        "--results",
        s(&r2),
        "--json",
        s(&ev),
        "-q",
    ]);
    let results = j["results"].as_array().expect("results");
    assert_eq!(results[1]["name"], "third");
    assert_eq!(results[1]["split_sap"], read_json(&ev)["stats"][0]);

    // Spearman per results file, recomputed from the table.
    for name in ["perfect", "third"] {
        let x: Vec<f64> = clips
            .iter()
            .map(|c| f(&c["objects_per_frame_mean"]))
            .collect();
        let y: Vec<f64> = clips.iter().map(|c| f(&c["sap"][name])).collect();
        let corr = &j["correlation"][name];
        assert_eq!(corr["clips"], 3);
        match corr["spearman"].as_f64() {
            Some(rho) => {
                assert!((-1.0..=1.0).contains(&rho), "{rho}");
                assert!((rho - pearson(&ranks(&x), &ranks(&y))).abs() < 1e-12);
            }
            None => {
                // Undefined only when one side is constant.
                let constant = |v: &[f64]| v.iter().all(|a| *a == v[0]);
                assert!(constant(&x) || constant(&y), "{x:?} {y:?}");
            }
        }
    }
    // One group per weather + time-of-day pair, covering every clip.
    let groups = j["groups"].as_array().expect("groups");
    let n: usize = groups
        .iter()
        .map(|g| g["clips"].as_array().expect("clips").len())
        .sum();
    assert_eq!(n, 3);
    for g in groups {
        let gname = g["group"].as_str().expect("group");
        let members: Vec<&Value> = clips
            .iter()
            .filter(|c| {
                format!(
                    "{}+{}",
                    c["weather"].as_str().expect("w"),
                    c["time_of_day"].as_str().expect("t")
                ) == gname
            })
            .collect();
        assert_eq!(members.len(), g["clips"].as_array().expect("clips").len());
        let m = members.iter().map(|c| f(&c["sap"]["third"])).sum::<f64>() / members.len() as f64;
        assert!((f(&g["sap_mean"]["third"]) - m).abs() < 1e-12);
    }
    let img = image::open(out.join("factors_scatter.png"))
        .expect("png")
        .to_rgb8();
    assert!(img.width() >= 800);

    // Bad input names the file or the option.
    let bad = dir.join("bad.json");
    std::fs::write(
        &bad,
        r#"{"no-such-sequence": {"timestamps": [], "input_fidx": [], "results": []}}"#,
    )
    .expect("write");
    let e = fails(&[
        "analyze",
        "factors",
        "--root",
        s(&root),
        "--results",
        s(&bad),
        "--out",
        s(&out),
    ]);
    assert!(
        e.contains("bad.json") && e.contains("no-such-sequence"),
        "{e}"
    );
    let e = fails(&[
        "analyze",
        "factors",
        "--root",
        s(&root),
        "--results",
        &format!("a={}", s(&r1)),
        "--results",
        &format!("a={}", s(&r2)),
        "--out",
        s(&out),
    ]);
    assert!(e.contains("\"a\"") && e.contains("twice"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A latency profile with one constant forward time per branch (seconds).
fn write_profile(path: &Path, branches: &[(&str, f64)]) {
    let t = |x: f64| json!({"samples_s": [x], "median_s": x, "p90_s": x, "mean_s": x});
    let b: serde_json::Map<String, Value> = branches
        .iter()
        .map(|(n, f)| {
            (
                n.to_string(),
                json!({"mode": "streaming", "size": [64, 96], "forward": t(*f),
                    "postprocess": t(0.001)}),
            )
        })
        .collect();
    let p = json!({"format": "dyronet-latency-profile", "version": 1, "device": "cpu",
        "threads": 1, "size": [64, 96], "runs": 1, "warmup": 0, "branches": b,
        "router": t(0.002), "mean_diff": t(0.0005)});
    std::fs::write(path, p.to_string()).expect("profile");
}

#[test]
fn state_table_is_each_states_majority_with_ties_to_the_faster_branch() {
    let dir = std::env::temp_dir().join(format!("dyronet-analyze-{}-state", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    // Branch "a" is the slower one (50 ms against 20 ms): a tie goes to "b", not to the first
    // name. By hand: stop a a b → a; straight a b → tie → b; turning b b a → b.
    let rows = [
        (1, "stop", "a"),
        (2, "stop", "a"),
        (3, "stop", "b"),
        (4, "straight", "a"),
        (5, "straight", "b"),
        (6, "turning", "b"),
        (7, "turning", "b"),
        (8, "turning", "a"),
    ];
    let mut images: Vec<Value> = rows
        .iter()
        .map(|(id, st, _)| json!({"id": id, "motion_state": st}))
        .collect();
    images.push(json!({"id": 9})); // undecided and stateless: not in the way
    let ann = dir.join("train.json");
    std::fs::write(
        &ann,
        json!({"images": images, "annotations": [], "categories": []}).to_string(),
    )
    .expect("ann");
    let mut dec: serde_json::Map<String, Value> = rows
        .iter()
        .map(|(id, _, b)| (id.to_string(), json!(b)))
        .collect();
    dec.insert("default".into(), json!("a")); // not a decision
    let decisions = dir.join("decisions.json");
    std::fs::write(&decisions, Value::Object(dec.clone()).to_string()).expect("dec");
    let profile = dir.join("profile.json");
    write_profile(&profile, &[("a", 0.05), ("b", 0.02)]);
    let out = dir.join("table.json");
    let args = |d: &Path, o: &Path| {
        vec![
            "analyze".to_string(),
            "state-table".into(),
            "--decisions".into(),
            s(d).into(),
            "--annotations".into(),
            s(&ann).into(),
            "--profile".into(),
            s(&profile).into(),
            "--out".into(),
            s(o).into(),
        ]
    };
    let run = |v: &[String]| dyronet(&v.iter().map(String::as_str).collect::<Vec<_>>());
    let o = run(&args(&decisions, &out));
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(
        text.contains("fastest first: b, a") && text.contains("8 decisions"),
        "{text}"
    );
    let t = read_json(&out);
    assert_eq!(
        t["branches"],
        json!({"stop": "a", "straight": "b", "turning": "b"})
    );
    assert_eq!(t["field"], "motion_state");
    assert_eq!(t["counts"]["stop"], json!({"a": 2, "b": 1}));
    assert_eq!(t["counts"]["straight"], json!({"a": 1, "b": 1}));
    assert!(t.get("default").is_none(), "{t}");
    // --default adds the fallback; an unknown one is refused.
    let mut v = args(&decisions, &out);
    v.extend(["--default".to_string(), "a".to_string()]);
    let o = run(&v);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(read_json(&out)["default"], "a");
    let mut v = args(&decisions, &out);
    v.extend(["--default".to_string(), "c".to_string()]);
    let o = run(&v);
    assert!(
        !o.status.success() && stderr(&o).contains("--default c"),
        "{}",
        stderr(&o)
    );
    // Decisions on an image the annotations do not state (another world's) are refused.
    dec.insert("9".into(), json!("a"));
    let other = dir.join("other.json");
    std::fs::write(&other, Value::Object(dec).to_string()).expect("dec");
    let o = run(&args(&other, &dir.join("never.json")));
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("image id 9") && e.contains("motion_state"),
        "{e}"
    );
    assert!(!dir.join("never.json").exists());
}
