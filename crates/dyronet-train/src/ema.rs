//! Exponential moving average of the weights (YOLOX `ModelEMA`): decay
//! `d(u) = 0.9998 · (1 − e^{−u/2000})` at the u-th update; every floating-point entry of the
//! state (parameters and BatchNorm running statistics) is averaged.

use tch::{nn, Tensor};

/// The EMA copy of a model's state.
#[derive(Debug)]
pub struct Ema {
    pub decay: f64,
    /// Ramp length (2000 updates).
    pub tau: f64,
    pub updates: u64,
    /// (name, averaged tensor), sorted by name.
    shadow: Vec<(String, Tensor)>,
}

impl Ema {
    /// Start from the current weights of `vs` (a deep copy). `include` picks the entries (SPEC
    /// F10: the branch and LoRA parameters, not the router).
    pub fn new(vs: &nn::VarStore, include: impl Fn(&str) -> bool) -> Self {
        let mut shadow: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(n, t)| include(n) && t.is_floating_point())
            .map(|(n, t)| (n, t.detach().copy()))
            .collect();
        shadow.sort_by(|a, b| a.0.cmp(&b.0));
        Self {
            decay: 0.9998,
            tau: 2000.0,
            updates: 0,
            shadow,
        }
    }

    /// The decay of the next update.
    pub fn next_decay(&self) -> f64 {
        self.decay * (1.0 - (-((self.updates + 1) as f64) / self.tau).exp())
    }

    /// One update from the live weights: `v ← d·v + (1 − d)·w`.
    pub fn update(&mut self, vs: &nn::VarStore) {
        let d = self.next_decay();
        self.updates += 1;
        let live = vs.variables();
        tch::no_grad(|| {
            for (n, v) in &mut self.shadow {
                if let Some(w) = live.get(n) {
                    let _ = v.g_mul_scalar_(d).g_add_(&(w.detach() * (1.0 - d)));
                }
            }
        });
    }

    /// The averaged tensors (for evaluation and checkpoints).
    pub fn state(&self) -> &[(String, Tensor)] {
        &self.shadow
    }

    /// Replace the averaged tensors (resume); every name must be known and shapes must agree.
    pub fn load_state(&mut self, state: Vec<(String, Tensor)>, updates: u64) -> Result<(), String> {
        for (n, t) in state {
            let Some((_, v)) = self.shadow.iter_mut().find(|(k, _)| *k == n) else {
                return Err(format!("EMA state for unknown entry {n}"));
            };
            if v.size() != t.size() {
                return Err(format!("EMA {n}: shape {:?} vs {:?}", t.size(), v.size()));
            }
            tch::no_grad(|| v.copy_(&t));
        }
        self.updates = updates;
        Ok(())
    }

    /// Copy the averaged weights into `vs` (e.g. an evaluation copy of the model).
    pub fn copy_to(&self, vs: &nn::VarStore) {
        let live = vs.variables();
        tch::no_grad(|| {
            for (n, v) in &self.shadow {
                if let Some(w) = live.get(n) {
                    let mut w = w.shallow_clone();
                    w.copy_(v);
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn follows_the_yolox_formula() {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = vs.root().zeros("w", &[2]);
        let mut ema = Ema::new(&vs, |_| true);
        let mut expected = 0.0f64;
        for u in 1..=5u64 {
            tch::no_grad(|| {
                let mut w = w.shallow_clone();
                let _ = w.fill_(u as f64);
            });
            let d = 0.9998 * (1.0 - (-(u as f64) / 2000.0).exp());
            expected = d * expected + (1.0 - d) * u as f64;
            ema.update(&vs);
        }
        let got = ema.state()[0].1.to_kind(Kind::Double).double_value(&[0]);
        assert!(
            (got - expected).abs() < 1e-5 * expected.abs().max(1.0),
            "{got} vs {expected}"
        );
        assert_eq!(ema.updates, 5);
    }
}
