"""Run pycocotools (or faster-coco-eval) COCOeval on GT/DETS and write the 12 stats as JSON.

Usage: python py_coco_eval.py {pycocotools|faster} GT.json DETS.json OUT.json
Times load + evaluate + accumulate + summarize (what `dyronet eval coco` does end to end).
"""
import json
import sys
import time

tool, gt_path, dt_path, out = sys.argv[1:5]
t0 = time.perf_counter()
if tool == "pycocotools":
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval
else:
    from faster_coco_eval import COCO
    from faster_coco_eval import COCOeval_faster as COCOeval
gt = COCO(gt_path)
dt = gt.loadRes(dt_path)
ev = COCOeval(gt, dt, "bbox")
ev.evaluate()
ev.accumulate()
ev.summarize()
t1 = time.perf_counter()
json.dump({"tool": tool, "stats": [float(s) for s in ev.stats[:12]], "seconds": t1 - t0}, open(out, "w"))
