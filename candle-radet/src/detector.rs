//! The detector: converted weights → preprocessing → network → candidates →
//! fusion → [`Detection`]s in original pixels, exactly the official test
//! pipeline (SPEC §3–4).
//!
//! ```no_run
//! use candle_radet::{detector::Detector, preprocess::load_image};
//! let det = Detector::load("weights/default.safetensors", &candle_core::Device::Cpu)?;
//! let img = load_image("photo.jpg")?;
//! for d in det.detect(&img)? {
//!     println!("{} {:.3} {:?}", d.class_name, d.score, d.bbox);
//! }
//! # Ok::<(), candle_radet::Error>(())
//! ```

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::{Init, VarBuilder};
use image::DynamicImage;

use crate::config::{Config, Fusion, TestConfig};
use crate::fusion::{fuse, Fused};
use crate::kernels::KernelOptions;
use crate::model::{HeadOutputs, RadetModel};
use crate::postprocess::{candidates, Candidates, LevelOutput};
use crate::preprocess::{preprocess, ImageMeta, Preprocessed};
use crate::visibility::Rng;
use crate::{weights, Error, Result};

/// One detected object.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Detection {
    /// `[x1, y1, x2, y2]` in pixels of the original image.
    pub bbox: [f32; 4],
    /// Fused score: the largest `sigmoid(cls) · sigmoid(iou)` of the cluster.
    pub score: f32,
    /// Class index (head output channel).
    pub label: usize,
    /// `Config::classes[label]`.
    pub class_name: String,
}

/// A loaded RADet model with its test settings. `Send + Sync`: share one
/// detector between threads (e.g. in an `Arc`); every call is independent.
#[derive(Clone, Debug)]
pub struct Detector {
    cfg: Config,
    model: RadetModel,
    device: Device,
    batch_size: usize,
    /// One single-thread pool per core for [`Detector::detect_batch`] on
    /// the CPU, created on first use.
    workers: Arc<OnceLock<Vec<rayon::ThreadPool>>>,
    per_core: bool,
}

impl Detector {
    /// Loads a file written by `radet-convert`: the [`Config`] comes from the
    /// safetensors metadata, and the tensors are checked against it (names,
    /// shapes, class count) before the network is built. f16 files are
    /// widened to f32.
    ///
    /// ```no_run
    /// let det = candle_radet::detector::Detector::load("weights/default.safetensors", &candle_core::Device::Cpu)?;
    /// println!("{} classes", det.config().classes.len());
    /// # Ok::<(), candle_radet::Error>(())
    /// ```
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        Self::builder(path).device(device).build()
    }

    /// A [`DetectorBuilder`] for a file written by `radet-convert`, to set
    /// the device, threads and [`KernelOptions`] before loading.
    ///
    /// ```no_run
    /// use candle_radet::{detector::Detector, kernels::KernelOptions};
    /// let det = Detector::builder("weights/default.safetensors")
    ///     .threads(2)
    ///     .kernel_options(KernelOptions { chain: false, ..Default::default() })
    ///     .build()?;
    /// # Ok::<(), candle_radet::Error>(())
    /// ```
    pub fn builder(path: impl AsRef<Path>) -> DetectorBuilder {
        DetectorBuilder::new(Source::File(path.as_ref().to_path_buf()))
    }

    /// A [`DetectorBuilder`] for seeded random weights (see [`Detector::random`]).
    pub fn random_builder(cfg: Config, seed: u64) -> DetectorBuilder {
        DetectorBuilder::new(Source::Random(Box::new(cfg), seed))
    }

    /// Builds from a configuration and any [`VarBuilder`] holding the official
    /// key names (`backbone.*`, `neck.*`, `bbox_head.*`).
    pub fn new(cfg: Config, vb: VarBuilder, device: &Device) -> Result<Self> {
        Self::with_options(cfg, vb, device, &KernelOptions::default())
    }

    /// [`Detector::new`] with the network built for `opts`.
    pub fn with_options(
        cfg: Config,
        vb: VarBuilder,
        device: &Device,
        opts: &KernelOptions,
    ) -> Result<Self> {
        cfg.validate()?;
        let model = RadetModel::with_options(&cfg, vb, opts)?;
        Ok(Self {
            cfg,
            model,
            device: device.clone(),
            batch_size: 4,
            workers: Arc::default(),
            per_core: true,
        })
    }

    /// A detector with seeded random weights (He-initialised convs, BN near
    /// identity, the classifier bias at the 0.01 prior): for benchmarks and
    /// tests of the plumbing, never for real detections.
    ///
    /// ```
    /// use candle_radet::{detector::Detector, Config};
    /// let cfg = Config::with_widths(18, 8, 32, vec!["a".into(), "b".into()]);
    /// let det = Detector::random(cfg, 0, &candle_core::Device::Cpu)?;
    /// let img = image::DynamicImage::new_rgb8(64, 48);
    /// let dets = det.detect(&img)?;
    /// assert!(dets.len() <= 100);
    /// # Ok::<(), candle_radet::Error>(())
    /// ```
    pub fn random(cfg: Config, seed: u64, device: &Device) -> Result<Self> {
        Self::random_builder(cfg, seed).device(device).build()
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }
    pub fn model(&self) -> &RadetModel {
        &self.model
    }
    pub fn device(&self) -> &Device {
        &self.device
    }
    /// The kernel options the network was built with.
    pub fn kernel_options(&self) -> &KernelOptions {
        self.model.options()
    }
    /// Runs `f` on the threads the network runs on (see
    /// [`RadetModel::install`]): for direct calls of its stages.
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.model.install(f)
    }
    pub fn test_config(&self) -> &TestConfig {
        &self.cfg.test
    }
    /// Replaces all test-time settings (thresholds, top-k, fusion).
    pub fn set_test_config(&mut self, test: TestConfig) {
        self.cfg.test = test;
    }
    /// Mutable access to the test-time settings.
    pub fn test_config_mut(&mut self) -> &mut TestConfig {
        &mut self.cfg.test
    }
    /// Fusion method (official: [`Fusion::Vote`]).
    pub fn set_fusion(&mut self, method: Fusion) {
        self.cfg.test.fusion.method = method;
    }
    /// Candidate threshold on `sigmoid(cls)` (official: 0.05).
    pub fn set_score_thr(&mut self, thr: f32) {
        self.cfg.test.score_thr = thr;
    }
    /// Whether boxes are clamped to the image (official: `true`; see
    /// [`TestConfig::clip_border`]).
    pub fn set_clip_border(&mut self, on: bool) {
        self.cfg.test.clip_border = on;
    }
    /// Images per forward pass in [`Detector::detect_batch`] on devices other
    /// than the CPU (default 4).
    pub fn set_batch_size(&mut self, n: usize) {
        self.batch_size = n.max(1);
    }
    /// Whether [`Detector::detect_batch`] on the CPU runs one image per core
    /// (default `true`); off, it stacks images into forward passes as on
    /// other devices.
    pub fn set_per_core(&mut self, on: bool) {
        self.per_core = on;
    }

    /// Preprocesses one image as the official pipeline does.
    pub fn preprocess(&self, img: &DynamicImage) -> Result<Preprocessed> {
        preprocess(img, &self.cfg.test, &self.device)
    }

    /// Network only: `[N, 3, H, W]` normalised, padded input → per-level head
    /// outputs (`cls` logits, `reg` TBLR distances, `iou` logits).
    ///
    /// ```no_run
    /// # let det = candle_radet::detector::Detector::load("w.safetensors", &candle_core::Device::Cpu)?;
    /// # let img = image::DynamicImage::new_rgb8(640, 480);
    /// let p = det.preprocess(&img)?;
    /// let out = det.forward(&p.tensor)?;
    /// println!("P3 logits {:?}", out.cls[0].dims());
    /// # Ok::<(), candle_radet::Error>(())
    /// ```
    pub fn forward(&self, x: &Tensor) -> Result<HeadOutputs> {
        self.forward_checked(x, |x| self.model.forward(x))
    }

    /// `run(x)` after checking that `x` is `[N, 3, H, W]`.
    fn forward_checked(
        &self,
        x: &Tensor,
        run: impl FnOnce(&Tensor) -> candle_core::Result<HeadOutputs>,
    ) -> Result<HeadOutputs> {
        let (_, c, _, _) = x.dims4()?;
        if c != 3 {
            return Err(Error::InvalidArgument(format!(
                "input has {c} channels, expected 3 ([N, 3, H, W])"
            )));
        }
        Ok(run(x)?)
    }

    /// Candidates (before fusion) of image `index` of a forward pass, in
    /// original pixels: score-thresholded, top-k per level, decoded, rescaled.
    ///
    /// ```no_run
    /// # let det = candle_radet::detector::Detector::load("w.safetensors", &candle_core::Device::Cpu)?;
    /// # let img = image::DynamicImage::new_rgb8(640, 480);
    /// let p = det.preprocess(&img)?;
    /// let c = det.candidates(&det.forward(&p.tensor)?, 0, &p.meta)?;
    /// println!("{} candidates", c.boxes.len());
    /// # Ok::<(), candle_radet::Error>(())
    /// ```
    pub fn candidates(
        &self,
        out: &HeadOutputs,
        index: usize,
        meta: &ImageMeta,
    ) -> Result<Candidates> {
        let n_lv = out.cls.len();
        if out.reg.len() != n_lv || out.iou.len() != n_lv || n_lv > self.cfg.head.strides.len() {
            return Err(Error::InvalidArgument(format!(
                "head outputs have {}/{}/{} levels, expected {}",
                n_lv,
                out.reg.len(),
                out.iou.len(),
                self.cfg.head.strides.len()
            )));
        }
        let plane = |t: &Tensor| -> Result<(Vec<f32>, usize, usize)> {
            let (n, _, h, w) = t.dims4()?;
            if index >= n {
                return Err(Error::InvalidArgument(format!(
                    "image {index} of a batch of {n}"
                )));
            }
            let v = t
                .get(index)?
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            Ok((v, h, w))
        };
        let mut data = Vec::with_capacity(n_lv);
        for l in 0..n_lv {
            let (cls, h, w) = plane(&out.cls[l])?;
            let (reg, ..) = plane(&out.reg[l])?;
            let (iou, ..) = plane(&out.iou[l])?;
            data.push((cls, reg, iou, h, w));
        }
        let levels: Vec<LevelOutput> = data
            .iter()
            .zip(&self.cfg.head.strides)
            .map(|((cls, reg, iou, h, w), &stride)| LevelOutput {
                cls,
                reg,
                iou,
                height: *h,
                width: *w,
                stride,
            })
            .collect();
        for (l, lv) in levels.iter().enumerate() {
            let hw = lv.height * lv.width;
            if lv.cls.len() != self.cfg.head.num_classes * hw
                || lv.reg.len() != 4 * hw
                || lv.iou.len() != hw
            {
                return Err(Error::InvalidArgument(format!(
                    "level {l}: head output channels do not match {} classes",
                    self.cfg.head.num_classes
                )));
            }
        }
        Ok(candidates(
            &levels,
            self.cfg.head.num_classes,
            meta,
            &self.cfg.head,
            &self.cfg.test,
        ))
    }

    /// Fuses candidates with the configured method; cluster and vote score
    /// are `cls · iou` (the official setting). Returns the fused boxes with
    /// their member indices.
    pub fn fuse(&self, c: &Candidates) -> Vec<Fused> {
        let scores: Vec<f32> = c.cls.iter().zip(&c.iou).map(|(a, b)| a * b).collect();
        fuse(
            &c.boxes,
            &scores,
            &scores,
            &c.labels,
            &self.cfg.test.fusion,
            self.cfg.test.max_per_img,
        )
    }

    /// Fused boxes → [`Detection`]s with class names.
    pub fn to_detections(&self, fused: &[Fused]) -> Vec<Detection> {
        fused
            .iter()
            .map(|f| Detection {
                bbox: f.bbox,
                score: f.score,
                label: f.label,
                class_name: self
                    .cfg
                    .classes
                    .get(f.label)
                    .cloned()
                    .unwrap_or_else(|| f.label.to_string()),
            })
            .collect()
    }

    /// Detects objects in one image (any format the `image` crate decodes).
    ///
    /// ```no_run
    /// # let det = candle_radet::detector::Detector::load("w.safetensors", &candle_core::Device::Cpu)?;
    /// let img = candle_radet::preprocess::load_image("photo.png")?;
    /// let dets = det.detect(&img)?;
    /// # Ok::<(), candle_radet::Error>(())
    /// ```
    pub fn detect(&self, img: &DynamicImage) -> Result<Vec<Detection>> {
        self.model.install(|| self.detect_here(img))
    }

    /// [`Self::detect`] on the calling thread's pool.
    fn detect_here(&self, img: &DynamicImage) -> Result<Vec<Detection>> {
        let p = self.preprocess(img)?;
        let out = self.forward_checked(&p.tensor, |x| self.model.forward_here(x))?;
        let c = self.candidates(&out, 0, &p.meta)?;
        Ok(self.to_detections(&self.fuse(&c)))
    }

    /// Detects on an already prepared image (tensor `[1, 3, H, W]` + meta).
    pub fn detect_preprocessed(&self, p: &Preprocessed) -> Result<Vec<Detection>> {
        let out = self.forward(&p.tensor)?;
        let c = self.candidates(&out, 0, &p.meta)?;
        Ok(self.to_detections(&self.fuse(&c)))
    }

    /// Detects in several images; results are those of [`Detector::detect`]
    /// on each image.
    ///
    /// On the CPU (with more than one rayon thread) every core takes whole
    /// images from a shared queue and runs each on its own single-threaded
    /// pool: one image per core is faster than two cores on one image (no
    /// fork-join per layer, each core's caches hold its own image). On other
    /// devices, images whose padded sizes agree run together, up to
    /// [`Detector::set_batch_size`] per forward pass (no extra padding is
    /// introduced).
    ///
    /// ```no_run
    /// # let det = candle_radet::detector::Detector::load("w.safetensors", &candle_core::Device::Cpu)?;
    /// let imgs = vec![image::DynamicImage::new_rgb8(640, 480); 4];
    /// let per_image = det.detect_batch(&imgs)?;
    /// assert_eq!(per_image.len(), 4);
    /// # Ok::<(), candle_radet::Error>(())
    /// ```
    pub fn detect_batch(&self, imgs: &[DynamicImage]) -> Result<Vec<Vec<Detection>>> {
        let cores = self.model.threads();
        if self.per_core && self.device.is_cpu() && cores > 1 && imgs.len() > 1 {
            return self.detect_per_core(imgs, cores);
        }
        let pre = imgs
            .iter()
            .map(|i| self.preprocess(i))
            .collect::<Result<Vec<_>>>()?;
        let mut groups: HashMap<(usize, usize), Vec<usize>> = HashMap::new();
        for (i, p) in pre.iter().enumerate() {
            groups.entry(p.meta.pad_shape).or_default().push(i);
        }
        let mut results: Vec<Option<Vec<Detection>>> = vec![None; imgs.len()];
        for idx in groups.values() {
            for chunk in idx.chunks(self.batch_size) {
                let ts: Vec<&Tensor> = chunk.iter().map(|&i| &pre[i].tensor).collect();
                let x = Tensor::cat(&ts, 0)?;
                let out = self.forward(&x)?;
                for (k, &i) in chunk.iter().enumerate() {
                    let c = self.candidates(&out, k, &pre[i].meta)?;
                    results[i] = Some(self.to_detections(&self.fuse(&c)));
                }
            }
        }
        Ok(results.into_iter().map(|r| r.unwrap_or_default()).collect())
    }

    /// [`Detector::detect_batch`] on the CPU: `cores` workers, one image each
    /// at a time. The first error (in image order) is returned.
    fn detect_per_core(&self, imgs: &[DynamicImage], cores: usize) -> Result<Vec<Vec<Detection>>> {
        let pools = match self.workers.get() {
            Some(p) => p,
            None => {
                let made = (0..cores)
                    .map(|i| {
                        rayon::ThreadPoolBuilder::new()
                            .num_threads(1)
                            .thread_name(move |_| format!("radet-worker-{i}"))
                            .build()
                            .map_err(|e| Error::ThreadPool(e.to_string()))
                    })
                    .collect::<Result<Vec<_>>>()?;
                // Another thread may have won the race: use whichever is stored.
                let _ = self.workers.set(made);
                self.workers.get().expect("just set")
            }
        };
        let next = AtomicUsize::new(0);
        let results: Mutex<Vec<Option<Result<Vec<Detection>>>>> =
            Mutex::new((0..imgs.len()).map(|_| None).collect());
        std::thread::scope(|s| {
            for pool in pools.iter().take(imgs.len()) {
                s.spawn(|| {
                    pool.install(|| loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(img) = imgs.get(i) else { break };
                        let r = self.detect_here(img);
                        results.lock().unwrap_or_else(|e| e.into_inner())[i] = Some(r);
                    })
                });
            }
        });
        results
            .into_inner()
            .unwrap_or_else(|e| e.into_inner())
            .into_iter()
            .map(|r| r.unwrap_or_else(|| Ok(Vec::new())))
            .collect()
    }
}

/// Where a [`DetectorBuilder`] takes its weights from.
#[derive(Clone, Debug)]
enum Source {
    File(PathBuf),
    Random(Box<Config>, u64),
}

/// Sets how a [`Detector`] is built: device, threads and
/// [`KernelOptions`], fixed for its lifetime. From [`Detector::builder`]
/// (a converted file) or [`Detector::random_builder`].
///
/// ```
/// use candle_radet::{detector::Detector, kernels::KernelOptions, Config};
/// let cfg = Config::with_widths(18, 8, 32, vec!["a".into()]);
/// let det = Detector::random_builder(cfg, 0)
///     .threads(1)
///     .kernel_options(KernelOptions::candle())
///     .build()?;
/// assert!(!det.kernel_options().fast);
/// # Ok::<(), candle_radet::Error>(())
/// ```
#[derive(Clone, Debug)]
pub struct DetectorBuilder {
    source: Source,
    device: Device,
    options: KernelOptions,
}

impl DetectorBuilder {
    fn new(source: Source) -> Self {
        Self {
            source,
            device: Device::Cpu,
            options: KernelOptions::default(),
        }
    }

    /// The device to run on (default: the CPU).
    pub fn device(mut self, device: &Device) -> Self {
        self.device = device.clone();
        self
    }

    /// Run on a pool of `n` threads of the detector's own (default: rayon's
    /// global pool); the same as [`KernelOptions::threads`].
    pub fn threads(mut self, n: usize) -> Self {
        self.options.threads = Some(n.max(1));
        self
    }

    /// The CPU kernels to use (default: [`KernelOptions::default`]). Set
    /// [`Self::threads`] after this, or in `opts`.
    pub fn kernel_options(mut self, opts: KernelOptions) -> Self {
        self.options = opts;
        self
    }

    /// Loads the weights and builds the network.
    pub fn build(self) -> Result<Detector> {
        let dev = &self.device;
        match self.source {
            Source::File(path) => {
                // Each tensor read when the model asks for it, straight into
                // its folded or packed form (no map of the whole file).
                let (cfg, tensors) = weights::open(&path)?;
                let vb = VarBuilder::from_backend(Box::new(tensors), DType::F32, dev.clone());
                Detector::with_options(cfg, vb, dev, &self.options)
            }
            Source::Random(cfg, seed) => {
                let vb = VarBuilder::from_backend(
                    Box::new(RandomWeights { seed }),
                    DType::F32,
                    dev.clone(),
                );
                Detector::with_options(*cfg, vb, dev, &self.options)
            }
        }
    }
}

/// Seeded random weights keyed by tensor name (see [`Detector::random`]).
struct RandomWeights {
    seed: u64,
}

impl RandomWeights {
    fn values(&self, name: &str, n: usize, fan_in: usize) -> Vec<f32> {
        // FNV-1a of the name mixed with the seed: each tensor has its own stream.
        let mut h = 0xcbf2_9ce4_8422_2325u64 ^ self.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        for b in name.bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
        let mut rng = Rng::new(h);
        let uniform = |rng: &mut Rng, lo: f32, hi: f32| lo + (hi - lo) * rng.next_f32();
        let normal = |rng: &mut Rng| {
            let u1 = rng.next_f32().max(1e-7);
            let u2 = rng.next_f32();
            (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
        };
        let is_norm = name.contains(".bn") || name.contains("downsample.1") || name.contains(".gn");
        (0..n)
            .map(|_| {
                if name.ends_with("running_var") {
                    uniform(&mut rng, 0.5, 1.5)
                } else if name.ends_with("running_mean") {
                    0.1 * normal(&mut rng)
                } else if name.ends_with(".scale") {
                    1.0
                } else if name.ends_with("atss_cls.bias") {
                    -4.595 // log(0.01 / 0.99): mmdet's prior init
                } else if is_norm && name.ends_with("weight") {
                    uniform(&mut rng, 0.2, 0.6)
                } else if name.ends_with("bias") {
                    0.01 * normal(&mut rng)
                } else {
                    (2.0 / fan_in.max(1) as f32).sqrt() * normal(&mut rng)
                }
            })
            .collect()
    }
}

impl candle_nn::var_builder::SimpleBackend for RandomWeights {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let dims = s.dims();
        let fan_in = dims.iter().skip(1).product::<usize>();
        let v = self.values(name, s.elem_count(), fan_in);
        Tensor::from_vec(v, s, dev)?.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("random weights need a shape for `{name}`")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detector_is_send_sync() {
        fn check<T: Send + Sync>() {}
        check::<Detector>();
    }
}
