//! Winograd F(2×2, 3×3) convolution for stride-1, padding-1 3x3 convs on the
//! `gemm`-crate path (CPUs without AVX-512).
//!
//! Each 2×2 block of outputs is computed from a 4×4 input tile with 16
//! products instead of 36: the input tiles are transformed (`V = Bᵀ d B`),
//! multiplied per transform position `ξ` with the transformed weights
//! (`M[ξ] = U[ξ] · V[ξ]`, 16 GEMMs of `[Co × Ci] · [Ci × tiles]`), and the
//! products transformed back (`Y = Aᵀ m A`). The GEMMs hold 4/9 of the direct
//! convolution's multiply-adds. F(2,3)'s matrices hold only 0, ±1 and ±½, so
//! the transforms are exact up to f32 rounding of a few additions: the
//! result differs from the direct convolution by a few ulps of the sums.

use rayon::prelude::*;

use super::conv::{sgemm, with_scratch, Epilogue, SendPtr};

/// Transform positions per tile.
const P: usize = 16;

/// `U[ξ][Co][Ci] = (G g Gᵀ)[ξ]` for every `[3, 3]` kernel `g` of the OIHW
/// weights, `G = [[1, 0, 0], [½, ½, ½], [½, −½, ½], [0, 0, 1]]`.
pub(super) fn transform_weights(oihw: &[f32], co: usize, ci: usize) -> Vec<f32> {
    let mut u = vec![0f32; P * co * ci];
    let gm = |g: [f32; 3]| {
        [
            g[0],
            0.5 * (g[0] + g[1] + g[2]),
            0.5 * (g[0] - g[1] + g[2]),
            g[2],
        ]
    };
    for o in 0..co {
        for c in 0..ci {
            let g = &oihw[(o * ci + c) * 9..][..9];
            // G g: 4 rows of 3, then (G g) Gᵀ: 4 × 4.
            let cols: [[f32; 4]; 3] = std::array::from_fn(|j| gm([g[j], g[3 + j], g[6 + j]]));
            for i in 0..4 {
                let row = gm([cols[0][i], cols[1][i], cols[2][i]]);
                for (j, &v) in row.iter().enumerate() {
                    u[((i * 4 + j) * co + o) * ci + c] = v;
                }
            }
        }
    }
    u
}

/// `out[Co × H·W] = epi(conv3x3(x))` (stride 1, padding 1) for one image
/// `x` of `[Ci, H, W]`, from weights `u` of [`transform_weights`]. `out` may
/// be uninitialised: every element is written. `epi` is applied to each
/// output row as it is formed.
///
/// # Safety
/// `out` must hold `co · h · w` elements and not alias `x` or the residual.
pub(super) unsafe fn conv_image(
    u: &[f32],
    x: &[f32],
    (ci, h, w): (usize, usize, usize),
    co: usize,
    out: *mut f32,
    epi: &Epilogue,
) {
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let t = th * tw;
    if t == 0 || co == 0 {
        return;
    }
    with_scratch(0, P * ci * t, |v| {
        let vp = SendPtr(v.as_mut_ptr());
        // Input transform, one channel per task: V[ξ][c][tile]. Per tile
        // row, the 16 tile elements of all `tw` tiles are gathered into
        // contiguous arrays first, so the transform is elementwise over
        // tiles (vectorised) and each V row is written as one run.
        (0..ci).into_par_iter().for_each(|c| {
            let plane = &x[c * h * w..(c + 1) * h * w];
            // Row `y` of the plane padded by one column left and enough
            // zeros right for the last tile.
            let wp = 2 * tw + 2;
            let mut row = vec![0f32; wp];
            let (mut d, mut tmp) = (vec![0f32; 16 * tw], vec![0f32; 16 * tw]);
            for ty in 0..th {
                for i in 0..4 {
                    let y = (2 * ty + i) as isize - 1;
                    row.fill(0.0);
                    if y >= 0 && (y as usize) < h {
                        row[1..1 + w].copy_from_slice(&plane[y as usize * w..][..w]);
                    }
                    for j in 0..4 {
                        let dst = &mut d[(i * 4 + j) * tw..][..tw];
                        for (k, e) in dst.iter_mut().enumerate() {
                            *e = row[2 * k + j];
                        }
                    }
                }
                // SAFETY: rows (ξ, c) of V, tiles of row `ty`: disjoint for
                // the 16 ξ, and tasks own their channel.
                let v: [&mut [f32]; P] = std::array::from_fn(|xi| unsafe {
                    std::slice::from_raw_parts_mut(vp.get().add((xi * ci + c) * t + ty * tw), tw)
                });
                transform_in(&d, v, &mut tmp, tw);
            }
        });
        with_scratch(2, P * co * t, |m| {
            let mp = SendPtr(m.as_mut_ptr());
            // The 16 GEMMs, split further by output channels only when there
            // are more threads than GEMMs (each split packs V[ξ] again):
            // M[ξ][Co][tile].
            let chunks = rayon::current_num_threads().div_ceil(P).clamp(1, co);
            (0..P * chunks).into_par_iter().for_each(|i| {
                let (xi, ch) = (i / chunks, i % chunks);
                let (o0, o1) = (co * ch / chunks, co * (ch + 1) / chunks);
                // SAFETY: U[ξ], V[ξ] and rows o0..o1 of M[ξ] lie within their
                // buffers; tasks write disjoint rows.
                unsafe {
                    sgemm(
                        o1 - o0,
                        t,
                        ci,
                        mp.get().add((xi * co + o0) * t),
                        t,
                        false,
                        u.as_ptr().add((xi * co + o0) * ci),
                        ci,
                        1,
                        vp.get().add(xi * ci * t),
                        t,
                    )
                };
            });
            // Output transform and epilogue, one channel per task, a row of
            // tiles at a time (elementwise over tiles, as the input's).
            let dst = SendPtr(out);
            (0..co).into_par_iter().for_each(|o| {
                let n = h * w;
                // SAFETY: this task writes channel `o` of the output only.
                let y = unsafe { std::slice::from_raw_parts_mut(dst.get().add(o * n), n) };
                let (mut yv, mut tmp) = (vec![0f32; 4 * tw], vec![0f32; 8 * tw]);
                let mut row = vec![0f32; w];
                for ty in 0..th {
                    // SAFETY: rows (ξ, o) of M, tiles of row `ty`; complete
                    // (the GEMMs are done).
                    let m: [&[f32]; P] = std::array::from_fn(|xi| unsafe {
                        std::slice::from_raw_parts(mp.get().add((xi * co + o) * t + ty * tw), tw)
                    });
                    transform_out(m, &mut yv, &mut tmp, tw);
                    for i in 0..2 {
                        let yy = 2 * ty + i;
                        if yy >= h {
                            break;
                        }
                        // Columns 2k and 2k + 1 come from tile k's (i, 0), (i, 1).
                        for (xx, e) in row.iter_mut().enumerate() {
                            *e = yv[(i * 2 + xx % 2) * tw + xx / 2];
                        }
                        epi.segment(o, yy * w, Some(&row), &mut y[yy * w..(yy + 1) * w]);
                    }
                }
            });
        });
    });
}

/// `V = Bᵀ d B` for `n` tiles at once: `d[(i·4 + j)·n + k]` is element
/// `(i, j)` of tile `k`'s input, `v[i·4 + j][k]` that of its transform;
/// `t` is scratch of `16·n`.
/// `Bᵀ = [[1, 0, −1, 0], [0, 1, 1, 0], [0, −1, 1, 0], [0, 1, 0, −1]]`.
fn transform_in(d: &[f32], mut v: [&mut [f32]; P], t: &mut [f32], n: usize) {
    let e = |i: usize, j: usize| &d[(i * 4 + j) * n..][..n];
    // t = Bᵀ d, per column j.
    for j in 0..4 {
        let (d0, d1, d2, d3) = (e(0, j), e(1, j), e(2, j), e(3, j));
        let (t01, t23) = t.split_at_mut(8 * n);
        let (t0, t1) = t01.split_at_mut(4 * n);
        let (t2, t3) = t23.split_at_mut(4 * n);
        let (t0, t1, t2, t3) = (
            &mut t0[j * n..][..n],
            &mut t1[j * n..][..n],
            &mut t2[j * n..][..n],
            &mut t3[j * n..][..n],
        );
        for k in 0..n {
            t0[k] = d0[k] - d2[k];
            t1[k] = d1[k] + d2[k];
            t2[k] = d2[k] - d1[k];
            t3[k] = d1[k] - d3[k];
        }
    }
    // v = t B, per row i.
    for (i, vi) in v.chunks_exact_mut(4).enumerate() {
        let r = |j: usize| &t[(i * 4 + j) * n..][..n];
        let (r0, r1, r2, r3) = (r(0), r(1), r(2), r(3));
        let [v0, v1, v2, v3] = vi else { unreachable!() };
        let (v0, v1, v2, v3) = (&mut v0[..n], &mut v1[..n], &mut v2[..n], &mut v3[..n]);
        for k in 0..n {
            v0[k] = r0[k] - r2[k];
            v1[k] = r1[k] + r2[k];
            v2[k] = r2[k] - r1[k];
            v3[k] = r1[k] - r3[k];
        }
    }
}

/// `Y = Aᵀ m A` for `n` tiles at once: `m[i·4 + j][k]` is element `(i, j)`
/// of tile `k`'s products, `y` is `[2 × 2][n]`; `t` is scratch of `8·n`.
/// `Aᵀ = [[1, 1, 1, 0], [0, 1, −1, −1]]`.
fn transform_out(m: [&[f32]; P], y: &mut [f32], t: &mut [f32], n: usize) {
    let e = |i: usize, j: usize| &m[i * 4 + j][..n];
    // t = Aᵀ m: 2 × 4.
    for j in 0..4 {
        let (m0, m1, m2, m3) = (e(0, j), e(1, j), e(2, j), e(3, j));
        let (ta, tb) = t.split_at_mut(4 * n);
        let (ta, tb) = (&mut ta[j * n..][..n], &mut tb[j * n..][..n]);
        for k in 0..n {
            ta[k] = m0[k] + m1[k] + m2[k];
            tb[k] = m1[k] - m2[k] - m3[k];
        }
    }
    for i in 0..2 {
        let r = |j: usize| &t[(i * 4 + j) * n..][..n];
        let (r0, r1, r2, r3) = (r(0), r(1), r(2), r(3));
        let (ya, yb) = y[i * 2 * n..][..2 * n].split_at_mut(n);
        for k in 0..n {
            ya[k] = r0[k] + r1[k] + r2[k];
            yb[k] = r1[k] - r2[k] - r3[k];
        }
    }
}
