//! Fast CPU kernels behind candle custom ops: the convolution every layer of
//! the network runs through ([`PackedConv`]), GroupNorm fused with its
//! ReLU ([`FusedGroupNorm`]), the stem's padded max pool ([`max_pool2d`]) and
//! the FPN's nearest upsampling ([`upsample_nearest`]).
//!
//! Which convolution runs is chosen per CPU when the weights are packed,
//! within what the [`KernelOptions`] allow: AMX tiles (bf16x6, f32
//! accuracy) where the CPU and OS allow them, else the AVX-512
//! microkernel; on CPUs without AVX-512 (AMD Zen 3 and other AVX2 parts,
//! and non-x86) the `gemm`-crate lowering with Winograd F(4×4, 3×3) or
//! F(2×2, 3×3) for the 3x3 convs. Each ISA-specific path is checked against
//! the portable one before its first use ([`KernelOptions::self_check`]).
//!
//! The fast paths cover f32 tensors on the CPU; everything else falls back
//! to candle's own ops, so other devices keep working.
//!
//! The modules, each using only those listed before it:
//!
//! - leaves: `options` ([`KernelOptions`]), `cpu` (AVX2 detection, f32
//!   inputs), `levels` (stacked pyramid levels), `ptr` (the shared output
//!   pointer), `scratch` (per-thread buffers), `epilogue` (bias, residual,
//!   ReLU), `geom`, `sgemm` (the blocked GEMM on the `gemm` crate);
//! - lowerings: `im2col` (1x1, shifted and im2col GEMMs), `winograd`
//!   (F(2×2) and F(4×4), with AVX2 and AVX-512 transforms), `igemm` (the AVX-512
//!   microkernel and AMX, x86-64 only);
//! - `check` (the first-use check of the ISA paths), `packed` (packing and
//!   per-image dispatch), `conv` (the custom ops), `sum`
//!   ([`PackedConvSum`]), `plan` (how a model's layers are scheduled);
//! - `norm`, `pool`, `resize`: the other layers' kernels;
//! - the training network's kernels: `train_conv` (its convolution and
//!   backward, [`conv2d_train`], with a bias [`conv2d_bias_train`]),
//!   `train_norm` (BatchNorm / GroupNorm (+ ReLU) and their backward,
//!   [`norm_act`]), `train_pool` (the stem's max pool,
//!   [`max_pool_3x3_s2`]), `train_fused` (a conv with the norm, ReLU and
//!   pool after it as one op, [`conv_norm_act`]), `train_upsample` (the
//!   FPN's top-down sum, [`add_upsampled`]).

pub(crate) mod cpu;
mod levels;
mod options;

mod epilogue;
mod geom;
mod ptr;
mod scratch;
mod sgemm;

#[cfg(target_arch = "x86_64")]
mod igemm;
mod im2col;
mod winograd;

mod check;
mod conv;
mod packed;
mod sum;

pub mod plan;

mod norm;
mod pool;
mod resize;
mod train_conv;
mod train_fused;
mod train_norm;
mod train_pool;
mod train_upsample;

/// Runs `f` on a thread of rayon's global pool (directly if already on one).
///
/// Every convolution splits its work over the pool. Called from a thread
/// outside it (`main`), each of the network's ~110 parallel sections is
/// injected into the pool and the caller sleeps until it is done, and the
/// pool's threads fall asleep between sections; from a pool thread the
/// sections are forked in place. On the R50 at 640x480 that is 10–20%
/// (0.55–0.60 s against 0.59–0.74 s in four alternating rounds). A model
/// without its own pool runs its entry points through this
/// ([`crate::RadetModel::install`]); use that around direct calls of its
/// stages.
///
/// ```
/// let on_pool = candle_radet::kernels::on_worker(|| rayon::current_thread_index().is_some());
/// assert!(on_pool);
/// ```
pub fn on_worker<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        rayon::scope(|_| f())
    }
}

pub use norm::FusedGroupNorm;
pub use options::{Avx512, KernelOptions, KernelPath, LayerTimes, MicroTuning, Winograd};
pub use packed::PackedConv;
pub use pool::{max_pool2d, max_pool2d_candle};
pub use resize::{upsample_nearest, upsample_nearest_candle};
pub use sum::PackedConvSum;
pub use train_conv::{add_bias, conv2d_bias_train, conv2d_train};
pub use train_fused::{conv_norm_act, conv_norm_add_relu, ConvNorm};
pub use train_norm::{add_relu_train, norm_act, relu_train, Norm, NormOutput};
pub use train_pool::max_pool_3x3_s2;
pub use train_upsample::add_upsampled;

/// Whether this CPU can run the AMX kernel (whatever the options say).
pub fn amx_supported() -> bool {
    path_supported(KernelPath::Amx)
}

/// Whether `opts` put this CPU's convolutions on the AVX-512 microkernel
/// (or AMX tiles) rather than the `gemm`-crate lowering ([`Avx512`]),
/// before the first-use check ([`KernelOptions::self_check`]).
pub fn uses_microkernel(opts: &KernelOptions) -> bool {
    #[cfg(target_arch = "x86_64")]
    return opts.fast && igemm::selected(opts);
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = opts;
        false
    }
}

/// Whether this CPU (and OS) can run `path` (whatever the options say).
pub fn path_supported(path: KernelPath) -> bool {
    match path {
        KernelPath::WinogradAvx2 => cpu::has_avx2(),
        #[cfg(target_arch = "x86_64")]
        KernelPath::WinogradAvx512 => igemm::has_avx512(),
        #[cfg(not(target_arch = "x86_64"))]
        KernelPath::WinogradAvx512 => false,
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx512 => igemm::has_avx512(),
        #[cfg(target_arch = "x86_64")]
        KernelPath::Amx => igemm::has_avx512() && igemm::has_amx(),
        #[cfg(not(target_arch = "x86_64"))]
        KernelPath::Avx512 | KernelPath::Amx => false,
    }
}
