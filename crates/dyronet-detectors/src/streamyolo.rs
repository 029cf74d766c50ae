//! StreamYOLO (`StreamYOLO:exps/model/dfp_pafpn.py` DFPPAFPN + TAL head; SPEC §3.4).
//!
//! One CSPDarknet + PAFPN shared by frames t and t−1; per level l the fused feature is
//! `cat[jian_l(P_t), jian_l(P_{t−1})] + P_t` (dynamic flow + static flow), with `jian2` at stride 8,
//! `jian1` at 16, `jian0` at 32.

use dyronet_nn::blocks::BaseConv;
use dyronet_nn::precision::{Fuse, FuseSpec};
use tch::{nn, Tensor};

use crate::yolox::{CspDarknet, Head, LevelRaw, Pafpn};
use crate::Scale;

/// StreamYOLO with the upstream key layout (`backbone.backbone.*`, `backbone.<pafpn>`,
/// `backbone.jian{0,1,2}`, `head.*`).
#[derive(Debug)]
pub struct StreamYolo {
    pub darknet: CspDarknet,
    pub pafpn: Pafpn,
    /// In level order (stride 8, 16, 32): upstream `jian2`, `jian1`, `jian0`.
    jian: [BaseConv; 3],
    pub head: Head,
}

/// Everything one forward pass computes (what the fixtures store).
#[derive(Debug)]
pub struct StreamYoloOutputs {
    pub darknet_t: [Tensor; 3],
    pub darknet_prev: Option<[Tensor; 3]>,
    pub pan_t: [Tensor; 3],
    pub pan_prev: [Tensor; 3],
    pub fused: [Tensor; 3],
    pub raw: Vec<LevelRaw>,
    pub undecoded: Tensor,
    pub decoded: Tensor,
}

impl Fuse for StreamYolo {
    fn fuse(&mut self, kind: FuseSpec) {
        self.darknet.fuse(kind);
        self.pafpn.fuse(kind);
        self.jian.fuse(kind);
        self.head.fuse(kind);
    }
}

impl StreamYolo {
    pub fn new(root: &nn::Path, s: Scale, num_classes: i64) -> Self {
        let b = root / "backbone";
        let (c0, c1, c2) = (s.ch(256.0), s.ch(512.0), s.ch(1024.0));
        Self {
            darknet: CspDarknet::new(&(&b / "backbone"), s),
            pafpn: Pafpn::new(&b, s),
            jian: [
                BaseConv::new(&(&b / "jian2"), c0, c0 / 2, 1, 1),
                BaseConv::new(&(&b / "jian1"), c1, c1 / 2, 1, 1),
                BaseConv::new(&(&b / "jian0"), c2, c2 / 2, 1, 1),
            ],
            head: Head::new(&(root / "head"), s, num_classes),
        }
    }

    /// The PAFPN outputs of one frame (what the streaming buffer holds).
    pub fn features(&self, x: &Tensor, train: bool) -> ([Tensor; 3], [Tensor; 3]) {
        let d = self.darknet.forward_t(x, train);
        let p = self.pafpn.forward_t(&d, train);
        (d, p)
    }

    fn fuse_and_head(
        &self,
        pan_t: [Tensor; 3],
        pan_prev: [Tensor; 3],
        darknet_t: [Tensor; 3],
        darknet_prev: Option<[Tensor; 3]>,
        train: bool,
    ) -> StreamYoloOutputs {
        let fused: [Tensor; 3] = std::array::from_fn(|l| {
            Tensor::cat(
                &[
                    self.jian[l].forward_t(&pan_t[l], train),
                    self.jian[l].forward_t(&pan_prev[l], train),
                ],
                1,
            ) + &pan_t[l]
        });
        let (raw, und, decoded) = self.head.forward_all(&fused, train);
        StreamYoloOutputs {
            darknet_t,
            darknet_prev,
            pan_t,
            pan_prev,
            fused,
            raw,
            undecoded: und,
            decoded,
        }
    }

    /// Offline form.
    ///
    /// # Shapes
    /// `[B, 6, H, W]` (channels 0..2 = frame t, 3..5 = frame t−1) or `[B, 3, H, W]` (t−1 := t).
    pub fn forward_offline(&self, x: &Tensor, train: bool) -> StreamYoloOutputs {
        let (cur, sup) = if x.size()[1] == 6 {
            (x.narrow(1, 0, 3), x.narrow(1, 3, 3))
        } else {
            (x.shallow_clone(), x.shallow_clone())
        };
        let (d_t, p_t) = self.features(&cur, train);
        let (d_s, p_s) = self.features(&sup, train);
        self.fuse_and_head(p_t, p_s, d_t, Some(d_s), train)
    }

    /// Streaming (`on_pipe`) form: `buffer` holds the previous processed frame's PAFPN outputs
    /// (`None` at a sequence start: the frame is fused with itself). Returns the outputs, whose
    /// `pan_t` is the next call's buffer.
    ///
    /// # Shapes
    /// `[B, 3, H, W]`.
    pub fn forward_streaming(
        &self,
        frame: &Tensor,
        buffer: Option<&[Tensor; 3]>,
        train: bool,
    ) -> StreamYoloOutputs {
        let (d_t, p_t) = self.features(frame, train);
        let prev: [Tensor; 3] = match buffer {
            Some(b) => std::array::from_fn(|l| b[l].shallow_clone()),
            None => std::array::from_fn(|l| p_t[l].shallow_clone()),
        };
        self.fuse_and_head(p_t, prev, d_t, None, train)
    }
}
