//! Speed of the paired bootstrap on a realistic size: a generated stream of `--frames` frames
//! (sequences of 120), ~10 GT boxes and 100 detections per frame over 8 classes, `--strategies`
//! strategies (default 2) accumulated on the same replicates, 2 s clips at 30 FPS,
//! `--replicates` replicates (default 2000).
//!
//! ```text
//! RAYON_NUM_THREADS=2 cargo run --release -p dyronet-eval --example bootstrap_speed -- \
//!     [--frames 480] [--replicates 2000] [--repeat 3] [--strategies 2]
//! ```
//!
//! Prints one JSON line: the sizes, the per-image evaluation time of all strategies, the median
//! and minimum wall time of the bootstrap over `--repeat` runs, and the first two strategies' AP
//! difference with its interval.

use std::time::Instant;

use dyronet_data::samples::SplitMix64;
use dyronet_data::{Annotation, Category, CocoGt, Detection, Image};
use dyronet_eval::bootstrap::{clip_frames, BootstrapOptions, Clips, Replicates};
use dyronet_eval::{CocoIndex, DetArea};

const CLASSES: u64 = 8;

fn generate(frames: usize, strategies: usize, seed: u64) -> (CocoGt, Vec<Vec<Detection>>) {
    // The GT from one stream, the detections from another: the same GT for any strategy count.
    let mut r = SplitMix64::new(seed);
    let mut rd = SplitMix64::new(seed ^ 0x00DE_7EC7);
    let per_seq = 120;
    let n_seq = frames.div_ceil(per_seq);
    let mut images = Vec::new();
    let mut anns = Vec::new();
    let mut runs: Vec<Vec<Detection>> = vec![Vec::new(); strategies];
    for i in 0..frames {
        let id = i as i64;
        images.push(Image {
            id,
            width: Some(1920.0),
            height: Some(1200.0),
            file_name: None,
            sid: Some((i / per_seq) as i64),
            fid: Some((i % per_seq) as i64),
            name: None,
            extra: Default::default(),
        });
        let mut boxes = Vec::new();
        for _ in 0..5 + r.below(11) {
            let (w, h) = (8.0 + r.next_f64() * 250.0, 8.0 + r.next_f64() * 200.0);
            let (x, y) = (r.next_f64() * (1920.0 - w), r.next_f64() * (1200.0 - h));
            let c = 1 + r.below(CLASSES) as i64;
            anns.push(Annotation {
                id: anns.len() as i64 + 1,
                image_id: id,
                category_id: c,
                bbox: [x, y, w, h],
                area: Some(w * h),
                iscrowd: false,
                ignore: None,
                track: None,
            });
            boxes.push((c, [x, y, w, h]));
        }
        // 100 detections per frame and strategy: a jittered copy of most GT boxes (each strategy
        // misses more and jitters more than the one before), the rest random boxes with lower
        // scores.
        for (s, out) in runs.iter_mut().enumerate() {
            let (miss, jit) = (5u64.saturating_sub(s as u64).max(2), 0.08 + 0.02 * s as f64);
            let mut n = 0;
            for &(c, g) in &boxes {
                if rd.below(miss) == 0 {
                    continue;
                }
                let j = |r: &mut SplitMix64, s: f64| (r.next_f64() - 0.5) * 2.0 * jit * s;
                out.push(Detection {
                    image_id: id,
                    category_id: c,
                    bbox: [
                        g[0] + j(&mut rd, g[2]),
                        g[1] + j(&mut rd, g[3]),
                        g[2] * (1.0 + j(&mut rd, 1.0)),
                        g[3] * (1.0 + j(&mut rd, 1.0)),
                    ],
                    score: 0.3 + 0.7 * rd.next_f64(),
                });
                n += 1;
            }
            for _ in n..100 {
                let (w, h) = (8.0 + rd.next_f64() * 250.0, 8.0 + rd.next_f64() * 200.0);
                out.push(Detection {
                    image_id: id,
                    category_id: 1 + rd.below(CLASSES) as i64,
                    bbox: [
                        rd.next_f64() * (1920.0 - w),
                        rd.next_f64() * (1200.0 - h),
                        w,
                        h,
                    ],
                    score: 0.6 * rd.next_f64(),
                });
            }
        }
    }
    let gt = CocoGt {
        images,
        annotations: anns,
        categories: (1..=CLASSES as i64)
            .map(|id| Category {
                id,
                name: format!("c{id}"),
            })
            .collect(),
        sequences: Some((0..n_seq).map(|s| format!("seq{s}")).collect()),
        seq_dirs: None,
    };
    (gt, runs)
}

fn main() {
    let mut frames = 480usize;
    let mut replicates = 2000usize;
    let mut repeat = 3usize;
    let mut strategies = 2usize;
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let v = it.next().and_then(|v| v.parse::<usize>().ok());
        match (a.as_str(), v) {
            ("--frames", Some(v)) => frames = v,
            ("--replicates", Some(v)) => replicates = v,
            ("--repeat", Some(v)) => repeat = v.max(1),
            ("--strategies", Some(v)) => strategies = v.max(2),
            _ => {
                eprintln!(
                    "usage: bootstrap_speed [--frames N] [--replicates N] [--repeat N] [--strategies K]"
                );
                std::process::exit(2);
            }
        }
    }
    let (gt, runs) = generate(frames, strategies, 1);
    let index = CocoIndex::new(&gt).expect("index");
    let t0 = Instant::now();
    let evals: Vec<_> = runs
        .iter()
        .map(|d| index.evaluate_images(d, DetArea::F64))
        .collect();
    let per_image_s = t0.elapsed().as_secs_f64();
    let refs: Vec<_> = evals.iter().collect();
    let clips =
        Clips::from_sequences(&gt, &index, clip_frames(2.0, 30.0).expect("clip")).expect("clips");
    let opts = BootstrapOptions {
        replicates,
        seed: 0,
        ..BootstrapOptions::default()
    };
    let mut times = Vec::new();
    let mut diff = None;
    for _ in 0..repeat {
        let t = Instant::now();
        let r = Replicates::compute(&refs, &clips, &opts).expect("bootstrap");
        times.push(t.elapsed().as_secs_f64());
        diff = Some(r.difference(0, 1));
    }
    times.sort_by(f64::total_cmp);
    let d = diff.expect("one run");
    let ap = d.get("AP").expect("AP");
    println!(
        "{{\"frames\": {frames}, \"gt\": {}, \"dets_per_strategy\": {}, \"strategies\": {strategies}, \"classes\": {CLASSES}, \"clips\": {}, \"replicates\": {replicates}, \"threads\": {}, \"per_image_eval_s\": {per_image_s:.3}, \"bootstrap_s_median\": {:.3}, \"bootstrap_s_min\": {:.3}, \"ap_diff\": [{:.4}, {:.4}, {:.4}]}}",
        gt.annotations.len(),
        runs[0].len(),
        clips.len(),
        rayon::current_num_threads(),
        times[times.len() / 2],
        times[0],
        ap.estimate.unwrap_or(f64::NAN),
        ap.lo.unwrap_or(f64::NAN),
        ap.hi.unwrap_or(f64::NAN),
    );
}
