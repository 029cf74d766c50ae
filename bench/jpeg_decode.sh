#!/usr/bin/env bash
# JPEG decode parity and speed: cv2.imread (opencv-python-headless, libjpeg-turbo inside) vs
# dyronet's JPEG backends (crates/dyronet-data/src/preprocess.rs: jpeg-decoder, zune-jpeg, and
# libjpeg-turbo through the `turbojpeg` crate when its feature builds).
#
#   bash bench/jpeg_decode.sh [--repeat N] [--no-turbojpeg]     (default 15 decodes per file)
#
# Files: every *.jpg under the fixtures root (preprocess/ q90 4:2:0 colour, nuscenes_2d/ grey
# 1600x900), a small synthetic world written by `dyronet data synth`'s generator (quality 88),
# and variants of the lossless fixture preprocess/src_B_900x1600.png written by cv2.imwrite
# (q75/q95, 4:4:4, 4:2:2, progressive, restart markers, grey, odd size).
# Per file and backend: share of identical values, mean / max abs difference to cv2.imread, and
# median decode time (one thread, file bytes in memory for Rust; cv2.imread reads the file).
#
# The turbojpeg feature compiles the libjpeg-turbo 3.1 sources bundled in the turbojpeg-sys
# crate with cmake and nasm (a static library, ~1 min on 2 cores); when either tool is missing
# the script tries `apt-get install -y cmake nasm` (Debian/Ubuntu, as root), else runs without
# turbojpeg. Everything Python goes into bench/.venv-cv (numpy, opencv-python-headless).
set -euo pipefail
cd "$(dirname "$0")/.."
REPEAT=15
TURBO=1
while [ $# -gt 0 ]; do
  case "$1" in
    --repeat) REPEAT="$2"; shift 2 ;;
    --no-turbojpeg) TURBO=0; shift ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
done
FIX="${DYRONET_FIXTURES:-../shared/fixtures}"
export FIX
VENV=bench/.venv-cv
OUT=bench/out/jpeg_decode
rm -rf "$OUT"; mkdir -p "$OUT"
if [ ! -x "$VENV/bin/python" ]; then python3 -m venv "$VENV"; echo '*' > "$VENV/.gitignore"; fi
"$VENV/bin/python" -c "import numpy, cv2" 2>/dev/null || "$VENV/bin/pip" install -q numpy opencv-python-headless
PY="$VENV/bin/python"
FEATURES=()
if [ "$TURBO" = 1 ]; then
  if ! command -v cmake >/dev/null || ! command -v nasm >/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
      apt-get install -y -q cmake nasm >/dev/null || { apt-get update -q >/dev/null && apt-get install -y -q cmake nasm >/dev/null; } || true
    fi
  fi
  if command -v cmake >/dev/null && command -v nasm >/dev/null; then
    FEATURES=(--features dyronet-data/turbojpeg)
  else
    echo "cmake and/or nasm missing: measuring without turbojpeg" >&2
  fi
fi
cargo build --release -q -p dyronet-data "${FEATURES[@]}" --example jpeg_bench
"$PY" bench/jpeg_decode.py variants "$FIX/preprocess/src_B_900x1600.png" "$OUT/variants"
echo "machine: $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg)"
target/release/examples/jpeg_bench --out "$OUT/raw" --repeat "$REPEAT" \
  "$FIX" "$OUT/variants" --synth "$OUT/synth" > "$OUT/rust.jsonl"
"$PY" bench/jpeg_decode.py compare "$OUT/rust.jsonl" "$REPEAT"
