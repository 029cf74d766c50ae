//! Devices for dyronet: the `--device auto|cpu|cuda|cuda:N` grammar ([`DeviceSpec`]), its
//! resolution to a `tch::Device` ([`resolve`], [`resolve_explained`]), CUDA loaded at run time,
//! and the environment report behind `dyronet env` ([`env_info`]).
//!
//! # How CUDA is reached: run-time `dlopen`, measured against link-time `-ltorch_cuda`
//!
//! The `dyronet` binary links `libtorch_cpu.so` and `libc10.so` only (torch-sys drops
//! `libtorch_cuda.so`; `readelf -d target/debug/dyronet`). When a CUDA device is asked for,
//! [`load_cuda`] `dlopen`s `libtorch_cuda.so` from the directory of the `libtorch_cpu.so` actually
//! mapped into the process (`/proc/self/maps`) with `RTLD_NOW | RTLD_GLOBAL`; its static
//! initialisers register libtorch's CUDA hooks and kernels, after which `tch::Cuda::is_available()`
//! and `device_count()` answer for real. Measured on the 2-core CPU-only development machine with
//! the torch 2.11.0+cu130 wheel and only cudart/cupti installed (10 CUDA libraries missing):
//!
//! | | links? | starts here? | start-up (medians of 15 runs) |
//! |---|---|---|---|
//! | tiny C program, `gcc … -Wl,--no-as-needed -ltorch_cuda` (GNU ld) | no: ~240 undefined references (cuDNN, cuBLAS, NCCL, …) | – | – |
//! | same + `-Wl,--allow-shlib-undefined` | yes | no: exit 127 before `main` | – |
//! | `dyronet`, `cargo rustc … -C link-arg=-Wl,--no-as-needed -C link-arg=-ltorch_cuda` (rustc 1.95 links with rust-lld, which does not check the libraries' own undefined symbols) | yes | no: exit 127, `libcusparse.so.12: cannot open shared object file` | – |
//! | `dyronet` as built (libtorch_cpu + c10 only) | yes | yes | 0.42–0.46 s (loading libtorch_cpu dominates); `dyronet env` (with the failing dlopen) 0.43–0.51 s |
//! | `dlopen(libtorch_cuda.so)` (tiny C program, timed around the call) | – | fails in 0.5–1.2 ms, dlerror naming `libcusparse.so.12` | +1 ms |
//!
//! Linking makes a binary that cannot start on any machine without the full CUDA stack (and cannot
//! even be linked with GNU ld without `--allow-shlib-undefined`); run-time loading costs about a
//! millisecond when it fails and keeps one binary for CPU-only and GPU machines, so this crate loads
//! at run time. The one constraint (libtorch `aten/src/ATen/detail/CUDAHooksInterface.cpp`): the
//! CUDA hooks are looked up once, at the first CUDA query, so [`load_cuda`] (through [`resolve`])
//! must run before anything asks libtorch about CUDA — `tch::Cuda::*`, and `tch::manual_seed`,
//! which seeds the CUDA generators when CUDA is present. Commands resolve their device first.
//!
//! This is the only crate of the workspace where `unsafe` is allowed (FFI, in `ffi.rs`); every
//! unsafe block states its invariant in a `// SAFETY:` comment.

mod env;
mod ffi;

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::OnceLock;

pub use env::{env_info, libtorch_version, EnvInfo, GpuInfo};

/// What the user asked for: `auto` (the first GPU when CUDA loads and one is visible, else the
/// CPU), `cpu`, `cuda` (= `cuda:0`) or `cuda:N`. Written and parsed as those strings (also in
/// serde).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub enum DeviceSpec {
    #[default]
    Auto,
    Cpu,
    /// `cuda` (None, meaning GPU 0) or `cuda:N`.
    Cuda(Option<usize>),
}

impl DeviceSpec {
    /// The spec that names `device` exactly (`cpu`, `cuda:N`).
    pub fn of(device: tch::Device) -> Self {
        match device {
            tch::Device::Cuda(i) => Self::Cuda(Some(i)),
            _ => Self::Cpu,
        }
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Auto => f.write_str("auto"),
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda(None) => f.write_str("cuda"),
            Self::Cuda(Some(i)) => write!(f, "cuda:{i}"),
        }
    }
}

/// A device string that is not `auto`, `cpu`, `cuda` or `cuda:N`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("device {input:?}: {reason}")]
pub struct ParseDeviceError {
    pub input: String,
    pub reason: String,
}

impl FromStr for DeviceSpec {
    type Err = ParseDeviceError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |reason: String| ParseDeviceError {
            input: s.to_string(),
            reason,
        };
        let t = s.trim().to_ascii_lowercase();
        match t.as_str() {
            "auto" => return Ok(Self::Auto),
            "cpu" => return Ok(Self::Cpu),
            "cuda" => return Ok(Self::Cuda(None)),
            _ => {}
        }
        if let Some(n) = t.strip_prefix("cuda:") {
            if n.is_empty() {
                return Err(err("cuda:N needs a GPU index, e.g. cuda:0".into()));
            }
            return n
                .parse::<usize>()
                .map(|i| Self::Cuda(Some(i)))
                .map_err(|_| err(format!("{n:?} is not a GPU index (cuda:0, cuda:1, …)")));
        }
        let hint = match t.as_str() {
            "gpu" | "nvidia" => " (for a GPU write cuda or cuda:N)",
            "mps" | "xpu" | "rocm" | "hip" | "vulkan" => " (dyronet supports CPU and CUDA only)",
            _ => "",
        };
        Err(err(format!(
            "expected auto, cpu, cuda or cuda:N (N = 0, 1, …){hint}"
        )))
    }
}

impl serde::Serialize for DeviceSpec {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for DeviceSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Why a device cannot be used. Every message names what is missing and how to get it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceError {
    #[error(transparent)]
    Parse(#[from] ParseDeviceError),
    #[error(
        "CUDA asked for, but libtorch_cpu.so was not found among the loaded libraries (/proc/self/maps) \
         nor under $LIBTORCH/lib, so libtorch_cuda.so cannot be located"
    )]
    LibtorchNotFound,
    #[error(
        "CUDA asked for, but the libtorch in use ({}) has no CUDA: there is no libtorch_cuda.so beside \
         libtorch_cpu.so. Install a CUDA libtorch with `bash scripts/setup-libtorch.sh --cuda`, or point \
         the setup at an existing PyTorch 2.11 installation with CUDA: \
         `bash scripts/setup-libtorch.sh --use-existing PATH_TO_TORCH`",
        lib_dir.display()
    )]
    NoCudaInLibtorch { lib_dir: PathBuf },
    #[error(
        "CUDA asked for, but {} cannot be loaded: {dlerror}. The CUDA libraries it needs are missing \
         or not on the library path (`ldd {} | grep 'not found'` lists them all): install them with \
         `bash scripts/setup-libtorch.sh --cuda`, or use an existing PyTorch 2.11 installation with \
         `bash scripts/setup-libtorch.sh --use-existing PATH_TO_TORCH` (or put its torch/lib and \
         nvidia/*/lib directories on LD_LIBRARY_PATH)",
        path.display(),
        path.display()
    )]
    CudaLoad { path: PathBuf, dlerror: String },
    #[error(
        "CUDA asked for: libtorch's CUDA loaded ({}), but no GPU is available: no NVIDIA GPU, no \
         driver, or none visible to this process (check `nvidia-smi` and CUDA_VISIBLE_DEVICES)",
        path.display()
    )]
    NoGpu { path: PathBuf },
    #[error(
        "cuda:{index} asked for, but this machine has {count} CUDA device(s){}",
        if *count > 0 { format!(" (cuda:0..cuda:{})", count - 1) } else { String::new() }
    )]
    OutOfRange { index: usize, count: usize },
}

impl DeviceError {
    /// One short clause for `auto`'s note ("CUDA not available: …").
    pub fn reason(&self) -> String {
        match self {
            Self::Parse(e) => e.to_string(),
            Self::LibtorchNotFound => "libtorch_cpu.so not found in this process".into(),
            Self::NoCudaInLibtorch { .. } => {
                "the libtorch in use is CPU-only (no libtorch_cuda.so)".into()
            }
            Self::CudaLoad { dlerror, .. } => {
                format!("libtorch_cuda.so cannot be loaded: {dlerror}")
            }
            Self::NoGpu { .. } => "no GPU or driver".into(),
            Self::OutOfRange { index, count } => format!("cuda:{index} of {count} device(s)"),
        }
    }
}

/// The directory of the `libtorch_cpu.so` mapped into this process (Linux: `/proc/self/maps`),
/// else `$LIBTORCH/lib` when it holds one. `None` when neither is found.
pub fn libtorch_lib_dir() -> Option<PathBuf> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        mapped_library("libtorch_cpu.so")
            .and_then(|p| p.parent().map(Path::to_path_buf))
            .or_else(|| {
                let d = PathBuf::from(std::env::var_os("LIBTORCH")?).join("lib");
                d.join("libtorch_cpu.so").is_file().then_some(d)
            })
    })
    .clone()
}

/// The path of a mapped library whose file name starts with `prefix` (e.g. `libcudart.so`
/// matches `libcudart.so.13`), from `/proc/self/maps`.
pub(crate) fn mapped_library(prefix: &str) -> Option<PathBuf> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .map(PathBuf::from)
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(prefix))
        })
}

/// Whether the libtorch in use carries CUDA (a `libtorch_cuda.so` beside `libtorch_cpu.so`).
pub fn cuda_compiled_in() -> bool {
    libtorch_lib_dir().is_some_and(|d| d.join("libtorch_cuda.so").is_file())
}

/// Load `libtorch_cuda.so` from `lib_dir` (not cached: [`load_cuda`] is the process-wide entry).
/// Returns the loaded path.
pub fn load_cuda_from(lib_dir: &Path) -> Result<PathBuf, DeviceError> {
    let path = lib_dir.join("libtorch_cuda.so");
    if !path.is_file() {
        return Err(DeviceError::NoCudaInLibtorch {
            lib_dir: lib_dir.to_path_buf(),
        });
    }
    ffi::open_global(&path).map_err(|dlerror| DeviceError::CudaLoad {
        path: path.clone(),
        dlerror,
    })?;
    Ok(path)
}

/// Load libtorch's CUDA half once per process (later calls return the first outcome, error
/// included). Must run before any CUDA query (see the crate docs).
pub fn load_cuda() -> Result<PathBuf, DeviceError> {
    static LOADED: OnceLock<Result<PathBuf, DeviceError>> = OnceLock::new();
    LOADED
        .get_or_init(|| {
            let dir = libtorch_lib_dir().ok_or(DeviceError::LibtorchNotFound)?;
            load_cuda_from(&dir)
        })
        .clone()
}

/// How a spec was resolved: the device and, for `auto`, why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Resolved {
    pub spec: DeviceSpec,
    pub device: tch::Device,
    /// `auto` only: why it chose what it chose ("CUDA not available: …", "first of 2 GPUs").
    pub note: Option<String>,
}

impl fmt::Display for Resolved {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", device_name(self.device))?;
        match (&self.spec, &self.note) {
            (DeviceSpec::Auto, Some(n)) => write!(f, " (auto: {n})"),
            (DeviceSpec::Auto, None) => write!(f, " (auto)"),
            (_, Some(n)) => write!(f, " ({n})"),
            _ => Ok(()),
        }
    }
}

/// `cpu` or `cuda:N`.
pub fn device_name(d: tch::Device) -> String {
    DeviceSpec::of(d).to_string()
}

/// Resolve a spec to a device: `cpu` never touches CUDA; `cuda`/`cuda:N` load CUDA and check
/// that the GPU exists; `auto` is `cuda:0` when that works and the CPU otherwise (never an error).
pub fn resolve(spec: &DeviceSpec) -> Result<tch::Device, DeviceError> {
    resolve_explained(spec).map(|r| r.device)
}

/// [`resolve`] with the reason `auto` chose its device.
pub fn resolve_explained(spec: &DeviceSpec) -> Result<Resolved, DeviceError> {
    let cuda = |index: usize| -> Result<usize, DeviceError> {
        let path = load_cuda()?;
        if !tch::Cuda::is_available() {
            return Err(DeviceError::NoGpu { path });
        }
        let count = usize::try_from(tch::Cuda::device_count()).unwrap_or(0);
        if index >= count {
            return Err(DeviceError::OutOfRange { index, count });
        }
        Ok(count)
    };
    Ok(match spec {
        DeviceSpec::Cpu => Resolved {
            spec: *spec,
            device: tch::Device::Cpu,
            note: None,
        },
        DeviceSpec::Cuda(i) => {
            let index = i.unwrap_or(0);
            cuda(index)?;
            Resolved {
                spec: *spec,
                device: tch::Device::Cuda(index),
                note: None,
            }
        }
        DeviceSpec::Auto => match cuda(0) {
            Ok(count) => Resolved {
                spec: *spec,
                device: tch::Device::Cuda(0),
                note: Some(format!("first of {count} GPU(s)")),
            },
            Err(e) => Resolved {
                spec: *spec,
                device: tch::Device::Cpu,
                note: Some(format!("CUDA not available: {}", e.reason())),
            },
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_round_trips_through_display_and_serde() {
        for s in ["auto", "cpu", "cuda", "cuda:0", "cuda:1", "cuda:17"] {
            let d: DeviceSpec = s.parse().expect(s);
            assert_eq!(d.to_string(), s);
            let j = serde_json::to_string(&d).expect("ser");
            assert_eq!(j, format!("\"{s}\""));
            let back: DeviceSpec = serde_json::from_str(&j).expect("de");
            assert_eq!(back, d);
        }
        assert_eq!(
            " CUDA:2 ".parse::<DeviceSpec>(),
            Ok(DeviceSpec::Cuda(Some(2)))
        );
        assert_eq!(DeviceSpec::default(), DeviceSpec::Auto);
        assert_eq!(DeviceSpec::of(tch::Device::Cuda(3)).to_string(), "cuda:3");
        assert_eq!(device_name(tch::Device::Cpu), "cpu");
    }

    #[test]
    fn bad_specs_say_what_is_expected() {
        let e = |s: &str| s.parse::<DeviceSpec>().expect_err(s).to_string();
        assert!(
            e("gpu").contains("expected auto, cpu, cuda or cuda:N"),
            "{}",
            e("gpu")
        );
        assert!(e("gpu").contains("cuda or cuda:N"));
        assert!(e("cuda:").contains("needs a GPU index"));
        assert!(e("cuda:x").contains("\"x\" is not a GPU index"));
        assert!(e("cuda:-1").contains("not a GPU index"));
        assert!(e("mps").contains("CPU and CUDA only"));
        assert!(e("").contains("expected auto"));
        let j: Result<DeviceSpec, _> = serde_json::from_str("\"tpu\"");
        assert!(j.expect_err("tpu").to_string().contains("expected auto"));
    }

    #[test]
    fn cpu_resolves_without_cuda_and_auto_never_fails() {
        let r = resolve_explained(&DeviceSpec::Cpu).expect("cpu");
        assert_eq!(r.device, tch::Device::Cpu);
        assert_eq!(r.to_string(), "cpu");
        let a = resolve_explained(&DeviceSpec::Auto).expect("auto is never an error");
        match a.device {
            tch::Device::Cpu => {
                let n = a.note.as_deref().expect("auto on CPU says why");
                assert!(n.starts_with("CUDA not available: "), "{n}");
                assert!(a.to_string().starts_with("cpu (auto: CUDA not available: "));
            }
            tch::Device::Cuda(0) => assert!(a.to_string().starts_with("cuda:0 (auto: first of")),
            d => panic!("auto resolved to {d:?}"),
        }
    }

    #[test]
    fn a_lib_dir_without_libtorch_cuda_is_a_cpu_only_libtorch() {
        let dir =
            std::env::temp_dir().join(format!("dyronet-device-nocuda-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("mkdir");
        let e = load_cuda_from(&dir).expect_err("no libtorch_cuda.so");
        assert!(matches!(e, DeviceError::NoCudaInLibtorch { .. }));
        let m = e.to_string();
        assert!(
            m.contains("no libtorch_cuda.so beside libtorch_cpu.so"),
            "{m}"
        );
        assert!(m.contains("scripts/setup-libtorch.sh --cuda"), "{m}");
        assert!(m.contains("--use-existing PATH_TO_TORCH"), "{m}");
        assert!(e.reason().contains("CPU-only"));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_libtorch_cuda_that_cannot_load_quotes_dlerror() {
        let dir =
            std::env::temp_dir().join(format!("dyronet-device-badcuda-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("mkdir");
        // Not an ELF file: dlopen fails (without running anything) and dlerror says why.
        std::fs::write(dir.join("libtorch_cuda.so"), b"not a shared object").expect("write");
        let e = load_cuda_from(&dir).expect_err("not loadable");
        let DeviceError::CudaLoad { path, dlerror } = &e else {
            panic!("{e:?}")
        };
        assert!(path.ends_with("libtorch_cuda.so"));
        assert!(
            !dlerror.is_empty() && dlerror != "unknown dlopen error",
            "{dlerror}"
        );
        let m = e.to_string();
        assert!(
            m.contains(dlerror.as_str()) && m.contains("--cuda") && m.contains("ldd "),
            "{m}"
        );
        assert!(e
            .reason()
            .starts_with("libtorch_cuda.so cannot be loaded: "));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn out_of_range_says_how_many_exist() {
        let m = DeviceError::OutOfRange { index: 1, count: 1 }.to_string();
        assert_eq!(
            m,
            "cuda:1 asked for, but this machine has 1 CUDA device(s) (cuda:0..cuda:0)"
        );
        let m = DeviceError::OutOfRange { index: 2, count: 0 }.to_string();
        assert_eq!(m, "cuda:2 asked for, but this machine has 0 CUDA device(s)");
    }

    #[test]
    fn the_loaded_libtorch_is_found() {
        let dir = libtorch_lib_dir().expect("libtorch_cpu.so is linked into every test binary");
        assert!(dir.join("libtorch_cpu.so").is_file(), "{}", dir.display());
    }
}
