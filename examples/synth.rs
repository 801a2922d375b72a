//! cargo run --release --example synth -- --objects DIR --backgrounds DIR --out DATASET --split NAME --images N [--size 640x480] [--seed S] [--images-per-scene 100] [--objects-per-image 3..8] [--occluded 0.65] [--render K]
//!
//! Cluttered, heavily occluded training scenes from RGBA object cut-outs,
//! written as a BOP dataset (plus `SPLIT_coco.json`); see
//! `candle_radet::synth` for what is annotated and how.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Parser, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use candle_radet::synth::{
    self, BackgroundMode, BackgroundSet, Config, ObjectSet, RgbFormat, SplitSpec,
};

/// Where backgrounds come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Backgrounds {
    /// Photo crops and procedural ones (`--procedural-share` of them).
    Mixed,
    /// Procedural only: for held-out splits whose photos stay out of training.
    Procedural,
}

/// Encoding of the RGB images.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Rgb {
    /// Exact, about 540 KB per 640x480 image.
    Png,
    /// JPEG at `--jpeg-quality` (about a third of the size at 95).
    Jpg,
}

#[derive(Parser, Debug)]
#[command(about = "Generate cluttered, occluded synthetic scenes as a BOP dataset")]
struct Args {
    /// Folder with `objects.json` and the RGBA templates it names, or just RGBA PNGs.
    #[arg(long)]
    objects: PathBuf,
    /// Folder of background photos (`backgrounds.json` or every PNG/JPEG);
    /// optional with `--background procedural`.
    #[arg(long)]
    backgrounds: Option<PathBuf>,
    /// Dataset folder to write into.
    #[arg(long)]
    out: PathBuf,
    /// Split name (`train`, `test`, …).
    #[arg(long)]
    split: String,
    /// Number of images.
    #[arg(long)]
    images: usize,
    /// Image size, WIDTHxHEIGHT.
    #[arg(long, default_value = "640x480")]
    size: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 100)]
    images_per_scene: u32,
    /// Annotated objects per image, MIN..MAX inclusive.
    #[arg(long, default_value = "3..8")]
    objects_per_image: String,
    /// Unannotated distractors per image, MIN..MAX inclusive.
    #[arg(long, default_value = "0..3")]
    distractors: String,
    /// Share of instances (below the top one) placed 35-85% covered.
    #[arg(long, default_value_t = 0.65)]
    occluded: f64,
    /// Background source.
    #[arg(long, value_enum, default_value_t = Backgrounds::Mixed)]
    background: Backgrounds,
    /// With mixed backgrounds, the share that is procedural.
    #[arg(long, default_value_t = 0.4)]
    procedural_share: f64,
    /// Probability of a mirrored instance (0 for objects with text).
    #[arg(long, default_value_t = 0.5)]
    flip: f64,
    /// Write pictures of the first K images to `DATASET/render/`.
    #[arg(long, default_value_t = 0)]
    render: usize,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Replace an existing split of the same name.
    #[arg(long)]
    overwrite: bool,
    /// Encoding of `rgb/` (masks are always PNG).
    #[arg(long, value_enum, default_value_t = Rgb::Png)]
    rgb: Rgb,
    #[arg(long, default_value_t = 95)]
    jpeg_quality: u8,
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("--size {s}: expected WIDTHxHEIGHT, e.g. 640x480"))?;
    Ok((
        w.trim()
            .parse()
            .with_context(|| format!("--size {s}: bad width"))?,
        h.trim()
            .parse()
            .with_context(|| format!("--size {s}: bad height"))?,
    ))
}

fn parse_range(flag: &str, s: &str) -> Result<(u32, u32)> {
    let (a, b) = match s.split_once("..") {
        Some((a, b)) => (a, b.trim_start_matches('=')),
        None => (s, s),
    };
    let a: u32 = a
        .trim()
        .parse()
        .with_context(|| format!("{flag} {s}: expected MIN..MAX, e.g. 3..8"))?;
    let b: u32 = b
        .trim()
        .parse()
        .with_context(|| format!("{flag} {s}: expected MIN..MAX, e.g. 3..8"))?;
    if a > b {
        bail!("{flag} {s}: MIN is larger than MAX");
    }
    Ok((a, b))
}

fn main() -> Result<()> {
    let args = Args::parse();
    let (width, height) = parse_size(&args.size)?;
    let cfg = Config {
        width,
        height,
        seed: args.seed,
        images_per_scene: args.images_per_scene,
        objects_per_image: parse_range("--objects-per-image", &args.objects_per_image)?,
        distractors: parse_range("--distractors", &args.distractors)?,
        occluded: args.occluded,
        flip_prob: args.flip,
        background: match args.background {
            Backgrounds::Mixed => BackgroundMode::Mixed {
                procedural: args.procedural_share,
            },
            Backgrounds::Procedural => BackgroundMode::ProceduralOnly,
        },
        ..Config::default()
    };
    cfg.validate().context("options")?;
    let objects = ObjectSet::load(&args.objects).context("object templates")?;
    let bgs = match (&args.backgrounds, args.background) {
        (Some(d), Backgrounds::Mixed) => BackgroundSet::load(d).context("backgrounds")?,
        (_, Backgrounds::Procedural) => BackgroundSet::default(),
        (None, Backgrounds::Mixed) => {
            bail!("--backgrounds DIR is needed (or --background procedural)")
        }
    };
    let spec = SplitSpec {
        out: args.out.clone(),
        split: args.split.clone(),
        images: args.images,
        render: args.render,
        overwrite: args.overwrite,
        rgb_format: match args.rgb {
            Rgb::Png => RgbFormat::Png,
            Rgb::Jpg => RgbFormat::Jpeg(args.jpeg_quality),
        },
    };
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(t) = args.threads {
        pool = pool.num_threads(t);
    }
    let pool = pool.build().context("starting worker threads")?;
    let bar = ProgressBar::new(args.images as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} images  {per_sec}  ETA {eta}")
            .expect("static template"),
    );
    let start = Instant::now();
    let report = pool
        .install(|| {
            synth::write_split(&cfg, &objects, &bgs, &spec, &|n| bar.set_position(n as u64))
        })
        .with_context(|| format!("writing split `{}` to {}", args.split, args.out.display()))?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{} images in {secs:.1} s ({:.1} images/s, {} threads) -> {}",
        report.images,
        report.images as f64 / secs,
        pool.current_num_threads(),
        report.split_dir.display()
    );
    println!(
        "{} instances ({} targets with visib_fract >= 0.1), {} dropped, {} distractors",
        report.instances, report.targets, report.dropped, report.distractors
    );
    let below = report.below_top.max(1) as f64;
    println!(
        "below the top one: {} instances, {:.1}% asked occluded, {:.1}% covered >= {}",
        report.below_top,
        100.0 * report.asked_occluded as f64 / below,
        100.0 * report.came_out_occluded as f64 / below,
        cfg.occluded_range.0
    );
    let hist: Vec<String> = report
        .covered_hist
        .iter()
        .enumerate()
        .map(|(i, n)| format!("{:.1}-{:.1}: {n}", i as f64 / 10.0, (i + 1) as f64 / 10.0))
        .collect();
    println!(
        "covered share of the in-image silhouette: {}",
        hist.join(", ")
    );
    Ok(())
}
