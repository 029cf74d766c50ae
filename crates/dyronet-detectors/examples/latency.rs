//! Forward latency on CPU at batch 1 (weights do not change the cost, so the models are built with
//! their default initialisation): StreamYOLO S offline and streaming, LongShortNet S, YOLOX S,
//! DAMO-StreamNet S (two-branch and fused RepConv, with a per-stage breakdown).
//!
//! ```text
//! . .venv-torch/env.sh && cargo run --release -p dyronet-detectors --example latency -- [--size 600x960] [--runs 10] [--threads 2]
//! ```
//! Prints median and minimum ms per configuration (libtorch intra-op threads set explicitly).

use std::time::Instant;

use dyronet_detectors::damo::{DamoConfig, DamoStreamNet};
use dyronet_detectors::longshort::{LongShortConfig, LongShortNet};
use dyronet_detectors::streamyolo::StreamYolo;
use dyronet_detectors::yolox::Yolox;
use dyronet_detectors::Scale;
use tch::{nn, Device, Kind, Tensor};

static WARMUP: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(3);

fn time(runs: usize, mut f: impl FnMut()) -> (f64, f64) {
    for _ in 0..WARMUP.load(std::sync::atomic::Ordering::Relaxed) {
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
    WARMUP.store(
        arg("--warmup", "3").parse().unwrap_or(3),
        std::sync::atomic::Ordering::Relaxed,
    );
    // --only damo,yolox: run only the models whose name starts with one of these.
    let only = arg("--only", "");
    let want = |name: &str| only.is_empty() || only.split(',').any(|p| name.starts_with(p));
    tch::set_num_threads(threads);
    let x3 = Tensor::rand([1, 3, h, w], (Kind::Float, Device::Cpu)) * 255.0;
    let x6 = Tensor::cat(&[x3.shallow_clone(), x3.shallow_clone()], 1);
    let x9 = Tensor::cat(
        &[x3.shallow_clone(), x3.shallow_clone(), x3.shallow_clone()],
        1,
    );
    println!("CPU, batch 1, {h}x{w}, {threads} thread(s), median / min of {runs} runs (ms)");
    if want("streamyolo") {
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
    }
    if want("longshortnet") {
        let vs = nn::VarStore::new(Device::Cpu);
        let ls = LongShortNet::new(
            &vs.root(),
            Scale::S,
            8,
            LongShortConfig::preset("s").expect("preset"),
        );
        let (m, n) = time(runs, || drop(tch::no_grad(|| ls.forward(&x3, &x9, false))));
        println!("longshortnet-s offline (4 passes)         {m:8.1} {n:8.1}");
    }
    if want("yolox") {
        let vs = nn::VarStore::new(Device::Cpu);
        let yx = Yolox::new(&vs.root(), Scale::S, 8);
        let (m, n) = time(runs, || drop(tch::no_grad(|| yx.forward_all(&x3, false))));
        println!("yolox-s                                    {m:8.1} {n:8.1}");
    }
    if !want("damo") {
        return;
    }
    let vs = nn::VarStore::new(Device::Cpu);
    let (s, cfg) = DamoConfig::preset("s").expect("preset");
    let mut dm = DamoStreamNet::new(&vs.root(), s, 8, cfg);
    let (m, n) = time(runs, || drop(tch::no_grad(|| dm.forward(&x3, &x9, false))));
    println!("damo-s offline (4 passes)                 {m:8.1} {n:8.1}");
    damo_stages(&dm, &x3, runs);
    dm.fuse_repconv();
    let (m, n) = time(runs, || drop(tch::no_grad(|| dm.forward(&x3, &x9, false))));
    println!("damo-s fused (RepConv fused, 4 passes)    {m:8.1} {n:8.1}");
}

/// Where DAMO-StreamNet's time goes, per backbone-neck pass and for fusion + head (median ms),
/// and the 15 deformable convolutions of one pass timed alone (offset conv + sampling + matmul)
/// on the shapes a traced pass records.
fn damo_stages(dm: &DamoStreamNet, x3: &Tensor, runs: usize) {
    let d = tch::no_grad(|| dm.darknet.forward_t(x3, false));
    let (darknet, _) = time(runs, || {
        drop(tch::no_grad(|| dm.darknet.forward_t(x3, false)))
    });
    let (neck, _) = time(runs, || {
        drop(tch::no_grad(|| dm.neck.forward_t(&d, false, None)))
    });
    let feats = tch::no_grad(|| dm.features(x3, false));
    let frames = || -> Vec<[Tensor; 3]> {
        (0..4)
            .map(|_| std::array::from_fn(|l| feats[l].shallow_clone()))
            .collect()
    };
    let (head, _) = time(runs, || {
        drop(tch::no_grad(|| dm.fuse_and_head(frames(), false)))
    });
    let mut trace = Vec::new();
    tch::no_grad(|| drop(dm.neck.forward_t(&d, false, Some(&mut trace))));
    let opts = (Kind::Float, Device::Cpu);
    let layers: Vec<(Tensor, Tensor, Tensor)> = trace
        .iter()
        .map(|(_, [x, _, out])| {
            let hid = x.size()[1];
            (
                x.shallow_clone(),
                Tensor::randn([18, hid, 3, 3], opts) * 0.01,
                Tensor::randn([out.size()[1], hid, 3, 3], opts),
            )
        })
        .collect();
    let g = dyronet_nn::dcn::DeformGeometry::default();
    let (dcn, _) = time(runs, || {
        tch::no_grad(|| {
            for (x, ow, w) in &layers {
                let off = x.conv2d(ow, None::<Tensor>, [1], [1], [1], 1);
                drop(dyronet_nn::dcn::deform_conv2d(x, &off, w, g));
            }
        })
    });
    println!(
        "  damo-s stages (median ms): darknet {darknet:.1} and neck {neck:.1} per frame (x4), \
         fusion+head {head:.1}; the neck's {} DCNs alone {dcn:.1} per frame",
        layers.len()
    );
}
