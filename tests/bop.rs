//! BOP datasets end to end on a small dataset this test writes itself:
//! reader, ground truth as the BOP toolkit builds it, results, evaluation,
//! the `bop --eval-only` command, and detection with converted tiny weights.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_radet::bop::{self, BopDataset, BopResult, GtBox, GtOptions};
use candle_radet::eval::{self, CocoGt, EvalParams};
use image::{Rgb, RgbImage};
use serde_json::json;

/// An object drawn as a filled rectangle `[x, y, w, h]`; objects are drawn
/// in order, later ones occlude earlier ones.
struct Obj {
    obj_id: u32,
    rect: [u32; 4],
    color: [u8; 3],
}

/// (scene, im, objects)
type SynthImage = (u32, u32, Vec<Obj>);

struct Synth {
    root: PathBuf,
    images: Vec<SynthImage>,
}

const W: u32 = 320;
const H: u32 = 240;

fn scenes() -> Vec<SynthImage> {
    let o = |obj_id, rect, color| Obj {
        obj_id,
        rect,
        color,
    };
    vec![
        (
            1,
            0,
            vec![
                o(1, [20, 30, 100, 80], [200, 40, 40]),
                o(2, [90, 60, 120, 110], [40, 160, 60]),
            ],
        ),
        (
            1,
            3,
            vec![
                o(3, [150, 20, 90, 150], [40, 60, 200]),
                o(1, [10, 120, 60, 60], [210, 200, 30]),
            ],
        ),
        (
            2,
            0,
            vec![
                // Almost entirely covered by the next object: visib < 0.1.
                o(2, [100, 80, 60, 60], [60, 200, 200]),
                o(3, [90, 70, 90, 65], [180, 60, 180]),
                o(1, [230, 150, 70, 70], [230, 120, 40]),
            ],
        ),
        (
            2,
            1,
            vec![
                o(1, [40, 40, 140, 120], [150, 150, 40]),
                // Fully hidden: no visible pixel, no annotation.
                o(2, [60, 60, 40, 40], [10, 10, 200]),
                o(3, [50, 50, 60, 60], [200, 90, 20]),
            ],
        ),
    ]
}

fn write_dataset(name: &str) -> Synth {
    let root = common::tmpdir(name).join("tudl");
    let images = scenes();
    let mut per_scene: std::collections::BTreeMap<u32, Vec<&SynthImage>> = Default::default();
    for im in &images {
        per_scene.entry(im.0).or_default().push(im);
    }
    let mut targets = Vec::new();
    for (scene, ims) in per_scene {
        let dir = root.join("test").join(format!("{scene:06}"));
        // Scene 2 stores its images as JPEG to exercise the extension search.
        let ext = if scene == 2 { "jpg" } else { "png" };
        std::fs::create_dir_all(dir.join("rgb")).unwrap();
        std::fs::create_dir_all(dir.join("mask_visib")).unwrap();
        let (mut gt, mut info, mut cam) = (json!({}), json!({}), json!({}));
        for (_, im_id, objs) in ims {
            // Owner of each pixel (index into objs), by painting in order.
            let mut owner = vec![usize::MAX; (W * H) as usize];
            let mut img = RgbImage::from_pixel(W, H, Rgb([90, 90, 90]));
            for (k, o) in objs.iter().enumerate() {
                let [x, y, w, h] = o.rect;
                for yy in y..(y + h).min(H) {
                    for xx in x..(x + w).min(W) {
                        owner[(yy * W + xx) as usize] = k;
                        // A little texture so the detector sees edges.
                        let t = ((xx / 8 + yy / 8) % 2) as u8 * 30;
                        img.put_pixel(xx, yy, Rgb(o.color.map(|c| c.saturating_sub(t))));
                    }
                }
            }
            img.save(dir.join("rgb").join(format!("{im_id:06}.{ext}")))
                .unwrap();
            let mut gts = Vec::new();
            let mut infos = Vec::new();
            for (k, o) in objs.iter().enumerate() {
                let mut mask = image::GrayImage::new(W, H);
                let (mut x0, mut y0, mut x1, mut y1, mut n) = (W, H, 0, 0, 0u32);
                for yy in 0..H {
                    for xx in 0..W {
                        if owner[(yy * W + xx) as usize] == k {
                            mask.put_pixel(xx, yy, image::Luma([255]));
                            x0 = x0.min(xx);
                            y0 = y0.min(yy);
                            x1 = x1.max(xx);
                            y1 = y1.max(yy);
                            n += 1;
                        }
                    }
                }
                mask.save(
                    dir.join("mask_visib")
                        .join(format!("{im_id:06}_{k:06}.png")),
                )
                .unwrap();
                let [x, y, w, h] = o.rect;
                let visib = if n > 0 {
                    json!([x0, y0, x1 - x0 + 1, y1 - y0 + 1])
                } else {
                    json!([-1, -1, -1, -1])
                };
                gts.push(
                    json!({"cam_R_m2c": [1,0,0,0,1,0,0,0,1], "cam_t_m2c": [0,0,500],
                                "obj_id": o.obj_id}),
                );
                infos.push(json!({"bbox_obj": [x, y, w, h], "bbox_visib": visib,
                                  "px_count_all": w * h, "px_count_valid": w * h,
                                  "px_count_visib": n,
                                  "visib_fract": n as f64 / (w * h) as f64}));
                if n > 0 {
                    targets.push(json!({"im_id": im_id, "inst_count": 1, "obj_id": o.obj_id,
                                        "scene_id": scene}));
                }
            }
            gt[im_id.to_string()] = json!(gts);
            info[im_id.to_string()] = json!(infos);
            cam[im_id.to_string()] =
                json!({"cam_K": [500.0, 0, 160, 0, 500.0, 120, 0, 0, 1], "depth_scale": 1.0});
        }
        std::fs::write(dir.join("scene_gt.json"), gt.to_string()).unwrap();
        std::fs::write(dir.join("scene_gt_info.json"), info.to_string()).unwrap();
        std::fs::write(dir.join("scene_camera.json"), cam.to_string()).unwrap();
    }
    std::fs::write(
        root.join("test_targets_bop19.json"),
        json!(targets).to_string(),
    )
    .unwrap();
    Synth { root, images }
}

fn tudl_categories() -> Vec<(u32, String)> {
    let p = candle_radet::presets::preset("tudl").unwrap();
    p.category_ids.into_iter().zip(p.classes).collect()
}

/// Toolkit-style ground truth of `images` with the TUD-L categories and
/// default options.
fn tudl_gt(ds: &BopDataset, images: &[(u32, u32)]) -> CocoGt {
    let opts = GtOptions {
        categories: tudl_categories(),
        ..Default::default()
    };
    ds.coco_gt(images, &opts).unwrap()
}

fn gt_as_results(ds: &BopDataset, images: &[(u32, u32)], gt_box: GtBox) -> Vec<BopResult> {
    let mut out = Vec::new();
    for &(s, i) in images {
        let scene = ds.load_scene(s).unwrap();
        for inst in &scene.gt[&i] {
            let b = match gt_box {
                GtBox::Amodal => inst.bbox_obj.unwrap(),
                GtBox::Visible => inst.bbox_visib.unwrap(),
            };
            if b[2] > 0.0 {
                out.push(BopResult {
                    scene_id: s,
                    image_id: i,
                    category_id: inst.obj_id,
                    score: 0.9,
                    bbox: b,
                    time: 0.01,
                });
            }
        }
    }
    out
}

#[test]
fn reader_is_lazy_and_reads_the_layout() {
    let syn = write_dataset("bop-reader");
    let ds = BopDataset::open(&syn.root, "test").unwrap();
    assert_eq!(ds.scene_ids(), &[1, 2]);
    let targets = ds.read_targets(None).unwrap();
    let images = bop::target_images(&targets);
    assert_eq!(images, vec![(1, 0), (1, 3), (2, 0), (2, 1)]);
    assert_eq!(ds.all_images().unwrap(), images);
    let scene = ds.load_scene(2).unwrap();
    assert_eq!(scene.gt[&1].len(), 3);
    assert_eq!(scene.gt[&1][1].px_count_visib, Some(0.0));
    assert_eq!(scene.gt[&0][2].bbox_obj, Some([230.0, 150.0, 70.0, 70.0]));
    // Clipped at the image border: visible box inside the image.
    assert_eq!(scene.gt[&0][2].bbox_visib, Some([230.0, 150.0, 70.0, 70.0]));
    assert!(scene.camera.as_ref().unwrap()[&0].cam_k[0] == 500.0);
    assert!(ds
        .image_path(2, 0)
        .unwrap()
        .ends_with("000002/rgb/000000.jpg"));
    let img = ds.load_image(1, 3).unwrap();
    assert_eq!((img.width(), img.height()), (W, H));
    assert!(ds
        .mask_visib_path(1, 3, 1)
        .ends_with("000001/mask_visib/000003_000001.png"));
    assert_eq!(syn.images.len(), 4);
}

#[test]
fn ground_truth_like_the_bop_toolkit() {
    let syn = write_dataset("bop-gt");
    let ds = BopDataset::open(&syn.root, "test").unwrap();
    let images = bop::target_images(&ds.read_targets(None).unwrap());
    let opts = GtOptions {
        categories: tudl_categories(),
        ..Default::default()
    };
    let gt = ds.coco_gt(&images, &opts).unwrap();
    // 2 + 2 + 3 + 2 (the hidden one dropped).
    assert_eq!(gt.annotations.len(), 9);
    assert_eq!(gt.images[2].scene_id, Some(2));
    assert_eq!(
        gt.images[2].file_name.as_deref(),
        Some("test/000002/rgb/000000.jpg")
    );
    let low: Vec<_> = gt.annotations.iter().filter(|a| a.ignore).collect();
    assert_eq!(low.len(), 1, "one instance is less than 10% visible");
    assert!(low[0].visib_fract.unwrap() < 0.1);
    // Area is the visible pixel count, the box the amodal one.
    let a = &gt.annotations[0];
    assert_eq!(a.bbox, [20.0, 30.0, 100.0, 80.0]);
    assert!(a.area.unwrap() < 8000.0);
    let v = ds
        .coco_gt(
            &images,
            &GtOptions {
                gt_box: GtBox::Visible,
                ..opts.clone()
            },
        )
        .unwrap();
    assert_eq!(v.annotations[4].bbox, [100.0, 135.0, 60.0, 5.0]);

    // Ground truth as detections scores 1 (the ignored instance is neither
    // required nor penalised).
    let res = gt_as_results(&ds, &images, GtBox::Amodal);
    let mut dets = bop::to_coco_detections(&res);
    gt.resolve_detections(&mut dets).unwrap();
    let params = EvalParams {
        honor_ignore: true,
        ..Default::default()
    };
    let e = eval::evaluate(&gt, &dets, &params).unwrap();
    assert!((e.stats.ap - 1.0).abs() < 1e-12, "{:?}", e.stats);
    assert!((e.stats.ar100 - 1.0).abs() < 1e-12);
    // Visible boxes as detections against the visible ground truth.
    let mut vdets = bop::to_coco_detections(&gt_as_results(&ds, &images, GtBox::Visible));
    v.resolve_detections(&mut vdets).unwrap();
    let e = eval::evaluate(&v, &vdets, &params).unwrap();
    assert!((e.stats.ap - 1.0).abs() < 1e-12, "{:?}", e.stats);
    // Dropping the low-visibility detection costs nothing when ignored...
    let kept: Vec<_> = res
        .iter()
        .filter(|r| !(r.scene_id == 2 && r.image_id == 0 && r.category_id == 2))
        .cloned()
        .collect();
    let mut dets = bop::to_coco_detections(&kept);
    gt.resolve_detections(&mut dets).unwrap();
    let e = eval::evaluate(&gt, &dets, &params).unwrap();
    assert!((e.stats.ar100 - 1.0).abs() < 1e-12);
    // ...but costs recall with pycocotools' stock rule.
    let e = eval::evaluate(&gt, &dets, &EvalParams::default()).unwrap();
    assert!(e.stats.ar100 < 1.0);
}

#[test]
fn results_round_trip_and_category_ids() {
    let dir = common::tmpdir("bop-results");
    let r =
        bop::result_from_xyxy(2, 7, 1, [10.0, 20.0, 50.5, 80.0], 0.75, &[1, 5, 9], 0.125).unwrap();
    assert_eq!(r.category_id, 5);
    assert_eq!(r.bbox, [10.0, 20.0, 40.5, 60.0]);
    let p = dir.join("res.json");
    bop::write_results(&p, std::slice::from_ref(&r)).unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    for key in [
        "scene_id",
        "image_id",
        "category_id",
        "score",
        "bbox",
        "time",
    ] {
        assert!(text.contains(key), "{key} missing in {text}");
    }
    assert_eq!(bop::read_results(&p).unwrap(), vec![r]);
    assert_eq!(bop::category_ids(None, Some("lmo"), 8).unwrap()[1], 5);
    assert!(bop::category_ids(None, Some("lmo"), 3).is_err());
    assert_eq!(
        bop::category_ids(Some(&[4, 2]), None, 2).unwrap(),
        vec![4, 2]
    );
    assert_eq!(bop::category_ids(None, None, 3).unwrap(), vec![1, 2, 3]);
}

#[test]
fn bad_layouts_are_clear_errors() {
    let syn = write_dataset("bop-bad");
    let err = BopDataset::open(&syn.root, "val").unwrap_err();
    assert!(err.to_string().contains("val"), "{err}");
    let ds = BopDataset::open(&syn.root, "test").unwrap();
    assert!(ds
        .image_path(1, 99)
        .unwrap_err()
        .to_string()
        .contains("000099"));
    assert!(ds
        .load_scene(7)
        .unwrap_err()
        .to_string()
        .contains("scene 7"));
    // scene_gt_info with a missing instance.
    let info = syn.root.join("test/000001/scene_gt_info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
    v["0"].as_array_mut().unwrap().pop();
    std::fs::write(&info, v.to_string()).unwrap();
    let err = ds.load_scene(1).unwrap_err().to_string();
    assert!(
        err.contains("scene_gt_info.json") && err.contains("image 0"),
        "{err}"
    );
}

fn bop_exe() -> PathBuf {
    common::example_bin("bop")
}

fn run(args: &[&str]) -> std::process::Output {
    let out = Command::new(bop_exe())
        .args(args)
        .output()
        .expect("run bop example");
    if !out.status.success() {
        panic!(
            "bop {args:?} failed:\n{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    out
}

fn p(x: &Path) -> &str {
    x.to_str().unwrap()
}

#[test]
fn eval_only_command_on_fixture_and_bop_to_coco_files() {
    // The fixture through the command: the twelve numbers under their names.
    let fx = common::fixtures().join("coco-eval");
    let dir = common::tmpdir("bop-eval-only");
    let out = dir.join("stats.json");
    run(&[
        "--eval-only",
        "--gt",
        p(&fx.join("gt.json")),
        "--detections",
        p(&fx.join("detections.json")),
        "--json",
        p(&out),
    ]);
    let got: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let want: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fx.join("pycocotools_stats.json")).unwrap())
            .unwrap();
    assert_eq!(got.as_object().unwrap().len(), 12);
    for name in eval::STAT_NAMES {
        let (g, w) = (got[name].as_f64().unwrap(), want[name].as_f64().unwrap());
        assert!((g - w).abs() <= 1e-4, "{name}: {g} vs {w}");
    }

    // An official `bop_to_coco`-style file (file names, visib_fract, no
    // scene ids) scored against BOP results: resolved by file name.
    let syn = write_dataset("bop-eval-only-ds");
    let ds = BopDataset::open(&syn.root, "test").unwrap();
    let images = bop::target_images(&ds.read_targets(None).unwrap());
    let mut gt = tudl_gt(&ds, &images);
    for im in &mut gt.images {
        im.scene_id = None;
        im.im_id = None;
    }
    for a in &mut gt.annotations {
        a.ignore = false;
    }
    let gt_path = dir.join("coco_gt.json");
    std::fs::write(&gt_path, serde_json::to_string(&gt).unwrap()).unwrap();
    let res_path = dir.join("res.json");
    bop::write_results(&res_path, &gt_as_results(&ds, &images, GtBox::Amodal)).unwrap();
    let out2 = dir.join("stats2.json");
    let o = run(&[
        "--eval-only",
        "--gt",
        p(&gt_path),
        "--detections",
        p(&res_path),
        "--json",
        p(&out2),
        "--honor-ignore",
    ]);
    let got: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out2).unwrap()).unwrap();
    assert!((got["AP"].as_f64().unwrap() - 1.0).abs() < 1e-12, "{got}");
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("Average Precision") && table.contains("dragon"),
        "{table}"
    );
    let _ = CocoGt::from_file(&gt_path).unwrap();

    // A detection on an unknown image is refused with a clear message.
    let bad = dir.join("bad.json");
    std::fs::write(&bad, r#"[{"scene_id": 9, "image_id": 0, "category_id": 1, "score": 0.5, "bbox": [0,0,1,1], "time": 1}]"#).unwrap();
    let o = Command::new(bop_exe())
        .args(["--eval-only", "--gt", p(&gt_path), "--detections", p(&bad)])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("scene 9"));
}

#[test]
fn detect_write_results_and_evaluate_end_to_end() {
    let syn = write_dataset("bop-e2e");
    let dir = common::tmpdir("bop-e2e-out");
    // The tiny official-format checkpoint (3 classes, random weights: the
    // boxes are arbitrary, the pipeline is what is checked).
    let weights = dir.join("tiny.safetensors");
    let opts = radet_convert::ConvertOptions {
        dataset: Some("tudl".into()),
        ..Default::default()
    };
    radet_convert::convert(
        &common::fixtures().join("radet-tiny/checkpoint.pth"),
        &weights,
        &opts,
    )
    .unwrap();
    let out = dir.join("results.json");
    let o = run(&[
        "--weights",
        p(&weights),
        "--dataset-dir",
        p(&syn.root),
        "--split",
        "test",
        "--out",
        p(&out),
        "--fusion",
        "vote",
        "--eval",
        "--vis",
        "2",
    ]);
    let res = bop::read_results(&out).unwrap();
    assert!(
        !res.is_empty(),
        "random weights still give candidates above 0.05"
    );
    let images = [(1, 0), (1, 3), (2, 0), (2, 1)];
    let mut times = std::collections::HashMap::new();
    for r in &res {
        assert!(images.contains(&(r.scene_id, r.image_id)), "{r:?}");
        assert!([1, 2, 3].contains(&r.category_id), "tudl ids: {r:?}");
        assert!(r.score > 0.0 && r.score <= 1.0);
        let [x, y, w, h] = r.bbox;
        assert!(x >= -1e-3 && y >= -1e-3 && w >= 0.0 && h >= 0.0);
        assert!(
            x + w <= W as f64 + 1e-3 && y + h <= H as f64 + 1e-3,
            "{r:?}"
        );
        assert!(r.time > 0.0);
        let t = *times.entry((r.scene_id, r.image_id)).or_insert(r.time);
        assert_eq!(t, r.time, "one time per image");
    }
    for (s, i) in images {
        let n = res
            .iter()
            .filter(|r| (r.scene_id, r.image_id) == (s, i))
            .count();
        assert!(n <= 100, "at most 100 per image");
    }
    // The evaluation table next to the results equals the library's.
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("Average Precision"), "{table}");
    let ej: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("results_eval.json")).unwrap())
            .unwrap();
    let ds = BopDataset::open(&syn.root, "test").unwrap();
    let gt = tudl_gt(&ds, &images);
    let mut dets = bop::to_coco_detections(&res);
    gt.resolve_detections(&mut dets).unwrap();
    let e = eval::evaluate(
        &gt,
        &dets,
        &EvalParams {
            honor_ignore: true,
            ..Default::default()
        },
    )
    .unwrap();
    for (name, v) in eval::STAT_NAMES.iter().zip(e.stats.to_array()) {
        let got = ej[name].as_f64().unwrap();
        assert!((got - v).abs() < 1e-12, "{name}: {got} vs {v}");
        assert!(v == -1.0 || (0.0..=1.0).contains(&v));
    }
    assert_eq!(ej["per_class"].as_array().unwrap().len(), 3);
    // Pictures: the first two images.
    let vis = dir.join("results_vis");
    for f in ["000001_000000.png", "000001_000003.png"] {
        let img = image::open(vis.join(f)).unwrap();
        assert_eq!((img.width(), img.height()), (W, H));
    }
    assert_eq!(std::fs::read_dir(&vis).unwrap().count(), 2);
}
