#!/usr/bin/env bash
# Idempotent: provide libtorch 2.11 (for tch 0.24) from the PyPI torch wheel, with no Python at run
# time. Installs into a venv (default .venv-torch at the repository root, or $DYRONET_TORCH_VENV):
#   torch==2.11.0 --no-deps (libtorch's shared libraries and headers live inside the wheel), and
#   cuda-toolkit[cudart,cupti]==13.0.2 (the two small CUDA runtime libraries libtorch_cpu.so links).
# Then writes <venv>/env.sh exporting LIBTORCH and LD_LIBRARY_PATH; source it before cargo.
#
#   bash scripts/setup-libtorch.sh && . .venv-torch/env.sh && cargo build
#
# That is enough for the CPU. The wheel's libtorch_cuda.so needs ten more CUDA libraries (cuBLAS,
# cuDNN, NCCL, cuSPARSE(Lt), cuFFT, cuRAND, cuFile, nvSHMEM, nvJitLink: `ldd` names them):
#   --cuda               also installs them, at the versions the torch wheel pins in its own
#                        METADATA (Requires-Dist, read from the installed wheel), leaving out what
#                        only Python needs (triton, cuda-bindings). About 3 GB.
#   --cuda-requirements  prints those requirements (one per line) and exits; installs nothing
#                        beyond the CPU setup.
#   --use-existing DIR   uses an existing PyTorch 2.11 installation instead of installing one (GPU
#                        servers with PyTorch and no internet): DIR is its torch package directory
#                        (python -c 'import torch, os; print(os.path.dirname(torch.__file__))'), or set
#                        DYRONET_EXISTING_TORCH=DIR. Nothing is installed; env.sh is written into the
#                        venv directory as usual, with DIR/lib and the nvidia/*/lib directories beside
#                        DIR's site-packages on the library path.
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
CUDA=0
CUDA_REQS=0
EXISTING="${DYRONET_EXISTING_TORCH:-}"
while [ $# -gt 0 ]; do
  case "$1" in
    --turbojpeg) TURBOJPEG=1 ;;
    --ffmpeg) FFMPEG=1 ;;
    --cuda) CUDA=1 ;;
    --cuda-requirements) CUDA_REQS=1 ;;
    --use-existing)
      [ $# -ge 2 ] || { echo "setup-libtorch: --use-existing needs the torch package directory" >&2; exit 2; }
      EXISTING="$2"; shift ;;
    --use-existing=*) EXISTING="${1#--use-existing=}" ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "setup-libtorch: unknown option $1 (--help lists them)" >&2; exit 2 ;;
  esac
  shift
done
if [ -n "$EXISTING" ] && [ "$CUDA" = 1 ]; then
  echo "setup-libtorch: --use-existing installs nothing; --cuda cannot go with it (the existing installation brings its own CUDA libraries)" >&2
  exit 2
fi
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
VENV="${DYRONET_TORCH_VENV:-$ROOT/.venv-torch}"
TORCH_VERSION=2.11.0
# The CUDA requirements the installed torch wheel pins (Requires-Dist of its METADATA): the
# cuda-toolkit extras and the nvidia-* packages for Linux, without the Python-only ones.
cuda_requirements() {
  "$1" - <<'PY'
import importlib.metadata as m
import re
python_only = {"triton", "cuda-bindings"}
for req in m.requires("torch") or []:
    spec, _, marker = req.partition(";")
    name = re.split(r"[\[<>=!~ ]", spec.strip(), maxsplit=1)[0].lower()
    if "extra" in marker or name in python_only:
        continue
    if 'platform_system == "Linux"' not in marker and marker.strip():
        continue
    if name == "cuda-toolkit" or name.startswith("nvidia-"):
        print(spec.strip())
PY
}
write_env() { # TORCH_DIR SITE_PACKAGES
  local torch="$1" site="$2" nv_libs
  # Every directory under site-packages/nvidia that holds shared libraries.
  nv_libs="$(find "$site/nvidia" -name '*.so*' -printf '%h\n' 2>/dev/null | sort -u | paste -sd: -)"
  mkdir -p "$VENV"
  cat > "$VENV/env.sh" <<ENV
# written by scripts/setup-libtorch.sh
export LIBTORCH="$torch"
export LIBTORCH_INCLUDE="$torch"
export LIBTORCH_LIB="$torch"
export LD_LIBRARY_PATH="$torch/lib${nv_libs:+:$nv_libs}\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
ENV
}
if [ -n "$EXISTING" ]; then
  TORCH="$(cd "$EXISTING" 2>/dev/null && pwd)" \
    || { echo "setup-libtorch: --use-existing $EXISTING: no such directory" >&2; exit 1; }
  [ -f "$TORCH/lib/libtorch_cpu.so" ] || {
    echo "setup-libtorch: $TORCH/lib/libtorch_cpu.so missing: --use-existing wants the torch package directory (site-packages/torch)" >&2
    exit 1; }
  version="$(sed -n "s/^__version__ = ['\"]\([^'\"]*\)['\"].*/\1/p" "$TORCH/version.py" 2>/dev/null || true)"
  case "$version" in
    "$TORCH_VERSION"|"$TORCH_VERSION"+*) ;;
    *) echo "setup-libtorch: $TORCH is torch ${version:-of unknown version}; tch 0.24 needs $TORCH_VERSION" >&2; exit 1 ;;
  esac
  write_env "$TORCH" "$(dirname "$TORCH")"
  cuda="no libtorch_cuda.so (CPU only)"
  [ -f "$TORCH/lib/libtorch_cuda.so" ] && cuda="with libtorch_cuda.so"
  echo "setup-libtorch: using the existing torch $version at $TORCH ($cuda); nothing installed" >&2
else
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
  if [ "$CUDA_REQS" = 1 ]; then
    cuda_requirements "$PY"
    exit 0
  fi
  SITE="$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
  TORCH="$SITE/torch"
  [ -f "$TORCH/lib/libtorch_cpu.so" ] || { echo "setup-libtorch: $TORCH/lib/libtorch_cpu.so missing" >&2; exit 1; }
  if [ "$CUDA" = 1 ]; then
    mapfile -t reqs < <(cuda_requirements "$PY")
    [ ${#reqs[@]} -gt 0 ] || { echo "setup-libtorch: the torch wheel's METADATA names no CUDA requirement" >&2; exit 1; }
    # pip skips what is already installed at the pinned version (idempotent).
    echo "setup-libtorch: --cuda: installing ${reqs[*]}" >&2
    # torch was installed --no-deps, so pip's resolver reports torch's Python-only requirements
    # (sympy, triton, ...) as missing after any install: expected here, and filtered out.
    if ! "$VENV/bin/pip" install -q --disable-pip-version-check "${reqs[@]}" 2>"$VENV/pip-cuda.log"; then
      cat "$VENV/pip-cuda.log" >&2
      exit 1
    fi
    grep -v -e "^ERROR: pip's dependency resolver" -e "^torch [0-9.]* requires" \
      -e "the source of the following dependency conflicts" "$VENV/pip-cuda.log" >&2 || true
  fi
  write_env "$TORCH" "$SITE"
  if [ "$CUDA" = 1 ]; then
    # shellcheck disable=SC1091
    missing="$(. "$VENV/env.sh" && ldd "$TORCH/lib/libtorch_cuda.so" | awk '/not found/ {print $1}' | paste -sd' ' -)"
    [ -z "$missing" ] || { echo "setup-libtorch: --cuda: libtorch_cuda.so still misses $missing" >&2; exit 1; }
    echo "setup-libtorch: --cuda: every library libtorch_cuda.so needs is in place" >&2
  fi
fi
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
