//! The whole R50 network on AMX (bf16x6) against the f32 AVX-512
//! microkernel: every feature map within 1e-4 of its largest magnitude, the
//! fixture parity's criterion, at full depth, on a size that is not a
//! multiple of 32 and weights the fixtures do not have. On CPUs without AMX
//! both runs take the f32 path and the test only checks determinism.

mod common;

use candle_core::{Device, Tensor};
use candle_radet::detector::Detector;
use candle_radet::kernels::{amx_supported, Avx512, KernelOptions};
use candle_radet::Config;

#[test]
fn r50_on_amx_matches_the_f32_microkernel() {
    let dev = Device::Cpu;
    let cfg = Config::with_widths(50, 64, 256, (0..30).map(|i| format!("c{i}")).collect());
    let with = |amx| {
        let opts = KernelOptions {
            avx512: Avx512::On,
            amx,
            ..Default::default()
        };
        Detector::random_builder(cfg.clone(), 3)
            .kernel_options(opts)
            .build()
            .unwrap()
    };
    let (amx, f32k) = (with(true), with(false));
    // One size with no width a multiple of 16 at any level, one (512x256)
    // where every level down to P5 has one (AMX's row-shift packing).
    for (h, w) in [(250, 333), (256, 512)] {
        let x = Tensor::randn(0f32, 1.0, (1, 3, h, w), &dev).unwrap();
        compare(&amx, &f32k, &x);
    }
}

fn compare(amx: &Detector, f32k: &Detector, x: &Tensor) {
    let run = |d: &Detector| {
        let (c, p) = d.model().features(x).unwrap();
        let h = d.install(|| d.model().head.forward(&p)).unwrap();
        let mut all = c;
        all.extend(p);
        for l in 0..h.cls.len() {
            all.extend([h.cls[l].clone(), h.reg[l].clone(), h.iou[l].clone()]);
        }
        all
    };
    let (a, b) = (run(amx), run(f32k));
    assert_eq!(a.len(), 4 + 5 + 15);
    let mut worst = 0f32;
    for (i, (ta, tb)) in a.iter().zip(&b).enumerate() {
        let m = common::max_abs(tb);
        assert!(m.is_finite() && m > 0.0, "tensor {i}: max {m}");
        let e = common::max_abs_diff(ta, tb) / m;
        assert!(e <= 1e-4, "tensor {i} {:?}: {e:e}", ta.dims());
        worst = worst.max(e);
    }
    let path = if amx_supported() {
        "AMX on"
    } else {
        "no AMX (both f32)"
    };
    eprintln!(
        "{:?}, {path}: worst feature difference {worst:.2e}",
        x.dims()
    );
}
