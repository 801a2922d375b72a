//! The one convolution type every layer of the network goes through.
//!
//! Weights arrive here already BatchNorm-folded, so a layer is just
//! `conv(x) + bias`, optionally plus a residual, optionally followed by ReLU.
//! Keeping every convolution behind [`ConvLayer`] means a faster CPU kernel
//! can be dropped in at one place without touching the network code.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::kernels::{KernelOptions, PackedConv};

/// BatchNorm epsilon of mmdet's ResNet (PyTorch default).
pub const BN_EPS: f64 = 1e-5;

/// A 2-D convolution with bias, optional fused residual add and ReLU.
#[derive(Clone, Debug)]
pub struct ConvLayer {
    stride: usize,
    padding: usize,
    relu: bool,
    /// The same weights packed for the fast CPU path (f32 on a CPU); it runs
    /// candle's own conv2d everywhere else.
    packed: PackedConv,
}

impl ConvLayer {
    /// From explicit weights `[out, in, k, k]` and bias `[out]`, for the
    /// default [`KernelOptions`].
    pub fn new(
        weight: Tensor,
        bias: Option<Tensor>,
        stride: usize,
        padding: usize,
        relu: bool,
    ) -> Result<Self> {
        Self::with_options(
            weight,
            bias,
            stride,
            padding,
            relu,
            &KernelOptions::default(),
        )
    }

    /// [`Self::new`], packed for the kernels `opts` selects.
    pub fn with_options(
        weight: Tensor,
        bias: Option<Tensor>,
        stride: usize,
        padding: usize,
        relu: bool,
        opts: &KernelOptions,
    ) -> Result<Self> {
        let (out_c, _, kh, kw) = weight.dims4()?;
        if kh != kw {
            candle_core::bail!("ConvLayer: non-square kernel {kh}x{kw}");
        }
        if let Some(b) = &bias {
            if b.dims() != [out_c] {
                candle_core::bail!(
                    "ConvLayer: bias shape {:?} for {out_c} output channels",
                    b.dims()
                );
            }
        }
        let packed = PackedConv::with_options(&weight, bias.as_ref(), stride, padding, opts)?;
        Ok(Self {
            stride,
            padding,
            relu,
            packed,
        })
    }

    /// A plain conv: `vb` holds `weight` (and `bias` when `bias` is true).
    #[allow(clippy::too_many_arguments)]
    pub fn load(
        vb: VarBuilder,
        in_c: usize,
        out_c: usize,
        k: usize,
        stride: usize,
        padding: usize,
        bias: bool,
        relu: bool,
        opts: &KernelOptions,
    ) -> Result<Self> {
        let weight = vb.get((out_c, in_c, k, k), "weight")?;
        let bias = if bias {
            Some(vb.get(out_c, "bias")?)
        } else {
            None
        };
        Self::with_options(weight, bias, stride, padding, relu, opts)
    }

    /// A bias-free conv (`conv` holds `weight`) followed by a BatchNorm
    /// (`bn` holds `weight, bias, running_mean, running_var`) with frozen
    /// statistics, folded into one conv at load:
    /// `w' = w·γ/√(σ²+ε)`, `b' = β − μ·γ/√(σ²+ε)`.
    #[allow(clippy::too_many_arguments)]
    pub fn load_bn(
        conv: VarBuilder,
        bn: VarBuilder,
        in_c: usize,
        out_c: usize,
        k: usize,
        stride: usize,
        padding: usize,
        relu: bool,
        opts: &KernelOptions,
    ) -> Result<Self> {
        let w = conv.get((out_c, in_c, k, k), "weight")?;
        let gamma = bn.get(out_c, "weight")?;
        let beta = bn.get(out_c, "bias")?;
        let mean = bn.get(out_c, "running_mean")?;
        let var = bn.get(out_c, "running_var")?;
        if w.dtype() == DType::F32 && w.device().is_cpu() {
            let (weight, bias) = fold_bn_f32(&w, [&gamma, &beta, &mean, &var])?;
            return Self::with_options(weight, Some(bias), stride, padding, relu, opts);
        }
        // Fold in f64 so the folded weights are the f32 rounding of the exact ones.
        let dt = w.dtype();
        let inv = (var.to_dtype(DType::F64)? + BN_EPS)?.sqrt()?.recip()?;
        let g = (gamma.to_dtype(DType::F64)? * inv)?;
        let weight = w
            .to_dtype(DType::F64)?
            .broadcast_mul(&g.reshape((out_c, 1, 1, 1))?)?
            .to_dtype(dt)?;
        let bias =
            (beta.to_dtype(DType::F64)? - (mean.to_dtype(DType::F64)? * g)?)?.to_dtype(dt)?;
        Self::with_options(weight, Some(bias), stride, padding, relu, opts)
    }

    /// The folded `[out, in, k, k]` weight (rebuilt from the packed one,
    /// which is the only copy on the fast path).
    pub fn weight(&self) -> Result<Tensor> {
        self.packed.weight()
    }
    /// The packed weights the fast path runs on.
    pub fn packed(&self) -> &PackedConv {
        &self.packed
    }
    pub fn bias(&self) -> Option<&Tensor> {
        self.packed.bias()
    }
    pub fn stride(&self) -> usize {
        self.stride
    }
    pub fn padding(&self) -> usize {
        self.padding
    }
    pub fn relu(&self) -> bool {
        self.relu
    }
    /// Kernel side.
    pub fn kernel(&self) -> usize {
        self.packed.dims().3
    }
    /// (out, in) channels.
    pub fn channels(&self) -> (usize, usize) {
        let (o, i, ..) = self.packed.dims();
        (o, i)
    }

    /// `relu?(conv(x) + bias + residual)`: the end of a residual block in one call.
    pub fn forward_with_residual(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        self.forward_impl(x, Some(residual))
    }

    /// The layer as a step of a [`crate::kernels::plan`] schedule.
    pub fn step(&self) -> crate::kernels::plan::Step<'_> {
        crate::kernels::plan::Step {
            conv: &self.packed,
            relu: self.relu,
        }
    }

    /// [`Self::forward_with_residual`] written over `acc` where the fast
    /// path can (see [`PackedConv::forward_add`]; nobody else may hold `acc`).
    pub(crate) fn forward_add(&self, x: &Tensor, acc: Tensor) -> Result<Tensor> {
        self.packed.forward_add(x, acc, self.relu)
    }

    fn forward_impl(&self, x: &Tensor, residual: Option<&Tensor>) -> Result<Tensor> {
        self.packed.forward(x, self.relu, residual)
    }

    /// The same layer on candle's own ops only (the reference for the fast path).
    pub fn forward_candle(&self, x: &Tensor, residual: Option<&Tensor>) -> Result<Tensor> {
        self.packed.forward_candle(x, self.relu, residual)
    }
}

/// [`ConvLayer::load_bn`]'s fold for f32 weights on the CPU, in plain
/// loops (loading spent most of its time in the tensor ops' f64 copies):
/// the same f64 operations in the same order, so the same bits.
fn fold_bn_f32(w: &Tensor, [gamma, beta, mean, var]: [&Tensor; 4]) -> Result<(Tensor, Tensor)> {
    let v = |t: &Tensor| -> Result<Vec<f64>> { t.to_dtype(DType::F64)?.to_vec1::<f64>() };
    let (gamma, beta, mean, var) = (v(gamma)?, v(beta)?, v(mean)?, v(var)?);
    let g: Vec<f64> = gamma
        .iter()
        .zip(&var)
        .map(|(&gm, &vr)| gm * (vr + BN_EPS).sqrt().recip())
        .collect();
    let mut wv: Vec<f32> = w.flatten_all()?.to_vec1()?;
    let per = wv.len() / g.len().max(1);
    for (row, &gc) in wv.chunks_mut(per.max(1)).zip(&g) {
        for x in row {
            *x = (*x as f64 * gc) as f32;
        }
    }
    let bias: Vec<f32> = (beta.iter().zip(&mean).zip(&g))
        .map(|((&b, &m), &gc)| (b - m * gc) as f32)
        .collect();
    let n = bias.len();
    Ok((
        Tensor::from_vec(wv, w.shape(), w.device())?,
        Tensor::from_vec(bias, n, w.device())?,
    ))
}

impl Module for ConvLayer {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_impl(x, None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use std::collections::HashMap;

    /// The plain-loop fold gives the bits of the tensor-op fold it replaced.
    #[test]
    fn f32_fold_matches_tensor_fold_bit_for_bit() -> Result<()> {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1., (6, 5, 3, 3), &dev)?;
        let gamma = Tensor::randn(1f32, 0.5, 6, &dev)?;
        let beta = Tensor::randn(0f32, 0.5, 6, &dev)?;
        let mean = Tensor::randn(0f32, 0.5, 6, &dev)?;
        let var = Tensor::rand(0.01f32, 2.0, 6, &dev)?;
        let (fw, fb) = fold_bn_f32(&w, [&gamma, &beta, &mean, &var])?;
        let f64s = |t: &Tensor| t.to_dtype(DType::F64);
        let inv = (f64s(&var)? + BN_EPS)?.sqrt()?.recip()?;
        let g = (f64s(&gamma)? * inv)?;
        let want_w = f64s(&w)?
            .broadcast_mul(&g.reshape((6, 1, 1, 1))?)?
            .to_dtype(DType::F32)?;
        let want_b = (f64s(&beta)? - (f64s(&mean)? * g)?)?.to_dtype(DType::F32)?;
        let bits = |t: &Tensor| -> Result<Vec<u32>> {
            Ok(t.flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .map(|v| v.to_bits())
                .collect())
        };
        assert_eq!(bits(&fw)?, bits(&want_w)?);
        assert_eq!(bits(&fb)?, bits(&want_b)?);
        Ok(())
    }

    #[test]
    fn bn_fold_matches_conv_then_bn() -> Result<()> {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1., (4, 3, 3, 3), &dev)?;
        let x = Tensor::randn(0f32, 1., (1, 3, 9, 7), &dev)?;
        let gamma = Tensor::new(&[0.5f32, 1.5, -0.7, 2.0], &dev)?;
        let beta = Tensor::new(&[0.1f32, -0.2, 0.3, 0.0], &dev)?;
        let mean = Tensor::new(&[0.2f32, -1.0, 0.0, 3.0], &dev)?;
        let var = Tensor::new(&[0.3f32, 2.0, 1.0, 0.01], &dev)?;
        let mut m = HashMap::new();
        m.insert("c.weight".to_string(), w.clone());
        m.insert("b.weight".to_string(), gamma.clone());
        m.insert("b.bias".to_string(), beta.clone());
        m.insert("b.running_mean".to_string(), mean.clone());
        m.insert("b.running_var".to_string(), var.clone());
        let vb = VarBuilder::from_tensors(m, DType::F32, &dev);
        let opts = KernelOptions::default();
        let conv = ConvLayer::load_bn(vb.pp("c"), vb.pp("b"), 3, 4, 3, 2, 1, false, &opts)?;
        let got = conv.forward(&x)?;
        let y = x.conv2d(&w, 1, 2, 1, 1)?;
        let r = |t: &Tensor| t.reshape((1, 4, 1, 1));
        let want = y
            .broadcast_sub(&r(&mean)?)?
            .broadcast_div(&r(&(var + BN_EPS)?.sqrt()?)?)?
            .broadcast_mul(&r(&gamma)?)?
            .broadcast_add(&r(&beta)?)?;
        let diff = (got - want)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        assert!(diff < 1e-4, "diff {diff}");
        Ok(())
    }
}
