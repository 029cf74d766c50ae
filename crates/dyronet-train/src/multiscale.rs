//! Multi-scale training (SPEC §5.7, §2.3 item 4): every 10 iterations a size is drawn, the batch
//! (already at the training input size) is bilinearly resized to it (align_corners = false) and
//! its targets are scaled with it; the last epoch trains at the input size only.
//!
//! SPEC states the draw for the 600×960 input: s ~ U{50..70}, size = (16·⌊0.625·s⌋, 16·s). For
//! any input H0×W0 this module uses the same rule relative to it — s0 = W0/16, s ~ U{round(5·s0/6)
//! .. round(7·s0/6)} (±1/6 of the width: 50..70 at W0 = 960) and size = (16·⌊s·H0/W0⌋, 16·s)
//! (0.625 = 600/960) — which is SPEC's draw exactly at 600×960 and a proportional one elsewhere
//! (at 320×512: s ∈ 27..37, widths 432..592).
//!
//! The draw is keyed by (seed, epoch, iteration / 10) with the project's SplitMix64, so a resumed
//! run draws the sizes the uninterrupted one drew, and nothing touches libtorch's generator.

use dyronet_data::samples::SplitMix64;
use serde::{Deserialize, Serialize};
use tch::Tensor;

/// Iterations between two draws (SPEC §5.7).
pub const EVERY: usize = 10;

/// `[train] multiscale`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Multiscale {
    /// SPEC §5.7 (default).
    #[default]
    Spec,
    /// Every iteration at the input size (the project's earlier trainer).
    Off,
}

/// The draw range of s for an input `(h0, w0)`: `(lo, hi)` inclusive, at least 1.
pub fn s_range(w0: usize) -> (u64, u64) {
    let s0 = w0 as f64 / 16.0;
    let lo = ((5.0 * s0 / 6.0).round() as u64).max(1);
    let hi = ((7.0 * s0 / 6.0).round() as u64).max(lo);
    (lo, hi)
}

/// The size of draw `s` for an input `(h0, w0)`: `(16·⌊s·h0/w0⌋, 16·s)`, in integers.
pub fn size_of(s: u64, (h0, w0): (usize, usize)) -> (usize, usize) {
    let h = 16 * ((s as usize * h0) / w0).max(1);
    (h, 16 * s as usize)
}

/// The training size of iteration `it` of `epoch` (of `epochs`), or `None` for the input size
/// itself (multi-scale off, the last epoch, or a draw that lands on the input size).
pub fn size_at(
    mode: Multiscale,
    seed: u64,
    epoch: usize,
    epochs: usize,
    it: usize,
    input: (usize, usize),
) -> Option<(usize, usize)> {
    if mode == Multiscale::Off || epoch + 1 >= epochs {
        return None;
    }
    let (lo, hi) = s_range(input.1);
    let key = seed
        ^ 0x6d75_6c74_6973_6361 // "multisca"
        ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ ((it / EVERY) as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    let mut rng = SplitMix64::new(key);
    let s = lo + (rng.next_f64() * (hi - lo + 1) as f64) as u64;
    let size = size_of(s.min(hi), input);
    (size != input).then_some(size)
}

/// `x` `[B, C, H, W]` bilinearly resized to `(h, w)` (align_corners = false), as upstream's
/// `F.interpolate(..., mode="bilinear", align_corners=False)`.
pub fn resize(x: &Tensor, (h, w): (usize, usize)) -> Tensor {
    x.upsample_bilinear2d([h as i64, w as i64], false, None, None)
}

/// Label rows `[B, M, 5]` (class, cx, cy, w, h) scaled from `from` to `to`: x and w by the width
/// ratio, y and h by the height ratio (zero padding rows stay zero).
pub fn scale_labels(labels: &Tensor, from: (usize, usize), to: (usize, usize)) -> Tensor {
    let sy = to.0 as f64 / from.0 as f64;
    let sx = to.1 as f64 / from.1 as f64;
    let f = Tensor::from_slice(&[1.0f32, sx as f32, sy as f32, sx as f32, sy as f32])
        .to_device(labels.device())
        .to_kind(labels.kind());
    labels * f
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn at_600x960_the_draw_is_specs() {
        assert_eq!(s_range(960), (50, 70));
        for s in 50..=70u64 {
            // SPEC §5.7: (16·⌊0.625·s⌋, 16·s), the float formula.
            let want = (16 * (0.625 * s as f64).floor() as usize, 16 * s as usize);
            assert_eq!(size_of(s, (600, 960)), want, "s = {s}");
            let (h, w) = dyronet_data::preprocess::multiscale_size(s as u32);
            assert_eq!(size_of(s, (600, 960)), (h as usize, w as usize));
        }
        assert_eq!(size_of(60, (600, 960)), (592, 960));
        assert_eq!(s_range(512), (27, 37));
    }

    #[test]
    fn draws_cover_the_range_change_every_ten_iterations_and_stop_in_the_last_epoch() {
        let input = (600, 960);
        let mut seen = std::collections::BTreeSet::new();
        for it in 0..2000 {
            let a = size_at(Multiscale::Spec, 3, 1, 5, it, input);
            let block = it - it % EVERY;
            assert_eq!(a, size_at(Multiscale::Spec, 3, 1, 5, block, input));
            let (h, w) = a.unwrap_or(input);
            assert!(
                (800..=1120).contains(&w) && w % 16 == 0 && h % 16 == 0,
                "{h}x{w}"
            );
            seen.insert(w);
        }
        // All 21 widths drawn (960 shows as the input size).
        assert_eq!(seen.len(), 21, "{seen:?}");
        assert!((0..100).all(|it| size_at(Multiscale::Spec, 3, 4, 5, it, input).is_none()));
        assert!((0..100).all(|it| size_at(Multiscale::Off, 3, 1, 5, it, input).is_none()));
        // Another seed or epoch draws other sizes.
        let seq = |seed, ep| -> Vec<_> {
            (0..200)
                .step_by(EVERY)
                .map(|it| size_at(Multiscale::Spec, seed, ep, 5, it, input))
                .collect()
        };
        assert_ne!(seq(3, 1), seq(4, 1));
        assert_ne!(seq(3, 1), seq(3, 2));
    }

    #[test]
    fn labels_scale_with_the_frame() {
        let l = Tensor::from_slice(&[2.0f32, 480.0, 300.0, 96.0, 60.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            .reshape([1, 2, 5]);
        let s = scale_labels(&l, (600, 960), (592, 800));
        let v = Vec::<f32>::try_from(s.flatten(0, -1)).expect("host");
        let (sx, sy) = (800.0 / 960.0, 592.0 / 600.0);
        let want = [
            2.0,
            480.0 * sx,
            300.0 * sy,
            96.0 * sx,
            60.0 * sy,
            0.,
            0.,
            0.,
            0.,
            0.,
        ];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b as f32).abs() < 1e-4, "{v:?}");
        }
        let x = Tensor::ones([2, 3, 6, 8], (tch::Kind::Float, tch::Device::Cpu));
        assert_eq!(resize(&x, (4, 16)).size(), [2, 3, 4, 16]);
    }
}
