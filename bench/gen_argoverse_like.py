"""Generate an Argoverse-HD-val-sized COCO case for the evaluation benchmark.

15 062 images at 1920x1200 in 24 sequences, 8 classes (ids 0..7), ~12 GT boxes per image with
Argoverse-like class frequencies and sizes (many small boxes), ~3% crowd, and ~100 detections per
image: jittered copies of the GT (true positives of varying quality), duplicates and random false
positives, with scores rounded to 1e-4 so equal scores (ties) occur as in real detector output.

Usage: python gen_argoverse_like.py OUT_DIR [--images N] [--dets-per-image D] [--seed S]
Writes OUT_DIR/gt.json and OUT_DIR/dets.json. Pure standard library + numpy.
"""
import argparse
import json
import os

import numpy as np

CLASSES = ["person", "bicycle", "car", "motorcycle", "bus", "truck", "traffic_light", "stop_sign"]
# Rough Argoverse-HD val frequencies (cars and people dominate).
CLASS_P = np.array([0.22, 0.02, 0.50, 0.01, 0.03, 0.06, 0.13, 0.03])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--images", type=int, default=15062)
    ap.add_argument("--sequences", type=int, default=24)
    ap.add_argument("--dets-per-image", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    os.makedirs(a.out, exist_ok=True)
    W, H = 1920.0, 1200.0
    per_seq = np.full(a.sequences, a.images // a.sequences)
    per_seq[: a.images % a.sequences] += 1
    images, anns, dets = [], [], []
    img_id = 0
    ann_id = 0
    for sid, n in enumerate(per_seq):
        for fid in range(n):
            images.append({"id": img_id, "sid": sid, "fid": fid, "name": f"ring_front_center_{img_id:09d}.jpg",
                           "width": 1920, "height": 1200})
            g = rng.poisson(12)
            cls = rng.choice(8, size=g, p=CLASS_P)
            # log-normal sizes: median ~50 px, many below 32 px (small), some above 96 px (large)
            w = np.clip(np.exp(rng.normal(3.9, 0.9, g)), 4, 900)
            h = np.clip(w * np.exp(rng.normal(0.0, 0.4, g)), 4, 700)
            x = rng.uniform(0, W - w)
            y = rng.uniform(0, H - h)
            crowd = rng.random(g) < 0.03
            boxes = []
            for j in range(g):
                bb = [round(float(x[j]), 2), round(float(y[j]), 2), round(float(w[j]), 2), round(float(h[j]), 2)]
                anns.append({"id": ann_id, "image_id": img_id, "bbox": bb, "category_id": int(cls[j]),
                             "area": round(bb[2] * bb[3], 4), "iscrowd": bool(crowd[j]), "ignore": bool(crowd[j]),
                             "track": int(ann_id)})
                ann_id += 1
                boxes.append((bb, int(cls[j])))
            # detections: per GT 0..4 jittered copies, the rest random false positives
            d = []
            for bb, c in boxes:
                for _ in range(rng.integers(0, 5)):
                    s = rng.uniform(0.02, 0.25)
                    jw, jh = bb[2] * np.exp(rng.normal(0, s)), bb[3] * np.exp(rng.normal(0, s))
                    jx, jy = bb[0] + rng.normal(0, s) * bb[2], bb[1] + rng.normal(0, s) * bb[3]
                    cc = c if rng.random() > 0.05 else int(rng.integers(0, 8))
                    d.append(([jx, jy, jw, jh], cc, float(np.clip(1.0 - s * 3 + rng.normal(0, 0.15), 0.01, 1.0))))
            while len(d) < a.dets_per_image:
                fw = float(np.clip(np.exp(rng.normal(3.7, 1.0)), 3, 800))
                fh = float(np.clip(fw * np.exp(rng.normal(0, 0.5)), 3, 600))
                d.append(([float(rng.uniform(0, W - fw)), float(rng.uniform(0, H - fh)), fw, fh],
                          int(rng.choice(8, p=CLASS_P)), float(rng.beta(1.2, 6.0))))
            for bb, c, s in d[: a.dets_per_image + 20]:
                dets.append({"image_id": img_id, "category_id": c,
                             "bbox": [round(v, 3) for v in map(float, bb)], "score": round(max(s, 0.01), 4)})
            img_id += 1
    gt = {"images": images, "annotations": anns,
          "categories": [{"id": i, "name": n} for i, n in enumerate(CLASSES)],
          "sequences": [f"seq{s:02d}" for s in range(a.sequences)],
          "seq_dirs": [f"val/seq{s:02d}/ring_front_center" for s in range(a.sequences)]}
    with open(os.path.join(a.out, "gt.json"), "w") as f:
        json.dump(gt, f)
    with open(os.path.join(a.out, "dets.json"), "w") as f:
        json.dump(dets, f)
    print(f"{len(images)} images, {len(anns)} GT, {len(dets)} detections -> {a.out}")


if __name__ == "__main__":
    main()
