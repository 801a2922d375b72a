//! What the CPU and a tensor allow: AVX2 detection, and the f32 CPU data
//! the custom ops read.

use candle_core::{backend::BackendStorage, bail, CpuStorage, DType, Layout, Result, Tensor};

/// Whether elementwise loops may be compiled for AVX2 (8 lanes instead of
/// SSE's 4; the crate itself is built for baseline x86-64).
pub(crate) fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    false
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
