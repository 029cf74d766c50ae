#!/usr/bin/env bash
# Reduced precision on this CPU: latency, offline COCO AP and verify errors of the demo bank's
# branches (examples/bank/bank.toml: StreamYOLO nano + tiny) in f32 unfused, f32 fused and bf16,
# fused f32 and bf16 again with the conv weights channels-last (--channels-last),
# side by side in one run, release build, 1 libtorch thread. Writes OUT (default
# runs/precision) with the raw files; bench/results/precision.md reports them.
#
#   bash scripts/setup-libtorch.sh && . .venv-torch/env.sh
#   cargo build --release -p dyronet-cli
#   DYRONET_FIXTURES=../shared/fixtures bash bench/precision.sh [OUT]
set -euo pipefail
OUT=${1:-runs/precision}
BIN=${BIN:-target/release/dyronet}
FIX=${DYRONET_FIXTURES:-../shared/fixtures}
RUNS=${RUNS:-30}
mkdir -p "$OUT"
MODES=("f32-unfused:--precision f32 --no-fuse" "f32-fused:--precision f32" "bf16:--precision bf16"
       "f32-cl:--precision f32 --channels-last" "bf16-cl:--precision bf16 --channels-last")

# 1. The synthetic val split (3 sequences x 100 frames at 320x512, world seed 2026: a world the
#    bank never saw).
WORLD="$OUT/world"
[ -f "$WORLD/Argoverse-HD/annotations/val.json" ] ||
  "$BIN" -q data synth --out "$WORLD" --sequences 3 --frames 100 --size 320x512 --seed 2026 --split-ratio 0
GT="$WORLD/Argoverse-HD/annotations/val.json"

# 2. Latency of both branches (offline and streaming forward, decode + NMS), same threads.
for m in "${MODES[@]}"; do
  name=${m%%:*}; args=${m#*:}
  # shellcheck disable=SC2086
  "$BIN" -q bench latency --bank examples/bank/bank.toml --size 320x512 --runs "$RUNS" --warmup 5 \
    --threads 1 $args --out "$OUT/latency_$name.json" 2> "$OUT/latency_$name.txt"
  cat "$OUT/latency_$name.txt"
done

# 3. Offline COCO AP of each branch (detect --policy fixed:K, then eval coco).
for k in 0 1; do
  for m in "${MODES[@]}"; do
    name=${m%%:*}; args=${m#*:}
    # shellcheck disable=SC2086
    "$BIN" -q detect --bank examples/bank/bank.toml --policy "fixed:$k" --annotations "$GT" \
      --root "$WORLD" --size 320x512 $args --out "$OUT/dets_b${k}_$name.json" 2>/dev/null
    "$BIN" -q eval coco --gt "$GT" --dets "$OUT/dets_b${k}_$name.json" \
      --json "$OUT/ap_b${k}_$name.json" > "$OUT/ap_b${k}_$name.txt"
    echo "branch $k $name: $(sed -n 1p "$OUT/ap_b${k}_$name.txt")"
  done
done

# 4. verify's errors per fixture in each precision (f16 is refused on a CPU: recorded).
for d in streamyolo_nano streamyolo_s longshortnet_nano yolox_nano damo_streamnet_nano; do
  for m in "${MODES[@]}" "f16:--precision f16"; do
    name=${m%%:*}; args=${m#*:}
    # shellcheck disable=SC2086
    "$BIN" -q verify "$FIX/$d" $args --json "$OUT/verify_${d}_$name.json" \
      > "$OUT/verify_${d}_$name.txt" 2>&1 || true
    echo "verify $d $name: $(tail -1 "$OUT/verify_${d}_$name.txt" | cut -c1-160)"
  done
done
