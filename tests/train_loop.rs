//! The training loop on a tiny generated dataset: the loss falls, the saved
//! model loads with `Detector::load` and detects, a checkpoint resumes to the
//! same next step, a non-finite loss stops with the iteration named.

mod common;

use candle_core::{Device, Tensor};
use candle_radet::detector::Detector;
use candle_radet::train::net::{NetOptions, TrainNet};
use candle_radet::train::trainer::{Sampling, StepStats, Trainer, TrainerConfig};
use candle_radet::train::{batch_indices, sample_seed, SampleSource, TrainSample};
use candle_radet::visibility::Rng;
use candle_radet::Config;

/// Grey noise with one or two filled rectangles: class 0 red, class 1 blue;
/// each box's visible mask is its rectangle minus a corner "occluder".
struct Shapes {
    n: usize,
}

const W: u32 = 128;
const H: u32 = 96;

impl SampleSource for Shapes {
    fn len(&self) -> usize {
        self.n
    }
    fn sample(&self, index: usize, seed: u64) -> candle_radet::Result<TrainSample> {
        let mut rng = Rng::new(index as u64 * 7919 + 1);
        let _ = seed; // no augmentation: the data is the same every epoch
        let mut img = image::RgbImage::new(W, H);
        for p in img.pixels_mut() {
            let v = 100 + (rng.next_u8() % 40);
            *p = image::Rgb([v, v, v]);
        }
        let count = 1 + index % 2;
        let mut boxes = Vec::new();
        let mut labels = Vec::new();
        let mut masks = Vec::new();
        for k in 0..count {
            let bw = 30 + (rng.next_u64() % 30) as u32;
            let bh = 24 + (rng.next_u64() % 24) as u32;
            let x0 = (k as u32 * 60 + (rng.next_u64() % 10) as u32).min(W - bw - 1);
            let y0 = (rng.next_u64() % (H - bh - 1) as u64) as u32;
            let label = (index + k) % 2;
            let colour = if label == 0 {
                [220, 30, 30]
            } else {
                [30, 30, 220]
            };
            let mut m = image::GrayImage::new(W, H);
            for y in y0..y0 + bh {
                for x in x0..x0 + bw {
                    img.put_pixel(x, y, image::Rgb(colour));
                    if !(x > x0 + bw * 3 / 4 && y > y0 + bh * 3 / 4) {
                        m.put_pixel(x, y, image::Luma([255]));
                    }
                }
            }
            boxes.push([x0 as f32, y0 as f32, (x0 + bw) as f32, (y0 + bh) as f32]);
            labels.push(label);
            masks.push(m);
        }
        Ok(TrainSample {
            image: img,
            boxes,
            labels,
            masks: Some(masks),
            source: format!("shapes/{index}"),
        })
    }
    fn categories(&self) -> Vec<(u32, String)> {
        vec![(1, "red".into()), (2, "blue".into())]
    }
}

fn cfg() -> Config {
    let mut c = Config::with_widths(18, 8, 32, vec!["red".into(), "blue".into()]);
    c.head.stacked_convs = 2;
    c.head.gn_groups = 8;
    c
}

fn batch(src: &Shapes, seed: u64, iter: u64, n: usize) -> Vec<TrainSample> {
    batch_indices(src.len(), n, seed, iter)
        .into_iter()
        .enumerate()
        .map(|(k, i)| src.sample(i, sample_seed(seed, iter, k)).unwrap())
        .collect()
}

fn trainer(iters: u64, sampling: Sampling) -> Trainer {
    let dev = Device::Cpu;
    let net = TrainNet::init(&cfg(), 5, NetOptions::scratch(), &dev).unwrap();
    let mut tc = TrainerConfig::new(sampling, iters, 11);
    tc.lr = 2e-3;
    Trainer::new(net, tc)
}

#[test]
fn loss_falls_and_the_model_detects() {
    let src = Shapes { n: 6 };
    let iters = 40;
    let mut t = trainer(iters, Sampling::Mask);
    let mut log: Vec<StepStats> = Vec::new();
    let start = std::time::Instant::now();
    for i in 0..iters {
        let s = t.step(&batch(&src, 11, i, 2)).unwrap();
        assert!(s.total().is_finite());
        log.push(s);
    }
    let per_iter = start.elapsed().as_secs_f64() / iters as f64;
    let mean = |r: &[StepStats]| r.iter().map(|s| s.total()).sum::<f32>() / r.len() as f32;
    let (first, last) = (mean(&log[..6]), mean(&log[log.len() - 6..]));
    eprintln!(
        "total loss: first six {first:.3}, last six {last:.3}; {per_iter:.3} s/iteration (2 images 128x96, shared machine)"
    );
    assert!(last < 0.7 * first, "loss did not fall: {first} → {last}");
    // The lr followed the OneCycle schedule.
    assert!(log[0].lr < log[1].lr && log[2].lr > log[20].lr);

    let out = common::tmpdir("train-loop").join("model.safetensors");
    t.net.save(&out).unwrap();
    let det = Detector::load(&out, &Device::Cpu).unwrap();
    let s = src.sample(0, 0).unwrap();
    let dets = det
        .detect(&image::DynamicImage::ImageRgb8(s.image.clone()))
        .unwrap();
    assert!(!dets.is_empty(), "no detections");
    let best = &dets[0];
    let iou = candle_radet::boxes::iou(&best.bbox, &s.boxes[0]);
    eprintln!(
        "top detection {} {:.3} {:?}, IoU with the box {iou:.2}",
        best.class_name, best.score, best.bbox
    );
}

#[test]
fn checkpoint_resumes_to_the_same_next_step() {
    let src = Shapes { n: 4 };
    let dir = common::tmpdir("train-resume");
    let ck = dir.join("last.safetensors");
    let mut a = trainer(10, Sampling::Center);
    for i in 0..3 {
        a.step(&batch(&src, 11, i, 2)).unwrap();
    }
    a.save_checkpoint(&ck).unwrap();
    let next_a = a.step(&batch(&src, 11, 3, 2)).unwrap();
    let mut b = trainer(10, Sampling::Center);
    b.resume(&ck).unwrap();
    assert_eq!(b.iter, 3);
    assert_eq!(b.opt.step, 3);
    let next_b = b.step(&batch(&src, 11, 3, 2)).unwrap();
    assert_eq!(next_a.iter, next_b.iter);
    assert_eq!(next_a.lr, next_b.lr);
    for (x, y) in [
        (next_a.loss_cls, next_b.loss_cls),
        (next_a.loss_bbox, next_b.loss_bbox),
        (next_a.loss_iou, next_b.loss_iou),
    ] {
        assert!((x - y).abs() <= 1e-6 * x.abs().max(1.0), "{x} vs {y}");
    }
    // The checkpoint is not a detector file (it holds the moments too),
    // and a missing checkpoint is an error, not a panic.
    assert!(Detector::load(&ck, &Device::Cpu).is_err());
    assert!(b.resume(&dir.join("missing.safetensors")).is_err());
}

#[test]
fn non_finite_loss_stops_naming_the_iteration() {
    let src = Shapes { n: 2 };
    let mut t = trainer(5, Sampling::Mbd);
    t.step(&batch(&src, 11, 0, 1)).unwrap();
    let v = t.net.var("bbox_head.atss_cls.bias").unwrap();
    v.set(&Tensor::new(&[f32::NAN, 0.0], &Device::Cpu).unwrap())
        .unwrap();
    let e = t.step(&batch(&src, 11, 1, 1)).unwrap_err().to_string();
    assert!(e.contains("iteration 1") && e.contains("loss_cls"), "{e}");
    // Mixed sizes in one batch are refused with both sources named.
    let mut odd = batch(&src, 11, 0, 2);
    odd[1].image = image::RgbImage::new(64, 64);
    let e = t.step(&odd).unwrap_err().to_string();
    assert!(e.contains("one image size"), "{e}");
}
