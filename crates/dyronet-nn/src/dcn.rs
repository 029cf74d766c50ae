//! Deformable convolution v1 (mmcv `DeformConv2dPack`, equal to `torchvision.ops.deform_conv2d`
//! without mask; SPEC §3.8) from plain libtorch ops, so no compiled extension is needed.
//!
//! For output pixel (h, w) and kernel tap k = i·kw + j, the input is sampled bilinearly at
//! `(h·s − pad + i·dil + Δy_k, w·s − pad + j·dil + Δx_k)`, where the offsets come as channels
//! `[Δy_0, Δx_0, Δy_1, Δx_1, …]`. A neighbour outside the map contributes 0 (so a point with
//! y ≤ −1, y ≥ H, x ≤ −1 or x ≥ W gives 0). The sampled columns `[B, C·K, Ho·Wo]` are then
//! multiplied by the weight reshaped to `[O, C·K]`.
//!
//! The sampling is libtorch's `grid_sampler` (bilinear, zero padding, `align_corners = false`),
//! whose zero-padding bilinear rule is exactly the DCN border rule above; autograd gives the
//! backward for the input, the offsets and the weight.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::precision::{Fuse, FuseSpec};

/// Geometry of a deformable convolution (one deformable group, no groups).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeformGeometry {
    pub stride: i64,
    pub padding: i64,
    pub dilation: i64,
}

impl Default for DeformGeometry {
    /// 3×3 "same" convolution: stride 1, padding 1, dilation 1.
    fn default() -> Self {
        Self {
            stride: 1,
            padding: 1,
            dilation: 1,
        }
    }
}

/// The output size of one axis: `(n + 2·pad − dil·(k − 1) − 1) / s + 1`.
fn out_len(n: i64, k: i64, g: DeformGeometry) -> i64 {
    (n + 2 * g.padding - g.dilation * (k - 1) - 1) / g.stride + 1
}

/// DCNv1 forward (no bias, no mask, one deformable group).
///
/// # Shapes
/// `x` `[B, C, H, W]`, `offset` `[B, 2·kh·kw, Ho, Wo]`, `weight` `[O, C, kh, kw]` →
/// `[B, O, Ho, Wo]`.
///
/// # Panics
/// When the shapes do not fit each other (a programming error of the caller).
pub fn deform_conv2d(x: &Tensor, offset: &Tensor, weight: &Tensor, g: DeformGeometry) -> Tensor {
    let (b, c, h, w) = x
        .size4()
        .expect("deform_conv2d: input must be [B, C, H, W]");
    let (o, ci, kh, kw) = weight
        .size4()
        .expect("deform_conv2d: weight must be [O, C, kh, kw]");
    assert_eq!(
        ci, c,
        "deform_conv2d: weight has {ci} input channels, x has {c}"
    );
    let (ho, wo) = (out_len(h, kh, g), out_len(w, kw, g));
    let k = kh * kw;
    assert_eq!(
        offset.size(),
        [b, 2 * k, ho, wo],
        "deform_conv2d: offset must be [B, 2·kh·kw, Ho, Wo]"
    );
    // Sampling positions and the bilinear sampling stay in float32 for a reduced-precision
    // model: bf16 holds 8 significant bits, so a position near pixel 200 would be off by up to
    // a pixel. The sampled columns are cast back to the weight's dtype for the matrix product.
    let ck = match x.kind() {
        Kind::Half | Kind::BFloat16 => Kind::Float,
        k => k,
    };
    let offset = &offset.to_kind(ck);
    let opts = (ck, offset.device());
    // Sampling positions without offsets, per tap and output pixel: [K, Ho, Wo].
    let tap_y = Tensor::arange(kh, opts) * g.dilation as f64;
    let tap_x = Tensor::arange(kw, opts) * g.dilation as f64;
    let out_y = Tensor::arange(ho, opts) * g.stride as f64 - g.padding as f64;
    let out_x = Tensor::arange(wo, opts) * g.stride as f64 - g.padding as f64;
    let base_y = (tap_y.view([kh, 1, 1, 1]) + out_y.view([1, 1, ho, 1]))
        .expand([kh, kw, ho, wo], false)
        .reshape([k, ho, wo]);
    let base_x = (tap_x.view([1, kw, 1, 1]) + out_x.view([1, 1, 1, wo]))
        .expand([kh, kw, ho, wo], false)
        .reshape([k, ho, wo]);
    let off = offset.view([b, k, 2, ho, wo]);
    let py = off.select(2, 0) + base_y.unsqueeze(0);
    let px = off.select(2, 1) + base_x.unsqueeze(0);
    // Pixel p ↦ normalised coordinate (2p + 1)/n − 1 (align_corners = false), the inverse of the
    // un-normalisation grid_sampler applies.
    let gy = (py * 2.0 + 1.0) / h as f64 - 1.0;
    let gx = (px * 2.0 + 1.0) / w as f64 - 1.0;
    let grid = Tensor::stack(&[gx, gy], -1).view([b, k * ho, wo, 2]);
    // bilinear = 0, zeros padding = 0.
    let sampled = x.to_kind(ck).grid_sampler(&grid.to_kind(ck), 0, 0, false);
    let cols = sampled.reshape([b, c * k, ho * wo]).to_kind(weight.kind());
    weight
        .reshape([o, c * k])
        .matmul(&cols)
        .view([b, o, ho, wo])
}

/// mmcv `DeformConv2dPack(c_in, c_out, k, stride, padding)`: `weight` `[c_out, c_in, k, k]` (no
/// bias) and `conv_offset`, an ordinary k×k conv with bias producing the `2·k·k` offsets with the
/// same stride and padding. Keys `weight`, `conv_offset.weight`, `conv_offset.bias`.
#[derive(Debug)]
pub struct DeformConv2d {
    pub weight: Tensor,
    pub conv_offset: crate::conv::Conv2d,
    pub geometry: DeformGeometry,
    /// The inference form's weight ([`Fuse::fuse`]): `weight` cast to the model's dtype.
    fused: Option<Tensor>,
}

impl DeformConv2d {
    /// Initialised as mmcv does: weight uniform(±1/√(c_in·k²)), conv_offset zero (a fresh DCN is a
    /// plain convolution).
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, k: i64, geometry: DeformGeometry) -> Self {
        let stdv = 1.0 / ((c_in * k * k) as f64).sqrt();
        let weight = p.var(
            "weight",
            &[c_out, c_in, k, k],
            nn::Init::Uniform {
                lo: -stdv,
                up: stdv,
            },
        );
        let conv_offset = crate::conv::Conv2d::new(
            &(p / "conv_offset"),
            crate::conv::ConvSpec::same(c_in, 2 * k * k, k, geometry.stride)
                .with_padding(geometry.padding)
                .with_dilation(geometry.dilation)
                .with_bias(true),
        );
        // mmcv initialises the offset conv to zero: a fresh DCN is a plain convolution.
        tch::no_grad(|| {
            let _ = conv_offset.ws.shallow_clone().zero_();
            if let Some(b) = &conv_offset.bs {
                let _ = b.shallow_clone().zero_();
            }
        });
        Self {
            weight,
            conv_offset,
            geometry,
            fused: None,
        }
    }

    /// The offsets `conv_offset(x)`, `[B, 2·k·k, Ho, Wo]`.
    pub fn offsets(&self, x: &Tensor) -> Tensor {
        self.conv_offset.forward(x)
    }

    /// `(offset, output)`.
    pub fn forward_with_offsets(&self, x: &Tensor) -> (Tensor, Tensor) {
        let off = self.offsets(x);
        let w = self.fused.as_ref().unwrap_or(&self.weight);
        let y = deform_conv2d(x, &off, w, self.geometry);
        (off, y)
    }
}

impl Fuse for DeformConv2d {
    /// The weight and the offset conv held in `kind` (no BatchNorm to fold).
    fn fuse(&mut self, kind: FuseSpec) {
        self.conv_offset.fuse(kind);
        // The deformable conv keeps its weight contiguous (its sampling path reshapes it).
        self.fused = Some(tch::no_grad(|| self.weight.detach().to_kind(kind.kind)));
    }
}

impl Module for DeformConv2d {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.forward_with_offsets(x).1
    }
}
