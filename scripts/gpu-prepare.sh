#!/usr/bin/env bash
# Prepares what travels to a GPU machine for scripts/gpu-check.sh, under gpu-carry/ (ignored by git):
# the release `dyronet` binary, stripped (about 10 MB), and the small model fixtures (checkpoint,
# manifest and stored tensors; the duplicate .safetensors checkpoint stays behind) as long as the
# working tree plus gpu-carry/ stays under the 64 MiB a device call carries. Then, on the machine:
#   bash scripts/gpu-check.sh --out "$OUT"           (the device tool's run, carry: ["gpu-carry"])
#
#   bash scripts/gpu-prepare.sh [--fixtures DIR] [--budget-mib 64]
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"
FIX="${DYRONET_FIXTURES:-../shared/fixtures}"
BUDGET=64
while [ $# -gt 0 ]; do
  case "$1" in
    --fixtures) FIX="$2"; shift ;;
    --budget-mib) BUDGET="$2"; shift ;;
    *) echo "gpu-prepare: unknown option $1" >&2; exit 2 ;;
  esac
  shift
done
# shellcheck disable=SC1091
. .venv-torch/env.sh
cargo build --release -q -p dyronet-cli
rm -rf gpu-carry
mkdir -p gpu-carry/fixtures
strip -o gpu-carry/dyronet target/release/dyronet
tree_bytes=$(git ls-files -z | xargs -0 du -cb 2>/dev/null | tail -1 | cut -f1)
used() { echo $(( tree_bytes + $(du -sb gpu-carry | cut -f1) )); }
limit=$(( BUDGET * 1024 * 1024 - 2 * 1024 * 1024 ))   # 2 MiB for untracked odds and ends
for name in streamyolo_nano damo_streamnet_nano longshortnet_nano yolox_nano; do
  src="$FIX/$name"
  [ -d "$src" ] || { echo "gpu-prepare: fixture $src missing" >&2; continue; }
  mkdir -p "gpu-carry/fixtures/$name"
  for f in "$src"/*; do
    case "$f" in
      *.tensors.safetensors|*.manifest.json|*.pth) cp "$f" "gpu-carry/fixtures/$name/" ;;
    esac
  done
  if [ "$(used)" -gt "$limit" ]; then
    rm -rf "gpu-carry/fixtures/$name"
    echo "gpu-prepare: $name left out (over the ${BUDGET} MiB budget)" >&2
  fi
done
echo "gpu-prepare: gpu-carry/ ready: $(ls gpu-carry/fixtures | paste -sd' ' -); working tree + carry = $(( $(used) / 1048576 )) MiB" >&2
