#!/usr/bin/env bash
# Benchmark: dyronet-ckpt's safetensors reader/writer vs the `safetensors` crate (current
# release, a dev-dependency of dyronet-ckpt only), on every *.safetensors under the fixtures root
# and on a synthetic YOLOX-like checkpoint (default ~200 MB: f32 conv weights and BN vectors, f16
# and bf16 copies, int64 num_batches_tracked scalars, 4 metadata keys).
#
#   bash bench/safetensors.sh [--size-mb N] [--repeat R]     (defaults 200 MB, 7 runs)
#
# Reports median / min ms of: writing to memory, writing a file (ours: write_atomic = temp file +
# fsync + rename; the crate's serialize_to_file: temp file + rename, no fsync), reading to owned
# tensors from memory and from the file (page cache warm), the crate's zero-copy views; and
# whether both sides agree (same tensors, metadata, order, bytes) plus each side's error message
# on corrupt files. Raw lines go to bench/out/safetensors.jsonl. Needs only cargo (no Python venv).
set -euo pipefail
cd "$(dirname "$0")/.."
SIZE=200
REPEAT=7
while [ $# -gt 0 ]; do
  case "$1" in
    --size-mb) SIZE="$2"; shift 2 ;;
    --repeat) REPEAT="$2"; shift 2 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
done
FIX="${DYRONET_FIXTURES:-../shared/fixtures}"
OUT=bench/out
mkdir -p "$OUT"
cargo build --release -q -p dyronet-ckpt --example safetensors_bench
BIN=target/release/examples/safetensors_bench
mapfile -t FILES < <(find "$FIX" -name '*.safetensors' 2>/dev/null | sort)
echo "machine: $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg); ${#FILES[@]} fixture files; synthetic ${SIZE} MB; $REPEAT runs"
"$BIN" --size-mb "$SIZE" --repeat "$REPEAT" --dir "${TMPDIR:-/tmp}/dyronet-st-bench-$$" "${FILES[@]}" | tee "$OUT/safetensors.jsonl" >/dev/null
python3 - "$OUT/safetensors.jsonl" <<'PYEOF'
import json, os, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
f = lambda p: f"{p[0]:.2f} / {p[1]:.2f}"
print("| case | tensors | MB | write mem ours | write mem crate | write file ours (fsync) | write file ours, no fsync | write file crate (no fsync) | read mem ours | read mem crate | crate views only | read file ours | read file crate |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for r in rows:
    if "case" not in r: continue
    name = os.path.basename(r["case"])
    print(f"| {name} | {r['tensors']} | {r['data_mb']:.1f} | {f(r['write_mem_ms']['ours'])} | {f(r['write_mem_ms']['crate'])} | {f(r['write_file_ms']['ours'])} | {f(r['write_file_ms']['ours_no_fsync'])} | {f(r['write_file_ms']['crate'])} | {f(r['read_mem_owned_ms']['ours'])} | {f(r['read_mem_owned_ms']['crate'])} | {f(r['read_mem_owned_ms']['crate_views_only'])} | {f(r['read_file_owned_ms']['ours'])} | {f(r['read_file_owned_ms']['crate'])} |")
print()
print("| case | readers agree | round trip same tensors+meta | ours keeps given order | crate keeps given order | same order: data bytes equal | same order: file bytes equal | crate output deterministic |")
print("|---|---|---|---|---|---|---|---|")
for r in rows:
    if "case" not in r: continue
    print(f"| {os.path.basename(r['case'])} | {r['readers_agree']} | {r['round_trip_same_tensors_and_meta']} | {r['ours_keeps_given_order']} | {r['crate_keeps_given_order']} | {r['same_order_data_bytes_equal']} | {r['same_order_file_bytes_equal']} | {r['crate_output_deterministic']} |")
print()
bad = [r for r in rows if "fixture" in r and not r["readers_agree_on_file"]]
print(f"fixture files (as Python safetensors wrote them): {sum('fixture' in r for r in rows)}, both readers agree on {sum('fixture' in r for r in rows) - len(bad)}")
print()
print("| corrupt input | ours | crate |")
print("|---|---|---|")
for r in rows:
    if "error_case" in r:
        print(f"| {r['error_case']} | {r['ours']} | {r['crate']} |")
PYEOF
