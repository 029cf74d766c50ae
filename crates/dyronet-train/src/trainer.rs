//! The detector trainer: full or LoRA fine-tuning (or training from scratch) of one branch on an
//! Argoverse-HD-layout split, with the streaming loss of its family, SGD + schedule + EMA, atomic
//! snapshots, exact resume, `metrics.jsonl` and periodic offline-proxy evaluation.
//!
//! Run directory:
//! * `config.toml` — the resolved recipe (what `--resume` reads);
//! * `state.safetensors` — the last snapshot (model, EMA, optimiser, iteration), atomic;
//! * `model.safetensors` — the EMA weights as a plain state_dict (LoRA merged), loadable by
//!   `dyronet detect` / `dyronet verify`-style tools; `lora.safetensors` — the adapters in
//!   DyRoNet's LoRA-checkpoint layout (LoRA runs only);
//! * `metrics.jsonl` — one JSON object per logged iteration (`"kind": "train"`) and per
//!   evaluation (`"kind": "eval"`);
//! * `tensorboard/events.out.tfevents.*` — the same numbers as TensorBoard scalars with the
//!   iteration as step (`train/loss_total`, `train/loss_iou`, `train/loss_obj`, `train/loss_cls`,
//!   `train/loss_l1`, `train/fg_per_gt`, `train/lr`, `train/images_per_s` per iteration;
//!   `eval/AP`, `eval/AP50`, … the 12 COCO statistics per evaluation); a resumed run adds a file;
//! * `results.csv` — one row per evaluation (see [`crate::runlog::detector_results_csv`]),
//!   rewritten from `metrics.jsonl` at every evaluation and at the end.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use dyronet_data::samples::{epoch_plan, FlipMode};
use dyronet_detectors::zoo::{Family, Model, ModelSpec};
use dyronet_nn::load::from_tensor;
use dyronet_nn::lora::{build_with_lora, LoraBias, LoraSet, LoraSpec};
use serde::Serialize;
use tch::{nn, Device, Tensor};

use crate::config::TrainConfig;
use crate::data::{sample_kind, FrameSet, TrainSet};
use crate::ema::Ema;
use crate::evaluate::proxy_ap;
use crate::loss::{detection_loss, HeadOutputs, LossConfig, LossValues, TalParams};
use crate::optim::{Sgd, SgdConfig};
use crate::runlog::{self, EventWriter};
use crate::schedule::LrSchedule;
use crate::state::{self, Snapshot};

/// What the caller sees while the run goes on.
#[derive(Debug, Clone, Serialize)]
pub struct Progress {
    pub iter: u64,
    pub total_iters: u64,
    pub epoch: u64,
    pub lr: f64,
    pub loss: LossValues,
    pub images_per_s: f64,
    pub elapsed_s: f64,
}

/// One evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EvalPoint {
    pub iter: u64,
    pub epoch: u64,
    pub elapsed_s: f64,
    pub ap: f64,
    pub ap50: f64,
    pub ap75: f64,
    pub stats: [f64; 12],
}

/// The end of a run.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub iters: u64,
    pub evals: Vec<EvalPoint>,
    pub last_loss: Option<LossValues>,
    pub trainable_params: i64,
    pub total_params: i64,
}

/// Callbacks of a run.
pub trait Observer {
    fn iteration(&mut self, _p: &Progress) {}
    fn evaluation(&mut self, _e: &EvalPoint) {}
    fn message(&mut self, _m: &str) {}
}

/// An observer that ignores everything.
#[derive(Debug)]
pub struct Quiet;
impl Observer for Quiet {}

/// Errors that end a run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{0}")]
    Setup(String),
    #[error("{0}")]
    Io(String),
    #[error(transparent)]
    Detector(#[from] dyronet_detectors::DetectorError),
    #[error("the loss became {value} at iteration {iter}: training stopped; the last good snapshot is {snapshot}")]
    NonFinite {
        iter: u64,
        value: String,
        snapshot: String,
    },
}

fn io(e: impl std::fmt::Display) -> TrainError {
    TrainError::Io(e.to_string())
}

/// The model of a recipe (LoRA-wrapped when the recipe has `[lora]`), with YOLOX's head-bias
/// prior (`prior_prob = 0.01`) and the initial weights loaded.
fn build_model(
    cfg: &TrainConfig,
    vs: &mut nn::VarStore,
    obs: &mut dyn Observer,
) -> Result<(ModelSpec, Model, Option<LoraSet>), TrainError> {
    let spec = ModelSpec::new(&cfg.model.family, &cfg.model.scale, cfg.model.num_classes)?;
    let (model, lora) = match &cfg.lora {
        None => (Model::build(&vs.root(), &spec)?, None),
        Some(l) => {
            let lspec = LoraSpec {
                rank: l.rank,
                alpha: l.alpha,
                include: l.include.clone(),
                exclude: l.exclude.clone(),
            };
            let (m, set) = build_with_lora(&lspec, || Model::build(&vs.root(), &spec));
            (m?, Some(set))
        }
    };
    init_head_prior(vs);
    if let Some(init) = &cfg.model.init {
        let ck = dyronet_ckpt::read(init).map_err(|e| TrainError::Setup(e.to_string()))?;
        let ck = match &lora {
            Some(set) => set.wrap_checkpoint_keys(&ck),
            None => ck,
        };
        let report = dyronet_nn::load_checkpoint(vs, &ck, false)
            .map_err(|e| TrainError::Setup(e.to_string()))?;
        let missing: Vec<&String> = report
            .missing
            .iter()
            .filter(|k| !k.contains("lora_"))
            .collect();
        if !missing.is_empty() || !report.shape_mismatch.is_empty() || !report.unexpected.is_empty()
        {
            obs.message(&format!(
                "{}: {} tensors loaded; kept fresh initialisation for what does not fit (e.g. a head with another class count):\n{}",
                init.display(),
                report.loaded,
                report.describe()
            ));
        } else {
            obs.message(&format!(
                "{}: {} tensors loaded",
                init.display(),
                report.loaded
            ));
        }
    }
    Ok((spec, model, lora))
}

/// `cls_preds` and `obj_preds` biases = −log((1 − p) / p) with p = 0.01 (YOLOX
/// `initialize_biases`).
fn init_head_prior(vs: &nn::VarStore) {
    let b = -((1.0f64 - 0.01) / 0.01).ln();
    tch::no_grad(|| {
        for (k, t) in vs.variables() {
            if (k.contains("head.cls_preds.") || k.contains("head.obj_preds."))
                && k.ends_with("bias")
            {
                let mut t = t;
                let _ = t.fill_(b);
            }
        }
    });
}

fn loss_config(cfg: &TrainConfig, spec: &ModelSpec) -> Result<LossConfig, TrainError> {
    let nc = spec.num_classes;
    if spec.family == Family::Yolox || cfg.loss.tal == "none" {
        return Ok(LossConfig::yolox(nc, cfg.loss.use_l1));
    }
    let params = if cfg.loss.tal == "dyronet-upstream" {
        TalParams::DYRONET_UPSTREAM
    } else {
        TalParams::original(spec.family.name(), &cfg.model.scale).ok_or_else(|| {
            TrainError::Setup(format!(
                "no original TAL parameters for {} {}; set loss.tal",
                spec.family.name(),
                cfg.model.scale
            ))
        })?
    };
    Ok(LossConfig::tal(nc, params))
}

/// Slots of input frames and past frames by family.
fn slots(model: &Model) -> (usize, usize) {
    let h = model.history();
    (1 + h, h.max(1))
}

/// Train by `cfg` into `run_dir` (created; must not hold a previous run unless `resume`), on
/// the CPU ([`train_on`] for another device).
pub fn train(
    cfg: &TrainConfig,
    run_dir: &Path,
    resume: bool,
    obs: &mut dyn Observer,
) -> Result<RunSummary, TrainError> {
    train_on(cfg, run_dir, resume, Device::Cpu, obs)
}

/// [`train`] on `device`: the model, its EMA and optimiser state live there and each batch is
/// moved there once. Snapshots are written with CPU tensors whatever the device, and resuming
/// copies them into this run's device, so a run continues on another device than it began on.
pub fn train_on(
    cfg: &TrainConfig,
    run_dir: &Path,
    resume: bool,
    device: Device,
    obs: &mut dyn Observer,
) -> Result<RunSummary, TrainError> {
    cfg.validate().map_err(TrainError::Setup)?;
    std::fs::create_dir_all(run_dir).map_err(io)?;
    let state_path = run_dir.join("state.safetensors");
    let metrics_path = run_dir.join("metrics.jsonl");
    if !resume && (state_path.exists() || metrics_path.exists()) {
        return Err(TrainError::Setup(format!(
            "{} already holds a run: continue it with --resume, or choose a new directory",
            run_dir.display()
        )));
    }
    dyronet_ckpt::write_atomic(&run_dir.join("config.toml"), cfg.to_toml().as_bytes())
        .map_err(io)?;

    // The fresh initialisation (and LoRA's lora_A) come from libtorch's generator: seed it.
    tch::manual_seed(cfg.run.seed as i64);
    if cfg.run.threads > 0 {
        tch::set_num_threads(cfg.run.threads as i32);
    }
    let mut vs = nn::VarStore::new(device);
    let (spec, model, lora) = build_model(cfg, &mut vs, obs)?;
    let lora_bias = match cfg.lora.as_ref().map(|l| l.bias.as_str()) {
        Some("none") => LoraBias::None,
        _ => LoraBias::All,
    };
    if let Some(set) = &lora {
        let names = set.mark_only_lora_trainable(&vs, lora_bias);
        obs.message(&format!(
            "LoRA r = {}, α = {}: {} convs wrapped, {} adapter parameters; {} tensors train",
            set.spec.rank,
            set.spec.alpha,
            set.len(),
            set.num_params(),
            names.len()
        ));
    }
    let loss_cfg = loss_config(cfg, &spec)?;
    let (n_slots, past) = slots(&model);

    // Data.
    let (h, w) = (cfg.data.input[0], cfg.data.input[1]);
    obs.message(&format!(
        "decoding {} / {} frames at {h}x{w}",
        cfg.data.train, cfg.data.val
    ));
    let train_frames = FrameSet::load(&cfg.data.root, &cfg.data.train, (h, w), |_, _| true)
        .map_err(TrainError::Setup)?;
    let subset = cfg.data.subset.clone();
    if let Some(s) = &subset {
        s.validate().map_err(TrainError::Setup)?;
    }
    let candidate = move |gt: &dyronet_data::CocoGt, i: usize| match &subset {
        None => true,
        Some(s) => s.accepts(&gt.images[i].extra),
    };
    let flip_mode = if cfg.data.flip_mode == "compat" {
        FlipMode::Compat
    } else {
        FlipMode::Consistent
    };
    let train_set = TrainSet::new(
        train_frames,
        sample_kind(spec.family),
        past,
        n_slots,
        flip_mode,
        &candidate,
    )
    .map_err(TrainError::Setup)?;
    // Validation frames: the recipe's subset (if any), then the first `val_frames` of those.
    let val_limit = cfg.data.val_frames;
    let has_subset = cfg.data.subset.is_some();
    let val = FrameSet::load(&cfg.data.root, &cfg.data.val, (h, w), |_, i| {
        has_subset || val_limit == 0 || i < val_limit
    })
    .map_err(TrainError::Setup)?;
    let mut val_positions: Vec<usize> = (0..val.len()).filter(|&i| candidate(&val.gt, i)).collect();
    if val_limit > 0 {
        val_positions.truncate(val_limit);
    }
    if val_positions.is_empty() {
        return Err(TrainError::Setup(format!(
            "no validation frame in {} matches the subset",
            cfg.data.val
        )));
    }

    // Optimiser, schedule, EMA.
    let bs = cfg.optim.batch_size;
    let per_epoch = (train_set.len() / bs) as u64;
    if per_epoch == 0 {
        return Err(TrainError::Setup(format!(
            "{} training samples are fewer than one batch of {bs}",
            train_set.len()
        )));
    }
    let sched_total = per_epoch * cfg.optim.epochs;
    let total = if cfg.optim.max_iters > 0 {
        cfg.optim.max_iters.min(sched_total)
    } else {
        sched_total
    };
    let schedule = LrSchedule {
        kind: cfg.optim.schedule,
        lr0: cfg.optim.lr_per_image * bs as f64,
        warmup: (cfg.optim.warmup_epochs * per_epoch as f64).round() as u64,
        total: sched_total,
        min_lr_ratio: cfg.optim.min_lr_ratio,
    };
    let mut sgd = Sgd::new(
        &vs,
        SgdConfig {
            momentum: cfg.optim.momentum,
            nesterov: cfg.optim.nesterov,
            weight_decay: cfg.optim.weight_decay,
        },
    );
    // EMA of what trains plus the BatchNorm statistics (frozen weights stay bit-identical).
    let trains: std::collections::HashSet<String> = vs
        .variables()
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .map(|(k, _)| k)
        .collect();
    let mut ema = cfg
        .optim
        .ema
        .then(|| Ema::new(&vs, |k| trains.contains(k) || k.contains("running_")));
    let trainable_params: i64 = vs
        .variables()
        .values()
        .filter(|t| t.requires_grad())
        .map(|t| t.numel() as i64)
        .sum();
    let total_params: i64 = vs
        .variables()
        .iter()
        .filter(|(k, _)| !k.contains("running_"))
        .map(|(_, t)| t.numel() as i64)
        .sum();

    // Resume.
    let mut iter: u64 = 0;
    if resume {
        if state_path.exists() {
            let snap = Snapshot::read(&state_path).map_err(io)?;
            snap.restore_model(&vs).map_err(TrainError::Setup)?;
            sgd.load_state(snap.optim).map_err(TrainError::Setup)?;
            if let Some(e) = &mut ema {
                e.load_state(snap.ema, snap.ema_updates)
                    .map_err(TrainError::Setup)?;
            }
            iter = snap
                .meta
                .get("iteration")
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| TrainError::Setup("snapshot has no iteration".into()))?;
            obs.message(&format!("resumed at iteration {iter} of {total}"));
        } else {
            obs.message("no snapshot yet: starting from the beginning");
        }
        truncate_metrics(&metrics_path, iter).map_err(io)?;
    }
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(io)?;
    let mut tb = EventWriter::create(
        &run_dir.join("tensorboard"),
        resume.then_some(iter as i64 + 1),
    )
    .map_err(io)?;
    let results_path = run_dir.join("results.csv");

    // The evaluation copy of the model (EMA weights go here).
    let eval_vs = nn::VarStore::new(device);
    let (eval_model, eval_lora) = match &lora {
        None => (Model::build(&eval_vs.root(), &spec)?, None),
        Some(set) => {
            let (m, eval_set) = build_with_lora(&set.spec, || Model::build(&eval_vs.root(), &spec));
            (m?, Some(eval_set))
        }
    };

    let train_bn = cfg.model.bn == "train";
    let t0 = Instant::now();
    let mut evals = Vec::new();
    let mut last_loss = None;
    let mut imgs_since = 0usize;
    let mut t_since = Instant::now();
    let mut plan_epoch = u64::MAX;
    let mut plan: Vec<(usize, bool)> = Vec::new();
    let ckpt_every = cfg.run.checkpoint_every.max(1);
    if cfg.run.eval_at_start && iter == 0 {
        let e = evaluate_point(
            &vs,
            ema.as_ref(),
            &eval_vs,
            &eval_model,
            &val,
            &val_positions,
            0,
            0,
            t0,
        )?;
        record_eval(
            &mut metrics,
            &mut tb,
            (&metrics_path, &results_path),
            obs,
            &e,
        )?;
        evals.push(e);
    }
    // LoRA: the frozen base must come out bit-identical.
    let frozen: Vec<(String, Tensor)> = if lora.is_some() {
        vs.variables()
            .into_iter()
            .filter(|(k, t)| !t.requires_grad() && !k.contains("running_"))
            .map(|(k, t)| (k, t.detach().copy()))
            .collect()
    } else {
        Vec::new()
    };
    while iter < total {
        let epoch = iter / per_epoch;
        let in_epoch = (iter % per_epoch) as usize;
        if plan_epoch != epoch {
            plan = epoch_plan(train_set.len(), cfg.run.seed, epoch, true, cfg.data.flip_p);
            plan_epoch = epoch;
        }
        let items = &plan[in_epoch * bs..(in_epoch + 1) * bs];
        let batch = train_set.batch(items).to_device(device);
        let lr = schedule.lr(iter);
        sgd.zero_grad();
        let (raw, _) = model.forward_frames(&batch.frames[0], &batch.frames[1..], train_bn);
        let strides = model.head().strides;
        let out =
            HeadOutputs::from_raw(&raw, &strides).map_err(|e| TrainError::Setup(e.to_string()))?;
        let loss = detection_loss(&out, &batch.targets, &loss_cfg)
            .map_err(|e| TrainError::Setup(e.to_string()))?;
        let values = loss.values();
        if !values.total.is_finite() {
            return Err(TrainError::NonFinite {
                iter,
                value: format!("{}", values.total),
                snapshot: if state_path.exists() {
                    state_path.display().to_string()
                } else {
                    "none (no snapshot was written yet)".into()
                },
            });
        }
        loss.total.backward();
        sgd.step(lr);
        if let Some(e) = &mut ema {
            e.update(&vs);
        }
        iter += 1;
        imgs_since += bs;
        last_loss = Some(values);
        let p = Progress {
            iter,
            total_iters: total,
            epoch,
            lr,
            loss: values,
            images_per_s: imgs_since as f64 / t_since.elapsed().as_secs_f64().max(1e-9),
            elapsed_s: t0.elapsed().as_secs_f64(),
        };
        writeln!(
            metrics,
            "{}",
            serde_json::json!({"kind": "train", "iter": p.iter, "epoch": epoch, "lr": lr,
                "loss": values, "images_per_s": p.images_per_s, "elapsed_s": p.elapsed_s})
        )
        .map_err(io)?;
        tb.scalars(iter, &train_scalars(&p)).map_err(io)?;
        obs.iteration(&p);
        if iter.is_multiple_of(20) {
            imgs_since = 0;
            t_since = Instant::now();
        }
        let epoch_end = iter.is_multiple_of(per_epoch) || iter == total;
        let eval_now =
            epoch_end || (cfg.run.eval_every > 0 && iter.is_multiple_of(cfg.run.eval_every));
        if eval_now {
            let e = evaluate_point(
                &vs,
                ema.as_ref(),
                &eval_vs,
                &eval_model,
                &val,
                &val_positions,
                iter,
                epoch,
                t0,
            )?;
            record_eval(
                &mut metrics,
                &mut tb,
                (&metrics_path, &results_path),
                obs,
                &e,
            )?;
            evals.push(e);
            export_weights(run_dir, &eval_vs, eval_lora.as_ref(), lora_bias)?;
        }
        if iter.is_multiple_of(ckpt_every) || epoch_end {
            metrics.flush().map_err(io)?;
            tb.flush().map_err(io)?;
            let mut meta = BTreeMap::new();
            meta.insert("iteration".into(), iter.to_string());
            meta.insert("epoch".into(), epoch.to_string());
            state::save(&state_path, &vs, ema.as_ref(), &sgd, meta).map_err(io)?;
        }
    }
    metrics.flush().map_err(io)?;
    tb.flush().map_err(io)?;
    write_results(&metrics_path, &results_path)?;
    if !frozen.is_empty() {
        let live = vs.variables();
        let changed: Vec<&str> = frozen
            .iter()
            .filter(|(k, t)| live.get(k).is_none_or(|v| !v.equal(t)))
            .map(|(k, _)| k.as_str())
            .collect();
        if changed.is_empty() {
            obs.message(&format!(
                "LoRA: all {} frozen base tensors are bit-identical to their initial values",
                frozen.len()
            ));
        } else {
            return Err(TrainError::Setup(format!(
                "LoRA: frozen tensors changed: {}",
                changed.join(", ")
            )));
        }
    }
    Ok(RunSummary {
        iters: iter,
        evals,
        last_loss,
        trainable_params,
        total_params,
    })
}

/// Evaluate the EMA (else live) weights on the validation positions.
#[allow(clippy::too_many_arguments)]
fn evaluate_point(
    vs: &nn::VarStore,
    ema: Option<&Ema>,
    eval_vs: &nn::VarStore,
    eval_model: &Model,
    val: &FrameSet,
    positions: &[usize],
    iter: u64,
    epoch: u64,
    t0: Instant,
) -> Result<EvalPoint, TrainError> {
    let live: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    copy_named(eval_vs, &live);
    if let Some(e) = ema {
        copy_named(eval_vs, e.state());
    }
    let s = proxy_ap(eval_model, eval_vs.device(), val, positions).map_err(TrainError::Setup)?;
    Ok(EvalPoint {
        iter,
        epoch,
        elapsed_s: t0.elapsed().as_secs_f64(),
        ap: s.stats[0],
        ap50: s.stats[1],
        ap75: s.stats[2],
        stats: s.stats,
    })
}

fn record_eval(
    metrics: &mut std::fs::File,
    tb: &mut EventWriter,
    (metrics_path, results_path): (&Path, &Path),
    obs: &mut dyn Observer,
    e: &EvalPoint,
) -> Result<(), TrainError> {
    writeln!(
        metrics,
        "{}",
        serde_json::json!({"kind": "eval", "iter": e.iter, "epoch": e.epoch,
            "elapsed_s": e.elapsed_s, "ap": e.ap, "ap50": e.ap50, "ap75": e.ap75, "stats": e.stats})
    )
    .map_err(io)?;
    let scalars: Vec<(String, f64)> = runlog::COCO_STATS
        .iter()
        .zip(e.stats)
        .map(|(n, v)| (format!("eval/{n}"), v))
        .collect();
    tb.scalars(e.iter, &scalars).map_err(io)?;
    tb.flush().map_err(io)?;
    // Before the observer hears of it, so that it can draw from an up-to-date results.csv.
    write_results(metrics_path, results_path)?;
    obs.evaluation(e);
    Ok(())
}

/// The TensorBoard scalars of one training iteration (tags `train/<results.csv column>`).
fn train_scalars(p: &Progress) -> Vec<(String, f64)> {
    let l = &p.loss;
    let losses = [l.total, l.iou, l.obj, l.cls, l.l1, l.fg_per_gt];
    let mut v: Vec<(String, f64)> = runlog::DETECTOR_LOSSES
        .iter()
        .zip(losses)
        .map(|((c, _), x)| (format!("train/{c}"), x))
        .collect();
    v.push(("train/lr".into(), p.lr));
    v.push(("train/images_per_s".into(), p.images_per_s));
    v
}

/// `results.csv` from what `metrics.jsonl` holds now (written atomically).
fn write_results(metrics_path: &Path, results_path: &Path) -> Result<(), TrainError> {
    let text = std::fs::read_to_string(metrics_path).map_err(io)?;
    dyronet_ckpt::write_atomic(results_path, runlog::detector_results_csv(&text).as_bytes())
        .map_err(io)
}

/// Copy `values` into the same-named variables of `vs` (missing names are skipped).
fn copy_named(vs: &nn::VarStore, values: &[(String, Tensor)]) {
    let vars = vs.variables();
    tch::no_grad(|| {
        for (k, t) in values {
            if let Some(v) = vars.get(k) {
                let mut v = v.shallow_clone();
                v.copy_(t);
            }
        }
    });
}

/// `model.safetensors` (plain keys, LoRA merged) and, for LoRA runs, `lora.safetensors`.
fn export_weights(
    run_dir: &Path,
    eval_vs: &nn::VarStore,
    lora: Option<&LoraSet>,
    bias: LoraBias,
) -> Result<(), TrainError> {
    let meta = BTreeMap::new();
    let plain: Vec<(String, Tensor)> = match lora {
        None => {
            let mut v: Vec<(String, Tensor)> = eval_vs.variables().into_iter().collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        }
        Some(set) => {
            // The evaluation copy holds unmerged EMA adapters; the merged plain weights are W + ΔW.
            let adapters: Vec<(String, dyronet_ckpt::RawTensor)> = set
                .adapter_state(eval_vs, bias)
                .iter()
                .map(|(k, t)| (k.clone(), from_tensor(t)))
                .collect();
            dyronet_ckpt::write_safetensors(&run_dir.join("lora.safetensors"), &adapters, &meta)
                .map_err(io)?;
            set.merged_state(eval_vs)
        }
    };
    let raw: Vec<(String, dyronet_ckpt::RawTensor)> = plain
        .iter()
        .map(|(k, t)| (k.clone(), from_tensor(t)))
        .collect();
    dyronet_ckpt::write_safetensors(&run_dir.join("model.safetensors"), &raw, &meta).map_err(io)
}

/// Keep the metrics lines of iterations ≤ `iter` (a resumed run rewrites what came after its
/// snapshot).
fn truncate_metrics(path: &PathBuf, iter: u64) -> std::io::Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["iter"].as_u64())
                .is_some_and(|i| i <= iter)
        })
        .collect();
    let mut s = kept.join("\n");
    if !s.is_empty() {
        s.push('\n');
    }
    dyronet_ckpt::write_atomic(path, s.as_bytes())
}
