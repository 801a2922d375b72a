//! Max pooling with PyTorch's implicit −∞ padding, in one parallel pass.
//!
//! The ResNet stem pools a 64×240×320 map: candle's `max_pool2d` has no
//! padding (so the stem padded with two copying `pad_with_zeros` first) and
//! walks every window with bounds-checked indexing on one thread. This takes
//! the column maximum of each window's rows first (one contiguous,
//! vectorised pass over the rows), then the row windows, planes spread over
//! rayon. The stem's 3x3 stride-2 pad-1 window has its own branch-free
//! kernel; on x86-64 with AVX-512 the same code is compiled for it.
//!
//! Every maximum is `if v > m { v } else { m }` taken in window order
//! (rows, then columns) from −∞, so NaNs never win and of equal values
//! (±0) the first one does — exactly what the scalar reference does.

use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// `F.max_pool2d(x, kernel, stride, padding)` (floor mode) for `[B, C, H, W]`.
///
/// Padding acts as −∞, as in PyTorch, so it never wins a window. f32 on a
/// CPU runs a fused kernel; anything else pads with −∞ and calls candle.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use candle_radet::kernels::max_pool2d;
///
/// let x = Tensor::arange(0f32, 16.0, &Device::Cpu)?.reshape((1, 1, 4, 4))?;
/// let y = max_pool2d(&x, 3, 2, 1)?;
/// assert_eq!(y.flatten_all()?.to_vec1::<f32>()?, [5.0, 7.0, 13.0, 15.0]);
/// # Ok::<(), candle_core::Error>(())
/// ```
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if kernel == 0 || stride == 0 || 2 * padding > kernel {
        bail!("max_pool2d: kernel {kernel}, stride {stride}, padding {padding} (padding must be at most half the kernel)");
    }
    if h == 0 || w == 0 {
        bail!("max_pool2d: empty {h}x{w} input");
    }
    if h + 2 * padding < kernel || w + 2 * padding < kernel {
        bail!("max_pool2d: input {h}x{w} with padding {padding} is smaller than the {kernel}x{kernel} window");
    }
    if super::cpu::cpu_f32(x) {
        x.contiguous()?.apply_op1_no_bwd(&MaxPool {
            k: kernel,
            s: stride,
            p: padding,
        })
    } else {
        max_pool2d_candle(x, kernel, stride, padding)
    }
}

/// The same with candle's ops: pad with −∞, then `max_pool2d_with_stride`.
pub fn max_pool2d_candle(
    x: &Tensor,
    kernel: usize,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let x = if padding > 0 {
        let (b, c, h, w) = x.dims4()?;
        let ninf = |shape: (usize, usize, usize, usize)| {
            Tensor::full(f32::NEG_INFINITY, shape, x.device())?.to_dtype(x.dtype())
        };
        let side = ninf((b, c, h, padding))?;
        let x = Tensor::cat(&[&side, x, &side], 3)?;
        let top = ninf((b, c, padding, w + 2 * padding))?;
        Tensor::cat(&[&top, &x, &top], 2)?
    } else {
        x.clone()
    };
    x.max_pool2d_with_stride(kernel, stride)
}

struct MaxPool {
    k: usize,
    s: usize,
    p: usize,
}

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "radet-max-pool2d"
    }

    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = super::cpu::contiguous_f32(st, l, "max_pool2d: input")?;
        let (b, c, h, w) = l.shape().dims4()?;
        let (k, s, p) = (self.k, self.s, self.p);
        let ho = (h + 2 * p - k) / s + 1;
        let wo = (w + 2 * p - k) / s + 1;
        let mut out = vec![0f32; b * c * ho * wo];
        if !out.is_empty() {
            out.par_chunks_mut(ho * wo)
                .zip(x.par_chunks(h * w))
                .for_each_init(
                    || vec![f32::NEG_INFINITY; w],
                    |col, (o, src)| pool_plane(src, (h, w), o, (ho, wo), (k, s, p), col),
                );
        }
        Ok((CpuStorage::F32(out), Shape::from((b, c, ho, wo))))
    }
}

/// One plane, with the best instruction set available.
fn pool_plane(
    src: &[f32],
    hw: (usize, usize),
    out: &mut [f32],
    howo: (usize, usize),
    ksp: (usize, usize, usize),
    col: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::OnceLock;
        static AVX512: OnceLock<bool> = OnceLock::new();
        if *AVX512.get_or_init(|| is_x86_feature_detected!("avx512f")) {
            // SAFETY: the CPU supports AVX-512F (checked just above).
            unsafe { pool_plane_avx512(src, hw, out, howo, ksp, col) };
            return;
        }
    }
    pool_plane_impl(src, hw, out, howo, ksp, col)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn pool_plane_avx512(
    src: &[f32],
    hw: (usize, usize),
    out: &mut [f32],
    howo: (usize, usize),
    ksp: (usize, usize, usize),
    col: &mut [f32],
) {
    pool_plane_impl(src, hw, out, howo, ksp, col)
}

/// The maximum as the reference takes it: `v` wins only if strictly greater
/// (so a NaN `v` never wins, and `m` is kept on ties such as ±0). This is
/// x86's `maxps(v, m)`, so loops over it vectorise.
#[inline(always)]
fn mx(v: f32, m: f32) -> f32 {
    if v > m {
        v
    } else {
        m
    }
}

#[inline(always)]
fn pool_plane_impl(
    src: &[f32],
    (h, w): (usize, usize),
    out: &mut [f32],
    (ho, wo): (usize, usize),
    (k, s, p): (usize, usize, usize),
    col: &mut [f32],
) {
    let (src, out, col) = (&src[..h * w], &mut out[..ho * wo], &mut col[..w]);
    if (k, s, p) == (3, 2, 1) {
        pool_3x3_s2_p1(src, (h, w), out, (ho, wo), col)
    } else {
        pool_generic(src, (h, w), out, (ho, wo), (k, s, p), col)
    }
}

/// `col = max(row, col)` elementwise.
#[inline(always)]
fn fold_row(col: &mut [f32], row: &[f32]) {
    for (m, &v) in col.iter_mut().zip(row) {
        *m = mx(v, *m);
    }
}

/// Any window: the rows' column maximum, then each output's columns.
#[inline(always)]
fn pool_generic(
    src: &[f32],
    (h, w): (usize, usize),
    out: &mut [f32],
    (_, wo): (usize, usize),
    (k, s, p): (usize, usize, usize),
    col: &mut [f32],
) {
    for (oy, orow) in out.chunks_exact_mut(wo).enumerate() {
        let y0 = (oy * s).saturating_sub(p);
        let y1 = (oy * s + k - p).min(h);
        col.fill(f32::NEG_INFINITY);
        for row in src[y0 * w..y1 * w].chunks_exact(w) {
            fold_row(col, row);
        }
        for (ox, o) in orow.iter_mut().enumerate() {
            let x0 = (ox * s).saturating_sub(p);
            let x1 = (ox * s + k - p).min(w);
            // `col` holds no NaN, so starting from its first element is
            // the same as starting from −∞.
            let win = &col[x0..x1];
            *o = win[1..].iter().fold(win[0], |m, &v| mx(v, m));
        }
    }
}

/// The stem's 3x3 stride-2 pad-1 window, branch-free in the interior.
///
/// Output row `oy` reads input rows `2oy−1, 2oy, 2oy+1` (those inside the
/// plane); output column `ox` reads columns `2ox−1, 2ox, 2ox+1` of their
/// column maximum likewise.
#[inline(always)]
fn pool_3x3_s2_p1(
    src: &[f32],
    (h, w): (usize, usize),
    out: &mut [f32],
    (_, wo): (usize, usize),
    col: &mut [f32],
) {
    let ninf = f32::NEG_INFINITY;
    let row = |y: usize| &src[y * w..(y + 1) * w];
    // Columns 2ox+1 < w for ox in 1..full; the last output of an odd width
    // (w >= 3) lacks its right column.
    let full = w / 2;
    for (oy, orow) in out.chunks_exact_mut(wo).enumerate() {
        // Rows y0..y1, y0 = max(2oy−1, 0), y1 = min(2oy+2, h): 1 to 3 rows.
        let y0 = (2 * oy).saturating_sub(1);
        let y1 = (2 * oy + 2).min(h);
        match y1 - y0 {
            3 => {
                let (a, b, c) = (row(y0), row(y0 + 1), row(y0 + 2));
                for (((m, &a), &b), &c) in col.iter_mut().zip(a).zip(b).zip(c) {
                    *m = mx(c, mx(b, mx(a, ninf)));
                }
            }
            2 => {
                let (a, b) = (row(y0), row(y0 + 1));
                for ((m, &a), &b) in col.iter_mut().zip(a).zip(b) {
                    *m = mx(b, mx(a, ninf));
                }
            }
            _ => {
                for (m, &a) in col.iter_mut().zip(row(y0)) {
                    *m = mx(a, ninf);
                }
            }
        }
        // ox = 0: columns 0 and 1 (if any).
        orow[0] = if w >= 2 { mx(col[1], col[0]) } else { col[0] };
        // 1 <= ox < full: columns 2ox−1, 2ox, 2ox+1, i.e. the pairs of
        // col[1..] and the first element of the next pair.
        if full >= 2 {
            let pairs = col[1..].chunks_exact(2);
            let nexts = col[3..].iter().step_by(2);
            for ((o, pr), &c) in orow[1..full].iter_mut().zip(pairs).zip(nexts) {
                *o = mx(c, mx(pr[1], pr[0]));
            }
        }
        // An odd width's last output (ox = (w−1)/2 >= 1): columns w−2, w−1.
        if w >= 3 && w % 2 == 1 {
            orow[wo - 1] = mx(col[w - 1], col[w - 2]);
        }
    }
}

/// The previous kernel, kept as the bit-exact reference for the tests.
#[cfg(test)]
/// One plane: the window rows' column maximum, then the row windows.
fn pool_plane_reference(
    src: &[f32],
    (h, w): (usize, usize),
    out: &mut [f32],
    (ho, wo): (usize, usize),
    (k, s, p): (usize, usize, usize),
) {
    let mut col = vec![f32::NEG_INFINITY; w];
    for oy in 0..ho {
        let y0 = (oy * s).saturating_sub(p);
        let y1 = (oy * s + k - p).min(h);
        col.fill(f32::NEG_INFINITY);
        for y in y0..y1 {
            for (m, &v) in col.iter_mut().zip(&src[y * w..(y + 1) * w]) {
                if v > *m {
                    *m = v;
                }
            }
        }
        let orow = &mut out[oy * wo..(oy + 1) * wo];
        for (ox, o) in orow.iter_mut().enumerate() {
            let x0 = (ox * s).saturating_sub(p);
            let x1 = (ox * s + k - p).min(w);
            *o = col[x0..x1]
                .iter()
                .fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Inputs with ties of ±0, −∞, NaNs and repeated values mixed in.
    fn awkward(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = crate::visibility::Rng::new(seed);
        (0..n)
            .map(|_| {
                let r = (rng.next_u64() >> 32) as u32;
                match r % 16 {
                    0 => 0.0,
                    1 => -0.0,
                    2 => f32::NEG_INFINITY,
                    3 => f32::NAN,
                    4 => 1.0,
                    5 => -1.0,
                    _ => (r as f32 / u32::MAX as f32) * 8.0 - 6.0,
                }
            })
            .collect()
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    const SIZES: &[(usize, usize)] = &[
        (1, 1),
        (1, 2),
        (2, 1),
        (1, 9),
        (9, 1),
        (2, 2),
        (3, 3),
        (4, 5),
        (5, 4),
        (7, 13),
        (13, 7),
        (16, 33),
        (33, 16),
        (31, 47),
        (240, 320),
    ];

    #[test]
    fn kernel_is_bit_exact_with_the_reference_kernel() {
        for &(k, s, p) in &[
            (3, 2, 1),
            (3, 1, 1),
            (2, 2, 0),
            (3, 2, 0),
            (2, 1, 1),
            (1, 1, 0),
        ] {
            for (i, &(h, w)) in SIZES.iter().enumerate() {
                if h + 2 * p < k || w + 2 * p < k {
                    continue;
                }
                let ho = (h + 2 * p - k) / s + 1;
                let wo = (w + 2 * p - k) / s + 1;
                let src = awkward(h * w, i as u64 * 31 + k as u64);
                let mut want = vec![0f32; ho * wo];
                pool_plane_reference(&src, (h, w), &mut want, (ho, wo), (k, s, p));
                // A dirty column buffer and output: every value must be written.
                let mut col = vec![7.0f32; w];
                let mut got = vec![f32::NAN; ho * wo];
                pool_plane(&src, (h, w), &mut got, (ho, wo), (k, s, p), &mut col);
                assert_eq!(bits(&got), bits(&want), "{h}x{w} k{k} s{s} p{p}");
                let mut got = vec![f32::NAN; ho * wo];
                pool_plane_impl(&src, (h, w), &mut got, (ho, wo), (k, s, p), &mut col);
                assert_eq!(bits(&got), bits(&want), "portable {h}x{w} k{k} s{s} p{p}");
            }
        }
    }

    #[test]
    fn op_is_bit_exact_with_candle() -> Result<()> {
        let dev = Device::Cpu;
        for (i, &(h, w)) in SIZES.iter().enumerate() {
            for &(b, c) in &[(1, 1), (2, 3)] {
                // No NaNs and no −0 here: candle scans a window in another
                // order, so which of +0 and −0 wins a tie differs (for the
                // reference kernel too). Equal values and −∞ stay.
                let v: Vec<f32> = awkward(b * c * h * w, i as u64 + 99)
                    .into_iter()
                    .map(|x| if x.is_nan() || x == 0.0 { 0.0 } else { x })
                    .collect();
                let x = Tensor::from_vec(v, (b, c, h, w), &dev)?;
                let ours = max_pool2d(&x, 3, 2, 1)?;
                let want = max_pool2d_candle(&x, 3, 2, 1)?;
                assert_eq!(ours.dims(), want.dims());
                let (o, wv) = (
                    ours.flatten_all()?.to_vec1::<f32>()?,
                    want.flatten_all()?.to_vec1::<f32>()?,
                );
                assert_eq!(bits(&o), bits(&wv), "{b}x{c}x{h}x{w}");
            }
        }
        Ok(())
    }
}
