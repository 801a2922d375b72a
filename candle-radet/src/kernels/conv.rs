//! The tensor-level entry points of [`PackedConv`] and the candle custom
//! ops they run: one conv (with a residual), one accumulating onto a buffer
//! the caller owns, one followed by the next 1x1 conv band by band, and one
//! over several pyramid levels at once.
//!
//! Outputs are not zeroed before the kernels write them: fresh pages cost
//! the kernel a zeroing pass (~21% of the network time otherwise). For the
//! same reason a residual block's last conv can accumulate onto a buffer
//! the model owns instead of allocating ([`PackedConv::forward_add`]), and
//! the next block's first 1x1 conv can run on each band of that sum as
//! soon as it is formed ([`PackedConv::forward_add_then`]), before the band
//! leaves the cache.

use std::cell::RefCell;

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, InplaceOp2, Layout, Module, Result, Shape, Tensor,
};
use rayon::prelude::*;

use super::cpu::{contiguous_f32, cpu_f32};
use super::epilogue::Epilogue;
use super::im2col::{band, band_count, GemmConv};
use super::packed::PackedConv;
use super::ptr::{per_image_output, uninit_output, SendPtr};
use super::winograd::Level;

impl PackedConv {
    /// `relu(conv(x) + bias + residual)` for `x` of shape `[B, Ci, H, W]`.
    ///
    /// `residual`, if given, must have the output's shape `[B, Co, Ho, Wo]`;
    /// it is added before the ReLU (the ResNet bottleneck's tail).
    pub fn forward(&self, x: &Tensor, relu: bool, residual: Option<&Tensor>) -> Result<Tensor> {
        let (_, c_in, _, _) = x.dims4()?;
        if c_in != self.c_in {
            bail!(
                "PackedConv: input has {c_in} channels, the weight expects {}",
                self.c_in
            );
        }
        let fast = self.packed.is_some() && cpu_f32(x) && residual.is_none_or(cpu_f32);
        if fast {
            let x = x.contiguous()?;
            let op = ConvOp { conv: self, relu };
            match residual {
                None => x.apply_op1_no_bwd(&op),
                Some(r) => x.apply_op2_no_bwd(&r.contiguous()?, &op),
            }
        } else {
            self.forward_candle(x, relu, residual)
        }
    }

    /// `relu(acc + conv(x) + bias)`, written into `acc`'s buffer where the
    /// fast path can (the `gemm` lowering of 1x1 and strided convs, whose
    /// GEMM then accumulates onto `acc`); elsewhere the same as
    /// `forward(x, relu, Some(&acc))`.
    ///
    /// This saves the output allocation of a residual block's last conv:
    /// the fresh pages of a 20 MB output cost more page faults than its
    /// GEMM costs time. The sums are in the order `(acc + conv) + bias`.
    ///
    /// The caller must hold no other handle to `acc`'s storage (a clone of
    /// `acc` would see the result): hence crate-private.
    pub(crate) fn forward_add(&self, x: &Tensor, acc: Tensor, relu: bool) -> Result<Tensor> {
        let in_place = self.gemm().is_some_and(GemmConv::accumulates)
            && cpu_f32(x)
            && cpu_f32(&acc)
            && acc.is_contiguous();
        if !in_place {
            return self.forward(x, relu, Some(&acc));
        }
        acc.inplace_op2(&x.contiguous()?, &AccOp { conv: self, relu })?;
        Ok(acc)
    }

    /// [`Self::forward_add`], then the 1x1 conv `next` on its result:
    /// `(t, relu?(next(t) + bias'))` with `t` written over `acc`.
    ///
    /// Where both are stride-1 1x1 convs on the `gemm` lowering and the
    /// image is cut into bands, each band goes through both GEMMs on one
    /// core while its part of `t` is still in cache. A ResNet block's last
    /// conv and the next block's first one then read and write the 10-20 MB
    /// maps of layers 1-2 once instead of twice. Elsewhere the two run one
    /// after the other; the results are the same either way, bit for bit.
    ///
    /// As with [`Self::forward_add`], nobody else may hold `acc`'s storage.
    pub(crate) fn forward_add_then(
        &self,
        x: &Tensor,
        acc: Tensor,
        relu: bool,
        next: &PackedConv,
        next_relu: bool,
    ) -> Result<(Tensor, Tensor)> {
        let fused = self.banded_pointwise()
            && next.banded_pointwise()
            && next.c_in == self.c_out
            && cpu_f32(x)
            && cpu_f32(&acc)
            && acc.is_contiguous();
        if !fused {
            let t = self.forward_add(x, acc, relu)?;
            let y = next.forward(&t, next_relu, None)?;
            return Ok((t, y));
        }
        let op = AddThenOp {
            first: self,
            relu,
            next,
            next_relu,
            out: RefCell::new(None),
        };
        acc.inplace_op2(&x.contiguous()?, &op)?;
        let (y, shape) = op.out.into_inner().expect("the op stores its output");
        Ok((acc, Tensor::from_vec(y, shape, &candle_core::Device::Cpu)?))
    }

    /// Whether this conv runs as `GemmConv::pointwise` bands: 1x1, stride
    /// 1, no padding, on the `gemm` lowering.
    fn banded_pointwise(&self) -> bool {
        self.gemm().is_some_and(GemmConv::banded_pointwise)
    }

    /// The output size for input shape `x`, after checking `x`'s channels
    /// and that `residual` (or the accumulator) has the output's shape.
    pub(super) fn check_shapes(
        &self,
        x: &Shape,
        residual: Option<&Shape>,
    ) -> Result<(usize, usize)> {
        let (b, ci, h, w) = x.dims4()?;
        if ci != self.c_in {
            bail!(
                "PackedConv: input has {ci} channels, the weight expects {}",
                self.c_in
            );
        }
        let (ho, wo) = self.out_hw(h, w)?;
        if let Some(r) = residual {
            if r.dims() != [b, self.c_out, ho, wo] {
                bail!(
                    "PackedConv: residual shape {:?} does not match the output {:?}",
                    r.dims(),
                    [b, self.c_out, ho, wo]
                );
            }
        }
        Ok((ho, wo))
    }

    /// Whether [`Self::forward_levels`] runs its levels as one convolution
    /// (the fast path's Winograd lowering) rather than one by one.
    pub(crate) fn runs_levels(&self) -> bool {
        self.uses_winograd()
    }

    /// `relu?(conv(x) + bias)` for several images of different sizes
    /// ("levels", `levels[l] = (h, w)`), each batch item's stored one after
    /// another: `x` is `[B, Σ Ci·h·w]` (level 0's `[Ci, h, w]`, then level
    /// 1's, ...), the result `[B, Σ Co·h·w]` in the same order.
    ///
    /// Where [`Self::runs_levels`], all levels' tiles are the columns of one
    /// set of Winograd GEMMs: a small level then costs its share of the
    /// multiply-adds, not a pass over the weights and a fork-join per GEMM.
    /// Elsewhere each level runs through [`Self::forward`].
    pub(crate) fn forward_levels(
        &self,
        x: &Tensor,
        levels: &[(usize, usize)],
        relu: bool,
    ) -> Result<Tensor> {
        if self.runs_levels() && cpu_f32(x) {
            // (The op checks the shape against the levels.)
            let op = LevelsOp {
                conv: self,
                levels,
                relu,
            };
            return x.contiguous()?.apply_op1_no_bwd(&op);
        }
        super::levels::map_levels(x, self.c_in, levels, "PackedConv", |xl| {
            self.forward(xl, relu, None)
        })
    }

    /// The same computation with candle's own ops (the reference, and the
    /// path for other devices and dtypes).
    pub fn forward_candle(
        &self,
        x: &Tensor,
        relu: bool,
        residual: Option<&Tensor>,
    ) -> Result<Tensor> {
        let mut y = x.conv2d(&self.weight()?, self.padding, self.stride, 1, 1)?;
        if let Some(b) = &self.bias {
            y = y.broadcast_add(&b.reshape((1, self.c_out, 1, 1))?)?;
        }
        if let Some(r) = residual {
            y = (y + r)?;
        }
        if relu {
            y = y.relu()?;
        }
        Ok(y)
    }
}

/// Without ReLU or residual, so it can stand in for a candle conv layer.
impl Module for PackedConv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        PackedConv::forward(self, x, false, None)
    }
}

/// The custom op: the input (and, as a second argument, the residual).
struct ConvOp<'a> {
    conv: &'a PackedConv,
    relu: bool,
}

impl ConvOp<'_> {
    fn run(
        &self,
        x: &[f32],
        xl: &Layout,
        residual: Option<(&[f32], &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let c = self.conv;
        let Some(p) = &c.packed else {
            bail!("PackedConv: weights were not packed for the CPU");
        };
        let (b, ci, h, w) = xl.shape().dims4()?;
        let (ho, wo) = c.check_shapes(xl.shape(), residual.map(|(_, rl)| rl.shape()))?;
        let out_shape = Shape::from((b, c.c_out, ho, wo));
        let (in_img, out_img) = (ci * h * w, c.c_out * ho * wo);
        let t = c.clock();
        if let Some(tr) = c.transformed() {
            // Winograd: its weights transformed once for the batch.
            let level = [Level { x: 0, out: 0, h, w }];
            let epi = |i: usize| Epilogue {
                bias: p.bias.as_deref(),
                residual: residual.map(|(r, _)| &r[i * out_img..(i + 1) * out_img]),
                relu: self.relu,
                n: ho * wo,
            };
            // SAFETY: `conv_batch` writes all `out_img` elements of each
            // image, a fresh buffer aliasing neither the input nor the
            // residual (stride 1, padding 1: `Ho, Wo = H, W`).
            let out = unsafe {
                uninit_output(b * out_img, |dst| {
                    super::winograd::conv_batch(
                        tr,
                        (x, in_img),
                        &level,
                        (dst.get(), out_img),
                        b,
                        epi,
                    )
                })
            };
            let how = if residual.is_some() { "+residual" } else { "" };
            c.record(&[], (h, w), (ho, wo), how, t);
            return Ok((CpuStorage::F32(out), out_shape));
        }
        // SAFETY: `run_image` writes all `out_img` elements of its image,
        // a fresh buffer aliasing neither the input nor the residual.
        let out = unsafe {
            per_image_output(b, out_img, |i, dst| {
                c.run_image(
                    p,
                    &x[i * in_img..(i + 1) * in_img],
                    (h, w),
                    dst,
                    (ho, wo),
                    residual.map(|(r, _)| &r[i * out_img..(i + 1) * out_img]),
                    self.relu,
                    false,
                )
            })
        };
        let how = if residual.is_some() { "+residual" } else { "" };
        c.record(&[], (h, w), (ho, wo), how, t);
        Ok((CpuStorage::F32(out), out_shape))
    }
}

impl CustomOp1 for ConvOp<'_> {
    fn name(&self) -> &'static str {
        "radet-conv2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run(contiguous_f32(s, l, "PackedConv: input")?, l, None)
    }
}

impl CustomOp2 for ConvOp<'_> {
    fn name(&self) -> &'static str {
        "radet-conv2d-residual"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let r = contiguous_f32(s2, l2, "PackedConv: residual")?;
        self.run(
            contiguous_f32(s1, l1, "PackedConv: input")?,
            l1,
            Some((r, l2)),
        )
    }
}

/// The in-place op of [`PackedConv::forward_add`]: the accumulator is the
/// destination, the input the source.
struct AccOp<'a> {
    conv: &'a PackedConv,
    relu: bool,
}

impl InplaceOp2 for AccOp<'_> {
    fn name(&self) -> &'static str {
        "radet-conv2d-accumulate"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let c = self.conv;
        let Some(p) = c
            .packed
            .as_ref()
            .filter(|_| c.gemm().is_some_and(GemmConv::accumulates))
        else {
            bail!("PackedConv: this convolution cannot accumulate in place");
        };
        let x = contiguous_f32(s2, l2, "PackedConv: input")?;
        let (b, ci, h, w) = l2.shape().dims4()?;
        let (ho, wo) = c.check_shapes(l2.shape(), Some(l1.shape()))?;
        let acc = accumulator(s1, l1)?;
        let (in_img, out_img) = (ci * h * w, c.c_out * ho * wo);
        let t = c.clock();
        for i in 0..b {
            let dst = SendPtr(acc[i * out_img..].as_mut_ptr());
            // SAFETY: image `i` of the accumulator, which this op holds
            // mutably; the input is another tensor's storage.
            unsafe {
                c.run_image(
                    p,
                    &x[i * in_img..(i + 1) * in_img],
                    (h, w),
                    dst,
                    (ho, wo),
                    None,
                    self.relu,
                    true,
                )
            };
        }
        c.record(&[], (h, w), (ho, wo), "+accumulate", t);
        Ok(())
    }
}

/// The elements of an in-place op's accumulator (its destination), which
/// must be contiguous f32.
pub(super) fn accumulator<'s>(s: &'s mut CpuStorage, l: &Layout) -> Result<&'s mut [f32]> {
    let CpuStorage::F32(acc) = s else {
        bail!("PackedConv: the accumulator is not f32");
    };
    let Some((start, end)) = l.contiguous_offsets() else {
        bail!("PackedConv: the accumulator is not contiguous");
    };
    Ok(&mut acc[start..end])
}

/// The in-place op of [`PackedConv::forward_add_then`]: the accumulator is
/// the destination, the input the source; `next`'s output is stored in
/// `out` (with its shape).
struct AddThenOp<'a> {
    first: &'a PackedConv,
    relu: bool,
    next: &'a PackedConv,
    next_relu: bool,
    out: RefCell<Option<(Vec<f32>, Shape)>>,
}

impl<'a> InplaceOp2 for AddThenOp<'a> {
    fn name(&self) -> &'static str {
        "radet-conv2d-accumulate-then-1x1"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let (c1, c2) = (self.first, self.next);
        let (Some(p1), Some(p2)) = (&c1.packed, &c2.packed) else {
            bail!("PackedConv: weights were not packed for the CPU");
        };
        let (Some(g1), Some(g2)) = (c1.gemm(), c2.gemm()) else {
            bail!("PackedConv: chained convolutions must run on the gemm lowering");
        };
        let x = contiguous_f32(s2, l2, "PackedConv: input")?;
        let (b, _, h, w) = l2.shape().dims4()?;
        c1.check_shapes(l2.shape(), Some(l1.shape()))?;
        let acc = accumulator(s1, l1)?;
        let n = h * w;
        let (in_img, mid_img, out_img) = (c1.c_in * n, c1.c_out * n, c2.c_out * n);
        let t = c1.clock();
        let threads = rayon::current_num_threads().max(1);
        let epi = |bias: Option<&'a [f32]>, relu| Epilogue {
            bias,
            residual: None,
            relu,
            n,
        };
        let e1 = epi(p1.bias.as_deref(), self.relu);
        let e2 = epi(p2.bias.as_deref(), self.next_relu);
        let fill = |i: usize, dst: SendPtr| {
            let xi = &x[i * in_img..(i + 1) * in_img];
            let a = &mut acc[i * mid_img..(i + 1) * mid_img];
            match band_count(h, w, threads, g1.band_pixels()) {
                Some(bands) => {
                    let (xp, ap) = (SendPtr(xi.as_ptr() as *mut f32), SendPtr(a.as_mut_ptr()));
                    (0..bands).into_par_iter().for_each(|i| {
                        let (y0, y1) = band(i, bands, h);
                        let cols = (y0 * w, (y1 - y0) * w);
                        // SAFETY: this band owns columns `cols` of `a` and
                        // of `dst` (all channels); the second GEMM reads
                        // the first one's columns, on this thread.
                        unsafe {
                            g1.pointwise(xp, cols, 0..c1.c_out, ap, &e1, true);
                            g2.pointwise(ap, cols, 0..c2.c_out, dst, &e2, false);
                        }
                    });
                }
                // SAFETY: image `i` of the accumulator (held mutably by
                // this op) and of the fresh output.
                None => unsafe {
                    let ap = SendPtr(a.as_mut_ptr());
                    c1.run_image(p1, xi, (h, w), ap, (h, w), None, self.relu, true);
                    c2.run_image(p2, a, (h, w), dst, (h, w), None, self.next_relu, false);
                },
            }
        };
        // SAFETY: `fill` writes each image's `out_img` outputs: the bands
        // cover all columns and channels, as does `run_image`.
        let out = unsafe { per_image_output(b, out_img, fill) };
        c1.record(&[c2], (h, w), (h, w), "+accumulate, then pointwise", t);
        *self.out.borrow_mut() = Some((out, Shape::from((b, c2.c_out, h, w))));
        Ok(())
    }
}

/// The op of [`PackedConv::forward_levels`] on the Winograd lowering.
struct LevelsOp<'a> {
    conv: &'a PackedConv,
    levels: &'a [(usize, usize)],
    relu: bool,
}

impl CustomOp1 for LevelsOp<'_> {
    fn name(&self) -> &'static str {
        "radet-conv2d-levels"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let c = self.conv;
        let (Some(p), Some(tr)) = (&c.packed, c.transformed()) else {
            bail!("PackedConv: this convolution does not run levels together");
        };
        let x = contiguous_f32(s, l, "PackedConv: levels input")?;
        let (b, len) = l.shape().dims2()?;
        let (mut xo, mut oo) = (0, 0);
        let levels: Vec<Level> = self
            .levels
            .iter()
            .map(|&(h, w)| {
                let lv = Level {
                    x: xo,
                    out: oo,
                    h,
                    w,
                };
                (xo, oo) = (xo + c.c_in * h * w, oo + c.c_out * h * w);
                lv
            })
            .collect();
        if xo != len {
            bail!("PackedConv: levels input has {len} values per image, the levels need {xo}");
        }
        let t = c.clock();
        let epi = Epilogue {
            bias: p.bias.as_deref(),
            residual: None,
            relu: self.relu,
            n: 0,
        };
        // SAFETY: `conv_batch` writes every level's output, which together
        // are each image's `oo` elements; the inputs lie within the image.
        let out = unsafe {
            uninit_output(b * oo, |dst| {
                super::winograd::conv_batch(tr, (x, xo), &levels, (dst.get(), oo), b, |_| epi)
            })
        };
        if let (Some(times), Some(t)) = (&c.opts.profile, t) {
            let tile = tr.tile_levels(&levels).m();
            let (h, w) = self.levels.first().copied().unwrap_or_default();
            let what = format!(
                "3x3/1 {}->{} @{h}x{w} winograd-f{tile} {} levels",
                c.c_in,
                c.c_out,
                levels.len()
            );
            times.record(what, t);
        }
        Ok((CpuStorage::F32(out), Shape::from((b, oo))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::{Avx512, KernelOptions, Winograd};
    use candle_core::Device;

    /// The `gemm`-crate lowering also where AVX-512 is present (the
    /// microkernels never accumulate or chain).
    fn gemm_lowering() -> KernelOptions {
        KernelOptions {
            avx512: Avx512::Off,
            ..Default::default()
        }
    }

    /// `forward_add` against `conv + bias + acc` (then ReLU) by candle's own
    /// ops, on every lowering: the accumulating ones (1x1, strided 1x1,
    /// im2col) must write over `acc`, the others fall back to a fresh output.
    #[test]
    fn forward_add_matches_candle_and_reuses_the_accumulator() -> Result<()> {
        let dev = Device::Cpu;
        // (batch, ci, co, h, w, k, stride, pad, accumulates in place)
        let cases = [
            (1, 24, 40, 9, 13, 1, 1, 0, true),
            (2, 20, 36, 11, 7, 1, 2, 0, true),
            (1, 12, 20, 15, 17, 3, 2, 1, true),
            (2, 3, 16, 21, 18, 7, 2, 3, true),
            (1, 16, 24, 12, 10, 3, 1, 1, false), // Winograd
            (1, 8, 4, 9, 9, 3, 1, 1, false),     // shifted GEMM (4 outputs)
        ];
        for (b, ci, co, h, w, k, s, pad, in_place) in cases {
            let label = format!("b{b} {ci}->{co} {h}x{w} k{k} s{s}");
            let x = Tensor::randn(0f32, 1.0, (b, ci, h, w), &dev)?;
            let wt = Tensor::randn(0f32, 0.2, (co, ci, k, k), &dev)?;
            let bias = Tensor::randn(0f32, 1.0, co, &dev)?;
            let conv = PackedConv::with_options(&wt, Some(&bias), s, pad, &gemm_lowering())?;
            for relu in [false, true] {
                let y = x.conv2d(&wt, pad, s, 1, 1)?;
                let acc = Tensor::randn(0f32, 1.0, y.dims(), &dev)?;
                let mut want = (y.broadcast_add(&bias.reshape((1, co, 1, 1))?)? + &acc)?;
                if relu {
                    want = want.relu()?;
                }
                // A clone sees whether the result was written over `acc`
                // (which real callers must not hold, hence the test only).
                let witness = acc.clone();
                let before: Vec<f32> = acc.flatten_all()?.to_vec1()?;
                let got = conv.forward_add(&x, acc, relu)?;
                let scale = want.abs()?.max_all()?.to_scalar::<f32>()?;
                let diff = (&got - &want)?.abs()?.max_all()?.to_scalar::<f32>()?;
                assert!(
                    diff <= 1e-5 * scale,
                    "{label} relu={relu}: {diff:e} of {scale}"
                );
                let after: Vec<f32> = witness.flatten_all()?.to_vec1()?;
                assert_eq!(after != before, in_place, "{label}: in place");
            }
        }
        Ok(())
    }

    /// `forward_add_then` gives what `forward_add` and then `next.forward`
    /// give, bit for bit, and writes over `acc`: band by band on images cut
    /// into bands (ragged last band, batch 2, with and without ReLUs), as
    /// two passes on small ones, and falling back where `next` is not a
    /// stride-1 1x1 conv. Also within rounding of candle's ops.
    #[test]
    fn forward_add_then_matches_the_two_convs() -> Result<()> {
        let dev = Device::Cpu;
        // (batch, ci, mid, co, h, w, next's kernel, stride, padding)
        let cases = [
            (2, 24, 40, 20, 61, 70, 1, 1, 0), // banded: 4270 pixels
            (1, 16, 48, 8, 75, 41, 1, 1, 0),  // banded, ragged last band
            (1, 12, 20, 28, 9, 13, 1, 1, 0),  // one band, split by channel
            (1, 8, 16, 12, 50, 50, 3, 1, 1),  // next: Winograd
            (2, 8, 16, 12, 45, 50, 1, 2, 0),  // next: strided 1x1
        ];
        for (b, ci, mid, co, h, w, k, s, pad) in cases {
            let label = format!("b{b} {ci}->{mid}->{co} {h}x{w} next k{k} s{s}");
            let x = Tensor::randn(0f32, 1.0, (b, ci, h, w), &dev)?;
            let w1 = Tensor::randn(0f32, 0.2, (mid, ci, 1, 1), &dev)?;
            let b1 = Tensor::randn(0f32, 1.0, mid, &dev)?;
            let w2 = Tensor::randn(0f32, 0.2, (co, mid, k, k), &dev)?;
            let b2 = Tensor::randn(0f32, 1.0, co, &dev)?;
            let opts = gemm_lowering();
            let first = PackedConv::with_options(&w1, Some(&b1), 1, 0, &opts)?;
            let next = PackedConv::with_options(&w2, Some(&b2), s, pad, &opts)?;
            for (relu, next_relu) in [(true, true), (false, false), (true, false)] {
                let acc = Tensor::randn(0f32, 1.0, (b, mid, h, w), &dev)?;
                let acc0 = acc.copy()?;
                let t_want = first.forward_add(&x, acc.copy()?, relu)?;
                let y_want = next.forward(&t_want, next_relu, None)?;
                let witness = acc.clone();
                let (t, y) = first.forward_add_then(&x, acc, relu, &next, next_relu)?;
                // How many elements of `a` and `b` differ in any bit.
                let differ = |a: &Tensor, b: &Tensor| -> Result<usize> {
                    let (a, b) = (a.flatten_all()?.to_vec1::<f32>()?, b.flatten_all()?);
                    let b = b.to_vec1::<f32>()?;
                    Ok(a.iter()
                        .zip(&b)
                        .filter(|(a, b)| a.to_bits() != b.to_bits())
                        .count())
                };
                assert_eq!(differ(&t, &t_want)?, 0, "{label}: sum");
                assert_eq!(differ(&witness, &t_want)?, 0, "{label}: over acc");
                assert_eq!(y.dims(), y_want.dims(), "{label}");
                assert_eq!(differ(&y, &y_want)?, 0, "{label}: next");
                // candle's ops: conv, bias, + acc, ReLU, then the next conv.
                let act = |t: Tensor, on: bool| if on { t.relu() } else { Ok(t) };
                let bias = |t: Tensor, b: &Tensor| t.broadcast_add(&b.reshape((1, (), 1, 1))?);
                let tc = act((bias(x.conv2d(&w1, 0, 1, 1, 1)?, &b1)? + &acc0)?, relu)?;
                let yc = act(bias(tc.conv2d(&w2, pad, s, 1, 1)?, &b2)?, next_relu)?;
                for (got, want, what) in [(&t, &tc, "sum"), (&y, &yc, "next")] {
                    let scale = want.abs()?.max_all()?.to_scalar::<f32>()?;
                    let diff = (got - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
                    assert!(diff <= 1e-5 * scale, "{label} {what}: {diff:e} of {scale}");
                }
            }
        }
        Ok(())
    }

    /// `forward_levels` against candle's conv2d on each level: Winograd
    /// convs with both tile sizes (F(4×4) chosen from the total tile count,
    /// which no single level reaches here), 1xN and 1x1 levels, batch 2,
    /// and the per-level fallback of a conv that is not Winograd.
    #[test]
    fn forward_levels_matches_candle_on_each_level() -> Result<()> {
        let dev = Device::Cpu;
        let many = [(24, 24), (16, 20), (8, 12), (1, 7), (1, 1), (4, 4)];
        let few = [(9, 13), (3, 5), (1, 1), (2, 1)];
        // (batch, ci, co, kernel, levels, F(4×4) allowed)
        type Levels<'a> = &'a [(usize, usize)];
        let cases: [(usize, usize, usize, usize, Levels, bool); 5] = [
            (1, 19, 40, 3, &many, true),
            (2, 19, 40, 3, &many, false),
            (2, 16, 21, 3, &few, true),
            (1, 12, 8, 3, &[(5, 6)], true),
            (2, 8, 12, 1, &few, true), // 1x1: level by level
        ];
        for (b, ci, co, k, levels, f4) in cases {
            let label = format!("b{b} {ci}->{co} k{k} {levels:?} f4={f4}");
            let wt = Tensor::randn(0f32, 0.2, (co, ci, k, k), &dev)?;
            let bias = Tensor::randn(0f32, 1.0, co, &dev)?;
            let opts = KernelOptions {
                winograd: if f4 { Winograd::F4 } else { Winograd::F2 },
                ..gemm_lowering()
            };
            let conv = PackedConv::with_options(&wt, Some(&bias), 1, (k - 1) / 2, &opts)?;
            assert_eq!(conv.runs_levels(), k == 3, "{label}");
            if k == 3 {
                let wl: Vec<_> = levels
                    .iter()
                    .map(|&(h, w)| Level { x: 0, out: 0, h, w })
                    .collect();
                let tile = conv.transformed().map(|t| t.tile_levels(&wl).m());
                let one = levels.iter().map(|&(h, w)| conv.winograd_tile(h, w)).max();
                if f4 && co >= 32 && levels.len() > 1 {
                    assert_eq!((tile, one), (Some(4), Some(Some(2))), "{label}");
                }
            }
            let xs: Vec<Tensor> = levels
                .iter()
                .map(|&(h, w)| Tensor::randn(0f32, 1.0, (b, ci, h, w), &dev))
                .collect::<Result<_>>()?;
            let flat: Vec<Tensor> = xs
                .iter()
                .map(|x| x.flatten_from(1))
                .collect::<Result<_>>()?;
            let x = Tensor::cat(&flat, 1)?;
            let kept = KernelOptions {
                keep_winograd: true,
                ..opts.clone()
            };
            let kept = PackedConv::with_options(&wt, Some(&bias), 1, (k - 1) / 2, &kept)?;
            for relu in [false, true] {
                let got = conv.forward_levels(&x, levels, relu)?;
                // Weights transformed per call and kept: the same bits.
                let bits = |t: &Tensor| -> Result<Vec<u32>> {
                    Ok(t.flatten_all()?
                        .to_vec1::<f32>()?
                        .iter()
                        .map(|v| v.to_bits())
                        .collect())
                };
                let again = kept.forward_levels(&x, levels, relu)?;
                assert_eq!(bits(&got)?, bits(&again)?, "{label}: kept U");
                let per: usize = levels.iter().map(|&(h, w)| co * h * w).sum();
                assert_eq!(got.dims(), [b, per], "{label}");
                let mut off = 0;
                for (xl, &(h, w)) in xs.iter().zip(levels) {
                    let mut want = xl
                        .conv2d(&wt, (k - 1) / 2, 1, 1, 1)?
                        .broadcast_add(&bias.reshape((1, co, 1, 1))?)?;
                    if relu {
                        want = want.relu()?;
                    }
                    let g = got.narrow(1, off, co * h * w)?.reshape((b, co, h, w))?;
                    off += co * h * w;
                    let scale = want.abs()?.max_all()?.to_scalar::<f32>()?;
                    let diff = (&g - &want)?.abs()?.max_all()?.to_scalar::<f32>()?;
                    assert!(
                        diff <= 1e-5 * scale,
                        "{label} {h}x{w} relu={relu}: {diff:e} of {scale}"
                    );
                }
            }
            // The levels must add up to the input.
            let short = x.narrow(1, 0, x.dim(1)? - 1)?;
            assert!(
                conv.forward_levels(&short, levels, false).is_err(),
                "{label}"
            );
        }
        Ok(())
    }
}
