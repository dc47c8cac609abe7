//! The binary's allocator: the system's, except that an allocation that fails ends the process
//! with one `error: out of memory` line naming the size and the options that reduce memory, and
//! exit status 1, where Rust's default aborts (SIGABRT, a core dump, no advice). Temporary files
//! being written are removed first, so no partial output is left; finished outputs stay.
//!
//! The library's allocations are infallible (as Rust's collections are), and the options that
//! size the big buffers are checked against the memory limit before any work
//! (`cdsmvs::engine::check_memory`); this catches what the estimate cannot foresee: a limit on
//! address space that thread stacks and allocator arenas also use, or other processes' memory.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};

pub struct ExitOnOom;

static FAILED: AtomicBool = AtomicBool::new(false);

extern "C" {
    /// Ends the process without running exit handlers (which could allocate).
    fn _exit(status: std::ffi::c_int) -> !;
}

/// Writes the error with a fixed buffer (no allocation), removes in-flight temporary files, exits.
#[cold]
fn out_of_memory(bytes: usize) -> ! {
    if !FAILED.swap(true, Ordering::SeqCst) {
        let mut buf = [0u8; 512];
        let mut w = &mut buf[..];
        let _ = writeln!(
            w,
            "error: out of memory: an allocation of {} MiB failed; {}",
            bytes.div_ceil(1 << 20),
            cdsmvs::error::MEMORY_FIX
        );
        let used = 512 - w.len();
        let _ = std::io::stderr().write_all(&buf[..used]);
        // Small allocations may still succeed; the removal needs only a few.
        cdsmvs::io::atomic::remove_in_flight_temps();
    }
    // SAFETY: _exit is async-signal-safe and never returns.
    unsafe { _exit(1) }
}

// SAFETY: every call is forwarded to the system allocator with the same arguments; only a null
// result (which the caller would turn into an abort) is handled differently.
unsafe impl GlobalAlloc for ExitOnOom {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc(layout);
        if p.is_null() {
            out_of_memory(layout.size());
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc_zeroed(layout);
        if p.is_null() {
            out_of_memory(layout.size());
        }
        p
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = System.realloc(ptr, layout, new_size);
        if p.is_null() {
            out_of_memory(new_size);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
}
