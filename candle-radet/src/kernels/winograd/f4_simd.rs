//! F(4×4, 3×3)'s input, output and output-gradient transforms written with
//! vector intrinsics, for rows of whole 8-tile vectors: AVX2 (8 tiles per
//! vector) and AVX-512F (16 per vector; a row's last 8 tiles, when its
//! length is an odd number of 8s, as AVX2).
//!
//! The portable transforms ([`super::input_plane`], [`super::output_plane`],
//! [`super::grad::grad_plane`]) leave the column phase split and interleave,
//! and the array plumbing around them, to the compiler, which made them
//! 50-70 ns per tile and channel whether or not V was in cache, several
//! times what their arithmetic needs. Here the phases are transposes of
//! 128-bit lanes (AVX2) or two-source permutes (AVX-512), and the arithmetic
//! is the same sequence of multiplies and adds as [`super::F4`]'s `bt` /
//! `at` / `a` (no FMA contraction) whatever the width, so the results are
//! bit for bit those of the portable code (checked by the tests).
//!
//! One body per transform ([`kernels`]) serves both widths: it is
//! instantiated in a module per ISA ([`avx2`], [`avx512`]) over that
//! module's vector type and operations, every function compiled for the
//! ISA, so the intrinsics inline (a generic body over a trait of vector
//! operations, compiled without the features, called them out of line).

use super::{Grid, LANES};
use crate::kernels::epilogue::Epilogue;
use crate::kernels::scratch::{Scratch, SMALL};

/// `[f(0), …, f(5)]`, for arrays of six built in the transforms. Not
/// `std::array::from_fn`: a closure written in a `#[target_feature]`
/// function is compiled with its features and `from_fn` is not, so
/// `from_fn` called it out of line (7% of a head conv's samples, for six
/// pointers per call). Forced inline, this runs in the caller's context.
#[inline(always)]
fn six<T>(mut f: impl FnMut(usize) -> T) -> [T; 6] {
    [f(0), f(1), f(2), f(3), f(4), f(5)]
}

/// The enclosing module's vector type `V` of `L` floats and its
/// elementwise operations, from the ISA's intrinsics, compiled for
/// `$feature`.
macro_rules! vector_ops {
    ($feature:literal, $v:ty, $l:literal, $loadu:ident, $storeu:ident, $set1:ident,
     $add:ident, $sub:ident, $mul:ident, $max:ident) => {
        type V = $v;
        const L: usize = $l;

        /// The vector at `s[i..i + L]`, unchecked (the bounds checks cost
        /// 20-25% of the transforms' time).
        ///
        /// # Safety
        /// `i + L <= s.len()`.
        #[inline]
        #[target_feature(enable = $feature)]
        unsafe fn load(s: &[f32], i: usize) -> V {
            debug_assert!(i + L <= s.len());
            // SAFETY: the caller's promise.
            unsafe { $loadu(s.as_ptr().add(i)) }
        }

        /// Stores `v` at `d[i..i + L]`, unchecked.
        ///
        /// # Safety
        /// `i + L <= d.len()`.
        #[inline]
        #[target_feature(enable = $feature)]
        unsafe fn store(d: &mut [f32], i: usize, v: V) {
            debug_assert!(i + L <= d.len());
            // SAFETY: the caller's promise.
            unsafe { $storeu(d.as_mut_ptr().add(i), v) }
        }

        #[inline]
        #[target_feature(enable = $feature)]
        fn splat(x: f32) -> V {
            $set1(x)
        }

        #[inline]
        #[target_feature(enable = $feature)]
        fn add(a: V, b: V) -> V {
            $add(a, b)
        }

        #[inline]
        #[target_feature(enable = $feature)]
        fn sub(a: V, b: V) -> V {
            $sub(a, b)
        }

        #[inline]
        #[target_feature(enable = $feature)]
        fn mul(a: V, b: V) -> V {
            $mul(a, b)
        }

        /// `max(a, b)`: `b` where either is NaN (vmaxps).
        #[inline]
        #[target_feature(enable = $feature)]
        fn max(a: V, b: V) -> V {
            $max(a, b)
        }
    };
}

/// `$f(args…)` at `$k = 0, L, 2L, …` while `$k + L <= $n`, on the
/// enclosing module's vectors, then [`avx2`]'s `$f` in 8-lane steps while
/// `$k + 8 <= $n` (none when `L` is 8); evaluates to where it stopped.
/// `$f` is unsafe: the caller's block vouches for every `$k`.
macro_rules! blocks {
    ($n:expr, $k:ident => $f:ident($($arg:expr),*)) => {{
        let n = $n;
        let mut $k = 0;
        while $k + L <= n {
            $f($($arg),*);
            $k += L;
        }
        while $k + LANES <= n {
            super::avx2::$f($($arg),*);
            $k += LANES;
        }
        $k
    }};
}

/// The transforms over the enclosing module's vector `V` of `L` floats and
/// its operations (`splat`, `add`, `sub`, `mul`, `max`, `load`, `store`,
/// `split4`, `join4`), every function compiled for `$feature`. A row's
/// blocks run `L` tiles at a time, then 8 at a time on [`avx2`]'s blocks
/// ([`blocks`]).
macro_rules! kernels {
    ($feature:literal) => {
        /// `N` vectors at `s[i + t·stride..]`, `t < N`. (Loops, not
        /// `std::array::from_fn`: its closures would not be inlined across
        /// the target-feature boundary.)
        ///
        /// # Safety
        /// `i + (N − 1)·stride + L <= s.len()`.
        #[inline]
        #[target_feature(enable = $feature)]
        unsafe fn loads<const N: usize>(s: &[f32], i: usize, stride: usize) -> [V; N] {
            let mut v = [splat(0.0); N];
            for (t, v) in v.iter_mut().enumerate() {
                // SAFETY: the caller's promise.
                *v = unsafe { load(s, i + t * stride) };
            }
            v
        }

        /// The vector at `i` of each of `rows`.
        ///
        /// # Safety
        /// `i + L <= r.len()` for each row `r`.
        #[inline]
        #[target_feature(enable = $feature)]
        unsafe fn loads_rows<const N: usize>(rows: &[&[f32]; N], i: usize) -> [V; N] {
            let mut v = [splat(0.0); N];
            for (v, r) in v.iter_mut().zip(rows) {
                // SAFETY: the caller's promise.
                *v = unsafe { load(r, i) };
            }
            v
        }

        /// `Bᵀ d`, in [`super::super::F4`]'s order of operations.
        #[inline]
        #[target_feature(enable = $feature)]
        fn bt([d0, d1, d2, d3, d4, d5]: [V; 6]) -> [V; 6] {
            let (h, one_h, two, two_h) = (splat(0.5), splat(1.5), splat(2.0), splat(2.5));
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

        /// `Aᵀ m`, in [`super::super::F4`]'s order of operations.
        #[inline]
        #[target_feature(enable = $feature)]
        fn at([m0, m1, m2, m3, m4, m5]: [V; 6]) -> [V; 4] {
            let (s12, d12) = (add(m1, m2), sub(m1, m2));
            [
                add(add(add(m0, s12), m3), m4),
                sub(add(d12, mul(splat(0.5), m3)), mul(splat(2.0), m4)),
                add(add(s12, mul(splat(0.25), m3)), mul(splat(4.0), m4)),
                add(
                    sub(add(d12, mul(splat(0.125), m3)), mul(splat(8.0), m4)),
                    m5,
                ),
            ]
        }

        /// `A y`, in [`super::super::F4`]'s order of operations.
        #[inline]
        #[target_feature(enable = $feature)]
        fn a([y0, y1, y2, y3]: [V; 4]) -> [V; 6] {
            let (s02, s13) = (add(y0, y2), add(y1, y3));
            [
                y0,
                add(s02, s13),
                sub(s02, s13),
                add(
                    add(add(y0, mul(splat(0.5), y1)), mul(splat(0.25), y2)),
                    mul(splat(0.125), y3),
                ),
                sub(
                    add(sub(y0, mul(splat(2.0), y1)), mul(splat(4.0), y2)),
                    mul(splat(8.0), y3),
                ),
                y3,
            ]
        }

        /// Input rows' vertical transform of columns `x..x + L`, stored at
        /// `x + 1` of each of the six rows of `wp` in `vert`.
        ///
        /// # Safety
        /// The rows hold `x + L` floats at least, and `x + 1 + L <= wp`.
        #[inline]
        #[target_feature(enable = $feature)]
        pub(super) unsafe fn in_vertical(
            rows: &[&[f32]; 6],
            vert: &mut [f32],
            wp: usize,
            x: usize,
        ) {
            // SAFETY: the caller's promise.
            unsafe {
                let d = loads_rows::<6>(rows, x);
                for (i, v) in bt(d).into_iter().enumerate() {
                    store(vert, i * wp + x + 1, v);
                }
            }
        }

        /// Tiles `k..k + L` of a vertical row `vi` into the phases `ph`
        /// (rows of `nb`).
        ///
        /// # Safety
        /// `4·(k + L) <= vi.len()` and `3·nb + k + L <= ph.len()`.
        #[inline]
        #[target_feature(enable = $feature)]
        pub(super) unsafe fn in_phases(vi: &[f32], ph: &mut [f32], nb: usize, k: usize) {
            // SAFETY: the caller's promise.
            unsafe {
                let a = loads::<4>(vi, 4 * k, L);
                for (j, p) in split4(a).into_iter().enumerate() {
                    store(ph, j * nb + k, p);
                }
            }
        }

        /// The horizontal transform of tiles `k..k + L` into the six rows
        /// `out`: element j < 4 of tile k is phase j at k; elements 4 and 5
        /// are phases 0 and 1 at k + 1.
        ///
        /// # Safety
        /// `3·nb + k + L <= ph.len()`, `k + 1 + L <= nb`, and each row of
        /// `out` holds `k + L`.
        #[inline]
        #[target_feature(enable = $feature)]
        pub(super) unsafe fn in_horizontal(
            ph: &[f32],
            nb: usize,
            out: &mut [&mut [f32]; 6],
            k: usize,
        ) {
            // SAFETY: the caller's promise.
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

        /// [`super::super::input_plane`] for F(4×4) on a grid of whole
        /// 8-tile vectors (`g.tv % 8 == 0`), in the same order: every tile
        /// row's vertical transform and phases first, then each row `i` of
        /// the transform over all tile rows.
        ///
        /// # Safety
        /// The CPU must have the ISA.
        #[target_feature(enable = $feature)]
        pub(in super::super) unsafe fn input_plane<'a>(
            plane: &[f32],
            g: &Grid,
            mut vrow: impl FnMut(usize, usize) -> &'a mut [f32],
        ) {
            let (h, w, tv) = (g.h, g.w, g.tv);
            // (The unchecked stores below rely on it.)
            assert!(tv.is_multiple_of(LANES));
            // Phases hold tiles 0..=tv (the last tile reads the next one's
            // first two columns), in whole blocks of eight. A vertically
            // transformed row holds column x of the image at x + 1, and
            // zeros left and right, to the blocks' 4·nb columns (at least
            // w + 32: the last vector's store fits).
            let nb = (tv + 1).next_multiple_of(LANES);
            let wp = 4 * nb;
            assert!(w + LANES <= wp && tv < nb);
            // The phases, the vertical rows and a row of zeros, in a reused
            // buffer per thread rather than fresh zeroed ones per plane. The
            // phases are written before they are read (stale contents do);
            // only columns 1..=w + 8 of `vert` are ever written (a transform
            // of zeros past w), so its padding stays zero once zeroed here.
            let nphs = g.th * 6 * 4 * nb;
            let mut buf = Scratch::take(SMALL, nphs + 6 * wp + w);
            let (phs, rest) = buf.split_at_mut(nphs);
            let (vert, zeros) = rest.split_at_mut(6 * wp);
            vert.fill(0.0);
            zeros.fill(0.0);
            let zeros = &*zeros;
            for (ty, ph_row) in phs.chunks_exact_mut(6 * 4 * nb).enumerate() {
                // The next tile row's four new rows, fetched ahead: six row
                // streams at once are more than the hardware prefetcher
                // follows, and their first loads waited on L3 or DRAM.
                let next = (4 * ty + 5).min(h) * w..(4 * ty + 9).min(h) * w;
                crate::kernels::cpu::prefetch_l1(&plane[next]);
                // The tile row's six input rows; zeros above and below the
                // image.
                let rows: [&[f32]; 6] = six(|i| {
                    let y = (4 * ty + i) as isize - 1;
                    if y >= 0 && (y as usize) < h {
                        &plane[y as usize * w..][..w]
                    } else {
                        zeros
                    }
                });
                // SAFETY (all blocks): the rows hold `w` floats and the
                // vectors end at or below w, so the stores at x + 1 end
                // at or below w + 1 <= wp.
                let x = unsafe { blocks!(w, x => in_vertical(&rows, vert, wp, x)) };
                if x < w {
                    // The last partial vector, from zero-padded copies.
                    let mut tail = [[0f32; LANES]; 6];
                    for (t, r) in tail.iter_mut().zip(&rows) {
                        t[..w - x].copy_from_slice(&r[x..]);
                    }
                    let tail = tail.each_ref().map(|t| &t[..]);
                    // SAFETY: `x < w`: the store ends at x + 9 <= w + 8 <= wp.
                    unsafe { super::avx2::in_vertical(&tail, &mut vert[x..], wp, 0) };
                }
                for (vi, ph) in vert.chunks_exact(wp).zip(ph_row.chunks_exact_mut(4 * nb)) {
                    // SAFETY (all blocks): `k + L <= tv`: reads up to 4·tv <=
                    // wp = vi.len(), writes up to 3·nb + tv <= 4·nb = ph.len().
                    unsafe { blocks!(tv, k => in_phases(vi, ph, nb, k)) };
                    // Tile tv's phases 0 and 1, read as tile tv − 1's last
                    // columns.
                    ph[tv] = vi[4 * tv];
                    ph[nb + tv] = vi[4 * tv + 1];
                }
            }
            for i in 0..6 {
                for (ty, ph_row) in phs.chunks_exact(6 * 4 * nb).enumerate() {
                    let ph = &ph_row[i * 4 * nb..][..4 * nb];
                    let mut out: [&mut [f32]; 6] = six(|j| vrow(i * 6 + j, ty));
                    assert!(out.iter().all(|o| o.len() >= tv));
                    // SAFETY (all blocks): `k + L <= tv < nb`: reads up to
                    // 3·nb + tv <= ph.len(), writes up to `tv` of each row
                    // (checked above).
                    unsafe { blocks!(tv, k => in_horizontal(ph, nb, &mut out, k)) };
                }
            }
        }

        /// Column `j`'s vertical output transform of tiles `k..k + L` into
        /// the tile row's `vert` (rows `r·6 + j` of `tv`).
        ///
        /// # Safety
        /// `k + L <= tv`, each row holds `k + L`, and `vert` 24·tv.
        #[inline]
        #[target_feature(enable = $feature)]
        pub(super) unsafe fn out_vertical(
            rows: &[&[f32]; 6],
            vert: &mut [f32],
            tv: usize,
            j: usize,
            k: usize,
        ) {
            // SAFETY: the caller's promise.
            unsafe {
                let m = loads_rows::<6>(rows, k);
                for (r, v) in at(m).into_iter().enumerate() {
                    store(vert, (r * 6 + j) * tv + k, v);
                }
            }
        }

        /// Tiles `k..k + L` of one output row (columns 4k .. 4k + 4L) from
        /// its vertical rows `vr`: columns below `whole` through the
        /// epilogue into `r.yrow`, the others into `r.row` (and `r.lo`).
        ///
        /// # Safety
        /// `k + L <= tv`, `vr` holds 6·tv, `whole` <= the row's and the
        /// residual's lengths, and `r.row` holds 4·tv.
        #[inline]
        #[target_feature(enable = $feature)]
        pub(super) unsafe fn out_horizontal(
            vr: &[f32],
            tv: usize,
            k: usize,
            r: &mut super::Row,
            (bias, relu, whole): (f32, bool, usize),
        ) {
            // SAFETY: the caller's promise.
            unsafe {
                let v = loads::<6>(vr, k, tv);
                for (t, c) in join4(at(v)).into_iter().enumerate() {
                    // Columns x..x + L of the row: tile k's first, ...
                    let x = 4 * k + t * L;
                    if x + L <= whole {
                        let mut c = add(c, splat(bias));
                        if let Some(res) = r.res {
                            c = add(c, load(res, x));
                        }
                        if relu {
                            // (vmaxps returns its second operand for NaN:
                            // 0, as `segment`'s comparison.)
                            c = max(c, splat(0.0));
                        }
                        store(r.yrow, x, c);
                    } else {
                        store(r.row, x, c);
                        r.lo = r.lo.min(x);
                    }
                }
            }
        }

        /// [`super::super::output_plane`] for F(4×4) on a grid of whole
        /// 8-tile vectors (`g.tv % 8 == 0`), in the same order.
        ///
        /// # Safety
        /// The CPU must have the ISA.
        #[target_feature(enable = $feature)]
        pub(in super::super) unsafe fn output_plane<'a>(
            mrow: impl Fn(usize, usize) -> &'a [f32],
            g: &Grid,
            o: usize,
            epi: &Epilogue,
            y: &mut [f32],
        ) {
            let (h, w, tv) = (g.h, g.w, g.tv);
            // (The unchecked stores below rely on it.)
            assert!(tv.is_multiple_of(LANES));
            // vert = Aᵀ m for every tile row (`[ty][4 × 6 × tv]`, rows
            // r·6 + j), column j at a time over all tile rows. Both buffers
            // are written before they are read: a reused one per thread,
            // stale (as in `input_plane`).
            let nverts = g.th * 24 * tv;
            let mut buf = Scratch::take(SMALL, nverts + 4 * tv);
            let (verts, row) = buf.split_at_mut(nverts);
            for j in 0..6 {
                for (ty, vert) in verts.chunks_exact_mut(24 * tv).enumerate() {
                    let rows: [&[f32]; 6] = six(|i| mrow(i * 6 + j, ty));
                    assert!(rows.iter().all(|r| r.len() >= tv));
                    // SAFETY (all blocks): `k + L <= tv`: within the rows
                    // (checked above) and the tile row's 24·tv values.
                    unsafe { blocks!(tv, k => out_vertical(&rows, vert, tv, j, k)) };
                }
            }
            // The epilogue (as `Epilogue::segment`: `(x + bias) +
            // residual`, then ReLU) on whole vectors below `whole`; the
            // columns from the first vector past it go through the row
            // buffer and `segment`.
            let e = (epi.bias.map_or(0.0, |b| b[o]), epi.relu, w / LANES * LANES);
            for (ty, vert) in verts.chunks_exact(24 * tv).enumerate() {
                for rr in 0..4 {
                    let yy = 4 * ty + rr;
                    if yy >= h {
                        break;
                    }
                    let vr = &vert[rr * 6 * tv..][..6 * tv];
                    let mut r = super::Row {
                        yrow: &mut y[yy * w..(yy + 1) * w],
                        res: epi.residual.map(|s| &s[o * epi.n + yy * w..][..w]),
                        row: &mut *row,
                        lo: w,
                    };
                    // SAFETY (all blocks): `k + L <= tv`: reads up to
                    // 5·tv + tv = vr.len(); `whole` <= w, the row's and
                    // the residual's length; `row` holds 4·tv.
                    unsafe { blocks!(tv, k => out_horizontal(vr, tv, k, &mut r, e)) };
                    let lo = r.lo;
                    if lo < w {
                        let yrow = &mut y[yy * w + lo..(yy + 1) * w];
                        epi.segment(o, yy * w + lo, Some(&row[lo..w]), yrow);
                    }
                }
            }
        }

        /// Columns `x..x + L` of the four output-gradient rows (`rows`,
        /// rows of `wp`) into the six vertical ones.
        ///
        /// # Safety
        /// `x + L <= wp`, `rows` holds 4·wp and `vert` 6·wp.
        #[inline]
        #[target_feature(enable = $feature)]
        pub(super) unsafe fn grad_vertical(rows: &[f32], vert: &mut [f32], wp: usize, x: usize) {
            // SAFETY: the caller's promise.
            unsafe {
                let d = loads::<4>(rows, x, wp);
                for (i, v) in a(d).into_iter().enumerate() {
                    store(vert, i * wp + x, v);
                }
            }
        }

        /// Tiles `k..k + L` of a vertical row `vi`, split into phases and
        /// transformed horizontally into the six rows `out`.
        ///
        /// # Safety
        /// `4·(k + L) <= vi.len()` and each row of `out` holds `k + L`.
        #[inline]
        #[target_feature(enable = $feature)]
        pub(super) unsafe fn grad_horizontal(vi: &[f32], out: &mut [&mut [f32]; 6], k: usize) {
            // SAFETY: the caller's promise.
            unsafe {
                let p = split4(loads::<4>(vi, 4 * k, L));
                for (o, v) in out.iter_mut().zip(a(p)) {
                    store(o, k, v);
                }
            }
        }

        /// [`super::super::grad::grad_plane`] for F(4×4) on a grid of whole
        /// 8-tile vectors (`g.tv % 8 == 0`), in the same order: per tile
        /// row, the four rows' vertical transform, then each transformed
        /// row split into its phases and transformed horizontally.
        ///
        /// # Safety
        /// The CPU must have the ISA.
        #[target_feature(enable = $feature)]
        pub(in super::super) unsafe fn grad_plane<'a>(
            plane: &[f32],
            g: &Grid,
            mut drow: impl FnMut(usize, usize) -> &'a mut [f32],
        ) {
            let (h, w, tv) = (g.h, g.w, g.tv);
            assert!(tv.is_multiple_of(LANES));
            // Rows of 4·tv columns (a multiple of 32): the image's, then
            // zeros.
            let wp = 4 * tv;
            let mut buf = Scratch::take(SMALL, 10 * wp);
            let (rows, vert) = buf.split_at_mut(4 * wp);
            for ty in 0..g.th {
                for (i, r) in rows.chunks_exact_mut(wp).enumerate() {
                    let y = 4 * ty + i;
                    if y < h {
                        r[..w].copy_from_slice(&plane[y * w..][..w]);
                        r[w..].fill(0.0);
                    } else {
                        r.fill(0.0);
                    }
                }
                // SAFETY (all blocks): `x + L <= wp`.
                unsafe { blocks!(wp, x => grad_vertical(rows, vert, wp, x)) };
                for (i, vi) in vert.chunks_exact(wp).enumerate() {
                    let mut out: [&mut [f32]; 6] = six(|j| drow(i * 6 + j, ty));
                    assert!(out.iter().all(|o| o.len() >= tv));
                    // SAFETY (all blocks): `k + L <= tv`: reads up to 4·tv
                    // = vi.len(), writes up to `tv` of each row (checked
                    // above).
                    unsafe { blocks!(tv, k => grad_horizontal(vi, &mut out, k)) };
                }
            }
        }
    };
}

/// One output row's columns in [`avx2`]'s and [`avx512`]'s
/// `out_horizontal`.
struct Row<'r> {
    yrow: &'r mut [f32],
    res: Option<&'r [f32]>,
    row: &'r mut [f32],
    /// The first column written to `row` (the row's width if none yet).
    lo: usize,
}

/// The transforms on AVX2 vectors of 8 floats.
pub(super) mod avx2 {
    use std::arch::x86_64::*;

    use super::{six, Epilogue, Grid, Scratch, LANES, SMALL};

    vector_ops!(
        "avx2",
        __m256,
        8,
        _mm256_loadu_ps,
        _mm256_storeu_ps,
        _mm256_set1_ps,
        _mm256_add_ps,
        _mm256_sub_ps,
        _mm256_mul_ps,
        _mm256_max_ps
    );

    /// Eight tiles of four consecutive floats (`a[t]` holds tiles `2t,
    /// 2t+1`) into their four phases: `p[j][k]` is element `j` of tile `k`.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn split4([a0, a1, a2, a3]: [V; 4]) -> [V; 4] {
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

    /// The inverse of [`split4`]: four phases of eight tiles into the
    /// tiles' consecutive floats.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn join4([c0, c1, c2, c3]: [V; 4]) -> [V; 4] {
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

    kernels!("avx2");
}

/// The transforms on AVX-512F vectors of 16 floats.
pub(super) mod avx512 {
    use std::arch::x86_64::*;

    use super::{six, Epilogue, Grid, Scratch, LANES, SMALL};

    vector_ops!(
        "avx512f",
        __m512,
        16,
        _mm512_loadu_ps,
        _mm512_storeu_ps,
        _mm512_set1_ps,
        _mm512_add_ps,
        _mm512_sub_ps,
        _mm512_mul_ps,
        _mm512_max_ps
    );

    /// `_mm512_permutex2var_ps`'s index vector (0-15: the first source's
    /// lanes, 16-31: the second's).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn idx(i: [i32; 16]) -> __m512i {
        // SAFETY: `i` holds the 64 bytes read.
        unsafe { _mm512_loadu_si512(i.as_ptr().cast()) }
    }

    /// Sixteen tiles of four consecutive floats (`a[t]` holds tiles
    /// `4t..4t + 4`) into their four phases: `p[j][k]` is element `j` of
    /// tile `k`. Elements 0|1 and 2|3 of tiles 0-7 (from `a0`, `a1`) and of
    /// tiles 8-15 (`a2`, `a3`), then those halves side by side.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn split4([a0, a1, a2, a3]: [V; 4]) -> [V; 4] {
        let lo = idx([0, 4, 8, 12, 16, 20, 24, 28, 1, 5, 9, 13, 17, 21, 25, 29]);
        let hi = idx([2, 6, 10, 14, 18, 22, 26, 30, 3, 7, 11, 15, 19, 23, 27, 31]);
        let q0 = _mm512_permutex2var_ps(a0, lo, a1);
        let q1 = _mm512_permutex2var_ps(a0, hi, a1);
        let r0 = _mm512_permutex2var_ps(a2, lo, a3);
        let r1 = _mm512_permutex2var_ps(a2, hi, a3);
        [
            _mm512_shuffle_f32x4::<0x44>(q0, r0),
            _mm512_shuffle_f32x4::<0xEE>(q0, r0),
            _mm512_shuffle_f32x4::<0x44>(q1, r1),
            _mm512_shuffle_f32x4::<0xEE>(q1, r1),
        ]
    }

    /// The inverse of [`split4`].
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn join4([c0, c1, c2, c3]: [V; 4]) -> [V; 4] {
        let lo = idx([0, 8, 16, 24, 1, 9, 17, 25, 2, 10, 18, 26, 3, 11, 19, 27]);
        let hi = idx([4, 12, 20, 28, 5, 13, 21, 29, 6, 14, 22, 30, 7, 15, 23, 31]);
        let q0 = _mm512_shuffle_f32x4::<0x44>(c0, c1);
        let r0 = _mm512_shuffle_f32x4::<0xEE>(c0, c1);
        let q1 = _mm512_shuffle_f32x4::<0x44>(c2, c3);
        let r1 = _mm512_shuffle_f32x4::<0xEE>(c2, c3);
        [
            _mm512_permutex2var_ps(q0, lo, q1),
            _mm512_permutex2var_ps(q0, hi, q1),
            _mm512_permutex2var_ps(r0, lo, r1),
            _mm512_permutex2var_ps(r0, hi, r1),
        ]
    }

    kernels!("avx512f");
}
