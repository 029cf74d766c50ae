#!/usr/bin/env bash
# Idempotent: provide libtorch 2.11 (for tch 0.24) from the PyPI torch wheel, with no Python at run
# time. Installs into a venv (default .venv-torch at the repository root, or $DYRONET_TORCH_VENV):
#   torch==2.11.0 --no-deps (libtorch's shared libraries and headers live inside the wheel), and
#   cuda-toolkit[cudart,cupti]==13.0.2 (the two small CUDA runtime libraries libtorch_cpu.so links).
# Then writes <venv>/env.sh exporting LIBTORCH and LD_LIBRARY_PATH; source it before cargo.
#
#   bash scripts/setup-libtorch.sh && . .venv-torch/env.sh && cargo build
#
# Optional: --turbojpeg also makes sure cmake, nasm and make are installed (apt-get, as root or
# through sudo, when one is missing), which the cargo feature `dyronet-data/turbojpeg` needs to
# compile the libjpeg-turbo bundled in the turbojpeg-sys crate (the decoder bit-exact with
# cv2.imread; bench/results/jpeg_decode.md). Without the flag nothing beyond libtorch is touched.
# Optional: --ffmpeg makes sure the ffmpeg and ffprobe programs are installed (apt-get package
# ffmpeg, when missing): the video frame source and --save-video (dyronet_runtime::video) run them.
set -euo pipefail
TURBOJPEG=0
FFMPEG=0
for arg in "$@"; do
  [ "$arg" = --turbojpeg ] && TURBOJPEG=1
  [ "$arg" = --ffmpeg ] && FFMPEG=1
done
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
VENV="${DYRONET_TORCH_VENV:-$ROOT/.venv-torch}"
TORCH_VERSION=2.11.0
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
PY="$VENV/bin/python"
# cuda-toolkit first: installing torch afterwards with --no-deps skips pip's resolver check.
if ! "$PY" -c "import importlib.metadata as m; m.version('cuda-toolkit')" 2>/dev/null; then
  echo "setup-libtorch: installing cuda-toolkit[cudart,cupti]==13.0.2" >&2
  "$VENV/bin/pip" install -q --disable-pip-version-check "cuda-toolkit[cudart,cupti]==13.0.2"
fi
have=$("$PY" -c "import importlib.metadata as m; print(m.version('torch'))" 2>/dev/null || true)
if [ "$have" != "$TORCH_VERSION" ]; then
  echo "setup-libtorch: installing torch==$TORCH_VERSION (wheel, no deps) into $VENV" >&2
  "$VENV/bin/pip" install -q --disable-pip-version-check --no-deps "torch==$TORCH_VERSION"
fi
SITE="$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
TORCH="$SITE/torch"
[ -f "$TORCH/lib/libtorch_cpu.so" ] || { echo "setup-libtorch: $TORCH/lib/libtorch_cpu.so missing" >&2; exit 1; }
# Every directory under site-packages/nvidia that holds shared libraries.
NV_LIBS="$(find "$SITE/nvidia" -name '*.so*' -printf '%h\n' 2>/dev/null | sort -u | paste -sd: -)"
cat > "$VENV/env.sh" <<ENV
# written by scripts/setup-libtorch.sh
export LIBTORCH="$TORCH"
export LIBTORCH_INCLUDE="$TORCH"
export LIBTORCH_LIB="$TORCH"
export LD_LIBRARY_PATH="$TORCH/lib${NV_LIBS:+:$NV_LIBS}\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
ENV
if [ "$TURBOJPEG" = 1 ]; then
  missing=()
  for tool in cmake nasm make; do command -v "$tool" >/dev/null || missing+=("$tool"); done
  if [ ${#missing[@]} -gt 0 ]; then
    SUDO=""
    [ "$(id -u)" = 0 ] || SUDO=sudo
    if ! command -v apt-get >/dev/null; then
      echo "setup-libtorch: --turbojpeg needs ${missing[*]}: install them with your package manager" >&2
      exit 1
    fi
    echo "setup-libtorch: installing ${missing[*]} (apt-get) for the turbojpeg feature" >&2
    $SUDO apt-get install -y -q "${missing[@]}" >/dev/null \
      || { $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q "${missing[@]}" >/dev/null; }
    for tool in "${missing[@]}"; do
      command -v "$tool" >/dev/null || { echo "setup-libtorch: $tool still missing after apt-get" >&2; exit 1; }
    done
  fi
  echo "setup-libtorch: cmake, nasm and make present; build with --features dyronet-data/turbojpeg" >&2
fi
if [ "$FFMPEG" = 1 ]; then
  if ! command -v ffmpeg >/dev/null || ! command -v ffprobe >/dev/null; then
    SUDO=""
    [ "$(id -u)" = 0 ] || SUDO=sudo
    if ! command -v apt-get >/dev/null; then
      echo "setup-libtorch: --ffmpeg needs ffmpeg and ffprobe: install ffmpeg with your package manager" >&2
      exit 1
    fi
    echo "setup-libtorch: installing ffmpeg (apt-get) for video input and --save-video" >&2
    $SUDO apt-get install -y -q ffmpeg >/dev/null \
      || { $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q ffmpeg >/dev/null; }
    for tool in ffmpeg ffprobe; do
      command -v "$tool" >/dev/null || { echo "setup-libtorch: $tool still missing after apt-get" >&2; exit 1; }
    done
  fi
  echo "setup-libtorch: ffmpeg present ($(command -v ffmpeg))" >&2
fi
echo "setup-libtorch: ready; . $VENV/env.sh" >&2
