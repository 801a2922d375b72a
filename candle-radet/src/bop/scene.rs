//! The BOP folder layout, lazily.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::eval::{Category, CocoGt, GtAnnotation, GtImage};
use crate::{Error, Result};

/// Image folders tried in order, and file extensions.
const IMAGE_DIRS: [&str; 2] = ["rgb", "gray"];
const IMAGE_EXTS: [&str; 6] = ["png", "jpg", "jpeg", "tif", "tiff", "bmp"];

/// One ground-truth instance of an image: `scene_gt.json` merged with
/// `scene_gt_info.json` (same index = instance id, as in `mask_visib`).
#[derive(Clone, Debug, PartialEq)]
pub struct GtInstance {
    pub obj_id: u32,
    /// Amodal box `[x, y, w, h]` (the whole projected object).
    pub bbox_obj: Option<[f64; 4]>,
    /// Box of the visible part, `[-1, -1, -1, -1]` in BOP when invisible.
    pub bbox_visib: Option<[f64; 4]>,
    pub visib_fract: Option<f64>,
    pub px_count_visib: Option<f64>,
    pub cam_r_m2c: Option<[f64; 9]>,
    pub cam_t_m2c: Option<[f64; 3]>,
}

/// `scene_camera.json` entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    #[serde(rename = "cam_K")]
    pub cam_k: [f64; 9],
    #[serde(default)]
    pub depth_scale: Option<f64>,
}

/// One scene's annotations (images are not loaded).
#[derive(Clone, Debug)]
pub struct BopScene {
    pub scene_id: u32,
    pub dir: PathBuf,
    /// Per image id, the instances in `scene_gt.json` order.
    pub gt: BTreeMap<u32, Vec<GtInstance>>,
    /// Per image id, when `scene_camera.json` exists.
    pub camera: Option<BTreeMap<u32, Camera>>,
}

/// One entry of `test_targets_bop19.json`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Target {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub inst_count: u32,
}

/// Which ground-truth box to evaluate against.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum GtBox {
    /// `bbox_obj`, the whole object (the BOP toolkit's default, "amodal").
    #[default]
    Amodal,
    /// `bbox_visib`, the visible part ("modal").
    Visible,
}

impl std::str::FromStr for GtBox {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "amodal" | "obj" => Ok(GtBox::Amodal),
            "visib" | "visible" | "modal" => Ok(GtBox::Visible),
            o => Err(Error::InvalidArgument(format!(
                "unknown ground-truth box `{o}` (expected amodal or visib)"
            ))),
        }
    }
}

/// How [`BopDataset::coco_gt`] builds the evaluation ground truth.
#[derive(Clone, Debug)]
pub struct GtOptions {
    pub gt_box: GtBox,
    /// Instances less visible than this are flagged `ignore` (BOP toolkit: 0.1).
    pub min_visib_fract: f64,
    /// `(BOP object id, name)` of the evaluated categories.
    pub categories: Vec<(u32, String)>,
}

impl Default for GtOptions {
    fn default() -> Self {
        Self {
            gt_box: GtBox::Amodal,
            min_visib_fract: 0.1,
            categories: Vec::new(),
        }
    }
}

/// A BOP dataset split on disk.
///
/// ```no_run
/// use candle_radet::bop::{BopDataset, GtOptions};
/// let ds = BopDataset::open("data/lmo", "test")?;
/// let targets = ds.read_targets(None)?; // test_targets_bop19.json here
/// let images = candle_radet::bop::target_images(&targets);
/// let scene = ds.load_scene(images[0].0)?;
/// let img = ds.load_image(images[0].0, images[0].1)?;
/// let gt = ds.coco_gt(&images, &GtOptions::default())?;
/// # Ok::<(), candle_radet::Error>(())
/// ```
#[derive(Clone, Debug)]
pub struct BopDataset {
    root: PathBuf,
    split_dir: PathBuf,
    scenes: Vec<u32>,
}

fn bop_err(path: &Path, msg: impl Into<String>) -> Error {
    Error::Bop {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|source| Error::EvalJson {
        path: path.to_path_buf(),
        source,
    })
}

fn parse_key(path: &Path, k: &str) -> Result<u32> {
    k.trim()
        .parse()
        .map_err(|_| bop_err(path, format!("key `{k}` is not an image id")))
}

#[derive(Deserialize)]
struct RawGt {
    obj_id: u32,
    #[serde(default, rename = "cam_R_m2c")]
    cam_r_m2c: Option<[f64; 9]>,
    #[serde(default, rename = "cam_t_m2c")]
    cam_t_m2c: Option<[f64; 3]>,
}

#[derive(Deserialize)]
struct RawInfo {
    #[serde(default)]
    bbox_obj: Option<[f64; 4]>,
    #[serde(default)]
    bbox_visib: Option<[f64; 4]>,
    #[serde(default)]
    visib_fract: Option<f64>,
    #[serde(default)]
    px_count_visib: Option<f64>,
}

impl BopDataset {
    /// Opens `<root>/<split>` and lists its scene folders (all-digit names).
    pub fn open(root: impl AsRef<Path>, split: &str) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let split_dir = root.join(split);
        let rd = std::fs::read_dir(&split_dir).map_err(|e| Error::io(&split_dir, e))?;
        let mut scenes = Vec::new();
        for entry in rd {
            let entry = entry.map_err(|e| Error::io(&split_dir, e))?;
            let name = entry.file_name().to_string_lossy().to_string();
            if entry.path().is_dir() && !name.is_empty() && name.bytes().all(|b| b.is_ascii_digit())
            {
                if let Ok(id) = name.parse() {
                    scenes.push(id);
                }
            }
        }
        scenes.sort_unstable();
        if scenes.is_empty() {
            return Err(bop_err(&split_dir, "no scene folders (000000, 000001, …)"));
        }
        Ok(Self {
            root,
            split_dir,
            scenes,
        })
    }

    /// The dataset folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Sorted scene ids of the split.
    pub fn scene_ids(&self) -> &[u32] {
        &self.scenes
    }

    /// `<split>/<scene:06>`.
    pub fn scene_dir(&self, scene_id: u32) -> PathBuf {
        self.split_dir.join(format!("{scene_id:06}"))
    }

    /// Reads one scene's `scene_gt.json`, `scene_gt_info.json` (both
    /// required, same instance counts) and `scene_camera.json` (optional).
    pub fn load_scene(&self, scene_id: u32) -> Result<BopScene> {
        let dir = self.scene_dir(scene_id);
        if !dir.is_dir() {
            return Err(bop_err(&dir, format!("scene {scene_id} does not exist")));
        }
        let gt_path = dir.join("scene_gt.json");
        let info_path = dir.join("scene_gt_info.json");
        let raw_gt: BTreeMap<String, Vec<RawGt>> = read_json(&gt_path)?;
        let raw_info: BTreeMap<String, Vec<RawInfo>> = read_json(&info_path)?;
        let mut info: BTreeMap<u32, Vec<RawInfo>> = BTreeMap::new();
        for (k, v) in raw_info {
            info.insert(parse_key(&info_path, &k)?, v);
        }
        let mut gt = BTreeMap::new();
        for (k, insts) in raw_gt {
            let im = parse_key(&gt_path, &k)?;
            let infos = info.remove(&im).ok_or_else(|| {
                bop_err(
                    &info_path,
                    format!("image {im} of scene_gt.json is missing"),
                )
            })?;
            if infos.len() != insts.len() {
                return Err(bop_err(
                    &info_path,
                    format!(
                        "image {im}: {} entries but scene_gt.json has {} instances",
                        infos.len(),
                        insts.len()
                    ),
                ));
            }
            let merged = insts
                .into_iter()
                .zip(infos)
                .map(|(g, i)| GtInstance {
                    obj_id: g.obj_id,
                    bbox_obj: i.bbox_obj,
                    bbox_visib: i.bbox_visib,
                    visib_fract: i.visib_fract,
                    px_count_visib: i.px_count_visib,
                    cam_r_m2c: g.cam_r_m2c,
                    cam_t_m2c: g.cam_t_m2c,
                })
                .collect();
            gt.insert(im, merged);
        }
        let cam_path = dir.join("scene_camera.json");
        let camera = if cam_path.is_file() {
            let raw: BTreeMap<String, Camera> = read_json(&cam_path)?;
            let mut m = BTreeMap::new();
            for (k, v) in raw {
                m.insert(parse_key(&cam_path, &k)?, v);
            }
            Some(m)
        } else {
            None
        };
        Ok(BopScene {
            scene_id,
            dir,
            gt,
            camera,
        })
    }

    /// The image file of `(scene, im)`: `rgb/` then `gray/`, png/jpg/tif.
    pub fn image_path(&self, scene_id: u32, im_id: u32) -> Result<PathBuf> {
        let dir = self.scene_dir(scene_id);
        for sub in IMAGE_DIRS {
            for ext in IMAGE_EXTS {
                let p = dir.join(sub).join(format!("{im_id:06}.{ext}"));
                if p.is_file() {
                    return Ok(p);
                }
            }
        }
        Err(bop_err(
            &dir,
            format!("no image {im_id:06}.{{png,jpg,tif}} in rgb/ or gray/"),
        ))
    }

    /// Decodes one image.
    pub fn load_image(&self, scene_id: u32, im_id: u32) -> Result<image::DynamicImage> {
        let p = self.image_path(scene_id, im_id)?;
        image::open(&p).map_err(|e| bop_err(&p, format!("cannot decode image: {e}")))
    }

    /// `mask_visib/<im:06>_<inst:06>.png`.
    pub fn mask_visib_path(&self, scene_id: u32, im_id: u32, inst: usize) -> PathBuf {
        self.scene_dir(scene_id)
            .join("mask_visib")
            .join(format!("{im_id:06}_{inst:06}.png"))
    }

    /// The split's targets file: `<root>/<split>_targets_bop19.json` where
    /// it exists (`synth` writes one per split), else BOP's
    /// `<root>/test_targets_bop19.json` (which may not exist).
    pub fn targets_path(&self) -> PathBuf {
        let split = self.split_dir.file_name().unwrap_or_default();
        let own = self
            .root
            .join(format!("{}_targets_bop19.json", split.to_string_lossy()));
        if own.is_file() {
            own
        } else {
            self.root.join("test_targets_bop19.json")
        }
    }

    /// Reads the targets file (default [`Self::targets_path`]).
    pub fn read_targets(&self, path: Option<&Path>) -> Result<Vec<Target>> {
        read_targets(path.map_or_else(|| self.targets_path(), Path::to_path_buf))
    }

    /// Every annotated image of the split, `(scene, im)` sorted (used when
    /// there is no targets file). Reads each scene's `scene_gt.json`.
    pub fn all_images(&self) -> Result<Vec<(u32, u32)>> {
        let mut out = Vec::new();
        for &s in &self.scenes {
            let p = self.scene_dir(s).join("scene_gt.json");
            let raw: BTreeMap<String, serde_json::Value> = read_json(&p)?;
            let mut ims = raw
                .keys()
                .map(|k| parse_key(&p, k))
                .collect::<Result<Vec<_>>>()?;
            ims.sort_unstable();
            out.extend(ims.into_iter().map(|i| (s, i)));
        }
        Ok(out)
    }

    /// COCO ground truth of `images` the way the BOP toolkit builds it
    /// (see the module docs). Image ids are `1..` in the given order; each
    /// image records its `scene_id` and `im_id` so BOP results resolve.
    pub fn coco_gt(&self, images: &[(u32, u32)], opts: &GtOptions) -> Result<CocoGt> {
        let mut gt = CocoGt {
            images: Vec::with_capacity(images.len()),
            annotations: Vec::new(),
            categories: opts
                .categories
                .iter()
                .map(|(id, name)| Category {
                    id: i64::from(*id),
                    name: name.clone(),
                })
                .collect(),
        };
        let mut cached: Option<BopScene> = None;
        let mut next_ann = 1i64;
        for (n, &(scene_id, im_id)) in images.iter().enumerate() {
            if cached.as_ref().map(|s| s.scene_id) != Some(scene_id) {
                cached = Some(self.load_scene(scene_id)?);
            }
            let scene = cached.as_ref().expect("loaded above");
            let image_id = n as i64 + 1;
            let file_name = self.image_path(scene_id, im_id).ok().and_then(|p| {
                p.strip_prefix(&self.root)
                    .ok()
                    .map(|p| p.to_string_lossy().to_string())
            });
            gt.images.push(GtImage {
                id: image_id,
                file_name,
                width: None,
                height: None,
                scene_id: Some(scene_id),
                im_id: Some(im_id),
            });
            let insts = scene.gt.get(&im_id).ok_or_else(|| {
                bop_err(&scene.dir, format!("image {im_id} is not in scene_gt.json"))
            })?;
            for (inst_id, inst) in insts.iter().enumerate() {
                if inst.px_count_visib.is_some_and(|c| c < 1.0) {
                    continue; // nothing visible: the toolkit writes no annotation
                }
                let bbox = match opts.gt_box {
                    GtBox::Amodal => inst.bbox_obj,
                    GtBox::Visible => inst.bbox_visib,
                };
                let bbox = bbox.ok_or_else(|| {
                    bop_err(
                        &scene.dir.join("scene_gt_info.json"),
                        format!(
                            "image {im_id} instance {inst_id}: no {}",
                            match opts.gt_box {
                                GtBox::Amodal => "bbox_obj",
                                GtBox::Visible => "bbox_visib",
                            }
                        ),
                    )
                })?;
                if bbox[2] <= 0.0 || bbox[3] <= 0.0 {
                    continue; // BOP's [-1, -1, -1, -1] for an invisible object
                }
                let visib = inst.visib_fract;
                gt.annotations.push(GtAnnotation {
                    id: next_ann,
                    image_id,
                    category_id: i64::from(inst.obj_id),
                    bbox,
                    area: Some(inst.px_count_visib.unwrap_or(bbox[2] * bbox[3])),
                    iscrowd: false,
                    ignore: visib.is_some_and(|v| v < opts.min_visib_fract),
                    visib_fract: visib,
                });
                next_ann += 1;
            }
        }
        Ok(gt)
    }
}

/// Reads a `test_targets_bop19.json` file.
pub fn read_targets(path: impl AsRef<Path>) -> Result<Vec<Target>> {
    read_json(path.as_ref())
}

/// The distinct `(scene, im)` pairs of `targets`, sorted.
pub fn target_images(targets: &[Target]) -> Vec<(u32, u32)> {
    targets
        .iter()
        .map(|t| (t.scene_id, t.im_id))
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect()
}

/// `(scene_id, im_id)` from a BOP image path such as
/// `test/000048/rgb/000001.png` (the `file_name` of `bop_to_coco` output).
///
/// ```
/// use candle_radet::bop::parse_image_path;
/// assert_eq!(parse_image_path("test/000048/rgb/000001.png"), Some((48, 1)));
/// assert_eq!(parse_image_path("000001.png"), None);
/// ```
pub fn parse_image_path(path: &str) -> Option<(u32, u32)> {
    let parts: Vec<&str> = path.split(['/', '\\']).filter(|s| !s.is_empty()).collect();
    if parts.len() < 3 {
        return None;
    }
    let n = parts.len();
    let im = parts[n - 1].split('.').next()?;
    let scene = parts[n - 3];
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if !digits(im) || !digits(scene) {
        return None;
    }
    Some((scene.parse().ok()?, im.parse().ok()?))
}

/// Fills missing `scene_id` / `im_id` of COCO images from their BOP file
/// names; returns how many images were annotated.
pub fn annotate_scene_ids(gt: &mut CocoGt) -> usize {
    let mut n = 0;
    for im in &mut gt.images {
        if im.scene_id.is_none() || im.im_id.is_none() {
            if let Some((s, i)) = im.file_name.as_deref().and_then(parse_image_path) {
                im.scene_id = Some(s);
                im.im_id = Some(i);
                n += 1;
            }
        }
    }
    n
}

/// Flags annotations with `visib_fract < min` as `ignore` (for COCO files
/// such as `bop_to_coco` output that carry `visib_fract`); returns the count.
pub fn mark_low_visibility(gt: &mut CocoGt, min: f64) -> usize {
    let mut n = 0;
    for a in &mut gt.annotations {
        if a.visib_fract.is_some_and(|v| v < min) {
            a.ignore = true;
            n += 1;
        }
    }
    n
}

/// The visibility bins the evaluation reports AP for: `[lo, hi)` of
/// `visib_fract` (the last bin includes 1).
pub const VISIBILITY_BINS: [(f64, f64); 3] = [(0.6, 1.0), (0.3, 0.6), (0.1, 0.3)];

/// A copy of `gt` in which only instances with `lo ≤ visib_fract < hi`
/// (`≤ hi` when `hi` is 1) count: the others are flagged `ignore`, so a
/// detection matching one of them is neither a hit nor a false positive,
/// while a detection matching nothing stays a false positive in every bin.
/// Instances without `visib_fract` are ignored. Evaluate with
/// `EvalParams::honor_ignore`.
///
/// ```
/// use candle_radet::bop::visibility_bin;
/// use candle_radet::eval::{CocoGt, GtAnnotation};
/// let ann = |id, v| GtAnnotation { id, image_id: 1, category_id: 1, bbox: [0.0, 0.0, 9.0, 9.0],
///     area: None, iscrowd: false, ignore: false, visib_fract: Some(v) };
/// let gt = CocoGt { annotations: vec![ann(1, 0.2), ann(2, 0.9)], ..Default::default() };
/// let b = visibility_bin(&gt, 0.6, 1.0);
/// assert_eq!(b.annotations.iter().map(|a| a.ignore).collect::<Vec<_>>(), [true, false]);
/// ```
pub fn visibility_bin(gt: &CocoGt, lo: f64, hi: f64) -> CocoGt {
    let mut out = gt.clone();
    for a in &mut out.annotations {
        let inside = a
            .visib_fract
            .is_some_and(|v| v >= lo && (v < hi || (hi >= 1.0 && v <= hi)));
        a.ignore |= !inside;
    }
    out
}
