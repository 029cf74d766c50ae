//! End-to-end tests of the `dyronet` binary: the demo, the three eval commands on fixtures, and
//! every kind of bad input the evaluation issue names.

mod common;
use common::*;
use std::path::{Path, PathBuf};

use dyronet_data::fixtures;
use serde_json::Value;

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dyronet-cli-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write");
    p.display().to_string()
}

/// A fixture's number as a command-line argument or as the CLI prints an f64 (`{}`: the shortest
/// text that reads back as the same value, e.g. 30.0 -> "30", 0.1 -> "0.1").
fn num(v: &Value, what: &str) -> String {
    v.as_f64()
        .unwrap_or_else(|| panic!("fixture {what} is not a number: {v}"))
        .to_string()
}

/// A fixture's non-negative integer (a count, a class number, a seed).
fn int(v: &Value, what: &str) -> u64 {
    v.as_u64()
        .unwrap_or_else(|| panic!("fixture {what} is not a non-negative integer: {v}"))
}

/// A model fixture's manifest (`<dir>/<dir name>.manifest.json`).
fn manifest(dir: &Path) -> Value {
    let name = dir.file_name().expect("dir name").to_string_lossy();
    read_json(&dir.join(format!("{name}.manifest.json")))
}

/// How `weights inspect` names a checkpoint whose scale is no preset: "detected: <family>, scale
/// custom (depth D, width W), N classes", with depth, width and classes from the manifest.
fn inspect_line(family: &str, m: &Value) -> String {
    format!(
        "detected: {family}, scale custom (depth {}, width {}), {} classes",
        num(&m["depth"], "depth"),
        num(&m["width"], "width"),
        int(&m["num_classes"], "num_classes")
    )
}

/// How `detect` names a model in its log line: "<family> (depth D, width W), N classes", with
/// depth, width and classes from the fixture's manifest.
fn detect_line(family: &str, m: &Value) -> String {
    format!(
        "{family} (depth {}, width {}), {} classes",
        num(&m["depth"], "depth"),
        num(&m["width"], "width"),
        int(&m["num_classes"], "num_classes")
    )
}

const GT: &str = r#"{"images": [{"id": 1, "width": 100, "height": 100}, {"id": 2}],
 "annotations": [{"id": 1, "image_id": 1, "category_id": 3, "bbox": [10, 10, 20, 20], "area": 400, "iscrowd": 0}],
 "categories": [{"id": 3, "name": "car"}]}"#;

#[test]
fn demo_runs_on_the_embedded_example() {
    let o = dyronet(&["demo", "--no-stream"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    // The streaming case is the fixture case_3seq_30fps: sAP 0.1930 per pycocotools/sAP toolkit.
    assert!(
        s.contains(
            " Average Precision  (AP) @[ IoU=0.50:0.95 | area=   all | maxDets=100 ] = 0.193"
        ),
        "{s}"
    );
    assert!(s.contains("miss 9  in_time 0  mismatch 332"), "{s}");
}

#[test]
fn eval_coco_json_equals_pycocotools_on_every_fixture_case() {
    let dir = tmpdir("coco");
    for case in fixtures::cases("coco_eval", "expected.json").unwrap_or_else(|e| panic!("{e}")) {
        let out = dir.join("out.json");
        let o = dyronet(&[
            "eval",
            "coco",
            "--gt",
            &case.join("gt.json").display().to_string(),
            "--dets",
            &case.join("dets.json").display().to_string(),
            "--json",
            &out.display().to_string(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let got = read_json(&out);
        let want = read_json(&case.join("expected.json"));
        for (g, w) in got["stats"]
            .as_array()
            .expect("stats")
            .iter()
            .zip(want["stats"].as_array().expect("stats"))
        {
            assert!(
                (g.as_f64().expect("f") - w.as_f64().expect("f")).abs() <= 1e-12,
                "{}: {g} vs {w}",
                case.display()
            );
        }
        // The printed lines are pycocotools' lines.
        for l in want["summarize_stdout"]
            .as_array()
            .expect("lines")
            .iter()
            .filter_map(Value::as_str)
            .filter(|l| l.starts_with(" Average"))
        {
            assert!(stdout(&o).contains(l), "missing line {l:?}");
        }
    }
}

#[test]
fn eval_stream_and_proxy_json_match_fixtures() {
    let dir = tmpdir("stream");
    let out = dir.join("s.json");
    // Every streaming_sap case, at the frame rate and query offset its expected.json states.
    for case in fixtures::cases("streaming_sap", "expected.json").unwrap_or_else(|e| panic!("{e}"))
    {
        let want = read_json(&case.join("expected.json"));
        let o = dyronet(&[
            "eval",
            "stream",
            "--annotations",
            &case.join("annotations.json").display().to_string(),
            "--results",
            &case.join("results.json").display().to_string(),
            "--fps",
            &num(&want["fps"], "fps"),
            "--eta",
            &num(&want["eta"], "eta"),
            "--json",
            &out.display().to_string(),
        ]);
        assert!(o.status.success(), "{}: {}", case.display(), stderr(&o));
        let got = read_json(&out);
        assert_eq!(got["assoc"], want["assoc"], "{}", case.display());
        let (g, w) = (
            got["stats"].as_array().expect("stats"),
            want["stats"].as_array().expect("stats"),
        );
        assert_eq!(g.len(), w.len(), "{}", case.display());
        for (i, (g, w)) in g.iter().zip(w).enumerate() {
            let (g, w) = (g.as_f64().expect("f"), w.as_f64().expect("f"));
            assert!(
                (g - w).abs() <= 1e-12,
                "{} stat {i}: {g} vs {w}",
                case.display()
            );
        }
    }

    let case = fixtures::root().join("offline_proxy/stream1_forecast");
    let out = dir.join("p.json");
    let o = dyronet(&[
        "eval",
        "proxy",
        "--annotations",
        &case.join("annotations.json").display().to_string(),
        "--dets",
        &case.join("preds.json").display().to_string(),
        "--upstream-quirks",
        "--json",
        &out.display().to_string(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = read_json(&out);
    let want = read_json(&case.join("expected.json"));
    assert_eq!(got["report"]["num_submitted"], want["num_submitted"]);
    assert!(
        (got["stats"][0].as_f64().expect("f") - want["stats"][0].as_f64().expect("f")).abs()
            <= 1e-12
    );
}

/// `eval stream --compare` of the fixture run with itself (results.json) and with the same run as
/// an sAP-toolkit pickle directory: every difference is exactly 0 [0, 0]; the clip layout is the
/// one the fixture's frame counts give (0.5 s at 30 FPS = 15 frames; a rest of at least 7.5
/// frames is a clip of its own).
#[test]
fn eval_stream_compare_with_itself_is_exactly_zero() {
    let dir = tmpdir("compare");
    let out = dir.join("c.json");
    let case = fixtures::root().join("streaming_sap/case_3seq_30fps");
    let want = read_json(&case.join("expected.json"));
    let ann = case.join("annotations.json");
    let res = case.join("results.json").display().to_string();
    let o = dyronet(&[
        "eval",
        "stream",
        "--annotations",
        s(&ann),
        "--results",
        &res,
        "--compare",
        &res,
        "--compare",
        &case.join("results").display().to_string(),
        "--bootstrap",
        "300",
        "--clip-s",
        "0.5",
        "--seed",
        "4",
        "--json",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    // Frames per sequence from the annotation file; clips of 15 by the half-clip rule.
    let gt = read_json(&ann);
    let mut per_seq = std::collections::BTreeMap::new();
    for im in gt["images"].as_array().expect("images") {
        *per_seq
            .entry(im["sid"].as_i64().expect("sid"))
            .or_insert(0usize) += 1;
    }
    let clips: usize = per_seq
        .values()
        .map(|&n| (n / 15 + usize::from(2 * (n % 15) >= 15)).max(1))
        .sum();
    for stat in ["AP", "AP50", "AP75", "APs", "APm", "APl"] {
        let line = format!(
            "{stat:<5} sAP(this) - sAP(other) = +0.0000 [+0.0000, +0.0000]  (95 % bootstrap over {clips} clips of 15 frames, 300 replicates)"
        );
        assert_eq!(text.matches(&line).count(), 2, "{line:?} twice in:\n{text}");
    }
    let got = read_json(&out);
    let b = &got["bootstrap"];
    assert_eq!(b["compare"].as_array().expect("compare").len(), 2);
    for c in b["compare"].as_array().expect("compare") {
        let d = &c["difference"];
        assert_eq!(d["clips"].as_u64(), Some(clips as u64));
        assert_eq!(d["replicates"].as_u64(), Some(300));
        for i in d["stats"].as_array().expect("stats") {
            for k in ["estimate", "lo", "hi"] {
                assert_eq!(i[k].as_f64(), Some(0.0), "{k} of {i}");
            }
        }
    }
    // This run's full-data estimate is the upstream sAP.
    let ap = b["this"]["stats"][0]["estimate"].as_f64().expect("AP");
    assert!((ap - want["stats"][0].as_f64().expect("f")).abs() <= 1e-12);
}

/// Two runs of the same annotations (constant runtimes 0.02 s and 0.2 s): the difference on the
/// full data is the difference of the upstream sAP values of the two fixtures.
#[test]
fn eval_stream_compare_estimates_the_upstream_difference() {
    let dir = tmpdir("compare2");
    let out = dir.join("c.json");
    let root = fixtures::root().join("streaming_sap");
    let (fast, slow) = (root.join("stream1_rt0.02"), root.join("stream1_rt0.2"));
    let o = dyronet(&[
        "eval",
        "stream",
        "--annotations",
        s(&fast.join("annotations.json")),
        "--results",
        s(&fast.join("results.json")),
        "--compare",
        s(&slow.join("results.json")),
        "--bootstrap",
        "200",
        "--json",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (wf, ws) = (
        read_json(&fast.join("expected.json")),
        read_json(&slow.join("expected.json")),
    );
    let d = &read_json(&out)["bootstrap"]["compare"][0]["difference"];
    for (k, i) in d["stats"].as_array().expect("stats").iter().enumerate() {
        let want = wf["stats"][k].as_f64().expect("f") - ws["stats"][k].as_f64().expect("f");
        let got = i["estimate"].as_f64().expect("estimate");
        assert!((got - want).abs() <= 1e-12, "stat {k}: {got} vs {want}");
        let (lo, hi) = (i["lo"].as_f64().expect("lo"), i["hi"].as_f64().expect("hi"));
        assert!(lo <= hi, "{i}");
    }
    // 3 sequences x 150 frames in 2 s clips of 60: 60, 60, 30 (a rest of half a clip is kept).
    assert_eq!(d["clips"].as_u64(), Some(9));
    assert_eq!(d["clip_frames"].as_u64(), Some(60));
}

#[test]
fn malformed_json_names_file_line_and_column() {
    let dir = tmpdir("malformed");
    let gt = write(&dir, "gt.json", GT);
    let dets = write(
        &dir,
        "dets.json",
        "[\n {\"image_id\": 1, \"category_id\": 3,\n  \"bbox\": [1, 2, 3 4], \"score\": 0.5}]",
    );
    let o = dyronet(&["eval", "coco", "--gt", &gt, "--dets", &dets]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains(&format!("{dets}:3:")), "{e}");
}

#[test]
fn nan_gets_a_hint() {
    let dir = tmpdir("nan");
    let gt = write(&dir, "gt.json", GT);
    let dets = write(
        &dir,
        "dets.json",
        r#"[{"image_id": 1, "category_id": 3, "bbox": [1, 2, NaN, 4], "score": 0.5}]"#,
    );
    let o = dyronet(&["eval", "coco", "--gt", &gt, "--dets", &dets]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("NaN and Infinity are not JSON numbers"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn bad_detections_are_named_or_dropped_with_lenient() {
    let dir = tmpdir("bad");
    let gt = write(&dir, "gt.json", GT);
    let cases = [
        (
            r#"{"image_id": 9, "category_id": 3, "bbox": [1, 2, 3, 4], "score": 0.5}"#,
            "image_id is not a ground-truth image",
        ),
        (
            r#"{"image_id": 1, "category_id": 4, "bbox": [1, 2, 3, 4], "score": 0.5}"#,
            "category_id is not a ground-truth category",
        ),
        (
            r#"{"image_id": 1, "category_id": 3, "bbox": [1, 2, -3, 4], "score": 0.5}"#,
            "negative width or height",
        ),
    ];
    for (bad, msg) in cases {
        let good = r#"{"image_id": 1, "category_id": 3, "bbox": [10, 10, 20, 20], "score": 0.9}"#;
        let dets = write(&dir, "dets.json", &format!("[{good}, {bad}]"));
        let o = dyronet(&["eval", "coco", "--gt", &gt, "--dets", &dets]);
        assert!(!o.status.success(), "{bad}");
        let e = stderr(&o);
        assert!(e.contains("detection [1]") && e.contains(msg), "{e}");
        let out = dir.join("out.json");
        let o = dyronet(&[
            "eval",
            "coco",
            "--gt",
            &gt,
            "--dets",
            &dets,
            "--lenient",
            "--json",
            &out.display().to_string(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(
            stderr(&o).contains("dropped 1 detection(s)"),
            "{}",
            stderr(&o)
        );
        let v = read_json(&out);
        assert_eq!(v["num_detections"], 1);
        assert!((v["stats"][1].as_f64().expect("f") - 1.0).abs() < 1e-12);
    }
}

#[test]
fn overflowing_numbers_are_parse_errors() {
    let dir = tmpdir("overflow");
    let gt = write(&dir, "gt.json", GT);
    let dets = write(
        &dir,
        "dets.json",
        r#"[{"image_id": 1, "category_id": 3, "bbox": [1, 2, 3, 1e999], "score": 0.5}]"#,
    );
    let o = dyronet(&["eval", "coco", "--gt", &gt, "--dets", &dets]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains(&format!("{dets}:1:")) && stderr(&o).contains("out of range"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn empty_results_warn_and_follow_the_project_decision() {
    let dir = tmpdir("empty");
    let gt = write(&dir, "gt.json", GT);
    let dets = write(&dir, "dets.json", "[]");
    let out = dir.join("out.json");
    let o = dyronet(&[
        "eval",
        "coco",
        "--gt",
        &gt,
        "--dets",
        &dets,
        "--json",
        &out.display().to_string(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("empty"), "{}", stderr(&o));
    let stats: Vec<f64> = read_json(&out)["stats"]
        .as_array()
        .expect("stats")
        .iter()
        .map(|x| x.as_f64().expect("f"))
        .collect();
    // One non-crowd GT of area 400 (small): 0 for all/small, -1 for medium/large.
    assert_eq!(
        stats,
        vec![0.0, 0.0, 0.0, 0.0, -1.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, -1.0]
    );
    let o = dyronet(&[
        "eval",
        "coco",
        "--gt",
        &gt,
        "--dets",
        &dets,
        "--strict-empty",
    ]);
    assert!(!o.status.success());
}

#[test]
fn stream_rejects_unknown_sequences_and_decreasing_timestamps() {
    let dir = tmpdir("streambad");
    let ann = r#"{"images": [{"id": 0, "sid": 0, "fid": 0, "name": "a.jpg"}, {"id": 1, "sid": 0, "fid": 1, "name": "b.jpg"}],
      "annotations": [], "categories": [{"id": 0, "name": "person"}], "sequences": ["s0"], "seq_dirs": ["val/s0"]}"#;
    let ann = write(&dir, "ann.json", ann);
    let res = write(
        &dir,
        "res.json",
        r#"{"s9": {"timestamps": [], "input_fidx": [], "results": []}, "s8": {"timestamps": [], "input_fidx": [], "results": []}}"#,
    );
    let o = dyronet(&["eval", "stream", "--annotations", &ann, "--results", &res]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("\"s8\", \"s9\""), "{}", stderr(&o));
    let empty = r#"{"bboxes_ltrb": [], "scores": [], "labels": []}"#;
    let res = write(
        &dir,
        "res.json",
        &format!(
            r#"{{"s0": {{"timestamps": [0.2, 0.1], "input_fidx": [0, 1], "results": [{empty}, {empty}]}}}}"#
        ),
    );
    let o = dyronet(&["eval", "stream", "--annotations", &ann, "--results", &res]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("non-decreasing"), "{}", stderr(&o));
    let res = write(&dir, "res.json", "{}");
    let o = dyronet(&["eval", "stream", "--annotations", &ann, "--results", &res]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("no outputs"), "{}", stderr(&o));
}

/// `--help` texts are part of the interface: compared with the snapshots in `tests/snapshots/`.
/// After an intended change, regenerate with `UPDATE_SNAPSHOTS=1 cargo test -p dyronet-cli`.
#[test]
fn help_snapshots() {
    let snaps = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/snapshots");
    let mut fails = Vec::new();
    // Every command and subcommand, discovered from the help texts themselves (the "Commands:"
    // section), so a new subcommand gets a snapshot without editing this list.
    let mut todo: Vec<Vec<String>> = vec![Vec::new()];
    let mut all: Vec<(String, Vec<String>)> = Vec::new();
    while let Some(path) = todo.pop() {
        let mut args: Vec<String> = path.clone();
        args.push("--help".into());
        let o = dyronet(&args.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(o.status.success(), "{args:?}");
        let text = stdout(&o);
        let mut in_cmds = false;
        for line in text.lines() {
            if line.starts_with("Commands:") {
                in_cmds = true;
                continue;
            }
            if in_cmds {
                if !line.starts_with("  ") {
                    in_cmds = false;
                    continue;
                }
                // "  name  description": a subcommand line (not a wrapped description line).
                let rest = &line[2..];
                if rest.starts_with(' ') {
                    continue;
                }
                let name = rest.split_whitespace().next().unwrap_or("");
                if !name.is_empty() && name != "help" {
                    let mut sub = path.clone();
                    sub.push(name.to_string());
                    todo.push(sub);
                }
            }
        }
        let name = if path.is_empty() {
            "dyronet".to_string()
        } else {
            path.join("-")
        };
        all.push((name, args));
    }
    all.sort();
    assert!(all.len() >= 15, "only {} commands found", all.len());
    // No snapshot of a command that no longer exists.
    if let Ok(rd) = std::fs::read_dir(&snaps) {
        for e in rd.filter_map(Result::ok) {
            let f = e.file_name().to_string_lossy().to_string();
            if let Some(stem) = f.strip_suffix(".txt") {
                if !all.iter().any(|(n, _)| n == stem) {
                    fails.push(format!("snapshot {f} has no command"));
                }
            }
        }
    }
    let readme = readme_commands();
    let mut helps: Vec<(Vec<String>, String)> = Vec::new();
    for (name, args) in all {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = dyronet(&args);
        assert!(o.status.success());
        let got = stdout(&o);
        // Every command teaches by example (the top-level help shows the workflow).
        if !(got.contains("Example") || (name == "dyronet" && got.contains("Workflow"))) {
            fails.push(format!("{name}: --help has no example"));
        }
        helps.push((
            args[..args.len() - 1]
                .iter()
                .map(|a| a.to_string())
                .collect(),
            got.clone(),
        ));
        let path = snaps.join(format!("{name}.txt"));
        if std::env::var_os("UPDATE_SNAPSHOTS").is_some() {
            std::fs::create_dir_all(&snaps).expect("mkdir");
            std::fs::write(&path, &got).expect("write snapshot");
            continue;
        }
        match std::fs::read_to_string(&path) {
            Ok(want) if want == got => {}
            Ok(want) => fails.push(format!(
                "{name}: help text changed:\n--- snapshot\n{want}\n--- now\n{got}"
            )),
            Err(e) => fails.push(format!("{name}: snapshot {} missing ({e})", path.display())),
        }
    }
    // README's command list against the help: each listed command exists and each of its
    // options is one the command's help names; each leaf command is listed.
    for (line, cmd, flags) in &readme {
        let Some((_, help)) = helps.iter().find(|(p, _)| p == cmd) else {
            fails.push(format!("README lists `{line}`: no such command"));
            continue;
        };
        for f in flags {
            if !help.contains(f.as_str()) {
                fails.push(format!("README: `{}` has no option {f}", cmd.join(" ")));
            }
        }
    }
    for (path, help) in &helps {
        let leaf = !help.contains("Commands:");
        if leaf && !path.is_empty() && !readme.iter().any(|(_, c, _)| c == path) {
            fails.push(format!(
                "README's command list lacks `dyronet {}`",
                path.join(" ")
            ));
        }
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

/// The README's "## Commands" block: each `dyronet ...` line as (line, command path, options).
fn readme_commands() -> Vec<(String, Vec<String>, Vec<String>)> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../README.md");
    let text = std::fs::read_to_string(&p).expect("README.md");
    let block = text
        .split("## Commands")
        .nth(1)
        .and_then(|t| t.split("```sh").nth(1))
        .and_then(|t| t.split("```").next())
        .expect("README.md has a ## Commands section with a sh block");
    block
        .lines()
        .filter_map(|l| l.trim().strip_prefix("dyronet "))
        .map(|rest| {
            let words: Vec<&str> = rest.split_whitespace().collect();
            let cmd: Vec<String> = words
                .iter()
                .take_while(|w| {
                    !w.starts_with('-') && w.chars().all(|c| c.is_ascii_lowercase() || c == '-')
                })
                .map(|w| w.to_string())
                .collect();
            let mut flags: Vec<String> = rest
                .split(|c: char| !(c.is_ascii_alphanumeric() || c == '-'))
                .filter(|w| w.starts_with("--") && w.len() > 2)
                .map(str::to_string)
                .collect();
            flags.dedup();
            (format!("dyronet {rest}"), cmd, flags)
        })
        .collect()
}

#[test]
fn data_check_reports_problems_and_fails() {
    let dir = tmpdir("datacheck");
    let ann = r#"{"images": [{"id": 0, "sid": 0, "fid": 0, "name": "a.jpg", "width": 64, "height": 40},
                            {"id": 5, "sid": 0, "fid": 1, "name": "b.jpg", "width": 64, "height": 40}],
      "annotations": [{"id": 1, "image_id": 0, "category_id": 2, "bbox": [60, 5, 20, 10], "area": 200, "iscrowd": 0}],
      "categories": [{"id": 2, "name": "car"}], "sequences": ["s0"], "seq_dirs": ["val/s0"]}"#;
    let ann = write(&dir, "ann.json", ann);
    let o = dyronet(&["data", "check", "--annotations", &ann, "--no-files"]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("id is not the list position") && e.contains("images[1] (id 5)"),
        "{e}"
    );
    // The box (x 60 + w 20 > width 64) extends past the edge: a warning, a failure with --strict.
    assert!(
        e.contains("warning: box partly outside the image (1 case(s))")
            && e.contains("annotations[0]"),
        "{e}"
    );
    let strict = dyronet(&[
        "data",
        "check",
        "--annotations",
        &ann,
        "--no-files",
        "--strict",
    ]);
    assert!(
        stderr(&strict).contains("problem: box partly outside the image"),
        "{}",
        stderr(&strict)
    );
    assert!(
        stdout(&o).contains("sequences 1  frames 2  boxes 1"),
        "{}",
        stdout(&o)
    );
    // Without --no-files the missing images are reported too.
    let o = dyronet(&["data", "check", "--annotations", &ann]);
    assert!(stderr(&o).contains("missing image file"), "{}", stderr(&o));
    // A missing root names the file it looked for.
    let o = dyronet(&[
        "data",
        "check",
        "--root",
        &dir.join("nope").display().to_string(),
    ]);
    assert!(
        stderr(&o).contains("Argoverse-HD/annotations/val.json does not exist"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn verify_and_inspect_a_model_fixture() {
    let dir = fixtures::root().join("yolox_nano");
    let out = tmpdir("verify").join("v.json");
    let o = dyronet(&[
        "verify",
        &dir.display().to_string(),
        "--json",
        &out.display().to_string(),
    ]);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    assert!(
        stdout(&o).contains("OK: every stored tensor within tolerance"),
        "{}",
        stdout(&o)
    );
    let v = read_json(&out);
    // Per weights file the manifest names and the directory holds (pth, safetensors): the model
    // report and the loss report.
    let m = manifest(&dir);
    let weights: Vec<&str> = ["pth", "safetensors"]
        .iter()
        .filter_map(|k| m["checkpoint"][*k].as_str())
        .filter(|w| dir.join(w).is_file())
        .collect();
    let variants = m["loss"]["variants"]
        .as_object()
        .expect("manifest loss.variants");
    assert!(
        !weights.is_empty() && !variants.is_empty(),
        "{}",
        dir.display()
    );
    let family = m["family"].as_str().expect("manifest family");
    let reports = v.as_array().cloned().unwrap_or_default();
    assert_eq!(
        reports.len(),
        2 * weights.len(),
        "model and loss report per weights file {weights:?}"
    );
    let loss_family = format!("{family} loss");
    let reported = |fam: &str| -> Vec<String> {
        reports
            .iter()
            .filter(|r| r["family"] == fam)
            .map(|r| r["weights"].as_str().expect("weights").to_string())
            .collect()
    };
    assert_eq!(reported(family), weights, "model reports");
    assert_eq!(reported(&loss_family), weights, "loss reports");
    // Every loss variant is checked: bn_eval ones on the stored head outputs and on the model,
    // bn_train ones on the model with batch statistics.
    for name in variants.keys() {
        let tags: &[&str] = if name.starts_with("bn_eval") {
            &["[stored head]", "[model]"]
        } else {
            &["[model, BN batch statistics]"]
        };
        for tag in tags {
            let line = format!("{name}.total_loss {tag}");
            assert!(
                stdout(&o).contains(&line),
                "missing {line:?}:\n{}",
                stdout(&o)
            );
        }
    }
    let o = dyronet(&[
        "weights",
        "inspect",
        &dir.join(weights[0]).display().to_string(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let line = inspect_line(family, &m);
    assert!(stdout(&o).contains(&line), "{line:?}:\n{}", stdout(&o));
    let o = dyronet(&[
        "verify",
        &fixtures::root()
            .join("postprocess_nms")
            .display()
            .to_string(),
    ]);
    assert!(
        o.status.success() && stdout(&o).contains("repo_eval.detections.b0"),
        "{}{}",
        stdout(&o),
        stderr(&o)
    );
    // Conversion: .pth → .safetensors keeps every tensor exactly (verify passes on it); f16
    // halves the floating-point bytes and stays within half precision of the original.
    let conv = tmpdir("convert");
    let pth = dir.join("yolox_nano.pth").display().to_string();
    let same = conv.join("same.safetensors").display().to_string();
    let half = conv.join("half.safetensors").display().to_string();
    let o = dyronet(&["weights", "convert", &pth, &same]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = dyronet(&["weights", "convert", &pth, &half, "--dtype", "f16"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let a = dyronet_ckpt::read(Path::new(&pth)).expect("pth");
    let b = dyronet_ckpt::read(Path::new(&same)).expect("same");
    let c = dyronet_ckpt::read(Path::new(&half)).expect("half");
    assert_eq!(a.tensors.len(), b.tensors.len());
    assert_eq!(a.tensors.len(), c.tensors.len());
    for ((ka, ta), ((kb, tb), (kc, tc))) in a.tensors.iter().zip(b.tensors.iter().zip(&c.tensors)) {
        assert_eq!((ka, &ta.shape, &ta.data), (kb, &tb.shape, &tb.data));
        assert_eq!((ka, &ta.shape), (kc, &tc.shape));
        if ta.dtype == dyronet_ckpt::DType::F32 {
            assert_eq!(tc.dtype, dyronet_ckpt::DType::F16, "{kc}");
            for (x, y) in ta.to_f32().iter().zip(tc.to_f32()) {
                assert!((x - y).abs() <= x.abs() * 1e-3 + 1e-7, "{kc}: {x} vs {y}");
            }
        } else {
            assert_eq!(ta.data, tc.data, "{kc}");
        }
    }
    // A tensor beyond float16's range (a large BN running variance) stays float32, reported.
    let big = conv.join("big.safetensors");
    dyronet_ckpt::write_safetensors(
        &big,
        &[
            (
                "bn.running_var".to_string(),
                dyronet_ckpt::RawTensor::from_f32(vec![1.0, 70000.0], vec![2]),
            ),
            (
                "conv.weight".to_string(),
                dyronet_ckpt::RawTensor::from_f32(vec![0.5, -0.25], vec![2]),
            ),
        ],
        &Default::default(),
    )
    .expect("write");
    let big_half = conv.join("big_half.safetensors");
    let o = dyronet(&[
        "weights",
        "convert",
        &big.display().to_string(),
        &big_half.display().to_string(),
        "--dtype",
        "f16",
    ]);
    assert!(
        o.status.success() && stderr(&o).contains("bn.running_var"),
        "{}",
        stderr(&o)
    );
    let h = dyronet_ckpt::read(&big_half).expect("big_half");
    let dt: std::collections::HashMap<&str, dyronet_ckpt::DType> = h
        .tensors
        .iter()
        .map(|(k, t)| (k.as_str(), t.dtype))
        .collect();
    assert_eq!(dt["bn.running_var"], dyronet_ckpt::DType::F32);
    assert_eq!(dt["conv.weight"], dyronet_ckpt::DType::F16);
    assert_eq!(
        h.tensors
            .iter()
            .find(|(k, _)| k == "bn.running_var")
            .expect("var")
            .1
            .to_f32(),
        vec![1.0, 70000.0]
    );
    // A directory without a manifest, and a file that is not a checkpoint, are clear errors.
    let o = dyronet(&["verify", &tmpdir("empty-fixture").display().to_string()]);
    assert!(
        !o.status.success() && stderr(&o).contains("no *.manifest.json"),
        "{}",
        stderr(&o)
    );
    let junk = write(&tmpdir("junk"), "x.pth", "not a checkpoint");
    let o = dyronet(&["weights", "inspect", &junk]);
    assert!(
        !o.status.success() && stderr(&o).contains("not a checkpoint"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn detect_on_a_synthetic_split_feeds_eval() {
    let dir = tmpdir("detect");
    let root = dir.join("world");
    let o = dyronet(&[
        "data",
        "synth",
        "--out",
        &root.display().to_string(),
        "--sequences",
        "2",
        "--frames",
        "4",
        "--size",
        "128x192",
        "--force",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ann = root.join("Argoverse-HD/annotations/val.json");
    let out = dir.join("dets.json");
    let weights = fixtures::root().join("streamyolo_nano/streamyolo_nano.pth");
    let model_line = detect_line(
        "streamyolo",
        &manifest(&fixtures::root().join("streamyolo_nano")),
    );
    let drawn = dir.join("drawn");
    let drawn_arg = drawn.display().to_string();
    for extra in [
        vec!["--draw", drawn_arg.as_str(), "--draw-conf", "0.05"],
        vec!["--streaming"],
    ] {
        let mut args = vec![
            "detect",
            "--weights",
            weights.to_str().expect("utf8"),
            "--annotations",
            ann.to_str().expect("utf8"),
            "--root",
            root.to_str().expect("utf8"),
            "--size",
            "128x192",
            "--out",
            out.to_str().expect("utf8"),
        ];
        args.extend(extra);
        let o = dyronet(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(
            stderr(&o).contains(&model_line),
            "{model_line:?}:\n{}",
            stderr(&o)
        );
        let dets = read_json(&out);
        assert!(
            dets.as_array().is_some_and(|a| !a.is_empty()),
            "random-weight fixture model still emits boxes"
        );
        let o = dyronet(&[
            "eval",
            "coco",
            "--gt",
            ann.to_str().expect("utf8"),
            "--dets",
            out.to_str().expect("utf8"),
            "-q",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let n_drawn = std::fs::read_dir(&drawn).expect("drawn dir").count();
    assert_eq!(n_drawn, 4, "one drawn frame per val frame");
    // --model names what the checkpoint must be.
    let o = dyronet(&[
        "detect",
        "--weights",
        weights.to_str().expect("utf8"),
        "--model",
        "streamyolo-s",
        "--annotations",
        ann.to_str().expect("utf8"),
        "--root",
        root.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("is a streamyolo-custom checkpoint"),
        "{}",
        stderr(&o)
    );
    // --streaming on a non-StreamYOLO checkpoint is refused.
    let yolox = fixtures::root().join("yolox_nano/yolox_nano.pth");
    let o = dyronet(&[
        "detect",
        "--weights",
        yolox.to_str().expect("utf8"),
        "--annotations",
        ann.to_str().expect("utf8"),
        "--root",
        root.to_str().expect("utf8"),
        "--size",
        "128x192",
        "--out",
        out.to_str().expect("utf8"),
        "--streaming",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("only available for StreamYOLO"),
        "{}",
        stderr(&o)
    );
}

/// `stream simulate` on the streaming_sim fixture: every constant-runtime streaming_sap case over
/// the same ground truth is reproduced byte-for-byte by a run at the case's runtime and frame rate,
/// and `eval stream` scores it as upstream; every upstream schedule of `schedules.json` (constant
/// runtimes, perf factors, strides, dynamic, infinite GPUs, empirical profiles drawn with the
/// upstream seed) is reproduced and scored as upstream.
#[test]
fn stream_simulate_reproduces_upstream_and_feeds_eval() {
    let dir = tmpdir("simulate");
    let sim = fixtures::root().join("streaming_sim/stream1");
    let gt = read_json(&sim.join("annotations.json"));
    let ann = sim.join("annotations.json").display().to_string();
    let dets = format!("det={}", sim.join("offline_dets.json").display());
    let out = dir.join("results.json");
    let out_arg = out.display().to_string();
    let ev = dir.join("ev.json");
    let ev_arg = ev.display().to_string();
    // `eval stream` of the run just written, compared with a fixture's {stats, assoc}.
    let eval_matches = |annotations: &str, fps: &str, eta: &str, want: &Value, what: &str| {
        let o = dyronet(&[
            "eval",
            "stream",
            "--annotations",
            annotations,
            "--results",
            &out_arg,
            "--fps",
            fps,
            "--eta",
            eta,
            "--json",
            &ev_arg,
        ]);
        assert!(o.status.success(), "{what}: {}", stderr(&o));
        let got = read_json(&ev);
        assert_eq!(got["assoc"], want["assoc"], "{what}");
        let (g, w) = (
            got["stats"].as_array().expect("stats"),
            want["stats"].as_array().expect("stats"),
        );
        assert_eq!(g.len(), w.len(), "{what}");
        for (i, (g, w)) in g.iter().zip(w).enumerate() {
            let (g, w) = (g.as_f64().expect("f"), w.as_f64().expect("f"));
            assert!((g - w).abs() <= 1e-12, "{what} stat {i}: {g} vs {w}");
        }
    };
    // How the CLI prints the number of emitted outputs.
    let outputs_line = |n: u64| format!("outputs {n}  mean runtime");

    let mut n_cases = 0;
    for case in fixtures::cases("streaming_sap", "expected.json").unwrap_or_else(|e| panic!("{e}"))
    {
        let want = read_json(&case.join("expected.json"));
        if want["runtime_const"].is_null() || read_json(&case.join("annotations.json")) != gt {
            continue;
        }
        n_cases += 1;
        let what = case.display().to_string();
        let fps = num(&want["fps"], "fps");
        let o = dyronet(&[
            "stream",
            "simulate",
            "--annotations",
            &ann,
            "--dets",
            &dets,
            "--runtime",
            &num(&want["runtime_const"], "runtime_const"),
            "--fps",
            &fps,
            "--out",
            &out_arg,
        ]);
        assert!(o.status.success(), "{what}: {}", stderr(&o));
        let n: u64 = want["num_outputs_per_sequence"]
            .as_object()
            .expect("num_outputs_per_sequence")
            .values()
            .map(|v| int(v, "num_outputs_per_sequence"))
            .sum();
        let line = outputs_line(n);
        assert!(
            stdout(&o).contains(&line),
            "{what}: {line:?}:\n{}",
            stdout(&o)
        );
        assert_eq!(
            read_json(&out),
            read_json(&case.join("results.json")),
            "{what}"
        );
        let case_ann = case.join("annotations.json").display().to_string();
        eval_matches(&case_ann, &fps, &num(&want["eta"], "eta"), &want, &what);
    }
    assert!(
        n_cases > 0,
        "no constant-runtime streaming_sap case over {ann}"
    );

    let schedules = read_json(&sim.join("schedules.json"));
    let schedules = schedules["schedules"].as_array().expect("schedules");
    assert!(!schedules.is_empty(), "schedules.json lists no schedule");
    let trace = dir.join("trace.json");
    let trace_arg = trace.display().to_string();
    for sc in schedules {
        let name = sc["name"].as_str().expect("schedule name");
        let scheduler = match sc["mode"].as_str() {
            Some("infinite_gpu") => "infinite".to_string(),
            Some("single_gpu") => {
                let stride = int(&sc["det_stride"], "det_stride");
                let dynamic = sc["dynamic_schedule"].as_bool().expect("dynamic_schedule");
                match (stride, dynamic) {
                    (1, false) => "latest".to_string(),
                    (1, true) => "dynamic".to_string(),
                    (n, false) => format!("stride:{n}"),
                    (n, true) => format!("dynamic+stride:{n}"),
                }
            }
            m => panic!("{name}: unknown mode {m:?}"),
        };
        let rt = &sc["runtime"];
        let (runtime, seed) = match rt["kind"].as_str() {
            Some("const") => (num(&rt["value"], "runtime.value"), None),
            Some("sequence") => {
                let profile = write(
                    &dir,
                    "profile.json",
                    &serde_json::json!({"samples_s": rt["empirical_samples"]}).to_string(),
                );
                (
                    format!("det={profile}"),
                    Some(int(&rt["seed"], "runtime.seed").to_string()),
                )
            }
            k => panic!("{name}: unknown runtime kind {k:?}"),
        };
        let fps = num(&sc["fps"], "fps");
        let perf = num(&sc["perf_factor"], "perf_factor");
        let mut args = vec![
            "stream",
            "simulate",
            "--annotations",
            &ann,
            "--dets",
            &dets,
            "--runtime",
            &runtime,
            "--perf-factor",
            &perf,
            "--scheduler",
            &scheduler,
            "--fps",
            &fps,
            "--out",
            &out_arg,
            "--trace",
            &trace_arg,
        ];
        if let Some(seed) = &seed {
            args.extend(["--seed", seed.as_str()]);
        }
        let o = dyronet(&args);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        let got = read_json(&out);
        let expected = sc["expected"]["sequences"].as_object().expect("sequences");
        let keys = |m: &serde_json::Map<String, Value>| {
            m.keys().cloned().collect::<std::collections::BTreeSet<_>>()
        };
        assert_eq!(
            got.as_object().map(keys),
            Some(keys(expected)),
            "{name}: sequences"
        );
        for (seq, e) in expected {
            for key in ["timestamps", "input_fidx", "runtime"] {
                assert_eq!(got[seq][key], e[key], "{name} {seq} {key}");
            }
        }
        let n: u64 = expected
            .values()
            .map(|e| e["timestamps"].as_array().expect("timestamps").len() as u64)
            .sum();
        let line = outputs_line(n);
        assert!(
            stdout(&o).contains(&line),
            "{name}: {line:?}:\n{}",
            stdout(&o)
        );
        if seed.is_some() {
            // One draw per processed frame, the last one of a sequence included.
            let t = read_json(&trace);
            assert_eq!(
                t["draws"][0].as_u64(),
                Some(rt["sequence"].as_array().expect("sequence").len() as u64),
                "{name}: draws"
            );
        }
        eval_matches(&ann, &fps, "0", &sc["expected"]["sap_eta0"], name);
    }
}

/// The stream's frame rate comes from the annotation file's "fps" (a converted nuScenes-H split
/// states 12) unless --fps is given; 30 when the file states none.
#[test]
fn stream_simulate_takes_the_annotated_frame_rate() {
    let dir = tmpdir("simulate-fps");
    let sim = fixtures::root().join("streaming_sim/stream1");
    let mut gt = read_json(&sim.join("annotations.json"));
    gt["fps"] = serde_json::json!(12.0);
    let ann = write(&dir, "ann12.json", &gt.to_string());
    let dets = format!("det={}", sim.join("offline_dets.json").display());
    let out = dir.join("r.json").display().to_string();
    let run = |extra: &[&str]| {
        let mut args = vec![
            "stream",
            "simulate",
            "--annotations",
            &ann,
            "--dets",
            &dets,
            "--runtime",
            "0.1",
            "--out",
            &out,
        ];
        args.extend_from_slice(extra);
        let o = dyronet(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        (stdout(&o), read_json(std::path::Path::new(&out)))
    };
    let (text, r12) = run(&[]);
    assert!(text.contains("at 12 fps"), "{text}");
    let (text, r30) = run(&["--fps", "30"]);
    assert!(text.contains("at 30 fps"), "{text}");
    // A 100 ms detector: frame 0 is done at 0.1 s, when the latest frame is 1 at 12 fps and 3 at
    // 30 fps; so it processes every 2nd frame at 12 fps and every 3rd at 30.
    let first_seq = |r: &serde_json::Value| r.as_object().expect("seq").values().next().cloned();
    let (s12, s30) = (first_seq(&r12).expect("seq"), first_seq(&r30).expect("seq"));
    assert_eq!(s12["input_fidx"][1], 1, "{}", s12["input_fidx"]);
    assert_eq!(s30["input_fidx"][1], 3, "{}", s30["input_fidx"]);
    let n = |r: &serde_json::Value| -> usize {
        r.as_object()
            .expect("sequences")
            .values()
            .map(|s| s["timestamps"].as_array().expect("ts").len())
            .sum()
    };
    assert!(n(&r12) > n(&r30), "{} vs {}", n(&r12), n(&r30));
}

#[test]
fn stream_simulate_rejects_bad_arguments() {
    let dir = tmpdir("simulate-bad");
    let sim = fixtures::root().join("streaming_sim/stream1");
    let ann = sim.join("annotations.json").display().to_string();
    let dets = format!("det={}", sim.join("offline_dets.json").display());
    let out = dir.join("r.json").display().to_string();
    for (args, msg) in [
        (vec!["--runtime", "other=0.1"], "no branch \"other\""),
        (
            vec!["--runtime", "0.1", "--strategy", "fixed:x"],
            "no branch \"x\"",
        ),
        (vec!["--runtime", "0"], "not a positive finite number"),
        (
            vec!["--runtime", "nofile.json"],
            "neither a number of seconds nor an existing file",
        ),
        (
            vec!["--runtime", "0.1", "--scheduler", "stride:0"],
            "stride must be an integer >= 1",
        ),
    ] {
        let mut a = vec![
            "stream",
            "simulate",
            "--annotations",
            &ann,
            "--dets",
            &dets,
            "--out",
            &out,
        ];
        a.extend(args);
        let o = dyronet(&a);
        assert!(!o.status.success(), "{a:?} should fail");
        assert!(stderr(&o).contains(msg), "{a:?}: {}", stderr(&o));
    }
}
#[test]
fn damo_streamnet_checkpoint_is_inspected_and_runs() {
    let fixture = fixtures::root().join("damo_streamnet_nano");
    let m = manifest(&fixture);
    let weights = fixture.join(m["checkpoint"]["pth"].as_str().expect("checkpoint.pth"));
    let w = weights.to_str().expect("utf8");
    let o = dyronet(&["weights", "inspect", w]);
    assert!(o.status.success(), "{}", stderr(&o));
    let line = inspect_line("damo_streamnet", &m);
    assert!(stdout(&o).contains(&line), "{line:?}:\n{}", stdout(&o));
    let dir = tmpdir("detect-damo");
    let root = dir.join("world");
    let o = dyronet(&[
        "data",
        "synth",
        "--out",
        root.to_str().expect("utf8"),
        "--sequences",
        "2",
        "--frames",
        "3",
        "--size",
        "128x192",
        "--force",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ann = root.join("Argoverse-HD/annotations/val.json");
    let out = dir.join("dets.json");
    let args = |model: Option<&'static str>| {
        let mut a = vec![
            "detect".to_string(),
            "--weights".into(),
            w.into(),
            "--annotations".into(),
            ann.display().to_string(),
            "--root".into(),
            root.display().to_string(),
            "--size".into(),
            "128x192".into(),
            "--out".into(),
            out.display().to_string(),
        ];
        if let Some(m) = model {
            a.extend(["--model".to_string(), m.to_string()]);
        }
        a
    };
    let run = |a: Vec<String>| dyronet(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let o = run(args(None));
    assert!(o.status.success(), "{}", stderr(&o));
    let model_line = detect_line("damo_streamnet", &m);
    assert!(
        stderr(&o).contains(&model_line),
        "{model_line:?}:\n{}",
        stderr(&o)
    );
    assert!(read_json(&out).as_array().is_some_and(|a| !a.is_empty()));
    let o = run(args(Some("damo-s")));
    assert!(
        !o.status.success() && stderr(&o).contains("is a damo_streamnet-custom checkpoint"),
        "{}",
        stderr(&o)
    );
}

/// `--print-config` prints the resolved recipe (the text the run directory's config.toml keeps,
/// one function for both) and exits without a run directory.
#[test]
fn train_print_config_prints_the_resolved_recipe() {
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let dy = configs.join("dyronet/fixtures_nano.toml");
    let o = ok(&["train", "dyronet", "--config", s(&dy), "--print-config"]);
    let want = dyronet_train::dyronet::DyronetConfig::read(&dy)
        .expect("recipe")
        .to_toml();
    assert_eq!(stdout(&o), want);
    assert!(
        want.contains("nesterov = false") && want.contains("[e2]"),
        "{want}"
    );
    let det = configs.join("train/streamyolo_nano_synth.toml");
    let o = ok(&["train", "detector", "--config", s(&det), "--print-config"]);
    let want = dyronet_train::config::TrainConfig::read(&det)
        .expect("recipe")
        .to_toml();
    assert_eq!(stdout(&o), want);
    assert!(want.contains("[optim]"), "{want}");
}
