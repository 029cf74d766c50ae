//! YOLOX building blocks (SPEC §3.1).

use tch::nn::{self, ModuleT};
use tch::{Kind, Tensor};

use crate::conv::{Conv2d, ConvSpec};
use crate::precision::{cast_to, Fuse, FuseSpec};

/// BatchNorm settings of every upstream model.
pub fn bn_config() -> nn::BatchNormConfig {
    nn::BatchNormConfig {
        eps: 1e-3,
        momentum: 0.03,
        ..Default::default()
    }
}

/// An eval-mode BatchNorm as the per-channel affine map `y ↦ y·scale + shift`:
/// `scale = γ/√(var + eps)`, `shift = β − mean·scale` (γ = 1, β = 0 without affine parameters).
/// `eps` must be the one the layer was built with (tch does not expose it).
pub fn bn_scale_shift(bn: &nn::BatchNorm, eps: f64) -> (Tensor, Tensor) {
    tch::no_grad(|| {
        let std = (&bn.running_var + eps).sqrt();
        let scale = match &bn.ws {
            Some(g) => g / &std,
            None => std.reciprocal(),
        };
        let shift = match &bn.bs {
            Some(b) => b - &bn.running_mean * &scale,
            None => -(&bn.running_mean * &scale),
        };
        (scale.detach(), shift.detach())
    })
}

/// Conv2d(k, stride, padding (k−1)/2, no bias) → BN → SiLU. Keys `conv.weight`, `bn.*`.
///
/// [`Fuse::fuse`] folds the BN into the conv (inference only).
#[derive(Debug)]
pub struct BaseConv {
    pub conv: Conv2d,
    bn: nn::BatchNorm,
    /// The BN's eps (what folding needs).
    eps: f64,
}

impl BaseConv {
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64) -> Self {
        Self::grouped(p, c_in, c_out, k, stride, 1)
    }

    /// With `groups` convolution groups (`groups = c_in` is the depthwise conv of [`DwConv`]).
    pub fn grouped(p: &nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64, groups: i64) -> Self {
        Self {
            conv: Conv2d::new(
                &(p / "conv"),
                ConvSpec::same(c_in, c_out, k, stride).with_groups(groups),
            ),
            bn: nn::batch_norm2d(p / "bn", c_out, bn_config()),
            eps: bn_config().eps,
        }
    }

    /// The BN layer (its running statistics and affine parameters).
    pub fn bn(&self) -> &nn::BatchNorm {
        &self.bn
    }

    /// The dtype the forward computes in.
    pub fn kind(&self) -> Kind {
        self.conv.kind()
    }

    pub fn is_fused(&self) -> bool {
        self.conv.is_fused()
    }

    /// # Shapes
    /// `[B, c_in, H, W]` → `[B, c_out, ⌈H/s⌉, ⌈W/s⌉]`.
    ///
    /// # Panics
    /// A fused block in training mode (the folded form has no BN to train): a caller's bug.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        if self.conv.is_fused() {
            assert!(
                !train,
                "BaseConv: a BatchNorm-folded conv is for inference only"
            );
            return self.conv.forward(x).silu();
        }
        self.bn.forward_t(&x.apply(&self.conv), train).silu()
    }
}

impl Fuse for BaseConv {
    /// `conv(x)·scale + shift` as one conv (eval-mode statistics, the layer's eps).
    fn fuse(&mut self, kind: FuseSpec) {
        let (scale, shift) = bn_scale_shift(&self.bn, self.eps);
        self.conv.fuse_with(Some((&scale, &shift)), kind);
    }
}

/// Depthwise-separable conv of YOLOX-Nano: `dconv` = BaseConv(c_in → c_in, k, stride, groups =
/// c_in), then `pconv` = BaseConv(c_in → c_out, 1). Keys `dconv.*`, `pconv.*`.
#[derive(Debug)]
pub struct DwConv {
    dconv: BaseConv,
    pconv: BaseConv,
}

impl DwConv {
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64) -> Self {
        Self {
            dconv: BaseConv::grouped(&(p / "dconv"), c_in, c_in, k, stride, c_in),
            pconv: BaseConv::new(&(p / "pconv"), c_in, c_out, 1, 1),
        }
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        self.pconv.forward_t(&self.dconv.forward_t(x, train), train)
    }
}

impl Fuse for DwConv {
    fn fuse(&mut self, kind: FuseSpec) {
        self.dconv.fuse(kind);
        self.pconv.fuse(kind);
    }
}

/// YOLOX's `Conv = DWConv if depthwise else BaseConv`: the k×k convs of the depthwise presets.
// Built once per model; the size of a module value does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Conv {
    Base(BaseConv),
    Dw(DwConv),
}

impl Conv {
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64, depthwise: bool) -> Self {
        if depthwise {
            Self::Dw(DwConv::new(p, c_in, c_out, k, stride))
        } else {
            Self::Base(BaseConv::new(p, c_in, c_out, k, stride))
        }
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        match self {
            Self::Base(c) => c.forward_t(x, train),
            Self::Dw(c) => c.forward_t(x, train),
        }
    }
}

impl Fuse for Conv {
    fn fuse(&mut self, kind: FuseSpec) {
        match self {
            Self::Base(c) => c.fuse(kind),
            Self::Dw(c) => c.fuse(kind),
        }
    }
}

/// Space-to-depth: sub-images TL, BL, TR, BR concatenated on channels, then a 3×3 BaseConv
/// (keys `conv.*`).
#[derive(Debug)]
pub struct Focus {
    conv: BaseConv,
}

impl Focus {
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, k: i64) -> Self {
        Self {
            conv: BaseConv::new(&(p / "conv"), 4 * c_in, c_out, k, 1),
        }
    }

    /// The dtype the stem (and so the model) computes in.
    pub fn kind(&self) -> Kind {
        self.conv.kind()
    }

    /// # Shapes
    /// `[B, C, H, W]` → `[B, c_out, H/2, W/2]`. The input is cast to the conv's dtype: the
    /// stem is every model's entry, so a model in reduced precision takes float32 frames.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let x = cast_to(x, self.conv.kind());
        let tl = x.slice(2, 0, None, 2).slice(3, 0, None, 2);
        let bl = x.slice(2, 1, None, 2).slice(3, 0, None, 2);
        let tr = x.slice(2, 0, None, 2).slice(3, 1, None, 2);
        let br = x.slice(2, 1, None, 2).slice(3, 1, None, 2);
        self.conv
            .forward_t(&Tensor::cat(&[tl, bl, tr, br], 1), train)
    }
}

impl Fuse for Focus {
    fn fuse(&mut self, kind: FuseSpec) {
        self.conv.fuse(kind);
    }
}

/// `conv2(conv1(x))` (+ x when `shortcut` and the channels agree). Keys `conv1.*`, `conv2.*`.
#[derive(Debug)]
pub struct Bottleneck {
    conv1: BaseConv,
    conv2: Conv,
    residual: bool,
}

impl Bottleneck {
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, shortcut: bool, expansion: f64) -> Self {
        Self::with_depthwise(p, c_in, c_out, shortcut, expansion, false)
    }

    /// `conv2` depthwise-separable when `depthwise` (YOLOX-Nano).
    pub fn with_depthwise(
        p: &nn::Path,
        c_in: i64,
        c_out: i64,
        shortcut: bool,
        expansion: f64,
        depthwise: bool,
    ) -> Self {
        let h = (c_out as f64 * expansion) as i64;
        Self {
            conv1: BaseConv::new(&(p / "conv1"), c_in, h, 1, 1),
            conv2: Conv::new(&(p / "conv2"), h, c_out, 3, 1, depthwise),
            residual: shortcut && c_in == c_out,
        }
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let y = self.conv2.forward_t(&self.conv1.forward_t(x, train), train);
        if self.residual {
            y + x
        } else {
            y
        }
    }
}

impl Fuse for Bottleneck {
    fn fuse(&mut self, kind: FuseSpec) {
        self.conv1.fuse(kind);
        self.conv2.fuse(kind);
    }
}

/// `conv3(cat[m(conv1(x)), conv2(x)])` with `n` bottlenecks `m.0..m.{n-1}`.
#[derive(Debug)]
pub struct CspLayer {
    conv1: BaseConv,
    conv2: BaseConv,
    conv3: BaseConv,
    m: Vec<Bottleneck>,
}

impl CspLayer {
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, n: usize, shortcut: bool) -> Self {
        Self::with_depthwise(p, c_in, c_out, n, shortcut, false)
    }

    /// Bottlenecks with depthwise-separable 3×3 convs when `depthwise` (YOLOX-Nano).
    pub fn with_depthwise(
        p: &nn::Path,
        c_in: i64,
        c_out: i64,
        n: usize,
        shortcut: bool,
        depthwise: bool,
    ) -> Self {
        let h = (c_out as f64 * 0.5) as i64;
        let mp = p / "m";
        Self {
            conv1: BaseConv::new(&(p / "conv1"), c_in, h, 1, 1),
            conv2: BaseConv::new(&(p / "conv2"), c_in, h, 1, 1),
            conv3: BaseConv::new(&(p / "conv3"), 2 * h, c_out, 1, 1),
            m: (0..n)
                .map(|i| Bottleneck::with_depthwise(&(&mp / i), h, h, shortcut, 1.0, depthwise))
                .collect(),
        }
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let mut a = self.conv1.forward_t(x, train);
        for b in &self.m {
            a = b.forward_t(&a, train);
        }
        let b = self.conv2.forward_t(x, train);
        self.conv3.forward_t(&Tensor::cat(&[a, b], 1), train)
    }
}

impl Fuse for CspLayer {
    fn fuse(&mut self, kind: FuseSpec) {
        self.conv1.fuse(kind);
        self.conv2.fuse(kind);
        self.conv3.fuse(kind);
        self.m.fuse(kind);
    }
}

/// `conv2(cat[x, maxpool5(x), maxpool9(x), maxpool13(x)])` with `x = conv1(input)`.
#[derive(Debug)]
pub struct SppBottleneck {
    conv1: BaseConv,
    conv2: BaseConv,
}

impl SppBottleneck {
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64) -> Self {
        let h = c_in / 2;
        Self {
            conv1: BaseConv::new(&(p / "conv1"), c_in, h, 1, 1),
            conv2: BaseConv::new(&(p / "conv2"), h * 4, c_out, 1, 1),
        }
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let x = self.conv1.forward_t(x, train);
        // maxpool9 = maxpool5∘maxpool5 and maxpool13 = maxpool5∘maxpool5∘maxpool5 exactly (stride 1,
        // −∞ padding: the nested windows cover the same valid pixels), at under half the cost.
        let pool5 = |t: &Tensor| t.max_pool2d([5, 5], [1, 1], [2, 2], [1, 1], false);
        let p5 = pool5(&x);
        let p9 = pool5(&p5);
        let p13 = pool5(&p9);
        let parts = [x, p5, p9, p13];
        self.conv2.forward_t(&Tensor::cat(&parts, 1), train)
    }
}

impl Fuse for SppBottleneck {
    fn fuse(&mut self, kind: FuseSpec) {
        self.conv1.fuse(kind);
        self.conv2.fuse(kind);
    }
}

/// PyTorch's `F.interpolate(x, size=(h, w), mode="nearest")` (legacy nearest: src = ⌊dst·in/out⌋
/// with a float32 scale), exactly: libtorch's own kernel with the output size given.
pub fn upsample_nearest_to(x: &Tensor, h: i64, w: i64) -> Tensor {
    x.upsample_nearest2d([h, w], None, None)
}
