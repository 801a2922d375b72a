//! The RADet head (mmdet `ATSSHead` layout), shared over P3..P7.
//!
//! Two towers of `stacked_convs` × (3x3 conv → GroupNorm → ReLU): the
//! classification tower feeds `atss_cls`; the regression tower feeds
//! `atss_reg` (scaled per level, then ReLU) and `atss_centerness`, which in
//! RADet predicts the IoU logit despite its name.
//!
//! The towers' weights are shared by all levels, so where the fast path
//! runs them as Winograd (CPUs without AVX-512), [`RadetHead::forward`] runs
//! each tower layer, and `atss_cls`, on all levels at once
//! ([`RadetHead::towers_levels`], scheduled by [`crate::kernels::plan`]):
//! one set of GEMMs over every level's tiles instead of five, of which the
//! small levels' were mostly overhead.
//!
//! `atss_reg` and `atss_centerness` read the same tower output, and the fast
//! convolution's cost at 4 and 1 output channels is mostly packing that
//! input, so the forward pass runs them as one 5-channel convolution
//! ([`RadetHead::reg_iou`]) and splits its output.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{GroupNorm, VarBuilder};

use super::conv::ConvLayer;
use crate::config::HeadConfig;
use crate::kernels::plan::{self, Stacked, TowerLayer};
use crate::kernels::{FusedGroupNorm, KernelOptions};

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
    fn new(
        vb: VarBuilder,
        (in_c, out_c, groups): (usize, usize, usize),
        opts: &KernelOptions,
    ) -> Result<Self> {
        let conv = ConvLayer::load(vb.pp("conv"), in_c, out_c, 3, 1, 1, false, false, opts)?;
        let gn = candle_nn::group_norm(groups, out_c, GN_EPS, vb.pp("gn"))?;
        let (gamma, beta) = (
            vb.pp("gn").get(out_c, "weight")?,
            vb.pp("gn").get(out_c, "bias")?,
        );
        let fused = FusedGroupNorm::with_options(gamma, beta, groups, GN_EPS, opts)?;
        Ok(Self { conv, gn, fused })
    }

    pub fn conv(&self) -> &ConvLayer {
        &self.conv
    }
    pub fn gn(&self) -> &GroupNorm {
        &self.gn
    }

    /// The layer as the scheduler sees it.
    fn layer(&self) -> TowerLayer<'_> {
        TowerLayer {
            conv: self.conv.packed(),
            norm: &self.fused,
        }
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
    /// `atss_reg` and `atss_centerness` stacked along output channels
    /// (4 + 1): one pass over the regression tower's output.
    atss_reg_iou: ConvLayer,
    scales: Vec<f32>,
}

impl RadetHead {
    /// Builds from `vb` = the `bbox_head` prefix, with one scale per level,
    /// for the default [`KernelOptions`].
    pub fn new(cfg: &HeadConfig, num_levels: usize, vb: VarBuilder) -> Result<Self> {
        Self::with_options(cfg, num_levels, vb, &KernelOptions::default())
    }

    /// [`Self::new`], with the convs packed for the kernels `opts` selects.
    pub fn with_options(
        cfg: &HeadConfig,
        num_levels: usize,
        vb: VarBuilder,
        opts: &KernelOptions,
    ) -> Result<Self> {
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
            let layer =
                |tower: &str| ConvGnRelu::new(vb.pp(tower).pp(i.to_string()), (in_c, f, g), opts);
            cls_convs.push(layer("cls_convs")?);
            reg_convs.push(layer("reg_convs")?);
        }
        let f = if cfg.stacked_convs == 0 {
            cfg.in_channels
        } else {
            cfg.feat_channels
        };
        let pred = |name: &str, out: usize| {
            ConvLayer::load(vb.pp(name), f, out, 3, 1, 1, true, false, opts)
        };
        let atss_cls = pred("atss_cls", cfg.num_classes)?;
        let atss_reg = pred("atss_reg", 4)?;
        let atss_centerness = pred("atss_centerness", 1)?;
        let atss_reg_iou = Self::fuse_reg_iou(&atss_reg, &atss_centerness, opts)?;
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
            atss_reg_iou,
            scales,
        })
    }

    /// One conv whose output channels are `reg`'s followed by `iou`'s.
    fn fuse_reg_iou(reg: &ConvLayer, iou: &ConvLayer, opts: &KernelOptions) -> Result<ConvLayer> {
        if (reg.kernel(), reg.stride(), reg.padding(), reg.relu())
            != (iou.kernel(), iou.stride(), iou.padding(), iou.relu())
            || reg.channels().1 != iou.channels().1
        {
            candle_core::bail!("head: atss_reg and atss_centerness differ in geometry");
        }
        let weight = Tensor::cat(&[reg.weight()?, iou.weight()?], 0)?;
        let bias = match (reg.bias(), iou.bias()) {
            (Some(a), Some(b)) => Some(Tensor::cat(&[a, b], 0)?),
            (None, None) => None,
            _ => candle_core::bail!("head: only one of atss_reg and atss_centerness has a bias"),
        };
        ConvLayer::with_options(weight, bias, reg.stride(), reg.padding(), false, opts)
    }

    /// The regression prediction conv (4 TBLR channels, before scale and ReLU).
    pub fn atss_reg(&self) -> &ConvLayer {
        &self.atss_reg
    }
    /// The IoU prediction conv (mmdet's `atss_centerness`, 1 channel).
    pub fn atss_centerness(&self) -> &ConvLayer {
        &self.atss_centerness
    }
    /// The classification prediction conv.
    pub fn atss_cls(&self) -> &ConvLayer {
        &self.atss_cls
    }

    /// (reg, iou) from the regression tower's output `r` `[N, F, H, W]` at a
    /// level with regression scale `scale`: one fused 5-channel conv, split
    /// into `relu(scale · reg)` `[N, 4, H, W]` and `iou` `[N, 1, H, W]`.
    pub fn reg_iou(&self, r: &Tensor, scale: f32) -> Result<(Tensor, Tensor)> {
        let y = self.atss_reg_iou.forward(r)?;
        let reg = y
            .narrow(1, 0, 4)?
            .affine(scale as f64, 0.)?
            .relu()?
            .contiguous()?;
        let iou = y.narrow(1, 4, 1)?.contiguous()?;
        Ok((reg, iou))
    }

    /// The same as [`Self::reg_iou`] with `atss_reg` and `atss_centerness`
    /// run separately (the reference for the fused conv).
    pub fn reg_iou_separate(&self, r: &Tensor, scale: f32) -> Result<(Tensor, Tensor)> {
        let reg = self.atss_reg.forward(r)?.affine(scale as f64, 0.)?.relu()?;
        Ok((reg, self.atss_centerness.forward(r)?))
    }

    /// The two towers' layers, as the scheduler sees them.
    fn tower_layers(&self) -> [Vec<TowerLayer<'_>>; 2] {
        [&self.cls_convs, &self.reg_convs].map(|t| t.iter().map(ConvGnRelu::layer).collect())
    }

    /// The two towers' outputs `(cls tower, reg tower)` for one level's
    /// input, the towers side by side.
    pub fn towers(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let [c, r] = self.tower_layers();
        let [c, r] = plan::run_towers(x, [&c, &r])?;
        Ok((c, r))
    }

    /// Whether [`Self::forward`] runs each tower layer on all levels at
    /// once ([`Self::towers_levels`]): where the fast path runs the towers'
    /// convs as Winograd (CPUs without AVX-512), unless
    /// [`KernelOptions::levels`] is off ([`plan::levels_at_once`]).
    pub fn runs_levels(&self) -> bool {
        let [c, r] = self.tower_layers();
        plan::levels_at_once(&[&c, &r])
    }

    /// The two towers' outputs `(cls, reg)` for every level of `feats`
    /// (`[N, C, H_l, W_l]` each), each tower layer run on all levels at once:
    /// one set of Winograd GEMMs whose columns are every level's tiles, so
    /// P5-P7 cost their share of the multiply-adds instead of a pass over
    /// the weights each. The same values as [`Self::towers`] per level, up
    /// to rounding (the tile size is chosen for all levels together).
    pub fn towers_levels(&self, feats: &[Tensor]) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        let [c, r] = self.towers_stacked(feats)?;
        Ok((c.split()?, r.split()?))
    }

    /// [`Self::towers_levels`] before the split.
    fn towers_stacked(&self, feats: &[Tensor]) -> Result<[Stacked; 2]> {
        let x = Stacked::new(feats)?;
        let [c, r] = self.tower_layers();
        plan::run_towers_levels(&x, [&c, &r])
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
        let (c, r) = self.towers(x)?;
        let (cls, rest) = rayon::join(|| self.atss_cls.forward(&c), || self.reg_iou(&r, scale));
        let (cls, (reg, iou)) = (cls?, rest?);
        Ok((cls, reg, iou))
    }

    /// All levels (P3..P7): [`Self::forward_level`] on each, with the
    /// towers run on all levels at once where [`Self::runs_levels`].
    pub fn forward(&self, feats: &[Tensor]) -> Result<HeadOutputs> {
        let mut out = HeadOutputs {
            cls: Vec::with_capacity(feats.len()),
            reg: Vec::with_capacity(feats.len()),
            iou: Vec::with_capacity(feats.len()),
        };
        if feats.len() > self.scales.len() {
            candle_core::bail!(
                "head: {} levels, scales for {}",
                feats.len(),
                self.scales.len()
            );
        }
        let mut push = |(c, r, i)| {
            out.cls.push(c);
            out.reg.push(r);
            out.iou.push(i);
        };
        if feats.len() > 1 && self.runs_levels() {
            // `atss_cls` on all levels at once too; the 5-channel reg + IoU
            // conv is not Winograd, so it runs per level.
            let [c, r] = self.towers_stacked(feats)?;
            let (cls, rest) = rayon::join(
                || {
                    let cl = &self.atss_cls;
                    c.conv(cl.packed(), cl.relu())?.split()
                },
                || -> Result<Vec<(Tensor, Tensor)>> {
                    (r.split()?.iter().zip(&self.scales))
                        .map(|(r, &s)| self.reg_iou(r, s))
                        .collect()
                },
            );
            for (c, (r, i)) in cls?.into_iter().zip(rest?) {
                push((c, r, i));
            }
        } else {
            for (l, x) in feats.iter().enumerate() {
                push(self.forward_level(x, l)?);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use std::collections::HashMap;

    fn max_abs(t: &Tensor) -> f32 {
        t.abs()
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.max(0))
            .and_then(|t| t.to_scalar::<f32>())
            .expect("max_abs")
    }

    /// A head with random weights at odd sizes (19 -> 35 channels, 7 groups).
    fn random_head(dev: &Device) -> Result<(RadetHead, Vec<f32>)> {
        let (mut heads, scales) = random_heads(dev, &[KernelOptions::default()])?;
        Ok((heads.remove(0), scales))
    }

    /// [`random_head`] packed for each of `opts`, with the same weights.
    fn random_heads(dev: &Device, opts: &[KernelOptions]) -> Result<(Vec<RadetHead>, Vec<f32>)> {
        let (ci, f, nc, levels) = (19, 35, 3, 2);
        let cfg = HeadConfig {
            num_classes: nc,
            in_channels: ci,
            feat_channels: f,
            stacked_convs: 2,
            gn_groups: 7,
            strides: vec![8, 16],
            octave_base_scale: 8.0,
            normalizer: 0.125,
        };
        let mut m = HashMap::new();
        let mut put = |k: String, t: Tensor| {
            m.insert(k, t);
        };
        for tower in ["cls_convs", "reg_convs"] {
            for i in 0..2 {
                let in_c = if i == 0 { ci } else { f };
                let p = format!("{tower}.{i}");
                put(
                    format!("{p}.conv.weight"),
                    Tensor::randn(0f32, 0.2, (f, in_c, 3, 3), dev)?,
                );
                put(format!("{p}.gn.weight"), Tensor::randn(1f32, 0.1, f, dev)?);
                put(format!("{p}.gn.bias"), Tensor::randn(0f32, 0.1, f, dev)?);
            }
        }
        for (name, out) in [("atss_cls", nc), ("atss_reg", 4), ("atss_centerness", 1)] {
            put(
                format!("{name}.weight"),
                Tensor::randn(0f32, 0.2, (out, f, 3, 3), dev)?,
            );
            put(format!("{name}.bias"), Tensor::randn(0f32, 0.5, out, dev)?);
        }
        let scales = vec![0.7f32, 1.3];
        for (l, &s) in scales.iter().enumerate() {
            put(format!("scales.{l}.scale"), Tensor::new(s, dev)?);
        }
        let vb = VarBuilder::from_tensors(m, DType::F32, dev);
        let heads = opts
            .iter()
            .map(|o| RadetHead::with_options(&cfg, levels, vb.clone(), o))
            .collect::<Result<_>>()?;
        Ok((heads, scales))
    }

    #[test]
    fn fused_reg_iou_matches_separate_convs() -> Result<()> {
        let dev = Device::Cpu;
        let (head, scales) = random_head(&dev)?;
        for (b, h, w) in [(1, 13, 7), (2, 7, 13), (1, 1, 1)] {
            let x = Tensor::randn(0f32, 1.0, (b, 19, h, w), &dev)?;
            for (l, &scale) in scales.iter().enumerate() {
                let (c, r) = head.towers(&x)?;
                let (reg, iou) = head.reg_iou(&r, scale)?;
                assert_eq!(reg.dims(), [b, 4, h, w]);
                assert_eq!(iou.dims(), [b, 1, h, w]);
                assert!(reg.is_contiguous() && iou.is_contiguous());
                // Against the two fast convs, and against candle's own conv2d.
                let (reg_sep, iou_sep) = head.reg_iou_separate(&r, scale)?;
                let reg_ref = head
                    .atss_reg()
                    .forward_candle(&r, None)?
                    .affine(scale as f64, 0.)?
                    .relu()?;
                let iou_ref = head.atss_centerness().forward_candle(&r, None)?;
                for (got, want) in [
                    (&reg, &reg_sep),
                    (&iou, &iou_sep),
                    (&reg, &reg_ref),
                    (&iou, &iou_ref),
                ] {
                    let d = max_abs(&(got - want)?);
                    let m = max_abs(want).max(1.0);
                    assert!(d <= 1e-5 * m, "{b}x{h}x{w} level {l}: diff {d}, max {m}");
                }
                // forward_level is the towers, atss_cls and the fused conv.
                let (cls_l, reg_l, iou_l) = head.forward_level(&x, l)?;
                assert_eq!(max_abs(&(cls_l - head.atss_cls().forward(&c)?)?), 0.0);
                assert_eq!(max_abs(&(reg_l - &reg)?), 0.0);
                assert_eq!(max_abs(&(iou_l - &iou)?), 0.0);
            }
        }
        assert!(head
            .forward_level(&Tensor::zeros((1, 19, 3, 3), DType::F32, &dev)?, 2)
            .is_err());
        Ok(())
    }

    /// All levels at once (the towers and `atss_cls` as one convolution per
    /// layer) against each level alone.
    #[test]
    fn levels_at_once_match_each_level_alone() -> Result<()> {
        let dev = Device::Cpu;
        let no_levels = KernelOptions {
            levels: false,
            ..Default::default()
        };
        let (heads, _) = random_heads(&dev, &[KernelOptions::default(), no_levels])?;
        let (head, per_level) = (&heads[0], &heads[1]);
        assert!(!per_level.runs_levels());
        for b in [1, 2] {
            let feats = [
                Tensor::randn(0f32, 1.0, (b, 19, 13, 17), &dev)?,
                Tensor::randn(0f32, 1.0, (b, 19, 1, 9), &dev)?,
            ];
            let got = head.forward(&feats)?;
            let want = per_level.forward(&feats)?;
            let (tc, tr) = head.towers_levels(&feats)?;
            for (l, x) in feats.iter().enumerate() {
                let (c, r) = head.towers(x)?;
                for (what, g, w) in [
                    ("cls tower", &tc[l], &c),
                    ("reg tower", &tr[l], &r),
                    ("cls", &got.cls[l], &want.cls[l]),
                    ("reg", &got.reg[l], &want.reg[l]),
                    ("iou", &got.iou[l], &want.iou[l]),
                ] {
                    assert_eq!(g.dims(), w.dims(), "{what} {l}");
                    let d = max_abs(&(g - w)?);
                    let m = max_abs(w).max(1.0);
                    assert!(d <= 1e-5 * m, "b{b} level {l} {what}: diff {d}, max {m}");
                }
            }
        }
        let mixed = [
            Tensor::zeros((1, 19, 4, 4), DType::F32, &dev)?,
            Tensor::zeros((2, 19, 2, 2), DType::F32, &dev)?,
        ];
        assert!(head.towers_levels(&mixed).is_err());
        Ok(())
    }

    #[test]
    fn fusing_mismatched_convs_is_an_error() -> Result<()> {
        let dev = Device::Cpu;
        let o = KernelOptions::default();
        let w = |o: usize| Tensor::randn(0f32, 1.0, (o, 8, 3, 3), &dev);
        let reg = ConvLayer::new(
            w(4)?,
            Some(Tensor::zeros(4, DType::F32, &dev)?),
            1,
            1,
            false,
        )?;
        let no_bias = ConvLayer::new(w(1)?, None, 1, 1, false)?;
        let strided = ConvLayer::new(
            w(1)?,
            Some(Tensor::zeros(1, DType::F32, &dev)?),
            2,
            1,
            false,
        )?;
        assert!(RadetHead::fuse_reg_iou(&reg, &no_bias, &o).is_err());
        assert!(RadetHead::fuse_reg_iou(&reg, &strided, &o).is_err());
        let ok = ConvLayer::new(w(1)?, Some(Tensor::ones(1, DType::F32, &dev)?), 1, 1, false)?;
        let fused = RadetHead::fuse_reg_iou(&reg, &ok, &o)?;
        assert_eq!(fused.channels(), (5, 8));
        Ok(())
    }
}
