//! The convolution of the training network: forward, input gradient and
//! weight gradient, in one candle op whose backward candle's autograd calls
//! ([`conv2d_train`]).
//!
//! Candle's own conv backward runs the input gradient as a direct
//! transposed convolution and the weight gradient as a convolution whose
//! kernel is the whole output; here the three products are
//! `Y = W·cols(X)`, `dcols = Wᵀ·dY` (scattered back by col2im) and
//! `dW = Σₙ dYₙ·cols(Xₙ)ᵀ`, as im2col GEMMs on the blocked [`sgemm`]. The
//! columns are rebuilt in the backward pass instead of kept, so a layer
//! holds only its input, as with candle's op. The 3x3 stride-1 convs of
//! 128+ pixels (or 256+ channels, [`winograd_geom`]) run all three as
//! Winograd instead, in groups of images ([`images_per_group`]): the
//! forward and the input gradient (a conv with the transposed, flipped
//! kernels) on the inference kernels, the weight gradient on
//! [`super::winograd::grad_weight`].
//!
//! Work splits into items of whole images and row bands (forward), channel
//! blocks (input gradient) or output-channel blocks (weight gradient), at
//! splits that leave each GEMM's bits as they are ([`row_part`]); each
//! element's sum runs in an order fixed by the shapes alone (`sgemm` blocks
//! `k` the same way whatever the item size; the weight gradient sums
//! bands and per-image parts in order), so the bits do not depend on the
//! number of threads.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::ptr::SendPtr;
use super::scratch::{Scratch, SMALL};
use super::sgemm::{row_part, sgemm, sgemm_strided, ROW_BLOCK};

/// The geometry of one square-kernel convolution over a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Geom {
    pub(super) n: usize,
    pub(super) c: usize,
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) o: usize,
    k: usize,
    stride: usize,
    pad: usize,
    pub(super) ho: usize,
    pub(super) wo: usize,
}

impl Geom {
    pub(super) fn new(
        (n, c, h, w): (usize, usize, usize, usize),
        o: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> candle_core::Result<Self> {
        if stride == 0 || k == 0 {
            candle_core::bail!("conv2d_train: stride and kernel size must be positive");
        }
        if h + 2 * pad < k || w + 2 * pad < k {
            candle_core::bail!("conv2d_train: {h}x{w} input smaller than the {k}x{k} kernel");
        }
        Ok(Self {
            n,
            c,
            h,
            w,
            o,
            k,
            stride,
            pad,
            ho: (h + 2 * pad - k) / stride + 1,
            wo: (w + 2 * pad - k) / stride + 1,
        })
    }

    /// The geometry of input `x` `[N, C, H, W]` under weight `w`
    /// `[O, C, k, k]`, checked.
    pub(super) fn of(x: &Shape, w: &Shape, stride: usize, pad: usize) -> candle_core::Result<Self> {
        let (o, c, k, k2) = w.dims4()?;
        let xd = x.dims4()?;
        if k != k2 || c != xd.1 {
            candle_core::bail!("conv2d_train: weight {w:?} does not fit input {x:?}");
        }
        Self::new(xd, o, k, stride, pad)
    }

    fn kk(&self) -> usize {
        self.k * self.k
    }

    /// Rows of the column matrix (the GEMMs' reduction over the input).
    fn kdim(&self) -> usize {
        self.c * self.kk()
    }

    /// Output pixels per image.
    fn l(&self) -> usize {
        self.ho * self.wo
    }

    /// A 1x1 stride-1 conv: the input is its own column matrix.
    fn pointwise(&self) -> bool {
        self.k == 1 && self.stride == 1 && self.pad == 0
    }

    /// Items per image so that a batch gives every thread about two.
    fn split(&self, limit: usize) -> usize {
        (2 * rayon::current_num_threads())
            .div_ceil(self.n.max(1))
            .clamp(1, limit.max(1))
    }
}

/// Input coordinate of output coordinate `o` at kernel offset `kx`, if inside.
#[inline]
fn src(o: usize, kx: usize, g: &Geom, size: usize) -> Option<usize> {
    let i = (o * g.stride + kx) as isize - g.pad as isize;
    (i >= 0 && (i as usize) < size).then_some(i as usize)
}

/// Output columns `[lo, hi)` of a row whose input row is `row` (kernel
/// offset `kx`), where the input is inside; the rest reads zero.
#[inline]
fn valid_cols(g: &Geom, kx: usize) -> (usize, usize) {
    // ox·s + kx − pad ∈ [0, w)
    let lo = g.pad.saturating_sub(kx).div_ceil(g.stride).min(g.wo);
    let hi = if g.w + g.pad > kx {
        (g.w + g.pad - kx).div_ceil(g.stride).min(g.wo)
    } else {
        0
    };
    (lo, hi.max(lo))
}

/// The column matrix of channels `c0..c1` of one image `x` (`[C, H, W]`)
/// for output rows `oy0..oy1`: row `(c−c0)·k² + ky·k + kx`, column
/// `(oy−oy0)·Wo + ox`.
///
/// With a stride `s` above 1, the input rows the band reads are first
/// split into their `s` column phases (`x[s·j + r]` at `[r][j]`), so that
/// every kernel column copies one contiguous run of a phase instead of
/// gathering every `s`-th element (the stem's 7x7 stride-2 columns: 15 MB
/// per 320x320 image).
fn im2col(
    x: &[f32],
    g: &Geom,
    (c0, c1): (usize, usize),
    (oy0, oy1): (usize, usize),
    out: &mut [f32],
) {
    let cols = (oy1 - oy0) * g.wo;
    debug_assert_eq!(out.len(), (c1 - c0) * g.kk() * cols);
    let s = g.stride;
    // Input rows iy0..iy1 feed output rows oy0..oy1.
    let iy0 = (oy0 * s).saturating_sub(g.pad).min(g.h);
    let iy1 = ((oy1.max(1) - 1) * s + g.k)
        .saturating_sub(g.pad)
        .min(g.h)
        .max(iy0);
    let pw = g.w.div_ceil(s);
    let mut phases = if s > 1 {
        vec![0f32; s * (iy1 - iy0) * pw]
    } else {
        Vec::new()
    };
    let mut rows = out.chunks_exact_mut(cols.max(1));
    for c in c0..c1 {
        let plane = &x[c * g.h * g.w..(c + 1) * g.h * g.w];
        if s > 1 {
            for (iy, ph) in (iy0..iy1).zip(phases.chunks_exact_mut(s * pw)) {
                let line = &plane[iy * g.w..(iy + 1) * g.w];
                for (r, dst) in ph.chunks_exact_mut(pw).enumerate() {
                    for (d, &v) in dst.iter_mut().zip(line.iter().skip(r).step_by(s)) {
                        *d = v;
                    }
                }
            }
        }
        for ky in 0..g.k {
            for kx in 0..g.k {
                let row = rows.next().expect("sized rows");
                let (lo, hi) = valid_cols(g, kx);
                // Input column s·ox + t = s·(ox + q) + r.
                let t = kx as isize - g.pad as isize;
                let (q, r) = (t.div_euclid(s as isize), t.rem_euclid(s as isize) as usize);
                for (oy, dst) in (oy0..oy1).zip(row.chunks_exact_mut(g.wo)) {
                    let Some(iy) = src(oy, ky, g, g.h) else {
                        dst.fill(0.0);
                        continue;
                    };
                    dst[..lo].fill(0.0);
                    dst[hi..].fill(0.0);
                    if hi == lo {
                        continue;
                    }
                    let (run, j0) = if s == 1 {
                        (&plane[iy * g.w..(iy + 1) * g.w], lo + kx - g.pad)
                    } else {
                        let ph = &phases[((iy - iy0) * s + r) * pw..][..pw];
                        (ph, (lo as isize + q) as usize)
                    };
                    dst[lo..hi].copy_from_slice(&run[j0..j0 + (hi - lo)]);
                }
            }
        }
    }
}

/// Adds the column matrix `cols` of channels `c0..c1` (all output rows)
/// back onto those channels of one image's input gradient `dx`
/// (`[c1−c0, H, W]`, zeroed here first), in a fixed order.
fn col2im(cols: &[f32], g: &Geom, (c0, c1): (usize, usize), dx: &mut [f32]) {
    dx.fill(0.0);
    let l = g.l();
    let mut rows = cols.chunks_exact(l.max(1));
    for c in 0..c1 - c0 {
        let plane = &mut dx[c * g.h * g.w..(c + 1) * g.h * g.w];
        for ky in 0..g.k {
            for kx in 0..g.k {
                let row = rows.next().expect("sized rows");
                let (lo, hi) = valid_cols(g, kx);
                for (oy, s) in row.chunks_exact(g.wo).enumerate() {
                    let Some(iy) = src(oy, ky, g, g.h) else {
                        continue;
                    };
                    let line = &mut plane[iy * g.w..(iy + 1) * g.w];
                    if g.stride == 1 {
                        let s0 = lo + kx - g.pad;
                        for (d, &v) in line[s0..s0 + (hi - lo)].iter_mut().zip(&s[lo..hi]) {
                            *d += v;
                        }
                    } else {
                        for ox in lo..hi {
                            line[ox * g.stride + kx - g.pad] += s[ox];
                        }
                    }
                }
            }
        }
    }
}

/// Output rows per band of the im2col GEMMs: whole rows of about 1 MB of
/// columns (the stem's 7x7 columns of a 320x320 image are 15 MB), fixed by
/// the shape alone, since the weight gradient sums band by band.
fn band_rows(g: &Geom) -> usize {
    ((1 << 18) / (g.kdim() * g.wo).max(1)).clamp(1, g.ho.max(1))
}

/// Start and end of part `i` of `parts` over `0..len`.
fn part(i: usize, parts: usize, len: usize) -> (usize, usize) {
    (i * len / parts, (i + 1) * len / parts)
}

/// Whether `g` runs as Winograd: 3x3, stride 1, padding 1, 8+ channels
/// each way, as in inference, on images of at least
/// [`WINOGRAD_MIN_PIXELS`] unless both sides have 256+ channels.
fn winograd_geom(g: &Geom) -> bool {
    (g.k, g.stride, g.pad) == (3, 1, 1)
        && g.c >= 8
        && g.o >= 8
        && (g.h * g.w >= WINOGRAD_MIN_PIXELS || g.c.min(g.o) >= 256)
}

/// Below this many pixels per image a training conv (forward and both
/// gradients) runs as im2col GEMMs: on the small preset's head levels
/// (8 × 64 channels, forward and backward, alternating on Zen 5) 10x10 took
/// 0.85–0.95x the Winograd time, 8x8 0.66–0.7x, 5x5 0.6–0.75x and 3x3
/// 0.7x (the transforms pad such rows to whole vectors and their fixed
/// costs dominate); 12x12 was level. ResNet-18's 256-channel 10x10 convs
/// stay Winograd: as im2col they took 19 against 13–16 ms per conv.
const WINOGRAD_MIN_PIXELS: usize = 128;

/// The tile size the weight gradient of `g` runs on as Winograd, if it
/// does: F(4×4) from 128 of its tiles over the batch (the length of its
/// GEMMs' sums; below it, F(2×2)'s longer sums won: 20 against 29 ms at
/// 8 × 10x10 × 256 channels), F(2×2) below.
fn winograd_grad_tile(g: &Geom) -> Option<super::winograd::Tile> {
    use super::winograd::Tile;
    if !winograd_geom(g) {
        return None;
    }
    let tiles = g.n * g.h.div_ceil(4) * g.w.div_ceil(4);
    Some(if tiles >= 128 { Tile::F4 } else { Tile::F2 })
}

/// `y = conv3x3(x, oihw)` (stride 1, padding 1) for `[N, Ci, H, W]` `x`
/// as Winograd (the weights transformed once for this call), `[N, Co, H,
/// W]`. The images run in groups of about [`GROUP_TILES`] tiles
/// ([`images_per_group`]), one group per task: each group's images are the
/// levels of one convolution (their tiles the columns of one set of
/// GEMMs).
fn winograd(
    x: &[f32],
    oihw: &[f32],
    (n, ci, co, h, w): (usize, usize, usize, usize, usize),
) -> Vec<f32> {
    let opts = super::KernelOptions {
        // Made once, shared by the groups.
        keep_winograd: true,
        ..super::KernelOptions::default()
    };
    let tr = super::winograd::Transformed::with_options(oihw, (co, ci), &opts);
    let (per_in, per_out) = (ci * h * w, co * h * w);
    let levels = super::winograd::Level::images(n, (per_in, per_out), (h, w));
    let epi = |_| super::epilogue::Epilogue {
        bias: None,
        residual: None,
        relu: false,
        n: h * w,
    };
    // SAFETY: the groups' levels (images) tile the `n · per_out` outputs,
    // each written whole by its group's `conv_batch`, and lie within the
    // `n` input images of `per_in`; the groups write disjoint images.
    unsafe {
        super::ptr::uninit_output(n * per_out, |dst| {
            levels.par_chunks(images_per_group(h, w)).for_each(|group| {
                super::winograd::conv_batch(&tr, (x, n * per_in), group, (dst.get(), 0), 1, epi)
            })
        })
    }
}

/// About how many 4×4 output tiles one group of a training Winograd conv
/// spans ([`images_per_group`]).
const GROUP_TILES: usize = 100;

/// Images per group of a training Winograd conv (forward, input gradient
/// and weight gradient) of `h × w` images: about [`GROUP_TILES`] 4×4
/// tiles, at least one image. One set of GEMMs over the whole batch (as
/// before) streamed its transformed inputs and products (2.25x the
/// activations each for F(4×4)) through memory; groups of this size keep
/// them near the core that made them, and each task is a whole group. The
/// forward alone, against the whole batch at once (8 images, 2 threads,
/// alternating on Zen 5): 64 ch 40x40 1.3–1.9x, 32 ch 80x80 1.3–1.6x, 128
/// ch 20x20 1.1–1.2x, 64 ch 20x20 1.1x. The groups depend on the image
/// size only, so the bits do not depend on the thread count.
fn images_per_group(h: usize, w: usize) -> usize {
    GROUP_TILES.div_ceil(h.div_ceil(4) * w.div_ceil(4)).max(1)
}

/// The column matrix of output rows `oy0..oy1` of image `xi`, as a
/// pointer and row stride: a pointwise conv's input itself (no `buf`),
/// else im2col into the front of `buf`.
fn band_cols(
    xi: &[f32],
    g: &Geom,
    (oy0, oy1): (usize, usize),
    buf: Option<&mut [f32]>,
) -> (*const f32, usize) {
    let cols_n = (oy1 - oy0) * g.wo;
    match buf {
        None => (xi[oy0 * g.wo..].as_ptr(), g.l()),
        Some(buf) => {
            let buf = &mut buf[..g.kdim() * cols_n];
            im2col(xi, g, (0, g.c), (oy0, oy1), buf);
            (buf.as_ptr(), cols_n)
        }
    }
}

/// `Y[n] = W · cols(X[n])`, `[N, O, Ho·Wo]`.
pub(super) fn forward(x: &[f32], w: &[f32], g: &Geom) -> Vec<f32> {
    if winograd_geom(g) {
        return winograd(x, w, (g.n, g.c, g.o, g.h, g.w));
    }
    let (l, kd) = (g.l(), g.kdim());
    let bands = g.split(g.ho).max(g.ho.div_ceil(band_rows(g)));
    let fill = |yp: SendPtr| {
        (0..g.n * bands).into_par_iter().for_each(|item| {
            let (img, band) = (item / bands, item % bands);
            let (oy0, oy1) = part(band, bands, g.ho);
            if oy0 == oy1 {
                return;
            }
            let xi = &x[img * g.c * g.h * g.w..(img + 1) * g.c * g.h * g.w];
            let cols_n = (oy1 - oy0) * g.wo;
            // The columns, in a reused buffer (written whole).
            let mut buf = (!g.pointwise()).then(|| Scratch::take(SMALL, kd * cols_n));
            let (b, ldb) = band_cols(xi, g, (oy0, oy1), buf.as_deref_mut());
            // SAFETY: item (img, band) writes only columns oy0·Wo..oy1·Wo of
            // image img's rows of `y`, which no other item writes; `w` is
            // [O, K] and `b` covers K rows of `ldb` from `cols_n` columns.
            unsafe {
                let dst = yp.get().add(img * g.o * l + oy0 * g.wo);
                sgemm(g.o, cols_n, kd, dst, l, false, w.as_ptr(), kd, 1, b, ldb);
            }
        })
    };
    // SAFETY: the bands cover every output row of every image, and each
    // GEMM writes its columns of all `O` rows.
    unsafe { super::ptr::uninit_output(g.n * g.o * l, fill) }
}

/// `dX[n] = col2im(Wᵀ · dY[n])`, `[N, C, H, W]`.
pub(super) fn grad_input(dy: &[f32], w: &[f32], g: &Geom) -> Vec<f32> {
    if winograd_geom(g) {
        // The conv of dY with the kernels transposed and flipped.
        let (o, c) = (g.o, g.c);
        let mut wt = vec![0f32; c * o * 9];
        if o > 0 {
            wt.par_chunks_mut(o * 9).enumerate().for_each(|(cc, row)| {
                for (oo, kern) in row.chunks_exact_mut(9).enumerate() {
                    for k in 0..9 {
                        kern[8 - k] = w[(oo * c + cc) * 9 + k];
                    }
                }
            });
        }
        return winograd(dy, &wt, (g.n, o, c, g.h, g.w));
    }
    let (l, kd, kk) = (g.l(), g.kdim(), g.kk());
    // Channel blocks of multiples of 16, so that the GEMMs split their
    // rows (`k²` per channel) at multiples of 16 ([`row_part`]).
    let blocks = g.split(g.c.div_ceil(ROW_BLOCK));
    let plane = g.h * g.w;
    // Not zeroed first: each item writes its channels whole (the GEMM, or
    // `col2im`, which zeroes them on the item's thread).
    let fill = |dxp: SendPtr| {
        (0..g.n * blocks).into_par_iter().for_each(|item| {
            let (img, blk) = (item / blocks, item % blocks);
            let (c0, c1) = row_part(blk, blocks, g.c);
            if c0 == c1 {
                return;
            }
            let dyi = &dy[img * g.o * l..(img + 1) * g.o * l];
            // SAFETY: item (img, blk) owns channels c0..c1 of image img.
            let out = unsafe {
                std::slice::from_raw_parts_mut(
                    dxp.get().add((img * g.c + c0) * plane),
                    (c1 - c0) * plane,
                )
            };
            let m = (c1 - c0) * kk;
            // Wᵀ rows c0·k²..c1·k²: element (r, o) at w[o·K + r].
            let a = w[c0 * kk..].as_ptr();
            // A pointwise conv's columns are the gradient itself; the others
            // go to a reused buffer (written whole by the GEMM).
            let mut cols = (!g.pointwise()).then(|| Scratch::take(SMALL, m * l));
            let dst = match &mut cols {
                None => out.as_mut_ptr(),
                Some(cols) => cols.as_mut_ptr(),
            };
            // SAFETY: `dst` is [m, L]; `a` is read at strides (1, K) for m rows
            // and O columns, `dyi` is [O, L].
            unsafe { sgemm(m, l, g.o, dst, l, false, a, 1, kd, dyi.as_ptr(), l) };
            if let Some(cols) = &cols {
                col2im(cols, g, (c0, c1), out);
            }
        })
    };
    // SAFETY: the items' channel blocks cover every channel of every image.
    unsafe { super::ptr::uninit_output(g.n * g.c * plane, fill) }
}

/// `dW = Σₙ dY[n] · cols(X[n])ᵀ`, `[O, K]`, the images summed in order.
///
/// Items are whole images, split by output channels when there are fewer
/// images than twice the threads (each part rebuilds the image's columns):
/// rows of a GEMM come out the same whatever rows it runs with, while
/// splitting its columns (the input channels) changed the `gemm` crate's
/// rounding, which made the bits depend on the thread count. The sum over
/// pixels runs in bands of output rows ([`band_rows`]), in order.
pub(super) fn grad_weight(x: &[f32], dy: &[f32], g: &Geom) -> Vec<f32> {
    if let Some(tile) = winograd_grad_tile(g) {
        let simd = super::winograd::simd_allowed(&super::KernelOptions::default());
        // Each group's products are `36 · O · C` floats until they are
        // summed: at most about 32 MB of them (R50's 512-channel convs run
        // as one group).
        let groups_max = ((8 << 20) / (36 * g.o * g.c).max(1)).max(1);
        let group = images_per_group(g.h, g.w).max(g.n.div_ceil(groups_max));
        return super::winograd::grad_weight(x, dy, (g.n, g.c, g.o, g.h, g.w), tile, simd, group);
    }
    let (l, kd) = (g.l(), g.kdim());
    let blocks = g.split(g.o.div_ceil(ROW_BLOCK));
    let rows = band_rows(g);
    let fill = |pp: SendPtr| {
        (0..g.n * blocks).into_par_iter().for_each(|item| {
            let (img, blk) = (item / blocks, item % blocks);
            let (o0, o1) = row_part(blk, blocks, g.o);
            if o0 == o1 {
                return;
            }
            let xi = &x[img * g.c * g.h * g.w..(img + 1) * g.c * g.h * g.w];
            let dyi = &dy[img * g.o * l..(img + 1) * g.o * l];
            // A band's columns, in a reused buffer (written whole).
            let mut buf = (!g.pointwise()).then(|| Scratch::take(SMALL, kd * rows * g.wo));
            for oy0 in (0..g.ho).step_by(rows) {
                let oy1 = (oy0 + rows).min(g.ho);
                let cols_n = (oy1 - oy0) * g.wo;
                let (b, ldb) = band_cols(xi, g, (oy0, oy1), buf.as_deref_mut());
                // SAFETY: item (img, blk) writes rows o0..o1 of image img's
                // part, which no other item writes; `dyi` is [O, L] read from
                // column oy0·Wo, `b` is the band's columns [K, cols_n] (row
                // stride `ldb`) read transposed at strides (1, ldb).
                unsafe {
                    let dst = pp.get().add((img * g.o + o0) * kd);
                    let a = dyi[o0 * l + oy0 * g.wo..].as_ptr();
                    sgemm_strided(o1 - o0, kd, cols_n, dst, kd, oy0 > 0, a, l, 1, b, 1, ldb);
                }
            }
        })
    };
    // SAFETY: the blocks cover every output channel of every image, and
    // the first band's GEMM (there is at least one output row) writes all
    // `K` columns of its rows.
    let parts = unsafe { super::ptr::uninit_output(g.n * g.o * kd, fill) };
    let per = g.o * kd;
    let mut dw = parts[..per].to_vec();
    dw.par_chunks_mut(4096).enumerate().for_each(|(i, chunk)| {
        let at = i * 4096;
        for img in 1..g.n {
            let p = &parts[img * per + at..img * per + at + chunk.len()];
            for (d, &v) in chunk.iter_mut().zip(p) {
                *d += v;
            }
        }
    });
    dw
}

fn f32s<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    super::cpu::contiguous_f32(s, l, &format!("conv2d_train: the {what}"))
}

/// The forward op: `(x [N,C,H,W], w [O,C,k,k]) → y [N,O,Ho,Wo]`.
struct ConvTrain {
    stride: usize,
    pad: usize,
}

impl ConvTrain {
    fn geom(&self, x: &Shape, w: &Shape) -> candle_core::Result<Geom> {
        Geom::of(x, w, self.stride, self.pad)
    }
}

impl CustomOp2 for ConvTrain {
    fn name(&self) -> &'static str {
        "radet-train-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = self.geom(l1.shape(), l2.shape())?;
        let y = forward(f32s(s1, l1, "input")?, f32s(s2, l2, "weight")?, &g);
        Ok((CpuStorage::F32(y), Shape::from((g.n, g.o, g.ho, g.wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        self.grads(x, w, &dy.contiguous()?)
    }
}

impl ConvTrain {
    /// The input's and the weight's gradients (for those that track one)
    /// from the contiguous output gradient `dy`.
    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let dx = if x.track_op() {
            Some(dy.apply_op2_no_bwd(
                w,
                &GradInput {
                    fwd: self,
                    x: x.shape().clone(),
                },
            )?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(x.apply_op2_no_bwd(
                dy,
                &GradWeight {
                    fwd: self,
                    w: w.shape().clone(),
                },
            )?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

/// `(dy, w) → dx`.
struct GradInput<'a> {
    fwd: &'a ConvTrain,
    x: Shape,
}

impl CustomOp2 for GradInput<'_> {
    fn name(&self) -> &'static str {
        "radet-train-conv2d-grad-input"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = self.fwd.geom(&self.x, l2.shape())?;
        if l1.shape().dims4()? != (g.n, g.o, g.ho, g.wo) {
            candle_core::bail!(
                "conv2d_train: output gradient {:?} for input {:?}",
                l1.shape(),
                self.x
            );
        }
        let dx = grad_input(
            f32s(s1, l1, "output gradient")?,
            f32s(s2, l2, "weight")?,
            &g,
        );
        Ok((CpuStorage::F32(dx), self.x.clone()))
    }
}

/// `(x, dy) → dw`.
struct GradWeight<'a> {
    fwd: &'a ConvTrain,
    w: Shape,
}

impl CustomOp2 for GradWeight<'_> {
    fn name(&self) -> &'static str {
        "radet-train-conv2d-grad-weight"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = self.fwd.geom(l1.shape(), &self.w)?;
        if l2.shape().dims4()? != (g.n, g.o, g.ho, g.wo) {
            candle_core::bail!(
                "conv2d_train: output gradient {:?} for input {:?}",
                l2.shape(),
                l1.shape()
            );
        }
        let dw = grad_weight(f32s(s1, l1, "input")?, f32s(s2, l2, "output gradient")?, &g);
        Ok((CpuStorage::F32(dw), self.w.clone()))
    }
}

/// A square-kernel convolution without bias for training, `x [N,C,H,W]`,
/// `w [O,C,k,k]`, with a backward of im2col GEMMs. f32 CPU tensors run
/// the GEMM op; others (f64 for gradient checks, other devices) candle's
/// `conv2d` on an input padded and cropped to the extent the output uses,
/// so that its backward (one output padding for both axes) gets each axis
/// right.
///
/// ```
/// use candle_core::{Device, Tensor, Var};
/// let x = Var::new(&[[[[1f32, 2.], [3., 4.]]]], &Device::Cpu)?;
/// let w = Tensor::new(&[[[[2f32]]]], &Device::Cpu)?;
/// let y = candle_radet::kernels::conv2d_train(x.as_tensor(), &w, 1, 0)?;
/// assert_eq!(y.flatten_all()?.to_vec1::<f32>()?, [2., 4., 6., 8.]);
/// let g = y.sum_all()?.backward()?;
/// assert_eq!(g.get(x.as_tensor()).unwrap().flatten_all()?.to_vec1::<f32>()?, [2.; 4]);
/// # Ok::<(), candle_core::Error>(())
/// ```
pub fn conv2d_train(
    x: &Tensor,
    w: &Tensor,
    stride: usize,
    pad: usize,
) -> candle_core::Result<Tensor> {
    if x.dtype() == DType::F32 && w.dtype() == DType::F32 && x.device().is_cpu() {
        return x
            .contiguous()?
            .apply_op2(&w.contiguous()?, ConvTrain { stride, pad });
    }
    if stride == 1 {
        return x.conv2d(w, pad, 1, 1, 1);
    }
    let (o, _, k, _) = w.dims4()?;
    let g = Geom::new(x.dims4()?, o, k, stride, pad)?;
    let xp = if pad > 0 {
        x.pad_with_zeros(2, pad, pad)?.pad_with_zeros(3, pad, pad)?
    } else {
        x.clone()
    };
    xp.narrow(2, 0, (g.ho - 1) * stride + k)?
        .narrow(3, 0, (g.wo - 1) * stride + k)?
        .contiguous()?
        .conv2d(w, 0, stride, 1, 1)
}

/// The bias gradient of a contiguous `[n, c, hw]` output gradient: a
/// per-plane sum in f64, summed over images in order.
fn bias_grad(g: &Tensor, (n, c, hw): (usize, usize, usize)) -> candle_core::Result<Tensor> {
    let (st, l) = g.storage_and_layout();
    let candle_core::Storage::Cpu(st) = &*st else {
        candle_core::bail!("add_bias: the gradient must be on the CPU");
    };
    let d = f32s(st, l, "gradient")?;
    let sums: Vec<f64> = d
        .par_chunks(hw.max(1))
        .map(|plane| plane.iter().map(|&v| v as f64).sum())
        .collect();
    let mut db = vec![0f64; c];
    for (p, v) in sums.iter().enumerate().take(n * c) {
        db[p % c] += v;
    }
    let db: Vec<f32> = db.into_iter().map(|v| v as f32).collect();
    Tensor::from_vec(db, c, g.device())
}

/// `y += b` per channel of `[·, c, hw]` `y`.
fn add_bias_in_place(y: &mut [f32], b: &[f32], c: usize, hw: usize) {
    if hw > 0 {
        y.par_chunks_mut(hw).enumerate().for_each(|(p, plane)| {
            let v = b[p % c];
            plane.iter_mut().for_each(|o| *o += v);
        });
    }
}

/// The conv with its bias as one op, `(x, w, b) → y`: the bias's own op
/// would give candle's autograd one more output-sized tensor to zero and
/// add a gradient into.
struct ConvBiasTrain(ConvTrain);

impl candle_core::CustomOp3 for ConvBiasTrain {
    fn name(&self) -> &'static str {
        "radet-train-conv2d-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = self.0.geom(l1.shape(), l2.shape())?;
        let b = f32s(s3, l3, "bias")?;
        if b.len() != g.o {
            candle_core::bail!("conv2d_train: {} outputs but a bias of {}", g.o, b.len());
        }
        let mut y = forward(f32s(s1, l1, "input")?, f32s(s2, l2, "weight")?, &g);
        add_bias_in_place(&mut y, b, g.o, g.l());
        Ok((CpuStorage::F32(y), Shape::from((g.n, g.o, g.ho, g.wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let (dx, dw) = self.0.grads(x, w, &dy)?;
        let db = if b.track_op() {
            let (n, c, h, wd) = dy.dims4()?;
            Some(bias_grad(&dy, (n, c, h * wd))?.reshape(b.shape())?)
        } else {
            None
        };
        Ok((dx, dw, db))
    }
}

/// [`conv2d_train`] plus a bias `b` `[O]`, as one op for f32 CPU tensors
/// ([`add_bias`] after the conv otherwise).
///
/// ```
/// use candle_core::{Device, Tensor};
/// let x = Tensor::new(&[[[[1f32, 2.], [3., 4.]]]], &Device::Cpu)?;
/// let w = Tensor::new(&[[[[2f32]]]], &Device::Cpu)?;
/// let b = Tensor::new(&[0.5f32], &Device::Cpu)?;
/// let y = candle_radet::kernels::conv2d_bias_train(&x, &w, &b, 1, 0)?;
/// assert_eq!(y.flatten_all()?.to_vec1::<f32>()?, [2.5, 4.5, 6.5, 8.5]);
/// # Ok::<(), candle_core::Error>(())
/// ```
pub fn conv2d_bias_train(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
    pad: usize,
) -> candle_core::Result<Tensor> {
    let fused = [x, w, b]
        .iter()
        .all(|t| t.dtype() == DType::F32 && t.device().is_cpu());
    if !fused {
        return add_bias(&conv2d_train(x, w, stride, pad)?, b);
    }
    x.contiguous()?.apply_op3(
        &w.contiguous()?,
        &b.contiguous()?,
        ConvBiasTrain(ConvTrain { stride, pad }),
    )
}

/// `y + b` over the channels of `y` `[N, C, H, W]` (`b` `[C]`), in one
/// pass each way for f32 on the CPU: the bias gradient is a per-plane sum
/// in f64, summed over images in order (candle's broadcast backward is a
/// single-threaded strided reduction); composed otherwise.
pub fn add_bias(y: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let (_, c, _, _) = y.dims4()?;
    if b.dims1()? != c {
        candle_core::bail!("add_bias: {c} channels but a bias of {}", b.elem_count());
    }
    if y.dtype() == DType::F32 && b.dtype() == DType::F32 && y.device().is_cpu() {
        y.contiguous()?.apply_op2(&b.contiguous()?, BiasAdd)
    } else {
        y.broadcast_add(&b.reshape((1, c, 1, 1))?)
    }
}

struct BiasAdd;

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "radet-train-bias-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (_, c, h, w) = l1.shape().dims4()?;
        let y = f32s(s1, l1, "input")?;
        let b = f32s(s2, l2, "bias")?;
        let mut out = y.to_vec();
        add_bias_in_place(&mut out, b, c, h * w);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _y: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, c, h, w) = dy.dims4()?;
        let g = dy.contiguous()?;
        let db = bias_grad(&g, (n, c, h * w))?.reshape(b.shape())?;
        Ok((Some(g), Some(db)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn rand(n: usize, seed: u64) -> Vec<f32> {
        crate::train::uniform(n, seed)
    }

    /// Forward, input and weight gradients against candle's conv2d in f64
    /// (the fallback path).
    #[allow(clippy::too_many_arguments)]
    fn check(n: usize, c: usize, h: usize, w: usize, o: usize, k: usize, s: usize, p: usize) {
        let dev = Device::Cpu;
        let xv = rand(n * c * h * w, 1 + h as u64);
        let wv = rand(o * c * k * k, 7 + k as u64);
        let x = Var::from_vec(xv.clone(), (n, c, h, w), &dev).unwrap();
        let wt = Var::from_vec(wv.clone(), (o, c, k, k), &dev).unwrap();
        let y = conv2d_train(x.as_tensor(), wt.as_tensor(), s, p).unwrap();
        let (_, _, ho, wo) = y.dims4().unwrap();
        let r = Tensor::from_vec(rand(n * o * ho * wo, 99), (n, o, ho, wo), &dev).unwrap();
        let gr = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();

        let x64 =
            Var::from_vec(xv.iter().map(|&v| v as f64).collect(), (n, c, h, w), &dev).unwrap();
        let w64 =
            Var::from_vec(wv.iter().map(|&v| v as f64).collect(), (o, c, k, k), &dev).unwrap();
        let y64 = conv2d_train(x64.as_tensor(), w64.as_tensor(), s, p).unwrap();
        assert_eq!(y64.dims4().unwrap(), (n, o, ho, wo));
        let r64 = r.to_dtype(DType::F64).unwrap();
        let g64 = (&y64 * &r64)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let close = |a: &Tensor, b: &Tensor, what: &str| {
            let a: Vec<f64> = a
                .to_dtype(DType::F64)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let b: Vec<f64> = b.flatten_all().unwrap().to_vec1().unwrap();
            let m = b.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-30);
            for (i, (u, v)) in a.iter().zip(&b).enumerate() {
                assert!(
                    (u - v).abs() <= 1e-5 * m,
                    "{what}[{i}] {u} vs {v} (max {m}) k{k} s{s} p{p} {h}x{w}"
                );
            }
        };
        close(&y, &y64, "y");
        close(
            gr.get(x.as_tensor()).unwrap(),
            g64.get(x64.as_tensor()).unwrap(),
            "dx",
        );
        close(
            gr.get(wt.as_tensor()).unwrap(),
            g64.get(w64.as_tensor()).unwrap(),
            "dw",
        );
    }

    #[test]
    fn matches_candle_in_f64() {
        check(2, 3, 9, 7, 4, 3, 1, 1);
        check(3, 5, 10, 11, 6, 3, 2, 1);
        check(2, 3, 13, 12, 5, 7, 2, 3);
        check(2, 6, 8, 6, 3, 1, 1, 0);
        check(2, 6, 9, 8, 3, 1, 2, 0);
        check(1, 4, 5, 6, 2, 3, 1, 0);
        check(3, 2, 1, 1, 3, 3, 1, 1);
        // Winograd (3x3, stride 1, 8+ channels): F(2×2) and F(4×4) tiles.
        check(2, 9, 20, 18, 12, 3, 1, 1);
        check(1, 8, 36, 40, 16, 3, 1, 1);
        // The weight gradient as F(4×4): 128+ of its tiles over the batch.
        check(3, 8, 37, 42, 9, 3, 1, 1);
        // 3x3 stride 1 below WINOGRAD_MIN_PIXELS: im2col.
        check(2, 8, 10, 12, 8, 3, 1, 1);
    }

    #[test]
    fn bias_matches_broadcast_add() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let y = Var::from_vec(rand(2 * 3 * 4 * 5, 11), (2, 3, 4, 5), &dev)?;
        let b = Var::from_vec(rand(3, 12), 3, &dev)?;
        let r = Tensor::from_vec(rand(2 * 3 * 4 * 5, 13), (2, 3, 4, 5), &dev)?;
        let ours = add_bias(y.as_tensor(), b.as_tensor())?;
        let theirs = y
            .as_tensor()
            .broadcast_add(&b.as_tensor().reshape((1, 3, 1, 1))?)?;
        assert_eq!(
            ours.flatten_all()?.to_vec1::<f32>()?,
            theirs.flatten_all()?.to_vec1::<f32>()?
        );
        let g1 = (&ours * &r)?.sum_all()?.backward()?;
        let g2 = (&theirs * &r)?.sum_all()?.backward()?;
        for v in [y.as_tensor(), b.as_tensor()] {
            let a: Vec<f32> = g1.get(v).unwrap().flatten_all()?.to_vec1()?;
            let e: Vec<f32> = g2.get(v).unwrap().flatten_all()?.to_vec1()?;
            for (p, q) in a.iter().zip(&e) {
                assert!((p - q).abs() <= 1e-5, "{p} vs {q}");
            }
        }
        Ok(())
    }

    /// The conv with its bias in one op gives exactly what the conv then
    /// the bias op give: output and the gradients of input, weight, bias.
    #[test]
    fn conv_with_bias_matches_conv_then_bias() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        for &(c, h, w, o, k, s, p) in &[
            (8, 9, 7, 8, 3, 1, 1),
            (5, 10, 9, 6, 3, 2, 1),
            (4, 6, 6, 3, 1, 1, 0),
        ] {
            let x = Var::from_vec(rand(2 * c * h * w, 21), (2, c, h, w), &dev)?;
            let wt = Var::from_vec(rand(o * c * k * k, 22), (o, c, k, k), &dev)?;
            let b = Var::from_vec(rand(o, 23), o, &dev)?;
            let fused = conv2d_bias_train(x.as_tensor(), wt.as_tensor(), b.as_tensor(), s, p)?;
            let apart = add_bias(
                &conv2d_train(x.as_tensor(), wt.as_tensor(), s, p)?,
                b.as_tensor(),
            )?;
            let f = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
            assert_eq!(f(&fused)?, f(&apart)?);
            let r = Tensor::from_vec(rand(fused.elem_count(), 24), fused.shape(), &dev)?;
            let g1 = (&fused * &r)?.sum_all()?.backward()?;
            let g2 = (&apart * &r)?.sum_all()?.backward()?;
            for v in [x.as_tensor(), wt.as_tensor(), b.as_tensor()] {
                assert_eq!(f(g1.get(v).unwrap())?, f(g2.get(v).unwrap())?);
            }
        }
        Ok(())
    }

    #[test]
    fn bits_do_not_depend_on_threads() {
        let run = |t: usize| {
            crate::train::in_pool(t, || {
                let dev = Device::Cpu;
                let x = Var::from_vec(rand(3 * 8 * 34 * 32, 3), (3, 8, 34, 32), &dev).unwrap();
                let w = Var::from_vec(rand(16 * 8 * 9, 4), (16, 8, 3, 3), &dev).unwrap();
                // Stride 1 (Winograd; the weight gradient on F(4×4)),
                // strided (im2col), stride 1 again (the weight gradient on
                // F(2×2)).
                let y = conv2d_train(x.as_tensor(), w.as_tensor(), 1, 1).unwrap();
                let w2 = Var::from_vec(rand(40 * 16 * 9, 5), (40, 16, 3, 3), &dev).unwrap();
                let y = conv2d_train(&y, w2.as_tensor(), 2, 1).unwrap();
                let w3 = Var::from_vec(rand(8 * 40 * 9, 6), (8, 40, 3, 3), &dev).unwrap();
                let y = conv2d_train(&y, w3.as_tensor(), 1, 1).unwrap();
                let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
                let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                (
                    v(&y),
                    v(g.get(x.as_tensor()).unwrap()),
                    [w, w2, w3].map(|w| v(g.get(w.as_tensor()).unwrap())),
                )
            })
        };
        let one = run(1);
        // 40 threads: more than the Winograd weight gradient's 36 GEMMs, so
        // they split by output channels, and the im2col ones split theirs.
        for t in [2, 3, 5, 40] {
            assert!(run(t) == one, "{t} threads");
        }
    }
}
