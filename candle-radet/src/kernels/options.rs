//! [`KernelOptions`]: which kernels a model runs, fixed when it is built.
//!
//! Every packed convolution keeps a copy of the options it was built with,
//! so they hold wherever it runs, including on rayon's worker threads.

use std::sync::{Arc, Mutex};

/// Which fast CPU kernels a [`crate::RadetModel`] (or one
/// [`super::PackedConv`]) runs. `Default` is the fastest tested path for
/// the CPU it runs on; every field only chooses between implementations of
/// the same convolution, so results agree to f32 rounding whatever is set.
///
/// ```
/// use candle_radet::kernels::{KernelOptions, Winograd};
/// // candle's own ops everywhere: the baseline the fast kernels are measured against.
/// let candle = KernelOptions::candle();
/// assert!(!candle.fast);
/// // The default path, without Winograd for the 3x3 convs.
/// let opts = KernelOptions { winograd: Winograd::Off, ..Default::default() };
/// assert!(opts.fast && opts.chain);
/// ```
#[derive(Clone, Debug)]
pub struct KernelOptions {
    /// The fast CPU kernels (default on). Off, every convolution, GroupNorm,
    /// pool and upsampling runs on candle's own ops.
    pub fast: bool,
    /// 3x3 stride-1 convolutions on the `gemm`-crate lowering (CPUs without
    /// AVX-512): Winograd F(4×4, 3×3) on large images and F(2×2, 3×3) on
    /// small ones ([`Winograd::F4`], the default), F(2×2) only, or shifted
    /// GEMMs ([`Winograd::Off`]).
    pub winograd: Winograd,
    /// Keep each Winograd conv's transformed weights once made (default
    /// off): they are 16/9 (F(2×2)) or 4 (F(4×4)) times the weight's size,
    /// 189 MB for a whole R50 at 640x480. Off, each call (once per batch)
    /// transforms the weights again, in a scratch buffer: R50 took 1.05x
    /// the time on a Zen 3 CPU, at 0.29 GB peak RSS instead of 0.46. The
    /// results are the same bits either way.
    pub keep_winograd: bool,
    /// Winograd F(4×4)'s input, output and output-gradient transforms in
    /// AVX2 intrinsics where the CPU has AVX2 (default on; off: the portable
    /// transforms, the same bits).
    pub winograd_avx2: bool,
    /// With [`Self::winograd_avx2`], the transforms on AVX-512F vectors (16
    /// tiles each instead of 8) where the CPU has AVX-512F (default on; the
    /// same bits).
    pub winograd_avx512: bool,
    /// Where our AVX-512 microkernel (and AMX) runs instead of the
    /// `gemm`-crate lowering (default [`Avx512::Auto`]).
    pub avx512: Avx512,
    /// AMX tiles (bf16x6, f32 accuracy) for convolutions of 32+ output
    /// channels where the CPU and OS allow them (default on).
    pub amx: bool,
    /// Run a ResNet block's last 1x1 conv and the next block's first one
    /// band by band, while the sum is in cache (default on; the same bits).
    pub chain: bool,
    /// Run each head tower layer on all pyramid levels at once where the
    /// towers run as Winograd (default on).
    pub levels: bool,
    /// im2col bands sized to their operand panel (default on; the same bits).
    pub panel_bands: bool,
    /// The target output pixels per band of rows on the `gemm` lowering
    /// (default 1024; 0: never banded). Speed only.
    pub band_pixels: usize,
    /// Threads of the model's own rayon pool; `None` (the default) runs on
    /// rayon's global pool.
    pub threads: Option<usize>,
    /// Check each ISA-specific path (AVX-512, AMX, the AVX2 Winograd
    /// transforms) against the portable one on a small convolution the
    /// first time it would be used, and fall back to the portable path,
    /// with one warning, if they differ (default on).
    pub self_check: bool,
    /// Microkernel tuning (speed only).
    pub micro: MicroTuning,
    /// Records every fast-path convolution's geometry, lowering and wall
    /// time (for `bench --layers` and tests); `None` (the default) records
    /// nothing.
    pub profile: Option<LayerTimes>,
    /// Test hook: corrupts the output of this path, so that tests can check
    /// that [`Self::self_check`] catches a broken path.
    #[doc(hidden)]
    pub corrupt: Option<KernelPath>,
}

impl Default for KernelOptions {
    fn default() -> Self {
        Self {
            fast: true,
            winograd: Winograd::F4,
            keep_winograd: false,
            winograd_avx2: true,
            winograd_avx512: true,
            avx512: Avx512::Auto,
            amx: true,
            chain: true,
            levels: true,
            panel_bands: true,
            band_pixels: 1024,
            threads: None,
            self_check: true,
            micro: MicroTuning::default(),
            profile: None,
            corrupt: None,
        }
    }
}

impl KernelOptions {
    /// candle's own ops everywhere (`fast: false`).
    pub fn candle() -> Self {
        Self {
            fast: false,
            ..Self::default()
        }
    }

    /// Whether `path`'s output is to be corrupted (the test hook).
    pub(crate) fn corrupts(&self, path: KernelPath) -> bool {
        self.corrupt == Some(path)
    }
}

/// Where convolutions run on our AVX-512 microkernel (or AMX tiles) rather
/// than on the `gemm`-crate lowering, with Winograd for the 3x3 convs
/// (whose GEMMs run on AVX-512 too where the CPU has it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Avx512 {
    /// Where the CPU has AMX and [`KernelOptions::amx`] allows it: AMX
    /// tiles (the AVX-512 microkernel for convs of fewer than 32 outputs).
    /// Elsewhere the `gemm`-crate lowering ([`Avx512::Off`]), whose
    /// Winograd convs (GEMMs on AVX-512 where the CPU has it) beat the
    /// microkernel on AVX-512 CPUs without AMX: R50 at 640x480 on an AMD
    /// EPYC Zen 5 in 0.83x the time of the microkernel for the backbone and
    /// FPN with Winograd for the head, at the same peak RSS (the
    /// transformed weights made per call, [`KernelOptions::keep_winograd`]).
    #[default]
    Auto,
    /// Wherever the CPU has AVX-512F (the leanest path: no Winograd
    /// buffers).
    On,
    /// Never: the path of CPUs without AVX-512 (and no AMX).
    Off,
}

impl std::str::FromStr for Avx512 {
    type Err = crate::Error;
    /// `auto`, `on` or `off` (as `bench --avx512` takes them).
    fn from_str(s: &str) -> crate::Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "on" => Ok(Self::On),
            "off" => Ok(Self::Off),
            _ => Err(crate::Error::InvalidArgument(format!(
                "unknown AVX-512 choice {s:?} (expected auto, on or off)"
            ))),
        }
    }
}

/// How 3x3 stride-1 convolutions are lowered on the `gemm`-crate path.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Winograd {
    /// F(4×4, 3×3) on images of 64+ tiles with 16+ output channels, else
    /// F(2×2, 3×3).
    #[default]
    F4,
    /// F(2×2, 3×3) only.
    F2,
    /// No Winograd: shifted GEMMs.
    Off,
}

/// The ISA-specific kernel paths, each checked against the portable path
/// before first use (see [`KernelOptions::self_check`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum KernelPath {
    /// The AVX-512 microkernel.
    Avx512,
    /// The AMX tile kernel.
    Amx,
    /// Winograd F(4×4)'s AVX2 transforms.
    WinogradAvx2,
    /// Winograd F(4×4)'s AVX-512F transforms.
    WinogradAvx512,
}

impl KernelPath {
    /// Every path.
    pub const ALL: [KernelPath; 4] = [
        Self::Avx512,
        Self::Amx,
        Self::WinogradAvx2,
        Self::WinogradAvx512,
    ];
}

/// Tuning of the microkernels' work split (speed only, never results).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MicroTuning {
    /// The most `K` rows per packed block of the AVX-512 microkernel
    /// (default 192: a `kc × 48` micro-panel of 36 KB stays in a 48 KB L1).
    pub kc: usize,
    /// The most output pixels per work item (default 384).
    pub band_max: usize,
    /// The most `K` rows per packed block on AMX (a multiple of 32; default 256).
    pub amx_kc: usize,
    /// AMX's row-shift packing of stride-1 convs (default on).
    pub amx_rows: bool,
}

impl Default for MicroTuning {
    fn default() -> Self {
        Self {
            kc: 192,
            band_max: 384,
            amx_kc: 256,
            amx_rows: true,
        }
    }
}

/// A shared record of `(description, nanoseconds)` per convolution run, in
/// call order: set [`KernelOptions::profile`] to one, run, then
/// [`LayerTimes::take`].
///
/// ```
/// use candle_core::{Device, Tensor};
/// use candle_radet::kernels::{KernelOptions, LayerTimes, PackedConv};
/// let times = LayerTimes::default();
/// let opts = KernelOptions { profile: Some(times.clone()), ..Default::default() };
/// let w = Tensor::randn(0f32, 1.0, (8, 8, 1, 1), &Device::Cpu)?;
/// let conv = PackedConv::with_options(&w, None, 1, 0, &opts)?;
/// conv.forward(&Tensor::randn(0f32, 1.0, (1, 8, 4, 4), &Device::Cpu)?, false, None)?;
/// assert_eq!(times.take().len(), 1);
/// # Ok::<(), candle_core::Error>(())
/// ```
#[derive(Clone, Debug, Default)]
pub struct LayerTimes(Arc<Mutex<Vec<(String, u64)>>>);

impl LayerTimes {
    /// The records since the last call, in call order.
    pub fn take(&self) -> Vec<(String, u64)> {
        self.0
            .lock()
            .map(|mut v| std::mem::take(&mut *v))
            .unwrap_or_default()
    }

    /// Records one run of `what` (geometry and lowering) started at `t`.
    pub(crate) fn record(&self, what: String, t: std::time::Instant) {
        let ns = t.elapsed().as_nanos() as u64;
        if let Ok(mut v) = self.0.lock() {
            v.push((what, ns));
        }
    }
}
