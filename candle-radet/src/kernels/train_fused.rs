//! A training convolution with the norm (+ ReLU, + the stem's max pool)
//! that follows it, as one candle op ([`conv_norm_act`]).
//!
//! Candle's autograd gives every tensor of the graph that receives a
//! gradient a zeroed buffer of its size and adds the gradient to it, so a
//! conv → norm → pool chain pays an allocation, a zeroing pass and an add
//! for the conv's output and for the norm's, even though each has one
//! consumer. For the stem (8 × 32 × 160 × 160 floats, 26 MB each at
//! 320x320) that was about 20 ms per tensor per step. In one op, the
//! intermediates are the op's own buffers, and the pooled op keeps no
//! normalised output at all (the ReLU's mask is read off the pooled
//! values: the maximum of a window is the value at the position its
//! gradient goes to).

use std::sync::{Arc, OnceLock};

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor};

use super::train_conv::{self, Geom};
use super::train_norm::{with_f32, Kind, NormAct};
use super::train_pool::{pool_backward, pool_dims, pool_forward};
use super::{Norm, NormOutput};

/// One conv → norm layer of [`conv_norm_act`].
#[derive(Clone, Copy, Debug)]
pub struct ConvNorm<'a> {
    /// The conv's stride and zero padding (square kernel, no bias).
    pub stride: usize,
    pub pad: usize,
    /// The normalisation of the conv's output.
    pub norm: Norm<'a>,
    pub eps: f64,
    /// ReLU after the norm.
    pub relu: bool,
    /// Then the 3x3 stride-2 max pool with padding 1 (the ResNet stem).
    pub pool: bool,
}

/// `pool?(relu?(norm(conv(x, w))))` with `γ`, `β` for the norm, and the
/// norm's statistics (batch or group statistics as computed, frozen ones
/// as given). The same values and gradients as
/// [`super::conv2d_train`] → [`super::norm_act`] → [`super::max_pool_3x3_s2`],
/// as one op for f32 CPU tensors (those ops composed otherwise).
///
/// ```
/// use candle_core::{Device, Tensor, Var};
/// use candle_radet::kernels::{conv_norm_act, ConvNorm, Norm};
/// let dev = Device::Cpu;
/// let x = Var::new(&[[[[1f32, 2.], [3., 4.]]]], &dev)?;
/// let w = Tensor::new(&[[[[2f32]]]], &dev)?;
/// let (g, b) = (Tensor::new(&[1f32], &dev)?, Tensor::new(&[0f32], &dev)?);
/// let spec = ConvNorm { stride: 1, pad: 0, norm: Norm::Batch, eps: 1e-5, relu: true, pool: false };
/// let out = conv_norm_act(x.as_tensor(), &w, &g, &b, spec)?;
/// assert_eq!(out.mean, [5.0]); // the conv's output 2, 4, 6, 8
/// let y = out.y.flatten_all()?.to_vec1::<f32>()?;
/// assert!(y[0] == 0.0 && y[1] == 0.0 && y[3] > 1.3);
/// # Ok::<(), candle_core::Error>(())
/// ```
pub fn conv_norm_act(
    x: &Tensor,
    w: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    spec: ConvNorm<'_>,
) -> candle_core::Result<NormOutput> {
    let o = w.dims4()?.0;
    if gamma.dims1()? != o || beta.dims1()? != o {
        candle_core::bail!("conv_norm_act: γ and β must have {o} elements");
    }
    let fused = [x, w, gamma, beta]
        .iter()
        .all(|t| t.dtype() == DType::F32 && t.device().is_cpu());
    if !fused {
        let y = super::conv2d_train(x, w, spec.stride, spec.pad)?;
        let mut out = super::norm_act(&y, gamma, beta, spec.norm, spec.eps, spec.relu)?;
        if spec.pool {
            out.y = super::max_pool_3x3_s2(&out.y)?;
        }
        return Ok(out);
    }
    let op = ConvNormAct {
        stride: spec.stride,
        pad: spec.pad,
        norm: NormAct {
            kind: Kind::new(spec.norm, o)?,
            eps: spec.eps,
            relu: spec.relu,
            stats: Arc::new(OnceLock::new()),
        },
        pool: spec.pool,
        conv_out: OnceLock::new(),
        argmax: OnceLock::new(),
    };
    let stats = op.norm.stats.clone();
    let gb = Tensor::cat(&[gamma, beta], 0)?;
    let y = x.contiguous()?.apply_op3(&w.contiguous()?, &gb, op)?;
    let s = stats.get().expect("the forward sets the statistics");
    Ok(NormOutput {
        y,
        mean: s.mean.clone(),
        var: s.var.clone(),
    })
}

/// The op: `(x, w, [γ; β]) → out`.
struct ConvNormAct {
    stride: usize,
    pad: usize,
    norm: NormAct,
    pool: bool,
    /// The conv's output (the norm's input), for the backward.
    conv_out: OnceLock<Vec<f32>>,
    /// Where each pooled maximum was in its plane.
    argmax: OnceLock<Vec<u32>>,
}

fn f32s<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    super::cpu::contiguous_f32(s, l, &format!("conv_norm_act: the {what}"))
}

impl CustomOp3 for ConvNormAct {
    fn name(&self) -> &'static str {
        "radet-train-conv-norm-act"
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
        let g = Geom::of(l1.shape(), l2.shape(), self.stride, self.pad)?;
        let gb = f32s(s3, l3, "γ and β")?;
        if gb.len() != 2 * g.o {
            candle_core::bail!("conv_norm_act: {} values for γ and β of {}", gb.len(), g.o);
        }
        let y = train_conv::forward(f32s(s1, l1, "input")?, f32s(s2, l2, "weight")?, &g);
        let dims = (g.n, g.o, g.ho * g.wo);
        let (z, st) = self.norm.apply(&y, &gb[..g.o], &gb[g.o..], dims);
        // A repeated forward of the same op (not done by candle) keeps the first.
        let _ = self.norm.stats.set(st);
        let _ = self.conv_out.set(y);
        if !self.pool {
            return Ok((CpuStorage::F32(z), Shape::from((g.n, g.o, g.ho, g.wo))));
        }
        let (p, at) = pool_forward(&z, g.ho, g.wo);
        let _ = self.argmax.set(at);
        let (ph, pw) = pool_dims(g.ho, g.wo);
        Ok((CpuStorage::F32(p), Shape::from((g.n, g.o, ph, pw))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        gb: &Tensor,
        res: &Tensor,
        dout: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let missing = || candle_core::Error::Msg("conv_norm_act: backward before forward".into());
        let g = Geom::of(x.shape(), w.shape(), self.stride, self.pad)?;
        let y = self.conv_out.get().ok_or_else(missing)?;
        let st = self.norm.stats.get().ok_or_else(missing)?;
        let gbv: Vec<f32> = gb.to_vec1()?;
        let dims = (g.n, g.o, g.ho * g.wo);
        let (dy, dgamma, dbeta) = with_f32(res, "output", |out| {
            with_f32(dout, "gradient", |d| {
                if self.pool {
                    let at = self.argmax.get().ok_or_else(missing)?;
                    // The pooled value is the normalised one the gradient
                    // goes to, so it carries the ReLU's mask.
                    let relu = self.norm.relu;
                    let dz = pool_backward(at, d, (g.ho, g.wo), |o| !relu || out[o] > 0.0);
                    self.norm.backward(y, None, &dz, &gbv[..g.o], st, dims)
                } else {
                    self.norm.backward(y, Some(out), d, &gbv[..g.o], st, dims)
                }
            })
        })???;
        let dev = x.device();
        let dx = if x.track_op() {
            let dx = with_f32(w, "weight", |w| train_conv::grad_input(&dy, w, &g))?;
            Some(Tensor::from_vec(dx, x.shape(), dev)?)
        } else {
            None
        };
        let dw = if w.track_op() {
            let dw = with_f32(x, "input", |x| train_conv::grad_weight(x, &dy, &g))?;
            Some(Tensor::from_vec(dw, w.shape(), dev)?)
        } else {
            None
        };
        let dgb = if gb.track_op() {
            let v: Vec<f32> = dgamma.into_iter().chain(dbeta).collect();
            Some(Tensor::from_vec(v, gb.shape(), dev)?)
        } else {
            None
        };
        Ok((dx, dw, dgb))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn rand(n: usize, seed: u64) -> Vec<f32> {
        crate::train::uniform(n, seed)
            .iter()
            .map(|v| v * 3.0 - 1.0)
            .collect()
    }

    /// The fused op against the composed ops it replaces, in f32: the same
    /// output and statistics, and the same gradients of `x`, `w`, `γ`, `β`
    /// (every one exactly equal: the same kernels run on the same values).
    #[test]
    fn matches_the_composed_ops() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let (fm, fv) = (rand(8, 11), rand(8, 12));
        let fv: Vec<f32> = fv.iter().map(|v| v.abs() + 0.5).collect();
        let frozen = Norm::Frozen {
            mean: &fm,
            var: &fv,
        };
        let cases = [
            // (n, c, h, w, o, k, stride, pad, norm, relu, pool)
            ((2, 3, 21, 18, 8, 7, 2, 3), Norm::Batch, true, true),
            ((2, 3, 20, 20, 8, 7, 2, 3), frozen, true, true),
            ((2, 8, 9, 7, 8, 3, 1, 1), Norm::Group(4), true, false),
            ((3, 8, 10, 10, 8, 3, 2, 1), Norm::Batch, false, false),
            ((2, 8, 8, 6, 8, 1, 2, 0), frozen, false, false),
        ];
        for (k, &((n, c, h, w, o, ks, stride, pad), norm, relu, pool)) in cases.iter().enumerate() {
            let k = k as u64;
            // Small integers make ties, exact zeros after the ReLU and
            // repeated maxima in the pool.
            let xv: Vec<f32> = rand(n * c * h * w, 1 + k)
                .iter()
                .map(|v| (v * 2.0).round())
                .collect();
            let wv = rand(o * c * ks * ks, 20 + k);
            let gv: Vec<f32> = rand(o, 30 + k).iter().map(|v| v + 1.5).collect();
            let bv = rand(o, 40 + k);
            let run = |fuse: bool| -> candle_core::Result<(Vec<Vec<f32>>, Vec<f64>)> {
                let x = Var::from_slice(&xv, (n, c, h, w), &dev)?;
                let wt = Var::from_slice(&wv, (o, c, ks, ks), &dev)?;
                let g = Var::from_slice(&gv, o, &dev)?;
                let b = Var::from_slice(&bv, o, &dev)?;
                let spec = ConvNorm {
                    stride,
                    pad,
                    norm,
                    eps: 1e-5,
                    relu,
                    pool,
                };
                let (xt, wt_, gt, bt) =
                    (x.as_tensor(), wt.as_tensor(), g.as_tensor(), b.as_tensor());
                let out = if fuse {
                    conv_norm_act(xt, wt_, gt, bt, spec)?
                } else {
                    let y = crate::kernels::conv2d_train(xt, wt_, stride, pad)?;
                    let mut out = crate::kernels::norm_act(&y, gt, bt, norm, 1e-5, relu)?;
                    if pool {
                        out.y = crate::kernels::max_pool_3x3_s2(&out.y)?;
                    }
                    out
                };
                let r = Tensor::from_vec(rand(out.y.elem_count(), 99), out.y.shape(), &dev)?;
                let grads = (&out.y * &r)?.sum_all()?.backward()?;
                let mut v = vec![out.y.flatten_all()?.to_vec1::<f32>()?];
                for t in [xt, wt_, gt, bt] {
                    v.push(grads.get(t).expect("a gradient").flatten_all()?.to_vec1()?);
                }
                let stats = out.mean.into_iter().chain(out.var).collect();
                Ok((v, stats))
            };
            let (want, want_stats) = run(false)?;
            let (got, got_stats) = run(true)?;
            assert_eq!(got_stats, want_stats, "case {k}: statistics");
            for (i, what) in ["output", "dx", "dw", "dγ", "dβ"].iter().enumerate() {
                assert_eq!(got[i], want[i], "case {k}: {what}");
            }
            if relu {
                assert!(want[0].contains(&0.0), "case {k}: no zeros");
            }
        }
        Ok(())
    }

    /// A frozen input (an image) gets no gradient and is not computed.
    #[test]
    fn untracked_input_has_no_gradient() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(rand(2 * 3 * 12 * 12, 5), (2, 3, 12, 12), &dev)?;
        let w = Var::from_slice(&rand(8 * 3 * 49, 6), (8, 3, 7, 7), &dev)?;
        let g = Tensor::ones(8, DType::F32, &dev)?;
        let b = Tensor::zeros(8, DType::F32, &dev)?;
        let spec = ConvNorm {
            stride: 2,
            pad: 3,
            norm: Norm::Batch,
            eps: 1e-5,
            relu: true,
            pool: true,
        };
        let out = conv_norm_act(&x, w.as_tensor(), &g, &b, spec)?;
        assert_eq!(out.y.dims(), [2, 8, 3, 3]);
        let grads = out.y.sum_all()?.backward()?;
        assert!(grads.get(&x).is_none());
        assert!(grads.get(w.as_tensor()).is_some());
        Ok(())
    }
}
