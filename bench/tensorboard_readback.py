"""Read a dyronet run's TensorBoard event files with tensorboard's own readers and compare every
scalar with metrics.jsonl. Used by bench/tensorboard_readback.sh.

  python bench/tensorboard_readback.py RUN_DIR [--files N] [--kind detector|dyronet]

1. each events.out.tfevents.* file is read record by record with tensorboard's EventFileLoader
   (its TFRecord reader checks both CRCs); the first event must be file_version "brain.Event:2";
2. the directory is loaded with EventAccumulator (as the TensorBoard UI does, purging what a
   resumed run rewrote), and for every tag the (step, value) list must equal what metrics.jsonl
   says, value as float32.
"""

import argparse
import glob
import json
import os
import sys
import tomllib

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

LOSSES = [("loss_total", "total"), ("loss_iou", "iou"), ("loss_obj", "obj"),
          ("loss_cls", "cls"), ("loss_l1", "l1"), ("fg_per_gt", "fg_per_gt")]
STATS = ["AP", "AP50", "AP75", "APs", "APm", "APl", "AR1", "AR10", "AR100", "ARs", "ARm", "ARl"]


def expected(run):
    want = {}
    with open(os.path.join(run, "metrics.jsonl")) as f:
        for line in f:
            m = json.loads(line)
            step = m["iter"]
            if m["kind"] == "train":
                vals = {f"train/{c}": m["loss"][k] for c, k in LOSSES}
                vals["train/lr"] = m["lr"]
                vals["train/images_per_s"] = m["images_per_s"]
            elif m["kind"] == "eval":
                vals = {f"eval/{s}": m["stats"][i] for i, s in enumerate(STATS)}
            else:
                continue
            for tag, v in vals.items():
                want.setdefault(tag, []).append((step, float(np.float32(v))))
    return want


def expected_dyronet(run):
    """`dyronet train dyronet`: step = training iterations done over the run."""
    with open(os.path.join(run, "bank.toml"), "rb") as f:
        names = [b["name"] for b in tomllib.load(f)["branch"]]
    want = {}
    step = 0
    with open(os.path.join(run, "metrics.jsonl")) as f:
        for line in f:
            m = json.loads(line)
            if m["kind"] == "train":
                step += 1
                vals = {f"train/loss_{m['phase']}": m["loss"]}
            elif m["kind"] == "selection":
                vals = {}
                for group in ["selection", "e2_targets"]:
                    if group in m:
                        for i, n in enumerate(names):
                            vals[f"{group}/share_{n}"] = m[group]["share"][i]
            else:
                continue
            for tag, v in vals.items():
                want.setdefault(tag, []).append((step, float(np.float32(v))))
    return want


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--files", type=int, default=None, help="expected number of event files")
    ap.add_argument("--kind", choices=["detector", "dyronet"], default="detector")
    a = ap.parse_args()
    tb = os.path.join(a.run, "tensorboard")
    files = sorted(glob.glob(os.path.join(tb, "events.out.tfevents.*")))
    ok = True
    if a.files is not None and len(files) != a.files:
        print(f"FAIL: {len(files)} event files, expected {a.files}")
        ok = False
    n_records = 0
    n_raw = 0
    for p in files:
        events = list(EventFileLoader(p).Load())
        n_records += len(events)
        n_raw += sum(len(e.summary.value) for e in events)
        if not events or events[0].file_version != "brain.Event:2":
            print(f"FAIL: {os.path.basename(p)}: first event is not file_version brain.Event:2")
            ok = False
    print(f"{len(files)} event file(s), {n_records} records read with CRCs checked")

    acc = EventAccumulator(tb, size_guidance={"scalars": 0})
    acc.Reload()
    got_tags = sorted(acc.Tags()["scalars"])
    want = expected(a.run) if a.kind == "detector" else expected_dyronet(a.run)
    if got_tags != sorted(want):
        print(f"FAIL: tags differ:\n  tensorboard {got_tags}\n  metrics     {sorted(want)}")
        ok = False
    n = 0
    for tag in sorted(want):
        if tag not in got_tags:
            continue
        got = [(e.step, float(np.float32(e.value))) for e in acc.Scalars(tag)]
        if got != want[tag]:
            print(f"FAIL: {tag}: {len(got)} points from tensorboard, {len(want[tag])} in metrics.jsonl")
            for g, w in zip(got, want[tag]):
                if g != w:
                    print(f"  first difference: tensorboard {g} vs metrics {w}")
                    break
            ok = False
        n += len(got)
    if n_raw != n:
        print(f"{n_raw - n} scalars of the files were rewritten by a resumed run; TensorBoard dropped them")
    print(f"{len(got_tags)} tags, {n} scalars compared with metrics.jsonl: {'all equal' if ok else 'MISMATCH'}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
