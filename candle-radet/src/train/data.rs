//! BOP training splits as a [`SampleSource`], and a parallel [`Loader`].
//!
//! A split (`train_pbr`, `train_real`, a synthetic one) in the BOP layout:
//! `<root>/<split>/<scene:06>/rgb/<im:06>.{png,jpg}`,
//! `mask_visib/<im:06>_<gt:06>.png`, `scene_gt.json`, `scene_gt_info.json`.
//!
//! - **Boxes** are the amodal `bbox_obj` of `scene_gt_info.json`. BOP writes
//!   `[x, y, w, h]` in pixels; we use `[x1, y1, x2, y2] = [x, y, x + w, y + h]`
//!   (mmdet's conversion, no +1), clipped to the image unless
//!   [`AugmentConfig::clip_boxes`] is off. Boxes with `w < 1` or
//!   `h < 1` are dropped when indexing (mmdet's rule); a box with no overlap
//!   with the image is corrupt data: an error naming `scene_gt_info.json`.
//! - **Filtering**: instances with `visib_fract < min_visib_frac` (0.1) are
//!   dropped (a missing `visib_fract` counts as visible); instances of
//!   objects that are not among the classes are dropped
//!   ([`UnknownObjects::Skip`], the default: e.g. LM-O's 8 classes in LM's
//!   PBR images of 15 objects) or an error ([`UnknownObjects::Error`]).
//!   Images left without ground truth are dropped from the index
//!   ([`TrainDataConfig::drop_empty`], mmdet's `filter_empty_gt`).
//! - **Classes** ([`Classes`]): `objects.json` beside the dataset
//!   (`[{obj_id, name, file}, …]`), a dataset preset, or an explicit list;
//!   labels are positions in that list.
//!
//! Opening reads only the JSON annotations (scenes in parallel); images
//! and masks are decoded when a sample is drawn. Bad data at open (a
//! missing or broken annotation file) is an error naming the file, or with
//! [`TrainDataConfig::skip_bad`] the scene is skipped and counted in
//! [`IndexStats`]. Bad data of one sample (unreadable image or mask, a mask
//! of the wrong size, a box outside the image) is an error of
//! [`SampleSource::sample`] naming the file; the [`Loader`] in skip mode
//! replaces such samples and counts them.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::{Arc, Mutex};

use rayon::prelude::*;
use serde::Deserialize;

use super::augment::{augment, AugmentConfig, Backgrounds};
use super::{batch_indices, sample_seed, splitmix64, SampleSource, TrainSample};
use crate::bop::{BopDataset, BopScene};
use crate::boxes::clip_box;
use crate::{Error, Result};

/// The classes of a training run, in label order.
///
/// ```
/// use candle_radet::train::data::Classes;
/// let c = Classes::preset("lmo").unwrap();
/// assert_eq!(c.label_of(5), Some(1)); // "can" is BOP object 5, label 1
/// let c = Classes::parse_list("3:duck,7").unwrap();
/// assert_eq!(c.pairs()[1], (7, "7".to_string()));
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Classes {
    pairs: Vec<(u32, String)>,
}

#[derive(Deserialize)]
struct ObjectEntry {
    obj_id: u32,
    #[serde(default)]
    name: Option<String>,
}

impl Classes {
    /// From `(BOP object id, name)` pairs; ids must be distinct.
    pub fn new(pairs: Vec<(u32, String)>) -> Result<Self> {
        let mut ids: Vec<u32> = pairs.iter().map(|p| p.0).collect();
        ids.sort_unstable();
        if let Some(w) = ids.windows(2).find(|w| w[0] == w[1]) {
            return Err(Error::InvalidArgument(format!(
                "class list names object {} twice",
                w[0]
            )));
        }
        if pairs.is_empty() {
            return Err(Error::InvalidArgument("empty class list".into()));
        }
        Ok(Self { pairs })
    }

    /// An `objects.json` list (`[{"obj_id": 1, "name": "…", "file": "…"}, …]`),
    /// in file order; a missing name becomes the id.
    pub fn from_objects_json(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let list: Vec<ObjectEntry> =
            serde_json::from_str(&text).map_err(|source| Error::EvalJson {
                path: path.to_path_buf(),
                source,
            })?;
        Self::new(
            list.into_iter()
                .map(|o| (o.obj_id, o.name.unwrap_or_else(|| o.obj_id.to_string())))
                .collect(),
        )
        .map_err(|e| Error::TrainData {
            path: path.to_path_buf(),
            msg: e.to_string(),
        })
    }

    /// One of the seven official datasets ([`crate::presets::DATASETS`]).
    pub fn preset(name: &str) -> Result<Self> {
        let p = crate::presets::preset(name).ok_or_else(|| {
            Error::InvalidArgument(format!(
                "unknown dataset {name:?} (expected one of {})",
                crate::presets::DATASETS.join(", ")
            ))
        })?;
        Self::new(p.category_ids.into_iter().zip(p.classes).collect())
    }

    /// A command-line list `"1,5,6"` or `"1:ape,5:can"` (id, optionally a name).
    pub fn parse_list(s: &str) -> Result<Self> {
        let mut pairs = Vec::new();
        for item in s.split(',').map(str::trim).filter(|t| !t.is_empty()) {
            let (id, name) = match item.split_once(':') {
                Some((i, n)) => (i.trim(), n.trim().to_string()),
                None => (item, item.to_string()),
            };
            let id: u32 = id.parse().map_err(|_| {
                Error::InvalidArgument(format!("class {item:?}: expected OBJ_ID or OBJ_ID:NAME"))
            })?;
            pairs.push((id, name));
        }
        Self::new(pairs)
    }

    /// `(BOP object id, name)` in label order.
    pub fn pairs(&self) -> &[(u32, String)] {
        &self.pairs
    }

    /// The label of a BOP object id.
    pub fn label_of(&self, obj_id: u32) -> Option<usize> {
        self.pairs.iter().position(|p| p.0 == obj_id)
    }
}

/// What to do with ground truth of objects that are not among the classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum UnknownObjects {
    /// Drop the instance (counted in [`IndexStats::unknown_objects`]).
    #[default]
    Skip,
    /// Fail opening, naming `scene_gt.json` and the image.
    Error,
}

/// How a BOP training split is read and augmented.
#[derive(Debug, Clone)]
pub struct TrainDataConfig {
    /// The split folder under the dataset root (`train_pbr`).
    pub split: String,
    /// Classes; `None`: `objects.json` in the dataset root.
    pub classes: Option<Classes>,
    /// Instances less visible than this are dropped (0.1).
    pub min_visib_frac: f64,
    /// Ground truth of objects outside the class list.
    pub unknown_objects: UnknownObjects,
    /// Load `mask_visib` masks (true; off: `TrainSample::masks` is `None`).
    pub with_masks: bool,
    /// Drop images left without ground truth from the index (true); off,
    /// they are an error naming the image (or skipped with `skip_bad`).
    pub drop_empty: bool,
    /// At open, skip scenes whose annotations are missing or broken, and
    /// images that cannot be used, counting them, instead of failing.
    pub skip_bad: bool,
    /// The augmentation ([`AugmentConfig::default`] is the official one).
    pub augment: AugmentConfig,
    /// Background images for the random background (none: that stage is off).
    pub background_dir: Option<PathBuf>,
}

impl Default for TrainDataConfig {
    fn default() -> Self {
        Self {
            split: "train_pbr".into(),
            classes: None,
            min_visib_frac: 0.1,
            unknown_objects: UnknownObjects::Skip,
            with_masks: true,
            drop_empty: true,
            skip_bad: false,
            augment: AugmentConfig::default(),
            background_dir: None,
        }
    }
}

/// What indexing kept and dropped.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct IndexStats {
    pub scenes: usize,
    /// Images in the index.
    pub images: usize,
    /// Instances kept.
    pub instances: usize,
    /// Instances dropped for `visib_fract < min_visib_frac`.
    pub low_visibility: usize,
    /// Instances of objects outside the class list.
    pub unknown_objects: usize,
    /// Instances with a box narrower or lower than 1 pixel.
    pub empty_boxes: usize,
    /// Images left without ground truth (dropped).
    pub empty_images: usize,
    /// With `skip_bad`: what was skipped, one message (naming the file) each.
    pub skipped: Vec<String>,
}

#[derive(Debug, Clone)]
struct Inst {
    /// Instance index in `scene_gt.json` (the mask file's second number).
    gt: usize,
    label: usize,
    bbox: [f32; 4],
}

#[derive(Debug, Clone)]
struct Item {
    scene: u32,
    im: u32,
    insts: Vec<Inst>,
}

/// A BOP training split: indexed at open, decoded and augmented per sample.
///
/// ```no_run
/// use std::sync::Arc;
/// use candle_radet::train::data::{BopTrainSet, Classes, Loader, TrainDataConfig};
/// use candle_radet::train::SampleSource;
/// let cfg = TrainDataConfig {
///     classes: Some(Classes::preset("lmo")?),
///     background_dir: Some("data/coco/train2017".into()),
///     ..TrainDataConfig::default()
/// };
/// let ds = Arc::new(BopTrainSet::open("data/lmo", cfg)?);
/// println!("{} images, {:?}", ds.len(), ds.stats());
/// for batch in Loader::new(ds, 16, 0, 0, 4)?.take(10) {
///     let batch = batch?; // 16 augmented TrainSamples
///     # let _ = batch;
/// }
/// # Ok::<(), candle_radet::Error>(())
/// ```
pub struct BopTrainSet {
    ds: BopDataset,
    cfg: TrainDataConfig,
    classes: Classes,
    items: Vec<Item>,
    stats: IndexStats,
    backgrounds: Option<Backgrounds>,
}

impl std::fmt::Debug for BopTrainSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BopTrainSet")
            .field("root", &self.ds.root())
            .field("split", &self.cfg.split)
            .field("images", &self.items.len())
            .finish()
    }
}

impl BopTrainSet {
    /// Indexes `<root>/<cfg.split>` (see the module docs).
    pub fn open(root: impl AsRef<Path>, cfg: TrainDataConfig) -> Result<Self> {
        let root = root.as_ref();
        let classes = match &cfg.classes {
            Some(c) => c.clone(),
            None => {
                let p = root.join("objects.json");
                if !p.is_file() {
                    return Err(Error::TrainData {
                        path: p,
                        msg: "no class list: give classes (a preset or a list) or put objects.json in the dataset folder".into(),
                    });
                }
                Classes::from_objects_json(p)?
            }
        };
        let backgrounds = cfg
            .background_dir
            .as_ref()
            .map(Backgrounds::open)
            .transpose()?;
        let ds = BopDataset::open(root, &cfg.split)?;
        let scenes: Vec<Result<BopScene>> = ds
            .scene_ids()
            .par_iter()
            .map(|&s| ds.load_scene(s))
            .collect();
        let mut stats = IndexStats::default();
        let mut items = Vec::new();
        for r in scenes {
            let scene = match r {
                Ok(s) => s,
                Err(e) if cfg.skip_bad => {
                    stats.skipped.push(e.to_string());
                    continue;
                }
                Err(e) => return Err(e),
            };
            stats.scenes += 1;
            for (&im, insts) in &scene.gt {
                match index_image(&scene, im, insts, &classes, &cfg, &mut stats) {
                    Ok(Some(item)) => items.push(item),
                    Ok(None) => {}
                    Err((file, msg)) => {
                        let e = Error::TrainData {
                            path: scene.dir.join(file),
                            msg: format!("image {im}: {msg}"),
                        };
                        if cfg.skip_bad {
                            stats.skipped.push(e.to_string());
                        } else {
                            return Err(e);
                        }
                    }
                }
            }
        }
        stats.images = items.len();
        stats.instances = items.iter().map(|i| i.insts.len()).sum();
        Ok(Self {
            ds,
            cfg,
            classes,
            items,
            stats,
            backgrounds,
        })
    }

    /// What indexing kept and dropped.
    pub fn stats(&self) -> &IndexStats {
        &self.stats
    }

    /// The classes in label order.
    pub fn classes(&self) -> &Classes {
        &self.classes
    }

    /// `(scene, image)` of sample `index`.
    pub fn image_id(&self, index: usize) -> Option<(u32, u32)> {
        self.items.get(index).map(|i| (i.scene, i.im))
    }

    /// Sample `index` decoded, before augmentation: the image in original
    /// pixels, boxes clipped to it, and the visible masks (if enabled).
    pub fn load(&self, index: usize) -> Result<TrainSample> {
        let item = self.items.get(index).ok_or_else(|| {
            Error::InvalidArgument(format!(
                "sample {index} out of range ({} samples)",
                self.items.len()
            ))
        })?;
        let path = self.ds.image_path(item.scene, item.im)?;
        let img = crate::preprocess::load_image(&path)?;
        let image = crate::preprocess::to_rgb8(&img);
        let (w, h) = (image.width(), image.height());
        if w == 0 || h == 0 {
            return Err(Error::TrainData {
                path,
                msg: "image has no pixels".into(),
            });
        }
        let (wf, hf) = (w as f32, h as f32);
        let mut boxes = Vec::with_capacity(item.insts.len());
        for inst in &item.insts {
            let b = inst.bbox;
            if b[0] >= wf || b[1] >= hf || b[2] <= 0.0 || b[3] <= 0.0 {
                return Err(Error::TrainData {
                    path: self.ds.scene_dir(item.scene).join("scene_gt_info.json"),
                    msg: format!(
                        "image {} instance {}: bbox_obj [x1 {}, y1 {}, x2 {}, y2 {}] lies outside the {w}x{h} image",
                        item.im, inst.gt, b[0], b[1], b[2], b[3]
                    ),
                });
            }
            boxes.push(if self.cfg.augment.clip_boxes {
                clip_box(b, wf, hf)
            } else {
                b
            });
        }
        let masks = if self.cfg.with_masks {
            let mut v = Vec::with_capacity(item.insts.len());
            for inst in &item.insts {
                let p = self.ds.mask_visib_path(item.scene, item.im, inst.gt);
                let m = crate::preprocess::load_image(&p)?.to_luma8();
                if m.dimensions() != (w, h) {
                    return Err(Error::TrainData {
                        path: p,
                        msg: format!("mask is {}x{}, the image is {w}x{h}", m.width(), m.height()),
                    });
                }
                v.push(m);
            }
            Some(v)
        } else {
            None
        };
        Ok(TrainSample {
            image,
            boxes,
            labels: item.insts.iter().map(|i| i.label).collect(),
            masks,
            source: format!("{}/{:06}/{:06}", self.cfg.split, item.scene, item.im),
        })
    }
}

/// The kept instances of one image; `Err((annotation file, message))` for
/// unusable data.
fn index_image(
    scene: &BopScene,
    im: u32,
    insts: &[crate::bop::GtInstance],
    classes: &Classes,
    cfg: &TrainDataConfig,
    stats: &mut IndexStats,
) -> std::result::Result<Option<Item>, (&'static str, String)> {
    const GT: &str = "scene_gt.json";
    const INFO: &str = "scene_gt_info.json";
    let mut kept = Vec::new();
    for (gt, inst) in insts.iter().enumerate() {
        if inst.visib_fract.is_some_and(|v| v < cfg.min_visib_frac) {
            stats.low_visibility += 1;
            continue;
        }
        let Some(label) = classes.label_of(inst.obj_id) else {
            match cfg.unknown_objects {
                UnknownObjects::Skip => {
                    stats.unknown_objects += 1;
                    continue;
                }
                UnknownObjects::Error => {
                    return Err((
                        GT,
                        format!(
                            "object {} of instance {gt} is not among the classes",
                            inst.obj_id
                        ),
                    ))
                }
            }
        };
        let b = inst
            .bbox_obj
            .ok_or_else(|| (INFO, format!("instance {gt} has no bbox_obj")))?;
        if !b.iter().all(|v| v.is_finite()) {
            return Err((INFO, format!("instance {gt}: bbox_obj {b:?} is not finite")));
        }
        if b[2] < 1.0 || b[3] < 1.0 {
            stats.empty_boxes += 1;
            continue;
        }
        let (x, y, w, h) = (b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32);
        kept.push(Inst {
            gt,
            label,
            bbox: [x, y, x + w, y + h],
        });
    }
    if kept.is_empty() {
        if cfg.drop_empty {
            stats.empty_images += 1;
            return Ok(None);
        }
        return Err((
            INFO,
            "no usable ground truth (every instance was filtered out)".into(),
        ));
    }
    Ok(Some(Item {
        scene: scene.scene_id,
        im,
        insts: kept,
    }))
}

impl SampleSource for BopTrainSet {
    fn len(&self) -> usize {
        self.items.len()
    }

    fn sample(&self, index: usize, seed: u64) -> Result<TrainSample> {
        let s = self.load(index)?;
        augment(s, &self.cfg.augment, self.backgrounds.as_ref(), seed)
    }

    fn categories(&self) -> Vec<(u32, String)> {
        self.classes.pairs().to_vec()
    }
}

/// How a [`Loader`] runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoaderOptions {
    /// Batches prepared ahead of the consumer (2).
    pub prefetch: usize,
    /// Replace samples that fail (bad image, mask or box) by the next
    /// dataset index, counting them, instead of yielding the error (false).
    pub skip_bad: bool,
}

impl Default for LoaderOptions {
    fn default() -> Self {
        Self {
            prefetch: 2,
            skip_bad: false,
        }
    }
}

#[derive(Default)]
struct SkipLog {
    count: AtomicUsize,
    messages: Mutex<Vec<String>>,
}

/// Batches of augmented samples, prepared on a thread pool of their own
/// while the consumer computes.
///
/// Batch `i` holds the dataset indices [`batch_indices`]`(len, batch, seed, i)`;
/// its sample `k` is augmented with [`sample_seed`]`(seed, i, k)`. The
/// output is therefore a function of `(source, batch, seed, i)` alone:
/// identical for any thread count, and resumable at any iteration. In skip
/// mode a failing sample is replaced by the next index (`index + j`, seed
/// mixed with `j`), also deterministic.
///
/// ```no_run
/// # use std::sync::Arc;
/// # use candle_radet::train::{SampleSource, data::{Loader, LoaderOptions}};
/// # fn run(source: Arc<dyn SampleSource>) -> candle_radet::Result<()> {
/// let opts = LoaderOptions { skip_bad: true, ..LoaderOptions::default() };
/// let mut loader = Loader::with_options(source, 16, 42, 1000, 4, opts)?;
/// let batch = loader.next().unwrap()?; // iteration 1000
/// println!("{} samples; {} skipped so far", batch.len(), loader.skipped());
/// # Ok(()) }
/// ```
pub struct Loader {
    rx: Option<Receiver<(u64, Result<Vec<TrainSample>>)>>,
    handle: Option<std::thread::JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    skips: Arc<SkipLog>,
    next_iter: u64,
}

impl Loader {
    /// A loader from iteration `start_iter` on, with `threads` workers
    /// (0: one per core) and [`LoaderOptions::default`].
    pub fn new(
        source: Arc<dyn SampleSource>,
        batch: usize,
        seed: u64,
        start_iter: u64,
        threads: usize,
    ) -> Result<Self> {
        Self::with_options(
            source,
            batch,
            seed,
            start_iter,
            threads,
            LoaderOptions::default(),
        )
    }

    /// [`new`](Self::new) with options.
    pub fn with_options(
        source: Arc<dyn SampleSource>,
        batch: usize,
        seed: u64,
        start_iter: u64,
        threads: usize,
        opts: LoaderOptions,
    ) -> Result<Self> {
        if batch == 0 {
            return Err(Error::InvalidArgument(
                "batch size must be at least 1".into(),
            ));
        }
        if source.is_empty() {
            return Err(Error::Loader("the sample source is empty".into()));
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("radet-data-{i}"))
            .build()
            .map_err(|e| Error::Loader(format!("cannot start {threads} worker threads: {e}")))?;
        let (tx, rx) = std::sync::mpsc::sync_channel(opts.prefetch.max(1));
        let stop = Arc::new(AtomicBool::new(false));
        let skips = Arc::new(SkipLog::default());
        let job = Producer {
            source,
            batch,
            seed,
            skip_bad: opts.skip_bad,
            stop: stop.clone(),
            skips: skips.clone(),
        };
        let handle = std::thread::Builder::new()
            .name("radet-data".into())
            .spawn(move || job.run(pool, start_iter, tx))
            .map_err(|e| Error::Loader(format!("cannot start the loader thread: {e}")))?;
        Ok(Self {
            rx: Some(rx),
            handle: Some(handle),
            stop,
            skips,
            next_iter: start_iter,
        })
    }

    /// The iteration of the batch the next call to `next` returns.
    pub fn next_iter(&self) -> u64 {
        self.next_iter
    }

    /// Samples replaced in skip mode so far (including batches prepared
    /// ahead and not yet taken; a bad item drawn again counts again).
    pub fn skipped(&self) -> usize {
        self.skips.count.load(Ordering::Relaxed)
    }

    /// The distinct reasons samples were skipped (each names the file).
    pub fn skip_messages(&self) -> Vec<String> {
        self.skips
            .messages
            .lock()
            .map(|m| m.clone())
            .unwrap_or_default()
    }
}

impl Iterator for Loader {
    type Item = Result<Vec<TrainSample>>;

    /// The next batch; `None` after an error has been returned.
    fn next(&mut self) -> Option<Self::Item> {
        match self.rx.as_ref()?.recv() {
            Ok((iter, r)) => {
                debug_assert_eq!(iter, self.next_iter);
                self.next_iter = iter + 1;
                Some(r)
            }
            Err(_) => {
                // The producer ended: after an error it yielded, or by a
                // panic in a sample, which must not look like the end.
                self.rx = None;
                let panicked = self.handle.take().is_some_and(|h| h.join().is_err());
                panicked.then(|| {
                    Err(Error::Loader(format!(
                        "preparing batch {} panicked",
                        self.next_iter
                    )))
                })
            }
        }
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Dropping the receiver unblocks a producer waiting to send.
        self.rx.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

struct Producer {
    source: Arc<dyn SampleSource>,
    batch: usize,
    seed: u64,
    skip_bad: bool,
    stop: Arc<AtomicBool>,
    skips: Arc<SkipLog>,
}

impl Producer {
    fn run(
        self,
        pool: rayon::ThreadPool,
        start: u64,
        tx: SyncSender<(u64, Result<Vec<TrainSample>>)>,
    ) {
        let len = self.source.len();
        for iter in start.. {
            if self.stop.load(Ordering::Relaxed) {
                return;
            }
            let idx = batch_indices(len, self.batch, self.seed, iter);
            let r: Result<Vec<TrainSample>> = pool.install(|| {
                idx.par_iter()
                    .enumerate()
                    .map(|(k, &i)| self.one(iter, k, i))
                    .collect()
            });
            let failed = r.is_err();
            if tx.send((iter, r)).is_err() || failed {
                return;
            }
        }
    }

    fn one(&self, iter: u64, k: usize, index: usize) -> Result<TrainSample> {
        let seed = sample_seed(self.seed, iter, k);
        let first = match self.source.sample(index, seed) {
            Ok(s) => return Ok(s),
            Err(e) if self.skip_bad => e,
            Err(e) => return Err(e),
        };
        self.log(&first);
        let len = self.source.len();
        for j in 1..len {
            let i = (index + j) % len;
            match self.source.sample(i, splitmix64(seed ^ j as u64)) {
                Ok(s) => return Ok(s),
                Err(e) => self.log(&e),
            }
        }
        Err(Error::Loader(format!(
            "every one of the {len} samples failed; the first: {first}"
        )))
    }

    fn log(&self, e: &Error) {
        self.skips.count.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut m) = self.skips.messages.lock() {
            let s = e.to_string();
            if !m.contains(&s) {
                m.push(s);
            }
        }
    }
}
