//! Buffers the engine and its kernels reuse from view to view: a pool of `f32` buffers, aligned
//! buffers, and huge-page advice for large ones.

use rayon::prelude::*;

use crate::error::{Error, Result};

/// `len` zeros; large buffers are advised to the kernel as transparent huge pages (before any
/// page is touched). The kernels read dozens of planes megabytes apart at once, which on 4 KiB
/// pages misses the TLB on nearly every row: at 1536x1152 that halved their speed.
///
/// An allocation the system refuses unwinds with [`AllocFailed`] (without the panic hook), which
/// [`catch_alloc_failure`] turns into [`Error::OutOfMemory`]: Rust's own collections would abort the
/// process, taking an embedding interpreter with it.
pub fn zeroed(len: usize) -> Vec<f32> {
    let v =
        try_zeroed(len).unwrap_or_else(|bytes| std::panic::resume_unwind(Box::new(AllocFailed { bytes })));
    advise_huge(&v);
    v
}

/// `len` zeros from the global allocator's zeroed pages, or the bytes it refused.
fn try_zeroed(len: usize) -> std::result::Result<Vec<f32>, usize> {
    if len == 0 {
        return Ok(Vec::new());
    }
    let layout = std::alloc::Layout::array::<f32>(len).map_err(|_| usize::MAX)?;
    // SAFETY: the layout's size is not zero; a non-null block of it holds `len` zeroed f32s, allocated
    // by the global allocator with the layout a Vec<f32> of capacity `len` has, so the Vec owns it.
    unsafe {
        let p = std::alloc::alloc_zeroed(layout).cast::<f32>();
        if p.is_null() {
            return Err(layout.size());
        }
        Ok(Vec::from_raw_parts(p, len, len))
    }
}

/// The unwinding payload of an engine buffer the system refused ([`zeroed`]).
#[derive(Debug)]
pub struct AllocFailed {
    pub bytes: usize,
}

/// Runs `f`, turning a refused engine buffer ([`AllocFailed`], raised on any thread of a rayon
/// operation inside `f` and carried back by it) into [`Error::OutOfMemory`]; any other panic goes on.
pub fn catch_alloc_failure<T>(what: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => match payload.downcast::<AllocFailed>() {
            Ok(a) => Err(Error::OutOfMemory(format!(
                "a buffer of {} for {what} could not be allocated",
                if a.bytes == usize::MAX {
                    "more than the address space".to_string()
                } else {
                    format!("{} MiB", a.bytes.div_ceil(1 << 20))
                }
            ))),
            Err(other) => std::panic::resume_unwind(other),
        },
    }
}

fn advise_huge(v: &[f32]) {
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        const MADV_HUGEPAGE: std::ffi::c_int = 14;
        extern "C" {
            fn madvise(addr: *mut std::ffi::c_void, len: usize, advice: std::ffi::c_int) -> std::ffi::c_int;
        }
        let (start, bytes) = (v.as_ptr() as usize, std::mem::size_of_val(v));
        if bytes < 2 * HUGE {
            return;
        }
        let first = start.next_multiple_of(HUGE);
        let end = (start + bytes) / HUGE * HUGE;
        if end > first {
            // SAFETY: the range lies inside `v`'s allocation; the advice changes no contents.
            // A refusal (THP off) is harmless, so the result is ignored.
            unsafe {
                madvise(first as *mut std::ffi::c_void, end - first, MADV_HUGEPAGE);
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = v;
}

/// Buffers to reuse. A network's layers allocate and drop maps of a few sizes over and over;
/// fresh allocations of that size are fresh pages from the kernel each time (page faults, zeroing),
/// which at large images costs more than the arithmetic. Dropping the pool frees everything.
#[derive(Debug, Default)]
pub struct Pool {
    free: std::sync::Mutex<Vec<Vec<f32>>>,
}

impl Pool {
    /// A buffer of `len` values, contents unspecified (for outputs written in full).
    pub fn dirty(&self, len: usize) -> Vec<f32> {
        let found = {
            let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
            let best = free
                .iter()
                .enumerate()
                .filter(|(_, v)| v.capacity() >= len)
                .min_by_key(|(_, v)| v.capacity())
                .map(|(i, _)| i);
            best.map(|i| free.swap_remove(i))
        };
        match found {
            Some(mut v) => {
                if v.len() >= len {
                    v.truncate(len);
                } else {
                    v.resize(len, 0.0);
                }
                v
            }
            None => zeroed(len),
        }
    }

    /// A buffer of `len` zeros.
    pub fn zeros(&self, len: usize) -> Vec<f32> {
        let mut v = self.dirty(len);
        v.par_chunks_mut(1 << 16).for_each(|c| c.fill(0.0));
        v
    }

    /// Bytes of the buffers given back and not handed out again.
    pub fn held_bytes(&self) -> u64 {
        let free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        free.iter().map(|v| (v.capacity() * std::mem::size_of::<f32>()) as u64).sum()
    }

    /// Free the buffers given back so far.
    pub fn clear(&self) {
        self.free.lock().unwrap_or_else(|p| p.into_inner()).clear();
    }

    /// Give a buffer back.
    pub fn put(&self, v: Vec<f32>) {
        if v.capacity() > 0 {
            self.free.lock().unwrap_or_else(|p| p.into_inner()).push(v);
        }
    }
}

/// A zero-initialised `f32` buffer whose first element is 64-byte aligned, so that pixel-major
/// rows of 8 or 16 channels never straddle cache lines.
#[derive(Debug, Clone, Default)]
pub struct AlignedVec {
    buf: Vec<f32>,
    off: usize,
    len: usize,
}

impl AlignedVec {
    /// `len` zeros.
    pub fn zeros(len: usize) -> Self {
        Self::aligned(zeroed(len + 16), len)
    }

    /// `len` values from `pool`'s buffers, zeroed or not (for callers that write all of them).
    pub fn from_pool(pool: &Pool, len: usize, zeroed: bool) -> Self {
        Self::aligned(if zeroed { pool.zeros(len + 16) } else { pool.dirty(len + 16) }, len)
    }

    /// Return the buffer to `pool`.
    pub fn recycle(self, pool: &Pool) {
        pool.put(self.buf);
    }

    fn aligned(buf: Vec<f32>, len: usize) -> Self {
        let off = (buf.as_ptr() as usize).wrapping_neg() % 64 / std::mem::size_of::<f32>();
        Self { buf, off, len }
    }
}

impl AlignedVec {
    /// Make it `len` zeros, keeping the allocation when it is large enough.
    pub(crate) fn reset(&mut self, len: usize) {
        if self.buf.len() < len + 16 {
            *self = Self::zeros(len);
        } else {
            self.len = len;
            self.fill(0.0);
        }
    }
}

impl std::ops::Deref for AlignedVec {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.buf[self.off..self.off + self.len]
    }
}

impl std::ops::DerefMut for AlignedVec {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.buf[self.off..self.off + self.len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A refused buffer, on the calling thread or a rayon worker, is the out-of-memory error; the
    /// pool works afterwards.
    #[test]
    fn refused_buffers_are_the_out_of_memory_error() {
        let pool = Pool::default();
        let huge = 1usize << 58; // 1 EiB of f32
        let e = catch_alloc_failure("a test", || Ok(pool.dirty(huge).len())).unwrap_err().to_string();
        assert!(e.starts_with("out of memory: a buffer of 1099511627776 MiB for a test"), "{e}");
        let e = catch_alloc_failure("a test", || {
            let n: usize =
                (0..4usize).into_par_iter().map(|i| if i == 2 { zeroed(huge).len() } else { i }).sum();
            Ok(n)
        })
        .unwrap_err();
        assert!(matches!(e, Error::OutOfMemory(_)), "{e}");
        assert_eq!(catch_alloc_failure("a test", || Ok(pool.zeros(1000).len())).unwrap(), 1000);
        let other =
            std::panic::catch_unwind(|| catch_alloc_failure("a test", || -> Result<()> { panic!("other") }));
        assert!(other.is_err(), "other panics go on");
    }
}
