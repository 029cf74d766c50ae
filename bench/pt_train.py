"""The PyTorch side of bench/train_step.sh: one training iteration (zero_grad, forward in train mode,
YOLOX/TAL loss with SimOTA, backward, SGD Nesterov with the YOLOX parameter groups) of our own torch.nn
StreamYOLO (bench/pt_models.py). The loss is our own implementation of SPEC §4 (written from its text,
not copied).

Usage: python pt_train.py check FIXTURES_ROOT
           every fixture with loss data: from its stored head outputs, the SimOTA assignments are
           identical and every loss component is within 1e-4 relative of manifest.loss (bn_eval
           variants); for the StreamYOLO fixtures also from the model itself (checkpoint loaded
           strictly, BN eval and BN train), within 1e-3 relative.
       python pt_train.py time DUMP.safetensors NAME THREADS ITERS WARMUP
           DUMP as written by `train_step --dump` (initial weights, input, targets); prints one JSON line.
"""
import copy
import glob
import json
import os
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pt_models import StreamYOLO  # noqa: E402


# ---------------------------------------------------------------- loss (SPEC §4)

def box_iou_matrix(a, b):
    """IoU [N, M] of cxcywh boxes, no epsilon (§4.2 step 2)."""
    a_lo, a_hi = a[:, None, :2] - a[:, None, 2:] / 2, a[:, None, :2] + a[:, None, 2:] / 2
    b_lo, b_hi = b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2
    lo, hi = torch.maximum(a_lo, b_lo), torch.minimum(a_hi, b_hi)
    inter = (hi - lo).prod(2) * (lo < hi).float().prod(2)
    return inter / (a[:, 2:].prod(1)[:, None] + b[:, 2:].prod(1) - inter)


def aligned_iou_loss(p, t):
    """1 - IoU^2 of aligned cxcywh boxes, IoU = inter / (union + 1e-16) (§4.3)."""
    lo = torch.maximum(p[:, :2] - p[:, 2:] / 2, t[:, :2] - t[:, 2:] / 2)
    hi = torch.minimum(p[:, :2] + p[:, 2:] / 2, t[:, :2] + t[:, 2:] / 2)
    inter = (hi - lo).prod(1) * (lo < hi).float().prod(1)
    union = p[:, 2:].prod(1) + t[:, 2:].prod(1) - inter
    return 1 - (inter / (union + 1e-16)) ** 2


@torch.no_grad()
def assign(gt_boxes, gt_cls, boxes, obj, cls, grid, strides, radius=2.5):
    """SimOTA for one image (§4.2). Returns (fg_mask [A], matched [F], pred_ious [F], classes [F])."""
    A, G, C = boxes.shape[0], gt_boxes.shape[0], cls.shape[1]
    centre = grid * strides[:, None] + strides[:, None] * 0.5  # [A, 2]
    lo, hi = gt_boxes[:, None, :2] - gt_boxes[:, None, 2:] * 0.5, gt_boxes[:, None, :2] + gt_boxes[:, None, 2:] * 0.5
    in_box = torch.cat([centre - lo, hi - centre], -1).amin(-1) > 0  # [G, A]
    r = strides[:, None] * radius
    in_ctr = torch.cat([centre - (gt_boxes[:, None, :2] - r), (gt_boxes[:, None, :2] + r) - centre], -1).amin(-1) > 0
    cand = (in_box.any(0) | in_ctr.any(0)).nonzero()[:, 0]
    fg_mask = torch.zeros(A, dtype=torch.bool)
    n = cand.numel()
    if n == 0:
        e = torch.zeros(0, dtype=torch.long)
        return fg_mask, e, torch.zeros(0), e
    in_both = in_box[:, cand] & in_ctr[:, cand]
    ious = box_iou_matrix(gt_boxes, boxes[cand].float())  # [G, n]
    score = (cls[cand].float().sigmoid() * obj[cand].float().sigmoid()).sqrt()  # [n, C]
    onehot = F.one_hot(gt_cls.long(), C).float()
    cls_cost = F.binary_cross_entropy(score[None].expand(G, n, C), onehot[:, None].expand(G, n, C), reduction="none").sum(-1)
    cost = cls_cost + 3.0 * -torch.log(ious + 1e-8) + 1e5 * (~in_both).float()
    ks = torch.topk(ious, min(10, n), 1).values.sum(1).int().clamp(min=1).tolist()
    match = torch.zeros(G, n)
    for g, k in enumerate(ks):
        match[g, torch.topk(cost[g], min(k, n), largest=False).indices] = 1.0
    shared = (match.sum(0) > 1).nonzero()[:, 0]
    if shared.numel():
        best = cost[:, shared].argmin(0)
        match[:, shared] = 0.0
        match[best, shared] = 1.0
    fg = match.sum(0) > 0
    fg_mask[cand[fg]] = True
    matched = match[:, fg].argmax(0)
    return fg_mask, matched, (match * ious).sum(0)[fg], gt_cls.long()[matched]


def detection_loss(preds, origin, grid, strides, future, current=None, tal=None, use_l1=True, nc=None):
    """The batch loss (§4.3-4.5). preds [B, A, 5 + C], origin [B, A, 4], future/current [B, M, >=5].
    tal = (gamma, ignore_thr, ignore_value) or None (plain YOLOX). Returns a dict of 0-dim tensors and
    the per-image assignments."""
    B, A, _ = preds.shape
    nc = nc or preds.shape[2] - 5
    box, obj, cls = preds[..., :4], preds[..., 4:5], preds[..., 5:5 + nc]
    future = future[..., :5].float()
    n_gt = (future.sum(2) > 0).sum(1).tolist()
    n_cur = (current[..., :5].sum(2) > 0).sum(1).tolist() if current is not None else None
    cls_t, box_t, l1_t, omega, masks, calls = [], [], [], [], [], []
    for b in range(B):
        g = n_gt[b]
        if g == 0:
            masks.append(torch.zeros(A, dtype=torch.bool))
            continue
        gt = future[b, :g]
        fg_mask, matched, pious, classes = assign(gt[:, 1:5], gt[:, 0], box[b].detach(), obj[b].detach(), cls[b].detach(), grid, strides)
        calls.append((fg_mask, matched, pious, classes))
        masks.append(fg_mask)
        mgt = gt[matched, 1:5]
        cls_t.append(F.one_hot(classes, nc).float() * pious[:, None])
        box_t.append(mgt)
        s, gr = strides[fg_mask][:, None], grid[fg_mask]
        l1_t.append(torch.cat([mgt[:, :2] / s - gr, torch.log(mgt[:, 2:] / s + 1e-8)], 1))
        if tal is not None:
            gamma, thr, val = tal
            m = n_cur[b]
            if m == 0:
                best = torch.ones(g)
            else:
                best = box_iou_matrix(gt[:, 1:5], current[b, :m, 1:5].float()).max(1).values
                best = torch.where(best < thr, torch.full_like(best, val), best)
            omega.append(1.0 / (best[matched] ** gamma + 1e-8))
    fg_all = torch.cat(masks)
    num_fg = int(fg_all.sum())
    norm = max(num_fg, 1)
    if cls_t:
        cls_t, box_t, l1_t = torch.cat(cls_t), torch.cat(box_t), torch.cat(l1_t)
    else:
        cls_t, box_t, l1_t = torch.zeros(0, nc), torch.zeros(0, 4), torch.zeros(0, 4)
    l_iou = aligned_iou_loss(box.reshape(-1, 4)[fg_all], box_t)
    l_l1 = (origin.reshape(-1, 4)[fg_all] - l1_t).abs()
    if tal is not None and omega:
        w = torch.cat(omega)
        with torch.no_grad():
            den = (w * l_iou).sum()
            w_iou = w * l_iou.sum() / den if den != 0 else torch.zeros_like(w)
            w4 = w[:, None].expand(-1, 4)
            den = (w4 * l_l1).sum()
            w_l1 = w4 * l_l1.sum() / den if den != 0 else torch.zeros_like(w4)
        loss_iou, loss_l1 = (w_iou * l_iou).sum() / norm, (w_l1 * l_l1).sum() / norm
    else:
        loss_iou, loss_l1 = l_iou.sum() / norm, l_l1.sum() / norm
    if not use_l1:
        loss_l1 = torch.zeros(())
    loss_obj = F.binary_cross_entropy_with_logits(obj.reshape(-1, 1), fg_all.float()[:, None], reduction="sum") / norm
    loss_cls = F.binary_cross_entropy_with_logits(cls.reshape(-1, nc)[fg_all], cls_t, reduction="sum") / norm
    iou = 5.0 * loss_iou
    total = iou + loss_obj + loss_cls + loss_l1
    return {"total": total, "iou": iou, "obj": loss_obj, "cls": loss_cls, "l1": loss_l1,
            "num_fg": num_fg, "num_gt": sum(n_gt)}, calls


def anchor_grid(h, w):
    grids, strides = [], []
    for s in (8, 16, 32):
        gh, gw = -(-h // s), -(-w // s)
        gy, gx = torch.meshgrid(torch.arange(gh), torch.arange(gw), indexing="ij")
        grids.append(torch.stack([gx, gy], 2).reshape(-1, 2).float())
        strides.append(torch.full((gh * gw,), float(s)))
    return torch.cat(grids), torch.cat(strides)


# ---------------------------------------------------------------- fixture check

def compare(name, variant, got, want, rel):
    worst = 0.0
    for k_got, k_want in (("total", "total_loss"), ("iou", "iou_loss"), ("obj", "conf_loss"), ("cls", "cls_loss"), ("l1", "l1_loss")):
        g, w = float(got[k_got]), want[k_want]
        r = abs(g - w) / max(abs(w), 1e-12)
        worst = max(worst, r)
        assert r <= rel, f"{name} {variant}: {k_got} {g} vs {w} (rel {r:.2e} > {rel})"
    ratio = got["num_fg"] / max(got["num_gt"], 1)
    assert abs(ratio - want["num_fg"]) < 1e-9, f"{name} {variant}: num_fg/num_gt {ratio} vs {want['num_fg']}"
    return worst


def check(root):
    from safetensors.torch import load_file
    def has_loss(p):
        loss = json.load(open(p)).get("loss")
        return isinstance(loss, dict) and "variants" in loss
    cases = sorted(p for p in glob.glob(f"{root}/*/*.manifest.json") if has_loss(p))
    assert cases, f"no fixture with loss data under {root}"
    for path in cases:
        m = json.load(open(path))
        name, loss = m["fixture"] if "fixture" in m else os.path.basename(os.path.dirname(path)), m["loss"]
        d = os.path.dirname(path)
        t = load_file(f"{d}/{m['tensors_file']}")
        grid, strides = anchor_grid(*m["input_size_hw"])
        if m["family"] == "yolox":
            future, current, tal = t["loss.targets"], None, None
        else:
            future, current = t["loss.targets.future"], t["loss.targets.current"]
            tal = (m["tal"]["gamma"], m["tal"]["ignore_thr"], m["tal"]["ignore_value"])
        preds, origin = t["loss.head_train_outputs"], t["loss.origin_preds"]
        worst = 0.0
        for variant, want in loss["variants"].items():
            if not variant.startswith("bn_eval"):
                continue
            got, calls = detection_loss(preds, origin, grid, strides, future, current, tal, use_l1=variant.endswith("l1_on"))
            worst = max(worst, compare(name, variant, got, want, 1e-4))
        assert len(calls) == len(loss["simota_calls"]), name
        for j, (fg, matched, pious, classes) in enumerate(calls):
            p = f"loss.simota.call{j}."
            assert torch.equal(fg, t[p + "fg_mask"].bool()), f"{name} call {j}: fg mask"
            assert torch.equal(matched, t[p + "matched_gt_inds"]), f"{name} call {j}: matched GT"
            assert torch.equal(classes, t[p + "gt_matched_classes"].long()), f"{name} call {j}: classes"
            assert (pious - t[p + "pred_ious"]).abs().max() <= 1e-6, f"{name} call {j}: IoUs"
        print(f"{name}: SimOTA identical on {len(calls)} images; loss components from the stored head outputs "
              f"within {worst:.1e} relative (bn_eval)")
        if m["family"] != "streamyolo":
            continue
        model = StreamYOLO(m["depth"], m["width"], m["num_classes"], bool(m.get("depthwise", False)))
        model.load_state_dict(torch.load(f"{d}/{os.path.basename(d)}.pth", weights_only=True)["model"], strict=True)
        for variant, want in loss["variants"].items():
            mdl = copy.deepcopy(model).train()
            if variant.startswith("bn_eval"):
                for mod in mdl.modules():
                    if isinstance(mod, nn.BatchNorm2d):
                        mod.eval()
            with torch.no_grad():
                p, o, g, s = mdl.forward_train(t["loss.input"].float())
            extra = ""
            if variant.startswith("bn_eval"):
                extra = f", head outputs max abs err {(p - preds).abs().max().item():.1e}"
            got, _ = detection_loss(p, o, g, s, future, current, tal, use_l1=variant.endswith("l1_on"))
            r = compare(name, variant, got, want, 1e-3)
            print(f"{name}: our torch.nn model in train mode ({variant}) reproduces the loss within {r:.1e} relative{extra}")


# ---------------------------------------------------------------- timing

def sgd_groups(model, lr, momentum=0.9, weight_decay=5e-4):
    """YOLOX's three groups: BatchNorm weights (no decay), conv weights (decay), biases (no decay)."""
    bn_w, w, b = [], [], []
    for mod in model.modules():
        if isinstance(getattr(mod, "bias", None), nn.Parameter):
            b.append(mod.bias)
        if isinstance(mod, nn.BatchNorm2d):
            bn_w.append(mod.weight)
        elif isinstance(getattr(mod, "weight", None), nn.Parameter):
            w.append(mod.weight)
    opt = torch.optim.SGD(bn_w, lr=lr, momentum=momentum, nesterov=True)
    opt.add_param_group({"params": w, "weight_decay": weight_decay})
    opt.add_param_group({"params": b})
    return opt


def timing(dump, name, threads, iters, warmup):
    from safetensors.torch import load_file
    torch.set_num_threads(threads)
    t = load_file(dump)
    x, future, current = t.pop("input"), t.pop("targets.future"), t.pop("targets.current")
    scale = {"nano": (0.33, 0.25, True), "nano-fixture": (0.33, 0.25, False), "tiny": (0.33, 0.375, False), "s": (0.33, 0.5, False)}[name]
    model = StreamYOLO(scale[0], scale[1], 8, scale[2]).train()
    missing, unexpected = model.load_state_dict(t, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    assert not missing and not unexpected, (missing, unexpected)
    opt = sgd_groups(model, 0.001 / 64 * x.shape[0])
    tal = (1.0, 0.5, 1.5)
    parts, first = [[] for _ in range(5)], None
    for it in range(warmup + iters):
        t0 = time.perf_counter()
        opt.zero_grad()
        t1 = time.perf_counter()
        preds, origin, grid, strides = model.forward_train(x)
        t2 = time.perf_counter()
        losses, _ = detection_loss(preds, origin, grid, strides, future, current, tal)
        t3 = time.perf_counter()
        losses["total"].backward()
        t4 = time.perf_counter()
        opt.step()
        t5 = time.perf_counter()
        if it == 0:
            first = {k: (float(v.detach()) if torch.is_tensor(v) else v) for k, v in losses.items() if k != "num_gt"}
        if it == 1:
            first["after_step"] = float(losses["total"].detach())
        if it >= warmup:
            for i, v in enumerate((t5 - t0, t2 - t1, t3 - t2, t4 - t3, (t1 - t0) + (t5 - t4))):
                parts[i].append(v * 1e3)
    med = [sorted(p)[len(p) // 2] for p in parts]
    print(json.dumps({"model": f"streamyolo-{name}", "threads": threads, "median": med[0], "min": min(parts[0]),
                      "forward": med[1], "loss": med[2], "backward": med[3], "step": med[4],
                      "params": sum(p.numel() for p in model.parameters()), "first_loss": first}))


if __name__ == "__main__":
    if sys.argv[1] == "check":
        check(sys.argv[2])
    else:
        timing(sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6]))
