//! The FPN's top-down sum for training, `a + nearest(b)` as one op
//! ([`add_upsampled`]): as two `index_select`s and an add, candle's
//! autograd zeroed and accumulated three tensors of the larger level's
//! size for it, and scattered the upsampled gradient back with an
//! `index_add` on another zeroed one.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

/// PyTorch 'nearest': output index `d` of `out` reads `⌊d · inp / out⌋`.
fn src_index(out: usize, inp: usize) -> Vec<usize> {
    (0..out)
        .map(|d| ((d * inp) / out).min(inp.saturating_sub(1)))
        .collect()
}

/// `a + nearest(b)` for `a` `[N, C, H, W]` and `b` `[N, C, h, w]` (PyTorch's
/// `F.interpolate(b, size=(H, W), mode="nearest")`), in one pass each way
/// for f32 on the CPU; candle's ops otherwise.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let a = Tensor::zeros((1, 1, 2, 4), candle_core::DType::F32, &Device::Cpu)?;
/// let b = Tensor::new(&[[[[1f32, 2.]]]], &Device::Cpu)?;
/// let y = candle_radet::kernels::add_upsampled(&a, &b)?;
/// assert_eq!(y.flatten_all()?.to_vec1::<f32>()?, [1., 1., 2., 2., 1., 1., 2., 2.]);
/// # Ok::<(), candle_core::Error>(())
/// ```
pub fn add_upsampled(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let (n, c, h, w) = a.dims4()?;
    let (bn, bc, bh, bw) = b.dims4()?;
    if (bn, bc) != (n, c) || bh == 0 || bw == 0 {
        candle_core::bail!("add_upsampled: {:?} onto {:?}", b.shape(), a.shape());
    }
    let fused = [a, b]
        .iter()
        .all(|t| t.dtype() == DType::F32 && t.device().is_cpu());
    if !fused {
        let idx = |out: usize, inp: usize| {
            let v: Vec<u32> = src_index(out, inp).iter().map(|&i| i as u32).collect();
            Tensor::from_vec(v, out, a.device())
        };
        let up = b
            .index_select(&idx(h, bh)?, 2)?
            .index_select(&idx(w, bw)?, 3)?;
        return a + up;
    }
    a.contiguous()?.apply_op2(&b.contiguous()?, AddUpsampled)
}

struct AddUpsampled;

fn f32s<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    super::cpu::contiguous_f32(s, l, &format!("add_upsampled: the {what}"))
}

impl CustomOp2 for AddUpsampled {
    fn name(&self) -> &'static str {
        "radet-train-add-upsampled"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (_, _, h, w) = l1.shape().dims4()?;
        let (_, _, bh, bw) = l2.shape().dims4()?;
        let (a, b) = (f32s(s1, l1, "sum")?, f32s(s2, l2, "upsampled")?);
        let (ys, xs) = (src_index(h, bh), src_index(w, bw));
        let mut y = a.to_vec();
        if h * w > 0 {
            y.par_chunks_mut(h * w)
                .zip(b.par_chunks(bh * bw))
                .for_each(|(out, src)| {
                    for (row, &sy) in out.chunks_exact_mut(w).zip(&ys) {
                        let s = &src[sy * bw..(sy + 1) * bw];
                        for (o, &sx) in row.iter_mut().zip(&xs) {
                            *o += s[sx];
                        }
                    }
                });
        }
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (_, _, h, w) = a.dims4()?;
        let (_, _, bh, bw) = b.dims4()?;
        let g = dy.contiguous()?;
        let db = if b.track_op() {
            let (ys, xs) = (src_index(h, bh), src_index(w, bw));
            let (st, l) = g.storage_and_layout();
            let candle_core::Storage::Cpu(st) = &*st else {
                candle_core::bail!("add_upsampled: the gradient must be on the CPU");
            };
            let d = f32s(st, l, "gradient")?;
            let mut db = vec![0f32; b.elem_count()];
            if h * w > 0 {
                // Each source sums its copies in scan order.
                db.par_chunks_mut(bh * bw)
                    .zip(d.par_chunks(h * w))
                    .for_each(|(out, grad)| {
                        for (row, &sy) in grad.chunks_exact(w).zip(&ys) {
                            let o = &mut out[sy * bw..(sy + 1) * bw];
                            for (&v, &sx) in row.iter().zip(&xs) {
                                o[sx] += v;
                            }
                        }
                    });
            }
            Some(Tensor::from_vec(db, b.shape(), b.device())?)
        } else {
            None
        };
        Ok((a.track_op().then_some(g), db))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Against the composed `index_select`s and add, in f64 (the fallback)
    /// and f32 (the op), on integer and non-integer factors.
    #[test]
    fn matches_index_select_and_add() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        for &((h, w), (bh, bw)) in &[
            ((8, 10), (4, 5)),
            ((7, 5), (3, 2)),
            ((6, 6), (6, 6)),
            ((5, 3), (1, 1)),
        ] {
            let av = crate::train::uniform(2 * 3 * h * w, 1);
            let bv = crate::train::uniform(2 * 3 * bh * bw, 2);
            let rv = crate::train::uniform(2 * 3 * h * w, 3);
            let run = |dt: DType| -> candle_core::Result<Vec<Vec<f64>>> {
                let v = |d: &[f32], s: (usize, usize, usize, usize)| {
                    Var::from_tensor(&Tensor::from_slice(d, s, &dev)?.to_dtype(dt)?)
                };
                let a = v(&av, (2, 3, h, w))?;
                let b = v(&bv, (2, 3, bh, bw))?;
                let y = add_upsampled(a.as_tensor(), b.as_tensor())?;
                let r = Tensor::from_slice(&rv, (2, 3, h, w), &dev)?.to_dtype(dt)?;
                let g = (&y * &r)?.sum_all()?.backward()?;
                let f = |t: &Tensor| t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>();
                Ok(vec![
                    f(&y)?,
                    f(g.get(a.as_tensor()).unwrap())?,
                    f(g.get(b.as_tensor()).unwrap())?,
                ])
            };
            let (want, got) = (run(DType::F64)?, run(DType::F32)?);
            for (i, (w_, g_)) in want.iter().zip(&got).enumerate() {
                assert_eq!(w_.len(), g_.len());
                for (p, q) in w_.iter().zip(g_) {
                    assert!(
                        (p - q).abs() < 1e-5,
                        "{h}x{w} from {bh}x{bw}, output {i}: {p} vs {q}"
                    );
                }
            }
        }
        Ok(())
    }
}
