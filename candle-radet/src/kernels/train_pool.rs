//! The stem's 3x3 stride-2 max pool (padding 1) for training: the forward
//! records where each maximum was, and the backward routes each output's
//! gradient there (to the first maximum of its window, as PyTorch does).

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

/// Max-pool 3x3, stride 2, padding 1 (the ResNet stem), with a backward
/// that routes each output's gradient to its first maximum (PyTorch's).
pub fn max_pool_3x3_s2(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(MaxPool3x3S2::default())
}

/// The op, holding where each output's maximum was (per plane) from its
/// forward for its backward.
#[derive(Default)]
struct MaxPool3x3S2 {
    argmax: std::sync::OnceLock<Vec<u32>>,
}

pub(super) fn pool_dims(h: usize, w: usize) -> (usize, usize) {
    ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1)
}

/// For every output of one `h × w` plane, the index in the plane of its
/// maximum (the first; a NaN wins, as in PyTorch) into `at`, and the
/// maximum into `top`.
#[inline(always)]
fn pool_argmax<T: PartialOrd + Copy + Default>(
    x: &[T],
    h: usize,
    w: usize,
    at: &mut [u32],
    top: &mut [T],
) {
    let (oh, ow) = pool_dims(h, w);
    debug_assert_eq!((at.len(), top.len()), (oh * ow, oh * ow));
    // The window of output o covers inputs 2o-1 ..= 2o+1, clipped.
    let span = |o: usize, n: usize| ((2 * o).saturating_sub(1), (2 * o + 1).min(n - 1));
    // Outputs 1..inner have whole windows across (2o + 1 < w).
    let inner = (w / 2).min(ow).max(1);
    // Row r of the window split by column parity: even[r][j] = x(2j),
    // odd[r][j] = x(2j + 1), so that output o reads odd[o-1], even[o],
    // odd[o] of each row: contiguous, in lanes.
    let half = w / 2;
    let mut even = vec![T::default(); 3 * half];
    let mut odd = vec![T::default(); 3 * half];
    for oy in 0..oh {
        let (y0, y1) = span(oy, h);
        let row_at = &mut at[oy * ow..(oy + 1) * ow];
        let row_top = &mut top[oy * ow..(oy + 1) * ow];
        let clipped = |ox: usize, at: &mut u32, top: &mut T| {
            let (x0, x1) = span(ox, w);
            let mut best = y0 * w + x0;
            let mut t = x[best];
            for y in y0..=y1 {
                let row = &x[y * w + x0..=y * w + x1];
                for (k, &v) in row.iter().enumerate() {
                    #[allow(clippy::eq_op)]
                    let take = (v > t) | (v != v);
                    best = [best, y * w + x0 + k][take as usize];
                    t = [t, v][take as usize];
                }
            }
            (*at, *top) = (best as u32, t);
        };
        if y1 - y0 < 2 || inner < 2 {
            for ox in 0..ow {
                clipped(ox, &mut row_at[ox], &mut row_top[ox]);
            }
            continue;
        }
        for r in 0..3 {
            let src = &x[(y0 + r) * w..(y0 + r) * w + 2 * half];
            for (j, pair) in src.chunks_exact(2).enumerate() {
                even[r * half + j] = pair[0];
                odd[r * half + j] = pair[1];
            }
        }
        for ox in (0..1).chain(inner..ow) {
            clipped(ox, &mut row_at[ox], &mut row_top[ox]);
        }
        // The whole windows, in scan order (row by row, left to right);
        // `k` counts the candidates, whose offsets from the window's
        // corner are (k / 3)·w + k % 3.
        let base = y0 * w;
        for ox in 1..inner {
            let c: [T; 9] = std::array::from_fn(|k| {
                let r = (k / 3) * half;
                match k % 3 {
                    0 => odd[r + ox - 1],
                    1 => even[r + ox],
                    _ => odd[r + ox],
                }
            });
            let (mut bi, mut t) = (0u32, c[0]);
            for (k, &v) in c.iter().enumerate().skip(1) {
                #[allow(clippy::eq_op)]
                let take = (v > t) | (v != v);
                bi = if take { k as u32 } else { bi };
                t = if take { v } else { t };
            }
            let corner = (base + 2 * ox - 1) as u32;
            row_at[ox] = corner + (bi / 3) * w as u32 + bi % 3;
            row_top[ox] = t;
        }
    }
}

/// [`pool_argmax`] compiled for AVX2.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn pool_argmax_avx2<T: PartialOrd + Copy + Default>(
    x: &[T],
    h: usize,
    w: usize,
    at: &mut [u32],
    top: &mut [T],
) {
    pool_argmax(x, h, w, at, top)
}

/// The pooled planes of `x` (`planes × h × w`) and where each maximum was
/// in its plane, in parallel over planes.
pub(super) fn pool_forward<T: PartialOrd + Copy + Send + Sync + Default>(
    x: &[T],
    h: usize,
    w: usize,
) -> (Vec<T>, Vec<u32>) {
    let (oh, ow) = pool_dims(h, w);
    let planes = x.len() / (h * w).max(1);
    let mut y = vec![T::default(); planes * oh * ow];
    let mut at = vec![0u32; planes * oh * ow];
    if oh * ow > 0 {
        let avx2 = crate::kernels::cpu::has_avx2();
        y.par_chunks_mut(oh * ow)
            .zip(at.par_chunks_mut(oh * ow))
            .zip(x.par_chunks(h * w))
            .for_each(|((out, at), plane)| {
                match avx2 {
                    // SAFETY: the CPU has AVX2.
                    #[cfg(target_arch = "x86_64")]
                    true => unsafe { pool_argmax_avx2(plane, h, w, at, out) },
                    _ => pool_argmax(plane, h, w, at, out),
                }
            });
    }
    (y, at)
}

/// Each output's gradient routed to its maximum (`at`, from the forward),
/// in parallel over planes; outputs `o` with `keep(o)` false pass none.
pub(super) fn pool_backward<G>(
    at: &[u32],
    g: &[G],
    (h, w): (usize, usize),
    keep: impl Fn(usize) -> bool + Sync,
) -> Vec<G>
where
    G: Copy + Default + Send + Sync + std::ops::AddAssign,
{
    let (oh, ow) = pool_dims(h, w);
    let per = oh * ow;
    let mut gi = vec![G::default(); g.len() / per.max(1) * h * w];
    if per > 0 {
        gi.par_chunks_mut(h * w)
            .zip(at.par_chunks(per).zip(g.par_chunks(per)))
            .enumerate()
            .for_each(|(p, (out, (at, go)))| {
                for (k, (&i, &v)) in at.iter().zip(go).enumerate() {
                    if keep(p * per + k) {
                        out[i as usize] += v;
                    }
                }
            });
    }
    gi
}

impl CustomOp1 for MaxPool3x3S2 {
    fn name(&self) -> &'static str {
        "radet-train-maxpool-3x3-s2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = l.shape().dims4()?;
        let (oh, ow) = pool_dims(h, w);
        let shape = Shape::from((n, c, oh, ow));
        let (y, at) = match s {
            CpuStorage::F32(v) => {
                let (y, at) = pool_forward(contiguous(v, l)?, h, w);
                (CpuStorage::F32(y), at)
            }
            CpuStorage::F64(v) => {
                let (y, at) = pool_forward(contiguous(v, l)?, h, w);
                (CpuStorage::F64(y), at)
            }
            _ => candle_core::bail!("max_pool_3x3_s2: f32 or f64 input"),
        };
        // A repeated forward of the same op (not done by candle) keeps the first.
        let _ = self.argmax.set(at);
        Ok((y, shape))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let (_, _, h, w) = arg.dims4()?;
        let at = self.argmax.get().ok_or_else(|| {
            candle_core::Error::Msg("max_pool_3x3_s2: backward before forward".into())
        })?;
        let gi = match arg.dtype() {
            DType::F32 => {
                let g: Vec<f32> = grad_res.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
                Tensor::from_vec(
                    pool_backward(at, &g, (h, w), |_| true),
                    arg.shape(),
                    arg.device(),
                )?
            }
            _ => {
                let g: Vec<f64> = grad_res.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
                Tensor::from_vec(
                    pool_backward(at, &g, (h, w), |_| true),
                    arg.shape(),
                    arg.device(),
                )?
                .to_dtype(arg.dtype())?
            }
        };
        Ok(Some(gi))
    }
}

fn contiguous<'a, T: Copy>(v: &'a [T], l: &Layout) -> candle_core::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("max_pool_3x3_s2: non-contiguous input"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The window's first maximum, and of several NaNs the last, as
    /// PyTorch's loop picks them (`val > max || isnan(val)` in scan order),
    /// on small integers (many ties) with NaNs, odd and even sizes, 1xN.
    #[test]
    fn pool_argmax_picks_as_pytorch() {
        for (h, w) in [
            (5, 8),
            (7, 7),
            (1, 6),
            (6, 1),
            (2, 2),
            (9, 4),
            (3, 3),
            (13, 37),
            (20, 40),
        ] {
            let x: Vec<f32> = (0..h * w)
                .map(|i| match (i * 7919) % 23 {
                    0 | 1 => f32::NAN,
                    r => (r % 4) as f32,
                })
                .collect();
            let (oh, ow) = pool_dims(h, w);
            let mut want = Vec::new();
            for oy in 0..oh {
                for ox in 0..ow {
                    let (mut best, mut top) = (None::<usize>, f32::NEG_INFINITY);
                    for y in (2 * oy).saturating_sub(1)..=(2 * oy + 1).min(h - 1) {
                        for xx in (2 * ox).saturating_sub(1)..=(2 * ox + 1).min(w - 1) {
                            let v = x[y * w + xx];
                            if best.is_none() || v > top || v.is_nan() {
                                (best, top) = (Some(y * w + xx), v);
                            }
                        }
                    }
                    want.push(best.unwrap() as u32);
                }
            }
            let mut got = vec![0u32; oh * ow];
            let mut top = vec![0f32; oh * ow];
            pool_argmax(&x, h, w, &mut got, &mut top);
            assert_eq!(got, want, "{h}x{w}");
            // The AVX2 build and the forward's recorded maxima agree.
            let (y, at) = pool_forward(&x, h, w);
            assert_eq!(at, want, "{h}x{w}");
            let picked: Vec<f32> = want.iter().map(|&i| x[i as usize]).collect();
            assert_eq!(
                y.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                picked.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
        }
    }
}
