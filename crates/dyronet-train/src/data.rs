//! Training and validation data: samples built by [`dyronet_data::samples::SampleBuilder`]
//! (upstream edge rules) over a [`FrameSet`] (the split in memory, from `dyronet-runtime`;
//! re-exported here), batches as tensors plus the loss targets.

use dyronet_data::samples::{FlipMode, LabelBox, Sample, SampleBuilder, SampleKind, SampleOptions};
use dyronet_data::CocoGt;
pub use dyronet_runtime::frameset::FrameSet;
use tch::{Kind, Tensor};

use crate::loss::Targets;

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
    // DAMO-StreamNet samples carry one frame beyond the model's slots: the teacher's I_{t+1}.
    let teacher_frame = (!chosen.is_empty() && chosen.iter().all(|s| s.frames.len() == slots + 1))
        .then(|| {
            let sel: Vec<(usize, bool)> = chosen
                .iter()
                .map(|s| (s.frames[slots], s.flipped[slots]))
                .collect();
            frames.stack(&sel)
        });
    Batch {
        frames: inputs,
        targets: Targets {
            future,
            current: Some(current),
        },
        teacher_frame,
    }
}

/// One training batch.
#[derive(Debug)]
pub struct Batch {
    /// Input frames in slot order: t, then the history (t−1, …).
    pub frames: Vec<Tensor>,
    pub targets: Targets,
    /// DAMO-StreamNet: each sample's future frame I_{t+1} (t at the sequence edges, SPEC §5.5),
    /// the distillation teacher's input (§4.6); `None` for the other families.
    pub teacher_frame: Option<Tensor>,
}

impl Batch {
    /// The batch on `device` (frames and targets moved once; a no-op copy-free move when they
    /// are already there).
    pub fn to_device(self, device: tch::Device) -> Self {
        Self {
            frames: self.frames.iter().map(|t| t.to_device(device)).collect(),
            teacher_frame: self.teacher_frame.map(|t| t.to_device(device)),
            targets: Targets {
                future: self.targets.future.to_device(device),
                current: self.targets.current.map(|t| t.to_device(device)),
            },
        }
    }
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
