//! Validation AP of several `train` runs over iterations, in one picture.
//!
//! ```text
//! cargo run --release --example curves -- --run center=runs/abl-center --run mbd=runs/abl-mbd \
//!     --run mask=runs/abl-mask --out docs/ablation-val-ap.png [--metric ap|ap50] [--json O]
//! ```
//!
//! Reads each run's `log.jsonl` (the `val_ap` / `val_ap50` lines `train
//! --eval-every` writes), draws one line per run and prints the points as
//! a table (and with `--json`, writes them).

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_radet::draw::chart::{line_chart, Chart, Line};
use candle_radet::draw::{palette, save_png};
use clap::{Parser, ValueEnum};

#[derive(Parser, Debug)]
#[command(about = "Validation AP of training runs side by side")]
struct Args {
    /// A run directory, optionally labelled: `LABEL=DIR` (default label:
    /// the directory's name). Repeat for each run.
    #[arg(long, required = true)]
    run: Vec<String>,
    /// The picture to write (PNG).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_enum, default_value_t = Metric::Ap)]
    metric: Metric,
    /// Also write the points as JSON (`{label: [[iter, value], ...]}`).
    #[arg(long)]
    json: Option<PathBuf>,
    #[arg(long, default_value_t = 800)]
    width: u32,
    #[arg(long, default_value_t = 400)]
    height: u32,
}

#[derive(ValueEnum, Clone, Copy, Debug)]
enum Metric {
    /// COCO AP (0.5:0.95).
    Ap,
    /// AP at IoU 0.5.
    Ap50,
}

impl Metric {
    fn key(self) -> &'static str {
        match self {
            Metric::Ap => "val_ap",
            Metric::Ap50 => "val_ap50",
        }
    }
}

/// `(iteration, value)` of `key` in a run's log.
fn read_points(log: &Path, key: &str) -> Result<Vec<(f64, f64)>> {
    let f = std::fs::File::open(log).with_context(|| format!("opening {}", log.display()))?;
    let mut pts = Vec::new();
    for (n, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.with_context(|| format!("reading {}", log.display()))?;
        let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) else {
            // A line cut by a killed run (it resumes from the checkpoint).
            eprintln!("{}:{}: not JSON, skipped", log.display(), n + 1);
            continue;
        };
        if let (Some(i), Some(y)) = (v["iter"].as_u64(), v[key].as_f64()) {
            pts.push((i as f64, y));
        }
    }
    Ok(pts)
}

fn main() -> Result<()> {
    let args = Args::parse();
    let mut lines = Vec::new();
    let mut table: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    for (i, spec) in args.run.iter().enumerate() {
        let (label, dir) = match spec.split_once('=') {
            Some((l, d)) => (l.to_string(), PathBuf::from(d)),
            None => {
                let d = PathBuf::from(spec);
                let l = d
                    .file_name()
                    .map_or(spec.clone(), |n| n.to_string_lossy().into());
                (l, d)
            }
        };
        let points = read_points(&dir.join("log.jsonl"), args.metric.key())?;
        if points.is_empty() {
            bail!(
                "{}: no {} lines (train with --val-data and --eval-every)",
                dir.join("log.jsonl").display(),
                args.metric.key()
            );
        }
        table.insert(label.clone(), points.clone());
        lines.push(Line {
            label,
            color: palette(i),
            points,
        });
    }
    let y_top = lines
        .iter()
        .flat_map(|l| l.points.iter().map(|p| p.1))
        .fold(0.0f64, f64::max);
    // The y range: the next tenth above the best value.
    let y_max = ((y_top * 10.0).floor() + 1.0) / 10.0;
    let chart = Chart {
        title: format!(
            "validation {}",
            args.metric.key().trim_start_matches("val_")
        ),
        x_label: "iteration".into(),
        y_max,
        lines,
    };
    let img = line_chart(&chart, args.width, args.height);
    save_png(&img, &args.out).with_context(|| format!("writing {}", args.out.display()))?;
    for (label, pts) in &table {
        let row: Vec<String> = pts.iter().map(|(i, v)| format!("{i:.0}: {v:.3}")).collect();
        println!("{label:>10}  {}", row.join("  "));
    }
    if let Some(j) = &args.json {
        candle_radet::fsutil::write_bytes_atomic(
            j,
            serde_json::to_string_pretty(&table)?.as_bytes(),
        )
        .with_context(|| format!("writing {}", j.display()))?;
    }
    println!("wrote {}", args.out.display());
    Ok(())
}
