//! The training network against the inference network, saving and loading.

mod common;

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_radet::detector::Detector;
use candle_radet::train::net::{NetOptions, TrainNet};
use candle_radet::Config;

fn converted_tiny() -> PathBuf {
    let dir = common::tmpdir("train-net");
    let out = dir.join("tiny.safetensors");
    let opts = radet_convert::ConvertOptions {
        force: true,
        ..Default::default()
    };
    radet_convert::convert(
        &common::fixtures().join("radet-tiny/checkpoint.pth"),
        &out,
        &opts,
    )
    .expect("convert");
    out
}

fn rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    common::max_abs_diff(a, b) / common::max_abs(b).max(1e-12)
}

/// Train-net forward (eval) equals `RadetModel` forward on the tiny
/// checkpoint, and a saved copy loads with `Detector::load` unchanged.
#[test]
fn eval_forward_matches_the_inference_network_and_saves() {
    let dev = Device::Cpu;
    let path = converted_tiny();
    let refs = candle_core::safetensors::load(
        common::fixtures().join("radet-tiny/reference.safetensors"),
        &dev,
    )
    .unwrap();
    let x = &refs["input"];
    let det = Detector::load(&path, &dev).unwrap();
    let want = det.forward(x).unwrap();
    let net = TrainNet::load(&path, NetOptions::fine_tune(), &dev).unwrap();
    let got = net.forward(x, false).unwrap();
    for l in 0..want.cls.len() {
        for (what, g, w) in [
            ("cls", &got.cls[l], &want.cls[l]),
            ("reg", &got.reg[l], &want.reg[l]),
            ("iou", &got.iou[l], &want.iou[l]),
        ] {
            let r = rel_diff(g, w);
            assert!(r <= 1e-4, "{what}.{l}: relative difference {r}");
        }
    }
    // Save, reload through the detector: the same outputs.
    let out = common::tmpdir("train-net-save").join("model.safetensors");
    net.save(&out).unwrap();
    let det2 = Detector::load(&out, &dev).unwrap();
    assert_eq!(det2.config(), det.config());
    let again = det2.forward(x).unwrap();
    for l in 0..want.cls.len() {
        assert_eq!(common::max_abs_diff(&again.cls[l], &want.cls[l]), 0.0);
    }
}

/// From scratch (`small`-style, batch-statistics BN): a training forward
/// updates the running statistics (momentum 0.1, unbiased variance), and
/// the saved file loads and detects.
#[test]
fn scratch_network_updates_bn_statistics_and_loads() {
    let dev = Device::Cpu;
    let cfg = Config::small(vec!["a".into(), "b".into()]);
    let net = TrainNet::init(&cfg, 3, NetOptions::scratch(), &dev).unwrap();
    let params: usize = net
        .trainable()
        .iter()
        .map(|(_, v)| v.as_tensor().elem_count())
        .sum();
    eprintln!("small preset (2 classes): {params} trainable parameters");
    assert!((3_000_000..3_400_000).contains(&params), "{params}");
    let x = Tensor::randn(0f32, 1.0, (2, 3, 64, 96), &dev).unwrap();
    let before: Vec<f32> = net
        .var("backbone.bn1.running_var")
        .unwrap()
        .as_tensor()
        .to_vec1()
        .unwrap();
    assert!(before.iter().all(|&v| v == 1.0));
    // Expected update from the stem conv output's batch statistics.
    let w = net
        .var("backbone.conv1.weight")
        .unwrap()
        .as_tensor()
        .clone();
    let y = candle_radet::train::net::conv(&x, &w, None, 2, 3).unwrap();
    let (n, c, h, wd) = y.dims4().unwrap();
    let yt = y.transpose(0, 1).unwrap().reshape((c, n * h * wd)).unwrap();
    let m = (n * h * wd) as f64;
    let mean = yt.mean_keepdim(1).unwrap();
    let var: Vec<f32> = (yt
        .broadcast_sub(&mean)
        .unwrap()
        .sqr()
        .unwrap()
        .sum_keepdim(1)
        .unwrap()
        / (m - 1.0))
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let out = net.forward(&x, true).unwrap();
    assert_eq!(out.cls[0].dims(), [2, 2, 8, 12]);
    let after: Vec<f32> = net
        .var("backbone.bn1.running_var")
        .unwrap()
        .as_tensor()
        .to_vec1()
        .unwrap();
    for (a, v) in after.iter().zip(&var) {
        let want = 0.9 + 0.1 * v;
        assert!(
            (a - want).abs() <= 1e-4 * want.abs().max(1.0),
            "{a} vs {want}"
        );
    }
    // Eval uses the running statistics: different from the training pass.
    let ev = net.forward(&x, false).unwrap();
    assert!(common::max_abs_diff(&ev.cls[0], &out.cls[0]) > 0.0);
    let path = common::tmpdir("train-net-scratch").join("model.safetensors");
    net.save(&path).unwrap();
    let det = Detector::load(&path, &dev).unwrap();
    let got = det.forward(&x).unwrap();
    for l in 0..got.cls.len() {
        let r = rel_diff(&got.cls[l], &ev.cls[l]);
        assert!(r <= 1e-4, "level {l}: detector vs train-net eval {r}");
    }
    let img = image::DynamicImage::new_rgb8(96, 64);
    assert!(det.detect(&img).unwrap().len() <= 100);
    let _ = DType::F32;
}
