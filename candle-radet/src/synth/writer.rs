//! A split on disk: the BOP layout, COCO annotations, targets, renders.
//!
//! ```text
//! DATASET/objects.json                          the classes (kept across splits)
//! DATASET/SPLIT/{scene:06}/rgb/{im:06}.png       (or .jpg, see RgbFormat)
//! DATASET/SPLIT/{scene:06}/mask/{im:06}_{gt:06}.png        in-image silhouette
//! DATASET/SPLIT/{scene:06}/mask_visib/{im:06}_{gt:06}.png  its visible part
//! DATASET/SPLIT/{scene:06}/scene_gt.json         obj_id, placeholder pose
//! DATASET/SPLIT/{scene:06}/scene_gt_info.json    boxes, pixel counts, visib_fract
//! DATASET/SPLIT/{scene:06}/scene_camera.json     nominal intrinsics
//! DATASET/SPLIT_coco.json                        COCO detection GT (+ RLE masks)
//! DATASET/SPLIT_targets_bop19.json               instances with visib_fract ≥ 0.1
//! DATASET/test_targets_bop19.json                the same, for the split `test`
//!                                                (BOP's name for the test targets)
//! DATASET/render/SPLIT_{scene:06}_{im:06}.png    pictures of the first K images
//! ```
//!
//! Nothing half-written: the split is generated into `DATASET/.SPLIT.partial`
//! and renamed to `DATASET/SPLIT` when complete, then the JSON files beside it
//! are written to temporary names and renamed. An interrupted run leaves only
//! the hidden `.partial` folder, which the next run removes and starts over;
//! an existing split is replaced only when [`SplitSpec::overwrite`] is set.
//!
//! The pose in `scene_gt.json` is a placeholder (identity rotation,
//! `t = [0, 0, 1000]` mm): a pasted picture has no 3-D pose. The camera is
//! nominal (`fx = fy = width`, principal point at the image centre).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, GrayImage, ImageEncoder};
use rayon::prelude::*;
use serde::Serialize;
use serde_json::json;

use super::compose::{compose, Instance};
use super::objects::{ObjectEntry, ObjectSet};
use super::render::render;
use super::rng::Rng;
use super::{BackgroundSet, Config};
use crate::bop::{Camera, Target};
use crate::{Error, Result};

/// Where and how much to write.
#[derive(Clone, Debug)]
pub struct SplitSpec {
    /// The dataset folder (created if missing).
    pub out: PathBuf,
    /// Split name, e.g. `train` or `test` (a plain folder name).
    pub split: String,
    /// Number of images.
    pub images: usize,
    /// Pictures of the first this many images to `DATASET/render/`.
    pub render: usize,
    /// Replace an existing split of the same name.
    pub overwrite: bool,
    /// Encoding of `rgb/` (masks are always PNG).
    pub rgb_format: RgbFormat,
}

/// How `rgb/` images are stored. PNG is exact but large (≈ 540 KB at
/// 640x480 with the default noise); JPEG (as BOP's PBR training images)
/// at quality 95 is about a third of that (≈ 180 KB; image noise costs most
/// of it). Both encoders are deterministic.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum RgbFormat {
    #[default]
    Png,
    /// JPEG at this quality (1..=100).
    Jpeg(u8),
}

impl RgbFormat {
    fn ext(self) -> &'static str {
        match self {
            RgbFormat::Png => "png",
            RgbFormat::Jpeg(_) => "jpg",
        }
    }

    fn encode(self, img: &image::RgbImage) -> Vec<u8> {
        match self {
            RgbFormat::Png => png_bytes(
                img.as_raw(),
                img.width(),
                img.height(),
                ExtendedColorType::Rgb8,
            ),
            RgbFormat::Jpeg(q) => {
                let mut buf = Vec::new();
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, q.clamp(1, 100))
                    .write_image(
                        img.as_raw(),
                        img.width(),
                        img.height(),
                        ExtendedColorType::Rgb8,
                    )
                    .expect("in-memory JPEG encoding of a well-formed buffer");
                buf
            }
        }
    }
}

/// What a run made.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SplitReport {
    pub split_dir: PathBuf,
    pub images: usize,
    pub instances: usize,
    /// Instances left out because they could not be placed as asked.
    pub dropped: usize,
    pub distractors: usize,
    /// Instances below the top one of their image, and how many of them
    /// were asked to be occluded / came out covered ≥ `occluded_range.0`.
    pub below_top: usize,
    pub asked_occluded: usize,
    pub came_out_occluded: usize,
    /// Covered share of the in-image silhouette of the instances below the
    /// top one, in tenths (`[0, 0.1)`, …, `[0.9, 1]`).
    pub covered_hist: [usize; 10],
    /// Instances with `visib_fract ≥ 0.1` (the targets).
    pub targets: usize,
}

fn out_err(path: &Path, reason: impl Into<String>) -> Error {
    Error::SynthOutput {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Deterministic PNG bytes (fast deflate, adaptive filter).
fn png_bytes(raw: &[u8], w: u32, h: u32, color: ExtendedColorType) -> Vec<u8> {
    let mut buf = Vec::with_capacity(raw.len() / 4 + 1024);
    PngEncoder::new_with_quality(&mut buf, CompressionType::Fast, FilterType::Adaptive)
        .write_image(raw, w, h, color)
        .expect("in-memory PNG encoding of a well-formed buffer");
    buf
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    f.write_all(bytes).map_err(|e| Error::io(path, e))
}

fn mkdir(path: &Path) -> Result<()> {
    std::fs::create_dir_all(path).map_err(|e| Error::io(path, e))
}

/// Writes `value` as JSON to `path` via a temporary file and a rename.
fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| out_err(path, format!("cannot serialise: {e}")))?;
    let tmp = path.with_extension("json.partial");
    write_file(&tmp, text.as_bytes())?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// COCO's compressed RLE (`pycocotools` `rleToString`) of a binary mask,
/// runs in column-major order starting with background.
///
/// ```
/// use candle_radet::synth::writer::rle_string;
/// let mut m = image::GrayImage::new(3, 2);
/// m.put_pixel(1, 0, image::Luma([255]));
/// m.put_pixel(1, 1, image::Luma([255]));
/// // Column-major runs: 2 background, 2 object, 2 background.
/// assert_eq!(rle_string(&m), "222");
/// ```
pub fn rle_string(mask: &GrayImage) -> String {
    let (w, h) = (mask.width(), mask.height());
    let mut counts: Vec<i64> = Vec::new();
    let (mut cur, mut run) = (false, 0i64);
    for x in 0..w {
        for y in 0..h {
            let v = mask.get_pixel(x, y)[0] > 0;
            if v != cur {
                counts.push(run);
                run = 0;
                cur = v;
            }
            run += 1;
        }
    }
    counts.push(run);
    let mut s = String::new();
    for i in 0..counts.len() {
        let mut x = counts[i];
        if i > 2 {
            x -= counts[i - 2];
        }
        loop {
            let mut c = (x & 0x1f) as u8;
            x >>= 5;
            let more = if c & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                c |= 0x20;
            }
            s.push((c + 48) as char);
            if !more {
                break;
            }
        }
    }
    s
}

#[derive(Serialize)]
struct GtEntry {
    #[serde(rename = "cam_R_m2c")]
    cam_r: [f64; 9],
    #[serde(rename = "cam_t_m2c")]
    cam_t: [f64; 3],
    obj_id: u32,
}

#[derive(Serialize)]
struct InfoEntry {
    bbox_obj: [i64; 4],
    bbox_visib: [i64; 4],
    px_count_all: u64,
    px_count_valid: u64,
    px_count_visib: u64,
    visib_fract: f64,
}

/// What a worker hands back for one image.
struct ImageRecord {
    instances: Vec<Instance>,
    rle: Vec<String>,
    dropped: usize,
    distractors: usize,
}

/// Split names are plain folder names that do not collide with our own files.
fn check_split(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && !name.starts_with('.')
        && name != "render"
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if !ok {
        return Err(Error::SynthConfig {
            option: "split",
            reason: format!("`{name}`: use letters, digits, `_` or `-` (not `render`)"),
        });
    }
    Ok(())
}

fn entries_match(a: &[ObjectEntry], b: &[ObjectEntry]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| x.obj_id == y.obj_id && x.name == y.name)
}

/// Generates and writes one split (see the module docs), in parallel on
/// the current rayon pool; `progress` is called with the number of images
/// done. The bytes written depend on `cfg` and the inputs only, not on the
/// number of threads.
pub fn write_split(
    cfg: &Config,
    objects: &ObjectSet,
    bgs: &BackgroundSet,
    spec: &SplitSpec,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<SplitReport> {
    cfg.validate()?;
    check_split(&spec.split)?;
    if spec.images == 0 {
        return Err(Error::SynthConfig {
            option: "images",
            reason: "0 images: nothing to generate".into(),
        });
    }
    if matches!(cfg.background, super::BackgroundMode::Mixed { procedural } if procedural < 1.0)
        && bgs.photos.is_empty()
    {
        return Err(Error::SynthConfig {
            option: "backgrounds",
            reason: "no background photos: give some, or use procedural backgrounds only".into(),
        });
    }
    let root = &spec.out;
    mkdir(root)?;
    let objects_json = root.join("objects.json");
    let entries = objects.entries();
    if objects_json.is_file() {
        let text =
            std::fs::read_to_string(&objects_json).map_err(|e| Error::io(&objects_json, e))?;
        let old: Vec<ObjectEntry> = serde_json::from_str(&text).map_err(|e| {
            out_err(
                &objects_json,
                format!("exists but is not an object list: {e}"),
            )
        })?;
        if !entries_match(&old, &entries) {
            return Err(out_err(
                &objects_json,
                "the dataset already holds other classes (obj_id/name differ): use another output folder",
            ));
        }
    }
    let final_dir = root.join(&spec.split);
    if final_dir.exists() && !spec.overwrite {
        return Err(out_err(
            &final_dir,
            "split exists: remove it or ask to overwrite",
        ));
    }
    let tmp = root.join(format!(".{}.partial", spec.split));
    let tmp_render = root.join(format!(".{}.render.partial", spec.split));
    for d in [&tmp, &tmp_render] {
        if d.exists() {
            std::fs::remove_dir_all(d).map_err(|e| Error::io(d, e))?;
        }
    }
    mkdir(&tmp)?;
    let result = generate(cfg, objects, bgs, spec, &tmp, &tmp_render, progress);
    let report = match result {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            let _ = std::fs::remove_dir_all(&tmp_render);
            return Err(e);
        }
    };
    let (records, mut report) = report;

    // Side files first under temporary names, then the split, then renames.
    let ips = cfg.images_per_scene as usize;
    let coco = coco_json(cfg, objects, spec, &records);
    let targets = targets(&records, ips);
    report.targets = targets.iter().map(|t| t.inst_count as usize).sum();
    if final_dir.exists() {
        let old = root.join(format!(".{}.old", spec.split));
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
        }
        std::fs::rename(&final_dir, &old).map_err(|e| Error::io(&final_dir, e))?;
        std::fs::rename(&tmp, &final_dir).map_err(|e| Error::io(&final_dir, e))?;
        std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
    } else {
        std::fs::rename(&tmp, &final_dir).map_err(|e| Error::io(&final_dir, e))?;
    }
    write_json_atomic(&root.join(format!("{}_coco.json", spec.split)), &coco)?;
    write_json_atomic(
        &root.join(format!("{}_targets_bop19.json", spec.split)),
        &targets,
    )?;
    if spec.split == "test" {
        write_json_atomic(&root.join("test_targets_bop19.json"), &targets)?;
    }
    if !objects_json.is_file() {
        write_json_atomic(&objects_json, &entries)?;
    }
    if tmp_render.is_dir() {
        let render_dir = root.join("render");
        mkdir(&render_dir)?;
        let rd = std::fs::read_dir(&tmp_render).map_err(|e| Error::io(&tmp_render, e))?;
        for e in rd {
            let p = e.map_err(|e| Error::io(&tmp_render, e))?.path();
            let to = render_dir.join(p.file_name().expect("a file"));
            std::fs::rename(&p, &to).map_err(|e| Error::io(&to, e))?;
        }
        std::fs::remove_dir_all(&tmp_render).map_err(|e| Error::io(&tmp_render, e))?;
    }
    report.split_dir = final_dir;
    Ok(report)
}

type Generated = (Vec<ImageRecord>, SplitReport);

fn generate(
    cfg: &Config,
    objects: &ObjectSet,
    bgs: &BackgroundSet,
    spec: &SplitSpec,
    tmp: &Path,
    tmp_render: &Path,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Generated> {
    let ips = cfg.images_per_scene as usize;
    let (w, h) = (cfg.width, cfg.height);
    let n_scenes = spec.images.div_ceil(ips);
    for s in 0..n_scenes {
        let d = tmp.join(format!("{s:06}"));
        for sub in ["rgb", "mask", "mask_visib"] {
            mkdir(&d.join(sub))?;
        }
    }
    if spec.render > 0 {
        mkdir(tmp_render)?;
    }
    let done = AtomicUsize::new(0);
    let records = (0..spec.images)
        .into_par_iter()
        .map(|g| -> Result<ImageRecord> {
            let (scene_id, im_id) = (g / ips, g % ips);
            let scene = compose(&mut Rng::for_item(cfg.seed, g as u64), cfg, objects, bgs);
            let dir = tmp.join(format!("{scene_id:06}"));
            write_file(
                &dir.join("rgb")
                    .join(format!("{im_id:06}.{}", spec.rgb_format.ext())),
                &spec.rgb_format.encode(&scene.rgb),
            )?;
            let mut rle = Vec::with_capacity(scene.instances.len());
            for (k, (m, mv)) in scene.masks.iter().zip(&scene.masks_visib).enumerate() {
                let name = format!("{im_id:06}_{k:06}.png");
                write_file(
                    &dir.join("mask").join(&name),
                    &png_bytes(m.as_raw(), w, h, ExtendedColorType::L8),
                )?;
                write_file(
                    &dir.join("mask_visib").join(&name),
                    &png_bytes(mv.as_raw(), w, h, ExtendedColorType::L8),
                )?;
                rle.push(rle_string(mv));
            }
            if g < spec.render {
                let pic = render(&scene, objects);
                let p = tmp_render.join(format!("{}_{scene_id:06}_{im_id:06}.png", spec.split));
                write_file(
                    &p,
                    &png_bytes(
                        pic.as_raw(),
                        pic.width(),
                        pic.height(),
                        ExtendedColorType::Rgb8,
                    ),
                )?;
            }
            progress(done.fetch_add(1, Ordering::Relaxed) + 1);
            Ok(ImageRecord {
                instances: scene.instances,
                rle,
                dropped: scene.dropped,
                distractors: scene.distractors,
            })
        })
        .collect::<Result<Vec<_>>>()?;

    let mut report = SplitReport {
        images: spec.images,
        ..Default::default()
    };
    let (fx, cx, cy) = (f64::from(w), f64::from(w) / 2.0, f64::from(h) / 2.0);
    let camera = Camera {
        cam_k: [fx, 0.0, cx, 0.0, fx, cy, 0.0, 0.0, 1.0],
        depth_scale: Some(1.0),
    };
    for (s, chunk) in records.chunks(ips).enumerate() {
        let mut gt = BTreeMap::new();
        let mut info = BTreeMap::new();
        let mut cams = BTreeMap::new();
        for (im, r) in chunk.iter().enumerate() {
            gt.insert(
                im,
                r.instances
                    .iter()
                    .map(|i| GtEntry {
                        cam_r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                        cam_t: [0.0, 0.0, 1000.0],
                        obj_id: i.obj_id,
                    })
                    .collect::<Vec<_>>(),
            );
            info.insert(
                im,
                r.instances
                    .iter()
                    .map(|i| InfoEntry {
                        bbox_obj: i.bbox_obj,
                        bbox_visib: i.bbox_visib,
                        px_count_all: i.px_count_all,
                        px_count_valid: i.px_count_valid,
                        px_count_visib: i.px_count_visib,
                        visib_fract: i.visib_fract,
                    })
                    .collect::<Vec<_>>(),
            );
            cams.insert(im, camera.clone());
        }
        let d = tmp.join(format!("{s:06}"));
        write_json_atomic(&d.join("scene_gt.json"), &gt)?;
        write_json_atomic(&d.join("scene_gt_info.json"), &info)?;
        write_json_atomic(&d.join("scene_camera.json"), &cams)?;
    }
    let lo = cfg.occluded_range.0;
    for r in &records {
        report.instances += r.instances.len();
        report.dropped += r.dropped;
        report.distractors += r.distractors;
        for inst in r.instances.iter().skip(1) {
            report.below_top += 1;
            report.asked_occluded += (inst.cover == super::Cover::Occluded) as usize;
            let c = inst.covered();
            report.came_out_occluded += (c >= lo) as usize;
            report.covered_hist[((c * 10.0) as usize).min(9)] += 1;
        }
    }
    Ok((records, report))
}

fn coco_json(
    cfg: &Config,
    objects: &ObjectSet,
    spec: &SplitSpec,
    records: &[ImageRecord],
) -> serde_json::Value {
    let ips = cfg.images_per_scene as usize;
    let mut images = Vec::with_capacity(records.len());
    let mut anns = Vec::new();
    for (g, r) in records.iter().enumerate() {
        let (s, im) = (g / ips, g % ips);
        images.push(json!({
            "id": g + 1,
            "file_name": format!("{}/{s:06}/rgb/{im:06}.{}", spec.split, spec.rgb_format.ext()),
            "width": cfg.width,
            "height": cfg.height,
            "scene_id": s,
            "im_id": im,
        }));
        for (k, inst) in r.instances.iter().enumerate() {
            anns.push(json!({
                "id": anns.len() + 1,
                "image_id": g + 1,
                "category_id": inst.obj_id,
                "bbox": inst.bbox_obj,
                "bbox_visib": inst.bbox_visib,
                "area": inst.px_count_visib,
                "iscrowd": 0,
                "ignore": inst.visib_fract < 0.1,
                "visib_fract": inst.visib_fract,
                "segmentation": {"counts": r.rle[k], "size": [cfg.height, cfg.width]},
            }));
        }
    }
    let cats: Vec<_> = objects
        .templates
        .iter()
        .map(|t| json!({"id": t.obj_id, "name": t.name, "supercategory": "object"}))
        .collect();
    json!({
        "info": {"description": format!("candle-radet synthetic split `{}`", spec.split), "seed": cfg.seed},
        "images": images,
        "annotations": anns,
        "categories": cats,
    })
}

/// BOP'19 targets: per image and object, the instances with `visib_fract ≥ 0.1`.
fn targets(records: &[ImageRecord], ips: usize) -> Vec<Target> {
    let mut out = Vec::new();
    for (g, r) in records.iter().enumerate() {
        let mut per: BTreeMap<u32, u32> = BTreeMap::new();
        for i in &r.instances {
            if i.visib_fract >= 0.1 {
                *per.entry(i.obj_id).or_default() += 1;
            }
        }
        for (obj_id, n) in per {
            out.push(Target {
                scene_id: (g / ips) as u32,
                im_id: (g % ips) as u32,
                obj_id,
                inst_count: n,
            });
        }
    }
    out
}
