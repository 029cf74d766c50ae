//! `--precision f32|f16|bf16` and `--no-fuse`: the inference form of the networks a command runs
//! (one flattened argument group for detect, verify, bench latency, stream run, eval dyronet and
//! demo).

use clap::Args;
use dyronet_nn::precision::{Inference, Precision};
use dyronet_router::Bank;

#[derive(Debug, Clone, Args)]
pub struct PrecisionArgs {
    /// Inference precision. f32 (default): BatchNorm folded into the convs, RepConv fused into
    /// one 3x3 conv, LoRA merged. bf16: the same, weights and activations in bfloat16 — on CUDA,
    /// or on a CPU with AVX512-BF16 / AMX-BF16 (elsewhere libtorch emulates it, slower than
    /// f32). f16: CUDA only (libtorch's CPU float16 convolutions are not a fast path). The head's
    /// outputs are cast back to f32 before decoding and NMS; the router stays f32.
    #[arg(long, default_value = "f32", value_name = "f32|f16|bf16", value_parser = parse_precision)]
    pub precision: Precision,
    /// Keep the f32 training form (BatchNorm unfolded, RepConv two-branch) as a comparison
    /// baseline: only with --precision f32.
    #[arg(long)]
    pub no_fuse: bool,
    /// Hold the fused conv weights channels-last (NHWC strides), the layout oneDNN's and
    /// cuDNN's fastest convolutions read; activations follow from the first conv on. The same
    /// values up to the kernels' rounding (verify checks it against the fixtures); the speed
    /// differs by machine: measure with `dyronet bench forward --channels-last`. Not with
    /// --no-fuse.
    #[arg(long, conflicts_with = "no_fuse")]
    pub channels_last: bool,
}

fn parse_precision(s: &str) -> Result<Precision, String> {
    s.parse().map_err(|e: dyronet_nn::NnError| e.to_string())
}

impl PrecisionArgs {
    pub fn inference(&self) -> Inference {
        Inference::new(self.precision, !self.no_fuse).with_channels_last(self.channels_last)
    }

    /// Every branch of `bank` in the inference form (see [`Bank::prepare_inference`]); prints a
    /// warning for bf16 on a CPU without bf16 instructions.
    pub fn prepare_bank(&self, mut bank: Bank) -> anyhow::Result<Bank> {
        let inf = self.inference();
        if let Some(b) = bank.branches.first() {
            if let Some(note) = inf.note(b.detector.vs.device()) {
                crate::report::warn(&note);
            }
        }
        bank.prepare_inference(inf)
            .map_err(|e| anyhow::anyhow!("inference form {inf}: {e}"))?;
        Ok(bank)
    }
}
