"""DCNv1 alone, interleaved in one process (robust to machine load): our formulation (grid_sample
bilinear sampling of the 9 taps + one matmul, what dyronet-nn does through libtorch) vs
torchvision.ops.deform_conv2d, on the three DAMO-StreamNet-S neck shapes at 600x960.

Usage: bench/.venv-pt/bin/python bench/dcn_micro.py
"""
import time, torch, torch.nn.functional as F
from torchvision.ops import deform_conv2d
torch.set_num_threads(2)
def ours(x, off, w):
    b, c, h, wd = x.shape; o = w.shape[0]; k = 9
    ky = torch.arange(3.).view(3, 1, 1, 1); kx = torch.arange(3.).view(1, 3, 1, 1)
    oy = torch.arange(h).float().view(1, 1, h, 1) - 1; ox = torch.arange(wd).float().view(1, 1, 1, wd) - 1
    by = (ky + oy).expand(3, 3, h, wd).reshape(k, h, wd); bx = (kx + ox).expand(3, 3, h, wd).reshape(k, h, wd)
    offv = off.view(b, k, 2, h, wd)
    py = offv[:, :, 0] + by; px = offv[:, :, 1] + bx
    g = torch.stack([(px * 2 + 1) / wd - 1, (py * 2 + 1) / h - 1], -1).view(b, k * h, wd, 2)
    s = F.grid_sample(x, g, mode="bilinear", padding_mode="zeros", align_corners=False)
    return (w.reshape(o, c * k) @ s.view(b, c * k, h * wd)).view(b, o, h, wd)
for (c, o, h, wd) in [(48, 64, 75, 120), (96, 128, 38, 60), (192, 256, 19, 30)]:
    x = torch.randn(1, c, h, wd); off = torch.randn(1, 18, h, wd); w = torch.randn(o, c, 3, 3)
    e = (ours(x, off, w) - deform_conv2d(x, off, w, padding=(1, 1))).abs().max().item()
    ta = tb = 1e9
    for _ in range(5):
        s = time.perf_counter(); ours(x, off, w); ta = min(ta, time.perf_counter() - s)
        s = time.perf_counter(); deform_conv2d(x, off, w, padding=(1, 1)); tb = min(tb, time.perf_counter() - s)
    print(f"c={c} o={o} {h}x{wd}: grid_sample+matmul {ta*1e3:.1f} ms, torchvision deform_conv2d {tb*1e3:.1f} ms (max diff {e:.1e})")
