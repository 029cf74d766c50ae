#!/usr/bin/env bash
# Benchmark: decode a 1200x1920 JPEG (fixture preprocess/src_A_1200x1920.q90.jpg) N times and
# resize it to 600x960 (INTER_LINEAR): OpenCV (cv2.imread + cv2.resize, cv2.setNumThreads(1))
# vs dyronet's FrameLoader (1 and 2 workers, each JPEG backend; CHW float32 output) and the serial
# Rust decode+resize (HWC uint8, what cv2 computes) per JPEG backend.
# Runs sequentially on this machine and prints frames/s side by side.
#
#   bash bench/preprocess.sh [--repeat N] [--rounds R]   (defaults 200 frames, 3 rounds)
#
# Each configuration runs R times, interleaved; the table shows the best round of each (the
# machine is shared, so the slower rounds mostly measure other load).
#
# Everything runs twice: with glibc's default malloc settings, and with
#   GLIBC_TUNABLES=glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=536870912
# ("malloc tuned"). Every frame allocates and frees ~15 MB (decoded image, resized image, CHW
# tensor); with the defaults glibc returns that memory to the kernel each time and the next frame
# page-faults it back in (~3800 minor faults per frame), which costs several ms per frame and,
# across threads, TLB shootdowns. The tuned settings keep it in the heap (OpenCV gets them too).
#
# Everything it installs goes into bench/.venv-cv (numpy, opencv-python-headless from PyPI).
set -euo pipefail
cd "$(dirname "$0")/.."
REPEAT=200
ROUNDS=3
while [ $# -gt 0 ]; do
  case "$1" in
    --repeat) REPEAT="$2"; shift 2 ;;
    --rounds) ROUNDS="$2"; shift 2 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
done
VENV=bench/.venv-cv
OUT=bench/out
mkdir -p "$OUT"
FIX="${DYRONET_FIXTURES:-../shared/fixtures}"
IMG="$FIX/preprocess/src_A_1200x1920.q90.jpg"
[ -f "$IMG" ] || { echo "missing $IMG (set DYRONET_FIXTURES)" >&2; exit 1; }
if [ ! -x "$VENV/bin/python" ]; then python3 -m venv "$VENV"; echo '*' > "$VENV/.gitignore"; fi
"$VENV/bin/python" -c "import numpy, cv2" 2>/dev/null || "$VENV/bin/pip" install -q numpy opencv-python-headless
PY="$VENV/bin/python"
cargo build --release -q -p dyronet-data --example loader_bench
BIN=target/release/examples/loader_bench
echo "machine: $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg); image $IMG; $REPEAT frames; 600x960"
TUNED=glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=536870912
one_round() {
  "$PY" bench/cv_preprocess.py "$IMG" "$REPEAT" 600 960 1
  "$PY" bench/cv_preprocess.py "$IMG" "$REPEAT" 600 960 1 chw
  "$BIN" --image "$IMG" --repeat "$REPEAT" --mode resize-only --backend jpeg-decoder
  "$BIN" --image "$IMG" --repeat "$REPEAT" --mode resize-only --backend zune
  for B in jpeg-decoder zune; do
    "$BIN" --image "$IMG" --repeat "$REPEAT" --mode plain --workers 1 --backend "$B"
    "$BIN" --image "$IMG" --repeat "$REPEAT" --mode plain --workers 2 --backend "$B"
  done
  "$BIN" --image "$IMG" --repeat "$REPEAT" --mode letterbox --workers 2 --backend zune
}
for ROUND in $(seq "$ROUNDS"); do
  one_round | sed 's/^{/{"variant": "default malloc", /'
  GLIBC_TUNABLES=$TUNED one_round | sed 's/^{/{"variant": "malloc tuned", /'
done | tee "$OUT/preprocess_timings.jsonl"
"$PY" - "$OUT/preprocess_timings.jsonl" <<'PYEOF'
import json, sys
best = {}
for l in open(sys.argv[1]):
    r = json.loads(l)
    k = (r["variant"], r["name"])
    if k not in best or r["fps"] > best[k]["fps"]:
        best[k] = r
variants = list(dict.fromkeys(v for v, _ in best))
names = list(dict.fromkeys(n for _, n in best))
print()
print(f"frames/s, best of rounds (ratio to the first OpenCV row of the same column)")
print(f"{'':62s}" + "".join(f" {v:>22s}" for v in variants))
for n in names:
    cells = []
    for v in variants:
        r, base = best.get((v, n)), best[(v, names[0])]["fps"]
        cells.append(f" {r['fps']:13.1f} ({r['fps'] / base:4.2f}x)" if r else f" {'-':>22s}")
    print(f"{n:62s}" + "".join(cells))
PYEOF
