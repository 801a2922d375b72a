//! [`PackedConvSum`]: two convolutions of different inputs summed onto
//! one output (a ResNet block's last conv plus its projection shortcut).

use candle_core::{bail, Result, Tensor};
#[cfg(target_arch = "x86_64")]
use candle_core::{CpuStorage, CustomOp2, Layout, Shape};

#[cfg(target_arch = "x86_64")]
use super::cpu::cpu_f32;
#[cfg(target_arch = "x86_64")]
use super::epilogue::Epilogue;
use super::packed::PackedConv;
#[cfg(target_arch = "x86_64")]
use super::packed::{Lowered, Packed};
#[cfg(target_arch = "x86_64")]
use super::ptr::per_image_output;

/// The sum of two convolutions of different inputs onto one output,
/// `relu?(conv₁(x₁) + conv₂(x₂) + b₁ + b₂)`: the ResNet bottleneck's last
/// 1x1 conv plus its projection shortcut.
///
/// With the microkernel this is one GEMM whose `K` runs over both inputs, so
/// the shortcut's output (up to 20 MB at 640x480) is never written and read
/// back; elsewhere it runs the second conv, then the first with the second's
/// output as its residual.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use candle_radet::kernels::{PackedConv, PackedConvSum};
///
/// let dev = Device::Cpu;
/// let main = PackedConv::new(&Tensor::randn(0f32, 1.0, (16, 4, 1, 1), &dev)?, None, 1, 0)?;
/// let short = PackedConv::new(&Tensor::randn(0f32, 1.0, (16, 8, 1, 1), &dev)?, None, 2, 0)?;
/// let sum = PackedConvSum::new(&main, &short)?;
/// let x1 = Tensor::randn(0f32, 1.0, (1, 4, 5, 6), &dev)?;
/// let x2 = Tensor::randn(0f32, 1.0, (1, 8, 10, 12), &dev)?;
/// let y = sum.forward(&x1, &x2, true)?;
/// assert_eq!(y.dims(), &[1, 16, 5, 6]);
/// # Ok::<(), candle_core::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct PackedConvSum {
    first: PackedConv,
    second: PackedConv,
    /// Both weights side by side (`[Co, K₁ + K₂]`) and the summed bias,
    /// when both convs run on the microkernel.
    #[cfg(target_arch = "x86_64")]
    fused: Option<(super::igemm::PackedA, Option<Vec<f32>>)>,
}

impl PackedConvSum {
    /// From two convs with the same number of output channels.
    pub fn new(first: &PackedConv, second: &PackedConv) -> Result<Self> {
        if first.c_out != second.c_out {
            bail!(
                "PackedConvSum: {} and {} output channels",
                first.c_out,
                second.c_out
            );
        }
        #[cfg(target_arch = "x86_64")]
        let fused = match (&first.packed, &second.packed) {
            (
                Some(Packed {
                    lowered: Lowered::Micro(a1),
                    bias: b1,
                }),
                Some(Packed {
                    lowered: Lowered::Micro(a2),
                    bias: b2,
                }),
            ) => {
                let bias = (b1.is_some() || b2.is_some()).then(|| {
                    let at = |b: &Option<Vec<f32>>, c: usize| b.as_ref().map_or(0.0, |b| b[c]);
                    (0..first.c_out).map(|c| at(b1, c) + at(b2, c)).collect()
                });
                super::igemm::PackedA::concat(a1, a2).map(|a| (a, bias))
            }
            _ => None,
        };
        // With the fused weights, only candle's path (fast path off, other
        // devices) uses the two convs: keep them without packed copies.
        #[cfg(target_arch = "x86_64")]
        let keep_packed = fused.is_none();
        #[cfg(not(target_arch = "x86_64"))]
        let keep_packed = true;
        let part = |c: &PackedConv| -> Result<PackedConv> {
            Ok(if keep_packed {
                c.clone()
            } else {
                PackedConv {
                    weight: Some(c.weight()?),
                    bias: c.bias.clone(),
                    packed: None,
                    opts: c.opts.clone(),
                    ..*c
                }
            })
        };
        Ok(Self {
            first: part(first)?,
            second: part(second)?,
            #[cfg(target_arch = "x86_64")]
            fused,
        })
    }

    /// The two convs.
    pub fn parts(&self) -> (&PackedConv, &PackedConv) {
        (&self.first, &self.second)
    }

    /// Whether the fused conv runs on AMX tiles. For tests and benchmarks.
    #[doc(hidden)]
    pub fn uses_amx(&self) -> bool {
        #[cfg(target_arch = "x86_64")]
        if let Some((a, _)) = &self.fused {
            return a.is_amx();
        }
        false
    }

    /// Whether the fast path runs both convs as the one fused conv (on the
    /// microkernel, for CPU f32 inputs).
    #[cfg(target_arch = "x86_64")]
    fn runs_fused(&self, x1: &Tensor, x2: &Tensor) -> bool {
        self.fused.is_some() && cpu_f32(x1) && cpu_f32(x2)
    }

    /// `relu?(conv₁(x1) + conv₂(x2) + biases)`; the two outputs must have
    /// the same shape.
    pub fn forward(&self, x1: &Tensor, x2: &Tensor, relu: bool) -> Result<Tensor> {
        #[cfg(target_arch = "x86_64")]
        if self.runs_fused(x1, x2) {
            let (b1, c1, h1, w1) = x1.dims4()?;
            let (b2, c2, h2, w2) = x2.dims4()?;
            if c1 != self.first.c_in || c2 != self.second.c_in {
                bail!(
                    "PackedConvSum: inputs have {c1} and {c2} channels, the weights expect {} and {}",
                    self.first.c_in,
                    self.second.c_in
                );
            }
            let o1 = self.first.out_hw(h1, w1)?;
            let o2 = self.second.out_hw(h2, w2)?;
            if b1 != b2 || o1 != o2 {
                bail!(
                    "PackedConvSum: outputs {b1}x{}x{} and {b2}x{}x{} differ",
                    o1.0,
                    o1.1,
                    o2.0,
                    o2.1
                );
            }
            let op = SumOp { sum: self, relu };
            return x1.contiguous()?.apply_op2_no_bwd(&x2.contiguous()?, &op);
        }
        let r = self.second.forward(x2, false, None)?;
        self.first.forward_add(x1, r, relu)
    }

    /// [`Self::forward`], then the 1x1 conv `next` on its result, as
    /// [`PackedConv::forward_add_then`] (band by band where it can).
    pub(crate) fn forward_then(
        &self,
        x1: &Tensor,
        x2: &Tensor,
        relu: bool,
        next: &PackedConv,
        next_relu: bool,
    ) -> Result<(Tensor, Tensor)> {
        #[cfg(target_arch = "x86_64")]
        if self.runs_fused(x1, x2) {
            let t = self.forward(x1, x2, relu)?;
            let y = next.forward(&t, next_relu, None)?;
            return Ok((t, y));
        }
        let r = self.second.forward(x2, false, None)?;
        self.first.forward_add_then(x1, r, relu, next, next_relu)
    }
}

/// The custom op of [`PackedConvSum`]: both inputs.
#[cfg(target_arch = "x86_64")]
struct SumOp<'a> {
    sum: &'a PackedConvSum,
    relu: bool,
}

#[cfg(target_arch = "x86_64")]
impl CustomOp2 for SumOp<'_> {
    fn name(&self) -> &'static str {
        "radet-conv2d-sum"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let Some((a, bias)) = &self.sum.fused else {
            bail!("PackedConvSum: weights were not packed for the microkernel");
        };
        let (x1, x2) = (
            super::cpu::contiguous_f32(s1, l1, "PackedConvSum: input")?,
            super::cpu::contiguous_f32(s2, l2, "PackedConvSum: input")?,
        );
        let (b, _, h1, w1) = l1.shape().dims4()?;
        let (_, _, h2, w2) = l2.shape().dims4()?;
        let (c1, c2) = (&self.sum.first, &self.sum.second);
        let (ho, wo) = c1.out_hw(h1, w1)?;
        let (g1, g2) = (c1.geom((h1, w1), (ho, wo)), c2.geom((h2, w2), (ho, wo)));
        let (in1, in2, out_img) = (c1.c_in * h1 * w1, c2.c_in * h2 * w2, c1.c_out * ho * wo);
        let epi = Epilogue {
            bias: bias.as_deref(),
            residual: None,
            relu: self.relu,
            n: ho * wo,
        };
        let t = c1.clock();
        // SAFETY: the fused weights exist only when both convs chose the
        // same microkernel (for an ISA the CPU has); `conv_parts` writes all
        // `out_img` elements of its image.
        let out = unsafe {
            per_image_output(b, out_img, |i, dst| {
                let parts = [
                    super::igemm::Part {
                        g: g1,
                        x: &x1[i * in1..(i + 1) * in1],
                    },
                    super::igemm::Part {
                        g: g2,
                        x: &x2[i * in2..(i + 1) * in2],
                    },
                ];
                super::igemm::conv_parts(&parts, a, dst.get(), epi)
            })
        };
        c1.record(&[c2], (h1, w1), (ho, wo), " (summed)", t);
        Ok((CpuStorage::F32(out), Shape::from((b, c1.c_out, ho, wo))))
    }
}
