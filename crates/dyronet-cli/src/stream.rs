//! `dyronet stream simulate`: a streaming run simulated from cached per-frame detections.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use dyronet_data::CocoGt;
use dyronet_eval::stream::StreamOptions;
use dyronet_stream::runtime::samples_from_file;
use dyronet_stream::{
    simulate, streaming_oracle_cached, CachedBranch, DetectionCache, FixedPolicy, NoFeatures,
    OracleOptions, Policy, RandomPolicy, RuntimeModel, Schedule, SimOptions, StateTable,
    StrategyKind, StrategySpec, StreamingOracle, TablePolicy,
};
use serde_json::{json, Value};

use crate::eval::{print_assoc, stream_eval, write_sap_dir};
use crate::report::{print_summary, write_json};

const EXAMPLES: &str = "Examples:
  # one detector at a constant 50 ms, scored at once
  dyronet stream simulate --annotations val.json --dets yolox=dets.json --runtime 0.05 \\
      --out results.json --evaluate
  # two branches, one with a measured latency profile, random routing, dynamic scheduling
  dyronet stream simulate --annotations val.json --dets s=s.json --dets l=l.json \\
      --runtime s=0.021 --runtime l=profile.json --strategy random:1 --scheduler dynamic \\
      --out results.json
  dyronet eval stream --annotations val.json --results results.json
  # the streaming oracle (hindsight, a branch per 4 frames), its decisions kept and replayed
  dyronet stream simulate --annotations val.json --dets s=s.json --dets l=l.json \\
      --runtime s=0.021 --runtime l=0.045 --strategy streaming-oracle --save-table oracle.json \\
      --out oracle_results.json --evaluate
  dyronet stream simulate --annotations val.json --dets s=s.json --dets l=l.json \\
      --runtime s=0.021 --runtime l=0.045 --strategy table:oracle.json --out replay.json
  # also in the sAP toolkit's layout (DIR/<seq>.pkl), for mtli/sAP det/streaming_eval.py
  dyronet stream simulate --annotations val.json --dets yolox=dets.json --runtime 0.05 \\
      --out results.json --out-sap DIR
  dyronet eval stream --annotations val.json --results DIR";

#[derive(Debug, Subcommand)]
pub enum StreamCommand {
    /// Simulate a streaming run from cached detections: no network runs, so a sweep over
    /// strategies, runtimes and schedulers costs only the evaluation.
    ///
    /// Each branch contributes its offline detections of every frame (--dets NAME=DETS.json) and
    /// a runtime model (--runtime). The simulated clock and the schedulers are those of the sAP
    /// toolkit (mtli/sAP det/srt_det.py, det/srt_det_inf.py), in the same f64 arithmetic: with the
    /// same runtimes the timestamps are bit-identical to upstream's. Per candidate frame the
    /// strategy picks a branch, the scheduler decides whether it runs, the branch's runtime is
    /// drawn, and the output (that branch's detections of that frame) is stamped with its
    /// completion time. The output file is what `dyronet eval stream` scores.
    #[command(after_long_help = EXAMPLES)]
    Simulate(SimulateArgs),
    /// Run a bank live on an Argoverse-HD split: the scheduler picks the frames, the strategy
    /// picks a branch per frame, and only that branch runs on that frame (with the true previous
    /// frames as history). On the simulated clock the time a frame takes is drawn from a latency
    /// profile (`dyronet bench latency`), so the run is reproducible and matches
    /// `stream simulate` on the same detections; on the real-time clock each sequence is
    /// preloaded and played at --fps while the detector takes the latest frame.
    #[command(after_long_help = crate::stream_run::RUN_EXAMPLES)]
    Run(crate::stream_run::RunArgs),
}

#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Annotations with sequences (Argoverse-HD layout); sequences are simulated in its order.
    #[arg(long, value_name = "ANN.json")]
    pub annotations: PathBuf,
    /// A branch and its offline detections of every frame (COCO results list keyed by the image
    /// each was computed on, boxes ltwh in original pixels). Repeat per branch; the order is the
    /// branch index that strategies and traces use.
    #[arg(long = "dets", value_name = "NAME=DETS.json", required = true)]
    pub dets: Vec<String>,
    /// Runtime of a branch, seconds per processed frame: NAME=SECONDS (constant) or
    /// NAME=PROFILE.json (empirical samples, drawn with replacement). PROFILE.json is a list of
    /// seconds, {"samples_s": [...]}, {"branches": {NAME: ...}} (a latency profile) or a
    /// streaming results file (its measured "runtime" lists). Without "NAME=" the model applies
    /// to every branch that has no model of its own.
    #[arg(
        long = "runtime",
        value_name = "[NAME=]SECONDS|PROFILE.json",
        required = true
    )]
    pub runtime: Vec<String>,
    /// Divide every runtime by this (1.25 = 25 % faster hardware), as the toolkit's
    /// --perf-factor.
    #[arg(long, default_value_t = 1.0)]
    pub perf_factor: f64,
    /// Seed of the empirical draws: branch i draws like numpy's np.random.seed(SEED + i) followed
    /// by np.random.choice(samples) per processed frame (so SEED reproduces an upstream run).
    #[arg(long, default_value_t = 0)]
    pub seed: u32,
    /// Consume the runtimes of each PROFILE.json in order, one per processed frame (continuing
    /// across sequences), instead of drawing from them; running out is an error.
    #[arg(long)]
    pub replay_runtimes: bool,
    /// Branch selection per candidate frame: fixed:K (index or name), random[:SEED] (uniform per
    /// frame, keyed by sequence, frame and seed as in every command; default seed 0),
    /// table:FILE.json (a per-frame oracle or cached router
    /// decisions: {"<image_id>": "NAME", ..., "default": "NAME"}), state-table:FILE.json (a
    /// branch per motion state, read from each image's "motion_state" in the annotations:
    /// {"branches": {"stop": "NAME", ...}, "default": "NAME"}; `dyronet analyze state-table`
    /// derives one from a decision table) or streaming-oracle[:W] (with
    /// hindsight, a branch per window of W frames, default 4, searched through this simulator:
    /// per window, each branch is simulated with the decisions so far and each branch after it,
    /// and the one whose outputs, paired as sAP pairs them, give the best COCO AP on the frames
    /// of the window and the next (at least the slowest branch's latency) wins; ties to the
    /// faster branch; scored, like every strategy, by the true sAP: an estimate of a router's
    /// headroom, not a bound). Default: fixed on the first branch.
    #[arg(long, value_name = "STRATEGY")]
    pub strategy: Option<String>,
    /// With --strategy streaming-oracle: write its decisions (every image id → branch name) as
    /// a table that --strategy table:FILE (here or in `stream run`) replays exactly.
    #[arg(long, value_name = "TABLE.json")]
    pub save_table: Option<PathBuf>,
    /// latest (always the latest available frame; busy -> skipped), stride:N (every N-th
    /// candidate), dynamic (the shrinking-tail rule, with the chosen branch's mean runtime),
    /// dynamic+stride:N, or infinite (every frame on its own GPU).
    #[arg(long, default_value = "latest", value_parser = clap::value_parser!(Schedule))]
    pub scheduler: Schedule,
    /// Frame rate of the stream [default: the annotation file's "fps" (12 for a converted
    /// nuScenes-H split), else 30 (Argoverse-HD)].
    #[arg(long)]
    pub fps: Option<f64>,
    /// Streaming results to write ({sequence: {timestamps, input_fidx, runtime, results}}).
    #[arg(long, value_name = "RESULTS.json")]
    pub out: PathBuf,
    /// Also write the run in the sAP toolkit's layout: one DIR/<seq>.pkl per sequence
    /// ({results_parsed, timestamps, input_fidx, runtime} with numpy arrays, as mtli/sAP's
    /// streaming runs write them), for its det/streaming_eval.py --result-dir DIR or `dyronet eval
    /// stream --results DIR`.
    #[arg(long, value_name = "DIR")]
    pub out_sap: Option<PathBuf>,
    /// Also write the per-frame trace: every candidate frame with the chosen branch, start,
    /// runtime, finish and outcome (emitted, skipped_dynamic, skipped_stride, over_ran).
    #[arg(long, value_name = "TRACE.json")]
    pub trace: Option<PathBuf>,
    /// Also score the run (streaming AP against --annotations) and print it.
    #[arg(long)]
    pub evaluate: bool,
    /// Query offset of --evaluate in frames (-1 removes the one-frame lag); the streaming
    /// oracle's search pairs frames with outputs by it too.
    #[arg(
        long,
        default_value_t = 0.0,
        allow_negative_numbers = true,
        requires = "evaluate"
    )]
    pub eta: f64,
}

pub fn run(cmd: StreamCommand) -> anyhow::Result<()> {
    match cmd {
        StreamCommand::Simulate(a) => simulate_cmd(&a),
        StreamCommand::Run(a) => crate::stream_run::run(&a),
    }
}

/// Split `NAME=VALUE`.
fn split_named<'a>(s: &'a str, flag: &str) -> anyhow::Result<(&'a str, &'a str)> {
    match s.split_once('=') {
        Some((n, v)) if !n.is_empty() && !v.is_empty() => Ok((n, v)),
        _ => bail!("{flag} \"{s}\": expected NAME=VALUE"),
    }
}

fn runtime_model(
    spec: &str,
    branch: &str,
    seed: u32,
    replay: bool,
    perf_factor: f64,
) -> anyhow::Result<RuntimeModel> {
    let model = if let Ok(v) = spec.parse::<f64>() {
        RuntimeModel::constant(v)
    } else {
        let path = Path::new(spec);
        if !path.is_file() {
            bail!("--runtime {branch}={spec}: neither a number of seconds nor an existing file");
        }
        let samples = samples_from_file(path, branch)?;
        if replay {
            RuntimeModel::sequence(samples)
        } else {
            RuntimeModel::empirical(samples, seed)
        }
    };
    let model = model.with_perf_factor(perf_factor);
    model.validate(branch)?;
    Ok(model)
}

/// The strategies of `stream simulate` and the context its messages name.
const SIMULATE_KINDS: [StrategyKind; 5] = [
    StrategyKind::Fixed,
    StrategyKind::Random,
    StrategyKind::Table,
    StrategyKind::StateTable,
    StrategyKind::StreamingOracle,
];
const SIMULATE_CONTEXT: &str = "`stream simulate` (cached detections: no frames to route on)";

fn build_policy(
    spec: &StrategySpec,
    names: &[String],
    gt: &CocoGt,
) -> anyhow::Result<Box<dyn Policy>> {
    Ok(match spec {
        StrategySpec::StateTable(f) => {
            Box::new(StateTable::read(f)?.policy(names, gt, &f.display().to_string())?)
        }
        StrategySpec::Fixed(b) => Box::new(FixedPolicy(b.resolve(names)?)),
        StrategySpec::Random { seed } => Box::new(RandomPolicy::new(*seed)),
        StrategySpec::Table(f) => Box::new(TablePolicy::read(f, names)?),
        other => bail!("internal: strategy {other} passed the check for `stream simulate`"),
    })
}

/// Print what the streaming oracle's search did.
pub fn print_oracle(o: &StreamingOracle, names: &[String]) {
    let s = &o.stats;
    let per: Vec<String> = names
        .iter()
        .zip(&s.windows_per_branch)
        .map(|(n, w)| format!("{n} {w}"))
        .collect();
    println!(
        "streaming oracle: {} windows of {} frames ({}), {} simulations; {} windows decided by the tie rule (faster branch), {} of them without ground truth",
        s.windows,
        o.options.window,
        per.join(", "),
        s.simulations,
        s.ties + s.windows_without_gt,
        s.windows_without_gt
    );
}

/// The streaming oracle's options, counts and decisions (per sequence, per window), for traces.
pub fn oracle_json(o: &StreamingOracle) -> Value {
    json!({"options": o.options, "stats": o.stats, "decisions": o.decisions})
}

/// `--save-table`: the oracle's decisions in the `table:FILE.json` format.
pub fn save_table(path: &Path, o: &StreamingOracle, names: &[String]) -> anyhow::Result<()> {
    write_json(path, &o.table.to_json(names)?)?;
    eprintln!(
        "wrote {} ({} image ids; replay with --strategy table:{})",
        path.display(),
        o.table.table.len(),
        path.display()
    );
    Ok(())
}

fn simulate_cmd(a: &SimulateArgs) -> anyhow::Result<()> {
    let gt = CocoGt::read(&a.annotations)?;
    let fps = match a.fps {
        Some(f) => f,
        None => dyronet_data::argoverse::stated_fps(&a.annotations)?.unwrap_or(30.0),
    };
    anyhow::ensure!(
        fps > 0.0 && fps.is_finite(),
        "--fps must be positive, got {fps}"
    );
    // Branches in --dets order.
    let mut names: Vec<String> = Vec::new();
    let mut caches = Vec::new();
    for d in &a.dets {
        let (name, path) = split_named(d, "--dets")?;
        if names.iter().any(|n| n == name) {
            bail!("--dets: branch \"{name}\" is given twice");
        }
        let cache = DetectionCache::read(&gt, Path::new(path))?;
        eprintln!(
            "branch {name}: {} detections on {} images from {path}",
            cache.len(),
            cache.images_with_detections()
        );
        names.push(name.to_string());
        caches.push(cache);
    }
    // Runtime specs: named ones per branch, an unnamed one as the default.
    let mut specs: HashMap<String, String> = HashMap::new();
    let mut default_spec: Option<String> = None;
    for r in &a.runtime {
        match r.split_once('=') {
            Some((n, v)) if !n.is_empty() => {
                if !names.iter().any(|b| b == n) {
                    bail!(
                        "--runtime {r}: no branch \"{n}\" (branches: {})",
                        names.join(", ")
                    );
                }
                if specs.insert(n.to_string(), v.to_string()).is_some() {
                    bail!("--runtime: branch \"{n}\" has two runtime models");
                }
            }
            _ => {
                if default_spec.replace(r.clone()).is_some() {
                    bail!("--runtime: two runtime models without a branch name");
                }
            }
        }
    }
    let mut branches = Vec::new();
    for (i, (name, cache)) in names.iter().zip(caches).enumerate() {
        let spec = specs.get(name).or(default_spec.as_ref()).with_context(|| {
            format!(
                "branch \"{name}\" has no --runtime (give {name}=SECONDS or {name}=PROFILE.json)"
            )
        })?;
        let model = runtime_model(
            spec,
            name,
            a.seed.wrapping_add(i as u32),
            a.replay_runtimes,
            a.perf_factor,
        )
        .with_context(|| format!("runtime of branch \"{name}\""))?;
        eprintln!(
            "branch {name}: runtime {} (mean {:.2} ms)",
            model.describe(),
            model.mean_s() * 1e3
        );
        branches.push(CachedBranch {
            name: name.clone(),
            detections: cache,
            runtime: model,
        });
    }
    let spec = match a.strategy.as_deref() {
        Some(st) => StrategySpec::parse_supported(st, &SIMULATE_KINDS, SIMULATE_CONTEXT)?,
        None => StrategySpec::Fixed(dyronet_stream::BranchRef::Index(0)),
    };
    let strategy = a
        .strategy
        .clone()
        .unwrap_or_else(|| format!("fixed:{}", names[0]));
    let opts = SimOptions {
        fps,
        schedule: a.scheduler,
    };
    let mut oracle = None;
    let sim = match spec {
        StrategySpec::StreamingOracle { window } => {
            let o = streaming_oracle_cached(
                &gt,
                &branches,
                &opts,
                &OracleOptions {
                    window,
                    eta: a.eta,
                    ..OracleOptions::default()
                },
            )?;
            print_oracle(&o, &names);
            if let Some(t) = &a.save_table {
                save_table(t, &o, &names)?;
            }
            let sim = o.simulation.clone();
            oracle = Some(o);
            sim
        }
        _ => {
            anyhow::ensure!(
                a.save_table.is_none(),
                "--save-table writes the decisions of --strategy streaming-oracle[:W]"
            );
            let mut policy = build_policy(&spec, &names, &gt)?;
            simulate(&gt, &branches, policy.as_mut(), &NoFeatures, &opts)?
        }
    };
    let frames: usize = sim.traces.iter().map(|t| t.n_frames).sum();
    let per_branch = sim.outputs_per_branch();
    println!(
        "simulated {} sequence(s), {frames} frames at {} fps, scheduler {}, strategy {}",
        sim.traces.len(),
        fps,
        a.scheduler,
        strategy
    );
    println!(
        "outputs {}  mean runtime {}",
        sim.outputs(),
        sim.mean_runtime_s()
            .map_or("n/a".into(), |r| format!("{:.2} ms", r * 1e3))
    );
    for (i, n) in names.iter().enumerate() {
        println!(
            "  {n}: {} outputs ({:.1} %), {} runtime draws",
            per_branch[i],
            100.0 * per_branch[i] as f64 / sim.outputs().max(1) as f64,
            sim.draws[i]
        );
    }
    write_json(&a.out, &serde_json::to_value(&sim.results)?)?;
    if let Some(dir) = &a.out_sap {
        write_sap_dir(dir, &sim.results, &gt)?;
    }
    if let Some(t) = &a.trace {
        let mut v = serde_json::to_value(&sim)?;
        if let Some(m) = v.as_object_mut() {
            if let Some(o) = &oracle {
                m.insert("oracle".into(), oracle_json(o));
            }
            m.insert("outputs_per_branch".into(), json!(per_branch));
            m.insert(
                "runtimes".into(),
                json!(branches
                    .iter()
                    .map(|b| json!({"branch": b.name, "model": b.runtime.describe(), "mean_s": b.runtime.mean_s()}))
                    .collect::<Vec<_>>()),
            );
        }
        write_json(t, &v)?;
    }
    if a.evaluate {
        let ev = stream_eval(
            &gt,
            &sim.results,
            &StreamOptions {
                fps,
                eta: a.eta,
                ..StreamOptions::default()
            },
            &a.out.display().to_string(),
        )?;
        println!();
        print_summary(
            "streaming AP (sAP) of the simulated run",
            &ev.summary,
            &gt.category_names(),
        );
        print_assoc(&ev);
    }
    Ok(())
}
