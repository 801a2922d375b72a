//! The lowering of convolutions to large GEMMs on the `gemm` crate's
//! kernels (CPUs without AVX-512, and other architectures), with the
//! weights packed once at load:
//!
//! - 1x1, stride 1: one GEMM `W[Co×Ci] · X[Ci×HW]`, no copy of the input.
//! - 1x1, stride s: subsample the input, then the same GEMM.
//! - kxk, stride 1: "shifted GEMM". The input is zero-padded once into
//!   `[Ci, H+2p, W+2p]`; on that padded grid each kernel tap `(ky, kx)` is a
//!   plain offset, so the output (computed `W+2p` wide, the extra `kw-1`
//!   columns discarded) is a sum of `kh·kw` GEMMs `W_tap[Co×Ci] · X_pad[Ci×N]`
//!   read in place — no `Ci·kh·kw × HW` im2col matrix to write and read back.
//! - kxk, stride s: im2col into a reused buffer, then one GEMM.
//!
//! (3x3 stride-1 convs run as Winograd instead, see `winograd`.)
//!
//! Both cores work without a layout round trip: large outputs are cut into
//! bands of output rows (~1k pixels, fewer where the im2col panel is tall)
//! that the threads take in turn, each band one single-threaded GEMM (or
//! one per tap) whose operand panel stays in L2; small outputs are split by
//! output channel instead. Bias, the residual add and ReLU are applied to
//! each band while it is still in cache.

use rayon::prelude::*;

use super::epilogue::Epilogue;
use super::geom::valid_range;
use super::options::KernelOptions;
use super::ptr::SendPtr;
use super::scratch::with_scratch;
use super::sgemm::sgemm;

/// How a convolution is lowered to GEMM (chosen at pack time from its shape).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Lowering {
    /// 1x1 without padding: the input (subsampled if strided) is the GEMM operand.
    Pointwise,
    /// Stride 1: sum of per-tap GEMMs over the zero-padded input.
    Shifted,
    /// Anything else: im2col + one GEMM.
    Im2col,
}

impl Lowering {
    /// The name `bench --layers` prints.
    pub(crate) fn name(self) -> &'static str {
        match self {
            Lowering::Pointwise => "pointwise",
            Lowering::Shifted => "shifted",
            Lowering::Im2col => "im2col",
        }
    }
}

/// A convolution's weights packed for its [`Lowering`], with its geometry
/// and banding options.
#[derive(Debug, Clone)]
pub(crate) struct GemmConv {
    /// `Pointwise`/`Im2col`: `[Co, Ci·kh·kw]` (OIHW order);
    /// `Shifted`: `[kh·kw, Co, Ci]`, one contiguous matrix per tap.
    w: Vec<f32>,
    pub(crate) algo: Lowering,
    pub(crate) c_out: usize,
    pub(crate) c_in: usize,
    pub(crate) kh: usize,
    pub(crate) kw: usize,
    pub(crate) stride: usize,
    pub(crate) padding: usize,
    /// [`KernelOptions::band_pixels`].
    band_pixels: usize,
    /// [`KernelOptions::panel_bands`].
    panel_bands: bool,
}

/// OIHW `[Co, Ci, taps]` → the shifted lowering's `[taps, Co, Ci]`, or
/// back with `back`.
fn tap_major(src: &[f32], (c_out, c_in, taps): (usize, usize, usize), back: bool) -> Vec<f32> {
    let mut dst = vec![0f32; src.len()];
    for co in 0..c_out {
        for ci in 0..c_in {
            for t in 0..taps {
                let (oihw, shifted) = ((co * c_in + ci) * taps + t, (t * c_out + co) * c_in + ci);
                let (from, to) = if back {
                    (shifted, oihw)
                } else {
                    (oihw, shifted)
                };
                dst[to] = src[from];
            }
        }
    }
    dst
}

impl GemmConv {
    /// From OIHW weights `[Co, Ci, kh, kw]`.
    pub(crate) fn new(
        oihw: Vec<f32>,
        (c_out, c_in, kh, kw): (usize, usize, usize, usize),
        stride: usize,
        padding: usize,
        opts: &KernelOptions,
    ) -> Self {
        let algo = if kh == 1 && kw == 1 && padding == 0 {
            Lowering::Pointwise
        } else if stride == 1 {
            Lowering::Shifted
        } else {
            Lowering::Im2col
        };
        let w = match algo {
            Lowering::Shifted => tap_major(&oihw, (c_out, c_in, kh * kw), false),
            _ => oihw,
        };
        Self {
            w,
            algo,
            c_out,
            c_in,
            kh,
            kw,
            stride,
            padding,
            band_pixels: opts.band_pixels,
            panel_bands: opts.panel_bands,
        }
    }

    /// The weights back in OIHW order `[Co, Ci, kh, kw]`, bit for bit (the
    /// conv keeps no other copy).
    pub(crate) fn oihw(&self) -> Vec<f32> {
        match self.algo {
            Lowering::Shifted => {
                tap_major(&self.w, (self.c_out, self.c_in, self.kh * self.kw), true)
            }
            _ => self.w.clone(),
        }
    }

    /// Whether [`Self::run_image`] can accumulate onto its output: the
    /// lowerings that end in one GEMM per band plus a separate epilogue.
    pub(crate) fn accumulates(&self) -> bool {
        matches!(self.algo, Lowering::Pointwise | Lowering::Im2col)
    }

    /// Whether this conv runs as [`Self::pointwise`] bands: 1x1, stride 1,
    /// no padding.
    pub(crate) fn banded_pointwise(&self) -> bool {
        self.algo == Lowering::Pointwise && self.stride == 1
    }

    /// One image: `x` is `[Ci, H, W]`, `out` is `[Co, Ho, Wo]` (possibly
    /// uninitialised: every element is written), or with `accumulate` the
    /// initialised values the convolution is added to (only for the
    /// lowerings [`Self::accumulates`] names).
    ///
    /// Large outputs are cut into bands of whole output rows processed in
    /// parallel, one GEMM (or one per tap) per band on one core, so the band's
    /// operand panel and output stay in L2 for the epilogue. Small outputs run
    /// as one band split by output channel over the threads.
    ///
    /// # Safety
    /// `out` must hold `Co·Ho·Wo` elements (initialised with `accumulate`)
    /// that nobody else reads or writes meanwhile, and not alias `x` or the
    /// residual; `epi.n` is `Ho·Wo`.
    pub(crate) unsafe fn run_image(
        &self,
        x: &[f32],
        (h, w): (usize, usize),
        out: SendPtr,
        (ho, wo): (usize, usize),
        epi: &Epilogue,
        accumulate: bool,
    ) {
        let n = ho * wo;
        if n == 0 || self.c_out == 0 {
            return;
        }
        debug_assert!(!accumulate || (self.accumulates() && epi.residual.is_none()));
        debug_assert_eq!(epi.n, n);
        let threads = rayon::current_num_threads().max(1);
        let bands = band_count(ho, wo, threads, self.band_pixels());
        let img = Image { x, h, w, ho, wo };
        let dst = out;
        // SAFETY (both calls): the caller's promise for `out`; the bands
        // are disjoint rows of it.
        let run = |xp: Option<&[f32]>| match bands {
            None => unsafe { self.run_band(&img, xp, dst, (0, ho), epi, true, accumulate) },
            Some(bands) => {
                (0..bands).into_par_iter().for_each(|b| {
                    let (y0, y1) = band(b, bands, ho);
                    // SAFETY: as above; band `b` owns rows y0..y1.
                    unsafe { self.run_band(&img, xp, dst, (y0, y1), epi, false, accumulate) }
                });
            }
        };
        if self.algo == Lowering::Shifted {
            let pad = self.padding;
            let (hp, wp) = (h + 2 * pad, w + 2 * pad);
            // The last tap reads `kw - 1` elements past the last channel.
            with_scratch(0, self.c_in * hp * wp + self.kw, |xp| {
                pad_input(x, (h, w), pad, xp, self.c_in);
                run(Some(xp));
            });
        } else {
            run(None);
        }
    }

    /// Output rows `y0..y1` of one image. `dst` is the `[Co × Ho·Wo]` output;
    /// this writes only the band's columns. `xp` is the padded input for
    /// [`Lowering::Shifted`]. `parallel`: spread the work over rayon — the
    /// operand panel is built by all threads, then each computes a slice of
    /// the output channels on its own (one fork-join per layer instead of
    /// one per GEMM call, which matters for the small layers).
    /// `accumulate`: add to the band's values in `dst` (see [`Self::run_image`]).
    ///
    /// # Safety
    /// As [`Self::run_image`], for the band's rows of `dst` (which the
    /// caller owns).
    #[allow(clippy::too_many_arguments)]
    unsafe fn run_band(
        &self,
        img: &Image,
        xp: Option<&[f32]>,
        dst: SendPtr,
        (y0, y1): (usize, usize),
        epi: &Epilogue,
        parallel: bool,
        accumulate: bool,
    ) {
        let (co, ci) = (self.c_out, self.c_in);
        let (n, wo) = (img.ho * img.wo, img.wo);
        let (col0, nb) = (y0 * wo, (y1 - y0) * wo);
        let taps = self.kh * self.kw;
        // Output-channel slices: one per thread when the layer is worth
        // splitting (a fork-join costs ~10-50 µs), multiples of 16 channels.
        let fmas = co * ci * taps * nb;
        let slices = if parallel && fmas >= 8 << 20 {
            rayon::current_num_threads().min(co.div_ceil(16)).max(1)
        } else {
            1
        };
        let step = co.div_ceil(slices).next_multiple_of(16).min(co);
        let ranges: Vec<(usize, usize)> = (0..co)
            .step_by(step)
            .map(|c0| (c0, (c0 + step).min(co)))
            .collect();
        let for_slices = |f: &(dyn Fn(usize, usize) + Sync)| {
            if ranges.len() > 1 {
                ranges.par_iter().for_each(|&(c0, c1)| f(c0, c1));
            } else {
                ranges.iter().for_each(|&(c0, c1)| f(c0, c1));
            }
        };
        // SAFETY (all GEMMs below): `dst` is [co × n] with row stride n; a
        // call writes rows c0..c1 of the band's columns col0..col0+nb only;
        // bands and channel slices are disjoint.
        let out = |c0: usize| unsafe { dst.get().add(c0 * n + col0) };
        match self.algo {
            Lowering::Pointwise if self.stride == 1 => {
                let xb = SendPtr(img.x.as_ptr() as *mut f32);
                // SAFETY: see above; `x` is only read.
                for_slices(&|c0, c1| unsafe {
                    self.pointwise(xb, (col0, nb), c0..c1, dst, epi, accumulate)
                });
            }
            Lowering::Pointwise | Lowering::Im2col => {
                let k = ci * taps;
                with_scratch(1, k * nb, |panel| {
                    self.im2col(img, panel, y0, y1, parallel);
                    let pb = SendPtr(panel.as_mut_ptr());
                    for_slices(&|c0, c1| {
                        // SAFETY: see above; the panel holds `k × nb` values.
                        unsafe {
                            sgemm(
                                c1 - c0,
                                nb,
                                k,
                                out(c0),
                                n,
                                accumulate,
                                self.w.as_ptr().add(c0 * k),
                                k,
                                1,
                                pb.get(),
                                nb,
                            )
                        };
                        // SAFETY: the GEMM just wrote these rows and columns,
                        // which only this slice touches.
                        unsafe { epi.apply(dst, col0, nb, c0..c1) };
                    });
                });
            }
            Lowering::Shifted => {
                let xp = xp.expect("padded input for the shifted GEMM");
                let (hp, wp) = (img.h + 2 * self.padding, img.w + 2 * self.padding);
                let nw = (y1 - y0) * wp; // band output, `wp` columns per row
                with_scratch(1, co * nw, |wide| {
                    let wb = SendPtr(wide.as_mut_ptr());
                    for_slices(&|c0, c1| {
                        for t in 0..taps {
                            let (ky, kx) = (t / self.kw, t % self.kw);
                            let off = (y0 + ky) * wp + kx;
                            // SAFETY: rows of `xp` are `hp·wp` apart; tap `t` reads
                            // `[off, off + nw)` of each, within `xp` (it has `kw`
                            // elements of slack after the last channel); this
                            // slice writes rows c0..c1 of `wide` only.
                            unsafe {
                                sgemm(
                                    c1 - c0,
                                    nw,
                                    ci,
                                    wb.get().add(c0 * nw),
                                    nw,
                                    t > 0,
                                    self.w.as_ptr().add((t * co + c0) * ci),
                                    ci,
                                    1,
                                    xp.as_ptr().add(off),
                                    hp * wp,
                                )
                            };
                        }
                        // SAFETY: rows c0..c1 of `wide` are complete and only this
                        // slice touches them.
                        let w = unsafe {
                            std::slice::from_raw_parts(
                                wb.get().add(c0 * nw) as *const f32,
                                (c1 - c0) * nw,
                            )
                        };
                        // SAFETY: the band's rows of channels c0..c1 are this
                        // slice's alone.
                        unsafe { epi.compact(w, wp, dst, (y0, y1, wo), c0..c1) };
                    });
                });
            }
        }
    }

    /// Output pixels per band ([`band_count`]): [`KernelOptions::band_pixels`]'s 1024,
    /// fewer for lowerings through an operand panel of `K = Ci·kh·kw` rows
    /// where that panel would be large, so it stays in L2: `65536 / K`
    /// pixels (a 256 KB panel), but at least `Co`, so that each band's GEMM
    /// is no narrower than the weights it passes over are tall. In R50 the
    /// strided 3x3 convs of layers 2-3 (K = 1152 and 2304) get bands of
    /// 128 and 256 pixels instead of 4.7 and 11 MB panels (`conv_bench
    /// --band`: 5-9% faster alone), the stem 445 and layer2's strided 1x1
    /// 512; in the network the backbone took 0.981x the time.
    pub(crate) fn band_pixels(&self) -> usize {
        let max = self.band_pixels;
        let panel =
            self.algo == Lowering::Im2col || (self.algo == Lowering::Pointwise && self.stride != 1);
        if !panel || !self.panel_bands {
            return max;
        }
        let k = (self.c_in * self.kh * self.kw).max(1);
        max.min(self.c_out.max(PANEL_FLOATS / k))
    }

    /// Output channels `chans` of columns `col0..col0 + nb` of a stride-1
    /// 1x1 conv, on the calling thread: `dst[c][j] (+)= Σₖ w[c][k]·x[k][j]`,
    /// then the epilogue. `x` is `[Ci × n]`, `dst` `[Co × n]` (`n = epi.n`).
    ///
    /// # Safety
    /// `x` and `dst` must hold those matrices; the caller owns these rows
    /// and columns of `dst`, and nobody writes the columns of `x` meanwhile.
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn pointwise(
        &self,
        x: SendPtr,
        (col0, nb): (usize, usize),
        chans: std::ops::Range<usize>,
        dst: SendPtr,
        epi: &Epilogue,
        accumulate: bool,
    ) {
        let (ci, n, c0) = (self.c_in, epi.n, chans.start);
        // SAFETY: the caller's promise.
        unsafe {
            sgemm(
                chans.len(),
                nb,
                ci,
                dst.get().add(c0 * n + col0),
                n,
                accumulate,
                self.w.as_ptr().add(c0 * ci),
                ci,
                1,
                x.get().add(col0),
                n,
            )
        };
        // SAFETY: the caller owns these rows and columns, just written.
        unsafe { epi.apply(dst, col0, nb, chans) };
    }

    /// The operand panel of output rows `y0..y1`: `panel[(c·kh + ky)·kw + kx][j]`
    /// = `x[c][oy·s + ky − p][ox·s + kx − p]` (0 outside) for output pixel
    /// `j = (oy − y0)·wo + ox`. Every element is written (stale scratch).
    fn im2col(&self, img: &Image, panel: &mut [f32], y0: usize, y1: usize, parallel: bool) {
        let k = (self.kh, self.kw, self.stride, self.padding);
        let nb = (y1 - y0) * img.wo;
        let avx2 = super::cpu::has_avx2();
        let fill = |r: usize, dst: &mut [f32]| {
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU has AVX2.
                return unsafe { im2col_row_avx2(img, k, r, (y0, y1), dst) };
            }
            let _ = avx2;
            im2col_row(img, k, r, (y0, y1), dst)
        };
        if parallel {
            panel
                .par_chunks_mut(nb)
                .enumerate()
                .for_each(|(r, d)| fill(r, d));
        } else {
            panel
                .chunks_mut(nb)
                .enumerate()
                .for_each(|(r, d)| fill(r, d));
        }
    }
}

/// [`im2col_row`] compiled for AVX2.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn im2col_row_avx2(
    img: &Image,
    k: (usize, usize, usize, usize),
    r: usize,
    rows: (usize, usize),
    dst: &mut [f32],
) {
    im2col_row(img, k, r, rows, dst)
}

/// Row `r` of the im2col panel of output rows `rows` (see
/// [`GemmConv::im2col`]) for kernel `(kh, kw, stride, padding)`: every
/// element of `dst`.
#[inline(always)]
fn im2col_row(
    img: &Image,
    (kh, kw, s, pad): (usize, usize, usize, usize),
    r: usize,
    (y0, y1): (usize, usize),
    dst: &mut [f32],
) {
    let (h, w, wo) = (img.h, img.w, img.wo);
    let c = r / (kh * kw);
    let (ky, kx) = ((r / kw) % kh, r % kw);
    let src = &img.x[c * h * w..(c + 1) * h * w];
    let (x_lo, x_hi) = valid_range(wo, w, kx, pad, s);
    for oy in y0..y1 {
        let drow = &mut dst[(oy - y0) * wo..(oy - y0 + 1) * wo];
        let iy = (oy * s + ky) as isize - pad as isize;
        if iy < 0 || iy >= h as isize {
            drow.fill(0.0);
            continue;
        }
        let srow = &src[iy as usize * w..(iy as usize + 1) * w];
        drow[..x_lo].fill(0.0);
        drow[x_hi..].fill(0.0);
        if s == 1 {
            let ix0 = x_lo + kx - pad;
            drow[x_lo..x_hi].copy_from_slice(&srow[ix0..ix0 + (x_hi - x_lo)]);
        } else if s == 2 {
            // Every other element, 8 at a time from 16 (shuffles),
            // then the rest.
            let src = &srow[x_lo * 2 + kx - pad..];
            let d = &mut drow[x_lo..x_hi];
            let full = (d.len() / 8).min(src.len() / 16);
            for b in 0..full {
                let c: &[f32; 16] = src[16 * b..16 * b + 16].try_into().unwrap();
                d[8 * b..8 * b + 8]
                    .copy_from_slice(&std::array::from_fn::<f32, 8, _>(|l| c[2 * l]));
            }
            for (i, e) in d.iter_mut().enumerate().skip(8 * full) {
                *e = src[2 * i];
            }
        } else {
            let base = x_lo * s + kx - pad;
            for (i, d) in drow[x_lo..x_hi].iter_mut().enumerate() {
                *d = srow[base + i * s];
            }
        }
    }
}

/// One input image and the output size.
struct Image<'a> {
    x: &'a [f32],
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
}

/// The operand panel of a band that stays in L2 ([`GemmConv::band_pixels`]): 256 KB.
const PANEL_FLOATS: usize = 65536;

/// How many bands of about `target` output pixels to cut an image into, or
/// `None` to run it as one GEMM split by output channel (`target` 0, or
/// fewer than two bands' worth of pixels: too narrow to split). Band `i`
/// is [`band`]`(i, bands, ho)`.
///
/// No band has fewer than [`MIN_BAND_PIXELS`] pixels. That bound was
/// first the `gemm` crate's small-product path, which [`sgemm`] now makes
/// round like the rest; it stays because such bands are mostly per-call
/// overhead, and because a one-pixel band (of an `h × 1` image) would run
/// the crate's matrix-vector product, which sums in another order.
pub(crate) fn band_count(ho: usize, wo: usize, threads: usize, target: usize) -> Option<usize> {
    let n = ho * wo;
    if target == 0 || n < 2 * target || threads < 2 {
        return None;
    }
    let most = ho / MIN_BAND_PIXELS.div_ceil(wo.max(1));
    let bands = n
        .div_ceil(target)
        .max(2 * threads)
        .next_multiple_of(threads)
        .min(most);
    (bands >= 2).then_some(bands)
}

/// Output rows `y0..y1` of band `i` of `bands` over `ho` rows (their sizes
/// differ by at most one row).
#[inline]
pub(crate) fn band(i: usize, bands: usize, ho: usize) -> (usize, usize) {
    (i * ho / bands, (i + 1) * ho / bands)
}

/// The fewest output pixels of a band ([`band_count`]).
const MIN_BAND_PIXELS: usize = 65;

/// Zero-pads each `h × w` channel of `x` into `(h+2p) × (w+2p)` rows of `xp`
/// (every element is written: the buffer holds stale data).
fn pad_input(x: &[f32], (h, w): (usize, usize), pad: usize, xp: &mut [f32], ci: usize) {
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    let (body, tail) = xp.split_at_mut(ci * hp * wp);
    tail.fill(0.0);
    body.par_chunks_mut(hp * wp)
        .enumerate()
        .for_each(|(c, dst)| {
            let src = &x[c * h * w..(c + 1) * h * w];
            dst[..pad * wp].fill(0.0);
            dst[(pad + h) * wp..].fill(0.0);
            for y in 0..h {
                let drow = &mut dst[(y + pad) * wp..(y + pad + 1) * wp];
                drow[..pad].fill(0.0);
                drow[pad + w..].fill(0.0);
                drow[pad..pad + w].copy_from_slice(&src[y * w..(y + 1) * w]);
            }
        });
}
