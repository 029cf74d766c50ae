#!/usr/bin/env bash
# Issue 16: the demo bank's DyRoNet phase trained both ways on one world, in one run — every SPEC §2.3
# default ("spec") and the recommended recipe (the same with the project's streaming-aware E² target,
# "recommended"), and a diagnostic third run ("frozen": recommended with bn = "frozen") — then the banks scored by `dyronet demo` (simulated streaming table with bootstrap
# intervals, and the offline next-frame proxy) on a held-out world.
#
#   bash bench/retrain_demo_bank.sh [STUDY_DIR]      # default runs/study (bench/claim_study.sh's)
#
# World: the claim study's training world (seed 11, 8 x 150 train frames, 320x512); branches: the
# bundled nano + tiny (configs/banks/demo_branches.toml) with fresh rank-32 LoRA and a fresh router;
# latency table: the study's edge profile; 100 iterations per epoch (the 2-core budget: about 12
# minutes per run, both in parallel); test world seed 101 (8 sequences x 120 frames). Results in
# bench/results/retrain_demo_bank.md.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f .venv-torch/env.sh ] && . .venv-torch/env.sh
S=${1:-runs/study}
OUT=${RETRAIN_OUT:-runs/retrain}
BIN=${BIN:-target/release/dyronet}
mkdir -p "$OUT"
cat > "$OUT/spec.toml" <<TOML
# Issue 16: the demo bank's DyRoNet phase with every SPEC §2.3 default (budget: 100 iterations per epoch).
bank = "$PWD/configs/banks/demo_branches.toml"
[data]
root = "$PWD/$S/train_world"
input = [320, 512]
[train]
max_iters_per_epoch = 100
threads = 1
latency_profile = "$PWD/$S/edge.json"
TOML
{ sed 's/^# Issue 16: .*/# Issue 16: as spec.toml with the streaming-aware E² target (the recommended recipe)./' "$OUT/spec.toml"
  printf '[e2]\ntarget = "streaming-aware"\n'; } > "$OUT/recommended.toml"
# The diagnostic third run: the recommended recipe with BatchNorm frozen in branch epochs.
sed -e 's/^# Issue 16: .*/# Issue 16: as recommended.toml with BatchNorm frozen in branch epochs./' \
    -e 's/^threads = 1$/threads = 1\nbn = "frozen"/' "$OUT/recommended.toml" > "$OUT/frozen.toml"
for r in spec recommended frozen; do
  ( [ -f "$OUT/$r/bank.toml" ] || "$BIN" train dyronet --config "$OUT/$r.toml" --out "$OUT/$r" > "$OUT/$r.log" 2>&1
    [ -f "$OUT/demo_$r/summary.json" ] || "$BIN" demo --out "$OUT/demo_$r" --bank "$OUT/$r/bank.toml" \
      --latency-profile "$S/edge.json" --world-seed 101 --sequences 8 --frames 120 --quiet > "$OUT/demo_$r.log" 2>&1 ) &
done
wait
echo "retrain_demo_bank: summaries in $OUT/demo_{spec,recommended,frozen}/summary.txt" >&2
