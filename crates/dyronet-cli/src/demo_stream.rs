//! The streaming part of `dyronet demo`: a small synthetic world generated on the fly, the bundled
//! DyRoNet bank (StreamYOLO-nano and -tiny trained on the synthetic world, the trained speed
//! router and the MoE gate), latency profiles measured on this machine, and every strategy under
//! simulated streaming, scored with the true sAP protocol.

use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::Instant;

use anyhow::Context;
use dyronet_data::synth::{self, ScheduleMode, SynthConfig};
use dyronet_data::{CocoGt, StreamOutput};
use dyronet_eval::stream::StreamOptions;
use dyronet_plot as plot;
use dyronet_router::rules::{smallest_largest, RouterHistory};
use dyronet_router::Bank;
use dyronet_runtime::evaluate::Strategy;
use dyronet_runtime::frames::{Loader, SplitFrames};
use dyronet_runtime::live::{build_policy, History, LiveBranch, LiveSource};
use dyronet_runtime::profiler::{ProfileOptions, ProfiledBranch};
use dyronet_stream::{
    simulate_with, streaming_oracle_with, NoFeatures, OracleOptions, Outcome, Schedule, SimOptions,
    StateTable, StrategyKind, StrategySpec, TablePolicy,
};
use dyronet_train::oracle::evaluate_with_progress;
use serde_json::{json, Value};

use crate::eval::stream_eval;
use crate::report::write_json;
use crate::stream_run::{load_gate, runtimes_from_profile, WithProgress};

/// The bundled bank (repository-relative; the build's copy is the fallback).
pub const BUNDLED_BANK: &str = "examples/bank/bank.toml";

/// The strategies `--extra-strategy` takes: per-frame policies that need no other bank (another
/// router is `--extra-router`; mean-diff, random, moe and every fixed branch already run).
const EXTRA_KINDS: [StrategyKind; 4] = [
    StrategyKind::Fixed,
    StrategyKind::Random,
    StrategyKind::Table,
    StrategyKind::StateTable,
];

/// Settings of the streaming comparison.
#[derive(Debug, Clone)]
pub struct StreamDemo {
    pub out: PathBuf,
    pub bank: Option<PathBuf>,
    pub quick: bool,
    pub runs: usize,
    pub world_seed: u64,
    pub sequences: usize,
    pub frames: usize,
    /// A preset name or a profile file; `None`: the bank router's, else measured.
    pub latency_profile: Option<String>,
    /// More routers over the same branches, `LABEL=BANK.toml`: each runs as strategy
    /// `router[LABEL]` (only the router of that bank is used).
    pub extra_routers: Vec<String>,
    /// More per-frame strategies, `LABEL=STRATEGY` (fixed:K, random:SEED, table:FILE.json,
    /// state-table:FILE.json): each runs as strategy LABEL, and gets the paired intervals the
    /// routers get (LABEL minus every other strategy).
    pub extra_strategies: Vec<String>,
    /// Leave out the offline next-frame proxy (the paper's offline metric, a second pass over
    /// every frame with every branch).
    pub no_offline: bool,
    /// Clip length of the bootstrap intervals, seconds.
    pub clip_s: f64,
    /// Where the networks run (the flag, for a bank's per-branch devices) and the command's
    /// resolved device.
    pub device: crate::device::DeviceArg,
    pub resolved: tch::Device,
    /// The branches' inference form.
    pub precision: crate::precision::PrecisionArgs,
}

fn bank_path(b: &Option<PathBuf>) -> anyhow::Result<PathBuf> {
    if let Some(p) = b {
        anyhow::ensure!(p.is_file(), "--bank {}: no such file", p.display());
        return Ok(p.clone());
    }
    let here = PathBuf::from(BUNDLED_BANK);
    if here.is_file() {
        return Ok(here);
    }
    let built = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(BUNDLED_BANK);
    anyhow::ensure!(
        built.is_file(),
        "the bundled bank {BUNDLED_BANK} is missing (run from the repository root, or give --bank)"
    );
    Ok(built)
}

/// The demo's bank (--bank, else the bundled one) in the inference form asked for.
fn load_bank(d: &StreamDemo) -> anyhow::Result<(PathBuf, Bank)> {
    let bp = bank_path(&d.bank)?;
    let bank = d
        .device
        .load_bank_on(&bp, d.resolved)
        .with_context(|| format!("bank {}", bp.display()))?;
    Ok((bp, d.precision.prepare_bank(bank)?))
}

/// The profile's label, with the cross-profile note when there is one.
fn profile_line(prof: &dyronet_stream::LatencyProfile, cross: &Option<String>) -> String {
    format!(
        "{}{}",
        prof.label(),
        cross
            .as_deref()
            .map(|c| format!(" ({c})"))
            .unwrap_or_default()
    )
}

pub fn run(d: &StreamDemo) -> anyhow::Result<Value> {
    let t0 = Instant::now();
    tch::set_num_threads(1);
    std::fs::create_dir_all(&d.out)
        .with_context(|| format!("cannot create {}", d.out.display()))?;
    // 1. The world.
    let (seqs, frames) = (d.sequences, d.frames);
    anyhow::ensure!(
        seqs >= 1 && frames >= 2,
        "the demo world needs at least 1 sequence of 2 frames (got --sequences {seqs} --frames {frames})"
    );
    let (h, w) = if d.quick { (160, 256) } else { (320, 512) };
    let cfg = SynthConfig {
        sequences: seqs,
        frames,
        width: w,
        height: h,
        seed: d.world_seed,
        split_ratio: 0.0,
        jpeg_quality: 88,
        // Time-varying driving: a 4 s clip sees several motion states, for the router to follow
        // (the classic schedule held one state per clip at this length).
        schedule: ScheduleMode::Varying,
    };
    let root = d.out.join("world");
    // The overall progress: one unit per stage (world, latency profile, each strategy, offline
    // proxy, plots and frames); each stage draws its own bar below it.
    let stages = crate::progress::bar(4, "demo", "stages");
    stages.set_message("synthetic world");
    let world_bar = crate::progress::bar((seqs * frames) as u64, "world", "frames");
    let s = synth::generate(&cfg, &root, true, &|p: synth::Progress| {
        world_bar.set_position(p.done as u64)
    });
    world_bar.finish();
    let s = s.with_context(|| format!("generating the synthetic world in {}", root.display()))?;
    stages.inc(1);
    stages.println(format!(
        "demo: synthetic world: {} frames at {h}x{w} (seed {}, {} schedule), {} val sequences, in {:.1} s",
        s.frames,
        cfg.seed,
        cfg.schedule,
        cfg.sequences - cfg.train_count(),
        t0.elapsed().as_secs_f64()
    ));
    let ann = synth::annotation_path(&root, "val");
    let gt = CocoGt::read(&ann)?;
    // 2. The bank: branches, router and (when present) the MoE gate, every branch at one size.
    let (bp, bank) = load_bank(d)?;
    // The MoE gate (SPEC §2.3): moe_gate.safetensors beside the bank when there is one (an
    // independently trained gate), else the trained router; none without either.
    let gate_file = bp
        .parent()
        .unwrap_or(Path::new("."))
        .join("moe_gate.safetensors");
    let gate = if gate_file.is_file() || bank.router.is_some() {
        Some(load_gate(None, &bp, &bank)?)
    } else {
        None
    };
    let gate_kind = if gate_file.is_file() {
        "moe_gate.safetensors"
    } else if gate.is_some() {
        "the router"
    } else {
        "no"
    };
    let size = if d.quick { (160, 256) } else { (h, w) };
    let names: Vec<String> = bank.branches.iter().map(|b| b.name.clone()).collect();
    let mut extra: Vec<(String, Bank)> = Vec::new();
    for e in &d.extra_routers {
        let (label, file) = e
            .split_once('=')
            .with_context(|| format!("--extra-router {e}: expected LABEL=BANK.toml"))?;
        let b = Bank::load(Path::new(file), bank.home_device())
            .with_context(|| format!("--extra-router {e}"))?;
        let theirs: Vec<&str> = b.branches.iter().map(|x| x.name.as_str()).collect();
        anyhow::ensure!(
            theirs == names.iter().map(String::as_str).collect::<Vec<_>>(),
            "--extra-router {e}: its branches ({}) are not the bank's ({})",
            theirs.join(", "),
            names.join(", ")
        );
        anyhow::ensure!(
            b.router.is_some(),
            "--extra-router {e}: the bank has no router weights"
        );
        extra.push((label.to_string(), b));
    }
    // The extra strategies, checked (and their files read) before any network runs.
    let mut extra_st: Vec<(String, String)> = Vec::new();
    for e in &d.extra_strategies {
        let (label, st) = e
            .split_once('=')
            .with_context(|| format!("--extra-strategy {e}: expected LABEL=STRATEGY"))?;
        let label = label.trim();
        anyhow::ensure!(
            !label.is_empty(),
            "--extra-strategy {e}: the label before \"=\" is empty"
        );
        // The report tells the routers' rows by their "router" prefix.
        anyhow::ensure!(
            !label.starts_with("router"),
            "--extra-strategy {e}: labels starting with \"router\" name the routers' rows; choose another LABEL"
        );
        let spec = StrategySpec::parse_supported(st, &EXTRA_KINDS, "--extra-strategy")
            .with_context(|| format!("--extra-strategy {e}"))?;
        // Read the file now: a bad table should fail before minutes of networks.
        let check: anyhow::Result<()> = match &spec {
            StrategySpec::Table(f) => TablePolicy::read(f, &names).map(|_| ()).map_err(Into::into),
            StrategySpec::StateTable(f) => StateTable::read(f)
                .and_then(|t| t.policy(&names, &gt, &f.display().to_string()))
                .map(|_| ())
                .map_err(Into::into),
            StrategySpec::Fixed(b) => b.resolve(&names).map(|_| ()).map_err(Into::into),
            _ => Ok(()),
        };
        check.with_context(|| format!("--extra-strategy {e}"))?;
        extra_st.push((label.to_string(), spec.to_string()));
    }
    let k = names.len();
    stages.println(format!(
        "demo: bank {}: branches {} at {}x{}, router {}, MoE gate {}",
        bp.display(),
        names.join(", "),
        size.0,
        size.1,
        if bank.router.is_some() { "yes" } else { "no" },
        gate_kind
    ));
    // 3. Latency profile on this machine.
    stages.set_message("latency profile");
    let DemoProfile {
        prof,
        name: prof_name,
        cross,
    } = demo_profile(d, &bank, size)?;
    stages.println(format!(
        "demo: latency profile {}",
        profile_line(&prof, &cross)
    ));
    stages.inc(1);
    // 4. Every strategy under simulated streaming.
    let frames_t = SplitFrames::of(&gt, &ann, &root)?;
    let loader = Rc::new(RefCell::new(Loader::new(frames_t).on(bank.home_device())));
    // The SPEC §6.3 (1).5 live history; outputs memoised by what determines them, so the sweep
    // computes each distinct output once.
    let history = History::Processed;
    let live_branches = LiveBranch::of_bank(&bank, size);
    let mut live = LiveSource::new(loader.clone(), live_branches, 0.01, 0.65, history)
        .with_moe(gate.as_ref().map(|g| &g.net))
        .memoize();
    let params: Vec<i64> = bank.branches.iter().map(|b| b.num_params()).collect();
    let (_, largest) = smallest_largest(&params);
    // (label, strategy, the bank whose router a router strategy uses)
    let mut strategies: Vec<(String, String, &Bank)> = (0..k)
        .map(|i| (format!("fixed:{}", names[i]), format!("fixed:{i}"), &bank))
        .collect();
    for st in ["random", "mean-diff"] {
        strategies.push((st.to_string(), st.to_string(), &bank));
    }
    if bank.router.is_some() {
        strategies.push(("router".into(), "router".into(), &bank));
    }
    for (label, b) in &extra {
        strategies.push((format!("router[{label}]"), "router".into(), b));
    }
    for (label, st) in &extra_st {
        strategies.push((label.clone(), st.clone(), &bank));
    }
    {
        let mut seen = std::collections::BTreeSet::new();
        for (label, _, _) in &strategies {
            anyhow::ensure!(
                seen.insert(label.as_str()) && label != "streaming-oracle" && label != "moe",
                "two strategies are labelled \"{label}\": give --extra-strategy / --extra-router another LABEL"
            );
        }
    }
    if gate.is_some() {
        strategies.push(("moe".into(), "moe".into(), &bank));
    }
    // The simulator's branch list for moe: the bank's, plus the mixture as one more "branch"
    // (only there: random draws from the list it is given).
    let mut moe_names = names.clone();
    moe_names.push("moe".into());
    let motion: HashMap<i64, String> = gt
        .images
        .iter()
        .map(|im| {
            let m = im
                .extra
                .get("motion_state")
                .and_then(Value::as_str)
                .unwrap_or("?");
            (im.id, m.to_string())
        })
        .collect();
    let speed: HashMap<i64, f64> = gt
        .images
        .iter()
        .map(|im| {
            (
                im.id,
                im.extra
                    .get("ego_speed_mps")
                    .and_then(Value::as_f64)
                    .unwrap_or(f64::NAN),
            )
        })
        .collect();
    let seq_ids = loader.borrow().frames.image_ids();
    let mut rows = Vec::new();
    let mut sims = BTreeMap::new();
    stages.set_length(2 + strategies.len() as u64 + 3);
    for (label, st, rbank) in &strategies {
        let label = label.clone();
        stages.set_message(format!("strategy {label}"));
        let spec = StrategySpec::parse(st)?;
        let mut pol = build_policy(
            &spec,
            &names,
            &params,
            Some(*rbank),
            &loader,
            size,
            history,
            &gt,
        )?;
        let (runtimes, _) = runtimes_from_profile(&prof, &names, &spec, false, 0)?;
        let sim_names = if spec == StrategySpec::Moe {
            &moe_names
        } else {
            &names
        };
        let seqs_now = loader.borrow().frames.seqs.clone();
        let mut tracked = WithProgress::new(&mut live, &seqs_now, &label);
        let sim = simulate_with(
            &gt,
            sim_names,
            &runtimes,
            pol.as_mut(),
            &NoFeatures,
            &mut tracked,
            &SimOptions {
                fps: 30.0,
                schedule: Schedule::latest(),
            },
        );
        tracked.bar.finish();
        let sim = sim?;
        let ev = stream_eval(&gt, &sim.results, &StreamOptions::default(), &label)?;
        rows.push(strategy_row(
            &label,
            &sim,
            &ev.summary.stats,
            k,
            &seq_ids,
            &motion,
        ));
        let s = &ev.summary.stats;
        stages.inc(1);
        stages.println(format!(
            "demo: {label:<22} sAP {:.4}  mean latency {:.1} ms  ({:.0} s so far, {} network runs)",
            s[0],
            sim.mean_runtime_s().unwrap_or(f64::NAN) * 1e3,
            t0.elapsed().as_secs_f64(),
            live.memoized()
        ));
        sims.insert(label, sim);
    }
    // The streaming oracle: with hindsight, a branch per window of 4 frames through the same
    // simulator and clock (an estimate of the headroom, not a bound).
    stages.set_message("streaming oracle");
    let ospec = StrategySpec::StreamingOracle { window: 4 };
    let (oruntimes, _) = runtimes_from_profile(&prof, &names, &ospec, false, 0)?;
    // Progress in decided windows (the search replays each sequence many times, so a bar over
    // frames would run back and forth).
    let windows: Vec<u64> = loader
        .borrow()
        .frames
        .seqs
        .iter()
        .map(|s| s.len().div_ceil(4) as u64)
        .collect();
    let before: Vec<u64> = windows
        .iter()
        .scan(0, |acc, &w| {
            let b = *acc;
            *acc += w;
            Some(b)
        })
        .collect();
    let obar = crate::progress::bar(windows.iter().sum(), "streaming-oracle", "windows");
    let o = streaming_oracle_with(
        &gt,
        &names,
        &oruntimes,
        &mut live,
        &SimOptions {
            fps: 30.0,
            schedule: Schedule::latest(),
        },
        &OracleOptions::with_window(4),
        &mut |p: &dyronet_stream::OracleProgress| {
            obar.set_position(before.get(p.sequence_index).copied().unwrap_or(0) + p.window as u64)
        },
    );
    obar.finish();
    let o = o?;
    write_json(
        &d.out.join("streaming_oracle_table.json"),
        &o.table.to_json(&names)?,
    )?;
    let ev = stream_eval(
        &gt,
        &o.simulation.results,
        &StreamOptions::default(),
        "streaming-oracle",
    )?;
    rows.push(strategy_row(
        "streaming-oracle",
        &o.simulation,
        &ev.summary.stats,
        k,
        &seq_ids,
        &motion,
    ));
    stages.inc(1);
    stages.println(format!(
        "demo: {:<22} sAP {:.4}  ({:.0} s so far, {} network runs)",
        "streaming-oracle",
        ev.summary.stats[0],
        t0.elapsed().as_secs_f64(),
        live.memoized()
    ));
    sims.insert("streaming-oracle".to_string(), o.simulation);
    // Statistics: 95 % paired bootstrap intervals over clips, sAP per motion state.
    stages.set_message("bootstrap intervals");
    let extra_labels: Vec<String> = extra_st.iter().map(|(l, _)| l.clone()).collect();
    let stats = statistics(&gt, &rows, &sims, d.clip_s, &extra_labels)?;
    for (r, st) in rows.iter_mut().zip(&stats.per_row) {
        if let Some(o) = r.as_object_mut() {
            for (k, v) in st {
                o.insert(k.clone(), v.clone());
            }
        }
    }
    // 5. Table, JSON, plots, frames.
    let header = format!(
        "Streaming comparison on a synthetic world ({} val sequences x {frames} frames at {h}x{w}, 30 fps, world seed {}),\nsimulated clock, latency profile {}{}, scheduler latest, eta 0, history processed (SPEC §6.3 (1).5).\nBank {}: branches {} at {}x{}; moe runs every branch (share column \"moe\").\n\n",
        cfg.sequences - cfg.train_count(),
        cfg.seed,
        prof.label(),
        cross.as_deref().map(|c| format!("; {c}")).unwrap_or_default(),
        bp.display(),
        names.join(", "),
        size.0,
        size.1
    );
    let mut txt = header + &streaming_table(&rows, &names, largest) + &stats.text;
    // 6. The paper's metric for the same bank: the offline next-frame proxy of every strategy
    // (every frame processed, no latency), through `eval dyronet`'s evaluation.
    let offline = if d.no_offline {
        stages.inc(1);
        None
    } else {
        let val = dyronet_train::data::FrameSet::load(&root, "val", size, |_, _| true)
            .map_err(anyhow::Error::msg)
            .with_context(|| format!("{} split val", root.display()))?;
        let offline_strategies: Vec<Strategy> =
            Strategy::all(k, bank.router.is_some(), gate.is_some(), 0);
        stages.set_message("offline proxy");
        let eval_bar = crate::progress::bar(0, "offline proxy", "frames");
        let offline = evaluate_with_progress(
            &bank,
            &val,
            0,
            &offline_strategies,
            gate.as_ref(),
            &|d, t| {
                eval_bar.set_length(t as u64);
                eval_bar.set_position(d as u64);
            },
        );
        eval_bar.finish();
        let offline = offline?;
        stages.inc(1);
        txt += &format!(
            "\nOffline next-frame proxy (the paper's metric: frame t's output scored on frame t+1, every frame processed; AP in %):\n{}",
            offline.table()
        );
        if let (Some(r), Some(f)) = (offline.router_ms, offline.router_overhead) {
            txt += &format!(
                "router {r:.3} ms/frame = {:.2} % of the fastest branch's forward\n",
                100.0 * f
            );
        }
        stages.println(format!(
            "demo: offline proxy of {} strategies ({:.0} s so far)",
            offline_strategies.len(),
            t0.elapsed().as_secs_f64()
        ));
        Some(offline)
    };
    stages.set_message("plots and frames");
    std::fs::write(d.out.join("summary.txt"), &txt)
        .with_context(|| format!("cannot write {}", d.out.join("summary.txt").display()))?;
    let charts = Charts {
        out: &d.out,
        names: &names,
        largest,
        seq_ids: &seq_ids,
        motion: &motion,
        speed: &speed,
    };
    charts.strategies(&rows, &prof)?;
    if let Some(r) = &bank.router {
        charts.router_probability(&r.net, &loader, size)?;
    }
    charts.frame_differences(&loader)?;
    charts.timelines(&sims)?;
    let seq_names = gt.sequences.clone().unwrap_or_default();
    // Annotated frames: a few outputs of the router run (mean-diff without a router).
    let fdir = d.out.join("frames");
    std::fs::create_dir_all(&fdir).with_context(|| format!("cannot create {}", fdir.display()))?;
    let mut written = Vec::new();
    if let Some(sim) = sims.get("router").or_else(|| sims.get("mean-diff")) {
        let tr = &sim.traces[0];
        let em: Vec<_> = tr
            .steps
            .iter()
            .filter(|s| s.outcome == Outcome::Emitted)
            .collect();
        for j in 0..4usize.min(em.len()) {
            let s = em[j * em.len() / 4.min(em.len())];
            let id = seq_ids[0][s.frame];
            // The output the run scored for this frame.
            let seq0 = seq_names.first().cloned().unwrap_or_default();
            let out = sim
                .results
                .get(&seq0)
                .with_context(|| format!("no results for {seq0}"))?;
            let pos = out
                .input_fidx
                .iter()
                .position(|&f| f == s.frame as i64)
                .with_context(|| format!("no output of frame {}", s.frame))?;
            let o = out.results[pos].clone();
            let path = loader.borrow().frames.seqs[0][s.frame].1.clone();
            let p = fdir.join(format!("seq0_frame{:03}.png", s.frame));
            annotate(
                &path,
                &o,
                &gt,
                &format!(
                    "{} · frame {} · branch {} · ego {:.1} m/s {}",
                    seq_names
                        .first()
                        .map(|x| &x[..x.len().min(8)])
                        .unwrap_or(""),
                    s.frame,
                    names[s.branch],
                    speed.get(&id).copied().unwrap_or(f64::NAN),
                    motion.get(&id).map(String::as_str).unwrap_or("")
                ),
                &p,
            )?;
            written.push(p.display().to_string());
        }
    }
    let summary = json!({
        "world": {"sequences": cfg.sequences, "val_sequences": cfg.sequences - cfg.train_count(), "frames": frames, "size": [h, w], "seed": cfg.seed},
        "bank": bp.display().to_string(),
        "branches": names,
        "scheduler": "latest",
        "clock": "simulated",
        "latency_profile": {"name": prof_name, "label": prof.label(), "router_trained_for": bank.router_profile, "cross_profile": cross.is_some()},
        "strategies": rows,
        "offline_proxy": offline.as_ref().map(serde_json::to_value).transpose()?,
        "bootstrap": stats.settings,
        "streaming_oracle": stats.oracle,
        "profile": "profile.json",
        "frames": written,
        "seconds": t0.elapsed().as_secs_f64(),
    });
    write_json(&d.out.join("summary.json"), &summary)?;
    stages.inc(1);
    stages.finish();
    println!("\n{txt}");
    println!(
        "wrote {}/summary.{{txt,json}}, sap.png, sap_vs_latency.png, latency.png, frame_diff*.png, router_probability.png, choice_*.png, frames/, profile.json ({:.0} s)",
        d.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(summary)
}

/// One strategy's row of the summary: the six sAP stats, latency, outputs and branch shares
/// (overall and per motion state).
fn strategy_row(
    label: &str,
    sim: &dyronet_stream::Simulation,
    s: &[f64],
    k: usize,
    seq_ids: &[Vec<i64>],
    motion: &HashMap<i64, String>,
) -> Value {
    let per = sim.outputs_per_branch();
    let n = sim.outputs().max(1) as f64;
    let mut by_state: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (tr, ids) in sim.traces.iter().zip(seq_ids) {
        for st in tr.steps.iter().filter(|s| s.outcome == Outcome::Emitted) {
            let m = motion.get(&ids[st.frame]).cloned().unwrap_or_default();
            let c = by_state.entry(m).or_insert_with(|| vec![0; k + 1]);
            if st.branch < c.len() {
                c[st.branch] += 1;
            }
        }
    }
    let st_json: serde_json::Map<String, Value> = by_state
        .iter()
        .map(|(m, c)| {
            let t = c.iter().sum::<usize>().max(1) as f64;
            (
                m.clone(),
                json!(c.iter().map(|&x| x as f64 / t).collect::<Vec<_>>()),
            )
        })
        .collect();
    json!({
        "strategy": label,
        "sap": s[0], "sap50": s[1], "sap75": s[2], "saps": s[3], "sapm": s[4], "sapl": s[5],
        "mean_latency_ms": sim.mean_runtime_s().map(|r| r * 1e3),
        "outputs": sim.outputs(),
        "shares": per.iter().map(|&x| x as f64 / n).collect::<Vec<_>>(),
        "shares_by_motion_state": st_json,
    })
}

/// The demo's statistics.
struct Statistics {
    /// Per row: fields to add (`sap_interval`, `router_minus`, `sap_by_motion_state`).
    per_row: Vec<serde_json::Map<String, Value>>,
    /// The streaming oracle against the best fixed branch, overall and per motion state.
    oracle: Value,
    settings: Value,
    text: String,
}

/// 95 % paired bootstrap intervals over clips of `clip_s` seconds (2000 replicates, seed 0): each
/// strategy's sAP, and each router (every `router*` row) and each of the `extras` (the
/// `--extra-strategy` labels) minus every other strategy; sAP per motion state; the streaming
/// oracle minus the best fixed branch, with each router's and extra strategy's gain per state.
fn statistics(
    gt: &CocoGt,
    rows: &[Value],
    sims: &BTreeMap<String, dyronet_stream::Simulation>,
    clip_s: f64,
    extras: &[String],
) -> anyhow::Result<Statistics> {
    use dyronet_eval::bootstrap::{
        clip_frames, image_ids_where, subset_summary, BootstrapOptions, Clips, Replicates,
    };
    let index = dyronet_eval::CocoIndex::new(gt)?;
    let labels: Vec<String> = rows
        .iter()
        .map(|r| r["strategy"].as_str().unwrap_or("").to_string())
        .collect();
    let mut evals = Vec::with_capacity(labels.len());
    for l in &labels {
        let sim = sims
            .get(l)
            .with_context(|| format!("internal: no simulation of {l}"))?;
        let paired = dyronet_eval::stream::pair(gt, &sim.results, &StreamOptions::default(), l)?;
        evals.push(dyronet_eval::stream::image_evaluation(&index, &paired));
    }
    let fps = 30.0; // the demo world and its simulated clock run at 30 FPS
    let clips = Clips::from_sequences(gt, &index, clip_frames(clip_s, fps)?)?;
    let bopts = BootstrapOptions::default();
    let reps = Replicates::compute(&evals.iter().collect::<Vec<_>>(), &clips, &bopts)?;
    let ap = |iv: &dyronet_eval::bootstrap::Intervals| {
        let a = iv.get("AP");
        json!({
            "estimate": a.and_then(|x| x.estimate),
            "lo": a.and_then(|x| x.lo),
            "hi": a.and_then(|x| x.hi),
            "replicates_used": a.map(|x| x.replicates_used),
        })
    };
    let states = ["stop", "straight", "turning"];
    let state_ids: Vec<(&str, Vec<i64>)> = states
        .iter()
        .map(|s| (*s, image_ids_where(gt, "motion_state", s)))
        .filter(|(_, v)| !v.is_empty())
        .collect();
    let routers: Vec<usize> = (0..labels.len())
        .filter(|&i| labels[i].starts_with("router"))
        .collect();
    let extra_rows: Vec<usize> = (0..labels.len())
        .filter(|&i| extras.contains(&labels[i]))
        .collect();
    // Every row whose differences against the others are reported: routers, then the extras.
    let compared: Vec<usize> = routers.iter().chain(&extra_rows).copied().collect();
    let mut per_row = Vec::with_capacity(labels.len());
    let mut by_state_sap: Vec<BTreeMap<String, f64>> = Vec::new();
    let mut text = format!(
        "\n95 % paired bootstrap intervals over {} clips of {} frames ({} replicates):\n",
        clips.len(),
        clips.clip_frames(),
        bopts.replicates
    );
    for (i, l) in labels.iter().enumerate() {
        let mut m = serde_json::Map::new();
        m.insert("sap_interval".into(), ap(&reps.single(i)));
        let mut minus = serde_json::Map::new();
        let mut extra_minus = serde_json::Map::new();
        for &r in compared.iter().filter(|&&r| r != i) {
            let d = reps.difference(r, i);
            if routers.contains(&r) {
                minus.insert(labels[r].clone(), ap(&d));
            } else {
                extra_minus.insert(labels[r].clone(), ap(&d));
            }
            let a = d.get("AP");
            if let (Some(e), Some(lo), Some(hi)) = (
                a.and_then(|x| x.estimate),
                a.and_then(|x| x.lo),
                a.and_then(|x| x.hi),
            ) {
                text += &format!(
                    "  {} − {l}: {e:+.4} [{lo:+.4}, {hi:+.4}]{}\n",
                    labels[r],
                    if lo > 0.0 {
                        "  (above zero)"
                    } else if hi < 0.0 {
                        "  (below zero)"
                    } else {
                        ""
                    }
                );
            }
        }
        if !minus.is_empty() {
            m.insert("router_minus".into(), Value::Object(minus));
        }
        if !extra_minus.is_empty() {
            m.insert("extra_minus".into(), Value::Object(extra_minus));
        }
        let mut bs = BTreeMap::new();
        for (st, ids) in &state_ids {
            let sm = subset_summary(&evals[i], &index, ids)?;
            bs.insert(st.to_string(), sm.stats[0]);
        }
        m.insert("sap_by_motion_state".into(), json!(bs));
        by_state_sap.push(bs);
        per_row.push(m);
    }
    // The oracle against the best fixed branch (overall by sAP; per state, the best fixed there).
    let fixed: Vec<usize> = (0..labels.len())
        .filter(|&i| labels[i].starts_with("fixed:"))
        .collect();
    let oracle_i = labels.iter().position(|l| l == "streaming-oracle");
    let mut oracle = Value::Null;
    if let (Some(oi), false) = (oracle_i, fixed.is_empty()) {
        let sap = |i: usize| rows[i]["sap"].as_f64().unwrap_or(f64::NAN);
        let best = fixed
            .iter()
            .copied()
            .max_by(|&a, &b| sap(a).total_cmp(&sap(b)))
            .expect("a fixed branch");
        let d = reps.difference(oi, best);
        let mut st = serde_json::Map::new();
        text += &format!(
            "\nStreaming oracle (window 4) − best fixed ({}): {:+.4} {}\n",
            labels[best],
            sap(oi) - sap(best),
            d.get("AP")
                .and_then(|a| a.lo.zip(a.hi))
                .map(|(lo, hi)| format!("[{lo:+.4}, {hi:+.4}]"))
                .unwrap_or_default()
        );
        // The share of the oracle's headroom each extra strategy captures.
        let mut extra_json = serde_json::Map::new();
        for &e in &extra_rows {
            let de = reps.difference(e, best);
            let (gain, head) = (sap(e) - sap(best), sap(oi) - sap(best));
            let share = (head > 0.0).then(|| gain / head);
            text += &format!(
                "  {} − best fixed: {gain:+.4} {}{}\n",
                labels[e],
                de.get("AP")
                    .and_then(|a| a.lo.zip(a.hi))
                    .map(|(lo, hi)| format!("[{lo:+.4}, {hi:+.4}]"))
                    .unwrap_or_default(),
                share
                    .map(|x| format!(": {:.0} % of the oracle's headroom", 100.0 * x))
                    .unwrap_or_default()
            );
            extra_json.insert(
                labels[e].clone(),
                json!({"minus_best_fixed": ap(&de), "share_of_headroom": share}),
            );
        }
        for (s, _) in &state_ids {
            let best_here = fixed
                .iter()
                .copied()
                .max_by(|&a, &b| by_state_sap[a][*s].total_cmp(&by_state_sap[b][*s]))
                .expect("a fixed branch");
            let g = by_state_sap[oi][*s] - by_state_sap[best_here][*s];
            let router_share = routers.first().map(|&r| {
                let rg = by_state_sap[r][*s] - by_state_sap[best_here][*s];
                (
                    rg,
                    if g > 0.0 && rg >= 0.0 {
                        Some(rg / g)
                    } else {
                        None
                    },
                )
            });
            text += &format!(
                "  {s:<9} oracle {:.4}, best fixed {} {:.4}: headroom {g:+.4}{}\n",
                by_state_sap[oi][*s],
                labels[best_here],
                by_state_sap[best_here][*s],
                router_share
                    .map(|(rg, sh)| format!(
                        "; router {rg:+.4}{}",
                        sh.map(|x| format!(" ({:.0} % of the headroom)", 100.0 * x))
                            .unwrap_or_default()
                    ))
                    .unwrap_or_default()
            );
            // Each extra strategy's gain over the best fixed branch here, on the same line.
            let mut extra_gain = serde_json::Map::new();
            if !extra_rows.is_empty() {
                text.pop(); // the line's "\n"
                for &e in &extra_rows {
                    let eg = by_state_sap[e][*s] - by_state_sap[best_here][*s];
                    text += &format!("; {} {eg:+.4}", labels[e]);
                    extra_gain.insert(labels[e].clone(), json!(eg));
                }
                text += "\n";
            }
            st.insert(
                s.to_string(),
                json!({"oracle": by_state_sap[oi][*s], "best_fixed": labels[best_here], "best_fixed_sap": by_state_sap[best_here][*s], "headroom": g,
                       "router_gain": router_share.map(|x| x.0), "extra_gain": extra_gain}),
            );
        }
        oracle = json!({
            "window": 4,
            "best_fixed": labels[best],
            "minus_best_fixed": ap(&d),
            "by_motion_state": st,
            "extra_strategies": extra_json,
            "note": "an estimate of the headroom (a greedy hindsight search on a per-window AP stand-in, scored by true sAP), not a bound",
        });
    }
    Ok(Statistics {
        per_row,
        oracle,
        settings: json!({"clips": clips.len(), "clip_frames": clips.clip_frames(), "replicates": bopts.replicates, "seed": bopts.seed, "level_percent": bopts.level_percent, "interval": "percentile, paired (the same replicates for every strategy)"}),
        text,
    })
}

/// The streaming table, the router's differences and the largest branch's share per motion state.
fn streaming_table(rows: &[Value], names: &[String], largest: usize) -> String {
    let mut txt = String::new();
    txt += &format!(
        "{:<22} {:>8} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7}  {}\n",
        "strategy", "lat ms", "sAP", "sAP50", "sAP75", "sAPs", "sAPm", "sAPl", "share per branch"
    );
    for r in rows {
        let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
        let shares: Vec<String> = r["shares"]
            .as_array()
            .map(|a| {
                a.iter()
                    .map(|x| format!("{:.0}%", x.as_f64().unwrap_or(0.0) * 100.0))
                    .collect()
            })
            .unwrap_or_default();
        txt += &format!(
            "{:<22} {:>8.1} {:>7.4} {:>7.4} {:>7.4} {:>7.4} {:>7.4} {:>7.4}  {}\n",
            r["strategy"].as_str().unwrap_or(""),
            f("mean_latency_ms"),
            f("sap"),
            f("sap50"),
            f("sap75"),
            f("saps"),
            f("sapm"),
            f("sapl"),
            shares.join(" / ")
        );
    }
    if let Some(router) = rows.iter().find(|r| r["strategy"] == "router") {
        let mine = router["sap"].as_f64().unwrap_or(f64::NAN);
        let vs: Vec<String> = rows
            .iter()
            .filter(|r| r["strategy"] != "router")
            .map(|r| {
                let other = r["sap"].as_f64().unwrap_or(f64::NAN);
                format!(
                    "{} {:+.4}",
                    r["strategy"].as_str().unwrap_or(""),
                    mine - other
                )
            })
            .collect();
        txt += &format!(
            "\nsAP of the router minus each other strategy (> 0: the router is better): {}.\n",
            vs.join(", ")
        );
    }
    txt += &format!(
        "\nShare of the largest branch ({}) per motion state:\n",
        names[largest]
    );
    for r in rows {
        let by: Vec<String> = r["shares_by_motion_state"]
            .as_object()
            .map(|m| {
                m.iter()
                    .map(|(k, v)| format!("{k} {:.0}%", v[largest].as_f64().unwrap_or(0.0) * 100.0))
                    .collect()
            })
            .unwrap_or_default();
        txt += &format!(
            "  {:<22} {}\n",
            r["strategy"].as_str().unwrap_or(""),
            by.join(", ")
        );
    }
    txt
}

/// What the demo's charts are drawn from.
struct Charts<'a> {
    out: &'a Path,
    names: &'a [String],
    largest: usize,
    seq_ids: &'a [Vec<i64>],
    motion: &'a HashMap<i64, String>,
    speed: &'a HashMap<i64, f64>,
}

impl Charts<'_> {
    /// sap.png, latency.png (the profile's forward samples) and sap_vs_latency.png.
    fn strategies(
        &self,
        rows: &[Value],
        prof: &dyronet_stream::LatencyProfile,
    ) -> anyhow::Result<()> {
        let labels: Vec<String> = rows
            .iter()
            .map(|r| r["strategy"].as_str().unwrap_or("").to_string())
            .collect();
        let saps: Vec<f64> = rows
            .iter()
            .map(|r| r["sap"].as_f64().unwrap_or(0.0))
            .collect();
        plot::bar_chart(
            "sAP per strategy (simulated streaming)",
            &labels,
            &saps,
            &self.out.join("sap.png"),
        )?;
        let series: Vec<(String, Vec<f64>)> = self
            .names
            .iter()
            .map(|n| {
                let v: Vec<f64> = prof
                    .branches
                    .get(n)
                    .map(|b| b.forward.samples_s.iter().map(|x| x * 1e3).collect())
                    .unwrap_or_default();
                (n.clone(), v)
            })
            .collect();
        plot::histograms(
            "Forward latency per branch",
            &series,
            &self.out.join("latency.png"),
        )?;
        let points: Vec<(String, f64, f64)> = rows
            .iter()
            .map(|r| {
                (
                    r["strategy"].as_str().unwrap_or("").to_string(),
                    r["mean_latency_ms"].as_f64().unwrap_or(0.0),
                    r["sap"].as_f64().unwrap_or(0.0),
                )
            })
            .collect();
        plot::scatter(
            "sAP vs mean latency per strategy (simulated streaming)",
            "mean latency (ms)",
            "sAP",
            &points,
            &self.out.join("sap_vs_latency.png"),
        )?;
        Ok(())
    }

    /// router_probability.png: the router's probability of the largest branch on every frame
    /// (ΔI_t against the true previous frame, one resize per frame), beside the ego speed.
    fn router_probability(
        &self,
        net: &dyronet_router::SpeedRouter,
        loader: &Rc<RefCell<Loader>>,
        size: (usize, usize),
    ) -> anyhow::Result<()> {
        let vmax = self
            .speed
            .values()
            .copied()
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max)
            .max(1e-9);
        let mut series = Vec::new();
        for (i, ids) in self.seq_ids.iter().enumerate() {
            let mut p = Vec::with_capacity(ids.len());
            let mut hist = RouterHistory::for_router(net);
            for f in 0..ids.len() {
                let (x, _) = loader.borrow_mut().get(i, f, size.0, size.1)?;
                let o = hist.route(net, &x);
                let probs = Vec::<f32>::try_from(o.probs.view(-1))?;
                p.push((f as f64, f64::from(probs[self.largest])));
            }
            series.push((format!("P({}) seq {i}", self.names[self.largest]), p));
            let v: Vec<(f64, f64)> = ids
                .iter()
                .enumerate()
                .filter_map(|(f, id)| {
                    let x = self.speed.get(id).copied()?;
                    x.is_finite().then_some((f as f64, x / vmax))
                })
                .collect();
            series.push((format!("speed seq {i}"), v));
        }
        plot::line_chart(
            &format!(
                "Router P({}) per frame, ego speed / {vmax:.1} m/s",
                self.names[self.largest]
            ),
            "frame",
            "P / speed",
            &series,
            &self.out.join("router_probability.png"),
        )?;
        Ok(())
    }

    /// frame_diff.png and frame_diff_abs.png: the paper's Fig. 3 curves.
    fn frame_differences(&self, loader: &Rc<RefCell<Loader>>) -> anyhow::Result<()> {
        // The paper's Fig. 3: mean frame-difference curves at full size, 200², 100² and 50².
        let fd_sizes = [None, Some(200), Some(100), Some(50)];
        let curves = loader
            .borrow()
            .frames
            .seqs
            .iter()
            .enumerate()
            .map(|(i, sq)| {
                let paths: Vec<PathBuf> = sq.iter().map(|f| f.1.clone()).collect();
                Ok((
                    format!("seq {i}"),
                    crate::analyze::frame_diff_curves(&paths, &fd_sizes)?,
                ))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        crate::analyze::frame_diff_plot(
            "Mean frame difference (signed) per frame",
            &curves,
            crate::analyze::DiffValue::Signed,
            &self.out.join("frame_diff.png"),
        )?;
        crate::analyze::frame_diff_plot(
            "Mean absolute frame difference per frame",
            &curves,
            crate::analyze::DiffValue::Abs,
            &self.out.join("frame_diff_abs.png"),
        )?;
        Ok(())
    }

    /// choice_<strategy>.png: the branch over time against the motion state and ego speed.
    fn timelines(&self, sims: &BTreeMap<String, dyronet_stream::Simulation>) -> anyhow::Result<()> {
        for st in ["router", "mean-diff", "random"] {
            let Some(sim) = sims.get(st) else { continue };
            let tl: Vec<plot::TimelineRow> = sim
                .traces
                .iter()
                .zip(self.seq_ids)
                .enumerate()
                .map(|(i, (tr, ids))| plot::TimelineRow {
                    label: format!("seq {i}"),
                    motion: ids
                        .iter()
                        .map(|id| self.motion.get(id).cloned().unwrap_or_default())
                        .collect(),
                    speed: ids
                        .iter()
                        .map(|id| self.speed.get(id).copied().unwrap_or(f64::NAN))
                        .collect(),
                    chosen: tr
                        .steps
                        .iter()
                        .filter(|s| s.outcome == Outcome::Emitted)
                        .map(|s| (s.frame, s.branch))
                        .collect(),
                })
                .collect();
            plot::timeline(
                &format!("Branch choice over time: {st}"),
                self.names,
                &tl,
                &self.out.join(format!("choice_{st}.png")),
            )?;
        }
        Ok(())
    }
}

/// The frame at `path` with output `o`'s boxes scoring 0.3 or more (labelled with their class
/// names from `gt`) and `text` on a caption band, written as PNG to `out`.
fn annotate(
    path: &Path,
    o: &StreamOutput,
    gt: &CocoGt,
    text: &str,
    out: &Path,
) -> anyhow::Result<()> {
    use dyronet_plot::frame::{Caption, Edge, FrameBox, RgbFrame};
    let mut cat_ids: Vec<i64> = gt.categories.iter().map(|c| c.id).collect();
    cat_ids.sort_unstable();
    let img = dyronet_data::preprocess::decode_file(path)?;
    let mut f = RgbFrame::from_bgr(img.width as u32, img.height as u32, &img.data)?;
    let boxes: Vec<FrameBox> = o
        .bboxes_ltrb
        .iter()
        .zip(&o.scores)
        .zip(&o.labels)
        .filter(|((_, &s), _)| s >= 0.3)
        .map(|((b, &s), &l)| FrameBox {
            ltrb: *b,
            // The colour of the category's index among the sorted ids, as detect and stream run.
            class: cat_ids.iter().position(|&c| c == l).unwrap_or(0),
            label: format!(
                "{} {s:.2}",
                gt.categories
                    .iter()
                    .find(|c| c.id == l)
                    .map_or_else(|| l.to_string(), |c| c.name.clone())
            ),
        })
        .collect();
    f.annotate(&boxes, &[Caption::new(text, Edge::Top)])?;
    Ok(plot::save_rgb_png(f.width, f.height, f.rgb, out)?)
}

/// The simulated clock's latency profile of a demo run.
struct DemoProfile {
    prof: dyronet_stream::LatencyProfile,
    /// `measured` or the preset's name.
    name: String,
    /// Set when the router was trained for another profile.
    cross: Option<String>,
}

/// Measure `bank`'s branches at `size` here (when a preset is asked for, or the router's
/// profile is one), derive the asked-for profile and write OUT/profile.json (and
/// measured_profile.json).
fn demo_profile(d: &StreamDemo, bank: &Bank, size: (usize, usize)) -> anyhow::Result<DemoProfile> {
    let bl: Vec<ProfiledBranch<'_>> = bank
        .branches
        .iter()
        .map(|b| ProfiledBranch {
            name: &b.name,
            det: &b.detector,
            size,
        })
        .collect();
    let popts = ProfileOptions {
        runs: d.runs,
        warmup: if d.quick { 1 } else { 10 },
        ..ProfileOptions::default()
    };
    // The simulated clock's profile: asked for, else the one the router was trained for; a
    // preset is derived from the profile measured here, a file is taken as it is.
    let chosen = d
        .latency_profile
        .clone()
        .or_else(|| bank.router_profile.clone())
        .unwrap_or_else(|| "measured".to_string());
    let measured = if dyronet_stream::Preset::parse(&chosen).is_some() {
        Some(crate::bench::measure(&bl, bank, &popts, "bench")?)
    } else {
        None
    };
    let prof = match &measured {
        Some(m) => crate::bench::preset_or_file(&chosen, m),
        None => dyronet_stream::LatencyProfile::read(Path::new(&chosen)).map_err(anyhow::Error::from),
    }
    .with_context(|| format!("--latency-profile {chosen}: neither a preset (measured, paper-gpu, edge) nor a readable profile"))?;
    let prof_name = prof
        .derived
        .as_ref()
        .map_or("measured".to_string(), |x| x.name.clone());
    let cross = match &bank.router_profile {
        Some(r) if bank.router.is_some() && *r != prof_name => Some(format!(
            "cross-profile evaluation: the router was trained for the {r} profile, the clock runs {prof_name}"
        )),
        _ => None,
    };
    let mut files = vec![("profile.json", &prof)];
    if let Some(m) = &measured {
        files.push(("measured_profile.json", m));
    }
    for (f, p) in files {
        std::fs::write(d.out.join(f), p.to_json())
            .with_context(|| format!("cannot write {}", d.out.join(f).display()))?;
    }
    Ok(DemoProfile {
        prof,
        name: prof_name,
        cross,
    })
}

/// `dyronet demo --video IN`: the bank's router on one's own video, streamed at the video's
/// own frame rate on the simulated clock of the demo's latency profile (the one the router was
/// trained for unless --latency-profile says otherwise); writes OUT/profile.json,
/// OUT/video_results.json (the streaming results) and OUT/video.mp4 (every frame with the output
/// the stream shows then: boxes with class names and scores, the branch that computed it, its
/// latency and deadline state).
pub fn run_video(d: &StreamDemo, video: &Path) -> anyhow::Result<()> {
    use clap::Parser;
    #[derive(Parser)]
    struct Wrap {
        #[command(flatten)]
        run: crate::stream_run::RunArgs,
    }
    tch::set_num_threads(1);
    anyhow::ensure!(video.is_file(), "--video {}: no such file", video.display());
    std::fs::create_dir_all(&d.out)
        .with_context(|| format!("cannot create {}", d.out.display()))?;
    let (bp, bank) = load_bank(d)?;
    anyhow::ensure!(
        bank.router.is_some(),
        "--video: the bank {} has no router to route the video's frames with",
        bp.display()
    );
    // The bundled bank's input size (the world it was trained on; --quick: the quick world's).
    let size = if d.quick { (160, 256) } else { (320, 512) };
    let p = demo_profile(d, &bank, size)?;
    eprintln!("demo: latency profile {}", profile_line(&p.prof, &p.cross));
    drop(bank);
    let s = |p: &Path| p.display().to_string();
    let (results, saved) = (d.out.join("video_results.json"), d.out.join("video.mp4"));
    let mut w = Wrap::try_parse_from([
        "stream-run".to_string(),
        "--bank".into(),
        s(&bp),
        "--video".into(),
        s(video),
        "--strategy".into(),
        "router".into(),
        "--profile".into(),
        s(&d.out.join("profile.json")),
        "--size".into(),
        format!("{}x{}", size.0, size.1),
        "--out".into(),
        s(&results),
        "--save-video".into(),
        s(&saved),
    ])
    .map_err(|e| anyhow::anyhow!("demo --video: {e}"))?;
    w.run.device = d.device.clone();
    w.run.precision = d.precision.clone();
    crate::stream_run::run(&w.run)?;
    println!(
        "demo: {} routed by the bank's router under the {} latency profile: results {}, annotated video {}",
        video.display(),
        p.name,
        results.display(),
        saved.display()
    );
    Ok(())
}
