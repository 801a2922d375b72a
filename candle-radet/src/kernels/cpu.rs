//! What the CPU and a tensor allow: AVX2 detection, software prefetches,
//! and the f32 CPU data the custom ops read.

use candle_core::{backend::BackendStorage, bail, CpuStorage, DType, Layout, Result, Tensor};

/// Whether elementwise loops may be compiled for AVX2 (8 lanes instead of
/// SSE's 4; the crate itself is built for baseline x86-64).
pub(crate) fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Prefetches every cache line of `s` into L1 (a no-op off x86-64): for
/// streams the hardware prefetcher does not follow (a new plane, or more
/// rows at once than it tracks).
#[inline(always)]
pub(crate) fn prefetch_l1(s: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    prefetch_lines::<{ std::arch::x86_64::_MM_HINT_T0 }>(s);
    #[cfg(not(target_arch = "x86_64"))]
    let _ = s;
}

/// [`prefetch_l1`] into L2, for data needed a little later.
#[inline(always)]
pub(crate) fn prefetch_l2(s: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    prefetch_lines::<{ std::arch::x86_64::_MM_HINT_T1 }>(s);
    #[cfg(not(target_arch = "x86_64"))]
    let _ = s;
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn prefetch_lines<const HINT: i32>(s: &[f32]) {
    let base = s.as_ptr() as *const i8;
    // From the line holding s[0] to the one holding the last float.
    let mut at = base.wrapping_sub(base as usize & 63);
    let end = base.wrapping_add(4 * s.len());
    while at < end {
        // SAFETY: a prefetch does not fault.
        unsafe { std::arch::x86_64::_mm_prefetch::<HINT>(at) };
        at = at.wrapping_add(64);
    }
}

/// Whether the fast kernels can take `t`: f32 on the CPU. (Whether they are
/// switched on is [`super::KernelOptions::fast`].)
pub(crate) fn cpu_f32(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

/// The f32 elements of a custom op's contiguous CPU input; `what` names it
/// in the error ("max_pool2d: input").
pub(crate) fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => bail!("{what} must be f32, got {:?}", s.dtype()),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{what} must be contiguous"),
    }
}
