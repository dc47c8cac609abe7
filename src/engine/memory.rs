//! The memory a run's options imply for a scene, checked against what the process may use
//! ([`crate::limits`]) before any work.

use crate::engine::{EngineOptions, Resolution};
use crate::error::{Error, Result};
use crate::io::images::network_size;
use crate::limits::{estimate_memory, gib, lean_estimate, MemoryLimit};
use crate::scene::Scene;

/// Checks that the largest depth map of `scene` under `options` fits in `limit`
/// ([`estimate_memory`] at each view's network size). The error names the options and the memory
/// they imply. Returns the estimate for the largest view.
pub fn check_memory(options: &EngineOptions, scene: &Scene, limit: MemoryLimit) -> Result<u64> {
    let (max_size, exact) = match options.resolution {
        Resolution::Exact(w, h) => (None, Some((w, h))),
        Resolution::MaxSize(m) => (Some(m), None),
        Resolution::Pad { max_size } => (max_size, None),
    };
    let mut worst = (0u64, 0u64, 0u64);
    for v in &scene.views {
        let (w, h) = match options.resolution {
            // Padding keeps the pixels and rounds up to multiples of 64.
            Resolution::Pad { .. } => {
                let long = f64::from(v.width.max(v.height).max(1));
                let s = max_size.map_or(1.0, |m| (f64::from(m) / long).min(1.0));
                let w = (f64::from(v.width) * s).ceil() as u64;
                let h = (f64::from(v.height) * s).ceil() as u64;
                (w.div_ceil(64) * 64, h.div_ceil(64) * 64)
            }
            _ => {
                let s = network_size(v.width, v.height, max_size, exact)?;
                (u64::from(s.width), u64::from(s.height))
            }
        };
        let bytes = view_estimate(options, w, h);
        if bytes > worst.0 {
            worst = (bytes, w, h);
        }
    }
    let (bytes, w, h) = worst;
    if bytes > limit.bytes {
        return Err(Error::InvalidOption {
            name: "--size/--max-size, --numdepth, --ndepths, --views",
            value: format!("{w}x{h}, {}, {:?}, {}", options.numdepth, options.ndepths, options.views),
            msg: format!(
                "a depth map would need about {} of memory and {} {}; use a smaller --size or --max-size, \
                 fewer hypotheses (--ndepths, --numdepth), fewer --views or --lean-memory on",
                gib(bytes),
                limit.source,
                gib(limit.bytes)
            ),
        });
    }
    Ok(bytes)
}

/// [`estimate_memory`] for one depth map of `w`x`h` network pixels under `options` (lean runs
/// need less).
pub(crate) fn view_estimate(options: &EngineOptions, w: u64, h: u64) -> u64 {
    let bytes = estimate_memory(w, h, options.views as u64, &options.ndepths, u64::from(options.numdepth));
    if options.lean(usize::try_from(w.saturating_mul(h)).unwrap_or(usize::MAX)) {
        lean_estimate(bytes)
    } else {
        bytes
    }
}

/// Asks the system for `bytes` of memory and gives them back at once, without touching a page:
/// whether the buffers of a depth map can be allocated now (see [`crate::limits::reserve`]).
pub fn reserve(bytes: u64, what: &str) -> Result<()> {
    crate::limits::reserve(bytes, what)
}

#[cfg(test)]
mod tests {
    use crate::engine::EngineOptions;
    use crate::limits::available_cores;

    /// Library users get the thread bound of `limits::check_threads` from the options' own check.
    /// A reservation the address space cannot hold is the named error, not an abort; one it can
    /// hold succeeds and is given back.
    #[test]
    fn reservations_fail_with_the_out_of_memory_error() {
        super::reserve(64 << 20, "a test").unwrap();
        super::reserve(0, "nothing").unwrap();
        let e = super::reserve(u64::MAX / 2, "a depth map of 9999999x9999999").unwrap_err().to_string();
        assert!(e.starts_with("out of memory: a depth map of 9999999x9999999 needs about"), "{e}");
        assert!(e.contains("--lean-memory"), "{e}");
    }

    #[test]
    fn the_options_bound_threads_as_the_limits_do() {
        let e =
            EngineOptions { threads: usize::MAX, ..Default::default() }.validate().unwrap_err().to_string();
        assert!(e.contains("threads") && e.contains("at most"), "{e}");
        EngineOptions { threads: available_cores(), ..Default::default() }.validate().unwrap();
    }
}
