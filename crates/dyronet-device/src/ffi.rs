//! The unsafe part: `dlopen`/`dlsym` and the few CUDA runtime / cuDNN entry points the environment
//! report reads. Everything here takes or returns plain Rust values; a symbol that is absent is
//! `None`, never a crash.
//!
//! Handles are never `dlclose`d: libtorch's CUDA registers hooks and kernels into libtorch_cpu's
//! global registries when it loads, so unloading it would leave dangling pointers there.

use std::ffi::{c_int, c_void, CStr, CString};
use std::path::Path;

/// A handle returned by `dlopen`, valid for the life of the process (never closed).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Library(*mut c_void);

/// The last `dlerror()` text ("unknown dlopen error" when there is none).
fn last_dlerror() -> String {
    // SAFETY: dlerror takes no arguments and returns either null or a pointer to a NUL-terminated
    // string owned by the loader, valid until the next dl* call on this thread; we copy it at once.
    let p = unsafe { libc::dlerror() };
    if p.is_null() {
        return "unknown dlopen error".to_string();
    }
    // SAFETY: `p` is non-null and points to the loader's NUL-terminated message (see above).
    unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
}

fn c_path(path: &Path) -> Result<CString, String> {
    CString::new(path.as_os_str().as_encoded_bytes())
        .map_err(|_| format!("{}: path contains a NUL byte", path.display()))
}

/// `dlopen(path, RTLD_NOW | RTLD_GLOBAL)`: load a library, resolve every symbol now (a missing
/// dependency is an error here, not a crash later) and make its symbols visible to later loads.
/// Runs the library's static initialisers. Errors carry `dlerror()`.
pub(crate) fn open_global(path: &Path) -> Result<Library, String> {
    let c = c_path(path)?;
    // SAFETY: `c` is a valid NUL-terminated path that outlives the call. Loading runs the
    // library's initialisers, which is the purpose here (libtorch_cuda registers its CUDA hooks);
    // the library is one of libtorch's own, built for the libtorch_cpu already loaded beside it.
    let h = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
    if h.is_null() {
        Err(last_dlerror())
    } else {
        Ok(Library(h))
    }
}

/// The handle of a library that is already loaded (`RTLD_NOLOAD`), or `None`: never loads
/// anything, so it cannot run initialisers.
pub(crate) fn already_loaded(path: &Path) -> Option<Library> {
    let c = c_path(path).ok()?;
    // SAFETY: `c` is a valid NUL-terminated path; RTLD_NOLOAD only looks the library up among the
    // loaded ones and returns null (loading nothing) when it is not there.
    let h = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_LAZY | libc::RTLD_NOLOAD) };
    if h.is_null() {
        // Clear the pending error so it is not reported by a later, unrelated dlerror().
        let _ = last_dlerror();
        None
    } else {
        Some(Library(h))
    }
}

impl Library {
    /// The address of `name` in this library, or `None` when it does not export it.
    fn symbol(&self, name: &str) -> Option<*mut c_void> {
        let c = CString::new(name).ok()?;
        // SAFETY: `self.0` is a live handle from dlopen (never closed) and `c` a valid
        // NUL-terminated symbol name; dlsym only looks the name up.
        let p = unsafe { libc::dlsym(self.0, c.as_ptr()) };
        if p.is_null() {
            let _ = last_dlerror();
            None
        } else {
            Some(p)
        }
    }
}

/// The CUDA runtime's `cudaError_t`: 0 is `cudaSuccess`.
type CudaError = c_int;
type IntOut = unsafe extern "C" fn(*mut c_int) -> CudaError;
type GetProps = unsafe extern "C" fn(*mut c_void, c_int) -> CudaError;
type GetAttr = unsafe extern "C" fn(*mut c_int, c_int, c_int) -> CudaError;
type SizeT = unsafe extern "C" fn() -> usize;

/// Calls `f(&mut out)` for a CUDA runtime function of the shape `cudaError_t f(int*)`.
fn int_out(lib: &Library, name: &str) -> Option<i32> {
    let p = lib.symbol(name)?;
    // SAFETY: the CUDA runtime declares `cudaRuntimeGetVersion` and `cudaDriverGetVersion` (the
    // only names passed here) as `cudaError_t f(int*)`, which is `IntOut`.
    let f: IntOut = unsafe { std::mem::transmute::<*mut c_void, IntOut>(p) };
    let mut out: c_int = 0;
    // SAFETY: `out` is a valid, writable int for the duration of the call.
    let rc = unsafe { f(&mut out) };
    (rc == 0).then_some(out)
}

/// `cudaRuntimeGetVersion` (e.g. 13000 for CUDA 13.0).
pub(crate) fn cuda_runtime_version(lib: &Library) -> Option<i32> {
    int_out(lib, "cudaRuntimeGetVersion")
}

/// `cudaDriverGetVersion`: the CUDA version the installed driver supports; 0 without a driver.
pub(crate) fn cuda_driver_version(lib: &Library) -> Option<i32> {
    int_out(lib, "cudaDriverGetVersion")
}

/// `cudaDeviceProp` is read into a zeroed buffer far larger than the struct (about 1 KB in CUDA
/// 12 and 13), so a newer runtime's larger struct still fits.
const PROPS_BUFFER: usize = 8192;
/// Layout assumption (CUDA ≥ 10, unchanged through 13): `cudaDeviceProp` starts with
/// `char name[256]`, then `cudaUUID_t uuid` (16 bytes), `char luid[8]`, `unsigned int
/// luidDeviceNodeMask` (4 bytes), then `size_t totalGlobalMem`, 8-aligned at offset 288.
const NAME_LEN: usize = 256;
const TOTAL_GLOBAL_MEM_OFFSET: usize = 288;
/// `cudaDevAttrComputeCapabilityMajor` / `Minor` (stable enum values of the runtime API).
const ATTR_CC_MAJOR: c_int = 75;
const ATTR_CC_MINOR: c_int = 76;

/// One GPU as the CUDA runtime describes it: name, total memory in bytes, compute capability.
pub(crate) fn device_properties(
    lib: &Library,
    index: i32,
) -> (Option<String>, Option<u64>, Option<(i32, i32)>) {
    let mut name = None;
    let mut memory = None;
    // CUDA 12 renamed the ABI entry point (the header maps the old name to `_v2`).
    if let Some(p) = lib
        .symbol("cudaGetDeviceProperties_v2")
        .or_else(|| lib.symbol("cudaGetDeviceProperties"))
    {
        // SAFETY: both names are declared `cudaError_t f(cudaDeviceProp*, int)`: `GetProps`.
        let f: GetProps = unsafe { std::mem::transmute::<*mut c_void, GetProps>(p) };
        // u64 elements: 8-byte alignment for the struct's size_t/pointer-sized fields.
        let mut buf = vec![0u64; PROPS_BUFFER / 8];
        // SAFETY: `buf` is a writable, 8-aligned, zeroed buffer of PROPS_BUFFER bytes, larger than
        // any cudaDeviceProp so far; the runtime writes at most sizeof(cudaDeviceProp) bytes.
        let rc = unsafe { f(buf.as_mut_ptr().cast::<c_void>(), index) };
        if rc == 0 {
            let bytes: Vec<u8> = buf.iter().flat_map(|w| w.to_ne_bytes()).collect();
            let raw = &bytes[..NAME_LEN];
            let end = raw.iter().position(|&b| b == 0).unwrap_or(NAME_LEN);
            let n = String::from_utf8_lossy(&raw[..end]).trim().to_string();
            if !n.is_empty() {
                name = Some(n);
            }
            let mut m = [0u8; 8];
            m.copy_from_slice(&bytes[TOTAL_GLOBAL_MEM_OFFSET..TOTAL_GLOBAL_MEM_OFFSET + 8]);
            let mem = u64::from_ne_bytes(m);
            // A value outside (0, 1 PiB) means the layout assumption does not hold: say unknown.
            if mem > 0 && mem < (1u64 << 50) {
                memory = Some(mem);
            }
        }
    }
    let cc = lib.symbol("cudaDeviceGetAttribute").and_then(|p| {
        // SAFETY: declared `cudaError_t cudaDeviceGetAttribute(int*, cudaDeviceAttr, int)`;
        // the enum is passed as an int: `GetAttr`.
        let f: GetAttr = unsafe { std::mem::transmute::<*mut c_void, GetAttr>(p) };
        let (mut major, mut minor): (c_int, c_int) = (0, 0);
        // SAFETY: `major`/`minor` are valid, writable ints for the duration of each call.
        let ok = unsafe {
            f(&mut major, ATTR_CC_MAJOR, index) == 0 && f(&mut minor, ATTR_CC_MINOR, index) == 0
        };
        ok.then_some((major, minor))
    });
    (name, memory, cc)
}

/// `cudnnGetVersion()` (a `size_t`, e.g. 91002 for 9.10.2).
pub(crate) fn cudnn_version(lib: &Library) -> Option<usize> {
    let p = lib.symbol("cudnnGetVersion")?;
    // SAFETY: cuDNN declares `size_t cudnnGetVersion(void)`: `SizeT`.
    let f: SizeT = unsafe { std::mem::transmute::<*mut c_void, SizeT>(p) };
    // SAFETY: no arguments; the function only returns a compile-time constant of the library.
    Some(unsafe { f() })
}
