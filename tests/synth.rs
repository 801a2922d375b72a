//! Synthetic scenes: annotations agree with the masks, occlusion is what was
//! asked, the same seed gives the same bytes with 1 or 2 threads, the BOP
//! reader and the COCO evaluator read the split back, bad input is refused.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_radet::bop::BopDataset;
use candle_radet::eval::{self, CocoDetection, CocoGt, EvalParams};
use candle_radet::synth::{
    self, BackgroundMode, BackgroundSet, Config, ObjectSet, RgbFormat, Rng, SplitReport, SplitSpec,
};
use candle_radet::Error;

fn objects_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/objects")
}

/// Two background "photos" made here (smooth colour fields).
fn photo_dir(root: &Path) -> PathBuf {
    let d = root.join("bg");
    std::fs::create_dir_all(&d).unwrap();
    for (i, (w, h)) in [(400u32, 300u32), (360, 260)].into_iter().enumerate() {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([
                (x * 255 / w) as u8,
                (y * 255 / h) as u8,
                (40 + 90 * i) as u8,
            ])
        });
        img.save(d.join(format!("bg{i}.png"))).unwrap();
    }
    d
}

fn small_config(seed: u64) -> Config {
    Config {
        width: 320,
        height: 240,
        seed,
        images_per_scene: 5,
        objects_per_image: (3, 6),
        ..Config::default()
    }
}

fn write(cfg: &Config, out: &Path, split: &str, images: usize, threads: usize) -> SplitReport {
    let objects = ObjectSet::load(objects_dir()).unwrap();
    let bgs = BackgroundSet::load(photo_dir(out.parent().unwrap())).unwrap();
    let spec = SplitSpec {
        out: out.to_path_buf(),
        split: split.into(),
        images,
        render: 2,
        overwrite: false,
        rgb_format: RgbFormat::Png,
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(|| synth::write_split(cfg, &objects, &bgs, &spec, &|_| {}))
        .unwrap()
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn mask(p: &Path) -> image::GrayImage {
    image::open(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .to_luma8()
}

/// `misc.calc_2d_bbox` of the set pixels: `[x, y, x_max − x, y_max − y]`.
fn bbox_of(m: &image::GrayImage) -> Option<[i64; 4]> {
    let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
    for (x, y, p) in m.enumerate_pixels() {
        if p[0] > 0 {
            let (x, y) = (x as i64, y as i64);
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
        }
    }
    (x0 <= x1).then_some([x0, y0, x1 - x0, y1 - y0])
}

fn arr4(v: &serde_json::Value) -> [i64; 4] {
    let a: Vec<i64> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_i64().unwrap())
        .collect();
    [a[0], a[1], a[2], a[3]]
}

#[test]
fn masks_boxes_and_counts_agree_and_the_bop_reader_reads_them() {
    let root = common::tmpdir("synth-agree");
    let out = root.join("ds");
    let cfg = small_config(11);
    let report = write(&cfg, &out, "train", 12, 2);
    assert_eq!(report.images, 12);
    assert!(report.instances >= 12 * 3 - report.dropped, "{report:?}");

    let ds = BopDataset::open(&out, "train").unwrap();
    assert_eq!(ds.scene_ids(), &[0, 1, 2]);
    let mut checked = 0;
    let mut truncated = 0;
    for &s in ds.scene_ids() {
        let scene = ds.load_scene(s).unwrap();
        let dir = out.join(format!("train/{s:06}"));
        let info = read_json(&dir.join("scene_gt_info.json"));
        let cams = read_json(&dir.join("scene_camera.json"));
        for (&im, insts) in &scene.gt {
            let img = ds.load_image(s, im).unwrap();
            assert_eq!((img.width(), img.height()), (320, 240));
            assert!(cams[im.to_string()]["cam_K"].is_array());
            let infos = info[im.to_string()].as_array().unwrap();
            assert_eq!(infos.len(), insts.len());
            let mut union = vec![false; 320 * 240];
            for (k, (inst, inf)) in insts.iter().zip(infos).enumerate() {
                let m = mask(&dir.join(format!("mask/{im:06}_{k:06}.png")));
                let mv = mask(&ds.mask_visib_path(s, im, k));
                let (all, valid, visib) = (
                    inf["px_count_all"].as_u64().unwrap(),
                    inf["px_count_valid"].as_u64().unwrap(),
                    inf["px_count_visib"].as_u64().unwrap(),
                );
                let n_mask = m.pixels().filter(|p| p[0] > 0).count() as u64;
                let n_vis = mv.pixels().filter(|p| p[0] > 0).count() as u64;
                assert_eq!(
                    n_mask, valid,
                    "scene {s} im {im} gt {k}: mask vs px_count_valid"
                );
                assert_eq!(
                    n_vis, visib,
                    "scene {s} im {im} gt {k}: mask_visib vs px_count_visib"
                );
                assert!(all >= valid && valid >= visib && visib > 0);
                let vf = inf["visib_fract"].as_f64().unwrap();
                assert!((vf - visib as f64 / all as f64).abs() < 1e-12);
                assert!(vf >= cfg.min_visib_fract, "visib_fract {vf}");
                assert_eq!(inst.visib_fract, Some(vf));
                assert_eq!(inst.px_count_visib, Some(visib as f64));
                for (i, (a, b)) in m.pixels().zip(mv.pixels()).enumerate() {
                    if b[0] > 0 {
                        assert!(a[0] > 0, "visible pixel outside the silhouette");
                        assert!(!union[i], "scene {s} im {im}: visible masks overlap");
                        union[i] = true;
                    }
                }
                // Boxes in calc_2d_bbox convention.
                let bv = arr4(&inf["bbox_visib"]);
                assert_eq!(Some(bv), bbox_of(&mv), "bbox_visib");
                let bo = arr4(&inf["bbox_obj"]);
                let bm = bbox_of(&m).unwrap();
                assert_eq!(inst.bbox_obj, Some(bo.map(|v| v as f64)));
                if all == valid {
                    assert_eq!(bo, bm, "untruncated: bbox_obj is the mask's box");
                } else {
                    truncated += 1;
                    assert!(bo[0] <= bm[0] && bo[1] <= bm[1]);
                    assert!(bo[0] + bo[2] >= bm[0] + bm[2] && bo[1] + bo[3] >= bm[1] + bm[3]);
                    assert!(bo[0] < 0 || bo[1] < 0 || bo[0] + bo[2] >= 320 || bo[1] + bo[3] >= 240);
                }
                checked += 1;
            }
        }
    }
    assert_eq!(checked, report.instances);
    assert!(truncated > 0, "some instance should touch the border");
    // Side files.
    assert_eq!(ds.targets_path(), out.join("train_targets_bop19.json"));
    let targets = ds.read_targets(None).unwrap();
    let n_targets: u32 = targets.iter().map(|t| t.inst_count).sum();
    assert_eq!(n_targets as usize, report.targets);
    // BOP's test-targets name is for the split `test` only: another split's
    // targets never stand in for it.
    assert!(!out.join("test_targets_bop19.json").exists());
    assert_eq!(
        read_json(&out.join("objects.json"))
            .as_array()
            .unwrap()
            .len(),
        3
    );
    let renders: Vec<_> = std::fs::read_dir(out.join("render")).unwrap().collect();
    assert_eq!(renders.len(), 2);
    let pic = image::open(out.join("render/train_000000_000000.png")).unwrap();
    assert_eq!((pic.width(), pic.height()), (640, 240));
    assert!(!out.join(".train.partial").exists());
}

#[test]
fn occlusion_is_what_was_asked() {
    let objects = ObjectSet::load(objects_dir()).unwrap();
    let bgs = BackgroundSet::default();
    for asked in [0.65, 0.2] {
        let cfg = Config {
            width: 320,
            height: 240,
            occluded: asked,
            background: BackgroundMode::ProceduralOnly,
            ..Config::default()
        };
        let (mut below, mut occluded, mut dropped, mut total) = (0usize, 0usize, 0usize, 0usize);
        for i in 0..40 {
            let scene = synth::compose(&mut Rng::for_item(5, i), &cfg, &objects, &bgs);
            dropped += scene.dropped;
            total += scene.instances.len() + scene.dropped;
            let top = &scene.instances[0];
            assert!(
                top.covered() < cfg.occluded_range.0,
                "top: {}",
                top.covered()
            );
            for inst in &scene.instances[1..] {
                below += 1;
                let c = inst.covered();
                assert!(
                    c < cfg.occluded_range.0
                        || (cfg.occluded_range.0..=cfg.occluded_range.1).contains(&c),
                    "{c}"
                );
                occluded += (c >= cfg.occluded_range.0) as usize;
                assert!(inst.visib_fract >= cfg.min_visib_fract);
            }
        }
        let share = occluded as f64 / below as f64;
        assert!(
            (share - asked).abs() < 0.08,
            "asked {asked}, got {share:.3} of {below} ({dropped} of {total} dropped)"
        );
        assert!(dropped * 20 <= total, "{dropped} of {total} dropped");
    }
}

fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

#[test]
fn same_seed_same_bytes_with_one_or_two_threads() {
    let root = common::tmpdir("synth-determinism");
    let cfg = small_config(3);
    write(&cfg, &root.join("a"), "train", 8, 1);
    write(&cfg, &root.join("b"), "train", 8, 2);
    let (a, b) = (files(&root.join("a")), files(&root.join("b")));
    assert!(a.len() > 8 * 5, "{} files", a.len());
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, v) in &a {
        assert!(v == &b[k], "{} differs", k.display());
    }
    write(&small_config(4), &root.join("c"), "train", 8, 2);
    let c = files(&root.join("c"));
    let rgb = Path::new("train/000000/rgb/000000.png");
    assert_ne!(a[rgb], c[rgb], "another seed, another image");
}

#[test]
fn ground_truth_scores_ap_one_against_itself() {
    let root = common::tmpdir("synth-ap");
    let out = root.join("ds");
    let report = write(&small_config(21), &out, "test", 10, 2);
    let coco_path = out.join("test_coco.json");
    let gt = CocoGt::from_file(&coco_path).unwrap();
    assert_eq!(gt.images.len(), 10);
    assert_eq!(gt.annotations.len(), report.instances);
    let dets: Vec<CocoDetection> = gt
        .annotations
        .iter()
        .map(|a| CocoDetection {
            image_id: a.image_id,
            category_id: a.category_id,
            bbox: a.bbox,
            score: 1.0,
            scene_id: None,
        })
        .collect();
    let e = eval::evaluate(&gt, &dets, &EvalParams::default()).unwrap();
    assert_eq!(e.stats.ap, 1.0, "{:?}", e.stats);
    assert_eq!(e.stats.ap50, 1.0);
    // The COCO segmentation is the visible mask (column-major RLE).
    let coco = read_json(&coco_path);
    for a in coco["annotations"].as_array().unwrap().iter().take(12) {
        let im = &coco["images"][a["image_id"].as_u64().unwrap() as usize - 1];
        let (s, i) = (
            im["scene_id"].as_u64().unwrap(),
            im["im_id"].as_u64().unwrap(),
        );
        let k = coco["annotations"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|b| b["image_id"] == a["image_id"] && b["id"].as_u64() < a["id"].as_u64())
            .count();
        let mv = mask(&out.join(format!("test/{s:06}/mask_visib/{i:06}_{k:06}.png")));
        let runs = rle_runs(a["segmentation"]["counts"].as_str().unwrap());
        assert_eq!(runs.iter().sum::<i64>(), 320 * 240);
        let mut flat = Vec::with_capacity(320 * 240);
        for (j, r) in runs.iter().enumerate() {
            flat.extend(std::iter::repeat_n(j % 2 == 1, *r as usize));
        }
        for (x, y, p) in mv.enumerate_pixels() {
            assert_eq!(flat[(x * 240 + y) as usize], p[0] > 0, "RLE at ({x}, {y})");
        }
        assert_eq!(
            a["area"].as_u64(),
            Some(flat.iter().filter(|v| **v).count() as u64)
        );
    }
    // The same through the BOP reader's ground truth (targets file).
    let ds = BopDataset::open(&out, "test").unwrap();
    let images = candle_radet::bop::target_images(&ds.read_targets(None).unwrap());
    let bop_gt = ds
        .coco_gt(&images, &candle_radet::bop::GtOptions::default())
        .unwrap();
    assert_eq!(bop_gt.annotations.len(), report.instances);
    // And through `bop --eval-only`.
    let det_path = root.join("dets.json");
    std::fs::write(&det_path, serde_json::to_string(&dets).unwrap()).unwrap();
    let json_out = root.join("eval.json");
    let o = common::run_example(
        "bop",
        &[
            "--eval-only".as_ref(),
            "--gt".as_ref(),
            coco_path.as_os_str(),
            "--detections".as_ref(),
            det_path.as_os_str(),
            "--json".as_ref(),
            json_out.as_os_str(),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stats = read_json(&json_out);
    assert_eq!(stats["AP"].as_f64(), Some(1.0), "{stats}");
}

/// Decodes COCO's compressed RLE string into run lengths (pycocotools `rleFrString`).
fn rle_runs(s: &str) -> Vec<i64> {
    let b = s.as_bytes();
    let (mut p, mut out) = (0, Vec::<i64>::new());
    while p < b.len() {
        let (mut x, mut k, mut more) = (0i64, 0, true);
        while more {
            let c = b[p] as i64 - 48;
            x |= (c & 0x1f) << (5 * k);
            more = c & 0x20 != 0;
            p += 1;
            k += 1;
            if !more && c & 0x10 != 0 {
                x |= -1i64 << (5 * k);
            }
        }
        if out.len() > 2 {
            x += out[out.len() - 2];
        }
        out.push(x);
    }
    out
}

fn err_text<T: std::fmt::Debug>(r: candle_radet::Result<T>) -> (Error, String) {
    let e = r.expect_err("should fail");
    let s = e.to_string();
    (e, s)
}

#[test]
fn bad_inputs_are_refused_with_the_file_and_the_reason() {
    let root = common::tmpdir("synth-bad");
    let mk = |name: &str| {
        let d = root.join(name);
        std::fs::create_dir_all(&d).unwrap();
        d
    };
    // A template without alpha.
    let d = mk("rgb");
    image::RgbImage::from_pixel(20, 20, image::Rgb([9, 9, 9]))
        .save(d.join("flat.png"))
        .unwrap();
    let (e, s) = err_text(ObjectSet::load(&d));
    assert!(matches!(e, Error::SynthImage { .. }), "{e:?}");
    assert!(s.contains("flat.png") && s.contains("alpha"), "{s}");
    // An empty (zero-byte) template.
    let d = mk("empty");
    std::fs::write(d.join("zero.png"), b"").unwrap();
    let (_, s) = err_text(ObjectSet::load(&d));
    assert!(s.contains("zero.png"), "{s}");
    // A fully transparent one.
    let d = mk("clear");
    image::RgbaImage::new(10, 10)
        .save(d.join("clear.png"))
        .unwrap();
    let (_, s) = err_text(ObjectSet::load(&d));
    assert!(s.contains("clear.png") && s.contains("transparent"), "{s}");
    // objects.json naming a missing file.
    let d = mk("missing");
    std::fs::write(
        d.join("objects.json"),
        r#"[{"obj_id": 1, "name": "a", "file": "nowhere.png"}]"#,
    )
    .unwrap();
    let (e, s) = err_text(ObjectSet::load(&d));
    assert!(matches!(e, Error::SynthList { .. }), "{e:?}");
    assert!(
        s.contains("objects.json") && s.contains("nowhere.png"),
        "{s}"
    );
    // An unreadable background.
    let d = mk("badbg");
    std::fs::write(d.join("noise.png"), b"not a png at all").unwrap();
    let (e, s) = err_text(BackgroundSet::load(&d));
    assert!(matches!(e, Error::SynthImage { .. }), "{e:?}");
    assert!(s.contains("noise.png") && s.contains("decode"), "{s}");
    // An empty backgrounds folder.
    let (_, s) = err_text(BackgroundSet::load(mk("nobg")));
    assert!(s.contains("no background"), "{s}");

    // Options.
    let tiny = Config {
        width: 48,
        height: 48,
        ..Config::default()
    };
    let (e, s) = err_text(tiny.validate());
    assert!(
        matches!(e, Error::SynthConfig { option: "size", .. }),
        "{s}"
    );
    assert!(s.contains("too small"), "{s}");
    let bad_range = Config {
        objects_per_image: (6, 2),
        ..Config::default()
    };
    assert!(err_text(bad_range.validate())
        .1
        .contains("objects_per_image"));
    let bad_occ = Config {
        occluded: 1.5,
        ..Config::default()
    };
    assert!(err_text(bad_occ.validate()).1.contains("occluded"));
    let bad_cover = Config {
        occluded_range: (0.9, 0.4),
        ..Config::default()
    };
    assert!(err_text(bad_cover.validate()).1.contains("occluded_range"));

    // Zero images: an error and nothing written.
    let objects = ObjectSet::load(objects_dir()).unwrap();
    let out = root.join("ds");
    let mut spec = SplitSpec {
        out: out.clone(),
        split: "train".into(),
        images: 0,
        render: 0,
        overwrite: false,
        rgb_format: RgbFormat::Png,
    };
    let cfg = Config {
        background: BackgroundMode::ProceduralOnly,
        ..small_config(1)
    };
    let none = BackgroundSet::default();
    let (_, s) = err_text(synth::write_split(&cfg, &objects, &none, &spec, &|_| {}));
    assert!(s.contains("images"), "{s}");
    assert!(!out.join("train").exists());
    // Photo backgrounds asked for but none given.
    spec.images = 2;
    let mixed = small_config(1);
    let (_, s) = err_text(synth::write_split(&mixed, &objects, &none, &spec, &|_| {}));
    assert!(s.contains("background"), "{s}");
    // A stale partial split from an interrupted run is cleared; an existing
    // split is kept unless overwriting is asked for.
    std::fs::create_dir_all(out.join(".train.partial/000000")).unwrap();
    std::fs::write(out.join(".train.partial/junk"), b"x").unwrap();
    synth::write_split(&cfg, &objects, &none, &spec, &|_| {}).unwrap();
    assert!(!out.join(".train.partial").exists());
    let before = files(&out.join("train"));
    let (e, s) = err_text(synth::write_split(&cfg, &objects, &none, &spec, &|_| {}));
    assert!(
        matches!(e, Error::SynthOutput { .. }) && s.contains("exists"),
        "{s}"
    );
    assert_eq!(files(&out.join("train")), before);
    spec.overwrite = true;
    spec.images = 1;
    synth::write_split(&cfg, &objects, &none, &spec, &|_| {}).unwrap();
    assert_eq!(
        BopDataset::open(&out, "train")
            .unwrap()
            .all_images()
            .unwrap(),
        vec![(0, 0)]
    );
    assert!(!out.join("train/000000/rgb/000001.png").exists());
    // The command line says what is wrong.
    let o = common::run_example(
        "synth",
        &[
            "--objects".as_ref(),
            objects_dir().as_os_str(),
            "--background".as_ref(),
            "procedural".as_ref(),
            "--out".as_ref(),
            root.join("cli").as_os_str(),
            "--split".as_ref(),
            "train".as_ref(),
            "--images".as_ref(),
            "2".as_ref(),
            "--objects-per-image".as_ref(),
            "8..3".as_ref(),
        ],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--objects-per-image"), "{err}");
}

#[test]
fn jpeg_rgb_reads_back_and_is_deterministic() {
    let root = common::tmpdir("synth-jpeg");
    let objects = ObjectSet::load(objects_dir()).unwrap();
    let cfg = Config {
        background: BackgroundMode::ProceduralOnly,
        ..small_config(9)
    };
    let run = |dir: &str, threads: usize| {
        let spec = SplitSpec {
            out: root.join(dir),
            split: "val".into(),
            images: 4,
            render: 0,
            overwrite: false,
            rgb_format: RgbFormat::Jpeg(90),
        };
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                synth::write_split(&cfg, &objects, &BackgroundSet::default(), &spec, &|_| {})
            })
            .unwrap();
    };
    run("a", 1);
    run("b", 2);
    assert_eq!(files(&root.join("a")), files(&root.join("b")));
    let ds = BopDataset::open(root.join("a"), "val").unwrap();
    let p = ds.image_path(0, 3).unwrap();
    assert_eq!(p.extension().unwrap(), "jpg");
    assert_eq!(ds.load_image(0, 3).unwrap().width(), 320);
    let coco = read_json(&root.join("a/val_coco.json"));
    assert_eq!(coco["images"][0]["file_name"], "val/000000/rgb/000000.jpg");
}

#[test]
fn a_folder_of_pngs_without_a_list_gives_ids_in_file_name_order() {
    let d = common::tmpdir("synth-pngs");
    for (from, to) in [
        ("obj_000006.png", "b_coin.png"),
        ("obj_000001.png", "a_disc.png"),
    ] {
        std::fs::copy(objects_dir().join(from), d.join(to)).unwrap();
    }
    let set = ObjectSet::load(&d).unwrap();
    let got: Vec<(u32, &str)> = set
        .templates
        .iter()
        .map(|t| (t.obj_id, t.name.as_str()))
        .collect();
    assert_eq!(got, vec![(1, "a_disc"), (2, "b_coin")]);
    let listed = ObjectSet::load(objects_dir()).unwrap();
    let ids: Vec<u32> = listed.templates.iter().map(|t| t.obj_id).collect();
    assert_eq!(ids, vec![1, 2, 6]);
    assert_eq!(listed.templates[2].name, "gold_coin");
}
