//! One training iteration on CPU — zero_grad → forward (train mode, BatchNorm batch statistics) →
//! TAL detection loss with SimOTA → backward → SGD (Nesterov, YOLOX groups) — of StreamYOLO models
//! at batch B, timed after warm-up, with the time split into its four parts.
//!
//! ```text
//! . .venv-torch/env.sh && cargo run --release -p dyronet-train --example train_step -- \
//!     [--models nano,s] [--size 320x512] [--batch 4] [--iters 8] [--warmup 2] [--threads 1] [--dump DIR]
//! ```
//! Models: `nano` (YOLOX-Nano scale, depthwise), `nano-fixture` (the fixtures' plain-conv nano),
//! `tiny`, `s`; all StreamYOLO with 8 classes. Inputs are seeded random frames `[B, 6, H, W]` and a
//! fixed label set (5–15 objects per image, current and future GT, one fast mover per image that
//! gets the TAL ignore value, one object present only in the current frame).
//!
//! With `--dump DIR` the initial weights (the state_dict keys), the inputs and the targets are
//! written to `DIR/<model>.safetensors` so that the PyTorch side (`bench/pt_train.py`) runs the very
//! same problem; the first iteration's loss components are printed for the cross-check.
//!
//! Output: one JSON object per model on stdout (times in ms).

use std::time::Instant;

use dyronet_detectors::zoo::{Model, ModelSpec};
use dyronet_train::loss::{detection_loss, HeadOutputs, LossConfig, TalParams, Targets};
use dyronet_train::optim::{Sgd, SgdConfig};
use tch::{nn, Device, Kind, Tensor};

/// Labels per image: rows (class, cx, cy, w, h), `max_labels` rows (zero padding).
const MAX_LABELS: usize = 120;

/// A small deterministic generator (64-bit LCG, top 53 bits as a uniform in [0, 1)).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next()
    }
}

/// (future, current) `[B, MAX_LABELS, 5]` for images of `h`×`w`.
fn labels(b: usize, h: f64, w: f64, nc: i64) -> (Tensor, Tensor) {
    let mut rng = Lcg(2026);
    let mut fut = vec![0f32; b * MAX_LABELS * 5];
    let mut cur = vec![0f32; b * MAX_LABELS * 5];
    for i in 0..b {
        let n = 5 + (7 * i + 3) % 11;
        let put = |buf: &mut Vec<f32>, j: usize, row: [f64; 5]| {
            let o = (i * MAX_LABELS + j) * 5;
            for (k, v) in row.iter().enumerate() {
                buf[o + k] = *v as f32;
            }
        };
        for j in 0..n {
            let bw = rng.range(16.0, 0.3 * w);
            let bh = rng.range(16.0, 0.3 * h);
            let cx = rng.range(bw / 2.0 + 1.0, w - bw / 2.0 - 1.0);
            let cy = rng.range(bh / 2.0 + 1.0, h - bh / 2.0 - 1.0);
            let class = ((i + 3 * j) % nc as usize) as f64;
            put(&mut cur, j, [class, cx, cy, bw, bh]);
            // Object 1 moves by more than its size (TAL ignore value); the others a few pixels.
            let (dx, dy) = if j == 1 {
                (bw * 1.2, 0.0)
            } else {
                (rng.range(-6.0, 6.0), rng.range(-4.0, 4.0))
            };
            let s = rng.range(0.95, 1.05);
            let (fw, fh) = (bw * s, bh * s);
            let fx = (cx + dx).clamp(fw / 2.0 + 1.0, w - fw / 2.0 - 1.0);
            let fy = (cy + dy).clamp(fh / 2.0 + 1.0, h - fh / 2.0 - 1.0);
            put(&mut fut, j, [class, fx, fy, fw, fh]);
        }
        // One object visible only in the current frame.
        let (bw, bh) = (rng.range(16.0, 64.0), rng.range(16.0, 64.0));
        let cx = rng.range(bw, w - bw);
        let cy = rng.range(bh, h - bh);
        put(&mut cur, n, [(i % nc as usize) as f64, cx, cy, bw, bh]);
    }
    let shape = [b as i64, MAX_LABELS as i64, 5];
    (
        Tensor::from_slice(&fut).reshape(shape),
        Tensor::from_slice(&cur).reshape(shape),
    )
}

fn stats(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0])
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |k: &str, d: &str| {
        args.iter()
            .position(|a| a == k)
            .and_then(|i| args.get(i + 1))
            .cloned()
            .unwrap_or_else(|| d.to_string())
    };
    let size = arg("--size", "320x512");
    let (h, w) = size
        .split_once('x')
        .and_then(|(a, b)| Some((a.parse::<i64>().ok()?, b.parse::<i64>().ok()?)))
        .unwrap_or_else(|| {
            eprintln!("--size must be HxW, e.g. 320x512 (got {size:?})");
            std::process::exit(2)
        });
    let num = |k: &str, d: &str| -> usize {
        arg(k, d).parse().unwrap_or_else(|_| {
            eprintln!("{k} must be a non-negative integer");
            std::process::exit(2)
        })
    };
    let batch = num("--batch", "4");
    let iters = num("--iters", "8").max(1);
    let warmup = num("--warmup", "2");
    let threads = num("--threads", "1") as i32;
    let models = arg("--models", "nano,s");
    let dump = args
        .iter()
        .position(|a| a == "--dump")
        .and_then(|i| args.get(i + 1))
        .map(std::path::PathBuf::from);
    tch::set_num_threads(threads);
    let nc = 8;

    for name in models.split(',') {
        let spec = ModelSpec::new("streamyolo", name, nc).unwrap_or_else(|e| {
            eprintln!("{e}");
            std::process::exit(2)
        });
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let model = Model::build(&vs.root(), &spec).unwrap_or_else(|e| {
            eprintln!("{e}");
            std::process::exit(2)
        });
        // YOLOX `initialize_biases` (prior 0.01) on the class and objectness biases.
        let prior = -((1.0f64 - 0.01) / 0.01).ln();
        tch::no_grad(|| {
            for (k, mut t) in vs.variables() {
                if (k.contains("head.cls_preds.") || k.contains("head.obj_preds."))
                    && k.ends_with("bias")
                {
                    let _ = t.fill_(prior);
                }
            }
        });
        let x = (Tensor::rand([batch as i64, 6, h, w], (Kind::Float, Device::Cpu)) * 255.0).floor();
        let (future, current) = labels(batch, h as f64, w as f64, nc);
        if let Some(dir) = &dump {
            std::fs::create_dir_all(dir).unwrap_or_else(|e| {
                eprintln!("{}: {e}", dir.display());
                std::process::exit(1)
            });
            let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
            named.push(("input".into(), x.shallow_clone()));
            named.push(("targets.future".into(), future.shallow_clone()));
            named.push(("targets.current".into(), current.shallow_clone()));
            let path = dir.join(format!("{name}.safetensors"));
            Tensor::write_safetensors(&named, &path).unwrap_or_else(|e| {
                eprintln!("{}: {e}", path.display());
                std::process::exit(1)
            });
        }
        let targets = Targets {
            future,
            current: Some(current),
        };
        let loss_cfg = LossConfig::tal(
            nc,
            TalParams::original("streamyolo", name).unwrap_or(TalParams::DYRONET_UPSTREAM),
        );
        let mut sgd = Sgd::new(&vs, SgdConfig::default());
        let lr = 0.001 / 64.0 * batch as f64;
        let frame = x.narrow(1, 0, 3);
        let past = [x.narrow(1, 3, 3)];
        let strides = model.head().strides;
        let mut parts: [Vec<f64>; 5] = Default::default();
        let mut first = None;
        let mut second = None;
        for it in 0..warmup + iters {
            let t0 = Instant::now();
            sgd.zero_grad();
            let t1 = Instant::now();
            let (raw, _) = model.forward_frames(&frame, &past, true);
            let out = HeadOutputs::from_raw(&raw, &strides).unwrap_or_else(|e| {
                eprintln!("{e}");
                std::process::exit(1)
            });
            let t2 = Instant::now();
            let loss = detection_loss(&out, &targets, &loss_cfg).unwrap_or_else(|e| {
                eprintln!("{e}");
                std::process::exit(1)
            });
            let t3 = Instant::now();
            loss.total.backward();
            let t4 = Instant::now();
            sgd.step(lr);
            let t5 = Instant::now();
            if it == 0 {
                first = Some(loss.values());
            } else if it == 1 {
                second = Some(loss.values().total);
            }
            if it >= warmup {
                let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
                parts[0].push(ms(t0, t5));
                parts[1].push(ms(t1, t2));
                parts[2].push(ms(t2, t3));
                parts[3].push(ms(t3, t4));
                parts[4].push(ms(t0, t1) + ms(t4, t5));
            }
        }
        let [total, fwd, loss, bwd, step] = parts.map(stats);
        let first = first.expect("at least one iteration");
        let params: i64 = vs
            .variables()
            .values()
            .filter(|t| t.requires_grad())
            .map(|t| t.numel() as i64)
            .sum();
        println!(
            "{}",
            serde_json::json!({
                "model": format!("streamyolo-{name}"),
                "threads": threads,
                "batch": batch,
                "size": [h, w],
                "iters": iters,
                "params": params,
                "median": total.0, "min": total.1,
                "forward": fwd.0, "loss": loss.0, "backward": bwd.0, "step": step.0,
                "first_loss": {
                    "total": first.total, "iou": first.iou, "obj": first.obj,
                    "cls": first.cls, "l1": first.l1, "num_fg": first.num_fg,
                    "after_step": second,
                },
            })
        );
    }
}
