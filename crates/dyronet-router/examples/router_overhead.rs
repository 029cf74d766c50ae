//! Router overhead: the speed router's forward as the dispatcher runs it (resize I_t to 100×100,
//! ΔI at 100×100 against the kept R(I_{t−1}), conv, pool, linear, softmax, argmax) against the
//! forward of StreamYOLO branches at the detector input size, on this machine. The upstream order
//! (full-size ΔI, then resize) is timed too.
//!
//! ```text
//! cargo run --release -p dyronet-router --example router_overhead -- [H W] [runs] [threads]
//! ```
//! Prints median and minimum wall times over `runs` (default 7) after 2 warm-up runs; weights are
//! random (timing does not depend on them). Branches: StreamYOLO at YOLOX-Nano (depthwise), Tiny
//! and S, in the offline form (frames t and t−1 through the backbone) and the streaming form
//! (frame t only, buffered t−1 features).

use std::time::Instant;

use dyronet_detectors::zoo::{Detector, Family, Model, ModelSpec};
use dyronet_detectors::Scale;
use dyronet_router::{RouterConfig, SpeedRouter};
use tch::{nn, Device, Kind, Tensor};

fn time(runs: usize, mut f: impl FnMut()) -> (f64, f64) {
    for _ in 0..2 {
        f();
    }
    let mut v: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0])
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let num = |i: usize, d: i64| args.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (h, w) = (num(0, 600), num(1, 960));
    let runs = num(2, 7) as usize;
    let threads = num(3, 1);
    tch::set_num_threads(threads as i32);
    let _guard = tch::no_grad_guard();
    let opts = (Kind::Float, Device::Cpu);
    let cur = Tensor::rand([1, 3, h, w], opts) * 255.0;
    let prev = Tensor::rand([1, 3, h, w], opts) * 255.0;

    let vs = nn::VarStore::new(Device::Cpu);
    let router = SpeedRouter::new(&vs.root(), RouterConfig::new(2));
    // Per frame the dispatcher resizes only I_t (R(I_{t−1}) is kept from the previous frame).
    let prev_resized = router.resize(&prev);
    let (r_med, r_min) = time(runs * 5, || {
        let o = router.forward_frames(&router.resize(&cur), &prev_resized);
        let _ = o.argmax();
    });
    let (u_med, u_min) = time(runs * 5, || {
        let o = router.forward(&router.input(&cur, &prev));
        let _ = o.argmax();
    });
    println!(
        "input {h}x{w}, {threads} thread(s), {runs} runs (router {} runs)",
        runs * 5
    );
    let diff = &cur - &prev;
    let resized = router.resize(&diff);
    let parts = [
        (
            "  ΔI = I_t − I_{t−1}",
            time(runs * 5, || drop(&cur - &prev)),
        ),
        (
            "  resize ΔI to 100×100",
            time(runs * 5, || drop(router.resize(&diff))),
        ),
        (
            "  resize I_t only",
            time(runs * 5, || drop(router.resize(&cur))),
        ),
        (
            "  conv + pool + linear",
            time(runs * 5, || drop(router.forward(&resized))),
        ),
        (
            "  forward(ΔI) full-res",
            time(runs * 5, || drop(router.forward(&diff))),
        ),
    ];
    for (what, (med, min)) in parts {
        println!("{what:<26} median {med:.3} ms, min {min:.3} ms");
    }
    println!("router as dispatched (resize I_t, ΔI at 100×100, conv, pool, linear, softmax, argmax): median {r_med:.3} ms, min {r_min:.3} ms");
    println!("router in upstream order (full-size ΔI, then resize): median {u_med:.3} ms, min {u_min:.3} ms");
    println!(
        "{:<22} {:>12} {:>10} {:>16} {:>16}",
        "branch", "median ms", "min ms", "router/median", "router/min"
    );
    for (name, scale) in [
        ("nano", Scale::NANO),
        ("tiny", Scale::TINY),
        ("s", Scale::S),
    ] {
        let spec = ModelSpec {
            family: Family::StreamYolo,
            scale,
            num_classes: 8,
            longshort: None,
            neck: None,
        };
        let det = match Detector::build(&spec, Device::Cpu) {
            Ok(d) => d,
            Err(e) => {
                eprintln!("{name}: {e}");
                continue;
            }
        };
        let Model::StreamYolo(m) = &det.model else {
            continue;
        };
        let buffer = m.features(&prev, false).1;
        for (form, offline) in [("streaming", false), ("offline", true)] {
            let (med, min) = time(runs, || {
                if offline {
                    let _ = det.detect(&cur, &[prev.shallow_clone()]);
                } else {
                    let _ = m.forward_streaming(&cur, Some(&buffer), false);
                }
            });
            println!(
                "{:<22} {med:>12.2} {min:>10.2} {:>15.2}% {:>15.2}%",
                format!("streamyolo-{name} {form}"),
                100.0 * r_med / med,
                100.0 * r_min / min
            );
        }
    }
}
