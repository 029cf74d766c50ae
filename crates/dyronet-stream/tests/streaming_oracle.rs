//! The streaming oracle on hand-made cases whose answers are worked out in the comments.
//!
//! One object per frame, a 100×100 box at y = 100; a "fast" branch (index 0, 20 ms = 0.6 frames
//! at 30 fps) whose boxes are 20 px to the right of the frame's object (IoU 80/120 = 2/3 with it,
//! so it matches at IoU thresholds 0.5 … 0.65 only), score 0.8; a "slow" branch (index 1, 85 ms =
//! 2.55 frames) whose boxes are exact, score 0.9. Times below are in frames (1/30 s).

use dyronet_data::{CocoGt, Detection, StreamResults};
use dyronet_eval::coco::CocoIndex;
use dyronet_eval::stream::{evaluate, StreamOptions};
use dyronet_stream::{
    simulate, simulate_with, streaming_oracle, streaming_oracle_cached, CacheSource, CachedBranch,
    Continuation, DetectionCache, DrawState, FixedPolicy, NoFeatures, OracleOptions, OutputSource,
    RuntimeModel, RuntimeSampler, Schedule, SimOptions, StreamError, TablePolicy,
};

const FAST_S: f64 = 0.02;
const SLOW_S: f64 = 0.085;

/// Sequences of frames; `x[s][ii]` is the left edge of the object in frame ii of sequence s.
fn world(x: &[Vec<f64>]) -> CocoGt {
    let mut images = Vec::new();
    let mut anns = Vec::new();
    let mut id = 0;
    for (sid, xs) in x.iter().enumerate() {
        for (fid, &x0) in xs.iter().enumerate() {
            images.push(
                serde_json::json!({"id": id, "sid": sid, "fid": fid, "width": 1000, "height": 600}),
            );
            anns.push(
                serde_json::json!({"id": id, "image_id": id, "category_id": 0,
                "bbox": [x0, 100.0, 100.0, 100.0], "area": 10000.0, "iscrowd": 0}),
            );
            id += 1;
        }
    }
    let v = serde_json::json!({
        "images": images, "annotations": anns, "categories": [{"id": 0, "name": "car"}],
        "sequences": (0..x.len()).map(|i| format!("s{i}")).collect::<Vec<_>>(),
    });
    CocoGt::from_json_str("hand", &v.to_string()).expect("gt")
}

/// The object's position per frame: still at x = 100 for `still` frames, then moving right by
/// 20 px per frame for `moving` frames.
fn track(still: usize, moving: usize) -> Vec<f64> {
    (0..still + moving)
        .map(|ii| 100.0 + 20.0 * ii.saturating_sub(still - 1) as f64)
        .collect()
}

/// Every frame's detections of one branch: the object's box moved right by `dx`, with `score`.
fn cache(gt: &CocoGt, dx: f64, score: f64) -> DetectionCache {
    let dets: Vec<Detection> = gt
        .annotations
        .iter()
        .map(|a| Detection {
            image_id: a.image_id,
            category_id: 0,
            bbox: [a.bbox[0] + dx, a.bbox[1], a.bbox[2], a.bbox[3]],
            score,
        })
        .collect();
    DetectionCache::from_detections(gt, &dets, "dets").expect("cache")
}

fn branches(gt: &CocoGt, slow: RuntimeModel) -> Vec<CachedBranch> {
    vec![
        CachedBranch {
            name: "fast".into(),
            detections: cache(gt, 20.0, 0.8),
            runtime: RuntimeModel::constant(FAST_S),
        },
        CachedBranch {
            name: "slow".into(),
            detections: cache(gt, 0.0, 0.9),
            runtime: slow,
        },
    ]
}

fn sap(gt: &CocoGt, results: &StreamResults) -> f64 {
    let index = CocoIndex::new(gt).expect("index");
    evaluate(gt, &index, results, &StreamOptions::default(), "test")
        .expect("sap")
        .stats[0]
}

/// 16 still frames, then 16 moving ones; windows of 4 frames, one lookahead window.
///
/// Fixed slow processes frames 0, 2, 5, 7, 10, 12, 15, … finishing at 2.55, 5.1, 7.65, 10.2,
/// 12.75, 15.3, …; fixed fast processes every frame k, finishing at k + 0.6 (paired with k + 1).
///
/// * Window 0 (scores frames 0–7): slow leaves frames 0–2 without output and pairs 3–7 with exact
///   boxes of the still object: recall 5/8 at every threshold, AP = 63/101 = 0.624; fast pairs
///   frames 1–7 with 2/3-IoU boxes: AP = 4/10 × 88/101 = 0.349. → slow.
/// * Window 1 (frames 4–11): slow pairs all eight with exact boxes, AP = 1; fast (from frame 5 on)
///   pairs frames 6–11 with 2/3-IoU boxes, AP < 1. → slow. Window 2 (8–15, still): the same. → slow.
/// * Window 3 (frames 12–19, the object moves from frame 16): the decision is taken at 12.75.
///   Slow keeps exact boxes on 12–15 but pairs 16, 17 with frame 12's box (IoU 2/3 and 0.43) and
///   18, 19 with frame 15's (missed): AP = (4 × 63 + 6 × 51)/1010 = 0.552. Fast pairs 12, 13 with
///   the earlier slow outputs (exact), 14, 15 with 2/3-IoU boxes and 16–19 with boxes 20 px ahead
///   of where the object was, i.e. exactly where it is one frame later (IoU 1): AP = 0.777. → fast.
/// * Windows 4–7 (moving): fast keeps every paired box exact (AP 1); a slow output is 3–5 frames
///   old when paired, 60–100 px behind (missed). → fast.
///
/// That is the rule that keeps the candidate on the lookahead window. The default tries each
/// branch there and scores a candidate by its best continuation; here the kept one is always that
/// best (e.g. window 3: slow then fast scores 0.588, fast then slow less than fast kept, as
/// 16–19 lose fast's exact boxes), so the decisions are the same.
#[test]
fn picks_slow_on_the_still_stretch_and_fast_on_the_moving_one() {
    let gt = world(&[track(16, 16)]);
    let b = branches(&gt, RuntimeModel::constant(SLOW_S));
    let opts = SimOptions::default();
    let o = streaming_oracle_cached(&gt, &b, &opts, &OracleOptions::default()).expect("oracle");
    assert_eq!(o.decisions, vec![vec![1, 1, 1, 0, 0, 0, 0, 0]]);
    for id in 0..32 {
        let want = usize::from(id < 12);
        assert_eq!(o.table.table[&id], want, "image {id}");
    }
    assert_eq!(o.table.fallback, None);
    assert_eq!(o.table.name, "streaming-oracle:4");
    assert_eq!(o.stats.windows, 8);
    assert_eq!(o.stats.windows_per_branch, vec![5, 3]);
    assert_eq!(o.stats.windows_without_gt, 0);
    // Two candidates × two continuations per window, but the last window scores itself only;
    // then the sequence check: the decisions and each branch held throughout (3), which do not
    // beat them here.
    assert_eq!(o.stats.simulations, 7 * 4 + 2 + 3);
    assert_eq!(o.stats.sequences_replaced, 0);
    // Scored by true sAP, above both fixed branches.
    let fixed = |k: usize| {
        let s = simulate(&gt, &b, &mut FixedPolicy(k), &NoFeatures, &opts).expect("fixed");
        sap(&gt, &s.results)
    };
    let (fast, slow) = (fixed(0), fixed(1));
    let oracle = sap(&gt, &o.simulation.results);
    assert!(
        oracle > fast.max(slow) + 0.05,
        "oracle {oracle} fast {fast} slow {slow}"
    );
    // Keeping the candidate on the lookahead window finds the same here (the derivation above
    // is for this rule; the best continuation of each candidate is the kept one).
    let keep = OracleOptions {
        continuation: Continuation::Keep,
        ..OracleOptions::default()
    };
    let k = streaming_oracle_cached(&gt, &b, &opts, &keep).expect("keep");
    assert_eq!(k.decisions, o.decisions);
    assert_eq!(k.stats.simulations, 16 + 3);
}

/// The oracle's simulation is the table's simulation: replaying the table (also through its
/// JSON file format) gives the identical results, traces and runtime draws, under every
/// schedule and window.
#[test]
fn replaying_the_table_reproduces_the_oracle_exactly() {
    let gt = world(&[track(16, 16), track(6, 20), track(30, 0)]);
    // Empirical draws continue across sequences: the replay must draw what the search drew.
    let b = branches(
        &gt,
        RuntimeModel::empirical(vec![0.05, 0.085, 0.11, 0.07], 3),
    );
    let names: Vec<String> = b.iter().map(|x| x.name.clone()).collect();
    for schedule in ["latest", "dynamic", "stride:2", "infinite"] {
        for window in [1, 3, 4] {
            let opts = SimOptions {
                fps: 30.0,
                schedule: schedule.parse().expect("schedule"),
            };
            let o = streaming_oracle_cached(&gt, &b, &opts, &OracleOptions::with_window(window))
                .expect("oracle");
            let case = format!("{schedule}, window {window}");
            assert_eq!(o.table.table.len(), gt.images.len(), "{case}");
            let mut table = o.table.clone();
            let replay = simulate(&gt, &b, &mut table, &NoFeatures, &opts).expect("replay");
            assert_eq!(replay, o.simulation, "{case}");
            let json = o.table.to_json(&names).expect("json");
            let mut read = TablePolicy::from_json(&json, &names, "oracle.json").expect("read");
            let replay = simulate(&gt, &b, &mut read, &NoFeatures, &opts).expect("replay");
            assert_eq!(replay.results, o.simulation.results, "{case}");
            assert_eq!(replay.traces, o.simulation.traces, "{case}");
            assert_eq!(replay.draws, o.simulation.draws, "{case}");
            // The table is the decisions, window by window (image ids run through the
            // sequences in order).
            let frames = gt.frames_by_sequence("gt").expect("frames");
            let mut id = 0;
            for (d, f) in o.decisions.iter().zip(&frames) {
                assert_eq!(d.len(), f.len().div_ceil(window), "{case}");
                for ii in 0..f.len() {
                    assert_eq!(o.table.table[&id], d[ii / window], "{case}: image {id}");
                    id += 1;
                }
            }
            assert_eq!(id as usize, gt.images.len(), "{case}");
        }
    }
}

/// Runtime draws continue across sequences, and the search of a sequence starts from the draws
/// the decided sequences before it consumed. The slow branch's runtimes are consumed in order:
/// seven of 85 ms, then 0.5 s (15 frames) each.
///
/// Sequence 0 (16 still frames) is the still stretch above: slow on every window (windows 0–2 as
/// above; window 3, scoring frames 12–15 only, keeps exact boxes on all four with slow, AP 1,
/// while fast pairs 14 and 15 with 2/3-IoU boxes). Slow processes frames 0, 2, 5, 7, 10, 12 and
/// 15 (which over-runs the sequence, its draw consumed): the seven 85 ms draws.
///
/// Sequence 1 (16 still frames) then gets 0.5 s slow runs: slow's first output would come at
/// frame 15, so window 0 goes to fast (AP 0.349 against 0), and so does every later window (a
/// slow run started there finishes after the scored frames, which keep the fast outputs before
/// it: the same AP, and the tie goes to the faster branch). A search that restarted the draws at
/// each sequence would see 85 ms runs again and choose slow.
#[test]
fn the_search_of_a_sequence_starts_from_the_draws_before_it() {
    let gt = world(&[track(16, 0), track(16, 0)]);
    let mut slow = vec![SLOW_S; 7];
    slow.extend([0.5; 200]);
    let b = branches(&gt, RuntimeModel::sequence(slow));
    let o = streaming_oracle_cached(&gt, &b, &SimOptions::default(), &OracleOptions::default())
        .expect("oracle");
    assert_eq!(o.decisions, vec![vec![1, 1, 1, 1], vec![0, 0, 0, 0]]);
    let s0 = &o.simulation.results["s0"];
    assert_eq!(s0.input_fidx, vec![0, 2, 5, 7, 10, 12]);
    assert!(o.stats.ties >= 1, "{:?}", o.stats);
}

/// A source that charges extra work drawn from its own seeded generator whenever the previous
/// processed frame is not frame k − 1 of the same branch (a stale buffer recomputed), and that
/// can hand out and take back the generator's state when `restores`.
struct Charging<'a> {
    cached: CacheSource<'a>,
    draws: RuntimeSampler,
    restores: bool,
}

impl<'a> Charging<'a> {
    fn new(b: &'a [CachedBranch], restores: bool) -> Self {
        Self {
            cached: CacheSource(b),
            draws: RuntimeModel::empirical(vec![0.004, 0.012, 0.03, 0.045], 11).sampler(),
            restores,
        }
    }
}

impl OutputSource for Charging<'_> {
    fn output(
        &mut self,
        branch: usize,
        sequence_index: usize,
        frame: usize,
        image_id: i64,
    ) -> Result<dyronet_data::StreamOutput, StreamError> {
        self.cached.output(branch, sequence_index, frame, image_id)
    }
    fn extra_runtime_s(
        &mut self,
        branch: usize,
        _sequence_index: usize,
        frame: usize,
        previous: Option<(usize, usize)>,
    ) -> Result<Option<f64>, StreamError> {
        let fresh = frame == 0 || previous == Some((frame - 1, branch));
        Ok(if fresh { None } else { self.draws.draw() })
    }
    fn draw_state(&self) -> Option<DrawState> {
        self.restores
            .then(|| DrawState(vec![Some(self.draws.clone())]))
    }
    fn restore_draw_state(&mut self, state: &DrawState) {
        if let Some(Some(s)) = state.0.first() {
            self.draws = s.clone();
        }
    }
}

/// The extra work a source charges is drawn the same in every simulation of the search and in the
/// final one, which a fresh source then replays exactly; without `draw_state` the search's
/// simulations would have used up the draws the final simulation starts from.
#[test]
fn the_sources_own_draws_are_restored_for_every_simulation() {
    let gt = world(&[track(10, 14), track(20, 4)]);
    let b = branches(&gt, RuntimeModel::constant(SLOW_S));
    let names: Vec<String> = b.iter().map(|x| x.name.clone()).collect();
    let runtimes: Vec<RuntimeModel> = b.iter().map(|x| x.runtime.clone()).collect();
    let opts = SimOptions::default();
    let oracle = OracleOptions::with_window(3);
    let run = |restores: bool| {
        let mut src = Charging::new(&b, restores);
        let o = streaming_oracle(&gt, &names, &runtimes, &mut src, &opts, &oracle).expect("oracle");
        let mut fresh = Charging::new(&b, restores);
        let mut table = o.table.clone();
        let replay = simulate_with(
            &gt,
            &names,
            &runtimes,
            &mut table,
            &NoFeatures,
            &mut fresh,
            &opts,
        )
        .expect("replay");
        (o, replay)
    };
    let (o, replay) = run(true);
    assert_eq!(replay, o.simulation);
    let charged = o
        .simulation
        .traces
        .iter()
        .flat_map(|t| &t.steps)
        .filter(|s| s.extra_s.is_some())
        .count();
    assert!(charged > 3, "only {charged} frames charged extra work");
    // The control: a source that cannot restore its draws gives a final simulation that a fresh
    // source does not reproduce (so the test above is not vacuous).
    let (o, replay) = run(false);
    assert_ne!(replay.traces, o.simulation.traces);
}

#[test]
fn frames_without_ground_truth_go_to_the_faster_branch_unsimulated() {
    // Branch order puts the slow branch first: the tie rule still picks the faster one.
    let gt = world(&[track(8, 0)]);
    let gt = CocoGt {
        annotations: Vec::new(),
        ..gt
    };
    let mut b = branches(&gt, RuntimeModel::constant(SLOW_S));
    b.reverse();
    let o = streaming_oracle_cached(&gt, &b, &SimOptions::default(), &OracleOptions::default())
        .expect("oracle");
    assert_eq!(o.decisions, vec![vec![1, 1]]);
    assert_eq!(o.stats.simulations, 0);
    assert_eq!(o.stats.windows_without_gt, 2);
}

#[test]
fn bad_options_are_errors() {
    let gt = world(&[track(8, 0)]);
    let b = branches(&gt, RuntimeModel::constant(SLOW_S));
    let opts = SimOptions::default();
    let e = streaming_oracle_cached(&gt, &b, &opts, &OracleOptions::with_window(0))
        .expect_err("window 0")
        .to_string();
    assert!(e.contains("window must be at least 1"), "{e}");
    let eta = OracleOptions {
        eta: -1.5,
        ..OracleOptions::default()
    };
    let e = streaming_oracle_cached(&gt, &b, &opts, &eta)
        .expect_err("eta")
        .to_string();
    assert!(e.contains("eta must be >= -1"), "{e}");
    let bad = SimOptions {
        fps: 0.0,
        schedule: Schedule::latest(),
    };
    assert!(streaming_oracle_cached(&gt, &b, &bad, &OracleOptions::default()).is_err());
}

/// The sequence check makes the oracle at least as good as every fixed branch on a one-sequence
/// world with constant runtimes: there the stand-in over the whole sequence is the sAP itself
/// (the same pairing, the same ground truth), so keeping the best of the greedy decisions and
/// each branch held throughout cannot score below a fixed branch. Random worlds: the object stands
/// and moves in random stretches at random speeds, the fast branch's boxes are off by a random
/// shift, windows of 1 to 8 frames. (The greedy search alone also met the bound on these 96 cases
/// when this test was written; it did not on the demo's quick world, which is what the check is
/// for. Without the check nothing guarantees the bound, so a regression in the check or in the
/// stand-in's pairing fails here.)
#[test]
fn with_the_sequence_check_the_oracle_is_never_below_a_fixed_branch_on_one_sequence() {
    let mut r = dyronet_data::samples::SplitMix64::new(17);
    for case in 0..96 {
        let n = 24 + r.below(40) as usize;
        let mut x = Vec::with_capacity(n);
        let (mut pos, mut v) = (100.0, 0.0);
        for _ in 0..n {
            if r.below(8) == 0 {
                v = [0.0, 0.0, 8.0, 20.0, 35.0][r.below(5) as usize];
            }
            pos += v;
            x.push(pos);
        }
        let gt = world(&[x]);
        let dx = 10.0 + r.below(25) as f64;
        let slow_s = [0.045, 0.06, 0.085, 0.12, 0.2][r.below(5) as usize];
        let b = vec![
            CachedBranch {
                name: "fast".into(),
                detections: cache(&gt, dx, 0.8),
                runtime: RuntimeModel::constant(FAST_S),
            },
            CachedBranch {
                name: "slow".into(),
                detections: cache(&gt, 0.0, 0.9),
                runtime: RuntimeModel::constant(slow_s),
            },
        ];
        let opts = SimOptions::default();
        let best_fixed = (0..2)
            .map(|k| {
                let s = simulate(&gt, &b, &mut FixedPolicy(k), &NoFeatures, &opts).expect("fixed");
                sap(&gt, &s.results)
            })
            .fold(f64::NEG_INFINITY, f64::max);
        let w = [1, 2, 4, 8][r.below(4) as usize];
        let with = streaming_oracle_cached(&gt, &b, &opts, &OracleOptions::with_window(w))
            .expect("oracle");
        let got = sap(&gt, &with.simulation.results);
        assert!(
            got >= best_fixed - 1e-12,
            "case {case} (n {n}, dx {dx}, slow {slow_s} s, W {w}): oracle {got} < best fixed {best_fixed}"
        );
    }
}
