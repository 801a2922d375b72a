//! Sharded BOP runs: the shard rule (a partition, stable, balanced), merge
//! refusing bad shard sets, and `bop --shard` + `bop --merge` giving exactly
//! the unsharded run's results and evaluation.

mod common;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use candle_radet::bop::shard::{
    self, image_set_digest, merge, shard_of, Shard, ShardManifest, ShardPart,
};
use candle_radet::bop::{self, BopDataset, BopResult, GtOptions};
use candle_radet::Error;
use image::{Rgb, RgbImage};
use serde_json::{json, Value};

#[test]
fn shard_rule_partitions_is_stable_and_balances() {
    // 20 scenes of 50 consecutive images, and 10 scenes of every 5th image
    // (BOP target subsets are often regular; `im_id mod N` would alias).
    let dense: Vec<(u32, u32)> = (1..=20)
        .flat_map(|s| (0..50).map(move |i| (s, i)))
        .collect();
    let strided: Vec<(u32, u32)> = (1..=10)
        .flat_map(|s| (0..100).map(move |i| (s, 5 * i)))
        .collect();
    for set in [&dense, &strided] {
        for n in [2u32, 3, 4, 5, 8, 10, 16] {
            let shards: Vec<Vec<(u32, u32)>> = (1..=n)
                .map(|i| Shard::new(i, n).unwrap().select(set))
                .collect();
            // A partition: every image in exactly one shard, order kept.
            let mut all: Vec<(u32, u32)> = shards.concat();
            assert_eq!(all.len(), set.len());
            all.sort_unstable();
            assert_eq!(&all, set);
            for (k, s) in shards.iter().enumerate() {
                assert!(s.windows(2).all(|w| w[0] < w[1]));
                assert!(s
                    .iter()
                    .all(|&(sc, im)| shard_of(sc, im, n) == k as u32 + 1));
            }
            // Balanced like a fair draw: within 4 standard deviations.
            let mean = set.len() as f64 / n as f64;
            let sd = (mean * (1.0 - 1.0 / n as f64)).sqrt();
            let (lo, hi) = (
                shards.iter().map(Vec::len).min().unwrap(),
                shards.iter().map(Vec::len).max().unwrap(),
            );
            assert!(
                (lo as f64) > mean - 4.0 * sd && (hi as f64) < mean + 4.0 * sd,
                "{n} shards of {}: sizes {lo}..{hi}, mean {mean}",
                set.len()
            );
        }
    }
    // Stable: an image's shard does not depend on the other images.
    let sub: Vec<(u32, u32)> = dense.iter().copied().step_by(3).collect();
    let mut more = sub.clone();
    more.extend((0..40).map(|i| (99, i)));
    for i in 1..=5 {
        let s = Shard::new(i, 5).unwrap();
        let full = s.select(&dense);
        let a = s.select(&sub);
        assert!(a.iter().all(|x| full.contains(x)));
        assert_eq!(a.len(), full.iter().filter(|x| sub.contains(x)).count());
        let b = s.select(&more);
        assert_eq!(&b[..a.len()], &a[..]);
    }
    // One shard is everything.
    assert_eq!(Shard::all().select(&dense), dense);
}

#[test]
fn shard_specs_parse_or_say_why_not() {
    let s: Shard = "3/8".parse().unwrap();
    assert_eq!((s.index(), s.count()), (3, 8));
    assert_eq!(" 1 / 1 ".trim().parse::<Shard>().unwrap(), Shard::all());
    for bad in ["0/3", "4/3", "1/0", "3", "a/b", "-1/3", "1/3/5", ""] {
        match bad.parse::<Shard>() {
            Err(e @ Error::ShardSpec { .. }) => assert!(e.to_string().contains(bad), "{e}"),
            other => panic!("{bad:?}: {other:?}"),
        }
    }
}

fn result(scene_id: u32, image_id: u32, score: f64) -> BopResult {
    BopResult {
        scene_id,
        image_id,
        category_id: 1,
        score,
        bbox: [1.0, 2.0, 3.0, 4.0],
        time: 0.5,
    }
}

/// Shards of `all` with one result per image (two for image 0s).
fn parts(all: &[(u32, u32)], n: u32, settings: Value) -> Vec<ShardPart> {
    (1..=n)
        .map(|i| {
            let m = ShardManifest::new(Shard::new(i, n).unwrap(), "test", all, settings.clone());
            let mut results = Vec::new();
            for &(s, im) in &m.images {
                results.push(result(s, im, 0.9));
                if im == 0 {
                    results.push(result(s, im, 0.4));
                }
            }
            ShardPart {
                path: PathBuf::from(format!("r{i}.json")),
                manifest: m,
                results,
            }
        })
        .collect()
}

fn merge_err(p: &[ShardPart]) -> String {
    match merge(p) {
        Err(e @ Error::Shard { .. }) => e.to_string(),
        other => panic!("expected a shard error, got {other:?}"),
    }
}

#[test]
fn merge_orders_like_one_run_and_refuses_bad_sets() {
    let all: Vec<(u32, u32)> = (1..=3).flat_map(|s| (0..15).map(move |i| (s, i))).collect();
    let settings = json!({"weights": "fnv1a64:0123:9", "test": {"score_thr": 0.05}});
    let p = parts(&all, 4, settings.clone());
    assert!(p.iter().all(|x| !x.manifest.images.is_empty()));
    // Any order of the files gives the unsharded order.
    let mut rev = p.clone();
    rev.reverse();
    let m = merge(&rev).unwrap();
    assert_eq!(m.images, all);
    let one = parts(&all, 1, settings.clone());
    assert_eq!(m.results, one[0].results);
    assert_eq!(m.num_shards, 4);

    assert!(merge_err(&p[..3]).contains("missing shard 4 of 4"));
    assert!(merge_err(&[p[0].clone(), p[2].clone()]).contains("missing shards 2, 4 of 4"));
    let twice = [p[0].clone(), p[1].clone(), p[1].clone(), p[2].clone()];
    let e = merge_err(&twice);
    assert!(e.contains("given twice") && e.contains("r2.json"), "{e}");
    // Shard 2 of another shard count.
    let mut q = p.clone();
    q[1] = parts(&all, 3, settings.clone())[1].clone();
    assert!(merge_err(&q).contains("different shard counts"));
    // Another image set (one image more).
    let mut bigger = all.clone();
    bigger.push((9, 0));
    let mut q = p.clone();
    q[2] = parts(&bigger, 4, settings.clone())[2].clone();
    assert!(merge_err(&q).contains("different run"));
    // Other weights.
    let mut q = p.clone();
    q[3] = parts(
        &all,
        4,
        json!({"weights": "fnv1a64:4567:9", "test": {"score_thr": 0.05}}),
    )[3]
    .clone();
    let e = merge_err(&q);
    assert!(
        e.contains("other settings") && e.contains("`weights`"),
        "{e}"
    );
    let mut q = p.clone();
    q[3].manifest.settings["test"]["score_thr"] = json!(0.3);
    assert!(merge_err(&q).contains("`test.score_thr` is 0.3 here, 0.05 there"));
    // A manifest claiming an image of another shard (overlap by hand).
    let mut q = p.clone();
    let stolen = q[0].manifest.images[0];
    q[1].manifest.images.push(stolen);
    let e = merge_err(&q);
    assert!(e.contains("shard rule") && e.contains("r2.json"), "{e}");
    // A result for an image the shard does not hold.
    let mut q = p.clone();
    let foreign = q[0].manifest.images[0];
    q[1].results.push(result(foreign.0, foreign.1, 0.1));
    assert!(merge_err(&q).contains("not one of this shard's images"));
    // A shard that lost an image from its list.
    let mut q = p.clone();
    let gone = q[2].manifest.images.remove(0);
    q[2].results.retain(|r| (r.scene_id, r.image_id) != gone);
    assert!(merge_err(&q).contains(&format!("hold {} images", all.len() - 1)));
    // A format this version does not know.
    let mut q = p.clone();
    q[0].manifest.format = "radet-bop-shard/99".into();
    assert!(merge_err(&q).contains("radet-bop-shard/99"));
    assert!(matches!(merge(&[]), Err(Error::InvalidArgument(_))));
    assert_eq!(image_set_digest(&all), image_set_digest(&rev_all(&all)));
    assert_ne!(image_set_digest(&all), image_set_digest(&bigger));
}

fn rev_all(v: &[(u32, u32)]) -> Vec<(u32, u32)> {
    v.iter().rev().copied().collect()
}

const W: u32 = 320;
const H: u32 = 240;

/// A small BOP test split: scene 1 images 0..7, scene 2 images 0..6, two or
/// three textured rectangles each (one mostly hidden behind another in some).
fn write_dataset(root: &Path) -> Vec<(u32, u32)> {
    let images: Vec<(u32, u32)> = (0..7)
        .map(|i| (1, i))
        .chain((0..6).map(|i| (2, i)))
        .collect();
    let mut targets = Vec::new();
    for scene in [1u32, 2] {
        let dir = root.join("test").join(format!("{scene:06}"));
        std::fs::create_dir_all(dir.join("rgb")).unwrap();
        let (mut gt, mut info) = (json!({}), json!({}));
        for &(_, im) in images.iter().filter(|x| x.0 == scene) {
            let k = scene * 10 + im;
            let objs = [
                (1 + k % 3, [10 + 7 * k, 20 + 3 * k, 90, 70], [200, 40, 40]),
                (1 + (k + 1) % 3, [150, 30 + 5 * k, 100, 120], [40, 160, 60]),
                (
                    1 + (k + 2) % 3,
                    [140 + k, 40 + 5 * k, 60 + k, 60],
                    [40, 60, 200],
                ),
            ];
            let n_obj = 2 + (k % 2) as usize;
            let mut owner = vec![usize::MAX; (W * H) as usize];
            let mut img = RgbImage::from_pixel(W, H, Rgb([90, 90, 90]));
            for (o, (_, [x, y, w, h], color)) in objs[..n_obj].iter().enumerate() {
                for yy in *y..(y + h).min(H) {
                    for xx in *x..(x + w).min(W) {
                        owner[(yy * W + xx) as usize] = o;
                        let t = ((xx / 8 + yy / 8) % 2) as u8 * 30;
                        img.put_pixel(xx, yy, Rgb(color.map(|c: u8| c.saturating_sub(t))));
                    }
                }
            }
            img.save(dir.join("rgb").join(format!("{im:06}.png")))
                .unwrap();
            let (mut gts, mut infos) = (Vec::new(), Vec::new());
            for (o, (obj_id, [x, y, w, h], _)) in objs[..n_obj].iter().enumerate() {
                let (mut x0, mut y0, mut x1, mut y1, mut n) = (W, H, 0, 0, 0u32);
                for yy in 0..H {
                    for xx in 0..W {
                        if owner[(yy * W + xx) as usize] == o {
                            (x0, y0, x1, y1) = (x0.min(xx), y0.min(yy), x1.max(xx), y1.max(yy));
                            n += 1;
                        }
                    }
                }
                let visib = if n > 0 {
                    json!([x0, y0, x1 - x0 + 1, y1 - y0 + 1])
                } else {
                    json!([-1, -1, -1, -1])
                };
                gts.push(
                    json!({"cam_R_m2c": [1,0,0,0,1,0,0,0,1], "cam_t_m2c": [0,0,500],
                                "obj_id": obj_id}),
                );
                infos.push(json!({"bbox_obj": [x, y, w, h], "bbox_visib": visib,
                                  "px_count_visib": n, "visib_fract": n as f64 / (w * h) as f64}));
                if n > 0 {
                    targets.push(json!({"im_id": im, "inst_count": 1, "obj_id": obj_id,
                                        "scene_id": scene}));
                }
            }
            gt[im.to_string()] = json!(gts);
            info[im.to_string()] = json!(infos);
        }
        std::fs::write(dir.join("scene_gt.json"), gt.to_string()).unwrap();
        std::fs::write(dir.join("scene_gt_info.json"), info.to_string()).unwrap();
    }
    std::fs::write(
        root.join("test_targets_bop19.json"),
        json!(targets).to_string(),
    )
    .unwrap();
    images
}

/// Sets each instance's `bbox_obj` to the box of the best unused detection
/// of its class in its image (kept when there is none).
fn boxes_onto_detections(root: &Path, results: &[BopResult]) {
    for scene in [1u32, 2] {
        let path = root.join(format!("test/{scene:06}/scene_gt_info.json"));
        let gt = read_json(&root.join(format!("test/{scene:06}/scene_gt.json")));
        let mut info = read_json(&path);
        for (im, insts) in info.as_object_mut().unwrap() {
            let im: u32 = im.parse().unwrap();
            let mut used = BTreeSet::new();
            for (j, inst) in insts.as_array_mut().unwrap().iter_mut().enumerate() {
                let obj = gt[im.to_string()][j]["obj_id"].as_u64().unwrap() as u32;
                let best = results.iter().enumerate().find(|(k, r)| {
                    (r.scene_id, r.image_id, r.category_id) == (scene, im, obj) && !used.contains(k)
                });
                if let Some((k, r)) = best {
                    used.insert(k);
                    inst["bbox_obj"] = json!(r.bbox);
                }
            }
        }
        std::fs::write(&path, info.to_string()).unwrap();
    }
}

fn bop(args: &[&str]) -> Output {
    Command::new(common::example_bin("bop"))
        .args(args)
        .output()
        .expect("run the bop example")
}

fn ok(args: &[&str]) -> Output {
    let o = bop(args);
    assert!(
        o.status.success(),
        "bop {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn fails(args: &[&str]) -> String {
    let o = bop(args);
    assert!(!o.status.success(), "bop {args:?} should fail");
    String::from_utf8_lossy(&o.stderr).to_string()
}

fn p(x: &Path) -> &str {
    x.to_str().unwrap()
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Everything but the wall time, which differs between any two runs.
fn without_time(r: &[BopResult]) -> Vec<(u32, u32, u32, u64, [u64; 4])> {
    r.iter()
        .map(|r| {
            (
                r.scene_id,
                r.image_id,
                r.category_id,
                r.score.to_bits(),
                r.bbox.map(f64::to_bits),
            )
        })
        .collect()
}

#[test]
fn sharded_runs_merge_to_the_unsharded_run() {
    let dir = common::tmpdir("shard-e2e");
    let root = dir.join("tudl");
    let images = write_dataset(&root);
    for i in 1..=3 {
        assert!(
            images.iter().any(|&(s, im)| shard_of(s, im, 3) == i),
            "shard {i} of 3 is empty"
        );
    }
    let weights = dir.join("tiny.safetensors");
    radet_convert::convert(
        &common::fixtures().join("radet-tiny/checkpoint.pth"),
        &weights,
        &radet_convert::ConvertOptions {
            dataset: Some("tudl".into()),
            ..Default::default()
        },
    )
    .unwrap();
    let run = |out: &Path, extra: &[&str]| {
        let mut a = vec![
            "--weights",
            p(&weights),
            "--dataset-dir",
            p(&root),
            "--out",
            p(out),
            "--fusion",
            "vote",
        ];
        a.extend_from_slice(extra);
        ok(&a)
    };
    // Random weights score 0 against the drawn boxes; so that the
    // evaluation has numbers to compare, move each ground-truth box onto a
    // detection of its class from a first run.
    let probe = dir.join("probe.json");
    run(&probe, &[]);
    boxes_onto_detections(&root, &bop::read_results(&probe).unwrap());
    let full = dir.join("full.json");
    run(&full, &["--eval"]);
    assert_eq!(
        without_time(&bop::read_results(&probe).unwrap()),
        without_time(&bop::read_results(&full).unwrap()),
        "detection is deterministic"
    );
    let shard_out: Vec<PathBuf> = (1..=3).map(|i| dir.join(format!("part{i}.json"))).collect();
    for (i, out) in shard_out.iter().enumerate() {
        run(out, &["--shard", &format!("{}/3", i + 1)]);
        let m: ShardManifest =
            serde_json::from_value(read_json(&shard::manifest_path(out))).unwrap();
        assert_eq!(
            (m.shard, m.num_shards, m.total_images),
            (i as u32 + 1, 3, 13)
        );
        assert_eq!(
            m.images,
            Shard::new(i as u32 + 1, 3).unwrap().select(&images)
        );
    }
    let merged = dir.join("merged.json");
    let mut margs = vec!["--merge"];
    margs.extend(shard_out.iter().rev().map(|x| p(x)));
    margs.extend(["--out", p(&merged), "--eval", "--dataset-dir", p(&root)]);
    ok(&margs);

    let (a, b) = (
        bop::read_results(&full).unwrap(),
        bop::read_results(&merged).unwrap(),
    );
    assert!(
        a.len() > 13,
        "the tiny weights give detections: {}",
        a.len()
    );
    assert_eq!(without_time(&a), without_time(&b), "merged != unsharded");
    let seen: BTreeSet<(u32, u32)> = b.iter().map(|r| (r.scene_id, r.image_id)).collect();
    assert_eq!(seen.len(), 13);
    assert!(b.iter().all(|r| r.time > 0.0));
    // The evaluation, every number and the per-class table, is the same.
    let (ea, eb) = (
        read_json(&dir.join("full_eval.json")),
        read_json(&dir.join("merged_eval.json")),
    );
    assert_eq!(ea, eb);
    assert_eq!(ea["num_images"], json!(13));
    let ap = ea["AP"].as_f64().unwrap();
    assert!(ap > 0.05 && ap < 1.0, "AP {ap}");

    // The same against a COCO ground-truth file.
    let ds = BopDataset::open(&root, "test").unwrap();
    let preset = candle_radet::presets::preset("tudl").unwrap();
    let gt = ds
        .coco_gt(
            &images,
            &GtOptions {
                categories: preset
                    .category_ids
                    .into_iter()
                    .zip(preset.classes)
                    .collect(),
                ..Default::default()
            },
        )
        .unwrap();
    let gt_path = dir.join("coco_gt.json");
    std::fs::write(&gt_path, serde_json::to_string(&gt).unwrap()).unwrap();
    let merged_gt = dir.join("merged_gt.json");
    let mut gargs = vec!["--merge"];
    gargs.extend(shard_out.iter().map(|x| p(x)));
    gargs.extend([
        "--out",
        p(&merged_gt),
        "--eval",
        "--gt",
        p(&gt_path),
        "--honor-ignore",
    ]);
    ok(&gargs);
    let eg = read_json(&dir.join("merged_gt_eval.json"));
    for name in candle_radet::eval::STAT_NAMES {
        assert_eq!(eg[name], ea[name], "{name}");
    }

    // Refused: a missing shard, a repeated one, one of another run.
    let e = fails(&[
        "--merge",
        p(&shard_out[0]),
        p(&shard_out[2]),
        "--out",
        p(&merged),
    ]);
    assert!(e.contains("missing shard 2 of 3"), "{e}");
    let e = fails(&[
        "--merge",
        p(&shard_out[0]),
        p(&shard_out[1]),
        p(&shard_out[1]),
        p(&shard_out[2]),
        "--out",
        p(&merged),
    ]);
    assert!(e.contains("given twice"), "{e}");
    let e = fails(&["--merge", p(&full), "--out", p(&merged)]);
    assert!(e.contains("no shard manifest"), "{e}");
    let other = dir.join("part2_nms.json");
    ok(&[
        "--weights",
        p(&weights),
        "--dataset-dir",
        p(&root),
        "--out",
        p(&other),
        "--fusion",
        "nms",
        "--shard",
        "2/3",
    ]);
    let e = fails(&[
        "--merge",
        p(&shard_out[0]),
        p(&other),
        p(&shard_out[2]),
        "--out",
        p(&merged),
    ]);
    assert!(
        e.contains("other settings") && e.contains("test.fusion.method"),
        "{e}"
    );
    let mut sargs = vec!["--merge"];
    sargs.extend(shard_out.iter().map(|x| p(x)));
    sargs.extend(["--out", p(&merged), "--split", "val"]);
    let e = fails(&sargs);
    assert!(
        e.contains("--split val but the shards ran on split test"),
        "{e}"
    );
    let e = fails(&[
        "--weights",
        p(&weights),
        "--dataset-dir",
        p(&root),
        "--out",
        p(&other),
        "--shard",
        "4/3",
    ]);
    assert!(e.contains("4/3"), "{e}");
}

#[test]
fn bop_refuses_images_over_max_pixels() {
    let dir = common::tmpdir("shard-max-pixels");
    let root = dir.join("tudl");
    write_dataset(&root);
    let weights = dir.join("tiny.safetensors");
    radet_convert::convert(
        &common::fixtures().join("radet-tiny/checkpoint.pth"),
        &weights,
        &radet_convert::ConvertOptions {
            dataset: Some("tudl".into()),
            ..Default::default()
        },
    )
    .unwrap();
    let out = dir.join("r.json");
    let limit = (W * H - 1).to_string();
    let e = fails(&[
        "--weights",
        p(&weights),
        "--dataset-dir",
        p(&root),
        "--out",
        p(&out),
        "--max-pixels",
        &limit,
    ]);
    assert!(
        e.contains("000000.png") && e.contains("320x240") && e.contains(&limit),
        "{e}"
    );
}
