//! What fusion does: fuse given candidates, or a model's candidates on an
//! image, and show each cluster.
//!
//! ```text
//! # pure: candidates in, detections out
//! cargo run --release --example fuse -- --candidates C.json [--method vote|global-vote|nms] \
//!     [--iou-thr 0.65] [--iou-enable] [--max-det 100] --json OUT.json [--image I --out F.png]
//! # from a model
//! cargo run --release --example fuse -- --weights W.safetensors --image I --out F.png
//! ```
//!
//! C.json is `{"boxes":[[x1,y1,x2,y2],…], "cls":[…], "iou":[…], "labels":[…]}`.
//! Cluster and vote score are cls·iou; with `--iou-enable` the cluster score
//! is cls and the vote score iou (and members are weighted by
//! exp(−(1−IoU)²/σ)). OUT.json is `{"detections":[{"bbox", "score",
//! "label", "members"}]}` in output order.

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use candle_radet::draw::{draw_box, draw_label, palette};
use candle_radet::fsutil::write_atomic;
use candle_radet::fusion::{try_fuse, Fused};
use candle_radet::FusionConfig;
use clap::Parser;
use radet_apps::FusionArg;
use serde::{Deserialize, Serialize};

#[derive(Parser, Debug)]
#[command(about = "Fuse candidate boxes (vote, global vote, NMS) and show the clusters")]
struct Args {
    /// Candidates as JSON: {"boxes", "cls", "iou", "labels"}.
    #[arg(long, conflicts_with = "weights")]
    candidates: Option<PathBuf>,

    /// Converted RADet weights (safetensors with metadata): candidates come
    /// from running the model on --image.
    #[arg(long)]
    weights: Option<PathBuf>,

    /// Image to run on (--weights) or to draw on (--candidates).
    #[arg(long)]
    image: Option<PathBuf>,

    /// Fusion method.
    #[arg(long, value_enum, default_value_t = FusionArg::Vote)]
    method: FusionArg,

    /// IoU above which a candidate joins a cluster.
    #[arg(long, default_value_t = 0.65)]
    iou_thr: f32,

    /// Cluster by cls, vote by iou, weight members by exp(-(1-IoU)^2/sigma).
    #[arg(long)]
    iou_enable: bool,

    /// σ of the --iou-enable weighting.
    #[arg(long, default_value_t = 0.025)]
    sigma: f32,

    /// Keep the first N fused boxes (0 keeps all).
    #[arg(long, default_value_t = 100)]
    max_det: usize,

    /// Write the fused detections as JSON.
    #[arg(long)]
    json: Option<PathBuf>,

    /// Draw the clusters (members thin, fused box thick) on the image.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The C.json input.
#[derive(Deserialize)]
struct CandidateFile {
    boxes: Vec<Vec<f64>>,
    cls: Vec<f64>,
    iou: Vec<f64>,
    labels: Vec<i64>,
}

/// Candidates as the fusion sees them.
struct Cands {
    boxes: Vec<[f32; 4]>,
    cls: Vec<f32>,
    iou: Vec<f32>,
    labels: Vec<usize>,
}

#[derive(Serialize)]
struct OutDet {
    bbox: [f32; 4],
    score: f32,
    label: usize,
    members: usize,
}

#[derive(Serialize)]
struct OutFile {
    detections: Vec<OutDet>,
}

fn read_candidates(path: &Path) -> Result<Cands> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading candidates {}", path.display()))?;
    let c: CandidateFile = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: expected {{\"boxes\":[[x1,y1,x2,y2],…], \"cls\":[…], \"iou\":[…], \"labels\":[…]}}",
            path.display()
        )
    })?;
    let n = c.boxes.len();
    ensure!(
        c.cls.len() == n && c.iou.len() == n && c.labels.len() == n,
        "{}: {} boxes, {} cls, {} iou, {} labels: the four lists must have the same length",
        path.display(),
        n,
        c.cls.len(),
        c.iou.len(),
        c.labels.len()
    );
    let mut boxes = Vec::with_capacity(n);
    for (i, b) in c.boxes.iter().enumerate() {
        ensure!(
            b.len() == 4,
            "{}: box {i} has {} numbers, expected [x1, y1, x2, y2]",
            path.display(),
            b.len()
        );
        boxes.push([b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32]);
    }
    let mut labels = Vec::with_capacity(n);
    for (i, &l) in c.labels.iter().enumerate() {
        ensure!(l >= 0, "{}: label {i} is negative ({l})", path.display());
        labels.push(l as usize);
    }
    Ok(Cands {
        boxes,
        cls: c.cls.iter().map(|&v| v as f32).collect(),
        iou: c.iou.iter().map(|&v| v as f32).collect(),
        labels,
    })
}

/// Candidates of a model on an image (`--weights` mode).
fn model_candidates(weights: &Path, image: &Path) -> Result<(Cands, Vec<String>)> {
    let device = candle_core::Device::Cpu;
    let det = candle_radet::detector::Detector::load(weights, &device)
        .with_context(|| format!("loading weights {}", weights.display()))?;
    let img = candle_radet::preprocess::load_image(image)
        .with_context(|| format!("reading image {}", image.display()))?;
    let p = det
        .preprocess(&img)
        .with_context(|| format!("preprocessing {}", image.display()))?;
    let out = det
        .forward(&p.tensor)
        .with_context(|| format!("running the model on {}", image.display()))?;
    let c = det.candidates(&out, 0, &p.meta)?;
    Ok((
        Cands {
            boxes: c.boxes,
            cls: c.cls,
            iou: c.iou,
            labels: c.labels,
        },
        det.config().classes.clone(),
    ))
}

/// Weighted mean and standard deviation of one coordinate over a cluster.
fn spread(values: &[f32], weights: &[f32]) -> (f32, f32, f32) {
    let ws: f32 = weights.iter().sum();
    let mu = values.iter().zip(weights).map(|(v, w)| v * w).sum::<f32>() / ws;
    let var = values
        .iter()
        .zip(weights)
        .map(|(v, w)| w * (v - mu) * (v - mu))
        .sum::<f32>()
        / ws;
    let lo = values.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = values.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    (mu, var.max(0.0).sqrt(), hi - lo)
}

fn print_clusters(fused: &[Fused], c: &Cands, vote: &[f32], classes: &[String]) {
    println!(
        "{:>4} {:>12} {:>7} {:>7}  {:<34} {:<30} range x1/y1/x2/y2",
        "#", "class", "score", "members", "fused box", "sigma x1/y1/x2/y2"
    );
    for (k, f) in fused.iter().enumerate() {
        let w: Vec<f32> = f.members.iter().map(|&m| vote[m]).collect();
        let mut sig = [0f32; 4];
        let mut rng = [0f32; 4];
        for d in 0..4 {
            let v: Vec<f32> = f.members.iter().map(|&m| c.boxes[m][d]).collect();
            let (_, s, r) = spread(&v, &w);
            sig[d] = s;
            rng[d] = r;
        }
        let name = classes
            .get(f.label)
            .cloned()
            .unwrap_or_else(|| f.label.to_string());
        let b = f.bbox;
        println!(
            "{k:>4} {name:>12} {:>7.4} {:>7}  [{:7.1} {:7.1} {:7.1} {:7.1}]  {:6.2} {:6.2} {:6.2} {:6.2}   {:6.1} {:6.1} {:6.1} {:6.1}",
            f.score, f.members.len(), b[0], b[1], b[2], b[3],
            sig[0], sig[1], sig[2], sig[3], rng[0], rng[1], rng[2], rng[3]
        );
    }
}

fn draw(image: &Path, out: &Path, fused: &[Fused], c: &Cands, classes: &[String]) -> Result<()> {
    let img = candle_radet::preprocess::load_image(image)
        .with_context(|| format!("reading image {}", image.display()))?;
    let mut rgb = candle_radet::preprocess::to_rgb8(&img);
    // Members first (thin), then all fused boxes on top (thick), then tags.
    for (k, f) in fused.iter().enumerate() {
        for &m in &f.members {
            draw_box(&mut rgb, c.boxes[m], palette(k), 1);
        }
    }
    for (k, f) in fused.iter().enumerate() {
        // A dark rim inside the thick fused box sets it off from its members.
        draw_box(&mut rgb, f.bbox, [0, 0, 0], 5);
        draw_box(&mut rgb, f.bbox, palette(k), 3);
    }
    for (k, f) in fused.iter().enumerate() {
        let name = classes
            .get(f.label)
            .cloned()
            .unwrap_or_else(|| f.label.to_string());
        let text = format!("{k}:{name} n={} {:.2}", f.members.len(), f.score);
        draw_label(&mut rgb, f.bbox, &text, palette(k));
    }
    candle_radet::draw::save_png(&rgb, out)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

fn main() -> Result<()> {
    let args = Args::parse();
    ensure!(
        args.iou_thr.is_finite() && (0.0..=1.0).contains(&args.iou_thr),
        "--iou-thr must be in [0, 1], got {}",
        args.iou_thr
    );
    ensure!(
        args.sigma.is_finite() && args.sigma > 0.0,
        "--sigma must be positive"
    );
    if args.out.is_some() && args.image.is_none() {
        bail!("--out needs --image (the picture to draw the clusters on)");
    }
    let (cands, classes) = match (&args.candidates, &args.weights) {
        (Some(p), None) => (read_candidates(p)?, Vec::new()),
        (None, Some(w)) => {
            let image = args
                .image
                .as_ref()
                .context("--weights needs --image (the picture to run the model on)")?;
            model_candidates(w, image)?
        }
        _ => bail!("give either --candidates C.json or --weights W.safetensors --image I"),
    };
    let cfg = FusionConfig {
        method: args.method.into(),
        iou_threshold: args.iou_thr,
        iou_enable: args.iou_enable,
        sigma: args.sigma,
    };
    let product: Vec<f32> = cands
        .cls
        .iter()
        .zip(&cands.iou)
        .map(|(c, i)| c * i)
        .collect();
    let (cluster, vote) = if args.iou_enable {
        (&cands.cls, &cands.iou)
    } else {
        (&product, &product)
    };
    let fused = try_fuse(
        &cands.boxes,
        cluster,
        vote,
        &cands.labels,
        &cfg,
        args.max_det,
    )?;
    println!(
        "{} candidates -> {} detections ({}, IoU > {}{})",
        cands.boxes.len(),
        fused.len(),
        args.method,
        args.iou_thr,
        if args.iou_enable { ", iou-enable" } else { "" }
    );
    print_clusters(&fused, &cands, vote, &classes);

    if let (Some(image), Some(out)) = (&args.image, &args.out) {
        draw(image, out, &fused, &cands, &classes)?;
        println!("wrote {}", out.display());
    }
    if let Some(path) = &args.json {
        let out = OutFile {
            detections: fused
                .iter()
                .map(|f| OutDet {
                    bbox: f.bbox,
                    score: f.score,
                    label: f.label,
                    members: f.members.len(),
                })
                .collect(),
        };
        write_atomic(path, |f| {
            serde_json::to_writer_pretty(f, &out).map_err(std::io::Error::other)
        })
        .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
