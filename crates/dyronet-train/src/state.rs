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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::SgdConfig;
    use tch::{nn::Module, Device, Kind};

    fn net(vs: &nn::VarStore) -> nn::Linear {
        nn::linear(vs.root() / "fc", 3, 2, Default::default())
    }

    /// A snapshot holds CPU tensors whatever device the run used (they go through plain host
    /// bytes), and restoring copies every part into the destination's device.
    #[test]
    fn snapshots_are_host_tensors_restored_onto_the_runs_device() {
        let dir = std::env::temp_dir().join(format!("dyronet-state-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("state.safetensors");
        let vs = nn::VarStore::new(Device::Cpu);
        let fc = net(&vs);
        let mut sgd = Sgd::new(&vs, SgdConfig::default());
        let x = Tensor::ones([4, 3], (Kind::Float, vs.device()));
        fc.forward(&x).sum(Kind::Float).backward();
        sgd.step(0.1);
        let mut ema = Ema::new(&vs, |_| true);
        ema.update(&vs);
        let mut meta = BTreeMap::new();
        meta.insert("iteration".into(), "1".into());
        save(&path, &vs, Some(&ema), &sgd, meta).expect("save");

        let snap = Snapshot::read(&path).expect("read");
        let shallow = |v: &[(String, Tensor)]| -> Vec<(String, Tensor)> {
            v.iter()
                .map(|(k, t)| (k.clone(), t.shallow_clone()))
                .collect()
        };
        assert!(!snap.model.is_empty() && !snap.ema.is_empty() && !snap.optim.is_empty());
        for (k, t) in snap.model.iter().chain(&snap.ema).chain(&snap.optim) {
            assert_eq!(t.device(), Device::Cpu, "{k}");
        }
        assert_eq!(snap.ema_updates, 1);

        // Restore into a fresh run (its VarStore's device is where everything must land).
        let vs2 = nn::VarStore::new(Device::Cpu);
        let _fc2 = net(&vs2);
        snap.restore_model(&vs2).expect("restore");
        let mut sgd2 = Sgd::new(&vs2, SgdConfig::default());
        sgd2.load_state(shallow(&snap.optim)).expect("optim");
        let mut ema2 = Ema::new(&vs2, |_| true);
        ema2.load_state(shallow(&snap.ema), snap.ema_updates)
            .expect("ema");
        let a = vs.variables();
        for (k, v) in vs2.variables() {
            assert_eq!(v.device(), vs2.device(), "{k}");
            assert!(v.equal(&a[&k]), "{k} restored exactly");
        }
        for ((k, got), (_, want)) in sgd2.state().iter().zip(sgd.state().iter()) {
            assert_eq!(got.device(), vs2.device(), "{k}");
            assert!(got.equal(want), "momentum {k}");
        }
        for ((k, got), (_, want)) in ema2.state().iter().zip(ema.state()) {
            assert_eq!(got.device(), vs2.device(), "{k}");
            assert!(got.equal(want), "ema {k}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
