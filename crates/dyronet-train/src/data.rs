//! Training and validation data: an Argoverse-HD-layout split, every frame decoded once and
//! letterboxed to the network input (cached as uint8), samples built by
//! [`dyronet_data::samples::SampleBuilder`] (upstream edge rules), batches as tensors plus the
//! loss targets.

use std::path::Path;

use dyronet_data::argoverse::Layout;
use dyronet_data::preprocess::{decode_file, letterbox, letterbox_size};
use dyronet_data::samples::{FlipMode, LabelBox, Sample, SampleBuilder, SampleKind, SampleOptions};
use dyronet_data::CocoGt;
use rayon::prelude::*;
use tch::{Kind, Tensor};

use crate::loss::Targets;

/// One split with its frames in memory.
#[derive(Debug)]
pub struct FrameSet {
    pub gt: CocoGt,
    /// Letterboxed frames, CHW uint8 at `input`, by image position.
    frames: Vec<Vec<u8>>,
    /// Letterbox ratio r per image position (input pixels = original pixels × r).
    pub ratios: Vec<f64>,
    /// Resized (unpadded) width per image position.
    pub resized_w: Vec<usize>,
    pub input: (usize, usize),
}

impl FrameSet {
    /// Read `<root>/Argoverse-HD/annotations/<split>.json` and decode every frame (in parallel).
    /// `keep(i)` limits which image positions are decoded (others stay empty and must not be
    /// used).
    pub fn load(
        root: &Path,
        split: &str,
        input: (usize, usize),
        keep: impl Fn(&CocoGt, usize) -> bool + Sync,
    ) -> Result<Self, String> {
        let layout = Layout::argoverse(root, split);
        let gt = CocoGt::read(&layout.annotations).map_err(|e| e.to_string())?;
        let (h, w) = input;
        type Decoded = Result<(Vec<u8>, f64, usize), String>;
        let loaded: Vec<Decoded> = (0..gt.images.len())
            .into_par_iter()
            .map(|i| {
                if !keep(&gt, i) {
                    return Ok((Vec::new(), 0.0, 0));
                }
                let path = layout
                    .image_path(&gt, i)
                    .ok_or_else(|| format!("{split}: images[{i}] names no file"))?;
                let img = decode_file(&path).map_err(|e| e.to_string())?;
                let (chw, r) = letterbox(&img, h, w);
                let ((_, rw), _) = letterbox_size(img.height, img.width, h, w);
                Ok((chw.iter().map(|&v| v as u8).collect(), r, rw))
            })
            .collect();
        let mut frames = Vec::with_capacity(loaded.len());
        let mut ratios = Vec::with_capacity(loaded.len());
        let mut resized_w = Vec::with_capacity(loaded.len());
        for l in loaded {
            let (f, r, rw) = l?;
            frames.push(f);
            ratios.push(r);
            resized_w.push(rw);
        }
        Ok(Self {
            gt,
            frames,
            ratios,
            resized_w,
            input,
        })
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Frame `i` as float32 CHW, mirrored within its resized width when `flip`.
    pub fn frame_f32(&self, i: usize, flip: bool) -> Vec<f32> {
        let (h, w) = self.input;
        let src = &self.frames[i];
        let mut out: Vec<f32> = src.iter().map(|&v| f32::from(v)).collect();
        if flip {
            let rw = self.resized_w[i].min(w);
            for row in out.chunks_exact_mut(w).take(3 * h) {
                row[..rw].reverse();
            }
        }
        out
    }

    /// Frames as one `[n, 3, H, W]` tensor.
    pub fn stack(&self, items: &[(usize, bool)]) -> Tensor {
        let (h, w) = self.input;
        let mut data = Vec::with_capacity(items.len() * 3 * h * w);
        for &(i, flip) in items {
            data.extend(self.frame_f32(i, flip));
        }
        Tensor::from_slice(&data).reshape([items.len() as i64, 3, h as i64, w as i64])
    }
}

/// The family's sample layout.
pub fn sample_kind(family: dyronet_detectors::zoo::Family) -> SampleKind {
    match family {
        dyronet_detectors::zoo::Family::LongShortNet => SampleKind::LongShort,
        dyronet_detectors::zoo::Family::DamoStreamNet => SampleKind::Damo,
        _ => SampleKind::StreamYolo,
    }
}

/// The training samples of a split: per candidate image the un-flipped and flipped sample.
#[derive(Debug)]
pub struct TrainSet {
    pub frames: FrameSet,
    /// `[plain, flipped]` per candidate.
    pub samples: Vec<[Sample; 2]>,
    /// Input frame slots a model reads (StreamYOLO 2: t, support; LongShortNet 1 + past; YOLOX 1).
    pub slots: usize,
}

impl TrainSet {
    /// `candidate(gt, i)` picks the frames t that make samples (e.g. a weather subset).
    pub fn new(
        frames: FrameSet,
        kind: SampleKind,
        past_frames: usize,
        slots: usize,
        flip_mode: FlipMode,
        candidate: impl Fn(&CocoGt, usize) -> bool,
    ) -> Result<Self, String> {
        let opts = SampleOptions {
            kind,
            past_frames,
            stride: 1,
            input_hw: frames.input,
            flip_mode,
        };
        let b = SampleBuilder::new(&frames.gt, opts).map_err(|e| e.to_string())?;
        let samples: Vec<[Sample; 2]> = (0..b.len())
            .filter(|&i| candidate(&frames.gt, i))
            .map(|i| [b.sample(i, false), b.sample(i, true)])
            .collect();
        if samples.is_empty() {
            return Err("no training sample (empty split or subset)".into());
        }
        Ok(Self {
            frames,
            samples,
            slots,
        })
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// A batch of `(candidate index, flip)`: the input frame slots (t first) and the targets.
    pub fn batch(&self, items: &[(usize, bool)]) -> Batch {
        let chosen: Vec<&Sample> = items
            .iter()
            .map(|&(i, f)| &self.samples[i][usize::from(f)])
            .collect();
        make_batch(&self.frames, &chosen, self.slots)
    }
}

/// A batch of samples over `frames`: `slots` input frame slots (t first; a sample with fewer
/// frames repeats its last one) and the loss targets.
pub fn make_batch(frames: &FrameSet, chosen: &[&Sample], slots: usize) -> Batch {
    let inputs = (0..slots)
        .map(|k| {
            let sel: Vec<(usize, bool)> = chosen
                .iter()
                .map(|s| {
                    let k = k.min(s.frames.len() - 1);
                    (s.frames[k], s.flipped[k])
                })
                .collect();
            frames.stack(&sel)
        })
        .collect();
    let future = label_tensor(chosen.iter().map(|s| s.future.as_slice()));
    let current = label_tensor(chosen.iter().map(|s| s.current.as_slice()));
    Batch {
        frames: inputs,
        targets: Targets {
            future,
            current: Some(current),
        },
    }
}

/// One training batch.
#[derive(Debug)]
pub struct Batch {
    /// Input frames in slot order: t, then the history (t−1, …).
    pub frames: Vec<Tensor>,
    pub targets: Targets,
}

/// `[B, M, 5]` rows (class, cx, cy, w, h), zero-padded to the largest label count (at least 1).
pub fn label_tensor<'a>(sets: impl Iterator<Item = &'a [LabelBox]>) -> Tensor {
    let sets: Vec<&[LabelBox]> = sets.collect();
    let m = sets.iter().map(|s| s.len()).max().unwrap_or(0).max(1);
    let mut data = vec![0f32; sets.len() * m * 5];
    for (b, s) in sets.iter().enumerate() {
        for (j, l) in s.iter().enumerate() {
            let o = (b * m + j) * 5;
            data[o] = l.class as f32;
            data[o + 1] = ((l.x1 + l.x2) / 2.0) as f32;
            data[o + 2] = ((l.y1 + l.y2) / 2.0) as f32;
            data[o + 3] = (l.x2 - l.x1) as f32;
            data[o + 4] = (l.y2 - l.y1) as f32;
        }
    }
    Tensor::from_slice(&data)
        .reshape([sets.len() as i64, m as i64, 5])
        .to_kind(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_become_centre_rows_padded() {
        let a = [LabelBox {
            x1: 10.0,
            y1: 20.0,
            x2: 30.0,
            y2: 60.0,
            class: 2,
        }];
        let t = label_tensor([&a[..], &[][..]].into_iter());
        assert_eq!(t.size(), [2, 1, 5]);
        let v: Vec<f32> = Vec::<f32>::try_from(t.flatten(0, -1)).expect("f32");
        assert_eq!(
            v,
            vec![2.0, 20.0, 40.0, 20.0, 40.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        );
    }
}
