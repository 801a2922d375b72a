//! The shipped default model (`weights/default.safetensors`, trained by the
//! crate on `synth` scenes; see `weights/README.md`) on bundled held-out
//! scenes with their ground truth (`tests/data/default-scenes`, a `synth`
//! split made with another seed and procedural backgrounds only), and the
//! `detect` example's no-argument demo.

mod common;

use std::path::PathBuf;

use candle_core::Device;
use candle_radet::bop::{self, BopDataset, GtOptions};
use candle_radet::detector::Detector;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Far below what the model reaches on these scenes (weights/README.md),
/// so that a broken loader, preprocessing or fusion fails, not noise.
const AP50_FLOOR: f64 = 0.25;
const AP_FLOOR: f64 = 0.08;

#[test]
fn default_model_finds_the_objects_of_held_out_scenes() {
    let det = Detector::load(root().join("weights/default.safetensors"), &Device::Cpu).unwrap();
    let cfg = det.config();
    let ids = cfg
        .category_ids
        .clone()
        .expect("category ids in the metadata");
    assert_eq!(ids, (1..=8).collect::<Vec<u32>>());
    assert_eq!(cfg.classes.len(), 8);
    assert_eq!(cfg.classes[1], "coffee_cup");

    let ds = BopDataset::open(root().join("tests/data/default-scenes"), "test").unwrap();
    let images = ds.all_images().unwrap();
    assert_eq!(images.len(), 8);
    let cats: Vec<(u32, String)> = ids.iter().copied().zip(cfg.classes.clone()).collect();
    let gt = ds
        .coco_gt(
            &images,
            &GtOptions {
                categories: cats,
                ..GtOptions::default()
            },
        )
        .unwrap();
    let s = bop::score_detector(&det, &ds, &images, &gt)
        .unwrap()
        .stats
        .to_array();
    eprintln!("AP {:.3} AP50 {:.3} on {} images", s[0], s[1], images.len());
    assert!(s[1] >= AP50_FLOOR, "AP50 {:.3} < {AP50_FLOOR}", s[1]);
    assert!(s[0] >= AP_FLOOR, "AP {:.3} < {AP_FLOOR}", s[0]);
}

#[test]
fn detect_without_arguments_runs_the_demo() {
    let drawn = root().join("target/detect-demo.png");
    let _ = std::fs::remove_file(&drawn);
    let o = common::run_example::<&str>("detect", &[]);
    let out = String::from_utf8_lossy(&o.stdout);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("demo.png: 320x240"), "{out}");
    // One table row per detection: index, class, score and four coordinates.
    let rows = out
        .lines()
        .filter(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            f.len() == 7 && f[0].parse::<usize>().is_ok() && f[2].parse::<f32>().is_ok()
        })
        .count();
    assert!(rows >= 3, "{out}");
    assert!(err.contains("target/detect-demo.png"), "{err}");
    let img = image::open(&drawn).unwrap();
    assert_eq!((img.width(), img.height()), (320, 240));
}
