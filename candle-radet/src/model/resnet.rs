//! mmdet `ResNet` in "pytorch" style (stride on the 3x3 conv), eval mode:
//! BatchNorm uses its running statistics and is folded into the convs.
//!
//! Keys mirror the official checkpoint: `conv1`, `bn1`,
//! `layer{1..4}.{b}.conv{1,2,3}` / `bn{1,2,3}`, `downsample.{0,1}`.
//!
//! The blocks are plain `Module`s; [`ResNet::forward`] hands them to the
//! kernels' scheduler ([`plan::run_residual_stages`]) as [`plan::Residual`]s,
//! which chains a block's last conv with the next block's first one and
//! reuses buffers where the kernel options allow.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::conv::ConvLayer;
use crate::config::BackboneConfig;
use crate::kernels::{plan, KernelOptions, PackedConvSum};

/// `BasicBlock` (depth 18/34): 3x3 (stride) → 3x3, plus shortcut, then ReLU.
#[derive(Clone, Debug)]
pub struct BasicBlock {
    conv1: ConvLayer,
    conv2: ConvLayer,
    downsample: Option<ConvLayer>,
    /// conv2 and the projection shortcut as one summed conv.
    tail: Option<PackedConvSum>,
}

impl BasicBlock {
    fn new(
        vb: VarBuilder,
        (inplanes, planes, stride): (usize, usize, usize),
        opts: &KernelOptions,
    ) -> Result<Self> {
        let conv = |i: usize, cin, stride| {
            let (c, b) = (vb.pp(format!("conv{i}")), vb.pp(format!("bn{i}")));
            ConvLayer::load_bn(c, b, cin, planes, 3, stride, 1, true, opts)
        };
        let conv1 = conv(1, inplanes, stride)?;
        let conv2 = conv(2, planes, 1)?;
        let downsample = downsample(&vb, inplanes, planes, stride, opts)?;
        let tail = fused_tail(&conv2, downsample.as_ref())?;
        Ok(Self {
            conv1,
            conv2,
            downsample,
            tail,
        })
    }

    /// The block as the scheduler sees it.
    fn residual(&self) -> plan::Residual<'_> {
        plan::Residual {
            convs: vec![self.conv1.step(), self.conv2.step()],
            shortcut: self.downsample.as_ref().map(ConvLayer::step),
            summed: self.tail.as_ref(),
        }
    }
}

impl Module for BasicBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        run_one(self.residual(), x)
    }
}

/// `Bottleneck` (depth ≥ 50): 1x1 → 3x3 (stride) → 1x1 (×4), plus shortcut, then ReLU.
#[derive(Clone, Debug)]
pub struct Bottleneck {
    conv1: ConvLayer,
    conv2: ConvLayer,
    conv3: ConvLayer,
    downsample: Option<ConvLayer>,
    /// conv3 and the projection shortcut as one summed conv.
    tail: Option<PackedConvSum>,
}

impl Bottleneck {
    const EXPANSION: usize = 4;

    fn new(
        vb: VarBuilder,
        (inplanes, planes, stride): (usize, usize, usize),
        opts: &KernelOptions,
    ) -> Result<Self> {
        let out = planes * Self::EXPANSION;
        let conv = |i: usize, cin, cout, k, stride, pad| {
            let (c, b) = (vb.pp(format!("conv{i}")), vb.pp(format!("bn{i}")));
            ConvLayer::load_bn(c, b, cin, cout, k, stride, pad, true, opts)
        };
        let conv1 = conv(1, inplanes, planes, 1, 1, 0)?;
        let conv2 = conv(2, planes, planes, 3, stride, 1)?;
        let conv3 = conv(3, planes, out, 1, 1, 0)?;
        let downsample = downsample(&vb, inplanes, out, stride, opts)?;
        let tail = fused_tail(&conv3, downsample.as_ref())?;
        Ok(Self {
            conv1,
            conv2,
            conv3,
            downsample,
            tail,
        })
    }

    /// The block as the scheduler sees it.
    fn residual(&self) -> plan::Residual<'_> {
        plan::Residual {
            convs: vec![self.conv1.step(), self.conv2.step(), self.conv3.step()],
            shortcut: self.downsample.as_ref().map(ConvLayer::step),
            summed: self.tail.as_ref(),
        }
    }
}

impl Module for Bottleneck {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        run_one(self.residual(), x)
    }
}

/// One block alone through the scheduler.
fn run_one(block: plan::Residual, x: &Tensor) -> Result<Tensor> {
    let mut out = plan::run_residual_stages(x.clone(), &[vec![block]])?;
    Ok(out.remove(0))
}
/// The block's last conv and its projection shortcut fused into one summed
/// conv, so the shortcut's output is never written and read back.
///
/// Only for unstrided shortcuts (R50+ layer1, whose shortcut output is the
/// largest, 20 MB at 640x480): measured in the network, fusing saved ~3.5 of
/// ~20 ms there, while on the strided shortcuts of layers 2–4 it gained
/// nothing or lost up to a few ms.
fn fused_tail(last: &ConvLayer, shortcut: Option<&ConvLayer>) -> Result<Option<PackedConvSum>> {
    match shortcut {
        Some(d) if d.stride() == 1 && last.relu() && !d.relu() => {
            Ok(Some(PackedConvSum::new(last.packed(), d.packed())?))
        }
        _ => Ok(None),
    }
}

/// The 1x1 (strided) conv + BN shortcut mmdet adds when the shape changes.
fn downsample(
    vb: &VarBuilder,
    inplanes: usize,
    out: usize,
    stride: usize,
    opts: &KernelOptions,
) -> Result<Option<ConvLayer>> {
    if stride == 1 && inplanes == out {
        return Ok(None);
    }
    let d = vb.pp("downsample");
    ConvLayer::load_bn(
        d.pp("0"),
        d.pp("1"),
        inplanes,
        out,
        1,
        stride,
        0,
        false,
        opts,
    )
    .map(Some)
}

/// One residual block of either kind (boxed: a bottleneck holds four packed
/// convolutions, a basic block two).
#[derive(Clone, Debug)]
pub enum Block {
    Basic(Box<BasicBlock>),
    Bottleneck(Box<Bottleneck>),
}

impl Block {
    /// The block as the scheduler sees it.
    pub fn residual(&self) -> plan::Residual<'_> {
        match self {
            Block::Basic(b) => b.residual(),
            Block::Bottleneck(b) => b.residual(),
        }
    }
}

impl Module for Block {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        run_one(self.residual(), x)
    }
}

/// The ResNet backbone; [`ResNet::forward`] returns C2..C5 (strides 4..32).
#[derive(Clone, Debug)]
pub struct ResNet {
    stem: ConvLayer,
    layers: Vec<Vec<Block>>,
    /// Whether the stem's max pool runs on the fast kernel.
    fast: bool,
}

impl ResNet {
    /// Builds from `vb` = the `backbone` prefix, for the default
    /// [`KernelOptions`].
    pub fn new(cfg: &BackboneConfig, vb: VarBuilder) -> Result<Self> {
        Self::with_options(cfg, vb, &KernelOptions::default())
    }

    /// [`Self::new`], with the layers packed for the kernels `opts` selects.
    pub fn with_options(
        cfg: &BackboneConfig,
        vb: VarBuilder,
        opts: &KernelOptions,
    ) -> Result<Self> {
        let blocks = cfg
            .stage_blocks()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let base = cfg.base_channels;
        let stem = ConvLayer::load_bn(vb.pp("conv1"), vb.pp("bn1"), 3, base, 7, 2, 3, true, opts)?;
        let mut inplanes = base;
        let mut layers = Vec::with_capacity(4);
        for (i, &n) in blocks.iter().enumerate() {
            let planes = base << i;
            let stage_stride = if i == 0 { 1 } else { 2 };
            let lvb = vb.pp(format!("layer{}", i + 1));
            let mut stage = Vec::with_capacity(n);
            for b in 0..n {
                let stride = if b == 0 { stage_stride } else { 1 };
                let bvb = lvb.pp(b.to_string());
                let shape = (inplanes, planes, stride);
                if cfg.bottleneck() {
                    let b = Bottleneck::new(bvb, shape, opts)?;
                    stage.push(Block::Bottleneck(Box::new(b)));
                    inplanes = planes * Bottleneck::EXPANSION;
                } else {
                    stage.push(Block::Basic(Box::new(BasicBlock::new(bvb, shape, opts)?)));
                    inplanes = planes;
                }
            }
            layers.push(stage);
        }
        Ok(Self {
            stem,
            layers,
            fast: opts.fast,
        })
    }

    /// Stem: conv 7x7/2 → (BN) → ReLU → max-pool 3x3/2 pad 1.
    pub fn stem(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.stem.forward(x)?;
        if self.fast {
            crate::kernels::max_pool2d(&x, 3, 2, 1)
        } else {
            crate::kernels::max_pool2d_candle(&x, 3, 2, 1)
        }
    }

    /// C2..C5.
    pub fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let x = self.stem(x)?;
        let stages: Vec<Vec<plan::Residual>> = self
            .layers
            .iter()
            .map(|stage| stage.iter().map(Block::residual).collect())
            .collect();
        plan::run_residual_stages(x, &stages)
    }
}
