//! Golden parity with pycocotools: every case directory under `coco_eval/` (with `expected.json`)
//! and every vector of every JSON file under `coco_eval_quirks/`.

use dyronet_data::{coco::read_detections, fixtures, CocoGt, Detection};
use dyronet_eval::{reference, CocoIndex, Params, Summary};
use serde_json::Value;

mod common;
use common::{compare, compare_per_category, f64s as stats_of};

fn eval_both(gt: &CocoGt, dets: &[Detection]) -> (Summary, Summary) {
    let index = CocoIndex::new(gt).expect("index");
    let fast = Summary::from_eval(&index.evaluate(dets));
    let slow = Summary::from_eval(&reference::evaluate(gt, dets, &Params::default()));
    (fast, slow)
}

#[test]
fn coco_eval_cases_match_pycocotools() {
    let cases = fixtures::cases("coco_eval", "expected.json").unwrap_or_else(|e| panic!("{e}"));
    let mut fails = Vec::new();
    for case in &cases {
        let name = case
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("?")
            .to_string();
        let gt = CocoGt::read(&case.join("gt.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        let dets =
            read_detections(&case.join("dets.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        let expected: Value = serde_json::from_str(
            &std::fs::read_to_string(case.join("expected.json")).expect("read"),
        )
        .expect("json");
        let (fast, slow) = eval_both(&gt, &dets);
        compare(
            &format!("{name} (fast)"),
            &fast.stats,
            &stats_of(&expected["stats"]),
            &mut fails,
        );
        compare(
            &format!("{name} (reference)"),
            &slow.stats,
            &stats_of(&expected["stats"]),
            &mut fails,
        );
        compare_per_category(
            &name,
            &fast.per_category,
            &expected["per_category_AP_all_area_maxDets100"],
            &mut fails,
        );
        if let Some(lines) = expected["summarize_stdout"].as_array() {
            let want: Vec<&str> = lines
                .iter()
                .filter_map(Value::as_str)
                .filter(|l| l.starts_with(" Average"))
                .collect();
            let got = fast.lines();
            if got.iter().map(String::as_str).collect::<Vec<_>>() != want {
                fails.push(format!(
                    "{name}: printed summary differs:\n{}\nexpected:\n{}",
                    got.join("\n"),
                    want.join("\n")
                ));
            }
        }
    }
    assert!(
        fails.is_empty(),
        "{} case(s) checked, failures:\n{}",
        cases.len(),
        fails.join("\n")
    );
    eprintln!("{} coco_eval case(s) match pycocotools", cases.len());
}

/// For a case where pycocotools raises on an empty result list, SPEC §6.1 fixes our answer: 0 for
/// every (area, stat) cell with non-ignored GT, −1 elsewhere. Derived here from the GT alone.
fn empty_results_expectation(gt: &CocoGt) -> Vec<f64> {
    let areas: [(f64, f64); 4] = [(0.0, 1e10), (0.0, 1024.0), (1024.0, 9216.0), (9216.0, 1e10)];
    let has = |a: usize| {
        gt.annotations.iter().any(|x| {
            !x.iscrowd && {
                let ar = x.area.unwrap_or(f64::NAN);
                ar >= areas[a].0 && ar <= areas[a].1
            }
        })
    };
    let area_of_stat = [0, 0, 0, 1, 2, 3, 0, 0, 0, 1, 2, 3];
    area_of_stat
        .iter()
        .map(|&a| if has(a) { 0.0 } else { -1.0 })
        .collect()
}

#[test]
fn coco_quirk_vectors_match_pycocotools() {
    let files = fixtures::json_files("coco_eval_quirks").unwrap_or_else(|e| panic!("{e}"));
    let mut fails = Vec::new();
    let mut n = 0;
    for file in &files {
        let text = std::fs::read_to_string(file).expect("read");
        let vectors: Vec<Value> = serde_json::from_str(&text).expect("quirk file is a JSON list");
        for v in &vectors {
            n += 1;
            let name = v["name"].as_str().unwrap_or("?");
            let gt = CocoGt::from_json_str(name, &v["gt"].to_string())
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            let dets: Vec<Detection> =
                serde_json::from_value(v["dt"].clone()).unwrap_or_else(|e| panic!("{name}: {e}"));
            let want = if v["stats"].is_object() {
                assert!(
                    dets.is_empty(),
                    "{name}: only the empty-results error has a project decision"
                );
                empty_results_expectation(&gt)
            } else {
                stats_of(&v["stats"])
            };
            let (fast, slow) = eval_both(&gt, &dets);
            compare(&format!("{name} (fast)"), &fast.stats, &want, &mut fails);
            compare(
                &format!("{name} (reference)"),
                &slow.stats,
                &want,
                &mut fails,
            );
        }
    }
    assert!(n > 0, "no quirk vectors found in {files:?}");
    assert!(
        fails.is_empty(),
        "{n} vector(s) checked, failures:\n{}",
        fails.join("\n")
    );
    eprintln!("{n} quirk vector(s) match pycocotools");
}
