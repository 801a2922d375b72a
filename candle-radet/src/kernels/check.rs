//! The first-use check of each ISA-specific path against the portable one.
//!
//! The AVX-512 and AMX kernels cannot run on the machines this crate is
//! mostly tested on (AMD Zen 3), and the Winograd transforms are written
//! in intrinsics. So before a model first uses one of them, one
//! small convolution runs on it and on the portable `gemm` lowering; if the
//! two disagree beyond f32 rounding, the path is not used (in this process),
//! with one warning on stderr, and the portable path runs instead. A broken
//! path then costs speed, never wrong boxes.

use std::sync::OnceLock;

use super::epilogue::Epilogue;
use super::im2col::GemmConv;
use super::options::{KernelOptions, KernelPath};
use super::ptr::SendPtr;

/// Whether `path` may be used under `opts`: always when
/// [`KernelOptions::self_check`] is off; otherwise whether it matched the
/// portable path on a small convolution (run once per process, and once
/// more with the test hook [`KernelOptions::corrupt`] on that path).
///
/// The caller must have checked that the CPU can run `path`.
pub(crate) fn passes(path: KernelPath, opts: &KernelOptions) -> bool {
    if !opts.self_check {
        return true;
    }
    static RESULTS: [OnceLock<bool>; 2 * KernelPath::ALL.len()] =
        [const { OnceLock::new() }; 2 * KernelPath::ALL.len()];
    let corrupt = opts.corrupts(path);
    let slot = 2 * KernelPath::ALL.iter().position(|&p| p == path).unwrap_or(0) + corrupt as usize;
    *RESULTS[slot].get_or_init(|| {
        let err = discrepancy(path, corrupt.then_some(path));
        let ok = err <= TOLERANCE;
        if !ok {
            eprintln!(
                "candle-radet: the {path:?} kernels differ from the portable path by {err:.2e} \
                 of the largest output on a test convolution; using the portable path instead"
            );
        }
        ok
    })
}

/// The largest difference allowed, relative to the largest output: well
/// above f32 rounding of the test convolutions' sums (~1e-6), far below
/// what any wrong index or lane gives.
const TOLERANCE: f32 = 1e-4;

/// The test convolution of `path`: `(ci, co, h, w)`, 3x3, stride 1, padding 1.
/// Winograd: 81 4×4 tiles (F(4×4)) in rows of 9 (padded to whole vectors,
/// so the intrinsics run); its AVX-512F transforms: rows of 18 tiles, one
/// 16-tile vector and an 8-tile one. AMX: 32+ output channels and a width of 16 (its
/// row-shift packing). AVX-512: channel counts that are not multiples of
/// its 8-channel blocks or 48-pixel tiles.
fn shape(path: KernelPath) -> (usize, usize, usize, usize) {
    match path {
        KernelPath::WinogradAvx2 => (16, 16, 34, 35),
        KernelPath::WinogradAvx512 => (16, 16, 18, 70),
        KernelPath::Amx => (40, 48, 6, 16),
        KernelPath::Avx512 => (19, 21, 9, 13),
    }
}

/// max |path − portable| / max |portable| on `path`'s test convolution,
/// with the test hook `corrupt`.
fn discrepancy(path: KernelPath, corrupt: Option<KernelPath>) -> f32 {
    let (ci, co, h, w) = shape(path);
    // Deterministic values in [-1, 1).
    let mut state = 0x9e37_79b9_u32;
    let mut next = move || {
        state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        (state >> 8) as f32 / (1u32 << 23) as f32 - 1.0
    };
    let x: Vec<f32> = (0..ci * h * w).map(|_| next()).collect();
    let wt: Vec<f32> = (0..co * ci * 9).map(|_| 0.2 * next()).collect();
    let bias: Vec<f32> = (0..co).map(|_| next()).collect();
    let n = h * w;
    let epi = Epilogue {
        bias: Some(&bias),
        residual: None,
        relu: false,
        n,
    };
    let mut want = vec![0f32; co * n];
    let reference = GemmConv::new(wt.clone(), (co, ci, 3, 3), 1, 1, &KernelOptions::default());
    // SAFETY: `want` holds the `co·h·w` outputs and nothing else uses it.
    unsafe { reference.run_image(&x, (h, w), SendPtr(want.as_mut_ptr()), (h, w), &epi, false) };
    let mut got = vec![0f32; co * n];
    run_path(path, corrupt, &x, &wt, (ci, co, h, w), &epi, &mut got);
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    let diff = got
        .iter()
        .zip(&want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    if diff.is_nan() {
        return f32::INFINITY;
    }
    diff / scale.max(f32::MIN_POSITIVE)
}

/// The test convolution on `path` into `out`.
fn run_path(
    path: KernelPath,
    corrupt: Option<KernelPath>,
    x: &[f32],
    wt: &[f32],
    (ci, co, h, w): (usize, usize, usize, usize),
    epi: &Epilogue,
    out: &mut [f32],
) {
    match path {
        KernelPath::WinogradAvx2 | KernelPath::WinogradAvx512 => {
            use super::winograd::{Simd, Transformed};
            let simd = match path {
                KernelPath::WinogradAvx2 => Simd::Avx2,
                _ => Simd::Avx512,
            };
            let tr = Transformed::new(wt, (co, ci), true, simd, false, corrupt);
            // SAFETY: `out` holds the `co·h·w` outputs and aliases nothing.
            unsafe { super::winograd::conv_image(&tr, x, (h, w), out.as_mut_ptr(), epi) };
        }
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx512 | KernelPath::Amx => {
            use super::igemm::{conv_image, PackedA, Part};
            let tune = KernelOptions::default().micro;
            let amx = path == KernelPath::Amx;
            let a = PackedA::new_conv(wt, co, ci, (3, 3), 1, amx, tune, corrupt);
            let g = super::geom::Geom {
                ci,
                co,
                h,
                w,
                kh: 3,
                kw: 3,
                stride: 1,
                pad: 1,
                ho: h,
                wo: w,
            };
            // SAFETY: the caller checked that the CPU runs `path` (AVX-512F,
            // and AMX for `Amx`); `out` holds the `co·h·w` outputs.
            unsafe { conv_image(Part { g, x }, &a, out.as_mut_ptr(), *epi) };
        }
        #[cfg(not(target_arch = "x86_64"))]
        KernelPath::Avx512 | KernelPath::Amx => out.fill(f32::NAN),
    }
}
