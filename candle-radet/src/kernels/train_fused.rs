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

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};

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
    let Some(norm) = fused_norm("conv_norm_act", &[x, w, gamma, beta], spec)? else {
        let y = super::conv2d_train(x, w, spec.stride, spec.pad)?;
        let mut out = super::norm_act(&y, gamma, beta, spec.norm, spec.eps, spec.relu)?;
        if spec.pool {
            out.y = super::max_pool_3x3_s2(&out.y)?;
        }
        return Ok(out);
    };
    let stats = norm.stats.clone();
    let op = ConvNormAct {
        stride: spec.stride,
        pad: spec.pad,
        norm,
        pool: spec.pool,
        conv_out: OnceLock::new(),
        argmax: OnceLock::new(),
    };
    let gb = Tensor::cat(&[gamma, beta], 0)?;
    let y = x.contiguous()?.apply_op3(&w.contiguous()?, &gb, op)?;
    Ok(norm_output(y, &stats))
}

/// The checks both fused layers share: `[x, w, γ, β, …]` with γ and β of
/// `w`'s output channels. The op's norm when every tensor is f32 on the
/// CPU, `None` when the composed ops must run instead.
fn fused_norm(
    what: &str,
    ts: &[&Tensor],
    spec: ConvNorm<'_>,
) -> candle_core::Result<Option<NormAct>> {
    let o = ts[1].dims4()?.0;
    if ts[2].dims1()? != o || ts[3].dims1()? != o {
        candle_core::bail!("{what}: γ and β must have {o} elements");
    }
    if !ts.iter().all(|t| super::cpu::cpu_f32(t)) {
        return Ok(None);
    }
    Ok(Some(NormAct {
        kind: Kind::new(spec.norm, o)?,
        eps: spec.eps,
        relu: spec.relu,
        stats: Arc::new(OnceLock::new()),
    }))
}

/// The op's output with the statistics its forward set.
fn norm_output(y: Tensor, stats: &OnceLock<super::train_norm::Stats>) -> NormOutput {
    let s = stats.get().expect("the forward sets the statistics");
    NormOutput {
        y,
        mean: s.mean.clone(),
        var: s.var.clone(),
    }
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
        let (z, st) = self.norm.apply(&y, &gb[..g.o], &gb[g.o..], None, dims);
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
        let (dx, dw) = with_f32(w, "weight", |wv| {
            conv_grads(x, wv, &dy, &g, (x.track_op(), w.track_op()))
        })??;
        let dw = dw
            .map(|v| Tensor::from_vec(v, w.shape(), dev))
            .transpose()?;
        let dgb = if gb.track_op() {
            let v: Vec<f32> = dgamma.into_iter().chain(dbeta).collect();
            Some(Tensor::from_vec(v, gb.shape(), dev)?)
        } else {
            None
        };
        Ok((dx, dw, dgb))
    }
}

/// The conv's input gradient (as a tensor like `x`) and weight gradient
/// from its output gradient `dy`, each only if asked for.
type ConvGrads = (Option<Tensor>, Option<Vec<f32>>);
fn conv_grads(
    x: &Tensor,
    w: &[f32],
    dy: &[f32],
    g: &Geom,
    (want_dx, want_dw): (bool, bool),
) -> candle_core::Result<ConvGrads> {
    let dx = want_dx
        .then(|| Tensor::from_vec(train_conv::grad_input(dy, w, g), x.shape(), x.device()))
        .transpose()?;
    let dw = if want_dw {
        Some(with_f32(x, "input", |x| train_conv::grad_weight(x, dy, g))?)
    } else {
        None
    };
    Ok((dx, dw))
}

/// `relu(norm(conv(x, w)) + residual)`: a residual block's last layer and
/// its shortcut add as one op, so candle's autograd gives no buffer to the
/// norm's output (see the module doc) and the add and ReLU run inside the
/// norm's pass. The same values and gradients as [`conv_norm_act`] without
/// ReLU followed by [`super::add_relu_train`]. `spec.relu` must be set and
/// `spec.pool` not.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use candle_radet::kernels::{conv_norm_add_relu, ConvNorm, Norm};
/// let dev = Device::Cpu;
/// let x = Tensor::new(&[[[[1f32, 2.], [3., 4.]]]], &dev)?;
/// let w = Tensor::new(&[[[[2f32]]]], &dev)?;
/// let (g, b) = (Tensor::new(&[1f32], &dev)?, Tensor::new(&[0f32], &dev)?);
/// let r = Tensor::new(&[[[[10f32, 0.], [0., 0.]]]], &dev)?;
/// let spec = ConvNorm { stride: 1, pad: 0, norm: Norm::Batch, eps: 1e-5, relu: true, pool: false };
/// let y = conv_norm_add_relu(&x, &w, &g, &b, &r, spec)?.y.flatten_all()?.to_vec1::<f32>()?;
/// // The normalised conv output is about (−1.34, −0.45, 0.45, 1.34).
/// assert!(y[0] > 8.6 && y[1] == 0.0 && y[3] > 1.3);
/// # Ok::<(), candle_core::Error>(())
/// ```
pub fn conv_norm_add_relu(
    x: &Tensor,
    w: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    residual: &Tensor,
    spec: ConvNorm<'_>,
) -> candle_core::Result<NormOutput> {
    if !spec.relu || spec.pool {
        candle_core::bail!("conv_norm_add_relu: needs the ReLU and no pool");
    }
    let ts = [x, w, gamma, beta, residual];
    let Some(norm) = fused_norm("conv_norm_add_relu", &ts, spec)? else {
        let plain = ConvNorm {
            relu: false,
            ..spec
        };
        let mut out = conv_norm_act(x, w, gamma, beta, plain)?;
        out.y = super::add_relu_train(&out.y, residual)?;
        return Ok(out);
    };
    let stats = norm.stats.clone();
    let op = ConvNormAddRelu {
        stride: spec.stride,
        pad: spec.pad,
        w_shape: w.shape().clone(),
        norm,
        conv_out: OnceLock::new(),
    };
    // Three inputs at most per op: the weights, γ and β travel as one.
    let wgb = Tensor::cat(&[&w.flatten_all()?, gamma, beta], 0)?;
    let y = x
        .contiguous()?
        .apply_op3(&wgb, &residual.contiguous()?, op)?;
    Ok(norm_output(y, &stats))
}

/// The op: `(x, [w; γ; β], residual) → out`.
struct ConvNormAddRelu {
    stride: usize,
    pad: usize,
    w_shape: Shape,
    norm: NormAct,
    /// The conv's output (the norm's input), for the backward.
    conv_out: OnceLock<Vec<f32>>,
}

impl ConvNormAddRelu {
    fn geom(&self, x: &Shape) -> candle_core::Result<Geom> {
        Geom::of(x, &self.w_shape, self.stride, self.pad)
    }
}

impl CustomOp3 for ConvNormAddRelu {
    fn name(&self) -> &'static str {
        "radet-train-conv-norm-add-relu"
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
        let g = self.geom(l1.shape())?;
        let wgb = f32s(s2, l2, "weights, γ and β")?;
        let nw = self.w_shape.elem_count();
        if wgb.len() != nw + 2 * g.o {
            candle_core::bail!(
                "conv_norm_add_relu: {} values for the weights, γ and β",
                wgb.len()
            );
        }
        let out_shape = Shape::from((g.n, g.o, g.ho, g.wo));
        if l3.shape() != &out_shape {
            candle_core::bail!(
                "conv_norm_add_relu: residual {:?}, output {:?}",
                l3.shape().dims(),
                out_shape.dims()
            );
        }
        let res = f32s(s3, l3, "residual")?;
        let y = train_conv::forward(f32s(s1, l1, "input")?, &wgb[..nw], &g);
        let (gamma, beta) = wgb[nw..].split_at(g.o);
        let (z, st) = self
            .norm
            .apply(&y, gamma, beta, Some(res), (g.n, g.o, g.ho * g.wo));
        let _ = self.norm.stats.set(st);
        let _ = self.conv_out.set(y);
        Ok((CpuStorage::F32(z), out_shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wgb: &Tensor,
        residual: &Tensor,
        res: &Tensor,
        dout: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let missing =
            || candle_core::Error::Msg("conv_norm_add_relu: backward before forward".into());
        let g = self.geom(x.shape())?;
        let y = self.conv_out.get().ok_or_else(missing)?;
        let st = self.norm.stats.get().ok_or_else(missing)?;
        let nw = self.w_shape.elem_count();
        let dims = (g.n, g.o, g.ho * g.wo);
        let dres = if residual.track_op() {
            Some(super::train_norm::pass_where_positive(res, dout)?)
        } else {
            None
        };
        let (dx, dwgb) = with_f32(wgb, "weights, γ and β", |wgbv| {
            // The ReLU's mask is the output's (positive where the sum is).
            let (dy, dgamma, dbeta) = with_f32(res, "output", |out| {
                with_f32(dout, "gradient", |d| {
                    self.norm
                        .backward(y, Some(out), d, &wgbv[nw..nw + g.o], st, dims)
                })
            })???;
            let (dx, dw) = conv_grads(x, &wgbv[..nw], &dy, &g, (x.track_op(), wgb.track_op()))?;
            let dwgb = dw
                .map(|dw| {
                    let v: Vec<f32> = dw.into_iter().chain(dgamma).chain(dbeta).collect();
                    Tensor::from_vec(v, wgb.shape(), x.device())
                })
                .transpose()?;
            candle_core::Result::Ok((dx, dwgb))
        })??;
        Ok((dx, dwgb, dres))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn rand(n: usize, seed: u64) -> Vec<f32> {
        crate::train::uniform(n, seed)
            .iter()
            .map(|v| v * 3.0 - 1.0)
            .collect()
    }

    /// Frozen BN statistics of 8 channels (positive variances).
    fn frozen_stats(seed: u64) -> (Vec<f32>, Vec<f32>) {
        let var = rand(8, seed + 1).iter().map(|v| v.abs() + 0.5).collect();
        (rand(8, seed), var)
    }

    /// The fused op against the composed ops it replaces, in f32: the same
    /// output and statistics, and the same gradients of `x`, `w`, `γ`, `β`
    /// (every one exactly equal: the same kernels run on the same values).
    #[test]
    fn matches_the_composed_ops() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let (fm, fv) = frozen_stats(11);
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

    /// The residual op against conv-norm (no ReLU) → add-ReLU, in f32:
    /// the same output, statistics and gradients of `x`, `w`, `γ`, `β` and
    /// the residual, exactly.
    #[test]
    fn add_relu_matches_the_composed_ops() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let (fm, fv) = frozen_stats(51);
        let frozen = Norm::Frozen {
            mean: &fm,
            var: &fv,
        };
        let cases = [
            // (n, c, h, w, o, k, stride, pad), norm
            ((2, 8, 9, 7, 8, 3, 1, 1), Norm::Batch),
            ((3, 8, 10, 10, 8, 3, 2, 1), Norm::Batch),
            ((2, 6, 8, 6, 8, 1, 1, 0), frozen),
            ((2, 8, 7, 9, 8, 3, 1, 1), Norm::Group(4)),
            // Winograd-sized (3x3, stride 1, 8+ channels, 128+ pixels).
            ((2, 8, 16, 12, 16, 3, 1, 1), Norm::Batch),
        ];
        for (k, &((n, c, h, w, o, ks, stride, pad), norm)) in cases.iter().enumerate() {
            let k = k as u64;
            let xv: Vec<f32> = rand(n * c * h * w, 61 + k)
                .iter()
                .map(|v| (v * 2.0).round())
                .collect();
            let wv = rand(o * c * ks * ks, 70 + k);
            let gv: Vec<f32> = rand(o, 80 + k).iter().map(|v| v + 1.5).collect();
            let bv = rand(o, 90 + k);
            let (ho, wo) = (
                (h + 2 * pad - ks) / stride + 1,
                (w + 2 * pad - ks) / stride + 1,
            );
            let rv = rand(n * o * ho * wo, 100 + k);
            let run = |fuse: bool| -> candle_core::Result<(Vec<Vec<f32>>, Vec<f64>)> {
                let x = Var::from_slice(&xv, (n, c, h, w), &dev)?;
                let wt = Var::from_slice(&wv, (o, c, ks, ks), &dev)?;
                let g = Var::from_slice(&gv, o, &dev)?;
                let b = Var::from_slice(&bv, o, &dev)?;
                let r = Var::from_slice(&rv, (n, o, ho, wo), &dev)?;
                let spec = ConvNorm {
                    stride,
                    pad,
                    norm,
                    eps: 1e-5,
                    relu: true,
                    pool: false,
                };
                let ts = [
                    x.as_tensor(),
                    wt.as_tensor(),
                    g.as_tensor(),
                    b.as_tensor(),
                    r.as_tensor(),
                ];
                let out = if fuse {
                    conv_norm_add_relu(ts[0], ts[1], ts[2], ts[3], ts[4], spec)?
                } else {
                    let plain = ConvNorm {
                        relu: false,
                        ..spec
                    };
                    let mut out = conv_norm_act(ts[0], ts[1], ts[2], ts[3], plain)?;
                    out.y = crate::kernels::add_relu_train(&out.y, ts[4])?;
                    out
                };
                let up = Tensor::from_vec(rand(out.y.elem_count(), 199), out.y.shape(), &dev)?;
                let grads = (&out.y * &up)?.sum_all()?.backward()?;
                let mut v = vec![out.y.flatten_all()?.to_vec1::<f32>()?];
                for t in ts {
                    v.push(grads.get(t).expect("a gradient").flatten_all()?.to_vec1()?);
                }
                let stats = out.mean.into_iter().chain(out.var).collect();
                Ok((v, stats))
            };
            let (want, want_stats) = run(false)?;
            let (got, got_stats) = run(true)?;
            assert_eq!(got_stats, want_stats, "case {k}: statistics");
            for (i, what) in ["output", "dx", "dw", "dγ", "dβ", "dresidual"]
                .iter()
                .enumerate()
            {
                assert_eq!(got[i], want[i], "case {k}: {what}");
            }
            assert!(want[0].contains(&0.0), "case {k}: no zeros");
            assert!(want[0].iter().any(|&v| v > 0.0), "case {k}: all zero");
        }
        // Without the ReLU, or with the pool: refused.
        let t = Tensor::zeros((1, 1, 2, 2), DType::F32, &dev)?;
        let one = Tensor::ones(1, DType::F32, &dev)?;
        let w1 = Tensor::ones((1, 1, 1, 1), DType::F32, &dev)?;
        for (relu, pool) in [(false, false), (true, true)] {
            let spec = ConvNorm {
                stride: 1,
                pad: 0,
                norm: Norm::Batch,
                eps: 1e-5,
                relu,
                pool,
            };
            assert!(conv_norm_add_relu(&t, &w1, &one, &one, &t, spec).is_err());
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
