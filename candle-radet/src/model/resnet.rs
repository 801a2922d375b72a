//! mmdet `ResNet` in "pytorch" style (stride on the 3x3 conv), eval mode:
//! BatchNorm uses its running statistics and is folded into the convs.
//!
//! Keys mirror the official checkpoint: `conv1`, `bn1`,
//! `layer{1..4}.{b}.conv{1,2,3}` / `bn{1,2,3}`, `downsample.{0,1}`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::conv::ConvLayer;
use crate::config::BackboneConfig;
use crate::kernels::PackedConvSum;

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
    fn new(vb: VarBuilder, inplanes: usize, planes: usize, stride: usize) -> Result<Self> {
        let conv1 = ConvLayer::load_bn(
            vb.pp("conv1"),
            vb.pp("bn1"),
            inplanes,
            planes,
            3,
            stride,
            1,
            true,
        )?;
        let conv2 =
            ConvLayer::load_bn(vb.pp("conv2"), vb.pp("bn2"), planes, planes, 3, 1, 1, true)?;
        let downsample = downsample(&vb, inplanes, planes, stride)?;
        let tail = fused_tail(&conv2, downsample.as_ref())?;
        Ok(Self {
            conv1,
            conv2,
            downsample,
            tail,
        })
    }

    /// The block; `x_is_scratch`: see [`Block::run_then`].
    fn run(&self, x: &Tensor, x_is_scratch: bool) -> Result<Tensor> {
        if let Some(t) = &self.tail {
            return t.forward(&self.conv1.forward(x)?, x, true);
        }
        let y = self.conv1.forward(x)?;
        let (out, _) = last_conv(
            &self.conv2,
            &y,
            x,
            self.downsample.as_ref(),
            x_is_scratch,
            None,
        )?;
        Ok(out)
    }
}

impl Module for BasicBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.run(x, false)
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

    fn new(vb: VarBuilder, inplanes: usize, planes: usize, stride: usize) -> Result<Self> {
        let out = planes * Self::EXPANSION;
        let conv1 = ConvLayer::load_bn(
            vb.pp("conv1"),
            vb.pp("bn1"),
            inplanes,
            planes,
            1,
            1,
            0,
            true,
        )?;
        let conv2 = ConvLayer::load_bn(
            vb.pp("conv2"),
            vb.pp("bn2"),
            planes,
            planes,
            3,
            stride,
            1,
            true,
        )?;
        let conv3 = ConvLayer::load_bn(vb.pp("conv3"), vb.pp("bn3"), planes, out, 1, 1, 0, true)?;
        let downsample = downsample(&vb, inplanes, out, stride)?;
        let tail = fused_tail(&conv3, downsample.as_ref())?;
        Ok(Self {
            conv1,
            conv2,
            conv3,
            downsample,
            tail,
        })
    }

    /// The block; `x_is_scratch`, `y1` and `next`: see [`Block::run_then`].
    fn run_then(
        &self,
        x: &Tensor,
        x_is_scratch: bool,
        y1: Option<Tensor>,
        next: Option<&ConvLayer>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let y1 = match y1 {
            Some(y1) => y1,
            None => self.conv1.forward(x)?,
        };
        let y = self.conv2.forward(&y1)?;
        drop(y1);
        match (&self.tail, next) {
            (Some(t), Some(n)) => {
                let (out, y1) = t.forward_then(&y, x, true, n.packed(), n.relu())?;
                Ok((out, Some(y1)))
            }
            (Some(t), None) => Ok((t.forward(&y, x, true)?, None)),
            (None, _) => last_conv(
                &self.conv3,
                &y,
                x,
                self.downsample.as_ref(),
                x_is_scratch,
                next,
            ),
        }
    }
}

impl Module for Bottleneck {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.run_then(x, false, None, None)?.0)
    }
}

/// A block's last conv of `y` plus its shortcut of the block input `x`. The
/// sum is written over the shortcut's output (ours) or, if `x_is_scratch`,
/// over `x` itself, where the conv's lowering can accumulate
/// ([`ConvLayer::forward_add`]): no fresh output, whose page faults cost
/// more than the GEMM in ResNet's layer1. With `next`, also `next` of the
/// sum, band by band where it can ([`ConvLayer::forward_add_then`]).
fn last_conv(
    last: &ConvLayer,
    y: &Tensor,
    x: &Tensor,
    shortcut: Option<&ConvLayer>,
    x_is_scratch: bool,
    next: Option<&ConvLayer>,
) -> Result<(Tensor, Option<Tensor>)> {
    match shortcut {
        Some(d) => last.forward_add_then(y, d.forward(x)?, next),
        None if x_is_scratch => last.forward_add_then(y, x.clone(), next),
        None => {
            let out = last.forward_with_residual(y, x)?;
            let y1 = next.map(|n| n.forward(&out)).transpose()?;
            Ok((out, y1))
        }
    }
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
) -> Result<Option<ConvLayer>> {
    if stride == 1 && inplanes == out {
        return Ok(None);
    }
    let d = vb.pp("downsample");
    ConvLayer::load_bn(d.pp("0"), d.pp("1"), inplanes, out, 1, stride, 0, false).map(Some)
}

/// One residual block of either kind (boxed: a bottleneck holds four packed
/// convolutions, a basic block two).
#[derive(Clone, Debug)]
pub enum Block {
    Basic(Box<BasicBlock>),
    Bottleneck(Box<Bottleneck>),
}

impl Block {
    /// The block, and `next` of its output if given (see below).
    ///
    /// `x_is_scratch`: the caller will drop `x` unread and holds no other
    /// handle to its storage, so the result may be written over it. `y1`:
    /// this block's first conv of `x`, if the previous block computed it
    /// (as its `next`). `next`: the following block's first conv
    /// ([`Self::first_conv`]), run on the output together with this block's
    /// last conv, band by band, while the output is in cache.
    fn run_then(
        &self,
        x: &Tensor,
        x_is_scratch: bool,
        y1: Option<Tensor>,
        next: Option<&ConvLayer>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        match self {
            Block::Basic(b) => {
                debug_assert!(y1.is_none() && next.is_none(), "basic blocks do not chain");
                Ok((b.run(x, x_is_scratch)?, None))
            }
            Block::Bottleneck(b) => b.run_then(x, x_is_scratch, y1, next),
        }
    }

    /// The 1x1 conv that starts a bottleneck (what [`Self::run_then`] can
    /// take as `y1`); basic blocks start with a 3x3 conv and do not chain.
    fn first_conv(&self) -> Option<&ConvLayer> {
        match self {
            Block::Basic(_) => None,
            Block::Bottleneck(b) => Some(&b.conv1),
        }
    }
}

impl Module for Block {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.run_then(x, false, None, None)?.0)
    }
}

/// The ResNet backbone; [`ResNet::forward`] returns C2..C5 (strides 4..32).
#[derive(Clone, Debug)]
pub struct ResNet {
    stem: ConvLayer,
    layers: Vec<Vec<Block>>,
}

impl ResNet {
    /// Builds from `vb` = the `backbone` prefix.
    pub fn new(cfg: &BackboneConfig, vb: VarBuilder) -> Result<Self> {
        let blocks = cfg
            .stage_blocks()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let base = cfg.base_channels;
        let stem = ConvLayer::load_bn(vb.pp("conv1"), vb.pp("bn1"), 3, base, 7, 2, 3, true)?;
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
                if cfg.bottleneck() {
                    stage.push(Block::Bottleneck(Box::new(Bottleneck::new(
                        bvb, inplanes, planes, stride,
                    )?)));
                    inplanes = planes * Bottleneck::EXPANSION;
                } else {
                    stage.push(Block::Basic(Box::new(BasicBlock::new(
                        bvb, inplanes, planes, stride,
                    )?)));
                    inplanes = planes;
                }
            }
            layers.push(stage);
        }
        Ok(Self { stem, layers })
    }

    /// Stem: conv 7x7/2 → (BN) → ReLU → max-pool 3x3/2 pad 1.
    pub fn stem(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.stem.forward(x)?;
        crate::kernels::max_pool2d(&x, 3, 2, 1)
    }

    /// C2..C5.
    pub fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let mut x = self.stem(x)?;
        let mut outs = Vec::with_capacity(4);
        // The current block's first conv, run by the block before it.
        let mut y1 = None;
        let chain = crate::kernels::chain_on();
        for (s, stage) in self.layers.iter().enumerate() {
            for (i, block) in stage.iter().enumerate() {
                // The next block's first conv, in this stage or the next.
                let next = match stage.get(i + 1) {
                    Some(b) => Some(b),
                    None => self.layers.get(s + 1).and_then(|st| st.first()),
                };
                let next = next.filter(|_| chain).and_then(Block::first_conv);
                // Past a stage's first block, `x` is the previous block's
                // output, held by nobody else (the stage outputs are cloned
                // below, after the last block).
                (x, y1) = block.run_then(&x, i > 0, y1.take(), next)?;
            }
            outs.push(x.clone());
        }
        Ok(outs)
    }
}
