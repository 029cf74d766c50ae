//! The model bank and the dispatcher on the nano model fixtures (StreamYOLO and LongShortNet,
//! found by their manifests) and the end-to-end LoRA fixture:
//! * a TOML bank with both checkpoints loads, each branch reproduces its upstream `decoded`;
//! * bad banks give clear errors (wrong family, wrong scale, missing file);
//! * a branch not chosen on earlier frames still gets the true history, in a batch where samples
//!   go to different branches (expected values: the upstream outputs stored in the fixtures);
//! * StreamYOLO streaming: fresh buffers reproduce upstream `on_pipe`, a stale buffer is
//!   recomputed from the raw t−1 (= the offline output) or replaced by the current frame;
//! * a LoRA branch (rank 1, the DyRoNet LoRA checkpoint) reproduces the upstream LoRA output;
//! * an upstream-layout DyRoNet checkpoint (branch-indexed keys) splits back into the branches
//!   and loads as a bank.

use std::path::{Path, PathBuf};

use dyronet_ckpt::Checkpoint;
use dyronet_data::fixtures;
use dyronet_detectors::verify::manifest_of;
use dyronet_detectors::zoo::{Detector, Family};
use dyronet_geom::matching::argmax_agreement;
use dyronet_nn::load::to_tensor;
use dyronet_router::bank::{join_upstream, save_safetensors, split_upstream};
use dyronet_router::dispatch::OracleQuery;
use dyronet_router::stale::StaleBuffer;
use dyronet_router::{Bank, Dispatcher, FrameIn, Mode, Policy, Routed};
use serde_json::Value;
use tch::{Device, Kind, Tensor};

/// One intra-op thread: the tests run in parallel on a small shared machine, where libtorch's
/// default thread pool oversubscribes the cores (10× slower).
fn one_thread() {
    tch::set_num_threads(1);
}

/// The first fixture directory whose manifest names this family at nano scale.
fn model_fixture(family: &str) -> (PathBuf, Value) {
    let root = fixtures::root();
    let rd = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("fixtures root {}: {e}", root.display()));
    let mut dirs: Vec<PathBuf> = rd.filter_map(Result::ok).map(|e| e.path()).collect();
    dirs.sort();
    dirs.into_iter()
        .find_map(|d| {
            let (_, m) = manifest_of(&d).ok()?;
            (m["family"].as_str() == Some(family) && m["scale"].as_str() == Some("nano"))
                .then_some((d, m))
        })
        .unwrap_or_else(|| {
            panic!(
                "no {family} nano model fixture (manifest with \"family\": \"{family}\", \"scale\": \"nano\") under {}",
                root.display()
            )
        })
}

fn lora_fixture() -> (PathBuf, Value) {
    let root = fixtures::root();
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("fixtures root {}: {e}", root.display()))
        .filter_map(Result::ok)
        .map(|e| e.path())
        .collect();
    dirs.sort();
    dirs.into_iter()
        .find_map(|d| {
            let (_, m) = manifest_of(&d).ok()?;
            (m["fixture"].as_str() == Some("lora")).then_some((d, m))
        })
        .unwrap_or_else(|| panic!("no lora fixture under {}", root.display()))
}

fn read(p: &Path) -> Checkpoint {
    dyronet_ckpt::read(p).unwrap_or_else(|e| panic!("{e}"))
}

fn tensor(ck: &Checkpoint, key: &str) -> Tensor {
    to_tensor(
        ck.get(key)
            .unwrap_or_else(|| panic!("fixture tensor {key} missing")),
    )
    .to_kind(Kind::Float)
}

struct Fx {
    dir: PathBuf,
    weights: PathBuf,
    tensors: Checkpoint,
    manifest: Value,
}

impl Fx {
    /// The bank's `scale = "DEPTHxWIDTH"` of this fixture's model (its manifest's multipliers).
    fn scale(&self) -> String {
        let f = |k: &str| {
            self.manifest[k]
                .as_f64()
                .unwrap_or_else(|| panic!("manifest {k}"))
        };
        format!("{}x{}", f("depth"), f("width"))
    }

    /// Past frames the model reads: LongShortNet's long frames, StreamYOLO's one previous frame.
    fn history(&self) -> usize {
        self.manifest["long_cfg"]["frame_num"]
            .as_u64()
            .map_or(1, |n| n as usize)
    }
}

fn fx(family: &str) -> Fx {
    let (dir, m) = model_fixture(family);
    let w = m["checkpoint"]["pth"].as_str().expect("checkpoint.pth");
    let t = m["tensors_file"].as_str().expect("tensors_file");
    Fx {
        weights: dir.join(w),
        tensors: read(&dir.join(t)),
        dir,
        manifest: m,
    }
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dyronet-router-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

/// max |a − b| ≤ 1e-4 · max(1, max |b|) (SPEC's suggested tolerance for whole models).
fn assert_close(what: &str, a: &Tensor, b: &Tensor) {
    assert_eq!(a.size(), b.size(), "{what}: shape");
    let scale = b.abs().max().double_value(&[]).max(1.0);
    let d = (a - b).abs().max().double_value(&[]);
    assert!(
        d <= 1e-4 * scale,
        "{what}: max abs diff {d} (scale {scale})"
    );
}

fn f64s(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(tch::Kind::Double).contiguous().view(-1)).expect("f64")
}

fn k_of(t: &Tensor) -> usize {
    t.size()[1] as usize
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

/// A bank file in `dir` with the two nano checkpoints copied next to it (relative paths).
fn write_bank(dir: &Path, extra: &str) -> PathBuf {
    let (sy, lsn) = (fx("streamyolo"), fx("longshortnet"));
    std::fs::copy(&sy.weights, dir.join("syolo.pth")).expect("copy");
    std::fs::copy(&lsn.weights, dir.join("lsn.pth")).expect("copy");
    let text = format!(
        "[[branch]]\nfamily = \"streamyolo\"\nscale = \"{}\"\nweights = \"syolo.pth\"\n\n\
         [[branch]]\nfamily = \"longshortnet\"\nscale = \"{}\"\nweights = \"lsn.pth\"\n{extra}",
        sy.scale(),
        lsn.scale()
    );
    let p = dir.join("bank.toml");
    std::fs::write(&p, text).expect("write");
    p
}

fn frame(t: &Tensor, b: i64, c0: i64) -> Tensor {
    t.get(b).narrow(0, c0, 3).shallow_clone()
}

fn input(stream: usize, x: Tensor) -> FrameIn {
    FrameIn {
        stream,
        frame: x,
        new_sequence: false,
    }
}

/// Trainable-parameter count straight from a checkpoint file (BN running statistics and
/// `num_batches_tracked` excluded).
fn ckpt_params(ck: &Checkpoint) -> i64 {
    ck.tensors
        .iter()
        .filter(|(k, _)| {
            !k.ends_with("running_mean")
                && !k.ends_with("running_var")
                && !k.ends_with("num_batches_tracked")
        })
        .map(|(_, t)| t.numel() as i64)
        .sum()
}

#[test]
fn toml_bank_loads_and_each_branch_reproduces_upstream() {
    one_thread();
    let dir = tmpdir("toml");
    let bank = Bank::load(&write_bank(&dir, ""), Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(bank.k(), 2);
    assert_eq!(bank.branches[0].detector.spec.family, Family::StreamYolo);
    assert_eq!(bank.branches[1].detector.spec.family, Family::LongShortNet);
    let (sy, lsn) = (fx("streamyolo"), fx("longshortnet"));
    assert_eq!(bank.branches[0].history(), sy.history());
    assert_eq!(bank.branches[1].history(), lsn.history());
    assert_eq!(bank.max_history(), sy.history().max(lsn.history()));
    assert!(bank.router.is_none());
    for (b, f) in bank.branches.iter().zip(["streamyolo", "longshortnet"]) {
        assert_eq!(
            b.num_params(),
            ckpt_params(&read(&fx(f).weights)),
            "{f} params"
        );
        assert!(b.report.is_exact());
        assert_eq!(b.name, format!("{f}-{}", fx(f).scale()));
    }
    // Each branch alone on its fixture input.
    let x = tensor(&sy.tensors, "input");
    let out = bank.branches[0]
        .detector
        .detect(&x.narrow(1, 0, 3), &[x.narrow(1, 3, 3)]);
    assert_close("streamyolo decoded", &out, &tensor(&sy.tensors, "decoded"));
    let (s, l) = (
        tensor(&lsn.tensors, "input.short"),
        tensor(&lsn.tensors, "input.long"),
    );
    let past: Vec<Tensor> = (0..3).map(|j| l.narrow(1, 3 * j, 3)).collect();
    let out = bank.branches[1].detector.detect(&s, &past);
    assert_close(
        "longshortnet decoded",
        &out,
        &tensor(&lsn.tensors, "decoded"),
    );
}

#[test]
fn bad_banks_fail_with_clear_errors() {
    one_thread();
    let dir = tmpdir("bad");
    write_bank(&dir, "");
    let try_bank = |text: &str| -> String {
        let p = dir.join("bad.toml");
        std::fs::write(&p, text).expect("write");
        Bank::load(&p, Device::Cpu)
            .expect_err("must fail")
            .to_string()
    };
    let two = |a: &str, b: &str| format!("[[branch]]\n{a}\n\n[[branch]]\n{b}\n");
    // The fixtures' own multipliers (both nano fixtures: one scale string each).
    let (ssc, lsc) = (fx("streamyolo").scale(), fx("longshortnet").scale());
    let lsn = &format!("family = \"longshortnet\"\nscale = \"{lsc}\"\nweights = \"lsn.pth\"");
    let e = try_bank(&two(
        &format!("family = \"longshortnet\"\nscale = \"{ssc}\"\nweights = \"syolo.pth\""),
        lsn,
    ));
    assert!(
        e.contains("branch 0") && e.contains("is a streamyolo checkpoint"),
        "{e}"
    );
    let e = try_bank(&two(
        "family = \"streamyolo\"\nscale = \"s\"\nweights = \"syolo.pth\"",
        lsn,
    ));
    assert!(
        e.contains(&format!("scale {ssc}")) && e.contains("\"s\""),
        "{e}"
    );
    let e = try_bank(&two(
        &format!("family = \"streamyolo\"\nscale = \"{ssc}\"\nweights = \"nope.pth\""),
        lsn,
    ));
    assert!(e.contains("nope.pth"), "{e}");
    let e = try_bank(&two(
        &format!("family = \"streamyolo\"\nscale = \"{ssc}\""),
        lsn,
    ));
    assert!(e.contains("no weights"), "{e}");
    // Router weights of the wrong K.
    let (rdir, rm) = {
        let root = fixtures::root();
        let d = root.join("router");
        let (_, m) = manifest_of(&d).unwrap_or_else(|e| panic!("{e}"));
        (d, m)
    };
    let k3 = rdir.join(rm["weights"]["files"]["k3"].as_str().expect("k3"));
    let e = try_bank(&format!(
        "{}[router]\nweights = \"{}\"\n",
        two(
            &format!("family = \"streamyolo\"\nscale = \"{ssc}\"\nweights = \"syolo.pth\""),
            lsn
        ),
        k3.display()
    ));
    assert!(e.contains("router weights") && e.contains("K = 2"), "{e}");
}

/// Streams 0, 1: the LongShortNet fixture's samples (frames t−3 … t), routed to StreamYOLO on
/// the first three frames and to LongShortNet on t. Streams 2, 3: the StreamYOLO fixture's
/// samples (t−1, t), routed to LongShortNet on t−1 and to StreamYOLO on t. Returns the outputs of
/// the last step.
fn run_mixed(bank: &Bank, mode: Mode) -> (Vec<Routed>, Dispatcher<'_>) {
    let (sy, lsn) = (fx("streamyolo"), fx("longshortnet"));
    let (s, l) = (
        tensor(&lsn.tensors, "input.short"),
        tensor(&lsn.tensors, "input.long"),
    );
    let x = tensor(&sy.tensors, "input");
    let oracle = |q: &OracleQuery<'_>| -> usize {
        match q.stream {
            0 | 1 => usize::from(q.frame_index == 3),
            _ => usize::from(q.frame_index == 0),
        }
    };
    let mut d = Dispatcher::new(bank, Policy::Oracle(Box::new(oracle)), mode).expect("dispatcher");
    let mut last = Vec::new();
    for step in 0..4 {
        let mut batch = Vec::new();
        for b in 0..2 {
            // LSN long layout: channels 0..2 = t−1, 3..5 = t−2, 6..8 = t−3.
            let f = if step == 3 {
                s.get(b).shallow_clone()
            } else {
                frame(&l, b, 3 * (2 - step))
            };
            batch.push(input(b as usize, f));
        }
        if step >= 2 {
            for b in 0..2 {
                let c0 = if step == 2 { 3 } else { 0 };
                batch.push(input(2 + b as usize, frame(&x, b, c0)));
            }
        }
        last = d.step(batch).unwrap_or_else(|e| panic!("step {step}: {e}"));
    }
    (last, d)
}

#[test]
fn unchosen_branches_get_their_true_history_in_mixed_batches() {
    one_thread();
    let dir = tmpdir("history");
    let bank = Bank::load(&write_bank(&dir, ""), Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    let (sy, lsn) = (fx("streamyolo"), fx("longshortnet"));
    let (last, d) = run_mixed(&bank, Mode::Offline);
    assert_eq!(
        last.iter().map(|r| r.branch).collect::<Vec<_>>(),
        vec![1, 1, 0, 0]
    );
    let want_lsn = tensor(&lsn.tensors, "decoded");
    let want_sy = tensor(&sy.tensors, "decoded");
    for b in 0..2 {
        assert_close(
            &format!("LSN sample {b}"),
            &last[b].decoded,
            &want_lsn.get(b as i64),
        );
        assert_close(
            &format!("SYOLO sample {b}"),
            &last[2 + b].decoded,
            &want_sy.get(b as i64),
        );
        assert_eq!(last[b].frame_index, 3);
    }
    assert_eq!(d.stats.frames, 12);
    assert_eq!(d.stats.per_branch, vec![8, 4]);
    // Sensitivity: without its history (t repeated) LongShortNet's output is different.
    let s = tensor(&lsn.tensors, "input.short");
    let alone = bank.branches[1].detector.detect(&s, &[]);
    assert!(max_diff(&alone, &want_lsn) > 1e-2);
}

#[test]
fn streaming_stale_buffers_recompute_or_use_the_current_frame() {
    one_thread();
    let dir = tmpdir("stream");
    let bank = Bank::load(&write_bank(&dir, ""), Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    let sy = fx("streamyolo");
    let want_sy = tensor(&sy.tensors, "decoded");
    // Recompute: the stale StreamYOLO buffer (the branch did not run on t−1) is rebuilt from the
    // raw t−1: the offline output.
    let (last, d) = run_mixed(
        &bank,
        Mode::Streaming {
            stale: StaleBuffer::Recompute,
        },
    );
    for b in 0..2 {
        assert!(last[2 + b].recomputed_support);
        assert_close(
            &format!("recompute {b}"),
            &last[2 + b].decoded,
            &want_sy.get(b as i64),
        );
    }
    // Streams 0, 1 ran StreamYOLO on frames 0..2 with fresh buffers: nothing recomputed there.
    assert_eq!(d.stats.recomputed, 2);
    // Current frame as support: the output of t fused with itself.
    let (last, _) = run_mixed(
        &bank,
        Mode::Streaming {
            stale: StaleBuffer::CurrentFrame,
        },
    );
    let x = tensor(&sy.tensors, "input");
    for b in 0..2usize {
        let cur = x.get(b as i64).narrow(0, 0, 3).unsqueeze(0);
        let own = bank.branches[0]
            .detector
            .detect(&cur, &[cur.shallow_clone()]);
        assert!(!last[2 + b].recomputed_support);
        assert_close(
            &format!("current-frame {b}"),
            &last[2 + b].decoded,
            &own.squeeze_dim(0),
        );
        assert!(max_diff(&last[2 + b].decoded, &want_sy.get(b as i64)) > 1e-2);
    }
    // Fresh buffers reproduce upstream on_pipe (`stream.step<i>`).
    let mut d = Dispatcher::new(
        &bank,
        Policy::Fixed(0),
        Mode::Streaming {
            stale: StaleBuffer::Recompute,
        },
    )
    .expect("dispatcher");
    let mut i = 0;
    while sy.tensors.get(&format!("stream.step{i}.input")).is_some() {
        let x = tensor(&sy.tensors, &format!("stream.step{i}.input"));
        let out = d.step(vec![input(0, x)]).expect("step");
        let want = tensor(&sy.tensors, &format!("stream.step{i}.decoded"));
        assert_close(
            &format!("on_pipe step {i}"),
            &out[0].decoded,
            &want.squeeze_dim(0),
        );
        assert!(!out[0].recomputed_support);
        i += 1;
    }
    assert!(i >= 2, "{}: no stream.step<i> tensors", sy.dir.display());
}

#[test]
fn lora_branch_reproduces_the_upstream_lora_output() {
    one_thread();
    let (ldir, lm) = lora_fixture();
    let e2e = &lm["end_to_end"];
    let rank = e2e["rank"].as_i64().expect("rank");
    let alpha = e2e["lora_alpha"].as_f64().expect("alpha");
    let lora_ck = ldir.join(e2e["lora_checkpoint"].as_str().expect("lora_checkpoint"));
    let want = tensor(
        &read(&ldir.join(e2e["tensors_file"].as_str().expect("tensors_file"))),
        "e2e.decoded",
    );
    let x = tensor(&fx("streamyolo").tensors, "input");
    let check = |bank: &Bank, what: &str| {
        let b = &bank.branches[0];
        let set = b.lora.as_ref().expect("LoRA set");
        assert!(set.is_merged());
        assert!(b.lora_params() > 0);
        let mut d = Dispatcher::new(bank, Policy::Fixed(0), Mode::Offline).expect("dispatcher");
        d.step(vec![input(0, frame(&x, 0, 3)), input(1, frame(&x, 1, 3))])
            .expect("t-1");
        let out = d
            .step(vec![input(0, frame(&x, 0, 0)), input(1, frame(&x, 1, 0))])
            .expect("t");
        for (b, o) in out.iter().enumerate() {
            assert_close(
                &format!("{what} sample {b}"),
                &o.decoded,
                &want.get(b as i64),
            );
        }
    };
    // Per-branch LoRA file.
    let dir = tmpdir("lora");
    let plain = std::fs::read_to_string(write_bank(&dir, "")).expect("read");
    let p = dir.join("bank_lora.toml");
    let text = plain.replacen(
        "weights = \"syolo.pth\"\n",
        &format!(
            "weights = \"syolo.pth\"\nlora = {{ rank = {rank}, alpha = {alpha}, weights = \"{}\" }}\n",
            lora_ck.display()
        ),
        1,
    );
    std::fs::write(&p, text).expect("write");
    let bank = Bank::load(&p, Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    check(&bank, "branch lora file");
    // A wrong rank is a clear error.
    let bad = std::fs::read_to_string(&p)
        .expect("read")
        .replace(&format!("rank = {rank},"), &format!("rank = {},", rank + 1));
    std::fs::write(dir.join("bad.toml"), bad).expect("write");
    let e = Bank::load(&dir.join("bad.toml"), Device::Cpu)
        .expect_err("wrong rank")
        .to_string();
    assert!(e.contains("lora_A") && e.contains("shape"), "{e}");

    // The same adapters as an upstream DyRoNet LoRA checkpoint (branch 0's keys indexed).
    let indexed = join_upstream(&[read(&lora_ck)], None, None);
    save_safetensors(&indexed, &dir.join("dyronet_lora.safetensors")).expect("save");
    let text = plain.replacen(
        "weights = \"syolo.pth\"\n",
        &format!("weights = \"syolo.pth\"\nlora = {{ rank = {rank}, alpha = {alpha} }}\n"),
        1,
    );
    std::fs::write(
        dir.join("bank2.toml"),
        format!("lora_checkpoint = \"dyronet_lora.safetensors\"\n{text}"),
    )
    .expect("write");
    let bank = Bank::load(&dir.join("bank2.toml"), Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    check(&bank, "bank lora_checkpoint");
}

#[test]
fn upstream_checkpoint_splits_round_trips_and_loads() {
    one_thread();
    let (sy, lsn) = (fx("streamyolo"), fx("longshortnet"));
    let (a, b) = (read(&sy.weights), read(&lsn.weights));
    let root = fixtures::root().join("router");
    let (_, rm) = manifest_of(&root).unwrap_or_else(|e| panic!("{e}"));
    let router = read(&root.join(rm["weights"]["files"]["k2"].as_str().expect("k2")));
    let joined = join_upstream(&[a.clone(), b.clone()], Some(&router), None);
    // Upstream's layout: the branch index is the second component.
    assert!(joined
        .tensors
        .iter()
        .any(|(k, _)| k == "backbone.0.backbone.stem.conv.conv.weight"));
    assert!(joined
        .tensors
        .iter()
        .any(|(k, _)| k.starts_with("short_backbone.1.group_0_jian2.")));
    assert!(joined
        .tensors
        .iter()
        .any(|(k, _)| k.starts_with("head.1.cls_preds.0.")));
    let split = split_upstream(&joined).expect("split");
    assert_eq!(split.branches.len(), 2);
    assert_eq!(split.branches[0].tensors, a.tensors);
    assert_eq!(split.branches[1].tensors, b.tensors);
    assert_eq!(split.router.tensors, router.tensors);
    assert!(split.shared.tensors.is_empty());

    // As a file, loaded as a bank (branches from the checkpoint, router too).
    let dir = tmpdir("upstream");
    save_safetensors(&joined, &dir.join("dyronet.safetensors")).expect("save");
    let text = format!(
        "checkpoint = \"dyronet.safetensors\"\n\n\
         [[branch]]\nfamily = \"streamyolo\"\nscale = \"{}\"\n\n\
         [[branch]]\nfamily = \"longshortnet\"\nscale = \"{}\"\n",
        fx("streamyolo").scale(),
        fx("longshortnet").scale()
    );
    std::fs::write(dir.join("bank.toml"), text).expect("write");
    let bank = Bank::load(&dir.join("bank.toml"), Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    assert!(bank.router.is_some());
    let direct = |p: &Path| {
        Detector::from_checkpoint(&read(p), true, Device::Cpu)
            .expect("direct")
            .0
    };
    let x = tensor(&sy.tensors, "input");
    let (cur, prev) = (x.narrow(1, 0, 3), x.narrow(1, 3, 3));
    let want = direct(&sy.weights).detect(&cur, &[prev.shallow_clone()]);
    let got = bank.branches[0].detector.detect(&cur, &[prev]);
    assert!(got.equal(&want), "branch 0 from the upstream checkpoint");
    assert_eq!(
        bank.branches[1].num_params(),
        ckpt_params(&b),
        "branch 1 from the upstream checkpoint"
    );
}

#[test]
fn router_policy_routes_on_the_frame_difference_and_mean_diff_on_its_sign() {
    one_thread();
    let dir = tmpdir("policy");
    let rdir = fixtures::root().join("router");
    let (_, rm) = manifest_of(&rdir).unwrap_or_else(|e| panic!("{e}"));
    let k2 = rdir.join(rm["weights"]["files"]["k2"].as_str().expect("k2"));
    let p = write_bank(&dir, &format!("[router]\nweights = \"{}\"\n", k2.display()));
    let bank = Bank::load(&p, Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    let r = &bank.router.as_ref().expect("router").net;
    let x = tensor(&fx("streamyolo").tensors, "input");
    let (t, t1) = (frame(&x, 1, 0), frame(&x, 1, 3));
    let mut d = Dispatcher::new(&bank, Policy::Router, Mode::Offline).expect("dispatcher");
    let first = d.step(vec![input(0, t1.shallow_clone())]).expect("t-1");
    let second = d.step(vec![input(0, t.shallow_clone())]).expect("t");
    // Frame 0 is its own t−1 (ΔI = 0); frame 1 sees ΔI = t − t−1.
    for (out, prev) in [(&first[0], &t1), (&second[0], &t1)] {
        let cur = if out.frame_index == 0 { &t1 } else { &t };
        let (c, p) = (cur.unsqueeze(0), prev.unsqueeze(0));
        // Exactly the resize-then-difference form…
        let o = tch::no_grad(|| r.forward_frames(&r.resize(&c), &r.resize(&p)));
        let want = Vec::<f32>::try_from(o.probs.view(-1)).expect("probs");
        assert_eq!(out.probs.as_deref(), Some(want.as_slice()));
        assert_eq!(out.branch, o.argmax()[0]);
        // …which is upstream's difference-then-resize up to rounding.
        let up = tch::no_grad(|| r.forward(&(&c - &p)));
        assert_close("probs vs upstream order", &o.probs, &up.probs);
        // Two float computations: the same branch unless the two probabilities are near-tied.
        let tol = 1e-4 * up.probs.abs().max().double_value(&[]).max(1.0);
        if let Err(e) = argmax_agreement(&f64s(&o.probs), &f64s(&up.probs), k_of(&o.probs), tol) {
            panic!("argmax vs upstream order: {e}");
        }
    }
    // E[ΔI] sign: brighter next frame → the larger branch (by parameters), darker → the smaller.
    let larger = if bank.branches[0].num_params() > bank.branches[1].num_params() {
        0
    } else {
        1
    };
    for (delta, want) in [(1.0, larger), (-1.0, 1 - larger), (0.0, 1 - larger)] {
        let mut d = Dispatcher::new(&bank, Policy::MeanDiff, Mode::Offline).expect("dispatcher");
        d.step(vec![input(0, t1.shallow_clone())]).expect("t-1");
        let out = d.step(vec![input(0, &t1 + delta)]).expect("t");
        assert_eq!(out[0].branch, want, "mean diff {delta}");
    }
    // Policies parse in the one grammar (fixed by index or name); an unknown branch is an error.
    let names: Vec<String> = bank.branches.iter().map(|b| b.name.clone()).collect();
    assert!(Policy::parse("fixed:2", &names).is_err());
    assert!(Policy::parse("fixed:x", &names).is_err());
    assert!(matches!(
        Policy::parse(&format!("fixed:{}", names[1]), &names),
        Ok(Policy::Fixed(1))
    ));
    assert!(Dispatcher::new(&bank, Policy::Fixed(2), Mode::Offline).is_err());
    let e = Policy::parse("moe", &names).expect_err("moe").to_string();
    assert!(e.contains("dispatcher") && e.contains("mean-diff"), "{e}");
    let mut d = Dispatcher::new(
        &bank,
        Policy::parse("random:7", &names).expect("parse"),
        Mode::Offline,
    )
    .expect("dispatcher");
    let mut seen = [0usize; 2];
    let mut picks = Vec::new();
    for s in 0..16 {
        let out = d.step(vec![input(s, t1.shallow_clone())]).expect("random");
        seen[out[0].branch] += 1;
        picks.push(out[0].branch);
    }
    assert!(seen[0] > 0 && seen[1] > 0, "{seen:?}");
    // The same seed gives the same choices.
    let mut again =
        Dispatcher::new(&bank, Policy::Random { seed: 7 }, Mode::Offline).expect("dispatcher");
    let replay: Vec<usize> = (0..16)
        .map(|s| {
            again
                .step(vec![input(s, t1.shallow_clone())])
                .expect("random")[0]
                .branch
        })
        .collect();
    assert_eq!(picks, replay);
    // ... and they are the draws of every command for (stream, frame 0).
    let keyed: Vec<usize> = (0..16)
        .map(|s| dyronet_stream::random_branch(7, s, 0, 2))
        .collect();
    assert_eq!(picks, keyed);
}

#[test]
fn upstream_feed_shows_a_longshortnet_bank_the_raw_previous_frame() {
    one_thread();
    // SPEC F1: with `feed = "upstream"` a bank holding LongShortNet branches feeds the router
    // x1[:, :3] = I_{t−1} itself at evaluation, not a difference.
    let dir = tmpdir("feed");
    let rdir = fixtures::root().join("router");
    let (_, rm) = manifest_of(&rdir).unwrap_or_else(|e| panic!("{e}"));
    let k2 = rdir.join(rm["weights"]["files"]["k2"].as_str().expect("k2"));
    let p = write_bank(
        &dir,
        &format!(
            "[router]\nweights = \"{}\"\nfeed = \"upstream\"\n",
            k2.display()
        ),
    );
    let bank = Bank::load(&p, Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    let r = &bank.router.as_ref().expect("router").net;
    let x = tensor(&fx("streamyolo").tensors, "input");
    let (t, t1) = (frame(&x, 0, 0), frame(&x, 0, 3));
    let mut d = Dispatcher::new(&bank, Policy::Router, Mode::Offline).expect("dispatcher");
    d.step(vec![input(0, t1.shallow_clone())]).expect("t-1");
    let out = d.step(vec![input(0, t.shallow_clone())]).expect("t");
    let raw = tch::no_grad(|| r.forward(&t1.unsqueeze(0)));
    let want = Vec::<f32>::try_from(raw.probs.view(-1)).expect("probs");
    assert_eq!(out[0].probs.as_deref(), Some(want.as_slice()));
    let diff = tch::no_grad(|| r.forward(&(&t - &t1).unsqueeze(0)));
    assert!(
        max_diff(&raw.probs, &diff.probs) > 1e-3,
        "the two feeds must differ here"
    );
}

/// A diff-stack router in a bank: the dispatcher feeds it the stream's last frames (the first
/// frame repeating before the start, again after a new sequence), batched over streams, and
/// its probabilities are exactly those of the input built by hand from the frames' resizes.
#[test]
fn a_diff_stack_router_sees_the_last_frame_differences_of_its_stream() {
    use dyronet_router::{RouterConfig, RouterInput, SpeedRouter};
    one_thread();
    let dir = tmpdir("diffstack");
    // Random router weights under the upstream key names, for a 3-difference input.
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let cfg = RouterConfig {
        k: 2,
        input: RouterInput::DiffStack(3),
        antialias: false,
    };
    let _ = SpeedRouter::new(&vs.root(), cfg);
    let w = dir.join("router.safetensors");
    vs.save(&w).expect("save router");
    let p = write_bank(
        &dir,
        &format!(
            "[router]\nweights = \"{}\"\ninput = \"diff-stack:3\"\n",
            w.display()
        ),
    );
    let bank = Bank::load(&p, Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    let r = &bank.router.as_ref().expect("router").net;
    assert_eq!(r.config.input, RouterInput::DiffStack(3));
    let x = tensor(&fx("streamyolo").tensors, "input");
    let frames: Vec<Tensor> = (0..5)
        .map(|i| frame(&x, 0, 0) * (1.0 - 0.002 * (i * i) as f64))
        .collect();
    let mut d = Dispatcher::new(&bank, Policy::Router, Mode::Offline).expect("dispatcher");
    let rs = |i: usize| tch::no_grad(|| r.resize(&frames[i].unsqueeze(0)));
    let by_hand = |seq: &[usize]| -> Vec<f32> {
        // seq = [t, t-1, t-2, t-3] as frame indices.
        let inp = Tensor::cat(
            &[
                rs(seq[0]) - rs(seq[1]),
                rs(seq[1]) - rs(seq[2]),
                rs(seq[2]) - rs(seq[3]),
            ],
            1,
        );
        let o = tch::no_grad(|| r.forward_resized(inp));
        Vec::<f32>::try_from(o.probs.view(-1)).expect("probs")
    };
    // Stream 0 gets frames 0..5 one after the other; stream 1 the same frames in the same
    // batches but from frame 2 on, so each batch mixes two histories.
    let mut got0 = Vec::new();
    let mut got1 = Vec::new();
    for (t, fr) in frames.iter().enumerate() {
        let mut batch = vec![input(0, fr.shallow_clone())];
        if t >= 2 {
            let mut f = input(1, fr.shallow_clone());
            f.new_sequence = t == 2;
            batch.push(f);
        }
        let out = d.step(batch).expect("step");
        got0.push(out[0].probs.clone().expect("probs"));
        if t >= 2 {
            got1.push(out[1].probs.clone().expect("probs"));
        }
    }
    let clamp = |t: usize, start: usize, j: usize| t.saturating_sub(j).max(start);
    // Batched and single forwards may round differently: compare within 1e-5, and make sure
    // the probabilities are not saturated (else any history would pass) and that a wrong
    // history (every earlier frame = t−1) would be told apart.
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    let mut told_apart = 0;
    let mut check = |got: &[f32], t: usize, start: usize, what: &str| {
        let seq: Vec<usize> = (0..4).map(|j| clamp(t, start, j)).collect();
        let want = by_hand(&seq);
        assert!(close(got, &want), "{what}, frame {t}: {got:?} vs {want:?}");
        assert!(
            got.iter().all(|&p| (0.001..0.999).contains(&p)),
            "{what}: saturated {got:?}"
        );
        let wrong = by_hand(&[seq[0], seq[1], seq[1], seq[1]]);
        if !close(got, &wrong) {
            told_apart += 1;
        }
    };
    for (t, g) in got0.iter().enumerate() {
        check(g, t, 0, "stream 0");
    }
    for (i, t) in (2..5).enumerate() {
        check(&got1[i], t, 2, "stream 1");
    }
    assert!(
        told_apart >= 3,
        "only {told_apart} frames tell the history apart"
    );
    // A diff-stack router's weights must have the 3N input channels.
    let p = write_bank(
        &dir,
        &format!(
            "[router]\nweights = \"{}\"\ninput = \"diff-stack:2\"\n",
            w.display()
        ),
    );
    let e = Bank::load(&p, Device::Cpu)
        .expect_err("channel mismatch")
        .to_string();
    assert!(e.contains("diff-stack:2"), "{e}");
    // Upstream's input slicing cannot build a stack: refused when the bank loads.
    let p = write_bank(
        &dir,
        &format!(
            "[router]\nweights = \"{}\"\ninput = \"diff-stack:3\"\nfeed = \"upstream\"\n",
            w.display()
        ),
    );
    let e = Bank::load(&p, Device::Cpu)
        .expect_err("upstream feed")
        .to_string();
    assert!(e.contains("feed = \"paper\""), "{e}");
}
