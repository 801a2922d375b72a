//! Visibility maps against the official solver's outputs in `fixtures/ops`,
//! the per-box pipeline, and the `visibility` example.

mod common;

use candle_radet::visibility::boxmap::{box_maps, mask_maps, BoxMapConfig, Mask};
use candle_radet::visibility::mbd::{self, MbdConfig, MbdMode, MbdWorkspace};
use candle_radet::visibility::Rng;
use safetensors::SafeTensors;

struct Fixture {
    boxes: Vec<[f32; 4]>,
    image: image::RgbImage,
    tensors: Vec<u8>,
}

fn fixture() -> Fixture {
    let dir = common::fixtures().join("ops");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("ops_reference.json")).unwrap()).unwrap();
    let boxes = common::json_boxes(&json["boxes"]);
    let image = image::open(dir.join("image.png")).unwrap().to_rgb8();
    let tensors = std::fs::read(dir.join("ops_reference.safetensors")).unwrap();
    Fixture {
        boxes,
        image,
        tensors,
    }
}

fn f64s(st: &SafeTensors, name: &str) -> (Vec<f64>, Vec<usize>) {
    let t = st.tensor(name).unwrap();
    let v = match t.dtype() {
        safetensors::Dtype::F64 => t
            .data()
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect(),
        safetensors::Dtype::F32 => t
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
            .collect(),
        d => panic!("{name}: unexpected dtype {d:?}"),
    };
    (v, t.shape().to_vec())
}

fn crop_of(st: &SafeTensors, i: usize) -> (Vec<u8>, usize, usize) {
    let t = st.tensor(&format!("box{i}.crop")).unwrap();
    let s = t.shape();
    (t.data().to_vec(), s[0], s[1])
}

/// The fixture crops are `image[y1:y2, x1:x2]` (x2, y2 exclusive), in the
/// official code's BGR order (the solver is symmetric in the channels).
#[test]
fn fixture_crops_are_exclusive_box_slices() {
    let f = fixture();
    let st = SafeTensors::deserialize(&f.tensors).unwrap();
    let w = f.image.width() as usize;
    let raw = f.image.as_raw();
    for (i, b) in f.boxes.iter().enumerate() {
        let (crop, h, cw) = crop_of(&st, i);
        let (x1, y1) = (b[0] as usize, b[1] as usize);
        assert_eq!((h, cw), ((b[3] - b[1]) as usize, (b[2] - b[0]) as usize));
        let mut rgb = Vec::new();
        for y in y1..y1 + h {
            rgb.extend_from_slice(&raw[(y * w + x1) * 3..(y * w + x1 + cw) * 3]);
        }
        let bgr: Vec<u8> = rgb.chunks(3).flat_map(|p| [p[2], p[1], p[0]]).collect();
        assert!(
            crop == bgr || crop == rgb,
            "box {i}: crop is not image[y1:y2, x1:x2]"
        );
    }
}

#[test]
fn raw_maps_are_bit_exact() {
    let f = fixture();
    let st = SafeTensors::deserialize(&f.tensors).unwrap();
    let mut ws = MbdWorkspace::new();
    for i in 0..f.boxes.len() {
        let (crop, h, w) = crop_of(&st, i);
        let (want, shape) = f64s(&st, &format!("box{i}.mbd_raw"));
        assert_eq!(shape, vec![h, w]);
        let got = ws.solve(&crop, h, w, &MbdConfig::default()).unwrap();
        let bad = got
            .iter()
            .zip(&want)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert_eq!(bad, 0, "box {i}: {bad} of {} pixels differ", got.len());
    }
}

#[test]
fn center_maps_within_one_percent() {
    let f = fixture();
    let st = SafeTensors::deserialize(&f.tensors).unwrap();
    let crops: Vec<_> = (0..f.boxes.len()).map(|i| crop_of(&st, i)).collect();
    let refs: Vec<mbd::Crop> = crops
        .iter()
        .map(|(d, h, w)| mbd::Crop {
            data: d,
            h: *h,
            w: *w,
        })
        .collect();
    let maps = mbd::mbd_many(&refs, MbdMode::Center, &MbdConfig::default()).unwrap();
    for (i, got) in maps.iter().enumerate() {
        let (want, _) = f64s(&st, &format!("box{i}.mbd_center"));
        let mx = want.iter().cloned().fold(0.0, f64::max);
        let diffs: Vec<f64> = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).collect();
        let max_d = diffs.iter().cloned().fold(0.0, f64::max);
        let mean_d = diffs.iter().sum::<f64>() / diffs.len() as f64;
        eprintln!(
            "box {i}: center max |diff| {:.3e} ({:.3e} of max), mean {:.3e}",
            max_d,
            max_d / mx,
            mean_d / mx
        );
        assert!(
            max_d <= 0.01 * mx,
            "box {i}: max diff {max_d} vs map max {mx}"
        );
        // What the bit-exact resize and blur give: the f32 storage residue.
        assert!(
            max_d <= 1e-6 * mx,
            "box {i}: max diff {max_d} vs map max {mx}"
        );
    }
}

/// The per-box pipeline with no padding is the solver on the box crop.
#[test]
fn boxmap_with_zero_pad_is_the_solver_on_the_crop() {
    let f = fixture();
    let st = SafeTensors::deserialize(&f.tensors).unwrap();
    let (w, h) = f.image.dimensions();
    let (w, h) = (w as usize, h as usize);
    // The official code works on BGR; the solver does not care, check both.
    let rgb = f.image.as_raw().clone();
    let cfg = BoxMapConfig {
        mode: MbdMode::Raw,
        pad_ratio: 0.0,
        ..Default::default()
    };
    let maps = box_maps(&rgb, h, w, &f.boxes, &cfg, &mut Rng::new(1)).unwrap();
    for (i, m) in maps.iter().enumerate() {
        let (want, _) = f64s(&st, &format!("box{i}.mbd_raw"));
        assert_eq!(m.map, want, "box {i}");
        assert!(!m.uniform);
        let full = m.to_image_map(h, w);
        let [x1, y1, x2, y2] = m.region;
        assert_eq!(full[y1 * w + x1], want[0] as f32);
        assert_eq!(full[(y2 - 1) * w + x2 - 1], *want.last().unwrap() as f32);
        if x1 > 0 {
            assert_eq!(full[y1 * w + x1 - 1], 0.0);
        }
    }
    // Default pad: same size maps, different values, reproducible from the seed.
    let cfg = BoxMapConfig {
        mode: MbdMode::Raw,
        ..Default::default()
    };
    let a = box_maps(&rgb, h, w, &f.boxes, &cfg, &mut Rng::new(5)).unwrap();
    let b = box_maps(&rgb, h, w, &f.boxes, &cfg, &mut Rng::new(5)).unwrap();
    assert_eq!(a, b);
    assert_eq!(a[0].map.len(), maps[0].map.len());
}

#[test]
fn small_boxes_are_uniform_and_masks_are_binary() {
    let (h, w) = (40usize, 50usize);
    let img = vec![90u8; h * w * 3];
    // (w+1)(h+1) = 31·33 = 1023 ≤ 1024 → uniform; 32·32 = 1024 → uniform; 33·32 → solved.
    let boxes = [
        [0.0, 0.0, 30.0, 32.0],
        [5.0, 5.0, 36.0, 36.0],
        [5.0, 5.0, 37.0, 36.0],
    ];
    let maps = box_maps(
        &img,
        h,
        w,
        &boxes,
        &BoxMapConfig::default(),
        &mut Rng::new(0),
    )
    .unwrap();
    assert!(maps[0].uniform && maps[0].map.iter().all(|&v| v == 1.0));
    assert!(maps[1].uniform);
    assert!(!maps[2].uniform);

    let mut mask = vec![0u8; h * w];
    mask[10 * w + 10] = 255;
    mask[10 * w + 11] = 128; // not the maximum → 0, as the official integer cast
    let mm = mask_maps(
        &[Mask { data: &mask, h, w }],
        h,
        w,
        &[[5.0, 5.0, 20.0, 20.0]],
    )
    .unwrap();
    assert_eq!(mm[0].1[10 * w + 10], 1.0);
    assert_eq!(mm[0].1[10 * w + 11], 0.0);
    assert_eq!(mm[0].0.map[5 * 15 + 5], 1.0);
}

#[test]
fn bad_inputs_name_the_box() {
    let (h, w) = (40usize, 50usize);
    let img = vec![90u8; h * w * 3];
    let cfg = BoxMapConfig::default();
    let cases: [([f32; 4], &str); 5] = [
        ([60.0, 0.0, 70.0, 10.0], "outside"),
        ([40.0, 0.0, 55.0, 10.0], "extends past"),
        ([10.0, 10.0, 10.0, 20.0], "empty or inverted"),
        ([20.0, 10.0, 10.0, 20.0], "empty or inverted"),
        ([-5.0, 0.0, 10.0, 10.0], "extends past"),
    ];
    for (b, what) in cases {
        let e = box_maps(
            &img,
            h,
            w,
            &[[0.0, 0.0, 10.0, 10.0], b],
            &cfg,
            &mut Rng::new(0),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("box 1") && e.contains(what), "{b:?}: {e}");
    }
    let small = vec![0u8; 10 * 10];
    let e = mask_maps(
        &[Mask {
            data: &small,
            h: 10,
            w: 10,
        }],
        h,
        w,
        &[[0.0, 0.0, 10.0, 10.0]],
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("box 0") && e.contains("mask"), "{e}");
    assert!(box_maps(&img[..10], h, w, &[], &cfg, &mut Rng::new(0)).is_err());
}

fn run_visibility(args: &[String]) -> std::process::Output {
    common::run_example("visibility", args)
}

/// `visibility --pad 0 --dump` reproduces the fixture: raw bit for bit,
/// center within 1e-6 of the map's maximum; the pictures are written.
#[test]
fn example_pad0_dump_reproduces_fixture() {
    let f = fixture();
    let st = SafeTensors::deserialize(&f.tensors).unwrap();
    let dir = common::tmpdir("visibility-example");
    let image = common::fixtures().join("ops/image.png");
    let boxes = dir.join("boxes.json");
    let list: Vec<Vec<i64>> = f
        .boxes
        .iter()
        .map(|b| b.iter().map(|&v| v as i64).collect())
        .collect();
    std::fs::write(&boxes, serde_json::json!({ "boxes": list }).to_string()).unwrap();
    for mode in ["raw", "center"] {
        let dump = dir.join(format!("{mode}.safetensors"));
        let out = dir.join(mode);
        let args: Vec<String> = [
            "--image",
            image.to_str().unwrap(),
            "--boxes",
            boxes.to_str().unwrap(),
            "--mode",
            mode,
            "--pad",
            "0",
            "--seed",
            "3",
            "--out",
            out.to_str().unwrap(),
            "--dump",
            dump.to_str().unwrap(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let o = run_visibility(&args);
        assert!(
            o.status.success(),
            "{mode}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let bytes = std::fs::read(&dump).unwrap();
        let got = SafeTensors::deserialize(&bytes).unwrap();
        for i in 0..f.boxes.len() {
            let name = format!("box{i}.map");
            let t = got.tensor(&name).unwrap();
            let (want, shape) = f64s(&st, &format!("box{i}.mbd_{mode}"));
            assert_eq!(t.shape(), &shape[..], "{mode} {name}");
            let (g, _) = f64s(&got, &name);
            if mode == "raw" {
                assert_eq!(t.dtype(), safetensors::Dtype::F64);
                assert!(
                    g.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "raw {name}"
                );
            } else {
                assert_eq!(t.dtype(), safetensors::Dtype::F32);
                let mx = want.iter().cloned().fold(0.0, f64::max);
                let d = g
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                assert!(d <= 1e-6 * mx, "center {name}: {d} vs max {mx}");
            }
            let png = image::open(out.join(format!("box{i}_map.png"))).unwrap();
            assert!(png.width() as usize > shape[1] && png.height() as usize >= shape[0]);
        }
        let a = image::open(out.join("assign.png")).unwrap();
        assert_eq!((a.width(), a.height()), f.image.dimensions());
    }
}

#[test]
fn example_bad_inputs_fail_clearly() {
    let dir = common::tmpdir("visibility-example-bad");
    let image = common::fixtures().join("ops/image.png");
    let image = image.to_str().unwrap();
    let out = dir.join("o");
    let out = out.to_str().unwrap();
    let run = |extra: &[&str]| {
        let mut a: Vec<String> = ["--image", image, "--out", out]
            .iter()
            .map(|s| s.to_string())
            .collect();
        a.extend(extra.iter().map(|s| s.to_string()));
        let o = run_visibility(&a);
        assert!(!o.status.success(), "{extra:?} should fail");
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let e = run(&["--box", "10,10,50,50", "--box", "550,350,650,420"]);
    assert!(e.contains("box 1") && e.contains("extends past"), "{e}");
    let e = run(&["--box", "700,10,750,50"]);
    assert!(e.contains("box 0") && e.contains("outside"), "{e}");
    let e = run(&["--box", "50,10,20,50"]);
    assert!(e.contains("box 0") && e.contains("inverted"), "{e}");
    let e = run(&["--box", "1,2,3"]);
    assert!(e.contains("four numbers"), "{e}");
    let small = dir.join("mask.png");
    image::GrayImage::new(10, 10).save(&small).unwrap();
    let e = run(&["--box", "10,10,50,50", "--mask", small.to_str().unwrap()]);
    assert!(e.contains("box 0") && e.contains("mask is 10x10"), "{e}");
    let e = run(&["--box", "10,10,50,50", "--mode", "fast"]);
    assert!(
        e.contains("'fast'") && e.contains("possible values: center, raw"),
        "{e}"
    );
}

/// Every kernel on this CPU reproduces the official raw maps bit for bit.
#[test]
fn every_kernel_is_bit_exact_on_fixture_crops() {
    use candle_radet::visibility::mbd::MbdKernel;
    let f = fixture();
    let st = SafeTensors::deserialize(&f.tensors).unwrap();
    for kernel in [
        MbdKernel::Scalar,
        MbdKernel::Avx512,
        MbdKernel::Avx2,
        MbdKernel::Auto,
    ] {
        if !kernel.is_available() {
            eprintln!("{kernel:?} not available on this CPU; skipped");
            continue;
        }
        let mut ws = MbdWorkspace::with_kernel(kernel);
        assert_eq!(ws.kernel(), kernel);
        for i in 0..f.boxes.len() {
            let (crop, h, w) = crop_of(&st, i);
            let (want, _) = f64s(&st, &format!("box{i}.mbd_raw"));
            let got = ws.solve(&crop, h, w, &MbdConfig::default()).unwrap();
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{kernel:?} box {i}"
            );
        }
    }
}

/// The AVX-512 wavefront and the scalar passes agree bit for bit on random
/// crops of awkward sizes (1xN, Nx1, 2x2, odd sizes around the 16-row band
/// height), including reusing one workspace across sizes, and `mbd_many`
/// equals the serial solver.
#[test]
fn avx512_kernel_equals_scalar_on_random_crops() {
    use candle_radet::visibility::mbd::{Crop, MbdKernel};
    let mut rng = Rng::new(2024);
    let mut sizes = vec![
        (1, 1),
        (1, 2),
        (2, 1),
        (2, 2),
        (1, 301),
        (301, 1),
        (2, 77),
        (77, 2),
    ];
    sizes.extend([
        (15, 15),
        (16, 31),
        (17, 16),
        (33, 47),
        (129, 65),
        (63, 200),
        (151, 199),
    ]);
    for _ in 0..6 {
        sizes.push((
            1 + (rng.next_u64() % 90) as usize,
            1 + (rng.next_u64() % 90) as usize,
        ));
    }
    let mut scalar = MbdWorkspace::with_kernel(MbdKernel::Scalar);
    let mut fast = MbdWorkspace::with_kernel(MbdKernel::Auto);
    let avx = MbdKernel::Avx512.is_available();
    let mut avx_ws = avx.then(|| MbdWorkspace::with_kernel(MbdKernel::Avx512));
    let cfg = MbdConfig::default();
    let mut crops = Vec::new();
    for &(h, w) in &sizes {
        // Blocky noise: long flat runs (ties) and sharp edges.
        let img: Vec<u8> = (0..h * w * 3)
            .map(|i| {
                let (x, y) = ((i / 3) % w, (i / 3) / w);
                if (x / 5 + y / 7) % 3 == 0 {
                    (rng.next_u64() >> 56) as u8
                } else {
                    (40 * ((x / 9 + y / 4 + i % 3) % 5)) as u8
                }
            })
            .collect();
        let want = scalar.solve(&img, h, w, &cfg).unwrap();
        let got = fast.solve(&img, h, w, &cfg).unwrap();
        let same = |a: &[f64]| a.iter().zip(&want).all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same(&got), "Auto vs Scalar on {h}x{w}");
        if let Some(ws) = avx_ws.as_mut() {
            assert!(
                same(&ws.solve(&img, h, w, &cfg).unwrap()),
                "Avx512 vs Scalar on {h}x{w}"
            );
        }
        crops.push((img, h, w, want));
    }
    let refs: Vec<Crop> = crops
        .iter()
        .map(|(d, h, w, _)| Crop {
            data: d,
            h: *h,
            w: *w,
        })
        .collect();
    let many = mbd::mbd_many(&refs, MbdMode::Raw, &cfg).unwrap();
    for (m, c) in many.iter().zip(&crops) {
        assert_eq!(m, &c.3, "mbd_many on {}x{}", c.1, c.2);
    }
}

/// The AVX2 wavefront (8-row bands of 4-lane vectors) and the scalar
/// passes agree bit for bit: sizes around the band height and the vector
/// width, 1-row and 1-column strips, tiny and odd crops, 60 random sizes,
/// the large-crop distance rule, other pass counts and seed spacings, and
/// one workspace reused across all of them.
#[test]
fn avx2_kernel_equals_scalar_on_random_crops() {
    use candle_radet::visibility::mbd::MbdKernel;
    if !MbdKernel::Avx2.is_available() {
        eprintln!("AVX2/FMA not available on this CPU; skipped");
        let err = MbdWorkspace::with_kernel(MbdKernel::Avx2)
            .solve(&[0; 12], 2, 2, &MbdConfig::default())
            .unwrap_err();
        assert!(err.to_string().contains("lacks AVX2"), "{err}");
        return;
    }
    let mut rng = Rng::new(77);
    let mut sizes: Vec<(usize, usize)> = vec![(1, 1), (1, 2), (2, 1), (2, 2), (3, 3), (1, 5)];
    sizes.extend([(1, 513), (513, 1), (1, 4), (4, 1), (5, 1)]);
    for h in [3, 4, 5, 7, 8, 9, 11, 12, 13, 15, 16, 17, 23, 24, 25] {
        for w in [1, 2, 3, 7, 12, 13] {
            sizes.push((h, w));
        }
    }
    for _ in 0..60 {
        sizes.push((
            1 + (rng.next_u64() % 120) as usize,
            1 + (rng.next_u64() % 120) as usize,
        ));
    }
    // h·w ≥ 300²: the larger distance divisor.
    sizes.push((301, 311));
    let mut scalar = MbdWorkspace::with_kernel(MbdKernel::Scalar);
    let mut avx2 = MbdWorkspace::with_kernel(MbdKernel::Avx2);
    assert_eq!(avx2.kernel(), MbdKernel::Avx2);
    for (n, &(h, w)) in sizes.iter().enumerate() {
        let img: Vec<u8> = (0..h * w * 3)
            .map(|i| {
                let (x, y) = ((i / 3) % w, (i / 3) / w);
                match n % 3 {
                    0 => (rng.next_u64() >> 56) as u8,
                    // Blocky: long flat runs (ties) and sharp edges.
                    1 if (x / 5 + y / 7) % 3 == 0 => (rng.next_u64() >> 56) as u8,
                    1 => (40 * ((x / 9 + y / 4 + i % 3) % 5)) as u8,
                    // Smooth ramps: long paths.
                    _ => ((x * 3 + y * 2 + i % 3 * 17) % 256) as u8,
                }
            })
            .collect();
        let cfg = match n % 4 {
            0 | 1 => MbdConfig::default(),
            2 => MbdConfig {
                niter: 1 + n % 6,
                ..MbdConfig::default()
            },
            _ => MbdConfig {
                interval: 1 + n % 7,
                ..MbdConfig::default()
            },
        };
        let want = scalar.solve(&img, h, w, &cfg).unwrap();
        let got = avx2.solve(&img, h, w, &cfg).unwrap();
        let differ = got
            .iter()
            .zip(&want)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert_eq!(
            differ, 0,
            "Avx2 vs Scalar on {h}x{w} {cfg:?}: {differ} pixels differ"
        );
    }
}

/// Kernel names parse (for command-line flags) and `detect` names a real kernel.
#[test]
fn kernel_names_parse() {
    use candle_radet::visibility::mbd::MbdKernel;
    assert_eq!("avx2".parse::<MbdKernel>().unwrap(), MbdKernel::Avx2);
    assert_eq!("AVX512".parse::<MbdKernel>().unwrap(), MbdKernel::Avx512);
    assert_eq!("scalar".parse::<MbdKernel>().unwrap(), MbdKernel::Scalar);
    assert!("sse".parse::<MbdKernel>().is_err());
    let k = MbdKernel::detect();
    assert!(k != MbdKernel::Auto && k.is_available());
}
