#!/usr/bin/env bash
# Copy a trained DyRoNet run (`dyronet train dyronet --out RUN`) into examples/bank/, the bank that
# `dyronet demo` loads by default: branch weights stored as float16 (`dyronet weights convert`,
# which keeps any tensor beyond float16's range, e.g. a BN running variance above 65504, in float32),
# the router and the MoE gate as they are, a bank.toml with relative paths, and the recipes that
# produced them. Idempotent; run from the repository root with the libtorch environment sourced:
#   bash scripts/bundle-demo-bank.sh runs/dyronet_streaming
# With --router, only the router of a router-only run over the same branches is taken (its weights
# and the latency table it was trained for, `[router] latency_profile`); the branches stay:
#   bash scripts/bundle-demo-bank.sh --router runs/study/A_edge_sa
set -euo pipefail
out=examples/bank
if [ "${1:-}" = --router ]; then
  run=${2:?usage: bundle-demo-bank.sh --router RUN_DIR}
  [ -f "$run/router.safetensors" ] || { echo "$run/router.safetensors not found" >&2; exit 1; }
  prof=$(sed -n 's/^latency_profile = "\([^"]*\)".*/\1/p' "$run/bank.toml")
  cp "$run/router.safetensors" "$out/router.safetensors"
  rm -f "$out/moe_gate.safetensors"   # the router is the MoE gate (SPEC §2.3)
  if grep -q '^latency_profile' "$out/bank.toml"; then
    sed -i "s|^latency_profile = .*|latency_profile = \"$prof\"  # the E² latency table the router was trained with|" "$out/bank.toml"
  else
    sed -i "0,/^batch_rule = .*/s||&\nlatency_profile = \"$prof\"  # the E² latency table the router was trained with|" "$out/bank.toml"
  fi
  echo "bundled the router of $run (trained for the ${prof:-?} profile) into $out"
  exit 0
fi
run=${1:?usage: bundle-demo-bank.sh RUN_DIR | --router RUN_DIR}
bin=${DYRONET_BIN:-target/release/dyronet}
[ -f "$run/bank.toml" ] || { echo "$run/bank.toml not found: is $run a finished 'dyronet train dyronet' run?" >&2; exit 1; }
[ -x "$bin" ] || { echo "$bin not found: cargo build --release -p dyronet-cli first (or set DYRONET_BIN)" >&2; exit 1; }
mkdir -p "$out"
n=0
while [ -f "$run/branch$n.safetensors" ]; do
  "$bin" weights convert "$run/branch$n.safetensors" "$out/branch$n.safetensors" --dtype f16
  n=$((n + 1))
done
cp "$run/router.safetensors" "$out/router.safetensors"
if [ -f "$run/moe_gate.safetensors" ]; then
  cp "$run/moe_gate.safetensors" "$out/moe_gate.safetensors"
else
  rm -f "$out/moe_gate.safetensors"   # the router is the MoE gate (SPEC §2.3)
fi
# The run's bank.toml names files relative to the run directory: the same names are used here.
grep -v '^# dyronet eval dyronet' "$run/bank.toml" | sed '1s|.*|# The demo bank, copied from a `dyronet train dyronet` run by scripts/bundle-demo-bank.sh .|' > "$out/bank.toml"
# The run's resolved recipe names absolute paths: rewrite them relative to $out.
sed "s|\"$(pwd)/|\"../../|g" "$run/config.toml" > "$out/dyronet.recipe.toml"
# The detector recipes the branches were trained from scratch with (before DyRoNet's LoRA phase).
for b in nano tiny; do
  [ -f "runs/$b/config.toml" ] && cp "runs/$b/config.toml" "$out/$b.detector.recipe.toml"
done
echo "bundled $n branches, router and gate from $run into $out"
