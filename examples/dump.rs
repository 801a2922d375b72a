//! Every intermediate tensor of the test pipeline on one image, under the
//! names of the official fixture (`tests/fixtures/radet-tiny/reference.safetensors`),
//! so a run can be compared tensor by tensor with the official code's.
//!
//! ```text
//! cargo run --release --example dump -- --weights W.safetensors --image I --out T.safetensors
//! ```
//!
//! Written: `input` (the preprocessed tensor), `backbone.c2`..`c5`,
//! `neck.p3`..`p7`, `head.{cls,reg,iou}.{level}`, `candidates` (rows
//! `x1 y1 x2 y2 cls·iou ax1 ay1 ax2 ay2`: box, score, anchor),
//! `candidate_labels`, `detections` (`x1 y1 x2 y2 score`) and
//! `detection_labels`, all F32 except the labels (I64). Each stage is the
//! library's public API, called in the order `Detector::detect` calls it.

use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_radet::detector::Detector;
use clap::Parser;

#[derive(Parser, Debug)]
#[command(about = "Write the pipeline's intermediate tensors under the fixture's names")]
struct Args {
    /// Converted weights (radet-convert output).
    #[arg(long)]
    weights: PathBuf,
    /// Input image.
    #[arg(long)]
    image: PathBuf,
    /// The safetensors file to write.
    #[arg(long)]
    out: PathBuf,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let cpu = Device::Cpu;
    let det = Detector::load(&args.weights, &cpu)
        .with_context(|| format!("loading weights {}", args.weights.display()))?;
    let img = candle_radet::preprocess::load_image(&args.image)
        .with_context(|| format!("reading image {}", args.image.display()))?;
    let pre = det
        .preprocess(&img)
        .with_context(|| format!("preprocessing {}", args.image.display()))?;
    let (c, p) = det.model().features(&pre.tensor)?;
    let out = det.model().head.forward(&p)?;
    let cands = det.candidates(&out, 0, &pre.meta)?;
    let dets = det.to_detections(&det.fuse(&cands));

    let mut m: HashMap<String, Tensor> = HashMap::new();
    m.insert("input".into(), pre.tensor.clone());
    for (i, t) in c.iter().enumerate() {
        m.insert(format!("backbone.c{}", i + 2), t.clone());
    }
    for (i, t) in p.iter().enumerate() {
        m.insert(format!("neck.p{}", i + 3), t.clone());
    }
    for l in 0..out.cls.len() {
        m.insert(format!("head.cls.{l}"), out.cls[l].clone());
        m.insert(format!("head.reg.{l}"), out.reg[l].clone());
        m.insert(format!("head.iou.{l}"), out.iou[l].clone());
    }
    let n = cands.boxes.len();
    let rows: Vec<f32> = (0..n)
        .flat_map(|i| {
            let (b, a) = (cands.boxes[i], cands.anchors[i]);
            [
                b[0],
                b[1],
                b[2],
                b[3],
                cands.cls[i] * cands.iou[i],
                a[0],
                a[1],
                a[2],
                a[3],
            ]
        })
        .collect();
    m.insert("candidates".into(), Tensor::from_vec(rows, (n, 9), &cpu)?);
    let labels: Vec<i64> = cands.labels.iter().map(|&l| l as i64).collect();
    m.insert(
        "candidate_labels".into(),
        Tensor::from_vec(labels, n, &cpu)?,
    );
    let k = dets.len();
    let rows: Vec<f32> = dets
        .iter()
        .flat_map(|d| [d.bbox[0], d.bbox[1], d.bbox[2], d.bbox[3], d.score])
        .collect();
    m.insert("detections".into(), Tensor::from_vec(rows, (k, 5), &cpu)?);
    let labels: Vec<i64> = dets.iter().map(|d| d.label as i64).collect();
    m.insert(
        "detection_labels".into(),
        Tensor::from_vec(labels, k, &cpu)?,
    );
    let m = m
        .into_iter()
        .map(|(k, v)| {
            let dtype = if v.dtype() == DType::I64 {
                DType::I64
            } else {
                DType::F32
            };
            Ok((k, v.to_dtype(dtype)?))
        })
        .collect::<Result<HashMap<_, _>>>()?;
    let bytes = safetensors::serialize(&m, None).context("serialising the tensors")?;
    candle_radet::fsutil::write_atomic(&args.out, |f| f.write_all(&bytes))
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{}: {} tensors, {n} candidates, {k} detections",
        args.out.display(),
        m.len()
    );
    Ok(())
}
