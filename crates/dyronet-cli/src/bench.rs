//! `dyronet bench latency`: per-branch latency profiles of a bank on this machine;
//! `dyronet bench derive`: the simulated clock's named profiles derived from one.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use dyronet_router::Bank;
use dyronet_runtime::profiler::{profile_calls, ProfileOptions, ProfiledBranch};
use dyronet_stream::{LatencyProfile, Preset};
use tch::{Device, Tensor};

const EXAMPLES: &str = "Examples:
  dyronet bench latency --bank bank.toml --size 600x960 --runs 50 --out profile.json
  dyronet stream simulate ... --runtime s=profile.json --runtime l=profile.json
  dyronet stream run --bank bank.toml --root ROOT --profile profile.json --strategy router --out r.json";

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Measure each branch of a bank on this machine as the live path runs it (SPEC §6.6): the
    /// forward (StreamYOLO in streaming mode: one backbone pass, the previous frame's features
    /// reused; other families offline on [t, t−1, …]), for StreamYOLO the support pass that
    /// recomputing a stale buffer costs (backbone + neck on one frame), decode + NMS (tensor to
    /// host, confidence filter, class-wise NMS), the router (one 100×100 resize, the previous
    /// frame's kept, and the forward; an untrained router of the same shape when the bank has
    /// no router weights) and the mean-difference rule — each timed on its own work after
    /// warm-up, on fixed pseudo-random frames.
    ///
    /// On a GPU every timed call sits between two device synchronisations (CUDA kernels run
    /// asynchronously: without them the clock would time the launch); CPU work is synchronous.
    ///
    /// The profile (format "dyronet-latency-profile", version 2) holds every sample with its
    /// median, 90th percentile and mean: per branch under "branches" (mode, size, forward,
    /// support, postprocess), then "router", "mean_diff", "device", "device_name" (the CPU's
    /// model or the GPU's name), "dtype", "batch", "synchronized", "threads", "size", "runs"
    /// and "warmup". `dyronet stream run --profile` and `dyronet stream simulate --runtime
    /// NAME=PROFILE.json` read it (version 1 files too, as CPU f32 batch-1 profiles); unknown
    /// or missing fields are errors.
    #[command(after_long_help = EXAMPLES)]
    Latency(LatencyArgs),
    /// Derive a profile of the simulated clock from a measured one: the branches' per-frame costs
    /// (forward median + decode median) moved to a named range, every sample of a branch
    /// multiplied by one factor (the measured spread kept), the router and the mean-difference
    /// rule by the fastest branch's factor. The result names itself ("derived": preset, source,
    /// factors) and every report that uses it says so.
    ///
    /// Presets: paper-gpu = 21.3 .. 29.3 ms (the paper's RTX 3090 range: every branch inside one
    /// 33.3 ms frame); edge = 25 .. 50 ms (the fastest branch fits one frame, the slowest does
    /// not). --fastest-ms / --slowest-ms give any other range (named "custom").
    #[command(after_long_help = DERIVE_EXAMPLES)]
    Derive(DeriveArgs),
    /// The forward latency of fresh (random-weight) StreamYOLO models at batch 1, offline (two
    /// backbone passes on [t, t−1]) and streaming (one pass, the previous frame's features
    /// reused): the numbers to set beside PyTorch eager on the same device
    /// (`bench/pt_models.py streamyolo`, `scripts/gpu-check.sh`). No checkpoint is needed: the
    /// weights do not change the cost. Same protocol as `bench latency` (warm-up, then each
    /// timed call between two device synchronisations); prints one line per model and mode and
    /// writes {"models": {"streamyolo-s streaming": {"median_ms", "min_ms", "runs"}, ...},
    /// "device", "device_name", "dtype", "size", "threads"} with --out.
    #[command(after_long_help = FORWARD_EXAMPLES)]
    Forward(ForwardArgs),
}

const FORWARD_EXAMPLES: &str = "Examples:
  dyronet bench forward --size 600x960 --out forward.json
  dyronet bench forward --models streamyolo-s --device cuda --precision f16 --runs 100 --out s_f16.json";

#[derive(Debug, Args)]
pub struct ForwardArgs {
    /// Comma-separated: streamyolo-s, streamyolo-m, streamyolo-l (or any family-scale the zoo
    /// builds with a StreamYOLO family).
    #[arg(long, default_value = "streamyolo-s,streamyolo-m,streamyolo-l")]
    pub models: String,
    #[command(flatten)]
    pub timing: TimingArgs,
    /// Also write the measurements as JSON.
    #[arg(long, value_name = "OUT.json")]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub device: crate::device::DeviceArg,
    #[command(flatten)]
    pub precision: crate::precision::PrecisionArgs,
}

/// `bench forward`.
fn forward(a: &ForwardArgs) -> anyhow::Result<()> {
    use dyronet_detectors::zoo::{Detector, Family, Model, ModelSpec};
    use dyronet_runtime::profiler::{cpu_model_name, frame, time_calls, weights_dtype};
    let device = a.device.resolve()?;
    tch::set_num_threads(a.timing.threads);
    let (h, w) = crate::detect::parse_size(&a.timing.size)?;
    anyhow::ensure!(a.timing.runs > 0, "--runs must be at least 1");
    let inf = a.precision.inference();
    let x = frame(h, w, 1, device);
    let x6 = Tensor::cat(&[x.shallow_clone(), frame(h, w, 2, device)], 1);
    let mut models = serde_json::Map::new();
    let mut dtype = String::from("f32");
    for name in a.models.split(',').map(str::trim).filter(|n| !n.is_empty()) {
        let (family, scale) = name.split_once('-').with_context(|| {
            format!("--models {name}: expected FAMILY-SCALE, e.g. streamyolo-s")
        })?;
        let spec = ModelSpec::new(family, scale, 8)?;
        anyhow::ensure!(
            spec.family == Family::StreamYolo,
            "--models {name}: bench forward times StreamYOLO's offline and streaming forwards"
        );
        let mut det = Detector::build(&spec, device)?;
        det.prepare_inference(inf)
            .map_err(|e| anyhow::anyhow!("--precision {}: {e}", a.precision.precision))?;
        dtype = weights_dtype(&det);
        let Model::StreamYolo(m) = &det.model else {
            anyhow::bail!("{name}: not a StreamYOLO model");
        };
        let buf = tch::no_grad(|| m.features(&x, false).1);
        let rows = [
            (
                "offline",
                time_calls(device, a.timing.runs, a.timing.warmup, || {
                    let _ = tch::no_grad(|| m.forward_offline(&x6, false));
                }),
            ),
            (
                "streaming",
                time_calls(device, a.timing.runs, a.timing.warmup, || {
                    let _ = tch::no_grad(|| m.forward_streaming(&x, Some(&buf), false));
                }),
            ),
        ];
        for (mode, t) in rows {
            let min = t.samples_s.iter().copied().fold(f64::INFINITY, f64::min);
            println!(
                "{name} {mode:<9} median {:8.2} ms  min {:8.2} ms  ({} runs, {dtype}, {})",
                t.median_s * 1e3,
                min * 1e3,
                a.timing.runs,
                dyronet_device::device_name(device)
            );
            models.insert(
                format!("{name} {mode}"),
                serde_json::json!({"median_ms": t.median_s * 1e3, "min_ms": min * 1e3, "runs": a.timing.runs}),
            );
        }
    }
    if let Some(out) = &a.out {
        let v = serde_json::json!({
            "models": models,
            "device": dyronet_device::device_name(device),
            "device_name": gpu_name(device).unwrap_or_else(cpu_model_name),
            "dtype": dtype,
            "size": [h, w],
            "threads": a.timing.threads,
            "warmup": a.timing.warmup,
        });
        std::fs::write(out, serde_json::to_string_pretty(&v)? + "\n")
            .with_context(|| format!("{}", out.display()))?;
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}

const DERIVE_EXAMPLES: &str = "Examples:
  dyronet bench latency --bank bank.toml --size 320x512 --out measured.json
  dyronet bench derive --profile measured.json --preset edge --out edge.json
  dyronet bench derive --profile measured.json --fastest-ms 15 --slowest-ms 40 --out custom.json
  dyronet stream run --bank bank.toml --root ROOT --profile edge.json --strategy router --out r.json";

#[derive(Debug, Args)]
pub struct DeriveArgs {
    /// The measured profile (`dyronet bench latency`).
    #[arg(long, value_name = "PROFILE.json")]
    pub profile: PathBuf,
    /// paper-gpu or edge (or measured: a copy).
    #[arg(long, value_name = "NAME", required_unless_present_all = ["fastest_ms", "slowest_ms"])]
    pub preset: Option<String>,
    /// The fastest branch's per-frame cost, ms (with --slowest-ms, instead of --preset).
    #[arg(
        long,
        value_name = "MS",
        requires = "slowest_ms",
        conflicts_with = "preset"
    )]
    pub fastest_ms: Option<f64>,
    /// The slowest branch's per-frame cost, ms.
    #[arg(long, value_name = "MS", requires = "fastest_ms")]
    pub slowest_ms: Option<f64>,
    /// The profile to write.
    #[arg(long, value_name = "OUT.json")]
    pub out: PathBuf,
}

/// A `--latency-profile`-style argument: a preset name applied to `measured`, or a profile file.
pub fn preset_or_file(arg: &str, measured: &LatencyProfile) -> anyhow::Result<LatencyProfile> {
    if let Some(p) = Preset::parse(arg) {
        return Ok(measured.preset(p)?);
    }
    let path = std::path::Path::new(arg);
    anyhow::ensure!(
        path.is_file(),
        "latency profile \"{arg}\": neither a preset ({}) nor a file",
        Preset::ALL.map(Preset::name).join(", ")
    );
    Ok(LatencyProfile::read(path)?)
}

/// How a benchmark times (SPEC §6.6), shared by `bench latency` and `bench forward`.
#[derive(Debug, Args)]
pub struct TimingArgs {
    /// Network input size HxW.
    #[arg(long, default_value = "600x960")]
    pub size: String,
    /// Timed runs per measurement (SPEC §6.6: at least 50).
    #[arg(long, default_value_t = 50)]
    pub runs: usize,
    /// Untimed warm-up runs before each measurement (SPEC §6.6: 10).
    #[arg(long, default_value_t = 10)]
    pub warmup: usize,
    /// libtorch intra-op threads (1 is the fair setting on a shared machine).
    #[arg(long, default_value_t = 1)]
    pub threads: i32,
}

#[derive(Debug, Args)]
pub struct LatencyArgs {
    /// The bank to measure.
    #[arg(long, value_name = "BANK.toml")]
    pub bank: PathBuf,
    #[command(flatten)]
    pub timing: TimingArgs,
    /// Score threshold of the NMS measurement.
    #[arg(long, default_value_t = 0.01)]
    pub conf: f32,
    /// The profile to write.
    #[arg(long, value_name = "PROFILE.json")]
    pub out: PathBuf,
    #[command(flatten)]
    pub device: crate::device::DeviceArg,
    #[command(flatten)]
    pub precision: crate::precision::PrecisionArgs,
}

pub fn run(c: &BenchCommand) -> anyhow::Result<()> {
    match c {
        BenchCommand::Forward(a) => forward(a),
        BenchCommand::Latency(a) => {
            let (h, w) = crate::detect::parse_size(&a.timing.size)?;
            tch::set_num_threads(a.timing.threads);
            let bank = a.device.load_bank(&a.bank)?;
            let bank = a.precision.prepare_bank(bank)?;
            let branches: Vec<ProfiledBranch<'_>> = bank
                .branches
                .iter()
                .map(|b| ProfiledBranch {
                    name: &b.name,
                    det: &b.detector,
                    size: (h, w),
                })
                .collect();
            let opts = ProfileOptions {
                runs: a.timing.runs,
                warmup: a.timing.warmup,
                threads: a.timing.threads,
                conf: a.conf,
                ..ProfileOptions::default()
            };
            let mut p = measure(&branches, &bank, &opts, "bench")?;
            if let Some(name) = gpu_name(bank.home_device()) {
                p.device_name = name;
            }
            std::fs::write(&a.out, p.to_json())
                .map_err(|e| anyhow::anyhow!("{}: {e}", a.out.display()))?;
            let names: Vec<&str> = branches.iter().map(|b| b.name).collect();
            eprintln!(
                "wrote the latency profile of {} to {}",
                names.join(", "),
                a.out.display()
            );
            Ok(())
        }
        BenchCommand::Derive(a) => {
            let m = LatencyProfile::read(&a.profile)?;
            let p = match (&a.preset, a.fastest_ms, a.slowest_ms) {
                (Some(name), _, _) => {
                    let pr = Preset::parse(name).ok_or_else(|| {
                        anyhow::anyhow!(
                            "--preset {name}: expected one of {}",
                            Preset::ALL.map(Preset::name).join(", ")
                        )
                    })?;
                    m.preset(pr)?
                }
                (None, Some(f), Some(s)) => m.derive("custom", f / 1e3, s / 1e3)?,
                _ => anyhow::bail!("give --preset NAME, or --fastest-ms and --slowest-ms"),
            };
            std::fs::write(&a.out, p.to_json())
                .map_err(|e| anyhow::anyhow!("{}: {e}", a.out.display()))?;
            for (n, b) in &p.branches {
                eprintln!(
                    "{}: {n:<24} per frame {:.1} ms (forward {:.1} + decode {:.1})",
                    p.label(),
                    (b.forward.median_s + b.postprocess.median_s) * 1e3,
                    b.forward.median_s * 1e3,
                    b.postprocess.median_s * 1e3
                );
            }
            eprintln!("wrote {}", a.out.display());
            Ok(())
        }
    }
}

/// The name of GPU `device` (`cudaGetDeviceProperties`), when it is one and the runtime says.
pub fn gpu_name(device: Device) -> Option<String> {
    let Device::Cuda(i) = device else {
        return None;
    };
    dyronet_device::env_info()
        .gpus
        .into_iter()
        .find(|g| g.index == i)
        .and_then(|g| g.name)
}

/// [`dyronet_runtime::profiler::profile`] with a progress bar, then one line per measurement.
pub fn measure(
    branches: &[ProfiledBranch<'_>],
    bank: &Bank,
    opts: &ProfileOptions,
    label: &str,
) -> anyhow::Result<LatencyProfile> {
    let bar = crate::progress::bar(profile_calls(branches, opts), label, "runs");
    let mut last = String::new();
    let p = dyronet_runtime::profiler::profile(
        branches,
        Some(bank),
        bank.router_config,
        opts,
        &mut |what| {
            if what != last {
                bar.set_message(what.to_string());
                last = what.to_string();
            }
            bar.inc(1);
        },
    )?;
    bar.finish();
    let ms = |t: &dyronet_stream::Timing| t.median_s * 1e3;
    for (name, b) in &p.branches {
        let support = b.support.as_ref().map_or(String::new(), |s| {
            format!("; support pass median {:.2} ms", ms(s))
        });
        eprintln!(
            "{label}: {name:<24} forward ({}, {}x{}) median {:.2} ms, p90 {:.2} ms; decode+NMS median {:.2} ms{support}",
            b.mode,
            b.size[0],
            b.size[1],
            ms(&b.forward),
            b.forward.p90_s * 1e3,
            ms(&b.postprocess)
        );
    }
    eprintln!(
        "{label}: {:<24} median {:.3} ms; mean-diff median {:.3} ms",
        "router",
        ms(&p.router),
        ms(&p.mean_diff)
    );
    Ok(p)
}
