"""JPEG decode parity and speed: cv2.imread against dyronet's JPEG backends (bench/jpeg_decode.sh).

  python jpeg_decode.py variants SRC.png OUTDIR     write JPEG variants of a lossless source with cv2
  python jpeg_decode.py compare RUST.jsonl REPEAT   decode every file of RUST.jsonl with cv2.imread,
                                                    compare with the Rust outputs, print tables
"""
import json, os, sys, time
import cv2
import numpy as np

cv2.setNumThreads(1)


def variants(src, out):
    os.makedirs(out, exist_ok=True)
    img = cv2.imread(src, cv2.IMREAD_COLOR)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    sf = lambda name: [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, getattr(cv2, name)]
    cases = {
        "q75_420": (img, [cv2.IMWRITE_JPEG_QUALITY, 75]),
        "q95_420": (img, [cv2.IMWRITE_JPEG_QUALITY, 95]),
        "q90_444": (img, [cv2.IMWRITE_JPEG_QUALITY, 90] + sf("IMWRITE_JPEG_SAMPLING_FACTOR_444")),
        "q90_422": (img, [cv2.IMWRITE_JPEG_QUALITY, 90] + sf("IMWRITE_JPEG_SAMPLING_FACTOR_422")),
        "q90_420_progressive": (img, [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_PROGRESSIVE, 1]),
        "q90_420_restart": (img, [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_RST_INTERVAL, 4]),
        "q90_grey": (grey, [cv2.IMWRITE_JPEG_QUALITY, 90]),
        "odd_size_q90_420": (img[:333, :517], [cv2.IMWRITE_JPEG_QUALITY, 90]),
    }
    for name, (im, params) in cases.items():
        ok = cv2.imwrite(os.path.join(out, f"variant_{name}.jpg"), im, params)
        assert ok, name


def timed(f, repeat):
    ms = []
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        ms.append((time.perf_counter() - t) * 1e3)
    ms.sort()
    return ms[len(ms) // 2], ms[0]


def compare(jsonl, repeat):
    rows = [json.loads(l) for l in open(jsonl)]
    files = {}
    for r in rows:
        files.setdefault(r["index"], {"file": r["file"]})[r["backend"]] = r
    backends = sorted({r["backend"] for r in rows})
    jpeg_line = [l.strip() for l in cv2.getBuildInformation().splitlines() if l.strip().startswith("JPEG:")]
    print(f"OpenCV {cv2.__version__} ({jpeg_line[0] if jpeg_line else '?'}), numpy {np.__version__}; "
          f"{len(files)} files; backends {', '.join(backends)}; {repeat} decodes each, 1 thread")
    print()
    per = []
    for i in sorted(files):
        e = files[i]
        ref = cv2.imread(e["file"], cv2.IMREAD_COLOR)
        cv_ms = timed(lambda: cv2.imread(e["file"], cv2.IMREAD_COLOR), repeat)
        res = {"file": e["file"], "shape": ref.shape, "cv2": cv_ms}
        for b in backends:
            r = e.get(b)
            if r is None or "error" in r:
                res[b] = None if r is None else ("error", r["error"])
                continue
            got = np.fromfile(r["raw"], dtype=np.uint8)
            if got.size != ref.size:
                res[b] = ("size", f"{r['height']}x{r['width']} vs {ref.shape}")
                continue
            got = got.reshape(ref.shape)
            d = np.abs(got.astype(np.int16) - ref.astype(np.int16))
            res[b] = {
                "identical_pct": 100.0 * float((d == 0).mean()),
                "mean_abs": float(d.mean()),
                "max_abs": int(d.max()),
                "ms": (r["median_ms"], r["min_ms"]),
            }
        per.append(res)
    groups = {}
    for r in per:
        f = r["file"]
        g = ("synthetic world (dyronet data synth)" if "Argoverse" in f else
             "variants of preprocess/src_B (cv2.imwrite)" if "variant_" in f else
             "fixtures " + os.path.relpath(os.path.dirname(f), os.environ.get("FIX", ".")))
        groups.setdefault(g, []).append(r)
    print("| files | n | size | backend | bit-exact files | identical values (min-max %) | mean abs diff (max) | max abs diff | decode ms median (sum over files) | vs cv2.imread |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for g, rs in groups.items():
        sizes = sorted({f"{r['shape'][0]}x{r['shape'][1]}" for r in rs})
        cv_sum = sum(r["cv2"][0] for r in rs)
        print(f"| {g} | {len(rs)} | {', '.join(sizes)} | cv2.imread | reference | | | | {cv_sum:.1f} | 1.00 |")
        for b in backends:
            ok = [r[b] for r in rs if isinstance(r[b], dict)]
            bad = [r[b] for r in rs if not isinstance(r[b], dict)]
            if not ok:
                print(f"| | | | {b} | {bad[0] if bad else 'n/a'} | | | | | |")
                continue
            exact = sum(x["max_abs"] == 0 for x in ok)
            ident = f"{min(x['identical_pct'] for x in ok):.2f}-{max(x['identical_pct'] for x in ok):.2f}"
            mean = max(x["mean_abs"] for x in ok)
            mx = max(x["max_abs"] for x in ok)
            ms = sum(x["ms"][0] for x in ok)
            err = f" ({len(bad)} failed: {bad[0]})" if bad else ""
            print(f"| | | | {b} | {exact}/{len(rs)}{err} | {ident} | {mean:.4f} | {mx} | {ms:.1f} | {ms / cv_sum:.2f} |")
    print()
    print("Per file (identical % / max abs diff; median ms):")
    print()
    print("| file | size | cv2 ms | " + " | ".join(backends) + " |")
    print("|---|---|---|" + "---|" * len(backends))
    for r in per:
        cells = []
        for b in backends:
            x = r[b]
            cells.append(f"{x['identical_pct']:.2f}% / {x['max_abs']}; {x['ms'][0]:.2f}" if isinstance(x, dict) else str(x))
        print(f"| {os.path.basename(r['file'])} | {r['shape'][0]}x{r['shape'][1]} | {r['cv2'][0]:.2f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if sys.argv[1] == "variants":
        variants(sys.argv[2], sys.argv[3])
    else:
        compare(sys.argv[2], int(sys.argv[3]))
