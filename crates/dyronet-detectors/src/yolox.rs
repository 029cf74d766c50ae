//! YOLOX 0.3.0: CSPDarknet (SPEC §3.2), YOLOPAFPN (§3.3) and the head (§3.5).

use dyronet_nn::blocks::{upsample_nearest_to, BaseConv, Conv, CspLayer, Focus, SppBottleneck};
use dyronet_nn::conv::{Conv2d, ConvSpec};
use dyronet_nn::precision::{widen, Fuse, FuseSpec};
use tch::nn;
use tch::{Kind, Tensor};

use crate::Scale;

/// The three CSPDarknet outputs used downstream: dark3, dark4, dark5 (strides 8, 16, 32).
#[derive(Debug)]
pub struct CspDarknet {
    stem: Focus,
    dark2: (Conv, CspLayer),
    dark3: (Conv, CspLayer),
    dark4: (Conv, CspLayer),
    dark5: (Conv, SppBottleneck, CspLayer),
}

impl CspDarknet {
    pub fn new(p: &nn::Path, s: Scale) -> Self {
        let b = s.base();
        let n1 = s.n1();
        let dw = s.depthwise;
        let stage = |name: &str, cin: i64, cout: i64, n: usize| {
            let q = p / name;
            (
                Conv::new(&(&q / 0), cin, cout, 3, 2, dw),
                CspLayer::with_depthwise(&(&q / 1), cout, cout, n, true, dw),
            )
        };
        let d5 = p / "dark5";
        Self {
            stem: Focus::new(&(p / "stem"), 3, b, 3),
            dark2: stage("dark2", b, 2 * b, n1),
            dark3: stage("dark3", 2 * b, 4 * b, 3 * n1),
            dark4: stage("dark4", 4 * b, 8 * b, 3 * n1),
            dark5: (
                Conv::new(&(&d5 / 0), 8 * b, 16 * b, 3, 2, dw),
                SppBottleneck::new(&(&d5 / 1), 16 * b, 16 * b),
                CspLayer::with_depthwise(&(&d5 / 2), 16 * b, 16 * b, n1, false, dw),
            ),
        }
    }

    /// The dtype the backbone computes in (float32 until [`Fuse::fuse`] casts it).
    pub fn kind(&self) -> Kind {
        self.stem.kind()
    }

    /// # Shapes
    /// `[B, 3, H, W]` → (dark3 `[B, 4b, H/8, W/8]`, dark4 `[B, 8b, H/16, W/16]`, dark5 `[B, 16b, H/32, W/32]`).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> [Tensor; 3] {
        let x = self.stem.forward_t(x, train);
        let x = self
            .dark2
            .1
            .forward_t(&self.dark2.0.forward_t(&x, train), train);
        let d3 = self
            .dark3
            .1
            .forward_t(&self.dark3.0.forward_t(&x, train), train);
        let d4 = self
            .dark4
            .1
            .forward_t(&self.dark4.0.forward_t(&d3, train), train);
        let x = self.dark5.0.forward_t(&d4, train);
        let x = self.dark5.1.forward_t(&x, train);
        let d5 = self.dark5.2.forward_t(&x, train);
        [d3, d4, d5]
    }
}

impl Fuse for CspDarknet {
    fn fuse(&mut self, kind: FuseSpec) {
        self.stem.fuse(kind);
        for (c, csp) in [&mut self.dark2, &mut self.dark3, &mut self.dark4] {
            c.fuse(kind);
            csp.fuse(kind);
        }
        self.dark5.0.fuse(kind);
        self.dark5.1.fuse(kind);
        self.dark5.2.fuse(kind);
    }
}

/// The eight YOLOPAFPN modules (without the backbone).
#[derive(Debug)]
pub struct Pafpn {
    lateral_conv0: BaseConv,
    c3_p4: CspLayer,
    reduce_conv1: BaseConv,
    c3_p3: CspLayer,
    bu_conv2: Conv,
    c3_n3: CspLayer,
    bu_conv1: Conv,
    c3_n4: CspLayer,
}

impl Pafpn {
    /// `p` is the module that holds the PAFPN attributes (upstream: `backbone`).
    pub fn new(p: &nn::Path, s: Scale) -> Self {
        let (c0, c1, c2) = (s.ch(256.0), s.ch(512.0), s.ch(1024.0));
        let n = s.n_fpn();
        let dw = s.depthwise;
        let csp =
            |name: &str, cin, cout| CspLayer::with_depthwise(&(p / name), cin, cout, n, false, dw);
        Self {
            lateral_conv0: BaseConv::new(&(p / "lateral_conv0"), c2, c1, 1, 1),
            c3_p4: csp("C3_p4", 2 * c1, c1),
            reduce_conv1: BaseConv::new(&(p / "reduce_conv1"), c1, c0, 1, 1),
            c3_p3: csp("C3_p3", 2 * c0, c0),
            bu_conv2: Conv::new(&(p / "bu_conv2"), c0, c0, 3, 2, dw),
            c3_n3: csp("C3_n3", 2 * c0, c1),
            bu_conv1: Conv::new(&(p / "bu_conv1"), c1, c1, 3, 2, dw),
            c3_n4: csp("C3_n4", 2 * c1, c2),
        }
    }

    /// # Shapes
    /// (dark3, dark4, dark5) → (pan_out2 `[B, C0, H/8, W/8]`, pan_out1 `[B, C1, ..16]`, pan_out0 `[B, C2, ..32]`).
    pub fn forward_t(&self, feats: &[Tensor; 3], train: bool) -> [Tensor; 3] {
        let [x2, x1, x0] = feats;
        let size = |t: &Tensor| {
            let s = t.size();
            (s[2], s[3])
        };
        let fpn_out0 = self.lateral_conv0.forward_t(x0, train);
        let (h1, w1) = size(x1);
        let f = Tensor::cat(
            &[upsample_nearest_to(&fpn_out0, h1, w1), x1.shallow_clone()],
            1,
        );
        let f = self.c3_p4.forward_t(&f, train);
        let fpn_out1 = self.reduce_conv1.forward_t(&f, train);
        let (h2, w2) = size(x2);
        let f = Tensor::cat(
            &[upsample_nearest_to(&fpn_out1, h2, w2), x2.shallow_clone()],
            1,
        );
        let pan_out2 = self.c3_p3.forward_t(&f, train);
        let p = Tensor::cat(&[self.bu_conv2.forward_t(&pan_out2, train), fpn_out1], 1);
        let pan_out1 = self.c3_n3.forward_t(&p, train);
        let p = Tensor::cat(&[self.bu_conv1.forward_t(&pan_out1, train), fpn_out0], 1);
        let pan_out0 = self.c3_n4.forward_t(&p, train);
        [pan_out2, pan_out1, pan_out0]
    }
}

impl Fuse for Pafpn {
    fn fuse(&mut self, kind: FuseSpec) {
        self.lateral_conv0.fuse(kind);
        self.c3_p4.fuse(kind);
        self.reduce_conv1.fuse(kind);
        self.c3_p3.fuse(kind);
        self.bu_conv2.fuse(kind);
        self.c3_n3.fuse(kind);
        self.bu_conv1.fuse(kind);
        self.c3_n4.fuse(kind);
    }
}

/// Raw 1×1 prediction outputs of one level.
#[derive(Debug)]
pub struct LevelRaw {
    /// `[B, 4, h, w]`
    pub reg: Tensor,
    /// `[B, 1, h, w]`
    pub obj: Tensor,
    /// `[B, C, h, w]`
    pub cls: Tensor,
}

/// YOLOX / TAL / PIPE head (identical modules and keys).
#[derive(Debug)]
pub struct Head {
    stems: Vec<BaseConv>,
    cls_convs: Vec<[Conv; 2]>,
    reg_convs: Vec<[Conv; 2]>,
    cls_preds: Vec<Conv2d>,
    reg_preds: Vec<Conv2d>,
    obj_preds: Vec<Conv2d>,
    pub num_classes: i64,
    pub strides: [i64; 3],
}

impl Head {
    pub fn new(p: &nn::Path, s: Scale, num_classes: i64) -> Self {
        let ch = s.ch(256.0);
        let c_in = [s.ch(256.0), s.ch(512.0), s.ch(1024.0)];
        let conv1 = |q: nn::Path, cin, cout| {
            Conv2d::new(&q, ConvSpec::same(cin, cout, 1, 1).with_bias(true))
        };
        let two = |q: nn::Path| {
            [
                Conv::new(&(&q / 0), ch, ch, 3, 1, s.depthwise),
                Conv::new(&(&q / 1), ch, ch, 3, 1, s.depthwise),
            ]
        };
        Self {
            stems: (0..3)
                .map(|k| BaseConv::new(&(p / "stems" / k), c_in[k], ch, 1, 1))
                .collect(),
            cls_convs: (0..3).map(|k| two(p / "cls_convs" / k)).collect(),
            reg_convs: (0..3).map(|k| two(p / "reg_convs" / k)).collect(),
            cls_preds: (0..3)
                .map(|k| conv1(p / "cls_preds" / k, ch, num_classes))
                .collect(),
            reg_preds: (0..3).map(|k| conv1(p / "reg_preds" / k, ch, 4)).collect(),
            obj_preds: (0..3).map(|k| conv1(p / "obj_preds" / k, ch, 1)).collect(),
            num_classes,
            strides: [8, 16, 32],
        }
    }

    /// The raw outputs per level (before sigmoid / exp), always float32 (a reduced-precision
    /// model's outputs are cast back here, so decoding and NMS run in float32). obj is predicted
    /// from the reg feature.
    pub fn forward_raw(&self, feats: &[Tensor; 3], train: bool) -> Vec<LevelRaw> {
        (0..3)
            .map(|k| {
                let x = self.stems[k].forward_t(&feats[k], train);
                let c = self.cls_convs[k][1]
                    .forward_t(&self.cls_convs[k][0].forward_t(&x, train), train);
                let r = self.reg_convs[k][1]
                    .forward_t(&self.reg_convs[k][0].forward_t(&x, train), train);
                LevelRaw {
                    reg: widen(self.reg_preds[k].forward(&r)),
                    obj: widen(self.obj_preds[k].forward(&r)),
                    cls: widen(self.cls_preds[k].forward(&c)),
                }
            })
            .collect()
    }
}

impl Fuse for Head {
    fn fuse(&mut self, kind: FuseSpec) {
        self.stems.fuse(kind);
        self.cls_convs.fuse(kind);
        self.reg_convs.fuse(kind);
        self.cls_preds.fuse(kind);
        self.reg_preds.fuse(kind);
        self.obj_preds.fuse(kind);
    }
}

impl Head {
    /// Raw outputs, the undecoded `[B, A, 5 + C]` tensor and the decoded one.
    pub fn forward_all(&self, feats: &[Tensor; 3], train: bool) -> (Vec<LevelRaw>, Tensor, Tensor) {
        let raw = self.forward_raw(feats, train);
        let und = undecoded(&raw);
        let hw: Vec<(i64, i64)> = raw
            .iter()
            .map(|l| (l.reg.size()[2], l.reg.size()[3]))
            .collect();
        let decoded = decode(&und, &hw, &self.strides);
        (raw, und, decoded)
    }
}

/// `[B, A, 5 + C]` with channels [reg 4, sigmoid obj, sigmoid cls], levels concatenated in stride
/// order and each flattened row-major over (y, x): YOLOX `decode_in_inference = False`.
pub fn undecoded(raw: &[LevelRaw]) -> Tensor {
    let per: Vec<Tensor> = raw
        .iter()
        .map(|l| {
            let t = Tensor::cat(
                &[l.reg.shallow_clone(), l.obj.sigmoid(), l.cls.sigmoid()],
                1,
            );
            let s = t.size();
            t.reshape([s[0], s[1], s[2] * s[3]]).permute([0, 2, 1])
        })
        .collect();
    Tensor::cat(&per, 1)
}

/// Decode `undecoded` outputs: cx = (x + gx)·s, cy = (y + gy)·s, w = exp(w)·s, h = exp(h)·s.
/// `hw` are the level sizes in stride order.
pub fn decode(undecoded: &Tensor, hw: &[(i64, i64)], strides: &[i64]) -> Tensor {
    let (grid, stride) = grid_and_stride(hw, strides, undecoded.device());
    let xy = (undecoded.narrow(2, 0, 2) + grid) * &stride;
    let wh = undecoded.narrow(2, 2, 2).exp() * &stride;
    let rest = undecoded.narrow(2, 4, undecoded.size()[2] - 4);
    Tensor::cat(&[xy, wh, rest], 2)
}

/// The `(h, w)` of each level's raw head output.
pub fn level_hw(raw: &[LevelRaw]) -> Vec<(i64, i64)> {
    raw.iter()
        .map(|l| {
            let s = l.reg.size();
            (s[2], s[3])
        })
        .collect()
}

/// The anchor grid `[1, A, 2]` (x, y cell indices) and stride `[1, A, 1]` of levels `hw`.
fn grid_and_stride(hw: &[(i64, i64)], strides: &[i64], device: tch::Device) -> (Tensor, Tensor) {
    let mut grids = Vec::new();
    let mut ss = Vec::new();
    for (&(h, w), &s) in hw.iter().zip(strides) {
        let ys = Tensor::arange(h, (Kind::Float, device));
        let xs = Tensor::arange(w, (Kind::Float, device));
        let gy = ys.unsqueeze(1).expand([h, w], false);
        let gx = xs.unsqueeze(0).expand([h, w], false);
        grids.push(Tensor::stack(&[gx, gy], 2).reshape([h * w, 2]));
        ss.push(Tensor::full([h * w, 1], s as f64, (Kind::Float, device)));
    }
    (
        Tensor::cat(&grids, 0).unsqueeze(0),
        Tensor::cat(&ss, 0).unsqueeze(0),
    )
}

/// How far a decoded tensor `[B, A, 5 + C]` may lie from `reference` when every undecoded value
/// may be off by `atol + rtol·|raw|`: that bound carried through [`decode`]. The centre is
/// `(raw + grid)·stride`, so it may be off by `stride·(atol + rtol·|raw|)`; the size is
/// `exp(raw)·stride`, so it may be off by `size·(exp(atol + rtol·|raw|) − 1)` (a float32 rounding
/// of the logit becomes a relative error of the box size). The raw values are recovered from
/// `reference`. Objectness and class channels keep `atol + rtol·|value|` (decode leaves logits
/// alone, and a sigmoid only shrinks differences). No element's tolerance is below
/// `atol + rtol·|value|`.
pub fn decoded_tolerance(
    reference: &Tensor,
    hw: &[(i64, i64)],
    strides: &[i64],
    atol: f64,
    rtol: f64,
) -> Tensor {
    let r = reference.to_kind(Kind::Float);
    let (grid, stride) = grid_and_stride(hw, strides, r.device());
    let plain = r.abs() * rtol + atol;
    let raw_xy = r.narrow(2, 0, 2) / &stride - grid;
    let tol_xy = (raw_xy.abs() * rtol + atol) * &stride;
    let wh = r.narrow(2, 2, 2);
    let raw_wh = (&wh / &stride).clamp_min(1e-30).log();
    let tol_wh = wh.abs() * ((raw_wh.abs() * rtol + atol).exp() - 1.0);
    let rest = plain.narrow(2, 4, r.size()[2] - 4);
    Tensor::cat(&[tol_xy, tol_wh, rest], 2).maximum(&plain)
}

/// Plain YOLOX (`YOLOX:yolox/models/yolox.py`): `backbone` = YOLOPAFPN (holding `backbone` =
/// CSPDarknet and the PAFPN modules), `head` = YOLOXHead.
#[derive(Debug)]
pub struct Yolox {
    pub darknet: CspDarknet,
    pub pafpn: Pafpn,
    pub head: Head,
}

/// Every intermediate of one forward pass (what the fixtures store).
#[derive(Debug)]
pub struct YoloxOutputs {
    pub darknet: [Tensor; 3],
    pub pan: [Tensor; 3],
    pub raw: Vec<LevelRaw>,
    pub undecoded: Tensor,
    pub decoded: Tensor,
}

impl Fuse for Yolox {
    fn fuse(&mut self, kind: FuseSpec) {
        self.darknet.fuse(kind);
        self.pafpn.fuse(kind);
        self.head.fuse(kind);
    }
}

impl Yolox {
    pub fn new(root: &nn::Path, s: Scale, num_classes: i64) -> Self {
        let b = root / "backbone";
        Self {
            darknet: CspDarknet::new(&(&b / "backbone"), s),
            pafpn: Pafpn::new(&b, s),
            head: Head::new(&(root / "head"), s, num_classes),
        }
    }

    /// # Shapes
    /// `[B, 3, H, W]` float BGR 0..255 → every intermediate; `decoded` is `[B, A, 5 + C]`.
    pub fn forward_all(&self, x: &Tensor, train: bool) -> YoloxOutputs {
        let darknet = self.darknet.forward_t(x, train);
        let pan = self.pafpn.forward_t(&darknet, train);
        let (raw, und, decoded) = self.head.forward_all(&pan, train);
        YoloxOutputs {
            darknet,
            pan,
            raw,
            undecoded: und,
            decoded,
        }
    }
}

#[cfg(test)]
mod tolerance_tests {
    use super::*;

    /// A perturbation of the undecoded values inside the raw tolerance stays inside the decoded
    /// tolerance; three times the raw tolerance does not.
    #[test]
    fn decoded_tolerance_carries_the_raw_bound() {
        let hw = [(2i64, 3i64), (1, 2)];
        let strides = [8i64, 16];
        let (atol, rtol) = (1e-3, 1e-4);
        // Deterministic values in [-2, 2] for the 8 anchors × (4 box + obj + 1 class).
        let raw = ((Tensor::arange(48, (Kind::Float, tch::Device::Cpu)) * 0.37).sin() * 2.0)
            .reshape([1, 8, 6]);
        let reference = decode(&raw, &hw, &strides);
        let tol = decoded_tolerance(&reference, &hw, &strides, atol, rtol);
        let bound = raw.abs() * rtol + atol;
        let inside = decode(&(&raw + &bound * 0.9), &hw, &strides);
        let d = (&inside - &reference).abs();
        assert!(bool::try_from(d.le_tensor(&tol).all()).expect("bool"));
        let outside = decode(&(&raw + &bound * 3.0), &hw, &strides);
        let d = (&outside - &reference).abs();
        // Every box channel (centre and size) is pushed out of tolerance.
        let box_out = d.narrow(2, 0, 4).gt_tensor(&tol.narrow(2, 0, 4));
        assert!(bool::try_from(box_out.all()).expect("bool"));
        // A large box's size may be off by far more than 1e-3 + 1e-4·size, a small centre's by
        // more than 1e-3.
        let plain = reference.abs() * rtol + atol;
        assert!(bool::try_from(tol.gt_tensor(&plain).any()).expect("bool"));
    }
}
