//! Train RADet on a BOP training split (the official training step; see
//! `candle_radet::train`), fed by the official augmentation
//! (`train::data::BopTrainSet` + `train::data::Loader`).
//!
//! ```text
//! cargo run --release --example train -- --data DIR --split train_pbr --preset small \
//!     --dataset lmo --sampling mask --iters 2000 --batch 8 --out runs/lmo-small
//! cargo run --release --example train -- --data DIR --split train_pbr --preset r50 \
//!     --init weights/lmo.safetensors --dataset lmo --sampling mask --iters 1000 --batch 2 \
//!     [--val-data DIR --val-split test --eval-every 200] [--size 640x480] [--lr 4e-4] \
//!     [--seed 0] [--threads N] [--backgrounds DIR --background-p 0.3] [--no-colour] \
//!     [--no-flip] [--zoom 0.8,1.25] [--unclipped-boxes] [--skip-bad] [--val-images 200] [--half] \
//!     --out runs/lmo-r50 [--resume]
//! ```
//!
//! Writes `RUN/last.safetensors` (weights, AdamW moments, iteration; for
//! `--resume`), `RUN/model.safetensors` (loads with `Detector::load`, with
//! the class names and BOP object ids of the run), `RUN/log.jsonl` (one line
//! per iteration; `val_loss`, `val_ap`, `val_ap50` at evaluations) and
//! `RUN/curves.png` (losses and validation AP).
//!
//! Batches are a function of `(data, batch, seed, iteration)` alone, so a
//! resumed run sees the same samples as an uninterrupted one.
//!
//! ```text
//! cargo run --release --example train -- --bench --preset small --batch 8 --size 320x320 \
//!     --iters 5 --warmup 2 [--json OUT.json]
//! ```
//!
//! times the training step on random data instead (see `bench`).

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use candle_radet::bop::{self, BopDataset, GtOptions};
use candle_radet::eval::CocoGt;
use candle_radet::train::augment::AugmentConfig;
use candle_radet::train::data::{BopTrainSet, Classes, Loader, LoaderOptions, TrainDataConfig};
use candle_radet::train::net::{NetOptions, TrainNet};
use candle_radet::train::trainer::{Sampling, StageTimes, StepStats, Trainer, TrainerConfig};
use candle_radet::train::{batch_indices, sample_seed, splitmix64, SampleSource, TrainSample};
use candle_radet::weights::Dtype;
use candle_radet::Config;
use clap::{Parser, ValueEnum};
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Preset {
    /// ResNet-18 base 32, FPN/head 64, from scratch (batch-statistics BN).
    Small,
    /// The released R50 configuration, fine-tuned (frozen BN, stem + layer1 frozen).
    R50,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum SamplingArg {
    Mask,
    Mbd,
    Center,
}

impl From<SamplingArg> for Sampling {
    fn from(s: SamplingArg) -> Self {
        match s {
            SamplingArg::Mask => Sampling::Mask,
            SamplingArg::Mbd => Sampling::Mbd,
            SamplingArg::Center => Sampling::Center,
        }
    }
}

impl Preset {
    /// The architecture for `classes`.
    fn config(self, classes: Vec<String>) -> Config {
        match self {
            Preset::Small => Config::small(classes),
            Preset::R50 => Config::r50(classes),
        }
    }

    /// How the network trains: from scratch or fine-tuning.
    fn options(self) -> NetOptions {
        match self {
            Preset::Small => NetOptions::scratch(),
            Preset::R50 => NetOptions::fine_tune(),
        }
    }
}

#[derive(Parser, Debug)]
#[command(about = "Train RADet on a BOP split")]
struct Args {
    /// BOP dataset root (holding the split directory).
    #[arg(long, required_unless_present = "bench")]
    data: Option<PathBuf>,
    /// Split directory name (`train_pbr`, `train_real`, …).
    #[arg(long, required_unless_present = "bench")]
    split: Option<String>,
    /// Validation dataset root (read without random augmentation).
    #[arg(long)]
    val_data: Option<PathBuf>,
    /// Validation split.
    #[arg(long)]
    val_split: Option<String>,
    #[arg(long, value_enum, default_value = "small")]
    preset: Preset,
    /// Initial weights (a converted or trained `.safetensors`).
    #[arg(long)]
    init: Option<PathBuf>,
    /// BOP dataset preset for the classes (`lmo`, `tless`, …). Default
    /// (neither this nor --classes): the dataset's `objects.json`.
    #[arg(long, conflicts_with = "classes")]
    dataset: Option<String>,
    /// Classes as BOP object ids, optionally named: `1,5,6` or `1:ape,5:can`.
    #[arg(long)]
    classes: Option<String>,
    #[arg(long, value_enum, default_value = "mask")]
    sampling: SamplingArg,
    /// Iterations to train to (with --bench: timed iterations).
    #[arg(long)]
    iters: u64,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Keep-ratio resize target, WxH.
    #[arg(long, default_value = "640x480")]
    size: String,
    /// The input size written into the model for inference (and used by
    /// the validation), WxH; default: --size. Choose it on a validation
    /// split: the default model, trained at 320x240, scores best at 400x300.
    #[arg(long)]
    test_size: Option<String>,
    /// Peak learning rate (OneCycle).
    #[arg(long, default_value_t = 4e-4)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Worker threads for the network and for the data loader each
    /// (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Validation loss and COCO AP every N iterations (0: never).
    #[arg(long, default_value_t = 0)]
    eval_every: u64,
    /// Validation images scored for AP at each evaluation (evenly spaced
    /// over the split; 0: all).
    #[arg(long, default_value_t = 200)]
    val_images: usize,
    /// Store RUN/model.safetensors in f16 (half the size).
    #[arg(long)]
    half: bool,
    /// Folder of background images for the random background (default: off).
    #[arg(long)]
    backgrounds: Option<PathBuf>,
    /// Probability of the random background (with --backgrounds; needs masks).
    #[arg(long, default_value_t = 0.3)]
    background_p: f64,
    /// Switch off the CosyPose colour augmentation (default: on, p 0.8).
    #[arg(long)]
    no_colour: bool,
    /// Switch off the horizontal flip (default: on, p 0.5).
    #[arg(long)]
    no_flip: bool,
    /// Random zoom after the resize, factor drawn from LO,HI (e.g.
    /// 0.8,1.25): crops or pads back to the training size (default: off;
    /// not in the official pipeline).
    #[arg(long)]
    zoom: Option<String>,
    /// Keep boxes past the image border (amodal, as `synth` scores them)
    /// instead of clipping them (mmdet's `bbox_clip_border`), and write
    /// `clip_border = false` into the model so that it reports them.
    #[arg(long)]
    unclipped_boxes: bool,
    /// Skip unusable scenes, images and samples (counted, printed at the
    /// end) instead of stopping (default: stop at the first).
    #[arg(long)]
    skip_bad: bool,
    /// Write RUN/last.safetensors and curves.png every N iterations.
    #[arg(long, default_value_t = 50)]
    checkpoint_every: u64,
    /// Run directory.
    #[arg(long, required_unless_present = "bench")]
    out: Option<PathBuf>,
    /// Continue from RUN/last.safetensors.
    #[arg(long)]
    resume: bool,
    /// Time the training step on random data instead of training (see
    /// `bench`): prints one JSON line.
    #[arg(long)]
    bench: bool,
    /// With --bench: untimed iterations first.
    #[arg(long, default_value_t = 2)]
    warmup: u64,
    /// With --bench: also write the JSON line here.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// A loss series of the curves.
type Series = fn(&StepStats) -> f32;
/// A validation series of the curves.
type ValSeries = fn(&ValPoint) -> f64;

/// Validation COCO AP and AP50 after an iteration.
#[derive(Clone, Copy, Debug)]
struct ValPoint {
    iter: u64,
    ap: f64,
    ap50: f64,
}

/// The images of a validation split scored for AP, and their ground truth.
struct ValAp {
    ds: BopDataset,
    images: Vec<(u32, u32)>,
    gt: CocoGt,
}

impl ValAp {
    fn open(root: &Path, split: &str, n: usize, cats: &[(u32, String)]) -> Result<Self> {
        let ds = BopDataset::open(root, split)
            .with_context(|| format!("opening {}/{split}", root.display()))?;
        let all = ds.all_images()?;
        let images: Vec<(u32, u32)> = if n == 0 || n >= all.len() {
            all
        } else {
            (0..n).map(|i| all[i * all.len() / n]).collect()
        };
        let gt = ds
            .coco_gt(
                &images,
                &GtOptions {
                    categories: cats.to_vec(),
                    ..GtOptions::default()
                },
            )
            .context("building the validation ground truth")?;
        Ok(Self { ds, images, gt })
    }

    /// COCO AP and AP50 of the network's current weights (folded for
    /// inference exactly as a saved model would be).
    fn score(&self, net: &TrainNet) -> Result<(f64, f64)> {
        let e = bop::score_detector(&net.detector()?, &self.ds, &self.images, &self.gt)?;
        Ok((e.stats.ap, e.stats.ap50))
    }
}

/// `--zoom LO,HI`: positive factors, `LO <= HI`.
fn parse_zoom(s: &str) -> Result<(f64, f64)> {
    let (lo, hi) = s.split_once(',').context("--zoom must be LO,HI")?;
    let (lo, hi): (f64, f64) = (
        lo.trim().parse().context("--zoom LO")?,
        hi.trim().parse().context("--zoom HI")?,
    );
    if !(lo > 0.0 && lo <= hi && hi.is_finite()) {
        bail!("--zoom {s}: need 0 < LO <= HI");
    }
    Ok((lo, hi))
}

/// `WxH` of option `flag`.
fn parse_size(s: &str, flag: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once('x')
        .with_context(|| format!("{flag} must be WxH"))?;
    Ok((
        w.parse().with_context(|| format!("{flag} width"))?,
        h.parse().with_context(|| format!("{flag} height"))?,
    ))
}

/// The run's classes: `--dataset`, `--classes`, or `None` for `objects.json`.
fn classes(args: &Args) -> Result<Option<Classes>> {
    if let Some(d) = &args.dataset {
        return Ok(Some(Classes::preset(d)?));
    }
    if let Some(c) = &args.classes {
        return Ok(Some(
            Classes::parse_list(c).with_context(|| format!("--classes {c}"))?,
        ));
    }
    Ok(None)
}

fn batch(src: &dyn SampleSource, n: usize, seed: u64, iter: u64) -> Result<Vec<TrainSample>> {
    batch_indices(src.len(), n, seed, iter)
        .into_par_iter()
        .enumerate()
        .map(|(k, i)| {
            src.sample(i, sample_seed(seed, iter, k))
                .map_err(anyhow::Error::from)
        })
        .collect()
}

/// Keeps the lines of `log.jsonl` for iterations before `iter` (a killed run
/// may have logged past its last checkpoint) and returns them for the curves.
fn truncate_log(path: &Path, iter: u64) -> Result<(Vec<StepStats>, Vec<ValPoint>)> {
    let Ok(f) = std::fs::File::open(path) else {
        return Ok((Vec::new(), Vec::new()));
    };
    let mut keep = String::new();
    let mut stats = Vec::new();
    let mut val = Vec::new();
    for line in std::io::BufReader::new(f).lines() {
        let line = line.with_context(|| format!("reading {}", path.display()))?;
        let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) else {
            continue; // a line cut by the kill
        };
        let Some(i) = v["iter"].as_u64() else {
            continue;
        };
        if i >= iter {
            continue;
        }
        let f = |k: &str| v[k].as_f64().unwrap_or(0.0);
        if let (Some(ap), Some(ap50)) = (v["val_ap"].as_f64(), v["val_ap50"].as_f64()) {
            val.push(ValPoint { iter: i, ap, ap50 });
        }
        stats.push(StepStats {
            iter: i,
            lr: f("lr"),
            loss_cls: f("loss_cls") as f32,
            loss_bbox: f("loss_bbox") as f32,
            loss_iou: f("loss_iou") as f32,
            grad_norm: f("grad_norm"),
            positives: f("positives") as f32,
            timing: StageTimes::default(),
        });
        keep.push_str(&line);
        keep.push('\n');
    }
    std::fs::write(path, keep).with_context(|| format!("writing {}", path.display()))?;
    Ok((stats, val))
}

/// Loss curves (total black, cls red, bbox blue, iou green; scaled to the
/// largest total) and validation AP (orange) and AP50 (purple) on a 0-1
/// scale, over iterations, as a PNG line chart.
fn draw_curves(path: &Path, log: &[StepStats], val: &[ValPoint]) -> Result<()> {
    use candle_radet::draw::chart::{line_chart, Chart, Line};
    let ymax = log.iter().map(|s| s.total()).fold(0f32, f32::max).max(1e-6) as f64;
    let losses: [(&str, Series, [u8; 3]); 4] = [
        ("loss", |s| s.total(), [0, 0, 0]),
        ("cls", |s| s.loss_cls, [200, 30, 30]),
        ("bbox", |s| s.loss_bbox, [30, 30, 200]),
        ("iou", |s| s.loss_iou, [30, 150, 30]),
    ];
    let mut lines: Vec<Line> = losses
        .iter()
        .map(|&(label, f, color)| Line {
            label: label.into(),
            color,
            points: log
                .iter()
                .map(|s| (s.iter as f64, f(s) as f64 / ymax))
                .collect(),
        })
        .collect();
    let aps: [(&str, ValSeries, [u8; 3]); 2] = [
        ("val AP", |v| v.ap, [240, 140, 0]),
        ("val AP50", |v| v.ap50, [140, 40, 180]),
    ];
    lines.extend(aps.iter().map(|&(label, f, color)| Line {
        label: label.into(),
        color,
        points: val.iter().map(|v| (v.iter as f64, f(v))).collect(),
    }));
    let chart = Chart {
        title: format!("losses / {ymax:.2}, AP 0-1"),
        x_label: "iteration".into(),
        y_max: 1.0,
        lines,
    };
    candle_radet::draw::save_png(&line_chart(&chart, 800, 400), path)
        .with_context(|| format!("writing {}", path.display()))
}

/// `--bench`: the training step's speed on random data, the counterpart of
/// the PyTorch anchor (`train_torch.py`, same preset, batch and size flags).
///
/// Each sample is a random image with six random boxes and their visible
/// masks, trained through the full [`Trainer::step`] (targets, forward, the
/// three losses, backward, clipping, AdamW); the anchor's step skips the
/// assignment and draws 60 random positives, so this side does strictly
/// more work. Prints one JSON line: median seconds per iteration, images/s,
/// peak RSS and the median time of each stage.
fn bench(args: &Args) -> Result<()> {
    if args.iters == 0 || args.batch == 0 {
        bail!("--iters and --batch must be at least 1");
    }
    let (w, h) = parse_size(&args.size, "--size")?;
    let names: Vec<String> = match classes(args)? {
        Some(c) => c.pairs().iter().map(|p| p.1.clone()).collect(),
        None => (0..8).map(|i| format!("class_{i}")).collect(),
    };
    let n_classes = names.len();
    let cfg = args.preset.config(names);
    let net = TrainNet::init(&cfg, args.seed, args.preset.options(), &Device::Cpu)?;
    let params: usize = net
        .parameter_names()
        .iter()
        .filter_map(|n| net.var(n))
        .map(|v| v.as_tensor().elem_count())
        .sum();
    let sampling = Sampling::from(args.sampling);
    let total = args.warmup + args.iters;
    let mut trainer = Trainer::new(net, TrainerConfig::new(sampling, total, args.seed));
    let mut secs = Vec::new();
    let mut stages: Vec<StageTimes> = Vec::new();
    for i in 0..total {
        let batch: Vec<TrainSample> = (0..args.batch)
            .map(|k| random_sample(w, h, n_classes, sample_seed(args.seed, i, k)))
            .collect();
        let t0 = std::time::Instant::now();
        let s = trainer
            .step(&batch)
            .with_context(|| format!("iteration {i}"))?;
        let t = t0.elapsed().as_secs_f64();
        eprintln!("iteration {i}: {t:.3} s, loss {:.4}", s.total());
        if i >= args.warmup {
            secs.push(t);
            stages.push(s.timing);
        }
    }
    let med = median(secs);
    let stage = |f: fn(&StageTimes) -> f64| median(stages.iter().map(f).collect());
    let line = serde_json::json!({
        "preset": format!("{:?}", args.preset).to_lowercase(),
        "batch": args.batch,
        "size": args.size,
        "params": params,
        "threads": rayon::current_num_threads(),
        "median_s": med,
        "images_per_s": args.batch as f64 / med,
        "peak_rss_mb": peak_rss_mb(),
        "stage_s": {
            "targets": stage(|s| s.targets),
            "forward": stage(|s| s.forward),
            "backward": stage(|s| s.backward),
            "optimizer": stage(|s| s.optimizer),
        },
    });
    println!("{line}");
    if let Some(p) = &args.json {
        std::fs::write(p, format!("{line}\n"))
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// A random sample: uniform noise, six boxes, each visible but for a cut-out.
fn random_sample(w: u32, h: u32, classes: usize, seed: u64) -> TrainSample {
    let mut s = seed;
    let mut next = move || {
        s = splitmix64(s);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let image = image::RgbImage::from_fn(w, h, |_, _| {
        image::Rgb([0, 1, 2].map(|_| (next() * 255.0) as u8))
    });
    let mut boxes = Vec::new();
    let mut labels = Vec::new();
    let mut masks = Vec::new();
    for _ in 0..6 {
        let bw = (0.15 + 0.35 * next()) * w as f64;
        let bh = (0.15 + 0.35 * next()) * h as f64;
        let x1 = next() * (w as f64 - bw);
        let y1 = next() * (h as f64 - bh);
        let b = [x1 as f32, y1 as f32, (x1 + bw) as f32, (y1 + bh) as f32];
        let (cx, cy) = (x1 + next() * bw, y1 + next() * bh);
        let mask = image::GrayImage::from_fn(w, h, |x, y| {
            let (x, y) = (x as f64 + 0.5, y as f64 + 0.5);
            let inside = x >= x1 && x < x1 + bw && y >= y1 && y < y1 + bh;
            let cut = x >= cx && y >= cy;
            image::Luma([if inside && !cut { 255 } else { 0 }])
        });
        boxes.push(b);
        labels.push((next() * classes as f64) as usize % classes);
        masks.push(mask);
    }
    TrainSample {
        image,
        boxes,
        labels,
        masks: Some(masks),
        source: format!("random/{seed}"),
    }
}

fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: f64 = s
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// glibc's malloc returns freed blocks to the system above thresholds it
/// adapts at run time, and the training step frees and allocates the same
/// activation-sized buffers (up to 26 MB at 320x320) every iteration: with
/// the defaults, some of them are unmapped and fault back in each time
/// (page faults and TLB shootdowns were about a tenth of a step's profile).
/// With the mmap threshold fixed at glibc's largest (32 MB) and trimming
/// only above 1 GB, the step ran 1.04x faster when the machine was calm
/// and about 1.2x when it was noisy, at the same peak RSS (AMD Zen 5,
/// alternating runs; docs/training.md); inference gained nothing. The
/// setting is process-wide, so the binary makes it, not the library;
/// setting `GLIBC_TUNABLES` leaves the allocator as that says.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("GLIBC_TUNABLES").is_none() {
        // SAFETY: mallopt only sets two allocator parameters; `main` calls
        // this first, before any other thread exists.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        }
    }
}

/// candle runs elementwise ops of 64K+ elements on a pool of its own
/// threads, whose worker spins for a while after each op; in the training
/// step those ops are mostly candle's sums of the gradients of tensors used
/// twice, and the spinning worker competed with the step's rayon threads
/// for the cores (about a tenth of a step's profile). On the calling thread
/// alone (`CANDLE_NUM_THREADS=1`) the step ran a median 1.05x faster
/// (24 alternating runs, faster in 15; AMD Zen 5, docs/training.md). The
/// setting is process-wide, so the binary makes it, unless it is set.
fn candle_ops_on_the_calling_thread() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // Before any candle op (the pool is made on first use) and any
        // other thread.
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

fn main() -> Result<()> {
    keep_freed_memory();
    candle_ops_on_the_calling_thread();
    let args = Args::parse();
    if let Some(t) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
            .context("thread pool")?;
    }
    if args.bench {
        return bench(&args);
    }
    let (Some(data), Some(split), Some(out)) = (&args.data, &args.split, &args.out) else {
        bail!("--data, --split and --out are required");
    };
    if args.checkpoint_every == 0 {
        bail!("--checkpoint-every must be at least 1");
    }
    let size = parse_size(&args.size, "--size")?;
    let sampling = Sampling::from(args.sampling);
    // Masks drive mask sampling and the random background.
    let with_masks = matches!(sampling, Sampling::Mask) || args.backgrounds.is_some();
    let augment = AugmentConfig {
        size,
        background_prob: if args.backgrounds.is_some() {
            args.background_p
        } else {
            0.0
        },
        color: if args.no_colour {
            None
        } else {
            AugmentConfig::default().color
        },
        flip_prob: if args.no_flip { 0.0 } else { 0.5 },
        zoom: args.zoom.as_deref().map(parse_zoom).transpose()?,
        clip_boxes: !args.unclipped_boxes,
        ..AugmentConfig::default()
    };
    let data_cfg = TrainDataConfig {
        split: split.clone(),
        classes: classes(&args)?,
        with_masks,
        skip_bad: args.skip_bad,
        augment,
        background_dir: args.backgrounds.clone(),
        ..TrainDataConfig::default()
    };
    let src = BopTrainSet::open(data, data_cfg.clone())
        .with_context(|| format!("opening {}/{}", data.display(), split))?;
    let st = src.stats();
    eprintln!(
        "{}: {} images, {} instances",
        data.display(),
        st.images,
        st.instances
    );
    let open_skipped = st.skipped.clone();
    let cats = src.classes().pairs().to_vec();
    let names: Vec<String> = cats.iter().map(|(_, n)| n.clone()).collect();
    let val = match (&args.val_data, &args.val_split) {
        (Some(d), Some(s)) => {
            let cfg = TrainDataConfig {
                split: s.clone(),
                classes: Some(src.classes().clone()),
                background_dir: None,
                augment: AugmentConfig {
                    size,
                    ..AugmentConfig::none()
                },
                ..data_cfg.clone()
            };
            Some(
                BopTrainSet::open(d, cfg)
                    .with_context(|| format!("opening {}/{s}", d.display()))?,
            )
        }
        (None, None) => None,
        _ => bail!("--val-data and --val-split go together"),
    };
    let dev = Device::Cpu;
    let opts = args.preset.options();
    let mut net = match &args.init {
        Some(p) => {
            TrainNet::load(p, opts, &dev).with_context(|| format!("loading {}", p.display()))?
        }
        None => TrainNet::init(&args.preset.config(names.clone()), args.seed, opts, &dev)?,
    };
    if net.config().classes.len() != names.len() {
        bail!(
            "the initial weights have {} classes, the run {}",
            net.config().classes.len(),
            names.len()
        );
    }
    // The run's metadata (a resumed checkpoint holds only tensors).
    net.set_classes(&cats, args.dataset.clone())?;
    let test_size = match &args.test_size {
        Some(t) => parse_size(t, "--test-size")?,
        None => size,
    };
    net.set_input_size(test_size);
    net.set_clip_border(!args.unclipped_boxes);
    let val_ap = match (&args.val_data, &args.val_split) {
        (Some(d), Some(s)) if args.eval_every > 0 => {
            Some(ValAp::open(d, s, args.val_images, &cats)?)
        }
        _ => None,
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let last = out.join("last.safetensors");
    let tc = TrainerConfig {
        lr: args.lr,
        ..TrainerConfig::new(sampling, args.iters, args.seed)
    };
    let mut trainer = Trainer::new(net, tc);
    let log_path = out.join("log.jsonl");
    let mut log: Vec<StepStats> = Vec::new();
    let mut val_log: Vec<ValPoint> = Vec::new();
    if args.resume {
        trainer
            .resume(&last)
            .with_context(|| format!("resuming from {}", last.display()))?;
        (log, val_log) = truncate_log(&log_path, trainer.iter)?;
        eprintln!("resumed at iteration {}", trainer.iter);
    } else if log_path.exists() {
        std::fs::remove_file(&log_path)
            .with_context(|| format!("removing the old {}", log_path.display()))?;
    }
    let mut logf = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let src: Arc<dyn SampleSource> = Arc::new(src);
    let mut loader = Loader::with_options(
        src,
        args.batch,
        args.seed,
        trainer.iter,
        args.threads.unwrap_or(0),
        LoaderOptions {
            skip_bad: args.skip_bad,
            ..LoaderOptions::default()
        },
    )?;
    let bar = indicatif::ProgressBar::new(args.iters);
    bar.set_position(trainer.iter);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} {elapsed_precise} eta {eta} {msg}",
        )
        .expect("template"),
    );
    while trainer.iter < args.iters {
        let it = trainer.iter;
        let samples = loader
            .next()
            .context("the loader stopped")?
            .with_context(|| format!("loading the batch of iteration {it}"))?;
        let t0 = std::time::Instant::now();
        let s = trainer
            .step(&samples)
            .with_context(|| format!("iteration {it}"))?;
        let secs = t0.elapsed().as_secs_f64();
        let mut line = serde_json::json!({
            "iter": s.iter, "lr": s.lr, "loss_cls": s.loss_cls, "loss_bbox": s.loss_bbox,
            "loss_iou": s.loss_iou, "loss": s.total(), "grad_norm": s.grad_norm,
            "positives": s.positives, "seconds": secs,
            "images_per_s": samples.len() as f64 / secs.max(1e-9),
            "stage_s": {
                "targets": s.timing.targets, "forward": s.timing.forward,
                "backward": s.timing.backward, "optimizer": s.timing.optimizer,
            },
        });
        if let Some(v) = &val {
            if args.eval_every > 0 && (it + 1).is_multiple_of(args.eval_every) {
                let vb = batch(v, args.batch, args.seed ^ 0x5A1, 0)?;
                let e = trainer.evaluate(&vb)?;
                line["val_loss"] = serde_json::json!(e.total());
                if let Some(v) = &val_ap {
                    bar.set_message(format!("scoring {} validation images", v.images.len()));
                    let (ap, ap50) = v
                        .score(&trainer.net)
                        .with_context(|| format!("validation AP after iteration {it}"))?;
                    line["val_ap"] = serde_json::json!(ap);
                    line["val_ap50"] = serde_json::json!(ap50);
                    val_log.push(ValPoint { iter: it, ap, ap50 });
                }
            }
        }
        writeln!(logf, "{line}").context("writing log.jsonl")?;
        bar.set_message(format!(
            "cls {:.3} bbox {:.3} iou {:.3} lr {:.2e} {:.1} img/s",
            s.loss_cls,
            s.loss_bbox,
            s.loss_iou,
            s.lr,
            samples.len() as f64 / secs.max(1e-9)
        ));
        bar.inc(1);
        log.push(s);
        if trainer.iter.is_multiple_of(args.checkpoint_every) || trainer.iter == args.iters {
            trainer.save_checkpoint(&last)?;
            draw_curves(&out.join("curves.png"), &log, &val_log)?;
        }
    }
    bar.finish();
    let dtype = if args.half { Dtype::F16 } else { Dtype::F32 };
    trainer.net.save_as(&out.join("model.safetensors"), dtype)?;
    draw_curves(&out.join("curves.png"), &log, &val_log)?;
    if loader.skipped() > 0 {
        eprintln!("skipped {} samples:", loader.skipped());
        for m in loader.skip_messages() {
            eprintln!("  {m}");
        }
    }
    if !open_skipped.is_empty() {
        eprintln!("skipped while indexing: {}", open_skipped.len());
        for m in &open_skipped {
            eprintln!("  {m}");
        }
    }
    eprintln!("wrote {}", out.display());
    Ok(())
}
