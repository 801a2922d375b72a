//! BOP training splits as sample sources, the augmentation and the loader,
//! on tiny datasets written by the tests themselves.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_radet::train::augment::{self, AugmentConfig, ColorAug};
use candle_radet::train::data::{
    BopTrainSet, Classes, Loader, LoaderOptions, TrainDataConfig, UnknownObjects,
};
use candle_radet::train::{SampleSource, TrainSample};
use image::{GrayImage, Luma, Rgb, RgbImage};
use serde_json::json;

/// One ground-truth instance to write: object id, `[x, y, w, h]`,
/// visible fraction, and the visible mask's rectangle `[x0, y0, x1, y1)`.
struct Gt {
    obj: u32,
    bbox: [f64; 4],
    visib: f64,
    mask: [u32; 4],
}

fn gt(obj: u32, bbox: [f64; 4], visib: f64, mask: [u32; 4]) -> Gt {
    Gt {
        obj,
        bbox,
        visib,
        mask,
    }
}

/// A temporary folder removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let p =
            std::env::temp_dir().join(format!("radet-train-data-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A textured image (so flips and blurs change it visibly).
fn texture(w: u32, h: u32, seed: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        Rgb([
            ((x * 7 + y * 3 + seed * 11) % 256) as u8,
            ((x * x + y * 5 + seed) % 256) as u8,
            (((x / 4 + y / 4 + seed) % 2) * 200 + 20) as u8,
        ])
    })
}

fn mask_of(w: u32, h: u32, r: [u32; 4]) -> GrayImage {
    GrayImage::from_fn(w, h, |x, y| {
        Luma([if x >= r[0] && x < r[2] && y >= r[1] && y < r[3] {
            255
        } else {
            0
        }])
    })
}

/// Writes scene `scene` of `<root>/train_pbr` with the given images:
/// `(im_id, width, height, ext, instances)`.
fn write_scene(root: &Path, scene: u32, images: &[(u32, u32, u32, &str, Vec<Gt>)]) {
    let dir = root.join("train_pbr").join(format!("{scene:06}"));
    std::fs::create_dir_all(dir.join("rgb")).unwrap();
    std::fs::create_dir_all(dir.join("mask_visib")).unwrap();
    let mut scene_gt = serde_json::Map::new();
    let mut scene_info = serde_json::Map::new();
    for (im, w, h, ext, gts) in images {
        texture(*w, *h, *im + scene * 10)
            .save(dir.join("rgb").join(format!("{im:06}.{ext}")))
            .unwrap();
        let mut g = Vec::new();
        let mut inf = Vec::new();
        for (k, t) in gts.iter().enumerate() {
            g.push(
                json!({"obj_id": t.obj, "cam_R_m2c": [1,0,0,0,1,0,0,0,1], "cam_t_m2c": [0,0,500]}),
            );
            inf.push(json!({
                "bbox_obj": t.bbox,
                "bbox_visib": t.bbox,
                "px_count_all": 100, "px_count_valid": 100, "px_count_visib": 50,
                "visib_fract": t.visib,
            }));
            mask_of(*w, *h, t.mask)
                .save(dir.join("mask_visib").join(format!("{im:06}_{k:06}.png")))
                .unwrap();
        }
        scene_gt.insert(im.to_string(), g.into());
        scene_info.insert(im.to_string(), inf.into());
    }
    std::fs::write(
        dir.join("scene_gt.json"),
        serde_json::to_string(&scene_gt).unwrap(),
    )
    .unwrap();
    std::fs::write(
        dir.join("scene_gt_info.json"),
        serde_json::to_string(&scene_info).unwrap(),
    )
    .unwrap();
}

fn write_objects(root: &Path) {
    let objs = json!([
        {"obj_id": 1, "name": "disc", "file": "obj_000001.png"},
        {"obj_id": 2, "name": "cup", "file": "obj_000002.png"},
    ]);
    std::fs::write(root.join("objects.json"), objs.to_string()).unwrap();
}

/// The standard tiny split: scene 0 has images 0 (png, 64x48, three
/// instances: one at visib 0.05) and 1 (jpg, 40x30, one instance of an
/// unknown object 9 and one partly outside the image); scene 1 has image 3
/// (png, 64x48) whose only instance is barely visible.
fn tiny(name: &str) -> TempDir {
    let t = TempDir::new(name);
    write_objects(&t.0);
    write_scene(
        &t.0,
        0,
        &[
            (
                0,
                64,
                48,
                "png",
                vec![
                    gt(2, [4.0, 6.0, 20.0, 10.0], 0.9, [5, 7, 20, 15]),
                    gt(1, [30.0, 20.0, 16.0, 16.0], 0.05, [31, 21, 33, 23]),
                    gt(1, [40.0, 2.0, 10.0, 30.0], 0.5, [40, 10, 50, 30]),
                ],
            ),
            (
                1,
                40,
                30,
                "jpg",
                vec![
                    gt(9, [1.0, 1.0, 5.0, 5.0], 1.0, [1, 1, 5, 5]),
                    gt(1, [30.0, -4.0, 20.0, 14.0], 0.4, [30, 0, 40, 10]),
                ],
            ),
        ],
    );
    write_scene(
        &t.0,
        1,
        &[(
            3,
            64,
            48,
            "png",
            vec![gt(2, [10.0, 10.0, 5.0, 5.0], 0.01, [10, 10, 12, 12])],
        )],
    );
    t
}

fn plain() -> TrainDataConfig {
    TrainDataConfig {
        augment: AugmentConfig {
            resize: false,
            ..AugmentConfig::none()
        },
        ..TrainDataConfig::default()
    }
}

fn mask_rect(m: &GrayImage) -> Option<[u32; 4]> {
    let mut r: Option<[u32; 4]> = None;
    for (x, y, p) in m.enumerate_pixels() {
        if p[0] != 0 {
            let b = r.get_or_insert([x, y, x + 1, y + 1]);
            *b = [b[0].min(x), b[1].min(y), b[2].max(x + 1), b[3].max(y + 1)];
        }
    }
    r
}

#[test]
fn reads_boxes_labels_and_masks() {
    let t = tiny("read");
    let ds = BopTrainSet::open(&t.0, plain()).unwrap();
    // Scene 1's image has only a 0.01-visible instance: dropped.
    assert_eq!(ds.len(), 2);
    assert_eq!(ds.image_id(0), Some((0, 0)));
    assert_eq!(ds.image_id(1), Some((0, 1)));
    assert_eq!(
        ds.categories(),
        vec![(1, "disc".to_string()), (2, "cup".to_string())]
    );
    let s = ds.sample(0, 123).unwrap();
    assert_eq!(s.source, "train_pbr/000000/000000");
    assert_eq!(s.image, texture(64, 48, 0));
    // [x, y, w, h] → [x, y, x + w, y + h]; obj 2 → label 1, obj 1 → label 0.
    assert_eq!(
        s.boxes,
        vec![[4.0, 6.0, 24.0, 16.0], [40.0, 2.0, 50.0, 32.0]]
    );
    assert_eq!(s.labels, vec![1, 0]);
    let masks = s.masks.as_ref().unwrap();
    assert_eq!(masks.len(), 2);
    // The masks are those of instances 0 and 2 (instance 1 was dropped).
    assert_eq!(mask_rect(&masks[0]), Some([5, 7, 20, 15]));
    assert_eq!(mask_rect(&masks[1]), Some([40, 10, 50, 30]));
    // A jpg, an unknown object skipped, a box clipped to the image.
    let s = ds.sample(1, 0).unwrap();
    assert_eq!(s.image.dimensions(), (40, 30));
    assert_eq!(s.boxes, vec![[30.0, 0.0, 40.0, 10.0]]);
    assert_eq!(s.labels, vec![0]);
    // Unclipped (amodal) boxes keep their extent past the image.
    let mut amodal = plain();
    amodal.augment.clip_boxes = false;
    let ds_amodal = BopTrainSet::open(&t.0, amodal).unwrap();
    let s = ds_amodal.sample(1, 0).unwrap();
    assert_eq!(s.boxes, vec![[30.0, -4.0, 50.0, 10.0]]);
    let st = ds.stats();
    assert_eq!(
        (
            st.scenes,
            st.images,
            st.instances,
            st.low_visibility,
            st.unknown_objects,
            st.empty_images
        ),
        (2, 2, 3, 2, 1, 1)
    );
    // Without masks.
    let ds = BopTrainSet::open(
        &t.0,
        TrainDataConfig {
            with_masks: false,
            ..plain()
        },
    )
    .unwrap();
    assert!(ds.sample(0, 0).unwrap().masks.is_none());
}

#[test]
fn visibility_threshold_and_class_sources() {
    let t = tiny("visib");
    let ds = BopTrainSet::open(
        &t.0,
        TrainDataConfig {
            min_visib_frac: 0.0,
            ..plain()
        },
    )
    .unwrap();
    assert_eq!(ds.len(), 3);
    assert_eq!(ds.sample(0, 0).unwrap().boxes.len(), 3);
    let ds = BopTrainSet::open(
        &t.0,
        TrainDataConfig {
            min_visib_frac: 0.5,
            ..plain()
        },
    )
    .unwrap();
    // Image 0 keeps 0.9 and 0.5 (not below the threshold); image 1 loses
    // its 0.4 instance and is left without ground truth.
    assert_eq!(ds.len(), 1);
    assert_eq!(ds.sample(0, 0).unwrap().labels, vec![1, 0]);
    // An explicit list: object 1 only, as label 0; object 2 is unknown.
    let ds = BopTrainSet::open(
        &t.0,
        TrainDataConfig {
            classes: Some(Classes::parse_list("1:disc").unwrap()),
            ..plain()
        },
    )
    .unwrap();
    assert_eq!(
        ds.sample(0, 0).unwrap().boxes,
        vec![[40.0, 2.0, 50.0, 32.0]]
    );
    assert_eq!(ds.stats().unknown_objects, 2);
    // Unknown objects as an error name scene_gt.json.
    let e = BopTrainSet::open(
        &t.0,
        TrainDataConfig {
            unknown_objects: UnknownObjects::Error,
            ..plain()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("000000/scene_gt.json") && e.contains("object 9"),
        "{e}"
    );
    // Images without ground truth as an error name the annotation file.
    let e = BopTrainSet::open(
        &t.0,
        TrainDataConfig {
            drop_empty: false,
            ..plain()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("000001/scene_gt_info.json") && e.contains("image 3"),
        "{e}"
    );
    // A preset: tudl is (dragon 1, frog 2, can 3).
    let ds = BopTrainSet::open(
        &t.0,
        TrainDataConfig {
            classes: Some(Classes::preset("tudl").unwrap()),
            ..plain()
        },
    )
    .unwrap();
    assert_eq!(ds.categories()[1], (2, "frog".to_string()));
    assert_eq!(ds.sample(0, 0).unwrap().labels, vec![1, 0]);
    // No objects.json and no classes given.
    std::fs::remove_file(t.0.join("objects.json")).unwrap();
    let e = BopTrainSet::open(&t.0, plain()).unwrap_err().to_string();
    assert!(e.contains("objects.json"), "{e}");
}

fn sample_with(w: u32, h: u32) -> TrainSample {
    TrainSample {
        image: texture(w, h, 5),
        boxes: vec![[10.0, 20.0, 30.0, 60.0], [0.0, 0.0, w as f32, 8.0]],
        labels: vec![0, 1],
        masks: Some(vec![
            mask_of(w, h, [12, 22, 28, 58]),
            mask_of(w, h, [0, 0, 8, 4]),
        ]),
        source: "test".into(),
    }
}

#[test]
fn resize_scales_boxes_and_masks() {
    // 160x120 into (640, 480): scale 4 exactly.
    let s = augment::augment(sample_with(160, 120), &AugmentConfig::none(), None, 1).unwrap();
    assert_eq!(s.image.dimensions(), (640, 480));
    assert_eq!(
        s.boxes,
        vec![[40.0, 80.0, 120.0, 240.0], [0.0, 0.0, 640.0, 32.0]]
    );
    let m = s.masks.as_ref().unwrap();
    assert_eq!(mask_rect(&m[0]), Some([48, 88, 112, 232]));
    assert_eq!(mask_rect(&m[1]), Some([0, 0, 32, 16]));
    assert!(m.iter().all(|m| m.dimensions() == (640, 480)));
    // Keep-ratio into a non-matching aspect: 200x100 → 640x320.
    let s = augment::augment(sample_with(200, 100), &AugmentConfig::none(), None, 1).unwrap();
    assert_eq!(s.image.dimensions(), (640, 320));
    assert_eq!(s.boxes[0], [32.0, 64.0, 96.0, 192.0]);
    // Boxes are clipped to the resized image.
    let s = augment::augment(sample_with(200, 100), &AugmentConfig::none(), None, 1).unwrap();
    assert_eq!(s.boxes[1], [0.0, 0.0, 640.0, 25.6]);
    // ... unless clipping is off: the box that ran past the border keeps
    // its extent, and flipping mirrors it like any other.
    let mut amodal = sample_with(200, 100);
    amodal.boxes[1] = [-10.0, 0.0, 200.0, 8.0];
    let cfg = AugmentConfig {
        clip_boxes: false,
        ..AugmentConfig::none()
    };
    let s = augment::augment(amodal.clone(), &cfg, None, 1).unwrap();
    assert_eq!(s.boxes[1], [-32.0, 0.0, 640.0, 25.6]);
    let flip = AugmentConfig {
        flip_prob: 1.0,
        ..cfg
    };
    let s = augment::augment(amodal, &flip, None, 1).unwrap();
    assert_eq!(s.boxes[1], [0.0, 0.0, 672.0, 25.6]);
    // Nearest-neighbour masks stay binary.
    let mut odd = sample_with(90, 70);
    odd.masks.as_mut().unwrap()[0] = mask_of(90, 70, [3, 5, 41, 33]);
    let s = augment::augment(odd, &AugmentConfig::none(), None, 1).unwrap();
    let m = &s.masks.as_ref().unwrap()[0];
    assert!(m.pixels().all(|p| p[0] == 0 || p[0] == 255));
}

#[test]
fn flip_mirrors_image_boxes_and_masks() {
    let cfg = AugmentConfig {
        resize: false,
        flip_prob: 1.0,
        ..AugmentConfig::none()
    };
    let orig = sample_with(64, 80);
    let s = augment::augment(orig.clone(), &cfg, None, 9).unwrap();
    assert_eq!(
        s.boxes,
        vec![[34.0, 20.0, 54.0, 60.0], [0.0, 0.0, 64.0, 8.0]]
    );
    for x in 0..64 {
        for y in 0..80 {
            assert_eq!(s.image.get_pixel(63 - x, y), orig.image.get_pixel(x, y));
        }
    }
    let m = s.masks.as_ref().unwrap();
    assert_eq!(mask_rect(&m[0]), Some([36, 22, 52, 58]));
    assert_eq!(mask_rect(&m[1]), Some([56, 0, 64, 4]));
    // flip_prob 0: untouched.
    let s = augment::augment(
        orig.clone(),
        &AugmentConfig {
            flip_prob: 0.0,
            ..cfg.clone()
        },
        None,
        9,
    )
    .unwrap();
    assert_eq!(s.image, orig.image);
    // At 0.5 about half of 200 seeds flip.
    let flips = (0..200)
        .filter(|&seed| {
            let s = augment::augment(
                orig.clone(),
                &AugmentConfig {
                    flip_prob: 0.5,
                    ..cfg.clone()
                },
                None,
                seed,
            )
            .unwrap();
            s.boxes[0][0] != orig.boxes[0][0]
        })
        .count();
    assert!((70..=130).contains(&flips), "{flips} of 200 flipped");
}

#[test]
fn background_keeps_masked_pixels() {
    let t = TempDir::new("bg");
    RgbImage::from_pixel(30, 20, Rgb([0, 200, 50]))
        .save(t.0.join("green.png"))
        .unwrap();
    let bgs = augment::Backgrounds::open(&t.0).unwrap();
    let cfg = AugmentConfig {
        resize: false,
        background_prob: 1.0,
        ..AugmentConfig::none()
    };
    let orig = sample_with(64, 80);
    let s = augment::augment(orig.clone(), &cfg, Some(&bgs), 3).unwrap();
    let masks = orig.masks.as_ref().unwrap();
    let mut outside = 0;
    for (x, y, p) in s.image.enumerate_pixels() {
        if masks.iter().any(|m| m.get_pixel(x, y)[0] != 0) {
            assert_eq!(
                p,
                orig.image.get_pixel(x, y),
                "masked pixel ({x}, {y}) changed"
            );
        } else {
            assert_eq!(p.0, [0, 200, 50], "background pixel ({x}, {y})");
            outside += 1;
        }
    }
    assert!(outside > 1000);
    assert_eq!(s.boxes, orig.boxes);
    assert_eq!(s.masks, orig.masks);
    // Without masks there is nothing to keep: the stage is skipped.
    let mut no_masks = orig.clone();
    no_masks.masks = None;
    let s = augment::augment(no_masks, &cfg, Some(&bgs), 3).unwrap();
    assert_eq!(s.image, orig.image);
    // An empty folder is an error naming it.
    let empty = TempDir::new("bg-empty");
    let e = augment::Backgrounds::open(&empty.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("bg-empty"), "{e}");
}

#[test]
fn colour_changes_pixels_only() {
    let cfg = AugmentConfig {
        resize: false,
        color: Some(ColorAug {
            p: 1.0,
            ..ColorAug::default()
        }),
        ..AugmentConfig::none()
    };
    let orig = sample_with(64, 80);
    let a = augment::augment(orig.clone(), &cfg, None, 5).unwrap();
    let b = augment::augment(orig.clone(), &cfg, None, 5).unwrap();
    let c = augment::augment(orig.clone(), &cfg, None, 6).unwrap();
    assert_ne!(
        a.image, orig.image,
        "blur is always applied when the chain runs"
    );
    assert_eq!(a.image, b.image, "same seed, same pixels");
    assert_ne!(a.image, c.image);
    assert_eq!((&a.boxes, &a.masks), (&orig.boxes, &orig.masks));
    // The chain's probability: p 0 never changes the image.
    let never = AugmentConfig {
        color: Some(ColorAug {
            p: 0.0,
            ..ColorAug::default()
        }),
        ..cfg
    };
    assert_eq!(
        augment::augment(orig.clone(), &never, None, 5)
            .unwrap()
            .image,
        orig.image
    );
}

fn batches(loader: Loader, n: usize) -> Vec<Vec<TrainSample>> {
    loader.take(n).map(|b| b.unwrap()).collect()
}

fn same(a: &[Vec<TrainSample>], b: &[Vec<TrainSample>]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().flatten().zip(b.iter().flatten()) {
        assert_eq!(x.source, y.source);
        assert_eq!(x.image, y.image, "{}", x.source);
        assert_eq!(x.boxes, y.boxes, "{}", x.source);
        assert_eq!(x.labels, y.labels);
        assert_eq!(x.masks, y.masks);
    }
}

#[test]
fn loader_is_deterministic_across_thread_counts() {
    let t = tiny("loader");
    let bg = TempDir::new("loader-bg");
    texture(50, 40, 99).save(bg.0.join("a.png")).unwrap();
    RgbImage::from_pixel(20, 20, Rgb([9, 9, 200]))
        .save(bg.0.join("b.jpg"))
        .unwrap();
    let cfg = TrainDataConfig {
        min_visib_frac: 0.0,
        background_dir: Some(bg.0.clone()),
        augment: AugmentConfig {
            size: (128, 96),
            background_prob: 0.5,
            ..AugmentConfig::default()
        },
        ..TrainDataConfig::default()
    };
    let ds: Arc<dyn SampleSource> = Arc::new(BopTrainSet::open(&t.0, cfg).unwrap());
    let one = batches(Loader::new(ds.clone(), 4, 7, 0, 1).unwrap(), 5);
    let three = batches(Loader::new(ds.clone(), 4, 7, 0, 3).unwrap(), 5);
    same(&one, &three);
    assert!(one.iter().all(|b| b.len() == 4));
    assert!(one.iter().flatten().all(|s| s.image.width() == 128));
    // Resuming at iteration 2 gives batches 2, 3, 4.
    let mut resumed = Loader::with_options(
        ds.clone(),
        4,
        7,
        2,
        2,
        LoaderOptions {
            prefetch: 1,
            ..LoaderOptions::default()
        },
    )
    .unwrap();
    assert_eq!(resumed.next_iter(), 2);
    let r: Vec<_> = resumed.by_ref().take(3).map(|b| b.unwrap()).collect();
    assert_eq!(resumed.next_iter(), 5);
    same(&one[2..], &r);
    // Each batch is the documented composition.
    for (i, b) in one.iter().enumerate() {
        let idx = candle_radet::train::batch_indices(3, 4, 7, i as u64);
        for (k, s) in b.iter().enumerate() {
            let want = ds
                .sample(idx[k], candle_radet::train::sample_seed(7, i as u64, k))
                .unwrap();
            assert_eq!(s.image, want.image);
        }
    }
    // Another seed gives other batches.
    let other = batches(Loader::new(ds, 4, 8, 0, 2).unwrap(), 5);
    assert!(one
        .iter()
        .flatten()
        .zip(other.iter().flatten())
        .any(|(a, b)| a.image != b.image));
}

/// Breaks one file of the tiny split and returns the error of sample 0.
fn sample_error(name: &str, damage: impl Fn(&Path)) -> String {
    let t = tiny(name);
    damage(&t.0.join("train_pbr/000000"));
    let ds = BopTrainSet::open(&t.0, plain()).unwrap();
    ds.sample(0, 0).unwrap_err().to_string()
}

#[test]
fn bad_inputs_name_the_file() {
    let e = sample_error("corrupt-image", |d| {
        std::fs::write(d.join("rgb/000000.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap()
    });
    assert!(e.contains("rgb/000000.png"), "{e}");
    let e = sample_error("missing-image", |d| {
        std::fs::remove_file(d.join("rgb/000000.png")).unwrap()
    });
    assert!(e.contains("000000") && e.contains("no image 000000"), "{e}");
    let e = sample_error("missing-mask", |d| {
        std::fs::remove_file(d.join("mask_visib/000000_000002.png")).unwrap()
    });
    assert!(e.contains("mask_visib/000000_000002.png"), "{e}");
    let e = sample_error("corrupt-mask", |d| {
        std::fs::write(d.join("mask_visib/000000_000000.png"), b"garbage").unwrap()
    });
    assert!(e.contains("mask_visib/000000_000000.png"), "{e}");
    let e = sample_error("mask-size", |d| {
        mask_of(10, 10, [0, 0, 5, 5])
            .save(d.join("mask_visib/000000_000000.png"))
            .unwrap()
    });
    assert!(
        e.contains("000000_000000.png") && e.contains("10x10"),
        "{e}"
    );
    // A box wholly outside the image.
    let t = TempDir::new("outside");
    write_objects(&t.0);
    write_scene(
        &t.0,
        0,
        &[(
            0,
            32,
            32,
            "png",
            vec![gt(1, [40.0, 5.0, 10.0, 10.0], 0.5, [0, 0, 2, 2])],
        )],
    );
    let ds = BopTrainSet::open(&t.0, plain()).unwrap();
    let e = ds.sample(0, 0).unwrap_err().to_string();
    assert!(
        e.contains("000000/scene_gt_info.json") && e.contains("outside the 32x32 image"),
        "{e}"
    );
    // Missing or broken annotation files fail opening, naming them.
    let t = tiny("missing-info");
    std::fs::remove_file(t.0.join("train_pbr/000001/scene_gt_info.json")).unwrap();
    let e = BopTrainSet::open(&t.0, plain()).unwrap_err().to_string();
    assert!(e.contains("000001/scene_gt_info.json"), "{e}");
    std::fs::write(t.0.join("train_pbr/000001/scene_gt_info.json"), "{\"3\": [").unwrap();
    let e = BopTrainSet::open(&t.0, plain()).unwrap_err().to_string();
    assert!(
        e.contains("000001/scene_gt_info.json") && e.contains("JSON"),
        "{e}"
    );
    let t = tiny("no-bbox");
    std::fs::write(
        t.0.join("train_pbr/000001/scene_gt_info.json"),
        r#"{"3": [{"visib_fract": 0.9}]}"#,
    )
    .unwrap();
    let e = BopTrainSet::open(&t.0, plain()).unwrap_err().to_string();
    assert!(
        e.contains("000001/scene_gt_info.json") && e.contains("no bbox_obj"),
        "{e}"
    );
}

#[test]
fn skip_mode_counts() {
    // Open-time skipping: a scene without annotations.
    let t = tiny("skip");
    std::fs::remove_file(t.0.join("train_pbr/000001/scene_gt.json")).unwrap();
    let cfg = TrainDataConfig {
        skip_bad: true,
        min_visib_frac: 0.0,
        ..plain()
    };
    let ds = BopTrainSet::open(&t.0, cfg.clone()).unwrap();
    assert_eq!(ds.len(), 2);
    assert_eq!(ds.stats().skipped.len(), 1);
    assert!(ds.stats().skipped[0].contains("000001/scene_gt.json"));
    // Sample-time skipping: image 0 is corrupt.
    std::fs::write(t.0.join("train_pbr/000000/rgb/000000.png"), b"broken").unwrap();
    let ds: Arc<dyn SampleSource> = Arc::new(BopTrainSet::open(&t.0, cfg).unwrap());
    let strict: Vec<_> = Loader::new(ds.clone(), 2, 1, 0, 2)
        .unwrap()
        .take(3)
        .collect();
    // Strict: the first batch holding the bad image is an error, then the loader ends.
    let err = strict
        .iter()
        .find_map(|b| b.as_ref().err())
        .expect("an error");
    assert!(err.to_string().contains("rgb/000000.png"), "{err}");
    assert!(strict.last().unwrap().is_err());
    let loader = Loader::with_options(
        ds.clone(),
        2,
        1,
        0,
        2,
        LoaderOptions {
            skip_bad: true,
            prefetch: 1,
        },
    )
    .unwrap();
    let mut n = 0;
    let mut loader = loader;
    for b in loader.by_ref().take(6) {
        let b = b.unwrap();
        assert_eq!(b.len(), 2);
        assert!(b.iter().all(|s| s.source == "train_pbr/000000/000001"));
        n += 1;
    }
    assert_eq!(n, 6);
    // 12 draws of a 2-image set: image 0 came up (and was replaced) 6 times
    // in the 6 batches taken, plus those of batches prepared ahead.
    assert!(loader.skipped() >= 6, "{}", loader.skipped());
    let msgs = loader.skip_messages();
    assert_eq!(msgs.len(), 1);
    assert!(msgs[0].contains("rgb/000000.png"), "{msgs:?}");
    // Every sample bad: an error, not a hang.
    std::fs::write(t.0.join("train_pbr/000000/rgb/000001.jpg"), b"broken").unwrap();
    let mut l = Loader::with_options(
        ds,
        2,
        1,
        0,
        1,
        LoaderOptions {
            skip_bad: true,
            prefetch: 1,
        },
    )
    .unwrap();
    let e = l.next().unwrap().unwrap_err().to_string();
    assert!(e.contains("every one of the 2 samples failed"), "{e}");
    assert!(l.next().is_none());
}

/// A source whose sample 1 panics.
struct Panicky;

impl SampleSource for Panicky {
    fn len(&self) -> usize {
        3
    }
    fn sample(&self, index: usize, _seed: u64) -> candle_radet::Result<TrainSample> {
        assert_ne!(index, 1, "sample 1 is broken");
        Ok(sample_with(8, 8))
    }
    fn categories(&self) -> Vec<(u32, String)> {
        vec![(1, "a".into())]
    }
}

#[test]
fn a_panicking_sample_is_an_error_not_the_end() {
    let mut l = Loader::new(Arc::new(Panicky), 3, 0, 0, 2).unwrap();
    let e = l.next().unwrap().unwrap_err().to_string();
    assert!(e.contains("batch 0 panicked"), "{e}");
    assert!(l.next().is_none());
    // Bad arguments.
    assert!(Loader::new(Arc::new(Panicky), 0, 0, 0, 1).is_err());
}
