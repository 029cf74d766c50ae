"""Check sAP-toolkit pickles written by `dyronet stream simulate --out-sap DIR` with real numpy.

    python bench/sap_pickle_interop.py RESULTS.json DIR [--variants OUT]

For every sequence of RESULTS.json (the same run's JSON output), DIR/<seq>.pkl must load with plain
`pickle.load` (numpy installed), hold {results_parsed, timestamps, input_fidx[, runtime]} with numpy
arrays of the expected shapes and dtypes, and carry exactly the JSON's values. It then re-pickles the
loaded object with protocol 4 and reports whether CPython + this numpy produce the very same bytes.
Prints one JSON line; exits non-zero on any mismatch. (Protocol 2 is left out on purpose: Python 3
pickles bytes there as `_codecs.encode(...)`, a global the restricted reader refuses by name.)

With --variants OUT it also re-writes DIR the ways other producers do, one directory per variant
under OUT (protocols 3 and 4; Fortran-order box arrays; big-endian arrays; int64 labels), for
`dyronet eval stream` to read back (bench/sap_pickle_interop.sh compares their stats).
"""
import json
import pickle
import sys

import numpy as np


def write_variants(ref, out_dir, variants_dir):
    import os

    def convert(t, box, lab):
        b, s, l, m = t
        return (box(b), s.astype(box(b).dtype), lab(l), m)

    kinds = {
        "protocol3": (3, lambda b: b, lambda l: l),
        "protocol4_fortran": (4, np.asfortranarray, lambda l: l),
        "protocol4_bigendian": (4, lambda b: b.astype(b.dtype.newbyteorder(">")),
                                lambda l: l.astype(">i4")),
        "protocol4_int64": (4, lambda b: b, lambda l: l.astype(np.int64)),
    }
    for name, (proto, box, lab) in kinds.items():
        d = os.path.join(variants_dir, name)
        os.makedirs(d, exist_ok=True)
        for seq in ref:
            with open(f"{out_dir}/{seq}.pkl", "rb") as f:
                obj = pickle.load(f)
            obj["results_parsed"] = [convert(t, box, lab) for t in obj["results_parsed"]]
            with open(os.path.join(d, f"{seq}.pkl"), "wb") as f:
                pickle.dump(obj, f, protocol=proto)


def main():
    results_json, out_dir = sys.argv[1], sys.argv[2]
    ref = json.load(open(results_json))
    report = {"numpy": np.__version__, "python": sys.version.split()[0], "sequences": 0,
              "outputs": 0, "boxes": 0, "dtypes": set(), "byte_identical_redump": 0, "errors": []}
    for seq, so in sorted(ref.items()):
        path = f"{out_dir}/{seq}.pkl"
        with open(path, "rb") as f:
            raw = f.read()
        d = pickle.loads(raw)
        report["sequences"] += 1
        err = report["errors"]
        keys = ["results_parsed", "timestamps", "input_fidx"] + (["runtime"] if "runtime" in so else [])
        if list(d.keys()) != keys:
            err.append(f"{seq}: keys {list(d.keys())}")
            continue
        if d["timestamps"] != so["timestamps"] or d["input_fidx"] != so["input_fidx"]:
            err.append(f"{seq}: timestamps / input_fidx differ")
        if "runtime" in so and d["runtime"] != so["runtime"]:
            err.append(f"{seq}: runtime differs")
        if len(d["results_parsed"]) != len(so["results"]):
            err.append(f"{seq}: {len(d['results_parsed'])} outputs, JSON {len(so['results'])}")
        for j, (t, o) in enumerate(zip(d["results_parsed"], so["results"])):
            bboxes, scores, labels, masks = t
            report["outputs"] += 1
            report["boxes"] += len(o["scores"])
            for name, a in (("bboxes", bboxes), ("scores", scores), ("labels", labels)):
                if not isinstance(a, np.ndarray):
                    err.append(f"{seq}[{j}].{name}: {type(a)}")
                report["dtypes"].add(f"{name}:{a.dtype}")
            n = len(o["scores"])
            if bboxes.shape != (n, 4) or scores.shape != (n,) or labels.shape != (n,) or masks is not None:
                err.append(f"{seq}[{j}]: shapes {bboxes.shape} {scores.shape} {labels.shape}")
                continue
            # Exact values: the JSON's f64 numbers against the arrays' values.
            if bboxes.astype(np.float64).tolist() != [list(map(float, b)) for b in o["bboxes_ltrb"]]:
                err.append(f"{seq}[{j}]: bboxes differ")
            if scores.astype(np.float64).tolist() != [float(s) for s in o["scores"]]:
                err.append(f"{seq}[{j}]: scores differ")
            if labels.tolist() != o["labels"]:
                err.append(f"{seq}[{j}]: labels differ")
        report["byte_identical_redump"] += int(pickle.dumps(d, protocol=4) == raw)
    if "--variants" in sys.argv:
        write_variants(ref, out_dir, sys.argv[sys.argv.index("--variants") + 1])
    report["dtypes"] = sorted(report["dtypes"])
    ok = not report["errors"] and report["sequences"] == len(ref)
    report["ok"] = ok
    report["errors"] = report["errors"][:10]
    print(json.dumps(report))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
