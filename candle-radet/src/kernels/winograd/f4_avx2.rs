//! F(4×4, 3×3)'s input and output transforms written with AVX intrinsics,
//! for rows of whole 8-tile vectors.
//!
//! The portable transforms ([`super::input_plane`], [`super::output_plane`])
//! leave the column phase split and interleave, and the array plumbing
//! around them, to the compiler, which made them 50-70 ns per tile and
//! channel whether or not V was in cache, several times what their
//! arithmetic needs. Here the phases are 4x4 transposes of 128-bit lanes
//! and the arithmetic is the same sequence of multiplies and adds as
//! [`super::F4`]'s `bt` / `at` (no FMA contraction), so the results are
//! bit for bit those of the portable code (checked by the tests).

use std::arch::x86_64::*;

use super::{Grid, LANES};
use crate::kernels::epilogue::Epilogue;
use crate::kernels::scratch::{Scratch, SMALL};

/// The 8-float vector at `s[i..i + 8]`. Unchecked: the bounds checks cost
/// 20-25% of the transforms' time.
///
/// # Safety
/// `i + 8 <= s.len()`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn load(s: &[f32], i: usize) -> __m256 {
    debug_assert!(i + LANES <= s.len());
    // SAFETY: the caller's promise.
    unsafe { _mm256_loadu_ps(s.as_ptr().add(i)) }
}

/// Stores `v` at `d[i..i + 8]`, unchecked.
///
/// # Safety
/// `i + 8 <= d.len()`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn store(d: &mut [f32], i: usize, v: __m256) {
    debug_assert!(i + LANES <= d.len());
    // SAFETY: the caller's promise.
    unsafe { _mm256_storeu_ps(d.as_mut_ptr().add(i), v) }
}

/// `N` vectors at `s[i + t·stride..]`, `t < N`. (Loops, not
/// `std::array::from_fn`: its closures would not be inlined across the
/// target-feature boundary.)
///
/// # Safety
/// `i + (N − 1)·stride + 8 <= s.len()`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn loads<const N: usize>(s: &[f32], i: usize, stride: usize) -> [__m256; N] {
    let mut v = [_mm256_setzero_ps(); N];
    for (t, v) in v.iter_mut().enumerate() {
        // SAFETY: the caller's promise.
        *v = unsafe { load(s, i + t * stride) };
    }
    v
}

/// `[f(0), …, f(5)]`, for arrays of six built in the transforms. Not
/// `std::array::from_fn`: a closure written in a `#[target_feature]`
/// function is compiled with its features and `from_fn` is not, so
/// `from_fn` called it out of line (7% of a head conv's samples, for six
/// pointers per call). Forced inline, this runs in the caller's context.
#[inline(always)]
fn six<T>(mut f: impl FnMut(usize) -> T) -> [T; 6] {
    [f(0), f(1), f(2), f(3), f(4), f(5)]
}

/// The vector at `i` of each of `rows`.
///
/// # Safety
/// `i + 8 <= r.len()` for each row `r`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn loads_rows<const N: usize>(rows: &[&[f32]; N], i: usize) -> [__m256; N] {
    let mut v = [_mm256_setzero_ps(); N];
    for (v, r) in v.iter_mut().zip(rows) {
        // SAFETY: the caller's promise.
        *v = unsafe { load(r, i) };
    }
    v
}

/// `Bᵀ d` on eight lanes, in [`super::F4`]'s order of operations.
#[inline]
#[target_feature(enable = "avx2")]
fn bt([d0, d1, d2, d3, d4, d5]: [__m256; 6]) -> [__m256; 6] {
    let k = _mm256_set1_ps;
    let (add, sub, mul) = (_mm256_add_ps, _mm256_sub_ps, _mm256_mul_ps);
    let (h, one_h, two, two_h) = (k(0.5), k(1.5), k(2.0), k(2.5));
    [
        add(
            add(sub(sub(d0, mul(one_h, d1)), mul(two, d2)), mul(one_h, d3)),
            d4,
        ),
        add(add(sub(mul(h, d2), d1), mul(two_h, d3)), d4),
        add(add(sub(d1, mul(two_h, d2)), mul(h, d3)), d4),
        add(sub(mul(two, sub(d3, d1)), d2), d4),
        add(sub(mul(h, sub(d1, d3)), d2), d4),
        add(
            add(sub(sub(d1, mul(one_h, d2)), mul(two, d3)), mul(one_h, d4)),
            d5,
        ),
    ]
}

/// `Aᵀ m` on eight lanes, in [`super::F4`]'s order of operations.
#[inline]
#[target_feature(enable = "avx2")]
fn at([m0, m1, m2, m3, m4, m5]: [__m256; 6]) -> [__m256; 4] {
    let k = _mm256_set1_ps;
    let (add, sub, mul) = (_mm256_add_ps, _mm256_sub_ps, _mm256_mul_ps);
    let (s12, d12) = (add(m1, m2), sub(m1, m2));
    [
        add(add(add(m0, s12), m3), m4),
        sub(add(d12, mul(k(0.5), m3)), mul(k(2.0), m4)),
        add(add(s12, mul(k(0.25), m3)), mul(k(4.0), m4)),
        add(sub(add(d12, mul(k(0.125), m3)), mul(k(8.0), m4)), m5),
    ]
}

/// Eight tiles of four consecutive floats (`a[t]` holds tiles `2t, 2t+1`)
/// into their four phases: `p[j][k]` is element `j` of tile `k`.
#[inline]
#[target_feature(enable = "avx2")]
fn split4([a0, a1, a2, a3]: [__m256; 4]) -> [__m256; 4] {
    // [T0 | T4], [T1 | T5], [T2 | T6], [T3 | T7]: then a 4x4 transpose in
    // each 128-bit lane.
    let b0 = _mm256_permute2f128_ps::<0x20>(a0, a2);
    let b1 = _mm256_permute2f128_ps::<0x31>(a0, a2);
    let b2 = _mm256_permute2f128_ps::<0x20>(a1, a3);
    let b3 = _mm256_permute2f128_ps::<0x31>(a1, a3);
    let (t0, t1) = (_mm256_unpacklo_ps(b0, b1), _mm256_unpackhi_ps(b0, b1));
    let (t2, t3) = (_mm256_unpacklo_ps(b2, b3), _mm256_unpackhi_ps(b2, b3));
    [
        _mm256_shuffle_ps::<0x44>(t0, t2),
        _mm256_shuffle_ps::<0xEE>(t0, t2),
        _mm256_shuffle_ps::<0x44>(t1, t3),
        _mm256_shuffle_ps::<0xEE>(t1, t3),
    ]
}

/// The inverse of [`split4`]: four phases of eight tiles into the tiles'
/// consecutive floats.
#[inline]
#[target_feature(enable = "avx2")]
fn join4([c0, c1, c2, c3]: [__m256; 4]) -> [__m256; 4] {
    let (t0, t1) = (_mm256_unpacklo_ps(c0, c1), _mm256_unpackhi_ps(c0, c1));
    let (t2, t3) = (_mm256_unpacklo_ps(c2, c3), _mm256_unpackhi_ps(c2, c3));
    // Tiles [0 | 4], [1 | 5], [2 | 6], [3 | 7].
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    [
        _mm256_permute2f128_ps::<0x20>(u0, u1),
        _mm256_permute2f128_ps::<0x20>(u2, u3),
        _mm256_permute2f128_ps::<0x31>(u0, u1),
        _mm256_permute2f128_ps::<0x31>(u2, u3),
    ]
}

/// [`super::input_plane`] for F(4×4) on a grid of whole vectors
/// (`g.tv % 8 == 0`), in the same order: every tile row's vertical
/// transform and phases first, then each row `i` of the transform over all
/// tile rows.
#[target_feature(enable = "avx2")]
pub(super) fn input_plane<'a>(
    plane: &[f32],
    g: &Grid,
    mut vrow: impl FnMut(usize, usize) -> &'a mut [f32],
) {
    const L: usize = LANES;
    let (h, w, tv) = (g.h, g.w, g.tv);
    // (The unchecked stores below rely on it.)
    assert!(tv.is_multiple_of(L));
    // Phases hold tiles 0..=tv (the last tile reads the next one's first two
    // columns), in whole blocks of eight. A vertically transformed row holds
    // column x of the image at x + 1, and zeros left and right, to the
    // blocks' 4·nb columns (at least w + 32: the last vector's store fits).
    let nb = (tv + 1).next_multiple_of(L);
    let wp = 4 * nb;
    assert!(w + L <= wp && tv < nb);
    // The phases, the vertical rows and a row of zeros, in a reused buffer
    // per thread rather than fresh zeroed ones per plane. The phases are
    // written before they are read (stale contents do); only columns
    // 1..=w + 8 of `vert` are ever written (a transform of zeros past w), so
    // its padding stays zero once zeroed here.
    let nphs = g.th * 6 * 4 * nb;
    let mut buf = Scratch::take(SMALL, nphs + 6 * wp + w);
    let (phs, rest) = buf.split_at_mut(nphs);
    let (vert, zeros) = rest.split_at_mut(6 * wp);
    vert.fill(0.0);
    zeros.fill(0.0);
    let zeros = &*zeros;
    for (ty, ph_row) in phs.chunks_exact_mut(6 * 4 * nb).enumerate() {
        // The tile row's six input rows; zeros above and below the image.
        let rows: [&[f32]; 6] = six(|i| {
            let y = (4 * ty + i) as isize - 1;
            if y >= 0 && (y as usize) < h {
                &plane[y as usize * w..][..w]
            } else {
                zeros
            }
        });
        let mut x = 0;
        while x + L <= w {
            // SAFETY: the rows hold `w` floats; `x + 9 <= w + 8 <= wp`.
            unsafe {
                let d = loads_rows(&rows, x);
                for (i, v) in bt(d).into_iter().enumerate() {
                    store(vert, i * wp + x + 1, v);
                }
            }
            x += L;
        }
        if x < w {
            // The last partial vector, from zero-padded copies.
            let mut tail = [[0f32; L]; 6];
            for (t, r) in tail.iter_mut().zip(&rows) {
                t[..w - x].copy_from_slice(&r[x..]);
            }
            // SAFETY: as above (`x < w`).
            unsafe {
                let d = loads_rows(&tail.each_ref().map(|t| &t[..]), 0);
                for (i, v) in bt(d).into_iter().enumerate() {
                    store(vert, i * wp + x + 1, v);
                }
            }
        }
        for (vi, ph) in vert.chunks_exact(wp).zip(ph_row.chunks_exact_mut(4 * nb)) {
            for k in (0..tv).step_by(L) {
                // SAFETY: `k + 8 <= tv`: reads up to 4·tv <= wp = vi.len(),
                // writes up to 3·nb + tv <= 4·nb = ph.len().
                unsafe {
                    let a = loads(vi, 4 * k, L);
                    for (j, p) in split4(a).into_iter().enumerate() {
                        store(ph, j * nb + k, p);
                    }
                }
            }
            // Tile tv's phases 0 and 1, read as tile tv − 1's last columns.
            ph[tv] = vi[4 * tv];
            ph[nb + tv] = vi[4 * tv + 1];
        }
    }
    for i in 0..6 {
        for (ty, ph_row) in phs.chunks_exact(6 * 4 * nb).enumerate() {
            let ph = &ph_row[i * 4 * nb..][..4 * nb];
            let mut out: [&mut [f32]; 6] = six(|j| vrow(i * 6 + j, ty));
            assert!(out.iter().all(|o| o.len() >= tv));
            for k in (0..tv).step_by(L) {
                // Element j < 4 of tile k is phase j at k; elements 4 and 5
                // are phases 0 and 1 at k + 1.
                // SAFETY: `k + 8 <= tv < nb`: reads up to 3·nb + tv <=
                // ph.len(), writes up to `tv` of each row (checked above).
                unsafe {
                    let d = [
                        load(ph, k),
                        load(ph, nb + k),
                        load(ph, 2 * nb + k),
                        load(ph, 3 * nb + k),
                        load(ph, k + 1),
                        load(ph, nb + k + 1),
                    ];
                    for (o, v) in out.iter_mut().zip(bt(d)) {
                        store(o, k, v);
                    }
                }
            }
        }
    }
}

/// [`super::output_plane`] for F(4×4) on a grid of whole vectors
/// (`g.tv % 8 == 0`), in the same order.
#[target_feature(enable = "avx2")]
pub(super) fn output_plane<'a>(
    mrow: impl Fn(usize, usize) -> &'a [f32],
    g: &Grid,
    o: usize,
    epi: &Epilogue,
    y: &mut [f32],
) {
    const L: usize = LANES;
    let (h, w, tv) = (g.h, g.w, g.tv);
    // (The unchecked stores below rely on it.)
    assert!(tv.is_multiple_of(L));
    // vert = Aᵀ m for every tile row (`[ty][4 × 6 × tv]`, rows r·6 + j),
    // column j at a time over all tile rows.
    // Both buffers are written before they are read: a reused one per
    // thread, stale (as in [`input_plane`]).
    let nverts = g.th * 24 * tv;
    let mut buf = Scratch::take(SMALL, nverts + 4 * tv);
    let (verts, row) = buf.split_at_mut(nverts);
    for j in 0..6 {
        for (ty, vert) in verts.chunks_exact_mut(24 * tv).enumerate() {
            let rows: [&[f32]; 6] = six(|i| mrow(i * 6 + j, ty));
            assert!(rows.iter().all(|r| r.len() >= tv));
            for k in (0..tv).step_by(L) {
                // SAFETY: `k + 8 <= tv`: within the rows (checked above) and
                // the tile row's 24·tv values.
                unsafe {
                    let m = loads_rows(&rows, k);
                    for (r, v) in at(m).into_iter().enumerate() {
                        store(vert, (r * 6 + j) * tv + k, v);
                    }
                }
            }
        }
    }
    // The epilogue (as `Epilogue::segment`: `(x + bias) + residual`, then
    // ReLU) on whole vectors of the row; the row's last columns, past the
    // last whole vector, go through a row buffer and `segment`.
    let bias = _mm256_set1_ps(epi.bias.map_or(0.0, |b| b[o]));
    let zero = _mm256_setzero_ps();
    let whole = w / L * L;
    for (ty, vert) in verts.chunks_exact(24 * tv).enumerate() {
        for r in 0..4 {
            let yy = 4 * ty + r;
            if yy >= h {
                break;
            }
            let yrow = &mut y[yy * w..(yy + 1) * w];
            let res = epi.residual.map(|s| &s[o * epi.n + yy * w..][..w]);
            let vr = &vert[r * 6 * tv..][..6 * tv];
            for k in (0..tv).step_by(L) {
                // SAFETY: `k + 8 <= tv`: up to 5·tv + tv = vr.len().
                let v = unsafe { loads(vr, k, tv) };
                for (t, c) in join4(at(v)).into_iter().enumerate() {
                    // Columns x..x + 8 of the row: tile k's first, ...
                    let x = 4 * k + t * L;
                    if x + L <= whole {
                        let mut c = _mm256_add_ps(c, bias);
                        if let Some(res) = res {
                            // SAFETY: `x + 8 <= w = res.len()`.
                            c = _mm256_add_ps(c, unsafe { load(res, x) });
                        }
                        if epi.relu {
                            // (vmaxps returns its second operand for NaN: 0,
                            // as `segment`'s comparison.)
                            c = _mm256_max_ps(c, zero);
                        }
                        // SAFETY: `x + 8 <= w = yrow.len()`.
                        unsafe { store(yrow, x, c) };
                    } else {
                        // SAFETY: `x + 8 <= 4·(tv − 8) + 32 = row.len()`.
                        unsafe { store(row, x, c) };
                    }
                }
            }
            if whole < w {
                epi.segment(o, yy * w + whole, Some(&row[whole..w]), &mut yrow[whole..]);
            }
        }
    }
}
