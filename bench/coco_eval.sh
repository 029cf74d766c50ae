#!/usr/bin/env bash
# Benchmark: `dyronet eval coco` vs pycocotools (and faster-coco-eval) on an Argoverse-HD-val-sized
# case (15 062 images, 8 classes, ~100 detections per image), side by side, sequentially, on this
# machine. Checks that all tools give the same 12 stats, then prints wall time, ratio and peak memory.
#
#   bash bench/coco_eval.sh [--images N]       (default 15062; first run generates the case, ~1 min)
#
# Everything it installs goes into bench/.venv (numpy, pycocotools, faster-coco-eval from PyPI).
set -euo pipefail
cd "$(dirname "$0")/.."
IMAGES=15062
[ "${1:-}" = "--images" ] && IMAGES="$2"
VENV=bench/.venv
OUT=bench/out
CASE="$OUT/argo_like_${IMAGES}"
mkdir -p "$OUT"
if [ ! -x "$VENV/bin/python" ]; then python3 -m venv "$VENV"; fi
"$VENV/bin/python" -c "import numpy, pycocotools" 2>/dev/null || "$VENV/bin/pip" install -q numpy pycocotools
HAVE_FASTER=1
"$VENV/bin/python" -c "import faster_coco_eval" 2>/dev/null || "$VENV/bin/pip" install -q faster-coco-eval || HAVE_FASTER=0
PY="$VENV/bin/python"
[ -f "$CASE/dets.json" ] || "$PY" bench/gen_argoverse_like.py "$CASE" --images "$IMAGES"
cargo build --release -q -p dyronet-cli
BIN=target/release/dyronet
GT="$CASE/gt.json"; DT="$CASE/dets.json"
echo "machine: $(nproc) cores, $(python3 -c 'import platform;print(platform.processor() or platform.machine())')"
echo "case: $(du -h "$DT" | cut -f1) of detections"
run() { "$PY" bench/measure.py "$@"; }
{
  RAYON_NUM_THREADS=1 run "dyronet (1 thread)" -- "$BIN" eval coco --gt "$GT" --dets "$DT" --json "$OUT/dyronet_1t.json" -q
  RAYON_NUM_THREADS=2 run "dyronet (2 threads)" -- "$BIN" eval coco --gt "$GT" --dets "$DT" --json "$OUT/dyronet_2t.json" -q
  run "pycocotools" -- "$PY" bench/py_coco_eval.py pycocotools "$GT" "$DT" "$OUT/pycocotools.json"
  if [ "$HAVE_FASTER" = 1 ]; then run "faster-coco-eval" -- "$PY" bench/py_coco_eval.py faster "$GT" "$DT" "$OUT/faster.json"; fi
} | tee "$OUT/timings.jsonl"
"$PY" - "$OUT" <<'PYEOF'
import json, sys, os
out = sys.argv[1]
rows = [json.loads(l) for l in open(os.path.join(out, "timings.jsonl"))]
ref = json.load(open(os.path.join(out, "pycocotools.json")))["stats"]
files = {"dyronet (1 thread)": "dyronet_1t.json", "dyronet (2 threads)": "dyronet_2t.json",
         "pycocotools": "pycocotools.json", "faster-coco-eval": "faster.json"}
py = next(r for r in rows if r["label"] == "pycocotools")["wall_s"]
print()
print(f"| tool | wall s | vs pycocotools | peak MB | max |stat - pycocotools| |")
print(f"|---|---|---|---|---|")
for r in rows:
    st = json.load(open(os.path.join(out, files[r["label"]])))["stats"]
    diff = max(abs(a - b) for a, b in zip(st, ref))
    print(f"| {r['label']} | {r['wall_s']:.2f} | {py / r['wall_s']:.1f}x | {r['max_rss_mb']:.0f} | {diff:.1e} |")
dy = json.load(open(os.path.join(out, "dyronet_1t.json")))["stats"]
assert max(abs(a - b) for a, b in zip(dy, ref)) <= 1e-12, "dyronet stats differ from pycocotools"
print("\ndyronet's 12 stats equal pycocotools' within 1e-12")
PYEOF
