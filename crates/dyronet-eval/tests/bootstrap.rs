//! The bootstrap's accumulation over multisets of images against plain evaluations:
//!
//! * identity (every image / clip once) = the full evaluation, bit for bit, on every golden
//!   fixture the COCO / sAP golden tests use (discovered by manifest, as they do);
//! * a replicate = `evaluate` (and the pycocotools transliteration) of the annotation file with
//!   every drawn image literally copied under new ids;
//! * paired intervals of identical runs are exactly [0, 0]; a run without its true positives is
//!   beaten on every replicate;
//! * seeds, −1 replicates, subsets.

use dyronet_data::samples::SplitMix64;
use dyronet_data::{
    coco::read_detections, fixtures, streaming::read_results, Annotation, Category, CocoGt,
    Detection, Image,
};
use dyronet_eval::bootstrap::{
    self, image_ids_where, paired_bootstrap, subset_summary, BootstrapOptions, Clips, Replicates,
    HEADLINE,
};
use dyronet_eval::proxy::{rekey, ProxyRule};
use dyronet_eval::stream::{self, StreamOptions};
use dyronet_eval::{reference, CocoEvaluation, CocoIndex, DetArea, Params, Summary};
use serde_json::Value;

mod common;
use common::{duplicated, f64s, read_json};

/// Bit-for-bit equality of two evaluations (every precision / recall cell and the 12 stats).
fn same_bits(name: &str, got: &CocoEvaluation, want: &CocoEvaluation, fails: &mut Vec<String>) {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    if bits(&got.precision) != bits(&want.precision) {
        fails.push(format!("{name}: precision arrays differ"));
    }
    if bits(&got.recall) != bits(&want.recall) {
        fails.push(format!("{name}: recall arrays differ"));
    }
    let (g, w) = (Summary::from_eval(got), Summary::from_eval(want));
    for s in 0..12 {
        if g.stats[s].to_bits() != w.stats[s].to_bits() {
            fails.push(format!(
                "{name}: stat {s}: {:.17} vs {:.17}",
                g.stats[s], w.stats[s]
            ));
        }
    }
}

fn case_name(p: &std::path::Path) -> String {
    p.file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("?")
        .to_string()
}

/// Every image once through the multiset path, for a COCO results list.
fn identity_coco(name: &str, gt: &CocoGt, dets: &[Detection], fails: &mut Vec<String>) {
    let index = CocoIndex::new(gt).expect("index");
    let full = index.evaluate(dets);
    let images = index.evaluate_images(dets, DetArea::F64);
    let ones = vec![1u32; index.num_images()];
    same_bits(
        name,
        &images.accumulate_multiset(&ones).expect("counts"),
        &full,
        fails,
    );
}

#[test]
fn identity_equals_full_evaluation_on_coco_fixtures() {
    let mut fails = Vec::new();
    let mut n = 0;
    for case in fixtures::cases("coco_eval", "expected.json").unwrap_or_else(|e| panic!("{e}")) {
        let name = case_name(&case);
        let gt = CocoGt::read(&case.join("gt.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        let dets =
            read_detections(&case.join("dets.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        identity_coco(&name, &gt, &dets, &mut fails);
        n += 1;
    }
    for file in fixtures::json_files("coco_eval_quirks").unwrap_or_else(|e| panic!("{e}")) {
        let vectors: Vec<Value> =
            serde_json::from_str(&std::fs::read_to_string(&file).expect("read")).expect("list");
        for v in &vectors {
            let name = v["name"].as_str().unwrap_or("?");
            let gt = CocoGt::from_json_str(name, &v["gt"].to_string())
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            let dets: Vec<Detection> =
                serde_json::from_value(v["dt"].clone()).unwrap_or_else(|e| panic!("{name}: {e}"));
            identity_coco(name, &gt, &dets, &mut fails);
            n += 1;
        }
    }
    for case in fixtures::cases("offline_proxy", "expected.json").unwrap_or_else(|e| panic!("{e}"))
    {
        let name = case_name(&case);
        let gt =
            CocoGt::read(&case.join("annotations.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        let preds =
            read_detections(&case.join("preds.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        for rule in [
            ProxyRule::Clean,
            ProxyRule::Upstream {
                skip_ids: ProxyRule::default_skip_ids(&gt),
            },
        ] {
            let (dets, _) = rekey(&gt, &preds, &rule).unwrap_or_else(|e| panic!("{name}: {e}"));
            identity_coco(&format!("{name}/{rule:?}"), &gt, &dets, &mut fails);
            n += 1;
        }
    }
    assert!(n > 0);
    assert!(fails.is_empty(), "{n} case(s):\n{}", fails.join("\n"));
    eprintln!("{n} COCO case(s): identity multiset = full evaluation");
}

/// The streaming cases: every clip drawn once through [`Clips`], against `stream::evaluate` (and,
/// as an anchor, the upstream stats of the golden file).
#[test]
fn identity_clips_equal_full_sap_on_streaming_fixtures() {
    let mut fails = Vec::new();
    let cases = fixtures::cases("streaming_sap", "expected.json").unwrap_or_else(|e| panic!("{e}"));
    for case in &cases {
        let name = case_name(case);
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
        let (ev, images) = stream::evaluate_with_images(&gt, &index, &results, &opts, "results")
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        for clip_frames in [1, 7, 60] {
            let clips = Clips::from_sequences(&gt, &index, clip_frames).expect("clips");
            let all: Vec<u32> = (0..clips.len() as u32).collect();
            let got = images
                .accumulate_multiset(&clips.counts(&all))
                .expect("counts");
            same_bits(
                &format!("{name} (clips of {clip_frames})"),
                &got,
                &ev.evaluation,
                &mut fails,
            );
        }
        let want = f64s(&expected["stats"]);
        if ev
            .stats
            .iter()
            .zip(&want)
            .any(|(g, w)| (g - w).abs() > common::TOL)
        {
            fails.push(format!("{name}: sAP {:?} != upstream {want:?}", ev.stats));
        }
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
    eprintln!(
        "{} streaming case(s): identity clips = full sAP",
        cases.len()
    );
}

/// The simulator fixtures' annotations with their offline detections as a COCO results list.
#[test]
fn identity_equals_full_evaluation_on_simulator_fixtures() {
    let mut fails = Vec::new();
    let cases =
        fixtures::cases("streaming_sim", "schedules.json").unwrap_or_else(|e| panic!("{e}"));
    for case in &cases {
        let name = case_name(case);
        let gt =
            CocoGt::read(&case.join("annotations.json")).unwrap_or_else(|e| panic!("{name}: {e}"));
        let dets = read_detections(&case.join("offline_dets.json"))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        identity_coco(&name, &gt, &dets, &mut fails);
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

// ---------------------------------------------------------------------------------------------
// Generated cases.

/// A generated stream: `n_seq` sequences of `n_frames` frames; image ids interleave the sequences
/// (so clip order is not id order). GT boxes lie in x < 900; every detection of a GT is a jittered
/// copy of it, every false positive lies in x >= 1000 (so it cannot match anything).
struct World {
    gt: CocoGt,
    /// Jittered copies of about 3/4 of the GT boxes.
    hits: Vec<Detection>,
    /// Boxes where there is no GT.
    misses: Vec<Detection>,
}

fn world(seed: u64, n_seq: usize, n_frames: usize, gts_per_frame: u64, coarse: bool) -> World {
    let mut r = SplitMix64::new(seed);
    let n_cat = 3;
    let mut images = Vec::new();
    let mut annotations = Vec::new();
    let mut hits = Vec::new();
    let mut misses = Vec::new();
    let score = |r: &mut SplitMix64| {
        if coarse {
            // Coarse scores: many ties, within images too.
            r.below(4) as f64 / 4.0 + 0.25
        } else {
            r.next_f64()
        }
    };
    for fid in 0..n_frames {
        for sid in 0..n_seq {
            let id = ((fid * n_seq + sid) * 3 + 7) as i64;
            let mut extra = serde_json::Map::new();
            let state = ["stop", "straight", "turning"][(fid / 4 + sid) % 3];
            extra.insert("motion_state".into(), Value::from(state));
            images.push(Image {
                id,
                width: Some(1920.0),
                height: Some(1200.0),
                file_name: None,
                sid: Some(sid as i64),
                fid: Some(fid as i64),
                name: None,
                extra,
            });
            for _ in 0..r.below(gts_per_frame + 1) {
                // Sizes from 6 to 160 px: small, medium and large boxes.
                let (w, h) = (6.0 + r.next_f64() * 154.0, 6.0 + r.next_f64() * 154.0);
                let (x, y) = (r.next_f64() * (900.0 - w), r.next_f64() * (1000.0 - h));
                let category_id = 1 + r.below(n_cat) as i64;
                annotations.push(Annotation {
                    id: annotations.len() as i64 + 1,
                    image_id: id,
                    category_id,
                    bbox: [x, y, w, h],
                    area: Some(w * h),
                    iscrowd: r.below(25) == 0,
                    ignore: None,
                    track: None,
                });
                if r.below(4) != 0 {
                    let j = |r: &mut SplitMix64| (r.next_f64() - 0.5) * 0.3 * w.min(h);
                    let b = [x + j(&mut r), y + j(&mut r), w + j(&mut r), h + j(&mut r)];
                    hits.push(Detection {
                        image_id: id,
                        category_id,
                        bbox: b,
                        score: score(&mut r),
                    });
                }
            }
            for _ in 0..r.below(gts_per_frame + 2) {
                let (w, h) = (6.0 + r.next_f64() * 154.0, 6.0 + r.next_f64() * 154.0);
                misses.push(Detection {
                    image_id: id,
                    category_id: 1 + r.below(n_cat) as i64,
                    bbox: [1000.0 + r.next_f64() * 700.0, r.next_f64() * 1000.0, w, h],
                    score: score(&mut r),
                });
            }
        }
    }
    let gt = CocoGt {
        images,
        annotations,
        categories: (1..=n_cat as i64)
            .map(|id| Category {
                id,
                name: format!("c{id}"),
            })
            .collect(),
        sequences: Some((0..n_seq).map(|s| format!("seq{s}")).collect()),
        seq_dirs: None,
    };
    gt.validate("generated").expect("valid annotations");
    World { gt, hits, misses }
}

fn all_dets(w: &World) -> Vec<Detection> {
    // Interleave hits and misses per image in a fixed order (file order matters for ties).
    let mut v: Vec<Detection> = w.hits.iter().chain(&w.misses).cloned().collect();
    v.sort_by_key(|d| d.image_id);
    v
}

#[test]
fn identity_equals_full_evaluation_on_generated_streams() {
    let mut fails = Vec::new();
    for (seed, coarse) in [(1, false), (2, true), (3, true)] {
        let w = world(seed, 3, 40, 6, coarse);
        let dets = all_dets(&w);
        let index = CocoIndex::new(&w.gt).expect("index");
        let full = index.evaluate(&dets);
        let images = index.evaluate_images(&dets, DetArea::F64);
        same_bits(
            &format!("seed {seed}: accumulate"),
            &images.accumulate(),
            &full,
            &mut fails,
        );
        let clips = Clips::from_sequences(&w.gt, &index, 9).expect("clips");
        // 40 frames in clips of 9: 9, 9, 9, 13 (a rest of 4 < 4.5 joins the last clip).
        assert_eq!(clips.sizes(), [9, 9, 9, 13].repeat(3));
        let all: Vec<u32> = (0..clips.len() as u32).collect();
        same_bits(
            &format!("seed {seed}: identity clips"),
            &images
                .accumulate_multiset(&clips.counts(&all))
                .expect("counts"),
            &full,
            &mut fails,
        );
        // The pycocotools transliteration agrees too.
        same_bits(
            &format!("seed {seed}: reference"),
            &full,
            &reference::evaluate(&w.gt, &dets, &Params::default()),
            &mut fails,
        );
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

/// Replicates of the fast path (as the bootstrap computes them, in its worker threads) against
/// the plain evaluation of the literally duplicated annotation file.
#[test]
fn replicates_equal_evaluations_of_duplicated_images() {
    let mut fails = Vec::new();
    for (seed, coarse) in [(11, true), (12, false), (13, true)] {
        let w = world(seed, 3, 10, 4, coarse);
        let dets = all_dets(&w);
        let index = CocoIndex::new(&w.gt).expect("index");
        let images = index.evaluate_images(&dets, DetArea::F64);
        // 10 frames in clips of 3: 3, 3, 4 per sequence.
        let clips = Clips::from_sequences(&w.gt, &index, 3).expect("clips");
        assert_eq!(clips.len(), 9);
        let opts = BootstrapOptions {
            replicates: 6,
            seed,
            ..BootstrapOptions::default()
        };
        let reps = Replicates::compute(&[&images], &clips, &opts).expect("bootstrap");
        let draws = clips.draws(opts.replicates, opts.seed);
        for (r, d) in draws.iter().enumerate() {
            let counts = clips.counts(d);
            assert!(counts.iter().any(|&c| c > 1), "a replicate with repeats");
            let (g, dd) = duplicated(&w.gt, &dets, &counts);
            let plain = CocoIndex::new(&g).expect("index").evaluate(&dd);
            let name = format!("seed {seed} replicate {r}");
            same_bits(
                &name,
                &images.accumulate_multiset(&counts).expect("counts"),
                &plain,
                &mut fails,
            );
            same_bits(
                &format!("{name} (reference)"),
                &plain,
                &reference::evaluate(&g, &dd, &Params::default()),
                &mut fails,
            );
            let s = Summary::from_eval(&plain).stats;
            let got = reps.replicate_stats(0)[r];
            for k in 0..6 {
                if got[k].to_bits() != s[k].to_bits() {
                    fails.push(format!("{name}: bootstrap stat {k} {} vs {}", got[k], s[k]));
                }
            }
        }
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

/// Ties inside one image are interleaved across its copies; pinned on a tiny hand-made case.
/// One image, one GT; two detections with the same score, one a true positive at every IoU
/// threshold (a copy of the GT), one a false positive (far away).
#[test]
fn a_tie_within_an_image_interleaves_across_copies() {
    let text = r#"{"images": [{"id": 5}], "categories": [{"id": 1, "name": "c"}],
        "annotations": [{"id": 1, "image_id": 5, "category_id": 1, "bbox": [0, 0, 10, 10],
                         "area": 100, "iscrowd": 0}]}"#;
    let gt = CocoGt::from_json_str("tie", text).expect("gt");
    let d = |x: f64| Detection {
        image_id: 5,
        category_id: 1,
        bbox: [x, 0.0, 10.0, 10.0],
        score: 0.5,
    };
    let index = CocoIndex::new(&gt).expect("index");
    let ap = |dets: &[Detection], copies: u32| {
        let images = index.evaluate_images(dets, DetArea::F64);
        let fast = Summary::from_eval(&images.accumulate_multiset(&[copies]).expect("counts"));
        let (g, dd) = duplicated(&gt, dets, &[copies]);
        let plain = Summary::from_eval(&CocoIndex::new(&g).expect("index").evaluate(&dd));
        assert_eq!(fast.stats[0].to_bits(), plain.stats[0].to_bits());
        fast.stats[0]
    };
    // TP first (file order), once: precision 1 (1 / (1 + eps)) at recall 1: AP 1.
    let tp_fp = [d(0.0), d(500.0)];
    assert!((ap(&tp_fp, 1) - 1.0).abs() < 1e-12);
    // Twice, interleaved TP FP TP FP: recall 1/2 at precision 1, recall 1 at precision 2/3; the
    // 51 recall thresholds 0.00..0.50 read 1, the 50 above read 2/3. (TP TP FP FP would be 1.)
    let want = (51.0 + 50.0 * (2.0 / 3.0)) / 101.0;
    assert!((ap(&tp_fp, 2) - want).abs() < 1e-12);
    // FP first: FP TP once, FP TP FP TP twice: precision 1/2 at every TP: AP 1/2 both times.
    let fp_tp = [d(500.0), d(0.0)];
    assert_eq!(ap(&fp_tp, 1), 0.5);
    assert_eq!(ap(&fp_tp, 2), 0.5);
    assert_eq!(ap(&fp_tp, 0), -1.0);
}

#[test]
fn identical_runs_differ_by_exactly_zero() {
    let w = world(21, 4, 30, 5, false);
    let dets = all_dets(&w);
    let index = CocoIndex::new(&w.gt).expect("index");
    let a = index.evaluate_images(&dets, DetArea::F64);
    let b = index.evaluate_images(&dets, DetArea::F64);
    let clips = Clips::from_sequences(&w.gt, &index, 10).expect("clips");
    let opts = BootstrapOptions {
        replicates: 200,
        seed: 5,
        ..BootstrapOptions::default()
    };
    let p = paired_bootstrap(&a, &b, &clips, &opts).expect("bootstrap");
    assert_eq!(p.difference.clips, 12);
    assert_eq!(p.difference.clip_frames, 10);
    for i in &p.difference.stats {
        assert_eq!(i.estimate, Some(0.0), "{i:?}");
        assert_eq!((i.lo, i.hi), (Some(0.0), Some(0.0)), "{i:?}");
        assert!(i.replicates_used > 0);
    }
    // Each run's own interval contains its full-data value (a sanity bound, not a pin).
    let full = Summary::from_eval(&index.evaluate(&dets)).stats;
    for (k, i) in p.a.stats.iter().enumerate() {
        assert_eq!(i.estimate, Some(full[k]));
        let (lo, hi) = (i.lo.expect("lo"), i.hi.expect("hi"));
        assert!(lo <= hi && lo < full[k] && full[k] < hi, "{i:?}");
    }
    assert_eq!(p.a, p.b);
}

#[test]
fn a_run_without_its_true_positives_is_beaten_on_every_replicate() {
    let w = world(31, 3, 60, 6, false);
    let a_dets = all_dets(&w);
    // B: A minus every true positive (only the boxes where there is no GT remain).
    let b_dets: Vec<Detection> = a_dets
        .iter()
        .filter(|d| d.bbox[0] >= 1000.0)
        .cloned()
        .collect();
    let index = CocoIndex::new(&w.gt).expect("index");
    let a = index.evaluate_images(&a_dets, DetArea::F64);
    let b = index.evaluate_images(&b_dets, DetArea::F64);
    let clips = Clips::from_sequences(&w.gt, &index, 15).expect("clips");
    let opts = BootstrapOptions {
        replicates: 300,
        seed: 9,
        ..BootstrapOptions::default()
    };
    let p = paired_bootstrap(&a, &b, &clips, &opts).expect("bootstrap");
    for s in ["AP", "AP50", "AP75"] {
        let i = p.difference.get(s).expect("stat");
        assert!(i.lo.expect("lo") > 0.0, "{i:?}");
        assert_eq!(i.replicates_used, 300);
    }
    // Without a single true positive B scores exactly 0 wherever a stat is defined.
    for i in &p.b.stats {
        assert_eq!((i.lo, i.hi), (Some(0.0), Some(0.0)), "{i:?}");
    }
}

#[test]
fn seeds_make_the_bootstrap_deterministic() {
    let w = world(41, 3, 30, 5, true);
    let dets = all_dets(&w);
    let index = CocoIndex::new(&w.gt).expect("index");
    let a = index.evaluate_images(&dets, DetArea::F64);
    let b = index.evaluate_images(&w.hits, DetArea::F64);
    let clips = Clips::from_sequences(&w.gt, &index, 6).expect("clips");
    let opts = BootstrapOptions {
        replicates: 100,
        seed: 77,
        ..BootstrapOptions::default()
    };
    let p1 = paired_bootstrap(&a, &b, &clips, &opts).expect("bootstrap");
    // The same seed in a one-thread pool: the same result (nothing depends on the threads).
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let p2 = pool.install(|| paired_bootstrap(&a, &b, &clips, &opts).expect("bootstrap"));
    assert_eq!(p1, p2);
    assert_eq!(p1.difference.seed, 77);
    let p3 = paired_bootstrap(&a, &b, &clips, &BootstrapOptions { seed: 78, ..opts })
        .expect("bootstrap");
    assert_ne!(p1.difference.stats, p3.difference.stats);
    // The draws themselves: the workspace's SplitMix64, below(K) per draw.
    let mut rng = SplitMix64::new(77);
    let k = clips.len() as u64;
    let first: Vec<u32> = (0..k).map(|_| rng.below(k) as u32).collect();
    assert_eq!(clips.draws(1, 77)[0], first);
}

/// Replicates whose drawn clips hold no small GT leave APs undefined (−1): they are skipped,
/// and the count of those used is what the draws and the GT say.
#[test]
fn undefined_replicates_are_skipped_and_counted() {
    let w = world(51, 2, 24, 3, false);
    let mut gt = w.gt.clone();
    // Keep small GT boxes (area < 32²) only in the first 4 frames of sequence 0.
    let first_frames: Vec<i64> = gt
        .images
        .iter()
        .filter(|im| im.sid == Some(0) && im.fid.is_some_and(|f| f < 4))
        .map(|im| im.id)
        .collect();
    gt.annotations
        .retain(|a| a.area.is_some_and(|ar| ar >= 1024.0) || first_frames.contains(&a.image_id));
    assert!(gt
        .annotations
        .iter()
        .any(|a| !a.iscrowd && a.area.is_some_and(|ar| ar < 1024.0)));
    let dets = all_dets(&w);
    let index = CocoIndex::new(&gt).expect("index");
    let e = index.evaluate_images(&dets, DetArea::F64);
    let clips = Clips::from_sequences(&gt, &index, 4).expect("clips");
    assert_eq!(clips.len(), 12);
    let opts = BootstrapOptions {
        replicates: 400,
        seed: 3,
        ..BootstrapOptions::default()
    };
    let iv = bootstrap::bootstrap(&e, &clips, &opts).expect("bootstrap");
    // Clip 0 (sequence 0, frames 0..4) holds every small GT: APs is defined iff it is drawn.
    let with_clip0 = clips
        .draws(400, 3)
        .iter()
        .filter(|d| d.contains(&0))
        .count();
    assert!(with_clip0 < 400 && with_clip0 > 0);
    assert_eq!(iv.get("APs").expect("APs").replicates_used, with_clip0);
    assert_eq!(iv.get("AP").expect("AP").replicates_used, 400);
}

/// A subset's stats = the plain evaluation of the annotation file cut down to the subset.
#[test]
fn subset_stats_equal_the_cut_down_annotations() {
    let w = world(61, 3, 20, 5, true);
    let dets = all_dets(&w);
    let index = CocoIndex::new(&w.gt).expect("index");
    let e = index.evaluate_images(&dets, DetArea::F64);
    for state in ["stop", "straight", "turning"] {
        let ids = image_ids_where(&w.gt, "motion_state", state);
        assert!(!ids.is_empty());
        let mut sub = w.gt.clone();
        sub.images.retain(|im| ids.contains(&im.id));
        sub.annotations.retain(|a| ids.contains(&a.image_id));
        let sub_dets: Vec<Detection> = dets
            .iter()
            .filter(|d| ids.contains(&d.image_id))
            .cloned()
            .collect();
        let plain = Summary::from_eval(&CocoIndex::new(&sub).expect("index").evaluate(&sub_dets));
        let got = subset_summary(&e, &index, &ids).expect("subset");
        assert_eq!(
            got.stats.map(f64::to_bits),
            plain.stats.map(f64::to_bits),
            "{state}"
        );
        assert_eq!(got.per_category, plain.per_category, "{state}");
    }
    assert!(subset_summary(&e, &index, &[123_456]).is_err());
    // The empty subset: nothing defined.
    assert_eq!(
        subset_summary(&e, &index, &[]).expect("subset").stats,
        [-1.0; 12]
    );
}

#[test]
fn clips_must_partition_the_images() {
    let w = world(71, 2, 5, 2, false);
    let index = CocoIndex::new(&w.gt).expect("index");
    let ids: Vec<i64> = w.gt.images.iter().map(|im| im.id).collect();
    assert!(Clips::from_image_ids(&index, 5, &[ids[..9].to_vec()]).is_err());
    assert!(Clips::from_image_ids(&index, 5, &[ids.clone(), vec![ids[0]]]).is_err());
    assert!(Clips::from_image_ids(&index, 5, &[ids.clone(), vec![-4]]).is_err());
    let c =
        Clips::from_image_ids(&index, 5, &[ids[..4].to_vec(), ids[4..].to_vec()]).expect("clips");
    assert_eq!(c.sizes(), vec![4, 6]);
    assert_eq!(c.counts(&[1, 1]).iter().sum::<u32>(), 12);
    let _ = HEADLINE;
}
