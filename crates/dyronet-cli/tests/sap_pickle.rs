//! sAP-toolkit interop: `eval stream --results DIR` reads a directory of `<seq>.pkl` files (as
//! mtli/sAP's streaming runs write them), and `stream simulate|run --out-sap DIR` writes one.

mod common;
use common::*;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use dyronet_data::fixtures;
use serde_json::Value;

fn dyronet(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dyronet"))
        .args(args)
        .env("COLUMNS", "100")
        .env("OMP_NUM_THREADS", "1")
        .output()
        .expect("run dyronet")
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dyronet-sap-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

/// `eval stream` of `results` (a file or a directory) at the annotation's fps and `eta`, as JSON.
fn eval_stream(ann: &Path, results: &Path, eta: &str, out: &Path) -> Value {
    ok(&[
        "eval",
        "stream",
        "--annotations",
        s(ann),
        "--results",
        s(results),
        "--eta",
        eta,
        "--json",
        s(out),
        "-q",
    ]);
    read_json(out)
}

/// `eval stream` of a run's results.json and of its `--out-sap` directory agree on every score
/// (and on `extra` keys), in `precision` box arithmetic, with detections paired.
#[allow(clippy::too_many_arguments)]
fn same_scores(
    ann: &Path,
    json: &Path,
    pkl: &Path,
    eta: &str,
    dir: &Path,
    precision: &str,
    extra: &[&str],
    what: &str,
) {
    let a = eval_stream(ann, json, eta, &dir.join("a.json"));
    let b = eval_stream(ann, pkl, eta, &dir.join("b.json"));
    let keys = [
        "stats",
        "assoc",
        "per_category",
        "num_paired_detections",
        "box_precision",
    ];
    for key in keys.iter().chain(extra) {
        assert_eq!(a[key], b[key], "{what}: {key}");
    }
    assert_eq!(b["box_precision"], precision, "{what}");
    assert!(
        b["num_paired_detections"].as_u64().is_some_and(|n| n > 0),
        "{what}: {b}"
    );
}

fn case() -> PathBuf {
    fixtures::root().join("streaming_sap/case_3seq_30fps")
}

/// The upstream pickles give exactly the stats of results.json and of the fixture's expected.json
/// (which three upstream evaluators agree on).
#[test]
fn upstream_pickles_score_as_results_json_and_expected() {
    let dir = tmpdir("fixture");
    let case = case();
    let want = read_json(&case.join("expected.json"));
    let eta = want["eta"].to_string();
    let ann = case.join("annotations.json");
    let from_pkl = eval_stream(&ann, &case.join("results"), &eta, &dir.join("pkl.json"));
    let from_json = eval_stream(
        &ann,
        &case.join("results.json"),
        &eta,
        &dir.join("json.json"),
    );
    assert!(want["stats"].as_array().is_some_and(|v| v.len() == 12));
    assert_eq!(from_pkl["stats"], want["stats"]);
    assert_eq!(from_pkl["stats"], from_json["stats"]);
    assert_eq!(from_pkl["assoc"], want["assoc"]);
    assert_eq!(from_pkl["assoc"], from_json["assoc"]);
    assert_eq!(from_pkl["per_category"], from_json["per_category"]);
    assert_eq!(from_pkl["box_precision"], "f32");
    assert_eq!(
        from_pkl["num_paired_detections"],
        want["evaluators"]["mtli_sAP_det_streaming_eval"]["num_paired_dets"]
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `stream simulate --out-sap` on the streaming_sim fixture (float64 offline detections), read back
/// by `eval stream`: the same stats and association as the run's results.json.
#[test]
fn simulate_writes_a_directory_that_scores_as_its_json() {
    let dir = tmpdir("simulate");
    let sim = fixtures::root().join("streaming_sim/stream1");
    let ann = sim.join("annotations.json");
    let gt = read_json(&ann);
    let seqs: Vec<&str> = gt["sequences"]
        .as_array()
        .expect("sequences")
        .iter()
        .map(|v| v.as_str().expect("name"))
        .collect();
    let (json, pkl) = (dir.join("results.json"), dir.join("sap"));
    for (runtime, eta) in [("0.05", "0"), ("0.02", "-1")] {
        let o = ok(&[
            "stream",
            "simulate",
            "--annotations",
            s(&ann),
            "--dets",
            &format!("det={}", s(&sim.join("offline_dets.json"))),
            "--runtime",
            runtime,
            "--out",
            s(&json),
            "--out-sap",
            s(&pkl),
        ]);
        assert!(stderr(&o).contains("float64 boxes"), "{}", stderr(&o));
        for seq in &seqs {
            assert!(pkl.join(format!("{seq}.pkl")).is_file(), "{seq}.pkl");
        }
        let what = format!("runtime {runtime}, eta {eta}");
        same_scores(&ann, &json, &pkl, eta, &dir, "f64", &[], &what);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `stream run --out-sap` with a fixture nano bank on a tiny synthetic world (float32 network
/// outputs): the directory scores as the run's results.json.
#[test]
fn stream_run_writes_a_directory_that_scores_as_its_json() {
    let dir = tmpdir("run");
    let root = dir.join("world");
    ok(&[
        "data",
        "synth",
        "--out",
        s(&root),
        "--sequences",
        "3",
        "--frames",
        "6",
        "--size",
        "64x96",
        "--split-ratio",
        "0",
        "--force",
    ]);
    let w = fixtures::root().join("streamyolo_nano/streamyolo_nano.safetensors");
    let r = fixtures::root().join("router/speed_detector_k2.safetensors");
    let bank = dir.join("bank.toml");
    std::fs::write(
        &bank,
        format!(
            "[router]\nweights = {r:?}\n\n[[branch]]\nname = \"a\"\nfamily = \"streamyolo\"\nscale = \"0.33x0.25\"\nweights = {w:?}\n\n[[branch]]\nname = \"b\"\nfamily = \"streamyolo\"\nscale = \"0.33x0.25\"\nweights = {w:?}\n"
        ),
    )
    .expect("bank");
    let (json, pkl) = (dir.join("results.json"), dir.join("sap"));
    let o = ok(&[
        "stream",
        "run",
        "--bank",
        s(&bank),
        "--root",
        s(&root),
        "--strategy",
        "fixed:0",
        "--runtime",
        "0.03",
        "--size",
        "64x96",
        "--out",
        s(&json),
        "--out-sap",
        s(&pkl),
    ]);
    assert!(stderr(&o).contains("float32 boxes"), "{}", stderr(&o));
    let ann = root.join("Argoverse-HD/annotations/val.json");
    same_scores(
        &ann,
        &json,
        &pkl,
        "0",
        &dir,
        "f32",
        &["frames"],
        "stream run",
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A `<seq>.pkl` that names a foreign global is refused, with the global's name, and nothing runs.
#[test]
fn a_pickle_with_a_foreign_global_is_refused_by_name() {
    let dir = tmpdir("evil");
    let case = case();
    let gt = read_json(&case.join("annotations.json"));
    let seq = gt["sequences"][0].as_str().expect("sequence");
    let marker = dir.join("pwned");
    // protocol 2: GLOBAL os.system, 'touch <marker>', TUPLE1, REDUCE, STOP
    let cmd = format!("touch {}", marker.display());
    let mut pk = vec![0x80, 2];
    pk.extend_from_slice(b"cos\nsystem\n");
    pk.push(0x8c);
    pk.push(u8::try_from(cmd.len()).expect("short command"));
    pk.extend_from_slice(cmd.as_bytes());
    pk.extend_from_slice(&[0x85, b'R', b'.']);
    let results = dir.join("results");
    std::fs::create_dir_all(&results).expect("dir");
    std::fs::write(results.join(format!("{seq}.pkl")), &pk).expect("write");
    let o = dyronet(&[
        "eval",
        "stream",
        "--annotations",
        s(&case.join("annotations.json")),
        "--results",
        s(&results),
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("`os.system`"), "{e}");
    assert!(e.contains(&format!("{seq}.pkl")), "{e}");
    assert!(!marker.exists());
    let _ = std::fs::remove_dir_all(&dir);
}
