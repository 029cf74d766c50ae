//! The MoE baseline at inference (SPEC §2.3): the gate (a network of the router's shape whose
//! softmax gives one weight per branch: the bank's trained router by default, or an independently
//! trained gate) and the combination of the branches' decoded outputs by
//! those weights. The gate's training form lives with the trainer (`dyronet_train::dyronet`).

use std::path::Path;

use tch::{nn, Device, Tensor};

use crate::router::{RouterConfig, SpeedRouter};
use crate::RouterError;

/// A loaded MoE gate (same shape as the router, keys `speed_detector.*`).
#[derive(Debug)]
pub struct Gate {
    pub net: SpeedRouter,
    pub vs: nn::VarStore,
}

impl Gate {
    /// Load a gate's weights onto `device`.
    pub fn load(path: &Path, config: RouterConfig, device: Device) -> Result<Self, RouterError> {
        let mut vs = nn::VarStore::new(device);
        let net = SpeedRouter::new(&vs.root(), config);
        let ck = dyronet_ckpt::read(path)?;
        dyronet_nn::load_checkpoint(&mut vs, &ck, true)?;
        Ok(Self { net, vs })
    }

    /// The trained router as the gate (SPEC §2.3: the MoE baseline's default gate is the
    /// DyRoNet router's weights): a copy of its weights, on the router's device.
    pub fn from_router(
        router: &crate::bank::LoadedRouter,
        config: RouterConfig,
    ) -> Result<Self, RouterError> {
        let mut vs = nn::VarStore::new(router.vs.device());
        let net = SpeedRouter::new(&vs.root(), config);
        vs.copy(&router.vs)?;
        Ok(Self { net, vs })
    }
}

/// The MoE combination of decoded outputs (SPEC §2.3): `Σ_k w_k · decoded_k`, each `[A, 5 + C]`
/// (boxes in input pixels, sigmoid scores), before NMS.
pub fn moe_combine(decoded: &[Tensor], weights: &[f32]) -> Result<Tensor, RouterError> {
    if decoded.is_empty() || decoded.len() != weights.len() {
        return Err(RouterError::Shape(format!(
            "MoE: {} outputs, {} weights",
            decoded.len(),
            weights.len()
        )));
    }
    let mut acc = &decoded[0] * f64::from(weights[0]);
    for (d, &w) in decoded.iter().zip(weights).skip(1) {
        if d.size() != decoded[0].size() {
            return Err(RouterError::Shape(format!(
                "MoE: branch outputs {:?} and {:?} differ (same input size and strides needed)",
                decoded[0].size(),
                d.size()
            )));
        }
        // Branches placed on different devices: summed on the first one's.
        acc += d.to_device(acc.device()) * f64::from(w);
    }
    Ok(acc)
}
