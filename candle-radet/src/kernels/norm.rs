//! GroupNorm with an optional fused ReLU, in one pass per group on NCHW.
//!
//! candle-nn's `GroupNorm` is nine tensor ops (each a full pass and a fresh
//! allocation); the head runs 40 of them per image. This computes the group
//! statistics in f64 (two passes over data that stays in cache) and writes
//! `relu(γ·(x − μ)/σ + β)` once, groups spread over rayon.

use candle_core::{bail, CpuStorage, CustomOp1, DType, Layout, Module, Result, Shape, Tensor};
use rayon::prelude::*;

/// GroupNorm (`groups` groups over the channels of `[B, C, ...]`, affine `γ`,
/// `β`, `eps`) optionally followed by ReLU.
///
/// On a CPU with f32 tensors it runs a fused kernel; otherwise candle-nn's
/// `GroupNorm` (then `relu`).
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use candle_radet::kernels::FusedGroupNorm;
///
/// let dev = Device::Cpu;
/// let gamma = Tensor::ones(8, DType::F32, &dev)?;
/// let beta = Tensor::zeros(8, DType::F32, &dev)?;
/// let gn = FusedGroupNorm::new(gamma, beta, 4, 1e-5)?;
/// let x = Tensor::randn(0f32, 1.0, (1, 8, 5, 6), &dev)?;
/// let y = gn.forward(&x, true)?;
/// assert_eq!(y.dims(), x.dims());
/// # Ok::<(), candle_core::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct FusedGroupNorm {
    inner: candle_nn::GroupNorm,
    /// γ and β as f32 on the CPU, when the fast path applies.
    affine: Option<(Vec<f32>, Vec<f32>)>,
    channels: usize,
    groups: usize,
    eps: f64,
}

impl FusedGroupNorm {
    /// `gamma` and `beta` are `[C]`; `groups` must divide `C`.
    pub fn new(gamma: Tensor, beta: Tensor, groups: usize, eps: f64) -> Result<Self> {
        Self::with_options(
            gamma,
            beta,
            groups,
            eps,
            &super::options::KernelOptions::default(),
        )
    }

    /// [`Self::new`], with the fused kernel only if `opts.fast`.
    pub fn with_options(
        gamma: Tensor,
        beta: Tensor,
        groups: usize,
        eps: f64,
        opts: &super::options::KernelOptions,
    ) -> Result<Self> {
        let channels = gamma.dim(0)?;
        if gamma.rank() != 1 || beta.dims() != [channels] {
            bail!(
                "FusedGroupNorm: weight {:?} and bias {:?} must both be [C]",
                gamma.dims(),
                beta.dims()
            );
        }
        if groups == 0 || !channels.is_multiple_of(groups) {
            bail!("FusedGroupNorm: {groups} groups do not divide {channels} channels");
        }
        let affine = if opts.fast && super::cpu::cpu_f32(&gamma) {
            Some((gamma.to_vec1()?, beta.to_dtype(DType::F32)?.to_vec1()?))
        } else {
            None
        };
        let inner = candle_nn::GroupNorm::new(gamma, beta, channels, groups, eps)?;
        Ok(Self {
            inner,
            affine,
            channels,
            groups,
            eps,
        })
    }

    /// `relu?(groupnorm(x))` for `x` of shape `[B, C, ...]`.
    pub fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        if x.rank() < 3 || x.dim(1)? != self.channels {
            bail!(
                "FusedGroupNorm: expected [B, {}, ...], got {:?}",
                self.channels,
                x.dims()
            );
        }
        if self.affine.is_some() && super::cpu::cpu_f32(x) {
            let hw = x.dims()[2..].iter().product();
            let op = GnOp {
                gn: self,
                relu,
                hws: vec![hw],
            };
            x.contiguous()?.apply_op1_no_bwd(&op)
        } else {
            self.forward_candle(x, relu)
        }
    }

    /// `relu?(groupnorm(x))` of each of several images of different sizes
    /// ("levels", `levels[l] = (h, w)`), each batch item's stored one after
    /// another: `x` is `[B, Σ C·h·w]` (level 0's `[C, h, w]`, then level
    /// 1's, ...), as [`PackedConv::forward_levels`](super::PackedConv)
    /// writes them. Each level has its own statistics.
    pub(crate) fn forward_levels(
        &self,
        x: &Tensor,
        levels: &[(usize, usize)],
        relu: bool,
    ) -> Result<Tensor> {
        if self.affine.is_some() && super::cpu::cpu_f32(x) {
            // (The op checks only the total length, not the rank.)
            super::levels::check_levels(x, self.channels, levels, "FusedGroupNorm")?;
            let hws = levels.iter().map(|&(h, w)| h * w).collect();
            let op = GnOp {
                gn: self,
                relu,
                hws,
            };
            return x.contiguous()?.apply_op1_no_bwd(&op);
        }
        super::levels::map_levels(x, self.channels, levels, "FusedGroupNorm", |xl| {
            self.forward_candle(xl, relu)
        })
    }

    /// candle-nn's GroupNorm (+ ReLU): the reference and the other-device path.
    pub fn forward_candle(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let y = self.inner.forward(x)?;
        if relu {
            y.relu()
        } else {
            Ok(y)
        }
    }
}

/// The fused op on `[B, ...]` holding, per batch item, one `[C, hw]` block
/// for each `hw` of `hws` (one for a plain `[B, C, H, W]`).
struct GnOp<'a> {
    gn: &'a FusedGroupNorm,
    relu: bool,
    hws: Vec<usize>,
}

impl CustomOp1 for GnOp<'_> {
    fn name(&self) -> &'static str {
        "radet-group-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let Some((gamma, beta)) = &self.gn.affine else {
            bail!("FusedGroupNorm: parameters are not on the CPU");
        };
        let x = super::cpu::contiguous_f32(s, l, "FusedGroupNorm: input")?;
        let (c, g) = (self.gn.channels, self.gn.groups);
        let cg = c / g;
        let per: usize = self.hws.iter().map(|hw| c * hw).sum();
        if x.len() != l.dims()[0] * per {
            bail!(
                "FusedGroupNorm: {} values for {} images of {per}",
                x.len(),
                l.dims()[0]
            );
        }
        // Not zeroed: every element is written below (fresh pages are zeroed
        // by the kernel already; a second pass is pure cost).
        let mut out: Vec<f32> = Vec::with_capacity(x.len());
        // One job per (image, block, group), in memory order.
        let mut jobs = Vec::new();
        {
            let (mut o, mut xs) = (&mut out.spare_capacity_mut()[..x.len()], x);
            while !xs.is_empty() {
                for &hw in &self.hws {
                    for gi in 0..g {
                        let (o1, o2) = std::mem::take(&mut o).split_at_mut(cg * hw);
                        let (x1, x2) = xs.split_at(cg * hw);
                        (o, xs) = (o2, x2);
                        if hw > 0 {
                            jobs.push((gi, hw, x1, o1));
                        }
                    }
                }
            }
        }
        let (eps, relu) = (self.gn.eps, self.relu);
        let avx2 = super::cpu::has_avx2();
        #[cfg(not(target_arch = "x86_64"))]
        let _ = avx2;
        jobs.into_par_iter().for_each(|(gi, hw, xs, o)| {
            let grp = Group {
                gamma: &gamma[gi * cg..][..cg],
                beta: &beta[gi * cg..][..cg],
                hw,
                eps,
                relu,
            };
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU has AVX2.
                return unsafe { grp.run_avx2(xs, o) };
            }
            grp.run(xs, o)
        });
        // SAFETY: the jobs cover all `x.len()` elements (checked above: the
        // blocks tile each image, and zero-sized ones hold none), each
        // written by `Group::run`.
        unsafe { out.set_len(x.len()) };
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// One group's channels: their affine parameters and the options.
struct Group<'a> {
    gamma: &'a [f32],
    beta: &'a [f32],
    hw: usize,
    eps: f64,
    relu: bool,
}

impl Group<'_> {
    /// [`Self::run`] compiled for AVX2 (the same operations, so the same
    /// results, on wider vectors).
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&self, xs: &[f32], o: &mut [std::mem::MaybeUninit<f32>]) {
        self.run(xs, o)
    }

    /// Normalises the group `xs` (`channels × hw`) into `o`, every element.
    #[inline(always)]
    fn run(&self, xs: &[f32], o: &mut [std::mem::MaybeUninit<f32>]) {
        let (hw, relu) = (self.hw, self.relu);
        let n = xs.len() as f64;
        let mean = sum_f64(xs, |v| v as f64) / n;
        let var = sum_f64(xs, |v| {
            let d = v as f64 - mean;
            d * d
        }) / n;
        let rstd = 1.0 / (var + self.eps).sqrt();
        // y = (x − μ)·a + β with a = γ/σ: subtracting first keeps precision
        // when |μ| ≫ σ.
        let m = mean as f32;
        for (j, (orow, xrow)) in o.chunks_mut(hw).zip(xs.chunks(hw)).enumerate() {
            let a = (self.gamma[j] as f64 * rstd) as f32;
            let b = self.beta[j];
            if relu {
                for (d, &v) in orow.iter_mut().zip(xrow) {
                    let y = (v - m) * a + b;
                    d.write(if y > 0.0 { y } else { 0.0 });
                }
            } else {
                for (d, &v) in orow.iter_mut().zip(xrow) {
                    d.write((v - m) * a + b);
                }
            }
        }
    }
}

/// `Σ f(x)` in f64 over 16 independent partial sums: a single running f64
/// sum is a chain of dependent adds (4 cycles each); independent lanes
/// vectorise. The order differs from a sequential sum only in rounding.
#[inline(always)]
fn sum_f64(xs: &[f32], f: impl Fn(f32) -> f64) -> f64 {
    let mut acc = [0f64; 16];
    let chunks = xs.chunks_exact(16);
    let rest = chunks.remainder();
    for ch in chunks {
        for (a, &v) in acc.iter_mut().zip(ch) {
            *a += f(v);
        }
    }
    let tail: f64 = rest.iter().map(|&v| f(v)).sum();
    acc.iter().sum::<f64>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// `forward_levels` normalises each level with its own statistics, as
    /// candle-nn's GroupNorm does on each level alone.
    #[test]
    fn forward_levels_matches_candle_nn_per_level() -> Result<()> {
        let dev = Device::Cpu;
        let (c, g) = (12, 3);
        let gamma = Tensor::randn(1f32, 0.3, c, &dev)?;
        let beta = Tensor::randn(0f32, 0.3, c, &dev)?;
        let gn = FusedGroupNorm::new(gamma, beta, g, 1e-5)?;
        let levels = [(7, 9), (1, 5), (0, 3), (4, 4), (1, 1)];
        for b in [1, 2] {
            // Levels with different means and scales.
            let xs: Vec<Tensor> = (levels.iter().enumerate())
                .map(|(i, &(h, w))| Tensor::randn(i as f32, 1.0 + i as f32, (b, c, h, w), &dev))
                .collect::<Result<_>>()?;
            let flat: Vec<Tensor> = xs
                .iter()
                .map(|x| x.flatten_from(1))
                .collect::<Result<_>>()?;
            let x = Tensor::cat(&flat, 1)?;
            for relu in [false, true] {
                let got = gn.forward_levels(&x, &levels, relu)?;
                assert_eq!(got.dims(), x.dims());
                let mut off = 0;
                for (xl, &(h, w)) in xs.iter().zip(&levels) {
                    let n = c * h * w;
                    let gl = got.narrow(1, off, n)?.reshape((b, c, h, w))?;
                    off += n;
                    if n == 0 {
                        continue;
                    }
                    let want = gn.forward_candle(xl, relu)?;
                    let diff = (&gl - &want)?.abs()?.max_all()?.to_scalar::<f32>()?;
                    assert!(diff <= 1e-5, "b{b} {h}x{w} relu={relu}: {diff:e}");
                }
            }
            let short = x.narrow(1, 1, x.dim(1)? - 1)?;
            assert!(gn.forward_levels(&short, &levels, true).is_err());
        }
        Ok(())
    }
}
