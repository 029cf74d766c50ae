#!/usr/bin/env bash
# The claim study of issue 17: does routing each frame to the right branch beat running any one
# branch, under the true streaming protocol, on worlds nothing was trained or tuned on?
#
#   bash bench/claim_study.sh [OUT_DIR]        # default runs/study; about 2 hours on 2 cores
#
# Everything is fixed before any test world is generated (no tuning on what is reported):
#   training world  seed 11, 10 sequences x 150 frames, 320x512, time-varying driving (8 train, 2 val)
#   test worlds     seeds 101 and 102 (STUDY_TEST_SEEDS), 8 sequences x 120 frames each, never used
#                   for training, tuning or any choice below
#   profiles        measured (this machine, 1 libtorch thread), paper-gpu (21.3 .. 29.3 ms),
#                   edge (25 .. 50 ms): `dyronet bench derive`
#   bank A          the bundled nano + tiny branches (frozen); one router per profile trained with the
#                   streaming-aware E² target (configs/dyronet/study_router.toml), and for the edge
#                   profile also one with the paper's E² target
#   bank B          speed specialists: the bundled nano LoRA-fine-tuned on slow (< 6 m/s) and on fast
#                   (>= 10 m/s) driving (configs/train/streamyolo_nano_lora_{slow,fast}.toml), both at
#                   the nano's cost; a router trained for the measured profile
# Each (bank, profile, test seed) runs `dyronet demo` (every strategy under simulated streaming, the
# streaming oracle, 95 % bootstrap intervals over 1 s clips of router − each strategy, the offline
# proxy); bench/claim_study_table.py gathers the summaries into one table per profile.
set -euo pipefail
cd "$(dirname "$0")/.."
# libtorch from the one setup script (scripts/setup-libtorch.sh)
[ -f .venv-torch/env.sh ] && . .venv-torch/env.sh
OUT=${1:-runs/study}
BIN=${BIN:-target/release/dyronet}
TEST_SEEDS=${STUDY_TEST_SEEDS:-"101 102"}
JOBS=${STUDY_JOBS:-2}
PHASE=${STUDY_PHASE:-all}   # train | test | all
[ -x "$BIN" ] || { echo "claim_study: $BIN is missing: cargo build --release -p dyronet-cli" >&2; exit 1; }
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
log() { echo "[$(date +%H:%M:%S)] $*" | tee -a "$OUT/study.log" >&2; }

# 1. The training world.
W="$OUT/train_world"
if [ ! -f "$W/Argoverse-HD/annotations/train.json" ]; then
    log "training world (seed 11)"
    "$BIN" data synth --out "$W" --sequences 10 --frames 150 --size 320x512 --seed 11 \
        --split-ratio 0.8 --force --quiet >"$OUT/train_world.txt"
fi

# 2. Latency profiles: measured here, two derived.
if [ ! -f "$OUT/measured.json" ]; then
    log "latency profile of the bundled branches (50 runs after 10 warm-up)"
    "$BIN" bench latency --bank configs/banks/demo_branches.toml --size 320x512 --out "$OUT/measured.json" --quiet
fi
for p in paper-gpu edge; do
    [ -f "$OUT/$p.json" ] || "$BIN" bench derive --profile "$OUT/measured.json" --preset "$p" --out "$OUT/$p.json"
done

# 3. Training: routers of bank A, the speed specialists, then bank B's router.
router_recipe() { # profile target specialists? -> recipe path
    local r="$OUT/recipes/router_$1_$2$3.toml"
    mkdir -p "$OUT/recipes"
    sed -e "s|^latency_profile = .*|latency_profile = \"$OUT/$1.json\"|" \
        -e "s|^target = .*|target = \"$2\"|" \
        -e "s|^bank = .*|bank = \"${4:-$PWD/configs/banks/demo_branches.toml}\"|" \
        configs/dyronet/study_router.toml >"$r"
    echo "$r"
}
train_router() { # name recipe
    if [ ! -f "$OUT/$1/bank.toml" ] || [ ! -f "$OUT/$1/done" ]; then
        log "train dyronet $1"
        if [ -f "$OUT/$1/config.toml" ]; then
            "$BIN" train dyronet --resume "$OUT/$1" --quiet >"$OUT/$1.log" 2>&1
        else
            "$BIN" train dyronet --config "$2" --root "$W" --out "$OUT/$1" --quiet >"$OUT/$1.log" 2>&1
        fi
        touch "$OUT/$1/done"
        log "done $1"
    fi
}
train_specialist() { # band
    if [ ! -f "$OUT/nano_$1/model.safetensors" ] || [ ! -f "$OUT/nano_$1/done" ]; then
        log "train detector nano_$1"
        if [ -f "$OUT/nano_$1/config.toml" ]; then
            "$BIN" train detector --resume "$OUT/nano_$1" --quiet >"$OUT/nano_$1.log" 2>&1
        else
            "$BIN" train detector --config "configs/train/streamyolo_nano_lora_$1.toml" --root "$W" \
                --out "$OUT/nano_$1" --quiet >"$OUT/nano_$1.log" 2>&1
        fi
        touch "$OUT/nano_$1/done"
        log "done nano_$1"
    fi
}
pids=()
wait_all() { for p in "${pids[@]}"; do wait "$p"; done; pids=(); }
run_bg() { "$@" & pids+=($!); if [ "${#pids[@]}" -ge "$JOBS" ]; then wait_all; fi; }
run_bg train_router A_edge_sa "$(router_recipe edge streaming-aware '')"
run_bg train_router A_paper-gpu_sa "$(router_recipe paper-gpu streaming-aware '')"
run_bg train_router A_measured_sa "$(router_recipe measured streaming-aware '')"
run_bg train_router A_edge_paper "$(router_recipe edge paper '')"
run_bg train_specialist slow
run_bg train_specialist fast
wait_all
if [ ! -f "$OUT/bank_b.toml" ]; then
    cat >"$OUT/bank_b.toml" <<EOF
# Bank B of the claim study: two speed specialists of the same cost (bench/claim_study.sh).
[router]
input = "diff"
antialias = false
feed = "paper"
batch_rule = "per-sample"

[[branch]]
name = "nano-slow"
family = "streamyolo"
scale = "nano"
weights = "nano_slow/model.safetensors"

[[branch]]
name = "nano-fast"
family = "streamyolo"
scale = "nano"
weights = "nano_fast/model.safetensors"
EOF
fi
# Bank B's own measured profile (its branches have other names; both cost a nano's forward).
if [ ! -f "$OUT/measured_b.json" ]; then
    log "latency profile of bank B"
    "$BIN" bench latency --bank "$OUT/bank_b.toml" --size 320x512 --out "$OUT/measured_b.json" --quiet
fi
train_router B_measured_sa "$(router_recipe measured_b streaming-aware _b "$OUT/bank_b.toml")"

[ "$PHASE" = train ] && { log "training done"; exit 0; }

# 4. The test worlds: every strategy per bank and profile.
demo() { # name bank profile seed [extra args]
    local d="$OUT/demo_$1_s$4"
    # mkdir as a lock: a run another invocation has started is left to it
    if [ ! -f "$d/summary.json" ] && mkdir "$d.lock" 2>/dev/null; then
        log "demo $1 seed $4"
        "$BIN" demo --out "$d" --bank "$2" --latency-profile "$3" --world-seed "$4" \
            --sequences 8 --frames 120 --no-offline --quiet "${@:5}" >"$d.log" 2>&1 || { log "FAILED demo $1 seed $4 (see $d.log)"; return 1; }
        log "done demo $1 seed $4"
        rmdir "$d.lock"
    fi
}
for s in $TEST_SEEDS; do
    run_bg demo A_edge "$OUT/A_edge_sa/bank.toml" "$OUT/edge.json" "$s" --extra-router "paper-E2=$OUT/A_edge_paper/bank.toml"
    run_bg demo A_paper-gpu "$OUT/A_paper-gpu_sa/bank.toml" "$OUT/paper-gpu.json" "$s"
    run_bg demo A_measured "$OUT/A_measured_sa/bank.toml" "$OUT/measured.json" "$s"
    run_bg demo B_measured "$OUT/B_measured_sa/bank.toml" "$OUT/measured_b.json" "$s"
done
wait_all
log "all runs done; tables: python3 bench/claim_study_table.py $OUT"
