//! The training network's normalisations, each with an optional ReLU, as
//! one candle op with its own backward ([`norm_act`], [`relu_train`]).
//!
//! Composed from candle's elementwise ops, a BatchNorm in training mode is
//! about ten passes over the activation forward and as many backward, each
//! with a fresh allocation and most of them single-threaded reductions over
//! strided views; here the forward is one pass (after one for the batch
//! statistics) and the backward two. Statistics and the parameter gradients
//! are summed in `f64` per `(image, channel)` plane and then over planes in
//! a fixed order, so the bits do not depend on the number of threads.

use std::sync::{Arc, OnceLock};

use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Layout, Shape, Storage, Tensor, D};
use rayon::prelude::*;

/// How [`norm_act`] normalises an `[N, C, H, W]` activation.
#[derive(Clone, Copy, Debug)]
pub enum Norm<'a> {
    /// BatchNorm over the batch's per-channel statistics (biased variance);
    /// the gradient flows through them (PyTorch's `train()` mode).
    Batch,
    /// BatchNorm over fixed per-channel statistics (`eval()` mode): the
    /// gradient treats them as constants.
    Frozen { mean: &'a [f32], var: &'a [f32] },
    /// GroupNorm with this many groups (statistics per image and group).
    Group(usize),
}

/// The output of [`norm_act`] and the statistics it normalised with: per
/// channel for BatchNorm, per `(image, group)` for GroupNorm.
pub struct NormOutput {
    pub y: Tensor,
    pub mean: Vec<f64>,
    /// Biased variance.
    pub var: Vec<f64>,
}

/// `act(γ · (x − μ) / √(σ² + eps) + β)` with `act` ReLU or the identity,
/// differentiable in `x`, `γ` and `β` (each `[C]`).
///
/// f32 on the CPU runs the fused op; other dtypes and devices compose
/// candle's ops (the reference the op is tested against).
///
/// ```
/// use candle_core::{Device, Tensor};
/// use candle_radet::kernels::{norm_act, Norm};
/// let x = Tensor::arange(0f32, 16., &Device::Cpu)?.reshape((2, 2, 2, 2))?;
/// let (g, b) = (Tensor::ones(2, candle_core::DType::F32, &Device::Cpu)?, Tensor::zeros(2, candle_core::DType::F32, &Device::Cpu)?);
/// let out = norm_act(&x, &g, &b, Norm::Batch, 1e-5, true)?;
/// assert_eq!(out.mean, vec![5.5, 9.5]);
/// assert!(out.y.flatten_all()?.to_vec1::<f32>()?.iter().all(|&v| v >= 0.0));
/// # Ok::<(), candle_core::Error>(())
/// ```
pub fn norm_act(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    norm: Norm<'_>,
    eps: f64,
    relu: bool,
) -> candle_core::Result<NormOutput> {
    let (n, c, _, _) = x.dims4()?;
    if gamma.dims1()? != c || beta.dims1()? != c {
        candle_core::bail!("norm_act: γ and β must have {c} elements");
    }
    let kind = Kind::new(norm, c)?;
    let fused = [x, gamma, beta]
        .iter()
        .all(|t| t.dtype() == DType::F32 && t.device().is_cpu());
    if !fused {
        return composed(x, gamma, beta, &kind, eps, relu, n, c);
    }
    let op = NormAct {
        kind,
        eps,
        relu,
        stats: Arc::new(OnceLock::new()),
    };
    let stats = op.stats.clone();
    let y = x
        .contiguous()?
        .apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)?;
    let s = stats.get().expect("the forward sets the statistics");
    Ok(NormOutput {
        y,
        mean: s.mean.clone(),
        var: s.var.clone(),
    })
}

/// ReLU with PyTorch's gradient (zero where the input is not positive) as
/// one op each way for f32 on the CPU; composed otherwise.
pub fn relu_train(x: &Tensor) -> candle_core::Result<Tensor> {
    if x.dtype() == DType::F32 && x.device().is_cpu() {
        x.contiguous()?.apply_op1(Relu)
    } else {
        x * x.gt(&x.zeros_like()?)?.to_dtype(x.dtype())?
    }
}

/// `relu(a + b)` (a residual connection) in one pass each way for f32 on
/// the CPU: candle's add runs on its own thread pool, which then spins
/// beside ours; composed otherwise.
pub fn add_relu_train(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    if a.shape() != b.shape() {
        candle_core::bail!("add_relu_train: shapes {:?} and {:?}", a.shape(), b.shape());
    }
    if a.dtype() == DType::F32 && b.dtype() == DType::F32 && a.device().is_cpu() {
        a.contiguous()?.apply_op2(&b.contiguous()?, AddRelu)
    } else {
        relu_train(&(a + b)?)
    }
}

struct AddRelu;

impl candle_core::CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "radet-train-add-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (a, b) = (slice(s1, l1, "input")?, slice(s2, l2, "residual")?);
        if a.len() != b.len() {
            candle_core::bail!("add_relu: {} and {} elements", a.len(), b.len());
        }
        let y = zip_map(a, b, |u, v| {
            let t = u + v;
            if t > 0.0 || t.is_nan() {
                t
            } else {
                0.0
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        // The output is positive exactly where the sum is (a NaN is not).
        let g = pass_where_positive(res, dy)?;
        Ok((Some(g.clone()), Some(g)))
    }
}

#[derive(Clone, Debug)]
pub(super) enum Kind {
    Batch,
    Frozen(Vec<f64>, Vec<f64>),
    Group(usize),
}

impl Kind {
    /// The kind of `norm` over `c` channels, checked.
    pub(super) fn new(norm: Norm<'_>, c: usize) -> candle_core::Result<Self> {
        Ok(match norm {
            Norm::Batch => Kind::Batch,
            Norm::Frozen { mean, var } => {
                if mean.len() != c || var.len() != c {
                    candle_core::bail!("norm_act: the frozen statistics must have {c} elements");
                }
                Kind::Frozen(
                    mean.iter().map(|&v| v as f64).collect(),
                    var.iter().map(|&v| v as f64).collect(),
                )
            }
            Norm::Group(g) => {
                if g == 0 || !c.is_multiple_of(g) {
                    candle_core::bail!("norm_act: {c} channels do not split into {g} groups");
                }
                Kind::Group(g)
            }
        })
    }

    /// Number of statistics of an `[n, c, ·, ·]` input.
    fn stats_len(&self, n: usize, c: usize) -> usize {
        match self {
            Kind::Group(g) => n * g,
            _ => c,
        }
    }

    /// Elements each statistic is taken over (at least 1).
    fn group_len(&self, (n, c, hw): (usize, usize, usize)) -> usize {
        match self {
            Kind::Group(g) => (c / g * hw).max(1),
            _ => (n * hw).max(1),
        }
    }

    /// Index of the statistic of plane `(image, channel)`.
    fn stat(&self, n: usize, c: usize, channels: usize) -> usize {
        match self {
            Kind::Group(g) => n * g + c / (channels / g),
            _ => c,
        }
    }
}

/// The reference: candle's ops (any dtype and device).
#[allow(clippy::too_many_arguments)]
fn composed(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    kind: &Kind,
    eps: f64,
    relu: bool,
    n: usize,
    c: usize,
) -> candle_core::Result<NormOutput> {
    let (_, _, h, w) = x.dims4()?;
    let r = |t: &Tensor| t.reshape((1, c, 1, 1));
    let (xn, mean, var) = match kind {
        Kind::Batch => {
            let xt = x.transpose(0, 1)?.reshape((c, n * h * w))?;
            let mean = xt.mean_keepdim(1)?;
            let var = xt.broadcast_sub(&mean)?.sqr()?.mean_keepdim(1)?;
            let inv = r(&(&var + eps)?.sqrt()?.recip()?)?;
            let xn = x.broadcast_sub(&r(&mean)?)?.broadcast_mul(&inv)?;
            (xn, mean, var)
        }
        Kind::Frozen(m, v) => {
            let mean = Tensor::new(m.as_slice(), x.device())?.to_dtype(x.dtype())?;
            let var = Tensor::new(v.as_slice(), x.device())?.to_dtype(x.dtype())?;
            let inv = r(&(&var + eps)?.sqrt()?.recip()?)?;
            let xn = x.broadcast_sub(&r(&mean)?)?.broadcast_mul(&inv)?;
            (xn, mean, var)
        }
        Kind::Group(g) => {
            let xg = x.reshape((n, *g, (c / g) * h * w))?;
            let mean = xg.mean_keepdim(D::Minus1)?;
            let xc = xg.broadcast_sub(&mean)?;
            let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
            let xn = xc
                .broadcast_div(&(&var + eps)?.sqrt()?)?
                .reshape((n, c, h, w))?;
            (xn, mean, var)
        }
    };
    let y = xn.broadcast_mul(&r(gamma)?)?.broadcast_add(&r(beta)?)?;
    let y = if relu { relu_train(&y)? } else { y };
    let f64s = |t: &Tensor| -> candle_core::Result<Vec<f64>> {
        t.detach().to_dtype(DType::F64)?.flatten_all()?.to_vec1()
    };
    Ok(NormOutput {
        y,
        mean: f64s(&mean)?,
        var: f64s(&var)?,
    })
}

pub(super) struct Stats {
    pub(super) mean: Vec<f64>,
    pub(super) var: Vec<f64>,
    inv: Vec<f64>,
}

pub(super) struct NormAct {
    pub(super) kind: Kind,
    pub(super) eps: f64,
    pub(super) relu: bool,
    /// Set by the forward, read by the caller and the backward.
    pub(super) stats: Arc<OnceLock<Stats>>,
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    super::cpu::contiguous_f32(s, l, &format!("norm_act: the {what}"))
}

/// Runs `f` on the contiguous f32 data of a CPU tensor.
pub(super) fn with_f32<R>(
    t: &Tensor,
    what: &str,
    f: impl FnOnce(&[f32]) -> R,
) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    let Storage::Cpu(s) = &*s else {
        candle_core::bail!("norm_act: the {what} must be on the CPU");
    };
    Ok(f(slice(s, l, what)?))
}

/// Per plane `p` of `hw` elements, `(Σ a, Σ b)` over `f(p, v)` for the
/// plane's elements `v` of each source (`[planes × hw]` each), in f64, in
/// parallel over planes. Each plane sums in eight interleaved lanes
/// combined in a fixed order (fast, and independent of the thread count),
/// compiled for AVX2 where the CPU has it (the same operations in the same
/// order, so the same bits).
fn plane_sums<const K: usize>(
    planes: usize,
    hw: usize,
    srcs: [&[f32]; K],
    f: impl Fn(usize, [f32; K]) -> (f64, f64) + Sync,
) -> Vec<(f64, f64)> {
    let avx2 = super::cpu::has_avx2();
    (0..planes)
        .into_par_iter()
        .map(|p| {
            let s = srcs.map(|s| &s[p * hw..(p + 1) * hw]);
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU has AVX2.
                return unsafe { plane_sum_avx2(p, s, &f) };
            }
            plane_sum(p, s, &f)
        })
        .collect()
}

/// [`plane_sum`] compiled for AVX2.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn plane_sum_avx2<const K: usize>(
    p: usize,
    s: [&[f32]; K],
    f: &impl Fn(usize, [f32; K]) -> (f64, f64),
) -> (f64, f64) {
    plane_sum(p, s, f)
}

/// One plane of [`plane_sums`] (`s`: its elements of each source).
#[inline(always)]
fn plane_sum<const K: usize>(
    p: usize,
    s: [&[f32]; K],
    f: &impl Fn(usize, [f32; K]) -> (f64, f64),
) -> (f64, f64) {
    let hw = s.first().map_or(0, |s| s.len());
    let (mut a, mut b) = ([0f64; 8], [0f64; 8]);
    let full = hw / 8 * 8;
    for j in (0..full).step_by(8) {
        let blk: [&[f32; 8]; K] = s.map(|s| s[j..j + 8].try_into().expect("a block"));
        for l in 0..8 {
            let (u, v) = f(p, std::array::from_fn(|k| blk[k][l]));
            a[l] += u;
            b[l] += v;
        }
    }
    for (l, j) in (full..hw).enumerate() {
        let (u, v) = f(p, std::array::from_fn(|k| s[k][j]));
        a[l] += u;
        b[l] += v;
    }
    (a.iter().sum(), b.iter().sum())
}

/// An output of `len` elements made by `f(plane, its hw elements)` on each
/// plane in parallel, compiled for AVX2 where the CPU has it. `f` must
/// write every element it is given.
fn per_plane(len: usize, hw: usize, f: impl Fn(usize, &mut [f32]) + Sync) -> Vec<f32> {
    if hw == 0 {
        return vec![0.0; len];
    }
    let avx2 = super::cpu::has_avx2();
    let planes = len / hw;
    // Not zeroed first (zeroing on the calling thread was a serial pass as
    // long as the parallel one); `f` writes every element of its plane.
    // SAFETY: the planes are disjoint runs of `hw` within `len`, each
    // written whole by `f` (its contract) before the output is used.
    unsafe {
        super::ptr::uninit_output(len, |base| {
            (0..planes).into_par_iter().for_each(|p| {
                let o = std::slice::from_raw_parts_mut(base.get().add(p * hw), hw);
                #[cfg(target_arch = "x86_64")]
                if avx2 {
                    // SAFETY: the CPU has AVX2.
                    return plane_avx2(p, o, &f);
                }
                f(p, o)
            })
        })
    }
}

/// One plane of [`per_plane`] compiled for AVX2.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn plane_avx2(p: usize, o: &mut [f32], f: &impl Fn(usize, &mut [f32])) {
    f(p, o)
}

impl NormAct {
    /// The normalised (and rectified) `x` and its statistics.
    /// `residual` (as long as `x`) is added after the norm, before the
    /// ReLU: `relu(norm(x) + r)`, rounded as the norm and then the add.
    pub(super) fn apply(
        &self,
        x: &[f32],
        gamma: &[f32],
        beta: &[f32],
        residual: Option<&[f32]>,
        (n, c, hw): (usize, usize, usize),
    ) -> (Vec<f32>, Stats) {
        let st = self.stats(x, (n, c, hw));
        let relu = |t: f32| if self.relu && t <= 0.0 { 0.0 } else { t };
        let y = per_plane(x.len(), hw, |p, out| {
            let (ni, ci) = (p / c, p % c);
            let s = self.kind.stat(ni, ci, c);
            let a = st.inv[s] * gamma[ci] as f64;
            let b = beta[ci] as f64 - st.mean[s] * a;
            let (a, b) = (a as f32, b as f32);
            let r = p * hw..(p + 1) * hw;
            match residual {
                None => {
                    for (o, &v) in out.iter_mut().zip(&x[r]) {
                        *o = relu(v * a + b);
                    }
                }
                Some(res) => {
                    for ((o, &v), &e) in out.iter_mut().zip(&x[r.clone()]).zip(&res[r]) {
                        let t = v * a + b;
                        *o = relu(t + e);
                    }
                }
            }
        });
        (y, st)
    }

    fn stats(&self, x: &[f32], (n, c, hw): (usize, usize, usize)) -> Stats {
        let (mean, var) = match &self.kind {
            Kind::Frozen(m, v) => (m.clone(), v.clone()),
            kind => {
                let sums = plane_sums(n * c, hw, [x], |_, [v]| {
                    let v = v as f64;
                    (v, v * v)
                });
                let mut acc = vec![(0f64, 0f64); kind.stats_len(n, c)];
                for ni in 0..n {
                    for ci in 0..c {
                        let s = kind.stat(ni, ci, c);
                        let (a, b) = sums[ni * c + ci];
                        acc[s].0 += a;
                        acc[s].1 += b;
                    }
                }
                let m = kind.group_len((n, c, hw)) as f64;
                acc.iter()
                    .map(|&(a, b)| {
                        let mean = a / m;
                        (mean, (b / m - mean * mean).max(0.0))
                    })
                    .unzip()
            }
        };
        let inv = var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        Stats { mean, var, inv }
    }
}

impl CustomOp3 for NormAct {
    fn name(&self) -> &'static str {
        "radet-train-norm-act"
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
        let (n, c, h, w) = l1.shape().dims4()?;
        let hw = h * w;
        let x = slice(s1, l1, "input")?;
        let gamma = slice(s2, l2, "γ")?;
        let beta = slice(s3, l3, "β")?;
        let (y, st) = self.apply(x, gamma, beta, None, (n, c, hw));
        // A repeated forward of the same op (not done by candle) keeps the first.
        let _ = self.stats.set(st);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        res: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, c, h, w) = x.dims4()?;
        let hw = h * w;
        let st = self
            .stats
            .get()
            .ok_or_else(|| candle_core::Error::Msg("norm_act: backward before forward".into()))?;
        let gam: Vec<f32> = gamma.to_vec1()?;
        let (dx, dg, db) = with_f32(x, "input", |x| {
            with_f32(res, "output", |y| {
                with_f32(dy, "gradient", |dy| {
                    self.backward(x, Some(y), dy, &gam, st, (n, c, hw))
                })
            })
        })????;
        let dev = x.device();
        let dx = Tensor::from_vec(dx, x.shape(), dev)?;
        let dg = Tensor::from_vec(dg, c, dev)?.reshape(gamma.shape())?;
        let db = Tensor::from_vec(db, c, dev)?.reshape(beta.shape())?;
        Ok((Some(dx), Some(dg), Some(db)))
    }
}

impl NormAct {
    /// `(dx, dγ, dβ)` from the output gradient `dy`; the ReLU's mask comes
    /// from the output `y`, or, without it, `dy` is already masked.
    #[allow(clippy::type_complexity)]
    pub(super) fn backward(
        &self,
        x: &[f32],
        y: Option<&[f32]>,
        dy: &[f32],
        gamma: &[f32],
        st: &Stats,
        (n, c, hw): (usize, usize, usize),
    ) -> candle_core::Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let relu = self.relu && y.is_some();
        // Without a mask source the mask is off; `dy` stands in as its slice.
        let y = y.unwrap_or(dy);
        let kind = &self.kind;
        // The gradient reaching the normalised value.
        let g = |y: f32, dy: f32| {
            let passes = y > 0.0;
            if relu && !passes {
                0.0
            } else {
                dy as f64
            }
        };
        // Per plane: its statistic's mean and 1/σ.
        let pm: Vec<(f64, f64)> = (0..n * c)
            .map(|p| {
                let s = kind.stat(p / c, p % c, c);
                (st.mean[s], st.inv[s])
            })
            .collect();
        let sums = plane_sums(n * c, hw, [x, y, dy], |p, [x, y, dy]| {
            let gi = g(y, dy);
            (gi, gi * (x as f64 - pm[p].0) * pm[p].1)
        });
        let mut dbeta = vec![0f64; c];
        let mut dgamma = vec![0f64; c];
        for ni in 0..n {
            for ci in 0..c {
                dbeta[ci] += sums[ni * c + ci].0;
                dgamma[ci] += sums[ni * c + ci].1;
            }
        }
        // Per statistic: the mean of dL/dx̂ and of dL/dx̂ · x̂ over its group.
        let m = kind.group_len((n, c, hw)) as f64;
        let (ma, mb): (Vec<f64>, Vec<f64>) = match kind {
            Kind::Frozen(..) => (vec![0.0; c], vec![0.0; c]),
            Kind::Batch => (0..c)
                .map(|ci| {
                    let gm = gamma[ci] as f64;
                    (gm * dbeta[ci] / m, gm * dgamma[ci] / m)
                })
                .unzip(),
            Kind::Group(_) => {
                let mut a = vec![0f64; kind.stats_len(n, c)];
                let mut b = vec![0f64; kind.stats_len(n, c)];
                for ni in 0..n {
                    for ci in 0..c {
                        let s = kind.stat(ni, ci, c);
                        let gm = gamma[ci] as f64;
                        a[s] += gm * sums[ni * c + ci].0;
                        b[s] += gm * sums[ni * c + ci].1;
                    }
                }
                (
                    a.iter().map(|v| v / m).collect(),
                    b.iter().map(|v| v / m).collect(),
                )
            }
        };
        let dx = per_plane(x.len(), hw, |p, out| {
            let ci = p % c;
            let s = kind.stat(p / c, ci, c);
            let (mean, inv) = pm[p];
            // dx = inv·(γ·g − ma − x̂·mb), linear in g and (x − μ).
            let ka = (inv * gamma[ci] as f64) as f32;
            let kb = (-inv * inv * mb[s]) as f32;
            let kc = (-inv * ma[s]) as f32;
            let mean = mean as f32;
            let r = p * hw..(p + 1) * hw;
            for ((o, (&xv, &yv)), &d) in out
                .iter_mut()
                .zip(x[r.clone()].iter().zip(&y[r.clone()]))
                .zip(&dy[r])
            {
                let passes = yv > 0.0;
                let gi = if relu && !passes { 0.0 } else { d };
                *o = ka * gi + kb * (xv - mean) + kc;
            }
        });
        let f = |v: Vec<f64>| v.into_iter().map(|a| a as f32).collect();
        Ok((dx, f(dgamma), f(dbeta)))
    }
}

struct Relu;

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "radet-train-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = slice(s, l, "input")?;
        let y = zip_map(x, x, |v, _| if v > 0.0 || v.is_nan() { v } else { 0.0 });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, dy: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(pass_where_positive(x, dy)?))
    }
}

/// `f(a[i], b[i])` for every `i` (`a` and `b` of one length), in runs on
/// all threads written straight into the output (a `collect` of the runs
/// concatenated them afterwards, on the calling thread).
fn zip_map(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Sync) -> Vec<f32> {
    const RUN: usize = 1 << 14;
    assert_eq!(a.len(), b.len());
    // SAFETY: run `i` writes elements i·RUN.. of its own length, all of them.
    unsafe {
        super::ptr::uninit_output(a.len(), |base| {
            a.par_chunks(RUN)
                .zip(b.par_chunks(RUN))
                .enumerate()
                .for_each(|(i, (a, b))| {
                    let o = std::slice::from_raw_parts_mut(base.get().add(i * RUN), a.len());
                    for ((o, &u), &v) in o.iter_mut().zip(a).zip(b) {
                        *o = f(u, v);
                    }
                })
        })
    }
}

/// The gradient `dy` where `v` is positive, zero elsewhere (at 0 and NaN).
pub(super) fn pass_where_positive(v: &Tensor, dy: &Tensor) -> candle_core::Result<Tensor> {
    let g = with_f32(v, "input", |v| {
        with_f32(dy, "gradient", |dy| -> candle_core::Result<Vec<f32>> {
            if v.len() != dy.len() {
                candle_core::bail!("relu backward: {} values, {} gradients", v.len(), dy.len());
            }
            Ok(zip_map(v, dy, |v, g| if v > 0.0 { g } else { 0.0 }))
        })
    })???;
    Tensor::from_vec(g, v.shape(), v.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Uniform in `[-1, 2)`.
    fn rand(n: usize, seed: u64) -> Vec<f32> {
        crate::train::uniform(n, seed)
            .iter()
            .map(|v| v * 3.0 + 0.5)
            .collect()
    }

    /// The fused op against the composed ops in f64: output, statistics and
    /// the three gradients (under a random upstream gradient).
    fn check(shape: (usize, usize, usize, usize), norm: Norm<'_>, relu: bool) {
        let (n, c, h, w) = shape;
        let dev = Device::Cpu;
        let xv = rand(n * c * h * w, 3 + c as u64);
        let gv: Vec<f32> = rand(c, 5).iter().map(|v| v + 1.0).collect();
        let bv = rand(c, 6);
        let rv = rand(n * c * h * w, 1009);
        let run = |dt: DType| {
            let v = |d: &[f32], s: &[usize]| {
                Var::from_tensor(
                    &Tensor::from_slice(d, s, &dev)
                        .unwrap()
                        .to_dtype(dt)
                        .unwrap(),
                )
                .unwrap()
            };
            let (x, g, b) = (v(&xv, &[n, c, h, w]), v(&gv, &[c]), v(&bv, &[c]));
            let out = norm_act(
                x.as_tensor(),
                g.as_tensor(),
                b.as_tensor(),
                norm,
                1e-5,
                relu,
            )
            .unwrap();
            let r = Tensor::from_slice(&rv, (n, c, h, w), &dev)
                .unwrap()
                .to_dtype(dt)
                .unwrap();
            let grads = (&out.y * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let f = |t: &Tensor| -> Vec<f64> {
                t.to_dtype(DType::F64)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            };
            (
                f(&out.y),
                out.mean,
                out.var,
                f(grads.get(x.as_tensor()).unwrap()),
                f(grads.get(g.as_tensor()).unwrap()),
                f(grads.get(b.as_tensor()).unwrap()),
            )
        };
        let a = run(DType::F32);
        let b = run(DType::F64);
        let close = |u: &[f64], v: &[f64], what: &str| {
            assert_eq!(u.len(), v.len(), "{what}");
            let m = v.iter().fold(0f64, |m, x| m.max(x.abs())).max(1e-30);
            for (i, (p, q)) in u.iter().zip(v).enumerate() {
                assert!(
                    (p - q).abs() <= 2e-5 * m,
                    "{what}[{i}] {p} vs {q} (max {m}) {norm:?} relu {relu}"
                );
            }
        };
        close(&a.0, &b.0, "y");
        close(&a.1, &b.1, "mean");
        close(&a.2, &b.2, "var");
        close(&a.3, &b.3, "dx");
        close(&a.4, &b.4, "dγ");
        close(&a.5, &b.5, "dβ");
    }

    #[test]
    fn matches_the_composed_ops_in_f64() {
        let mean = [0.3f32, -0.2, 0.1, 0.0, 0.5, -0.4];
        let var = [0.5f32, 1.5, 0.9, 2.0, 0.1, 1.0];
        for relu in [false, true] {
            check((3, 6, 5, 7), Norm::Batch, relu);
            check(
                (2, 6, 4, 3),
                Norm::Frozen {
                    mean: &mean,
                    var: &var,
                },
                relu,
            );
            check((2, 6, 5, 4), Norm::Group(3), relu);
            check((1, 6, 1, 1), Norm::Group(2), relu);
        }
    }

    #[test]
    fn relu_passes_no_gradient_at_zero() -> candle_core::Result<()> {
        let x = Var::new(&[-1f32, 0.0, 2.0], &Device::Cpu)?;
        let y = relu_train(x.as_tensor())?;
        assert_eq!(y.to_vec1::<f32>()?, [0.0, 0.0, 2.0]);
        let g = y.sum_all()?.backward()?;
        assert_eq!(
            g.get(x.as_tensor()).unwrap().to_vec1::<f32>()?,
            [0.0, 0.0, 1.0]
        );
        Ok(())
    }

    #[test]
    fn add_relu_matches_add_then_relu() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let a = Var::new(&[-1f32, 0.5, 2.0, -3.0, 1.0, f32::NAN], &dev)?;
        let b = Var::new(&[0.5f32, -0.5, 1.0, 4.0, -2.0, 1.0], &dev)?;
        let r = Tensor::new(&[1f32, 2.0, 3.0, 4.0, 5.0, 6.0], &dev)?;
        let fused = add_relu_train(a.as_tensor(), b.as_tensor())?;
        let composed = relu_train(&(a.as_tensor() + b.as_tensor())?)?;
        let bits = |t: &Tensor| -> candle_core::Result<Vec<u32>> {
            Ok(t.to_vec1::<f32>()?.iter().map(|v| v.to_bits()).collect())
        };
        assert_eq!(bits(&fused)?, bits(&composed)?);
        let g1 = (&fused * &r)?.sum_all()?.backward()?;
        let g2 = (&composed * &r)?.sum_all()?.backward()?;
        for v in [a.as_tensor(), b.as_tensor()] {
            let (p, q) = (g1.get(v).unwrap(), g2.get(v).unwrap());
            assert_eq!(p.to_vec1::<f32>()?, q.to_vec1::<f32>()?);
        }
        // Zero where the sum is not positive (0 at exactly 0, and at the NaN).
        assert_eq!(
            g1.get(a.as_tensor()).unwrap().to_vec1::<f32>()?,
            [0.0, 0.0, 3.0, 4.0, 0.0, 0.0]
        );
        Ok(())
    }

    #[test]
    fn bits_do_not_depend_on_threads() {
        let run = |t: usize| {
            crate::train::in_pool(t, || {
                let dev = Device::Cpu;
                let x = Var::from_vec(rand(4 * 8 * 9 * 7, 1), (4, 8, 9, 7), &dev).unwrap();
                let g = Var::from_vec(rand(8, 2), 8, &dev).unwrap();
                let b = Var::from_vec(rand(8, 3), 8, &dev).unwrap();
                let mut outs = vec![];
                for norm in [Norm::Batch, Norm::Group(4)] {
                    let o = norm_act(
                        x.as_tensor(),
                        g.as_tensor(),
                        b.as_tensor(),
                        norm,
                        1e-5,
                        true,
                    )
                    .unwrap();
                    let gr = o.y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
                    for t in [
                        &o.y,
                        gr.get(x.as_tensor()).unwrap(),
                        gr.get(g.as_tensor()).unwrap(),
                    ] {
                        outs.push(t.flatten_all().unwrap().to_vec1::<f32>().unwrap());
                    }
                }
                outs
            })
        };
        let one = run(1);
        for t in [2, 3] {
            assert_eq!(run(t), one, "{t} threads");
        }
    }
}
