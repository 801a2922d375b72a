//! mmdet `FPN` with `start_level = 1`, `add_extra_convs = 'on_output'`,
//! no ReLU before the extra convs (SPEC §2).
//!
//! Keys: `lateral_convs.{i}.conv`, `fpn_convs.{i}.conv`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::conv::ConvLayer;
use crate::config::FpnConfig;
pub use crate::kernels::upsample_nearest;
use crate::kernels::{upsample_nearest_candle, KernelOptions};

#[derive(Clone, Debug)]
pub struct Fpn {
    lateral_convs: Vec<ConvLayer>,
    /// One per input level (3x3, stride 1), then the extra levels (3x3, stride 2).
    fpn_convs: Vec<ConvLayer>,
    /// Whether the upsampling runs on the fast kernel.
    fast: bool,
}

impl Fpn {
    /// Builds from `vb` = the `neck` prefix, for the default [`KernelOptions`].
    pub fn new(cfg: &FpnConfig, vb: VarBuilder) -> Result<Self> {
        Self::with_options(cfg, vb, &KernelOptions::default())
    }

    /// [`Self::new`], with the convs packed for the kernels `opts` selects.
    pub fn with_options(cfg: &FpnConfig, vb: VarBuilder, opts: &KernelOptions) -> Result<Self> {
        let n_in = cfg.in_channels.len();
        if cfg.num_outs < n_in {
            candle_core::bail!("FPN: {} outputs for {n_in} inputs", cfg.num_outs);
        }
        let c = cfg.out_channels;
        let mut lateral_convs = Vec::with_capacity(n_in);
        let mut fpn_convs = Vec::with_capacity(cfg.num_outs);
        for (i, &in_c) in cfg.in_channels.iter().enumerate() {
            let l = vb.pp("lateral_convs").pp(i.to_string()).pp("conv");
            lateral_convs.push(ConvLayer::load(l, in_c, c, 1, 1, 0, true, false, opts)?);
            let f = vb.pp("fpn_convs").pp(i.to_string()).pp("conv");
            fpn_convs.push(ConvLayer::load(f, c, c, 3, 1, 1, true, false, opts)?);
        }
        for i in n_in..cfg.num_outs {
            let f = vb.pp("fpn_convs").pp(i.to_string()).pp("conv");
            fpn_convs.push(ConvLayer::load(f, c, c, 3, 2, 1, true, false, opts)?);
        }
        Ok(Self {
            lateral_convs,
            fpn_convs,
            fast: opts.fast,
        })
    }

    /// `inputs` = C3, C4, C5 → P3..P7.
    pub fn forward(&self, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        if inputs.len() != self.lateral_convs.len() {
            candle_core::bail!(
                "FPN: {} inputs, expected {}",
                inputs.len(),
                self.lateral_convs.len()
            );
        }
        // Top-down: each lateral conv adds the upsampled coarser level in its
        // epilogue (`conv(x) + bias + up`, the official order of the sums).
        let n = inputs.len();
        if n == 0 {
            candle_core::bail!("FPN: no input levels");
        }
        let mut lat: Vec<Tensor> = Vec::with_capacity(n);
        lat.push(self.lateral_convs[n - 1].forward(&inputs[n - 1])?);
        for i in (0..n - 1).rev() {
            let (_, _, h, w) = inputs[i].dims4()?;
            let coarser = lat.last().expect("coarser level");
            let (conv, x) = (&self.lateral_convs[i], &inputs[i]);
            let sum = if coarser.dims()[2..] == [h, w] {
                // No upsampling: `coarser` itself is the addend, and is kept.
                conv.forward_with_residual(x, coarser)?
            } else {
                // The upsampled map is ours alone: the sum is written over it.
                let up = if self.fast {
                    upsample_nearest(coarser, h, w)?
                } else {
                    upsample_nearest_candle(coarser, h, w)?
                };
                conv.forward_add(x, up)?
            };
            lat.push(sum);
        }
        lat.reverse();
        let n_in = lat.len();
        let mut outs = Vec::with_capacity(self.fpn_convs.len());
        for (x, f) in lat.iter().zip(&self.fpn_convs) {
            outs.push(f.forward(x)?);
        }
        for f in &self.fpn_convs[n_in..] {
            let prev = outs.last().expect("at least one FPN level");
            let next = f.forward(prev)?;
            outs.push(next);
        }
        Ok(outs)
    }
}
