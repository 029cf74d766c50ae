//! `dyronet bench latency`, `dyronet stream run` (simulated and real-time clocks) and the
//! streaming demo, on a tiny synthetic world and a bank of two fixture nano models.

mod common;
use common::*;
use std::path::{Path, PathBuf};
use std::process::Command;

use dyronet_data::fixtures;
use dyronet_geom::matching::{compare, Detection, Rules};
use serde_json::Value;

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dyronet-run-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

/// A world of `seqs` val sequences (plus one train) × `frames` at 64×96, and a bank of two
/// fixture StreamYOLO-nano branches ("a", "b") with the fixture router.
fn setup(name: &str, seqs: usize, frames: usize) -> (PathBuf, PathBuf, PathBuf) {
    let dir = tmpdir(name);
    let root = dir.join("world");
    ok(&[
        "data",
        "synth",
        "--out",
        s(&root),
        "--sequences",
        &(seqs + 1).to_string(),
        "--frames",
        &frames.to_string(),
        "--size",
        "64x96",
        "--split-ratio",
        "0",
        "--force",
    ]);
    let w = fixtures::root().join("streamyolo_nano/streamyolo_nano.safetensors");
    let r = fixtures::root().join("router/speed_detector_k2.safetensors");
    assert!(w.is_file(), "fixture {} is missing", w.display());
    assert!(r.is_file(), "fixture {} is missing", r.display());
    let bank = dir.join("bank.toml");
    std::fs::write(
        &bank,
        format!(
            "[router]\nweights = {r:?}\n\n[[branch]]\nname = \"a\"\nfamily = \"streamyolo\"\nscale = \"0.33x0.25\"\nweights = {w:?}\n\n[[branch]]\nname = \"b\"\nfamily = \"streamyolo\"\nscale = \"0.33x0.25\"\nweights = {w:?}\n"
        ),
    )
    .expect("bank");
    (dir, root, bank)
}

/// A latency profile (the `bench latency` layout) with these forward samples per branch, decode
/// and NMS 1 ms, a support pass of 10 ms, the router 2 ms and the mean difference 0.5 ms.
fn write_profile(path: &Path, branches: &[(&str, &[f64])]) {
    let t = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        serde_json::json!({"samples_s": v, "median_s": s[s.len() / 2], "p90_s": s[s.len() - 1],
            "mean_s": v.iter().sum::<f64>() / v.len() as f64})
    };
    let b: serde_json::Map<String, Value> = branches
        .iter()
        .map(|(n, f)| {
            (
                n.to_string(),
                serde_json::json!({"mode": "streaming", "size": [64, 96], "forward": t(f),
                    "support": t(&[0.01]), "postprocess": t(&[0.001])}),
            )
        })
        .collect();
    let p = serde_json::json!({"format": "dyronet-latency-profile", "version": 1, "device": "cpu",
        "threads": 1, "size": [64, 96], "runs": 1, "warmup": 0, "branches": b,
        "router": t(&[0.002]), "mean_diff": t(&[0.0005])});
    std::fs::write(path, p.to_string()).expect("profile");
}

#[test]
fn bench_latency_writes_a_valid_profile() {
    let (dir, _root, bank) = setup("bench", 1, 2);
    let out = dir.join("profile.json");
    let o = ok(&[
        "bench",
        "latency",
        "--bank",
        s(&bank),
        "--size",
        "64x96",
        "--runs",
        "4",
        "--warmup",
        "1",
        "--out",
        s(&out),
    ]);
    assert!(
        stderr(&o).contains("forward (streaming, 64x96)"),
        "{}",
        stderr(&o)
    );
    let p = read_json(&out);
    assert_eq!(p["format"], "dyronet-latency-profile");
    assert_eq!(p["version"], 2);
    assert_eq!(
        (&p["device"], &p["dtype"], &p["batch"], &p["synchronized"]),
        (
            &serde_json::json!("cpu"),
            &serde_json::json!("f32"),
            &serde_json::json!(1),
            &serde_json::json!(false)
        )
    );
    assert!(p["device_name"].as_str().is_some_and(|n| !n.is_empty()));
    // One sample per run, ordered statistics.
    let check = |what: &str, e: &Value| {
        let v: Vec<f64> = e["samples_s"]
            .as_array()
            .unwrap_or_else(|| panic!("{what}: samples"))
            .iter()
            .map(|x| x.as_f64().expect("number"))
            .collect();
        assert_eq!(v.len(), 4, "{what}: one sample per run");
        assert!(v.iter().all(|&x| x > 0.0 && x < 10.0), "{what}: {v:?}");
        let (lo, hi) = (
            v.iter().copied().fold(f64::INFINITY, f64::min),
            v.iter().copied().fold(0.0, f64::max),
        );
        let med = e["median_s"].as_f64().expect("median");
        let p90 = e["p90_s"].as_f64().expect("p90");
        assert!(
            lo <= med && med <= p90 && p90 <= hi,
            "{what}: {lo} {med} {p90} {hi}"
        );
    };
    for name in ["a", "b"] {
        let e = &p["branches"][name];
        assert_eq!(e["mode"], "streaming");
        for part in ["forward", "support", "postprocess"] {
            check(&format!("{name}.{part}"), &e[part]);
        }
    }
    check("router", &p["router"]);
    check("mean_diff", &p["mean_diff"]);
    assert_eq!(p["threads"], 1);
    assert_eq!(p["size"], serde_json::json!([64, 96]));
    // `stream simulate` reads it as a runtime profile.
    let ann = dir.join("world/Argoverse-HD/annotations/val.json");
    let dets = dir.join("empty.json");
    std::fs::write(&dets, "[]").expect("dets");
    ok(&[
        "stream",
        "simulate",
        "--annotations",
        s(&ann),
        "--dets",
        &format!("a={}", s(&dets)),
        "--runtime",
        &format!("a={}", s(&out)),
        "--out",
        s(&dir.join("r.json")),
    ]);
}

#[test]
fn simulated_run_equals_simulate_on_cached_offline_detections() {
    let (dir, root, bank) = setup("sim", 2, 12);
    let ann = root.join("Argoverse-HD/annotations/val.json");
    // Offline detections of branch a on every frame, through the dispatcher.
    let dets = dir.join("dets_a.json");
    // One libtorch thread, as `stream run` uses: multi-threaded reductions round differently.
    let o = Command::new(env!("CARGO_BIN_EXE_dyronet"))
        .env("OMP_NUM_THREADS", "1")
        .args([
            "detect",
            "--bank",
            s(&bank),
            "--policy",
            "fixed:0",
            "--annotations",
            s(&ann),
            "--root",
            s(&root),
            "--size",
            "64x96",
            "--out",
            s(&dets),
        ])
        .output()
        .expect("run dyronet");
    assert!(o.status.success(), "{}", stderr(&o));
    // An empirical profile (drawn with seeds 0 and 1, as both commands do) below one frame:
    // every frame is processed, so the live StreamYOLO buffer always holds frame t−1 and the
    // streaming output is the offline one (skipped frames: `live_output_after_skips_...`).
    let prof = dir.join("prof.json");
    write_profile(&prof, &[("a", &[0.02, 0.021, 0.03]), ("b", &[0.5])]);
    let sim = dir.join("sim.json");
    ok(&[
        "stream",
        "simulate",
        "--annotations",
        s(&ann),
        "--dets",
        &format!("a={}", s(&dets)),
        "--runtime",
        &format!("a={}", s(&prof)),
        "--out",
        s(&sim),
    ]);
    let live = dir.join("live.json");
    ok(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--strategy",
        "fixed:0",
        "--profile",
        s(&prof),
        "--size",
        "64x96",
        "--out",
        s(&live),
    ]);
    let (a, b) = (read_json(&sim), read_json(&live));
    let (a, b) = (a.as_object().expect("obj"), b.as_object().expect("obj"));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    let mut outputs = 0;
    for (seq, x) in a {
        let y = &b[seq];
        for k in ["timestamps", "input_fidx", "runtime"] {
            assert_eq!(x[k], y[k], "{seq}: {k}");
        }
        let (xr, yr) = (
            x["results"].as_array().expect("r"),
            y["results"].as_array().expect("r"),
        );
        assert_eq!(xr.len(), yr.len());
        outputs += xr.len();
        for (i, (p, q)) in xr.iter().zip(yr).enumerate() {
            assert_eq!(p["scores"], q["scores"], "{seq} output {i}");
            assert_eq!(p["labels"], q["labels"], "{seq} output {i}");
            let flat = |v: &Value| -> Vec<f64> {
                v["bboxes"]
                    .as_array()
                    .or_else(|| v["bboxes_ltrb"].as_array())
                    .expect("boxes")
                    .iter()
                    .flat_map(|b| {
                        b.as_array()
                            .expect("box")
                            .iter()
                            .map(|c| c.as_f64().expect("f"))
                    })
                    .collect()
            };
            let (fp, fq) = (flat(p), flat(q));
            assert_eq!(fp.len(), fq.len());
            // COCO ltwh round trip of the cached list: equal up to the last bits.
            for (u, v) in fp.iter().zip(&fq) {
                assert!(
                    (u - v).abs() <= 1e-9 * u.abs().max(1.0),
                    "{seq} output {i}: {u} vs {v}"
                );
            }
        }
    }
    assert!(outputs > 20, "the run emitted outputs");
    // Scored the same way.
    let sap = |r: &Path| {
        let j = dir.join("ev.json");
        ok(&[
            "eval",
            "stream",
            "--annotations",
            s(&ann),
            "--results",
            s(r),
            "--json",
            s(&j),
        ]);
        read_json(&j)
    };
    assert_eq!(sap(&sim)["stats"], sap(&live)["stats"]);
    // The router strategy runs (the fixture router) and writes a trace with both branches legal.
    let tr = dir.join("trace.json");
    ok(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--strategy",
        "router",
        "--runtime",
        "0.04",
        "--scheduler",
        "dynamic",
        "--size",
        "64x96",
        "--out",
        s(&dir.join("router.json")),
        "--trace",
        s(&tr),
    ]);
    let t = read_json(&tr);
    assert!(t["traces"][0]["steps"]
        .as_array()
        .is_some_and(|a| !a.is_empty()));
    let moe_prof = dir.join("moe_prof.json");
    write_profile(&moe_prof, &[("a", &[0.05, 0.021, 0.09]), ("b", &[0.5])]);
    moe_over_identical_branches(&dir, &root, &bank, &moe_prof);
    // --history true-previous must charge the recomputed buffers: a profile, not a constant.
    let o = dyronet(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--strategy",
        "fixed:0",
        "--history",
        "true-previous",
        "--runtime",
        "0.05",
        "--size",
        "64x96",
        "--out",
        s(&dir.join("tp.json")),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("--profile"),
        "{}",
        stderr(&o)
    );
    // With a profile: stale frames pay decode + forward + the 10 ms support pass, in the trace.
    let tr = dir.join("tp_trace.json");
    ok(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--strategy",
        "fixed:0",
        "--history",
        "true-previous",
        "--profile",
        s(&moe_prof),
        "--size",
        "64x96",
        "--out",
        s(&dir.join("tp.json")),
        "--trace",
        s(&tr),
    ]);
    let mut charged = 0;
    for t in read_json(&tr)["traces"].as_array().expect("traces") {
        let mut prev: Option<i64> = None;
        for st in t["steps"].as_array().expect("steps") {
            if st["runtime_s"].is_null() {
                continue;
            }
            let f = st["frame"].as_i64().expect("frame");
            let stale = f > 0 && prev != Some(f - 1);
            assert_eq!(st["extra_s"].as_f64(), stale.then_some(0.01), "{st}");
            charged += usize::from(stale);
            prev = Some(f);
        }
    }
    assert!(
        charged > 0,
        "frames were skipped, so buffers were recomputed"
    );
}

/// One streaming output (`bboxes_ltrb`, `scores`, `labels`) as detections, each value within
/// 1e-4 + 1e-4·|v|.
fn output_detections(v: &Value) -> Vec<Detection> {
    let num = |e: &Value| e.as_f64().expect("number");
    let boxes = v["bboxes_ltrb"].as_array().expect("boxes");
    let scores = v["scores"].as_array().expect("scores");
    let labels = v["labels"].as_array().expect("labels");
    assert!(
        boxes.len() == scores.len() && scores.len() == labels.len(),
        "{v}"
    );
    boxes
        .iter()
        .zip(scores)
        .zip(labels)
        .map(|((b, s), l)| {
            let b: Vec<f64> = b.as_array().expect("box").iter().map(num).collect();
            Detection::new(
                l.as_i64().expect("label"),
                [b[0], b[1], b[2], b[3]],
                num(s),
                1e-4,
                1e-4,
            )
        })
        .collect()
}

/// MoE over two identical branches: the gate-weighted mixture equals the branch up to the float
/// rounding of Σ w_k = 1; its runtime is the sum of the branches' (first samples 0.05 + 0.5) plus
/// one decode (1 ms) and the gate (2 ms).
fn moe_over_identical_branches(dir: &Path, root: &Path, bank: &Path, prof: &Path) {
    let gate = fixtures::root().join("router/speed_detector_k2.safetensors");
    let run = |strategy: &str, timing: [&str; 2], out: &Path, extra: &[&str]| {
        let mut args = vec![
            "stream",
            "run",
            "--bank",
            s(bank),
            "--root",
            s(root),
            "--strategy",
            strategy,
            timing[0],
            timing[1],
            "--size",
            "64x96",
            "--out",
            s(out),
        ];
        args.extend_from_slice(extra);
        dyronet(&args)
    };
    let (fixed, moe) = (dir.join("fixed.json"), dir.join("moe.json"));
    let gate_args = ["--moe-gate", s(&gate)];
    assert!(run("fixed:0", ["--runtime", "0.04"], &fixed, &[])
        .status
        .success());
    let o = run("moe", ["--runtime", "0.04"], &moe, &gate_args);
    assert!(o.status.success(), "{}", stderr(&o));
    let (a, b) = (read_json(&fixed), read_json(&moe));
    let mut boxes = 0;
    // Matched sets (the mixture equals the branch only up to float rounding, so a near-tie at the
    // score threshold, in NMS or between two classes may come out either way).
    let rules = Rules::default(); // stream run's --conf 0.01 --nms 0.65, class-aware
    for (seq, x) in a.as_object().expect("obj") {
        let y = &b[seq];
        assert_eq!(x["input_fidx"], y["input_fidx"], "{seq}");
        let (xr, yr) = (
            x["results"].as_array().expect("r"),
            y["results"].as_array().expect("r"),
        );
        assert_eq!(xr.len(), yr.len(), "{seq}: outputs");
        for (i, (p, q)) in xr.iter().zip(yr).enumerate() {
            let (want, ours) = (output_detections(p), output_detections(q));
            boxes += want.len();
            let r = compare(&ours, &want, &rules);
            r.assert_ok(&format!(
                "{seq} output {i}: MoE over identical branches vs fixed:0"
            ));
        }
    }
    assert!(boxes > 0, "the branch detected something to compare");
    let o = run("moe", ["--profile", s(prof)], &moe, &gate_args);
    assert!(o.status.success(), "{}", stderr(&o));
    for (seq, y) in read_json(&moe).as_object().expect("obj") {
        for r in y["runtime"].as_array().expect("runtime") {
            assert!((r.as_f64().expect("f") - 0.553).abs() < 1e-12, "{seq}: {r}");
        }
    }
    // Without --moe-gate (and no moe_gate.safetensors beside the bank) the bank's router is the
    // gate (SPEC §2.3); the gate file above holds the same weights as this bank's router.
    let with_gate = read_json(&moe);
    let o = run("moe", ["--profile", s(prof)], &moe, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(read_json(&moe), with_gate, "the router as the gate");
    // A named gate file that does not exist: a clear error.
    let missing = dir.join("no_gate.safetensors");
    let o = run(
        "moe",
        ["--runtime", "0.04"],
        &moe,
        &["--moe-gate", s(&missing)],
    );
    assert!(
        !o.status.success() && stderr(&o).contains("needs a gate"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn realtime_smoke() {
    let (dir, root, bank) = setup("rt", 1, 30);
    let ann = root.join("Argoverse-HD/annotations/val.json");
    let out = dir.join("rt.json");
    ok(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--strategy",
        "random:3",
        "--clock",
        "realtime",
        "--size",
        "64x96",
        "--out",
        s(&out),
    ]);
    let v = read_json(&out);
    let seqs = v.as_object().expect("obj");
    assert_eq!(seqs.len(), 1);
    let o = seqs.values().next().expect("seq");
    let ts: Vec<f64> = o["timestamps"]
        .as_array()
        .expect("ts")
        .iter()
        .map(|x| x.as_f64().expect("f"))
        .collect();
    let k: Vec<i64> = o["input_fidx"]
        .as_array()
        .expect("k")
        .iter()
        .map(|x| x.as_i64().expect("i"))
        .collect();
    assert!(
        !ts.is_empty(),
        "at least the first frame completes within 30 frames (1 s)"
    );
    assert!(ts.windows(2).all(|w| w[0] < w[1]), "{ts:?}");
    assert!(ts.iter().all(|&t| t > 0.0 && t < 1.0), "{ts:?}");
    assert!(
        k.windows(2).all(|w| w[0] < w[1]) && k.iter().all(|&i| (0..30).contains(&i)),
        "{k:?}"
    );
    ok(&[
        "eval",
        "stream",
        "--annotations",
        s(&ann),
        "--results",
        s(&out),
    ]);
    // infinite GPUs need the simulated clock
    let o = dyronet(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--clock",
        "realtime",
        "--scheduler",
        "infinite",
        "--out",
        s(&out),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("--clock simulated"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn quick_demo_writes_every_file() {
    let dir = tmpdir("demo");
    let out = dir.join("demo");
    // A per-motion-state table as an extra strategy: nano when stopped or turning, tiny straight.
    let table = dir.join("state_table.json");
    std::fs::write(
        &table,
        serde_json::json!({"branches": {"stop": "nano", "straight": "tiny", "turning": "nano"}})
            .to_string(),
    )
    .expect("table");
    let extra = format!("ego=state-table:{}", table.display());
    let o = ok(&[
        "demo",
        "--quick",
        "--out",
        s(&out),
        "--extra-strategy",
        &extra,
    ]);
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    for f in [
        "summary.txt",
        "summary.json",
        "profile.json",
        "sap.png",
        "latency.png",
        "choice_router.png",
        "choice_mean-diff.png",
        "choice_random.png",
    ] {
        let p = out.join(f);
        assert!(
            p.is_file() && std::fs::metadata(&p).expect("meta").len() > 100,
            "{} missing",
            p.display()
        );
    }
    let png = std::fs::read(out.join("sap.png")).expect("png");
    assert_eq!(&png[1..4], b"PNG");
    let frames = std::fs::read_dir(out.join("frames"))
        .expect("frames")
        .count();
    assert!(frames >= 1, "annotated frames");
    let sm = read_json(&out.join("summary.json"));
    let rows = sm["strategies"].as_array().expect("rows");
    let names: Vec<&str> = rows
        .iter()
        .map(|r| r["strategy"].as_str().expect("name"))
        .collect();
    assert_eq!(
        names,
        [
            "fixed:nano",
            "fixed:tiny",
            "random",
            "mean-diff",
            "router",
            "ego",
            "moe",
            "streaming-oracle"
        ]
    );
    // The state table ran per frame on each frame's motion state, and got the routers' intervals.
    let ego = &rows[5];
    let by = ego["shares_by_motion_state"].as_object().expect("by state");
    assert!(!by.is_empty(), "{ego}");
    for (state, sh) in by {
        let want = if state == "straight" { 1 } else { 0 };
        assert_eq!(sh[want], 1.0, "{state}: {ego}");
    }
    for r in rows.iter().filter(|r| r["strategy"] != "ego") {
        let d = &r["extra_minus"]["ego"];
        let (lo, hi) = (d["lo"].as_f64().expect("lo"), d["hi"].as_f64().expect("hi"));
        assert!(lo <= hi, "{r}");
    }
    assert!(
        sm["streaming_oracle"]["extra_strategies"]["ego"]["minus_best_fixed"].is_object(),
        "{}",
        sm["streaming_oracle"]
    );
    assert!(text.contains("ego − fixed:tiny"), "{text}");
    // A bad table fails before any network runs, naming the flag.
    let bad = dir.join("bad_table.json");
    std::fs::write(&bad, r#"{"branches": {"stop": "small"}}"#).expect("bad");
    let e = stderr(&dyronet(&[
        "demo",
        "--quick",
        "--no-offline",
        "--out",
        s(&dir.join("demo_bad")),
        "--extra-strategy",
        &format!("ego=state-table:{}", bad.display()),
    ]));
    assert!(
        e.contains("--extra-strategy") && e.contains("no branch \"small\""),
        "{e}"
    );
    // A label the report would take for a router's row is refused.
    let e = stderr(&dyronet(&[
        "demo",
        "--quick",
        "--no-offline",
        "--out",
        s(&dir.join("demo_bad")),
        "--extra-strategy",
        "router2=fixed:nano",
    ]));
    assert!(e.contains("name the routers' rows"), "{e}");
    // The bundled router was trained for the edge profile: the demo runs it by default, derived
    // from the profile measured here (which it keeps beside it).
    assert_eq!(
        sm["latency_profile"]["name"], "edge",
        "{}",
        sm["latency_profile"]
    );
    assert_eq!(sm["latency_profile"]["cross_profile"], false);
    for f in ["measured_profile.json", "streaming_oracle_table.json"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let prof = read_json(&out.join("profile.json"));
    assert_eq!(prof["derived"]["name"], "edge", "{prof}");
    // Intervals: every row has its own; every non-router row the router minus it, with lo <= hi.
    assert!(
        sm["bootstrap"]["replicates"].as_u64() == Some(2000),
        "{}",
        sm["bootstrap"]
    );
    for r in rows {
        assert!(r["sap_interval"]["estimate"].is_number(), "{r}");
        assert!(r["sap_by_motion_state"].is_object(), "{r}");
        if r["strategy"] != "router" {
            let d = &r["router_minus"]["router"];
            let (lo, hi) = (d["lo"].as_f64().expect("lo"), d["hi"].as_f64().expect("hi"));
            assert!(lo <= hi, "{r}");
        }
    }
    assert!(
        sm["streaming_oracle"]["minus_best_fixed"].is_object(),
        "{}",
        sm["streaming_oracle"]
    );
    assert!(text.contains("95 % paired bootstrap intervals"), "{text}");
    for r in rows {
        let sh: f64 = r["shares"]
            .as_array()
            .expect("shares")
            .iter()
            .map(|x| x.as_f64().expect("f"))
            .sum();
        assert!((sh - 1.0).abs() < 1e-9, "{r}");
        assert!(
            r["sap"].as_f64().is_some_and(|x| (0.0..=1.0).contains(&x))
                || r["sap"].as_f64() == Some(-1.0)
        );
    }
    // Fixed strategies use one branch only; MoE runs the mixture (the virtual third branch).
    assert_eq!(rows[0]["shares"], serde_json::json!([1.0, 0.0]));
    assert_eq!(rows[6]["shares"], serde_json::json!([0.0, 0.0, 1.0]));
    assert!(
        text.contains("sAP of the router minus each other strategy"),
        "{text}"
    );
    assert!(text.contains("sAP50"), "{text}");
}

#[test]
fn random_seed_picks_the_same_branch_per_frame_in_every_command() {
    let (dir, root, bank) = setup("random", 2, 12);
    let ann = root.join("Argoverse-HD/annotations/val.json");
    let gt: Value = read_json(&ann);
    // (sequence index, frame index) of every image, in image order.
    let seqs: Vec<String> = gt["sequences"]
        .as_array()
        .expect("sequences")
        .iter()
        .map(|v| v.as_str().expect("name").to_string())
        .collect();
    let keys: Vec<(usize, usize)> = gt["images"]
        .as_array()
        .expect("images")
        .iter()
        .map(|im| {
            (
                im["sid"].as_u64().expect("sid") as usize,
                im["fid"].as_u64().expect("fid") as usize,
            )
        })
        .collect();
    // eval dyronet: a choice per frame.
    let ev = dir.join("ev.json");
    ok(&[
        "eval",
        "dyronet",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--strategy",
        "random:5",
        "--size",
        "64x96",
        "--json",
        s(&ev),
    ]);
    let choices: Vec<u64> = read_json(&ev)["results"][0]["choices"]
        .as_array()
        .expect("choices")
        .iter()
        .map(|c| c.as_u64().expect("branch"))
        .collect();
    assert_eq!(choices.len(), keys.len());
    assert!(choices.contains(&0) && choices.contains(&1), "{choices:?}");
    let offline: std::collections::HashMap<(usize, usize), u64> =
        keys.iter().copied().zip(choices.iter().copied()).collect();
    // stream simulate and stream run: the trace's choice per candidate frame (50 ms per frame:
    // some frames are skipped, and the draw of the others must not move).
    let dets = dir.join("empty.json");
    std::fs::write(&dets, "[]").expect("dets");
    let (t_sim, t_run) = (dir.join("t_sim.json"), dir.join("t_run.json"));
    ok(&[
        "stream",
        "simulate",
        "--annotations",
        s(&ann),
        "--dets",
        &format!("a={}", s(&dets)),
        "--dets",
        &format!("b={}", s(&dets)),
        "--runtime",
        "a=0.05",
        "--runtime",
        "b=0.05",
        "--strategy",
        "random:5",
        "--out",
        s(&dir.join("sim.json")),
        "--trace",
        s(&t_sim),
    ]);
    ok(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--strategy",
        "random:5",
        "--runtime",
        "0.05",
        "--size",
        "64x96",
        "--out",
        s(&dir.join("run.json")),
        "--trace",
        s(&t_run),
    ]);
    for t in [&t_sim, &t_run] {
        let mut n = 0;
        for (sid, tr) in read_json(t)["traces"]
            .as_array()
            .expect("traces")
            .iter()
            .enumerate()
        {
            assert_eq!(tr["sequence"], seqs[sid].as_str());
            for st in tr["steps"].as_array().expect("steps") {
                let f = st["frame"].as_u64().expect("frame") as usize;
                let b = st["branch"].as_u64().expect("branch");
                assert_eq!(
                    Some(&b),
                    offline.get(&(sid, f)),
                    "{}: sequence {sid} frame {f}",
                    t.display()
                );
                n += 1;
            }
        }
        assert!(n > 8, "{}: {n} candidate frames", t.display());
    }
}

/// `stream run --save-video`: every frame of every sequence, with the output the streaming
/// evaluation pairs it with, in one video at the stream's rate.
#[test]
fn save_video_writes_every_frame_of_the_stream() {
    use dyronet_runtime::video;
    if let Err(e) = video::ffmpeg().and_then(|_| video::ffprobe()) {
        panic!("this test needs ffmpeg (bash scripts/setup-libtorch.sh --ffmpeg): {e}");
    }
    let (dir, root, bank) = setup("save-video", 2, 10);
    let v = dir.join("stream.mp4");
    ok(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--strategy",
        "fixed:0",
        "--runtime",
        "0.05",
        "--size",
        "64x96",
        "--out",
        s(&dir.join("r.json")),
        "--save-video",
        s(&v),
    ]);
    let info = video::probe(&v).expect("probe");
    assert_eq!(info.frames, 20, "{info:?}");
    assert_eq!((info.width, info.height), (96, 64), "{info:?}");
    assert!((info.fps - 30.0).abs() < 1e-6, "{info:?}");
}

/// `--channels-last` on the live path (StreamYOLO's buffered features reused across frames, the
/// router, a skipping schedule): the same timestamps and frames, and the same detections within
/// the f32 rounding of the NHWC kernels, as the contiguous run.
#[test]
fn channels_last_streams_the_same_outputs() {
    use dyronet_geom::matching::{compare, Rules};
    let (dir, root, bank) = setup("channels-last", 2, 12);
    let run = |extra: &[&str], out: &Path| {
        let mut a = vec![
            "stream",
            "run",
            "--bank",
            s(&bank),
            "--root",
            s(&root),
            "--strategy",
            "router",
            "--runtime",
            "0.05",
            "--size",
            "64x96",
            "--out",
            s(out),
            "--quiet",
        ];
        a.extend_from_slice(extra);
        ok(&a);
        read_json(out)
    };
    let plain = run(&[], &dir.join("plain.json"));
    let cl = run(&["--channels-last"], &dir.join("cl.json"));
    let seqs = plain.as_object().expect("object");
    assert_eq!(seqs.len(), 2);
    let rules = Rules {
        score_threshold: Some(0.05),
        ordered: false,
        iou_tol: 0.01,
        ..Rules::default()
    };
    let mut boxes = 0;
    for (name, p) in seqs {
        let c = &cl[name];
        assert_eq!(p["timestamps"], c["timestamps"], "{name}");
        assert_eq!(p["input_fidx"], c["input_fidx"], "{name}");
        // Boxes of the fixture weights reach 1 000 px: the kernels' rounding grows with them
        // (carried through exp in the decode), so the tolerance is relative as well.
        let (a, b) = (stream_outputs(c, 0.05, 2e-4), stream_outputs(p, 0.05, 2e-4));
        for (k, (x, y)) in a.iter().zip(&b).enumerate() {
            boxes += y.iter().filter(|d| d.score >= 0.05).count();
            compare(x, y, &rules)
                .assert_ok(&format!("{name} output {k}: channels-last vs contiguous"));
        }
    }
    assert!(boxes > 0, "something to compare");
}

/// `stream run --strategy streaming-oracle:W`: the search runs on the live source (both
/// histories: under true-previous the support passes' draws must be restored for every
/// simulation), `--save-table` writes its decisions, and `stream run --strategy table:FILE`
/// replays them to the identical results file.
#[test]
fn streaming_oracle_in_stream_run_replays_exactly_from_its_table() {
    let (dir, root, bank) = setup("soracle", 2, 12);
    let prof = dir.join("prof.json");
    // Both branches slower than a frame: frames are skipped, so under true-previous every
    // output recomputes a stale buffer, with support passes of several durations.
    write_profile(&prof, &[("a", &[0.045, 0.05]), ("b", &[0.07, 0.09])]);
    let mut p = read_json(&prof);
    for b in ["a", "b"] {
        p["branches"][b]["support"] = serde_json::json!({"samples_s": [0.004, 0.012, 0.03],
            "median_s": 0.012, "p90_s": 0.03, "mean_s": 0.046 / 3.0});
    }
    std::fs::write(&prof, p.to_string()).expect("profile");
    let run = |strategy: &str, history: &str, out: &Path, extra: &[&str]| {
        let mut args = vec![
            "stream",
            "run",
            "--bank",
            s(&bank),
            "--root",
            s(&root),
            "--strategy",
            strategy,
            "--history",
            history,
            "--profile",
            s(&prof),
            "--size",
            "64x96",
            "--out",
            s(out),
        ];
        args.extend_from_slice(extra);
        ok(&args)
    };
    for history in ["processed", "true-previous"] {
        let (res, table, trace) = (
            dir.join(format!("oracle_{history}.json")),
            dir.join(format!("table_{history}.json")),
            dir.join(format!("trace_{history}.json")),
        );
        let o = run(
            "streaming-oracle:3",
            history,
            &res,
            &[
                "--save-table",
                s(&table),
                "--trace",
                s(&trace),
                "--evaluate",
            ],
        );
        let text = stdout(&o);
        assert!(
            text.contains("streaming oracle: 8 windows of 3 frames") && text.contains("sAP"),
            "{text}"
        );
        let t = read_json(&trace);
        assert_eq!(t["policy"], "streaming-oracle:3");
        assert_eq!(t["oracle"]["options"]["window"], 3);
        assert_eq!(t["oracle"]["decisions"].as_array().map(Vec::len), Some(2));
        // Every image of the split, by name.
        let tab = read_json(&table);
        let m = tab.as_object().expect("table");
        assert_eq!(m.len(), 24);
        assert!(m.values().all(|v| v == "a" || v == "b"), "{tab}");
        if history == "true-previous" {
            let charged: Vec<f64> = t["traces"]
                .as_array()
                .expect("traces")
                .iter()
                .flat_map(|tr| tr["steps"].as_array().expect("steps"))
                .filter_map(|st| st["extra_s"].as_f64())
                .collect();
            assert!(
                charged.len() > 4 && charged.iter().any(|&x| x != charged[0]),
                "support passes charged: {charged:?}"
            );
        }
        let replay = dir.join(format!("replay_{history}.json"));
        run(&format!("table:{}", s(&table)), history, &replay, &[]);
        // (Not assert_eq: the files are long.)
        assert!(
            read_json(&replay) == read_json(&res),
            "history {history}: the replay of the table differs from the oracle's run"
        );
    }
    // The oracle needs the simulated clock; --save-table needs the oracle.
    let e = dyronet(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--strategy",
        "streaming-oracle",
        "--clock",
        "realtime",
        "--out",
        s(&dir.join("x.json")),
    ]);
    assert!(!e.status.success());
    assert!(
        stderr(&e).contains("needs --clock simulated"),
        "{}",
        stderr(&e)
    );
    let e = dyronet(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--strategy",
        "oracle",
        "--runtime",
        "0.02",
        "--out",
        s(&dir.join("x.json")),
    ]);
    assert!(!e.status.success());
    let msg = stderr(&e);
    assert!(
        msg.contains("not available in `stream run`")
            && msg.contains("streaming-oracle[:W]")
            && msg.contains("lowest loss on each frame"),
        "{msg}"
    );
}

/// `stream simulate --strategy streaming-oracle` on cached detections made from the ground truth:
/// an exact branch that is slow and a fast one whose boxes are off; the oracle's table replays to
/// the identical results, and its sAP is at least the better fixed branch's.
#[test]
fn streaming_oracle_in_stream_simulate_replays_and_beats_the_fixed_branches() {
    let (dir, root, _bank) = setup("soracle_sim", 2, 30);
    let ann = root.join("Argoverse-HD/annotations/val.json");
    let gt = read_json(&ann);
    let dets = |dx: f64, score: f64| -> Value {
        Value::Array(
            gt["annotations"]
                .as_array()
                .expect("annotations")
                .iter()
                .map(|a| {
                    let b = &a["bbox"];
                    let f = |i: usize| b[i].as_f64().expect("bbox");
                    serde_json::json!({"image_id": a["image_id"], "category_id": a["category_id"],
                        "bbox": [f(0) + dx * f(2), f(1), f(2), f(3)], "score": score})
                })
                .collect(),
        )
    };
    let (exact, off) = (dir.join("exact.json"), dir.join("off.json"));
    std::fs::write(&exact, dets(0.0, 0.9).to_string()).expect("dets");
    std::fs::write(&off, dets(0.25, 0.8).to_string()).expect("dets");
    let sim = |strategy: &str, out: &Path, extra: &[&str]| {
        let (fast, slow) = (format!("fast={}", s(&off)), format!("slow={}", s(&exact)));
        let mut args = vec![
            "stream",
            "simulate",
            "--annotations",
            s(&ann),
            "--dets",
            &fast,
            "--dets",
            &slow,
            "--runtime",
            "fast=0.02",
            "--runtime",
            "slow=0.085",
            "--strategy",
            strategy,
            "--out",
            s(out),
        ];
        args.extend_from_slice(extra);
        stdout(&ok(&args))
    };
    let sap = |text: &str| -> f64 {
        let line = text
            .lines()
            .find(|l| {
                l.contains("Average Precision")
                    && l.contains("0.50:0.95")
                    && l.contains("all")
                    && l.contains("100")
            })
            .unwrap_or_else(|| panic!("no sAP line in\n{text}"));
        line.rsplit('=')
            .next()
            .expect("value")
            .trim()
            .parse()
            .expect("number")
    };
    let (res, table) = (dir.join("oracle.json"), dir.join("table.json"));
    let text = sim(
        "streaming-oracle",
        &res,
        &["--save-table", s(&table), "--evaluate"],
    );
    assert!(
        text.contains("streaming oracle: 16 windows of 4 frames"),
        "{text}"
    );
    let oracle = sap(&text);
    let replay = dir.join("replay.json");
    sim(&format!("table:{}", s(&table)), &replay, &[]);
    assert_eq!(read_json(&replay), read_json(&res));
    let fast = sap(&sim("fixed:fast", &dir.join("f.json"), &["--evaluate"]));
    let slow = sap(&sim("fixed:slow", &dir.join("s.json"), &["--evaluate"]));
    assert!(
        oracle >= fast.max(slow),
        "oracle {oracle} fast {fast} slow {slow}"
    );
    // A per-motion-state table runs exactly as the per-image table that spells it out frame by
    // frame (slow when driving straight, fast otherwise), written here from the annotations.
    let images = gt["images"].as_array().expect("images");
    let state = |im: &Value| {
        im["motion_state"]
            .as_str()
            .expect("motion_state")
            .to_string()
    };
    let states: std::collections::BTreeSet<String> = images.iter().map(state).collect();
    let pick = |st: &str| if st == "straight" { "slow" } else { "fast" };
    let by_state: serde_json::Map<String, Value> = states
        .iter()
        .map(|st| (st.clone(), serde_json::json!(pick(st))))
        .collect();
    let by_image: serde_json::Map<String, Value> = images
        .iter()
        .map(|im| (im["id"].to_string(), serde_json::json!(pick(&state(im)))))
        .collect();
    let (st_file, img_file) = (dir.join("states.json"), dir.join("images.json"));
    std::fs::write(
        &st_file,
        serde_json::json!({"branches": by_state}).to_string(),
    )
    .expect("states");
    std::fs::write(&img_file, Value::Object(by_image).to_string()).expect("images");
    let (st_out, img_out) = (dir.join("by_state.json"), dir.join("by_image.json"));
    sim(&format!("state-table:{}", s(&st_file)), &st_out, &[]);
    sim(&format!("table:{}", s(&img_file)), &img_out, &[]);
    assert_eq!(read_json(&st_out), read_json(&img_out));
    // A state the table does not list, without a default, is an error that names the state.
    let partial = dir.join("partial.json");
    std::fs::write(
        &partial,
        serde_json::json!({"branches": {"no-such-state": "fast"}}).to_string(),
    )
    .expect("partial");
    // One branch and a constant runtime: a run that must be refused before it simulates.
    let refused = |strategy: &str| {
        let fast = format!("fast={}", s(&off));
        let out = dir.join("x.json");
        dyronet(&[
            "stream",
            "simulate",
            "--annotations",
            s(&ann),
            "--dets",
            &fast,
            "--runtime",
            "0.02",
            "--strategy",
            strategy,
            "--out",
            s(&out),
        ])
    };
    let e = refused(&format!("state-table:{}", s(&partial)));
    let msg = stderr(&e);
    assert!(
        !e.status.success()
            && states.iter().any(|st| msg.contains(&format!("\"{st}\"")))
            && msg.contains("no \"default\""),
        "{msg}"
    );
    // The offline evaluation's oracle is another thing, and says so; a window of 0 frames is no
    // window.
    for (bad, want) in [
        ("oracle", "lowest loss on each frame"),
        ("streaming-oracle:0", "integer >= 1"),
    ] {
        let e = refused(bad);
        assert!(!e.status.success(), "{bad}");
        assert!(stderr(&e).contains(want), "{bad}: {}", stderr(&e));
    }
}
