#!/usr/bin/env bash
# Copy a trained DyRoNet run (`dyronet train dyronet --out RUN`) into examples/bank/, the bank that
# `dyronet demo` loads by default: branch weights stored as float16 (`dyronet weights convert`,
# which keeps any tensor beyond float16's range, e.g. a BN running variance above 65504, in float32),
# the router and the MoE gate as they are, a bank.toml with relative paths, and the recipes that
# produced them. Idempotent; run from the repository root with the libtorch environment sourced:
#   bash scripts/bundle-demo-bank.sh runs/dyronet_streaming
set -euo pipefail
run=${1:?usage: bundle-demo-bank.sh RUN_DIR}
out=examples/bank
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
cp "$run/moe_gate.safetensors" "$out/moe_gate.safetensors"
# The run's bank.toml names files relative to the run directory: the same names are used here.
grep -v '^# dyronet eval dyronet' "$run/bank.toml" | sed '1s|.*|# The demo bank, copied from a `dyronet train dyronet` run by scripts/bundle-demo-bank.sh .|' > "$out/bank.toml"
# The run's resolved recipe names absolute paths: rewrite them relative to $out.
sed "s|\"$(pwd)/|\"../../|g" "$run/config.toml" > "$out/dyronet.recipe.toml"
# The detector recipes the branches were trained from scratch with (before DyRoNet's LoRA phase).
for b in nano tiny; do
  [ -f "runs/$b/config.toml" ] && cp "runs/$b/config.toml" "$out/$b.detector.recipe.toml"
done
echo "bundled $n branches, router and gate from $run into $out"
