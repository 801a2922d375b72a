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
//!     [--no-flip] [--skip-bad] --out runs/lmo-r50 [--resume]
//! ```
//!
//! Writes `RUN/last.safetensors` (weights, AdamW moments, iteration; for
//! `--resume`), `RUN/model.safetensors` (loads with `Detector::load`, with
//! the class names and BOP object ids of the run), `RUN/log.jsonl` (one line
//! per iteration) and `RUN/curves.png`.
//!
//! Batches are a function of `(data, batch, seed, iteration)` alone, so a
//! resumed run sees the same samples as an uninterrupted one.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use candle_radet::train::augment::AugmentConfig;
use candle_radet::train::data::{BopTrainSet, Classes, Loader, LoaderOptions, TrainDataConfig};
use candle_radet::train::net::{NetOptions, TrainNet};
use candle_radet::train::trainer::{Sampling, StepStats, Trainer, TrainerConfig};
use candle_radet::train::{batch_indices, sample_seed, SampleSource, TrainSample};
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

#[derive(Parser, Debug)]
#[command(about = "Train RADet on a BOP split")]
struct Args {
    /// BOP dataset root (holding the split directory).
    #[arg(long)]
    data: PathBuf,
    /// Split directory name (`train_pbr`, `train_real`, …).
    #[arg(long)]
    split: String,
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
    #[arg(long)]
    iters: u64,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Keep-ratio resize target, WxH.
    #[arg(long, default_value = "640x480")]
    size: String,
    /// Peak learning rate (OneCycle).
    #[arg(long, default_value_t = 4e-4)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Worker threads for the network and for the data loader each
    /// (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Validation loss every N iterations (0: never).
    #[arg(long, default_value_t = 0)]
    eval_every: u64,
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
    /// Skip unusable scenes, images and samples (counted, printed at the
    /// end) instead of stopping (default: stop at the first).
    #[arg(long)]
    skip_bad: bool,
    /// Write RUN/last.safetensors and curves.png every N iterations.
    #[arg(long, default_value_t = 50)]
    checkpoint_every: u64,
    /// Run directory.
    #[arg(long)]
    out: PathBuf,
    /// Continue from RUN/last.safetensors.
    #[arg(long)]
    resume: bool,
}

/// A loss series of the curves and its colour.
type Series = (fn(&StepStats) -> f32, [u8; 3]);

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s.split_once('x').context("--size must be WxH")?;
    Ok((
        w.parse().context("--size width")?,
        h.parse().context("--size height")?,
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
fn truncate_log(path: &Path, iter: u64) -> Result<Vec<StepStats>> {
    let Ok(f) = std::fs::File::open(path) else {
        return Ok(Vec::new());
    };
    let mut keep = String::new();
    let mut stats = Vec::new();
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
        stats.push(StepStats {
            iter: i,
            lr: f("lr"),
            loss_cls: f("loss_cls") as f32,
            loss_bbox: f("loss_bbox") as f32,
            loss_iou: f("loss_iou") as f32,
            grad_norm: f("grad_norm"),
            positives: f("positives") as f32,
        });
        keep.push_str(&line);
        keep.push('\n');
    }
    std::fs::write(path, keep).with_context(|| format!("writing {}", path.display()))?;
    Ok(stats)
}

/// Loss curves (total, cls, bbox, iou) as a PNG line chart.
fn draw_curves(path: &Path, log: &[StepStats]) -> Result<()> {
    let (w, h) = (800u32, 400u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    if log.len() >= 2 {
        let series: [Series; 4] = [
            (|s| s.total(), [0, 0, 0]),
            (|s| s.loss_cls, [200, 30, 30]),
            (|s| s.loss_bbox, [30, 30, 200]),
            (|s| s.loss_iou, [30, 150, 30]),
        ];
        let ymax = log.iter().map(|s| s.total()).fold(0f32, f32::max).max(1e-6);
        let n = log.len() as f32 - 1.0;
        for (f, c) in series {
            let pt = |i: usize| {
                let x = 20.0 + (w as f32 - 40.0) * i as f32 / n;
                let y = (h as f32 - 20.0) - (h as f32 - 40.0) * (f(&log[i]) / ymax).clamp(0.0, 1.0);
                (x, y)
            };
            for i in 1..log.len() {
                let (a, b) = (pt(i - 1), pt(i));
                let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()) as usize).max(1);
                for t in 0..=steps {
                    let u = t as f32 / steps as f32;
                    let (x, y) = (a.0 + (b.0 - a.0) * u, a.1 + (b.1 - a.1) * u);
                    if x >= 0.0 && y >= 0.0 && (x as u32) < w && (y as u32) < h {
                        img.put_pixel(x as u32, y as u32, image::Rgb(c));
                    }
                }
            }
        }
    }
    let tmp = path.with_extension("png.tmp");
    img.save_with_format(&tmp, image::ImageFormat::Png)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn main() -> Result<()> {
    let args = Args::parse();
    if let Some(t) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
            .context("thread pool")?;
    }
    if args.checkpoint_every == 0 {
        bail!("--checkpoint-every must be at least 1");
    }
    let size = parse_size(&args.size)?;
    let sampling = match args.sampling {
        SamplingArg::Mask => Sampling::Mask,
        SamplingArg::Mbd => Sampling::Mbd,
        SamplingArg::Center => Sampling::Center,
    };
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
        ..AugmentConfig::default()
    };
    let data_cfg = TrainDataConfig {
        split: args.split.clone(),
        classes: classes(&args)?,
        with_masks,
        skip_bad: args.skip_bad,
        augment,
        background_dir: args.backgrounds.clone(),
        ..TrainDataConfig::default()
    };
    let src = BopTrainSet::open(&args.data, data_cfg.clone())
        .with_context(|| format!("opening {}/{}", args.data.display(), args.split))?;
    let st = src.stats();
    eprintln!(
        "{}: {} images, {} instances",
        args.data.display(),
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
    let opts = match args.preset {
        Preset::Small => NetOptions::scratch(),
        Preset::R50 => NetOptions::fine_tune(),
    };
    let mut net = match &args.init {
        Some(p) => {
            TrainNet::load(p, opts, &dev).with_context(|| format!("loading {}", p.display()))?
        }
        None => {
            let cfg = match args.preset {
                Preset::Small => Config::small(names.clone()),
                Preset::R50 => Config::r50(names.clone()),
            };
            TrainNet::init(&cfg, args.seed, opts, &dev)?
        }
    };
    if net.config().classes.len() != names.len() {
        bail!(
            "the initial weights have {} classes, the run {}",
            net.config().classes.len(),
            names.len()
        );
    }
    net.set_classes(&cats, args.dataset.clone())?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let last = args.out.join("last.safetensors");
    let tc = TrainerConfig {
        lr: args.lr,
        ..TrainerConfig::new(sampling, args.iters, args.seed)
    };
    let mut trainer = Trainer::new(net, tc);
    let log_path = args.out.join("log.jsonl");
    let mut log: Vec<StepStats> = Vec::new();
    if args.resume {
        trainer
            .resume(&last)
            .with_context(|| format!("resuming from {}", last.display()))?;
        // The checkpoint holds the weights; the metadata is this run's.
        trainer.net.set_classes(&cats, args.dataset.clone())?;
        log = truncate_log(&log_path, trainer.iter)?;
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
        });
        if let Some(v) = &val {
            if args.eval_every > 0 && (it + 1).is_multiple_of(args.eval_every) {
                let vb = batch(v, args.batch, args.seed ^ 0x5A1, 0)?;
                let e = trainer.evaluate(&vb)?;
                line["val_loss"] = serde_json::json!(e.total());
            }
        }
        writeln!(logf, "{line}").context("writing log.jsonl")?;
        bar.set_message(format!("loss {:.3} lr {:.2e}", s.total(), s.lr));
        bar.inc(1);
        log.push(s);
        if trainer.iter.is_multiple_of(args.checkpoint_every) || trainer.iter == args.iters {
            trainer.save_checkpoint(&last)?;
            draw_curves(&args.out.join("curves.png"), &log)?;
        }
    }
    bar.finish();
    trainer.net.save(&args.out.join("model.safetensors"))?;
    draw_curves(&args.out.join("curves.png"), &log)?;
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
    eprintln!("wrote {}", args.out.display());
    Ok(())
}
