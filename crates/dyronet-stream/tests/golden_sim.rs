//! Parity with the sAP toolkit's simulators (`sAP:det/srt_det.py`, `det/srt_det_inf.py`): every
//! schedule of every `streaming_sim/<case>/schedules.json`, simulated from the case's offline
//! detections, must reproduce upstream's timestamps, input_fidx and runtimes exactly, and score
//! the upstream sAP; every `streaming_sap` case made by the simulator must come out identical.

use std::path::Path;

use dyronet_data::{coco::read_detections, fixtures, streaming::read_results, CocoGt};
use dyronet_eval::stream::{self, StreamOptions};
use dyronet_eval::CocoIndex;
use dyronet_stream::{
    simulate, CachedBranch, DetectionCache, FixedPolicy, NoFeatures, RuntimeModel, Schedule,
    SimOptions,
};
use serde_json::Value;

const TOL: f64 = 1e-12;

fn read_json(p: &Path) -> Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("expected a list, got {v}"))
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn i64s(v: &Value) -> Vec<i64> {
    v.as_array()
        .unwrap_or_else(|| panic!("expected a list, got {v}"))
        .iter()
        .map(|x| x.as_i64().expect("integer"))
        .collect()
}

fn name_of(p: &Path) -> String {
    p.file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("?")
        .to_string()
}

/// The schedule a fixture entry describes.
fn schedule_of(sc: &Value) -> Schedule {
    match sc["mode"].as_str().expect("mode") {
        "single_gpu" => Schedule::SingleGpu {
            det_stride: sc["det_stride"].as_u64().expect("det_stride") as usize,
            dynamic: sc["dynamic_schedule"].as_bool().expect("dynamic_schedule"),
        },
        "infinite_gpu" => Schedule::InfiniteGpu,
        m => panic!("unknown mode {m}"),
    }
}

/// The runtime models that must reproduce a fixture entry: the constant, or for an empirical
/// run both the numpy-compatible draws from the samples and the explicit sequence.
fn runtime_models(sc: &Value) -> Vec<(&'static str, RuntimeModel)> {
    let pf = sc["perf_factor"].as_f64().expect("perf_factor");
    let r = &sc["runtime"];
    match r["kind"].as_str().expect("runtime kind") {
        "const" => vec![(
            "const",
            RuntimeModel::constant(r["value"].as_f64().expect("value")).with_perf_factor(pf),
        )],
        "sequence" => {
            let seed = r["seed"].as_u64().expect("seed") as u32;
            vec![
                (
                    "empirical",
                    RuntimeModel::empirical(f64s(&r["empirical_samples"]), seed)
                        .with_perf_factor(pf),
                ),
                (
                    // Replaying upstream's draws; the dynamic rule still needs the samples' mean.
                    "sequence",
                    RuntimeModel::sequence(f64s(&r["sequence"]))
                        .with_perf_factor(pf)
                        .with_mean(r["mean_runtime"].as_f64().expect("mean_runtime")),
                ),
            ]
        }
        k => panic!("unknown runtime kind {k}"),
    }
}

/// Exact comparison of two f64 lists; returns the max |difference| and records mismatches.
fn exact(what: &str, got: &[f64], want: &[f64], fails: &mut Vec<String>) -> f64 {
    if got.len() != want.len() {
        fails.push(format!(
            "{what}: {} values, expected {}",
            got.len(),
            want.len()
        ));
        return f64::INFINITY;
    }
    let mut max = 0.0f64;
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        max = max.max((g - w).abs());
        if g.to_bits() != w.to_bits() {
            fails.push(format!("{what}[{i}]: {g:.17} != {w:.17}"));
            break;
        }
    }
    max
}

fn stats_diff(what: &str, got: &[f64], want: &[f64], fails: &mut Vec<String>) -> f64 {
    assert_eq!(got.len(), want.len(), "{what}: stats length");
    let d = got
        .iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs())
        .fold(0.0, f64::max);
    if d > TOL {
        fails.push(format!(
            "{what}: stats differ by {d:.3e}: {got:?} vs {want:?}"
        ));
    }
    d
}

struct Case {
    name: String,
    gt: CocoGt,
    index: CocoIndex,
    cache: DetectionCache,
    schedules: Value,
}

fn sim_cases() -> Vec<Case> {
    let dirs = fixtures::cases("streaming_sim", "schedules.json").unwrap_or_else(|e| panic!("{e}"));
    dirs.iter()
        .map(|d| {
            let name = name_of(d);
            let gt =
                CocoGt::read(&d.join("annotations.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
            let cache = DetectionCache::read(&gt, &d.join("offline_dets.json"))
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            let index = CocoIndex::new(&gt).expect("index");
            Case {
                name,
                gt,
                index,
                cache,
                schedules: read_json(&d.join("schedules.json")),
            }
        })
        .collect()
}

fn one_branch(cache: &DetectionCache, runtime: RuntimeModel) -> Vec<CachedBranch> {
    vec![CachedBranch {
        name: "det".into(),
        detections: cache.clone(),
        runtime,
    }]
}

#[test]
fn every_streaming_sim_schedule_matches_upstream_exactly() {
    let mut fails = Vec::new();
    let (mut runs, mut schedules, mut values) = (0, 0, 0usize);
    let (mut max_time, mut max_rt, mut max_stat) = (0.0f64, 0.0f64, 0.0f64);
    for case in sim_cases() {
        let seqs = case.gt.sequences.clone().expect("sequences");
        for sc in case.schedules["schedules"].as_array().expect("schedules") {
            schedules += 1;
            let sname = format!("{}/{}", case.name, sc["name"].as_str().unwrap_or("?"));
            let exp = &sc["expected"];
            let opts = SimOptions {
                fps: sc["fps"].as_f64().expect("fps"),
                schedule: schedule_of(sc),
            };
            for (kind, model) in runtime_models(sc) {
                runs += 1;
                let what = format!("{sname} ({kind})");
                // The dynamic rule's mean: numpy's mean of the samples after perf_factor.
                for m in [&sc["mean_runtime"], &sc["runtime"]["mean_runtime"]] {
                    if let Some(want) = m.as_f64() {
                        if kind != "sequence" && model.mean_s().to_bits() != want.to_bits() {
                            fails.push(format!(
                                "{what}: mean runtime {:.17}, expected {want:.17}",
                                model.mean_s()
                            ));
                        }
                    }
                }
                if let Some(eff) = sc["runtime"]["effective_value"].as_f64() {
                    if model.mean_s().to_bits() != eff.to_bits() {
                        fails.push(format!(
                            "{what}: effective runtime {}, expected {eff}",
                            model.mean_s()
                        ));
                    }
                }
                let sim = simulate(
                    &case.gt,
                    &one_branch(&case.cache, model.clone()),
                    &mut FixedPolicy(0),
                    &NoFeatures,
                    &opts,
                )
                .unwrap_or_else(|e| panic!("{what}: {e}"));
                if let Some(seq) = sc["runtime"]["sequence"].as_array() {
                    if sim.draws[0] != seq.len() {
                        fails.push(format!(
                            "{what}: {} runtime draws, upstream drew {}",
                            sim.draws[0],
                            seq.len()
                        ));
                    }
                }
                for seq in &seqs {
                    let e = &exp["sequences"][seq];
                    let got = &sim.results[seq];
                    let w = format!("{what} {seq}");
                    if got.input_fidx != i64s(&e["input_fidx"]) {
                        fails.push(format!("{w}: input_fidx differ"));
                    }
                    max_time = max_time.max(exact(
                        &format!("{w} timestamps"),
                        &got.timestamps,
                        &f64s(&e["timestamps"]),
                        &mut fails,
                    ));
                    max_rt = max_rt.max(exact(
                        &format!("{w} runtime"),
                        got.runtime.as_deref().unwrap_or_default(),
                        &f64s(&e["runtime"]),
                        &mut fails,
                    ));
                    values += got.timestamps.len();
                }
                let ev = stream::evaluate(
                    &case.gt,
                    &case.index,
                    &sim.results,
                    &StreamOptions {
                        fps: opts.fps,
                        ..StreamOptions::default()
                    },
                    &what,
                )
                .unwrap_or_else(|e| panic!("{what}: {e}"));
                max_stat = max_stat.max(stats_diff(
                    &what,
                    &ev.stats,
                    &f64s(&exp["sap_eta0"]["stats"]),
                    &mut fails,
                ));
                let a = &exp["sap_eta0"]["assoc"];
                let want = (
                    a["miss"].as_u64(),
                    a["in_time"].as_u64(),
                    a["mismatch"].as_i64(),
                );
                let got = (
                    Some(ev.assoc.miss),
                    Some(ev.assoc.in_time),
                    Some(ev.assoc.mismatch),
                );
                if got != want {
                    fails.push(format!("{what}: assoc {got:?}, expected {want:?}"));
                }
            }
        }
    }
    assert!(schedules > 0, "no schedules found");
    assert!(
        fails.is_empty(),
        "{schedules} schedule(s), {runs} run(s), failures:\n{}",
        fails.join("\n")
    );
    eprintln!(
        "{schedules} schedules ({runs} runs, {values} outputs) match upstream: max |timestamp diff| {max_time:e}, max |runtime diff| {max_rt:e}, max |sAP stat diff| {max_stat:e}"
    );
}

/// Every `streaming_sap` case produced by the constant-runtime simulator (`runtime_const` in its
/// expected.json) over the annotations of a `streaming_sim` case: simulating it again gives the
/// identical results.json, and scoring it gives the case's stats (with the case's fps / eta).
#[test]
fn simulated_streaming_sap_cases_are_reproduced() {
    let sims = sim_cases();
    let dirs = fixtures::cases("streaming_sap", "expected.json").unwrap_or_else(|e| panic!("{e}"));
    let mut fails = Vec::new();
    let mut n = 0;
    let mut max_stat = 0.0f64;
    for dir in &dirs {
        let name = name_of(dir);
        let expected = read_json(&dir.join("expected.json"));
        let Some(rt) = expected["runtime_const"].as_f64() else {
            continue;
        };
        n += 1;
        let ann = std::fs::read(dir.join("annotations.json")).expect("annotations");
        let Some(case) = sims.iter().find(|c| {
            let p = fixtures::root()
                .join("streaming_sim")
                .join(&c.name)
                .join("annotations.json");
            std::fs::read(p).is_ok_and(|a| a == ann)
        }) else {
            fails.push(format!(
                "{name}: runtime_const {rt} but no streaming_sim case has the same annotations.json"
            ));
            continue;
        };
        let fps = expected["fps"].as_f64().expect("fps");
        let sim = simulate(
            &case.gt,
            &one_branch(&case.cache, RuntimeModel::constant(rt)),
            &mut FixedPolicy(0),
            &NoFeatures,
            &SimOptions {
                fps,
                schedule: Schedule::latest(),
            },
        )
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        let want =
            read_results(&dir.join("results.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        if sim.results != want {
            fails.push(format!(
                "{name}: the simulated results differ from results.json"
            ));
        }
        let ev = stream::evaluate(
            &case.gt,
            &case.index,
            &sim.results,
            &StreamOptions {
                fps,
                eta: expected["eta"].as_f64().expect("eta"),
                ..StreamOptions::default()
            },
            &name,
        )
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        max_stat = max_stat.max(stats_diff(
            &name,
            &ev.stats,
            &f64s(&expected["stats"]),
            &mut fails,
        ));
        let a = &expected["assoc"];
        let want = (
            a["miss"].as_u64(),
            a["in_time"].as_u64(),
            a["mismatch"].as_i64(),
        );
        let got = (
            Some(ev.assoc.miss),
            Some(ev.assoc.in_time),
            Some(ev.assoc.mismatch),
        );
        if got != want {
            fails.push(format!("{name}: assoc {got:?}, expected {want:?}"));
        }
    }
    assert!(
        n > 0,
        "no streaming_sap case with runtime_const under {}",
        fixtures::root().display()
    );
    assert!(
        fails.is_empty(),
        "{n} case(s), failures:\n{}",
        fails.join("\n")
    );
    eprintln!(
        "{n} simulated streaming_sap case(s) reproduced exactly, max |stat diff| {max_stat:e}"
    );
}

/// Zero latency (a runtime well under one frame) scored with eta = -1 equals the offline AP of
/// the detections, which each streaming_sim case stores as computed by pycocotools.
#[test]
fn sub_frame_latency_with_eta_minus_one_is_the_offline_ap() {
    let mut n = 0;
    for case in sim_cases() {
        let want = f64s(&case.schedules["offline_ap_stats"]);
        // The case's frame rate (its schedules'), and runtimes well under one frame of it.
        let fps = case.schedules["schedules"][0]["fps"]
            .as_f64()
            .expect("schedules[0].fps");
        for schedule in [Schedule::latest(), Schedule::InfiniteGpu] {
            for rt in [1e-6, 0.6 / fps] {
                n += 1;
                let sim = simulate(
                    &case.gt,
                    &one_branch(&case.cache, RuntimeModel::constant(rt)),
                    &mut FixedPolicy(0),
                    &NoFeatures,
                    &SimOptions { fps, schedule },
                )
                .expect("sim");
                let ev = stream::evaluate(
                    &case.gt,
                    &case.index,
                    &sim.results,
                    &StreamOptions {
                        eta: -1.0,
                        ..StreamOptions::default()
                    },
                    "sim",
                )
                .expect("eval");
                let what = format!("{} {schedule} {rt}", case.name);
                assert_eq!(ev.assoc.in_time, ev.frames, "{what}");
                let mut fails = Vec::new();
                stats_diff(&what, &ev.stats, &want, &mut fails);
                assert!(fails.is_empty(), "{}", fails.join("\n"));
            }
        }
    }
    eprintln!("{n} zero-latency run(s) equal the offline AP");
}

#[test]
fn offline_detections_are_indexed_per_frame() {
    for case in sim_cases() {
        let dets = read_detections(
            &fixtures::root()
                .join("streaming_sim")
                .join(&case.name)
                .join("offline_dets.json"),
        )
        .expect("dets");
        assert_eq!(case.cache.len(), dets.len(), "{}", case.name);
        let d = &dets[0];
        let o = case.cache.output(d.image_id);
        assert_eq!(
            o.bboxes_ltrb[0],
            [
                d.bbox[0],
                d.bbox[1],
                d.bbox[0] + d.bbox[2],
                d.bbox[1] + d.bbox[3]
            ]
        );
        assert_eq!((o.scores[0], o.labels[0]), (d.score, d.category_id));
    }
}
