#!/usr/bin/env bash
# Issue 17: does a router that sees the last four frame differences (router input diff-stack:4,
# 12 channels) instead of one find the streaming oracle's headroom under the edge profile? Two
# fresh diff-stack routers over the study's frozen branches, trained on the claim study's TRAINING
# world only, exactly as their one-difference counterparts were:
#   diffstack_sa   E² with the streaming-aware target (configs/dyronet/study_router.toml, as the
#                  study's A_edge_sa)
#   diffstack_imit the streaming oracle's decisions on the training world as targets
#                  (configs/dyronet/imitate_oracle.toml, as bench/imitate_oracle.sh's router)
# then scored by `dyronet demo` on the study's test worlds (seeds 101 and 102, never used for
# training or any choice here) beside the one-difference routers in the same runs (paired
# bootstrap over clips).
#
#   bash bench/diff_stack.sh [STUDY_DIR] [IMITATE_DIR]   # defaults runs/study, runs/imitate
#
# Needs bench/claim_study.sh's train world, edge profile and A_edge_sa router, and
# bench/imitate_oracle.sh's oracle table and router. About 30 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f .venv-torch/env.sh ] && . .venv-torch/env.sh
S=${1:-runs/study}
I=${2:-runs/imitate}
OUT=${DIFFSTACK_OUT:-runs/diff_stack}
BIN=${BIN:-target/release/dyronet}
BANK=configs/banks/demo_branches_diffstack.toml
mkdir -p "$OUT"
for f in "$S/train_world/Argoverse-HD/annotations/train.json" "$S/edge.json" "$S/A_edge_sa/bank.toml" \
         "$I/oracle_train_edge.json" "$I/router_edge/bank.toml"; do
  [ -f "$f" ] || { echo "diff_stack: $f missing (run bench/claim_study.sh and bench/imitate_oracle.sh first)" >&2; exit 1; }
done
sed -e "s|^bank = .*|bank = \"$PWD/$BANK\"|" \
    -e "s|^latency_profile = .*|latency_profile = \"$PWD/$S/edge.json\"|" \
    configs/dyronet/study_router.toml > "$OUT/recipe_sa.toml"
sed -e "s|^bank = .*|bank = \"$PWD/$BANK\"|" \
    -e "s|^latency_profile = .*|latency_profile = \"$PWD/$S/edge.json\"|" \
    -e "s|^table = .*|table = \"$PWD/$I/oracle_train_edge.json\"|" \
    configs/dyronet/imitate_oracle.toml > "$OUT/recipe_imit.toml"
for r in sa imit; do
  d="$OUT/diffstack_$r"
  if [ -f "$d/done" ] || [ -f "$d/bank.toml" ]; then continue; fi
  if [ -f "$d/state.safetensors" ]; then
    "$BIN" train dyronet --resume "$d" --quiet > "$d.log" 2>&1
  else
    "$BIN" train dyronet --config "$OUT/recipe_$r.toml" --root "$S/train_world" --out "$d" --quiet > "$d.log" 2>&1
  fi
done
for s in ${DIFFSTACK_TEST_SEEDS:-101 102}; do
  d="$OUT/demo_edge_s$s"
  [ -f "$d/summary.json" ] || "$BIN" demo --out "$d" --bank "$S/A_edge_sa/bank.toml" \
    --latency-profile "$S/edge.json" --world-seed "$s" --sequences 8 --frames 120 --no-offline --quiet \
    --extra-router "diffstack-E2=$OUT/diffstack_sa/bank.toml" \
    --extra-router "diffstack-imitate=$OUT/diffstack_imit/bank.toml" \
    --extra-router "imitate=$I/router_edge/bank.toml" > "$d.log" 2>&1
done
echo "diff_stack: done; summaries under $OUT/demo_edge_s*/summary.txt" >&2
