//! Forward latency on CPU at batch 1 (weights do not change the cost, so the models are built with
//! their default initialisation): StreamYOLO S offline and streaming, LongShortNet S, YOLOX S.
//!
//! ```text
//! . .venv-torch/env.sh && cargo run --release -p dyronet-detectors --example latency -- [--size 600x960] [--runs 10] [--threads 2]
//! ```
//! Prints median and minimum ms per configuration (libtorch intra-op threads set explicitly).

use std::time::Instant;

use dyronet_detectors::longshort::{LongShortConfig, LongShortNet};
use dyronet_detectors::streamyolo::StreamYolo;
use dyronet_detectors::yolox::Yolox;
use dyronet_detectors::Scale;
use tch::{nn, Device, Kind, Tensor};

fn time(runs: usize, mut f: impl FnMut()) -> (f64, f64) {
    for _ in 0..3 {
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
    let args: Vec<String> = std::env::args().collect();
    let arg = |k: &str, d: &str| {
        args.iter()
            .position(|a| a == k)
            .and_then(|i| args.get(i + 1))
            .cloned()
            .unwrap_or_else(|| d.to_string())
    };
    let size = arg("--size", "600x960");
    let (h, w) = size
        .split_once('x')
        .map(|(a, b)| {
            (
                a.parse::<i64>().unwrap_or(600),
                b.parse::<i64>().unwrap_or(960),
            )
        })
        .unwrap_or((600, 960));
    let runs: usize = arg("--runs", "10").parse().unwrap_or(10);
    let threads: i32 = arg("--threads", "2").parse().unwrap_or(2);
    tch::set_num_threads(threads);
    let x3 = Tensor::rand([1, 3, h, w], (Kind::Float, Device::Cpu)) * 255.0;
    let x6 = Tensor::cat(&[x3.shallow_clone(), x3.shallow_clone()], 1);
    let x9 = Tensor::cat(
        &[x3.shallow_clone(), x3.shallow_clone(), x3.shallow_clone()],
        1,
    );
    println!("CPU, batch 1, {h}x{w}, {threads} thread(s), median / min of {runs} runs (ms)");
    for (name, scale) in [("s", Scale::S), ("m", Scale::M), ("l", Scale::L)] {
        let vs = nn::VarStore::new(Device::Cpu);
        let sy = StreamYolo::new(&vs.root(), scale, 8);
        let (m, n) = time(runs, || {
            drop(tch::no_grad(|| sy.forward_offline(&x6, false)))
        });
        println!("streamyolo-{name} offline (2 backbone passes)  {m:8.1} {n:8.1}");
        let buf = tch::no_grad(|| sy.forward_streaming(&x3, None, false)).pan_t;
        let (m, n) = time(runs, || {
            drop(tch::no_grad(|| {
                sy.forward_streaming(&x3, Some(&buf), false)
            }))
        });
        println!("streamyolo-{name} streaming (1 pass + buffer)  {m:8.1} {n:8.1}");
    }
    let vs = nn::VarStore::new(Device::Cpu);
    let ls = LongShortNet::new(
        &vs.root(),
        Scale::S,
        8,
        LongShortConfig::preset("s").expect("preset"),
    );
    let (m, n) = time(runs, || drop(tch::no_grad(|| ls.forward(&x3, &x9, false))));
    println!("longshortnet-s offline (4 passes)         {m:8.1} {n:8.1}");
    let vs = nn::VarStore::new(Device::Cpu);
    let yx = Yolox::new(&vs.root(), Scale::S, 8);
    let (m, n) = time(runs, || drop(tch::no_grad(|| yx.forward_all(&x3, false))));
    println!("yolox-s                                    {m:8.1} {n:8.1}");
}
