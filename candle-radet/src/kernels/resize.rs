//! Nearest-neighbour upsampling for the FPN's top-down path, in one parallel
//! pass (candle's route is two `index_select`s on one thread).

use candle_core::{bail, CpuStorage, CustomOp1, Device, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Source index of each of `out` destinations, as PyTorch's
/// `F.interpolate(mode='nearest', size=…)` computes it:
/// `min(floor(dst · (in/out as f32)), in − 1)`, the scale in f32.
fn nearest_index(out: usize, inp: usize) -> Vec<usize> {
    let scale = inp as f32 / out as f32;
    (0..out)
        .map(|d| (((d as f32) * scale).floor() as usize).min(inp - 1))
        .collect()
}

/// `F.interpolate(x, size=(h, w), mode='nearest')` for `[B, C, H, W]`.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use candle_radet::kernels::upsample_nearest;
///
/// let x = Tensor::new(&[[[[1f32, 2.], [3., 4.]]]], &Device::Cpu)?;
/// let y = upsample_nearest(&x, 3, 4)?;
/// assert_eq!(y.squeeze(0)?.to_vec3::<f32>()?[0], [[1., 1., 2., 2.], [1., 1., 2., 2.], [3., 3., 4., 4.]]);
/// # Ok::<(), candle_core::Error>(())
/// ```
pub fn upsample_nearest(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (_, _, ih, iw) = x.dims4()?;
    if (ih, iw) == (h, w) {
        return Ok(x.clone());
    }
    if ih == 0 || iw == 0 {
        bail!("upsample_nearest: empty {ih}x{iw} input");
    }
    if super::cpu::cpu_f32(x) {
        x.contiguous()?.apply_op1_no_bwd(&Nearest { h, w })
    } else {
        upsample_nearest_candle(x, h, w)
    }
}

/// The same with candle's ops (the reference, and other devices).
pub fn upsample_nearest_candle(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (_, _, ih, iw) = x.dims4()?;
    if (ih, iw) == (h, w) {
        return Ok(x.clone());
    }
    let idx = |out: usize, inp: usize, dev: &Device| {
        let v: Vec<u32> = nearest_index(out, inp)
            .into_iter()
            .map(|i| i as u32)
            .collect();
        Tensor::from_vec(v, out, dev)
    };
    let dev = x.device();
    let x = x.index_select(&idx(h, ih, dev)?, 2)?;
    x.index_select(&idx(w, iw, dev)?, 3)
}

struct Nearest {
    h: usize,
    w: usize,
}

impl CustomOp1 for Nearest {
    fn name(&self) -> &'static str {
        "radet-upsample-nearest"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = super::cpu::contiguous_f32(s, l, "upsample_nearest: input")?;
        let (n, c, ih, iw) = l.shape().dims4()?;
        let (h, w) = (self.h, self.w);
        let (ys, xs) = (nearest_index(h, ih), nearest_index(w, iw));
        let mut out = vec![0f32; n * c * h * w];
        if h * w > 0 {
            out.par_chunks_mut(h * w)
                .zip(x.par_chunks(ih * iw))
                .for_each(|(dst, src)| {
                    for (drow, &sy) in dst.chunks_mut(w).zip(&ys) {
                        let srow = &src[sy * iw..(sy + 1) * iw];
                        for (d, &sx) in drow.iter_mut().zip(&xs) {
                            *d = srow[sx];
                        }
                    }
                });
        }
        Ok((CpuStorage::F32(out), Shape::from((n, c, h, w))))
    }
}
