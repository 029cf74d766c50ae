//! Router overhead against the fastest branch, measured before and after the one-resize router
//! path in the same run (issue 15, item 6).
//!
//! `cargo run --release -p dyronet-runtime --example route_frame_overhead -- [BANK.toml] [HxW] [RUNS]`
//! (defaults: examples/bank/bank.toml, 320x512, 200). One libtorch thread; medians of
//! interleaved runs:
//! * before, as `eval dyronet` timed it: the frame's u8 → f32 copy, its resize and the forward;
//! * before, as `bench latency` and the live path ran it: both frames resized, then the forward;
//! * after: [`route_frame`] — this frame resized once, the reference's resize kept;
//! * the fastest branch's streaming forward (StreamYOLO: one backbone pass, buffer reused).

use std::path::PathBuf;
use std::time::Instant;

use dyronet_detectors::zoo::Model;
use dyronet_router::rules::route_frame;
use dyronet_router::Bank;
use tch::{Device, Tensor};

fn median(v: Vec<f64>) -> f64 {
    dyronet_stream::Timing::of(v).median_s
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let bank_file = PathBuf::from(
        args.first()
            .map_or("examples/bank/bank.toml", String::as_str),
    );
    let (h, w) = args
        .get(1)
        .and_then(|s| s.split_once('x'))
        .map_or(Ok((320, 512)), |(a, b)| {
            Ok::<_, std::num::ParseIntError>((a.parse()?, b.parse()?))
        })?;
    let runs: usize = args.get(2).map_or(Ok(200), |s| s.parse())?;
    tch::set_num_threads(1);
    let bank = Bank::load(&bank_file, Device::Cpu)?;
    let r = bank.router.as_ref().ok_or("the bank has no router")?;
    let mut rng = dyronet_data::samples::SplitMix64::new(7);
    let raw: Vec<u8> = (0..3 * h * w)
        .map(|_| (rng.next_u64() & 0xff) as u8)
        .collect();
    let to_f32 = |v: &[u8]| {
        let f: Vec<f32> = v.iter().map(|&b| f32::from(b)).collect();
        Tensor::from_slice(&f).reshape([1, 3, h as i64, w as i64])
    };
    let x = to_f32(&raw);
    let p = &x + 1.0;
    let rp = tch::no_grad(|| r.net.resize(&p));
    let mut fastest: Option<(String, Vec<f64>)> = None;
    let (mut eval_old, mut both, mut after) = (Vec::new(), Vec::new(), Vec::new());
    let mut branch_t: Vec<Vec<f64>> = vec![Vec::new(); bank.k()];
    let bufs: Vec<Option<[Tensor; 3]>> = bank
        .branches
        .iter()
        .map(|b| match &b.detector.model {
            Model::StreamYolo(m) => Some(tch::no_grad(|| m.features(&p, false).1)),
            _ => None,
        })
        .collect();
    for i in 0..runs + 10 {
        let t = Instant::now();
        let xf = to_f32(&raw);
        let _ = route_frame(&r.net, &xf, std::slice::from_ref(&rp));
        let a = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let _ = tch::no_grad(|| r.net.forward_frames(&r.net.resize(&x), &r.net.resize(&p)));
        let b = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let _ = route_frame(&r.net, &x, std::slice::from_ref(&rp));
        let c = t.elapsed().as_secs_f64();
        for (j, br) in bank.branches.iter().enumerate() {
            let t = Instant::now();
            match (&br.detector.model, &bufs[j]) {
                (Model::StreamYolo(m), Some(buf)) => {
                    let _ = tch::no_grad(|| m.forward_streaming(&x, Some(buf), false));
                }
                _ => {
                    let past: Vec<Tensor> = (0..br.detector.history())
                        .map(|_| p.shallow_clone())
                        .collect();
                    let _ = br.detector.detect(&x, &past);
                }
            }
            if i >= 10 {
                branch_t[j].push(t.elapsed().as_secs_f64());
            }
        }
        if i >= 10 {
            eval_old.push(a);
            both.push(b);
            after.push(c);
        }
    }
    for (j, t) in branch_t.into_iter().enumerate() {
        let m = median(t.clone());
        if fastest.as_ref().is_none_or(|(_, f)| m < median(f.clone())) {
            fastest = Some((bank.branches[j].name.clone(), t));
        }
    }
    // Where the router's time goes: the resize alone, the network alone.
    let rx = tch::no_grad(|| r.net.resize(&x));
    let (mut resize, mut net) = (Vec::new(), Vec::new());
    for _ in 0..runs {
        let t = Instant::now();
        let _ = tch::no_grad(|| r.net.resize(&x));
        resize.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let _ = tch::no_grad(|| r.net.forward_frames(&rx, &rp));
        net.push(t.elapsed().as_secs_f64());
    }
    let (name, ft) = fastest.ok_or("no branches")?;
    let f = median(ft);
    println!(
        "router overhead at {h}x{w}, {runs} runs, 1 thread; fastest branch {name}: {:.3} ms",
        f * 1e3
    );
    for (what, v) in [
        (
            "before (eval dyronet: u8->f32 copy + resize + forward)",
            eval_old,
        ),
        ("before (bench/live: both frames resized + forward)", both),
        ("after (route_frame: one resize + forward)", after),
    ] {
        let m = median(v);
        println!(
            "  {what:<58} {:.3} ms  {:.2} % of {name}",
            m * 1e3,
            100.0 * m / f
        );
    }
    println!(
        "  of which: resize {:.3} ms, network on 100x100 {:.3} ms",
        median(resize) * 1e3,
        median(net) * 1e3
    );
    Ok(())
}
