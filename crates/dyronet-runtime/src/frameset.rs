//! A split in memory: an Argoverse-HD-layout split, every frame decoded once and letterboxed to the
//! network input (cached as uint8), with the per-frame facts a router run reads ([`motion_state`],
//! [`prev_position`]). Training builds its samples over it (`dyronet_train::data`); the offline
//! evaluation runs a bank over it.

use std::path::Path;

use dyronet_data::argoverse::Layout;
use dyronet_data::preprocess::{decode_file, letterbox, letterbox_size};
use dyronet_data::CocoGt;
use rayon::prelude::*;
use tch::Tensor;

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

/// The `motion_state` field of image position `i`, when the data has it.
pub fn motion_state(frames: &FrameSet, i: usize) -> Option<String> {
    frames.gt.images[i]
        .extra
        .get("motion_state")
        .map(|v| v.as_str().map_or_else(|| v.to_string(), str::to_string))
}

/// The position of frame t−1 within the sequence (t itself at a sequence start).
pub fn prev_position(frames: &FrameSet, i: usize) -> usize {
    let fid = frames.gt.images[i].fid.unwrap_or(0);
    if fid > 0 && i > 0 {
        i - 1
    } else {
        i
    }
}
