//! SGD exactly as `torch.optim.SGD` (momentum, dampening 0, optional Nesterov, decoupled-free
//! L2 weight decay added to the gradient) with YOLOX's three parameter groups, and a state that
//! checkpoints save and restore.

use std::collections::BTreeMap;

use tch::{nn, Tensor};

/// Which group a parameter belongs to (YOLOX `get_optimizer`, plus LoRA per SPEC F2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Group {
    /// BatchNorm weights: no weight decay (YOLOX `pg0`).
    BnWeight,
    /// Conv / linear weights and LoRA matrices: weight decay (YOLOX `pg1`; `lora_A`/`lora_B` are
    /// added here explicitly, which YOLOX's attribute-based rule would miss).
    Decay,
    /// Biases (conv and BatchNorm): no weight decay (YOLOX `pg2`).
    Bias,
}

impl Group {
    pub fn name(self) -> &'static str {
        match self {
            Self::BnWeight => "bn_weight",
            Self::Decay => "weight",
            Self::Bias => "bias",
        }
    }
}

/// Classify a variable by name: `*.bias` → Bias; `X.weight` where `X.running_mean` exists → BN
/// weight; everything else trainable (conv weights, `lora_A`, `lora_B`) → Decay.
pub fn group_of(name: &str, all: &BTreeMap<String, Tensor>) -> Group {
    if name.ends_with(".bias") || name == "bias" {
        return Group::Bias;
    }
    if let Some(m) = name.strip_suffix(".weight") {
        if all.contains_key(&format!("{m}.running_mean")) {
            return Group::BnWeight;
        }
    }
    Group::Decay
}

/// Hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SgdConfig {
    pub momentum: f64,
    pub nesterov: bool,
    /// Applied to [`Group::Decay`] only.
    pub weight_decay: f64,
}

impl Default for SgdConfig {
    /// YOLOX / StreamYOLO: momentum 0.9, Nesterov, weight decay 5e-4.
    fn default() -> Self {
        Self {
            momentum: 0.9,
            nesterov: true,
            weight_decay: 5e-4,
        }
    }
}

/// SGD over the variables of a VarStore that require grad.
#[derive(Debug)]
pub struct Sgd {
    pub config: SgdConfig,
    /// (name, group, parameter), sorted by name.
    params: Vec<(String, Group, Tensor)>,
    /// Momentum buffers by name (created at a parameter's first step, as torch does).
    buffers: BTreeMap<String, Tensor>,
}

impl Sgd {
    /// Every variable of `vs` that requires grad, grouped by [`group_of`].
    pub fn new(vs: &nn::VarStore, config: SgdConfig) -> Self {
        let all: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
        let params = all
            .iter()
            .filter(|(_, t)| t.requires_grad())
            .map(|(n, t)| (n.clone(), group_of(n, &all), t.shallow_clone()))
            .collect();
        Self {
            config,
            params,
            buffers: BTreeMap::new(),
        }
    }

    /// Parameter names per group.
    pub fn groups(&self) -> BTreeMap<Group, Vec<&str>> {
        let mut g: BTreeMap<Group, Vec<&str>> = BTreeMap::new();
        for (n, grp, _) in &self.params {
            g.entry(*grp).or_default().push(n);
        }
        g
    }

    pub fn zero_grad(&mut self) {
        for (_, _, p) in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.detach_().zero_();
            }
        }
    }

    /// One step at learning rate `lr`. Parameters without a gradient are left untouched (no
    /// decay, no momentum), as in torch.
    pub fn step(&mut self, lr: f64) {
        let SgdConfig {
            momentum,
            nesterov,
            weight_decay,
        } = self.config;
        // Scaled adds as fused addcmul with a 0-dim factor (one pass over memory each, like torch's
        // `add(other, alpha)`), instead of a separate multiply and add.
        let factor = |v: f64, p: &Tensor| Tensor::scalar_tensor(v, (p.kind(), p.device()));
        tch::no_grad(|| {
            for (name, group, p) in &mut self.params {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let mut d_p = if *group == Group::Decay && weight_decay != 0.0 {
                    g.addcmul(&*p, &factor(weight_decay, p))
                } else {
                    g.shallow_clone()
                };
                if momentum != 0.0 {
                    let buf = match self.buffers.get_mut(name) {
                        Some(buf) => {
                            let _ = buf.g_mul_scalar_(momentum).g_add_(&d_p);
                            buf.shallow_clone()
                        }
                        None => {
                            let buf = d_p.detach().copy();
                            self.buffers.insert(name.clone(), buf.shallow_clone());
                            buf
                        }
                    };
                    d_p = if nesterov {
                        d_p.addcmul(&buf, &factor(momentum, p))
                    } else {
                        buf
                    };
                }
                let _ = p.addcmul_(&d_p, &factor(-lr, p));
            }
        });
    }

    /// The momentum buffers (for checkpoints).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.buffers
            .iter()
            .map(|(k, v)| (k.clone(), v.shallow_clone()))
            .collect()
    }

    /// Restore the momentum buffers; unknown names are an error.
    pub fn load_state(&mut self, state: Vec<(String, Tensor)>) -> Result<(), String> {
        self.buffers.clear();
        for (k, v) in state {
            let Some((_, _, p)) = self.params.iter().find(|(n, _, _)| *n == k) else {
                return Err(format!("optimiser state for unknown parameter {k}"));
            };
            if p.size() != v.size() {
                return Err(format!(
                    "optimiser state {k}: shape {:?} vs parameter {:?}",
                    v.size(),
                    p.size()
                ));
            }
            self.buffers
                .insert(k, v.to_kind(p.kind()).to_device(p.device()));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::OptimizerConfig;
    use tch::{Device, Kind};

    fn loss_of(vs: &nn::VarStore, x: &Tensor) -> Tensor {
        let v = vs.variables();
        let w = &v["lin.weight"];
        let y = x.matmul(&w.tr());
        let y = match v.get("lin.bias") {
            Some(b) => y + b,
            None => y,
        };
        (y.tanh() - 0.3).square().sum(Kind::Float)
    }

    /// Our SGD against libtorch's own `torch::optim::SGD` (through tch) on the same problem.
    fn compare(with_bias: bool, wd: f64) {
        // The global libtorch RNG is shared with tests running on other threads, so both stores
        // get their values from one draw: the second is a copy of the first, not a re-seeded draw.
        let x = Tensor::randn([5, 4], (Kind::Float, Device::Cpu));
        let make = || {
            let vs = nn::VarStore::new(Device::Cpu);
            let root = vs.root();
            let _w = (&root / "lin").randn("weight", &[3, 4], 0.0, 0.5);
            if with_bias {
                let _b = (&root / "lin").randn("bias", &[3], 0.0, 0.5);
            }
            vs
        };
        let ours_vs = make();
        let mut ref_vs = make();
        ref_vs.copy(&ours_vs).expect("copy");
        let cfg = SgdConfig {
            momentum: 0.9,
            nesterov: true,
            weight_decay: wd,
        };
        let mut ours = Sgd::new(&ours_vs, cfg);
        let mut reference = nn::Sgd {
            momentum: 0.9,
            dampening: 0.0,
            wd: if with_bias { 0.0 } else { wd },
            nesterov: true,
        }
        .build(&ref_vs, 0.05)
        .expect("sgd");
        for i in 0..7 {
            let lr = 0.05 * (1.0 + i as f64) / 7.0;
            ours.zero_grad();
            loss_of(&ours_vs, &x).backward();
            ours.step(lr);
            reference.zero_grad();
            reference.set_lr(lr);
            loss_of(&ref_vs, &x).backward();
            reference.step();
        }
        let a = ours_vs.variables();
        let b = ref_vs.variables();
        for (k, t) in &a {
            let d = (t - &b[k]).abs().max().double_value(&[]);
            assert!(d < 1e-6, "{k}: {d}");
        }
    }

    #[test]
    fn matches_libtorch_sgd_nesterov_with_decay() {
        // Only a weight: the decay group.
        compare(false, 5e-4);
    }

    #[test]
    fn biases_get_no_decay() {
        // With a bias, our bias gets no decay; compare against libtorch with wd = 0 for both, so
        // set our decay to 0 too for the weight to agree.
        compare(true, 0.0);
        let vs = nn::VarStore::new(Device::Cpu);
        let r = vs.root();
        let _ = (&r / "conv").randn("weight", &[2, 2], 0.0, 1.0);
        let _ = (&r / "bn").randn("weight", &[2], 0.0, 1.0);
        let _ = (&r / "bn").randn("bias", &[2], 0.0, 1.0);
        let _ = (&r / "bn").zeros_no_train("running_mean", &[2]);
        let _ = (&r / "x").randn("lora_A", &[2, 2], 0.0, 1.0);
        let g = Sgd::new(&vs, SgdConfig::default());
        let groups = g.groups();
        assert_eq!(groups[&Group::Decay], vec!["conv.weight", "x.lora_A"]);
        assert_eq!(groups[&Group::BnWeight], vec!["bn.weight"]);
        assert_eq!(groups[&Group::Bias], vec!["bn.bias"]);
    }

    #[test]
    fn state_round_trips() {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = vs.root().randn("w", &[3], 0.0, 1.0);
        let mut o = Sgd::new(&vs, SgdConfig::default());
        (&w * &w).sum(Kind::Float).backward();
        o.step(0.1);
        let st = o.state();
        assert_eq!(st.len(), 1);
        let mut o2 = Sgd::new(&vs, SgdConfig::default());
        o2.load_state(st).expect("load");
        assert!(o2
            .load_state(vec![(
                "nope".into(),
                Tensor::zeros([3], (Kind::Float, Device::Cpu))
            )])
            .is_err());
    }
}
