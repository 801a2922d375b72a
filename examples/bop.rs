//! Run RADet over a BOP test split and score it like pycocotools.
//!
//! ```text
//! cargo run --release --example bop -- --weights W --dataset-dir D [--split test] [--targets FILE]
//!     --out results.json [--fusion vote|global-vote|nms] [--clip-border true|false] [--eval] [--vis N] [--max-pixels N]
//! bop ... --shard I/N --out results_I.json      # images of shard I of N (1 <= I <= N)
//! bop --merge results_1.json ... results_N.json --out results.json [--eval --dataset-dir D | --eval --gt GT.json]
//! bop --eval-only --gt GT.json --detections DETS.json [--json OUT.json]
//! ```
//!
//! A shard takes the images whose `splitmix64(scene_id << 32 | im_id)` falls
//! in its N-th of the hash range (see `candle_radet::bop::shard`): the same
//! images on every rerun, whatever the other images are. It writes its
//! results and `<out stem>_shard.json` (which shard, the run's image set and
//! settings); `--merge` checks that all N shards of one run are there, once,
//! and writes the results an unsharded run writes.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use clap::Parser;
use image::DynamicImage;
use serde_json::{json, Value};

use candle_radet::bop::shard::{self, Shard, ShardManifest};
use candle_radet::bop::{self, BopDataset, BopResult, GtBox, GtOptions};
use candle_radet::detector::{Detection, Detector};
use candle_radet::draw;
use candle_radet::eval::{self, CocoGt, EvalParams, Evaluation};
use candle_radet::preprocess::{self, LoadOptions};

#[derive(Parser, Debug)]
#[command(about = "Detect a BOP split, write BOP results, evaluate COCO-style")]
struct Args {
    /// Converted RADet weights (safetensors with our metadata).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// BOP dataset folder (holds `<split>/` and its targets file).
    #[arg(long)]
    dataset_dir: Option<PathBuf>,
    /// Split folder (default `test`; with `--merge`, the shards').
    #[arg(long)]
    split: Option<String>,
    /// Targets file (default `<dataset-dir>/<split>_targets_bop19.json`,
    /// which `synth` writes, else BOP's `<dataset-dir>/test_targets_bop19.json`;
    /// without either, every annotated image of the split).
    #[arg(long)]
    targets: Option<PathBuf>,
    /// BOP results file to write.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Detect only shard I of N (`3/8`; I from 1 to N) of the split's
    /// images, chosen by a hash of (scene id, image id); also writes
    /// `<out stem>_shard.json` for `--merge`.
    #[arg(long, value_parser = parse_shard, value_name = "I/N")]
    shard: Option<Shard>,
    /// Join shard results (each with its `_shard.json`) into `--out`;
    /// with `--eval`, evaluate against `--dataset-dir` or `--gt`.
    #[arg(long, num_args = 1.., value_name = "SHARD.json")]
    merge: Vec<PathBuf>,
    /// Refuse images with more pixels than this, read from the file header
    /// before decoding (decompression bombs); 0: no limit.
    #[arg(long, default_value_t = preprocess::DEFAULT_MAX_PIXELS)]
    max_pixels: u64,
    /// Fusion method (default: the checkpoint's).
    #[arg(long)]
    fusion: Option<candle_radet::Fusion>,
    /// Clamp boxes to the image (`true`/`false`; default: the model's
    /// `test.clip_border`, `true` in official checkpoints).
    #[arg(long)]
    clip_border: Option<bool>,
    /// After detection, evaluate against the split's ground truth; prints the
    /// table and writes `<out stem>_eval.json` next to the results.
    #[arg(long)]
    eval: bool,
    /// Draw ground truth and detections on the first N images into
    /// `<out stem>_vis/` next to the results.
    #[arg(long)]
    vis: Option<usize>,
    /// Detections drawn per picture (the highest-scoring ones).
    #[arg(long, default_value_t = 20)]
    vis_max: usize,
    /// BOP dataset preset (lmo, tless, …) for category ids when the weights carry none.
    #[arg(long)]
    dataset: Option<String>,
    /// Ground-truth box: amodal (bbox_obj, default) or visib (bbox_visib).
    #[arg(long, default_value = "amodal")]
    gt_box: GtBox,
    /// Ground truth less visible than this is ignored (BOP toolkit: 0.1).
    #[arg(long, default_value_t = 0.1)]
    min_visib: f64,

    /// Only evaluate COCO-format `--gt` against `--detections`.
    #[arg(long)]
    eval_only: bool,
    #[arg(long)]
    gt: Option<PathBuf>,
    /// COCO results, or BOP results (matched by scene and image id through
    /// the ground truth's `scene_id`/`im_id` or BOP file names).
    #[arg(long)]
    detections: Option<PathBuf>,
    /// Write the twelve numbers here (eval-only).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Eval-only (and `--merge --gt`): honour `ignore` flags of the ground
    /// truth (stock pycocotools discards them); with `--min-visib`, also flag
    /// `visib_fract` below it.
    #[arg(long)]
    honor_ignore: bool,
}

fn parse_shard(s: &str) -> std::result::Result<Shard, String> {
    s.parse().map_err(|e: candle_radet::Error| e.to_string())
}

fn main() -> Result<()> {
    let args = Args::parse();
    if args.eval_only {
        eval_only(&args)
    } else if !args.merge.is_empty() {
        merge_shards(&args)
    } else {
        detect_split(&args)
    }
}

fn print_table(e: &Evaluation) {
    print!("{}", eval::format_summary(&e.stats));
    println!();
    println!("{:<24} {:>8} {:>8}", "category", "#gt", "AP");
    for c in &e.per_class {
        let name = if c.name.is_empty() {
            c.category_id.to_string()
        } else {
            format!("{} ({})", c.name, c.category_id)
        };
        println!("{name:<24} {:>8} {:>8.3}", c.num_gt, c.ap);
    }
}

fn stats_json(e: &Evaluation) -> serde_json::Map<String, serde_json::Value> {
    let mut m = serde_json::Map::new();
    for (name, v) in eval::STAT_NAMES.iter().zip(e.stats.to_array()) {
        m.insert(name.to_string(), serde_json::json!(v));
    }
    m
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let s = serde_json::to_string_pretty(v)?;
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

/// A COCO ground-truth file, ready for BOP results (scene ids recovered,
/// low visibility flagged with `--honor-ignore`).
fn read_coco_gt(args: &Args, gt_path: &Path) -> Result<CocoGt> {
    let mut gt = CocoGt::from_file(gt_path)
        .with_context(|| format!("ground truth {}", gt_path.display()))?;
    bop::annotate_scene_ids(&mut gt);
    if args.honor_ignore {
        let n = bop::mark_low_visibility(&mut gt, args.min_visib);
        if n > 0 {
            eprintln!(
                "{n} ground-truth instances below visib_fract {} ignored",
                args.min_visib
            );
        }
    }
    Ok(gt)
}

fn eval_only(args: &Args) -> Result<()> {
    let gt_path = args.gt.as_ref().context("--eval-only needs --gt GT.json")?;
    let det_path = args
        .detections
        .as_ref()
        .context("--eval-only needs --detections DETS.json")?;
    let gt = read_coco_gt(args, gt_path)?;
    let mut dets = eval::read_detections(det_path)
        .with_context(|| format!("detections {}", det_path.display()))?;
    gt.resolve_detections(&mut dets)
        .with_context(|| format!("matching {} to {}", det_path.display(), gt_path.display()))?;
    let params = EvalParams {
        honor_ignore: args.honor_ignore,
        ..Default::default()
    };
    let e = eval::evaluate(&gt, &dets, &params).context("evaluation")?;
    print_table(&e);
    if let Some(out) = &args.json {
        write_json(out, &serde_json::Value::Object(stats_json(&e)))?;
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}

/// A one-line progress bar on stderr: count, images/s, ETA.
struct Progress {
    total: usize,
    start: Instant,
    last: Option<Instant>,
}

impl Progress {
    fn new(total: usize) -> Self {
        Self {
            total,
            start: Instant::now(),
            last: None,
        }
    }

    fn update(&mut self, done: usize) {
        let now = Instant::now();
        let finished = done == self.total;
        if !finished
            && self
                .last
                .is_some_and(|l| now - l < Duration::from_millis(200))
        {
            return;
        }
        self.last = Some(now);
        let secs = (now - self.start).as_secs_f64().max(1e-9);
        let rate = done as f64 / secs;
        let eta = if rate > 0.0 {
            (self.total - done) as f64 / rate
        } else {
            0.0
        };
        let width = 30;
        let filled = (done * width).checked_div(self.total).unwrap_or(width);
        eprint!(
            "\r[{}{}] {done}/{} {rate:.2} img/s ETA {}:{:02}   ",
            "#".repeat(filled),
            " ".repeat(width - filled),
            self.total,
            eta as u64 / 60,
            eta as u64 % 60
        );
        if finished {
            eprintln!("\n{done} images in {secs:.1} s ({rate:.2} img/s)");
        }
    }
}

fn split(args: &Args) -> &str {
    args.split.as_deref().unwrap_or("test")
}

fn open_dataset(args: &Args, split: &str) -> Result<BopDataset> {
    let dir = args
        .dataset_dir
        .as_ref()
        .context("--dataset-dir D is required (or use --eval-only)")?;
    BopDataset::open(dir, split)
        .with_context(|| format!("opening BOP split {}/{split}", dir.display()))
}

fn open_split(args: &Args) -> Result<(BopDataset, Vec<(u32, u32)>)> {
    let ds = open_dataset(args, split(args))?;
    let dir = ds.root().to_path_buf();
    let default_targets = ds.targets_path();
    let images = match &args.targets {
        Some(t) => bop::target_images(
            &bop::read_targets(t).with_context(|| format!("targets {}", t.display()))?,
        ),
        None if default_targets.is_file() => bop::target_images(
            &bop::read_targets(&default_targets)
                .with_context(|| format!("targets {}", default_targets.display()))?,
        ),
        None => ds.all_images()?,
    };
    // Only scenes of this split (a targets file may list others).
    let known: std::collections::HashSet<u32> = ds.scene_ids().iter().copied().collect();
    if let Some(&(s, _)) = images.iter().find(|(s, _)| !known.contains(s)) {
        bail!(
            "target scene {s} is not in {}/{}",
            dir.display(),
            split(args)
        );
    }
    if images.is_empty() {
        bail!("no target images in {}", dir.display());
    }
    Ok((ds, images))
}

/// `<dir>/<stem><suffix>` next to `out`.
fn sibling(out: &Path, suffix: &str) -> PathBuf {
    let stem = out
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "results".into());
    out.with_file_name(format!("{stem}{suffix}"))
}

fn load_options(args: &Args) -> LoadOptions {
    match args.max_pixels {
        0 => LoadOptions::unlimited(),
        n => LoadOptions::with_max_pixels(n),
    }
}

fn load_image(ds: &BopDataset, opts: &LoadOptions, scene: u32, im: u32) -> Result<DynamicImage> {
    let path = ds.image_path(scene, im)?;
    Ok(preprocess::load_image_with(&path, opts)?)
}

/// What every shard of a run must share: the weights (fingerprint), the test
/// settings (thresholds, fusion) and the categories the ground truth uses.
fn run_settings(weights: &Path, cfg: &candle_radet::Config, cat_ids: &[u32]) -> Result<Value> {
    Ok(json!({
        "weights": shard::file_digest(weights)?,
        "test": serde_json::to_value(&cfg.test)?,
        "categories": cat_ids.iter().zip(&cfg.classes).map(|(id, n)| json!([id, n])).collect::<Vec<_>>(),
    }))
}

fn detect_split(args: &Args) -> Result<()> {
    let weights = args
        .weights
        .as_ref()
        .context("--weights W.safetensors is required (or use --eval-only)")?;
    let out = args
        .out
        .as_ref()
        .context("--out results.json is required")?;
    // Fail before hours of detection, not after.
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating the output folder {}", parent.display()))?;
    }
    let (ds, all_images) = open_split(args)?;
    let images = match args.shard {
        Some(s) => s.select(&all_images),
        None => all_images.clone(),
    };
    let device = Device::Cpu;
    let mut det = Detector::load(weights, &device)
        .with_context(|| format!("loading weights {}", weights.display()))?;
    if let Some(f) = args.fusion {
        det.set_fusion(f);
    }
    if let Some(c) = args.clip_border {
        det.set_clip_border(c);
    }
    let cfg = det.config().clone();
    let dataset = args.dataset.as_deref().or(cfg.dataset.as_deref());
    let cat_ids = bop::category_ids(cfg.category_ids.as_deref(), dataset, cfg.classes.len())
        .context("category ids")?;
    if cfg.category_ids.is_none() && dataset.is_none() {
        eprintln!("note: the weights carry no BOP ids and no --dataset was given: category id = class index + 1");
    }
    let manifest = match args.shard {
        Some(s) => Some(ShardManifest::new(
            s,
            split(args),
            &all_images,
            run_settings(weights, &cfg, &cat_ids)?,
        )),
        None => None,
    };
    let shard_note = match args.shard {
        Some(s) => format!(" (shard {s} of {} images)", all_images.len()),
        None => String::new(),
    };
    eprintln!(
        "{} target images in {} scenes of {}{shard_note}, {} classes",
        images.len(),
        images
            .iter()
            .map(|i| i.0)
            .collect::<std::collections::BTreeSet<_>>()
            .len(),
        ds.root().display(),
        cfg.classes.len()
    );

    let load_opts = load_options(args);
    let n_vis = args.vis.unwrap_or(0).min(images.len());
    let mut vis_dets: Vec<Vec<Detection>> = Vec::with_capacity(n_vis);
    let mut results = Vec::new();
    let mut progress = Progress::new(images.len());
    for (n, &(scene, im)) in images.iter().enumerate() {
        let img = load_image(&ds, &load_opts, scene, im)
            .with_context(|| format!("reading scene {scene} image {im}"))?;
        // BOP time: the wall time of detection on this image (decode excluded).
        let t0 = Instant::now();
        let dets = det
            .detect(&img)
            .with_context(|| format!("detecting scene {scene} image {im}"))?;
        let time = t0.elapsed().as_secs_f64();
        for d in &dets {
            results.push(bop::result_from_xyxy(
                scene, im, d.label, d.bbox, d.score, &cat_ids, time,
            )?);
        }
        if n < n_vis {
            vis_dets.push(dets);
        }
        progress.update(n + 1);
    }
    match &manifest {
        Some(m) => {
            shard::write_shard(out, m, &results)
                .with_context(|| format!("writing {}", out.display()))?;
            eprintln!(
                "wrote {} detections to {} and {}",
                results.len(),
                out.display(),
                shard::manifest_path(out).display()
            );
        }
        None => {
            bop::write_results(out, &results)
                .with_context(|| format!("writing {}", out.display()))?;
            eprintln!("wrote {} detections to {}", results.len(), out.display());
        }
    }

    let gt_opts = GtOptions {
        gt_box: args.gt_box,
        min_visib_fract: args.min_visib,
        categories: cat_ids
            .iter()
            .zip(&cfg.classes)
            .map(|(&id, name)| (id, name.clone()))
            .collect(),
    };
    if n_vis > 0 {
        let dir = sibling(out, "_vis");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        for (k, dets) in vis_dets.iter().enumerate() {
            let (scene, im) = images[k];
            let path = dir.join(format!("{scene:06}_{im:06}.png"));
            let pic = draw_vis(
                &ds,
                &load_opts,
                scene,
                im,
                dets,
                args.vis_max,
                &gt_opts,
                &cat_ids,
            )?;
            draw::save_png(&pic, &path).with_context(|| format!("writing {}", path.display()))?;
        }
        eprintln!("wrote {n_vis} pictures to {}", dir.display());
    }
    if args.eval {
        if let Some(s) = args.shard {
            eprintln!("note: evaluating shard {s} alone; merge the shards for the run's numbers");
        }
        let gt = ds
            .coco_gt(&images, &gt_opts)
            .context("building the ground truth")?;
        evaluate_results(args, &gt, &results, true, out)?;
    }
    Ok(())
}

/// Scores `results` against `gt`, prints the table and writes
/// `<out stem>_eval.json`.
fn evaluate_results(
    args: &Args,
    gt: &CocoGt,
    results: &[BopResult],
    honor_ignore: bool,
    out: &Path,
) -> Result<()> {
    let mut dets = bop::to_coco_detections(results);
    gt.resolve_detections(&mut dets)?;
    let params = EvalParams {
        honor_ignore,
        ..Default::default()
    };
    let e = eval::evaluate(gt, &dets, &params).context("evaluation")?;
    print_table(&e);
    let mut j = stats_json(&e);
    j.insert("per_class".into(), serde_json::to_value(&e.per_class)?);
    // AP by visibility, when the ground truth carries visib_fract.
    if gt.annotations.iter().any(|a| a.visib_fract.is_some()) {
        let mut bins = Vec::new();
        println!();
        println!(
            "{:<24} {:>8} {:>8} {:>8} {:>8}",
            "visib_fract", "#gt", "AP", "AP50", "AP75"
        );
        for (lo, hi) in bop::VISIBILITY_BINS {
            let b = bop::visibility_bin(gt, lo, hi);
            let n = b.annotations.iter().filter(|a| !a.ignore).count();
            let s = eval::evaluate(&b, &dets, &params)
                .context("evaluation by visibility")?
                .stats
                .to_array();
            println!(
                "{:<24} {n:>8} {:>8.3} {:>8.3} {:>8.3}",
                format!("{lo:.1}-{hi:.1}"),
                s[0],
                s[1],
                s[2]
            );
            bins.push(
                json!({"lo": lo, "hi": hi, "num_gt": n, "AP": s[0], "AP50": s[1], "AP75": s[2]}),
            );
        }
        j.insert("by_visibility".into(), json!(bins));
    }
    j.insert("num_images".into(), json!(e.num_images));
    j.insert(
        "num_gt".into(),
        json!(gt.annotations.iter().filter(|a| !a.ignore).count()),
    );
    j.insert("num_detections".into(), json!(results.len()));
    j.insert(
        "gt_box".into(),
        json!(match args.gt_box {
            GtBox::Amodal => "amodal",
            GtBox::Visible => "visib",
        }),
    );
    j.insert("min_visib_fract".into(), json!(args.min_visib));
    let path = sibling(out, "_eval.json");
    write_json(&path, &Value::Object(j))?;
    eprintln!("wrote {}", path.display());
    Ok(())
}

/// `--merge`: shard results → one results file (and its evaluation).
fn merge_shards(args: &Args) -> Result<()> {
    let out = args
        .out
        .as_ref()
        .context("--merge needs --out results.json")?;
    let parts = args
        .merge
        .iter()
        .map(|p| shard::read_shard(p).with_context(|| format!("reading shard {}", p.display())))
        .collect::<Result<Vec<_>>>()?;
    let merged = shard::merge(&parts).context("merging shards")?;
    if let Some(s) = args.split.as_deref().filter(|&s| s != merged.split) {
        bail!("--split {s} but the shards ran on split {}", merged.split);
    }
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating the output folder {}", parent.display()))?;
    }
    bop::write_results(out, &merged.results)
        .with_context(|| format!("writing {}", out.display()))?;
    eprintln!(
        "merged {} shards: {} detections on {} images to {}",
        merged.num_shards,
        merged.results.len(),
        merged.images.len(),
        out.display()
    );
    if !args.eval {
        return Ok(());
    }
    if let Some(gt_path) = &args.gt {
        let gt = read_coco_gt(args, gt_path)?;
        return evaluate_results(args, &gt, &merged.results, args.honor_ignore, out);
    }
    let ds = open_dataset(args, &merged.split)
        .context("--merge --eval needs --dataset-dir D (or --gt GT.json)")?;
    let categories = merged.settings["categories"]
        .as_array()
        .and_then(|a| {
            a.iter()
                .map(|c| Some((c[0].as_u64()? as u32, c[1].as_str()?.to_string())))
                .collect::<Option<Vec<_>>>()
        })
        .context("the shard manifests carry no categories")?;
    let gt_opts = GtOptions {
        gt_box: args.gt_box,
        min_visib_fract: args.min_visib,
        categories,
    };
    let gt = ds
        .coco_gt(&merged.images, &gt_opts)
        .context("building the ground truth")?;
    evaluate_results(args, &gt, &merged.results, true, out)
}

/// The image with its ground truth (white; grey when ignored for low
/// visibility) and the detections (one colour per class, labelled).
#[allow(clippy::too_many_arguments)]
fn draw_vis(
    ds: &BopDataset,
    load_opts: &LoadOptions,
    scene: u32,
    im: u32,
    dets: &[Detection],
    max: usize,
    opts: &GtOptions,
    cat_ids: &[u32],
) -> Result<image::RgbImage> {
    let mut img = load_image(ds, load_opts, scene, im)?.to_rgb8();
    let gt = ds.coco_gt(&[(scene, im)], opts)?;
    for a in &gt.annotations {
        let [x, y, w, h] = a.bbox.map(|v| v as f32);
        let b = [x, y, x + w, y + h];
        let color = if a.ignore {
            [128, 128, 128]
        } else {
            [255, 255, 255]
        };
        draw::draw_box(&mut img, b, color, 2);
        draw::draw_text(
            &mut img,
            x as i32 + 2,
            (y + h) as i32 - 9,
            &format!("gt {}", a.category_id),
            color,
            1,
        );
    }
    // Fused detections come in descending score order; draw the best last.
    let shown = &dets[..dets.len().min(max)];
    for d in shown.iter().rev() {
        let color = draw::palette(d.label);
        draw::draw_box(&mut img, d.bbox, color, 2);
        let id = cat_ids.get(d.label).copied().unwrap_or(0);
        draw::draw_label(
            &mut img,
            d.bbox,
            &format!("{} ({id}) {:.2}", d.class_name, d.score),
            color,
        );
    }
    let header = format!(
        "scene {scene} image {im}: {} gt, {} detections ({} shown)",
        gt.annotations.len(),
        dets.len(),
        shown.len()
    );
    let (tw, th) = draw::text_size(&header, 1);
    draw::fill_rect(&mut img, 0, 0, tw as i64 + 6, th as i64 + 6, [0, 0, 0]);
    draw::draw_text(&mut img, 3, 3, &header, [255, 255, 0], 1);
    Ok(img)
}
