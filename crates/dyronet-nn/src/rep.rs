//! DAMO-YOLO blocks (`damo_yolo/base_models/core/ops.py`; SPEC §3.8): `ConvBNAct` and the
//! re-parameterisable `RepConv`.

use tch::nn::{self, ModuleT};
use tch::{Kind, Tensor};

use crate::blocks::{bn_config, bn_scale_shift, BaseConv};
use crate::conv::{Conv2d, ConvSpec};
use crate::precision::{Fuse, FuseSpec};

/// DAMO-YOLO `ConvBNAct(c_in, c_out, k, stride)` with SiLU: the same module and keys as YOLOX's
/// [`BaseConv`] (conv without bias, padding (k−1)/2, BN eps 1e-3, SiLU).
pub type ConvBnAct = BaseConv;

/// Conv2d (no bias) → BN, no activation (`conv_bn` upstream). Keys `conv.weight`, `bn.*`.
#[derive(Debug)]
pub struct ConvBn {
    pub conv: Conv2d,
    pub bn: nn::BatchNorm,
    /// The BN's eps (what folding needs).
    eps: f64,
}

impl ConvBn {
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64, padding: i64) -> Self {
        Self {
            conv: Conv2d::new(
                &(p / "conv"),
                ConvSpec::same(c_in, c_out, k, stride).with_padding(padding),
            ),
            bn: nn::batch_norm2d(p / "bn", c_out, bn_config()),
            eps: bn_config().eps,
        }
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        self.bn.forward_t(&x.apply(&self.conv), train)
    }

    /// The eval-mode BN folded into the conv: `W·γ/σ` and `β − μ·γ/σ` with `σ = √(var + eps)`.
    pub fn folded(&self) -> (Tensor, Tensor) {
        let (scale, shift) = bn_scale_shift(&self.bn, self.eps);
        let w = self.conv.effective_weight() * scale.view([-1, 1, 1, 1]);
        (w, shift)
    }
}

/// `RepConv(c_in, c_out, 3, stride)`: `SiLU(BN(conv3×3(x)) + BN(conv1×1(x)))` (no identity branch,
/// no conv biases). Keys `rbr_dense.{conv.weight, bn.*}` and `rbr_1x1.{conv.weight, bn.*}`.
///
/// [`RepConv::fuse`] re-parameterises it for inference into one 3×3 conv with bias:
/// `W = W3·γ3/σ3 + pad(W1·γ1/σ1)`, `b = β3 − μ3·γ3/σ3 + β1 − μ1·γ1/σ1`.
#[derive(Debug)]
pub struct RepConv {
    pub rbr_dense: ConvBn,
    pub rbr_1x1: ConvBn,
    stride: i64,
    fused: Option<(Tensor, Tensor)>,
}

impl RepConv {
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, stride: i64) -> Self {
        Self {
            rbr_dense: ConvBn::new(&(p / "rbr_dense"), c_in, c_out, 3, stride, 1),
            rbr_1x1: ConvBn::new(&(p / "rbr_1x1"), c_in, c_out, 1, stride, 0),
            stride,
            fused: None,
        }
    }

    /// The equivalent 3×3 kernel `[c_out, c_in, 3, 3]` and bias `[c_out]` of the eval-mode block.
    pub fn equivalent_kernel_bias(&self) -> (Tensor, Tensor) {
        tch::no_grad(|| {
            let (w3, b3) = self.rbr_dense.folded();
            let (w1, b1) = self.rbr_1x1.folded();
            (w3 + w1.constant_pad_nd([1, 1, 1, 1]), b3 + b1)
        })
    }

    /// Switch to the fused single conv (inference only: the fused weights are a snapshot of the
    /// current parameters and BN statistics; call again after changing them).
    pub fn fuse(&mut self) {
        self.fused = Some(self.equivalent_kernel_bias());
    }

    /// Back to the two-branch form.
    pub fn unfuse(&mut self) {
        self.fused = None;
    }

    pub fn is_fused(&self) -> bool {
        self.fused.is_some()
    }

    /// The dtype the forward computes in.
    pub fn kind(&self) -> Kind {
        self.fused
            .as_ref()
            .map_or_else(|| self.rbr_dense.conv.kind(), |(w, _)| w.kind())
    }

    /// # Shapes
    /// `[B, c_in, H, W]` → `[B, c_out, ⌈H/s⌉, ⌈W/s⌉]`. A fused block in training mode is an error
    /// of the caller (the fused form has no BN to train) and panics.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        match &self.fused {
            Some((w, b)) => {
                assert!(!train, "RepConv: fused blocks are for inference only");
                x.conv2d(w, Some(b), [self.stride], [1], [1], 1).silu()
            }
            None => (self.rbr_dense.forward_t(x, train) + self.rbr_1x1.forward_t(x, train)).silu(),
        }
    }
}

impl Fuse for RepConv {
    /// [`RepConv::fuse`], the kernel and bias held in `kind`.
    fn fuse(&mut self, kind: FuseSpec) {
        let (w, b) = self.equivalent_kernel_bias();
        self.fused = Some((kind.hold(&w), b.to_kind(kind.kind)));
    }
}
