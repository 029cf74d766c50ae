"""Write seed inputs for the json_inputs fuzz target from the fixtures (run from fuzz/)."""
import json
import os

FIX = os.environ.get("DYRONET_FIXTURES", "../../shared/fixtures")
out = "corpus/json_inputs"
os.makedirs(out, exist_ok=True)
for i, c in enumerate(json.load(open(f"{FIX}/coco_eval_quirks/quirks_vectors.json"))):
    open(f"{out}/quirk{i}", "wb").write(json.dumps(c["gt"]).encode() + b"\xff" + json.dumps(c["dt"]).encode())
ann = json.load(open(f"{FIX}/streaming_sap/case_3seq_30fps/annotations.json"))
res = json.load(open(f"{FIX}/streaming_sap/case_3seq_30fps/results.json"))
ann["images"] = [im for im in ann["images"] if im["sid"] == 0][:10]
ids = {im["id"] for im in ann["images"]}
ann["annotations"] = [a for a in ann["annotations"] if a["image_id"] in ids]
k = ann["sequences"][0]
r = {k: {kk: (v[:4] if isinstance(v, list) else v) for kk, v in res[k].items()}}
r[k]["input_fidx"] = [min(x, 9) for x in r[k]["input_fidx"]]
open(f"{out}/stream", "wb").write(json.dumps(ann).encode() + b"\xff[]\xff" + json.dumps(r).encode())
print(len(os.listdir(out)), "seeds in", out)
