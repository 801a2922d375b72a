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
    relu: bool,
    /// The weights (packed for the fast CPU path where it runs; candle's
    /// own conv2d everywhere else) and the geometry.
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
        Ok(Self { relu, packed })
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
        let (weight, bias) = fold_bn(&w, [&gamma, &beta, &mean, &var])?;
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
        self.packed.stride()
    }
    pub fn padding(&self) -> usize {
        self.packed.padding()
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

/// [`ConvLayer::load_bn`]'s fold, `w·g` and `β − μ·g` with
/// `g = γ/√(σ²+ε)`, in f64 so the folded weights are the rounding of the
/// exact ones to `w`'s dtype. Plain loops (the tensor ops' f64 copies were
/// most of the loading time); f32 weights are scaled in place, other
/// dtypes through f64.
fn fold_bn(w: &Tensor, [gamma, beta, mean, var]: [&Tensor; 4]) -> Result<(Tensor, Tensor)> {
    let v = |t: &Tensor| -> Result<Vec<f64>> { t.to_dtype(DType::F64)?.to_vec1::<f64>() };
    let (gamma, beta, mean, var) = (v(gamma)?, v(beta)?, v(mean)?, v(var)?);
    let g: Vec<f64> = gamma
        .iter()
        .zip(&var)
        .map(|(&gm, &vr)| gm * (vr + BN_EPS).sqrt().recip())
        .collect();
    let per = (w.elem_count() / g.len().max(1)).max(1);
    let (dt, dev) = (w.dtype(), w.device());
    let weight = if dt == DType::F32 {
        let mut wv: Vec<f32> = w.flatten_all()?.to_vec1()?;
        for (row, &gc) in wv.chunks_mut(per).zip(&g) {
            row.iter_mut().for_each(|x| *x = (*x as f64 * gc) as f32);
        }
        Tensor::from_vec(wv, w.shape(), dev)?
    } else {
        let mut wv = v(&w.flatten_all()?)?;
        for (row, &gc) in wv.chunks_mut(per).zip(&g) {
            row.iter_mut().for_each(|x| *x *= gc);
        }
        Tensor::from_vec(wv, w.shape(), dev)?.to_dtype(dt)?
    };
    let bias: Vec<f64> = (beta.iter().zip(&mean).zip(&g))
        .map(|((&b, &m), &gc)| b - m * gc)
        .collect();
    let n = bias.len();
    Ok((weight, Tensor::from_vec(bias, n, dev)?.to_dtype(dt)?))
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

    /// The plain-loop fold gives the bits of the tensor-op fold it
    /// replaced, for f32 and for other dtypes.
    #[test]
    fn fold_matches_tensor_fold_bit_for_bit() -> Result<()> {
        let dev = Device::Cpu;
        for dt in [DType::F32, DType::F64, DType::F16] {
            let w = Tensor::randn(0f32, 1., (6, 5, 3, 3), &dev)?.to_dtype(dt)?;
            let gamma = Tensor::randn(1f32, 0.5, 6, &dev)?.to_dtype(dt)?;
            let beta = Tensor::randn(0f32, 0.5, 6, &dev)?.to_dtype(dt)?;
            let mean = Tensor::randn(0f32, 0.5, 6, &dev)?.to_dtype(dt)?;
            let var = Tensor::rand(0.01f32, 2.0, 6, &dev)?.to_dtype(dt)?;
            let (fw, fb) = fold_bn(&w, [&gamma, &beta, &mean, &var])?;
            let f64s = |t: &Tensor| t.to_dtype(DType::F64);
            let inv = (f64s(&var)? + BN_EPS)?.sqrt()?.recip()?;
            let g = (f64s(&gamma)? * inv)?;
            let want_w = f64s(&w)?
                .broadcast_mul(&g.reshape((6, 1, 1, 1))?)?
                .to_dtype(dt)?;
            let want_b = (f64s(&beta)? - (f64s(&mean)? * g)?)?.to_dtype(dt)?;
            // f64 holds every dtype's values exactly: equal f64s, equal bits.
            let vals = |t: &Tensor| -> Result<Vec<u64>> {
                Ok(f64s(&t.flatten_all()?)?
                    .to_vec1::<f64>()?
                    .iter()
                    .map(|v| v.to_bits())
                    .collect())
            };
            assert_eq!(fw.dtype(), dt);
            assert_eq!(vals(&fw)?, vals(&want_w)?, "{dt:?} weights");
            assert_eq!(vals(&fb)?, vals(&want_b)?, "{dt:?} bias");
        }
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
