//! Winograd convolution for stride-1, padding-1 3x3 convs on the
//! `gemm`-crate path (CPUs without AVX-512): F(2×2, 3×3) and F(4×4, 3×3).
//!
//! Each `m × m` block of outputs is computed from an `a × a` input tile
//! (`a = m + 2`) with `a²` products instead of `9 m²`: the input tiles are
//! transformed (`V = Bᵀ d B`), multiplied per transform position `ξ` with
//! the transformed weights (`M[ξ] = U[ξ] · V[ξ]`, `a²` GEMMs of
//! `[Co × Ci] · [Ci × tiles]`), and the products transformed back
//! (`Y = Aᵀ m A`). The GEMMs hold 4/9 (F(2×2)) or 1/4 (F(4×4)) of the
//! direct convolution's multiply-adds.
//!
//! Several images of different sizes can run as one convolution
//! ([`conv_batch`]): their tiles are the columns of one set of GEMMs. The
//! head runs its shared-weight towers that way on all five pyramid levels,
//! so P5-P7 (80, 20 and 6 tiles at 640x480) are no longer GEMMs too narrow
//! to pay for a pass over the weights each.
//!
//! The transforms are portable code over 8-lane blocks, compiled for AVX2
//! where the CPU has it; F(4×4)'s, on rows of 8+ tiles, are written with
//! intrinsics instead ([`f4_simd`]: the same values, bit for bit, in about
//! half the time in an isolated benchmark), 16 tiles per vector where the
//! CPU has AVX-512F ([`Simd`]).
//!
//! F(2, 3)'s matrices hold only 0, ±1 and ±½, so its result differs from
//! the direct convolution by a few ulps of the sums. F(4, 3) (points 0, ±1,
//! ½, −2) scales by up to 8 on the way back, so it rounds more (about
//! 4e-6 of the largest output at 256 input channels, against 5e-7).

use std::sync::OnceLock;

use rayon::prelude::*;

use super::cpu::prefetch_l2;
use super::epilogue::Epilogue;
use super::options::{KernelOptions, KernelPath};
use super::ptr::SendPtr;
use super::scratch::{with_scratch, Scratch, SMALL};
use super::sgemm::{row_part, sgemm, ROW_BLOCK};

#[cfg(target_arch = "x86_64")]
mod f4_simd;
mod grad;

pub(crate) use grad::grad_weight;

/// The output tile size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Tile {
    /// F(2×2, 3×3): 4×4 input tiles, 16 GEMMs.
    F2,
    /// F(4×4, 3×3): 6×6 input tiles, 36 GEMMs with 4/9 of F(2×2)'s
    /// multiply-adds. Its points are 0, ±1, ½ and −2 (Barabasz et al.,
    /// "Error analysis and improving the accuracy of Winograd convolution
    /// for deep neural networks", 2020): the usual 0, ±1, ±2 rounded 2.5x
    /// worse, 1e-5 of the largest output for 256 input channels in f32.
    F4,
}

impl Tile {
    /// Outputs per tile side.
    pub(crate) fn m(self) -> usize {
        match self {
            Tile::F2 => 2,
            Tile::F4 => 4,
        }
    }
}

/// One F(m, 3) in one dimension: the three transforms of vectors of
/// `a = m + 2` (or `m`) elements.
trait Transform<const M: usize, const A: usize> {
    /// Which F(m, 3) this is.
    const TILE: Tile;
    /// `G g` for one 3-tap kernel (in f64, on one kernel or on several).
    fn g<X: Real>(g: [X; 3]) -> [X; A];
    /// `Bᵀ d`.
    fn bt(d: [f32; A]) -> [f32; A];
    /// `Aᵀ m`.
    fn at(m: [f32; A]) -> [f32; M];
    /// `A y`, the transpose of [`Self::at`] (the weight gradient's
    /// transform of output-gradient tiles, [`grad`]).
    fn a(y: [f32; M]) -> [f32; A];
    /// `Gᵀ m`, the transpose of [`Self::g`] (the weight gradient's way back).
    fn gt<X: Real>(m: [X; A]) -> [X; 3];
}

/// `dst[·][k] = f(src[·][k])` for `k < n`, [`LANES`] at a time: all loads
/// of a block come before its stores, so the loop vectorises although the
/// slices could alias as far as the compiler knows.
#[inline(always)]
fn lanes<const I: usize, const O: usize>(
    src: [&[f32]; I],
    dst: [&mut [f32]; O],
    n: usize,
    f: impl Fn([f32; I]) -> [f32; O],
) {
    const L: usize = LANES;
    let src = src.map(|s| &s[..n]);
    let dst = dst.map(|s| &mut s[..n]);
    let mut k = 0;
    while k + L <= n {
        let x: [[f32; L]; I] = std::array::from_fn(|i| src[i][k..k + L].try_into().unwrap());
        let mut y = [[0f32; L]; O];
        for l in 0..L {
            let r = f(std::array::from_fn(|i| x[i][l]));
            for o in 0..O {
                y[o][l] = r[o];
            }
        }
        for o in 0..O {
            dst[o][k..k + L].copy_from_slice(&y[o]);
        }
        k += L;
    }
    for k in k..n {
        let r = f(std::array::from_fn(|i| src[i][k]));
        for o in 0..O {
            dst[o][k] = r[o];
        }
    }
}

struct F2;
struct F4;

impl Transform<2, 4> for F2 {
    const TILE: Tile = Tile::F2;

    /// `G = [[1, 0, 0], [½, ½, ½], [½, −½, ½], [0, 0, 1]]`.
    #[inline(always)]
    fn g<X: Real>(g: [X; 3]) -> [X; 4] {
        [
            g[0],
            (g[0] + g[1] + g[2]) * 0.5,
            (g[0] - g[1] + g[2]) * 0.5,
            g[2],
        ]
    }

    /// `Bᵀ = [[1, 0, −1, 0], [0, 1, 1, 0], [0, −1, 1, 0], [0, 1, 0, −1]]`.
    #[inline(always)]
    fn bt([d0, d1, d2, d3]: [f32; 4]) -> [f32; 4] {
        [d0 - d2, d1 + d2, d2 - d1, d1 - d3]
    }

    /// `Aᵀ = [[1, 1, 1, 0], [0, 1, −1, −1]]`.
    #[inline(always)]
    fn at([m0, m1, m2, m3]: [f32; 4]) -> [f32; 2] {
        [m0 + m1 + m2, m1 - m2 - m3]
    }

    #[inline(always)]
    fn a([y0, y1]: [f32; 2]) -> [f32; 4] {
        [y0, y0 + y1, y0 - y1, -y1]
    }

    #[inline(always)]
    fn gt<X: Real>([m0, m1, m2, m3]: [X; 4]) -> [X; 3] {
        [m0 + (m1 + m2) * 0.5, (m1 - m2) * 0.5, (m1 + m2) * 0.5 + m3]
    }
}

impl Transform<4, 6> for F4 {
    const TILE: Tile = Tile::F4;

    /// `G = [[1, 0, 0], [⅓, ⅓, ⅓], [−⅓, ⅓, −⅓], [−16⁄15, −8⁄15, −4⁄15],
    /// [1⁄15, −2⁄15, 4⁄15], [0, 0, 1]]`.
    #[inline(always)]
    fn g<X: Real>(g: [X; 3]) -> [X; 6] {
        let (s, d) = (g[0] + g[2], g[1]);
        [
            g[0],
            (s + d) / 3.0,
            (d - s) / 3.0,
            -(g[0] * 16.0 + g[1] * 8.0 + g[2] * 4.0) / 15.0,
            (g[0] - g[1] * 2.0 + g[2] * 4.0) / 15.0,
            g[2],
        ]
    }

    /// `Bᵀ = [[1, −3⁄2, −2, 3⁄2, 1, 0], [0, −1, ½, 5⁄2, 1, 0],
    /// [0, 1, −5⁄2, ½, 1, 0], [0, −2, −1, 2, 1, 0], [0, ½, −1, −½, 1, 0],
    /// [0, 1, −3⁄2, −2, 3⁄2, 1]]`.
    #[inline(always)]
    fn bt([d0, d1, d2, d3, d4, d5]: [f32; 6]) -> [f32; 6] {
        [
            d0 - 1.5 * d1 - 2.0 * d2 + 1.5 * d3 + d4,
            0.5 * d2 - d1 + 2.5 * d3 + d4,
            d1 - 2.5 * d2 + 0.5 * d3 + d4,
            2.0 * (d3 - d1) - d2 + d4,
            0.5 * (d1 - d3) - d2 + d4,
            d1 - 1.5 * d2 - 2.0 * d3 + 1.5 * d4 + d5,
        ]
    }

    /// `Aᵀ = [[1, 1, 1, 1, 1, 0], [0, 1, −1, ½, −2, 0], [0, 1, 1, ¼, 4, 0],
    /// [0, 1, −1, ⅛, −8, 1]]`.
    #[inline(always)]
    fn at([m0, m1, m2, m3, m4, m5]: [f32; 6]) -> [f32; 4] {
        let (s12, d12) = (m1 + m2, m1 - m2);
        [
            m0 + s12 + m3 + m4,
            d12 + 0.5 * m3 - 2.0 * m4,
            s12 + 0.25 * m3 + 4.0 * m4,
            d12 + 0.125 * m3 - 8.0 * m4 + m5,
        ]
    }

    #[inline(always)]
    fn a([y0, y1, y2, y3]: [f32; 4]) -> [f32; 6] {
        let (s02, s13) = (y0 + y2, y1 + y3);
        [
            y0,
            s02 + s13,
            s02 - s13,
            y0 + 0.5 * y1 + 0.25 * y2 + 0.125 * y3,
            y0 - 2.0 * y1 + 4.0 * y2 - 8.0 * y3,
            y3,
        ]
    }

    #[inline(always)]
    fn gt<X: Real>([m0, m1, m2, m3, m4, m5]: [X; 6]) -> [X; 3] {
        let (s, d) = (m1 + m2, m1 - m2);
        [
            m0 + d / 3.0 - (m3 * 16.0 - m4) / 15.0,
            s / 3.0 - (m3 * 8.0 + m4 * 2.0) / 15.0,
            d / 3.0 - (m3 * 4.0 - m4 * 4.0) / 15.0 + m5,
        ]
    }
}

/// F(4×4, 3×3) runs on images of at least this many 4×4 tiles with at least
/// [`F4_MIN_CO`] output channels; smaller ones run F(2×2, 3×3). Below that,
/// F(4×4)'s GEMMs are too narrow and its transforms cost more than it saves
/// (measured with `conv_bench --f2` on the R50 shapes: F(4×4) took 0.79–0.86x
/// F(2×2)'s time at 30x40 and larger, 1.2–2.2x at 15x20 and smaller). With
/// 21 output channels (`atss_cls`) it took 1.06–1.3x until its transforms
/// were written with intrinsics ([`f4_simd`]), 0.69x at 60x80 since.
const F4_MIN_TILES: usize = 64;
/// See [`F4_MIN_TILES`].
const F4_MIN_CO: usize = 16;

/// One conv's weights for Winograd, held once: the weights (tap-major),
/// and their transforms `U` for each tile size only if
/// [`super::KernelOptions::keep_winograd`] is set (made on first use; the
/// head's convs run on five pyramid levels, large and small).
///
/// `U` is 16/9 (F(2×2)) or 4 (F(4×4)) times the weight's size: kept, the
/// transforms of a whole R50 hold 189 MB. Not kept, each call makes `U` in
/// a scratch buffer of the calling thread (sized to the model's largest,
/// 17 MB for R50) and multiplies by it while it is still in cache.
#[derive(Debug, Clone)]
pub(crate) struct Transformed {
    /// Whether F(4×4, 3×3) may be used ([`super::Winograd::F4`]).
    f4: bool,
    /// The vector code the transforms run as (what the CPU has, and the
    /// options and the self-checks allow).
    simd: Simd,
    /// Test hook: the SIMD transforms' output is corrupted
    /// ([`super::KernelOptions::corrupt`]).
    corrupt: bool,
    /// The weights tap-major, `[Co, 9, Ci]` (so that the weight transform
    /// reads consecutive input channels as vectors).
    taps: Vec<f32>,
    co: usize,
    ci: usize,
    /// Whether each `U` is kept once made.
    keep: bool,
    /// `U` for [`Tile::F2`] and [`Tile::F4`], when kept.
    kept: [OnceLock<Vec<f32>>; 2],
}

impl Transformed {
    /// `simd`: the vector code of the transforms, as far as the CPU has it;
    /// `keep`: keep each `U` once made; `corrupt`: the test hook that
    /// corrupts the output of the SIMD transforms' path.
    pub(crate) fn new(
        oihw: &[f32],
        (co, ci): (usize, usize),
        f4: bool,
        simd: Simd,
        keep: bool,
        corrupt: Option<KernelPath>,
    ) -> Self {
        let simd = simd.min(Simd::cpu());
        Self {
            f4,
            simd,
            corrupt: corrupt.is_some_and(|c| simd.path() == Some(c)),
            taps: tap_major(oihw, co, ci),
            co,
            ci,
            keep,
            kept: Default::default(),
        }
    }

    /// The Winograd weights of `oihw` (`[Co, Ci, 3, 3]`) as `opts` ask for
    /// them: F(4×4) allowed, kept, the SIMD transforms only where the CPU
    /// has them and they passed their first-use check ([`simd_allowed`]).
    pub(crate) fn with_options(oihw: &[f32], co_ci: (usize, usize), opts: &KernelOptions) -> Self {
        let f4 = opts.winograd == super::Winograd::F4;
        Self::new(
            oihw,
            co_ci,
            f4,
            simd_allowed(opts),
            opts.keep_winograd,
            opts.corrupt,
        )
    }

    /// The OIHW weights `[Co, Ci, 3, 3]`.
    pub(crate) fn oihw(&self) -> Vec<f32> {
        let (co, ci) = (self.co, self.ci);
        let mut oihw = vec![0f32; co * ci * 9];
        for o in 0..co {
            for k in 0..9 {
                for c in 0..ci {
                    oihw[(o * ci + c) * 9 + k] = self.taps[(o * 9 + k) * ci + c];
                }
            }
        }
        oihw
    }

    /// The vector code the transforms run as.
    pub(crate) fn simd(&self) -> Simd {
        self.simd
    }

    /// The tile size for an `h × w` image.
    pub(crate) fn tile(&self, h: usize, w: usize) -> Tile {
        self.tile_levels(&[Level { x: 0, out: 0, h, w }])
    }

    /// The tile size for `levels` run as one convolution: what
    /// [`Self::tile`] picks for one image of their total 4×4 tile count.
    pub(crate) fn tile_levels(&self, levels: &[Level]) -> Tile {
        let tiles: usize = levels
            .iter()
            .map(|l| l.h.div_ceil(4) * l.w.div_ceil(4))
            .sum();
        if self.f4 && self.co >= F4_MIN_CO && tiles >= F4_MIN_TILES {
            Tile::F4
        } else {
            Tile::F2
        }
    }

    /// Runs `f` on `U` for `tile`: the kept one (made now if this is its
    /// first use), or one made now in scratch. A caller that runs several
    /// images (a batch) runs them all in `f`, so that it is made once.
    pub(crate) fn with_u<R>(&self, tile: Tile, f: impl FnOnce(&[f32]) -> R) -> R {
        let (co, ci, avx2) = (self.co, self.ci, self.simd.avx2());
        let a = tile.m() + 2;
        let len = a * a * co * ci;
        if self.keep {
            let u = self.kept[tile as usize].get_or_init(|| {
                // Not zeroed first (a serial pass of up to 9 MB per call in
                // training, which keeps U for one call only).
                // SAFETY: `transform_weights` writes all `len` elements.
                unsafe {
                    crate::kernels::ptr::uninit_output(len, |p| {
                        let u = std::slice::from_raw_parts_mut(p.get(), len);
                        transform_weights(tile, &self.taps, (co, ci), avx2, u)
                    })
                }
            });
            return f(u);
        }
        let mut u = Scratch::take(WEIGHTS, len);
        transform_weights(tile, &self.taps, (co, ci), avx2, &mut u);
        f(&u)
    }
}

/// The vector code the transforms run as under `opts`: AVX2 where the CPU
/// has it and the options and the first-use self-check allow it, and then
/// AVX-512F likewise.
pub(crate) fn simd_allowed(opts: &KernelOptions) -> Simd {
    use super::check::passes;
    let cpu = Simd::cpu();
    if !(opts.winograd_avx2 && cpu >= Simd::Avx2 && passes(KernelPath::WinogradAvx2, opts)) {
        Simd::Portable
    } else if opts.winograd_avx512
        && cpu == Simd::Avx512
        && passes(KernelPath::WinogradAvx512, opts)
    {
        Simd::Avx512
    } else {
        Simd::Avx2
    }
}

/// The vector code of the transforms, in the order of the ISAs' supersets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Simd {
    /// The portable code as the target's baseline compiles it.
    Portable,
    /// The portable code compiled for AVX2, F(4×4)'s in AVX2 intrinsics
    /// (8 tiles per vector).
    Avx2,
    /// As [`Simd::Avx2`], F(4×4)'s in AVX-512F intrinsics (16 tiles per
    /// vector).
    Avx512,
}

impl Simd {
    /// The best this CPU runs.
    pub(crate) fn cpu() -> Simd {
        #[cfg(target_arch = "x86_64")]
        if super::igemm::has_avx512() {
            return Simd::Avx512;
        }
        if super::cpu::has_avx2() {
            Simd::Avx2
        } else {
            Simd::Portable
        }
    }

    /// Whether the code is compiled for AVX2 (or more).
    pub(crate) fn avx2(self) -> bool {
        self >= Simd::Avx2
    }

    /// The checked kernel path this is ([`KernelPath`]).
    fn path(self) -> Option<KernelPath> {
        match self {
            Simd::Portable => None,
            Simd::Avx2 => Some(KernelPath::WinogradAvx2),
            Simd::Avx512 => Some(KernelPath::WinogradAvx512),
        }
    }
}

/// The scratch slot of `U` made per call (the largest operands' slot
/// apart from V's and M's, not used during a Winograd convolution).
const WEIGHTS: usize = 1;

/// `[Co, 9, Ci]` from `[Co, Ci, 3, 3]`.
fn tap_major(oihw: &[f32], co: usize, ci: usize) -> Vec<f32> {
    // Each output channel's reads lie within its 9·Ci values; on all
    // threads when there are many (training transforms every conv's
    // weights on every call, on the calling thread otherwise).
    let mut taps = vec![0f32; co * ci * 9];
    let channel = |(t, g): (&mut [f32], &[f32])| {
        for (k, row) in t.chunks_exact_mut(ci).enumerate() {
            row.iter_mut()
                .zip(g[k..].iter().step_by(9))
                .for_each(|(d, &s)| *d = s);
        }
    };
    if ci == 0 {
        return taps;
    }
    if co * ci >= 1 << 12 {
        let src = oihw[..co * ci * 9].par_chunks_exact(9 * ci);
        taps.par_chunks_exact_mut(9 * ci).zip(src).for_each(channel);
    } else {
        let src = oihw[..co * ci * 9].chunks_exact(9 * ci);
        taps.chunks_exact_mut(9 * ci).zip(src).for_each(channel);
    }
    taps
}

/// `u = U` from the tap-major weights `taps` (`[Co, 9, Ci]`); `avx2`:
/// compiled for AVX2 (the same values). `u` (`A²·Co·Ci` elements, stale
/// contents) is written whole.
fn transform_weights(tile: Tile, taps: &[f32], co_ci: (usize, usize), avx2: bool, u: &mut [f32]) {
    match tile {
        Tile::F2 => all_rows::<F2, 2, 4>(u, taps, co_ci, avx2),
        Tile::F4 => all_rows::<F4, 4, 6>(u, taps, co_ci, avx2),
    }
}

/// On all threads: one output channel per task, its `A²` rows of `U`
/// formed in a buffer and then copied out as `A²` contiguous runs (writing
/// each kernel's `A²` values straight into `U`, `Co·Ci` elements apart,
/// took 3-5x longer: a cache line per value).
fn all_rows<T: Transform<M, A>, const M: usize, const A: usize>(
    u: &mut [f32],
    taps: &[f32],
    (co, ci): (usize, usize),
    avx2: bool,
) {
    assert_eq!(u.len(), A * A * co * ci);
    debug_assert_eq!(taps.len(), 9 * co * ci);
    let up = SendPtr(u.as_mut_ptr());
    (0..co).into_par_iter().for_each(|o| {
        let mut rows = Scratch::take(SMALL, A * A * ci);
        let g = &taps[o * ci * 9..(o + 1) * ci * 9];
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: `avx2` only where the CPU has it.
            unsafe { kernel_rows_avx2::<T, M, A>(g, &mut rows) };
        } else {
            kernel_rows::<T, M, A>(g, &mut rows);
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = avx2;
            kernel_rows::<T, M, A>(g, &mut rows);
        }
        for (xi, run) in rows.chunks_exact(ci).enumerate() {
            // SAFETY: row (ξ, o) of `U`, `ci` elements within its
            // allocation; only this task writes output channel `o`'s rows.
            unsafe {
                std::ptr::copy_nonoverlapping(run.as_ptr(), up.get().add((xi * co + o) * ci), ci)
            };
        }
    });
}

/// The 9 taps of input channels `c..c + 4` from tap-major weights `g`
/// (`[9, ci]`).
#[inline(always)]
fn load4(g: &[f32], ci: usize, c: usize) -> [F64x4; 9] {
    let mut k = [F64x4([0.0; 4]); 9];
    for (t, k) in k.iter_mut().enumerate() {
        let v: &[f32; 4] = g[t * ci + c..][..4].try_into().unwrap();
        *k = F64x4([v[0] as f64, v[1] as f64, v[2] as f64, v[3] as f64]);
    }
    k
}

/// The 9 taps of input channel `c`.
#[inline(always)]
fn load1(g: &[f32], ci: usize, c: usize) -> [f64; 9] {
    let mut k = [0f64; 9];
    for (t, k) in k.iter_mut().enumerate() {
        *k = g[t * ci + c] as f64;
    }
    k
}

/// `dst[..4] = v` rounded to f32.
#[inline(always)]
fn store4(dst: &mut [f32], v: F64x4) {
    let (dst, v): (&mut [f32; 4], _) = ((&mut dst[..4]).try_into().unwrap(), v.0);
    *dst = [v[0] as f32, v[1] as f32, v[2] as f32, v[3] as f32];
}

/// [`kernel_rows`] compiled for AVX2 (four kernels per vector).
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn kernel_rows_avx2<T: Transform<M, A>, const M: usize, const A: usize>(
    g: &[f32],
    rows: &mut [f32],
) {
    kernel_rows::<T, M, A>(g, rows)
}

/// `rows[ξ][c] = (G g_c Gᵀ)[ξ]` for the kernels `g` of one output channel,
/// tap-major (`[9, Ci]`), four input channels at a time. (No
/// `array::from_fn` here: it is not inlined, so it would run without AVX2,
/// and slowly.)
#[inline(always)]
fn kernel_rows<T: Transform<M, A>, const M: usize, const A: usize>(g: &[f32], rows: &mut [f32]) {
    let ci = g.len() / 9;
    let mut c = 0;
    while c + 4 <= ci {
        let cols = columns::<T, M, A, F64x4>(load4(g, ci, c));
        for i in 0..A {
            // Row i of G g Gᵀ, stored as soon as it is formed.
            let u = T::g([cols[0][i], cols[1][i], cols[2][i]]);
            for (j, v) in u.iter().enumerate() {
                store4(&mut rows[(i * A + j) * ci + c..], *v);
            }
        }
        c += 4;
    }
    for c in c..ci {
        let u = kernel::<T, M, A, f64>(load1(g, ci, c));
        for (xi, &v) in u.iter().flatten().enumerate() {
            rows[xi * ci + c] = v as f32;
        }
    }
}

/// `G g Gᵀ` for one 3x3 kernel `g` (row-major): `G` on each column
/// ([`columns`]), then on each row of the result.
#[inline(always)]
fn kernel<T: Transform<M, A>, const M: usize, const A: usize, X: Real>(g: [X; 9]) -> [[X; A]; A] {
    let cols = columns::<T, M, A, X>(g);
    let mut out = [[g[0]; A]; A];
    for (i, row) in out.iter_mut().enumerate() {
        *row = T::g([cols[0][i], cols[1][i], cols[2][i]]);
    }
    out
}

/// `G g` for each column of a 3x3 kernel `g` (row-major).
#[inline(always)]
fn columns<T: Transform<M, A>, const M: usize, const A: usize, X: Real>(g: [X; 9]) -> [[X; A]; 3] {
    [
        T::g([g[0], g[3], g[6]]),
        T::g([g[1], g[4], g[7]]),
        T::g([g[2], g[5], g[8]]),
    ]
}

/// The arithmetic of the weight transform ([`Transform::g`]): `f64`, or
/// four of them at once ([`F64x4`], lane by lane the same operations, so
/// the same values).
trait Real:
    Copy
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Neg<Output = Self>
    + std::ops::Mul<f64, Output = Self>
    + std::ops::Div<f64, Output = Self>
{
}

impl Real for f64 {}

/// Four `f64` lanes (one vector of AVX2).
#[derive(Clone, Copy)]
struct F64x4([f64; 4]);

impl Real for F64x4 {}

/// `F64x4 op F64x4` and `F64x4 op f64`, lane by lane.
macro_rules! lanewise {
    ($tr:ident, $f:ident, $op:tt) => {
        impl std::ops::$tr for F64x4 {
            type Output = F64x4;
            #[inline(always)]
            fn $f(self, rhs: F64x4) -> F64x4 {
                let (a, b) = (self.0, rhs.0);
                F64x4([a[0] $op b[0], a[1] $op b[1], a[2] $op b[2], a[3] $op b[3]])
            }
        }
        impl std::ops::$tr<f64> for F64x4 {
            type Output = F64x4;
            #[inline(always)]
            fn $f(self, b: f64) -> F64x4 {
                let a = self.0;
                F64x4([a[0] $op b, a[1] $op b, a[2] $op b, a[3] $op b])
            }
        }
    };
}

lanewise!(Add, add, +);
lanewise!(Sub, sub, -);
lanewise!(Mul, mul, *);
lanewise!(Div, div, /);

impl std::ops::Neg for F64x4 {
    type Output = F64x4;
    #[inline(always)]
    fn neg(self) -> F64x4 {
        let a = self.0;
        F64x4([-a[0], -a[1], -a[2], -a[3]])
    }
}

/// One image of a set that runs as one Winograd convolution (a pyramid
/// level of the head): its input `[Ci, h, w]` starts at element `x` of the
/// input, its output `[Co, h, w]` at element `out` of the output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Level {
    pub(crate) x: usize,
    pub(crate) out: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
}

impl Level {
    /// One level per image of a batch of `n` images of `h × w`: image `i`'s
    /// input at `i · per_in`, its output at `i · per_out`.
    pub(crate) fn images(
        n: usize,
        (per_in, per_out): (usize, usize),
        (h, w): (usize, usize),
    ) -> Vec<Level> {
        (0..n)
            .map(|i| Level {
                x: i * per_in,
                out: i * per_out,
                h,
                w,
            })
            .collect()
    }
}

/// `out[Co × H·W] = epi(conv3x3(x))` (stride 1, padding 1) for one image
/// `x` of `[Ci, H, W]` and the OIHW weights `oihw()`, on the tile size
/// [`Transformed::tile`] picks (its weights transformed on first use).
/// `out` may be uninitialised: every element is written. `epi` is applied
/// to each output row as it is formed.
///
/// # Safety
/// `out` must hold `co · h · w` elements and not alias `x` or the residual.
pub(crate) unsafe fn conv_image(
    tr: &Transformed,
    x: &[f32],
    (h, w): (usize, usize),
    out: *mut f32,
    epi: &Epilogue,
) {
    let level = [Level { x: 0, out: 0, h, w }];
    // SAFETY: the caller's promise.
    unsafe { conv_batch(tr, (x, x.len()), &level, (out, 0), 1, |_| *epi) }
}

/// [`conv_image`] for several images of different sizes at once (levels),
/// on each of `b` batch images. A batch image's levels' tiles are the
/// columns of one set of GEMMs, so the small ones (the head's P5-P7) cost
/// their share of the multiply-adds instead of a pass over the weights
/// each; the tile size is [`Transformed::tile_levels`]'s. Batch image
/// `i`'s levels start at element `i·per_in` of `x`, its outputs at
/// `i·per_out` of `out`, and its epilogue is `epi(i)` (with a residual only
/// for a single level). `U` is made once for the batch.
///
/// # Safety
/// Every level's input must lie within `x`, and its output within `out`
/// (written whole, possibly uninitialised before); the outputs must not
/// overlap each other, `x` or the residual.
pub(crate) unsafe fn conv_batch<'e>(
    tr: &Transformed,
    (x, per_in): (&[f32], usize),
    levels: &[Level],
    (out, per_out): (*mut f32, usize),
    b: usize,
    epi: impl Fn(usize) -> Epilogue<'e>,
) {
    let tile = tr.tile_levels(levels);
    tr.with_u(tile, |u| {
        for i in 0..b {
            let x = &x[i * per_in..(i + 1) * per_in];
            // SAFETY: the caller's promise for image `i`.
            unsafe { conv_levels_u(tr, (tile, u), x, levels, out.add(i * per_out), &epi(i)) }
        }
    })
}

/// [`conv_batch`] for one batch image, with `U` for `tile` made.
///
/// # Safety
/// As [`conv_batch`]; `u` is `U` for `tile`.
unsafe fn conv_levels_u(
    tr: &Transformed,
    (tile, u): (Tile, &[f32]),
    x: &[f32],
    levels: &[Level],
    out: *mut f32,
    epi: &Epilogue,
) {
    let (ci, co) = (tr.ci, tr.co);
    debug_assert!(levels.len() == 1 || epi.residual.is_none());
    debug_assert!(levels.iter().all(|l| l.x + ci * l.h * l.w <= x.len()));
    let simd = tr.simd;
    // SAFETY: the caller's promise; `simd` only what the CPU has.
    unsafe {
        match tile {
            Tile::F2 => conv::<F2, 2, 4>(simd, u, x, ci, levels, co, out, epi),
            Tile::F4 => conv::<F4, 4, 6>(simd, u, x, ci, levels, co, out, epi),
        }
        if tr.corrupt && co > 0 {
            if let Some(l) = levels.iter().find(|l| l.h * l.w > 0) {
                *out.add(l.out) += 1.0;
            }
        }
    }
}

/// A level's place among the GEMMs' columns.
struct Placed {
    /// Where its input and output start ([`Level::x`], [`Level::out`]).
    x: usize,
    out: usize,
    g: Grid,
    /// Tiles per row.
    tw: usize,
    /// Its first column of V and M.
    col: usize,
}

/// [`conv_levels_u`] for one F(M, 3), `A = M + 2`; `simd`: the transforms'
/// vector code.
///
/// # Safety
/// As [`conv_batch`]; the CPU must have `simd`'s ISA.
#[allow(clippy::too_many_arguments)]
unsafe fn conv<T: Transform<M, A>, const M: usize, const A: usize>(
    simd: Simd,
    u: &[f32],
    x: &[f32],
    ci: usize,
    levels: &[Level],
    co: usize,
    out: *mut f32,
    epi: &Epilogue,
) {
    let p = A * A;
    let (placed, t, written) = place::<T, M, A>(levels, simd);
    if t == 0 || co == 0 {
        return;
    }
    // The GEMMs run on `tn` columns: `t` rounded up to the `gemm` kernel's
    // 16 rows (it computes the transposed product) where that costs little,
    // so its narrow edge kernel does not run. Rows of V and M hold those and
    // the last tile rows' vector blocks.
    let tn = if t >= 64 { t.next_multiple_of(16) } else { t };
    let ts = written.max(tn);
    with_scratch(0, p * ci * ts, |v| {
        let vp = SendPtr(v.as_mut_ptr());
        // SAFETY: V holds `p · ci` rows of `ts`; the levels lie within `x`.
        unsafe { transform_inputs::<T, M, A>(simd, x, ci, &placed, (ts, tn, written), vp) };
        with_scratch(2, p * co * ts, |m| {
            let mp = SendPtr(m.as_mut_ptr());
            // The A² GEMMs, split further by output channels only when there
            // are more threads than GEMMs (each split packs V[ξ] again):
            // M[ξ][Co][tile].
            par_gemms(p, co, |xi, o0, o1| {
                // SAFETY: U[ξ], V[ξ] and rows o0..o1 of M[ξ] lie within their
                // buffers; tasks write disjoint rows.
                unsafe {
                    sgemm(
                        o1 - o0,
                        tn,
                        ci,
                        mp.get().add((xi * co + o0) * ts),
                        ts,
                        false,
                        u.as_ptr().add((xi * co + o0) * ci),
                        ci,
                        1,
                        vp.get().add(xi * ci * ts),
                        ts,
                    )
                };
            });
            // Output transform and epilogue, one channel per task.
            let dst = SendPtr(out);
            // Rows (ξ, o) of M for the level's tiles.
            let m_rows = |pl: &Placed, o: usize, xi: usize| {
                let len = pl.g.th * pl.tw;
                // SAFETY: within row (ξ, o), complete (the GEMMs are done).
                unsafe {
                    std::slice::from_raw_parts(mp.get().add((xi * co + o) * ts + pl.col), len)
                }
            };
            (0..co).into_par_iter().for_each(|o| {
                for (i, pl) in placed.iter().enumerate() {
                    // The A² rows this task reads next, fetched into L2
                    // while this level is transformed: A² streams at once
                    // are more than the hardware prefetcher follows.
                    let next = match placed.get(i + 1) {
                        Some(next) => Some((next, o)),
                        None => (o + 1 < co).then(|| (&placed[0], o + 1)),
                    };
                    if let Some((pn, on)) = next {
                        (0..p).for_each(|xi| prefetch_l2(m_rows(pn, on, xi)));
                    }
                    let n = pl.g.h * pl.g.w;
                    // SAFETY: this task writes channel `o` of the level's
                    // output only.
                    let y =
                        unsafe { std::slice::from_raw_parts_mut(dst.get().add(pl.out + o * n), n) };
                    // SAFETY: rows (ξ, o) of M from the level's tile row
                    // `ty`, `tv` tiles: within the row and its padding
                    // (initialised memory, of no use past `tw`); complete
                    // (the GEMMs are done).
                    let mrow = |xi: usize, ty: usize| unsafe {
                        std::slice::from_raw_parts(
                            mp.get().add((xi * co + o) * ts + pl.col + ty * pl.tw),
                            pl.g.tv,
                        )
                    };
                    #[cfg(target_arch = "x86_64")]
                    if simd.avx2() {
                        // SAFETY: the CPU has `simd`'s ISA.
                        unsafe { output_plane_avx2::<T, M, A>(simd, mrow, &pl.g, o, epi, y) };
                        continue;
                    }
                    output_plane::<T, M, A>(mrow, &pl.g, o, epi, y)
                }
            });
        });
    });
}

/// The levels' places among the GEMMs' columns, each level's tiles after
/// the previous level's: the places, the tile count and how many columns
/// the transforms write (a level's transforms run `tv` tiles per row: its
/// last row writes up to `tv − tw` columns past its tiles, over the next
/// level's first ones, written after it by the same task, or into the
/// padding).
fn place<T: Transform<M, A>, const M: usize, const A: usize>(
    levels: &[Level],
    simd: Simd,
) -> (Vec<Placed>, usize, usize) {
    let (mut t, mut written) = (0, 0);
    let placed = levels
        .iter()
        .map(|&level| {
            let (th, tw) = (level.h.div_ceil(M), level.w.div_ceil(M));
            // Rows of at least one vector are padded to whole vectors; shorter
            // ones (pyramid levels of 4x5 and 8x10) ran faster unpadded in the
            // portable transforms, and padded in F(4×4)'s AVX ones.
            let tv = if tw >= LANES || (T::TILE == Tile::F4 && simd.avx2()) {
                tw.next_multiple_of(LANES)
            } else {
                tw
            };
            let (h, w) = (level.h, level.w);
            let pl = Placed {
                x: level.x,
                out: level.out,
                g: Grid { h, w, th, tv },
                tw,
                col: t,
            };
            if th > 0 {
                written = written.max(t + th * tw + tv - tw);
            }
            t += th * tw;
            pl
        })
        .collect();
    (placed, t, written)
}

/// `V[ξ][c][tile]` (rows of `ts`) for every placed level of `x`, one input
/// channel per task; columns `written..tn` are zeros.
///
/// # Safety
/// `v` must hold `A² · ci` rows of `ts ≥ max(written, tn)`, and every level
/// lie within `x`; the CPU must have `simd`'s ISA.
unsafe fn transform_inputs<T: Transform<M, A>, const M: usize, const A: usize>(
    simd: Simd,
    x: &[f32],
    ci: usize,
    placed: &[Placed],
    (ts, tn, written): (usize, usize, usize),
    vp: SendPtr,
) {
    // Columns the GEMMs read past the last tile row's blocks: zeros (their
    // products land in columns of M nobody reads).
    let zeros = written..tn.max(written);
    // SAFETY: the caller's contract.
    unsafe { spread_planes::<T, M, A>(Planes::Input, simd, x, ci, placed, ts, zeros, vp) }
}

/// Which per-plane transform [`spread_planes`] runs.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Planes {
    /// An input plane's tiles, `V = Bᵀ d B`, from the level's input.
    Input,
    /// An output-gradient plane's tiles, `D = A dY Aᵀ`, from the level's
    /// output (the weight gradient's).
    OutputGrad,
}

/// Rows `(ξ, ch)` (of `ts`) of a tile buffer of `A² · channels` rows, for
/// plane `ch` of every placed level of `src`, one channel per task, then
/// columns `zeros` of the channel's rows zeroed.
///
/// # Safety
/// `buf` must hold `A² · channels` rows of `ts` (and `zeros` lie within
/// them), every level's `channels` planes lie within `src`; the CPU must
/// have `simd`'s ISA.
#[allow(clippy::too_many_arguments)]
unsafe fn spread_planes<T: Transform<M, A>, const M: usize, const A: usize>(
    kind: Planes,
    simd: Simd,
    src: &[f32],
    channels: usize,
    placed: &[Placed],
    ts: usize,
    zeros: std::ops::Range<usize>,
    buf: SendPtr,
) {
    let p = A * A;
    let plane_of = |pl: &Placed, c: usize| {
        let n = pl.g.h * pl.g.w;
        let at = if kind == Planes::Input { pl.x } else { pl.out };
        &src[at + c * n..][..n]
    };
    (0..channels).into_par_iter().for_each(|c| {
        for (i, pl) in placed.iter().enumerate() {
            let plane = plane_of(pl, c);
            // The plane this task transforms next, fetched into L2 while
            // this one is (each plane is a new stream for the prefetchers).
            match placed.get(i + 1) {
                Some(next) => prefetch_l2(plane_of(next, c)),
                None if c + 1 < channels => prefetch_l2(plane_of(&placed[0], c + 1)),
                None => {}
            }
            // SAFETY: rows (ξ, c) of the buffer from the level's tile row
            // `ty`, `tv` tiles: within the row and its padding; the tasks
            // own their channel, and the transform uses one such slice at
            // a time.
            let row = |xi: usize, ty: usize| unsafe {
                std::slice::from_raw_parts_mut(
                    buf.get()
                        .add((xi * channels + c) * ts + pl.col + ty * pl.tw),
                    pl.g.tv,
                )
            };
            match (kind, simd.avx2()) {
                // SAFETY: the CPU has `simd`'s ISA.
                #[cfg(target_arch = "x86_64")]
                (Planes::Input, true) => unsafe {
                    input_plane_avx2::<T, M, A>(simd, plane, &pl.g, row)
                },
                #[cfg(target_arch = "x86_64")]
                (Planes::OutputGrad, true) => unsafe {
                    grad::grad_plane_avx2::<T, M, A>(simd, plane, &pl.g, row)
                },
                (Planes::Input, _) => input_plane::<T, M, A>(plane, &pl.g, row),
                (Planes::OutputGrad, _) => grad::grad_plane::<T, M, A>(plane, &pl.g, row),
            }
        }
        if !zeros.is_empty() {
            for xi in 0..p {
                // SAFETY: columns `zeros` of row (ξ, c), owned by this task.
                unsafe {
                    std::slice::from_raw_parts_mut(
                        buf.get().add((xi * channels + c) * ts + zeros.start),
                        zeros.len(),
                    )
                }
                .fill(0.0);
            }
        }
    });
}

/// `f(ξ, o0, o1)` for the `p` GEMMs of rows `0..co` each, in parallel,
/// split further by rows (at multiples of 16, [`row_part`], which keeps
/// their bits) only when there are more threads than GEMMs.
fn par_gemms(p: usize, co: usize, f: impl Fn(usize, usize, usize) + Sync) {
    let chunks = rayon::current_num_threads()
        .div_ceil(p)
        .clamp(1, co.div_ceil(ROW_BLOCK));
    (0..p * chunks).into_par_iter().for_each(|i| {
        let (xi, ch) = (i / chunks, i % chunks);
        let (o0, o1) = row_part(ch, chunks, co);
        f(xi, o0, o1)
    });
}

/// The transforms' vector width: they run on `LANES` tiles at a time.
const LANES: usize = 8;

/// An image of `h × w` in `th` rows of tiles; the transforms run on `tv`
/// tiles per row (the row's tiles, rounded up to [`LANES`] if more), so they
/// have no scalar tails.
struct Grid {
    h: usize,
    w: usize,
    th: usize,
    tv: usize,
}

/// [`input_plane`] compiled for AVX2; for F(4×4) on rows of whole vectors,
/// [`f4_simd`]'s, on AVX-512F vectors if `simd` says so (the same values).
///
/// # Safety
/// The CPU must have `simd`'s ISA, AVX2 at least.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn input_plane_avx2<'a, T: Transform<M, A>, const M: usize, const A: usize>(
    simd: Simd,
    plane: &[f32],
    g: &Grid,
    vrow: impl FnMut(usize, usize) -> &'a mut [f32],
) {
    if T::TILE == Tile::F4 && g.tv.is_multiple_of(LANES) {
        if simd == Simd::Avx512 {
            // SAFETY: the caller's promise.
            return unsafe { f4_simd::avx512::input_plane(plane, g, vrow) };
        }
        // SAFETY: the caller's promise.
        return unsafe { f4_simd::avx2::input_plane(plane, g, vrow) };
    }
    input_plane::<T, M, A>(plane, g, vrow)
}

/// [`output_plane`] compiled for AVX2; for F(4×4) on rows of whole vectors,
/// [`f4_simd`]'s, on AVX-512F vectors if `simd` says so (the same values).
///
/// # Safety
/// The CPU must have `simd`'s ISA, AVX2 at least.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn output_plane_avx2<'a, T: Transform<M, A>, const M: usize, const A: usize>(
    simd: Simd,
    mrow: impl Fn(usize, usize) -> &'a [f32],
    g: &Grid,
    o: usize,
    epi: &Epilogue,
    y: &mut [f32],
) {
    if T::TILE == Tile::F4 && g.tv.is_multiple_of(LANES) {
        if simd == Simd::Avx512 {
            // SAFETY: the caller's promise.
            return unsafe { f4_simd::avx512::output_plane(mrow, g, o, epi, y) };
        }
        // SAFETY: the caller's promise.
        return unsafe { f4_simd::avx2::output_plane(mrow, g, o, epi, y) };
    }
    output_plane::<T, M, A>(mrow, g, o, epi, y)
}

/// `V = Bᵀ d B` for every tile of one input channel: `vrow(ξ, ty)` is row
/// `ty`'s tiles of position `ξ`.
///
/// Per tile row, the A padded input rows are transformed vertically first
/// (contiguous, over the whole row), then split into their M column phases:
/// element `j < M` of tile `k` is phase `j` at `k`, and element `M + j` is
/// phase `j` at `k + 1` (tiles overlap by two columns). The horizontal
/// transform then reads the phases as `tw`-long runs. It runs once all tile
/// rows have their phases, one row `i` of the transform at a time, so its
/// stores (positions `ξ = i·A + j`) are A sequential streams through the
/// plane's rows of V, not A² short runs per tile row (the head 1-3% faster
/// than with those runs and a prefetch of the next tile row's).
#[inline(always)]
fn input_plane<'a, T: Transform<M, A>, const M: usize, const A: usize>(
    plane: &[f32],
    g: &Grid,
    mut vrow: impl FnMut(usize, usize) -> &'a mut [f32],
) {
    let (h, w, tv) = (g.h, g.w, g.tv);
    // Rows padded by one column left and zeros right: `n = tv + 1` tiles of
    // M columns (the last tile reads up to column M·tv + 1), rounded up to
    // whole vectors.
    let n = tv + 1;
    let wp = (M * n).next_multiple_of(LANES);
    // The padded rows, their vertical transform and the phases of every
    // tile row (`[ty][i][M × n]`), in a reused buffer per thread: each is
    // written whole before it is read.
    let nphs = g.th * A * M * n;
    let mut buf = Scratch::take(SMALL, 2 * A * wp + nphs);
    let (rows, rest) = buf.split_at_mut(A * wp);
    let (vert, phs) = rest.split_at_mut(A * wp);
    for (ty, ph_row) in phs.chunks_exact_mut(A * M * n).enumerate() {
        for (i, r) in rows.chunks_exact_mut(wp).enumerate() {
            let y = (M * ty + i) as isize - 1;
            r.fill(0.0);
            if y >= 0 && (y as usize) < h {
                r[1..1 + w].copy_from_slice(&plane[y as usize * w..][..w]);
            }
        }
        {
            let mut src = rows.chunks_exact(wp);
            let mut dst = vert.chunks_exact_mut(wp);
            lanes(
                std::array::from_fn(|_| src.next().unwrap()),
                std::array::from_fn(|_| dst.next().unwrap()),
                wp,
                T::bt,
            );
        }
        for (vi, ph) in vert.chunks_exact(wp).zip(ph_row.chunks_exact_mut(M * n)) {
            let mut phases = ph.chunks_exact_mut(n);
            let phases: [&mut [f32]; M] = std::array::from_fn(|_| phases.next().unwrap());
            // Eight tiles at a time as a fixed-size transpose (shuffles).
            const L: usize = LANES;
            let mut blocks = vi[..M * n].chunks_exact(M * L);
            let mut k = 0;
            for e in &mut blocks {
                let t: [[f32; L]; M] =
                    std::array::from_fn(|j| std::array::from_fn(|l| e[l * M + j]));
                for j in 0..M {
                    phases[j][k..k + L].copy_from_slice(&t[j]);
                }
                k += L;
            }
            for (k, e) in (k..).zip(blocks.remainder().chunks_exact(M)) {
                for j in 0..M {
                    phases[j][k] = e[j];
                }
            }
        }
    }
    for i in 0..A {
        for (ty, ph_row) in phs.chunks_exact(A * M * n).enumerate() {
            let ph = &ph_row[i * M * n..][..M * n];
            let src: [&[f32]; A] = std::array::from_fn(|j| {
                let (phase, k0) = if j < M { (j, 0) } else { (j - M, 1) };
                &ph[phase * n + k0..][..tv]
            });
            lanes(src, std::array::from_fn(|j| vrow(i * A + j, ty)), tv, T::bt);
        }
    }
}

/// `Y = Aᵀ m A` for every tile of one output channel `o` (`mrow(ξ, ty)` is
/// row `ty`'s products of position `ξ`), through the epilogue into `y`
/// (`[H × W]`).
#[inline(always)]
fn output_plane<'a, T: Transform<M, A>, const M: usize, const A: usize>(
    mrow: impl Fn(usize, usize) -> &'a [f32],
    g: &Grid,
    o: usize,
    epi: &Epilogue,
    y: &mut [f32],
) {
    let (h, w, tv) = (g.h, g.w, g.tv);
    // `verts`, `yv` and `row` (below), in a reused buffer per thread: each
    // is written whole before it is read.
    let (nverts, nyv) = (g.th * M * A * tv, M * M * tv);
    let mut buf = Scratch::take(SMALL, nverts + nyv + w);
    let (verts, rest) = buf.split_at_mut(nverts);
    let (yv, row) = rest.split_at_mut(nyv);
    // vert = Aᵀ m for every tile row (`[ty][M × A × tv]`, rows r·A + j),
    // column j at a time over all tile rows: the loads are A sequential
    // streams through the plane's rows of M (positions `i·A + j`), not A²
    // short runs per tile row.
    for j in 0..A {
        for (ty, vert) in verts.chunks_exact_mut(M * A * tv).enumerate() {
            let mut dst = vert.chunks_exact_mut(tv).skip(j).step_by(A);
            lanes(
                std::array::from_fn(|i| mrow(i * A + j, ty)),
                std::array::from_fn(|_| dst.next().unwrap()),
                tv,
                T::at,
            );
        }
    }
    for (ty, vert) in verts.chunks_exact(M * A * tv).enumerate() {
        for r in 0..M {
            let yy = M * ty + r;
            if yy >= h {
                break;
            }
            // yv = vert A, per row r: M columns of `tv` tiles.
            let mut src = vert[r * A * tv..(r + 1) * A * tv].chunks_exact(tv);
            let mut dst = yv.chunks_exact_mut(tv);
            let dst: [&mut [f32]; M] = std::array::from_fn(|_| dst.next().unwrap());
            lanes(std::array::from_fn(|_| src.next().unwrap()), dst, tv, T::at);
            // Column M·k + c comes from tile k's column c: eight tiles at a
            // time as a fixed-size transpose, then the rest.
            const L: usize = LANES;
            let mut k = 0;
            let mut blocks = row.chunks_exact_mut(M * L);
            for e in &mut blocks {
                let t: [[f32; L]; M] =
                    std::array::from_fn(|c| yv[c * tv + k..][..L].try_into().unwrap());
                for (l, e) in e.chunks_exact_mut(M).enumerate() {
                    for c in 0..M {
                        e[c] = t[c][l];
                    }
                }
                k += L;
            }
            for (k, e) in (k..).zip(blocks.into_remainder().chunks_mut(M)) {
                for (c, e) in e.iter_mut().enumerate() {
                    *e = yv[c * tv + k];
                }
            }
            epi.segment(o, yy * w, Some(row), &mut y[yy * w..(yy + 1) * w]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct 3x3 correlation of one channel at `(y, x)` with zero padding 1.
    fn direct(x: &[f32], h: usize, w: usize, g: &[f32], y: usize, xx: usize) -> f64 {
        let mut s = 0f64;
        for ky in 0..3 {
            for kx in 0..3 {
                let (iy, ix) = (y as isize + ky as isize - 1, xx as isize + kx as isize - 1);
                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                    s += (x[iy as usize * w + ix as usize] * g[ky * 3 + kx]) as f64;
                }
            }
        }
        s
    }

    #[test]
    fn both_tiles_compute_the_convolution() {
        // Small integers: every intermediate is exact in f32 for F(2, 3);
        // F(4, 3)'s ⅓ and 1⁄15 are not, so it is compared within rounding.
        // 7x11 has rows of fewer tiles than a vector (padded to one by
        // F(4×4)'s AVX transforms only); 5x37 has longer, padded rows with a
        // partial last vector. The padding runs into the next level's
        // columns when they run as levels of one call.
        let (ci, co) = (9, 10);
        let sizes = [(7, 11), (5, 37), (1, 1), (3, 40)];
        let g: Vec<f32> = (0..co * ci * 9)
            .map(|i| ((i * 5 % 7) as f32) - 3.0)
            .collect();
        let inputs: Vec<Vec<f32>> = (sizes.iter().enumerate())
            .map(|(l, &(h, w))| {
                (0..ci * h * w)
                    .map(|i| (((i + l) * 7 % 11) as f32) - 5.0)
                    .collect()
            })
            .collect();
        // Each size alone, then all as the levels of one call.
        let mut runs: Vec<Vec<usize>> = (0..sizes.len()).map(|l| vec![l]).collect();
        runs.push((0..sizes.len()).collect());
        // The SIMD transforms the CPU has, and the portable ones.
        let isas: Vec<Simd> = [Simd::Portable, Simd::Avx2, Simd::Avx512]
            .into_iter()
            .filter(|&s| s <= Simd::cpu())
            .collect();
        for (tile, &simd) in [Tile::F2, Tile::F4]
            .into_iter()
            .flat_map(|t| isas.iter().map(move |a| (t, a)))
        {
            let (taps, mut u) = (
                tap_major(&g, co, ci),
                vec![0f32; (tile.m() + 2).pow(2) * co * ci],
            );
            transform_weights(tile, &taps, (co, ci), simd.avx2(), &mut u);
            // On one thread and on 16 (the GEMMs split by output channels).
            let pools: Vec<_> = [1, 16]
                .map(|t| {
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(t)
                        .build()
                        .unwrap()
                })
                .into();
            for run in &runs {
                let (mut x, mut levels, mut n_out) = (Vec::new(), Vec::new(), 0);
                for &l in run {
                    let (h, w) = sizes[l];
                    levels.push(Level {
                        x: x.len(),
                        out: n_out,
                        h,
                        w,
                    });
                    x.extend_from_slice(&inputs[l]);
                    n_out += co * h * w;
                }
                let epi = Epilogue {
                    bias: None,
                    residual: None,
                    relu: false,
                    n: 0,
                };
                let run_on = |pool: &rayon::ThreadPool| {
                    let mut out = vec![f32::NAN; n_out];
                    let dst = SendPtr(out.as_mut_ptr());
                    // SAFETY: `out` holds every level's co·h·w elements.
                    pool.install(|| unsafe {
                        match tile {
                            Tile::F2 => {
                                conv::<F2, 2, 4>(simd, &u, &x, ci, &levels, co, dst.get(), &epi)
                            }
                            Tile::F4 => {
                                conv::<F4, 4, 6>(simd, &u, &x, ci, &levels, co, dst.get(), &epi)
                            }
                        }
                    });
                    out
                };
                let out = run_on(&pools[0]);
                let same =
                    (out.iter().zip(&run_on(&pools[1]))).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{tile:?} {simd:?} {run:?}: 1 and 16 threads differ");
                for (lv, &l) in levels.iter().zip(run) {
                    let (h, w, xl) = (lv.h, lv.w, &inputs[l]);
                    for o in 0..co {
                        for y in 0..h {
                            for xx in 0..w {
                                let want: f64 = (0..ci)
                                    .map(|c| {
                                        direct(
                                            &xl[c * h * w..],
                                            h,
                                            w,
                                            &g[(o * ci + c) * 9..],
                                            y,
                                            xx,
                                        )
                                    })
                                    .sum();
                                let got = out[lv.out + (o * h + y) * w + xx] as f64;
                                assert!(
                                    (got - want).abs() <= 1e-3,
                                    "{tile:?} {simd:?} {run:?} {h}x{w} {o} {y} {xx}: {got} {want}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// The SIMD transforms of F(4×4) (AVX2, and AVX-512F where the CPU has
    /// it) give the portable ones' values bit for bit (same operations in
    /// the same order), on grids of one and several vectors per tile row
    /// (16-tile vectors with and without an 8-tile one after them), with a
    /// ragged last tile row and column, and through a bias + residual + ReLU
    /// epilogue; the output-gradient transform likewise.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn f4_simd_transforms_match_the_portable_ones_exactly() {
        let isas: Vec<Simd> = [Simd::Avx2, Simd::Avx512]
            .into_iter()
            .filter(|&s| s <= Simd::cpu())
            .collect();
        let same = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(a, b)| a.to_bits() == b.to_bits());
        for (h, w) in [
            (60usize, 80usize),
            (30, 40),
            (7, 33),
            (13, 29),
            (4, 64),
            (1, 32),
            (9, 70),
            (5, 128),
            (6, 127),
        ] {
            let (th, tw) = (h.div_ceil(4), w.div_ceil(4));
            let tv = tw.next_multiple_of(LANES);
            let g = Grid { h, w, th, tv };
            let plane: Vec<f32> = (0..h * w)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.013)
                .collect();
            let ts = th * tw + tv;
            // Input (`grad` false) or output-gradient transform of `plane`.
            let run_in = |simd: Simd, grad: bool| {
                let mut v = vec![0f32; 36 * ts];
                let vp = SendPtr(v.as_mut_ptr());
                // SAFETY: row ξ's tile row `ty`: `tv` floats within `v`.
                let vrow = |xi: usize, ty: usize| unsafe {
                    std::slice::from_raw_parts_mut(vp.get().add(xi * ts + ty * tw), tv)
                };
                match (simd, grad) {
                    (Simd::Portable, false) => input_plane::<F4, 4, 6>(&plane, &g, vrow),
                    (Simd::Portable, true) => grad::grad_plane::<F4, 4, 6>(&plane, &g, vrow),
                    // SAFETY: the CPU has `simd`'s ISA (filtered above).
                    (_, false) => unsafe { input_plane_avx2::<F4, 4, 6>(simd, &plane, &g, vrow) },
                    // SAFETY: as above.
                    (_, true) => unsafe {
                        grad::grad_plane_avx2::<F4, 4, 6>(simd, &plane, &g, vrow)
                    },
                }
                v
            };
            let want = run_in(Simd::Portable, false);
            let want_grad = run_in(Simd::Portable, true);
            for &simd in &isas {
                for (grad, want) in [(false, &want), (true, &want_grad)] {
                    let got = run_in(simd, grad);
                    for xi in 0..36 {
                        let r = xi * ts..xi * ts + th * tw;
                        assert!(
                            same(&want[r.clone()], &got[r]),
                            "{simd:?} grad {grad} {h}x{w} ξ {xi}"
                        );
                    }
                }
            }
            // The output transform of the input transform's values (as if
            // products), through each kind of epilogue: none; bias + ReLU;
            // bias + residual + ReLU (channel 1's).
            let bias = [0.25f32, -0.5];
            let residual: Vec<f32> = (0..2 * h * w).map(|i| (i % 7) as f32 * 0.1 - 0.3).collect();
            let m = &want;
            let mrow = |xi: usize, ty: usize| &m[xi * ts + ty * tw..][..tv];
            for (b, r, relu) in [
                (None, None, false),
                (Some(&bias[..]), None, true),
                (Some(&bias[..]), Some(&residual[..]), true),
            ] {
                let epi = Epilogue {
                    bias: b,
                    residual: r,
                    relu,
                    n: h * w,
                };
                let mut a = vec![f32::NAN; h * w];
                output_plane::<F4, 4, 6>(mrow, &g, 1, &epi, &mut a);
                for &simd in &isas {
                    let mut b = vec![f32::NAN; h * w];
                    // SAFETY: the CPU has `simd`'s ISA.
                    unsafe { output_plane_avx2::<F4, 4, 6>(simd, mrow, &g, 1, &epi, &mut b) };
                    assert!(same(&a, &b), "output {simd:?} {h}x{w} relu {relu}");
                }
            }
        }
    }
}
