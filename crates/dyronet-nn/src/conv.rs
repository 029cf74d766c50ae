//! The one 2-D convolution every model of the project is built from: a plain conv with the
//! PyTorch key names (`X.weight`, `X.bias`), or — when built inside a LoRA scope
//! ([`crate::lora::build_with_lora`]) and matched by its patterns — a loralib 0.1.2 `ConvLoRA`
//! (`X.conv.weight`, `X.conv.bias`, `X.lora_A`, `X.lora_B`).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use tch::nn::{self, Init};
use tch::{Kind, Tensor};

use crate::lora;
use crate::precision::FuseSpec;

/// Convolution hyper-parameters (square kernels, as in every model here).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    pub c_in: i64,
    pub c_out: i64,
    pub k: i64,
    pub stride: i64,
    pub padding: i64,
    pub dilation: i64,
    pub groups: i64,
    pub bias: bool,
}

impl ConvSpec {
    /// `k×k`, stride `stride`, padding `(k − 1) / 2`, one group, no bias (YOLOX `BaseConv`).
    pub fn same(c_in: i64, c_out: i64, k: i64, stride: i64) -> Self {
        Self {
            c_in,
            c_out,
            k,
            stride,
            padding: (k - 1) / 2,
            dilation: 1,
            groups: 1,
            bias: false,
        }
    }

    pub fn with_groups(self, groups: i64) -> Self {
        Self { groups, ..self }
    }

    pub fn with_bias(self, bias: bool) -> Self {
        Self { bias, ..self }
    }

    pub fn with_padding(self, padding: i64) -> Self {
        Self { padding, ..self }
    }

    pub fn with_dilation(self, dilation: i64) -> Self {
        Self { dilation, ..self }
    }
}

/// The adapter of a wrapped conv. Tensors are shared handles: the model's conv and the
/// [`lora::LoraSet`] see the same storage, and merging in place is visible to both.
#[derive(Debug)]
pub(crate) struct Adapter {
    /// `[r·k, in·k]`
    pub a: Tensor,
    /// `[(out/g)·k, r·k]`
    pub b: Tensor,
    pub scaling: f64,
    /// `W` currently holds `W + ΔW` (loralib's `merged`).
    pub merged: Arc<AtomicBool>,
}

/// A conv layer, optionally LoRA-wrapped.
#[derive(Debug)]
pub struct Conv2d {
    /// `[out, in/g, k, k]` (the frozen base weight when wrapped).
    pub ws: Tensor,
    pub bs: Option<Tensor>,
    pub spec: ConvSpec,
    pub(crate) adapter: Option<Adapter>,
    /// The inference form ([`Conv2d::fuse_with`]): weight and bias the forward uses instead.
    fused: Option<(Tensor, Option<Tensor>)>,
}

impl Conv2d {
    /// Create the variables under `p` (PyTorch's default init: kaiming-uniform a = √5 for the
    /// weight, U(±1/√fan_in) for the bias; checkpoints overwrite both).
    pub fn new(p: &nn::Path, spec: ConvSpec) -> Self {
        let ConvSpec {
            c_in,
            c_out,
            k,
            groups,
            bias,
            ..
        } = spec;
        let fan_in = c_in / groups * k * k;
        let bound = 1.0 / (fan_in as f64).sqrt();
        let w_shape = [c_out, c_in / groups, k, k];
        let lora_cfg = lora::active_for(&p.components().collect::<Vec<_>>().join("."));
        let (base, adapter) = match lora_cfg {
            None => (p.clone(), None),
            Some((rank, alpha)) => {
                // loralib 0.1.2 ConvLoRA: lora_A [r·k, in·k] kaiming-uniform (a = √5, i.e.
                // U(±1/√(in·k))), lora_B [(out/g)·k, r·k] zeros, scaling α / r.
                let a_bound = 1.0 / ((c_in * k) as f64).sqrt();
                let a = p.var(
                    "lora_A",
                    &[rank * k, c_in * k],
                    Init::Uniform {
                        lo: -a_bound,
                        up: a_bound,
                    },
                );
                let b = p.zeros("lora_B", &[c_out / groups * k, rank * k]);
                let adapter = Adapter {
                    a,
                    b,
                    scaling: alpha / rank as f64,
                    merged: Arc::new(AtomicBool::new(false)),
                };
                (p / "conv", Some(adapter))
            }
        };
        let ws = base.var(
            "weight",
            &w_shape,
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        );
        let bs = bias.then(|| {
            base.var(
                "bias",
                &[c_out],
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )
        });
        if let Some(ad) = &adapter {
            lora::register(lora::LoraLayer {
                path: p.components().collect::<Vec<_>>().join("."),
                weight: ws.shallow_clone(),
                a: ad.a.shallow_clone(),
                b: ad.b.shallow_clone(),
                scaling: ad.scaling,
                merged: ad.merged.clone(),
                k,
            });
        }
        Self {
            ws,
            bs,
            spec,
            adapter,
            fused: None,
        }
    }

    /// Whether this conv carries a LoRA adapter.
    pub fn is_lora(&self) -> bool {
        self.adapter.is_some()
    }

    /// The weight the forward uses: `W`, or `W + (B·A).view(W) · α/r` while unmerged.
    pub fn effective_weight(&self) -> Tensor {
        match &self.adapter {
            Some(ad) if !ad.merged.load(Ordering::Acquire) => {
                &self.ws + lora::delta(&ad.b, &ad.a, &self.ws.size()) * ad.scaling
            }
            _ => self.ws.shallow_clone(),
        }
    }

    /// Switch to the inference form: the effective weight (LoRA delta included) and bias, with
    /// an eval-mode BatchNorm `y ↦ y·scale + shift` (per output channel) folded in when given —
    /// `W·scale`, `b·scale + shift` — held as `kind` says (dtype, channels-last). A snapshot:
    /// call again after changing the parameters.
    pub fn fuse_with(&mut self, bn: Option<(&Tensor, &Tensor)>, kind: FuseSpec) {
        let (w, b) = tch::no_grad(|| {
            let w = self.effective_weight().detach();
            let b = self.bs.as_ref().map(Tensor::detach);
            match bn {
                None => (w, b),
                Some((scale, shift)) => {
                    let w = w * scale.view([-1, 1, 1, 1]);
                    let b = match b {
                        Some(b) => b * scale + shift,
                        None => shift.shallow_clone(),
                    };
                    (w, Some(b))
                }
            }
        });
        self.fused = Some((kind.hold(&w), b.map(|b| b.to_kind(kind.kind))));
    }

    /// Whether the forward runs the inference form.
    pub fn is_fused(&self) -> bool {
        self.fused.is_some()
    }

    /// The dtype of the weight the forward uses.
    pub fn kind(&self) -> Kind {
        self.fused
            .as_ref()
            .map_or(self.ws.kind(), |(w, _)| w.kind())
    }

    /// # Shapes
    /// `[B, c_in, H, W]` → `[B, c_out, ⌊(H + 2p − k)/s⌋ + 1, …]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let s = self.spec;
        if let Some((w, b)) = &self.fused {
            return x.conv2d(
                w,
                b.as_ref(),
                [s.stride, s.stride],
                [s.padding, s.padding],
                [s.dilation, s.dilation],
                s.groups,
            );
        }
        x.conv2d(
            &self.effective_weight(),
            self.bs.as_ref(),
            [s.stride, s.stride],
            [s.padding, s.padding],
            [s.dilation, s.dilation],
            s.groups,
        )
    }
}

impl crate::precision::Fuse for Conv2d {
    /// A plain conv (no BatchNorm after it): LoRA merged, cast to `kind`.
    fn fuse(&mut self, kind: FuseSpec) {
        self.fuse_with(None, kind);
    }
}

impl nn::Module for Conv2d {
    fn forward(&self, xs: &Tensor) -> Tensor {
        Conv2d::forward(self, xs)
    }
}
