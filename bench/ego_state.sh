#!/usr/bin/env bash
# Issue 17: is the streaming oracle's headroom on the edge profile a matter of the ego's motion
# state? A policy that is *told* each frame's motion state (stop / straight / turning, from the
# annotations) picks a branch through a per-state table: an upper reference for any router that
# has to infer the ego's motion from the frames. The table is derived on the claim study's
# TRAINING world only (the streaming oracle's decisions there, bench/imitate_oracle.sh; per state
# the majority branch, ties to the faster), then scored by `dyronet demo` beside the study's
# streaming-aware E² router, the fixed branches and the streaming oracle on the study's test worlds
# (seeds 101 and 102), with the paired bootstrap intervals the demo prints.
#
#   bash bench/ego_state.sh [STUDY_DIR [IMITATE_DIR]]   # defaults runs/study, runs/imitate
#
# Needs the study's train world, edge profile and A_edge_sa router (bench/claim_study.sh
# STUDY_PHASE=train) and the oracle's training decisions (bench/imitate_oracle.sh). About 15
# minutes on 2 cores (2 demos).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f .venv-torch/env.sh ] && . .venv-torch/env.sh
S=${1:-runs/study}
I=${2:-runs/imitate}
OUT=${EGO_OUT:-runs/ego_state}
BIN=${BIN:-target/release/dyronet}
PROFILE=${EGO_PROFILE:-edge}
mkdir -p "$OUT"
DEC="$I/oracle_train_$PROFILE.json"
TRAIN_ANN="$S/train_world/Argoverse-HD/annotations/train.json"
for f in "$DEC" "$TRAIN_ANN" "$S/$PROFILE.json" "$S/A_${PROFILE}_sa/bank.toml"; do
  [ -f "$f" ] || { echo "ego_state: $f missing (run bench/claim_study.sh and bench/imitate_oracle.sh first)" >&2; exit 1; }
done
# 1. The table, from the training world only (fixed before any test world is run).
T="$OUT/state_table_$PROFILE.json"
[ -f "$T" ] || "$BIN" analyze state-table --decisions "$DEC" --annotations "$TRAIN_ANN" \
  --profile "$S/$PROFILE.json" --out "$T" | tee "$OUT/state_table_$PROFILE.log"
# 2. The test worlds: the same demo calls as bench/imitate_oracle.sh, with the streaming-aware
# router as the bank's router and the table as one more strategy. The worlds run side by side (one
# libtorch thread each; the simulated clock charges the profile, not this machine's time).
pids=()
for s in ${EGO_TEST_SEEDS:-101 102}; do
  d="$OUT/demo_${PROFILE}_s$s"
  [ -f "$d/summary.json" ] && continue
  "$BIN" demo --out "$d" --bank "$S/A_${PROFILE}_sa/bank.toml" \
    --latency-profile "$S/$PROFILE.json" --world-seed "$s" --sequences 8 --frames 120 --no-offline \
    --quiet --extra-strategy "ego-state=state-table:$T" > "$d.log" 2>&1 &
  pids+=("$!:$d.log")
done
fail=0
for p in "${pids[@]}"; do
  wait "${p%%:*}" || { echo "ego_state: failed, see ${p#*:}" >&2; fail=1; }
done
[ "$fail" = 0 ] || exit 1
echo "ego_state: done; summaries under $OUT/demo_${PROFILE}_s*/summary.txt" >&2
