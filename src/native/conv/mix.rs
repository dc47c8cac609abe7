//! Rows as linear combinations of rows, the transforms of [`super::winograd`]:
//! `dst[o] = relu?(sum_k coef[o][k] * src[k] + bias)`, vectorised along the rows. Every lane
//! takes the same fused multiply-adds in the same order at either width and in the portable
//! loop (`f32::mul_add`), so AVX-512 and AVX2 agree bit for bit and the portable path rounds the
//! transforms as they do (its direct tiles, unfused, still differ by rounding).

use crate::native::isa::Level;
use crate::native::Isa;

/// One mixing of `src.len()` rows into `dst.len()` rows of `len` values.
pub(super) struct Mix<'a> {
    /// `[dst.len()][src.len()]`.
    pub(super) coef: &'a [f32],
    pub(super) src: &'a [*const f32],
    /// Null: that row is not stored.
    pub(super) dst: &'a [*mut f32],
    pub(super) len: usize,
    pub(super) bias: f32,
    pub(super) relu: bool,
}

/// Runs `j` with the vectors of `isa` where its shape has a compiled kernel.
///
/// # Safety
/// Every `src` row readable and every non-null `dst` row writable for `len` values, no `dst`
/// row overlapping a `src` row or another `dst` row.
pub(super) unsafe fn mix(isa: Isa, j: &Mix<'_>) {
    debug_assert_eq!(j.coef.len(), j.src.len() * j.dst.len());
    #[cfg(target_arch = "x86_64")]
    {
        macro_rules! go {
            ($(($o:literal, $i:literal))*) => {
                match (isa.level(), j.dst.len(), j.src.len()) {
                    $(
                        (Level::Avx512, $o, $i) => return simd::x512::<$o, $i>(j),
                        (Level::Avx2, $o, $i) => return simd::x256::<$o, $i>(j),
                    )*
                    _ => {}
                }
            };
        }
        // Input transforms (t -> t rows) and output transforms (t -> m) of the tiles in use.
        go!(
            (3, 3)(4, 4)(5, 5)(6, 6)(7, 7)(8, 8)(10, 10)(12, 12)(14, 14)(2, 3)(4, 5)(6, 7)(2, 4)(4, 6)(6, 8)(
                2, 6
            )(4, 8)(6, 10)(2, 8)(4, 10)(6, 12)(2, 12)(4, 14)
        );
    }
    let _ = isa.level();
    scalar(j);
}

/// The portable loop (and every shape without a vector kernel).
unsafe fn scalar(j: &Mix<'_>) {
    let ni = j.src.len();
    for (o, &dst) in j.dst.iter().enumerate() {
        if dst.is_null() {
            continue;
        }
        let c = &j.coef[o * ni..(o + 1) * ni];
        for x in 0..j.len {
            let mut s = j.bias;
            for (c, src) in c.iter().zip(j.src) {
                s = c.mul_add(*src.add(x), s);
            }
            *dst.add(x) = if j.relu { s.max(0.0) } else { s };
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use super::Mix;
    use crate::native::vector::{Vector, V256, V512};

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn x512<const O: usize, const I: usize>(j: &Mix<'_>) {
        run::<V512, O, I>(j)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn x256<const O: usize, const I: usize>(j: &Mix<'_>) {
        run::<V256, O, I>(j)
    }

    // Registers indexed by row on purpose: the loops unroll into fixed names.
    #[allow(clippy::needless_range_loop)]
    #[inline(always)]
    unsafe fn run<V: Vector, const O: usize, const I: usize>(j: &Mix<'_>) {
        let src: [*const f32; I] = std::array::from_fn(|k| j.src[k]);
        let dst: [*mut f32; O] = std::array::from_fn(|o| j.dst[o]);
        let (b, z) = (V::splat(j.bias), V::zero());
        let mut x = 0;
        while x < j.len {
            let n = (j.len - x).min(V::LANES);
            let d: [V::R; I] = std::array::from_fn(|k| V::load_n(src[k].add(x), n));
            for o in 0..O {
                if dst[o].is_null() {
                    continue;
                }
                let mut s = b;
                for k in 0..I {
                    s = V::fmadd(V::splat(*j.coef.get_unchecked(o * I + k)), d[k], s);
                }
                if j.relu {
                    s = V::max(s, z);
                }
                V::store_n(dst[o].add(x), n, s);
            }
            x += V::LANES;
        }
    }
}
