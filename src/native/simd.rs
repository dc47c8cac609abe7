//! Helpers for loops that should vectorise: a branch-free `exp` and [`with_simd!`], which
//! compiles a loop for the vector width of the level the kernels run at.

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

/// Runs `$body` compiled for the vector width of `$isa` (a [`crate::native::Isa`]): AVX-512, AVX2
/// with FMA, or as the crate is compiled (baseline x86-64, where these row loops would not
/// vectorise beyond SSE2). Without `$isa`, the best this CPU has. The loops this wraps do
/// elementwise work and fixed-lane sums, without fused multiply-adds, so their results do not
/// depend on the width.
macro_rules! with_simd {
    ($isa:expr, $body:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
            unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            match crate::native::Isa::level($isa) {
                // SAFETY: an `Isa` exists only for levels the CPU has.
                crate::native::isa::Level::Avx512 => unsafe {
                    avx512(
                        #[inline(always)]
                        || $body,
                    )
                },
                // SAFETY: as above.
                crate::native::isa::Level::Avx2 => unsafe {
                    avx2(
                        #[inline(always)]
                        || $body,
                    )
                },
                crate::native::isa::Level::Portable => $body,
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _: crate::native::Isa = $isa;
            $body
        }
    }};
    ($body:expr) => {
        with_simd!(crate::native::Isa::best(), $body)
    };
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
