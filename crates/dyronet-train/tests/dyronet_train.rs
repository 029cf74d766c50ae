//! DyRoNet training and evaluation on a tiny synthetic world (3 sequences × 12 frames at 64×96)
//! with the nano fixture checkpoints (StreamYOLO, LongShortNet) as the two branches.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dyronet_data::synth::{self, ScheduleMode, SynthConfig};
use dyronet_router::moe::{moe_combine, Gate};
use dyronet_router::Bank;
use dyronet_runtime::evaluate::Strategy;
use dyronet_runtime::FrameSet;
use dyronet_train::dyronet::{
    branch_step, e2_losses, export, lr_schedule, router_step, sp_loss, train, BranchForward,
    DyronetConfig, E2Bn, E2Time, LatencyForward, LoraBiasMode, LrPlan, MoeGate, MoeMixture, Phase,
    Quiet, RouterPrev, SpNorm, TrainData, Trainee,
};
use dyronet_train::loss::{detection_loss, HeadOutputs};
use dyronet_train::multiscale::Multiscale;
use dyronet_train::oracle::evaluate;
use tch::Tensor;

fn fixture(rel: &str) -> PathBuf {
    let p = dyronet_data::fixtures::root().join(rel);
    assert!(
        p.exists(),
        "fixture {} is missing (set DYRONET_FIXTURES or provide ../shared/fixtures)",
        p.display()
    );
    p
}

/// libtorch's generator is global: tests that initialise models (fresh router, LoRA `lora_A`) run
/// one at a time so that every run sees the generator its seed set.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// A fresh directory with the world, the bank and a config.
fn setup(name: &str, extra: &str) -> (PathBuf, DyronetConfig) {
    tch::set_num_threads(1);
    let dir = std::env::temp_dir().join(format!("dyronet-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let world = dir.join("world");
    let cfg = SynthConfig {
        sequences: 3,
        frames: 12,
        width: 96,
        height: 64,
        seed: 3,
        split_ratio: 0.7,
        jpeg_quality: 90,
        // The world these tests were written on.
        schedule: ScheduleMode::Classic,
    };
    synth::generate(&cfg, &world, true, &|_p: synth::Progress| {}).expect("synth world");
    let bank = format!(
        "[[branch]]\nname = \"sy\"\nfamily = \"streamyolo\"\nscale = \"0.33x0.25\"\nweights = {:?}\n\n\
         [[branch]]\nname = \"lsn\"\nfamily = \"longshortnet\"\nscale = \"0.33x0.25\"\nweights = {:?}\n",
        fixture("streamyolo_nano/streamyolo_nano.pth"),
        fixture("longshortnet_nano/longshortnet_nano.pth"),
    );
    std::fs::write(dir.join("bank.toml"), bank).expect("bank");
    let text = format!(
        "bank = \"bank.toml\"\n[data]\nroot = \"world\"\ninput = [64, 96]\n\
         [train]\nbatch_size = 2\nmax_iters_per_epoch = 2\nlora_rank = 2\nbranch_lr = 0.0001\n{extra}\n\
         [latency_s]\nsy = 0.010\nlsn = 0.020\n"
    );
    std::fs::write(dir.join("dyronet.toml"), text).expect("config");
    let c = DyronetConfig::read(&dir.join("dyronet.toml")).expect("config parses");
    (dir, c)
}

/// What most tests start from: SERIAL held, the world and config of [`setup`], libtorch's
/// generator seeded from the config as `train` does before building the trainee (the router, gate
/// and LoRA initialisations draw from the process-global generator, whose state otherwise depends
/// on which test ran before: a saturated router gave an E² loss of -0 in 1 run of 5; every test of
/// this binary that draws from it holds SERIAL), the trainee and the train frames.
fn prepared(
    name: &str,
    extra: &str,
) -> (
    std::sync::MutexGuard<'static, ()>,
    PathBuf,
    DyronetConfig,
    Trainee,
    FrameSet,
) {
    let serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (dir, cfg) = setup(name, extra);
    tch::manual_seed(cfg.train.seed as i64);
    let t = Trainee::new(&cfg).expect("trainee");
    let frames = FrameSet::load(&cfg.data.root, "train", (64, 96), |_, _| true).expect("frames");
    (serial, dir, cfg, t, frames)
}

fn values(vs: &tch::nn::VarStore) -> BTreeMap<String, Tensor> {
    vs.variables()
        .into_iter()
        .map(|(k, t)| (k, t.detach().copy()))
        .collect()
}

fn changed(a: &BTreeMap<String, Tensor>, vs: &tch::nn::VarStore) -> Vec<String> {
    let now = values(vs);
    let mut out: Vec<String> = a
        .iter()
        .filter(|(k, t)| !now[*k].equal(t))
        .map(|(k, _)| k.clone())
        .collect();
    out.sort();
    out
}

#[test]
fn router_step_changes_only_the_router() {
    let (_serial, _dir, cfg, mut t, frames) = prepared("router-step", "");
    let data = TrainData::new(&frames, &t.bank).expect("data");
    let before_router = values(&t.bank.router.as_ref().expect("router").vs);
    let before_branches: Vec<_> = t
        .bank
        .branches
        .iter()
        .map(|b| values(&b.detector.vs))
        .collect();
    let before_gate = values(&t.gate_vs);
    let items = [(3usize, false), (5, false)];
    let (loss, targets, choices) =
        router_step(&mut t, &data, &items, &cfg, &[0.01, 0.02]).expect("router step");
    assert!(loss.is_finite() && loss > 0.0, "E² loss {loss}");
    assert_eq!(targets.len(), 2);
    assert_eq!(choices.len(), 2);
    let r = changed(&before_router, &t.bank.router.as_ref().expect("router").vs);
    assert_eq!(
        r.len(),
        4,
        "every router tensor moves (conv and linear, weight and bias): {r:?}"
    );
    for (b, before) in t.bank.branches.iter().zip(&before_branches) {
        assert!(
            changed(before, &b.detector.vs).is_empty(),
            "branch {} changed",
            b.name
        );
    }
    assert!(changed(&before_gate, &t.gate_vs).is_empty());
}

/// A branch step on items 4 and 6 (6 flipped) with `extra` in `[train]`; returns, per branch,
/// whether it was routed and the names of its variables that changed.
fn branch_step_changes(name: &str, extra: &str) -> Vec<(bool, Vec<String>)> {
    let (_dir, cfg) = setup(name, extra);
    // As `train` does before building the trainee: the router, gate and LoRA initialisations
    // draw from libtorch's process-global generator, whose state otherwise depends on which
    // test ran before (a saturated router gave an E² loss of -0 in 1 run of 5). Every test of
    // this binary that draws from it holds SERIAL, so the seed is this test's own.
    tch::manual_seed(cfg.train.seed as i64);
    let mut t = Trainee::new(&cfg).expect("trainee");
    let frames = FrameSet::load(&cfg.data.root, "train", (64, 96), |_, _| true).expect("frames");
    let data = TrainData::new(&frames, &t.bank).expect("data");
    let before_router = values(&t.bank.router.as_ref().expect("router").vs);
    let before: Vec<_> = t
        .bank
        .branches
        .iter()
        .map(|b| values(&b.detector.vs))
        .collect();
    let items = [(4usize, false), (6, true)];
    let (loss, choices) = branch_step(&mut t, &data, &items, &cfg).expect("branch step");
    assert!(loss.is_finite() && loss > 0.0);
    assert!(changed(&before_router, &t.bank.router.as_ref().expect("router").vs).is_empty());
    t.bank
        .branches
        .iter()
        .zip(&before)
        .enumerate()
        .map(|(k, (b, before))| (choices.contains(&k), changed(before, &b.detector.vs)))
        .collect()
}

/// SPEC §2.3 / F16 default `lora_bias = "all"`: the routed branch's adapters and biases move
/// (and, with BatchNorm in training mode, its running statistics); no frozen weight moves.
#[test]
fn branch_step_trains_the_routed_branch_adapters_and_biases() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    for (k, (routed, c)) in branch_step_changes("branch-step", "")
        .into_iter()
        .enumerate()
    {
        if routed {
            assert!(c.iter().any(|n| n.ends_with("lora_B")), "{k}: {c:?}");
            assert!(
                c.iter().any(|n| n.ends_with(".bias")),
                "{k}: biases did not train"
            );
            let frozen: Vec<&String> = c
                .iter()
                .filter(|n| {
                    !n.contains("lora_") && !n.ends_with(".bias") && !n.contains("running_")
                })
                .collect();
            assert!(
                frozen.is_empty(),
                "frozen weights of branch {k} changed: {frozen:?}"
            );
        } else {
            assert!(c.is_empty(), "branch {k} was not routed but changed: {c:?}");
        }
    }
}

/// `lora_bias = "none"` with BatchNorm frozen: only `lora_*` of the routed branch moves.
#[test]
fn branch_step_with_lora_bias_none_trains_only_the_adapters() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let changes = branch_step_changes("branch-step-none", "lora_bias = \"none\"\nbn = \"frozen\"");
    for (k, (routed, c)) in changes.into_iter().enumerate() {
        if routed {
            assert!(c.iter().any(|n| n.ends_with("lora_B")), "{k}: {c:?}");
            let base: Vec<&String> = c.iter().filter(|n| !n.contains("lora_")).collect();
            assert!(
                base.is_empty(),
                "base weights of branch {k} changed: {base:?}"
            );
        } else {
            assert!(c.is_empty(), "branch {k} was not routed but changed: {c:?}");
        }
    }
}

#[test]
fn moe_combination_is_the_weighted_sum() {
    let a = Tensor::from_slice(&[10.0f32, 20.0, 4.0, 6.0, 0.5, 0.2, 0.8]).view([1, 7]);
    let b = Tensor::from_slice(&[14.0f32, 16.0, 8.0, 2.0, 0.9, 0.6, 0.4]).view([1, 7]);
    let m = moe_combine(&[a, b], &[0.25, 0.75]).expect("combine");
    let got: Vec<f32> = Vec::<f32>::try_from(m.view(-1)).expect("f32");
    // By hand: 0.25·a + 0.75·b.
    let want = [13.0f32, 17.0, 7.0, 3.0, 0.8, 0.5, 0.5];
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() < 1e-6, "{got:?} vs {want:?}");
    }
    assert!(moe_combine(&[Tensor::zeros([2, 7], tch::kind::FLOAT_CPU)], &[0.5, 0.5]).is_err());
}

fn metrics_without_time(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).expect("json line");
            if let Some(o) = v.as_object_mut() {
                o.remove("elapsed_s");
            }
            v
        })
        .collect()
}

#[test]
fn resume_reproduces_the_metrics() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (dir, cfg) = setup("resume", "phases = [\"router\", \"branch\", \"router\"]");
    let full = dir.join("full");
    train(&cfg, &full, false, None, &mut Quiet).expect("full run");
    let cut = dir.join("cut");
    // Cut after the branch epoch, so the resumed run must restore the EMA to export the same bank.
    train(&cfg, &cut, false, Some(2), &mut Quiet).expect("first two epochs");
    // A second start without --resume refuses the directory.
    assert!(train(&cfg, &cut, false, None, &mut Quiet).is_err());
    train(&cfg, &cut, true, None, &mut Quiet).expect("resumed run");
    for i in 0..2 {
        let f = format!("branch{i}.safetensors");
        assert!(
            std::fs::read(full.join(&f)).expect("full export")
                == std::fs::read(cut.join(&f)).expect("resumed export"),
            "{f} differs after the resume"
        );
    }
    let a = metrics_without_time(&full);
    let b = metrics_without_time(&cut);
    assert_eq!(a.len(), 3 * 3, "2 iterations + 1 selection line per epoch");
    assert_eq!(a, b);
    let sel: Vec<&serde_json::Value> = a.iter().filter(|v| v["kind"] == "selection").collect();
    assert_eq!(sel.len(), 3);
    assert!(sel[0]["selection"]["by_motion_state"]
        .as_object()
        .is_some_and(|m| !m.is_empty()));
    // results.csv: one row per epoch, the same after the resume (it holds no timing).
    let csv = std::fs::read_to_string(full.join("results.csv")).expect("results.csv");
    assert_eq!(
        csv,
        std::fs::read_to_string(cut.join("results.csv")).expect("resumed results.csv")
    );
    let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(
        rows[0],
        [
            "epoch",
            "phase",
            "iter",
            "loss_router",
            "loss_branch",
            "loss_moe",
            "share_sy",
            "share_lsn"
        ]
    );
    assert_eq!(rows.len(), 1 + 3);
    for (e, row) in rows[1..].iter().enumerate() {
        let phase = ["router", "branch", "router"][e];
        assert_eq!(
            row[..3],
            [e.to_string(), phase.into(), (2 * (e + 1)).to_string()]
        );
        let losses: Vec<f64> = a
            .iter()
            .filter(|v| v["kind"] == "train" && v["epoch"] == e)
            .map(|v| v["loss"].as_f64().expect("loss"))
            .collect();
        let mean = losses.iter().sum::<f64>() / losses.len() as f64;
        let col = if phase == "router" { 3 } else { 4 };
        let got: f64 = row[col].parse().expect("loss");
        assert!(
            (got - mean).abs() <= 1e-12 * mean.abs().max(1.0),
            "{got} vs {mean}"
        );
        assert!(row[3..6]
            .iter()
            .enumerate()
            .all(|(i, f)| (i + 3 == col) != f.is_empty()));
        for (i, f) in row[6..].iter().enumerate() {
            let want = sel[e]["selection"]["share"][i].as_f64().expect("share");
            assert_eq!(f.parse::<f64>().expect("share"), want);
        }
    }
    // TensorBoard: one event file per start of training.
    let files = |d: &Path| {
        std::fs::read_dir(d.join("tensorboard"))
            .expect("tb dir")
            .count()
    };
    assert_eq!((files(&full), files(&cut)), (1, 2));
}

#[test]
fn eval_runs_every_strategy_and_the_oracle_bounds_fixed_branches() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (dir, cfg) = setup(
        "eval",
        "phases = [\"router\", \"moe\"]\n[moe]\ngate = \"separate\"",
    );
    let run = dir.join("run");
    train(&cfg, &run, false, None, &mut Quiet).expect("run");
    let bank = Bank::load(&run.join("bank.toml"), tch::Device::Cpu).expect("exported bank");
    let gate = Gate::load(
        &run.join("moe_gate.safetensors"),
        bank.router_config,
        tch::Device::Cpu,
    )
    .expect("gate");
    // The same run with the default gate (the router): no moe_gate.safetensors is exported, and
    // an earlier export's is removed.
    let mut by_router = cfg.clone();
    by_router.moe.gate = MoeGate::Router;
    by_router.train.phases = vec![Phase::Router];
    assert!(by_router.validate().is_ok());
    let run2 = dir.join("run-router-gate");
    std::fs::create_dir_all(&run2).expect("dir");
    std::fs::copy(
        run.join("moe_gate.safetensors"),
        run2.join("moe_gate.safetensors"),
    )
    .expect("cp");
    train(&by_router, &run2, false, None, &mut Quiet).expect("router-gate run");
    assert!(!run2.join("moe_gate.safetensors").exists());
    let bank2 = Bank::load(&run2.join("bank.toml"), tch::Device::Cpu).expect("exported bank");
    let router = bank2.router.as_ref().expect("router");
    let g2 = Gate::from_router(router, bank2.router_config).expect("gate from the router");
    let x = Tensor::ones([1, 3, 64, 96], tch::kind::FLOAT_CPU);
    let (a, b) = (
        router
            .net
            .forward_frames(&router.net.resize(&x), &router.net.resize(&(&x * 0.5))),
        g2.net
            .forward_frames(&g2.net.resize(&x), &g2.net.resize(&(&x * 0.5))),
    );
    assert!(a.logits.equal(&b.logits), "the gate is the router");
    let val = FrameSet::load(&cfg.data.root, "val", (64, 96), |_, _| true).expect("val");
    let strategies = Strategy::all(2, true, true, 7);
    assert_eq!(strategies.len(), 7);
    let r = evaluate(&bank, &val, 0, &strategies, Some(&gate)).expect("evaluate");
    assert_eq!(r.results.len(), 7);
    let loss = |name: &str| {
        r.results
            .iter()
            .find(|x| x.strategy == name)
            .and_then(|x| x.mean_loss)
            .expect("loss")
    };
    let oracle = loss("oracle");
    for k in 0..2 {
        assert!(oracle <= loss(&format!("fixed:{k}")) + 1e-9);
    }
    for x in &r.results {
        assert!(x.latency_ms > 0.0, "{}", x.strategy);
        assert!(x.stats.iter().all(|s| s.is_finite()));
        let share: f64 = x.selection["share"]
            .as_array()
            .expect("share")
            .iter()
            .filter_map(serde_json::Value::as_f64)
            .sum();
        assert!(
            (share - 1.0).abs() < 1e-9,
            "{}: shares sum to {share}",
            x.strategy
        );
    }
    assert_eq!(r.results[1].selection["share"][1].as_f64(), Some(1.0));
    // MoE pays for every branch.
    let moe = r.results.iter().find(|x| x.strategy == "moe").expect("moe");
    assert!(moe.latency_ms >= r.branch_ms.iter().sum::<f64>());
    assert!(r.table().lines().count() == 8);
}

/// The SPEC §2.3 defaults of a config that states none of the options.
#[test]
fn defaults_are_the_spec() {
    let c: DyronetConfig =
        toml::from_str("bank = \"b.toml\"\n[data]\nroot = \"r\"\ninput = [64, 96]\n")
            .expect("parse");
    let t = &c.train;
    use Phase::{Branch, Router};
    assert_eq!(t.phases, [Router, Branch, Router, Branch, Router]);
    assert_eq!(t.batch_size, 4);
    assert_eq!(t.schedule, LrPlan::WarmCos);
    assert_eq!((t.momentum, t.nesterov, t.weight_decay), (0.9, true, 5e-4));
    assert!(t.ema);
    assert_eq!(t.lora_bias, LoraBiasMode::All);
    assert_eq!(t.bn, "train");
    // SPEC §6.6: the E² latency table times the runtime's forward, 50 runs after 10 warm-up.
    assert_eq!((t.latency_repeats, t.latency_warmup), (50, 10));
    assert_eq!(t.latency_forward, LatencyForward::Runtime);
    assert!(t.latency_profile.is_none());
    assert_eq!(t.branch_forward, BranchForward::PerSample);
    assert_eq!(t.sp_norm, SpNorm::PerSample);
    assert_eq!(t.multiscale, Multiscale::Spec);
    assert_eq!(c.e2.bn, E2Bn::Inference);
    assert_eq!(c.data.router_prev, RouterPrev::SampleHistory);
    assert_eq!(c.e2.target, dyronet_train::dyronet::E2Target::Paper);
    assert_eq!(
        c.e2.fps, None,
        "the streaming targets take the annotations' fps"
    );
    // The MoE gate is the trained router, and a "moe" phase (which would retrain it) is refused.
    assert_eq!(
        (c.moe.gate, c.moe.mixture),
        (MoeGate::Router, MoeMixture::Inverse)
    );
    assert_eq!(dyronet_train::dyronet::MOE_P_CLAMP, 1e-7);
    let mut m = c.clone();
    m.train.phases.push(Phase::Moe);
    assert!(m.validate().expect_err("moe phase").contains("moe.gate"));
    m.moe.gate = MoeGate::Separate;
    assert!(m.validate().is_ok());
    // One schedule: lr0 = 0.001·4/64 = 6.25e-5, quadratic warm-up over 1 epoch, cosine to 5 %.
    let s = lr_schedule(&c, 10).expect("a schedule");
    assert!((s.lr0 - 6.25e-5).abs() < 1e-18, "{}", s.lr0);
    assert_eq!((s.warmup, s.total), (10, 50));
    assert_eq!(s.lr(0), 0.0);
    assert!((s.lr(10) - 6.25e-5).abs() < 1e-18);
    assert!((s.lr(50) - 0.05 * 6.25e-5).abs() < 1e-18);
    let mut c8 = c.clone();
    c8.train.batch_size = 8;
    assert!((lr_schedule(&c8, 10).expect("schedule").lr0 - 1.25e-4).abs() < 1e-18);
    c8.train.schedule = LrPlan::Constant;
    assert!(lr_schedule(&c8, 10).is_none());
}

/// Keys of a JSON value, as dotted paths (nulls, i.e. unset optional fields, left out).
fn key_paths(v: &serde_json::Value, prefix: &str, out: &mut Vec<String>) {
    if let Some(m) = v.as_object() {
        for (k, x) in m {
            let p = format!("{prefix}{k}");
            if !x.is_null() {
                out.push(p.clone());
            }
            key_paths(x, &format!("{p}."), out);
        }
    }
}

fn toml_key_paths(v: &toml::Value, prefix: &str, out: &mut Vec<String>) {
    if let Some(m) = v.as_table() {
        for (k, x) in m {
            let p = format!("{prefix}{k}");
            out.push(p.clone());
            toml_key_paths(x, &format!("{p}."), out);
        }
    }
}

/// `--print-config` / the run directory's config.toml: parses back to the same config and
/// names every field, for the DyRoNet and the detector recipes.
#[test]
fn resolved_config_round_trips_with_every_field() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    for name in [
        "fixtures_nano",
        "synth_nano_tiny",
        "synth_nano_tiny_streaming",
    ] {
        let c = DyronetConfig::read(&dir.join(format!("dyronet/{name}.toml"))).expect("recipe");
        let text = c.to_toml();
        let back: DyronetConfig = toml::from_str(&text).expect("resolved config parses");
        assert_eq!(back, c, "{name}");
        let mut want = Vec::new();
        key_paths(&serde_json::to_value(&c).expect("json"), "", &mut want);
        let mut got = Vec::new();
        toml_key_paths(&toml::from_str(&text).expect("toml"), "", &mut got);
        want.sort();
        got.sort();
        assert_eq!(got, want, "{name}: {text}");
        for f in [
            "train.nesterov",
            "train.schedule",
            "train.ema",
            "train.lora_bias",
            "train.sp_norm",
            "train.branch_forward",
            "e2.bn",
            "data.router_prev",
            "moe.gate",
            "moe.mixture",
        ] {
            assert!(got.iter().any(|g| g == f), "{name}: no {f}");
        }
    }
    let c = dyronet_train::config::TrainConfig::read(&dir.join("train/streamyolo_nano_synth.toml"))
        .expect("detector recipe");
    let text = c.to_toml();
    let back: dyronet_train::config::TrainConfig = toml::from_str(&text).expect("parses");
    assert_eq!(back, c);
    let mut want = Vec::new();
    key_paths(&serde_json::to_value(&c).expect("json"), "", &mut want);
    let mut got = Vec::new();
    toml_key_paths(&toml::from_str(&text).expect("toml"), "", &mut got);
    want.sort();
    got.sort();
    assert_eq!(got, want);
}

/// SPEC §2.3: the SP loss of a branch epoch is each sample's loss normalised by its own
/// foreground count, then the batch mean; on two samples with unequal foreground counts this is
/// not the loss of the pair normalised together (the `sub-batch` option).
#[test]
fn per_sample_normalisation_is_the_mean_of_single_sample_losses() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (_dir, cfg) = setup("sp-norm", "");
    tch::manual_seed(cfg.train.seed as i64);
    let t = Trainee::new(&cfg).expect("trainee");
    let frames = FrameSet::load(&cfg.data.root, "train", (64, 96), |_, _| true).expect("frames");
    let data = TrainData::new(&frames, &t.bank).expect("data");
    let model = &t.bank.branches[0].detector.model;
    let lc = &t.loss_cfg[0];
    let outputs = |items: &[(usize, bool)]| {
        let batch = data.batch(0, items);
        let (raw, _) =
            tch::no_grad(|| model.forward_frames(&batch.frames[0], &batch.frames[1..], false));
        (
            HeadOutputs::from_raw(&raw, &model.head().strides).expect("outputs"),
            batch.targets,
        )
    };
    // Per sample alone: its loss and its foreground count.
    let single = |i: usize| {
        let (o, tg) = outputs(&[(i, false)]);
        let l = tch::no_grad(|| detection_loss(&o, &tg, lc)).expect("loss");
        (l.values().total, l.num_fg)
    };
    let n = data.labels.len();
    let mut pair = None;
    'outer: for i in 0..n {
        let (li, fi) = single(i);
        if fi == 0 {
            continue;
        }
        for j in i + 1..n {
            let (lj, fj) = single(j);
            if fj > 0 && fj != fi {
                pair = Some((i, j, li, lj, fi, fj));
                break 'outer;
            }
        }
    }
    let (i, j, li, lj, fi, fj) = pair.expect("two samples with unequal foreground counts");
    assert_ne!(fi, fj);
    let want = (li + lj) / 2.0;
    let (o, tg) = outputs(&[(i, false), (j, false)]);
    let got = tch::no_grad(|| sp_loss(&o, &tg, lc, SpNorm::PerSample))
        .expect("sp loss")
        .double_value(&[]);
    assert!(
        (got - want).abs() <= 1e-5 * want.abs(),
        "{got} vs {want} = ({li} + {lj}) / 2"
    );
    let joint = tch::no_grad(|| sp_loss(&o, &tg, lc, SpNorm::SubBatch))
        .expect("sp loss")
        .double_value(&[]);
    assert!(
        (joint - want).abs() > 1e-4 * want.abs(),
        "sub-batch {joint} = per-sample {want}"
    );
}

/// F10: after branch steps the EMA of a LoRA matrix is the hand-computed decayed average
/// `e_u = d_u·e_{u−1} + (1 − d_u)·w_u`, `d_u = 0.9998·(1 − e^{−u/2000})`, from the initial value;
/// the export leaves the live weights in place.
#[test]
fn ema_of_lora_weights_is_the_decayed_average() {
    let (_serial, dir, cfg, mut t, frames) = prepared("ema", "");
    let data = TrainData::new(&frames, &t.bank).expect("data");
    assert_eq!(t.ema.len(), 2);
    let lora_b = |t: &Trainee, k: usize| -> (String, Tensor) {
        let vars = t.bank.branches[k].detector.vs.variables();
        let mut names: Vec<&String> = vars.keys().filter(|n| n.ends_with("lora_B")).collect();
        names.sort();
        let n = names[names.len() - 1].clone();
        let v = vars[&n].detach().to_kind(tch::Kind::Double);
        (n, v)
    };
    let mut expected: Vec<Tensor> = (0..2).map(|k| lora_b(&t, k).1).collect();
    let mut moved = false;
    for (u, items) in [
        [(4usize, false), (6, true)],
        [(2, false), (7, false)],
        [(3, true), (5, false)],
    ]
    .iter()
    .enumerate()
    {
        branch_step(&mut t, &data, items, &cfg).expect("branch step");
        let d = 0.9998 * (1.0 - (-((u + 1) as f64) / 2000.0).exp());
        for (k, e) in expected.iter_mut().enumerate() {
            let w = lora_b(&t, k).1;
            *e = &*e * d + w * (1.0 - d);
        }
    }
    for (k, e) in expected.iter().enumerate() {
        let (name, live) = lora_b(&t, k);
        let ema = &t.ema[k];
        assert_eq!(ema.updates, 3);
        let got = ema
            .state()
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v.to_kind(tch::Kind::Double))
            .expect("the EMA holds the LoRA matrix");
        let diff = (&got - e).abs().max().double_value(&[]);
        let scale = e.abs().max().double_value(&[]).max(1e-12);
        assert!(
            diff <= 1e-5 * scale,
            "branch {k} {name}: |EMA − expected| = {diff}"
        );
        moved |= (&live - e).abs().max().double_value(&[]) > 0.0;
    }
    assert!(moved, "the live weights trained away from their average");
    let before: Vec<_> = t
        .bank
        .branches
        .iter()
        .map(|b| values(&b.detector.vs))
        .collect();
    let out = dir.join("export");
    std::fs::create_dir_all(&out).expect("dir");
    export(&t, &out, MoeGate::Router, "edge").expect("export");
    // The bank records the latency table its router was trained for, and a loaded bank says so.
    let text = std::fs::read_to_string(out.join("bank.toml")).expect("bank.toml");
    assert!(text.contains("latency_profile = \"edge\""), "{text}");
    let cfg = dyronet_router::bank::BankFile::read(&out.join("bank.toml")).expect("parse");
    assert_eq!(cfg.router.latency_profile.as_deref(), Some("edge"));
    for (b, v) in t.bank.branches.iter().zip(&before) {
        assert!(
            changed(v, &b.detector.vs).is_empty(),
            "export moved live weights"
        );
    }
    // The exported branches hold the EMA: a BatchNorm bias (trained with lora_bias = all, not
    // renamed by the LoRA merge) equals its average, not its live value.
    let mut differs = false;
    for (k, e) in t.ema.iter().enumerate() {
        let ck = dyronet_ckpt::read(&out.join(format!("branch{k}.safetensors"))).expect("export");
        let live = t.bank.branches[k].detector.vs.variables();
        for (n, v) in e.state() {
            if !(n.ends_with(".bias") && live.contains_key(&n.replace(".bias", ".running_mean"))) {
                continue;
            }
            let got = dyronet_nn::load::to_tensor(ck.get(n).expect("BN bias exported"));
            assert!(got.equal(v), "branch{k} {n}: the export is not the EMA");
            differs |= !got.equal(&live[n]);
        }
    }
    assert!(differs, "no exported bias differs from its live value");
}

/// F14: `e2.bn = "train"` (upstream) computes the E² losses with each sample alone in training
/// mode, so the frozen branches' BatchNorm running statistics move (and nothing else of them);
/// the default (`inference`, pinned by `router_step_changes_only_the_router`) leaves them as
/// they are. The trainee's optimisers are Nesterov by default.
#[test]
fn e2_bn_train_updates_only_the_running_statistics() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (_dir, mut cfg) = setup("e2-bn", "");
    tch::manual_seed(cfg.train.seed as i64);
    let t = Trainee::new(&cfg).expect("trainee");
    assert!(t.router_sgd.config.nesterov && t.branch_sgd.iter().all(|s| s.config.nesterov));
    cfg.e2.bn = E2Bn::Train;
    tch::manual_seed(cfg.train.seed as i64);
    let mut t = Trainee::new(&cfg).expect("trainee");
    let frames = FrameSet::load(&cfg.data.root, "train", (64, 96), |_, _| true).expect("frames");
    let data = TrainData::new(&frames, &t.bank).expect("data");
    let before: Vec<_> = t
        .bank
        .branches
        .iter()
        .map(|b| values(&b.detector.vs))
        .collect();
    let items = [(3usize, false), (5, false)];
    let (loss, _, _) =
        router_step(&mut t, &data, &items, &cfg, &[0.01, 0.02]).expect("router step");
    assert!(loss.is_finite());
    for (b, before) in t.bank.branches.iter().zip(&before) {
        let c = changed(before, &b.detector.vs);
        assert!(
            c.iter().any(|n| n.ends_with("running_mean")),
            "{}: {c:?}",
            b.name
        );
        let other: Vec<&String> = c.iter().filter(|n| !n.contains("running_")).collect();
        assert!(other.is_empty(), "{}: {other:?}", b.name);
    }
}

#[test]
fn the_latency_table_can_come_from_the_runtimes_profile() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (dir, _) = setup("latency-profile", "phases = [\"router\"]");
    // A profile as `dyronet bench latency` writes it: the table is median forward + median decode.
    let t = |v: &[f64]| dyronet_stream::Timing::of(v.to_vec());
    let entry = |f: &[f64], post: f64| dyronet_stream::BranchLatency {
        mode: dyronet_stream::ForwardMode::Streaming,
        size: [64, 96],
        forward: t(f),
        support: None,
        postprocess: t(&[post]),
    };
    let profile = dyronet_stream::LatencyProfile {
        format: dyronet_stream::profile::PROFILE_FORMAT.into(),
        version: dyronet_stream::profile::PROFILE_VERSION,
        device: "cpu".into(),
        device_name: "test".into(),
        dtype: "f32".into(),
        layout: "contiguous".into(),
        batch: 1,
        synchronized: false,
        threads: 1,
        size: [64, 96],
        runs: 3,
        warmup: 0,
        branches: [
            ("sy".to_string(), entry(&[0.03, 0.01, 0.02], 0.001)),
            ("lsn".to_string(), entry(&[0.05], 0.002)),
        ]
        .into(),
        router: t(&[0.001]),
        mean_diff: t(&[0.0001]),
        derived: None,
    };
    let pf = dir.join("profile.json");
    std::fs::write(&pf, profile.to_json()).expect("profile");
    let text = std::fs::read_to_string(dir.join("dyronet.toml")).expect("config");
    let text = text.split("[latency_s]").next().expect("head").replace(
        "[train]\n",
        &format!(
            "[train]\nlatency_profile = {:?}\n",
            pf.display().to_string()
        ),
    );
    std::fs::write(dir.join("dyronet.toml"), text).expect("config");
    let cfg = DyronetConfig::read(&dir.join("dyronet.toml")).expect("config parses");
    let run = dir.join("run");
    train(&cfg, &run, false, None, &mut Quiet).expect("run");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("latency.json")).expect("table"))
            .expect("json");
    assert_eq!(v["latency_s"]["sy"].as_f64(), Some(0.02 + 0.001));
    assert_eq!(v["latency_s"]["lsn"].as_f64(), Some(0.05 + 0.002));
    assert!(
        v["source"]["sy"]
            .as_str()
            .is_some_and(|s| s.contains("latency profile")),
        "{v}"
    );
}

/// SPEC §2.3: I_{t−1} of the router input is the frame the sample's history uses, so ΔI_t = 0
/// wherever the history rule repeats frame t (§5.5: a sequence's first and last frame, the
/// split's last frame); `router_prev = "previous-frame"` takes frame t−1 at a sequence's end.
#[test]
fn router_input_is_zero_where_the_history_repeats_the_frame() {
    let (_serial, _dir, _cfg, t, frames) = prepared("router-prev", "");
    let n = frames.len();
    let fid = |i: usize| frames.gt.images[i].fid.unwrap_or(0);
    // Hand-picked positions: the first sequence's last frame, the next sequence's first frame,
    // a frame inside the first sequence, and the split's last frame.
    let start = (1..n).find(|&i| fid(i) == 0).expect("two train sequences");
    let last = start - 1;
    let mid = last - 1;
    assert!(fid(mid) > 0 && fid(last) > fid(mid));
    let delta = |d: &TrainData<'_>, i: usize| {
        let (c, p) = d.router_frames(&[(i, false), (i, true)]);
        (c - p).abs().max().double_value(&[])
    };
    let data = TrainData::new(&frames, &t.bank).expect("data");
    for i in [last, start, n - 1] {
        assert_eq!(data.router_prev_position(i), i, "position {i}");
        assert_eq!(delta(&data, i), 0.0, "ΔI at position {i}");
    }
    assert_eq!(data.router_prev_position(mid), mid - 1);
    assert!(delta(&data, mid) > 0.0, "the world moves between frames");
    let old = TrainData::new(&frames, &t.bank)
        .expect("data")
        .with_router_prev(RouterPrev::PreviousFrame);
    assert_eq!(old.router_prev_position(last), last - 1);
    assert_eq!(old.router_prev_position(start), start);
    assert_eq!(old.router_prev_position(mid), mid - 1);
    assert!(delta(&old, last) > 0.0);
}

/// A diff-stack:N router is trained on the true previous frames t−1 … t−N (the runtime's camera
/// frames), the sequence's first frame repeating before its start, whatever `router_prev` says.
#[test]
fn a_diff_stack_router_trains_on_the_previous_camera_frames() {
    use dyronet_router::RouterInput;
    let (_serial, _dir, _cfg, t, frames) = prepared("router-stack", "");
    let n = frames.len();
    let fid = |i: usize| frames.gt.images[i].fid.unwrap_or(0);
    let start = (1..n).find(|&i| fid(i) == 0).expect("two train sequences");
    let data = TrainData::new(&frames, &t.bank).expect("data");
    let same = |a: &tch::Tensor, b: &tch::Tensor| (a - b).abs().max().double_value(&[]) == 0.0;
    // Position start + 1 (frame 1 of the second sequence): t−1 = start, t−2 = t−3 = start.
    let items = [(start + 1, false), (start - 1, true)];
    let (cur, refs) = data.router_inputs(&items, RouterInput::DiffStack(3));
    assert_eq!(refs.len(), 3);
    let (want_cur, _) = data.router_frames(&items);
    assert!(same(&cur, &want_cur));
    let at = |pos: [usize; 2]| {
        let (c, _) = data.router_frames(&[(pos[0], false), (pos[1], true)]);
        c
    };
    let l = start - 1; // the first sequence's last frame (the sample history repeats it)
    for (j, want) in [[start, l - 1], [start, l - 2], [start, l - 3]]
        .iter()
        .enumerate()
    {
        assert!(same(&refs[j], &at(*want)), "frame t−{}", j + 1);
    }
    // diff keeps the one frame router_prev names.
    let (_, one) = data.router_inputs(&items, RouterInput::Diff);
    let (_, prev) = data.router_frames(&items);
    assert_eq!(one.len(), 1);
    assert!(same(&one[0], &prev));
}

/// Gate training (SPEC §2.3) on one anchor of stride 8 at grid cell (1, 2), two branches, weights
/// (0.25, 0.75). By hand:
/// * branch a decodes to (cx, cy, w, h) = (16, 24, 8, 16), raw (1, 1, ln 1, ln 2); objectness
///   p = 0.5 (logit 0); class logit −100 (p ≈ 0);
/// * branch b decodes to (24, 32, 32, 16), raw (2, 2, ln 4, ln 2); p = 0.9 (logit ln 9); class −100;
/// * the mixture decodes to (22, 30, 26, 16), whose raw quantities are (22/8 − 1, 30/8 − 2,
///   ln(26/8), ln(16/8)) = (1.75, 1.75, ln 3.25, ln 2); objectness p = 0.125 + 0.675 = 0.8, logit
///   ln 4; class p ≈ 0 clamped to 1e−7, logit ln(1e−7 / (1 − 1e−7)) = −16.11809...
///
/// The earlier `linear-raw` mixes the raw regression: w is 0.75·ln 4 = ln 2.828..., not ln 3.25,
/// and the class clamp is 1e−6 (logit −13.81551...).
#[test]
fn moe_mixture_is_converted_back_to_raw_quantities() {
    use dyronet_train::dyronet::moe_mix_heads;
    let head = |boxes: [f32; 4], raw: [f32; 4], obj: f32| HeadOutputs {
        preds: Tensor::from_slice(&[boxes[0], boxes[1], boxes[2], boxes[3], obj, -100.0])
            .view([1, 1, 6]),
        origin_preds: Tensor::from_slice(&raw).view([1, 1, 4]),
        grid: Tensor::from_slice(&[1.0f32, 2.0]).view([1, 2]),
        strides: Tensor::from_slice(&[8.0f32]),
    };
    let outs = [
        head([16.0, 24.0, 8.0, 16.0], [1.0, 1.0, 0.0, 2f32.ln()], 0.0),
        head(
            [24.0, 32.0, 32.0, 16.0],
            [2.0, 2.0, 4f32.ln(), 2f32.ln()],
            9f32.ln(),
        ),
    ];
    let w = Tensor::from_slice(&[0.25f32, 0.75]).view([1, 2]);
    let close = |got: &Tensor, want: &[f64], tol: f64| {
        let g: Vec<f64> =
            Vec::<f64>::try_from(got.to_kind(tch::Kind::Double).view(-1)).expect("f64");
        assert_eq!(g.len(), want.len());
        for (a, b) in g.iter().zip(want) {
            assert!((a - b).abs() < tol, "{g:?} vs {want:?}");
        }
    };
    let m = moe_mix_heads(&outs, &w, MoeMixture::Inverse);
    close(
        &m.origin_preds,
        &[1.75, 1.75, 3.25f64.ln(), 2f64.ln()],
        1e-5,
    );
    let logit_clamped = (1e-7f64 / (1.0 - 1e-7)).ln();
    assert!((logit_clamped + 16.118_095).abs() < 1e-5);
    close(
        &m.preds,
        &[22.0, 30.0, 26.0, 16.0, 4f64.ln(), logit_clamped],
        1e-3,
    );
    // The raw quantities decode back to the mixed boxes.
    let decoded = Tensor::cat(
        &[
            (m.origin_preds.narrow(2, 0, 2) + m.grid.unsqueeze(0)) * 8.0,
            m.origin_preds.narrow(2, 2, 2).exp() * 8.0,
        ],
        2,
    );
    close(&decoded, &[22.0, 30.0, 26.0, 16.0], 1e-4);
    let old = moe_mix_heads(&outs, &w, MoeMixture::LinearRaw);
    close(
        &old.origin_preds,
        &[1.75, 1.75, 0.75 * 4f64.ln(), 2f64.ln()],
        1e-5,
    );
    let logit_old = (1e-6f64 / (1.0 - 1e-6)).ln();
    close(
        &old.preds,
        &[22.0, 30.0, 26.0, 16.0, 4f64.ln(), logit_old],
        1e-3,
    );
}

/// The streaming-aware E² target on a hand-made sequence of n = 5 frames at 10 fps (frame ii at
/// ii/10 s), branch 0 at ℓ₀ = 0.04 s, branch 1 at ℓ₁ = 0.23 s, the branch kept running after t:
/// * branch 0, frame t: done at t/10 + 0.04; the next frame is still t, so it idles to t + 1 and
///   finishes that at (t + 1)/10 + 0.04: the output of t serves frame t + 1 alone; at t = 4 that
///   frame does not exist (truncated: none).
/// * branch 1, t = 0: done at 0.23, then takes frame ⌊2.3⌋ = 2, done at 0.46: serves frames 3, 4
///   (0.3 and 0.4 lie in [0.23, 0.46)). t = 1: done at 0.33, next done at 0.56: frame 4 (frame 5
///   would be next; truncated, not clamped). t = 2: done at 0.43, no frame after: none. t = 3:
///   done at 0.53, after the sequence: none.
///
/// Losses of the output on the labels of frame j (by hand, the same for every t): branch 0
/// L₀ = 1.0 everywhere; branch 1 L₁ = (0.5, 0.5, 0.5, 1.4, 0.4). Targets:
/// * t = 0: branch 0 L₀(1) = 1.0, branch 1 (L₁(3) + L₁(4))/2 = 0.9 → 1 (scored on frame 3 alone,
///   as the earlier `streaming-offset` target does with ⌈0.23·10⌉ = 3, branch 1 would lose: 1.4);
/// * t = 1: 1.0 vs L₁(4) = 0.4 → 1;
/// * t = 2, 3: 1.0 vs none (+∞) → 0;
/// * t = 4: none vs none → the tie's lowest index, 0.
///
/// No latency weight multiplies these (softmax(ℓ) would be ≈ 0.453 / 0.547 here).
#[test]
fn streaming_aware_target_by_hand() {
    use dyronet_train::dyronet::{mean_over_paired, streaming_paired_frames};
    let (n, fps, lat) = (5, 10.0, [0.04, 0.23]);
    let pairs = |k: usize| -> Vec<Vec<usize>> {
        (0..n)
            .map(|t| streaming_paired_frames(t, n, lat[k], fps).collect())
            .collect()
    };
    assert_eq!(pairs(0), vec![vec![1], vec![2], vec![3], vec![4], vec![]]);
    assert_eq!(pairs(1), vec![vec![3, 4], vec![4], vec![], vec![], vec![]]);
    let table = [[1.0f32; 5], [0.5, 0.5, 0.5, 1.4, 0.4]];
    let rows: Vec<Vec<f32>> = (0..n)
        .map(|t| {
            (0..2)
                .map(|k| {
                    mean_over_paired(streaming_paired_frames(t, n, lat[k], fps), |j| {
                        Ok::<f32, ()>(table[k][j])
                    })
                    .expect("loss")
                })
                .collect()
        })
        .collect();
    assert!((rows[0][1] - 0.9).abs() < 1e-6 && rows[1][1] == 0.4 && rows[0][0] == 1.0);
    assert!(rows[2][1].is_infinite() && rows[4][0].is_infinite());
    let tg = dyronet_router::e2::streaming_aware_targets(&rows, &lat, None).expect("targets");
    assert_eq!(tg.index, vec![1, 1, 0, 0, 0]);
    // A one-frame sequence: nothing to pair with.
    assert!(streaming_paired_frames(0, 1, 0.01, 30.0).is_empty());
    // At 30 fps a fast branch (10 ms) serves t + 1; 45 ms (1.35 frames) serves t + 2 alone (done
    // at t + 1.35, next done at t + 2.7 frames).
    assert_eq!(streaming_paired_frames(3, 12, 0.01, 30.0), 4..5);
    assert_eq!(streaming_paired_frames(3, 12, 0.045, 30.0), 5..6);
}

/// A router step with the streaming-aware target runs on the world (every loss finite or +∞,
/// the targets in range).
#[test]
fn router_step_with_the_streaming_aware_target() {
    let (_serial, _dir, mut cfg, mut t, frames) = prepared("e2-streaming", "");
    cfg.e2.target = dyronet_train::dyronet::E2Target::StreamingAware;
    let data = TrainData::new(&frames, &t.bank)
        .expect("data")
        .with_fps(30.0);
    let n = frames.len();
    let items = [(0, false), (5, false), (n - 1, false)];
    let (loss, targets, choices) =
        router_step(&mut t, &data, &items, &cfg, &[0.010, 0.020]).expect("router step");
    assert!(loss.is_finite());
    assert!(targets.iter().chain(&choices).all(|&c| c < 2));
    // The split's last frame serves no frame: both branches +∞, the tie's lowest index.
    assert_eq!(targets[2], 0);
}

#[test]
fn multiscale_resizes_the_batch_the_labels_and_the_router_frames() {
    let (_serial, _dir, cfg, mut t, frames) = prepared("multiscale", "");
    assert_eq!(cfg.train.multiscale, Multiscale::Spec, "SPEC §2.3 item 4");
    let mut data = TrainData::new(&frames, &t.bank).expect("data");
    let items = [(3usize, false), (5, true)];
    let base = data.batch(0, &items);
    let base_sets = data.label_set(5, 5, true);
    data.size = Some((48, 80));
    let b = data.batch(0, &items);
    for x in &b.frames {
        assert_eq!(x.size(), [2, 3, 48, 80]);
    }
    let host = |x: &Tensor| Vec::<f32>::try_from(x.flatten(0, -1)).expect("host");
    let (sx, sy) = (80.0f32 / 96.0, 48.0f32 / 64.0);
    for (a, b) in [
        (&base.targets.future, &b.targets.future),
        (
            base.targets.current.as_ref().expect("current"),
            b.targets.current.as_ref().expect("current"),
        ),
    ] {
        let (a, b) = (host(a), host(b));
        assert_eq!(a.len(), b.len());
        assert!(a.iter().any(|&v| v != 0.0), "the items have labels");
        for (r, (ra, rb)) in a.chunks(5).zip(b.chunks(5)).enumerate() {
            let want = [ra[0], ra[1] * sx, ra[2] * sy, ra[3] * sx, ra[4] * sy];
            for (u, v) in want.iter().zip(rb) {
                assert!((u - v).abs() < 1e-4, "row {r}: {ra:?} -> {rb:?}");
            }
        }
    }
    let scaled = data.label_set(5, 5, true);
    assert_eq!(scaled.len(), base_sets.len());
    for (a, b) in base_sets.iter().zip(&scaled) {
        assert!((a.x1 * 80.0 / 96.0 - b.x1).abs() < 1e-9 && (a.y2 * 0.75 - b.y2).abs() < 1e-9);
    }
    let (cur, prev) = data.router_frames(&items);
    assert_eq!(
        (cur.size(), prev.size()),
        (vec![2, 3, 48, 80], vec![2, 3, 48, 80])
    );
    // The router step runs at that size (ΔI at the current training size).
    let (loss, _, _) =
        router_step(&mut t, &data, &items, &cfg, &[0.01, 0.02]).expect("router step");
    assert!(loss.is_finite());
}

#[test]
fn training_logs_the_multiscale_size_of_each_iteration_and_ends_at_the_input_size() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (dir, mut cfg) = setup(
        "multiscale-run",
        "phases = [\"router\", \"branch\", \"router\"]\nseed = 5",
    );
    // 11 iterations per epoch: a size change inside each epoch (at iteration 10).
    cfg.train.max_iters_per_epoch = 11;
    let run = dir.join("run");
    train(&cfg, &run, false, None, &mut Quiet).expect("run");
    let lines = metrics_without_time(&run);
    let sizes: Vec<(u64, u64, [u64; 2])> = lines
        .iter()
        .filter(|v| v["kind"] == "train")
        .map(|v| {
            let s = &v["size"];
            (
                v["epoch"].as_u64().expect("epoch"),
                v["iter"].as_u64().expect("iter"),
                [s[0].as_u64().expect("h"), s[1].as_u64().expect("w")],
            )
        })
        .collect();
    assert_eq!(sizes.len(), 3 * 11);
    for &(e, it, s) in &sizes {
        let want = dyronet_train::multiscale::size_at(
            Multiscale::Spec,
            5,
            e as usize,
            3,
            it as usize,
            (64, 96),
        )
        .map_or([64, 96], |(h, w)| [h as u64, w as u64]);
        assert_eq!(s, want, "epoch {e} iteration {it}");
        if e == 2 {
            assert_eq!(s, [64, 96], "the last epoch trains at the input size");
        }
        // Within SPEC's proportional range at 96 wide: s in 5..=7.
        assert!([[48, 80], [64, 96], [64, 112]].contains(&s), "{s:?}");
    }
    assert!(
        sizes.iter().any(|&(_, _, s)| s != [64, 96]),
        "multi-scale never left the input size: {sizes:?}"
    );
    // Sizes change only at multiples of 10 iterations.
    for w in sizes.windows(2) {
        if w[0].0 == w[1].0 && w[1].1 % 10 != 0 {
            assert_eq!(w[0].2, w[1].2);
        }
    }
}

#[test]
fn wallclock_unsynced_times_each_sample_alone_with_the_same_losses() {
    let (_serial, _dir, mut cfg, t, frames) = prepared("wallclock", "");
    let data = TrainData::new(&frames, &t.bank).expect("data");
    let items = [(2usize, false), (5, false), (7, true)];
    let (table_loss, table_wall) =
        e2_losses(&t, &data, &items, &cfg, &[0.01, 0.02]).expect("table");
    assert!(table_wall.iter().flatten().all(|&w| w == 0.0));
    cfg.e2.time = E2Time::WallclockUnsynced;
    let (loss, wall) = e2_losses(&t, &data, &items, &cfg, &[0.01, 0.02]).expect("wallclock");
    // Each sample alone (BN in inference mode): the batched losses, within float tolerance.
    for (a, b) in table_loss.iter().flatten().zip(loss.iter().flatten()) {
        assert!((a - b).abs() <= 1e-4 * a.abs().max(1.0), "{a} vs {b}");
    }
    // Per sample, per branch: its own measurement (the earlier per-batch / B gave one value for
    // every sample of a branch).
    assert!(wall.iter().flatten().all(|&w| w > 0.0), "{wall:?}");
    for br in 0..2 {
        let col: Vec<f32> = wall.iter().map(|r| r[br]).collect();
        assert!(col.windows(2).any(|w| w[0] != w[1]), "branch {br}: {col:?}");
    }
}

/// A bank of StreamYOLO-nano and DAMO-StreamNet-nano (the fixture checkpoints) and a random
/// StreamYOLO-L-shaped teacher (SPEC §4.6: the weights do not matter for the wiring).
fn damo_prepared(
    name: &str,
    distill: &str,
) -> (
    std::sync::MutexGuard<'static, ()>,
    DyronetConfig,
    Trainee,
    FrameSet,
) {
    let serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (dir, _) = setup(name, "");
    let bank = format!(
        "[[branch]]\nname = \"sy\"\nfamily = \"streamyolo\"\nscale = \"0.33x0.25\"\nweights = {:?}\n\n\
         [[branch]]\nname = \"damo\"\nfamily = \"damo\"\nscale = \"0.33x0.125\"\nweights = {:?}\n",
        fixture("streamyolo_nano/streamyolo_nano.pth"),
        fixture("damo_streamnet_nano/damo_streamnet_nano.pth"),
    );
    std::fs::write(dir.join("bank.toml"), bank).expect("bank");
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    tch::manual_seed(11);
    let _l =
        dyronet_detectors::streamyolo::StreamYolo::new(&vs.root(), dyronet_detectors::Scale::L, 8);
    vs.save(dir.join("teacher.safetensors")).expect("teacher");
    let text = format!(
        "bank = \"bank.toml\"\n[data]\nroot = \"world\"\ninput = [64, 96]\n\
         [train]\nbatch_size = 2\nmax_iters_per_epoch = 2\nlora_rank = 2\n\
         [latency_s]\nsy = 0.010\ndamo = 0.020\n[distill]\n{distill}\n"
    );
    std::fs::write(dir.join("dyronet.toml"), text).expect("config");
    let cfg = DyronetConfig::read(&dir.join("dyronet.toml")).expect("config parses");
    tch::manual_seed(cfg.train.seed as i64);
    let t = Trainee::new(&cfg).expect("trainee");
    let frames = FrameSet::load(&cfg.data.root, "train", (64, 96), |_, _| true).expect("frames");
    (serial, cfg, t, frames)
}

#[test]
fn damo_branches_distil_from_the_teacher_on_the_future_frame() {
    let (_serial, cfg, mut t, frames) =
        damo_prepared("distill", "teacher = \"teacher.safetensors\"");
    assert_eq!(cfg.distill.mode, dyronet_train::dyronet::DistillMode::Auto);
    assert!(t.teacher.is_some());
    // The nano scale has no released factor: S's 0.2; the StreamYOLO branch does not distil.
    assert_eq!(t.distill_factor, vec![None, Some(0.2)]);
    let data = TrainData::new(&frames, &t.bank).expect("data");
    // Frames 3 and 4 of the first sequence: mid-sequence, so I_{t+1} is frame t + 1.
    let items = [(3usize, false), (4, false)];
    let (with, _) = e2_losses(&t, &data, &items, &cfg, &[0.01, 0.02]).expect("with");
    let lc = t.loss_cfg[1].clone();
    let factor = t.distill_factor[1].expect("factor");
    t.distill_factor = vec![None, None];
    let (without, _) = e2_losses(&t, &data, &items, &cfg, &[0.01, 0.02]).expect("without");
    // StreamYOLO's losses do not change.
    for s in 0..2 {
        assert_eq!(with[s][0], without[s][0]);
    }
    // DAMO's: + the §4.6 terms of the teacher on frame t + 1 (fetched here by index).
    let batch = data.batch(1, &items);
    let model = &t.bank.branches[1].detector.model;
    let out = dyronet_train::dyronet::e2_outputs(model, &batch, E2Bn::Inference).expect("out");
    let teacher = &t.teacher.as_ref().expect("teacher").model;
    for (s, &(i, _)) in items.iter().enumerate() {
        let future = frames.stack(&[(i + 1, false)]);
        let th = dyronet_train::distill::teacher_outputs(teacher, &future).expect("teacher");
        let sub = |h: &HeadOutputs| HeadOutputs {
            preds: h.preds.narrow(0, s as i64, 1),
            origin_preds: h.origin_preds.narrow(0, s as i64, 1),
            grid: h.grid.shallow_clone(),
            strides: h.strides.shallow_clone(),
        };
        let targets = dyronet_train::loss::Targets {
            future: batch.targets.future.narrow(0, s as i64, 1),
            current: batch
                .targets
                .current
                .as_ref()
                .map(|c| c.narrow(0, s as i64, 1)),
        };
        let so = sub(&out);
        let det = detection_loss(&so, &targets, &lc).expect("det");
        let d = dyronet_train::distill::distillation_loss(&so, &th, &det, factor).expect("d");
        let want = d.total.double_value(&[]);
        assert!(want > 0.0, "a random teacher disagrees with the student");
        let got = f64::from(with[s][1] - without[s][1]);
        assert!(
            (got - want).abs() <= 1e-4 * want.max(1.0),
            "sample {s}: {got} vs {want}"
        );
    }
    // A branch step trains with the teacher (finite loss; the teacher does not move).
    let before = values(&t.teacher.as_ref().expect("teacher").vs);
    t.distill_factor = vec![None, Some(factor)];
    let (loss, _) = branch_step(&mut t, &data, &items, &cfg).expect("branch step");
    assert!(loss.is_finite());
    assert!(changed(&before, &t.teacher.as_ref().expect("teacher").vs).is_empty());
}

#[test]
fn a_damo_bank_without_a_teacher_trains_without_distillation_or_refuses_under_require() {
    // SERIAL stays held to the end: Trainee::new draws LoRA initialisations from the generator.
    let (_serial, _cfg, t, _frames) = damo_prepared("no-teacher", "");
    assert!(
        t.teacher.is_none(),
        "the fixture checkpoint has no backbone_t.* keys"
    );
    assert_eq!(t.distill_factor, vec![None, None]);
    let dir = _cfg.bank.parent().expect("dir").to_path_buf();
    let text = std::fs::read_to_string(dir.join("dyronet.toml"))
        .expect("config")
        .replace("[distill]\n", "[distill]\nmode = \"require\"\n");
    std::fs::write(dir.join("require.toml"), text).expect("write");
    let cfg = DyronetConfig::read(&dir.join("require.toml")).expect("parses");
    let e = Trainee::new(&cfg)
        .expect_err("require without a teacher")
        .to_string();
    assert!(
        e.contains("no teacher") && e.contains("[distill] teacher"),
        "{e}"
    );
}

#[test]
fn the_router_can_imitate_a_decision_table() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (dir, _) = setup("table-target", "phases = [\"router\"]");
    let frames =
        FrameSet::load(&dir.join("world"), "train", (64, 96), |_, _| true).expect("frames");
    // Branch "lsn" on even image ids, "sy" on odd ones; 6 frames left out.
    let listed: Vec<i64> = frames.gt.images.iter().skip(6).map(|im| im.id).collect();
    let mut table = serde_json::Map::new();
    for id in &listed {
        let b = if id % 2 == 0 { "lsn" } else { "sy" };
        table.insert(id.to_string(), serde_json::json!(b));
    }
    std::fs::write(
        dir.join("decisions.json"),
        serde_json::Value::Object(table).to_string(),
    )
    .expect("table");
    let text = std::fs::read_to_string(dir.join("dyronet.toml"))
        .expect("config")
        .replace("max_iters_per_epoch = 2\n", "max_iters_per_epoch = 50\n");
    let cfg_path = dir.join("table.toml");
    std::fs::write(
        &cfg_path,
        format!("{text}\n[e2]\ntarget = \"table\"\ntable = \"decisions.json\"\n"),
    )
    .expect("write");
    let cfg = DyronetConfig::read(&cfg_path).expect("parses");
    let run = dir.join("run");
    train(&cfg, &run, false, None, &mut Quiet).expect("run");
    let lines = metrics_without_time(&run);
    let train_lines: Vec<&serde_json::Value> =
        lines.iter().filter(|v| v["kind"] == "train").collect();
    // Only the listed frames: ⌊listed / 2⌋ iterations of batch 2.
    assert_eq!(train_lines.len(), listed.len() / 2);
    let plan = dyronet_data::samples::epoch_plan(frames.len(), 0, 0, true, 0.0);
    let mut listed_plan = plan.iter().filter(|(i, _)| *i >= 6);
    for v in &train_lines {
        for tg in v["targets"].as_array().expect("targets") {
            let (i, _) = listed_plan.next().expect("a listed frame");
            let id = frames.gt.images[*i].id;
            assert_eq!(tg.as_u64(), Some(u64::from(id % 2 == 0)), "image {id}");
        }
    }
    // The table and the target go together.
    let mut bad = cfg.clone();
    bad.e2.table = None;
    assert!(bad.validate().expect_err("no table").contains("table"));
}
