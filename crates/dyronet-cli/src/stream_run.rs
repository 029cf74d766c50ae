//! `dyronet stream run`: a bank run live on an Argoverse-HD split, on the simulated clock (runtimes
//! from a latency profile) or in real time on the wall clock.

use std::cell::RefCell;
use std::path::PathBuf;
use std::rc::Rc;

use anyhow::Context;
use clap::Args;
use dyronet_data::{CocoGt, SequenceOutputs, StreamResults};
use dyronet_eval::stream::StreamOptions;
use dyronet_router::Bank;
use dyronet_stream::runtime::samples_from_json;
use dyronet_stream::{
    run_realtime, simulate_with, FrameContext, NoFeatures, Policy, RealtimeOptions, RuntimeModel,
    Schedule, SimOptions, Simulation, WallClock,
};
use serde_json::Value;
use tch::Device;

use crate::eval::{print_assoc, stream_eval, write_sap_dir};
use crate::live::{strategy, Frames, LiveBranch, LiveSource, Loader};
use crate::report::{print_summary, write_json};

pub const RUN_EXAMPLES: &str = "Examples:
  dyronet bench latency --bank bank.toml --size 600x960 --out profile.json
  dyronet stream run --bank bank.toml --root ROOT --split val --strategy router \\
      --profile profile.json --scheduler dynamic --out results.json --evaluate
  dyronet stream run --bank bank.toml --root ROOT --strategy fixed:0 --clock realtime --out rt.json
  dyronet eval stream --annotations ROOT/Argoverse-HD/annotations/val.json --results results.json
  # also in the sAP toolkit's layout (DIR/<seq>.pkl), for mtli/sAP det/streaming_eval.py
  dyronet stream run --bank bank.toml --root ROOT --strategy router --runtime 0.03 \\
      --out results.json --out-sap DIR";

#[derive(Debug, Args)]
pub struct RunArgs {
    /// The model bank (branches and router).
    #[arg(long, value_name = "BANK.toml")]
    pub bank: PathBuf,
    /// Dataset root in the Argoverse-HD layout (`dyronet data synth` writes one).
    #[arg(long, value_name = "ROOT")]
    pub root: PathBuf,
    /// Split: ROOT/Argoverse-HD/annotations/SPLIT.json.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// router, fixed:K (index or branch name), random[:SEED] (numpy-compatible seeded draws),
    /// mean-diff (the largest branch when the mean frame difference is positive, else the
    /// smallest) or moe (every branch runs; decoded outputs mixed by the gate's softmax before
    /// NMS; its runtime is the sum of the branches'). The router, mean-diff and the gate look at
    /// ΔI_t between the frame and the true previous frame of the sequence.
    #[arg(long, default_value = "router")]
    pub strategy: String,
    /// simulated: the branches run on exactly the frames the scheduler picks, and the clock
    /// advances by runtimes drawn from --profile (branch forward + median decode/NMS, + the
    /// router's median for router and mean-diff). realtime: each sequence is preloaded and played
    /// at --fps on the wall clock; the detector takes the latest frame (sAP toolkit rt_det.py).
    #[arg(long, default_value = "simulated", value_parser = ["simulated", "realtime"])]
    pub clock: String,
    /// Latency profile (`dyronet bench latency`), required for the simulated clock unless
    /// --runtime is given.
    #[arg(long, value_name = "PROFILE.json")]
    pub profile: Option<PathBuf>,
    /// Simulated clock: a constant runtime in seconds for every branch instead of a profile.
    #[arg(long, value_name = "SECONDS", conflicts_with = "profile")]
    pub runtime: Option<f64>,
    /// latest, stride:N, dynamic, dynamic+stride:N or infinite (simulated clock only).
    #[arg(long, default_value = "latest", value_parser = clap::value_parser!(Schedule))]
    pub scheduler: Schedule,
    /// Seed of the empirical runtime draws (branch i draws with SEED + i, as `stream simulate`).
    #[arg(long, default_value_t = 0)]
    pub seed: u32,
    /// Network input size HxW.
    #[arg(long, default_value = "600x960")]
    pub size: String,
    /// Frame rate of the stream [default: the annotation file's "fps" (12 for a converted
    /// nuScenes-H split), else 30 (Argoverse-HD)].
    #[arg(long)]
    pub fps: Option<f64>,
    /// Score threshold and NMS IoU of the decoded outputs.
    #[arg(long, default_value_t = 0.01)]
    pub conf: f32,
    #[arg(long, default_value_t = 0.65)]
    pub nms: f64,
    /// libtorch threads.
    #[arg(long, default_value_t = 1)]
    pub threads: i32,
    /// Streaming results to write (what `dyronet eval stream` reads).
    #[arg(long, value_name = "RESULTS.json")]
    pub out: PathBuf,
    /// Also write the run in the sAP toolkit's layout: one DIR/<seq>.pkl per sequence (numpy
    /// arrays, as mtli/sAP's streaming runs write them), for its det/streaming_eval.py
    /// --result-dir DIR or `dyronet eval stream --results DIR`.
    #[arg(long, value_name = "DIR")]
    pub out_sap: Option<PathBuf>,
    /// The MoE gate of `--strategy moe` (default: moe_gate.safetensors next to the bank file, as
    /// `dyronet train dyronet` writes it).
    #[arg(long, value_name = "GATE.safetensors")]
    pub moe_gate: Option<PathBuf>,
    /// Simulated clock: also write the per-frame trace.
    #[arg(long, value_name = "TRACE.json")]
    pub trace: Option<PathBuf>,
    /// Also score the run and print the sAP.
    #[arg(long)]
    pub evaluate: bool,
}

/// Runtime models per branch from a profile: forward samples + the median decode/NMS (+ the
/// median router time when `with_router`).
pub fn runtimes_from_profile(
    profile: &Value,
    origin: &str,
    names: &[String],
    with_router: bool,
    seed: u32,
) -> anyhow::Result<Vec<RuntimeModel>> {
    let median = |key: &str| {
        profile
            .get(key)
            .and_then(|v| v.get("median_s"))
            .and_then(Value::as_f64)
    };
    let extra = median("postprocess").unwrap_or(0.0)
        + if with_router {
            median("router").unwrap_or(0.0)
        } else {
            0.0
        };
    names
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let s = samples_from_json(profile, n, origin)?;
            let s: Vec<f64> = if extra == 0.0 {
                s
            } else {
                s.iter().map(|v| v + extra).collect()
            };
            let m = RuntimeModel::empirical(s, seed.wrapping_add(i as u32));
            m.validate(n)?;
            Ok(m)
        })
        .collect()
}

/// The MoE baseline's runtime model: every branch runs on the frame, so its samples are the
/// element-wise sums of the branches' forward samples (as many as the shortest list), plus the
/// median decode/NMS and the median router time (the gate has the router's architecture).
pub fn moe_runtime_from_profile(
    profile: &Value,
    origin: &str,
    names: &[String],
    seed: u32,
) -> anyhow::Result<RuntimeModel> {
    let median = |key: &str| {
        profile
            .get(key)
            .and_then(|v| v.get("median_s"))
            .and_then(Value::as_f64)
            .unwrap_or(0.0)
    };
    let extra = median("postprocess") + median("router");
    let per = names
        .iter()
        .map(|n| samples_from_json(profile, n, origin))
        .collect::<Result<Vec<_>, _>>()?;
    let len = per.iter().map(Vec::len).min().unwrap_or(0);
    let sums: Vec<f64> = (0..len)
        .map(|i| per.iter().map(|s| s[i]).sum::<f64>() + extra)
        .collect();
    let m = RuntimeModel::empirical(sums, seed.wrapping_add(names.len() as u32));
    m.validate("moe")?;
    Ok(m)
}

/// The MoE gate of a bank: `explicit`, else moe_gate.safetensors next to the bank file.
pub fn load_gate(
    explicit: Option<&std::path::Path>,
    bank_file: &std::path::Path,
    bank: &Bank,
) -> anyhow::Result<dyronet_runtime::evaluate::Gate> {
    let p = match explicit {
        Some(p) => p.to_path_buf(),
        None => bank_file
            .parent()
            .unwrap_or(std::path::Path::new("."))
            .join("moe_gate.safetensors"),
    };
    anyhow::ensure!(
        p.is_file(),
        "the MoE baseline needs a gate: {} does not exist (train one with a \"moe\" phase of `dyronet train dyronet`, or give --moe-gate FILE)",
        p.display()
    );
    dyronet_runtime::evaluate::Gate::load(&p, bank.router_config)
        .with_context(|| format!("MoE gate {}", p.display()))
}

/// Realtime: every sequence preloaded, played at `fps` on the wall clock.
pub fn realtime(
    gt: &CocoGt,
    source: &mut LiveSource<'_>,
    policy: &mut dyn Policy,
    opts: &RealtimeOptions,
    sizes: &[(usize, usize)],
) -> anyhow::Result<StreamResults> {
    let seqs = gt.sequences.clone().unwrap_or_default();
    let names: Vec<String> = source.branches.iter().map(|b| b.name.clone()).collect();
    let mut results = StreamResults::new();
    let n_seq = source.loader.borrow().frames.seqs.len();
    let all: usize = source
        .loader
        .borrow()
        .frames
        .seqs
        .iter()
        .map(Vec::len)
        .sum();
    let bar = crate::progress::bar(all as u64, "realtime", "frames");
    let mut before = 0usize;
    for sid in 0..n_seq {
        let n = source.loader.borrow().frames.seqs[sid].len();
        let ids: Vec<i64> = source.loader.borrow().frames.seqs[sid]
            .iter()
            .map(|f| f.0)
            .collect();
        {
            let mut ld = source.loader.borrow_mut();
            ld.capacity = n * sizes.len() + 8;
            for k in 0..n {
                for &(h, w) in sizes {
                    let _ = ld.get(sid, k, h, w)?;
                }
            }
        }
        let seq = seqs.get(sid).cloned().unwrap_or_default();
        policy.start_sequence(sid, &seq, n);
        let mut clock = WallClock::new();
        let mut previous = None;
        let out = run_realtime(&mut clock, n, opts, |c, k| {
            let now = dyronet_stream::Clock::now(c);
            let ctx = FrameContext {
                sequence_index: sid,
                sequence: &seq,
                frame: k,
                n_frames: n,
                image_id: ids[k],
                time_s: now,
                previous,
                features: None,
                branches: &names,
            };
            let b = policy.choose(&ctx)?;
            let o = dyronet_stream::OutputSource::output(source, b, sid, k, ids[k])?;
            previous = Some((k, b));
            bar.set_position((before + k + 1) as u64);
            Ok::<_, dyronet_stream::StreamError>(o)
        })?;
        before += n;
        bar.println(format!(
            "realtime: sequence {sid} ({seq}): {} outputs over {n} frames",
            out.len()
        ));
        results.insert(
            seq,
            SequenceOutputs {
                timestamps: out.iter().map(|o| o.timestamp_s).collect(),
                input_fidx: out.iter().map(|o| o.input_fidx as i64).collect(),
                runtime: Some(out.iter().map(|o| o.runtime_s).collect()),
                results: out.into_iter().map(|o| o.output).collect(),
            },
        );
        let mut ld = source.loader.borrow_mut();
        ld.clear();
        ld.capacity = 24;
    }
    bar.finish();
    Ok(results)
}

pub fn run(a: &RunArgs) -> anyhow::Result<()> {
    let (h, w) = crate::detect::parse_size(&a.size)?;
    tch::set_num_threads(a.threads);
    let ann = dyronet_data::synth::annotation_path(&a.root, &a.split);
    let gt = CocoGt::read(&ann)?;
    let fps = match a.fps {
        Some(f) => f,
        None => dyronet_data::argoverse::stated_fps(&ann)?.unwrap_or(30.0),
    };
    anyhow::ensure!(
        fps > 0.0 && fps.is_finite(),
        "--fps must be positive, got {fps}"
    );
    let frames = Frames::of(&gt, &ann, &a.root)?;
    let bank = Bank::load(&a.bank, Device::Cpu)?;
    let names: Vec<String> = bank.branches.iter().map(|b| b.name.clone()).collect();
    let params: Vec<i64> = bank.branches.iter().map(|b| b.num_params()).collect();
    let loader = Rc::new(RefCell::new(Loader::new(frames)));
    let is_moe = a.strategy == "moe";
    let gate = if is_moe {
        Some(load_gate(a.moe_gate.as_deref(), &a.bank, &bank)?)
    } else {
        None
    };
    // The MoE baseline is one more (virtual) branch: the mixture of all of them.
    let mut names = names;
    if is_moe {
        names.push("moe".into());
    }
    let mut source = LiveSource {
        loader: loader.clone(),
        branches: bank
            .branches
            .iter()
            .map(|b| LiveBranch {
                name: b.name.clone(),
                det: &b.detector,
                size: (h, w),
            })
            .collect(),
        moe: gate.as_ref().map(|g| &g.net),
        conf: a.conf,
        nms: a.nms,
        log: Vec::new(),
        keep_log: false,
    };
    let k = bank.k();
    let mut policy = strategy(
        &a.strategy,
        &names[..k],
        &params,
        Some(&bank),
        &loader,
        (h, w),
    )?;
    eprintln!(
        "stream run: {} ({} sequences, {} frames), branches {}, strategy {}, clock {}",
        ann.display(),
        gt.sequences.as_ref().map_or(0, Vec::len),
        gt.images.len(),
        names.join(", "),
        a.strategy,
        a.clock
    );
    let results = if a.clock == "realtime" {
        let opts = match a.scheduler {
            Schedule::SingleGpu {
                det_stride,
                dynamic,
            } => RealtimeOptions {
                fps,
                det_stride,
                dynamic,
            },
            Schedule::InfiniteGpu => {
                anyhow::bail!("--scheduler infinite needs --clock simulated (one wall clock)")
            }
        };
        realtime(&gt, &mut source, policy.as_mut(), &opts, &[(h, w)])?
    } else {
        let runtimes = match (&a.profile, a.runtime) {
            (Some(p), _) => {
                let v: Value = dyronet_data::json::read(p)?;
                let frame_rule = a.strategy == "router" || a.strategy == "mean-diff";
                let origin = p.display().to_string();
                let mut r = runtimes_from_profile(&v, &origin, &names[..k], frame_rule, a.seed)
                    .with_context(|| format!("--profile {}", p.display()))?;
                if is_moe {
                    r.push(moe_runtime_from_profile(&v, &origin, &names[..k], a.seed)?);
                }
                r
            }
            (None, Some(r)) => names.iter().map(|_| RuntimeModel::constant(r)).collect(),
            (None, None) => anyhow::bail!(
                "--clock simulated needs runtimes: --profile PROFILE.json (dyronet bench latency) or --runtime SECONDS"
            ),
        };
        let opts = SimOptions {
            fps,
            schedule: a.scheduler,
        };
        let seqs = loader.borrow().frames.seqs.clone();
        let mut tracked = crate::live::WithProgress::new(&mut source, &seqs, "stream run");
        let sim = simulate_with(
            &gt,
            &names,
            &runtimes,
            policy.as_mut(),
            &NoFeatures,
            &mut tracked,
            &opts,
        );
        tracked.bar.finish();
        let sim = sim?;
        report_sim(&sim, &names);
        if let Some(t) = &a.trace {
            write_json(t, &serde_json::to_value(&sim)?)?;
        }
        sim.results
    };
    write_json(&a.out, &serde_json::to_value(&results)?)?;
    if let Some(dir) = &a.out_sap {
        write_sap_dir(dir, &results, &gt)?;
    }
    eprintln!(
        "wrote {} ({} frames decoded)",
        a.out.display(),
        loader.borrow().decoded
    );
    if a.evaluate {
        let ev = stream_eval(
            &gt,
            &results,
            &StreamOptions {
                fps,
                ..StreamOptions::default()
            },
            &a.out.display().to_string(),
        )?;
        print_summary("streaming AP (sAP)", &ev.summary, &gt.category_names());
        print_assoc(&ev);
    }
    Ok(())
}

fn report_sim(sim: &Simulation, names: &[String]) {
    let per = sim.outputs_per_branch();
    println!(
        "outputs {}  mean runtime {}",
        sim.outputs(),
        sim.mean_runtime_s()
            .map_or("n/a".into(), |r| format!("{:.2} ms", r * 1e3))
    );
    for (i, n) in names.iter().enumerate() {
        println!(
            "  {n}: {} outputs ({:.1} %)",
            per[i],
            100.0 * per[i] as f64 / sim.outputs().max(1) as f64
        );
    }
}
