#!/usr/bin/env bash
# Interop check (not part of the test suite) between dyronet and Python's pickle + real numpy:
#  1. the sAP-toolkit pickles that `dyronet stream simulate --out-sap DIR` writes load with plain
#     pickle.load, hold exactly the values of the run's results.json, and re-pickle (protocol 4) to
#     the same bytes;
#  2. what numpy writes the other ways (protocols 3/4, Fortran order, big-endian, int64 labels) is
#     read back by `dyronet eval stream --results DIR` with the same stats as the results.json.
#
#   bash bench/sap_pickle_interop.sh            (DYRONET_BIN=path/to/dyronet to skip the release build)
#
# Everything it installs goes into bench/.venv (numpy < 2, as the upstream sAP evaluators need).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=bench/.venv
OUT=bench/out/sap_interop
FIX="${DYRONET_FIXTURES:-../shared/fixtures}"
rm -rf "$OUT"; mkdir -p "$OUT"
if [ ! -x "$VENV/bin/python" ]; then python3 -m venv "$VENV"; fi
"$VENV/bin/python" -c "import numpy" 2>/dev/null || "$VENV/bin/pip" install -q "numpy<2"
PY="$VENV/bin/python"
BIN="${DYRONET_BIN:-}"
if [ -z "$BIN" ]; then
  cargo build --release -q -p dyronet-cli
  BIN=target/release/dyronet
fi
SIM="$FIX/streaming_sim/stream1"
ANN="$SIM/annotations.json"
stats() { "$PY" -c 'import json,sys; d=json.load(open(sys.argv[1])); print(json.dumps([d["stats"], d["assoc"]]))' "$1"; }
fail=0
for rt in 0.02 0.05 0.2; do
  "$BIN" stream simulate --annotations "$ANN" --dets "det=$SIM/offline_dets.json" \
    --runtime "$rt" --out "$OUT/results_$rt.json" --out-sap "$OUT/sap_$rt" 2>/dev/null >/dev/null
  "$PY" bench/sap_pickle_interop.py "$OUT/results_$rt.json" "$OUT/sap_$rt" --variants "$OUT/variants_$rt" || fail=1
  "$BIN" eval stream --annotations "$ANN" --results "$OUT/results_$rt.json" -q --json "$OUT/ev.json" >/dev/null 2>&1
  want=$(stats "$OUT/ev.json")
  for v in "$OUT/sap_$rt" "$OUT/variants_$rt"/*; do
    rm -f "$OUT/ev_v.json"
    "$BIN" eval stream --annotations "$ANN" --results "$v" -q --json "$OUT/ev_v.json" >/dev/null 2>"$OUT/err.txt" || { echo "runtime $rt: $(basename "$v"): $(tail -1 "$OUT/err.txt")"; fail=1; continue; }
    if [ "$(stats "$OUT/ev_v.json")" = "$want" ]; then echo "runtime $rt: $(basename "$v"): same sAP as results.json"
    else echo "runtime $rt: $(basename "$v"): DIFFERENT sAP"; fail=1; fi
  done
done
echo "sAP (runtime 0.2): $want"
exit $fail
