//! The weight gradient of a 3x3 stride-1 padding-1 convolution as
//! Winograd, for training.
//!
//! `dW[o][c] = Σₙ Σₚ dY[n][o][p] · X[n][c][p + k − 1]` is, tile by tile of
//! the output, the transpose of the forward's bilinear form
//! `Y = Aᵀ[(G g Gᵀ) ⊙ (Bᵀ d B)]A`:
//! `dW = Gᵀ[Σ_tiles (A dY Aᵀ) ⊙ (Bᵀ d B)]G`. So the input tiles are
//! transformed as in the forward (`V`), each output-gradient tile of `m × m`
//! is spread to `a × a` (`D = A dY Aᵀ`, zeros past the image), and the sum
//! over tiles is `a²` GEMMs `M[ξ] = D[ξ] · V[ξ]ᵀ` of `[Co × tiles] ·
//! [tiles × Ci]` whose reduction runs over every tile of every image:
//! F(4×4)'s 36 products per 16 outputs against im2col's 144.
//!
//! The images run in groups (a given number per group), one group per
//! task, each summing its tiles in the `sgemm` blocks of its tile count;
//! the groups' sums are added in the order of the images, so the bits do
//! not depend on the number of threads.

use rayon::prelude::*;

use super::super::ptr::SendPtr;
use super::super::scratch::{with_scratch, Scratch, SMALL};
use super::super::sgemm::sgemm_strided;
use super::{
    lanes, par_gemms, place, spread_planes, transform_inputs, Grid, Level, Planes, Simd, Tile,
    Transform, F2, F4, LANES,
};

/// `dW` `[Co, Ci, 3, 3]` of the 3x3 stride-1 padding-1 convolution of the
/// `n` images `x` (`[n, Ci, h, w]`) whose output gradient is `dy`
/// (`[n, Co, h, w]`), on `tile`, in groups of `group` images; `simd`: the
/// transforms' vector code, as far as the CPU has it.
pub(crate) fn grad_weight(
    x: &[f32],
    dy: &[f32],
    (n, ci, co, h, w): (usize, usize, usize, usize, usize),
    tile: Tile,
    simd: Simd,
    group: usize,
) -> Vec<f32> {
    assert!(x.len() >= n * ci * h * w && dy.len() >= n * co * h * w);
    let simd = simd.min(Simd::cpu());
    // One level per image: `x` of its input, `out` of its output gradient.
    let levels = Level::images(n, (ci * h * w, co * h * w), (h, w));
    match tile {
        Tile::F2 => grad::<F2, 2, 4>(simd, x, dy, (ci, co), &levels, group),
        Tile::F4 => grad::<F4, 4, 6>(simd, x, dy, (ci, co), &levels, group),
    }
}

fn grad<T: Transform<M, A>, const M: usize, const A: usize>(
    simd: Simd,
    x: &[f32],
    dy: &[f32],
    (ci, co): (usize, usize),
    levels: &[Level],
    group: usize,
) -> Vec<f32> {
    let mut dw = vec![0f32; co * ci * 9];
    if levels.is_empty() || co == 0 || ci == 0 {
        return dw;
    }
    // Each group's M[ξ], then their sum in the groups' order.
    let mut parts = levels
        .par_chunks(group.max(1))
        .map(|g| products::<T, M, A>(simd, x, dy, (ci, co), g))
        .collect::<Vec<_>>()
        .into_iter()
        .flatten();
    let Some(mut prods) = parts.next() else {
        return dw;
    };
    for part in parts {
        prods
            .par_chunks_mut(4096)
            .zip(part.par_chunks(4096))
            .for_each(|(s, p)| {
                for (s, p) in s.iter_mut().zip(p) {
                    *s += p;
                }
            });
    }
    // dW = Gᵀ M G per (o, c), in f64.
    dw.par_chunks_mut(ci * 9).enumerate().for_each(|(o, row)| {
        for (c, k) in row.chunks_exact_mut(9).enumerate() {
            let m = |i: usize, j: usize| prods[((i * A + j) * co + o) * ci + c] as f64;
            // Columns first: rows[i][kx] = (Gᵀ m_i)[kx].
            let rows: [[f64; 3]; A] =
                std::array::from_fn(|i| T::gt(std::array::from_fn(|j| m(i, j))));
            for kx in 0..3 {
                let col = T::gt(std::array::from_fn(|i| rows[i][kx]));
                for ky in 0..3 {
                    k[ky * 3 + kx] = col[ky] as f32;
                }
            }
        }
    });
    dw
}

/// `M[ξ] = D[ξ] · V[ξ]ᵀ` (`[A² × Co × Ci]`, the sum over the tiles of
/// `levels`; `None` if they have none).
fn products<T: Transform<M, A>, const M: usize, const A: usize>(
    simd: Simd,
    x: &[f32],
    dy: &[f32],
    (ci, co): (usize, usize),
    levels: &[Level],
) -> Option<Vec<f32>> {
    let p = A * A;
    let (placed, t, written) = place::<T, M, A>(levels, simd);
    if t == 0 {
        return None;
    }
    // Only the first `t` columns are read (the reduction); the transforms
    // write up to `written`.
    let ts = written.max(t);
    let mut prods = Vec::<f32>::with_capacity(p * co * ci);
    with_scratch(0, p * ci * ts, |v| {
        let vp = SendPtr(v.as_mut_ptr());
        // SAFETY: V holds `p · ci` rows of `ts`; the levels lie within `x`.
        unsafe { transform_inputs::<T, M, A>(simd, x, ci, &placed, (ts, t, written), vp) };
        with_scratch(2, p * co * ts, |d| {
            let dp = SendPtr(d.as_mut_ptr());
            // D[ξ][o][tile], one output channel per task.
            // SAFETY: D holds `p · co` rows of `ts`; the levels' output
            // gradients lie within `dy`.
            unsafe {
                spread_planes::<T, M, A>(Planes::OutputGrad, simd, dy, co, &placed, ts, 0..0, dp)
            };
            // M[ξ] = D[ξ] · V[ξ]ᵀ, `[Co × Ci]`, split by output channels
            // only when there are more threads than GEMMs.
            let mp = SendPtr(prods.spare_capacity_mut().as_mut_ptr() as *mut f32);
            par_gemms(p, co, |xi, o0, o1| {
                // SAFETY: rows o0..o1 of D[ξ] and all of V[ξ] (read
                // transposed, strides (1, ts)) hold `t` columns; tasks write
                // disjoint rows of M.
                unsafe {
                    sgemm_strided(
                        o1 - o0,
                        ci,
                        t,
                        mp.get().add((xi * co + o0) * ci),
                        ci,
                        false,
                        dp.get().add((xi * co + o0) * ts),
                        ts,
                        1,
                        vp.get().add(xi * ci * ts),
                        1,
                        ts,
                    )
                };
            });
        });
    });
    // SAFETY: the GEMMs wrote every row of every M[ξ] (`t > 0` terms).
    unsafe { prods.set_len(p * co * ci) };
    Some(prods)
}

/// [`grad_plane`] compiled for AVX2; for F(4×4) on rows of whole vectors,
/// [`super::f4_simd`]'s, on AVX-512F vectors if `simd` says so (the same
/// values).
///
/// # Safety
/// The CPU must have `simd`'s ISA, AVX2 at least.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn grad_plane_avx2<'a, T: Transform<M, A>, const M: usize, const A: usize>(
    simd: Simd,
    plane: &[f32],
    g: &Grid,
    drow: impl FnMut(usize, usize) -> &'a mut [f32],
) {
    if T::TILE == Tile::F4 && g.tv.is_multiple_of(LANES) {
        if simd == Simd::Avx512 {
            // SAFETY: the caller's promise.
            return unsafe { super::f4_simd::avx512::grad_plane(plane, g, drow) };
        }
        // SAFETY: the caller's promise.
        return unsafe { super::f4_simd::avx2::grad_plane(plane, g, drow) };
    }
    grad_plane::<T, M, A>(plane, g, drow)
}

/// `D = A dY Aᵀ` for every tile of one output-gradient plane (`[h × w]`):
/// `drow(ξ, ty)` is row `ty`'s tiles of position `ξ` (`tv` of them; the
/// tiles past the image are zeros). Per tile row, the M rows are
/// transformed vertically (contiguous, over the whole row), split into
/// their M column phases (tiles do not overlap), and transformed
/// horizontally.
#[inline(always)]
pub(super) fn grad_plane<'a, T: Transform<M, A>, const M: usize, const A: usize>(
    plane: &[f32],
    g: &Grid,
    mut drow: impl FnMut(usize, usize) -> &'a mut [f32],
) {
    let (h, w, tv) = (g.h, g.w, g.tv);
    let wp = (M * tv).next_multiple_of(LANES);
    let mut buf = Scratch::take(SMALL, (M + A) * wp + M * tv);
    let (rows, rest) = buf.split_at_mut(M * wp);
    let (vert, phs) = rest.split_at_mut(A * wp);
    for ty in 0..g.th {
        for (i, r) in rows.chunks_exact_mut(wp).enumerate() {
            let y = M * ty + i;
            if y < h {
                r[..w].copy_from_slice(&plane[y * w..][..w]);
                r[w..].fill(0.0);
            } else {
                r.fill(0.0);
            }
        }
        {
            let mut src = rows.chunks_exact(wp);
            let mut dst = vert.chunks_exact_mut(wp);
            lanes(
                std::array::from_fn(|_| src.next().unwrap()),
                std::array::from_fn(|_| dst.next().unwrap()),
                wp,
                T::a,
            );
        }
        for (i, vi) in vert.chunks_exact(wp).enumerate() {
            for (j, ph) in phs.chunks_exact_mut(tv).enumerate() {
                for (k, d) in ph.iter_mut().enumerate() {
                    *d = vi[M * k + j];
                }
            }
            let mut src = phs.chunks_exact(tv);
            lanes(
                std::array::from_fn(|_| src.next().unwrap()),
                std::array::from_fn(|j| drow(i * A + j, ty)),
                tv,
                T::a,
            );
        }
    }
}
