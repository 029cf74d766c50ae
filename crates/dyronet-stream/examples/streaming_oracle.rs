//! The streaming oracle's cost and result on cached detections, against the fixed branches.
//!
//! ```text
//! cargo run --release -p dyronet-stream --example streaming_oracle -- \
//!     ANN.json NAME=DETS.json=SECONDS [NAME=DETS.json=SECONDS ...]
//! ```
//!
//! Without arguments: a synthetic case of the demo's size (4 sequences × 120 frames, 25 objects
//! per frame, 2 branches of 110 boxes per frame, 69 and 181 ms). Prints, per setting, the sAP,
//! the windows per branch, the simulations and the search's wall time (no network: the
//! detections are cached).

use std::path::Path;
use std::time::Instant;

use dyronet_data::{CocoGt, Detection};
use dyronet_eval::coco::CocoIndex;
use dyronet_eval::stream::{evaluate, StreamOptions};
use dyronet_stream::{
    simulate, streaming_oracle_cached, CachedBranch, Continuation, DetectionCache, FixedPolicy,
    NoFeatures, OracleOptions, RuntimeModel, SimOptions,
};

/// A world of objects drifting at per-object speeds, and per branch noisy copies of its boxes
/// (more jitter for the faster branch) plus low-score clutter.
fn synthetic() -> (CocoGt, Vec<CachedBranch>) {
    let (seqs, frames, objects) = (4usize, 120usize, 25usize);
    let mut state = 0x2026_u64;
    let mut rnd = move || {
        // xorshift64*: deterministic, dependency-free.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    };
    let (mut images, mut anns) = (Vec::new(), Vec::new());
    let mut boxes = Vec::new();
    for sid in 0..seqs {
        let obj: Vec<[f64; 4]> = (0..objects)
            .map(|_| {
                [
                    rnd() * 450.0,
                    rnd() * 280.0,
                    8.0 + rnd() * 40.0,
                    rnd() * 6.0 - 3.0,
                ]
            })
            .collect();
        for fid in 0..frames {
            let id = (sid * frames + fid) as i64;
            images.push(
                serde_json::json!({"id": id, "sid": sid, "fid": fid, "width": 512, "height": 320}),
            );
            for (o, b) in obj.iter().enumerate() {
                // Still for the first half of the sequence, then drifting.
                let x = b[0] + b[3] * fid.saturating_sub(frames / 2) as f64;
                let a = [x, b[1], b[2], b[2] * 0.8];
                anns.push(
                    serde_json::json!({"id": anns.len(), "image_id": id, "category_id": o % 3,
                    "bbox": a, "area": a[2] * a[3], "iscrowd": 0}),
                );
                boxes.push((id, (o % 3) as i64, a));
            }
        }
    }
    let gt = CocoGt::from_json_str(
        "synthetic",
        &serde_json::json!({"images": images, "annotations": anns,
            "categories": [{"id": 0, "name": "a"}, {"id": 1, "name": "b"}, {"id": 2, "name": "c"}],
            "sequences": (0..seqs).map(|s| format!("s{s}")).collect::<Vec<_>>()})
        .to_string(),
    )
    .expect("gt");
    let branch =
        |rnd: &mut dyn FnMut() -> f64, name: &str, jitter: f64, recall: f64, runtime: f64| {
            let mut dets = Vec::new();
            for &(id, c, a) in &boxes {
                if rnd() < recall {
                    let mut j = |s: f64| (rnd() - 0.5) * jitter * s;
                    dets.push(Detection {
                        image_id: id,
                        category_id: c,
                        bbox: [a[0] + j(a[2]), a[1] + j(a[3]), a[2] * (1.0 + j(1.0)), a[3]],
                        score: 0.3 + 0.7 * rnd(),
                    });
                }
            }
            for id in 0..(seqs * frames) as i64 {
                for _ in 0..90 {
                    dets.push(Detection {
                        image_id: id,
                        category_id: (rnd() * 3.0) as i64 % 3,
                        bbox: [
                            rnd() * 480.0,
                            rnd() * 300.0,
                            4.0 + rnd() * 30.0,
                            4.0 + rnd() * 30.0,
                        ],
                        score: 0.01 + 0.2 * rnd(),
                    });
                }
            }
            CachedBranch {
                name: name.into(),
                detections: DetectionCache::from_detections(&gt, &dets, name).expect("dets"),
                runtime: RuntimeModel::constant(runtime),
            }
        };
    let b = vec![
        branch(&mut rnd, "nano", 0.5, 0.6, 0.069),
        branch(&mut rnd, "tiny", 0.2, 0.8, 0.181),
    ];
    (gt, b)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (gt, branches) = if args.is_empty() {
        synthetic()
    } else {
        let gt = CocoGt::read(Path::new(&args[0])).expect("annotations");
        let branches = args[1..]
            .iter()
            .map(|a| {
                let mut p = a.splitn(3, '=');
                let (n, d, r) = (p.next(), p.next(), p.next());
                let (Some(n), Some(d), Some(r)) = (n, d, r) else {
                    panic!("expected NAME=DETS.json=SECONDS, got {a}");
                };
                CachedBranch {
                    name: n.into(),
                    detections: DetectionCache::read(&gt, Path::new(d)).expect("detections"),
                    runtime: RuntimeModel::constant(r.parse().expect("seconds")),
                }
            })
            .collect();
        (gt, branches)
    };
    let index = CocoIndex::new(&gt).expect("index");
    let sap = |r: &dyronet_data::StreamResults| {
        evaluate(&gt, &index, r, &StreamOptions::default(), "run")
            .expect("sAP")
            .stats[0]
    };
    let opts = SimOptions::default();
    for (k, b) in branches.iter().enumerate() {
        let s = simulate(&gt, &branches, &mut FixedPolicy(k), &NoFeatures, &opts).expect("sim");
        println!("fixed:{:<22} sAP {:.4}", b.name, sap(&s.results));
    }
    for continuation in [Continuation::EachBranch, Continuation::Keep] {
        for window in [1, 2, 4, 8] {
            let o = OracleOptions {
                window,
                continuation,
                ..OracleOptions::default()
            };
            let t = Instant::now();
            let r = streaming_oracle_cached(&gt, &branches, &opts, &o).expect("oracle");
            let dt = t.elapsed().as_secs_f64();
            println!(
                "streaming-oracle:{window} {:<12} sAP {:.4}  windows per branch {:?}  {} simulations  {:.3} s",
                format!("{continuation:?}"),
                sap(&r.simulation.results),
                r.stats.windows_per_branch,
                r.stats.simulations,
                dt
            );
        }
    }
}
