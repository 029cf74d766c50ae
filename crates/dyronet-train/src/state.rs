//! Training checkpoints: one safetensors file per snapshot holding the live model (`model/…`),
//! the EMA (`ema/…`), the optimiser's momentum buffers (`optim/…`) and string metadata
//! (iteration, epoch, EMA updates, config), written atomically (temp file + fsync + rename) so an
//! interrupted run always finds its last complete snapshot.

use std::collections::BTreeMap;
use std::path::Path;

use dyronet_nn::load::{from_tensor, to_tensor};
use tch::{nn, Tensor};

use crate::ema::Ema;
use crate::optim::Sgd;

const MODEL: &str = "model/";
const EMA: &str = "ema/";
const OPTIM: &str = "optim/";

/// Errors reading or writing a snapshot.
#[derive(Debug, thiserror::Error)]
pub enum StateError {
    #[error(transparent)]
    Ckpt(#[from] dyronet_ckpt::CkptError),
    #[error("{path}: {message}")]
    Content { path: String, message: String },
}

/// Write a snapshot of the run.
pub fn save(
    path: &Path,
    vs: &nn::VarStore,
    ema: Option<&Ema>,
    optim: &Sgd,
    mut meta: BTreeMap<String, String>,
) -> Result<(), StateError> {
    let mut tensors = Vec::new();
    let mut model: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    model.sort_by(|a, b| a.0.cmp(&b.0));
    for (k, t) in model {
        tensors.push((format!("{MODEL}{k}"), from_tensor(&t)));
    }
    if let Some(e) = ema {
        for (k, t) in e.state() {
            tensors.push((format!("{EMA}{k}"), from_tensor(t)));
        }
        meta.insert("ema_updates".into(), e.updates.to_string());
    }
    for (k, t) in optim.state() {
        tensors.push((format!("{OPTIM}{k}"), from_tensor(&t)));
    }
    meta.insert("format".into(), "dyronet-train-state/1".into());
    dyronet_ckpt::write_safetensors(path, &tensors, &meta)?;
    Ok(())
}

/// A snapshot read back.
#[derive(Debug)]
pub struct Snapshot {
    pub model: Vec<(String, Tensor)>,
    pub ema: Vec<(String, Tensor)>,
    pub ema_updates: u64,
    pub optim: Vec<(String, Tensor)>,
    pub meta: BTreeMap<String, String>,
}

impl Snapshot {
    pub fn read(path: &Path) -> Result<Self, StateError> {
        let ck = dyronet_ckpt::read(path)?;
        let content = |message: String| StateError::Content {
            path: path.display().to_string(),
            message,
        };
        if ck.meta.get("format").map(String::as_str) != Some("dyronet-train-state/1") {
            return Err(content(
                "not a dyronet training snapshot (no format = dyronet-train-state/1)".into(),
            ));
        }
        let mut s = Self {
            model: Vec::new(),
            ema: Vec::new(),
            ema_updates: 0,
            optim: Vec::new(),
            meta: ck.meta.clone(),
        };
        for (k, t) in &ck.tensors {
            let v = to_tensor(t);
            if let Some(n) = k.strip_prefix(MODEL) {
                s.model.push((n.to_string(), v));
            } else if let Some(n) = k.strip_prefix(EMA) {
                s.ema.push((n.to_string(), v));
            } else if let Some(n) = k.strip_prefix(OPTIM) {
                s.optim.push((n.to_string(), v));
            } else {
                return Err(content(format!("unexpected entry {k}")));
            }
        }
        if let Some(u) = ck.meta.get("ema_updates") {
            s.ema_updates = u
                .parse()
                .map_err(|_| content(format!("bad ema_updates {u}")))?;
        }
        Ok(s)
    }

    /// Copy the model tensors into `vs` (every variable must be present, shapes must agree).
    pub fn restore_model(&self, vs: &nn::VarStore) -> Result<(), String> {
        let mut vars = vs.variables();
        tch::no_grad(|| {
            for (k, t) in &self.model {
                let Some(mut v) = vars.remove(k) else {
                    return Err(format!("snapshot has {k}, the model does not"));
                };
                if v.size() != t.size() {
                    return Err(format!(
                        "{k}: snapshot {:?} vs model {:?}",
                        t.size(),
                        v.size()
                    ));
                }
                v.copy_(&t.to_kind(v.kind()));
            }
            Ok(())
        })?;
        if !vars.is_empty() {
            let mut missing: Vec<String> = vars.into_keys().collect();
            missing.sort();
            return Err(format!(
                "snapshot lacks {} model variable(s): {}",
                missing.len(),
                missing.join(", ")
            ));
        }
        Ok(())
    }

    /// A metadata value parsed as `T`.
    pub fn meta_as<T: std::str::FromStr>(&self, key: &str) -> Option<T> {
        self.meta.get(key)?.parse().ok()
    }
}
