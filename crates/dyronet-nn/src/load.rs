//! Loading a [`dyronet_ckpt::Checkpoint`] into a tch `VarStore`, strictly by default.

use dyronet_ckpt::{Checkpoint, DType};
use tch::{nn, Kind, Tensor};

/// Errors of the tch layer.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    #[error(transparent)]
    Ckpt(#[from] dyronet_ckpt::CkptError),
    #[error("checkpoint does not fit the model:\n{0}")]
    Mismatch(String),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// An inference precision that is unknown or not available (the message says why).
    #[error("{0}")]
    Precision(String),
}

/// What loading did: every key that did not fit, by kind.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LoadReport {
    pub loaded: usize,
    /// Model variables with no checkpoint entry.
    pub missing: Vec<String>,
    /// Checkpoint entries the model does not have (`num_batches_tracked` is ignored, not listed).
    pub unexpected: Vec<String>,
    /// `key: checkpoint shape vs model shape`.
    pub shape_mismatch: Vec<String>,
    /// Checkpoint entries set aside before loading because they belong to another model stored in
    /// the same file (DAMO-StreamNet's distillation teacher `backbone_t.*` / `head_t.*`): reported,
    /// never an error.
    pub ignored: Vec<String>,
}

impl LoadReport {
    pub fn is_exact(&self) -> bool {
        self.missing.is_empty() && self.unexpected.is_empty() && self.shape_mismatch.is_empty()
    }

    pub fn describe(&self) -> String {
        let mut s = String::new();
        for (what, v) in [
            ("missing in the checkpoint", &self.missing),
            ("unexpected in the checkpoint", &self.unexpected),
            ("shape mismatch", &self.shape_mismatch),
        ] {
            if !v.is_empty() {
                s.push_str(&format!("  {} {what}:\n", v.len()));
                for k in v.iter().take(30) {
                    s.push_str(&format!("    {k}\n"));
                }
                if v.len() > 30 {
                    s.push_str(&format!("    ... and {} more\n", v.len() - 30));
                }
            }
        }
        s
    }
}

/// A checkpoint tensor as a float32 CPU tensor of its shape.
pub fn to_tensor(t: &dyronet_ckpt::RawTensor) -> Tensor {
    let shape: Vec<i64> = t.shape.iter().map(|&d| d as i64).collect();
    match t.dtype {
        DType::F32 | DType::F64 | DType::F16 | DType::BF16 => {
            Tensor::from_slice(&t.to_f32()).reshape(&shape)
        }
        _ => Tensor::from_slice(&t.to_f32())
            .reshape(&shape)
            .to_kind(Kind::Int64),
    }
}

/// Copy every matching tensor of `ck` into `vs`. Strict (`strict = true`): any missing,
/// unexpected or mis-shaped key is an error listing all of them. Non-strict: matching keys load,
/// the rest is reported (upstream fine-tuning from COCO weights skips the 80-class preds so).
pub fn load_checkpoint(
    vs: &mut nn::VarStore,
    ck: &Checkpoint,
    strict: bool,
) -> Result<LoadReport, NnError> {
    let mut vars = vs.variables();
    let mut report = LoadReport::default();
    let mut plan = Vec::new();
    for (name, t) in &ck.tensors {
        if name.ends_with("num_batches_tracked") {
            continue;
        }
        match vars.remove(name) {
            None => report.unexpected.push(name.clone()),
            Some(v) => {
                let want: Vec<i64> = v.size();
                let got: Vec<i64> = t.shape.iter().map(|&d| d as i64).collect();
                if want != got {
                    report
                        .shape_mismatch
                        .push(format!("{name}: checkpoint {got:?} vs model {want:?}"));
                } else {
                    plan.push((v, t));
                }
            }
        }
    }
    report.missing = vars.into_keys().collect();
    report.missing.sort();
    if strict && !report.is_exact() {
        return Err(NnError::Mismatch(report.describe()));
    }
    report.loaded = plan.len();
    tch::no_grad(|| {
        for (mut v, t) in plan {
            v.copy_(&to_tensor(t).to_kind(v.kind()).to_device(v.device()));
        }
    });
    Ok(report)
}

/// A tch tensor as a checkpoint tensor (float kinds as F32, integer kinds as I64; moved to the
/// CPU and made contiguous), for writing checkpoints with [`dyronet_ckpt::write_safetensors`].
pub fn from_tensor(t: &Tensor) -> dyronet_ckpt::RawTensor {
    let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
    let t = t.detach().to_device(tch::Device::Cpu).contiguous();
    if t.is_floating_point() {
        let v = Vec::<f32>::try_from(t.to_kind(Kind::Float).flatten(0, -1)).unwrap_or_default();
        dyronet_ckpt::RawTensor::from_f32(v, shape)
    } else {
        let v = Vec::<i64>::try_from(t.to_kind(Kind::Int64).flatten(0, -1)).unwrap_or_default();
        dyronet_ckpt::RawTensor {
            dtype: DType::I64,
            shape,
            data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
}
