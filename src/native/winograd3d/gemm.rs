//! The inner products of the 3D Winograd convolution: per transformed position `p`, the small
//! matrix product `M[p][co][t] = sum_ci U[p][ci][co] * V[p][ci][t]` over the channels,
//! vectorised along the tiles `t` (`R` output channels x `C` vectors of tiles per register
//! block). Every element is one chain of fused multiply-adds from zero in channel order, at
//! either width and in the portable loop (`f32::mul_add`), so all levels agree bit for bit.

use crate::native::isa::Level;
use crate::native::Isa;

/// One product: `u` `[cin][cout]`, `v` `[cin][tiles]`, `m` `[cout][tiles]` (`tiles` a multiple
/// of 16).
pub(super) struct Gemm<'a> {
    pub(super) u: &'a [f32],
    pub(super) v: &'a [f32],
    pub(super) m: &'a mut [f32],
    pub(super) cin: usize,
    pub(super) cout: usize,
    pub(super) tiles: usize,
}

/// Tiles per block of the portable loop and the granularity `tiles` must have.
pub(super) const TILE_ALIGN: usize = 16;

/// Runs `g` with the vectors of `isa`.
pub(super) fn gemm(isa: Isa, g: &mut Gemm<'_>) {
    assert!(
        g.u.len() >= g.cin * g.cout
            && g.v.len() >= g.cin * g.tiles
            && g.m.len() >= g.cout * g.tiles
            && g.tiles.is_multiple_of(TILE_ALIGN),
        "winograd3d gemm: buffers too small"
    );
    match isa.level() {
        // SAFETY: `isa` is a level this CPU has; bounds checked above.
        #[cfg(target_arch = "x86_64")]
        Level::Avx512 => unsafe { simd::x512(g) },
        #[cfg(target_arch = "x86_64")]
        Level::Avx2 => unsafe { simd::x256(g) },
        _ => scalar(g),
    }
}

/// The portable loop.
fn scalar(g: &mut Gemm<'_>) {
    let (cin, cout, n) = (g.cin, g.cout, g.tiles);
    for co in 0..cout {
        let row = &mut g.m[co * n..(co + 1) * n];
        row.fill(0.0);
        for ci in 0..cin {
            let u = g.u[ci * cout + co];
            for (s, v) in row.iter_mut().zip(&g.v[ci * n..(ci + 1) * n]) {
                *s = u.mul_add(*v, *s);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use super::Gemm;
    use crate::native::vector::{Vector, V256, V512};

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn x512(g: &mut Gemm<'_>) {
        run::<V512, 6, 4>(g)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn x256(g: &mut Gemm<'_>) {
        run::<V256, 4, 3>(g)
    }

    /// Blocks of `RM x CM` (at most), the edges with smaller const blocks.
    #[inline(always)]
    unsafe fn run<V: Vector, const RM: usize, const CM: usize>(g: &mut Gemm<'_>) {
        let vecs = g.tiles / V::LANES;
        let mut c0 = 0;
        while c0 < vecs {
            let c = (vecs - c0).min(CM);
            let mut r0 = 0;
            while r0 < g.cout {
                let r = (g.cout - r0).min(RM);
                macro_rules! go {
                    ($(($rr:literal, $cc:literal))*) => {
                        match (r, c) {
                            $(($rr, $cc) => block::<V, $rr, $cc>(g, r0, c0 * V::LANES),)*
                            _ => unreachable!("block {r}x{c}"),
                        }
                    };
                }
                go!((1, 1)(1, 2)(1, 3)(1, 4)(2, 1)(2, 2)(2, 3)(2, 4)(3, 1)(3, 2)(3, 3)(3, 4)(4, 1)(4, 2)(
                    4, 3
                )(4, 4)(5, 1)(5, 2)(5, 3)(5, 4)(6, 1)(6, 2)(6, 3)(6, 4));
                r0 += r;
            }
            c0 += c;
        }
    }

    // Registers indexed by block position on purpose: the loops unroll into fixed names.
    #[allow(clippy::needless_range_loop)]
    #[inline(always)]
    unsafe fn block<V: Vector, const R: usize, const C: usize>(g: &mut Gemm<'_>, co0: usize, t0: usize) {
        let (cout, n) = (g.cout, g.tiles);
        let mut acc = [[V::zero(); C]; R];
        let (u, v) = (g.u.as_ptr().add(co0), g.v.as_ptr().add(t0));
        for ci in 0..g.cin {
            let vp = v.add(ci * n);
            let x: [V::R; C] = std::array::from_fn(|k| V::load(vp.add(k * V::LANES)));
            let up = u.add(ci * cout);
            for r in 0..R {
                let b = V::splat(*up.add(r));
                for k in 0..C {
                    acc[r][k] = V::fmadd(b, x[k], acc[r][k]);
                }
            }
        }
        let m = g.m.as_mut_ptr().add(co0 * n + t0);
        for r in 0..R {
            for k in 0..C {
                V::store_n(m.add(r * n + k * V::LANES), V::LANES, acc[r][k]);
            }
        }
    }
}
