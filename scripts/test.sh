#!/usr/bin/env bash
# The test suite, as README.md and .ci/run call it (after `. .venv-torch/env.sh`):
#
#   1. `cargo test --workspace` with the CPU's own kernels;
#   2. the float-sensitive part (every crate that runs libtorch) again with the kernel set capped
#      at AVX2 (oneDNN, ATen and MKL read these once per process, hence a second process). A cap
#      only lowers the kernel set: on a CPU without AVX-512 both passes would run the same kernels,
#      so the second pass is skipped there (DYRONET_TEST_ISA_PASSES=both forces it, =default skips it).
#
# The tests must be tolerant by construction (dyronet_geom::matching for detections, carried
# tolerances for tensors); the second pass only catches what slipped through on AVX-512 machines.
# Extra arguments go to both `cargo test` runs (e.g. `bash scripts/test.sh -- --test-threads 2`).
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== test pass 1: default CPU kernels" >&2
cargo test --workspace "$@"

passes="${DYRONET_TEST_ISA_PASSES:-auto}"
has_avx512=0
grep -qw avx512f /proc/cpuinfo 2>/dev/null && has_avx512=1
if [ "$passes" = default ]; then
  echo "== test pass 2 skipped (DYRONET_TEST_ISA_PASSES=default)" >&2
  exit 0
fi
if [ "$passes" = auto ] && [ "$has_avx512" = 0 ]; then
  echo "== test pass 2 skipped: this CPU has no AVX-512 (an AVX2 cap would change nothing)" >&2
  exit 0
fi
echo "== test pass 2: libtorch crates with the kernel set capped at AVX2" >&2
ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 MKL_ENABLE_INSTRUCTIONS=AVX2 \
  cargo test -p dyronet-nn -p dyronet-detectors -p dyronet-train -p dyronet-router -p dyronet-cli "$@"
