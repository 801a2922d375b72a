//! How a model's layers are scheduled on the kernels: the model describes
//! its structure (residual blocks, tower layers shared by pyramid levels)
//! and hands it here; which convs run band by band together, which
//! buffers are written over, and whether levels run as one convolution are
//! decided here, from the [`KernelOptions`](super::KernelOptions) the
//! layers were packed with.

use candle_core::{bail, Result, Tensor};

use super::norm::FusedGroupNorm;
use super::packed::PackedConv;
use super::sum::PackedConvSum;

/// A conv and whether ReLU follows it.
#[derive(Clone, Copy, Debug)]
pub struct Step<'a> {
    pub conv: &'a PackedConv,
    pub relu: bool,
}

impl Step<'_> {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward(x, self.relu, None)
    }
}

/// One residual block: `convs` in order, the last one's output summed with
/// the shortcut (`shortcut` of the block's input, or the input itself)
/// before its ReLU. `summed`: the last conv and the shortcut fused into one
/// [`PackedConvSum`] (then used instead of the two).
#[derive(Clone, Debug)]
pub struct Residual<'a> {
    pub convs: Vec<Step<'a>>,
    pub shortcut: Option<Step<'a>>,
    pub summed: Option<&'a PackedConvSum>,
}

impl Residual<'_> {
    /// The block's first conv, if the previous block may run it on its
    /// output band by band ([`PackedConv::forward_add_then`]): a 1x1 conv
    /// of a block of at least two convs (a bottleneck's `conv1`).
    fn chainable_first(&self) -> Option<Step<'_>> {
        let first = *self.convs.first()?;
        let (_, _, kh, kw) = first.conv.dims();
        (self.convs.len() > 1 && (kh, kw) == (1, 1)).then_some(first)
    }
}

/// Runs residual `stages` (ResNet's layer1..4) on `x`; returns each
/// stage's output.
///
/// Where the options allow it ([`KernelOptions::chain`](super::KernelOptions::chain)),
/// a block's last conv and the next block's first 1x1 conv (across stage
/// boundaries too) run band by band, while the sum is in cache; and past a
/// stage's first block, a block's output is written over its input, which
/// nobody else holds. The results are the same bit for bit either way.
pub fn run_residual_stages(x: Tensor, stages: &[Vec<Residual>]) -> Result<Vec<Tensor>> {
    let mut x = x;
    let mut outs = Vec::with_capacity(stages.len());
    // The current block's first conv of `x`, run by the block before it.
    let mut y1: Option<Tensor> = None;
    for (s, stage) in stages.iter().enumerate() {
        for (i, block) in stage.iter().enumerate() {
            let next = match stage.get(i + 1) {
                Some(b) => Some(b),
                None => stages.get(s + 1).and_then(|st| st.first()),
            };
            let next = next
                .and_then(Residual::chainable_first)
                .filter(|n| n.conv.options().chain);
            // Past a stage's first block, `x` is the previous block's
            // output, held by nobody else (the stage outputs are cloned
            // below, after the last block).
            (x, y1) = run_block(block, &x, i > 0, y1.take(), next)?;
        }
        outs.push(x.clone());
    }
    Ok(outs)
}

/// One block, and `next` of its output if given. `x_is_scratch`: the
/// caller drops `x` unread and holds no other handle to its storage, so the
/// sum may be written over it. `y1`: the block's first conv of `x`, if the
/// previous block computed it.
fn run_block(
    block: &Residual,
    x: &Tensor,
    x_is_scratch: bool,
    y1: Option<Tensor>,
    next: Option<Step>,
) -> Result<(Tensor, Option<Tensor>)> {
    let Some((last, body)) = block.convs.split_last() else {
        bail!("residual block without convolutions");
    };
    let mut y = None;
    for (i, step) in body.iter().enumerate() {
        y = Some(match (i, y1.as_ref()) {
            (0, Some(y1)) => y1.clone(),
            (0, None) => step.forward(x)?,
            _ => step.forward(y.as_ref().unwrap_or(x))?,
        });
    }
    drop(y1);
    let y = y.unwrap_or_else(|| x.clone());
    if let Some(t) = block.summed {
        let out = match next {
            Some(n) => {
                let (out, y1) = t.forward_then(&y, x, last.relu, n.conv, n.relu)?;
                return Ok((out, Some(y1)));
            }
            None => t.forward(&y, x, last.relu)?,
        };
        return Ok((out, None));
    }
    let (conv, relu) = (last.conv, last.relu);
    let add_then = |acc: Tensor| match next {
        Some(n) => {
            let (t, y1) = conv.forward_add_then(&y, acc, relu, n.conv, n.relu)?;
            Ok((t, Some(y1)))
        }
        None => Ok((conv.forward_add(&y, acc, relu)?, None)),
    };
    match block.shortcut {
        Some(d) => add_then(d.forward(x)?),
        None if x_is_scratch => add_then(x.clone()),
        None => {
            let out = conv.forward(&y, relu, Some(x))?;
            let y1 = next.map(|n| n.forward(&out)).transpose()?;
            Ok((out, y1))
        }
    }
}

/// A conv then GroupNorm + ReLU: one layer of a head tower.
#[derive(Clone, Copy, Debug)]
pub struct TowerLayer<'a> {
    pub conv: &'a PackedConv,
    pub norm: &'a FusedGroupNorm,
}

/// Whether [`run_towers_levels`] runs `towers` on all levels at once: where
/// every conv runs as Winograd (CPUs without AVX-512) and the options allow
/// it ([`KernelOptions::levels`](super::KernelOptions::levels)).
pub fn levels_at_once(towers: &[&[TowerLayer]]) -> bool {
    let mut layers = towers.iter().flat_map(|t| t.iter()).peekable();
    layers.peek().is_some() && layers.all(|l| l.conv.options().levels && l.conv.runs_levels())
}

/// Several pyramid levels of `[B, C, h, w]` stored one after another per
/// image: `[B, Σ C·h·w]`, as the head's Winograd convolutions read and
/// write them when they run all levels at once.
#[derive(Clone, Debug)]
pub struct Stacked {
    pub x: Tensor,
    pub channels: usize,
    pub levels: Vec<(usize, usize)>,
}

impl Stacked {
    /// Stacks `feats` (the same batch and channels, any sizes).
    pub fn new(feats: &[Tensor]) -> Result<Self> {
        let Some(first) = feats.first() else {
            bail!("no levels to stack");
        };
        let (b, ci) = (first.dim(0)?, first.dim(1)?);
        let mut levels = Vec::with_capacity(feats.len());
        let mut flat = Vec::with_capacity(feats.len());
        for f in feats {
            let (fb, c, h, w) = f.dims4()?;
            if (fb, c) != (b, ci) {
                bail!("levels of {fb} images x {c} channels and {b} x {ci}");
            }
            levels.push((h, w));
            flat.push(f.reshape((b, c * h * w))?);
        }
        Ok(Self {
            x: Tensor::cat(&flat, 1)?,
            channels: ci,
            levels,
        })
    }

    /// The same levels with other data `x` of `channels` channels.
    pub fn with(&self, x: Tensor, channels: usize) -> Self {
        Self {
            x,
            channels,
            levels: self.levels.clone(),
        }
    }

    /// `conv` (then ReLU if `relu`) on every level at once.
    pub fn conv(&self, conv: &PackedConv, relu: bool) -> Result<Self> {
        let (co, ..) = conv.dims();
        Ok(self.with(conv.forward_levels(&self.x, &self.levels, relu)?, co))
    }

    /// One `[B, C, h, w]` per level: views of the stacked data.
    pub fn split(&self) -> Result<Vec<Tensor>> {
        super::levels::split_levels(&self.x, self.channels, &self.levels)
    }
}

/// Each tower of `towers` on all levels of `x` at once, one tower after
/// the other: each layer's Winograd GEMMs already keep all cores busy, and
/// towers side by side (`rayon::join`) ran no faster but held two sets of
/// the largest scratch buffers and feature maps (37 MB more at 640x480).
pub fn run_towers_levels(x: &Stacked, towers: [&[TowerLayer]; 2]) -> Result<[Stacked; 2]> {
    let tower = |layers: &[TowerLayer]| -> Result<Stacked> {
        let mut y = x.clone();
        for l in layers {
            let c = y.conv(l.conv, false)?;
            let n = l.norm.forward_levels(&c.x, &c.levels, true)?;
            y = c.with(n, c.channels);
        }
        Ok(y)
    };
    let (a, b) = (tower(towers[0]), tower(towers[1]));
    Ok([a?, b?])
}

/// Each tower of `towers` on one level `x`, side by side.
pub fn run_towers(x: &Tensor, towers: [&[TowerLayer]; 2]) -> Result<[Tensor; 2]> {
    let tower = |layers: &[TowerLayer]| -> Result<Tensor> {
        let mut y = x.clone();
        for l in layers {
            y = l.norm.forward(&l.conv.forward(&y, false, None)?, true)?;
        }
        Ok(y)
    };
    let (a, b) = rayon::join(|| tower(towers[0]), || tower(towers[1]));
    Ok([a?, b?])
}
