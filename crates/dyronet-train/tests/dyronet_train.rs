//! DyRoNet training and evaluation on a tiny synthetic world (3 sequences × 12 frames at 64×96)
//! with the nano fixture checkpoints (StreamYOLO, LongShortNet) as the two branches.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dyronet_data::synth::{self, SynthConfig};
use dyronet_router::moe::{moe_combine, Gate};
use dyronet_router::Bank;
use dyronet_runtime::evaluate::Strategy;
use dyronet_runtime::FrameSet;
use dyronet_train::dyronet::{
    branch_step, router_step, train, DyronetConfig, Quiet, TrainData, Trainee,
};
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
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (_dir, cfg) = setup("router-step", "");
    // As `train` does before building the trainee: the router, gate and LoRA initialisations
    // draw from libtorch's process-global generator, whose state otherwise depends on which
    // test ran before (a saturated router gave an E² loss of -0 in 1 run of 5). Every test of
    // this binary that draws from it holds SERIAL, so the seed is this test's own.
    tch::manual_seed(cfg.train.seed as i64);
    let mut t = Trainee::new(&cfg).expect("trainee");
    let frames = FrameSet::load(&cfg.data.root, "train", (64, 96), |_, _| true).expect("frames");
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

#[test]
fn branch_step_trains_only_the_routed_branch_adapters() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (_dir, cfg) = setup("branch-step", "");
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
    for (k, (b, before)) in t.bank.branches.iter().zip(&before).enumerate() {
        let c = changed(before, &b.detector.vs);
        if choices.contains(&k) {
            assert!(!c.is_empty(), "routed branch {k} did not train");
            let base: Vec<&String> = c.iter().filter(|n| !n.contains("lora_")).collect();
            assert!(
                base.is_empty(),
                "base weights of branch {k} changed: {base:?}"
            );
            assert!(c.iter().any(|n| n.ends_with("lora_B")));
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
    train(&cfg, &cut, false, Some(1), &mut Quiet).expect("first epoch");
    // A second start without --resume refuses the directory.
    assert!(train(&cfg, &cut, false, None, &mut Quiet).is_err());
    train(&cfg, &cut, true, None, &mut Quiet).expect("resumed run");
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
    let (dir, cfg) = setup("eval", "phases = [\"router\", \"moe\"]");
    let run = dir.join("run");
    train(&cfg, &run, false, None, &mut Quiet).expect("run");
    let bank = Bank::load(&run.join("bank.toml"), tch::Device::Cpu).expect("exported bank");
    let gate = Gate::load(&run.join("moe_gate.safetensors"), bank.router_config).expect("gate");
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
