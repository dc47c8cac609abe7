//! Helpers for loops that should vectorise: a branch-free `exp` and [`with_avx512!`], which
//! compiles a loop for AVX-512 when the CPU has it.

/// `exp(x)`, branch-free so that loops over it vectorise (Cephes' polynomial, ~1 ulp).
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 12_582_912.0) - 12_582_912.0;
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let z = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * z + r + 1.0;
    // SAFETY: `n` is an integer in [-126, 127] (x was clamped), so the conversion is exact;
    // unlike `as`, it needs no saturation code, which kept this from vectorising.
    let n = unsafe { n.to_int_unchecked::<i32>() };
    y * f32::from_bits(((n + 127) as u32) << 23)
}

/// Runs `$body` compiled for AVX-512 when the CPU has it (the crate itself targets baseline
/// x86-64, where these row loops would not vectorise beyond SSE2).
macro_rules! with_avx512 {
    ($body:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
            unsafe fn fast<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            if crate::native::conv::native_available() {
                // SAFETY: the CPU has the features `fast` is compiled for.
                unsafe {
                    fast(
                        #[inline(always)]
                        || $body,
                    )
                }
            } else {
                $body
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $body
        }
    }};
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate() {
        for i in -870..880 {
            let x = i as f32 * 0.1;
            let (a, b) = (exp(x), x.exp());
            assert!((a - b).abs() <= 4e-7 * b, "exp({x}) = {a}, want {b}");
        }
    }
}
