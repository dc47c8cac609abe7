//! One register of `f32` lanes, for kernels written once for both x86 vector widths: 16 lanes
//! of AVX-512 ([`V512`]) or 8 of AVX2 + FMA ([`V256`]).
//!
//! The methods are `#[inline(always)]` without target features of their own: a kernel generic
//! over [`Vector`] is instantiated inside a `#[target_feature]` function of its width, into
//! which they and the intrinsics they call inline (a call per intrinsic would be ruinous).

use std::arch::x86_64::*;

/// A register of [`Vector::LANES`] `f32` values.
///
/// # Safety
/// Every method needs the CPU features of its type (callers hold an [`crate::native::Isa`] of
/// that level) and pointers valid for the lanes they touch.
pub(crate) trait Vector: Copy {
    type R: Copy;
    const LANES: usize;
    unsafe fn zero() -> Self::R;
    unsafe fn splat(v: f32) -> Self::R;
    /// All lanes from `p`.
    unsafe fn load(p: *const f32) -> Self::R;
    /// The first `n` lanes from `p` (`n <= LANES`; reads nothing past them), the rest zero.
    unsafe fn load_n(p: *const f32, n: usize) -> Self::R;
    /// The first `n` lanes to `p` (`n <= LANES`; writes nothing past them).
    unsafe fn store_n(p: *mut f32, n: usize, v: Self::R);
    /// `a * b + c`, rounded once.
    unsafe fn fmadd(a: Self::R, b: Self::R, c: Self::R) -> Self::R;
    unsafe fn max(a: Self::R, b: Self::R) -> Self::R;
    /// Fetch the cache line at `p` into L1 (never faults, any address).
    #[inline(always)]
    unsafe fn prefetch(p: *const f32) {
        _mm_prefetch::<_MM_HINT_T0>(p as *const i8);
    }
}

/// 16 lanes of AVX-512F.
#[derive(Clone, Copy)]
pub(crate) struct V512;

impl Vector for V512 {
    type R = __m512;
    const LANES: usize = 16;
    #[inline(always)]
    unsafe fn zero() -> __m512 {
        _mm512_setzero_ps()
    }
    #[inline(always)]
    unsafe fn splat(v: f32) -> __m512 {
        _mm512_set1_ps(v)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m512 {
        _mm512_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn load_n(p: *const f32, n: usize) -> __m512 {
        _mm512_maskz_loadu_ps(mask16(n), p)
    }
    #[inline(always)]
    unsafe fn store_n(p: *mut f32, n: usize, v: __m512) {
        _mm512_mask_storeu_ps(p, mask16(n), v)
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
        _mm512_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn max(a: __m512, b: __m512) -> __m512 {
        _mm512_max_ps(a, b)
    }
}

#[inline(always)]
fn mask16(n: usize) -> __mmask16 {
    if n >= 16 {
        0xffff
    } else {
        (1u16 << n) - 1
    }
}

/// 8 lanes of AVX2 with FMA.
#[derive(Clone, Copy)]
pub(crate) struct V256;

/// Lane masks for `maskload`/`maskstore`: the 8 values from `MASKS[8 - n]` on enable `n` lanes.
static MASKS: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];

#[inline(always)]
unsafe fn mask8(n: usize) -> __m256i {
    _mm256_loadu_si256(MASKS.as_ptr().add(8 - n.min(8)) as *const __m256i)
}

impl Vector for V256 {
    type R = __m256;
    const LANES: usize = 8;
    #[inline(always)]
    unsafe fn zero() -> __m256 {
        _mm256_setzero_ps()
    }
    #[inline(always)]
    unsafe fn splat(v: f32) -> __m256 {
        _mm256_set1_ps(v)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m256 {
        _mm256_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn load_n(p: *const f32, n: usize) -> __m256 {
        if n >= 8 {
            _mm256_loadu_ps(p)
        } else {
            _mm256_maskload_ps(p, mask8(n))
        }
    }
    #[inline(always)]
    unsafe fn store_n(p: *mut f32, n: usize, v: __m256) {
        if n >= 8 {
            _mm256_storeu_ps(p, v)
        } else {
            _mm256_maskstore_ps(p, mask8(n), v)
        }
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
        _mm256_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn max(a: __m256, b: __m256) -> __m256 {
        _mm256_max_ps(a, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Partial loads and stores touch exactly their lanes, at both widths.
    #[test]
    fn partial_loads_and_stores() {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(src: &[f32], n: usize, dst: &mut [f32]) {
            V256::store_n(dst.as_mut_ptr(), n, V256::load_n(src.as_ptr(), n));
        }
        #[target_feature(enable = "avx512f")]
        unsafe fn avx512(src: &[f32], n: usize, dst: &mut [f32]) {
            V512::store_n(dst.as_mut_ptr(), n, V512::load_n(src.as_ptr(), n));
        }
        let src: Vec<f32> = (1..=16).map(|i| i as f32).collect();
        for (lanes, ok) in [
            (8, std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")),
            (16, std::is_x86_feature_detected!("avx512f")),
        ] {
            if !ok {
                eprintln!("no {lanes}-lane vectors here");
                continue;
            }
            for n in 0..=lanes {
                let mut dst = vec![-1f32; 16];
                // SAFETY: the CPU has the features (checked above); 16 values either side.
                unsafe {
                    if lanes == 8 {
                        avx2(&src, n, &mut dst)
                    } else {
                        avx512(&src, n, &mut dst)
                    }
                }
                for (i, v) in dst.iter().enumerate() {
                    assert_eq!(*v, if i < n { src[i] } else { -1.0 }, "{lanes} lanes, n = {n}, lane {i}");
                }
            }
        }
    }
}
