//! What libtorch's CPU kernels do in each precision: one 3×3 conv 64→64 at 152×240 (batch 1),
//! median of N runs, 1 thread, f32 / bf16 / f16 side by side in one run.
//!
//! `cargo run --release -p dyronet-nn --example precision_probe -- [RUNS]`

use std::time::Instant;

use dyronet_nn::seeded::Seeded;
use tch::{Kind, Tensor};

fn main() {
    let runs: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    tch::set_num_threads(1);
    let mut rng = Seeded::new(1);
    let x = rng.randn(&[1, 64, 152, 240], Kind::Float);
    let w = rng.randn(&[64, 64, 3, 3], Kind::Float) * 0.05;
    let reference = x.conv2d(&w, None::<&Tensor>, [1], [1], [1], 1);
    println!("cpu bf16: {}", dyronet_nn::precision::cpu_bf16().describe());
    for kind in [Kind::Float, Kind::BFloat16, Kind::Half] {
        let (xk, wk) = (x.to_kind(kind), w.to_kind(kind));
        let y = tch::no_grad(|| xk.conv2d(&wk, None::<&Tensor>, [1], [1], [1], 1));
        let err = (y.to_kind(Kind::Float) - &reference)
            .abs()
            .max()
            .double_value(&[]);
        let mut ts: Vec<f64> = (0..runs)
            .map(|_| {
                let t = Instant::now();
                let _ = tch::no_grad(|| xk.conv2d(&wk, None::<&Tensor>, [1], [1], [1], 1));
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        ts.sort_by(f64::total_cmp);
        println!(
            "conv3x3 64->64 @152x240 {kind:?}: median {:.2} ms, min {:.2} ms, max abs err vs f32 {err:.2e}",
            ts[ts.len() / 2],
            ts[0]
        );
    }
}
