#!/usr/bin/env bash
# Issue 17: can a router capture the streaming oracle's headroom by imitating it? The streaming
# oracle's decisions on the claim study's TRAINING world (train split) under the edge profile become
# the router's targets (configs/dyronet/imitate_oracle.toml, `[e2] target = "table"`); the router is
# then scored beside the study's E²-trained routers by `dyronet demo` on the study's test worlds
# (seeds 101 and 102, never used for training or any choice here).
#
#   bash bench/imitate_oracle.sh [STUDY_DIR]     # default runs/study (bench/claim_study.sh's output)
#
# Needs the study's train world, edge profile and A_edge_sa router (bench/claim_study.sh
# STUDY_PHASE=train). About 25 minutes on 2 cores (the oracle on 1200 frames, 2 demos).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f .venv-torch/env.sh ] && . .venv-torch/env.sh
S=${1:-runs/study}
OUT=${IMITATE_OUT:-runs/imitate}
BIN=${BIN:-target/release/dyronet}
PROFILE=${IMITATE_PROFILE:-edge}
mkdir -p "$OUT"
for f in "$S/train_world/Argoverse-HD/annotations/train.json" "$S/$PROFILE.json" "$S/A_${PROFILE}_sa/bank.toml"; do
  [ -f "$f" ] || { echo "imitate_oracle: $f missing (run bench/claim_study.sh first)" >&2; exit 1; }
done
if [ ! -f "$OUT/oracle_train_$PROFILE.json" ]; then
  "$BIN" stream run --bank configs/banks/demo_branches.toml --root "$S/train_world" --split train \
    --strategy streaming-oracle --profile "$S/$PROFILE.json" --size 320x512 --threads 1 \
    --save-table "$OUT/oracle_train_$PROFILE.json" --out "$OUT/oracle_train_results.json" --evaluate
fi
R="$OUT/recipe_$PROFILE.toml"
sed -e "s|^bank = .*|bank = \"$PWD/configs/banks/demo_branches.toml\"|" \
    -e "s|^latency_profile = .*|latency_profile = \"$PWD/$S/$PROFILE.json\"|" \
    -e "s|^table = .*|table = \"$PWD/$OUT/oracle_train_$PROFILE.json\"|" \
    configs/dyronet/imitate_oracle.toml > "$R"
[ -f "$OUT/router_$PROFILE/bank.toml" ] || \
  "$BIN" train dyronet --config "$R" --root "$S/train_world" --out "$OUT/router_$PROFILE" --quiet
for s in ${IMITATE_TEST_SEEDS:-101 102}; do
  d="$OUT/demo_${PROFILE}_s$s"
  [ -f "$d/summary.json" ] || "$BIN" demo --out "$d" --bank "$OUT/router_$PROFILE/bank.toml" \
    --latency-profile "$S/$PROFILE.json" --world-seed "$s" --sequences 8 --frames 120 --no-offline \
    --quiet --extra-router "streaming-aware-E2=$S/A_${PROFILE}_sa/bank.toml" > "$d.log" 2>&1
done
echo "imitate_oracle: done; summaries under $OUT/demo_${PROFILE}_s*/summary.json" >&2
