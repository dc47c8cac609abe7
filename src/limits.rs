//! Resource limits checked before any work, in plain numbers: thread counts, the memory this
//! process may use, and the memory a depth map of a given size and hypothesis count needs. The
//! engine applies them to its options ([`crate::engine::check_memory`]), so an impossible value is
//! an error that names the option and the memory instead of an abort on a failed allocation.

use crate::error::{Error, Result};
use std::path::Path;

/// At most this many threads per core are accepted (more only adds scheduling and memory).
pub const MAX_THREADS_PER_CORE: usize = 8;
/// The thread limit is at least this, whatever the core count.
pub const MIN_THREAD_LIMIT: usize = 32;

/// Cores the process may use (1 when the platform cannot say).
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The most threads accepted on a machine of `cores` cores: `MAX_THREADS_PER_CORE` per core, at
/// least [`MIN_THREAD_LIMIT`].
pub fn thread_limit(cores: usize) -> usize {
    cores.max(1).saturating_mul(MAX_THREADS_PER_CORE).max(MIN_THREAD_LIMIT)
}

/// Checks a thread count against the machine (`cores`): 0 means one thread per core; more threads
/// than cores is allowed with a warning; more than `MAX_THREADS_PER_CORE` per core (at least
/// [`MIN_THREAD_LIMIT`]) is an error. Returns the number of threads to use.
pub fn check_threads(requested: usize, cores: usize) -> Result<usize> {
    let cores = cores.max(1);
    if requested == 0 {
        return Ok(cores);
    }
    let limit = thread_limit(cores);
    if requested > limit {
        return Err(Error::InvalidOption {
            name: "--threads",
            value: requested.to_string(),
            msg: format!(
                "this machine has {cores} core(s); at most {limit} threads are accepted (0, the default, uses one \
                 per core)"
            ),
        });
    }
    if requested > cores {
        tracing::warn!(
            "--threads {requested} is more than the {cores} core(s) of this machine; the threads will share them"
        );
    }
    Ok(requested)
}

/// Checks `requested` with [`check_threads`] and sizes rayon's global pool with it (the pool the
/// warping, fusion and image code run on). An error building the pool (threads that could not be
/// started, a pool built before) is returned, not ignored.
pub fn init_thread_pool(requested: usize) -> Result<usize> {
    let threads = check_threads(requested, available_cores())?;
    rayon::ThreadPoolBuilder::new().num_threads(threads).build_global().map_err(|e| {
        Error::InvalidOption {
            name: "--threads",
            value: requested.to_string(),
            msg: format!("could not start the thread pool: {e}"),
        }
    })?;
    Ok(threads)
}

/// The part of [`estimate_memory`] that does not scale with the depth map: the program, ONNX
/// Runtime and the models, loaded before the first view.
pub const BASE_MEMORY: u64 = 300 << 20;

/// Bytes of memory a depth map of `width x height` (the network input size) with `views` views,
/// `ndepths` hypotheses per stage and `numdepth` base hypotheses needs, roughly: the runtime and
/// graphs (300 MB), per stage the cost volume and its regularisation (16 bytes a voxel; stage `s`
/// runs at 1/2^(2-s) of the size), per view the features and images (40 bytes a pixel), and the
/// base hypotheses (16 bytes each: the list and its copies). Calibrated on the measured peak RSS of 390 MB at 640x512 and
/// 805 MB at 1536x1152 (5 views, 48,32,8); it errs high, as a bound should.
pub fn estimate_memory(width: u64, height: u64, views: u64, ndepths: &[usize], numdepth: u64) -> u64 {
    const BASE: u64 = BASE_MEMORY;
    let stages = ndepths.len();
    let mut bytes = BASE;
    for (s, &d) in ndepths.iter().enumerate() {
        let shrink = 1u64 << (stages - 1 - s).min(16);
        let voxels = (d as u64).saturating_mul(width / shrink).saturating_mul(height / shrink);
        bytes = bytes.saturating_add(voxels.saturating_mul(16));
    }
    let pixels = width.saturating_mul(height);
    bytes = bytes.saturating_add(views.saturating_mul(pixels).saturating_mul(40));
    bytes.saturating_add(numdepth.saturating_mul(16))
}

/// [`estimate_memory`] for a lean run (`--lean-memory`): the parts that scale with the image take
/// 0.6 of their size (measured on DTU at its default size, 5 views: peak RSS 665 and 714 MiB
/// lean, native and ONNX backend, against 985 and 1,232 MiB).
pub fn lean_estimate(bytes: u64) -> u64 {
    const BASE: u64 = BASE_MEMORY;
    BASE + bytes.saturating_sub(BASE) / 5 * 3
}

pub(crate) fn gib(bytes: u64) -> String {
    format!("{:.1} GiB", bytes as f64 / f64::from(1u32 << 30))
}

/// The machine's physical memory in bytes (Linux: `MemTotal` of `/proc/meminfo`), or `None`.
pub fn physical_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The memory this process may use, and what sets it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryLimit {
    pub bytes: u64,
    /// "this machine has", "the process's address-space limit (ulimit -v) is", ...
    pub source: &'static str,
}

/// The smallest of the machine's memory, the control group's limit (cgroup v2 `memory.max`, v1
/// `memory.limit_in_bytes`) and the process's address-space and data limits (`ulimit -v`, `-d`);
/// `None` where none is known.
pub fn memory_limit() -> Option<MemoryLimit> {
    let mut found: Vec<MemoryLimit> = Vec::new();
    if let Some(bytes) = physical_memory() {
        found.push(MemoryLimit { bytes, source: "this machine has" });
    }
    if let Some(bytes) = cgroup_limit() {
        found.push(MemoryLimit { bytes, source: "the control group's memory limit is" });
    }
    #[cfg(unix)]
    {
        // RLIMIT_AS and RLIMIT_DATA: 9 and 2 on Linux, 5 and 2 on macOS and the BSDs.
        let (as_, data) = if cfg!(target_os = "linux") { (9, 2) } else { (5, 2) };
        if let Some(bytes) = rlimit(as_) {
            found.push(MemoryLimit { bytes, source: "the process's address-space limit (ulimit -v) is" });
        }
        if let Some(bytes) = rlimit(data) {
            found.push(MemoryLimit { bytes, source: "the process's data limit (ulimit -d) is" });
        }
    }
    found.into_iter().min_by_key(|l| l.bytes)
}

/// The soft limit of resource `resource`, or `None` when unlimited or unknown.
#[cfg(unix)]
fn rlimit(resource: std::ffi::c_int) -> Option<u64> {
    #[repr(C)]
    struct Rlimit {
        cur: u64,
        max: u64,
    }
    extern "C" {
        fn getrlimit(resource: std::ffi::c_int, rlim: *mut Rlimit) -> std::ffi::c_int;
    }
    let mut r = Rlimit { cur: 0, max: 0 };
    // SAFETY: getrlimit writes one struct rlimit (two 64-bit values on 64-bit Unix) into `r`.
    if cfg!(target_pointer_width = "64") && unsafe { getrlimit(resource, &mut r) } == 0 {
        // RLIM_INFINITY is all ones.
        (r.cur != u64::MAX && r.cur < 1 << 60).then_some(r.cur)
    } else {
        None
    }
}

/// The memory limit of this process's control group (Linux), or `None`.
fn cgroup_limit() -> Option<u64> {
    let groups = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    let mut limits = Vec::new();
    for line in groups.lines() {
        let mut parts = line.splitn(3, ':');
        let (_, controllers, path) = (parts.next()?, parts.next()?, parts.next()?);
        let path = path.trim_start_matches('/');
        let file = if controllers.is_empty() {
            Path::new("/sys/fs/cgroup").join(path).join("memory.max")
        } else if controllers.split(',').any(|c| c == "memory") {
            Path::new("/sys/fs/cgroup/memory").join(path).join("memory.limit_in_bytes")
        } else {
            continue;
        };
        if let Some(v) = std::fs::read_to_string(file).ok().and_then(|t| t.trim().parse::<u64>().ok()) {
            // v1 reports "unlimited" as a huge page-rounded number.
            if v < 1 << 60 {
                limits.push(v);
            }
        }
    }
    limits.into_iter().min()
}

/// Asks the system for `bytes` of memory and gives them back at once, without touching a page:
/// whether `what` can be allocated now. The check against the limits
/// (`engine::memory::check_memory`) sees the limits, not what the process already uses (an embedding
/// interpreter's own memory, other engines); the buffers (a depth map's, a decoded image's) are allocated as Rust
/// allocates, which aborts the process on failure, so this asks first and fails with
/// [`Error::OutOfMemory`] instead. Memory taken by others between this call and the allocations
/// is not covered.
pub fn reserve(bytes: u64, what: &str) -> Result<()> {
    if bytes == 0 {
        return Ok(());
    }
    let fail = || refused(bytes, what);
    let len = usize::try_from(bytes).map_err(|_| fail())?;
    #[cfg(unix)]
    {
        // mmap directly: the allocator of a program (cdsmvs-run's ends the process on a failed
        // allocation) is not asked, and an untouched mapping costs no page.
        // SAFETY: a fresh private anonymous mapping, unmapped before return, never accessed.
        unsafe {
            let p = libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            );
            if p == libc::MAP_FAILED {
                return Err(fail());
            }
            libc::munmap(p, len);
        }
    }
    #[cfg(not(unix))]
    {
        let mut probe: Vec<u8> = Vec::new();
        probe.try_reserve_exact(len).map_err(|_| fail())?;
    }
    Ok(())
}

/// The error of `bytes` for `what` that the system refused.
fn refused(bytes: u64, what: &str) -> Error {
    Error::OutOfMemory(format!(
        "{what} needs about {} more than the process already holds, and the system refused it \
         (the address-space, data or control-group limit, or the machine's memory)",
        human_bytes(bytes)
    ))
}

/// `e` with `context` (the view, the file) before its message when it is
/// [`Error::OutOfMemory`]; other errors name their thing already.
pub fn in_context(e: Error, context: &str) -> Error {
    match e {
        Error::OutOfMemory(m) => Error::OutOfMemory(format!("{context}: {m}")),
        e => e,
    }
}

/// `bytes` as MiB below a GiB, else as GiB with one decimal.
pub(crate) fn human_bytes(bytes: u64) -> String {
    if bytes < 1 << 30 {
        format!("{} MiB", bytes.div_ceil(1 << 20))
    } else {
        gib(bytes)
    }
}

/// Allocations from this size on are asked of the system first ([`reserve`]): in `cdsmvs-run`
/// a refused allocation ends the process (its allocator's choice), so the probe is what lets the
/// library name what was being allocated there too.
const PROBE_FROM: usize = 1 << 20;

/// An empty `Vec` with room for `n` elements, or [`Error::OutOfMemory`] naming `what()` and the
/// bytes (Rust's `Vec::with_capacity` aborts the process when the system refuses: an
/// embedding interpreter with it).
pub fn try_with_capacity<T>(n: usize, what: impl FnOnce() -> String) -> Result<Vec<T>> {
    let bytes = n.saturating_mul(std::mem::size_of::<T>());
    let mut v = Vec::new();
    if bytes >= PROBE_FROM {
        let what = what();
        reserve(bytes as u64, &what)?;
        v.try_reserve_exact(n).map_err(|_| refused(bytes as u64, &what))?;
    } else if v.try_reserve_exact(n).is_err() {
        return Err(refused(bytes as u64, &what()));
    }
    Ok(v)
}

/// Room in `v` for `more` elements beyond its length, or [`Error::OutOfMemory`] naming `what()`
/// (a `Vec` that grows by `extend` aborts the process when the system refuses).
pub fn try_reserve<T>(v: &mut Vec<T>, more: usize, what: impl FnOnce() -> String) -> Result<()> {
    if v.capacity() - v.len() >= more {
        return Ok(());
    }
    let bytes = v.len().saturating_add(more).saturating_mul(std::mem::size_of::<T>());
    if bytes >= PROBE_FROM {
        let what = what();
        reserve(bytes as u64, &what)?;
        v.try_reserve(more).map_err(|_| refused(bytes as u64, &what))
    } else {
        v.try_reserve(more).map_err(|_| refused(bytes as u64, &what()))
    }
}

/// `n` copies of `value`, allocated as [`try_with_capacity`] does.
pub fn try_filled<T: Clone>(n: usize, value: T, what: impl FnOnce() -> String) -> Result<Vec<T>> {
    let mut v = try_with_capacity(n, what)?;
    v.resize(n, value);
    Ok(v)
}

/// `n` values made by `f`, allocated as [`try_with_capacity`] does (for values that are not
/// `Clone`: atomics).
pub fn try_from_fn<T>(n: usize, f: impl FnMut() -> T, what: impl FnOnce() -> String) -> Result<Vec<T>> {
    let mut v = try_with_capacity(n, what)?;
    v.extend(std::iter::repeat_with(f).take(n));
    Ok(v)
}

/// The bytes of the file at `path`, in a buffer allocated as [`try_with_capacity`] does (a
/// file's whole size at once: `std::fs::read` aborts the process when the system refuses it); a
/// refusal is [`Error::OutOfMemory`] naming the file and its size.
pub fn read_file(path: &Path) -> Result<Vec<u8>> {
    use std::io::Read;
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let what = || format!("reading {} ({len} bytes)", path.display());
    let n = usize::try_from(len).map_err(|_| refused(len, &what()))?;
    let mut bytes = try_with_capacity(n, what)?;
    file.read_to_end(&mut bytes).map_err(|e| Error::io(path, e))?;
    Ok(bytes)
}

/// An array of `shape` filled with `value`, allocated as [`try_with_capacity`] does.
pub fn try_array<A: Clone, D: ndarray::Dimension>(
    shape: D,
    value: A,
    what: impl FnOnce() -> String,
) -> Result<ndarray::Array<A, D>> {
    let Some(n) = shape.size_checked() else { return Err(refused(u64::MAX, &what())) };
    let v = try_filled(n, value, what)?;
    ndarray::Array::from_shape_vec(shape, v).map_err(|e| Error::Shape(e.to_string()))
}

/// A copy of `a` in standard layout, allocated as [`try_with_capacity`] does.
pub fn try_copy<A: Clone, D: ndarray::Dimension>(
    a: ndarray::ArrayView<'_, A, D>,
    what: impl FnOnce() -> String,
) -> Result<ndarray::Array<A, D>> {
    let mut v = try_with_capacity(a.len(), what)?;
    v.extend(a.iter().cloned());
    ndarray::Array::from_shape_vec(a.raw_dim(), v).map_err(|e| Error::Shape(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Allocations the system refuses are the named error with the bytes; ones it grants hold
    /// what was asked.
    #[test]
    fn fallible_allocations() {
        let a = try_array(ndarray::Ix2(3, 4), 1.5f32, || "a test".into()).unwrap();
        assert_eq!(a.dim(), (3, 4));
        assert!(a.iter().all(|&v| v == 1.5));
        let c = try_copy(a.t(), || "a copy".into()).unwrap();
        assert_eq!(c, a.t());
        for n in [usize::MAX / 8, 1 << 61] {
            let e = try_filled(n, 0u64, || "resizing a test image".into()).unwrap_err().to_string();
            assert!(e.starts_with("out of memory: resizing a test image needs about"), "{e}");
        }
        let e = try_array(ndarray::Ix3(1 << 40, 1 << 40, 3), 0u8, || "huge".into()).unwrap_err();
        assert!(e.to_string().contains("huge needs about"), "{e}");
        assert_eq!(human_bytes(3 << 20), "3 MiB");
        assert_eq!(human_bytes(3 << 30), "3.0 GiB");
    }

    #[test]
    fn thread_counts() {
        assert_eq!(check_threads(0, 4).unwrap(), 4);
        assert_eq!(check_threads(3, 4).unwrap(), 3);
        assert_eq!(check_threads(8, 2).unwrap(), 8, "above the cores: a warning only");
        assert_eq!(check_threads(32, 2).unwrap(), 32);
        for absurd in [33, 10_000, usize::MAX] {
            let e = check_threads(absurd, 2).unwrap_err().to_string();
            assert!(e.contains("--threads") && e.contains("2 core(s)") && e.contains("at most 32"), "{e}");
        }
        assert!(check_threads(64, 8).is_ok());
        assert!(check_threads(65, 8).is_err());
    }

    #[test]
    fn memory_estimates_match_the_measurements_and_grow() {
        let mb = |b: u64| b >> 20;
        let small = estimate_memory(640, 512, 5, &[48, 32, 8], 192);
        let big = estimate_memory(1536, 1152, 5, &[48, 32, 8], 192);
        // Measured: 390 MB and 805 MB peak RSS; the estimate is a bound within a factor of 2.
        assert!((390..800).contains(&mb(small)), "{}", mb(small));
        assert!((805..1600).contains(&mb(big)), "{}", mb(big));
        assert!(estimate_memory(64000, 64000, 5, &[48, 32, 8], 192) > 1 << 40);
        assert!(estimate_memory(640, 512, 5, &[8_000_000, 8, 8], 192) > 100 << 30);
        assert!(estimate_memory(640, 512, 5, &[48, 32, 8], u64::from(u32::MAX)) > 64 << 30);
        assert_eq!(estimate_memory(u64::MAX, u64::MAX, u64::MAX, &[usize::MAX; 3], u64::MAX), u64::MAX);
    }

    #[test]
    fn the_memory_limit_is_at_most_the_machine_and_lean_runs_need_less() {
        if let (Some(limit), Some(machine)) = (memory_limit(), physical_memory()) {
            assert!(limit.bytes <= machine && limit.bytes > 0, "{limit:?}");
        }
        let full = estimate_memory(1600, 1184, 5, &[48, 32, 8], 192);
        let lean = lean_estimate(full);
        // Measured peaks at this size: 1,232 MiB (ONNX backend), 714 MiB lean.
        let mib = |b: u64| b >> 20;
        assert!(lean < full && mib(lean) >= 714 && mib(full) >= 1232 * 9 / 10, "{lean} {full}");
    }
}
