//! The environment report: what a user pastes into a bug report (`dyronet env`).

use std::fmt;
use std::path::Path;

use serde::Serialize;

use crate::{ffi, libtorch_lib_dir, mapped_library};

/// One GPU. Fields the CUDA runtime could not give are `None` ("unknown").
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct GpuInfo {
    pub index: usize,
    pub name: Option<String>,
    pub total_memory_bytes: Option<u64>,
    /// `major.minor`, e.g. `9.0` for an H100.
    pub compute_capability: Option<String>,
}

/// Everything `dyronet env` prints.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct EnvInfo {
    /// From the loaded libtorch's installation (`torch/version.py`, or `build-version` of a
    /// libtorch archive); "unknown" when neither is there.
    pub libtorch_version: String,
    /// The directory of the loaded `libtorch_cpu.so`.
    pub libtorch_lib_dir: Option<String>,
    /// A `libtorch_cuda.so` is present beside `libtorch_cpu.so`.
    pub cuda_compiled_in: bool,
    /// `libtorch_cuda.so` loaded into this process.
    pub cuda_loaded: bool,
    /// Why CUDA is not usable (load error, or no GPU), when it is not.
    pub cuda_error: Option<String>,
    /// `tch::Cuda::is_available()` after loading.
    pub cuda_available: bool,
    pub cuda_device_count: usize,
    /// The CUDA runtime libtorch uses (`cudaRuntimeGetVersion`), e.g. "13.0".
    pub cuda_runtime_version: Option<String>,
    /// The CUDA version the installed driver supports (`cudaDriverGetVersion`); "none" without a
    /// driver.
    pub cuda_driver_version: Option<String>,
    pub gpus: Vec<GpuInfo>,
    /// `cudnnGetVersion()`, when libcudnn is loaded (it comes with libtorch_cuda.so).
    pub cudnn_version: Option<String>,
    pub cudnn_available: bool,
    /// libtorch's intra-op thread count (`at::get_num_threads`).
    pub intra_op_threads: i64,
    /// The CPU kernel level libtorch was told to use, when set.
    pub aten_cpu_capability: Option<String>,
    pub onednn_max_cpu_isa: Option<String>,
    /// What `--device auto` resolves to, with the reason.
    pub auto_device: String,
}

/// The version of the libtorch whose `lib/` is `lib_dir`: `<torch>/version.py`'s
/// `__version__` (a PyTorch wheel), else `<libtorch>/build-version` (a libtorch archive).
pub fn version_from_install(lib_dir: &Path) -> Option<String> {
    let root = lib_dir.parent()?;
    if let Ok(text) = std::fs::read_to_string(root.join("version.py")) {
        for line in text.lines() {
            if let Some(rest) = line.trim().strip_prefix("__version__") {
                let v = rest
                    .trim_start()
                    .trim_start_matches(':')
                    .trim_start_matches(|c: char| c != '=')
                    .trim_start_matches('=')
                    .trim()
                    .trim_matches(|c| c == '\'' || c == '"');
                if !v.is_empty() {
                    return Some(v.to_string());
                }
            }
        }
    }
    let v = std::fs::read_to_string(root.join("build-version")).ok()?;
    let v = v.trim();
    (!v.is_empty()).then(|| v.to_string())
}

/// The loaded libtorch's version ("unknown" when it cannot be read). Cheap: reads a file, loads
/// nothing (for `dyronet --version`).
pub fn libtorch_version() -> String {
    libtorch_lib_dir()
        .and_then(|d| version_from_install(&d))
        .unwrap_or_else(|| "unknown".to_string())
}

/// 13000 → "13.0", 12040 → "12.4"; 0 → "none" (the runtime's answer without a driver).
fn cuda_version_string(v: i32) -> String {
    if v <= 0 {
        "none".to_string()
    } else {
        format!("{}.{}", v / 1000, (v % 1000) / 10)
    }
}

/// cuDNN ≥ 9 encodes major·10000 + minor·100 + patch; cuDNN 8 major·1000 + minor·100 + patch.
fn cudnn_version_string(v: usize) -> String {
    if v >= 90000 {
        format!("{}.{}.{}", v / 10000, (v % 10000) / 100, v % 100)
    } else {
        format!("{}.{}.{}", v / 1000, (v % 1000) / 100, v % 100)
    }
}

fn env_var(name: &str) -> Option<String> {
    std::env::var(name).ok().filter(|v| !v.is_empty())
}

/// Gather the report. Tries to load CUDA (see [`crate::load_cuda`]); never fails: whatever
/// cannot be found is reported as unknown or as the error.
pub fn env_info() -> EnvInfo {
    let lib_dir = libtorch_lib_dir();
    let auto = crate::resolve_explained(&crate::DeviceSpec::Auto);
    let loaded = crate::load_cuda();
    let cuda_loaded = loaded.is_ok();
    let cuda_available = cuda_loaded && tch::Cuda::is_available();
    let count = if cuda_available {
        usize::try_from(tch::Cuda::device_count()).unwrap_or(0)
    } else {
        0
    };
    let cuda_error = match (&loaded, cuda_available) {
        (Err(e), _) => Some(e.to_string()),
        (Ok(path), false) => Some(crate::DeviceError::NoGpu { path: path.clone() }.to_string()),
        (Ok(_), true) => None,
    };
    // libcudart is linked by libtorch_cpu itself (the wheel's build); libcudnn comes with
    // libtorch_cuda. Look both up among the loaded libraries only.
    let cudart = mapped_library("libcudart.so").and_then(|p| ffi::already_loaded(&p));
    let cudnn = mapped_library("libcudnn.so").and_then(|p| ffi::already_loaded(&p));
    let gpus = match &cudart {
        Some(lib) if count > 0 => (0..count)
            .map(|i| {
                let (name, mem, cc) = ffi::device_properties(lib, i as i32);
                GpuInfo {
                    index: i,
                    name,
                    total_memory_bytes: mem,
                    compute_capability: cc.map(|(a, b)| format!("{a}.{b}")),
                }
            })
            .collect(),
        _ => (0..count)
            .map(|index| GpuInfo {
                index,
                name: None,
                total_memory_bytes: None,
                compute_capability: None,
            })
            .collect(),
    };
    EnvInfo {
        libtorch_version: lib_dir
            .as_deref()
            .and_then(version_from_install)
            .unwrap_or_else(|| "unknown".into()),
        libtorch_lib_dir: lib_dir.as_ref().map(|d| d.display().to_string()),
        cuda_compiled_in: crate::cuda_compiled_in(),
        cuda_loaded,
        cuda_error,
        cuda_available,
        cuda_device_count: count,
        cuda_runtime_version: cudart
            .as_ref()
            .and_then(ffi::cuda_runtime_version)
            .map(cuda_version_string),
        cuda_driver_version: cudart
            .as_ref()
            .and_then(ffi::cuda_driver_version)
            .map(cuda_version_string),
        gpus,
        cudnn_version: cudnn
            .as_ref()
            .and_then(ffi::cudnn_version)
            .map(cudnn_version_string),
        cudnn_available: cuda_available && tch::Cuda::cudnn_is_available(),
        intra_op_threads: tch::get_num_threads() as i64,
        aten_cpu_capability: env_var("ATEN_CPU_CAPABILITY"),
        onednn_max_cpu_isa: env_var("ONEDNN_MAX_CPU_ISA"),
        auto_device: match auto {
            Ok(r) => r.to_string(),
            Err(e) => format!("error: {e}"),
        },
    }
}

fn yes_no(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}

fn or_unknown(v: &Option<String>) -> &str {
    v.as_deref().unwrap_or("unknown")
}

impl fmt::Display for EnvInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "libtorch:            {}", self.libtorch_version)?;
        writeln!(
            f,
            "libtorch lib dir:    {}",
            or_unknown(&self.libtorch_lib_dir)
        )?;
        writeln!(f, "CUDA compiled in:    {}", yes_no(self.cuda_compiled_in))?;
        writeln!(f, "CUDA loaded:         {}", yes_no(self.cuda_loaded))?;
        write!(f, "CUDA available:      {}", yes_no(self.cuda_available))?;
        match &self.cuda_error {
            Some(e) => writeln!(f, " ({e})")?,
            None => writeln!(f)?,
        }
        writeln!(f, "CUDA devices:        {}", self.cuda_device_count)?;
        writeln!(
            f,
            "CUDA runtime:        {}",
            or_unknown(&self.cuda_runtime_version)
        )?;
        writeln!(
            f,
            "CUDA driver:         {}",
            or_unknown(&self.cuda_driver_version)
        )?;
        for g in &self.gpus {
            let mem = g
                .total_memory_bytes
                .map(|b| format!("{:.1} GiB", b as f64 / (1u64 << 30) as f64))
                .unwrap_or_else(|| "unknown memory".into());
            writeln!(
                f,
                "GPU {}:               {}, {mem}, compute capability {}",
                g.index,
                or_unknown(&g.name),
                or_unknown(&g.compute_capability)
            )?;
        }
        writeln!(
            f,
            "cuDNN:               {}{}",
            or_unknown(&self.cudnn_version),
            if self.cudnn_available {
                ""
            } else {
                " (not available)"
            }
        )?;
        writeln!(f, "intra-op threads:    {}", self.intra_op_threads)?;
        writeln!(
            f,
            "ATEN_CPU_CAPABILITY: {}",
            self.aten_cpu_capability.as_deref().unwrap_or("(not set)")
        )?;
        writeln!(
            f,
            "ONEDNN_MAX_CPU_ISA:  {}",
            self.onednn_max_cpu_isa.as_deref().unwrap_or("(not set)")
        )?;
        write!(f, "--device auto:       {}", self.auto_device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_are_read_from_a_wheel_or_an_archive() {
        let root = std::env::temp_dir().join(format!("dyronet-device-ver-{}", std::process::id()));
        let wheel = root.join("torch");
        std::fs::create_dir_all(wheel.join("lib")).expect("mkdir");
        std::fs::write(
            wheel.join("version.py"),
            "from typing import Optional\n__version__ = '2.11.0+cu130'\ncuda: Optional[str] = '13.0'\n",
        )
        .expect("write");
        assert_eq!(
            version_from_install(&wheel.join("lib")).as_deref(),
            Some("2.11.0+cu130")
        );
        let archive = root.join("libtorch");
        std::fs::create_dir_all(archive.join("lib")).expect("mkdir");
        assert_eq!(version_from_install(&archive.join("lib")), None);
        std::fs::write(archive.join("build-version"), "2.11.0+cpu\n").expect("write");
        assert_eq!(
            version_from_install(&archive.join("lib")).as_deref(),
            Some("2.11.0+cpu")
        );
        std::fs::remove_dir_all(&root).ok();
    }

    #[test]
    fn version_numbers_format_like_the_libraries_print_them() {
        assert_eq!(cuda_version_string(13000), "13.0");
        assert_eq!(cuda_version_string(12040), "12.4");
        assert_eq!(cuda_version_string(0), "none");
        assert_eq!(cudnn_version_string(91002), "9.10.2");
        assert_eq!(cudnn_version_string(8907), "8.9.7");
    }

    #[test]
    fn the_report_names_the_libtorch_in_use() {
        let e = env_info();
        assert_ne!(e.libtorch_version, "unknown");
        assert!(e.libtorch_lib_dir.is_some());
        assert!(e.intra_op_threads >= 1);
        // Consistency of the CUDA fields, whatever this machine has.
        assert_eq!(e.cuda_available, e.cuda_error.is_none());
        assert_eq!(e.gpus.len(), e.cuda_device_count);
        if !e.cuda_compiled_in {
            assert!(!e.cuda_loaded);
        }
        let text = e.to_string();
        assert!(text.contains(&format!("libtorch:            {}", e.libtorch_version)));
        assert!(text.contains("--device auto:"));
        let j = serde_json::to_value(&e).expect("json");
        assert_eq!(j["cuda_compiled_in"], e.cuda_compiled_in);
    }
}
