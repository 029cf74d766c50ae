#!/usr/bin/env bash
# A/B on the demo world: each strategy under (a) the old computation (true t-1 outputs, nothing
# charged for it: support ~0), (b) history processed (new default), (c) true-previous charged.
set -euo pipefail
cd "$(dirname "$0")/.." && . .venv-torch/env.sh
# Usage: bash bench/live_history_ab.sh DEMO_DIR OUT_DIR  (DEMO_DIR from `dyronet demo --out DEMO_DIR`:
# its world and profile.json). Needs a built target/debug/dyronet (cargo build -p dyronet-cli).
D=${1:?DEMO_DIR (dyronet demo --out DEMO_DIR)}; OUT=${2:-bench/out/live_history_ab}; mkdir -p "$OUT"
BIN=target/debug/dyronet
python3 - "$D/profile.json" "$OUT/profile_nosupport.json" <<'PY'
import json,sys
p=json.load(open(sys.argv[1]))
for b in p["branches"].values():
    if b.get("support"):
        b["support"]={"samples_s":[1e-12],"median_s":1e-12,"p90_s":1e-12,"mean_s":1e-12}
json.dump(p,open(sys.argv[2],"w"))
PY
ANN=$D/world/Argoverse-HD/annotations/val.json
for st in fixed:nano fixed:tiny random mean-diff router moe; do
  for v in old processed charged; do
    case $v in
      old) args="--history true-previous --profile $OUT/profile_nosupport.json";;
      processed) args="--history processed --profile $D/profile.json";;
      charged) args="--history true-previous --profile $D/profile.json";;
    esac
    r=$OUT/${st/:/_}_$v.json
    $BIN -q stream run --bank examples/bank/bank.toml --root $D/world --size 320x512 --strategy $st $args --out $r --trace $OUT/${st/:/_}_$v.trace.json > $OUT/${st/:/_}_$v.txt 2>&1
    $BIN -q eval stream --annotations $ANN --results $r --json $OUT/${st/:/_}_$v.ev.json > /dev/null
    python3 - $OUT/${st/:/_}_$v.ev.json $OUT/${st/:/_}_$v.trace.json "$st" "$v" <<'PY'
import json,sys
e=json.load(open(sys.argv[1])); t=json.load(open(sys.argv[2]))
steps=[s for tr in t["traces"] for s in tr["steps"] if s["outcome"]=="emitted"]
rt=[s["runtime_s"] for s in steps]; ex=sum(1 for s in steps if s.get("extra_s"))
print(f"{sys.argv[3]:<11} {sys.argv[4]:<10} sAP {e['stats'][0]:.4f}  outputs {len(steps):4d}  mean rt {1e3*sum(rt)/max(1,len(rt)):6.1f} ms  recomputed {ex}")
PY
  done
done | tee $OUT/table.txt
