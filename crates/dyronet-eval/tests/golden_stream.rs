//! Golden parity with the streaming toolkit: pairing vectors, full sAP cases, offline proxy cases.

use dyronet_data::{coco::read_detections, fixtures, streaming::read_results, CocoGt, Detection};
use dyronet_eval::proxy::{rekey, ProxyRule};
use dyronet_eval::stream::{self, pair_indices, StreamOptions};
use dyronet_eval::{CocoIndex, Summary};
mod common;
use common::{compare, compare_per_category, f64s, i64s, read_json};

#[test]
fn pairing_vectors_match_upstream() {
    let files = fixtures::json_files("streaming_pairing").unwrap_or_else(|e| panic!("{e}"));
    let mut n = 0;
    for f in &files {
        let cases = read_json(f);
        for c in cases.as_array().expect("list of vectors") {
            n += 1;
            let name = c["name"].as_str().unwrap_or("?");
            let got: Vec<i64> = pair_indices(
                &f64s(&c["timestamps"]),
                c["n_frames"].as_u64().expect("n_frames") as usize,
                c["fps"].as_f64().expect("fps"),
                c["eta"].as_f64().expect("eta"),
            )
            .into_iter()
            .map(|o| o.map_or(-1, |j| j as i64))
            .collect();
            let want: Vec<i64> = i64s(&c["expected_output_index"]);
            assert_eq!(got, want, "pairing vector {name} in {}", f.display());
        }
    }
    assert!(n > 0, "no pairing vectors in {files:?}");
    eprintln!("{n} pairing vector(s) match");
}

#[test]
fn streaming_sap_cases_match_upstream() {
    let cases = fixtures::cases("streaming_sap", "expected.json").unwrap_or_else(|e| panic!("{e}"));
    let mut fails = Vec::new();
    for case in &cases {
        let name = case
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("?")
            .to_string();
        let expected = read_json(&case.join("expected.json"));
        let gt =
            CocoGt::read(&case.join("annotations.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        let results =
            read_results(&case.join("results.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        let opts = StreamOptions {
            fps: expected["fps"].as_f64().expect("fps"),
            eta: expected["eta"].as_f64().expect("eta"),
            ..StreamOptions::default()
        };
        let index = CocoIndex::new(&gt).expect("index");
        let ev = stream::evaluate(&gt, &index, &results, &opts, "results.json")
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        compare(&name, &ev.stats, &f64s(&expected["stats"]), &mut fails);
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
        if let Some(n) = expected["num_paired_dets"].as_u64() {
            if n as usize != ev.num_paired_detections {
                fails.push(format!(
                    "{name}: {} paired detections, expected {n}",
                    ev.num_paired_detections
                ));
            }
        }
        compare_per_category(
            &name,
            &ev.per_category,
            &expected["per_category_AP_all_area_maxDets100"],
            &mut fails,
        );
        // Where the upstream paired list is stored, our pairing must produce it entry for entry.
        let ccf = case.join("paired_results_ccf.json");
        if ccf.is_file() {
            let want: Vec<Detection> = read_detections(&ccf).expect("ccf");
            let paired = stream::pair(&gt, &results, &opts, "results.json").expect("pair");
            if paired.detections != want {
                fails.push(format!(
                    "{name}: paired detections differ from paired_results_ccf.json"
                ));
            }
        }
    }
    assert!(
        fails.is_empty(),
        "{} case(s), failures:\n{}",
        cases.len(),
        fails.join("\n")
    );
    eprintln!("{} streaming_sap case(s) match", cases.len());
}

#[test]
fn offline_proxy_cases_match_upstream() {
    let cases = fixtures::cases("offline_proxy", "expected.json").unwrap_or_else(|e| panic!("{e}"));
    let mut fails = Vec::new();
    for case in &cases {
        let name = case
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("?")
            .to_string();
        let expected = read_json(&case.join("expected.json"));
        let gt =
            CocoGt::read(&case.join("annotations.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        let preds =
            read_detections(&case.join("preds.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        let skip_ids: Vec<i64> = i64s(&expected["skip_ids"]);
        let existing: Vec<i64> = skip_ids
            .iter()
            .copied()
            .filter(|&s| s >= 0 && (s as usize) < gt.images.len())
            .collect();
        assert_eq!(
            ProxyRule::default_skip_ids(&gt),
            existing,
            "{name}: default skip set"
        );
        let index = CocoIndex::new(&gt).expect("index");
        let mut variants = vec![(
            "upstream",
            ProxyRule::Upstream {
                skip_ids: existing.clone(),
            },
            expected.clone(),
        )];
        if expected["fixed_variant"].is_object() {
            variants.push((
                "fid0_to_self",
                ProxyRule::FidZeroToSelf {
                    skip_ids: existing.clone(),
                },
                expected["fixed_variant"].clone(),
            ));
        }
        for (vname, rule, exp) in variants {
            let (dets, report) =
                rekey(&gt, &preds, &rule).unwrap_or_else(|e| panic!("{name}: {e}"));
            if let Some(n) = exp["num_submitted"].as_u64() {
                if n as usize != report.num_submitted {
                    fails.push(format!(
                        "{name}/{vname}: {} submitted, expected {n}",
                        report.num_submitted
                    ));
                }
            }
            if let Some(n) = exp["image_ids_receiving_predictions"].as_u64() {
                if n as usize != report.images_receiving {
                    fails.push(format!(
                        "{name}/{vname}: {} images receive predictions, expected {n}",
                        report.images_receiving
                    ));
                }
            }
            let s = Summary::from_eval(&index.evaluate(&dets));
            compare(
                &format!("{name}/{vname}"),
                &s.stats,
                &f64s(&exp["stats"]),
                &mut fails,
            );
        }
    }
    assert!(
        fails.is_empty(),
        "{} case(s), failures:\n{}",
        cases.len(),
        fails.join("\n")
    );
    eprintln!("{} offline_proxy case(s) match", cases.len());
}

/// The simulator fixtures (`streaming_sim/<case>/schedules.json`) also pin the sAP of every upstream
/// schedule: rebuild each schedule's outputs from its expected timestamps / input_fidx and the
/// offline detections of the input frame, then pair and score them.
#[test]
fn streaming_sim_schedules_score_as_upstream() {
    use dyronet_data::{SequenceOutputs, StreamOutput, StreamResults};
    use std::collections::BTreeMap;
    let cases =
        fixtures::cases("streaming_sim", "schedules.json").unwrap_or_else(|e| panic!("{e}"));
    let mut fails = Vec::new();
    let mut n = 0;
    for case in &cases {
        let name = case
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("?")
            .to_string();
        let gt =
            CocoGt::read(&case.join("annotations.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        let offline = read_detections(&case.join("offline_dets.json"))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let mut by_image: BTreeMap<i64, StreamOutput> = BTreeMap::new();
        for d in &offline {
            let o = by_image.entry(d.image_id).or_default();
            o.bboxes_ltrb.push([
                d.bbox[0],
                d.bbox[1],
                d.bbox[0] + d.bbox[2],
                d.bbox[1] + d.bbox[3],
            ]);
            o.scores.push(d.score);
            o.labels.push(d.category_id);
        }
        let frames = gt.frames_by_sequence("annotations").expect("sequences");
        let seqs = gt.sequences.clone().expect("sequences");
        let index = CocoIndex::new(&gt).expect("index");
        let schedules = read_json(&case.join("schedules.json"));
        for sc in schedules["schedules"].as_array().expect("schedules") {
            n += 1;
            let sname = sc["name"].as_str().unwrap_or("?");
            let exp = &sc["expected"];
            let mut results = StreamResults::new();
            for (sid, seq) in seqs.iter().enumerate() {
                let e = &exp["sequences"][seq];
                let input_fidx: Vec<i64> = i64s(&e["input_fidx"]);
                let outputs = input_fidx
                    .iter()
                    .map(|&k| {
                        by_image
                            .get(&gt.images[frames[sid][k as usize]].id)
                            .cloned()
                            .unwrap_or_default()
                    })
                    .collect();
                results.insert(
                    seq.clone(),
                    SequenceOutputs {
                        timestamps: f64s(&e["timestamps"]),
                        input_fidx,
                        runtime: None,
                        results: outputs,
                    },
                );
            }
            let opts = StreamOptions {
                fps: sc["fps"].as_f64().expect("fps"),
                ..StreamOptions::default()
            };
            let ev = stream::evaluate(&gt, &index, &results, &opts, sname)
                .unwrap_or_else(|e| panic!("{name}/{sname}: {e}"));
            compare(
                &format!("{name}/{sname}"),
                &ev.stats,
                &f64s(&exp["sap_eta0"]["stats"]),
                &mut fails,
            );
            let a = &exp["sap_eta0"]["assoc"];
            let want = (
                a["miss"].as_u64(),
                a["in_time"].as_u64(),
                a["mismatch"].as_i64(),
            );
            if want
                != (
                    Some(ev.assoc.miss),
                    Some(ev.assoc.in_time),
                    Some(ev.assoc.mismatch),
                )
            {
                fails.push(format!(
                    "{name}/{sname}: assoc {:?}, expected {want:?}",
                    ev.assoc
                ));
            }
        }
    }
    assert!(n > 0, "no schedules found");
    assert!(
        fails.is_empty(),
        "{n} schedule(s), failures:\n{}",
        fails.join("\n")
    );
    eprintln!("{n} simulator schedule(s) score as upstream");
}
