//! SIGTERM and SIGINT (a scheduler's stop, Ctrl-C) end the run without leaving temporary files:
//! the signals are blocked in every thread and one thread waits for them (`sigwait`), so the clean-up
//! runs as ordinary code, not in a signal handler. It removes the temporary files being written
//! ([`cdsmvs::io::atomic::remove_in_flight_temps_wait`]: a streamed PLY's body, half-written depth maps),
//! prints one line and exits with 128 + the signal's number, as a shell reports a killed command.
//! Finished outputs (renamed into place) stay.

use std::ffi::c_int;

/// Blocks SIGTERM and SIGINT in this thread (and so in every thread started after) and starts the
/// thread that handles them. Call first in `main`, before any other thread starts.
pub fn install() {
    // SAFETY: the set is initialised by sigemptyset before use; the calls only read it.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGTERM);
        libc::sigaddset(&mut set, libc::SIGINT);
        if libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) != 0 {
            return;
        }
        let handler = std::thread::Builder::new().name("cdsmvs-signals".into()).spawn(move || {
            let mut sig: c_int = 0;
            if libc::sigwait(&set, &mut sig) == 0 {
                let removed = cdsmvs::io::atomic::remove_in_flight_temps_wait();
                let name = if sig == libc::SIGINT { "SIGINT" } else { "SIGTERM" };
                eprintln!(
                    "error: stopped by {name}; {removed} temporary file(s) removed, finished outputs kept; run the \
                     command again to resume or redo the rest"
                );
                std::process::exit(128 + sig);
            }
        });
        if handler.is_err() {
            // No handler thread: let the signals act as before.
            libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
        }
    }
}
