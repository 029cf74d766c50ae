#!/usr/bin/env bash
# Benchmark: one training iteration on CPU (zero_grad, forward in train mode, TAL loss with SimOTA,
# backward, SGD Nesterov with YOLOX's three groups) of StreamYOLO-nano (depthwise) and StreamYOLO-S at
# 320x512, batch 4: dyronet (libtorch via tch, crates/dyronet-train/examples/train_step.rs) vs PyTorch
# 2.11 running our own torch.nn model (bench/pt_models.py) and our own loss (bench/pt_train.py).
# Both sides run the very same problem: the Rust side dumps its initial weights, the input and the
# labels, the PyTorch side loads them, and the first iteration's loss components must agree.
# The PyTorch loss is checked first against every loss fixture (SimOTA identical, components 1e-4).
#
#   bash bench/train_step.sh [--models nano,s] [--size 320x512] [--batch 4] [--iters 8] [--warmup 2] [--threads "1 2"]
#
# Writes bench/results/train_step.md. Environment: DYRONET_PT_VENV (default bench/.venv-pt, created
# with torch==2.11.0 numpy safetensors), DYRONET_TORCH_VENV (libtorch for tch, default .venv-torch via
# scripts/setup-libtorch.sh), CARGO_TARGET_DIR (default target).
set -euo pipefail
cd "$(dirname "$0")/.."
MODELS=nano,s; SIZE=320x512; BATCH=4; ITERS=8; WARMUP=2; THREADS="1 2"
while [ $# -gt 0 ]; do
  case "$1" in
    --models) MODELS="$2"; shift 2 ;;
    --size) SIZE="$2"; shift 2 ;;
    --batch) BATCH="$2"; shift 2 ;;
    --iters) ITERS="$2"; shift 2 ;;
    --warmup) WARMUP="$2"; shift 2 ;;
    --threads) THREADS="$2"; shift 2 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
done
FIX="${DYRONET_FIXTURES:-../shared/fixtures}"
VENV="${DYRONET_PT_VENV:-bench/.venv-pt}"
if [ ! -x "$VENV/bin/python" ]; then python3 -m venv "$VENV"; echo '*' > "$VENV/.gitignore"; fi
"$VENV/bin/python" -c "import torch, safetensors, numpy" 2>/dev/null || "$VENV/bin/pip" install -q torch==2.11.0 numpy safetensors
TORCH_VENV="${DYRONET_TORCH_VENV:-.venv-torch}"
[ -f "$TORCH_VENV/env.sh" ] || DYRONET_TORCH_VENV="$TORCH_VENV" bash scripts/setup-libtorch.sh
. "$TORCH_VENV/env.sh"
TARGET="${CARGO_TARGET_DIR:-target}"
cargo build --release -q -p dyronet-train --example train_step
OUT=bench/out/train_step; mkdir -p "$OUT"; rm -f "$OUT"/*.jsonl

echo "== PyTorch loss against the loss fixtures"
OMP_NUM_THREADS=1 "$VENV/bin/python" bench/pt_train.py check "$FIX" | tee "$OUT/check.txt"

# Interleaved (dyronet then PyTorch, per model and thread count) so that a change of machine load
# hits both sides alike.
for T in $THREADS; do
  for M in ${MODELS//,/ }; do
    echo "== $M, $T thread(s): dyronet (libtorch 2.11 via tch)"
    OMP_NUM_THREADS=$T "$TARGET/release/examples/train_step" --models "$M" --size "$SIZE" --batch "$BATCH" \
      --iters "$ITERS" --warmup "$WARMUP" --threads "$T" --dump "$OUT" | tee -a "$OUT/rust.jsonl"
    echo "== $M, $T thread(s): PyTorch 2.11 (own torch.nn model and loss)"
    OMP_NUM_THREADS=$T "$VENV/bin/python" bench/pt_train.py time "$OUT/$M.safetensors" "$M" "$T" "$ITERS" "$WARMUP" \
      | tee -a "$OUT/pt.jsonl"
  done
done

"$VENV/bin/python" - "$OUT" "$SIZE" "$BATCH" "$ITERS" "$WARMUP" > bench/results/train_step.md <<'PYEOF'
import json, sys, datetime, platform
out, size, batch, iters, warmup = sys.argv[1:]
load = lambda f: [json.loads(l) for l in open(f"{out}/{f}") if l.startswith("{")]
rs, pt = load("rust.jsonl"), load("pt.jsonl")
key = lambda r: (r["model"], r["threads"])
pt = {key(r): r for r in pt}
print(f"# bench/train_step.sh — {datetime.date.today()}, {platform.machine()}, CPU, one training iteration at {size}, "
      f"batch {batch}, median / min of {iters} iterations after {warmup} warm-up\n")
print("Iteration = zero_grad → forward (train mode, BN batch statistics, frames t and t−1) → TAL loss with SimOTA "
      "→ backward → SGD (momentum 0.9, Nesterov, three YOLOX groups). Both sides start from the same weights, "
      "input and labels (dumped by the Rust side).\n")
print("PyTorch side checked first (bench/pt_train.py check):\n")
for l in open(f"{out}/check.txt"):
    print(f"* {l.strip()}")
print("\n| model | threads | dyronet median / min ms | PyTorch median / min ms | ratio (median) | ratio (min) |")
print("|---|---|---|---|---|---|")
for r in rs:
    p = pt.get(key(r))
    if p:
        print(f"| {r['model']} | {r['threads']} | {r['median']:.0f} / {r['min']:.0f} | {p['median']:.0f} / {p['min']:.0f} "
              f"| {r['median'] / p['median']:.2f} | {r['min'] / p['min']:.2f} |")
print("\nBreakdown (medians, ms; step includes zero_grad):\n")
print("| model | threads | side | forward | loss | backward | step |")
print("|---|---|---|---|---|---|---|")
for r in rs:
    for side, x in (("dyronet", r), ("PyTorch", pt.get(key(r)))):
        if x:
            print(f"| {r['model']} | {r['threads']} | {side} | {x['forward']:.1f} | {x['loss']:.1f} | {x['backward']:.1f} | {x['step']:.1f} |")
print("\nFirst iteration's loss (same weights, input and labels on both sides):\n")
print("| model | threads | side | total | iou (×5) | obj | cls | l1 | num_fg | total after one SGD step |")
print("|---|---|---|---|---|---|---|---|---|---|")
for r in rs:
    for side, x in (("dyronet", r), ("PyTorch", pt.get(key(r)))):
        if x:
            f = x["first_loss"]
            print(f"| {r['model']} | {r['threads']} | {side} | {f['total']:.5f} | {f['iou']:.5f} | {f['obj']:.5f} | {f['cls']:.5f} | {f['l1']:.5f} | {f['num_fg']} | {f.get('after_step') or float('nan'):.5f} |")
PYEOF
cat bench/results/train_step.md
