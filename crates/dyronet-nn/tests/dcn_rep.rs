//! Deformable convolution v1 and RepConv: properties that pin them down independently of the
//! upstream fixtures (those are checked through `dyronet verify` in dyronet-detectors).
//!
//! * zero offsets = an ordinary convolution; integer offsets = an ordinary convolution of the
//!   shifted (zero-filled) input, cropped;
//! * random fractional offsets (many taps outside the map) = a plain-loop float64 statement of the
//!   DCNv1 sampling rule;
//! * gradients for input, offsets and weight = central finite differences (float64);
//! * RepConv fused into one 3×3 conv = the two-branch form in eval mode.
//!
//! Random inputs come from [`Seeded`], a generator local to each test: libtorch's global RNG is
//! shared by the tests running in parallel threads, so its values are not reproducible here.

use dyronet_nn::dcn::{deform_conv2d, DeformConv2d, DeformGeometry};
use dyronet_nn::rep::RepConv;
use dyronet_nn::seeded::Seeded;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

const CPU: Device = Device::Cpu;

/// How many of the taps that offsets `off` (`[B, 2·kh·kw, Ho, Wo]`, float64 values) move sample
/// outside an `h × w` map (`y ≤ −1`, `y ≥ h`, `x ≤ −1` or `x ≥ w`), and how many taps there are.
fn taps_outside(
    off: &[f64],
    os: [usize; 4],
    kh: usize,
    kw: usize,
    h: usize,
    w: usize,
    g: DeformGeometry,
) -> (usize, usize) {
    let [b, _, ho, wo] = os;
    let (s, p, d) = (g.stride, g.padding, g.dilation);
    let mut outside = 0;
    for n in 0..b {
        for oy in 0..ho {
            for ox in 0..wo {
                for i in 0..kh {
                    for j in 0..kw {
                        let k = i * kw + j;
                        let dy = off[((n * 2 * kh * kw + 2 * k) * ho + oy) * wo + ox];
                        let dx = off[((n * 2 * kh * kw + 2 * k + 1) * ho + oy) * wo + ox];
                        let py = (oy as i64 * s - p + i as i64 * d) as f64 + dy;
                        let px = (ox as i64 * s - p + j as i64 * d) as f64 + dx;
                        if py <= -1.0 || px <= -1.0 || py >= h as f64 || px >= w as f64 {
                            outside += 1;
                        }
                    }
                }
            }
        }
    }
    (outside, b * ho * wo * kh * kw)
}

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    (a - b).abs().max().double_value(&[])
}

/// The DCNv1 rule written as loops (mmcv `deformable_im2col` / torchvision `bilinear_interpolate`):
/// tap (i, j) of output (h, w) samples `(h·s − pad + i·dil + Δy, w·s − pad + j·dil + Δx)`; zero if
/// y ≤ −1, y ≥ H, x ≤ −1 or x ≥ W; otherwise the in-map neighbours of the 4 are weighted.
fn reference(
    x: &[f64],
    xs: [usize; 4],
    off: &[f64],
    wt: &[f64],
    ws: [usize; 4],
    g: DeformGeometry,
) -> (Vec<f64>, [usize; 4]) {
    let [b, c, h, w] = xs;
    let [o, _, kh, kw] = ws;
    let (s, p, d) = (g.stride, g.padding, g.dilation);
    let ho = ((h as i64 + 2 * p - d * (kh as i64 - 1) - 1) / s + 1) as usize;
    let wo = ((w as i64 + 2 * p - d * (kw as i64 - 1) - 1) / s + 1) as usize;
    let at = |n: usize, ch: usize, y: i64, xx: i64| -> f64 {
        if y < 0 || xx < 0 || y >= h as i64 || xx >= w as i64 {
            0.0
        } else {
            x[((n * c + ch) * h + y as usize) * w + xx as usize]
        }
    };
    let mut out = vec![0.0; b * o * ho * wo];
    for n in 0..b {
        for oy in 0..ho {
            for ox in 0..wo {
                for i in 0..kh {
                    for j in 0..kw {
                        let k = i * kw + j;
                        let dy = off[((n * 2 * kh * kw + 2 * k) * ho + oy) * wo + ox];
                        let dx = off[((n * 2 * kh * kw + 2 * k + 1) * ho + oy) * wo + ox];
                        let py = (oy as i64 * s - p + i as i64 * d) as f64 + dy;
                        let px = (ox as i64 * s - p + j as i64 * d) as f64 + dx;
                        for ch in 0..c {
                            let v = if py <= -1.0 || px <= -1.0 || py >= h as f64 || px >= w as f64
                            {
                                0.0
                            } else {
                                let (y0, x0) = (py.floor() as i64, px.floor() as i64);
                                let (ly, lx) = (py - y0 as f64, px - x0 as f64);
                                (1.0 - ly) * (1.0 - lx) * at(n, ch, y0, x0)
                                    + (1.0 - ly) * lx * at(n, ch, y0, x0 + 1)
                                    + ly * (1.0 - lx) * at(n, ch, y0 + 1, x0)
                                    + ly * lx * at(n, ch, y0 + 1, x0 + 1)
                            };
                            for oc in 0..o {
                                out[((n * o + oc) * ho + oy) * wo + ox] +=
                                    wt[((oc * c + ch) * kh + i) * kw + j] * v;
                            }
                        }
                    }
                }
            }
        }
    }
    (out, [b, o, ho, wo])
}

fn vec_of(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(Kind::Double).flatten(0, -1)).expect("f64 data")
}

fn dims(t: &Tensor) -> [usize; 4] {
    let s = t.size();
    [s[0] as usize, s[1] as usize, s[2] as usize, s[3] as usize]
}

fn ref_tensor(x: &Tensor, off: &Tensor, w: &Tensor, g: DeformGeometry) -> Tensor {
    let (v, s) = reference(&vec_of(x), dims(x), &vec_of(off), &vec_of(w), dims(w), g);
    Tensor::from_slice(&v).reshape([s[0] as i64, s[1] as i64, s[2] as i64, s[3] as i64])
}

#[test]
fn zero_offsets_equal_plain_conv() {
    let mut rng = Seeded::new(1);
    let x = rng.randn(&[2, 5, 7, 9], Kind::Float);
    let w = rng.randn(&[4, 5, 3, 3], Kind::Float);
    let off = Tensor::zeros([2, 18, 7, 9], (Kind::Float, CPU));
    let y = deform_conv2d(&x, &off, &w, DeformGeometry::default());
    let want = x.conv2d(&w, None::<Tensor>, [1], [1], [1], 1);
    let e = max_abs(&y, &want);
    assert!(e < 1e-5, "max abs err {e}");
}

#[test]
fn zero_offsets_equal_plain_conv_strided_dilated() {
    let mut rng = Seeded::new(2);
    let g = DeformGeometry {
        stride: 2,
        padding: 2,
        dilation: 2,
    };
    let x = rng.randn(&[1, 3, 11, 8], Kind::Float);
    let w = rng.randn(&[2, 3, 3, 3], Kind::Float);
    let want = x.conv2d(&w, None::<Tensor>, [2], [2], [2], 1);
    let off = Tensor::zeros([1, 18, want.size()[2], want.size()[3]], (Kind::Float, CPU));
    let e = max_abs(&deform_conv2d(&x, &off, &w, g), &want);
    assert!(e < 1e-5, "max abs err {e}");
}

#[test]
fn integer_offsets_equal_shifted_conv() {
    let mut rng = Seeded::new(3);
    let (h, w) = (8i64, 10i64);
    let x = rng.randn(&[2, 4, h, w], Kind::Float);
    let wt = rng.randn(&[3, 4, 3, 3], Kind::Float);
    for (dy, dx) in [(1i64, 0i64), (0, -2), (-3, 2), (2, 5), (0, 0), (-9, 0)] {
        // Every tap moved by (dy, dx) = the conv of x'(y, x) = x(y + dy, x + dx), zero outside.
        let off = Tensor::zeros([2, 9, 2, h, w], (Kind::Float, CPU));
        let _ = off.select(2, 0).fill_(dy as f64);
        let _ = off.select(2, 1).fill_(dx as f64);
        let off = off.view([2, 18, h, w]);
        // out(y, x) = Σ W[i, j]·x(y − 1 + i + dy, x − 1 + j + dx), zero outside x: a valid conv of
        // x zero-padded by P, cropped at (P − 1 + dy, P − 1 + dx).
        let p = 12;
        let xp = x.constant_pad_nd([p, p, p, p]);
        let want = xp
            .conv2d(&wt, None::<Tensor>, [1], [0], [1], 1)
            .narrow(2, p - 1 + dy, h)
            .narrow(3, p - 1 + dx, w);
        let e = max_abs(
            &deform_conv2d(&x, &off, &wt, DeformGeometry::default()),
            &want,
        );
        assert!(e < 1e-4, "shift ({dy}, {dx}): max abs err {e}");
    }
}

#[test]
fn random_offsets_match_plain_loop_reference() {
    for (seed, xs, o, scale, g) in [
        (4, [2, 3, 6, 7], 4, 2.5, DeformGeometry::default()),
        (5, [1, 2, 5, 5], 3, 4.0, DeformGeometry::default()),
        (
            6,
            [1, 3, 9, 7],
            2,
            1.5,
            DeformGeometry {
                stride: 2,
                padding: 1,
                dilation: 1,
            },
        ),
        (7, [1, 1, 1, 4], 2, 0.7, DeformGeometry::default()),
    ] {
        let mut rng = Seeded::new(seed);
        let x = rng.randn(&xs, Kind::Float);
        let w = rng.randn(&[o, xs[1], 3, 3], Kind::Float);
        let ho = (xs[2] + 2 * g.padding - 2 - 1) / g.stride + 1;
        let wo = (xs[3] + 2 * g.padding - 2 - 1) / g.stride + 1;
        let off = rng.randn(&[xs[0], 18, ho, wo], Kind::Float) * scale;
        // The case exercises the zero-outside rule and the in-map bilinear rule.
        let (out, all) = taps_outside(
            &vec_of(&off),
            dims(&off),
            3,
            3,
            xs[2] as usize,
            xs[3] as usize,
            g,
        );
        assert!(
            0 < out && out < all,
            "seed {seed}: {out} of {all} taps outside the map"
        );
        let ours = deform_conv2d(&x, &off, &w, g);
        let want = ref_tensor(&x, &off, &w, g);
        let e = max_abs(&ours.to_kind(Kind::Double), &want);
        let mag = want.abs().max().double_value(&[]);
        assert!(
            e < 1e-5 * (1.0 + mag),
            "seed {seed}: max abs err {e} (max |out| {mag})"
        );
        // Float64 through the same libtorch path agrees to float64 precision.
        let e64 = max_abs(
            &deform_conv2d(
                &x.to_kind(Kind::Double),
                &off.to_kind(Kind::Double),
                &w.to_kind(Kind::Double),
                g,
            ),
            &want,
        );
        assert!(e64 < 1e-10 * (1.0 + mag), "seed {seed}: float64 err {e64}");
    }
}

#[test]
fn gradients_match_finite_differences() {
    let mut rng = Seeded::new(8);
    let x = rng
        .randn(&[1, 2, 4, 5], Kind::Double)
        .set_requires_grad(true);
    let w = rng
        .randn(&[2, 2, 3, 3], Kind::Double)
        .set_requires_grad(true);
    // Fractional offsets away from integer points (the bilinear kernel is not differentiable
    // there): N(0, 1.3²) draws with the fractional part squeezed into [0.1, 0.9), so every
    // sampling point (an integer grid position plus the offset) is ≥ 0.1 from a kink, far beyond
    // the finite-difference step. Some taps are outside the map.
    let off = rng
        .tensor(&[1, 18, 4, 5], Kind::Double, |r| {
            let v = r.normal() * 1.3;
            let fl = v.floor();
            fl + 0.1 + 0.8 * (v - fl)
        })
        .set_requires_grad(true);
    let ov = vec_of(&off);
    let min_frac = ov
        .iter()
        .map(|v| (v - v.round()).abs())
        .fold(f64::INFINITY, f64::min);
    assert!(
        min_frac >= 0.1 - 1e-12,
        "an offset is {min_frac} from an integer"
    );
    let (out, all) = taps_outside(&ov, dims(&off), 3, 3, 4, 5, DeformGeometry::default());
    assert!(0 < out && out < all, "{out} of {all} taps outside the map");
    let probe = rng.randn(&[1, 2, 4, 5], Kind::Double);
    let loss = |x: &Tensor, off: &Tensor, w: &Tensor| {
        (deform_conv2d(x, off, w, DeformGeometry::default()) * &probe).sum(Kind::Double)
    };
    let l = loss(&x, &off, &w);
    let grads = Tensor::run_backward(&[l], &[&x, &off, &w], false, false);
    let eps = 1e-6;
    for (which, (t, g)) in [&x, &off, &w].iter().zip(&grads).enumerate() {
        let n = t.numel() as i64;
        let flat = t.detach().flatten(0, -1);
        let mut worst: f64 = 0.0;
        for i in 0..n {
            let bump = |d: f64| {
                let v = flat.copy();
                let _ = v.get(i).f_add_scalar_(d).expect("add");
                v
            };
            let (plus, minus) = (bump(eps), bump(-eps));
            let f = |v: &Tensor| {
                let v = v.view(t.size().as_slice());
                let args: [Tensor; 3] = match which {
                    0 => [v, off.detach(), w.detach()],
                    1 => [x.detach(), v, w.detach()],
                    _ => [x.detach(), off.detach(), v],
                };
                loss(&args[0], &args[1], &args[2]).double_value(&[])
            };
            let fd = (f(&plus) - f(&minus)) / (2.0 * eps);
            let an = g.flatten(0, -1).double_value(&[i]);
            worst = worst.max((fd - an).abs() / (1.0 + fd.abs()));
        }
        assert!(
            worst < 1e-6,
            "tensor {which}: worst relative gradient error {worst}"
        );
    }
}

#[test]
fn deform_conv_pack_has_mmcv_keys_and_starts_as_a_plain_conv() {
    let vs = nn::VarStore::new(CPU);
    let dcn = DeformConv2d::new(&(vs.root() / "conv1"), 6, 4, 3, DeformGeometry::default());
    let mut keys: Vec<(String, Vec<i64>)> = vs
        .variables()
        .into_iter()
        .map(|(k, t)| (k, t.size()))
        .collect();
    keys.sort();
    assert_eq!(
        keys,
        vec![
            ("conv1.conv_offset.bias".to_string(), vec![18]),
            ("conv1.conv_offset.weight".to_string(), vec![18, 6, 3, 3]),
            ("conv1.weight".to_string(), vec![4, 6, 3, 3]),
        ]
    );
    let x = Seeded::new(10).randn(&[1, 6, 5, 6], Kind::Float);
    let want = x.conv2d(&dcn.weight, None::<Tensor>, [1], [1], [1], 1);
    let e = max_abs(&tch::no_grad(|| dcn.forward(&x)), &want);
    assert!(e < 1e-5, "{e}");
}

#[test]
fn repconv_fused_equals_two_branches() {
    let mut rng = Seeded::new(9);
    let vs = nn::VarStore::new(CPU);
    let mut rep = RepConv::new(&(vs.root() / "conv2"), 5, 7, 1);
    // Conv weights as PyTorch's default init draws them (uniform ±1/√fan_in), non-trivial BN
    // statistics and affine parameters; all from the local generator.
    tch::no_grad(|| {
        for cb in [&rep.rbr_dense, &rep.rbr_1x1] {
            let ws = cb.conv.ws.size();
            let bound = 1.0 / ((ws[1] * ws[2] * ws[3]) as f64).sqrt();
            let w = rng.tensor(&ws, Kind::Float, |r| (2.0 * r.uniform() - 1.0) * bound);
            cb.conv.ws.shallow_clone().copy_(&w);
            let bn = &cb.bn;
            let mut m = bn.running_mean.shallow_clone();
            m.copy_(&rng.randn(&[7], Kind::Float));
            let mut v = bn.running_var.shallow_clone();
            v.copy_(&(rng.rand(&[7], Kind::Float) + 0.2));
            let (Some(ws), Some(bs)) = (&bn.ws, &bn.bs) else {
                panic!("BN without affine parameters");
            };
            ws.shallow_clone().copy_(&rng.randn(&[7], Kind::Float));
            bs.shallow_clone().copy_(&rng.randn(&[7], Kind::Float));
        }
    });
    let x = rng.randn(&[2, 5, 6, 9], Kind::Float);
    let two = tch::no_grad(|| rep.forward_t(&x, false));
    rep.fuse();
    assert!(rep.is_fused());
    let one = tch::no_grad(|| rep.forward_t(&x, false));
    let e = max_abs(&one, &two);
    assert!(e < 1e-4, "fused vs two-branch: {e}");
    // The fused kernel is really one 3×3 conv with bias.
    let (w, b) = rep.equivalent_kernel_bias();
    assert_eq!(w.size(), [7, 5, 3, 3]);
    assert_eq!(b.size(), [7]);
    let direct = x.conv2d(&w, Some(&b), [1], [1], [1], 1).silu();
    assert!(max_abs(&direct, &two) < 1e-4);
    rep.unfuse();
    let back = tch::no_grad(|| rep.forward_t(&x, false));
    assert!(back.equal(&two));
}
