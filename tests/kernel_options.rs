//! `KernelOptions` take effect wherever the kernels run, including rayon's
//! worker threads under `Detector::detect`; and an ISA path that gives wrong
//! results is caught by its first-use check and replaced by the portable
//! path.

use candle_core::{Device, Tensor};
use candle_radet::detector::Detector;
use candle_radet::kernels::{
    path_supported, uses_microkernel, Avx512, KernelOptions, KernelPath, LayerTimes, PackedConv,
    Winograd,
};
use candle_radet::Config;

/// A small R50 (bottlenecks, so the backbone chains) with random weights.
fn detector(opts: KernelOptions) -> Detector {
    let cfg = Config::with_widths(50, 16, 64, vec!["a".into(), "b".into(), "c".into()]);
    Detector::random_builder(cfg, 7)
        .kernel_options(opts)
        .build()
        .unwrap()
}

/// A textured image (not constant, so the head's outputs vary).
fn image() -> image::DynamicImage {
    image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(160, 120, |x, y| {
        let v = (x * 7 + y * 13) ^ (x * y);
        image::Rgb([v as u8, (v >> 3) as u8, (x + 2 * y) as u8])
    }))
}

/// What `detect` ran, recorded through the options' profile: the lowering
/// names of every convolution (the records end with them).
fn lowerings_run_by_detect(opts: KernelOptions) -> Vec<String> {
    let times = LayerTimes::default();
    let det = detector(KernelOptions {
        profile: Some(times.clone()),
        ..opts
    });
    det.detect(&image()).unwrap();
    times.take().into_iter().map(|(what, _)| what).collect()
}

#[test]
fn options_take_effect_through_detect() {
    let default = lowerings_run_by_detect(KernelOptions::default());
    assert!(!default.is_empty());
    let any = |v: &[String], s: &str| v.iter().any(|d| d.contains(s));
    if !uses_microkernel(&KernelOptions::default()) {
        // The gemm lowering: Winograd for the 3x3 convs, the backbone's
        // block-to-block chaining.
        assert!(any(&default, "winograd-f4"), "{default:?}");
        assert!(any(&default, "then pointwise"), "{default:?}");
        let off = lowerings_run_by_detect(KernelOptions {
            winograd: Winograd::Off,
            chain: false,
            ..Default::default()
        });
        assert!(!any(&off, "winograd"), "{off:?}");
        assert!(any(&off, "shifted"), "{off:?}");
        assert!(!any(&off, "then pointwise"), "{off:?}");
        let f2 = lowerings_run_by_detect(KernelOptions {
            winograd: Winograd::F2,
            ..Default::default()
        });
        assert!(
            any(&f2, "winograd-f2") && !any(&f2, "winograd-f4"),
            "{f2:?}"
        );
    } else {
        assert!(
            any(&default, "micro") || any(&default, "amx"),
            "{default:?}"
        );
        let off = lowerings_run_by_detect(KernelOptions {
            avx512: Avx512::Off,
            ..Default::default()
        });
        assert!(!any(&off, "micro") && !any(&off, "amx"), "{off:?}");
    }
    if path_supported(KernelPath::Avx512) && !path_supported(KernelPath::Amx) {
        // `Auto` runs everything on the gemm lowering there: Winograd, and
        // no microkernel anywhere.
        assert!(!uses_microkernel(&KernelOptions::default()));
        assert!(any(&default, "winograd"), "{default:?}");
        assert!(!any(&default, "micro"), "{default:?}");
    }
    if path_supported(KernelPath::Avx512) {
        // Forced on: no Winograd anywhere.
        let on = lowerings_run_by_detect(KernelOptions {
            avx512: Avx512::On,
            ..Default::default()
        });
        assert!(any(&on, "micro") || any(&on, "amx"), "{on:?}");
        assert!(!any(&on, "winograd"), "{on:?}");
    }
    // candle's own ops: no fast convolution runs at all.
    assert!(lowerings_run_by_detect(KernelOptions::candle()).is_empty());
}

/// The fast path off gives candle's results, which differ from the fast
/// path's in the last bits (other summation orders) but not by more.
#[test]
fn fast_path_off_runs_candle_ops_under_detect() {
    let (fast, candle) = (
        detector(KernelOptions::default()),
        detector(KernelOptions::candle()),
    );
    let p = fast.preprocess(&image()).unwrap();
    let a = fast.forward(&p.tensor).unwrap();
    let b = candle.forward(&p.tensor).unwrap();
    let (mut differ, mut worst) = (0, 0f32);
    for (x, y) in a.cls.iter().zip(&b.cls) {
        let (x, y): (Vec<f32>, Vec<f32>) = (
            x.flatten_all().unwrap().to_vec1().unwrap(),
            y.flatten_all().unwrap().to_vec1().unwrap(),
        );
        differ += x
            .iter()
            .zip(&y)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        worst = x
            .iter()
            .zip(&y)
            .fold(worst, |m, (a, b)| m.max((a - b).abs()));
    }
    assert!(differ > 0, "the two paths gave identical bits");
    assert!(worst < 1e-3, "the two paths differ by {worst}");
    let d = (
        fast.detect(&image()).unwrap(),
        candle.detect(&image()).unwrap(),
    );
    assert_eq!(d.0.len(), d.1.len());
}

/// `threads(n)` runs the network on a pool of that size.
#[test]
fn threads_option_sets_the_pool() {
    let cfg = Config::with_widths(18, 8, 32, vec!["a".into()]);
    let det = Detector::random_builder(cfg, 1).threads(1).build().unwrap();
    assert_eq!(det.install(rayon::current_num_threads), 1);
    assert_eq!(det.model().threads(), 1);
    det.detect(&image()).unwrap();
}

/// A 3x3 stride-1 conv on an image large enough for Winograd F(4×4) with
/// whole-vector rows, and AMX's row-shift packing (a width of 64).
fn conv_for(opts: &KernelOptions) -> (PackedConv, Tensor) {
    let dev = Device::Cpu;
    let w = Tensor::randn(0f32, 0.2, (48, 40, 3, 3), &dev).unwrap();
    let b = Tensor::randn(0f32, 1.0, 48, &dev).unwrap();
    let x = Tensor::randn(0f32, 1.0, (1, 40, 33, 64), &dev).unwrap();
    (
        PackedConv::with_options(&w, Some(&b), 1, 1, opts).unwrap(),
        x,
    )
}

fn bits(t: &Tensor) -> Vec<u32> {
    let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
    v.iter().map(|v| v.to_bits()).collect()
}

/// A path whose output is corrupted (the test hook) fails its first-use
/// check, so convolutions fall back to the portable path and give its
/// bits; with the check off, the corruption shows. Runs for every ISA path
/// this CPU has (on AMD Zen 3: the AVX2 Winograd transforms). The AVX-512
/// transforms give the AVX2 ones' bits, so their fallback is checked
/// against those.
#[test]
fn a_broken_isa_path_falls_back_to_the_portable_one() {
    let mut tested = 0;
    for path in KernelPath::ALL {
        if !path_supported(path) {
            continue;
        }
        tested += 1;
        // The path alone, and its portable replacement.
        let (on, portable) = match path {
            KernelPath::WinogradAvx2 => (
                KernelOptions {
                    avx512: Avx512::Off,
                    winograd_avx512: false,
                    ..Default::default()
                },
                KernelOptions {
                    avx512: Avx512::Off,
                    winograd_avx2: false,
                    ..Default::default()
                },
            ),
            KernelPath::WinogradAvx512 => (
                KernelOptions {
                    avx512: Avx512::Off,
                    ..Default::default()
                },
                KernelOptions {
                    avx512: Avx512::Off,
                    winograd_avx512: false,
                    ..Default::default()
                },
            ),
            KernelPath::Avx512 => (
                KernelOptions {
                    avx512: Avx512::On,
                    amx: false,
                    ..Default::default()
                },
                KernelOptions {
                    avx512: Avx512::Off,
                    ..Default::default()
                },
            ),
            KernelPath::Amx => (
                KernelOptions::default(),
                KernelOptions {
                    amx: false,
                    ..Default::default()
                },
            ),
        };
        let broken = KernelOptions {
            corrupt: Some(path),
            ..on.clone()
        };
        let unchecked = KernelOptions {
            self_check: false,
            ..broken.clone()
        };
        let (conv, x) = conv_for(&portable);
        let rebuilt = |o: &KernelOptions| {
            PackedConv::with_options(&conv.weight().unwrap(), conv.bias(), 1, 1, o).unwrap()
        };
        let run = |c: &PackedConv| bits(&c.forward(&x, false, None).unwrap());
        let (good, fallen, raw) = (rebuilt(&on), rebuilt(&broken), rebuilt(&unchecked));
        let name = |c: &PackedConv| c.lowering_name(33, 64);
        assert_eq!(
            name(&fallen),
            name(&conv),
            "{path:?}: the broken path is still used"
        );
        assert_eq!(name(&raw), name(&good), "{path:?}");
        if path == KernelPath::WinogradAvx2 {
            assert!(good.uses_winograd_avx2() && !fallen.uses_winograd_avx2());
        }
        if path == KernelPath::WinogradAvx512 {
            assert!(good.uses_winograd_avx512() && !fallen.uses_winograd_avx512());
            assert!(fallen.uses_winograd_avx2());
        }
        let want = run(&conv);
        assert_eq!(run(&fallen), want, "{path:?}: not the portable path's bits");
        assert_ne!(
            run(&raw),
            run(&good),
            "{path:?}: the test hook corrupts nothing"
        );
    }
    eprintln!("{tested} ISA paths checked");
}

/// `bench --avx512` parses through `FromStr`; a wrong value says what is
/// accepted.
#[test]
fn avx512_choices_parse() {
    for (s, want) in [
        ("auto", Avx512::Auto),
        ("On", Avx512::On),
        ("off", Avx512::Off),
    ] {
        assert_eq!(s.parse::<Avx512>().unwrap(), want);
    }
    let e = "yes".parse::<Avx512>().unwrap_err().to_string();
    assert!(e.contains("auto, on or off"), "{e}");
}
