//! Property: a detector faster than one frame, scored with eta = -1 (frame i queried at
//! (i + 1) / fps), is paired with its own frame everywhere, so the streaming AP equals the
//! offline AP of the same detections (SPEC §6.2 "Consequence"), for either single-GPU or
//! infinite-GPU scheduling, any fps and constant or empirical runtimes.

use dyronet_data::{CocoGt, Detection};
use dyronet_eval::stream::{self, StreamOptions};
use dyronet_eval::{CocoIndex, Summary};
use dyronet_stream::{
    simulate, CachedBranch, DetectionCache, FixedPolicy, NoFeatures, RuntimeModel, Schedule,
    SimOptions,
};
use proptest::prelude::*;
use serde_json::json;

/// A box on a quarter-pixel grid, so that ltwh -> ltrb -> ltwh is exact in f64.
fn grid_box() -> impl Strategy<Value = [f64; 4]> {
    (0u32..3200, 0u32..2000, 4u32..800, 4u32..600).prop_map(|(x, y, w, h)| {
        [
            x as f64 / 4.0,
            y as f64 / 4.0,
            w as f64 / 4.0,
            h as f64 / 4.0,
        ]
    })
}

#[derive(Debug, Clone)]
struct World {
    frames: Vec<usize>,
    /// Per image (in id order): GT (box, cat) and detections (box, cat, score).
    gt: Vec<Vec<([f64; 4], i64)>>,
    dets: Vec<Vec<([f64; 4], i64, f64)>>,
}

fn world() -> impl Strategy<Value = World> {
    proptest::collection::vec(1usize..20, 1..4).prop_flat_map(|frames| {
        let n: usize = frames.iter().sum();
        let gt =
            proptest::collection::vec(proptest::collection::vec((grid_box(), 0i64..3), 0..4), n);
        let dets = proptest::collection::vec(
            proptest::collection::vec((grid_box(), 0i64..3, 1u32..100), 0..5),
            n,
        );
        (Just(frames), gt, dets).prop_map(|(frames, gt, dets)| World {
            frames,
            gt,
            dets: dets
                .into_iter()
                .map(|v| {
                    v.into_iter()
                        .map(|(b, c, s)| (b, c, s as f64 / 100.0))
                        .collect()
                })
                .collect(),
        })
    })
}

fn build(w: &World) -> (CocoGt, Vec<Detection>) {
    let mut images = Vec::new();
    let mut anns = Vec::new();
    let mut dets = Vec::new();
    let mut id = 0i64;
    for (sid, &n) in w.frames.iter().enumerate() {
        for fid in 0..n {
            images.push(json!({"id": id, "sid": sid, "fid": fid, "width": 1920, "height": 1200}));
            for (b, c) in &w.gt[id as usize] {
                anns.push(
                    json!({"id": anns.len() + 1, "image_id": id, "category_id": c,
                                 "bbox": b, "area": b[2] * b[3], "iscrowd": 0}),
                );
            }
            for &(b, c, s) in &w.dets[id as usize] {
                dets.push(Detection {
                    image_id: id,
                    category_id: c,
                    bbox: b,
                    score: s,
                });
            }
            id += 1;
        }
    }
    let v = json!({
        "images": images, "annotations": anns,
        "categories": [{"id": 0, "name": "a"}, {"id": 1, "name": "b"}, {"id": 2, "name": "c"}],
        "sequences": (0..w.frames.len()).map(|i| format!("seq{i}")).collect::<Vec<_>>(),
    });
    (
        CocoGt::from_json_str("prop", &v.to_string()).expect("gt"),
        dets,
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn sub_frame_latency_with_eta_minus_one_equals_offline_ap(
        w in world(),
        fps in prop_oneof![Just(30.0), 5.0..60.0f64],
        frac in proptest::collection::vec(1e-5..0.9f64, 1..6),
        infinite in any::<bool>(),
        seed in any::<u32>(),
    ) {
        let (gt, dets) = build(&w);
        let index = CocoIndex::new(&gt).expect("index");
        let offline = Summary::from_eval(&index.evaluate(&dets));
        // Runtimes between 1e-5 and 0.9 frames: one constant, or empirical samples.
        let samples: Vec<f64> = frac.iter().map(|f| f / fps).collect();
        let runtime = if samples.len() == 1 {
            RuntimeModel::constant(samples[0])
        } else {
            RuntimeModel::empirical(samples, seed)
        };
        let branches = [CachedBranch {
            name: "det".into(),
            detections: DetectionCache::from_detections(&gt, &dets, "dets").expect("cache"),
            runtime,
        }];
        let opts = SimOptions {
            fps,
            schedule: if infinite { Schedule::InfiniteGpu } else { Schedule::latest() },
        };
        let sim = simulate(&gt, &branches, &mut FixedPolicy(0), &NoFeatures, &opts).expect("sim");
        let ev = stream::evaluate(&gt, &index, &sim.results,
            &StreamOptions { fps, eta: -1.0, ..StreamOptions::default() }, "sim").expect("eval");
        prop_assert_eq!(ev.assoc.miss, 0);
        prop_assert_eq!(ev.assoc.in_time, ev.frames);
        prop_assert_eq!(ev.assoc.mismatch, 0);
        prop_assert_eq!(sim.outputs() as u64, ev.frames);
        for (i, (s, o)) in ev.stats.iter().zip(&offline.stats).enumerate() {
            prop_assert!(s.to_bits() == o.to_bits(), "stat {}: sAP {} vs offline {}", i, s, o);
        }
    }
}
