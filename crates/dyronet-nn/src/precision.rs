//! Inference preparation: the numeric precision a model runs in and the [`Fuse`] pass that turns
//! a loaded (training-form) model into its inference form.
//!
//! The inference form of a module is held in the same struct as its training form: every
//! conv → BatchNorm pair is folded into one conv with bias (eval-mode statistics, the layer's own
//! eps), every RepConv into one 3×3 conv, LoRA adapters are merged into the weights (the fused
//! kernel is built from the effective weight `W + ΔW·α/r`), and the fused weights are cast to the
//! precision's dtype. The variables of the `VarStore` are left untouched (still float32, still
//! the checkpoint's keys), so training code, checkpoint saving and parameter counts see the
//! unfused model; only the forward path of a fused module changes. A fused module run in
//! training mode is a programming error and panics (the folded form has no BatchNorm to train).
//!
//! Inputs are cast to the model's dtype at its entry (the Focus stem) and the head's raw outputs
//! are cast back to float32 ([`widen`]), so decoding, NMS and evaluation always run in float32.

use std::fmt;
use std::str::FromStr;

use tch::{Device, Kind, Tensor};

use crate::NnError;

/// The floating-point format of an inference forward.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Precision {
    /// float32 (every device).
    #[default]
    F32,
    /// IEEE float16 (CUDA only: see [`F16_CPU_REASON`]).
    F16,
    /// bfloat16 (CUDA; CPUs, fast only with AVX512-BF16 or AMX-BF16).
    Bf16,
}

/// Why float16 is refused on a CPU device.
pub const F16_CPU_REASON: &str = "libtorch's CPU convolutions have no fast float16 path on CPUs \
without AVX512-FP16 (measured with libtorch 2.11 on an AVX512-BF16/AMX Xeon: a 3x3 conv runs about \
1.5x slower in f16 than in f32, while bf16 runs faster; see bench/results/precision.md), so f16 on a \
CPU costs accuracy and buys no speed: use --precision bf16 (fast with AVX512-BF16/AMX) or f32, \
and f16 on CUDA";

impl Precision {
    pub const ALL: [Precision; 3] = [Precision::F32, Precision::F16, Precision::Bf16];

    /// The libtorch dtype.
    pub fn kind(self) -> Kind {
        match self {
            Self::F32 => Kind::Float,
            Self::F16 => Kind::Half,
            Self::Bf16 => Kind::BFloat16,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
            Self::Bf16 => "bf16",
        }
    }

    /// Whether this is a reduced (16-bit) precision.
    pub fn is_reduced(self) -> bool {
        self != Self::F32
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Precision {
    type Err = NnError;

    /// `f32` | `f16` | `bf16` (also `fp32`, `float32`, `fp16`, `half`, `float16`, `bfloat16`).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "f32" | "fp32" | "float32" | "float" => Ok(Self::F32),
            "f16" | "fp16" | "float16" | "half" => Ok(Self::F16),
            "bf16" | "bfloat16" => Ok(Self::Bf16),
            _ => Err(NnError::Precision(format!(
                "precision {s:?}: expected f32, f16 or bf16"
            ))),
        }
    }
}

/// How a model is prepared for inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Inference {
    pub precision: Precision,
    /// Fold BatchNorm, fuse RepConv, merge LoRA (the inference form). `false` keeps the training
    /// form, which runs in float32 only (a comparison baseline).
    pub fuse: bool,
    /// Hold the fused conv weights channels-last ([`FuseSpec::channels_last`]); needs `fuse`.
    pub channels_last: bool,
}

impl Default for Inference {
    /// float32, fused.
    fn default() -> Self {
        Self {
            precision: Precision::F32,
            fuse: true,
            channels_last: false,
        }
    }
}

impl fmt::Display for Inference {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}{}{}",
            self.precision,
            if self.fuse { " fused" } else { " unfused" },
            if self.channels_last {
                " channels-last"
            } else {
                ""
            }
        )
    }
}

impl Inference {
    /// The training form, float32 (what a model is after loading).
    pub const UNFUSED_F32: Inference = Inference {
        precision: Precision::F32,
        fuse: false,
        channels_last: false,
    };

    pub fn new(precision: Precision, fuse: bool) -> Self {
        Self {
            precision,
            fuse,
            channels_last: false,
        }
    }

    /// The same with the fused weights held channels-last (or not).
    pub fn with_channels_last(mut self, on: bool) -> Self {
        self.channels_last = on;
        self
    }

    /// What [`Fuse::fuse`] is given.
    pub fn fuse_spec(&self) -> FuseSpec {
        FuseSpec {
            kind: self.precision.kind(),
            channels_last: self.channels_last,
        }
    }

    /// Whether the combination is allowed on `device`: the unfused form is float32 only, and
    /// float16 needs CUDA ([`F16_CPU_REASON`]). bf16 on a CPU is allowed everywhere (slow without
    /// bf16 instructions: see [`cpu_bf16`]).
    pub fn check(&self, device: Device) -> Result<(), NnError> {
        if !self.fuse && self.precision.is_reduced() {
            return Err(NnError::Precision(format!(
                "precision {}: the unfused (training) form runs in f32 only; reduced precision always \
                 folds BatchNorm and fuses RepConv",
                self.precision
            )));
        }
        if self.precision == Precision::F16 && device == Device::Cpu {
            return Err(NnError::Precision(format!(
                "precision f16 on the CPU: {F16_CPU_REASON}"
            )));
        }
        if self.channels_last && !self.fuse {
            return Err(NnError::Precision(
                "channels-last holds the fused weights: it needs the fused (inference) form, not --no-fuse"
                    .into(),
            ));
        }
        Ok(())
    }

    /// A warning worth printing for this combination on `device` (bf16 on a CPU without bf16
    /// instructions), if any.
    pub fn note(&self, device: Device) -> Option<String> {
        if self.precision != Precision::Bf16 || device != Device::Cpu {
            return None;
        }
        match cpu_bf16() {
            CpuBf16::Native(_) => None,
            other => Some(format!(
                "precision bf16 on this CPU: {} — libtorch emulates bf16 and it will be slower \
                 than f32",
                other.describe()
            )),
        }
    }
}

/// What this CPU offers for bfloat16.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CpuBf16 {
    /// The flags found (`avx512_bf16`, `amx_bf16`): oneDNN's bf16 kernels run natively.
    Native(Vec<String>),
    /// `/proc/cpuinfo` lists neither flag.
    Missing,
    /// No `/proc/cpuinfo` (not Linux), so the support is not known.
    Unknown(String),
}

impl CpuBf16 {
    pub fn is_native(&self) -> bool {
        matches!(self, Self::Native(_))
    }

    pub fn describe(&self) -> String {
        match self {
            Self::Native(f) => format!("native bf16 ({})", f.join(", ")),
            Self::Missing => "no avx512_bf16 / amx_bf16 in /proc/cpuinfo".to_string(),
            Self::Unknown(why) => format!("bf16 support unknown ({why})"),
        }
    }
}

/// The CPU's bf16 instructions, from the `flags` of `/proc/cpuinfo`.
pub fn cpu_bf16() -> CpuBf16 {
    match std::fs::read_to_string("/proc/cpuinfo") {
        Ok(text) => bf16_flags(&text),
        Err(e) => CpuBf16::Unknown(format!("/proc/cpuinfo: {e}")),
    }
}

/// [`cpu_bf16`] on the text of a `/proc/cpuinfo`.
pub fn bf16_flags(cpuinfo: &str) -> CpuBf16 {
    let flags: Vec<&str> = cpuinfo
        .lines()
        .find(|l| l.starts_with("flags"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, f)| f.split_whitespace().collect())
        .unwrap_or_default();
    let found: Vec<String> = ["avx512_bf16", "amx_bf16"]
        .into_iter()
        .filter(|f| flags.contains(f))
        .map(String::from)
        .collect();
    if found.is_empty() {
        CpuBf16::Missing
    } else {
        CpuBf16::Native(found)
    }
}

/// A reduced-precision tensor as float32 (other kinds unchanged): the head's outputs before
/// decoding.
pub fn widen(t: Tensor) -> Tensor {
    match t.kind() {
        Kind::Half | Kind::BFloat16 => t.to_kind(Kind::Float),
        _ => t,
    }
}

/// `x` in `kind` (a no-op when it already is).
pub fn cast_to(x: &Tensor, kind: Kind) -> Tensor {
    if x.kind() == kind {
        x.shallow_clone()
    } else {
        x.to_kind(kind)
    }
}

/// What the fused weights are held as: their dtype, and whether 4-d conv weights are laid out
/// channels-last (NHWC strides, what oneDNN's and cuDNN's fastest convolutions read; a conv with
/// a channels-last weight returns a channels-last output, so the layout carries from layer to
/// layer, and the values are the same up to the kernels' rounding).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FuseSpec {
    pub kind: Kind,
    pub channels_last: bool,
}

impl FuseSpec {
    /// Weights in `kind`, the default (contiguous) layout.
    pub fn kind(kind: Kind) -> Self {
        Self {
            kind,
            channels_last: false,
        }
    }

    /// `w` as this spec holds weights: cast to the kind, 4-d tensors channels-last when asked.
    pub fn hold(&self, w: &Tensor) -> Tensor {
        let w = w.to_kind(self.kind);
        if self.channels_last && w.dim() == 4 {
            channels_last(&w)
        } else {
            w
        }
    }
}

/// `x` (`[N, C, H, W]`) with channels-last strides: the same values, laid out N, H, W, C in
/// memory (PyTorch's `torch.channels_last`; tch has no memory-format argument, so this is the
/// permute-copy-permute-back that produces exactly those strides).
pub fn channels_last(x: &Tensor) -> Tensor {
    x.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
}

/// Whether `x` has channels-last strides (C the fastest-varying dimension).
pub fn is_channels_last(x: &Tensor) -> bool {
    let (size, stride) = (x.size(), x.stride());
    size.len() == 4 && stride[1] == 1 && stride[3] == size[1] && stride[2] == size[1] * size[3]
}

/// The inference form of a module (see the module docs): fold BatchNorm, fuse RepConv, merge
/// LoRA, and hold the fused weights as `kind` says. Call once, after loading; the fused weights
/// are a snapshot of the parameters and statistics at that moment.
pub trait Fuse {
    fn fuse(&mut self, kind: FuseSpec);
}

impl<T: Fuse> Fuse for [T] {
    fn fuse(&mut self, kind: FuseSpec) {
        for m in self {
            m.fuse(kind);
        }
    }
}

impl<T: Fuse> Fuse for Vec<T> {
    fn fuse(&mut self, kind: FuseSpec) {
        self.as_mut_slice().fuse(kind);
    }
}

impl<T: Fuse, const N: usize> Fuse for [T; N] {
    fn fuse(&mut self, kind: FuseSpec) {
        self.as_mut_slice().fuse(kind);
    }
}

impl<T: Fuse> Fuse for Option<T> {
    fn fuse(&mut self, kind: FuseSpec) {
        if let Some(m) = self {
            m.fuse(kind);
        }
    }
}

impl<T: Fuse + ?Sized> Fuse for Box<T> {
    fn fuse(&mut self, kind: FuseSpec) {
        (**self).fuse(kind);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channels_last_weights_give_channels_last_outputs_with_the_same_values() {
        use crate::conv::{Conv2d, ConvSpec};
        let vs = tch::nn::VarStore::new(Device::Cpu);
        let spec = ConvSpec {
            c_in: 8,
            c_out: 16,
            k: 3,
            stride: 1,
            padding: 1,
            dilation: 1,
            groups: 1,
            bias: true,
        };
        let mut a = Conv2d::new(&(vs.root() / "a"), spec);
        let mut b = Conv2d::new(&(vs.root() / "b"), spec);
        tch::no_grad(|| {
            b.ws.copy_(&a.ws);
            if let (Some(bb), Some(ab)) = (b.bs.as_mut(), a.bs.as_ref()) {
                bb.copy_(ab);
            }
        });
        a.fuse_with(None, FuseSpec::kind(Kind::Float));
        b.fuse_with(
            None,
            FuseSpec {
                kind: Kind::Float,
                channels_last: true,
            },
        );
        let x = Tensor::randn([2, 8, 12, 20], (Kind::Float, Device::Cpu));
        let (ya, yb) = tch::no_grad(|| (a.forward(&x), b.forward(&x)));
        assert!(!is_channels_last(&ya), "{:?}", ya.stride());
        assert!(is_channels_last(&yb), "{:?}", yb.stride());
        let d = (&ya - &yb).abs().max().double_value(&[]);
        assert!(d < 1e-4, "max difference {d}");
        // The layout helper keeps the values and the shape.
        let c = channels_last(&x);
        assert!(is_channels_last(&c) && !is_channels_last(&x));
        assert!(c.equal(&x));
        assert_eq!(c.size(), x.size());
    }

    #[test]
    fn names_round_trip() {
        for p in Precision::ALL {
            assert_eq!(p.to_string().parse::<Precision>().ok(), Some(p));
        }
        assert_eq!("BFloat16".parse::<Precision>().ok(), Some(Precision::Bf16));
        assert_eq!("half".parse::<Precision>().ok(), Some(Precision::F16));
        let e = "f8".parse::<Precision>().map(|_| ()).expect_err("refused");
        assert!(e.to_string().contains("expected f32, f16 or bf16"), "{e}");
    }

    #[test]
    fn rules() {
        let cpu = Device::Cpu;
        let cuda = Device::Cuda(0);
        assert!(Inference::default().check(cpu).is_ok());
        assert!(Inference::UNFUSED_F32.check(cpu).is_ok());
        assert!(Inference::new(Precision::Bf16, true).check(cpu).is_ok());
        assert!(Inference::new(Precision::F16, true).check(cuda).is_ok());
        assert!(Inference::new(Precision::Bf16, true).check(cuda).is_ok());
        let e = Inference::new(Precision::F16, true)
            .check(cpu)
            .expect_err("refused");
        assert!(e.to_string().contains("f16 on the CPU"), "{e}");
        let e = Inference::new(Precision::Bf16, false)
            .check(cuda)
            .expect_err("refused");
        assert!(e.to_string().contains("f32 only"), "{e}");
    }

    #[test]
    fn cpuinfo_flags() {
        let with = "processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 amx_tile amx_bf16\n";
        assert_eq!(
            bf16_flags(with),
            CpuBf16::Native(vec!["avx512_bf16".into(), "amx_bf16".into()])
        );
        assert_eq!(bf16_flags("flags\t: fpu avx2 fma\n"), CpuBf16::Missing);
        assert_eq!(bf16_flags(""), CpuBf16::Missing);
    }
}
