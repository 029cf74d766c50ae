#!/usr/bin/env bash
# The GPU check (issue 14): one short run, on a machine with one NVIDIA GPU, an existing PyTorch 2.11
# (cu130) and no internet, of a `dyronet` binary built elsewhere (scripts/gpu-prepare.sh builds it,
# strips it and copies the small model fixtures into gpu-carry/). Every step runs even when an
# earlier one fails; each step's log, one JSON (summary.json) and one markdown table (summary.md)
# go under --out.
#
#   bash scripts/gpu-check.sh [--bin gpu-carry/dyronet] [--fixtures gpu-carry/fixtures] \
#       [--out gpu-check-out] [--device cuda] [--quick] [--python python3]
#
# Steps: `dyronet env`; `verify` of each model fixture on the device in f32 (the CPU tolerance) and
# in the reduced precision (f16 on CUDA, bf16 on a CPU; errors reported); `bench forward` of
# StreamYOLO-S/M/L streaming and offline at 600×960 batch 1 in f32 and the reduced precision on
# random weights, side by side with the same models in PyTorch eager on the same device
# (bench/pt_models.py streamyolo), with the ratio; `bench latency` of the bundled bank (the router's
# overhead against the fastest branch); a small synthetic world and a 30 fps `stream run --clock
# realtime` over it, scored by `eval stream` (sAP, deadline misses); a few training iterations of
# StreamYOLO-S. --quick --device cpu runs every step end to end on a CPU in a few minutes (smaller
# input, fewer runs), so that only the device differs.
set -uo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
BIN="$ROOT/gpu-carry/dyronet"
FIX="$ROOT/gpu-carry/fixtures"
OUT="$ROOT/gpu-check-out"
DEVICE=cuda
QUICK=0
PY="${PYTHON:-python3}"
while [ $# -gt 0 ]; do
  case "$1" in
    --bin) BIN="$2"; shift ;;
    --fixtures) FIX="$2"; shift ;;
    --out) OUT="$2"; shift ;;
    --device) DEVICE="$2"; shift ;;
    --quick) QUICK=1 ;;
    --python) PY="$2"; shift ;;
    -h|--help) sed -n '2,/^set -uo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "gpu-check: unknown option $1 (--help lists them)" >&2; exit 2 ;;
  esac
  shift
done
[ -x "$BIN" ] || { echo "gpu-check: no dyronet binary at $BIN (bash scripts/gpu-prepare.sh builds one)" >&2; exit 1; }
mkdir -p "$OUT/logs"
OUT="$(cd "$OUT" && pwd)"
BIN="$(cd "$(dirname "$BIN")" && pwd)/$(basename "$BIN")"
cd "$ROOT"

# libtorch from this machine's PyTorch, unless a libtorch environment is already in place.
if [ -z "${LIBTORCH:-}" ]; then
  TORCH_DIR="$("$PY" -c 'import os, torch; print(os.path.dirname(torch.__file__))' 2>/dev/null || true)"
  [ -n "$TORCH_DIR" ] || { echo "gpu-check: $PY cannot import torch, and LIBTORCH is unset" >&2; exit 1; }
  DYRONET_TORCH_VENV="$OUT/torch-env" bash scripts/setup-libtorch.sh --use-existing "$TORCH_DIR" || exit 1
  # shellcheck disable=SC1091
  . "$OUT/torch-env/env.sh"
fi

if [ "$QUICK" = 1 ]; then
  SIZE=192x320; RUNS=5; WARMUP=1; ITERS=3; FRAMES=30
else
  SIZE=600x960; RUNS=50; WARMUP=10; ITERS=20; FRAMES=60
fi
H="${SIZE%x*}"; W="${SIZE#*x}"
case "$DEVICE" in
  cpu) LOW=bf16 ;;
  *) LOW=f16 ;;
esac
STEPS="$OUT/steps.tsv"
: > "$STEPS"
# step NAME COMMAND...: run it with its output in logs/NAME.log; record the exit status and seconds.
step() {
  local name="$1" t0 rc
  shift
  t0=$(date +%s%N)
  echo "== $name" >&2
  "$@" > "$OUT/logs/$name.log" 2>&1
  rc=$?
  printf '%s\t%s\t%s\n' "$name" "$rc" "$(( ($(date +%s%N) - t0) / 1000000 ))" >> "$STEPS"
  [ "$rc" = 0 ] || { echo "   failed (exit $rc): tail of logs/$name.log:" >&2; tail -5 "$OUT/logs/$name.log" >&2; }
  return 0
}

step env sh -c "'$BIN' env --json > '$OUT/env.json'"

mkdir -p "$OUT/verify"
for m in "$FIX"/*/*.manifest.json; do
  [ -f "$m" ] || continue
  d="$(dirname "$m")"; n="$(basename "$d")"
  for p in f32 "$LOW"; do
    step "verify-$n-$p" "$BIN" verify "$d" --device "$DEVICE" --precision "$p" --json "$OUT/verify/$n-$p.json"
  done
done

for p in f32 "$LOW"; do
  step "forward-$p" "$BIN" bench forward --models streamyolo-s,streamyolo-m,streamyolo-l \
    --size "$SIZE" --runs "$RUNS" --warmup "$WARMUP" --device "$DEVICE" --precision "$p" \
    --threads 1 --out "$OUT/forward-$p.json"
  # The same with the conv weights channels-last (cuDNN's NHWC kernels; tensor cores in f16).
  step "forward-$p-cl" "$BIN" bench forward --models streamyolo-s,streamyolo-m,streamyolo-l \
    --size "$SIZE" --runs "$RUNS" --warmup "$WARMUP" --device "$DEVICE" --precision "$p" \
    --channels-last --threads 1 --out "$OUT/forward-$p-cl.json"
  if "$PY" -c 'import torch' 2>/dev/null; then
    step "pytorch-$p" sh -c "'$PY' bench/pt_models.py streamyolo $H $W $RUNS $WARMUP $DEVICE $p 1 > '$OUT/pytorch-$p.json'"
  else
    echo "   PyTorch side skipped: $PY cannot import torch" >&2
  fi
done

step world "$BIN" data synth --out "$OUT/world" --sequences 3 --frames "$FRAMES" --size 320x512 \
  --seed 14 --split-ratio 0.67 --force
step bank-latency "$BIN" bench latency --bank examples/bank/bank.toml --size 320x512 --runs "$RUNS" \
  --warmup "$WARMUP" --device "$DEVICE" --out "$OUT/bank-profile.json"
step realtime "$BIN" stream run --bank examples/bank/bank.toml --root "$OUT/world" --split val \
  --strategy router --clock realtime --fps 30 --size 320x512 --device "$DEVICE" \
  --out "$OUT/realtime-results.json"
step realtime-eval "$BIN" eval stream --annotations "$OUT/world/Argoverse-HD/annotations/val.json" \
  --results "$OUT/realtime-results.json" --json "$OUT/realtime-sap.json"
step train "$BIN" train detector --config configs/train/streamyolo_s_gpu_check.toml \
  --root "$OUT/world" --max-iters "$ITERS" --device "$DEVICE" --out "$OUT/train"

python3 - "$OUT" "$DEVICE" "$SIZE" <<'PY'
import json, os, sys
out, device, size = sys.argv[1], sys.argv[2], sys.argv[3]
def load(name):
    try:
        with open(os.path.join(out, name)) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None
steps = [l.rstrip("\n").split("\t") for l in open(os.path.join(out, "steps.tsv"))]
summary = {"device": device, "size": size, "env": load("env.json"),
           "steps": [{"name": n, "exit": int(rc), "seconds": int(ms) / 1e3} for n, rc, ms in steps]}
md = [f"# GPU check — device {device}, forward at {size}", ""]
env = summary["env"] or {}
md.append("Environment: `" + json.dumps(env, sort_keys=True)[:600] + "`")
md += ["", "| step | exit | seconds |", "|---|---|---|"]
md += [f"| {n} | {rc} | {int(ms) / 1e3:.1f} |" for n, rc, ms in steps]
verify = {}
vdir = os.path.join(out, "verify")
for f in sorted(os.listdir(vdir)) if os.path.isdir(vdir) else []:
    verify[f[:-5]] = load(os.path.join("verify", f))
summary["verify"] = verify
forward = {}
for p, layout in [(p, l) for p in ("f32", "f16", "bf16") for l in ("", "-cl")]:
    ours, pt = load(f"forward-{p}{layout}.json"), load(f"pytorch-{p}.json")
    if not ours:
        continue
    rows = ours.get("models", ours)
    for k, v in rows.items():
        r = {"ours_median_ms": v.get("median_ms"), "ours_min_ms": v.get("min_ms")}
        if pt and k in pt:
            r["pytorch_median_ms"] = pt[k]["median_ms"]
            r["pytorch_min_ms"] = pt[k]["min_ms"]
            if r["ours_median_ms"] and pt[k]["median_ms"]:
                r["ratio_median"] = r["ours_median_ms"] / pt[k]["median_ms"]
        forward[f"{k} {p}{' channels-last' if layout else ''}"] = r
summary["forward"] = forward
if forward:
    md += ["", "| model | ours median / min ms | PyTorch eager (contiguous) median / min ms | ratio (median) |", "|---|---|---|---|"]
    for k, r in forward.items():
        pt = f"{r['pytorch_median_ms']:.2f} / {r['pytorch_min_ms']:.2f}" if "pytorch_median_ms" in r else "–"
        ratio = f"{r['ratio_median']:.2f}" if "ratio_median" in r else "–"
        md.append(f"| {k} | {r['ours_median_ms']:.2f} / {r['ours_min_ms']:.2f} | {pt} | {ratio} |")
prof = load("bank-profile.json")
if prof:
    fwd = {n: b["forward"]["median_s"] for n, b in prof["branches"].items()}
    fastest = min(fwd.values())
    summary["router_overhead"] = {"router_median_ms": prof["router"]["median_s"] * 1e3,
                                  "fastest_branch_forward_ms": fastest * 1e3,
                                  "ratio": prof["router"]["median_s"] / fastest}
    md += ["", f"Router overhead: {prof['router']['median_s']*1e3:.3f} ms = "
           f"{100*prof['router']['median_s']/fastest:.1f} % of the fastest branch's forward "
           f"({fastest*1e3:.2f} ms); branches: " + ", ".join(f"{n} {v*1e3:.2f} ms" for n, v in fwd.items())]
sap = load("realtime-sap.json")
if sap:
    summary["realtime"] = sap
    md += ["", "Real-time stream run (30 fps, router): `" + json.dumps(sap)[:400] + "`"]
json.dump(summary, open(os.path.join(out, "summary.json"), "w"), indent=1)
open(os.path.join(out, "summary.md"), "w").write("\n".join(md) + "\n")
print("\n".join(md))
PY
failed=$(awk -F'\t' '$2 != 0' "$STEPS" | wc -l)
echo "gpu-check: $failed step(s) failed; summary in $OUT/summary.md" >&2
[ "$failed" = 0 ]
