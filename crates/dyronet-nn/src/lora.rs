//! LoRA with loralib 0.1.2 `ConvLoRA` semantics (SPEC §3.10), so upstream DyRoNet LoRA
//! checkpoints interoperate.
//!
//! A conv at module path `X` with weight `W [out, in/g, k, k]` becomes `X.conv.weight`,
//! `X.conv.bias` (if any), `X.lora_A [r·k, in·k]` (kaiming-uniform a = √5) and
//! `X.lora_B [(out/g)·k, r·k]` (zeros). `ΔW = (B·A)` reinterpreted row-major as `W`'s shape,
//! scaled by α/r. Unmerged forward: `conv(x, W + ΔW·α/r, bias)`; merged: `W` holds the sum.
//!
//! Wrapping happens when the model is built: every [`crate::conv::Conv2d`] created inside
//! [`build_with_lora`] whose module path matches the include patterns (and none of the excludes)
//! is wrapped. The returned [`LoraSet`] merges / unmerges all adapters, marks what trains, and
//! produces the checkpoints (adapters alone in DyRoNet's format, or merged plain weights).
//!
//! ```no_run
//! # use dyronet_nn::lora::{build_with_lora, LoraSpec};
//! # use tch::nn;
//! let vs = nn::VarStore::new(tch::Device::Cpu);
//! let (conv, set) = build_with_lora(&LoraSpec::default(), || {
//!     dyronet_nn::BaseConv::new(&(vs.root() / "stem"), 3, 16, 3, 1)
//! });
//! assert_eq!(set.len(), 1); // `stem.conv.conv.weight`, `stem.conv.lora_A`, `stem.conv.lora_B`
//! ```

use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use dyronet_ckpt::Checkpoint;
use tch::{nn, Tensor};

/// What to wrap and how.
#[derive(Debug, Clone, PartialEq)]
pub struct LoraSpec {
    /// Rank r (DyRoNet's scripts: 32).
    pub rank: i64,
    /// α (DyRoNet hard-codes 2); scaling = α / r.
    pub alpha: f64,
    /// Module-path globs (`*` matches any run of characters) a conv must match to be wrapped.
    pub include: Vec<String>,
    /// Module-path globs that keep a conv plain even when included.
    pub exclude: Vec<String>,
}

impl Default for LoraSpec {
    /// r = 32, α = 2, every conv (DyRoNet's `convert_model_to_lora`).
    fn default() -> Self {
        Self {
            rank: 32,
            alpha: 2.0,
            include: vec!["*".into()],
            exclude: Vec::new(),
        }
    }
}

impl LoraSpec {
    pub fn with_rank(rank: i64) -> Self {
        Self {
            rank,
            ..Self::default()
        }
    }

    /// Whether the conv at module path `path` is wrapped.
    pub fn matches(&self, path: &str) -> bool {
        self.include.iter().any(|g| glob(g, path)) && !self.exclude.iter().any(|g| glob(g, path))
    }
}

/// `*`-only glob match over the whole string.
fn glob(pattern: &str, s: &str) -> bool {
    let parts: Vec<&str> = pattern.split('*').collect();
    if parts.len() == 1 {
        return pattern == s;
    }
    let (first, last) = (parts[0], parts[parts.len() - 1]);
    if !s.starts_with(first) || s.len() < first.len() + last.len() || !s.ends_with(last) {
        return false;
    }
    let mut rest = &s[first.len()..s.len() - last.len()];
    for mid in &parts[1..parts.len() - 1] {
        match rest.find(mid) {
            Some(i) => rest = &rest[i + mid.len()..],
            None => return false,
        }
    }
    true
}

/// One wrapped conv, as the set sees it (shared handles with the model's conv).
#[derive(Debug)]
pub struct LoraLayer {
    /// Module path X (the conv's plain key prefix).
    pub path: String,
    /// The base weight `X.conv.weight` (merged in place).
    pub weight: Tensor,
    pub a: Tensor,
    pub b: Tensor,
    pub scaling: f64,
    pub(crate) merged: Arc<AtomicBool>,
    /// Kernel size.
    pub k: i64,
}

impl LoraLayer {
    /// `ΔW · α/r` in `W`'s shape.
    pub fn scaled_delta(&self) -> Tensor {
        delta(&self.b, &self.a, &self.weight.size()) * self.scaling
    }

    /// Adapter parameters: r·k·(in·k + out/g·k).
    pub fn num_params(&self) -> i64 {
        (self.a.numel() + self.b.numel()) as i64
    }
}

/// `(B·A)` viewed row-major as `shape` (loralib's `.view(conv.weight.shape)`).
pub(crate) fn delta(b: &Tensor, a: &Tensor, shape: &[i64]) -> Tensor {
    b.mm(a).view(shape)
}

struct Scope {
    spec: LoraSpec,
    layers: Vec<LoraLayer>,
}

thread_local! {
    static SCOPES: RefCell<Vec<Scope>> = const { RefCell::new(Vec::new()) };
}

/// Pops the scope even when the builder panics.
struct ScopeGuard;

impl Drop for ScopeGuard {
    fn drop(&mut self) {
        SCOPES.with(|s| {
            s.borrow_mut().pop();
        });
    }
}

/// Build a model with every matching conv LoRA-wrapped; returns the model and its adapters.
pub fn build_with_lora<T>(spec: &LoraSpec, build: impl FnOnce() -> T) -> (T, LoraSet) {
    assert!(spec.rank > 0, "LoRA rank must be positive");
    SCOPES.with(|s| {
        s.borrow_mut().push(Scope {
            spec: spec.clone(),
            layers: Vec::new(),
        })
    });
    let guard = ScopeGuard;
    let model = build();
    let layers = SCOPES.with(|s| {
        s.borrow_mut()
            .last_mut()
            .map(|sc| std::mem::take(&mut sc.layers))
            .unwrap_or_default()
    });
    drop(guard);
    (
        model,
        LoraSet {
            spec: spec.clone(),
            layers,
        },
    )
}

/// (rank, α) when a conv at `path` is built inside a LoRA scope that matches it.
pub(crate) fn active_for(path: &str) -> Option<(i64, f64)> {
    SCOPES.with(|s| {
        s.borrow()
            .last()
            .filter(|sc| sc.spec.matches(path))
            .map(|sc| (sc.spec.rank, sc.spec.alpha))
    })
}

pub(crate) fn register(layer: LoraLayer) {
    SCOPES.with(|s| {
        if let Some(sc) = s.borrow_mut().last_mut() {
            sc.layers.push(layer);
        }
    });
}

/// Which biases train with the adapters (loralib `mark_only_lora_as_trainable(bias=...)`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoraBias {
    /// Every parameter whose name contains `bias` (conv and BatchNorm biases): DyRoNet 2-branch.
    All,
    /// Only `lora_*`.
    None,
}

/// The adapters of one model.
#[derive(Debug)]
pub struct LoraSet {
    pub spec: LoraSpec,
    pub layers: Vec<LoraLayer>,
}

impl LoraSet {
    pub fn len(&self) -> usize {
        self.layers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.layers.is_empty()
    }

    /// Total adapter parameters.
    pub fn num_params(&self) -> i64 {
        self.layers.iter().map(LoraLayer::num_params).sum()
    }

    /// Whether every adapter is merged into its weight.
    pub fn is_merged(&self) -> bool {
        self.layers.iter().all(|l| l.merged.load(Ordering::Acquire))
    }

    /// `W += ΔW·α/r` for every unmerged adapter (loralib's `eval()`); convs then run plain.
    pub fn merge(&self) {
        tch::no_grad(|| {
            for l in &self.layers {
                if !l.merged.load(Ordering::Acquire) {
                    let mut w = l.weight.shallow_clone();
                    let _ = w.g_add_(&l.scaled_delta());
                    l.merged.store(true, Ordering::Release);
                }
            }
        });
    }

    /// `W −= ΔW·α/r` for every merged adapter (loralib's `train()`), to continue training.
    pub fn unmerge(&self) {
        tch::no_grad(|| {
            for l in &self.layers {
                if l.merged.load(Ordering::Acquire) {
                    let mut w = l.weight.shallow_clone();
                    let _ = w.g_sub_(&l.scaled_delta());
                    l.merged.store(false, Ordering::Release);
                }
            }
        });
    }

    /// Freeze everything in `vs` except the adapters (and the biases with [`LoraBias::All`]).
    /// Returns the names of the trainable variables, sorted.
    pub fn mark_only_lora_trainable(&self, vs: &nn::VarStore, bias: LoraBias) -> Vec<String> {
        let mut names = Vec::new();
        for (name, t) in vs.variables() {
            let train = name.contains("lora_") || (bias == LoraBias::All && name.contains("bias"));
            // Buffers (running statistics) never require grad.
            if t.requires_grad() || train {
                let _ = t.set_requires_grad(train);
            }
            if train {
                names.push(name);
            }
        }
        names.sort();
        names
    }

    /// The LoRA checkpoint as DyRoNet's 2-branch trainer saves it: every `lora_*` key, every key
    /// containing `bias` (with [`LoraBias::All`]), and every BatchNorm `running_mean` /
    /// `running_var`. Sorted by name.
    pub fn adapter_state(&self, vs: &nn::VarStore, bias: LoraBias) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(n, _)| {
                n.contains("lora_")
                    || (bias == LoraBias::All && n.contains("bias"))
                    || n.ends_with("running_mean")
                    || n.ends_with("running_var")
            })
            .collect();
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// The full model as a plain (unwrapped) state_dict with the adapters merged into the
    /// weights: `X.conv.weight` → `X.weight` (= W + ΔW·α/r whatever the merge state), no
    /// `lora_*`. Loads into the same model built without LoRA.
    pub fn merged_state(&self, vs: &nn::VarStore) -> Vec<(String, Tensor)> {
        let wrapped: std::collections::HashMap<String, &LoraLayer> =
            self.layers.iter().map(|l| (l.path.clone(), l)).collect();
        let mut out = Vec::new();
        tch::no_grad(|| {
            for (name, t) in vs.variables() {
                if name.contains("lora_") {
                    continue;
                }
                let plain = unwrap_key(&name, &wrapped);
                let value = match plain.strip_suffix(".weight").and_then(|x| wrapped.get(x)) {
                    Some(l) if !l.merged.load(Ordering::Acquire) => &t + l.scaled_delta(),
                    _ => t.copy(),
                };
                out.push((plain, value.detach()));
            }
        });
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// A plain checkpoint (keys `X.weight`, `X.bias`) renamed to the wrapped layout
    /// (`X.conv.weight`, `X.conv.bias`) for the wrapped convs, so a base checkpoint loads into a
    /// LoRA-built model (DyRoNet loads the branch weights before wrapping; same result).
    pub fn wrap_checkpoint_keys(&self, ck: &Checkpoint) -> Checkpoint {
        let wrapped: std::collections::HashSet<&str> =
            self.layers.iter().map(|l| l.path.as_str()).collect();
        let tensors = ck
            .tensors
            .iter()
            .map(|(k, t)| {
                let renamed = ["weight", "bias"].iter().find_map(|leaf| {
                    let m = k.strip_suffix(leaf)?.strip_suffix('.')?;
                    wrapped.contains(m).then(|| format!("{m}.conv.{leaf}"))
                });
                (renamed.unwrap_or_else(|| k.clone()), t.clone())
            })
            .collect();
        Checkpoint {
            format: ck.format.clone(),
            tensors,
            meta: ck.meta.clone(),
        }
    }
}

/// `X.conv.weight` / `X.conv.bias` of a wrapped conv X → `X.weight` / `X.bias`.
fn unwrap_key(name: &str, wrapped: &std::collections::HashMap<String, &LoraLayer>) -> String {
    for leaf in ["weight", "bias"] {
        if let Some(x) = name
            .strip_suffix(leaf)
            .and_then(|m| m.strip_suffix(".conv."))
        {
            if wrapped.contains_key(x) {
                return format!("{x}.{leaf}");
            }
        }
    }
    name.to_string()
}

#[cfg(test)]
mod tests {
    use super::glob;

    #[test]
    fn globs() {
        assert!(glob("*", "a.b"));
        assert!(glob("backbone.*", "backbone.x.conv"));
        assert!(!glob("backbone.*", "head.x"));
        assert!(glob("*jian*", "backbone.jian2.conv"));
        assert!(glob("*.conv", "a.conv"));
        assert!(!glob("*.conv", "a.conv2"));
        assert!(glob("head.stems.0.conv", "head.stems.0.conv"));
        assert!(!glob("a*b*c", "acb"));
    }
}
