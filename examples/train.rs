//! Train RADet on a BOP training split (the official training step; see
//! `candle_radet::train`).
//!
//! ```text
//! cargo run --release --example train -- --data DIR --split train_pbr --preset small \
//!     --dataset lmo --sampling mask --iters 2000 --batch 8 --out runs/lmo-small
//! cargo run --release --example train -- --data DIR --split train_pbr --preset r50 \
//!     --init weights/lmo.safetensors --dataset lmo --sampling mask --iters 1000 --batch 2 \
//!     [--val-data DIR --val-split test --eval-every 200] [--size 640x480] [--lr 4e-4] \
//!     [--seed 0] [--threads N] --out runs/lmo-r50 [--resume]
//! ```
//!
//! Writes `RUN/last.safetensors` (weights, AdamW moments, iteration; for
//! `--resume`), `RUN/model.safetensors` (loads with `Detector::load`),
//! `RUN/log.jsonl` (one line per iteration) and `RUN/curves.png`.
//!
//! The samples here are the split's images with their amodal boxes and
//! visible masks, resized like the official pipeline, without its random
//! augmentation (background swap, colour, flip).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use candle_radet::bop::BopDataset;
use candle_radet::train::net::{NetOptions, TrainNet};
use candle_radet::train::prep::resize_keep_ratio;
use candle_radet::train::trainer::{Sampling, StepStats, Trainer, TrainerConfig};
use candle_radet::train::{batch_indices, sample_seed, SampleSource, TrainSample};
use candle_radet::{presets, Config};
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
    /// Validation dataset root.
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
    /// BOP dataset preset for the classes (`lmo`, `tless`, …).
    #[arg(long, conflicts_with = "classes")]
    dataset: Option<String>,
    /// Classes as BOP object ids (`1,5,6`) or names (ids 1..n).
    #[arg(long, value_delimiter = ',')]
    classes: Option<Vec<String>>,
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
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Validation loss every N iterations (0: never).
    #[arg(long, default_value_t = 0)]
    eval_every: u64,
    /// Run directory.
    #[arg(long)]
    out: PathBuf,
    /// Continue from RUN/last.safetensors.
    #[arg(long)]
    resume: bool,
}

/// One image's usable instances: (instance index, label, amodal xyxy box).
type Instances = Vec<(usize, usize, [f32; 4])>;

/// A loss series of the curves and its colour.
type Series = (fn(&StepStats) -> f32, [u8; 3]);

/// A BOP split's images with their boxes and visible masks.
struct BopSource {
    ds: BopDataset,
    /// (scene, image, [(instance, label, xyxy)]).
    items: Vec<(u32, u32, Instances)>,
    size: (u32, u32),
    cats: Vec<(u32, String)>,
    masks: bool,
}

impl BopSource {
    fn open(
        root: &Path,
        split: &str,
        cats: &[(u32, String)],
        size: (u32, u32),
        masks: bool,
    ) -> Result<Self> {
        let ds = BopDataset::open(root, split)
            .with_context(|| format!("opening {}/{split}", root.display()))?;
        let mut items = Vec::new();
        for &sc in ds.scene_ids() {
            let scene = ds.load_scene(sc)?;
            for (&im, insts) in &scene.gt {
                let mut v = Vec::new();
                for (k, g) in insts.iter().enumerate() {
                    let Some(label) = cats.iter().position(|(id, _)| *id == g.obj_id) else {
                        continue;
                    };
                    let Some(b) = g.bbox_obj else { continue };
                    // The official configs keep objects at least 10% visible.
                    if g.visib_fract.unwrap_or(1.0) < 0.1 || b[2] <= 0.0 || b[3] <= 0.0 {
                        continue;
                    }
                    v.push((
                        k,
                        label,
                        [
                            b[0] as f32,
                            b[1] as f32,
                            (b[0] + b[2]) as f32,
                            (b[1] + b[3]) as f32,
                        ],
                    ));
                }
                if !v.is_empty() {
                    items.push((sc, im, v));
                }
            }
        }
        if items.is_empty() {
            bail!(
                "{}/{split}: no image with an object of the chosen classes",
                root.display()
            );
        }
        Ok(Self {
            ds,
            items,
            size,
            cats: cats.to_vec(),
            masks,
        })
    }
}

impl SampleSource for BopSource {
    fn len(&self) -> usize {
        self.items.len()
    }
    fn sample(&self, index: usize, _seed: u64) -> candle_radet::Result<TrainSample> {
        let (sc, im, insts) = &self.items[index];
        let img = candle_radet::preprocess::to_rgb8(&self.ds.load_image(*sc, *im)?);
        let (w, h) = (img.width() as f32, img.height() as f32);
        let boxes: Vec<[f32; 4]> = insts
            .iter()
            .map(|(_, _, b)| {
                [
                    b[0].clamp(0.0, w),
                    b[1].clamp(0.0, h),
                    b[2].clamp(0.0, w),
                    b[3].clamp(0.0, h),
                ]
            })
            .collect();
        let masks = if self.masks {
            let mut ms = Vec::new();
            for (k, _, _) in insts {
                let p = self.ds.mask_visib_path(*sc, *im, *k);
                let m = image::open(&p)
                    .map_err(|e| candle_radet::Error::Train(format!("{}: {e}", p.display())))?
                    .to_luma8();
                ms.push(m);
            }
            Some(ms)
        } else {
            None
        };
        let r = resize_keep_ratio(&img, &boxes, masks.as_deref(), self.size)?;
        // Boxes that clipping emptied cannot be learned from.
        let keep: Vec<usize> = (0..r.boxes.len())
            .filter(|&i| r.boxes[i][2] > r.boxes[i][0] && r.boxes[i][3] > r.boxes[i][1])
            .collect();
        Ok(TrainSample {
            image: r.image,
            boxes: keep.iter().map(|&i| r.boxes[i]).collect(),
            labels: keep.iter().map(|&i| insts[i].1).collect(),
            masks: r
                .masks
                .map(|m| keep.iter().map(|&i| m[i].clone()).collect()),
            source: format!("{}/{sc:06}/{im:06}", self.ds.root().display()),
        })
    }
    fn categories(&self) -> Vec<(u32, String)> {
        self.cats.clone()
    }
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s.split_once('x').context("--size must be WxH")?;
    Ok((
        w.parse().context("--size width")?,
        h.parse().context("--size height")?,
    ))
}

fn categories(args: &Args) -> Result<Vec<(u32, String)>> {
    if let Some(d) = &args.dataset {
        let p = presets::preset(d)
            .with_context(|| format!("unknown dataset `{d}` (one of {:?})", presets::DATASETS))?;
        return Ok(p.category_ids.into_iter().zip(p.classes).collect());
    }
    if let Some(c) = &args.classes {
        let all_ids = c.iter().all(|s| s.parse::<u32>().is_ok());
        return Ok(c
            .iter()
            .enumerate()
            .map(|(i, s)| {
                (
                    if all_ids {
                        s.parse().unwrap()
                    } else {
                        i as u32 + 1
                    },
                    s.clone(),
                )
            })
            .collect());
    }
    bail!("give --dataset NAME or --classes a,b,c")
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
    let size = parse_size(&args.size)?;
    let cats = categories(&args)?;
    let names: Vec<String> = cats.iter().map(|(_, n)| n.clone()).collect();
    let sampling = match args.sampling {
        SamplingArg::Mask => Sampling::Mask,
        SamplingArg::Mbd => Sampling::Mbd,
        SamplingArg::Center => Sampling::Center,
    };
    let needs_masks = matches!(sampling, Sampling::Mask);
    let src = BopSource::open(&args.data, &args.split, &cats, size, needs_masks)?;
    let val = match (&args.val_data, &args.val_split) {
        (Some(d), Some(s)) => Some(BopSource::open(d, s, &cats, size, needs_masks)?),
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
            let mut cfg = match args.preset {
                Preset::Small => Config::small(names.clone()),
                Preset::R50 => Config::r50(names.clone()),
            };
            cfg.category_ids = Some(cats.iter().map(|(i, _)| *i).collect());
            cfg.dataset = args.dataset.clone();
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
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let last = args.out.join("last.safetensors");
    let tc = TrainerConfig {
        lr: args.lr,
        ..TrainerConfig::new(sampling, args.iters, args.seed)
    };
    let _ = &mut net;
    let mut trainer = Trainer::new(net, tc);
    let mut log: Vec<StepStats> = Vec::new();
    if args.resume {
        trainer
            .resume(&last)
            .with_context(|| format!("resuming from {}", last.display()))?;
        eprintln!("resumed at iteration {}", trainer.iter);
    }
    let log_path = args.out.join("log.jsonl");
    let mut logf = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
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
        let samples = batch(&src, args.batch, args.seed, it)?;
        let t0 = std::time::Instant::now();
        let s = trainer
            .step(&samples)
            .with_context(|| format!("iteration {it}"))?;
        let secs = t0.elapsed().as_secs_f64();
        let mut line = serde_json::json!({
            "iter": s.iter, "lr": s.lr, "loss_cls": s.loss_cls, "loss_bbox": s.loss_bbox,
            "loss_iou": s.loss_iou, "loss": s.total(), "grad_norm": s.grad_norm, "seconds": secs,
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
        if trainer.iter.is_multiple_of(50) || trainer.iter == args.iters {
            trainer.save_checkpoint(&last)?;
            draw_curves(&args.out.join("curves.png"), &log)?;
        }
    }
    bar.finish();
    trainer.net.save(&args.out.join("model.safetensors"))?;
    draw_curves(&args.out.join("curves.png"), &log)?;
    eprintln!("wrote {}", args.out.display());
    Ok(())
}
