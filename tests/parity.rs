//! Parity with the official code's outputs on `fixtures/radet-tiny`: every
//! feature map, the candidate set and the fused detections, through the
//! real path (radet-convert → safetensors → `Detector::load`).

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use candle_radet::detector::Detector;
use candle_radet::kernels::{Avx512, KernelOptions, Winograd};
use candle_radet::model::{HeadOutputs, RadetModel};
use candle_radet::preprocess::load_image;
use radet_convert::{convert, ConvertOptions};

fn tiny(name: &str) -> PathBuf {
    common::fixtures().join("radet-tiny").join(name)
}

fn reference() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(tiny("reference.safetensors"), &Device::Cpu)
        .expect("reference.safetensors")
}

/// Converts a fixture checkpoint into `dir` and loads it.
fn converted(ckpt: &str, dir: &Path) -> Detector {
    converted_with(ckpt, dir, KernelOptions::default())
}

/// [`converted`], built for `opts`.
fn converted_with(ckpt: &str, dir: &Path, opts: KernelOptions) -> Detector {
    let out = dir.join(format!("{ckpt}.safetensors"));
    convert(&tiny(ckpt), &out, &ConvertOptions::default()).expect("convert");
    Detector::builder(&out)
        .kernel_options(opts)
        .build()
        .expect("Detector::builder")
}

/// Largest |a − b| over the largest |b|.
fn rel_err(got: &Tensor, want: &Tensor) -> f32 {
    common::max_abs_diff(got, want) / common::max_abs(want).max(f32::MIN_POSITIVE)
}

/// Every intermediate tensor within 1e-4 of its largest magnitude; returns the worst ratio.
fn check_features(model: &RadetModel, x: &Tensor, r: &HashMap<String, Tensor>) -> f32 {
    let (c, p) = model.features(x).unwrap();
    let h = model.install(|| model.head.forward(&p)).unwrap();
    // Where the head runs all levels at once, level by level too.
    let levels = model.head.runs_levels();
    let h1 = model.install(|| level_by_level(model, &p));
    eprintln!("head levels at once: {levels}");
    let mut pairs: Vec<(String, &Tensor)> = Vec::new();
    for (i, t) in c.iter().enumerate() {
        pairs.push((format!("backbone.c{}", i + 2), t));
    }
    for (i, t) in p.iter().enumerate() {
        pairs.push((format!("neck.p{}", i + 3), t));
    }
    for l in 0..h.cls.len() {
        pairs.push((format!("head.cls.{l}"), &h.cls[l]));
        pairs.push((format!("head.reg.{l}"), &h.reg[l]));
        pairs.push((format!("head.iou.{l}"), &h.iou[l]));
    }
    assert_eq!(pairs.len(), 4 + 5 + 15);
    if levels {
        for l in 0..h1.cls.len() {
            pairs.push((format!("head.cls.{l} level by level"), &h1.cls[l]));
            pairs.push((format!("head.reg.{l} level by level"), &h1.reg[l]));
            pairs.push((format!("head.iou.{l} level by level"), &h1.iou[l]));
        }
    }
    let mut worst = (0f32, String::new());
    let mut report = String::new();
    for (name, t) in &pairs {
        let key = name.trim_end_matches(" level by level");
        let e = rel_err(t, &r[key]);
        report.push_str(&format!("{name}: {e:.2e}\n"));
        if e > worst.0 {
            worst = (e, name.clone());
        }
    }
    eprintln!("{report}worst {:.2e} ({})", worst.0, worst.1);
    assert!(worst.0 <= 1e-4, "features differ:\n{report}");
    worst.0
}

/// The head on each level alone ([`candle_radet::model::RadetHead::forward_level`]).
fn level_by_level(model: &RadetModel, p: &[Tensor]) -> HeadOutputs {
    let mut out = HeadOutputs {
        cls: Vec::new(),
        reg: Vec::new(),
        iou: Vec::new(),
    };
    for (l, x) in p.iter().enumerate() {
        let (c, r, i) = model.head.forward_level(x, l).unwrap();
        out.cls.push(c);
        out.reg.push(r);
        out.iou.push(i);
    }
    out
}

/// The feature parity of the fixture checkpoint converted and loaded with
/// the kernels `opts` select.
fn check_features_on(tag: &str, opts: KernelOptions) {
    let dir = common::tmpdir(tag);
    let det = converted_with("checkpoint.pth", &dir, opts);
    let r = reference();
    check_features(det.model(), &r["input"], &r);
}

#[test]
fn features_match_reference_on_reference_input() {
    check_features_on("parity-features", KernelOptions::default());
}

/// The same on the f32 AVX-512 microkernel, wherever the CPU has AVX-512
/// (the default runs AMX where it can and the `gemm`-crate lowering on
/// other CPUs; on CPUs without AVX-512 this is the default path).
#[test]
fn features_match_reference_without_amx() {
    let opts = KernelOptions {
        avx512: Avx512::On,
        amx: false,
        ..Default::default()
    };
    check_features_on("parity-features-f32", opts);
}

/// The same on the `gemm`-crate lowering (with Winograd for the 3x3 convs),
/// the default path of CPUs without AVX-512.
#[test]
fn features_match_reference_on_the_gemm_lowering() {
    let opts = KernelOptions {
        avx512: Avx512::Off,
        ..Default::default()
    };
    check_features_on("parity-features-gemm", opts);
}

/// The `gemm`-crate lowering with Winograd F(2x2, 3x3) on every level (the
/// default runs F(4x4, 3x3) on the large ones).
#[test]
fn features_match_reference_with_winograd_f2_only() {
    let opts = KernelOptions {
        avx512: Avx512::Off,
        winograd: Winograd::F2,
        ..Default::default()
    };
    check_features_on("parity-features-gemm-f2", opts);
}

/// candle's own ops everywhere (the fast kernels off): the reference path
/// meets the same criterion.
#[test]
fn features_match_reference_on_candle_ops() {
    check_features_on("parity-features-candle", KernelOptions::candle());
}

#[test]
fn end_to_end_matches_reference() {
    let dir = common::tmpdir("parity-e2e");
    let det = converted("checkpoint.pth", &dir);
    let r = reference();
    let img = load_image(tiny("image.png")).unwrap();

    // Preprocessing.
    let pre = det.preprocess(&img).unwrap();
    let e_in = rel_err(&pre.tensor, &r["input"]);
    eprintln!("input: {e_in:.2e}");
    assert!(e_in <= 1e-6, "input tensor differs: {e_in:.2e}");
    assert_eq!(pre.meta.ori_shape, (400, 600));
    assert_eq!(pre.meta.img_shape, (427, 640));

    // Network on our own input.
    check_features(det.model(), &pre.tensor, &r);

    // Candidates: the same (cell, class) set, same boxes and scores.
    let out = det.forward(&pre.tensor).unwrap();
    let cands = det.candidates(&out, 0, &pre.meta).unwrap();
    let want = r["candidates"].to_vec2::<f32>().unwrap();
    let want_l = r["candidate_labels"].to_vec1::<i64>().unwrap();
    assert_eq!(cands.boxes.len(), want.len(), "candidate count");
    let mut used = vec![false; want.len()];
    let (mut worst_box, mut worst_score) = (0f32, 0f32);
    for i in 0..cands.boxes.len() {
        let a = cands.anchors[i];
        let j = (0..want.len())
            .find(|&j| {
                !used[j]
                    && want_l[j] as usize == cands.labels[i]
                    && (0..4).all(|k| (want[j][5 + k] - a[k]).abs() < 1e-3)
            })
            .unwrap_or_else(|| {
                panic!(
                    "candidate {i} (label {}, anchor {a:?}) not in the reference",
                    cands.labels[i]
                )
            });
        used[j] = true;
        for (w, g) in want[j][..4].iter().zip(&cands.boxes[i]) {
            worst_box = worst_box.max((w - g).abs());
        }
        worst_score = worst_score.max((want[j][4] - cands.cls[i] * cands.iou[i]).abs());
    }
    eprintln!(
        "candidates: {} matched, worst box {worst_box:.2e} px, worst score {worst_score:.2e}",
        want.len()
    );
    assert!(
        worst_box <= 0.01,
        "candidate boxes differ by {worst_box} px"
    );
    assert!(
        worst_score <= 1e-4,
        "candidate scores differ by {worst_score}"
    );

    // Fused detections: same order and labels, boxes within 0.01 px.
    let dets = det.detect(&img).unwrap();
    let want = r["detections"].to_vec2::<f32>().unwrap();
    let want_l = r["detection_labels"].to_vec1::<i64>().unwrap();
    assert_eq!(dets.len(), want.len(), "detection count");
    let mut worst = 0f32;
    for (i, d) in dets.iter().enumerate() {
        assert_eq!(d.label as i64, want_l[i], "label of detection {i}");
        for (g, w) in d.bbox.iter().zip(&want[i][..4]) {
            worst = worst.max((g - w).abs());
        }
        assert!(
            (d.score - want[i][4]).abs() <= 1e-4,
            "score of detection {i}: {} vs {}",
            d.score,
            want[i][4]
        );
        assert_eq!(d.class_name, format!("object_{}", d.label + 1));
    }
    eprintln!(
        "detections: {} identical labels and order, worst box {worst:.2e} px",
        dets.len()
    );
    assert!(worst <= 0.01, "fused boxes differ by {worst} px");

    // Both batched paths (one image per core; stacked forward passes) give
    // the same detections.
    let mut det = det;
    for per_core in [true, false] {
        det.set_per_core(per_core);
        let batch = det
            .detect_batch(&[img.clone(), img.clone(), img.clone()])
            .unwrap();
        assert_eq!(batch.len(), 3);
        for b in &batch {
            assert_eq!(b, &dets, "per_core={per_core}");
        }
    }
}

#[test]
fn legacy_checkpoint_gives_identical_outputs() {
    let dir = common::tmpdir("parity-legacy");
    let zip = converted("checkpoint.pth", &dir);
    let legacy = converted("checkpoint-legacy.pth", &dir);
    assert_eq!(zip.config(), legacy.config());
    let x = &reference()["input"];
    let a = zip.forward(x).unwrap();
    let b = legacy.forward(x).unwrap();
    for l in 0..a.cls.len() {
        for (u, v) in [
            (&a.cls[l], &b.cls[l]),
            (&a.reg[l], &b.reg[l]),
            (&a.iou[l], &b.iou[l]),
        ] {
            assert_eq!(common::max_abs_diff(u, v), 0.0, "level {l}");
        }
    }
}

#[test]
fn bare_fp16_checkpoint_loads_and_runs() {
    let dir = common::tmpdir("parity-fp16");
    let out = dir.join("fp16.safetensors");
    let opts = ConvertOptions {
        classes: Some((1..=3).map(|i| format!("object_{i}")).collect()),
        ..Default::default()
    };
    convert(&tiny("checkpoint-bare-fp16.pth"), &out, &opts).expect("convert");
    let det = Detector::load(&out, &Device::Cpu).unwrap();
    let zip = converted("checkpoint.pth", &dir);
    assert_eq!(det.config().backbone, zip.config().backbone);
    assert_eq!(det.config().neck, zip.config().neck);
    assert_eq!(det.config().head, zip.config().head);
    let x = &reference()["input"];
    let o = det.forward(x).unwrap();
    let z = zip.forward(x).unwrap();
    for (l, t) in o.cls.iter().enumerate() {
        assert_eq!(t.dims(), z.cls[l].dims());
        let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|x| x.is_finite()), "level {l}");
    }
}
