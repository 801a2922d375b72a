//! The RADet head (mmdet `ATSSHead` layout), shared over P3..P7.
//!
//! Two towers of `stacked_convs` × (3x3 conv → GroupNorm → ReLU): the
//! classification tower feeds `atss_cls`; the regression tower feeds
//! `atss_reg` (scaled per level, then ReLU) and `atss_centerness`, which in
//! RADet predicts the IoU logit despite its name.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{GroupNorm, VarBuilder};

use super::conv::ConvLayer;
use crate::config::HeadConfig;
use crate::kernels::FusedGroupNorm;

/// GroupNorm epsilon (mmcv default).
pub const GN_EPS: f64 = 1e-5;

/// mmcv `ConvModule(conv, GN, ReLU)`: keys `conv.weight` (no bias), `gn.{weight,bias}`.
#[derive(Clone, Debug)]
pub struct ConvGnRelu {
    conv: ConvLayer,
    gn: GroupNorm,
    /// The same GroupNorm with its ReLU fused (one pass on a CPU).
    fused: FusedGroupNorm,
}

impl ConvGnRelu {
    fn new(vb: VarBuilder, in_c: usize, out_c: usize, groups: usize) -> Result<Self> {
        let conv = ConvLayer::load(vb.pp("conv"), in_c, out_c, 3, 1, 1, false, false)?;
        let gn = candle_nn::group_norm(groups, out_c, GN_EPS, vb.pp("gn"))?;
        let (gamma, beta) = (
            vb.pp("gn").get(out_c, "weight")?,
            vb.pp("gn").get(out_c, "bias")?,
        );
        let fused = FusedGroupNorm::new(gamma, beta, groups, GN_EPS)?;
        Ok(Self { conv, gn, fused })
    }

    pub fn conv(&self) -> &ConvLayer {
        &self.conv
    }
    pub fn gn(&self) -> &GroupNorm {
        &self.gn
    }
}

impl Module for ConvGnRelu {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fused.forward(&self.conv.forward(x)?, true)
    }
}

/// Raw per-level head outputs, each `[N, ·, H_l, W_l]`: `cls` `[N, C, H, W]`
/// logits, `reg` `[N, 4, H, W]` TBLR distances in units of stride, `iou`
/// `[N, 1, H, W]` logits.
#[derive(Clone, Debug)]
pub struct HeadOutputs {
    pub cls: Vec<Tensor>,
    pub reg: Vec<Tensor>,
    pub iou: Vec<Tensor>,
}

#[derive(Clone, Debug)]
pub struct RadetHead {
    cls_convs: Vec<ConvGnRelu>,
    reg_convs: Vec<ConvGnRelu>,
    atss_cls: ConvLayer,
    atss_reg: ConvLayer,
    atss_centerness: ConvLayer,
    scales: Vec<f32>,
}

impl RadetHead {
    /// Builds from `vb` = the `bbox_head` prefix, with one scale per level.
    pub fn new(cfg: &HeadConfig, num_levels: usize, vb: VarBuilder) -> Result<Self> {
        let mut cls_convs = Vec::with_capacity(cfg.stacked_convs);
        let mut reg_convs = Vec::with_capacity(cfg.stacked_convs);
        for i in 0..cfg.stacked_convs {
            let in_c = if i == 0 {
                cfg.in_channels
            } else {
                cfg.feat_channels
            };
            let f = cfg.feat_channels;
            let g = cfg.gn_groups;
            cls_convs.push(ConvGnRelu::new(
                vb.pp("cls_convs").pp(i.to_string()),
                in_c,
                f,
                g,
            )?);
            reg_convs.push(ConvGnRelu::new(
                vb.pp("reg_convs").pp(i.to_string()),
                in_c,
                f,
                g,
            )?);
        }
        let f = if cfg.stacked_convs == 0 {
            cfg.in_channels
        } else {
            cfg.feat_channels
        };
        let pred =
            |name: &str, out: usize| ConvLayer::load(vb.pp(name), f, out, 3, 1, 1, true, false);
        let atss_cls = pred("atss_cls", cfg.num_classes)?;
        let atss_reg = pred("atss_reg", 4)?;
        let atss_centerness = pred("atss_centerness", 1)?;
        let scales = (0..num_levels)
            .map(|l| {
                vb.pp("scales")
                    .pp(l.to_string())
                    .get((), "scale")?
                    .to_dtype(DType::F32)?
                    .to_scalar::<f32>()
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cls_convs,
            reg_convs,
            atss_cls,
            atss_reg,
            atss_centerness,
            scales,
        })
    }

    /// Per-level scale of the regression output.
    pub fn scales(&self) -> &[f32] {
        &self.scales
    }

    /// One level: (cls, reg, iou).
    pub fn forward_level(&self, x: &Tensor, level: usize) -> Result<(Tensor, Tensor, Tensor)> {
        let scale = *self
            .scales
            .get(level)
            .ok_or_else(|| candle_core::Error::Msg(format!("head: no scale for level {level}")))?;
        // The two towers are independent: run them side by side (rayon work
        // stealing keeps both cores busy, each mostly on its own tower, with
        // no fork-join barrier per layer between them).
        let tower = |convs: &[ConvGnRelu], x: &Tensor| -> Result<Tensor> {
            let mut y = x.clone();
            for m in convs {
                y = m.forward(&y)?;
            }
            Ok(y)
        };
        let (c, r) = rayon::join(|| tower(&self.cls_convs, x), || tower(&self.reg_convs, x));
        let (c, r) = (c?, r?);
        let (cls, rest) = rayon::join(
            || self.atss_cls.forward(&c),
            || -> Result<(Tensor, Tensor)> {
                let reg = self
                    .atss_reg
                    .forward(&r)?
                    .affine(scale as f64, 0.)?
                    .relu()?;
                Ok((reg, self.atss_centerness.forward(&r)?))
            },
        );
        let (cls, (reg, iou)) = (cls?, rest?);
        Ok((cls, reg, iou))
    }

    /// All levels (P3..P7).
    pub fn forward(&self, feats: &[Tensor]) -> Result<HeadOutputs> {
        let mut out = HeadOutputs {
            cls: Vec::with_capacity(feats.len()),
            reg: Vec::with_capacity(feats.len()),
            iou: Vec::with_capacity(feats.len()),
        };
        for (l, x) in feats.iter().enumerate() {
            let (c, r, i) = self.forward_level(x, l)?;
            out.cls.push(c);
            out.reg.push(r);
            out.iou.push(i);
        }
        Ok(out)
    }
}
