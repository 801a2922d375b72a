//! Detect objects in one image with a RADet model.
//!
//! ```text
//! cargo run --release --example detect
//! cargo run --release --example detect -- [--weights W.safetensors] [--image I] \
//!     [--json OUT.json] [--out DRAWN.png] [--fusion vote|global-vote|nms] [--score-thr F] \
//!     [--clip-border true|false] [--draw-thr 0.25]
//! ```
//!
//! Without arguments it runs the shipped default model
//! (`weights/default.safetensors`) on the bundled demo image
//! (`examples/assets/demo.png`) and draws the result to
//! `target/detect-demo.png`. Prints a table of the detections; `--json`
//! writes them, `--out` draws them. Everything is computed before anything is written, and each file
//! is written atomically, so a failure leaves no partial output. (The
//! intermediate tensors of the pipeline, under the fixture's names, come
//! from the `dump` example.)

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use candle_radet::detector::{Detection, Detector};
use candle_radet::fsutil::write_atomic;
use candle_radet::{draw, preprocess};
use clap::Parser;
use radet_apps::FusionArg;

/// The shipped default model, the demo image and where the demo is drawn
/// (found from any working directory).
const DEFAULT_WEIGHTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/default.safetensors");
const DEMO_IMAGE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/assets/demo.png");
const DEMO_OUT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/target/detect-demo.png");

#[derive(Parser, Debug)]
#[command(about = "RADet object detection on one image")]
struct Args {
    /// Weights (radet-convert or train output). Default: the shipped
    /// weights/default.safetensors.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Input image (any format the `image` crate decodes). Default: the demo
    /// image, drawn to target/detect-demo.png unless --out is given.
    #[arg(long)]
    image: Option<PathBuf>,
    /// Write the detections as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the image with labelled boxes drawn (PNG).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Fusion method (default: the model's own, from its configuration).
    #[arg(long, value_enum)]
    fusion: Option<FusionArg>,
    /// Candidate threshold on sigmoid(cls) (official 0.05).
    #[arg(long)]
    score_thr: Option<f32>,
    /// Clamp boxes to the image (`true`/`false`; default: the model's
    /// `test.clip_border`, `true` in official checkpoints).
    #[arg(long)]
    clip_border: Option<bool>,
    /// Draw only detections scoring at least this (all are printed and
    /// written to --json).
    #[arg(long, default_value_t = 0.25)]
    draw_thr: f32,
    /// Refuse images with more pixels than this, read from the header; 0: no limit.
    #[arg(long, default_value_t = preprocess::DEFAULT_MAX_PIXELS)]
    max_pixels: u64,
    /// Run on CPU even if a GPU backend is compiled in.
    #[arg(long)]
    cpu: bool,
}

fn device(cpu: bool) -> Result<Device> {
    if cpu {
        return Ok(Device::Cpu);
    }
    if candle_core::utils::cuda_is_available() {
        return Ok(Device::new_cuda(0)?);
    }
    if candle_core::utils::metal_is_available() {
        return Ok(Device::new_metal(0)?);
    }
    Ok(Device::Cpu)
}

fn weights_path(w: Option<PathBuf>) -> Result<PathBuf> {
    if let Some(w) = w {
        return Ok(w);
    }
    let d = PathBuf::from(DEFAULT_WEIGHTS);
    if d.exists() {
        return Ok(d);
    }
    bail!(
        "no --weights given and the shipped default model {DEFAULT_WEIGHTS} is missing\n\
         (it is committed to the repository: `git checkout -- weights/default.safetensors`).\n\
         Or convert an official RADet checkpoint (see weights/README.md):\n\
         \n    cargo run --release -p radet-convert -- CHECKPOINT.pth W.safetensors --dataset ycbv\n"
    )
}

fn main() -> Result<()> {
    let args = Args::parse();
    if let Some(t) = args.score_thr {
        if !(0.0..1.0).contains(&t) {
            bail!("--score-thr {t} is outside [0, 1)");
        }
    }
    let weights = weights_path(args.weights.clone())?;
    let (image, out) = match &args.image {
        Some(i) => (i.clone(), args.out.clone()),
        None => (
            PathBuf::from(DEMO_IMAGE),
            Some(args.out.clone().unwrap_or_else(|| PathBuf::from(DEMO_OUT))),
        ),
    };
    let dev = device(args.cpu)?;
    let mut det = Detector::load(&weights, &dev)
        .with_context(|| format!("loading weights {}", weights.display()))?;
    if let Some(f) = args.fusion {
        det.set_fusion(f.into());
    }
    if let Some(c) = args.clip_border {
        det.set_clip_border(c);
    }
    if let Some(t) = args.score_thr {
        det.set_score_thr(t);
    }
    let limits = match args.max_pixels {
        0 => preprocess::LoadOptions::unlimited(),
        n => preprocess::LoadOptions::with_max_pixels(n),
    };
    let img = preprocess::load_image_with(&image, &limits)
        .with_context(|| format!("reading image {}", image.display()))?;
    let t0 = std::time::Instant::now();
    let dets = det
        .detect(&img)
        .with_context(|| format!("detecting in {}", image.display()))?;
    let elapsed = t0.elapsed();

    // Everything is computed before anything is written.
    let (w, h) = (img.width(), img.height());
    let json = args.json.as_ref().map(|_| {
        serde_json::json!({
            "image": image.display().to_string(),
            "width": w,
            "height": h,
            "detections": dets.iter().map(|d| serde_json::json!({
                "bbox": d.bbox, "score": d.score, "label": d.label, "class": d.class_name,
            })).collect::<Vec<_>>(),
        })
    });
    let drawn = out.as_ref().map(|_| {
        let mut rgb = preprocess::to_rgb8(&img);
        // Highest score last, so it is drawn on top.
        for d in dets.iter().rev().filter(|d| d.score >= args.draw_thr) {
            let color = draw::palette(d.label);
            draw::draw_box(&mut rgb, d.bbox, color, 2);
            let text = format!("{} {:.2}", d.class_name, d.score);
            draw::draw_label(&mut rgb, d.bbox, &text, color);
        }
        rgb
    });
    if let (Some(path), Some(j)) = (&args.json, json) {
        write_atomic(path, |f| {
            serde_json::to_writer_pretty(f, &j).map_err(std::io::Error::other)
        })
        .with_context(|| format!("writing --json {}", path.display()))?;
    }
    if let (Some(path), Some(rgb)) = (&out, drawn) {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        draw::save_png(&rgb, path).with_context(|| format!("writing --out {}", path.display()))?;
    }
    // Printed last, and without panicking on a closed pipe (`detect … | head`).
    let _ = print_table(&image, w, h, &dets, elapsed);
    if let (None, Some(path)) = (&args.image, &out) {
        eprintln!("drew the detections to {}", path.display());
    }
    Ok(())
}

fn print_table(
    image: &Path,
    w: u32,
    h: u32,
    dets: &[Detection],
    t: std::time::Duration,
) -> std::io::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "{}: {w}x{h}, {} detections in {:.1} ms",
        image.display(),
        dets.len(),
        t.as_secs_f64() * 1e3
    )?;
    writeln!(
        out,
        "{:>4}  {:<20} {:>6}  {:>8} {:>8} {:>8} {:>8}",
        "#", "class", "score", "x1", "y1", "x2", "y2"
    )?;
    for (i, d) in dets.iter().enumerate() {
        writeln!(
            out,
            "{:>4}  {:<20} {:>6.3}  {:>8.1} {:>8.1} {:>8.1} {:>8.1}",
            i, d.class_name, d.score, d.bbox[0], d.bbox[1], d.bbox[2], d.bbox[3]
        )?;
    }
    Ok(())
}
