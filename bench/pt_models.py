"""Our own torch.nn definitions of YOLOX / StreamYOLO / LongShortNet / DAMO-StreamNet (written from
SPEC §3, not copied), used only as the PyTorch side of bench/detector_latency.sh and
bench/train_step.sh (with the depthwise-separable convs of the nano scale and the training outputs of
the head for bench/pt_train.py). `check` proves them faithful: the fixture checkpoints load strictly
and reproduce the fixture's `decoded` tensors. The DAMO deformable convolution is torchvision's
`deform_conv2d` (the fixture's reference op).

Usage: python pt_models.py check FIXTURES_ROOT
       python pt_models.py latency H W RUNS THREADS
       python pt_models.py streamyolo H W RUNS WARMUP DEVICE DTYPE [THREADS]   (DEVICE cpu|cuda|cuda:N, DTYPE f32|f16|bf16, THREADS 1)

`streamyolo` times StreamYOLO S/M/L offline (two backbone passes) and streaming (one pass, the
previous frame's features reused) on random weights in eval mode on DEVICE in DTYPE, each call
between two `torch.cuda.synchronize()` on a GPU (the same protocol as `dyronet bench forward`),
and prints one JSON object {"streamyolo-s streaming": {"median_ms", "min_ms", "runs"}, ...}.
"""
import json
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class BaseConv(nn.Module):
    def __init__(self, cin, cout, k, s=1, groups=1):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, s, (k - 1) // 2, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(cout, eps=1e-3, momentum=0.03)

    def forward(self, x):
        return F.silu(self.bn(self.conv(x)))


class DWConv(nn.Module):
    """Depthwise-separable k x k conv of the depthwise (nano) scale: dconv (groups = cin) then pconv 1x1."""

    def __init__(self, cin, cout, k, s=1):
        super().__init__()
        self.dconv, self.pconv = BaseConv(cin, cin, k, s, groups=cin), BaseConv(cin, cout, 1)

    def forward(self, x):
        return self.pconv(self.dconv(x))


def Conv(cin, cout, k, s=1, dw=False):
    return DWConv(cin, cout, k, s) if dw else BaseConv(cin, cout, k, s)


class Focus(nn.Module):
    def __init__(self, cin, cout, k=3):
        super().__init__()
        self.conv = BaseConv(cin * 4, cout, k, 1)

    def forward(self, x):
        return self.conv(torch.cat([x[..., ::2, ::2], x[..., 1::2, ::2], x[..., ::2, 1::2], x[..., 1::2, 1::2]], 1))


class Bottleneck(nn.Module):
    def __init__(self, cin, cout, shortcut, e=1.0, dw=False):
        super().__init__()
        h = int(cout * e)
        self.conv1, self.conv2 = BaseConv(cin, h, 1), Conv(h, cout, 3, 1, dw)
        self.res = shortcut and cin == cout

    def forward(self, x):
        y = self.conv2(self.conv1(x))
        return y + x if self.res else y


class CSPLayer(nn.Module):
    def __init__(self, cin, cout, n, shortcut=True, dw=False):
        super().__init__()
        h = int(cout * 0.5)
        self.conv1, self.conv2, self.conv3 = BaseConv(cin, h, 1), BaseConv(cin, h, 1), BaseConv(2 * h, cout, 1)
        self.m = nn.Sequential(*[Bottleneck(h, h, shortcut, dw=dw) for _ in range(n)])

    def forward(self, x):
        return self.conv3(torch.cat([self.m(self.conv1(x)), self.conv2(x)], 1))


class SPP(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv1, self.conv2 = BaseConv(cin, cin // 2, 1), BaseConv(cin // 2 * 4, cout, 1)

    def forward(self, x):
        x = self.conv1(x)
        return self.conv2(torch.cat([x] + [F.max_pool2d(x, k, 1, k // 2) for k in (5, 9, 13)], 1))


class Darknet(nn.Module):
    def __init__(self, d, w, dw=False):
        super().__init__()
        b, n = int(64 * w), max(round(3 * d), 1)
        self.stem = Focus(3, b)
        self.dark2 = nn.Sequential(Conv(b, 2 * b, 3, 2, dw), CSPLayer(2 * b, 2 * b, n, dw=dw))
        self.dark3 = nn.Sequential(Conv(2 * b, 4 * b, 3, 2, dw), CSPLayer(4 * b, 4 * b, 3 * n, dw=dw))
        self.dark4 = nn.Sequential(Conv(4 * b, 8 * b, 3, 2, dw), CSPLayer(8 * b, 8 * b, 3 * n, dw=dw))
        self.dark5 = nn.Sequential(Conv(8 * b, 16 * b, 3, 2, dw), SPP(16 * b, 16 * b), CSPLayer(16 * b, 16 * b, n, False, dw))

    def forward(self, x):
        x = self.dark2(self.stem(x))
        d3 = self.dark3(x)
        d4 = self.dark4(d3)
        return d3, d4, self.dark5(d4)


class PAFPN(nn.Module):
    """Holds the darknet as `backbone` and the eight PAFPN modules (YOLOPAFPN layout)."""

    def __init__(self, d, w, dw=False):
        super().__init__()
        c0, c1, c2, n = int(256 * w), int(512 * w), int(1024 * w), round(3 * d)
        self.backbone = Darknet(d, w, dw)
        self.lateral_conv0 = BaseConv(c2, c1, 1)
        self.C3_p4 = CSPLayer(2 * c1, c1, n, False, dw)
        self.reduce_conv1 = BaseConv(c1, c0, 1)
        self.C3_p3 = CSPLayer(2 * c0, c0, n, False, dw)
        self.bu_conv2 = Conv(c0, c0, 3, 2, dw)
        self.C3_n3 = CSPLayer(2 * c0, c1, n, False, dw)
        self.bu_conv1 = Conv(c1, c1, 3, 2, dw)
        self.C3_n4 = CSPLayer(2 * c1, c2, n, False, dw)

    def pan(self, x):
        x2, x1, x0 = self.backbone(x)
        f0 = self.lateral_conv0(x0)
        f = self.C3_p4(torch.cat([F.interpolate(f0, size=x1.shape[2:], mode="nearest"), x1], 1))
        f1 = self.reduce_conv1(f)
        p2 = self.C3_p3(torch.cat([F.interpolate(f1, size=x2.shape[2:], mode="nearest"), x2], 1))
        p1 = self.C3_n3(torch.cat([self.bu_conv2(p2), f1], 1))
        p0 = self.C3_n4(torch.cat([self.bu_conv1(p1), f0], 1))
        return p2, p1, p0


class Head(nn.Module):
    def __init__(self, w, nc, dw=False):
        super().__init__()
        ch = int(256 * w)
        cin = [int(256 * w), int(512 * w), int(1024 * w)]
        self.stems = nn.ModuleList([BaseConv(c, ch, 1) for c in cin])
        self.cls_convs = nn.ModuleList([nn.Sequential(Conv(ch, ch, 3, 1, dw), Conv(ch, ch, 3, 1, dw)) for _ in cin])
        self.reg_convs = nn.ModuleList([nn.Sequential(Conv(ch, ch, 3, 1, dw), Conv(ch, ch, 3, 1, dw)) for _ in cin])
        self.cls_preds = nn.ModuleList([nn.Conv2d(ch, nc, 1) for _ in cin])
        self.reg_preds = nn.ModuleList([nn.Conv2d(ch, 4, 1) for _ in cin])
        self.obj_preds = nn.ModuleList([nn.Conv2d(ch, 1, 1) for _ in cin])

    def forward(self, feats):
        outs, grids, strides = [], [], []
        for k, (x, s) in enumerate(zip(feats, (8, 16, 32))):
            x = self.stems[k](x)
            c, r = self.cls_convs[k](x), self.reg_convs[k](x)
            o = torch.cat([self.reg_preds[k](r), self.obj_preds[k](r).sigmoid(), self.cls_preds[k](c).sigmoid()], 1)
            b, ch, h, w = o.shape
            outs.append(o.flatten(2).permute(0, 2, 1))
            # The grid on the output's device and dtype (as upstream's decode: type_as the output).
            gy, gx = torch.meshgrid(torch.arange(h, device=o.device), torch.arange(w, device=o.device), indexing="ij")
            grids.append(torch.stack([gx, gy], 2).reshape(-1, 2).to(o.dtype))
            strides.append(torch.full((h * w, 1), float(s), device=o.device, dtype=o.dtype))
        o, g, s = torch.cat(outs, 1), torch.cat(grids)[None], torch.cat(strides)[None]
        return torch.cat([(o[..., :2] + g) * s, o[..., 2:4].exp() * s, o[..., 4:]], -1)

    def forward_train(self, feats):
        """Training outputs (what the loss takes): preds [B, A, 5 + C] = decoded (cx, cy, w, h), raw obj
        and cls logits; origin_preds [B, A, 4] = raw regression; grid [A, 2] (gx, gy); strides [A]."""
        outs, regs, grids, strides = [], [], [], []
        for k, (x, s) in enumerate(zip(feats, (8, 16, 32))):
            x = self.stems[k](x)
            c, r = self.cls_convs[k](x), self.reg_convs[k](x)
            reg = self.reg_preds[k](r)
            o = torch.cat([reg, self.obj_preds[k](r), self.cls_preds[k](c)], 1)
            b, ch, h, w = o.shape
            outs.append(o.flatten(2).permute(0, 2, 1))
            regs.append(reg.flatten(2).permute(0, 2, 1))
            gy, gx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
            grids.append(torch.stack([gx, gy], 2).reshape(-1, 2).float())
            strides.append(torch.full((h * w,), float(s)))
        o, g, s = torch.cat(outs, 1), torch.cat(grids), torch.cat(strides)
        preds = torch.cat([(o[..., :2] + g) * s[:, None], o[..., 2:4].exp() * s[:, None], o[..., 4:]], -1)
        return preds, torch.cat(regs, 1), g, s


class StreamYOLO(nn.Module):
    def __init__(self, d, w, nc, dw=False):
        super().__init__()
        self.backbone = PAFPN(d, w, dw)
        c0, c1, c2 = int(256 * w), int(512 * w), int(1024 * w)
        self.backbone.jian2, self.backbone.jian1, self.backbone.jian0 = BaseConv(c0, c0 // 2, 1), BaseConv(c1, c1 // 2, 1), BaseConv(c2, c2 // 2, 1)
        self.head = Head(w, nc, dw)

    def fuse(self, pt, ps):
        j = (self.backbone.jian2, self.backbone.jian1, self.backbone.jian0)
        return [torch.cat([j[l](pt[l]), j[l](ps[l])], 1) + pt[l] for l in range(3)]

    def forward(self, x):
        pt, ps = self.backbone.pan(x[:, :3]), self.backbone.pan(x[:, 3:])
        return self.head(self.fuse(pt, ps))

    def forward_train(self, x):
        """Offline training forward on [B, 6, H, W] (frame t, then t-1): see Head.forward_train."""
        pt, ps = self.backbone.pan(x[:, :3]), self.backbone.pan(x[:, 3:])
        return self.head.forward_train(self.fuse(pt, ps))

    def streaming(self, frame, buffer):
        pt = self.backbone.pan(frame)
        return self.head(self.fuse(pt, buffer if buffer is not None else pt)), pt


class LongShortNet(nn.Module):
    """long_fusion with model-level shortcut (the released S layout; nano groups from a manifest)."""

    def __init__(self, d, w, nc, short, long):
        super().__init__()
        self.backbone = PAFPN(d, w)
        cin = [int(256 * w), int(512 * w), int(1024 * w)]
        self.short_backbone, self.long_backbone = nn.Module(), nn.Module()
        for br, groups in ((self.short_backbone, short), (self.long_backbone, long)):
            for j, (ch, _) in enumerate(groups):
                for l, name in enumerate(("jian2", "jian1", "jian0")):
                    setattr(br, f"group_{j}_{name}", BaseConv(cin[l], ch[l], 1))
        self.short, self.long = short, long
        tot = [sum(ch[l] * n for ch, n in long) for l in range(3)]
        self.jian2, self.jian1, self.jian0 = (BaseConv(tot[l], cin[l] // 2, 1) for l in range(3))
        self.head = Head(w, nc)

    def branch(self, mod, groups, feats):
        out = []
        for l, name in enumerate(("jian2", "jian1", "jian0")):
            parts, f = [], 0
            for j, (_, n) in enumerate(groups):
                for _ in range(n):
                    parts.append(getattr(mod, f"group_{j}_{name}")(feats[f][l]))
                    f += 1
            out.append(torch.cat(parts, 1))
        return out

    def forward(self, short, long):
        feats = [self.backbone.pan(short)] + [self.backbone.pan(long[:, 3 * i:3 * i + 3]) for i in range(long.shape[1] // 3)]
        s, lo = self.branch(self.short_backbone, self.short, feats[:1]), self.branch(self.long_backbone, self.long, feats[1:])
        j = (self.jian2, self.jian1, self.jian0)
        return self.head([torch.cat([s[l], j[l](lo[l])], 1) + feats[0][l] for l in range(3)])


class ConvBN(nn.Module):
    def __init__(self, cin, cout, k):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, 1, (k - 1) // 2, bias=False)
        self.bn = nn.BatchNorm2d(cout, eps=1e-3, momentum=0.03)

    def forward(self, x):
        return self.bn(self.conv(x))


class RepConv(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.rbr_dense, self.rbr_1x1 = ConvBN(cin, cout, 3), ConvBN(cin, cout, 1)

    def forward(self, x):
        return F.silu(self.rbr_dense(x) + self.rbr_1x1(x))


class DCN(nn.Module):
    """mmcv DeformConv2dPack(cin, cout, 3, 1, 1) on torchvision's deform_conv2d (DCNv1, no mask)."""

    def __init__(self, cin, cout):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(cout, cin, 3, 3))
        self.conv_offset = nn.Conv2d(cin, 18, 3, 1, 1, bias=True)

    def forward(self, x):
        from torchvision.ops import deform_conv2d
        return deform_conv2d(x, self.conv_offset(x), self.weight, padding=(1, 1))


class DCNBlock(nn.Module):
    def __init__(self, mid, ratio):
        super().__init__()
        hid = int(mid * ratio)
        self.conv2, self.conv1 = RepConv(mid, hid), DCN(hid, mid)

    def forward(self, x):
        return x + self.conv1(self.conv2(x))


class CSPStage(nn.Module):
    def __init__(self, cin, ratio, cout, n=3):
        super().__init__()
        first = cout // 2
        mid = cout - first
        self.conv1, self.conv2 = BaseConv(cin, first, 1), BaseConv(cin, mid, 1)
        self.convs = nn.Sequential(*[DCNBlock(mid, ratio) for _ in range(n)])
        self.conv3 = BaseConv(first + mid * n, cout, 1)

    def forward(self, x):
        outs, y = [self.conv1(x)], self.conv2(x)
        for b in self.convs:
            y = b(y)
            outs.append(y)
        return self.conv3(torch.cat(outs, 1))


class GiraffeNeckV2(nn.Module):
    def __init__(self, c, ratio):
        super().__init__()
        c3, c4, c5 = c
        self.bu_conv13 = BaseConv(c4, c4, 3, 2)
        self.merge_3 = CSPStage(c4 + c5, ratio, c5)
        self.bu_conv24 = BaseConv(c3, c3, 3, 2)
        self.merge_4 = CSPStage(c3 + c4 + c5, ratio, c4)
        self.merge_5 = CSPStage(c4 + c3, ratio, c3)
        self.bu_conv57 = BaseConv(c3, c3, 3, 2)
        self.merge_7 = CSPStage(c3 + c4, ratio, c4)
        self.bu_conv46, self.bu_conv76 = BaseConv(c4, c4, 3, 2), BaseConv(c4, c4, 3, 2)
        self.merge_6 = CSPStage(c4 + c4 + c5, ratio, c5)

    def forward(self, feats):
        x2, x1, x0 = feats
        x3 = self.merge_3(torch.cat([x0, self.bu_conv13(x1)], 1))
        x4 = self.merge_4(torch.cat([x1, self.bu_conv24(x2), F.interpolate(x3, size=x1.shape[2:], mode="nearest")], 1))
        x5 = self.merge_5(torch.cat([x2, F.interpolate(x4, size=x2.shape[2:], mode="nearest")], 1))
        x7 = self.merge_7(torch.cat([x4, self.bu_conv57(x5)], 1))
        x6 = self.merge_6(torch.cat([x3, self.bu_conv46(x4), self.bu_conv76(x7)], 1))
        return x5, x7, x6


class DamoBackboneNeck(nn.Module):
    def __init__(self, d, w, ratio):
        super().__init__()
        self.backbone = Darknet(d, w)
        self.neck = GiraffeNeckV2([int(256 * w), int(512 * w), int(1024 * w)], ratio)

    def pan(self, x):
        return self.neck(self.backbone(x))


class DamoStreamNet(LongShortNet):
    """LongShortNet's branches and long_fusion on the CSPDarknet + GiraffeNeckV2 backbone-neck."""

    def __init__(self, d, w, nc, short, long, ratio):
        super().__init__(d, w, nc, short, long)
        self.backbone = DamoBackboneNeck(d, w, ratio)
        self.timing = None

    def forward(self, short, long):
        if self.timing is None:
            return super().forward(short, long)
        tm = self.timing
        frames = [short] + [long[:, 3 * i:3 * i + 3] for i in range(long.shape[1] // 3)]
        feats = []
        for f in frames:
            s = time.perf_counter()
            d = self.backbone.backbone(f)
            tm["darknet"] += time.perf_counter() - s
            s = time.perf_counter()
            feats.append(self.backbone.neck(d))
            tm["neck"] += time.perf_counter() - s
        s = time.perf_counter()
        sb, lo = self.branch(self.short_backbone, self.short, feats[:1]), self.branch(self.long_backbone, self.long, feats[1:])
        j = (self.jian2, self.jian1, self.jian0)
        out = self.head([torch.cat([sb[l], j[l](lo[l])], 1) + feats[0][l] for l in range(3)])
        tm["fusion+head"] += time.perf_counter() - s
        return out


def check_damo(root):
    """The DAMO nano fixture: strict load, decoded output and the stand-alone DCN case."""
    from safetensors.torch import load_file
    from torchvision.ops import deform_conv2d
    name = "damo_streamnet_nano"
    m = json.load(open(f"{root}/{name}/{name}.manifest.json"))
    g = lambda cfg: [(tuple(c), n) for c, n in cfg["out_channels"]]
    model = DamoStreamNet(m["depth"], m["width"], m["num_classes"], g(m["short_cfg"]), g(m["long_cfg"]), m["neck_cfg"]["hidden_ratio"])
    sd = torch.load(f"{root}/{name}/{name}.pth", weights_only=True)["model"]
    model.load_state_dict(sd, strict=True)
    model.eval()
    t = load_file(f"{root}/{name}/{m['tensors_file']}")
    with torch.no_grad():
        out = model(t["input.short"].float(), t["input.long"].float())
        x = t["dcn_op.input"]
        off = F.conv2d(x, t["dcn_op.conv_offset.weight"], t["dcn_op.conv_offset.bias"], padding=1)
        op = deform_conv2d(x, off, t["dcn_op.weight"], padding=(1, 1))
    err = (out - t["decoded"]).abs().max().item()
    err_op = (op - t["dcn_op.output"]).abs().max().item()
    print(f"{name}: our torch.nn model reproduces the fixture's decoded output, max abs err {err:.3e}; stand-alone DCN {err_op:.3e}")
    assert err < 1e-2 and err_op < 1e-4, name


def check(root):
    from safetensors.torch import load_file
    for name in ("streamyolo_nano", "streamyolo_s", "longshortnet_nano"):
        m = json.load(open(f"{root}/{name}/{name}.manifest.json"))
        d, w, nc = m["depth"], m["width"], m["num_classes"]
        if m["family"] == "streamyolo":
            model = StreamYOLO(d, w, nc)
        else:
            g = lambda cfg: [(tuple(c), n) for c, n in cfg["out_channels"]]
            model = LongShortNet(d, w, nc, g(m["short_cfg"]), g(m["long_cfg"]))
        sd = torch.load(f"{root}/{name}/{name}.pth", weights_only=True)["model"]
        model.load_state_dict(sd, strict=True)
        model.eval()
        t = load_file(f"{root}/{name}/{m['tensors_file']}")
        with torch.no_grad():
            if m["family"] == "streamyolo":
                out = model(t["input"].float())
            else:
                out = model(t["input.short"].float(), t["input.long"].float())
        err = (out - t["decoded"]).abs().max().item()
        print(f"{name}: our torch.nn model reproduces the fixture's decoded output, max abs err {err:.3e}")
        assert err < 1e-2, name
    check_damo(root)


def latency(h, w, runs, threads):
    torch.set_num_threads(threads)
    x3 = torch.rand(1, 3, h, w) * 255
    x6, x9 = torch.cat([x3, x3], 1), torch.cat([x3, x3, x3], 1)

    def t(f):
        with torch.no_grad():
            for _ in range(3):
                f()
            v = []
            for _ in range(runs):
                s = time.perf_counter()
                f()
                v.append((time.perf_counter() - s) * 1e3)
        v.sort()
        return v[len(v) // 2], v[0]

    res = {}
    for name, d, wd in (("s", 0.33, 0.5), ("m", 0.67, 0.75), ("l", 1.0, 1.0)):
        sy = StreamYOLO(d, wd, 8).eval()
        with torch.no_grad():
            buf = sy.streaming(x3, None)[1]
        res[f"streamyolo-{name} offline"] = t(lambda: sy(x6))
        res[f"streamyolo-{name} streaming"] = t(lambda: sy.streaming(x3, buf))
    ls = LongShortNet(0.33, 0.5, 8, [((64, 128, 256), 1)], [((21, 42, 85), 3)]).eval()
    res["longshortnet-s offline"] = t(lambda: ls(x3, x9))
    dm = DamoStreamNet(0.33, 0.5, 8, [((64, 128, 256), 1)], [((21, 42, 85), 3)], 0.75).eval()
    res["damo-s offline"] = t(lambda: dm(x3, x9))
    # Where the time goes (4 backbone-neck passes per call), on stderr: the stdout is the table's JSON.
    dm.timing = {"darknet": 0.0, "neck": 0.0, "fusion+head": 0.0}
    DCN.spent = 0.0
    orig = DCN.forward

    def timed(self, x):
        s = time.perf_counter()
        y = orig(self, x)
        DCN.spent += time.perf_counter() - s
        return y

    DCN.forward = timed
    with torch.no_grad():
        for _ in range(runs):
            dm(x3, x9)
    DCN.forward = orig
    stages = {k: v * 1e3 / runs for k, v in dm.timing.items()}
    stages["of which DCN (offset conv + deform_conv2d)"] = DCN.spent * 1e3 / runs
    print("damo-s offline, mean ms per call by stage: " + json.dumps({k: round(v, 1) for k, v in stages.items()}), file=sys.stderr)
    print(json.dumps(res))


def streamyolo_latency(h, w, runs, warmup, device, dtype, threads=1):
    torch.set_num_threads(threads)
    dev = torch.device(device)
    dt = {"f32": torch.float32, "f16": torch.float16, "bf16": torch.bfloat16}[dtype]
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    gen = torch.Generator().manual_seed(7)
    x3 = (torch.rand(1, 3, h, w, generator=gen) * 255).to(dev, dt)
    x6 = torch.cat([x3, x3], 1)

    def t(f):
        with torch.no_grad():
            for _ in range(warmup):
                f()
            v = []
            for _ in range(runs):
                sync()
                s = time.perf_counter()
                f()
                sync()
                v.append((time.perf_counter() - s) * 1e3)
        v.sort()
        return {"median_ms": v[len(v) // 2], "min_ms": v[0], "runs": runs}

    res = {}
    for name, d, wd in (("s", 0.33, 0.5), ("m", 0.67, 0.75), ("l", 1.0, 1.0)):
        sy = StreamYOLO(d, wd, 8).eval().to(dev, dt)
        with torch.no_grad():
            buf = sy.streaming(x3, None)[1]
        res[f"streamyolo-{name} offline"] = t(lambda: sy(x6))
        res[f"streamyolo-{name} streaming"] = t(lambda: sy.streaming(x3, buf))
        del sy, buf
    print(json.dumps(res))


if __name__ == "__main__":
    if sys.argv[1] == "check":
        check(sys.argv[2])
    elif sys.argv[1] == "streamyolo":
        h, w, runs, warmup = (int(a) for a in sys.argv[2:6])
        threads = int(sys.argv[8]) if len(sys.argv) > 8 else 1
        streamyolo_latency(h, w, runs, warmup, sys.argv[6], sys.argv[7], threads)
    else:
        latency(int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]))
