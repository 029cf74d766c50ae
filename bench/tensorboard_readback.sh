#!/usr/bin/env bash
# Interop check (not part of the test suite): the TensorBoard event files that
# `dyronet train detector` writes (RUN/tensorboard/events.out.tfevents.*) are read by the
# `tensorboard` PyPI package's own readers (EventFileLoader with its CRC checks, and the
# EventAccumulator that the TensorBoard UI uses), and every scalar equals metrics.jsonl's.
#  1. an uninterrupted short run on a tiny synthetic world: one event file;
#  2. the same run killed with SIGKILL in the middle and continued with --resume: two event files,
#     and TensorBoard's view (after it drops what the resumed run rewrote) equals the final
#     metrics.jsonl, with one point per step;
#  3. `dyronet train dyronet` on the fixture bank (needs DYRONET_FIXTURES or ../shared/fixtures
#     as configs/banks/fixtures_nano.toml names them).
#
#   bash bench/tensorboard_readback.sh       (DYRONET_BIN=path/to/dyronet to skip the build)
#
# Everything it installs goes into bench/.venv.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=bench/.venv
OUT=bench/out/tensorboard_readback
rm -rf "$OUT"; mkdir -p "$OUT"
if [ ! -x "$VENV/bin/python" ]; then python3 -m venv "$VENV"; fi
"$VENV/bin/python" -c "import tensorboard" 2>/dev/null || "$VENV/bin/pip" install -q "numpy<2" tensorboard
PY="$VENV/bin/python"
echo "tensorboard $("$PY" -c 'import tensorboard; print(tensorboard.__version__)')"
BIN="${DYRONET_BIN:-}"
if [ -z "$BIN" ]; then
  cargo build --release -q -p dyronet-cli
  BIN=target/release/dyronet
fi
"$BIN" data synth --sequences 2 --frames 24 --size 64x96 --out "$OUT/world" >/dev/null 2>&1
cat > "$OUT/recipe.toml" <<EOF
[model]
family = "streamyolo"
scale = "nano"
[data]
root = "$PWD/$OUT/world"
input = [64, 96]
val_frames = 4
[optim]
batch_size = 2
lr_per_image = 0.005
epochs = 2
warmup_epochs = 0.5
[run]
seed = 5
eval_every = 4
eval_at_start = true
checkpoint_every = 5
threads = 1
EOF
fail=0
"$BIN" -q train detector --config "$OUT/recipe.toml" --out "$OUT/run_a" 2>"$OUT/a.log" || { tail "$OUT/a.log"; exit 1; }
echo "== uninterrupted run"
"$PY" bench/tensorboard_readback.py "$OUT/run_a" --files 1 || fail=1

echo "== killed (SIGKILL) and resumed run"
"$BIN" -q train detector --config "$OUT/recipe.toml" --out "$OUT/run_b" 2>"$OUT/b.log" &
pid=$!
# Kill once 17 iterations are logged: the last snapshot is at 15, the event file was flushed at the
# evaluation at 16, so the resumed run rewrites step 16 and TensorBoard must drop the old one.
for _ in $(seq 1 6000); do
  n=$(grep -c '"train"' "$OUT/run_b/metrics.jsonl" 2>/dev/null || true)
  if [ "${n:-0}" -ge 17 ]; then break; fi
  sleep 0.01
done
kill -9 "$pid" 2>/dev/null || true
wait "$pid" 2>/dev/null || true
echo "killed after $(grep -c '"train"' "$OUT/run_b/metrics.jsonl") logged iterations"
sleep 1 # the resumed file's name starts with a later second
"$BIN" -q train detector --resume "$OUT/run_b" 2>>"$OUT/b.log" || { tail "$OUT/b.log"; exit 1; }
"$PY" bench/tensorboard_readback.py "$OUT/run_b" --files 2 || fail=1

echo "== dyronet train dyronet (fixture bank)"
"$BIN" data synth --sequences 3 --frames 12 --size 64x96 --out "$OUT/world_d" >/dev/null 2>&1
cat > "$OUT/dyronet.toml" <<EOF
bank = "$PWD/configs/banks/fixtures_nano.toml"
[data]
root = "$PWD/$OUT/world_d"
input = [64, 96]
[train]
phases = ["router", "branch", "router", "moe"]
batch_size = 2
max_iters_per_epoch = 3
lora_rank = 2
branch_lr = 0.0001
threads = 1
[latency_s]
"streamyolo-0.33x0.25" = 0.010
"longshortnet-0.33x0.25" = 0.020
EOF
"$BIN" -q train dyronet --config "$OUT/dyronet.toml" --out "$OUT/run_d" 2>"$OUT/d.log" \
  || { grep -v '^ ' "$OUT/d.log" | tail -5; exit 1; }
"$PY" bench/tensorboard_readback.py "$OUT/run_d" --files 1 --kind dyronet || fail=1
if [ "$fail" = 0 ]; then echo "tensorboard read-back: OK"; else echo "tensorboard read-back: FAILED"; fi
exit "$fail"
