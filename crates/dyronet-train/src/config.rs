//! The training recipe (`configs/train/*.toml`), resolved and saved in the run directory.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::schedule::ScheduleKind;

/// A whole recipe. Every table but `[model]` and `[data]` has defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub model: ModelConfig,
    pub data: DataConfig,
    #[serde(default)]
    pub optim: OptimConfig,
    #[serde(default)]
    pub loss: LossSettings,
    #[serde(default)]
    pub lora: Option<LoraConfig>,
    #[serde(default)]
    pub run: RunConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// yolox | streamyolo | longshortnet
    pub family: String,
    /// nano | tiny | s | m | l | nano-fixture
    pub scale: String,
    /// Number of classes (Argoverse-HD: 8).
    #[serde(default = "default_classes")]
    pub num_classes: i64,
    /// Initial weights (.pth / .safetensors). Keys that do not fit (e.g. a COCO checkpoint's
    /// 80-class preds) are reported and keep their fresh initialisation.
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// "train" (BatchNorm statistics update) or "frozen" (BatchNorm in eval mode).
    #[serde(default = "default_bn")]
    pub bn: String,
}

fn default_classes() -> i64 {
    8
}
fn default_bn() -> String {
    "train".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Dataset root in the Argoverse-HD layout.
    pub root: PathBuf,
    /// Training split name (`<root>/Argoverse-HD/annotations/<train>.json`).
    #[serde(default = "default_train")]
    pub train: String,
    /// Validation split for the periodic offline-proxy evaluation.
    #[serde(default = "default_val")]
    pub val: String,
    /// Network input size [H, W].
    pub input: [usize; 2],
    /// Horizontal flip probability (shared by the frames of a sample).
    #[serde(default = "default_flip")]
    pub flip_p: f64,
    /// "consistent" (default) or "compat" (upstream's per-frame un-flip quirk).
    #[serde(default = "default_flip_mode")]
    pub flip_mode: String,
    /// Only images whose per-image field `key` equals one of `values` (e.g. weather = ["rainy"]),
    /// or whose numeric field lies in `[min, max)` (e.g. ego_speed_mps from 10: a speed
    /// specialist), train; for LoRA fine-tuning to a subset.
    #[serde(default)]
    pub subset: Option<Subset>,
    /// Validation frames to evaluate (0 = all).
    #[serde(default)]
    pub val_frames: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Subset {
    pub key: String,
    /// The accepted values (strings compared as written; numbers by their JSON text).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub values: Vec<String>,
    /// Numeric range, lower bound included.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min: Option<f64>,
    /// Numeric range, upper bound excluded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max: Option<f64>,
}

impl Subset {
    /// Whether an image's `extra` fields put it in the subset (a missing field never does).
    pub fn accepts(&self, extra: &serde_json::Map<String, serde_json::Value>) -> bool {
        let Some(v) = extra.get(&self.key) else {
            return false;
        };
        if !self.values.is_empty() {
            let text = v.as_str().map_or_else(|| v.to_string(), str::to_string);
            if !self.values.contains(&text) {
                return false;
            }
        }
        if self.min.is_some() || self.max.is_some() {
            let Some(x) = v.as_f64() else {
                return false;
            };
            if self.min.is_some_and(|m| x < m) || self.max.is_some_and(|m| x >= m) {
                return false;
            }
        }
        true
    }

    /// Either values or a range, and a range that is not empty.
    pub fn validate(&self) -> Result<(), String> {
        if self.values.is_empty() && self.min.is_none() && self.max.is_none() {
            return Err(format!(
                "data.subset on \"{}\": give values = [...] or a range (min and/or max)",
                self.key
            ));
        }
        if let (Some(a), Some(b)) = (self.min, self.max) {
            if a >= b || a.is_nan() || b.is_nan() {
                return Err(format!(
                    "data.subset on \"{}\": min {a} must be below max {b}",
                    self.key
                ));
            }
        }
        Ok(())
    }
}

fn default_train() -> String {
    "train".into()
}
fn default_val() -> String {
    "val".into()
}
fn default_flip() -> f64 {
    0.5
}
fn default_flip_mode() -> String {
    "consistent".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    pub batch_size: usize,
    /// lr = lr_per_image × batch size (upstream 0.001 / 64).
    pub lr_per_image: f64,
    pub momentum: f64,
    pub nesterov: bool,
    pub weight_decay: f64,
    pub schedule: ScheduleKind,
    pub warmup_epochs: f64,
    pub min_lr_ratio: f64,
    /// Epochs (an epoch = one pass over the training samples, the last partial batch dropped).
    pub epochs: u64,
    /// Stop after this many iterations in all (0 = epochs × iterations per epoch). The schedule
    /// spans `epochs` either way.
    pub max_iters: u64,
    pub ema: bool,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            batch_size: 4,
            lr_per_image: 0.001 / 64.0,
            momentum: 0.9,
            nesterov: true,
            weight_decay: 5e-4,
            schedule: ScheduleKind::WarmCos,
            warmup_epochs: 1.0,
            min_lr_ratio: 0.05,
            epochs: 1,
            max_iters: 0,
            ema: true,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossSettings {
    /// TAL parameters: "original" (the branch's own config, project default), "dyronet-upstream"
    /// (0.5 / 1.5 for every size, F12), or "none" (plain YOLOX loss on the future frame).
    pub tal: String,
    /// L1 term on the raw regression (always on with TAL, as upstream).
    pub use_l1: bool,
}

impl Default for LossSettings {
    fn default() -> Self {
        Self {
            tal: "original".into(),
            use_l1: true,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraConfig {
    #[serde(default = "default_rank")]
    pub rank: i64,
    #[serde(default = "default_alpha")]
    pub alpha: f64,
    #[serde(default = "default_include")]
    pub include: Vec<String>,
    #[serde(default)]
    pub exclude: Vec<String>,
    /// "all" (adapters + every bias, DyRoNet's default) or "none" (adapters only).
    #[serde(default = "default_lora_bias")]
    pub bias: String,
}

fn default_rank() -> i64 {
    32
}
fn default_alpha() -> f64 {
    2.0
}
fn default_include() -> Vec<String> {
    vec!["*".into()]
}
fn default_lora_bias() -> String {
    "all".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub seed: u64,
    /// Snapshot every N iterations (and at every epoch end).
    pub checkpoint_every: u64,
    /// Offline-proxy evaluation every N iterations (0 = only at the end of each epoch).
    pub eval_every: u64,
    /// Decoding threads (frames are decoded once and cached).
    pub workers: usize,
    /// libtorch intra-op threads (0 = libtorch's default, one per core). Results depend on the
    /// thread count only through float summation order; a resumed run uses the recipe's value.
    pub threads: usize,
    /// Evaluate once before the first iteration (the baseline of a fine-tuning run).
    pub eval_at_start: bool,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            checkpoint_every: 100,
            eval_every: 0,
            workers: 2,
            threads: 0,
            eval_at_start: false,
        }
    }
}

impl TrainConfig {
    /// Read a recipe; relative paths are resolved against the recipe's directory, made absolute
    /// (the run directory's copy must work from anywhere, e.g. `--resume` from another directory).
    pub fn read(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        let mut c: Self = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        let base = std::fs::canonicalize(if base.as_os_str().is_empty() {
            Path::new(".")
        } else {
            base
        })
        .unwrap_or_else(|_| base.to_path_buf());
        let abs = |p: &Path| {
            if p.is_absolute() {
                p.to_path_buf()
            } else {
                base.join(p)
            }
        };
        c.data.root = abs(&c.data.root);
        if let Some(i) = &c.model.init {
            c.model.init = Some(abs(i));
        }
        c.validate()?;
        Ok(c)
    }

    pub fn validate(&self) -> Result<(), String> {
        let o = &self.optim;
        if o.batch_size == 0 {
            return Err("optim.batch_size must be at least 1".into());
        }
        if !(o.lr_per_image > 0.0 && o.lr_per_image.is_finite()) {
            return Err("optim.lr_per_image must be a positive number".into());
        }
        if o.epochs == 0 {
            return Err("optim.epochs must be at least 1".into());
        }
        if !["train", "frozen"].contains(&self.model.bn.as_str()) {
            return Err(format!(
                "model.bn = {:?}: use \"train\" or \"frozen\"",
                self.model.bn
            ));
        }
        if !["original", "dyronet-upstream", "none"].contains(&self.loss.tal.as_str()) {
            return Err(format!(
                "loss.tal = {:?}: use \"original\", \"dyronet-upstream\" or \"none\"",
                self.loss.tal
            ));
        }
        if !["consistent", "compat"].contains(&self.data.flip_mode.as_str()) {
            return Err(format!(
                "data.flip_mode = {:?}: use \"consistent\" or \"compat\"",
                self.data.flip_mode
            ));
        }
        if let Some(l) = &self.lora {
            if l.rank <= 0 {
                return Err("lora.rank must be positive".into());
            }
            if !["all", "none"].contains(&l.bias.as_str()) {
                return Err(format!("lora.bias = {:?}: use \"all\" or \"none\"", l.bias));
            }
        }
        let [h, w] = self.data.input;
        if h == 0 || w == 0 || h % 32 != 0 || w % 32 != 0 {
            return Err(format!(
                "data.input = [{h}, {w}]: both sides must be positive multiples of 32"
            ));
        }
        Ok(())
    }

    /// The resolved recipe: what the run directory's `config.toml` keeps and `--print-config`
    /// prints ([`resolved_toml`]).
    pub fn to_toml(&self) -> String {
        resolved_toml(self)
    }
}

/// A resolved recipe (every default filled in) as TOML: the one writer of the run directory's
/// `config.toml` and of `dyronet train … --print-config`, for the detector and the DyRoNet trainer.
pub fn resolved_toml<T: Serialize>(config: &T) -> String {
    toml::to_string(config).unwrap_or_else(|e| format!("# cannot serialise: {e}"))
}

#[cfg(test)]
mod tests {
    use super::Subset;

    fn extra(v: serde_json::Value) -> serde_json::Map<String, serde_json::Value> {
        v.as_object().expect("object").clone()
    }

    #[test]
    fn subsets_by_value_and_by_range() {
        let rainy: Subset =
            toml::from_str("key = \"weather\"\nvalues = [\"rainy\"]").expect("toml");
        assert!(rainy.accepts(&extra(serde_json::json!({"weather": "rainy"}))));
        assert!(!rainy.accepts(&extra(serde_json::json!({"weather": "clear"}))));
        assert!(!rainy.accepts(&extra(serde_json::json!({}))));
        let fast: Subset = toml::from_str("key = \"ego_speed_mps\"\nmin = 10.0").expect("toml");
        assert!(fast.validate().is_ok());
        assert!(fast.accepts(&extra(serde_json::json!({"ego_speed_mps": 10.0}))));
        assert!(!fast.accepts(&extra(serde_json::json!({"ego_speed_mps": 9.99}))));
        assert!(!fast.accepts(&extra(serde_json::json!({"ego_speed_mps": "fast"}))));
        let band: Subset = toml::from_str("key = \"s\"\nmin = 1.0\nmax = 5.0").expect("toml");
        assert!(band.accepts(&extra(serde_json::json!({"s": 1.0}))));
        assert!(!band.accepts(&extra(serde_json::json!({"s": 5.0}))));
        let none: Subset = toml::from_str("key = \"s\"").expect("toml");
        assert!(none.validate().expect_err("empty").contains("values"));
        let bad: Subset = toml::from_str("key = \"s\"\nmin = 5.0\nmax = 1.0").expect("toml");
        assert!(bad.validate().expect_err("empty range").contains("below"));
    }
}
