#!/usr/bin/env python3
"""Gather the claim study's demo summaries (bench/claim_study.sh) into markdown tables.

    python3 bench/claim_study_table.py runs/study > bench/results/claim_study.md

One table per (bank, latency profile, test seed): every strategy's sAP with its 95 % bootstrap
interval over clips, sAP50/75/s/m/l, mean latency, the share of each branch per motion state, and
router − each strategy with its paired interval; then the streaming oracle's headroom over the best
fixed branch per motion state. Only the standard library: the numbers are the demo's own.
"""
import json
import pathlib
import sys


def f4(x):
    return "—" if x is None else f"{x:.4f}"


def iv(d, signed=False):
    if not d or d.get("estimate") is None:
        return "—"
    fmt = "{:+.4f}" if signed else "{:.4f}"
    e, lo, hi = d["estimate"], d.get("lo"), d.get("hi")
    mark = ""
    if signed and lo is not None and hi is not None:
        mark = " ▲" if lo > 0 else (" ▼" if hi < 0 else "")
    if lo is None or hi is None:
        return fmt.format(e)
    return f"{fmt.format(e)} [{fmt.format(lo)}, {fmt.format(hi)}]{mark}"


def table(path):
    s = json.loads(path.read_text())
    rows = s["strategies"]
    branches = s["branches"]
    lp = s.get("latency_profile", {})
    bs = s.get("bootstrap", {})
    out = []
    out.append(
        f"### {path.parent.name}: world seed {s['world']['seed']}, "
        f"{s['world']['val_sequences']} sequences x {s['world']['frames']} frames, "
        f"profile {lp.get('label', '?')}"
        + (" — CROSS-PROFILE" if lp.get("cross_profile") else "")
    )
    out.append("")
    out.append(
        f"Intervals: 95 % percentile, paired, {bs.get('replicates')} replicates over "
        f"{bs.get('clips')} clips of {bs.get('clip_frames')} frames. ▲/▼: interval above/below zero."
    )
    out.append("")
    routers = [r["strategy"] for r in rows if r["strategy"].startswith("router")]
    head = ["strategy", "sAP [95 %]", "sAP50", "sAP75", "sAPs", "sAPm", "sAPl", "lat ms",
            "share " + " / ".join(branches), "sAP stop / straight / turning"]
    head += [f"{r} − this" for r in routers]
    out.append("| " + " | ".join(head) + " |")
    out.append("|" + "---|" * len(head))
    for r in rows:
        by = r.get("sap_by_motion_state", {})
        cells = [
            r["strategy"],
            iv(r.get("sap_interval")),
            f4(r["sap50"]), f4(r["sap75"]), f4(r["saps"]), f4(r["sapm"]), f4(r["sapl"]),
            "—" if r.get("mean_latency_ms") is None else f"{r['mean_latency_ms']:.1f}",
            " / ".join(f"{100 * x:.0f}%" for x in r["shares"]),
            " / ".join(f4(by.get(k)) for k in ("stop", "straight", "turning")),
        ]
        for ro in routers:
            cells.append(iv(r.get("router_minus", {}).get(ro), signed=True) if ro != r["strategy"] else "")
        out.append("| " + " | ".join(cells) + " |")
    o = s.get("streaming_oracle")
    if o:
        out.append("")
        out.append(
            f"Streaming oracle (window {o['window']}) − best fixed ({o['best_fixed']}): "
            f"{iv(o['minus_best_fixed'], signed=True)}"
        )
        out.append("")
        out.append("| motion state | oracle sAP | best fixed there | its sAP | headroom | router − best fixed | router's share of the headroom |")
        out.append("|---|---|---|---|---|---|---|")
        for st, v in o["by_motion_state"].items():
            g, rg = v["headroom"], v.get("router_gain")
            share = f"{100 * rg / g:.0f} %" if (rg is not None and g > 0 and rg >= 0) else "—"
            out.append(
                f"| {st} | {f4(v['oracle'])} | {v['best_fixed']} | {f4(v['best_fixed_sap'])} | "
                f"{g:+.4f} | {'—' if rg is None else f'{rg:+.4f}'} | {share} |"
            )
    tiny = {}
    for r in rows:
        m = r.get("shares_by_motion_state", {})
        tiny[r["strategy"]] = ", ".join(
            f"{k} " + " / ".join(f"{100 * x:.0f}%" for x in v) for k, v in m.items()
        )
    out.append("")
    out.append("Branch shares per motion state (" + " / ".join(branches) + "):")
    out.append("")
    for k, v in tiny.items():
        out.append(f"- {k}: {v}")
    out.append("")
    return "\n".join(out)


def overview(paths):
    """One line per run: the best fixed branch, and router − X / oracle − best fixed with intervals."""
    out = ["| run | seed | profile | best fixed (sAP) | router sAP | router − best fixed | router − random | router − mean-diff | router − MoE | oracle − best fixed |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for p in paths:
        s = json.loads(p.read_text())
        rows = {r["strategy"]: r for r in s["strategies"]}
        fixed = [r for k, r in rows.items() if k.startswith("fixed:")]
        best = max(fixed, key=lambda r: r["sap"])
        for ro in [k for k in rows if k.startswith("router")]:
            rm = lambda k: iv(rows[k].get("router_minus", {}).get(ro), signed=True) if k in rows else "—"
            o = s.get("streaming_oracle") or {}
            out.append(
                f"| {p.parent.name.replace('demo_', '')} {ro} | {s['world']['seed']} | "
                f"{s.get('latency_profile', {}).get('name', '?')} | {best['strategy']} ({best['sap']:.4f}) | "
                f"{rows[ro]['sap']:.4f} | {rm(best['strategy'])} | {rm('random')} | {rm('mean-diff')} | {rm('moe')} | "
                f"{iv(o.get('minus_best_fixed'), signed=True)} |"
            )
    return "\n".join(out) + "\n"


def main():
    root = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "runs/study")
    found = sorted(root.glob("demo_*/summary.json"))
    if not found:
        sys.exit(f"claim_study_table: no demo_*/summary.json under {root}")
    print(f"# Claim study tables ({root})\n")
    print(overview(found))
    for p in found:
        print(table(p))


if __name__ == "__main__":
    main()
