//! A fast CPU 2-D convolution for f32 NCHW tensors, as a candle custom op.
//!
//! candle's own `conv2d` gathers patches element by element and reorders
//! layouts on one thread (~43 GFLOP/s here). On x86-64 with AVX-512 every
//! convolution runs on our microkernels (`igemm`, `amx`). Elsewhere (AVX2
//! CPUs such as AMD Zen 3, and other architectures) this lowers it to large GEMMs on the `gemm` crate's
//! kernels, with the weights packed once at load:
//!
//! - 3x3, stride 1, padding 1 (8+ channels in and out): Winograd
//!   F(4×4, 3×3) on large images (36 GEMMs with 1/4 of the multiply-adds),
//!   F(2×2, 3×3) on small ones (16 GEMMs, 4/9) (`winograd`).
//! - 1x1, stride 1: one GEMM `W[Co×Ci] · X[Ci×HW]`, no copy of the input.
//! - 1x1, stride s: subsample the input, then the same GEMM.
//! - kxk, stride 1: "shifted GEMM". The input is zero-padded once into
//!   `[Ci, H+2p, W+2p]`; on that padded grid each kernel tap `(ky, kx)` is a
//!   plain offset, so the output (computed `W+2p` wide, the extra `kw-1`
//!   columns discarded) is a sum of `kh·kw` GEMMs `W_tap[Co×Ci] · X_pad[Ci×N]`
//!   read in place — no `Ci·kh·kw × HW` im2col matrix to write and read back.
//! - kxk, stride s: im2col into a reused buffer, then one GEMM.
//!
//! Both cores work without a layout round trip: large outputs are cut into
//! bands of output rows (~1k pixels, fewer where the im2col panel is tall)
//! that the threads take in turn, each band one single-threaded GEMM (or
//! one per tap) whose operand panel stays in L2; small outputs are split by
//! output channel instead. Bias, the residual add and ReLU are applied to
//! each band while it is still in cache. Scratch buffers live in
//! thread-locals and are reused across calls, and outputs are not zeroed
//! before the GEMM writes them: fresh pages cost the kernel a zeroing pass
//! (~21% of the network time otherwise). For the same reason a residual
//! block's last conv can accumulate onto a buffer the model owns instead
//! of allocating (`PackedConv::forward_add`), and the next block's first
//! 1x1 conv can run on each band of that sum as soon as it is formed
//! (`PackedConv::forward_add_then`), before the band leaves the cache.

use std::cell::RefCell;
use std::sync::atomic::{AtomicUsize, Ordering};

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, DType, InplaceOp2, Layout, Module, Result, Shape,
    Tensor,
};

use super::{contiguous_f32, cpu_f32};
use rayon::prelude::*;

/// A 2-D convolution (square stride and padding, dilation 1, one group) with
/// optional bias, whose weights are packed once for the fast CPU path.
///
/// On a CPU with f32 tensors, [`PackedConv::forward`] runs the GEMM lowering
/// of this module; on other devices or dtypes it runs candle's own `conv2d`
/// (so `--features cuda|metal` keep working) followed by the same epilogue.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use candle_radet::kernels::PackedConv;
///
/// let dev = Device::Cpu;
/// let w = Tensor::randn(0f32, 1.0, (8, 3, 3, 3), &dev)?;
/// let b = Tensor::zeros(8, candle_core::DType::F32, &dev)?;
/// let conv = PackedConv::new(&w, Some(&b), 1, 1)?;
/// let x = Tensor::randn(0f32, 1.0, (1, 3, 10, 12), &dev)?;
/// let y = conv.forward(&x, true, None)?; // conv + bias, then ReLU
/// assert_eq!(y.dims(), &[1, 8, 10, 12]);
/// # Ok::<(), candle_core::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct PackedConv {
    weight: Tensor,
    bias: Option<Tensor>,
    packed: Option<Packed>,
    c_out: usize,
    c_in: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    padding: usize,
}

/// How a convolution is lowered to GEMM (chosen at pack time from its shape).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Algo {
    /// 1x1 without padding: the input (subsampled if strided) is the GEMM operand.
    Pointwise,
    /// Stride 1: sum of per-tap GEMMs over the zero-padded input.
    Shifted,
    /// Anything else: im2col + one GEMM.
    Im2col,
    /// 3x3, stride 1, padding 1: Winograd F(2×2, 3×3) or F(4×4, 3×3), 16
    /// or 36 GEMMs with 4/9 or 1/4 of the multiply-adds (`winograd.rs`).
    Winograd,
    /// Any shape: implicit GEMM on our own AVX-512 microkernel (`igemm`).
    #[cfg(target_arch = "x86_64")]
    Micro,
}

impl Algo {
    /// [`Algo::Micro`] if new convolutions use the microkernel (x86-64
    /// with AVX-512F, unless switched off for tests).
    fn micro() -> Option<Self> {
        #[cfg(target_arch = "x86_64")]
        return super::igemm::available().then_some(Algo::Micro);
        #[cfg(not(target_arch = "x86_64"))]
        None
    }
}

#[derive(Debug, Clone)]
struct Packed {
    /// `Pointwise`/`Im2col`: `[Co, Ci·kh·kw]` (OIHW order);
    /// `Shifted`: `[kh·kw, Co, Ci]`, one contiguous matrix per tap;
    /// `Winograd`: empty (the weights are in `winograd`);
    /// `Micro`: empty (the weights are in `micro`).
    w: Vec<f32>,
    #[cfg(target_arch = "x86_64")]
    micro: Option<super::igemm::PackedA>,
    /// `Winograd`: the transformed weights per tile size (empty otherwise).
    winograd: super::winograd::Transformed,
    bias: Option<Vec<f32>>,
    algo: Algo,
}

impl PackedConv {
    /// Packs `weight` (`[Co, Ci, kh, kw]`) and `bias` (`[Co]`).
    ///
    /// Weights on a CPU in f32 are copied into the fast path's layout; others
    /// are kept only for candle's path.
    pub fn new(
        weight: &Tensor,
        bias: Option<&Tensor>,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let (c_out, c_in, kh, kw) = weight.dims4()?;
        if stride == 0 {
            bail!("PackedConv: stride must be at least 1");
        }
        if let Some(b) = bias {
            if b.dims() != [c_out] {
                bail!(
                    "PackedConv: bias shape {:?} does not match {c_out} output channels",
                    b.dims()
                );
            }
        }
        let packed = if cpu_f32(weight) {
            let algo = if let Some(micro) = Algo::micro() {
                micro
            } else if (kh, kw, stride, padding) == (3, 3, 1, 1)
                && c_in >= 8
                && c_out >= 8
                && WINOGRAD.get()
            {
                Algo::Winograd
            } else if kh == 1 && kw == 1 && padding == 0 {
                Algo::Pointwise
            } else if stride == 1 {
                Algo::Shifted
            } else {
                Algo::Im2col
            };
            let oihw: Vec<f32> = weight.flatten_all()?.to_vec1()?;
            #[cfg(target_arch = "x86_64")]
            let micro = match algo {
                Algo::Micro => Some(super::igemm::PackedA::new_conv(
                    &oihw,
                    c_out,
                    c_in,
                    (kh, kw),
                    stride,
                )),
                _ => None,
            };
            let w = match algo {
                Algo::Shifted => {
                    let taps = kh * kw;
                    let mut w = vec![0f32; oihw.len()];
                    for co in 0..c_out {
                        for ci in 0..c_in {
                            for t in 0..taps {
                                w[(t * c_out + co) * c_in + ci] = oihw[(co * c_in + ci) * taps + t];
                            }
                        }
                    }
                    w
                }
                // Winograd transforms the weights on first use per tile
                // size, from `weight`.
                #[cfg(target_arch = "x86_64")]
                Algo::Micro => Vec::new(),
                Algo::Winograd => Vec::new(),
                _ => oihw,
            };
            let bias = match bias {
                Some(b) => Some(b.to_dtype(DType::F32)?.to_vec1()?),
                None => None,
            };
            Some(Packed {
                w,
                #[cfg(target_arch = "x86_64")]
                micro,
                winograd: super::winograd::Transformed::new(WINOGRAD_F4.get()),
                bias,
                algo,
            })
        } else {
            None
        };
        Ok(Self {
            weight: weight.clone(),
            bias: bias.cloned(),
            packed,
            c_out,
            c_in,
            kh,
            kw,
            stride,
            padding,
        })
    }

    /// The original `[Co, Ci, kh, kw]` weight.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The `[Co]` bias, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// Whether the fast path runs this conv as Winograd. For tests and
    /// benchmarks.
    #[doc(hidden)]
    pub fn uses_winograd(&self) -> bool {
        matches!(&self.packed, Some(p) if p.algo == Algo::Winograd)
    }

    /// The output tile `m` of the Winograd F(m×m, 3×3) the fast path runs
    /// this conv with on an `h × w` input (2 or 4), if it uses Winograd. For
    /// tests and benchmarks.
    #[doc(hidden)]
    pub fn winograd_tile(&self, h: usize, w: usize) -> Option<usize> {
        match &self.packed {
            Some(p) if p.algo == Algo::Winograd => Some(p.winograd.tile(self.c_out, h, w).m()),
            _ => None,
        }
    }

    /// Whether the fast path runs this conv on AMX tiles (bf16x6, see
    /// [`super::with_amx`]). For tests and benchmarks.
    #[doc(hidden)]
    pub fn uses_amx(&self) -> bool {
        #[cfg(target_arch = "x86_64")]
        if let Some(Packed { micro: Some(a), .. }) = &self.packed {
            return a.is_amx();
        }
        false
    }

    /// The microkernel's geometry for an `h × w` input with output `ho × wo`.
    #[cfg(target_arch = "x86_64")]
    fn geom(&self, (h, w): (usize, usize), (ho, wo): (usize, usize)) -> super::igemm::Geom {
        super::igemm::Geom {
            ci: self.c_in,
            co: self.c_out,
            h,
            w,
            kh: self.kh,
            kw: self.kw,
            stride: self.stride,
            pad: self.padding,
            ho,
            wo,
        }
    }

    /// Output size for an input of `h × w`, or an error if the kernel does
    /// not fit in the padded input.
    fn out_hw(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        let (hp, wp) = (h + 2 * self.padding, w + 2 * self.padding);
        if hp < self.kh || wp < self.kw {
            bail!(
                "PackedConv: input {h}x{w} with padding {} is smaller than the {}x{} kernel",
                self.padding,
                self.kh,
                self.kw
            );
        }
        Ok((
            (hp - self.kh) / self.stride + 1,
            (wp - self.kw) / self.stride + 1,
        ))
    }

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
        let fast = self.packed.is_some()
            && super::fast_path()
            && cpu_f32(x)
            && residual.is_none_or(cpu_f32);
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
        let in_place = self.packed.as_ref().is_some_and(Self::accumulates)
            && super::fast_path()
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
            && super::fast_path()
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

    /// Whether this conv runs as [`Self::pointwise`] bands: 1x1, stride 1,
    /// no padding, on the `gemm` lowering.
    fn banded_pointwise(&self) -> bool {
        let Some(p) = &self.packed else {
            return false;
        };
        #[cfg(target_arch = "x86_64")]
        if p.micro.is_some() {
            return false;
        }
        p.algo == Algo::Pointwise && self.stride == 1
    }

    /// The output size for input shape `x`, after checking `x`'s channels
    /// and that `residual` (or the accumulator) has the output's shape.
    fn check_shapes(&self, x: &Shape, residual: Option<&Shape>) -> Result<(usize, usize)> {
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

    /// `bench --layers`: records this conv's run from `h × w` to `ohw`,
    /// started at `t`, under its lowering's name and `suffix`.
    #[cfg(target_arch = "x86_64")]
    fn record_layer(
        &self,
        p: &Packed,
        (h, w): (usize, usize),
        ohw: (usize, usize),
        suffix: &str,
        t: std::time::Instant,
    ) {
        let how = match p.algo {
            Algo::Winograd => match p.winograd.tile(self.c_out, h, w).m() {
                4 => "winograd-f4",
                _ => "winograd-f2",
            },
            Algo::Pointwise => "pointwise",
            Algo::Shifted => "shifted",
            Algo::Im2col => "im2col",
            Algo::Micro => "micro",
        };
        super::igemm::record_layer(&[self.geom((h, w), ohw)], &format!("{how}{suffix}"), t);
    }

    /// The weights in OIHW order (for transforms made on first use).
    fn oihw(&self) -> Vec<f32> {
        let w = self.weight.flatten_all().and_then(|w| w.to_vec1::<f32>());
        w.expect("a packed weight is a CPU f32 tensor (checked when packed)")
    }

    /// Whether [`Self::forward_levels`] runs its levels as one convolution
    /// (the fast path's Winograd lowering) rather than one by one.
    pub(crate) fn runs_levels(&self) -> bool {
        super::fast_path() && matches!(&self.packed, Some(p) if p.algo == Algo::Winograd)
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
        super::map_levels(x, self.c_in, levels, "PackedConv", |xl| {
            self.forward(xl, relu, None)
        })
    }

    /// Whether [`Self::run_image`] can accumulate with packing `p`: the
    /// lowerings that end in one GEMM per band plus a separate epilogue.
    fn accumulates(p: &Packed) -> bool {
        matches!(p.algo, Algo::Pointwise | Algo::Im2col)
    }

    /// The same computation with candle's own ops (the reference, and the
    /// path for other devices and dtypes).
    pub fn forward_candle(
        &self,
        x: &Tensor,
        relu: bool,
        residual: Option<&Tensor>,
    ) -> Result<Tensor> {
        let mut y = x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?;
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

    /// One image: `x` is `[Ci, H, W]`, `out` is `[Co, Ho, Wo]` (possibly
    /// uninitialised: every element is written), or with `accumulate` the
    /// initialised values the convolution is added to (only for the
    /// lowerings [`Self::accumulates`] names).
    ///
    /// Large outputs are cut into bands of whole output rows processed in
    /// parallel, one GEMM (or one per tap) per band on one core, so the band's
    /// operand panel and output stay in L2 for the epilogue. Small outputs run
    /// as one band split by output channel over the threads.
    #[allow(clippy::too_many_arguments)]
    fn run_image(
        &self,
        p: &Packed,
        x: &[f32],
        (h, w): (usize, usize),
        out: SendPtr,
        (ho, wo): (usize, usize),
        residual: Option<&[f32]>,
        relu: bool,
        accumulate: bool,
    ) {
        let n = ho * wo;
        if n == 0 || self.c_out == 0 {
            return;
        }
        debug_assert!(!accumulate || (Self::accumulates(p) && residual.is_none()));
        #[cfg(target_arch = "x86_64")]
        if let Some(a) = &p.micro {
            let g = self.geom((h, w), (ho, wo));
            let epi = super::igemm::Epi {
                bias: p.bias.as_deref(),
                residual,
                relu,
            };
            // SAFETY: the microkernel was chosen at pack time on a CPU with
            // AVX-512F; `out` holds this image's
            // `Co·Ho·Wo` outputs.
            unsafe { super::igemm::conv_image(&g, a, x, out.get(), epi) };
            return;
        }
        let epi = Epilogue {
            bias: p.bias.as_deref(),
            residual,
            relu,
            n,
        };
        if p.algo == Algo::Winograd {
            let (tr, shape, oihw) = (&p.winograd, (self.c_in, h, w), || self.oihw());
            // SAFETY: `out` holds this image's `Co·H·W` outputs (stride 1,
            // padding 1: `Ho, Wo = H, W`).
            unsafe { super::winograd::conv_image(tr, oihw, x, shape, self.c_out, out.get(), &epi) };
            return;
        }
        let threads = rayon::current_num_threads().max(1);
        let bands = band_count(ho, wo, threads, self.band_pixels(p));
        let img = Image { x, h, w, ho, wo };
        let dst = out;
        let run = |xp: Option<&[f32]>| match bands {
            None => self.run_band(p, &img, xp, dst, (0, ho), &epi, true, accumulate),
            Some(bands) => {
                (0..bands).into_par_iter().for_each(|b| {
                    let (y0, y1) = band(b, bands, ho);
                    self.run_band(p, &img, xp, dst, (y0, y1), &epi, false, accumulate)
                });
            }
        };
        if p.algo == Algo::Shifted {
            let pad = self.padding;
            let (hp, wp) = (h + 2 * pad, w + 2 * pad);
            // The last tap reads `kw - 1` elements past the last channel.
            with_scratch(0, self.c_in * hp * wp + self.kw, |xp| {
                pad_input(x, (h, w), pad, xp, self.c_in);
                run(Some(xp));
            });
        } else {
            run(None);
        }
    }

    /// Output rows `y0..y1` of one image. `dst` is the `[Co × Ho·Wo]` output;
    /// this writes only the band's columns. `xp` is the padded input for
    /// [`Algo::Shifted`]. `parallel`: spread the work over rayon — the
    /// operand panel is built by all threads, then each computes a slice of
    /// the output channels on its own (one fork-join per layer instead of
    /// one per GEMM call, which matters for the small layers).
    /// `accumulate`: add to the band's values in `dst` (see [`Self::run_image`]).
    #[allow(clippy::too_many_arguments)]
    fn run_band(
        &self,
        p: &Packed,
        img: &Image,
        xp: Option<&[f32]>,
        dst: SendPtr,
        (y0, y1): (usize, usize),
        epi: &Epilogue,
        parallel: bool,
        accumulate: bool,
    ) {
        let (co, ci) = (self.c_out, self.c_in);
        let (n, wo) = (img.ho * img.wo, img.wo);
        let (col0, nb) = (y0 * wo, (y1 - y0) * wo);
        let taps = self.kh * self.kw;
        // Output-channel slices: one per thread when the layer is worth
        // splitting (a fork-join costs ~10-50 µs), multiples of 16 channels.
        let fmas = co * ci * taps * nb;
        let slices = if parallel && fmas >= 8 << 20 {
            rayon::current_num_threads().min(co.div_ceil(16)).max(1)
        } else {
            1
        };
        let step = co.div_ceil(slices).next_multiple_of(16).min(co);
        let ranges: Vec<(usize, usize)> = (0..co)
            .step_by(step)
            .map(|c0| (c0, (c0 + step).min(co)))
            .collect();
        let for_slices = |f: &(dyn Fn(usize, usize) + Sync)| {
            if ranges.len() > 1 {
                ranges.par_iter().for_each(|&(c0, c1)| f(c0, c1));
            } else {
                ranges.iter().for_each(|&(c0, c1)| f(c0, c1));
            }
        };
        // SAFETY (all GEMMs below): `dst` is [co × n] with row stride n; a
        // call writes rows c0..c1 of the band's columns col0..col0+nb only;
        // bands and channel slices are disjoint.
        let out = |c0: usize| unsafe { dst.get().add(c0 * n + col0) };
        match p.algo {
            Algo::Pointwise if self.stride == 1 => {
                let xb = SendPtr(img.x.as_ptr() as *mut f32);
                for_slices(&|c0, c1| unsafe {
                    self.pointwise(p, xb, (col0, nb), c0..c1, dst, epi, accumulate)
                });
            }
            Algo::Pointwise | Algo::Im2col => {
                let k = ci * taps;
                with_scratch(1, k * nb, |panel| {
                    self.im2col(img, panel, y0, y1, parallel);
                    let pb = SendPtr(panel.as_mut_ptr());
                    for_slices(&|c0, c1| {
                        unsafe {
                            sgemm(
                                c1 - c0,
                                nb,
                                k,
                                out(c0),
                                n,
                                accumulate,
                                p.w.as_ptr().add(c0 * k),
                                k,
                                1,
                                pb.get(),
                                nb,
                            )
                        };
                        epi.apply(dst, col0, nb, c0..c1);
                    });
                });
            }
            // Run by `run_image` before any band is cut.
            #[cfg(target_arch = "x86_64")]
            Algo::Micro => unreachable!("microkernel convolutions are not banded"),
            Algo::Winograd => unreachable!("Winograd convolutions are not banded"),
            Algo::Shifted => {
                let xp = xp.expect("padded input for the shifted GEMM");
                let (hp, wp) = (img.h + 2 * self.padding, img.w + 2 * self.padding);
                let nw = (y1 - y0) * wp; // band output, `wp` columns per row
                with_scratch(1, co * nw, |wide| {
                    let wb = SendPtr(wide.as_mut_ptr());
                    for_slices(&|c0, c1| {
                        for t in 0..taps {
                            let (ky, kx) = (t / self.kw, t % self.kw);
                            let off = (y0 + ky) * wp + kx;
                            // SAFETY: rows of `xp` are `hp·wp` apart; tap `t` reads
                            // `[off, off + nw)` of each, within `xp` (it has `kw`
                            // elements of slack after the last channel); this
                            // slice writes rows c0..c1 of `wide` only.
                            unsafe {
                                sgemm(
                                    c1 - c0,
                                    nw,
                                    ci,
                                    wb.get().add(c0 * nw),
                                    nw,
                                    t > 0,
                                    p.w.as_ptr().add((t * co + c0) * ci),
                                    ci,
                                    1,
                                    xp.as_ptr().add(off),
                                    hp * wp,
                                )
                            };
                        }
                        // SAFETY: rows c0..c1 of `wide` are complete and only this
                        // slice touches them.
                        let w = unsafe {
                            std::slice::from_raw_parts(
                                wb.get().add(c0 * nw) as *const f32,
                                (c1 - c0) * nw,
                            )
                        };
                        epi.compact(w, wp, dst, (y0, y1, wo), c0..c1);
                    });
                });
            }
        }
    }

    /// Output pixels per band ([`band_count`]): [`set_band_pixels`]'s 1024,
    /// fewer for lowerings through an operand panel of `K = Ci·kh·kw` rows
    /// where that panel would be large, so it stays in L2: `65536 / K`
    /// pixels (a 256 KB panel), but at least `Co`, so that each band's GEMM
    /// is no narrower than the weights it passes over are tall. In R50 the
    /// strided 3x3 convs of layers 2-3 (K = 1152 and 2304) get bands of
    /// 128 and 256 pixels instead of 4.7 and 11 MB panels (`conv_bench
    /// --band`: 5-9% faster alone), the stem 445 and layer2's strided 1x1
    /// 512; in the network the backbone took 0.981x the time.
    fn band_pixels(&self, p: &Packed) -> usize {
        let max = BAND_PIXELS.load(Ordering::Relaxed);
        let panel =
            matches!(p.algo, Algo::Im2col) || (p.algo == Algo::Pointwise && self.stride != 1);
        if !panel || !PANEL_BANDS.get() {
            return max;
        }
        let k = (self.c_in * self.kh * self.kw).max(1);
        max.min(self.c_out.max(PANEL_FLOATS / k))
    }

    /// Output channels `chans` of columns `col0..col0 + nb` of a stride-1
    /// 1x1 conv, on the calling thread: `dst[c][j] (+)= Σₖ w[c][k]·x[k][j]`,
    /// then the epilogue. `x` is `[Ci × n]`, `dst` `[Co × n]` (`n = epi.n`).
    ///
    /// # Safety
    /// `x` and `dst` must hold those matrices; the caller owns these rows
    /// and columns of `dst`, and nobody writes the columns of `x` meanwhile.
    #[allow(clippy::too_many_arguments)]
    unsafe fn pointwise(
        &self,
        p: &Packed,
        x: SendPtr,
        (col0, nb): (usize, usize),
        chans: std::ops::Range<usize>,
        dst: SendPtr,
        epi: &Epilogue,
        accumulate: bool,
    ) {
        let (ci, n, c0) = (self.c_in, epi.n, chans.start);
        // SAFETY: the caller's promise.
        unsafe {
            sgemm(
                chans.len(),
                nb,
                ci,
                dst.get().add(c0 * n + col0),
                n,
                accumulate,
                p.w.as_ptr().add(c0 * ci),
                ci,
                1,
                x.get().add(col0),
                n,
            )
        };
        epi.apply(dst, col0, nb, chans);
    }

    /// The operand panel of output rows `y0..y1`: `panel[(c·kh + ky)·kw + kx][j]`
    /// = `x[c][oy·s + ky − p][ox·s + kx − p]` (0 outside) for output pixel
    /// `j = (oy − y0)·wo + ox`. Every element is written (stale scratch).
    fn im2col(&self, img: &Image, panel: &mut [f32], y0: usize, y1: usize, parallel: bool) {
        let k = (self.kh, self.kw, self.stride, self.padding);
        let nb = (y1 - y0) * img.wo;
        let avx2 = super::has_avx2();
        let fill = |r: usize, dst: &mut [f32]| {
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU has AVX2.
                return unsafe { im2col_row_avx2(img, k, r, (y0, y1), dst) };
            }
            let _ = avx2;
            im2col_row(img, k, r, (y0, y1), dst)
        };
        if parallel {
            panel
                .par_chunks_mut(nb)
                .enumerate()
                .for_each(|(r, d)| fill(r, d));
        } else {
            panel
                .chunks_mut(nb)
                .enumerate()
                .for_each(|(r, d)| fill(r, d));
        }
    }
}

/// [`im2col_row`] compiled for AVX2.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn im2col_row_avx2(
    img: &Image,
    k: (usize, usize, usize, usize),
    r: usize,
    rows: (usize, usize),
    dst: &mut [f32],
) {
    im2col_row(img, k, r, rows, dst)
}

/// Row `r` of the im2col panel of output rows `rows` (see
/// [`PackedConv::im2col`]) for kernel `(kh, kw, stride, padding)`: every
/// element of `dst`.
#[inline(always)]
fn im2col_row(
    img: &Image,
    (kh, kw, s, pad): (usize, usize, usize, usize),
    r: usize,
    (y0, y1): (usize, usize),
    dst: &mut [f32],
) {
    let (h, w, wo) = (img.h, img.w, img.wo);
    let c = r / (kh * kw);
    let (ky, kx) = ((r / kw) % kh, r % kw);
    let src = &img.x[c * h * w..(c + 1) * h * w];
    let (x_lo, x_hi) = valid_range(wo, w, kx, pad, s);
    for oy in y0..y1 {
        let drow = &mut dst[(oy - y0) * wo..(oy - y0 + 1) * wo];
        let iy = (oy * s + ky) as isize - pad as isize;
        if iy < 0 || iy >= h as isize {
            drow.fill(0.0);
            continue;
        }
        let srow = &src[iy as usize * w..(iy as usize + 1) * w];
        drow[..x_lo].fill(0.0);
        drow[x_hi..].fill(0.0);
        if s == 1 {
            let ix0 = x_lo + kx - pad;
            drow[x_lo..x_hi].copy_from_slice(&srow[ix0..ix0 + (x_hi - x_lo)]);
        } else if s == 2 {
            // Every other element, 8 at a time from 16 (shuffles),
            // then the rest.
            let src = &srow[x_lo * 2 + kx - pad..];
            let d = &mut drow[x_lo..x_hi];
            let full = (d.len() / 8).min(src.len() / 16);
            for b in 0..full {
                let c: &[f32; 16] = src[16 * b..16 * b + 16].try_into().unwrap();
                d[8 * b..8 * b + 8]
                    .copy_from_slice(&std::array::from_fn::<f32, 8, _>(|l| c[2 * l]));
            }
            for (i, e) in d.iter_mut().enumerate().skip(8 * full) {
                *e = src[2 * i];
            }
        } else {
            let base = x_lo * s + kx - pad;
            for (i, d) in drow[x_lo..x_hi].iter_mut().enumerate() {
                *d = srow[base + i * s];
            }
        }
    }
}

/// One input image and the output size.
struct Image<'a> {
    x: &'a [f32],
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
}

/// The output pointer, shared by bands that write disjoint columns.
#[derive(Clone, Copy)]
pub(super) struct SendPtr(pub(super) *mut f32);
// SAFETY: bands write disjoint elements and all finish before the output is used.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// Through a method, so closures capture the `Send` wrapper, not the field.
    pub(super) fn get(self) -> *mut f32 {
        self.0
    }
}

switch! {
    static WINOGRAD = true;
    /// Testing and benchmarking knob: while off, 3x3 stride-1 convolutions
    /// on the `gemm`-crate path (CPUs without AVX-512) are lowered to
    /// shifted GEMMs instead of Winograd. Read when a
    /// [`PackedConv`] is created.
    pub fn set_winograd;
    /// [`set_winograd`] for the convolutions `f` creates on this thread only.
    pub fn with_winograd;
}

switch! {
    static WINOGRAD_F4 = true;
    /// Testing and benchmarking knob: while off, Winograd convolutions use
    /// F(2×2, 3×3) instead of F(4×4, 3×3). Read when a [`PackedConv`] is
    /// created.
    pub fn set_winograd_f4;
    /// [`set_winograd_f4`] for the convolutions `f` creates on this thread
    /// only.
    pub fn with_winograd_f4;
}

switch! {
    static LEVELS = true;
    /// Testing and benchmarking knob: while off, the head runs its towers
    /// level by level instead of on all levels at once
    /// (`RadetHead::towers_levels`). Read when the head runs.
    pub fn set_levels;
    /// [`set_levels`] for head passes started on this thread only.
    pub fn with_levels;
}

/// Whether [`set_levels`] is on (for this thread).
pub(crate) fn levels_on() -> bool {
    LEVELS.get()
}

switch! {
    static CHAIN = true;
    /// Benchmarking knob: while off, the ResNet backbone runs a block's
    /// last conv and the next block's first one separately instead of band
    /// by band (`PackedConv::forward_add_then`). Read when the backbone
    /// runs; results are the same bit for bit.
    pub fn set_chain;
    /// [`set_chain`] for backbone passes started on this thread only.
    pub fn with_chain;
}

/// Whether [`set_chain`] is on (for this thread).
pub(crate) fn chain_on() -> bool {
    CHAIN.get()
}

switch! {
    static PANEL_BANDS = true;
    /// Benchmarking knob: while off, convs through an im2col panel are cut
    /// into bands of [`set_band_pixels`]'s size, like the others, instead
    /// of bands sized to their panel (`PackedConv::band_pixels`). Read when
    /// a conv runs; results are the same bit for bit.
    pub fn set_panel_bands;
    /// [`set_panel_bands`] for convs run on this thread only.
    pub fn with_panel_bands;
}

/// The operand panel of a band that stays in L2 ([`PackedConv::band_pixels`]): 256 KB.
const PANEL_FLOATS: usize = 65536;

/// Target output pixels per band (0: never band); see [`set_band_pixels`].
static BAND_PIXELS: AtomicUsize = AtomicUsize::new(1024);

/// Tuning knob for benchmarks: the target number of output pixels per band
/// of rows (default 1024, fewer for convs with a large operand panel, see
/// `PackedConv::band_pixels`; 0 runs every image as one GEMM split by
/// output channel). Affects speed only, never results.
#[doc(hidden)]
pub fn set_band_pixels(pixels: usize) {
    BAND_PIXELS.store(pixels, Ordering::Relaxed);
}

/// How many bands of about `target` output pixels to cut an image into, or
/// `None` to run it as one GEMM split by output channel (`target` 0, or
/// fewer than two bands' worth of pixels: too narrow to split). Band `i`
/// is [`band`]`(i, bands, ho)`.
///
/// No band has fewer than [`MIN_BAND_PIXELS`] pixels. That bound was
/// first the `gemm` crate's small-product path, which [`sgemm`] now makes
/// round like the rest; it stays because such bands are mostly per-call
/// overhead, and because a one-pixel band (of an `h × 1` image) would run
/// the crate's matrix-vector product, which sums in another order.
fn band_count(ho: usize, wo: usize, threads: usize, target: usize) -> Option<usize> {
    let n = ho * wo;
    if target == 0 || n < 2 * target || threads < 2 {
        return None;
    }
    let most = ho / MIN_BAND_PIXELS.div_ceil(wo.max(1));
    let bands = n
        .div_ceil(target)
        .max(2 * threads)
        .next_multiple_of(threads)
        .min(most);
    (bands >= 2).then_some(bands)
}

/// Output rows `y0..y1` of band `i` of `bands` over `ho` rows (their sizes
/// differ by at most one row).
fn band(i: usize, bands: usize, ho: usize) -> (usize, usize) {
    (i * ho / bands, (i + 1) * ho / bands)
}

/// The fewest output pixels of a band ([`band_count`]).
const MIN_BAND_PIXELS: usize = 65;

/// Outputs `o < n_out` whose input `o·s + k − pad` lies in `[0, n_in)`.
pub(super) fn valid_range(
    n_out: usize,
    n_in: usize,
    k: usize,
    pad: usize,
    s: usize,
) -> (usize, usize) {
    let lo = if k >= pad { 0 } else { (pad - k).div_ceil(s) }.min(n_out);
    let hi = if n_in + pad <= k {
        0
    } else {
        ((n_in - 1 + pad - k) / s + 1).min(n_out)
    };
    (lo, hi.max(lo))
}

/// Zero-pads each `h × w` channel of `x` into `(h+2p) × (w+2p)` rows of `xp`
/// (every element is written: the buffer holds stale data).
fn pad_input(x: &[f32], (h, w): (usize, usize), pad: usize, xp: &mut [f32], ci: usize) {
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    let (body, tail) = xp.split_at_mut(ci * hp * wp);
    tail.fill(0.0);
    body.par_chunks_mut(hp * wp)
        .enumerate()
        .for_each(|(c, dst)| {
            let src = &x[c * h * w..(c + 1) * h * w];
            dst[..pad * wp].fill(0.0);
            dst[(pad + h) * wp..].fill(0.0);
            for y in 0..h {
                let drow = &mut dst[(y + pad) * wp..(y + pad + 1) * wp];
                drow[..pad].fill(0.0);
                drow[pad + w..].fill(0.0);
                drow[pad..pad + w].copy_from_slice(&src[y * w..(y + 1) * w]);
            }
        });
}

/// Bias, residual add and ReLU after the GEMM, on `[Co × n]` outputs.
pub(super) struct Epilogue<'a> {
    pub(super) bias: Option<&'a [f32]>,
    pub(super) residual: Option<&'a [f32]>,
    pub(super) relu: bool,
    pub(super) n: usize,
}

impl Epilogue<'_> {
    fn is_noop(&self) -> bool {
        self.bias.is_none() && self.residual.is_none() && !self.relu
    }

    /// `dst[i] = relu?(src[i] + bias[c] + residual[c][start + i])`; `src` may
    /// be `dst` itself (`None`).
    #[inline(always)]
    pub(super) fn segment(&self, c: usize, start: usize, src: Option<&[f32]>, dst: &mut [f32]) {
        let b = self.bias.map_or(0.0, |b| b[c]);
        let len = dst.len();
        let r = self
            .residual
            .map(|r| &r[c * self.n + start..c * self.n + start + len]);
        if self.relu {
            segment::<true>(b, src, r, dst)
        } else {
            segment::<false>(b, src, r, dst)
        }
    }

    /// In place on columns `col0..col0+nb` of channels `chans` of `dst`.
    fn apply(&self, dst: SendPtr, col0: usize, nb: usize, chans: std::ops::Range<usize>) {
        if self.is_noop() {
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if super::has_avx2() {
            // SAFETY: the CPU has AVX2.
            return unsafe { self.apply_avx2(dst, col0, nb, chans) };
        }
        self.apply_on(dst, col0, nb, chans)
    }

    /// [`Self::apply_on`] compiled for AVX2 (8 lanes instead of SSE's 4).
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn apply_avx2(
        &self,
        dst: SendPtr,
        col0: usize,
        nb: usize,
        chans: std::ops::Range<usize>,
    ) {
        self.apply_on(dst, col0, nb, chans)
    }

    #[inline(always)]
    fn apply_on(&self, dst: SendPtr, col0: usize, nb: usize, chans: std::ops::Range<usize>) {
        for c in chans {
            // SAFETY: the caller owns these columns of row `c`.
            let seg =
                unsafe { std::slice::from_raw_parts_mut(dst.get().add(c * self.n + col0), nb) };
            self.segment(c, col0, None, seg);
        }
    }

    /// From the band's wide output of channels `chans` (`[chans × rows × wp]`)
    /// to output rows `y0..y1` of `dst`, keeping the first `wo` columns of
    /// each row.
    fn compact(
        &self,
        wide: &[f32],
        wp: usize,
        dst: SendPtr,
        (y0, y1, wo): (usize, usize, usize),
        chans: std::ops::Range<usize>,
    ) {
        let rows = y1 - y0;
        let c0 = chans.start;
        for c in chans {
            let src = &wide[(c - c0) * rows * wp..(c - c0 + 1) * rows * wp];
            // SAFETY: the caller owns output rows y0..y1 of channel `c`.
            let seg = unsafe {
                std::slice::from_raw_parts_mut(dst.get().add(c * self.n + y0 * wo), rows * wo)
            };
            for y in 0..rows {
                let s = &src[y * wp..y * wp + wo];
                let d = &mut seg[y * wo..(y + 1) * wo];
                if self.is_noop() {
                    d.copy_from_slice(s);
                } else {
                    self.segment(c, (y0 + y) * wo, Some(s), d);
                }
            }
        }
    }
}

/// The epilogue's inner loops, monomorphised so each is one vector loop.
#[inline(always)]
fn segment<const RELU: bool>(b: f32, src: Option<&[f32]>, r: Option<&[f32]>, dst: &mut [f32]) {
    // `max` without NaN special-casing: one vmaxps (NaN → 0, like `f32::max`).
    let act = |v: f32| if !RELU || v > 0.0 { v } else { 0.0 };
    match (src, r) {
        (Some(s), Some(r)) => {
            for ((d, &s), &r) in dst.iter_mut().zip(s).zip(r) {
                *d = act(s + b + r);
            }
        }
        (Some(s), None) => {
            for (d, &s) in dst.iter_mut().zip(s) {
                *d = act(s + b);
            }
        }
        (None, Some(r)) => {
            for (d, &r) in dst.iter_mut().zip(r) {
                *d = act(*d + b + r);
            }
        }
        (None, None) => {
            for d in dst.iter_mut() {
                *d = act(*d + b);
            }
        }
    }
}

/// `dst[m×n] (+)= a[m×k] · b[k×n]`, row-major `dst` (row stride `ldd`) and `b`
/// (row stride `ldb`), `a` with strides `(a_rs, a_cs)`, on the calling
/// thread (callers split the work).
///
/// The sum over `k` runs in blocks of at most [`GEMM_KC`], each one call of
/// the `gemm` crate, so the rounding does not depend on `m` and `n`: the
/// crate runs products of at most 64×64 in K blocks of 512, and larger ones
/// with K split evenly into blocks no longer than a size it derives from
/// the L1 cache and never sets below 512, so a K of at most 512 is one block
/// on either path. So a narrow band or channel slice
/// of a conv gives the same bits as the same columns of the whole product,
/// which is what one image gets on the batch path (one image per core,
/// unbanded). The blocks are the crate's own even split where its block is
/// 512 (a 32 KB, 8-way L1 data cache, as on Zen 3), so there a large
/// product keeps the bits it had as one call.
///
/// # Safety
/// The pointers must cover the described matrices.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    ldd: usize,
    accumulate: bool,
    a: *const f32,
    a_rs: usize,
    a_cs: usize,
    b: *const f32,
    ldb: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // An empty sum: the GEMM engine might not touch `dst`.
        if !accumulate {
            for i in 0..m {
                std::ptr::write_bytes(dst.add(i * ldd), 0, n);
            }
        }
        return;
    }
    let kc = k.div_ceil(k.div_ceil(GEMM_KC));
    let mut k0 = 0;
    while k0 < k {
        let kb = kc.min(k - k0);
        // Blocks after the first add to the sum so far.
        let acc = accumulate || k0 > 0;
        gemm::gemm(
            m,
            n,
            kb,
            dst,
            1,
            ldd as isize,
            acc,
            a.add(k0 * a_cs),
            a_cs as isize,
            a_rs as isize,
            b.add(k0 * ldb),
            1,
            ldb as isize,
            if acc { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
        k0 += kb;
    }
}

/// The longest sum [`sgemm`] hands to the `gemm` crate in one call.
const GEMM_KC: usize = 512;

thread_local! {
    /// Per-thread scratch buffers, reused across calls (see the module docs):
    /// a stack per slot, one buffer per level of nesting.
    static SCRATCH: [RefCell<Vec<Vec<f32>>>; 4] = const {
        [const { RefCell::new(Vec::new()) }; 4]
    };
}

/// The scratch slot of small per-call buffers (a Winograd transform's rows
/// of one channel), apart from the large operands of slots 0-2 so that a
/// transform running inside them does not take theirs.
pub(super) const SMALL: usize = 3;

/// Most buffers kept per slot and thread (levels of re-entrant nesting).
const SCRATCH_DEPTH: usize = 4;

/// Runs `f` on `len` elements of scratch buffer `slot` (stale contents):
/// [`Scratch::take`] for a closure.
pub(super) fn with_scratch<R>(slot: usize, len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    f(&mut Scratch::take(slot, len))
}

/// `len` elements of a per-thread scratch buffer (stale contents), given
/// back to its slot on drop.
///
/// The buffer is popped off its slot's stack while it is held, so a
/// re-entrant call on the same thread (rayon work stealing, as when the
/// head's two towers run side by side) takes the next buffer instead of a
/// `RefCell` panic, and finds it there again next time: a fresh 10 MB buffer
/// per nested call cost its zeroing and page faults (~3 ms each). Unlike
/// [`with_scratch`], it needs no closure: a closure written in an
/// `#[inline(always)]` function that gets AVX2 only by being inlined into a
/// `#[target_feature]` one (the portable Winograd transforms) is compiled
/// without it.
pub(super) struct Scratch {
    slot: usize,
    len: usize,
    buf: Vec<f32>,
}

impl Scratch {
    /// The next buffer of `slot`'s stack (a new one if it is empty), grown
    /// to at least `len` elements.
    pub(super) fn take(slot: usize, len: usize) -> Self {
        let mut buf = SCRATCH
            .with(|s| s[slot].borrow_mut().pop())
            .unwrap_or_default();
        if buf.len() < len {
            buf.resize(len, 0.0);
        }
        Self { slot, len, buf }
    }
}

impl std::ops::Deref for Scratch {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.buf[..self.len]
    }
}

impl std::ops::DerefMut for Scratch {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.buf[..self.len]
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        // (`try_with`: a buffer dropped while the thread exits is freed.)
        let _ = SCRATCH.try_with(|s| {
            let mut stack = s[self.slot].borrow_mut();
            if stack.len() < SCRATCH_DEPTH {
                stack.push(buf);
            }
        });
    }
}

/// An output of `b` images of `per` elements, each image filled by
/// `fill(i, its first element)`. Not zeroed first: zeroing a fresh 20 MB
/// output costs as much as the GEMM of a 1x1 conv.
///
/// # Safety
/// `fill` must write all `per` elements at the pointer it is given.
unsafe fn per_image_output(b: usize, per: usize, mut fill: impl FnMut(usize, SendPtr)) -> Vec<f32> {
    let len = b * per;
    let mut out = Vec::<f32>::with_capacity(len);
    let base = out.spare_capacity_mut().as_mut_ptr() as *mut f32;
    for i in 0..b {
        // SAFETY: image `i` lies within the allocation of `len` elements.
        fill(i, SendPtr(unsafe { base.add(i * per) }));
    }
    // SAFETY: `fill` wrote every image (the caller's promise).
    unsafe { out.set_len(len) };
    out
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
        // (The microkernels record their own time.)
        #[cfg(target_arch = "x86_64")]
        let t = (super::igemm::profiling() && p.micro.is_none()).then(std::time::Instant::now);
        // SAFETY: `run_image` writes all `out_img` elements of its image.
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
        #[cfg(target_arch = "x86_64")]
        if let Some(t) = t {
            let how = if residual.is_some() { "+residual" } else { "" };
            c.record_layer(p, (h, w), (ho, wo), how, t);
        }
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
        let Some(p) = c.packed.as_ref().filter(|p| PackedConv::accumulates(p)) else {
            bail!("PackedConv: this convolution cannot accumulate in place");
        };
        let x = contiguous_f32(s2, l2, "PackedConv: input")?;
        let (b, ci, h, w) = l2.shape().dims4()?;
        let (ho, wo) = c.check_shapes(l2.shape(), Some(l1.shape()))?;
        let acc = accumulator(s1, l1)?;
        let (in_img, out_img) = (ci * h * w, c.c_out * ho * wo);
        #[cfg(target_arch = "x86_64")]
        let t = super::igemm::profiling().then(std::time::Instant::now);
        for i in 0..b {
            let dst = SendPtr(acc[i * out_img..].as_mut_ptr());
            c.run_image(
                p,
                &x[i * in_img..(i + 1) * in_img],
                (h, w),
                dst,
                (ho, wo),
                None,
                self.relu,
                true,
            );
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(t) = t {
            c.record_layer(p, (h, w), (ho, wo), "+accumulate", t);
        }
        Ok(())
    }
}

/// The elements of an in-place op's accumulator (its destination), which
/// must be contiguous f32.
fn accumulator<'s>(s: &'s mut CpuStorage, l: &Layout) -> Result<&'s mut [f32]> {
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
        let x = contiguous_f32(s2, l2, "PackedConv: input")?;
        let (b, _, h, w) = l2.shape().dims4()?;
        c1.check_shapes(l2.shape(), Some(l1.shape()))?;
        let acc = accumulator(s1, l1)?;
        let n = h * w;
        let (in_img, mid_img, out_img) = (c1.c_in * n, c1.c_out * n, c2.c_out * n);
        #[cfg(target_arch = "x86_64")]
        let t = super::igemm::profiling().then(std::time::Instant::now);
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
            match band_count(h, w, threads, c1.band_pixels(p1)) {
                Some(bands) => {
                    let (xp, ap) = (SendPtr(xi.as_ptr() as *mut f32), SendPtr(a.as_mut_ptr()));
                    (0..bands).into_par_iter().for_each(|i| {
                        let (y0, y1) = band(i, bands, h);
                        let cols = (y0 * w, (y1 - y0) * w);
                        // SAFETY: this band owns columns `cols` of `a` and
                        // of `dst` (all channels); the second GEMM reads
                        // the first one's columns, on this thread.
                        unsafe {
                            c1.pointwise(p1, xp, cols, 0..c1.c_out, ap, &e1, true);
                            c2.pointwise(p2, ap, cols, 0..c2.c_out, dst, &e2, false);
                        }
                    });
                }
                None => {
                    c1.run_image(
                        p1,
                        xi,
                        (h, w),
                        SendPtr(a.as_mut_ptr()),
                        (h, w),
                        None,
                        self.relu,
                        true,
                    );
                    c2.run_image(p2, a, (h, w), dst, (h, w), None, self.next_relu, false);
                }
            }
        };
        // SAFETY: `fill` writes each image's `out_img` outputs: the bands
        // cover all columns and channels, as does `run_image`.
        let out = unsafe { per_image_output(b, out_img, fill) };
        #[cfg(target_arch = "x86_64")]
        if let Some(t) = t {
            let g = [c1.geom((h, w), (h, w)), c2.geom((h, w), (h, w))];
            super::igemm::record_layer(&g, "pointwise+accumulate, then pointwise", t);
        }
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
        let Some(p) = c.packed.as_ref().filter(|p| p.algo == Algo::Winograd) else {
            bail!("PackedConv: this convolution does not run levels together");
        };
        let x = contiguous_f32(s, l, "PackedConv: levels input")?;
        let (b, len) = l.shape().dims2()?;
        let (mut xo, mut oo) = (0, 0);
        let levels: Vec<super::winograd::Level> = self
            .levels
            .iter()
            .map(|&(h, w)| {
                let lv = super::winograd::Level {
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
        #[cfg(target_arch = "x86_64")]
        let t = super::igemm::profiling().then(std::time::Instant::now);
        let epi = Epilogue {
            bias: p.bias.as_deref(),
            residual: None,
            relu: self.relu,
            n: 0,
        };
        // SAFETY: `conv_levels` writes every level's output, which together
        // are the image's `oo` elements; the inputs lie within the image.
        let out = unsafe {
            per_image_output(b, oo, |i, dst| {
                super::winograd::conv_levels(
                    &p.winograd,
                    || c.oihw(),
                    &x[i * xo..(i + 1) * xo],
                    c.c_in,
                    &levels,
                    c.c_out,
                    dst.get(),
                    &epi,
                )
            })
        };
        #[cfg(target_arch = "x86_64")]
        if let Some(t) = t {
            let tile = p.winograd.tile_levels(c.c_out, &levels).m();
            let gs: Vec<_> = levels
                .iter()
                .map(|l| c.geom((l.h, l.w), (l.h, l.w)))
                .collect();
            super::igemm::record_layer(
                &gs[..1],
                &format!("winograd-f{tile} {} levels", gs.len()),
                t,
            );
        }
        Ok((CpuStorage::F32(out), Shape::from((b, oo))))
    }
}

/// Without ReLU or residual, so it can stand in for a candle conv layer.
impl Module for PackedConv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        PackedConv::forward(self, x, false, None)
    }
}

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
                    micro: Some(a1),
                    bias: b1,
                    ..
                }),
                Some(Packed {
                    micro: Some(a2),
                    bias: b2,
                    ..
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
        let part = |c: &PackedConv| {
            if keep_packed {
                c.clone()
            } else {
                PackedConv {
                    weight: c.weight.clone(),
                    bias: c.bias.clone(),
                    packed: None,
                    ..*c
                }
            }
        };
        Ok(Self {
            first: part(first),
            second: part(second),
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
        self.fused.is_some() && super::fast_path() && cpu_f32(x1) && cpu_f32(x2)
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
            contiguous_f32(s1, l1, "PackedConvSum: input")?,
            contiguous_f32(s2, l2, "PackedConvSum: input")?,
        );
        let (b, _, h1, w1) = l1.shape().dims4()?;
        let (_, _, h2, w2) = l2.shape().dims4()?;
        let (c1, c2) = (&self.sum.first, &self.sum.second);
        let (ho, wo) = c1.out_hw(h1, w1)?;
        let (g1, g2) = (c1.geom((h1, w1), (ho, wo)), c2.geom((h2, w2), (ho, wo)));
        let (in1, in2, out_img) = (c1.c_in * h1 * w1, c2.c_in * h2 * w2, c1.c_out * ho * wo);
        let epi = super::igemm::Epi {
            bias: bias.as_deref(),
            residual: None,
            relu: self.relu,
        };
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
        Ok((CpuStorage::F32(out), Shape::from((b, c1.c_out, ho, wo))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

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
            let pack = || PackedConv::new(&wt, Some(&bias), s, pad);
            // The microkernels never accumulate.
            #[cfg(target_arch = "x86_64")]
            let conv = super::super::igemm::with_microkernel(false, pack)?;
            #[cfg(not(target_arch = "x86_64"))]
            let conv = pack()?;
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
            let pack = || {
                Ok::<_, candle_core::Error>((
                    PackedConv::new(&w1, Some(&b1), 1, 0)?,
                    PackedConv::new(&w2, Some(&b2), s, pad)?,
                ))
            };
            #[cfg(target_arch = "x86_64")]
            let (first, next) = super::super::igemm::with_microkernel(false, pack)?;
            #[cfg(not(target_arch = "x86_64"))]
            let (first, next) = pack()?;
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
            let pack =
                || with_winograd_f4(f4, || PackedConv::new(&wt, Some(&bias), 1, (k - 1) / 2));
            #[cfg(target_arch = "x86_64")]
            let conv = super::super::igemm::with_microkernel(false, pack)?;
            #[cfg(not(target_arch = "x86_64"))]
            let conv = pack()?;
            assert_eq!(conv.runs_levels(), k == 3, "{label}");
            if k == 3 {
                let wl: Vec<_> = levels
                    .iter()
                    .map(|&(h, w)| super::super::winograd::Level { x: 0, out: 0, h, w })
                    .collect();
                let tile = conv
                    .packed
                    .as_ref()
                    .map(|p| p.winograd.tile_levels(co, &wl).m());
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
            for relu in [false, true] {
                let got = conv.forward_levels(&x, levels, relu)?;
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
