//! Detect objects in one image with a converted RADet model.
//!
//! ```text
//! cargo run --release --example detect -- --weights W.safetensors --image I \
//!     [--json OUT.json] [--out DRAWN.png] [--fusion vote|global-vote|nms] [--score-thr F]
//! ```
//!
//! Prints a table of the detections; `--json` writes them, `--out` draws
//! them. Everything is computed before anything is written, and each file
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

const DEFAULT_WEIGHTS: &str = "weights/default.safetensors";

#[derive(Parser, Debug)]
#[command(about = "RADet object detection on one image")]
struct Args {
    /// Converted weights (radet-convert output). Default: weights/default.safetensors.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Input image (any format the `image` crate decodes).
    #[arg(long)]
    image: PathBuf,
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
        "no --weights given and no {DEFAULT_WEIGHTS}.\n\
         Download an official RADet checkpoint (see weights/README.md for the ten\n\
         released configurations, e.g. the YCB-V or LM-O R50 models), then convert it:\n\
         \n    cargo run --release -p radet-convert -- CHECKPOINT.pth {DEFAULT_WEIGHTS}\n\
         \n(add `--dataset lmo|tless|tudl|icbin|itodd|hb|ycbv` if the checkpoint has no class names)"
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
    let dev = device(args.cpu)?;
    let mut det = Detector::load(&weights, &dev)
        .with_context(|| format!("loading weights {}", weights.display()))?;
    if let Some(f) = args.fusion {
        det.set_fusion(f.into());
    }
    if let Some(t) = args.score_thr {
        det.set_score_thr(t);
    }
    let limits = match args.max_pixels {
        0 => preprocess::LoadOptions::unlimited(),
        n => preprocess::LoadOptions::with_max_pixels(n),
    };
    let img = preprocess::load_image_with(&args.image, &limits)
        .with_context(|| format!("reading image {}", args.image.display()))?;
    let t0 = std::time::Instant::now();
    let dets = det
        .detect(&img)
        .with_context(|| format!("detecting in {}", args.image.display()))?;
    let elapsed = t0.elapsed();

    // Everything is computed before anything is written.
    let (w, h) = (img.width(), img.height());
    let json = args.json.as_ref().map(|_| {
        serde_json::json!({
            "image": args.image.display().to_string(),
            "width": w,
            "height": h,
            "detections": dets.iter().map(|d| serde_json::json!({
                "bbox": d.bbox, "score": d.score, "label": d.label, "class": d.class_name,
            })).collect::<Vec<_>>(),
        })
    });
    let drawn = args.out.as_ref().map(|_| {
        let mut rgb = preprocess::to_rgb8(&img);
        // Highest score last, so it is drawn on top.
        for d in dets.iter().rev() {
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
    if let (Some(path), Some(rgb)) = (&args.out, drawn) {
        write_atomic(path, |f| {
            rgb.write_to(f, image::ImageFormat::Png)
                .map_err(std::io::Error::other)
        })
        .with_context(|| format!("writing --out {}", path.display()))?;
    }
    // Printed last, and without panicking on a closed pipe (`detect … | head`).
    let _ = print_table(&args.image, w, h, &dets, elapsed);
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
