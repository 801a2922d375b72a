//! [`PackedConv`]: a convolution's weights packed at load for the lowering
//! the options and the CPU select, and the dispatch of one image to it.
//! Its tensor-level entry points (`forward`, ...) and the custom ops they
//! run are in `conv.rs`.

use candle_core::{bail, DType, Result, Tensor};

use super::check;
use super::epilogue::Epilogue;
use super::im2col::GemmConv;
use super::options::{KernelOptions, KernelPath, Winograd};
use super::ptr::SendPtr;
use super::winograd::Transformed;

/// A 2-D convolution (square stride and padding, dilation 1, one group) with
/// optional bias, whose weights are packed once for the fast CPU path
/// chosen by its [`KernelOptions`].
///
/// On a CPU with f32 tensors, [`PackedConv::forward`] runs the fast path
/// (unless the options turned it off); on other devices or dtypes it runs
/// candle's own `conv2d` (so `--features cuda|metal` keep working) followed
/// by the same epilogue.
///
/// Which lowering runs, chosen when the weights are packed: AMX tiles
/// (bf16x6, f32 accuracy) where the CPU and OS allow them, else the
/// AVX-512 microkernel; on CPUs without AVX-512 (AMD Zen 3 and other AVX2
/// parts, and non-x86), or with [`super::Avx512::Off`], the `gemm`-crate
/// lowering, with Winograd F(4×4, 3×3) or F(2×2, 3×3) for 3x3 stride-1
/// convs.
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
    /// The `[Co, Ci, kh, kw]` weight as given, kept only where the packed
    /// form cannot give it back ([`Self::weight`]): each weight is held once.
    pub(super) weight: Option<Tensor>,
    pub(super) bias: Option<Tensor>,
    /// The fast path's packing; `None` when it does not run (off in the
    /// options, or weights not f32 on the CPU).
    pub(super) packed: Option<Packed>,
    pub(super) c_out: usize,
    pub(super) c_in: usize,
    pub(super) kh: usize,
    pub(super) kw: usize,
    pub(super) stride: usize,
    pub(super) padding: usize,
    pub(super) opts: KernelOptions,
}

/// The fast path's weights and bias.
#[derive(Debug, Clone)]
pub(super) struct Packed {
    pub(super) lowered: Lowered,
    pub(super) bias: Option<Vec<f32>>,
}

/// The lowering a convolution runs on, with its packed weights.
#[derive(Debug, Clone)]
pub(super) enum Lowered {
    /// The `gemm`-crate lowering: 1x1, shifted GEMMs or im2col.
    Gemm(GemmConv),
    /// 3x3, stride 1, padding 1: Winograd F(2×2, 3×3) or F(4×4, 3×3), 16
    /// or 36 GEMMs with 4/9 or 1/4 of the multiply-adds. The weights are
    /// transformed on first use per tile size, from [`PackedConv::weight`].
    Winograd(Transformed),
    /// Any shape: implicit GEMM on the AVX-512 microkernel or AMX tiles.
    #[cfg(target_arch = "x86_64")]
    Micro(super::igemm::PackedA),
}

impl PackedConv {
    /// Packs `weight` (`[Co, Ci, kh, kw]`) and `bias` (`[Co]`) for the
    /// default [`KernelOptions`].
    pub fn new(
        weight: &Tensor,
        bias: Option<&Tensor>,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        Self::with_options(weight, bias, stride, padding, &KernelOptions::default())
    }

    /// Packs `weight` (`[Co, Ci, kh, kw]`) and `bias` (`[Co]`) for the path
    /// `opts` selects on this CPU; the conv keeps `opts` for its runs.
    ///
    /// Weights on a CPU in f32 are copied into the fast path's layout
    /// (unless `opts.fast` is off); others are kept only for candle's path.
    pub fn with_options(
        weight: &Tensor,
        bias: Option<&Tensor>,
        stride: usize,
        padding: usize,
        opts: &KernelOptions,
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
        let packed = if opts.fast && super::cpu::cpu_f32(weight) {
            let oihw: Vec<f32> = weight.flatten_all()?.to_vec1()?;
            let shape = (c_out, c_in, kh, kw);
            let lowered = Self::lower(oihw, shape, stride, padding, opts);
            let bias = match bias {
                Some(b) => Some(b.to_dtype(DType::F32)?.to_vec1()?),
                None => None,
            };
            Some(Packed { lowered, bias })
        } else {
            None
        };
        // The GEMM and Winograd lowerings and the f32 microkernel keep the
        // weights in a form they give back exactly; AMX's bf16 parts do not.
        let keep = match &packed {
            None => true,
            #[cfg(target_arch = "x86_64")]
            Some(Packed {
                lowered: Lowered::Micro(a),
                ..
            }) => !a.reversible(),
            Some(_) => false,
        };
        Ok(Self {
            weight: keep.then(|| weight.clone()),
            bias: bias.cloned(),
            packed,
            c_out,
            c_in,
            kh,
            kw,
            stride,
            padding,
            opts: opts.clone(),
        })
    }

    /// The lowering for this shape, CPU and `opts`, with the weights packed
    /// for it. Each ISA-specific path is used only if it passed its
    /// first-use check ([`check::passes`]).
    fn lower(
        oihw: Vec<f32>,
        (c_out, c_in, kh, kw): (usize, usize, usize, usize),
        stride: usize,
        padding: usize,
        opts: &KernelOptions,
    ) -> Lowered {
        #[cfg(target_arch = "x86_64")]
        {
            use super::igemm;
            if igemm::selected(opts) && check::passes(KernelPath::Avx512, opts) {
                let amx = opts.amx
                    && c_out >= igemm::AMX_MIN_CO
                    && igemm::has_amx()
                    && check::passes(KernelPath::Amx, opts);
                let (k, tune) = ((kh, kw), opts.micro);
                let a = igemm::PackedA::new_conv(
                    &oihw,
                    c_out,
                    c_in,
                    k,
                    stride,
                    amx,
                    tune,
                    opts.corrupt,
                );
                return Lowered::Micro(a);
            }
        }
        let winograd = (kh, kw, stride, padding) == (3, 3, 1, 1) && c_in >= 8 && c_out >= 8;
        if winograd && opts.winograd != Winograd::Off {
            let tr = Transformed::with_options(&oihw, (c_out, c_in), opts);
            return Lowered::Winograd(tr);
        }
        Lowered::Gemm(GemmConv::new(
            oihw,
            (c_out, c_in, kh, kw),
            stride,
            padding,
            opts,
        ))
    }

    /// The `[Co, Ci, kh, kw]` weight it was made from, bit for bit (from
    /// the packed form when that is the only copy: a new tensor each call).
    pub fn weight(&self) -> Result<Tensor> {
        if let Some(w) = &self.weight {
            return Ok(w.clone());
        }
        let oihw = match &self.packed {
            Some(Packed {
                lowered: Lowered::Gemm(g),
                ..
            }) => g.oihw(),
            Some(Packed {
                lowered: Lowered::Winograd(t),
                ..
            }) => t.oihw(),
            #[cfg(target_arch = "x86_64")]
            Some(Packed {
                lowered: Lowered::Micro(a),
                ..
            }) => a
                .unpack(self.c_out)
                .expect("the weight is kept unless a lowering holds it"),
            _ => unreachable!("the weight is kept unless a lowering holds it"),
        };
        let shape = (self.c_out, self.c_in, self.kh, self.kw);
        Tensor::from_vec(oihw, shape, &candle_core::Device::Cpu)
    }

    /// `(Co, Ci, kh, kw)`.
    pub fn dims(&self) -> (usize, usize, usize, usize) {
        (self.c_out, self.c_in, self.kh, self.kw)
    }

    pub fn stride(&self) -> usize {
        self.stride
    }

    pub fn padding(&self) -> usize {
        self.padding
    }

    /// The `[Co]` bias, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// The options the weights were packed with (and runs use).
    pub fn options(&self) -> &KernelOptions {
        &self.opts
    }

    /// Whether the fast path runs this conv as Winograd. For tests and
    /// benchmarks.
    #[doc(hidden)]
    pub fn uses_winograd(&self) -> bool {
        self.transformed().is_some()
    }

    /// Whether this conv's Winograd transforms run as AVX2 code. For tests.
    #[doc(hidden)]
    pub fn uses_winograd_avx2(&self) -> bool {
        self.transformed().is_some_and(|t| t.simd().avx2())
    }

    /// Whether this conv's F(4×4) transforms run on AVX-512F vectors. For
    /// tests.
    #[doc(hidden)]
    pub fn uses_winograd_avx512(&self) -> bool {
        use super::winograd::Simd;
        self.transformed().is_some_and(|t| t.simd() == Simd::Avx512)
    }

    /// The output tile `m` of the Winograd F(m×m, 3×3) the fast path runs
    /// this conv with on an `h × w` input (2 or 4), if it uses Winograd. For
    /// tests and benchmarks.
    #[doc(hidden)]
    pub fn winograd_tile(&self, h: usize, w: usize) -> Option<usize> {
        self.transformed().map(|t| t.tile(h, w).m())
    }

    /// Whether the fast path runs this conv on AMX tiles (bf16x6). For
    /// tests and benchmarks.
    #[doc(hidden)]
    pub fn uses_amx(&self) -> bool {
        #[cfg(target_arch = "x86_64")]
        if let Some(Packed {
            lowered: Lowered::Micro(a),
            ..
        }) = &self.packed
        {
            return a.is_amx();
        }
        false
    }

    /// The Winograd weights, if this conv runs as Winograd.
    pub(super) fn transformed(&self) -> Option<&Transformed> {
        match &self.packed {
            Some(Packed {
                lowered: Lowered::Winograd(t),
                ..
            }) => Some(t),
            _ => None,
        }
    }

    /// The `gemm`-crate lowering, if this conv runs on it.
    pub(super) fn gemm(&self) -> Option<&GemmConv> {
        match &self.packed {
            Some(Packed {
                lowered: Lowered::Gemm(g),
                ..
            }) => Some(g),
            _ => None,
        }
    }

    /// The microkernel's geometry for an `h × w` input with output `ho × wo`.
    #[cfg(target_arch = "x86_64")]
    pub(super) fn geom(
        &self,
        (h, w): (usize, usize),
        (ho, wo): (usize, usize),
    ) -> super::geom::Geom {
        super::geom::Geom {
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
    pub(super) fn out_hw(&self, h: usize, w: usize) -> Result<(usize, usize)> {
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

    /// The lowering's name for an `h × w` input, as `bench --layers` and
    /// [`super::LayerTimes`] print it: `candle` (the fast path is off),
    /// `pointwise`, `shifted`, `im2col`, `winograd-f2`, `winograd-f4`,
    /// `micro` or `amx`. For tests and benchmarks.
    #[doc(hidden)]
    pub fn lowering_name(&self, h: usize, w: usize) -> &'static str {
        match &self.packed {
            None => "candle",
            Some(p) => match &p.lowered {
                Lowered::Gemm(g) => g.algo.name(),
                Lowered::Winograd(t) => match t.tile(h, w).m() {
                    4 => "winograd-f4",
                    _ => "winograd-f2",
                },
                #[cfg(target_arch = "x86_64")]
                Lowered::Micro(a) if a.is_amx() => "amx",
                #[cfg(target_arch = "x86_64")]
                Lowered::Micro(_) => "micro",
            },
        }
    }

    /// Records a run of this conv (and `more`) on an `h × w` input with
    /// output `ohw` started at `t` in the options' profile, as `how`.
    pub(super) fn record(
        &self,
        more: &[&PackedConv],
        (h, w): (usize, usize),
        ohw: (usize, usize),
        how: &str,
        t: Option<std::time::Instant>,
    ) {
        let (Some(times), Some(t)) = (&self.opts.profile, t) else {
            return;
        };
        let d: Vec<String> = std::iter::once(self)
            .chain(more.iter().copied())
            .map(|c| {
                format!(
                    "{}x{}/{} {}->{} @{}x{}",
                    c.kh, c.kw, c.stride, c.c_in, c.c_out, ohw.0, ohw.1
                )
            })
            .collect();
        let name = self.lowering_name(h, w);
        times.record(format!("{} {name}{how}", d.join(" + ")), t);
    }

    /// The start of a run, if the options profile runs.
    pub(super) fn clock(&self) -> Option<std::time::Instant> {
        self.opts
            .profile
            .as_ref()
            .map(|_| std::time::Instant::now())
    }

    /// One image on the packed lowering: `x` is `[Ci, H, W]`, `out` is
    /// `[Co, Ho, Wo]` (possibly uninitialised: every element is written),
    /// or with `accumulate` the initialised values the convolution is added
    /// to (only where [`GemmConv::accumulates`]).
    ///
    /// # Safety
    /// `out` must hold the image's `Co·Ho·Wo` outputs, nobody else may read
    /// or write them meanwhile, and they must not alias `x` or `residual`
    /// (`[Co, Ho, Wo]` too).
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn run_image(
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
        let epi = Epilogue {
            bias: p.bias.as_deref(),
            residual,
            relu,
            n,
        };
        match &p.lowered {
            #[cfg(target_arch = "x86_64")]
            Lowered::Micro(a) => {
                debug_assert!(!accumulate);
                let part = super::igemm::Part {
                    g: self.geom((h, w), (ho, wo)),
                    x,
                };
                // SAFETY: the microkernel was chosen at pack time on a CPU
                // with AVX-512F (and AMX for AMX weights); the caller's
                // promise for `out`.
                unsafe { super::igemm::conv_image(part, a, out.get(), epi) };
            }
            Lowered::Winograd(tr) => {
                debug_assert!(!accumulate);
                // SAFETY: the caller's promise (stride 1, padding 1: `Ho, Wo
                // = H, W`).
                unsafe { super::winograd::conv_image(tr, x, (h, w), out.get(), &epi) };
            }
            // SAFETY: the caller's promise.
            Lowered::Gemm(g) => unsafe { g.run_image(x, (h, w), out, (ho, wo), &epi, accumulate) },
        }
    }
}
