//! `dyronet stream run`: a bank run live on an Argoverse-HD split, on the simulated clock (runtimes
//! from a latency profile) or in real time on the wall clock.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::rc::Rc;

use anyhow::Context;
use clap::Args;
use dyronet_data::{CocoGt, StreamResults};
use dyronet_detectors::zoo::Model;
use dyronet_eval::stream::StreamOptions;
use dyronet_router::moe::Gate;
use dyronet_router::Bank;
use dyronet_runtime::frames::{Loader, SplitFrames};
use dyronet_runtime::live::{build_policy, History, LiveBranch, LiveSource, LIVE_STRATEGIES};
use dyronet_runtime::realtime::{realtime, RealtimeEvent};
use dyronet_stream::{
    simulate_with, streaming_oracle_with, Decision, DrawState, LatencyProfile, NoFeatures,
    OracleOptions, OutputSource, RealtimeOptions, RuntimeModel, Schedule, SimOptions, Simulation,
    StrategyKind, StrategySpec, StreamError,
};

use crate::eval::{print_assoc, stream_eval, write_sap_dir};
use crate::report::{print_summary, write_json};

pub const RUN_EXAMPLES: &str = "Examples:
  dyronet bench latency --bank bank.toml --size 600x960 --out profile.json
  dyronet stream run --bank bank.toml --root ROOT --split val --strategy router \\
      --profile profile.json --scheduler dynamic --out results.json --evaluate
  dyronet stream run --bank bank.toml --root ROOT --strategy fixed:0 --clock realtime --out rt.json
  # a video at its own frame rate, drawn as the streaming evaluation would pair it
  dyronet stream run --bank bank.toml --video drive.mp4 --strategy router --clock realtime \
      --out rt.json --save-video streamed.mp4
  # the streaming oracle's decisions, kept and replayed
  dyronet stream run --bank bank.toml --root ROOT --strategy streaming-oracle \\
      --profile profile.json --save-table oracle.json --out oracle_results.json --evaluate
  dyronet stream run --bank bank.toml --root ROOT --strategy table:oracle.json \\
      --profile profile.json --out replay.json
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
    #[arg(long, value_name = "ROOT", required_unless_present = "video")]
    pub root: Option<PathBuf>,
    /// Stream a video file instead (mp4/avi/mkv, decoded by the system's ffmpeg) as one sequence
    /// at its own frame rate (--fps overrides): image ids are frame numbers from 0, the classes
    /// Argoverse-HD's. A video has no annotations, so --evaluate is refused; --save-video draws
    /// the stream.
    #[arg(long, value_name = "VIDEO", conflicts_with = "root")]
    pub video: Option<PathBuf>,
    /// Split: ROOT/Argoverse-HD/annotations/SPLIT.json.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// router, fixed:K (index or branch name), random[:SEED] (a uniform branch per frame, keyed
    /// by sequence, frame and seed: the same draws as `stream simulate` and `eval dyronet`),
    /// mean-diff (the largest branch when the mean frame difference is positive, else the
    /// smallest), moe (every branch runs; decoded outputs mixed by the gate's softmax before
    /// NMS; its runtime is the sum of the branches'), table:FILE.json ({"<image_id>": "NAME",
    /// ..., "default": "NAME"}, as --save-table writes it), state-table:FILE.json (a branch per
    /// motion state, read from each image's "motion_state" in the annotations: {"branches":
    /// {"stop": "NAME", ...}, "default": "NAME"}, see `dyronet analyze state-table`) or
    /// streaming-oracle[:W] (simulated
    /// clock: with hindsight, a branch per window of W frames, default 4, searched through this
    /// very simulation — the schedule, the runtimes and the buffers a switch leaves stale: per
    /// window, each branch is simulated with the decisions so far and each branch after it, and
    /// the one whose outputs, paired as sAP pairs them, give the best COCO AP on the frames of
    /// the window and the next (at least the slowest branch's latency) wins, ties to the faster
    /// branch; scored like every strategy by the true sAP, an estimate of a router's headroom,
    /// not a bound). The router, mean-diff and the gate look at ΔI_t against the frame
    /// --history names (a router or gate with input diff-stack:N reads the true previous camera
    /// frames t−1 … t−N whatever --history says); table, state-table and streaming-oracle are
    /// charged no decision.
    #[arg(long, default_value = "router")]
    pub strategy: String,
    /// With --strategy streaming-oracle: write its decisions (every image id → branch name) as
    /// a table that --strategy table:FILE (here or in `stream simulate`) replays exactly.
    #[arg(long, value_name = "TABLE.json")]
    pub save_table: Option<PathBuf>,
    /// processed (SPEC §6.3 (1).5, the live design): ΔI_t against the previous processed frame;
    /// each StreamYOLO branch reuses the features of the last frame it processed when that is
    /// the previous processed frame, else the current frame is its own support — the one-pass
    /// forward the profile times. true-previous: ΔI_t against the true frame t−1 and a StreamYOLO
    /// buffer that misses t−1 recomputed from it (the output equals the offline one); the
    /// simulated clock charges that extra backbone pass from the profile's "support" timing.
    #[arg(long, default_value = "processed", value_parser = ["processed", "true-previous"])]
    pub history: String,
    /// simulated: the branches run on exactly the frames the scheduler picks, and the clock
    /// advances by runtimes drawn from --profile (branch forward + median decode/NMS, + the
    /// router's median for router, the mean difference's for mean-diff, + a support pass for
    /// each recomputed buffer under --history true-previous). realtime: each sequence is preloaded and played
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
    /// Seed of the empirical runtime draws: branch i draws with SEED + i (as `stream simulate`),
    /// the MoE baseline with SEED + K, branch i's support passes with SEED + K + 1 + i.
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
    /// `dyronet train dyronet` writes it with `[moe] gate = "separate"`, else the bank's router).
    #[arg(long, value_name = "GATE.safetensors")]
    pub moe_gate: Option<PathBuf>,
    /// Also write the stream as the streaming evaluation sees it, one video of every sequence at
    /// --fps: on each frame the latest output finished by then (boxes, class names, scores) and a
    /// caption with the frame it was computed on, its age in frames, the branch and the runtime
    /// (needs the `ffmpeg` program).
    #[arg(long, value_name = "OUT.mp4")]
    pub save_video: Option<PathBuf>,
    /// Simulated clock: also write the per-frame trace.
    #[arg(long, value_name = "TRACE.json")]
    pub trace: Option<PathBuf>,
    /// Also score the run and print the sAP.
    #[arg(long)]
    pub evaluate: bool,
    #[command(flatten)]
    pub device: crate::device::DeviceArg,
    #[command(flatten)]
    pub precision: crate::precision::PrecisionArgs,
}

/// The runtime models of a run from a latency profile: per branch (forward + decode + the
/// strategy's decision rule), then the MoE baseline when `moe`; and per branch the support pass
/// (StreamYOLO branches, when `support`). Draw seeds as `--seed` says.
pub fn runtimes_from_profile(
    profile: &LatencyProfile,
    names: &[String],
    spec: &StrategySpec,
    support: bool,
    seed: u32,
) -> anyhow::Result<(Vec<RuntimeModel>, Vec<Option<RuntimeModel>>)> {
    let decision = match spec {
        StrategySpec::Router => Some(Decision::Router),
        StrategySpec::MeanDiff => Some(Decision::MeanDiff),
        _ => None,
    };
    let k = names.len() as u32;
    let mut models = names
        .iter()
        .enumerate()
        .map(|(i, n)| profile.branch_model(n, decision, seed.wrapping_add(i as u32)))
        .collect::<Result<Vec<_>, _>>()?;
    if *spec == StrategySpec::Moe {
        models.push(profile.moe_model(names, seed.wrapping_add(k))?);
    }
    let supports = names
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let has = profile
                .branch(n)
                .map(|b| b.support.is_some())
                .unwrap_or(false);
            (support && has)
                .then(|| profile.support_model(n, seed.wrapping_add(k + 1 + i as u32)))
                .transpose()
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((models, supports))
}

/// The MoE gate of a bank (SPEC §2.3): `explicit`; else an independently trained gate,
/// moe_gate.safetensors next to the bank file (`[moe] gate = "separate"` of `dyronet train
/// dyronet`); else the bank's trained router (the default gate).
pub fn load_gate(explicit: Option<&Path>, bank_file: &Path, bank: &Bank) -> anyhow::Result<Gate> {
    let beside = bank_file
        .parent()
        .unwrap_or(Path::new("."))
        .join("moe_gate.safetensors");
    let p = match explicit {
        Some(p) => p.to_path_buf(),
        None if beside.is_file() => beside,
        None => {
            let Some(r) = &bank.router else {
                anyhow::bail!(
                    "the MoE baseline needs a gate: the bank has no router and {} does not exist (train a bank with `dyronet train dyronet`, or give --moe-gate FILE)",
                    beside.display()
                );
            };
            return Gate::from_router(r, bank.router_config)
                .context("MoE gate from the bank's router");
        }
    };
    anyhow::ensure!(
        p.is_file(),
        "the MoE baseline needs a gate: {} does not exist (give --moe-gate FILE, or leave it out to use the bank's router)",
        p.display()
    );
    Gate::load(&p, bank.router_config, bank.home_device())
        .with_context(|| format!("MoE gate {}", p.display()))
}

/// An output source that moves a progress bar to the frame of the stream it has reached (frames
/// of earlier sequences plus this one's frame index): the bar's length is every frame of the split.
pub struct WithProgress<'s> {
    pub inner: &'s mut dyn OutputSource,
    /// Frames before each sequence.
    pub offsets: Vec<usize>,
    pub bar: crate::progress::Bar,
}

impl<'s> WithProgress<'s> {
    /// `seqs`: the frames of each sequence, as the simulation walks them.
    pub fn new(inner: &'s mut dyn OutputSource, seqs: &[Vec<(i64, PathBuf)>], label: &str) -> Self {
        let mut offsets = Vec::with_capacity(seqs.len());
        let mut n = 0;
        for s in seqs {
            offsets.push(n);
            n += s.len();
        }
        Self {
            inner,
            offsets,
            bar: crate::progress::bar(n as u64, label, "frames"),
        }
    }
}

impl OutputSource for WithProgress<'_> {
    fn output(
        &mut self,
        branch: usize,
        sequence_index: usize,
        frame: usize,
        image_id: i64,
    ) -> Result<dyronet_data::StreamOutput, StreamError> {
        let o = self.inner.output(branch, sequence_index, frame, image_id)?;
        let before = self.offsets.get(sequence_index).copied().unwrap_or(0);
        self.bar.set_position((before + frame + 1) as u64);
        Ok(o)
    }
    fn extra_runtime_s(
        &mut self,
        branch: usize,
        sequence_index: usize,
        frame: usize,
        previous: Option<(usize, usize)>,
    ) -> Result<Option<f64>, StreamError> {
        self.inner
            .extra_runtime_s(branch, sequence_index, frame, previous)
    }
    fn draw_state(&self) -> Option<DrawState> {
        self.inner.draw_state()
    }
    fn restore_draw_state(&mut self, state: &DrawState) {
        self.inner.restore_draw_state(state);
    }
}

/// Realtime: every sequence preloaded, played at `opts.fps` on the wall clock, with a bar.
fn realtime_with_bar(
    gt: &CocoGt,
    source: &mut LiveSource<'_>,
    policy: &mut dyn dyronet_stream::Policy,
    opts: &RealtimeOptions,
    sizes: &[(usize, usize)],
) -> anyhow::Result<StreamResults> {
    let all = source.loader.borrow().frames.len();
    let bar = crate::progress::bar(all as u64, "realtime", "frames");
    let mut sid = 0;
    let r = realtime(gt, source, policy, opts, sizes, &mut |e| match e {
        RealtimeEvent::Frame { reached } => bar.set_position(reached as u64),
        RealtimeEvent::SequenceDone {
            sequence,
            outputs,
            frames,
        } => {
            bar.println(format!(
                "realtime: sequence {sid} ({sequence}): {outputs} outputs over {frames} frames"
            ));
            sid += 1;
        }
    });
    bar.finish();
    Ok(r?)
}

pub fn run(a: &RunArgs) -> anyhow::Result<()> {
    let (h, w) = crate::detect::parse_size(&a.size)?;
    let mut kinds = LIVE_STRATEGIES.to_vec();
    kinds.push(StrategyKind::StreamingOracle);
    let spec = StrategySpec::parse_supported(&a.strategy, &kinds, "`stream run`")?;
    let oracle_window = match spec {
        StrategySpec::StreamingOracle { window } => {
            anyhow::ensure!(
                a.clock == "simulated",
                "--strategy {spec} searches through the simulated clock: it needs --clock simulated"
            );
            Some(window)
        }
        _ => {
            anyhow::ensure!(
                a.save_table.is_none(),
                "--save-table writes the decisions of --strategy streaming-oracle[:W]"
            );
            None
        }
    };
    let history = History::parse(&a.history)?;
    // The device first: a CUDA device must be loaded before anything else touches libtorch, and
    // a device error should not wait for the data.
    let device = a.device.resolve()?;
    tch::set_num_threads(a.threads);
    let (gt, frames, source_label, stated_fps) = match (&a.video, &a.root) {
        (Some(v), _) => {
            anyhow::ensure!(
                !a.evaluate,
                "--evaluate scores against annotations and a video has none: score the results with `dyronet eval stream --annotations YOURS.json`, or stream an Argoverse-HD split (--root)"
            );
            let (frames, gt, info) = SplitFrames::of_video(v)?;
            let label = format!(
                "{} ({}x{}, {:.3} fps)",
                v.display(),
                info.width,
                info.height,
                info.fps
            );
            (gt, frames, label, Some(info.fps))
        }
        (None, Some(root)) => {
            let ann = dyronet_data::synth::annotation_path(root, &a.split);
            let gt = CocoGt::read(&ann)?;
            let fps = dyronet_data::argoverse::stated_fps(&ann)?;
            let frames = SplitFrames::of(&gt, &ann, root)?;
            (gt, frames, ann.display().to_string(), fps)
        }
        (None, None) => anyhow::bail!("give --root ROOT (an Argoverse-HD split) or --video VIDEO"),
    };
    let fps = a.fps.or(stated_fps).unwrap_or(30.0);
    anyhow::ensure!(
        fps > 0.0 && fps.is_finite(),
        "--fps must be positive, got {fps}"
    );
    let bank = a.device.load_bank_on(&a.bank, device)?;
    let bank = a.precision.prepare_bank(bank)?;
    let branch_names: Vec<String> = bank.branches.iter().map(|b| b.name.clone()).collect();
    let params: Vec<i64> = bank.branches.iter().map(|b| b.num_params()).collect();
    // Frames are uploaded once, when decoded, to where the router runs.
    let loader = Rc::new(RefCell::new(Loader::new(frames).on(bank.home_device())));
    let is_moe = spec == StrategySpec::Moe;
    let gate = if is_moe {
        Some(load_gate(a.moe_gate.as_deref(), &a.bank, &bank)?)
    } else {
        None
    };
    // The MoE baseline is one more (virtual) branch: the mixture of all of them.
    let mut names = branch_names.clone();
    if is_moe {
        names.push("moe".into());
    }
    let branches = LiveBranch::of_bank(&bank, (h, w));
    let mut source = LiveSource::new(loader.clone(), branches, a.conf, a.nms, history)
        .with_moe(gate.as_ref().map(|g| &g.net));
    if oracle_window.is_some() {
        // The search simulates each sequence many times: each distinct output is computed once.
        source = source.memoize();
    }
    let mut policy = match oracle_window {
        Some(_) => None,
        None => Some(build_policy(
            &spec,
            &branch_names,
            &params,
            Some(&bank),
            &loader,
            (h, w),
            history,
            &gt,
        )?),
    };
    eprintln!(
        "stream run: {} ({} sequences, {} frames), branches {}, strategy {spec}, history {history}, clock {}",
        source_label,
        gt.sequences.as_ref().map_or(0, Vec::len),
        gt.images.len(),
        names.join(", "),
        a.clock
    );
    // The simulated run's per-frame trace (which branch computed each output), for --save-video.
    let mut traces: Vec<dyronet_stream::SequenceTrace> = Vec::new();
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
        let policy = policy
            .as_mut()
            .context("internal: no policy for the real-time clock")?;
        realtime_with_bar(&gt, &mut source, policy.as_mut(), &opts, &[(h, w)])?
    } else {
        let recomputes = history == History::TruePrevious
            && bank
                .branches
                .iter()
                .any(|b| matches!(b.detector.model, Model::StreamYolo(_)));
        let runtimes = match (&a.profile, a.runtime) {
            (Some(p), _) => {
                let prof = LatencyProfile::read(p)?;
                let (models, supports) =
                    runtimes_from_profile(&prof, &branch_names, &spec, recomputes, a.seed)
                        .with_context(|| format!("--profile {}", p.display()))?;
                source = source.with_support(supports);
                models
            }
            (None, Some(r)) => {
                anyhow::ensure!(
                    !recomputes,
                    "--history true-previous recomputes stale StreamYOLO buffers, an extra backbone pass the clock must charge: give --profile PROFILE.json (dyronet bench latency), which times it"
                );
                names.iter().map(|_| RuntimeModel::constant(r)).collect()
            }
            (None, None) => anyhow::bail!(
                "--clock simulated needs runtimes: --profile PROFILE.json (dyronet bench latency) or --runtime SECONDS"
            ),
        };
        let opts = SimOptions {
            fps,
            schedule: a.scheduler,
        };
        let seqs = loader.borrow().frames.seqs.clone();
        let mut oracle = None;
        let sim = match (oracle_window, policy.as_mut()) {
            (Some(window), _) => {
                let o = run_oracle(&gt, &names, &runtimes, &mut source, &opts, window, &seqs)?;
                crate::stream::print_oracle(&o, &names);
                println!(
                    "  network outputs computed: {} (each distinct output once)",
                    source.memoized()
                );
                if let Some(t) = &a.save_table {
                    crate::stream::save_table(t, &o, &names)?;
                }
                let sim = o.simulation.clone();
                oracle = Some(o);
                sim
            }
            (None, Some(policy)) => {
                let mut tracked = WithProgress::new(&mut source, &seqs, "stream run");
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
                sim?
            }
            (None, None) => anyhow::bail!("internal: no policy for strategy {spec}"),
        };
        report_sim(&sim, &names);
        if history == History::TruePrevious {
            println!(
                "  stale StreamYOLO buffers recomputed: {}{}",
                source.recomputed,
                if oracle.is_some() {
                    " (over every simulation of the search)"
                } else {
                    ""
                }
            );
        }
        if let Some(t) = &a.trace {
            let mut v = serde_json::to_value(&sim)?;
            if let (Some(o), Some(m)) = (&oracle, v.as_object_mut()) {
                m.insert("oracle".into(), crate::stream::oracle_json(o));
            }
            write_json(t, &v)?;
        }
        traces = sim.traces.clone();
        sim.results
    };
    if let Some(v) = &a.save_video {
        let n = save_stream_video(
            v,
            &gt,
            &loader.borrow().frames,
            &results,
            &traces,
            &names,
            fps,
        )?;
        eprintln!("wrote {} ({n} frames)", v.display());
    }
    write_json(&a.out, &serde_json::to_value(&results)?)?;
    if let Some(dir) = &a.out_sap {
        write_sap_dir(dir, &results, &gt)?;
    }
    eprintln!("stream run: {} frames decoded", loader.borrow().decoded);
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

/// `--save-video`: every frame of every sequence with the output the streaming evaluation pairs it
/// with (the latest one finished by the frame's time; none before the first), drawn. Returns the
/// frames written.
fn save_stream_video(
    path: &Path,
    gt: &CocoGt,
    frames: &SplitFrames,
    results: &StreamResults,
    traces: &[dyronet_stream::SequenceTrace],
    names: &[String],
    fps: f64,
) -> anyhow::Result<usize> {
    use dyronet_detectors::postprocess::Det;
    use dyronet_runtime::video::{Encoding, PixelOrder, VideoWriter};
    let seqs = gt.sequences.clone().unwrap_or_default();
    let mut cat_ids: Vec<i64> = gt.categories.iter().map(|c| c.id).collect();
    cat_ids.sort_unstable();
    let class_names: Vec<String> = cat_ids
        .iter()
        .map(|id| {
            gt.categories
                .iter()
                .find(|c| c.id == *id)
                .map_or_else(|| id.to_string(), |c| c.name.clone())
        })
        .collect();
    let mut writer: Option<VideoWriter> = None;
    for (sid, seq) in seqs.iter().enumerate() {
        let out = results.get(seq);
        let branch_of = |k: usize| -> Option<&str> {
            let st = traces
                .get(sid)?
                .steps
                .iter()
                .find(|s| s.frame == k && s.outcome == dyronet_stream::Outcome::Emitted)?;
            names.get(st.branch).map(String::as_str)
        };
        // A video is read forward once, frame by frame; a split's frames are image files.
        let mut reader = match &frames.video {
            Some(v) => Some(dyronet_runtime::video::VideoReader::open(v)?),
            None => None,
        };
        for (ii, (_, file)) in frames.seqs.get(sid).into_iter().flatten().enumerate() {
            let img = match reader.as_mut() {
                Some(r) => r.next_frame()?.with_context(|| {
                    format!("{}: the video ends before frame {ii}", file.display())
                })?,
                None => dyronet_data::preprocess::decode_file(file)?,
            };
            let t = ii as f64 / fps;
            // The streaming pairing (SPEC §6.2): the latest output with timestamp <= t.
            let shown =
                out.and_then(|o| o.timestamps.iter().rposition(|&ts| ts <= t).map(|j| (o, j)));
            use dyronet_plot::frame::{deadline_colour, Caption, Edge};
            let (dets, captions) = match shown {
                Some((o, j)) => {
                    let r = &o.results[j];
                    let dets: Vec<Det> = r
                        .bboxes_ltrb
                        .iter()
                        .zip(&r.scores)
                        .zip(&r.labels)
                        .map(|((b, &score), label)| Det {
                            bbox: dyronet_geom::Xyxy {
                                x1: b[0],
                                y1: b[1],
                                x2: b[2],
                                y2: b[3],
                            },
                            obj: score as f32,
                            class_conf: 1.0,
                            class: cat_ids.iter().position(|c| c == label).unwrap_or(0),
                        })
                        .collect();
                    let k = o.input_fidx[j] as usize;
                    let runtime = o
                        .runtime
                        .as_ref()
                        .and_then(|rt| rt.get(j))
                        .map_or(String::new(), |r| format!(" in {:.1} ms", r * 1e3));
                    let branch = branch_of(k).map_or(String::new(), |b| format!(" by {b}"));
                    let (late, state) = deadline_state(ii, k);
                    (
                        dets,
                        vec![
                            Caption::new(format!("{seq} · frame {ii}"), Edge::Top),
                            Caption::new(
                                format!("shows frame {k}{branch}{runtime} · {state}"),
                                Edge::Bottom,
                            )
                            .with_colour(deadline_colour(late)),
                        ],
                    )
                }
                None => (
                    Vec::new(),
                    vec![
                        Caption::new(format!("{seq} · frame {ii}"), Edge::Top),
                        Caption::new("no output yet", Edge::Bottom).with_colour(deadline_colour(2)),
                    ],
                ),
            };
            let cv = crate::detect::annotate(&img, &dets, 1.0, 0.3, &class_names, &captions)?;
            if writer.is_none() {
                writer = Some(VideoWriter::create(
                    path,
                    cv.width as usize,
                    cv.height as usize,
                    fps,
                    PixelOrder::Rgb,
                    &Encoding::default(),
                )?);
            }
            if let Some(w) = &mut writer {
                w.write_frame(&cv.rgb)?;
            }
        }
    }
    let w = writer.context("--save-video: the split has no frames")?;
    Ok(w.finish()?)
}

/// How late the output of frame `computed_on` is when it is shown at frame `shown_at`, in frames,
/// and in words: an output is on time from the first frame after the one it was computed on
/// (sAP pairs frame t with the latest output finished before t).
fn deadline_state(shown_at: usize, computed_on: usize) -> (usize, String) {
    let late = shown_at.saturating_sub(computed_on).saturating_sub(1);
    let words = match late {
        0 => "on time".to_string(),
        1 => "1 frame late".to_string(),
        n => format!("{n} frames late"),
    };
    (late, words)
}

/// The streaming oracle on the live source, with a bar over the frames whose window is decided.
fn run_oracle(
    gt: &CocoGt,
    names: &[String],
    runtimes: &[RuntimeModel],
    source: &mut LiveSource<'_>,
    opts: &SimOptions,
    window: usize,
    seqs: &[Vec<(i64, PathBuf)>],
) -> anyhow::Result<dyronet_stream::StreamingOracle> {
    let mut before = Vec::with_capacity(seqs.len());
    let mut total = 0;
    for s in seqs {
        before.push(total);
        total += s.len();
    }
    let bar = crate::progress::bar(total as u64, "streaming oracle", "frames");
    let o = streaming_oracle_with(
        gt,
        names,
        runtimes,
        source,
        opts,
        &OracleOptions::with_window(window),
        &mut |p| {
            let n = seqs.get(p.sequence_index).map_or(0, Vec::len);
            let at =
                before.get(p.sequence_index).copied().unwrap_or(0) + (p.window * window).min(n);
            bar.set_position(at as u64);
        },
    );
    bar.finish();
    Ok(o?)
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

#[cfg(test)]
mod tests {
    #[test]
    fn deadline_states() {
        use super::deadline_state;
        assert_eq!(deadline_state(5, 4), (0, "on time".to_string()));
        assert_eq!(deadline_state(6, 4), (1, "1 frame late".to_string()));
        assert_eq!(deadline_state(8, 4), (3, "3 frames late".to_string()));
        // Shown on its own frame (an infinitely fast detector): on time.
        assert_eq!(deadline_state(4, 4), (0, "on time".to_string()));
    }
}
