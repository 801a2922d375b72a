//! Implicit-GEMM convolution on our own microkernels (x86-64 with
//! AVX-512F): the f32 AVX-512 kernel ([`avx512`]) and AMX tiles ([`amx`]).
//!
//! The convolution of one NCHW image is the GEMM `Out[Co × N] = W[Co × K] ·
//! B[K × N]` with `K = Ci·kh·kw` (OIHW order) and `N = Ho·Wo`, where `B` is the
//! im2col matrix. `B` is never materialised whole: each thread packs the
//! slice of it that it is about to use — `kc` rows × one band of output
//! pixels — straight from the input (strides, padding and zeros included),
//! into micro-panels of [`plan::NR`] pixels that stay in L1. The weights are
//! packed at load time. The microkernel keeps a tile of the output in
//! registers over `kc` steps, so the output is touched once per `kc` block;
//! bias, residual add and ReLU are applied to the tile before its last
//! store. Compared with per-tap GEMMs on the `gemm` crate this removes the
//! per-call repacking and the nine read-modify-write passes over the output.
//!
//! Work is split over rayon into items of (pixel band, output-channel range)
//! with roughly equal work per item and at least a few items per thread
//! ([`plan`]).
//!
//! Neither kernel can run on the project's current (AMD Zen 3) machines:
//! both are checked against the portable path before first use
//! (`kernels::check`).

pub(crate) mod amx;
pub(crate) mod avx512;
pub(crate) mod plan;

use std::sync::OnceLock;

pub(crate) use plan::Part;

use super::epilogue::Epilogue;
use super::options::{Avx512, KernelOptions, KernelPath, MicroTuning};

/// Fewest output channels a convolution needs to run on AMX: below 32 the
/// AMX kernel's channel padding and its bf16 split of B cost more than its
/// faster products win (the head's 5- and 21-channel outputs: 8.9 against
/// 4.1 ms at P3).
pub(crate) const AMX_MIN_CO: usize = 32;

/// Whether the CPU has AVX-512F (detected once).
pub(crate) fn has_avx512() -> bool {
    static CAPS: OnceLock<bool> = OnceLock::new();
    *CAPS.get_or_init(|| is_x86_feature_detected!("avx512f"))
}

/// Whether `opts` put convolutions on the microkernels on this CPU
/// ([`Avx512`]).
pub(crate) fn selected(opts: &KernelOptions) -> bool {
    match opts.avx512 {
        Avx512::Off => false,
        Avx512::On => has_avx512(),
        Avx512::Auto => has_avx512() && opts.amx && has_amx(),
    }
}

/// Whether the CPU and OS can run the AMX kernel.
pub(crate) fn has_amx() -> bool {
    amx::supported()
}

/// A convolution's weights packed for one of the microkernels, with the
/// tuning of its work split.
#[derive(Debug, Clone)]
pub(crate) struct PackedA {
    weights: Weights,
    tune: MicroTuning,
    /// Test hook: the kernel's output is corrupted
    /// ([`super::KernelOptions::corrupt`]).
    corrupt: bool,
}

#[derive(Debug, Clone)]
enum Weights {
    Avx512(avx512::Weights),
    Amx(Box<amx::AmxA>),
}

impl PackedA {
    /// From `[Co, Ci, kh, kw]` (OIHW) weights of a convolution with this
    /// stride: for AMX if `amx` (which the caller checked the CPU has) and
    /// there are enough output channels, with AMX's row-shift packing for
    /// stride-1 convs with `kh > 1`; else for the AVX-512 kernel. `corrupt`:
    /// the test hook, for the kernel it names.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new_conv(
        w: &[f32],
        co: usize,
        ci: usize,
        (kh, kw): (usize, usize),
        stride: usize,
        amx: bool,
        tune: MicroTuning,
        corrupt: Option<KernelPath>,
    ) -> Self {
        let k = ci * kh * kw;
        let amx = amx && co >= AMX_MIN_CO;
        let path = if amx {
            KernelPath::Amx
        } else {
            KernelPath::Avx512
        };
        let weights = if amx {
            let mut a = amx::AmxA::new(w, co, k);
            if stride == 1 && kh > 1 {
                a = a.with_rows(w, co, ci, (kh, kw));
            }
            Weights::Amx(Box::new(a))
        } else {
            Weights::Avx512(avx512::Weights::new(w, co, k))
        };
        Self {
            weights,
            tune,
            corrupt: corrupt == Some(path),
        }
    }

    /// Whether [`Self::unpack`] gives the weights back.
    pub(crate) fn reversible(&self) -> bool {
        matches!(self.weights, Weights::Avx512(_))
    }

    /// The `[Co, K]` weights back, bit for bit, where the packing allows
    /// it: the f32 kernel's panels (a permutation); `None` for AMX's bf16
    /// parts.
    pub(crate) fn unpack(&self, co: usize) -> Option<Vec<f32>> {
        match &self.weights {
            Weights::Avx512(w) => Some(w.unpack(co)),
            Weights::Amx(_) => None,
        }
    }

    /// The weights of `[a | b]` (`[Co, K_a + K_b]`) from two packings with
    /// the same `Co`; `None` when they were packed for different kernels.
    pub(crate) fn concat(a: &Self, b: &Self) -> Option<Self> {
        let weights = match (&a.weights, &b.weights) {
            (Weights::Amx(x), Weights::Amx(y)) => Weights::Amx(Box::new(amx::AmxA::concat(x, y))),
            (Weights::Avx512(x), Weights::Avx512(y)) => {
                Weights::Avx512(avx512::Weights::concat(x, y))
            }
            _ => return None,
        };
        Some(Self {
            weights,
            tune: a.tune,
            corrupt: a.corrupt || b.corrupt,
        })
    }

    /// Whether the weights were packed for the AMX kernel.
    pub(crate) fn is_amx(&self) -> bool {
        matches!(self.weights, Weights::Amx(_))
    }
}

/// `out[Co × Ho·Wo] = epi(conv(x))` for one image: [`conv_parts`] of one part.
///
/// # Safety
/// As [`conv_parts`].
pub(crate) unsafe fn conv_image(part: Part, a: &PackedA, out: *mut f32, epi: Epilogue) {
    // SAFETY: the caller's promise.
    unsafe { conv_parts(&[part], a, out, epi) }
}

/// `out = epi(Σᵢ convᵢ(xᵢ))`: convolutions of several inputs onto the same
/// output, as one GEMM whose `K` runs over the parts in order (`a` holds
/// their weights side by side, `[Co, K₀ + K₁ + …]`). All parts share `co`,
/// `ho` and `wo`. `out` may be uninitialised: every element is written.
///
/// # Safety
/// The CPU must have AVX-512F (and AMX, for weights packed for it); `out`
/// must hold `co · ho · wo` elements and not alias any input or the
/// residual; each part's `x` must hold its `ci · h · w` elements.
pub(crate) unsafe fn conv_parts(parts: &[Part], a: &PackedA, out: *mut f32, epi: Epilogue) {
    // SAFETY: the caller's promise, for the kernel the weights were packed for.
    unsafe {
        match &a.weights {
            Weights::Avx512(w) => avx512::conv_parts(parts, w, &a.tune, out, epi),
            Weights::Amx(w) => amx::conv_parts(parts, w, &a.tune, out, epi),
        }
        let g = parts.first().map(|p| p.g);
        if a.corrupt && g.is_some_and(|g| g.co * g.ho * g.wo > 0) {
            *out += 1.0;
        }
    }
}
