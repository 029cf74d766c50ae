//! Latency profiling (SPEC §6.6): each branch's forward as the live path runs it, the StreamYOLO
//! support pass a recomputed buffer costs, decode + NMS, and the decision rules — each timed on
//! its own work after warm-up, into a [`LatencyProfile`].

use std::collections::BTreeMap;
use std::time::Instant;

use dyronet_detectors::postprocess::postprocess;
use dyronet_detectors::zoo::{Detector, Model};
use dyronet_router::rules::{mean_diff, route_frame};
use dyronet_router::{Bank, FrameFeed, RouterConfig, SpeedRouter};
use dyronet_stream::profile::{
    BranchLatency, ForwardMode, LatencyProfile, Timing, PROFILE_FORMAT, PROFILE_VERSION,
};
use tch::{nn, Device, Tensor};

use crate::RuntimeError;

/// How to measure.
#[derive(Debug, Clone, Copy)]
pub struct ProfileOptions {
    /// Timed runs per measurement.
    pub runs: usize,
    /// Untimed runs before each measurement.
    pub warmup: usize,
    /// libtorch intra-op threads (recorded; the caller sets them).
    pub threads: i32,
    /// Score threshold and NMS IoU of the decode + NMS measurement.
    pub conf: f32,
    pub nms: f64,
}

impl Default for ProfileOptions {
    fn default() -> Self {
        Self {
            runs: 50,
            warmup: 10,
            threads: 1,
            conf: 0.01,
            nms: 0.65,
        }
    }
}

/// One branch to measure.
#[derive(Debug, Clone, Copy)]
pub struct ProfiledBranch<'a> {
    pub name: &'a str,
    pub det: &'a Detector,
    pub size: (usize, usize),
}

/// Calls of `f` the profile of `branches` makes (for a progress bar): forward, decode and, for
/// StreamYOLO, the support pass per branch, then the router and the mean difference.
pub fn profile_calls(branches: &[ProfiledBranch<'_>], opts: &ProfileOptions) -> u64 {
    let per = (opts.runs + opts.warmup) as u64;
    let streamyolo = branches
        .iter()
        .filter(|b| matches!(b.det.model, Model::StreamYolo(_)))
        .count() as u64;
    per * (2 * branches.len() as u64 + streamyolo + 2)
}

/// Waits for the device's queued work: CUDA kernels run asynchronously, so a clock read without
/// it measures the launch; CPU work is synchronous.
fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// `runs` timed calls of `f` after `warmup` untimed ones, each between two synchronisations of
/// `device`.
fn time_it(
    device: Device,
    runs: usize,
    warmup: usize,
    tick: &mut dyn FnMut(),
    mut f: impl FnMut(),
) -> Timing {
    for _ in 0..warmup {
        f();
        tick();
    }
    let samples = (0..runs)
        .map(|_| {
            sync(device);
            let t = Instant::now();
            f();
            sync(device);
            let dt = t.elapsed().as_secs_f64();
            tick();
            dt
        })
        .collect();
    Timing::of(samples)
}

/// `runs` timed calls of `f` after `warmup` untimed ones, each between two synchronisations of
/// `device` (the protocol of every measurement here, SPEC §6.6).
pub fn time_calls(device: Device, runs: usize, warmup: usize, f: impl FnMut()) -> Timing {
    time_it(device, runs, warmup, &mut || {}, f)
}

/// A fixed pseudo-random frame `[1, 3, h, w]` in 0..255 on `device` (a seeded draw that does not
/// touch libtorch's global generator).
pub fn frame(h: usize, w: usize, salt: u64, device: Device) -> Tensor {
    let mut rng = dyronet_data::samples::SplitMix64::new(0x5EED ^ salt);
    let v: Vec<f32> = (0..3 * h * w)
        .map(|_| (rng.next_f64() * 255.0) as f32)
        .collect();
    Tensor::from_slice(&v)
        .reshape([1, 3, h as i64, w as i64])
        .to_device(device)
}

/// `cpu`, `cuda:0`, ...
pub fn device_label(device: Device) -> String {
    match device {
        Device::Cuda(i) => format!("cuda:{i}"),
        Device::Mps => "mps".into(),
        Device::Vulkan => "vulkan".into(),
        _ => "cpu".into(),
    }
}

/// The processor's name as a profile records it: the CPU's model name from /proc/cpuinfo (a GPU's
/// name comes from the caller, which knows how CUDA was loaded).
pub fn cpu_model_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// `f32`, `bf16`, `f16`: the dtype a detector computes in (its inference form's, see
/// `Detector::prepare_inference`).
pub fn weights_dtype(det: &Detector) -> String {
    match det.model.kind() {
        tch::Kind::BFloat16 => "bf16".into(),
        tch::Kind::Half => "f16".into(),
        tch::Kind::Double => "f64".into(),
        _ => "f32".into(),
    }
}

/// Measure `branches`, the router of `bank` (an untrained router of `router_config` when the
/// bank has no router weights: its cost does not depend on them) and the mean difference.
/// `on_progress(message)` is called once per timed or warm-up call (message: what is measured).
pub fn profile(
    branches: &[ProfiledBranch<'_>],
    bank: Option<&Bank>,
    router_config: RouterConfig,
    opts: &ProfileOptions,
    on_progress: &mut dyn FnMut(&str),
) -> Result<LatencyProfile, RuntimeError> {
    if opts.runs == 0 {
        return Err(RuntimeError::Config("runs must be at least 1".into()));
    }
    let first = branches
        .first()
        .ok_or_else(|| RuntimeError::Config("no branches to measure".into()))?;
    let (runs, warmup) = (opts.runs, opts.warmup);
    let mut out = BTreeMap::new();
    for b in branches {
        let (h, w) = b.size;
        let dev = b.det.vs.device();
        let x = frame(h, w, 1, dev);
        let prev = frame(h, w, 2, dev);
        let past: Vec<Tensor> = (0..b.det.history()).map(|_| prev.shallow_clone()).collect();
        let mut tick = || on_progress(b.name);
        let (forward, support, mode) = match &b.det.model {
            Model::StreamYolo(m) => {
                let buf = tch::no_grad(|| m.features(&prev, false).1);
                let fwd = time_it(dev, runs, warmup, &mut tick, || {
                    let _ = tch::no_grad(|| m.forward_streaming(&x, Some(&buf), false));
                });
                let sup = time_it(dev, runs, warmup, &mut tick, || {
                    let _ = tch::no_grad(|| m.features(&prev, false));
                });
                (fwd, Some(sup), ForwardMode::Streaming)
            }
            _ => (
                time_it(dev, runs, warmup, &mut tick, || {
                    let _ = b.det.detect(&x, &past);
                }),
                None,
                ForwardMode::Offline,
            ),
        };
        let decoded = b.det.detect(&x, &past).get(0);
        let nc = b.det.spec.num_classes as usize;
        // Fail here, not inside the timing, if the output cannot be brought to the host.
        let _ = Vec::<f32>::try_from(decoded.flatten(0, -1))?;
        let post = time_it(dev, runs, warmup, &mut tick, || {
            // Host copy, confidence filter, class-wise NMS: what every output pays.
            let host: Vec<f32> = Vec::<f32>::try_from(decoded.flatten(0, -1)).unwrap_or_default();
            let _ = postprocess(&host, nc, opts.conf, opts.nms, false);
        });
        out.insert(
            b.name.to_string(),
            BranchLatency {
                mode,
                size: [h, w],
                forward,
                support,
                postprocess: post,
            },
        );
    }
    let (h, w) = first.size;
    let device = first.det.vs.device();
    let x = frame(h, w, 3, device);
    let p = frame(h, w, 4, device);
    // The router as the live path runs it: the previous frame's 100×100 resize is kept, so
    // each frame costs one resize and the forward.
    let untrained;
    let (net, feed) = match bank.and_then(|b| b.router.as_ref().map(|r| (b, r))) {
        Some((b, r)) => (&r.net, b.feed),
        None => {
            let vs = nn::VarStore::new(device);
            untrained = (SpeedRouter::new(&vs.root(), router_config), vs);
            (&untrained.0, FrameFeed::Paper)
        }
    };
    let rp = tch::no_grad(|| net.resize(&p));
    // As many kept resizes as the input needs (diff-stack:N: N earlier frames).
    let refs: Vec<Tensor> = (0..net.config.input.history())
        .map(|_| rp.shallow_clone())
        .collect();
    let mut tick = || on_progress("router");
    let router = time_it(device, runs, warmup, &mut tick, || {
        let _ = tch::no_grad(|| match feed {
            FrameFeed::Paper => route_frame(net, &x, &refs).0,
            FrameFeed::Upstream => {
                let input = bank
                    .and_then(|b| b.upstream_input(&x, std::slice::from_ref(&p)).ok())
                    .unwrap_or_else(|| x.shallow_clone());
                net.forward(&input)
            }
        });
    });
    let mut tick = || on_progress("mean-diff");
    let mean_diff = time_it(device, runs, warmup, &mut tick, || {
        let _ = mean_diff(&x, &p);
    });
    Ok(LatencyProfile {
        format: PROFILE_FORMAT.into(),
        version: PROFILE_VERSION,
        device: device_label(device),
        device_name: match device {
            Device::Cpu => cpu_model_name(),
            d => device_label(d),
        },
        dtype: weights_dtype(first.det),
        layout: if first.det.inference.channels_last {
            "channels-last".into()
        } else {
            "contiguous".into()
        },
        batch: 1,
        synchronized: device.is_cuda(),
        threads: opts.threads,
        size: [h, w],
        runs,
        warmup,
        branches: out,
        router,
        mean_diff,
        derived: None,
    })
}
