//! `dyronet bench latency`: per-branch latency profiles of a bank on this machine.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand};
use dyronet_detectors::postprocess::postprocess;
use dyronet_detectors::zoo::{Detector, Model};
use dyronet_router::router::{upstream_router_input, UpstreamInput};
use dyronet_router::{Bank, FrameFeed};
use serde_json::{json, Map, Value};
use tch::{Device, Kind, Tensor};

use crate::progress::Bar;
use crate::report::write_json;

const EXAMPLES: &str = "Examples:
  dyronet bench latency --bank bank.toml --size 600x960 --runs 50 --out profile.json
  dyronet stream simulate ... --runtime s=profile.json --runtime l=profile.json
  dyronet stream run --bank bank.toml --root ROOT --profile profile.json --strategy router --out r.json";

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Measure each branch of a bank on this machine: the forward pass (StreamYOLO in streaming
    /// mode: one backbone pass, the previous frame's features reused; other families offline on
    /// [t, t−1, …]), decode + NMS (tensor to host, confidence filter, class-wise NMS) and the
    /// router (its 100×100 resizes and forward; mean-diff's frame mean without router weights),
    /// each timed separately after warm-up on a fixed pseudo-random frame.
    ///
    /// The profile holds every sample and the median and 90th percentile, per branch under
    /// "branches" (the layout `dyronet stream simulate --runtime NAME=PROFILE.json` and
    /// `dyronet stream run --profile` read), plus "router", "postprocess", "device", "threads"
    /// and "size".
    #[command(after_long_help = EXAMPLES)]
    Latency(LatencyArgs),
}

#[derive(Debug, Args)]
pub struct LatencyArgs {
    /// The bank to measure.
    #[arg(long, value_name = "BANK.toml")]
    pub bank: PathBuf,
    /// Network input size HxW.
    #[arg(long, default_value = "600x960")]
    pub size: String,
    /// Timed runs per measurement.
    #[arg(long, default_value_t = 30)]
    pub runs: usize,
    /// Untimed warm-up runs before each measurement.
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// libtorch intra-op threads (1 is the fair setting on a shared machine).
    #[arg(long, default_value_t = 1)]
    pub threads: i32,
    /// Score threshold of the NMS measurement.
    #[arg(long, default_value_t = 0.01)]
    pub conf: f32,
    /// The profile to write.
    #[arg(long, value_name = "PROFILE.json")]
    pub out: PathBuf,
}

pub fn run(c: &BenchCommand) -> anyhow::Result<()> {
    match c {
        BenchCommand::Latency(a) => {
            let (h, w) = crate::detect::parse_size(&a.size)?;
            tch::set_num_threads(a.threads);
            let bank = Bank::load(&a.bank, Device::Cpu)?;
            let names: Vec<String> = bank.branches.iter().map(|b| b.name.clone()).collect();
            let dets: Vec<(&str, &Detector, (usize, usize))> = bank
                .branches
                .iter()
                .map(|b| (b.name.as_str(), &b.detector, (h, w)))
                .collect();
            let p = profile(&dets, Some(&bank), a.runs, a.warmup, a.threads, a.conf)?;
            write_json(&a.out, &p)?;
            eprintln!(
                "wrote the latency profile of {} to {}",
                names.join(", "),
                a.out.display()
            );
            Ok(())
        }
    }
}

/// Sorted-sample statistics.
pub fn stats(samples: &[f64]) -> Value {
    let mut s = samples.to_vec();
    s.sort_by(f64::total_cmp);
    let q = |p: f64| -> f64 {
        if s.is_empty() {
            return f64::NAN;
        }
        // Linear interpolation between order statistics (numpy's default percentile).
        let x = p * (s.len() - 1) as f64;
        let (i, f) = (x.floor() as usize, x - x.floor());
        let j = (i + 1).min(s.len() - 1);
        s[i] + (s[j] - s[i]) * f
    };
    json!({
        "samples_s": samples,
        "median_s": q(0.5),
        "p90_s": q(0.9),
        "mean_s": samples.iter().sum::<f64>() / samples.len().max(1) as f64,
    })
}

fn time_it(runs: usize, warmup: usize, bar: &Bar, mut f: impl FnMut()) -> Vec<f64> {
    for _ in 0..warmup {
        f();
        bar.inc(1);
    }
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            let dt = t.elapsed().as_secs_f64();
            bar.inc(1);
            dt
        })
        .collect()
}

/// Measure branches (name, detector, input size), the router of `bank` (or the mean-diff rule)
/// and decode + NMS. Progress on stderr.
pub fn profile(
    branches: &[(&str, &Detector, (usize, usize))],
    bank: Option<&Bank>,
    runs: usize,
    warmup: usize,
    threads: i32,
    conf: f32,
) -> anyhow::Result<Value> {
    anyhow::ensure!(runs >= 1, "--runs must be at least 1");
    tch::manual_seed(0);
    let mut out = Map::new();
    let mut post_all = Vec::new();
    let mut sizes = Vec::new();
    // Every call the timing makes: forward and decode + NMS per branch, then the router.
    let bar = crate::progress::bar(
        ((2 * branches.len() + 1) * (runs + warmup)) as u64,
        "bench",
        "runs",
    );
    for (name, det, (h, w)) in branches {
        bar.set_message(name.to_string());
        let (h, w) = (*h as i64, *w as i64);
        sizes.push(json!([h, w]));
        let x = Tensor::rand([1, 3, h, w], (Kind::Float, Device::Cpu)) * 255.0;
        let prev = Tensor::rand([1, 3, h, w], (Kind::Float, Device::Cpu)) * 255.0;
        let past: Vec<Tensor> = (0..det.history()).map(|_| prev.shallow_clone()).collect();
        let (fwd, mode): (Vec<f64>, &str) = match &det.model {
            Model::StreamYolo(m) => {
                let buf = tch::no_grad(|| m.features(&prev, false).1);
                let t = time_it(runs, warmup, &bar, || {
                    let _ = tch::no_grad(|| m.forward_streaming(&x, Some(&buf), false));
                });
                (t, "streaming")
            }
            _ => (
                time_it(runs, warmup, &bar, || {
                    let _ = det.detect(&x, &past);
                }),
                "offline",
            ),
        };
        let decoded = det.detect(&x, &past).get(0);
        let nc = det.spec.num_classes as usize;
        let post = time_it(runs, warmup, &bar, || {
            let pred: Vec<f32> = Vec::<f32>::try_from(decoded.flatten(0, -1)).unwrap_or_default();
            let _ = postprocess(&pred, nc, conf, 0.65, false);
        });
        let mut e = stats(&fwd);
        if let Some(m) = e.as_object_mut() {
            m.insert("mode".into(), json!(mode));
            m.insert("size".into(), json!([h, w]));
            m.insert("postprocess".into(), stats(&post));
        }
        bar.println(format!(
            "bench: {name:<24} forward ({mode}, {h}x{w}) median {:.2} ms, p90 {:.2} ms; decode+NMS median {:.2} ms",
            e["median_s"].as_f64().unwrap_or(f64::NAN) * 1e3,
            e["p90_s"].as_f64().unwrap_or(f64::NAN) * 1e3,
            stats(&post)["median_s"].as_f64().unwrap_or(f64::NAN) * 1e3
        ));
        post_all.extend(post);
        out.insert((*name).to_string(), e);
    }
    let (h, w) = branches
        .first()
        .map(|b| (b.2 .0 as i64, b.2 .1 as i64))
        .context("no branches to measure")?;
    let x = Tensor::rand([1, 3, h, w], (Kind::Float, Device::Cpu)) * 255.0;
    let p = Tensor::rand([1, 3, h, w], (Kind::Float, Device::Cpu)) * 255.0;
    bar.set_message("router");
    let router = match bank.and_then(|b| b.router.as_ref().map(|r| (b, r))) {
        Some((b, r)) => {
            let t = time_it(runs, warmup, &bar, || {
                let _ = tch::no_grad(|| match b.feed {
                    FrameFeed::Paper => r.net.forward_frames(&r.net.resize(&x), &r.net.resize(&p)),
                    FrameFeed::Upstream => r.net.forward(
                        &upstream_router_input(UpstreamInput::Tensor(&Tensor::cat(&[&x, &p], 1)))
                            .unwrap_or_else(|_| x.shallow_clone()),
                    ),
                });
            });
            let mut e = stats(&t);
            e["rule"] = json!("router");
            e
        }
        None => {
            let t = time_it(runs, warmup, &bar, || {
                let _ = (&x - &p).mean(Kind::Double).double_value(&[]);
            });
            let mut e = stats(&t);
            e["rule"] = json!("mean-diff");
            e
        }
    };
    bar.finish();
    eprintln!(
        "bench: {:<24} median {:.3} ms",
        format!("router ({})", router["rule"].as_str().unwrap_or("")),
        router["median_s"].as_f64().unwrap_or(f64::NAN) * 1e3
    );
    Ok(json!({
        "branches": out,
        "router": router,
        "postprocess": stats(&post_all),
        "device": "cpu",
        "threads": threads,
        "size": sizes.first().cloned().unwrap_or(Value::Null),
        "runs": runs,
        "warmup": warmup,
    }))
}
