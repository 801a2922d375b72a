//! Fast CPU kernels behind candle custom ops: the convolution every layer of
//! the network runs through ([`PackedConv`]), GroupNorm fused with its
//! ReLU ([`FusedGroupNorm`]), the stem's padded max pool ([`max_pool2d`]) and
//! the FPN's nearest upsampling ([`upsample_nearest`]).
//!
//! Which convolution runs, chosen per CPU when the weights are packed:
//! AMX tiles (bf16x6, f32 accuracy) where the CPU and OS allow them, else
//! the AVX-512 microkernel; on CPUs without AVX-512 (AMD Zen 3 and other
//! AVX2 parts, and non-x86) the `gemm`-crate lowering with Winograd
//! F(4×4, 3×3) or F(2×2, 3×3) for the 3x3 convs.
//!
//! The fast paths cover f32 tensors on the CPU; everything else falls back
//! to candle's own ops, so other devices keep working.

/// `static NAME = on;` declares a [`Switch`] starting `on`, with its own
/// thread-local override. Followed by `pub fn set_x; pub fn with_x;` (each
/// with its doc comment), it also declares the hidden process-wide setter
/// `set_x(on)` and the thread-local `with_x(on, f)` that tests use.
macro_rules! switch {
    ($(#[$m:meta])* static $name:ident = $on:expr;) => {
        $(#[$m])*
        static $name: $crate::kernels::Switch = {
            thread_local! {
                static LOCAL: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) };
            }
            $crate::kernels::Switch::new(&LOCAL, $on)
        };
    };
    ($(#[$m:meta])* static $name:ident = $on:expr;
     $(#[$sm:meta])* pub fn $set:ident;
     $(#[$wm:meta])* pub fn $with:ident;) => {
        switch! { $(#[$m])* static $name = $on; }
        $(#[$sm])*
        #[doc(hidden)]
        pub fn $set(on: bool) {
            $name.set(on);
        }
        $(#[$wm])*
        #[doc(hidden)]
        pub fn $with<R>(on: bool, f: impl FnOnce() -> R) -> R {
            $name.with(on, f)
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod amx;
mod conv;
#[cfg(target_arch = "x86_64")]
mod igemm;
mod norm;
mod pool;
mod resize;
mod winograd;

use std::sync::atomic::{AtomicBool, Ordering};

use candle_core::{backend::BackendStorage, bail, CpuStorage, DType, Layout, Result, Tensor};

static FAST_PATH: AtomicBool = AtomicBool::new(true);

/// Switches the fast CPU kernels on (the default) or off for the whole
/// process. Off, [`PackedConv`] and [`FusedGroupNorm`] run candle's own ops
/// everywhere: for A/B comparisons of speed and results.
pub fn set_fast_path(on: bool) {
    FAST_PATH.store(on, Ordering::Relaxed);
}

/// Whether the fast CPU kernels are enabled (see [`set_fast_path`]).
pub fn fast_path() -> bool {
    FAST_PATH.load(Ordering::Relaxed)
}

/// A process-wide on/off setting (default on) that one thread can override
/// for the duration of a closure, so tests compare kernel paths side by
/// side without racing on the global. `local` is the thread's override.
pub(crate) struct Switch {
    global: AtomicBool,
    local: &'static std::thread::LocalKey<std::cell::Cell<Option<bool>>>,
}

impl Switch {
    /// A switch that starts `on`; see the `switch!` macro.
    pub(crate) const fn new(
        local: &'static std::thread::LocalKey<std::cell::Cell<Option<bool>>>,
        on: bool,
    ) -> Self {
        Self {
            global: AtomicBool::new(on),
            local,
        }
    }

    pub(crate) fn set(&self, on: bool) {
        self.global.store(on, Ordering::Relaxed);
    }

    /// This thread's override, else the process-wide setting.
    pub(crate) fn get(&self) -> bool {
        self.local
            .with(|o| o.get())
            .unwrap_or_else(|| self.global.load(Ordering::Relaxed))
    }

    /// Runs `f` with the setting `on` on this thread (restored afterwards,
    /// also if `f` panics).
    pub(crate) fn with<R>(&self, on: bool, f: impl FnOnce() -> R) -> R {
        struct Restore(
            &'static std::thread::LocalKey<std::cell::Cell<Option<bool>>>,
            Option<bool>,
        );
        impl Drop for Restore {
            fn drop(&mut self) {
                let prev = self.1;
                self.0.with(|o| o.set(prev));
            }
        }
        let _restore = Restore(self.local, self.local.with(|o| o.replace(Some(on))));
        f()
    }
}

/// Runs `f` on a thread of rayon's global pool (directly if already on one).
///
/// Every convolution splits its work over the pool. Called from a thread
/// outside it (`main`), each of the network's ~110 parallel sections is
/// injected into the pool and the caller sleeps until it is done, and the
/// pool's threads fall asleep between sections; from a pool thread the
/// sections are forked in place. On the R50 at 640x480 that is 10–20%
/// (0.55–0.60 s against 0.59–0.74 s in four alternating rounds). The
/// detector's entry points use this; call it around other direct uses of
/// the model.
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

/// Whether elementwise loops may be compiled for AVX2 (8 lanes instead of
/// SSE's 4; the crate itself is built for baseline x86-64).
fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether the fast kernels can take `t`: f32 on the CPU. (Whether they are
/// switched on is [`fast_path`].)
fn cpu_f32(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

/// One `[B, C, h, w]` per level of `x` (`[B, Σ C·h·w]`, level after
/// level, as [`PackedConv::forward_levels`] reads and writes them): views of
/// `x` for one image.
pub(crate) fn split_levels(x: &Tensor, c: usize, levels: &[(usize, usize)]) -> Result<Vec<Tensor>> {
    let b = x.dim(0)?;
    let mut off = 0;
    levels
        .iter()
        .map(|&(h, w)| {
            let l = x.narrow(1, off, c * h * w)?.reshape((b, c, h, w));
            off += c * h * w;
            l
        })
        .collect()
}

/// The levels ops' per-level path: `f` on each level of `x`, the results
/// stacked the same way. Checks first that `x` is `[B, Σ c·h·w]`.
fn map_levels(
    x: &Tensor,
    c: usize,
    levels: &[(usize, usize)],
    what: &str,
    f: impl Fn(&Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    check_levels(x, c, levels, what)?;
    let outs: Vec<Tensor> = split_levels(x, c, levels)?
        .iter()
        .map(|l| f(l)?.flatten_from(1))
        .collect::<Result<_>>()?;
    Tensor::cat(&outs, 1)
}

/// That `x` is `[B, Σ c·h·w]` for `levels`.
fn check_levels(x: &Tensor, c: usize, levels: &[(usize, usize)], what: &str) -> Result<()> {
    let (_, len) = x.dims2()?;
    let per: usize = levels.iter().map(|&(h, w)| c * h * w).sum();
    if len != per {
        bail!("{what}: levels input has {len} values per image, {levels:?} with {c} channels need {per}");
    }
    Ok(())
}

/// The f32 elements of a custom op's contiguous CPU input; `what` names it
/// in the error ("max_pool2d: input").
fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => bail!("{what} must be f32, got {:?}", s.dtype()),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{what} must be contiguous"),
    }
}

#[cfg(target_arch = "x86_64")]
#[doc(hidden)]
pub use amx::{amx_supported, set_amx, set_amx_kc, set_amx_rows, with_amx};
pub(crate) use conv::{chain_on, levels_on};
#[doc(hidden)]
pub use conv::{
    set_band_pixels, set_chain, set_levels, set_panel_bands, set_winograd, set_winograd_f4,
    with_chain, with_levels, with_panel_bands, with_winograd, with_winograd_f4,
};
pub use conv::{PackedConv, PackedConvSum};
#[cfg(target_arch = "x86_64")]
#[doc(hidden)]
pub use igemm::{
    set_avx512, set_band_max, set_kc, set_microkernel, set_profile, take_layer_times, with_avx512,
    with_microkernel,
};
pub use norm::FusedGroupNorm;
pub use pool::{max_pool2d, max_pool2d_candle};
pub use resize::{upsample_nearest, upsample_nearest_candle};
