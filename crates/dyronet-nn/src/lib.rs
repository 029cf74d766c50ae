//! Building blocks on libtorch through `tch` (pinned 0.24 / libtorch 2.11), mirroring YOLOX 0.3.0
//! `yolox/models/network_blocks.py` (SPEC §3.1), DAMO-YOLO's `ConvBNAct` / `RepConv` ([`rep`]) and
//! mmcv's deformable convolution v1 built from libtorch ops ([`dcn`]). Variable names are the PyTorch state_dict keys:
//! each block is created on a `nn::Path` named like the upstream attribute.
//!
//! BatchNorm uses eps 1e-3 and momentum 0.03 (set by every upstream Exp's `init_yolo`, not stored in
//! checkpoints). Mode is an argument: `forward_t(x, train)`.

pub mod blocks;
pub mod conv;
pub mod dcn;
pub mod load;
pub mod lora;
pub mod precision;
pub mod rep;
pub mod seeded;

pub use blocks::{BaseConv, Bottleneck, Conv, CspLayer, DwConv, Focus, SppBottleneck};
pub use conv::{Conv2d, ConvSpec};
pub use dcn::{deform_conv2d, DeformConv2d, DeformGeometry};
pub use load::{load_checkpoint, LoadReport, NnError};
pub use precision::{Fuse, Inference, Precision};
pub use rep::{ConvBn, ConvBnAct, RepConv};

#[cfg(test)]
mod tests {
    use tch::{Kind, Tensor};

    #[test]
    fn cascaded_pools_equal_direct_pools_exactly() {
        let x = Tensor::randn([2, 3, 11, 17], (Kind::Float, tch::Device::Cpu));
        let pool = |t: &Tensor, k: i64| t.max_pool2d([k, k], [1, 1], [k / 2, k / 2], [1, 1], false);
        let p5 = pool(&x, 5);
        let p9 = pool(&p5, 5);
        let p13 = pool(&p9, 5);
        assert!(p9.equal(&pool(&x, 9)));
        assert!(p13.equal(&pool(&x, 13)));
    }

    #[test]
    fn libtorch_links_and_computes() {
        let x = Tensor::from_slice(&[1.0f32, 2.0, 3.0]).to_kind(Kind::Float);
        let y = (&x * &x).sum(Kind::Float);
        assert_eq!(y.double_value(&[]), 14.0);
    }
}
