#!/usr/bin/env bash
# Benchmark: CPU forward latency at batch 1 (default 600x960) of StreamYOLO-S offline and streaming,
# LongShortNet-S and DAMO-StreamNet-S: dyronet (libtorch via tch) vs PyTorch 2.11 running our own
# torch.nn definitions (bench/pt_models.py, proven faithful first: the fixture checkpoints reproduce
# the fixture outputs; DAMO's deformable convolution is torchvision's deform_conv2d there). Same
# thread count, sequential runs, median and minimum; DAMO also gets a per-stage breakdown on both sides.
#
#   bash bench/detector_latency.sh [--size 600x960] [--runs 10] [--threads 2]
#
# Installs torch==2.11.0 (with its dependencies, several GB), torchvision==0.26.0 (its matching
# release, for deform_conv2d; its import needs pillow), numpy and safetensors into bench/.venv-pt
# (VENV=... to use another one).
set -euo pipefail
cd "$(dirname "$0")/.."
SIZE=600x960; RUNS=10; THREADS=2
while [ $# -gt 0 ]; do
  case "$1" in
    --size) SIZE="$2"; shift 2 ;;
    --runs) RUNS="$2"; shift 2 ;;
    --threads) THREADS="$2"; shift 2 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
done
H="${SIZE%x*}"; W="${SIZE#*x}"
FIX="${DYRONET_FIXTURES:-../shared/fixtures}"
VENV="${VENV:-bench/.venv-pt}"
if [ ! -x "$VENV/bin/python" ]; then python3 -m venv "$VENV"; echo '*' > "$VENV/.gitignore"; fi
"$VENV/bin/python" -c "import torch, safetensors, numpy" 2>/dev/null || "$VENV/bin/pip" install -q torch==2.11.0 numpy safetensors
"$VENV/bin/python" -c "import torchvision" 2>/dev/null || "$VENV/bin/pip" install -q --no-deps torchvision==0.26.0 pillow
"$VENV/bin/python" bench/pt_models.py check "$FIX"
bash scripts/setup-libtorch.sh
. .venv-torch/env.sh
cargo build --release -q -p dyronet-detectors --example latency
mkdir -p bench/out
echo "== dyronet (libtorch 2.11 via tch)"
OMP_NUM_THREADS=$THREADS target/release/examples/latency --size "$SIZE" --runs "$RUNS" --threads "$THREADS" | tee bench/out/latency_rust.txt
echo "== PyTorch 2.11 (own torch.nn definitions)"
OMP_NUM_THREADS=$THREADS "$VENV/bin/python" bench/pt_models.py latency "$H" "$W" "$RUNS" "$THREADS" | tee bench/out/latency_pt.json
python3 - <<'PYEOF'
import json, re
pt = json.load(open("bench/out/latency_pt.json"))
rs = {}
for line in open("bench/out/latency_rust.txt"):
    m = re.match(r"(\S+ \S+) \(.*\)\s+([\d.]+)\s+([\d.]+)", line)
    if m:
        rs[m.group(1)] = (float(m.group(2)), float(m.group(3)))
print("\n| model | dyronet median / min ms | PyTorch median / min ms | ratio (median) |")
print("|---|---|---|---|")
for k, (pm, pn) in pt.items():
    if k in rs:
        rm, rn = rs[k]
        print(f"| {k} | {rm:.1f} / {rn:.1f} | {pm:.1f} / {pn:.1f} | {rm / pm:.2f} |")
PYEOF
