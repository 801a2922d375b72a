//! Parity of the fast CPU convolution (`kernels::PackedConv`) with candle's
//! own `conv2d` (+ bias, residual, ReLU) on awkward shapes: strides, 1x1 with
//! stride, 7x7, channel counts not divisible by 16, 1xN / Nx1 images, batch 2.

use candle_core::{DType, Device, Tensor};
use candle_radet::kernels::{Avx512, KernelOptions, PackedConv, Winograd};

mod common;

/// Max |a − b| relative to max |b|. An all-zero reference (a ReLU over a
/// few all-negative outputs, e.g. one pixel of 8 channels: 1 in 256 draws)
/// must be matched exactly: 0 if `a` is all zeros too, else infinity.
fn rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    let m = common::max_abs(b);
    if m == 0.0 {
        return if common::max_abs(a) == 0.0 {
            0.0
        } else {
            f32::INFINITY
        };
    }
    common::max_abs_diff(a, b) / m
}

struct Case {
    b: usize,
    ci: usize,
    co: usize,
    h: usize,
    w: usize,
    k: (usize, usize),
    stride: usize,
    pad: usize,
}

#[allow(clippy::too_many_arguments)]
fn case(
    b: usize,
    ci: usize,
    co: usize,
    h: usize,
    w: usize,
    k: (usize, usize),
    stride: usize,
    pad: usize,
) -> Case {
    Case {
        b,
        ci,
        co,
        h,
        w,
        k,
        stride,
        pad,
    }
}

/// Whether a conv created with AMX requested (`amx`) must run on it: the
/// CPU has it and the conv has enough output channels (32).
fn expect_amx(amx: bool, co: usize) -> bool {
    amx && co >= 32 && candle_radet::kernels::amx_supported()
}

/// Runs every epilogue variant of one shape on each microkernel path (AMX
/// where the CPU has it, the f32 AVX-512 microkernel where it has that, the
/// `gemm` lowering elsewhere) and compares with candle.
fn check(c: &Case) {
    for amx in [true, false] {
        let opts = KernelOptions {
            avx512: Avx512::On,
            amx,
            ..Default::default()
        };
        check_epilogues(c, &opts, expect_amx(amx, c.co), &format!("amx={amx}"));
    }
}

/// The `gemm`-crate lowering, also where AVX-512 is present.
fn gemm_lowering() -> KernelOptions {
    KernelOptions {
        avx512: Avx512::Off,
        ..Default::default()
    }
}

/// The `gemm`-crate lowering (no microkernel, so no AMX either), with
/// Winograd for 3x3 stride-1 padding-1 convs of 8+ channels: F(4x4, 3x3) on
/// images of 64+ 4x4 tiles with 32+ output channels, else F(2x2, 3x3); then
/// F(2x2, 3x3) only, then no Winograd.
fn check_lowering(c: &Case) {
    let wt = Tensor::zeros((c.co, c.ci, c.k.0, c.k.1), DType::F32, &Device::Cpu).unwrap();
    let with = |winograd| KernelOptions {
        winograd,
        ..gemm_lowering()
    };
    let tile = |f4: bool| {
        let opts = with(if f4 { Winograd::F4 } else { Winograd::F2 });
        let conv = PackedConv::with_options(&wt, None, c.stride, c.pad, &opts).unwrap();
        conv.winograd_tile(c.h, c.w)
    };
    let winograd = c.k == (3, 3) && c.stride == 1 && c.pad == 1 && c.ci >= 8 && c.co >= 8;
    let f4 = winograd && c.co >= 32 && c.h.div_ceil(4) * c.w.div_ceil(4) >= 64;
    assert_eq!(tile(true), winograd.then_some(if f4 { 4 } else { 2 }));
    check_epilogues(c, &gemm_lowering(), false, "gemm lowering");
    if winograd {
        assert_eq!(tile(false), Some(2));
        if f4 {
            let opts = with(Winograd::F2);
            check_epilogues(c, &opts, false, "gemm lowering, F(2x2)");
        }
        let opts = with(Winograd::Off);
        let conv = PackedConv::with_options(&wt, None, c.stride, c.pad, &opts).unwrap();
        assert!(!conv.uses_winograd());
        check_epilogues(c, &opts, false, "gemm lowering, shifted GEMMs");
        let opts = KernelOptions {
            winograd_avx2: false,
            ..gemm_lowering()
        };
        check_epilogues(c, &opts, false, "gemm lowering, portable transforms");
        let opts = KernelOptions {
            winograd_avx512: false,
            ..gemm_lowering()
        };
        check_epilogues(c, &opts, false, "gemm lowering, AVX2 transforms");
    }
}

/// Every epilogue variant of one shape on the path `opts` select; `amx`
/// says whether that path must be AMX.
fn check_epilogues(c: &Case, opts: &KernelOptions, amx: bool, path: &str) {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (c.b, c.ci, c.h, c.w), &dev).unwrap();
    let wt = Tensor::randn(0f32, 0.2, (c.co, c.ci, c.k.0, c.k.1), &dev).unwrap();
    let bias = Tensor::randn(0f32, 1.0, c.co, &dev).unwrap();
    let reference = x.conv2d(&wt, c.pad, c.stride, 1, 1).unwrap();
    let res = Tensor::randn(0f32, 1.0, reference.dims(), &dev).unwrap();
    let label = format!(
        "b{} ci{} co{} {}x{} k{}x{} s{} p{} {path}",
        c.b, c.ci, c.co, c.h, c.w, c.k.0, c.k.1, c.stride, c.pad
    );
    for with_bias in [false, true] {
        let b = with_bias.then_some(&bias);
        let conv = PackedConv::with_options(&wt, b, c.stride, c.pad, opts).unwrap();
        assert_eq!(conv.uses_amx(), amx, "{label}");
        for relu in [false, true] {
            for residual in [None, Some(&res)] {
                let ours = conv.forward(&x, relu, residual).unwrap();
                let mut want = reference.clone();
                if with_bias {
                    want = want
                        .broadcast_add(&bias.reshape((1, c.co, 1, 1)).unwrap())
                        .unwrap();
                }
                if let Some(r) = residual {
                    want = (want + r).unwrap();
                }
                if relu {
                    want = want.relu().unwrap();
                }
                let d = rel_diff(&ours, &want);
                assert!(
                    d <= 1e-5,
                    "{label} bias={with_bias} relu={relu} residual={}: rel diff {d:e}",
                    residual.is_some()
                );
                // candle's path inside PackedConv gives the same.
                let cand = conv.forward_candle(&x, relu, residual).unwrap();
                assert!(rel_diff(&cand, &want) <= 1e-6);
            }
        }
    }
}

#[test]
fn pointwise_convs() {
    check(&case(1, 17, 61, 9, 13, (1, 1), 1, 0));
    check(&case(2, 64, 256, 12, 10, (1, 1), 1, 0));
    // Strided 1x1 (the downsample branch), odd sizes.
    check(&case(1, 61, 33, 11, 9, (1, 1), 2, 0));
    check(&case(2, 3, 17, 7, 8, (1, 1), 2, 0));
    // 1x1 with padding goes through the general path.
    check(&case(1, 5, 7, 4, 6, (1, 1), 1, 1));
}

#[test]
fn stride_one_kxk() {
    check(&case(1, 17, 61, 11, 13, (3, 3), 1, 1));
    check(&case(2, 32, 48, 8, 10, (3, 3), 1, 1));
    check(&case(1, 3, 17, 9, 9, (3, 3), 1, 0));
    check(&case(1, 20, 16, 10, 7, (5, 5), 1, 2));
    // Non-square kernels, padding larger than needed.
    check(&case(1, 6, 9, 7, 5, (1, 3), 1, 1));
    check(&case(1, 6, 9, 7, 5, (3, 1), 1, 2));
    // Output widths that are multiples of 16 with 32+ channels: on AMX these
    // pack the 1 x kw im2col once and read it kh times, rows apart.
    check(&case(1, 17, 40, 6, 16, (3, 3), 1, 1));
    check(&case(2, 40, 64, 5, 32, (3, 3), 1, 1));
    check(&case(1, 70, 33, 3, 48, (5, 5), 1, 2));
    check(&case(1, 24, 32, 9, 16, (3, 1), 1, 1));
    check(&case(1, 300, 40, 7, 16, (3, 3), 1, 1));
    check(&case(1, 8, 32, 1, 64, (3, 3), 1, 1));
    check(&case(1, 8, 32, 14, 14, (3, 3), 1, 2));
}

#[test]
fn strided_kxk() {
    // The ResNet stem: 7x7, stride 2, pad 3 on 3 channels.
    check(&case(1, 3, 17, 23, 18, (7, 7), 2, 3));
    check(&case(2, 3, 64, 16, 20, (7, 7), 2, 3));
    // 3x3 stride 2 (bottleneck conv2 of the first block, FPN P6/P7).
    check(&case(1, 61, 17, 15, 20, (3, 3), 2, 1));
    check(&case(1, 16, 16, 5, 4, (3, 3), 2, 1));
    check(&case(2, 17, 3, 9, 11, (3, 3), 3, 1));
}

#[test]
fn degenerate_images() {
    // 1xN and Nx1 images.
    check(&case(1, 17, 19, 1, 37, (3, 3), 1, 1));
    check(&case(1, 17, 19, 37, 1, (3, 3), 1, 1));
    check(&case(2, 5, 7, 1, 9, (3, 3), 2, 1));
    check(&case(1, 5, 7, 9, 1, (1, 1), 2, 0));
    check(&case(1, 3, 8, 1, 1, (3, 3), 1, 1));
    check(&case(1, 3, 8, 3, 3, (7, 7), 2, 3));
    // The same with 32+ output channels (AMX where the CPU has it; the
    // direct stride-1 path computes on the padded grid and drops columns).
    check(&case(1, 17, 40, 1, 37, (3, 3), 1, 1));
    check(&case(1, 17, 40, 37, 1, (3, 3), 1, 1));
    check(&case(2, 5, 33, 1, 9, (3, 3), 2, 1));
    check(&case(1, 3, 40, 1, 1, (3, 3), 1, 1));
    check(&case(1, 5, 33, 4, 6, (1, 1), 1, 1));
    check(&case(2, 40, 64, 3, 2, (5, 5), 1, 2));
    check(&case(1, 70, 35, 6, 3, (1, 3), 1, 1));
}

#[test]
fn non_contiguous_input_and_repeat_calls() {
    // A transposed view and repeated calls (scratch reuse with stale data).
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (1, 9, 14, 11), &dev).unwrap();
    let xt = x.transpose(2, 3).unwrap();
    let wt = Tensor::randn(0f32, 0.2, (10, 9, 3, 3), &dev).unwrap();
    let conv = PackedConv::new(&wt, None, 1, 1).unwrap();
    let want = xt.contiguous().unwrap().conv2d(&wt, 1, 1, 1, 1).unwrap();
    for _ in 0..3 {
        let big = Tensor::randn(0f32, 1.0, (1, 9, 30, 30), &dev).unwrap();
        conv.forward(&big, false, None).unwrap();
        let ours = conv.forward(&xt, false, None).unwrap();
        assert!(rel_diff(&ours, &want) <= 1e-5);
    }
}

#[test]
fn bad_input_is_an_error() {
    let dev = Device::Cpu;
    let wt = Tensor::zeros((4, 3, 3, 3), DType::F32, &dev).unwrap();
    assert!(PackedConv::new(&wt, None, 0, 1).is_err());
    let bad_bias = Tensor::zeros(5, DType::F32, &dev).unwrap();
    assert!(PackedConv::new(&wt, Some(&bad_bias), 1, 1).is_err());
    let conv = PackedConv::new(&wt, None, 1, 0).unwrap();
    // Wrong channel count, kernel larger than the padded input, wrong residual.
    let x = Tensor::zeros((1, 2, 5, 5), DType::F32, &dev).unwrap();
    assert!(conv.forward(&x, false, None).is_err());
    let x = Tensor::zeros((1, 3, 2, 5), DType::F32, &dev).unwrap();
    assert!(conv.forward(&x, false, None).is_err());
    let x = Tensor::zeros((1, 3, 5, 5), DType::F32, &dev).unwrap();
    let r = Tensor::zeros((1, 4, 5, 5), DType::F32, &dev).unwrap();
    assert!(conv.forward(&x, false, Some(&r)).is_err());
}

#[test]
fn other_dtypes_fall_back_to_candle() {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (1, 5, 6, 7), &dev).unwrap();
    let wt = Tensor::randn(0f32, 0.2, (4, 5, 3, 3), &dev).unwrap();
    let conv64 = PackedConv::new(&wt.to_dtype(DType::F64).unwrap(), None, 1, 1).unwrap();
    let y = conv64
        .forward(&x.to_dtype(DType::F64).unwrap(), true, None)
        .unwrap();
    assert_eq!(y.dtype(), DType::F64);
    let want = x.conv2d(&wt, 1, 1, 1, 1).unwrap().relu().unwrap();
    assert!(rel_diff(&y.to_dtype(DType::F32).unwrap(), &want) <= 1e-5);
}

#[test]
fn banded_large_images() {
    // Outputs of ≥ 2048 pixels are cut into bands of rows run in parallel.
    check(&case(1, 17, 33, 50, 61, (3, 3), 1, 1));
    check(&case(2, 19, 20, 47, 53, (1, 1), 1, 0));
    check(&case(1, 7, 12, 101, 99, (1, 1), 2, 0));
    check(&case(1, 3, 16, 97, 103, (7, 7), 2, 3));
    check(&case(1, 9, 5, 3, 1500, (3, 3), 1, 1));
    check(&case(1, 9, 5, 1500, 2, (3, 3), 2, 1));
}

#[test]
fn fused_group_norm_matches_candle_nn() {
    let dev = Device::Cpu;
    for &(b, c, g, h, w) in &[
        (1, 64, 32, 9, 11),
        (2, 12, 3, 1, 17),
        (1, 256, 32, 60, 80),
        (1, 6, 6, 1, 1),
    ] {
        let gamma = Tensor::randn(1f32, 0.5, c, &dev).unwrap();
        let beta = Tensor::randn(0f32, 0.5, c, &dev).unwrap();
        let gn = candle_radet::kernels::FusedGroupNorm::new(gamma, beta, g, 1e-5).unwrap();
        // An offset mean tests the variance's numerics.
        let x = (Tensor::randn(0f32, 2.0, (b, c, h, w), &dev).unwrap() + 3.0).unwrap();
        for relu in [false, true] {
            let ours = gn.forward(&x, relu).unwrap();
            let want = gn.forward_candle(&x, relu).unwrap();
            let d = rel_diff(&ours, &want);
            assert!(d <= 1e-5, "b{b} c{c} g{g} {h}x{w} relu={relu}: {d:e}");
        }
    }
    let gamma = Tensor::ones(6, DType::F32, &dev).unwrap();
    let beta = Tensor::zeros(6, DType::F32, &dev).unwrap();
    assert!(
        candle_radet::kernels::FusedGroupNorm::new(gamma.clone(), beta.clone(), 4, 1e-5).is_err()
    );
    let gn = candle_radet::kernels::FusedGroupNorm::new(gamma, beta, 3, 1e-5).unwrap();
    let x = Tensor::zeros((1, 5, 2, 2), DType::F32, &dev).unwrap();
    assert!(gn.forward(&x, true).is_err());
}

#[test]
fn channel_split_small_images() {
    // Outputs under 2048 pixels with enough work are split by output channel
    // over the threads (slices of 16 channels; 100 is not a multiple).
    check(&case(1, 128, 100, 20, 30, (3, 3), 1, 1));
    check(&case(2, 300, 100, 24, 25, (1, 1), 1, 0));
    check(&case(1, 64, 100, 40, 60, (3, 3), 2, 1));
    check(&case(1, 256, 17, 30, 40, (3, 3), 1, 1));
}

#[test]
fn max_pool_matches_candle_with_neg_inf_padding() {
    use candle_radet::kernels::{max_pool2d, max_pool2d_candle};
    let dev = Device::Cpu;
    for &(b, c, h, w, k, s, p) in &[
        (1, 3, 9, 11, 3, 2, 1),
        (2, 5, 10, 7, 3, 2, 1),
        (1, 2, 1, 6, 3, 2, 1),
        (1, 2, 6, 1, 3, 1, 1),
        (1, 4, 8, 8, 2, 2, 0),
        (1, 2, 1, 1, 3, 2, 1),
        (1, 2, 1, 2, 3, 2, 1),
        (1, 2, 7, 1, 3, 2, 1),
        (2, 3, 13, 7, 3, 2, 1),
        (1, 3, 2, 2, 3, 2, 1),
        (1, 64, 240, 320, 3, 2, 1),
        (1, 8, 31, 47, 3, 2, 1),
    ] {
        // Negative values: zero padding would be wrong, −∞ padding is not.
        let x = (Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap() - 2.0).unwrap();
        let ours = max_pool2d(&x, k, s, p).unwrap();
        let want = max_pool2d_candle(&x, k, s, p).unwrap();
        assert_eq!(
            common::max_abs_diff(&ours, &want),
            0.0,
            "{b}x{c}x{h}x{w} k{k} s{s} p{p}"
        );
    }
    let x = Tensor::zeros((1, 1, 4, 4), DType::F32, &dev).unwrap();
    assert!(max_pool2d(&x, 3, 2, 2).is_err());
    assert!(max_pool2d(&x, 0, 2, 0).is_err());
    let x = Tensor::zeros((1, 1, 1, 1), DType::F32, &dev).unwrap();
    assert!(max_pool2d(&x, 3, 2, 0).is_err());
    // Windows of padding only (a 0-wide plane) are refused, not pooled.
    let x = Tensor::zeros((1, 1, 3, 0), DType::F32, &dev).unwrap();
    assert!(max_pool2d(&x, 2, 1, 1).is_err());
}

#[test]
fn both_lowerings_match_candle() {
    // On x86-64 with AVX-512 convolutions run on our microkernels; others
    // (and `avx512: false`) use the `gemm`-crate lowering. Both must match candle on the same awkward shapes, including K split into several blocks (K > 192),
    // a last tile of fewer than 48 pixels and fewer than 8 output channels.
    let cases = [
        case(1, 300, 13, 7, 9, (1, 1), 1, 0),
        case(1, 70, 9, 5, 11, (3, 3), 1, 1),
        // Winograd F(2x2, 3x3) on this path: odd sizes (partial tiles),
        // 1xN / Nx1 / 1x1 images, batch 2, K split into several blocks.
        case(2, 33, 17, 13, 17, (3, 3), 1, 1),
        // F(4x4, 3x3): partial tiles both ways, batch 2, 256 channels in
        // (its rounding grows with the sum's length), and 1xN / Nx1.
        case(1, 40, 48, 29, 35, (3, 3), 1, 1),
        case(2, 256, 32, 32, 37, (3, 3), 1, 1),
        case(1, 24, 40, 1, 1000, (3, 3), 1, 1),
        case(1, 24, 40, 1001, 1, (3, 3), 1, 1),
        case(1, 16, 40, 1, 7, (3, 3), 1, 1),
        case(1, 20, 24, 6, 1, (3, 3), 1, 1),
        case(1, 8, 8, 1, 1, (3, 3), 1, 1),
        case(1, 256, 64, 10, 8, (3, 3), 1, 1),
        case(2, 33, 5, 13, 17, (3, 3), 2, 1),
        case(1, 3, 64, 19, 23, (7, 7), 2, 3),
        case(1, 256, 1, 4, 5, (3, 3), 1, 1),
        case(1, 8, 70, 1, 1, (1, 1), 1, 0),
    ];
    for c in &cases {
        check(c);
        check_lowering(c);
    }
}

#[test]
fn upsample_nearest_matches_candle() {
    use candle_radet::kernels::{upsample_nearest, upsample_nearest_candle};
    let dev = Device::Cpu;
    // Exact 2x (the FPN at sizes divisible by 32), odd ratios (other
    // sizes: 15 -> 30 and 8 -> 15 at 480 px), downsizing and batch 2.
    for &(b, c, ih, iw, h, w) in &[
        (1, 3, 4, 5, 8, 10),
        (1, 2, 8, 10, 15, 20),
        (2, 5, 7, 3, 13, 9),
        (1, 1, 9, 9, 4, 5),
        (1, 4, 1, 1, 3, 2),
    ] {
        let x = Tensor::randn(0f32, 1.0, (b, c, ih, iw), &dev).unwrap();
        let ours = upsample_nearest(&x, h, w).unwrap();
        let want = upsample_nearest_candle(&x, h, w).unwrap();
        assert_eq!(ours.dims(), &[b, c, h, w]);
        let d = rel_diff(&ours, &want);
        assert_eq!(d, 0.0, "{ih}x{iw} -> {h}x{w}");
    }
    let empty = Tensor::zeros((1, 1, 0, 3), DType::F32, &dev).unwrap();
    assert!(upsample_nearest(&empty, 2, 2).is_err());
}

/// `PackedConvSum` (one GEMM over two inputs) against candle's
/// `conv2d(x1) + conv2d(x2) + biases`, then ReLU: the ResNet block tails
/// (1x1 + strided 1x1 shortcut, 3x3 + 1x1 shortcut) on awkward sizes, K
/// spans that cross the microkernel's K blocks, and batch 2.
#[test]
fn summed_convs_match_candle() {
    for amx in [true, false] {
        summed_convs_path(amx);
    }
}

fn summed_convs_path(amx: bool) {
    let opts = KernelOptions {
        avx512: Avx512::On,
        amx,
        ..Default::default()
    };
    use candle_radet::kernels::PackedConvSum;
    let dev = Device::Cpu;
    // (batch, (ci1, k1, pad1), (ci2, stride2), co, output h, w)
    let cases = [
        (1, (4, 1, 0), (8, 2), 16, 5, 6),
        (2, (64, 1, 0), (64, 1), 256, 7, 13),
        (1, (128, 1, 0), (256, 2), 512, 3, 1),
        (1, (200, 1, 0), (300, 2), 21, 1, 9),
        (1, (19, 3, 1), (7, 2), 37, 9, 4),
        (1, (64, 3, 1), (32, 1), 64, 11, 17),
    ];
    for (b, (ci1, k1, p1), (ci2, s2), co, h, w) in cases {
        let x1 = Tensor::randn(0f32, 1.0, (b, ci1, h, w), &dev).unwrap();
        let (h2, w2) = (h * s2 - (s2 - 1), w * s2);
        let x2 = Tensor::randn(0f32, 1.0, (b, ci2, h2, w2), &dev).unwrap();
        let w1 = Tensor::randn(0f32, 0.1, (co, ci1, k1, k1), &dev).unwrap();
        let w2t = Tensor::randn(0f32, 0.1, (co, ci2, 1, 1), &dev).unwrap();
        let b1 = Tensor::randn(0f32, 1.0, co, &dev).unwrap();
        let b2 = Tensor::randn(0f32, 1.0, co, &dev).unwrap();
        let c1 = PackedConv::with_options(&w1, Some(&b1), 1, p1, &opts).unwrap();
        let c2 = PackedConv::with_options(&w2t, Some(&b2), s2, 0, &opts).unwrap();
        let sum = PackedConvSum::new(&c1, &c2).unwrap();
        assert_eq!(sum.uses_amx(), expect_amx(amx, co));
        let r = |t: &Tensor| t.reshape((1, co, 1, 1)).unwrap();
        let want = (x1
            .conv2d(&w1, p1, 1, 1, 1)
            .unwrap()
            .broadcast_add(&r(&b1))
            .unwrap()
            + x2.conv2d(&w2t, 0, s2, 1, 1)
                .unwrap()
                .broadcast_add(&r(&b2))
                .unwrap())
        .unwrap();
        for relu in [false, true] {
            let want = if relu {
                want.relu().unwrap()
            } else {
                want.clone()
            };
            let ours = sum.forward(&x1, &x2, relu).unwrap();
            assert_eq!(ours.dims(), want.dims());
            let d = rel_diff(&ours, &want);
            assert!(
                d <= 1e-5,
                "b{b} ci {ci1}+{ci2} k{k1} s{s2} co{co} {h}x{w} relu={relu} amx={amx}: rel diff {d:e}"
            );
        }
    }
}

/// Mismatched shapes are errors, not panics.
#[test]
fn summed_convs_reject_mismatches() {
    use candle_radet::kernels::PackedConvSum;
    let dev = Device::Cpu;
    let w = |co, ci| Tensor::randn(0f32, 1.0, (co, ci, 1, 1), &dev).unwrap();
    let c = |co, ci, s| PackedConv::new(&w(co, ci), None, s, 0).unwrap();
    assert!(PackedConvSum::new(&c(8, 4, 1), &c(16, 4, 1)).is_err());
    let sum = PackedConvSum::new(&c(8, 4, 1), &c(8, 6, 2)).unwrap();
    let x = |ci, h, wd| Tensor::randn(0f32, 1.0, (1, ci, h, wd), &dev).unwrap();
    assert!(sum.forward(&x(4, 5, 5), &x(6, 10, 10), false).is_ok());
    assert!(sum.forward(&x(4, 5, 5), &x(6, 12, 10), false).is_err());
    assert!(sum.forward(&x(5, 5, 5), &x(6, 10, 10), false).is_err());
    assert!(sum.forward(&x(4, 5, 5), &x(4, 10, 10), false).is_err());
}

/// An image gives the same bits on two threads (cut into bands of rows, or
/// split by output channel) as on one (the batch path runs one image per
/// core, unbanded): on the `gemm` lowering, for shapes with narrow bands or
/// channel slices (≤ 64 pixels, ≤ 64 channels, K > 512: the `gemm` crate's
/// small-product path, which blocks K differently unless `sgemm` cuts K
/// first) or a one-channel slice.
#[test]
fn banded_and_unbanded_runs_give_the_same_bits() {
    let dev = Device::Cpu;
    let pool = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
    };
    let (one, two) = (pool(1), pool(2));
    // (ci, co, h, w, k, stride, pad)
    let shapes = [
        (64, 64, 56, 80, 3, 2, 1),    // strided 3x3, K = 576, ragged bands
        (256, 32, 40, 32, 3, 2, 1),   // K = 2304: bands of ~32 pixels wanted
        (600, 32, 70, 40, 1, 1, 0),   // 1x1, K = 600
        (1500, 40, 100, 21, 1, 2, 0), // strided 1x1, K = 1500, 11-pixel rows
        (3, 16, 131, 97, 7, 2, 3),    // a stem
        (256, 128, 16, 16, 3, 2, 1),  // 64 pixels split by channel: 2x 64
        (2048, 64, 8, 8, 1, 1, 0),    // 64 pixels, K = 2048, split 2x 32
        (512, 17, 30, 40, 1, 1, 0),   // channel slices of 16 and 1
    ];
    for (ci, co, h, w, k, s, pad) in shapes {
        let x = Tensor::randn(0f32, 1.0, (1, ci, h, w), &dev).unwrap();
        let wt = Tensor::randn(0f32, 0.1, (co, ci, k, k), &dev).unwrap();
        let bias = Tensor::randn(0f32, 1.0, co, &dev).unwrap();
        // The gemm lowering (the default without AVX-512).
        let conv = PackedConv::with_options(&wt, Some(&bias), s, pad, &gemm_lowering()).unwrap();
        let run = |p: &rayon::ThreadPool| -> Vec<u32> {
            let y = p.install(|| conv.forward(&x, true, None)).unwrap();
            let v: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
            v.iter().map(|v| v.to_bits()).collect()
        };
        let (a, b) = (run(&one), run(&two));
        let differ = a.iter().zip(&b).filter(|(a, b)| a != b).count();
        assert_eq!(
            differ,
            0,
            "{ci}->{co} {h}x{w} k{k} s{s}: {differ} of {} differ",
            a.len()
        );
    }
}

/// The fast path keeps one copy of each weight (its packed form); the
/// weight it gives back is the one it was made from, bit for bit, on every
/// lowering, and candle's path runs on it.
#[test]
fn packed_convs_give_their_weights_back_exactly() {
    let dev = Device::Cpu;
    let winograd = KernelOptions::default();
    let shifted = KernelOptions {
        winograd: Winograd::Off,
        ..gemm_lowering()
    };
    // (co, ci, k, stride, pad, options): pointwise, strided 1x1, shifted
    // 3x3, im2col (strided 3x3, 7x7), Winograd 3x3.
    let cases = [
        (24, 40, 1, 1, 0, &winograd),
        (24, 40, 1, 2, 0, &winograd),
        (20, 12, 3, 1, 1, &shifted),
        (20, 12, 3, 2, 1, &winograd),
        (16, 3, 7, 2, 3, &winograd),
        (32, 16, 3, 1, 1, &winograd),
    ];
    // Each case also on the microkernels, where the CPU has AVX-512.
    let micro = |o: &KernelOptions| KernelOptions {
        avx512: Avx512::On,
        ..o.clone()
    };
    let cases = cases.into_iter().flat_map(|(co, ci, k, s, p, o)| {
        [(co, ci, k, s, p, o.clone()), (co, ci, k, s, p, micro(o))]
    });
    for (co, ci, k, stride, pad, opts) in cases {
        let opts = &opts;
        let w = Tensor::randn(0f32, 1.0, (co, ci, k, k), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, co, &dev).unwrap();
        let conv = PackedConv::with_options(&w, Some(&b), stride, pad, opts).unwrap();
        let back = conv.weight().unwrap();
        assert_eq!(back.dims(), w.dims());
        let (a, e): (Vec<f32>, Vec<f32>) = (
            back.flatten_all().unwrap().to_vec1().unwrap(),
            w.flatten_all().unwrap().to_vec1().unwrap(),
        );
        let same = a.iter().zip(&e).all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(
            same,
            "{co}x{ci}x{k}x{k}/{stride}: weight not given back exactly"
        );
        let x = Tensor::randn(0f32, 1.0, (1, ci, 9, 11), &dev).unwrap();
        let fast = conv.forward(&x, true, None).unwrap();
        let slow = conv.forward_candle(&x, true, None).unwrap();
        let d = rel_diff(&fast, &slow);
        assert!(d < 1e-5, "{co}x{ci}x{k}x{k}/{stride}: fast vs candle {d}");
    }
}

/// Winograd's transformed weights made per call (the default) and kept
/// between calls give the same outputs bit for bit: on both tile sizes,
/// with a residual and on a batch (the weights made once for its images),
/// called twice each (levels run as one convolution: the unit tests).
#[test]
fn winograd_weights_made_per_call_equal_kept_ones() {
    let dev = Device::Cpu;
    let (co, ci) = (24, 13);
    let w = Tensor::randn(0f32, 1.0, (co, ci, 3, 3), &dev).unwrap();
    let b = Tensor::randn(0f32, 1.0, co, &dev).unwrap();
    let made = |keep: bool| {
        let opts = KernelOptions {
            keep_winograd: keep,
            ..gemm_lowering()
        };
        PackedConv::with_options(&w, Some(&b), 1, 1, &opts).unwrap()
    };
    let (per_call, kept) = (made(false), made(true));
    assert!(per_call.uses_winograd() && kept.uses_winograd());
    let bits = |t: &Tensor| -> Vec<u32> {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        v.iter().map(|x| x.to_bits()).collect()
    };
    for (n, h, wd) in [(3, 6, 7), (2, 40, 36)] {
        let x = Tensor::randn(0f32, 1.0, (n, ci, h, wd), &dev).unwrap();
        let r = Tensor::randn(0f32, 1.0, (n, co, h, wd), &dev).unwrap();
        for _ in 0..2 {
            let (a, k) = (
                per_call.forward(&x, true, Some(&r)).unwrap(),
                kept.forward(&x, true, Some(&r)).unwrap(),
            );
            assert_eq!(bits(&a), bits(&k), "{n}x{ci}x{h}x{wd}");
            let want = kept.forward_candle(&x, true, Some(&r)).unwrap();
            assert!(rel_diff(&a, &want) < 1e-5, "{n}x{ci}x{h}x{wd} vs candle");
        }
    }
}
