//! Finding and starting ONNX Runtime, and opening sessions on the exported graphs.
//!
//! The library is loaded at run time (`ort`'s `load-dynamic`) from where
//! [`crate::onnx::locate`] finds it.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;

use crate::error::{Error, Result};
use crate::onnx::device::{execution_provider, Device};

pub use crate::onnx::library_check::{ORT_FIX, ORT_VERSION};
pub use crate::onnx::locate::find_onnxruntime;

static ENVIRONMENT: OnceLock<std::result::Result<(PathBuf, Environment, usize), String>> = OnceLock::new();

/// Load ONNX Runtime once per process and return its environment (later calls reuse it).
///
/// The environment owns the process's one intra-op thread pool, which every session shares
/// (sessions do not start pools of their own), so the graphs together use `threads` threads
/// (0: one per core) however many sessions are open. The first call sizes the pool; a later call
/// asking for another size gets the existing pool (and a debug note).
pub fn environment(explicit: Option<&Path>, threads: usize) -> Result<&'static Environment> {
    let threads = if threads == 0 { rayon::current_num_threads() } else { threads };
    let res = ENVIRONMENT.get_or_init(|| {
        let path = find_onnxruntime(explicit).map_err(|e| e.to_string())?;
        // A truncated or foreign file would be mapped by dlopen and die of SIGBUS; refuse it first.
        crate::onnx::library_check::check_onnxruntime_library(&path).map_err(|e| e.to_string())?;
        let builder = ort::init_from(&path)
            .map_err(|e| {
                format!(
                    "could not load {p}: {e}; the file is a well-formed library, so the system could not map it: \
                     too little memory (raise the memory limit, use fewer --threads) or a missing dependency \
                     (see `ldd {p}`); or reinstall it: {ORT_FIX}",
                    p = path.display()
                )
            })?;
        let pool = |e: ort::Error| format!("could not configure ONNX Runtime's thread pool: {e}");
        // No spinning: between graph calls the engine's own threads need the cores.
        let pool = ort::environment::GlobalThreadPoolOptions::default()
            .with_intra_threads(threads)
            .map_err(pool)?
            .with_inter_threads(1)
            .map_err(pool)?
            .with_spin_control(false)
            .map_err(pool)?;
        let env = builder
            .with_name("cdsmvs")
            .with_global_thread_pool(pool)
            .build()
            .map_err(|e| format!("could not start ONNX Runtime from {}: {e}", path.display()))?;
        tracing::debug!(path = %path.display(), threads, "ONNX Runtime loaded");
        Ok((path, env, threads))
    });
    match res {
        Ok((_, env, pool)) => {
            if *pool != threads {
                tracing::debug!("ONNX Runtime's thread pool has {pool} threads (asked for {threads}): one pool per process");
            }
            Ok(env)
        }
        Err(msg) => Err(Error::Runtime(msg.clone())),
    }
}

/// Threads in ONNX Runtime's pool, once [`environment`] succeeded.
pub fn pool_threads() -> Option<usize> {
    ENVIRONMENT.get().and_then(|r| r.as_ref().ok()).map(|(_, _, t)| *t)
}

/// The library file the process loaded, once [`environment`] succeeded.
pub fn loaded_library() -> Option<&'static Path> {
    ENVIRONMENT.get().and_then(|r| r.as_ref().ok()).map(|(p, _, _)| p.as_path())
}

/// [`call_error`] for `what`, as a `map_err` argument.
pub(crate) fn ort_err(what: &str) -> impl Fn(ort::Error) -> Error + '_ {
    move |e| call_error(what, &e)
}

/// Locks a session's mutex. A poisoned lock only means another thread panicked mid-call; the
/// session itself is intact.
pub(crate) fn lock(m: &std::sync::Mutex<Session>) -> std::sync::MutexGuard<'_, Session> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The error of a failed graph call: [`Error::OutOfMemory`] when ONNX Runtime could not allocate
/// (its arena or the C++ allocator), else [`Error::Runtime`].
pub fn call_error(what: &str, e: &ort::Error) -> Error {
    let msg = e.to_string();
    if msg.contains("Failed to allocate memory") || msg.contains("bad_alloc") {
        Error::OutOfMemory(format!("ONNX Runtime could not allocate while running the {what}"))
    } else {
        Error::Runtime(format!("{what}: {msg}"))
    }
}

/// How sessions are configured.
#[derive(Debug, Clone, Copy)]
pub struct SessionOptions {
    /// Where the graphs run (the execution provider; see [`crate::onnx::device`]).
    pub device: Device,
    /// Intra-op threads (0: one per core).
    pub threads: usize,
    /// Let idle intra-op threads spin between parallel sections. Off by default: between graph
    /// calls the engine's own threads (warping, accumulation) need the cores, and on a shared
    /// machine spinning threads take time from whatever else runs.
    pub spinning: bool,
    /// A CPU memory arena per session (ignored with `shared_arena`). Off by default: every
    /// session keeps its arena's high-water mark for its lifetime, so with one arena per graph
    /// the process holds the sum of all graphs' peaks.
    pub memory_arena: bool,
    /// Full graph optimisation (ONNX Runtime level 3, including the NCHWc layout); `false`
    /// stops at the extended level.
    pub full_optimisation: bool,
    /// Allocate from one memory arena shared by all sessions of the process (registered with the
    /// environment). The arena keeps its pages between calls, so buffers are not faulted in and
    /// zeroed by the kernel on every call, and as the graphs run one at a time it holds about
    /// the largest single call's memory rather than the sum over graphs.
    pub shared_arena: bool,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            device: Device::Cpu,
            threads: 0,
            spinning: false,
            memory_arena: false,
            full_optimisation: true,
            shared_arena: true,
        }
    }
}

static SHARED_ARENA: OnceLock<std::result::Result<(), String>> = OnceLock::new();

/// Make glibc's malloc return freed blocks of `threshold` bytes or more to the system at once
/// (a fixed `M_MMAP_THRESHOLD`; by default glibc raises the threshold to the largest block freed
/// so far, up to 32 MiB, and keeps later blocks of that size in its heaps, which then only grow).
/// Process-wide and idempotent; a no-op elsewhere than Linux with glibc. Returns whether it was
/// applied.
pub fn release_large_frees(threshold: usize) -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        extern "C" {
            fn mallopt(param: std::ffi::c_int, value: std::ffi::c_int) -> std::ffi::c_int;
        }
        const M_MMAP_THRESHOLD: std::ffi::c_int = -3;
        let v = std::ffi::c_int::try_from(threshold).unwrap_or(std::ffi::c_int::MAX);
        // SAFETY: mallopt only changes allocator parameters; glibc documents it as thread-safe.
        unsafe { mallopt(M_MMAP_THRESHOLD, v) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        let _ = threshold;
        false
    }
}

/// The outputs of a graph without inputs (the export's `kernel_weights`): name -> (shape, values).
pub fn graph_constants(
    env: &Environment,
    path: &Path,
    opts: SessionOptions,
) -> Result<crate::native::weights::TensorMap> {
    let mut sess = open_session(env, path, opts)?;
    let fail = |e: ort::Error| Error::Model(format!("{}: {e}", path.display()));
    let none: Vec<(std::borrow::Cow<'_, str>, ort::session::SessionInputValue<'_>)> = Vec::new();
    let outputs = sess.run(none).map_err(fail)?;
    let mut map = crate::native::weights::TensorMap::new();
    for (name, value) in outputs.iter() {
        let (shape, data) = value.try_extract_tensor::<f32>().map_err(fail)?;
        let shape = shape.iter().map(|&d| usize::try_from(d).unwrap_or(0)).collect();
        map.insert(name.to_string(), (shape, data.to_vec()));
    }
    Ok(map)
}

/// `Err(message)` of a non-null ONNX Runtime status (released here).
///
/// # Safety
/// `status` is null or a status returned by the loaded ONNX Runtime.
unsafe fn status_result(status: ort::sys::OrtStatusPtr) -> std::result::Result<(), String> {
    let status = status.0;
    if status.is_null() {
        return Ok(());
    }
    let api = ort::api();
    // SAFETY: a non-null status from the runtime carries a NUL-terminated message.
    let msg = unsafe {
        let m = std::ffi::CStr::from_ptr((api.GetErrorMessage)(status)).to_string_lossy().into_owned();
        (api.ReleaseStatus)(status);
        m
    };
    Err(msg)
}

/// Size of the shared arena's first region: 8 GiB of address space (512 MiB on 32-bit targets).
fn arena_region_bytes() -> usize {
    let mb: usize = if cfg!(target_pointer_width = "64") { 8 << 10 } else { 512 };
    mb.saturating_mul(1 << 20)
}

/// Register a CPU arena allocator with the environment once per process (see
/// [`SessionOptions::shared_arena`]); it grows by exactly what is requested.
pub fn register_shared_arena(env: &Environment) -> Result<()> {
    use ort::AsPointer;
    let res = SHARED_ARENA.get_or_init(|| {
        let info = ort::memory::MemoryInfo::new(
            ort::memory::AllocationDevice::CPU,
            0,
            ort::memory::AllocatorType::Arena,
            ort::memory::MemoryType::Default,
        )
        .map_err(|e| e.to_string())?;
        let api = ort::api();
        let keys = [
            c"arena_extend_strategy".as_ptr(),
            c"initial_chunk_size_bytes".as_ptr(),
            c"max_dead_bytes_per_chunk".as_ptr(),
        ];
        // One large first region that every call's buffers are carved from (best fit, freed
        // chunks coalesce), so calls of different graphs reuse the same pages instead of each
        // size class growing the arena; the region is only address space until pages are
        // touched, so resident memory stays at the largest call's high-water mark. Past it, grow
        // by exactly what is requested (kSameAsRequested); split chunks that would leave more
        // than 4 MiB unused.
        let values: [usize; 3] = [1, arena_region_bytes(), 4 << 20];
        let mut cfg: *mut ort::sys::OrtArenaCfg = std::ptr::null_mut();
        // SAFETY: the key and value arrays outlive the calls; the environment copies the
        // settings, so `cfg` is released right after registering; `env` and `info` are live.
        unsafe {
            status_result((api.CreateArenaCfgV2)(keys.as_ptr(), values.as_ptr(), keys.len(), &mut cfg))?;
            let r = status_result((api.CreateAndRegisterAllocator)(env.ptr() as *mut _, info.ptr(), cfg));
            (api.ReleaseArenaCfg)(cfg);
            r
        }
    });
    res.clone().map_err(|e| Error::Runtime(format!("could not register the shared memory arena: {e}")))
}

/// Open one graph with the requested optimisation level, thread count and memory settings.
pub fn open_session(env: &Environment, path: &Path, opts: SessionOptions) -> Result<Session> {
    let fail =
        |e: String| Error::Model(format!("{}: could not be opened by ONNX Runtime: {e}", path.display()));
    let threads = if opts.threads == 0 { rayon::current_num_threads() } else { opts.threads };
    let level =
        if opts.full_optimisation { GraphOptimizationLevel::Level3 } else { GraphOptimizationLevel::Level2 };
    let mut builder = Session::builder(env).map_err(|e| fail(e.to_string()))?;
    if opts.shared_arena {
        register_shared_arena(env)?;
        builder = builder.with_env_allocators().map_err(|e| fail(e.to_string()))?;
    }
    builder = execution_provider(builder, env, opts.device, threads, loaded_library())?;
    let device_fail = |e: String| match opts.device {
        Device::Cpu => fail(e),
        d => Error::Device {
            device: d.name(),
            msg: format!("{}: could not be opened on it: {e}", path.display()),
        },
    };
    builder
        .with_execution_providers([ort::ep::CPU::default()
            .with_arena_allocator(opts.memory_arena || opts.shared_arena)
            .build()])
        .map_err(|e| fail(e.to_string()))?
        .with_optimization_level(level)
        .map_err(|e| fail(e.to_string()))?
        .with_intra_threads(threads)
        .map_err(|e| fail(e.to_string()))?
        .with_inter_threads(1)
        .map_err(|e| fail(e.to_string()))?
        .with_intra_op_spinning(opts.spinning)
        .map_err(|e| fail(e.to_string()))?
        .with_inter_op_spinning(false)
        .map_err(|e| fail(e.to_string()))?
        .commit_from_file(path)
        .map_err(|e| device_fail(e.to_string()))
}
