"""OpenCV reference timing for bench/preprocess.sh: cv2.imread + cv2.resize(INTER_LINEAR), N times.

usage: python cv_preprocess.py IMAGE REPEAT HEIGHT WIDTH THREADS [chw]
With "chw", also does the upstream transpose(2, 0, 1) + np.ascontiguousarray(float32).
Prints one JSON line like loader_bench does.
"""
import json
import sys
import time

import cv2
import numpy as np

path, repeat, h, w, threads = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
chw = len(sys.argv) > 6 and sys.argv[6] == "chw"
cv2.setNumThreads(threads)
t0 = time.perf_counter()
checksum = 0
for _ in range(repeat):
    img = cv2.imread(path)
    if img is None:
        sys.exit(f"cv2.imread failed on {path}")
    out = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
    if chw:
        out = np.ascontiguousarray(out.transpose(2, 0, 1), dtype=np.float32)
    checksum += int(out.flat[0])
secs = time.perf_counter() - t0
print(json.dumps({
    "name": f"opencv {cv2.__version__} imread+resize{'+CHW f32' if chw else ''} (setNumThreads({threads}))",
    "frames": repeat, "seconds": round(secs, 4), "fps": round(repeat / secs, 2), "checksum": checksum,
}))
