//! Times `detect` end to end and per stage.
//!
//! ```text
//! cargo run --release --example bench -- (--weights W | --random-weights R50 --classes 21) \
//!     [--image I | --size WxH] [--iters N] [--warmup N] [--batch N] [--json OUT.json]
//!     [--ab chain|panel|levels] [--candle]
//! cargo run --release --example bench -- --random-weights R50 --save-weights r50.safetensors
//! ```
//!
//! `--candle` runs candle's own ops everywhere (the fast kernels off): the
//! baseline. `--ab KNOB` builds a second detector with that kernel option
//! off and alternates the two.
//!
//! Besides the per-stage medians it reports `load_ms` (file to ready
//! `Detector`) and `first_ms` (the first detection after it).
//!
//! Stages: preprocess (resize, normalise, pad; plus image decoding, reported
//! separately as `decode_ms`, when `--image` is given), backbone, fpn, head,
//! postprocess (candidates + fusion). Figures are medians over `--iters`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use candle_radet::detector::Detector;
use candle_radet::kernels::{Avx512, KernelOptions, LayerTimes, Winograd};
use candle_radet::train::net::{NetOptions, TrainNet};
use candle_radet::{preprocess, Config};
use clap::Parser;
use image::{DynamicImage, RgbImage};

#[derive(Parser, Debug)]
#[command(about = "Benchmark RADet detection per stage")]
struct Args {
    /// Converted weights.
    #[arg(long, conflicts_with = "random_weights")]
    weights: Option<PathBuf>,
    /// Random weights of an architecture: R18, R34, R50, R101, R152 (FPN/head width 256).
    #[arg(long)]
    random_weights: Option<String>,
    /// Classes of the random-weights head.
    #[arg(long, default_value_t = 21)]
    classes: usize,
    /// With --random-weights: write that architecture, freshly initialised
    /// as `train` initialises it, to this file (loadable by `--weights`, to
    /// time loading from a file) and exit.
    #[arg(long, requires = "random_weights", value_name = "OUT.safetensors")]
    save_weights: Option<PathBuf>,
    /// Image to detect on (decoded every iteration).
    #[arg(long, conflicts_with = "size")]
    image: Option<PathBuf>,
    /// Synthetic image size WxH (default 640x480).
    #[arg(long)]
    size: Option<String>,
    #[arg(long, default_value_t = 10)]
    iters: usize,
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Also time `detect_batch` on this many copies of the image (0: skip).
    #[arg(long, default_value_t = 0)]
    batch: usize,
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also print every convolution's median wall time inside the network
    /// (x86-64: all fast-path lowerings, named).
    #[arg(long)]
    layers: bool,
    /// Run the f32 AVX-512 microkernel even where AMX is available.
    #[arg(long)]
    no_amx: bool,
    /// Where the AVX-512 microkernel (and AMX) runs: `auto` where the CPU
    /// has AMX (elsewhere as `off`), `on` wherever it has AVX-512, `off`
    /// nowhere (the `gemm`-crate lowering with Winograd).
    #[arg(long, default_value = "auto")]
    avx512: Avx512,
    /// On the `gemm`-crate path (CPUs without AVX-512), lower 3x3 convs to
    /// shifted GEMMs instead of Winograd.
    #[arg(long)]
    no_winograd: bool,
    /// On the `gemm`-crate path, Winograd F(2x2, 3x3) instead of F(4x4, 3x3).
    #[arg(long)]
    winograd_f2: bool,
    /// On the `gemm`-crate path, keep each Winograd conv's transformed
    /// weights once made (faster, larger) instead of making them per call.
    #[arg(long)]
    keep_winograd: bool,
    /// On the `gemm`-crate path, run the head's towers level by level
    /// instead of on all pyramid levels at once.
    #[arg(long)]
    no_levels: bool,
    /// Tuning: pack the full im2col of stride-1 convs (no row shift) on AMX.
    #[arg(long, hide = true, alias = "amx-no-rows")]
    no_rows: bool,
    /// Tuning: the most K rows per packed block of the f32 microkernels.
    #[arg(long, hide = true)]
    kc: Option<usize>,
    /// Tuning: the most K rows per packed block on the AMX path.
    #[arg(long, hide = true)]
    amx_kc: Option<usize>,
    /// Tuning: the most output pixels per work item.
    #[arg(long, hide = true)]
    band_max: Option<usize>,
    /// A/B in one process: a second detector built with this kernel
    /// option off, every other timed run on it, reporting both medians and
    /// the median of the paired off/on ratios. Runs next to each other see
    /// the same machine phase, so this resolves smaller differences than
    /// separate processes.
    #[arg(long, value_enum)]
    ab: Option<Knob>,
    /// Run candle's own ops everywhere (`KernelOptions::candle()`): the
    /// baseline the fast kernels are measured against.
    #[arg(long)]
    candle: bool,
    /// Threads of the detector's own pool (default: rayon's global pool).
    #[arg(long)]
    threads: Option<usize>,
}

/// The kernel options `--ab` can turn off.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum Knob {
    /// Block-to-block band chaining in the backbone.
    Chain,
    /// im2col bands sized to their panel.
    Panel,
    /// The head's towers on all levels at once.
    Levels,
    /// Winograd for the 3x3 convs (shifted GEMMs instead).
    Winograd,
    /// The AVX2 Winograd transforms (the portable ones instead).
    WinogradAvx2,
    /// The AVX-512F Winograd transforms (the AVX2 ones instead).
    WinogradAvx512,
    /// The fast kernels altogether (candle's ops instead).
    Fast,
}

impl Knob {
    /// `opts` with this knob off.
    fn off(self, opts: &KernelOptions) -> KernelOptions {
        let mut o = opts.clone();
        match self {
            Knob::Chain => o.chain = false,
            Knob::Panel => o.panel_bands = false,
            Knob::Levels => o.levels = false,
            Knob::Winograd => o.winograd = Winograd::Off,
            Knob::WinogradAvx2 => o.winograd_avx2 = false,
            Knob::WinogradAvx512 => o.winograd_avx512 = false,
            Knob::Fast => o.fast = false,
        }
        o
    }
}

impl Args {
    /// The kernel options the flags select.
    fn options(&self) -> KernelOptions {
        let d = KernelOptions::default();
        KernelOptions {
            fast: !self.candle,
            amx: !self.no_amx,
            avx512: self.avx512,
            winograd: match (self.no_winograd, self.winograd_f2) {
                (true, _) => Winograd::Off,
                (false, true) => Winograd::F2,
                (false, false) => Winograd::F4,
            },
            keep_winograd: self.keep_winograd,
            levels: !self.no_levels,
            threads: self.threads,
            micro: candle_radet::kernels::MicroTuning {
                kc: self.kc.unwrap_or(d.micro.kc),
                amx_kc: self.amx_kc.unwrap_or(d.micro.amx_kc),
                band_max: self.band_max.unwrap_or(d.micro.band_max),
                amx_rows: !self.no_rows,
            },
            ..d
        }
    }
}

/// Loads the detector the arguments describe, for `opts`.
/// The configuration `--random-weights ARCH --classes N` names.
fn random_config(arch: &str, classes: usize) -> Result<Config> {
    let depth: usize = arch
        .trim_start_matches(['R', 'r'])
        .parse()
        .with_context(|| format!("--random-weights {arch}: expected R18/R34/R50/R101/R152"))?;
    if classes == 0 {
        bail!("--classes must be at least 1");
    }
    Ok(Config::with_widths(
        depth,
        64,
        256,
        (0..classes).map(|i| format!("class_{i}")).collect(),
    ))
}

fn load(args: &Args, opts: KernelOptions) -> Result<Detector> {
    match (&args.weights, &args.random_weights) {
        (Some(w), _) => Detector::builder(w)
            .kernel_options(opts)
            .build()
            .with_context(|| format!("loading {}", w.display())),
        (None, Some(arch)) => {
            let cfg = random_config(arch, args.classes)?;
            Ok(Detector::random_builder(cfg, 0)
                .kernel_options(opts)
                .build()?)
        }
        (None, None) => bail!("give --weights W.safetensors or --random-weights R50"),
    }
}

/// `--ab`: medians of the runs with the knob on (even) and off (odd), and
/// of the off/on ratios of each pair of neighbouring runs, for the total
/// and the backbone, FPN and head.
fn ab_report(name: Knob, times: &[[f64; 6]], totals: &[f64]) {
    let pairs = totals.len() / 2;
    let col = |i: usize| -> Vec<f64> {
        match i {
            6 => totals.to_vec(),
            _ => times.iter().map(|t| t[i]).collect(),
        }
    };
    println!("A/B `{name:?}`, {pairs} pairs of neighbouring runs (on, off):");
    println!("{:<10} {:>9} {:>9} {:>10}", "", "on ms", "off ms", "off/on");
    for (label, i) in [("total", 6), ("backbone", 2), ("fpn", 3), ("head", 4)] {
        let v = col(i);
        let on: Vec<f64> = v.iter().step_by(2).copied().collect();
        let off: Vec<f64> = v.iter().skip(1).step_by(2).copied().collect();
        let ratios: Vec<f64> = on.iter().zip(&off).map(|(a, b)| b / a).collect();
        println!(
            "{label:<10} {:>9.1} {:>9.1} {:>10.3}",
            median(&on),
            median(&off),
            median(&ratios)
        );
    }
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .context("--size must be WxH, e.g. 640x480")?;
    let (w, h): (u32, u32) = (w.trim().parse()?, h.trim().parse()?);
    if w == 0 || h == 0 {
        bail!("--size {s}: empty image");
    }
    Ok((w, h))
}

/// A deterministic, textured test image (gradients plus hashed noise), so
/// the network sees something other than a constant.
fn synthetic(w: u32, h: u32) -> DynamicImage {
    DynamicImage::ImageRgb8(RgbImage::from_fn(w, h, |x, y| {
        let n = (x.wrapping_mul(73_856_093) ^ y.wrapping_mul(19_349_663)).wrapping_mul(83_492_791)
            >> 24;
        image::Rgb([
            ((x * 255 / w.max(1)) as u8).wrapping_add((n & 31) as u8),
            ((y * 255 / h.max(1)) as u8).wrapping_add(((n >> 2) & 31) as u8),
            (((x + y) * 127 / (w + h).max(1)) as u8).wrapping_add(((n >> 4) & 15) as u8),
        ])
    }))
}

/// Peak resident set so far (Linux `VmHWM`), in MB.
fn peak_rss_mb() -> Option<f64> {
    status_mb("VmHWM:")
}

/// Resident set now (Linux `VmRSS`), in MB.
fn rss_mb() -> Option<f64> {
    status_mb("VmRSS:")
}

fn status_mb(key: &str) -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(key))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

const STAGES: [&str; 6] = [
    "decode",
    "preprocess",
    "backbone",
    "fpn",
    "head",
    "postprocess",
];

fn main() -> Result<()> {
    let args = Args::parse();
    if let (Some(out), Some(arch)) = (&args.save_weights, &args.random_weights) {
        let cfg = random_config(arch, args.classes)?;
        let net = TrainNet::init(&cfg, 0, NetOptions::fine_tune(), &Device::Cpu)?;
        net.save(out)
            .with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
        return Ok(());
    }
    let times = LayerTimes::default();
    let opts = KernelOptions {
        profile: args.layers.then(|| times.clone()),
        ..args.options()
    };
    let t_load = Instant::now();
    let det = load(&args, opts.clone())?;
    let load_ms = t_load.elapsed().as_secs_f64() * 1e3;
    let (rss_load, peak_load) = (rss_mb(), peak_rss_mb());
    // `--ab`: the same weights with the knob off (not profiled).
    let det_off = match args.ab {
        Some(knob) => Some(load(
            &args,
            KernelOptions {
                profile: None,
                ..knob.off(&opts)
            },
        )?),
        None => None,
    };
    let (img, label) = match (&args.image, &args.size) {
        (Some(p), _) => (
            preprocess::load_image(p).with_context(|| format!("reading {}", p.display()))?,
            p.display().to_string(),
        ),
        (None, s) => {
            let (w, h) = parse_size(s.as_deref().unwrap_or("640x480"))?;
            (synthetic(w, h), format!("synthetic {w}x{h}"))
        }
    };
    let threads = det.model().threads();
    let cfg = det.config();
    println!(
        "R{} base {} width {} classes {}, {label}, {threads} threads, {} warm-up + {} timed runs",
        cfg.backbone.depth,
        cfg.backbone.base_channels,
        cfg.neck.out_channels,
        cfg.head.num_classes,
        args.warmup,
        args.iters
    );

    let mut stage_times: Vec<[f64; 6]> = Vec::new();
    let mut totals = Vec::new();
    let mut n_cands = 0;
    let mut n_dets = 0;
    // The first detection after loading (on an image decoded beforehand).
    let t_first = Instant::now();
    det.detect(&img)?;
    let first_ms = t_first.elapsed().as_secs_f64() * 1e3;
    let (rss_first, peak_first) = (rss_mb(), peak_rss_mb());
    times.take();
    let mut layer_ns: Vec<(String, Vec<u64>)> = Vec::new();
    if let Some(off) = &det_off {
        // Its first use (weights transformed on first use) off the clock.
        off.detect(&img)?;
    }
    let n_runs = args.warmup + args.iters.max(1);
    // All runs from one pool thread, as before: a driver thread that stays
    // the same keeps its scratch buffers warm (a new `install` per run can
    // land on the other thread; both then grow full-size buffers).
    let main_det = &det;
    main_det.install(|| -> Result<()> {
        for it in 0..n_runs {
            // With `--ab`, timed runs alternate on, off, on, ...
            let det = match &det_off {
                Some(off) if it >= args.warmup && (it - args.warmup) % 2 == 1 => off,
                _ => &det,
            };
            // On the detector's threads, as `detect` runs.
            det.install(|| -> Result<()> {
                let mut t = [0f64; 6];
                let start = Instant::now();
                let mut lap = Instant::now();
                let mut mark = |i: usize, lap: &mut Instant| {
                    t[i] = lap.elapsed().as_secs_f64() * 1e3;
                    *lap = Instant::now();
                };
                let owned;
                let decoded = match &args.image {
                    Some(p) => {
                        owned = preprocess::load_image(p)?;
                        &owned
                    }
                    None => &img,
                };
                mark(0, &mut lap);
                let pre = det.preprocess(decoded)?;
                mark(1, &mut lap);
                let c = det.model().backbone.forward(&pre.tensor)?;
                mark(2, &mut lap);
                let p = det.model().neck.forward(&c[1..])?;
                mark(3, &mut lap);
                let out = det.model().head.forward(&p)?;
                mark(4, &mut lap);
                let cands = det.candidates(&out, 0, &pre.meta)?;
                let dets = det.to_detections(&det.fuse(&cands));
                mark(5, &mut lap);
                let total = start.elapsed().as_secs_f64() * 1e3;
                n_cands = cands.boxes.len();
                n_dets = dets.len();
                if it >= args.warmup {
                    stage_times.push(t);
                    totals.push(total);
                }
                if args.layers {
                    let rec = times.take();
                    if it >= args.warmup && !rec.is_empty() {
                        if layer_ns.is_empty() {
                            layer_ns = rec.into_iter().map(|(d, ns)| (d, vec![ns])).collect();
                        } else {
                            for (slot, (_, ns)) in layer_ns.iter_mut().zip(rec) {
                                slot.1.push(ns);
                            }
                        }
                    }
                }
                Ok(())
            })?;
        }
        Ok(())
    })?;
    if !layer_ns.is_empty() {
        println!("{:<4} {:<44} {:>9}", "#", "conv (in-network)", "median ms");
        let mut sum = 0.0;
        for (i, (d, ns)) in layer_ns.iter().enumerate() {
            let ms: Vec<f64> = ns.iter().map(|&n| n as f64 * 1e-6).collect();
            let m = median(&ms);
            sum += m;
            println!("{i:<4} {d:<44} {m:>9.2}");
        }
        println!("sum of conv medians {sum:.1} ms");
    }
    if let Some(knob) = args.ab {
        ab_report(knob, &stage_times, &totals);
        // The figures below (and the JSON): the runs with the knob on.
        stage_times = stage_times.into_iter().step_by(2).collect();
        totals = totals.into_iter().step_by(2).collect();
    }
    let stage_med: Vec<f64> = (0..6)
        .map(|i| median(&stage_times.iter().map(|t| t[i]).collect::<Vec<_>>()))
        .collect();
    let total_med = median(&totals);
    let total_min = totals.iter().cloned().fold(f64::INFINITY, f64::min);
    println!(
        "load {load_ms:.1} ms, first detection {first_ms:.1} ms; {n_cands} candidates, {n_dets} detections"
    );
    println!("{:<12} {:>10}", "stage", "median ms");
    for (name, v) in STAGES.iter().zip(&stage_med) {
        if *name == "decode" && args.image.is_none() {
            continue;
        }
        println!("{name:<12} {v:>10.1}");
    }
    println!(
        "{:<12} {:>10.1}   (min {:.1})",
        "total", total_med, total_min
    );

    let mut batch_json = serde_json::Value::Null;
    if args.batch > 0 {
        let imgs = vec![img.clone(); args.batch];
        det.detect_batch(&imgs)?; // warm-up
        let runs = args.iters.clamp(1, 3);
        let mut secs = Vec::new();
        for _ in 0..runs {
            let t = Instant::now();
            let r = det.detect_batch(&imgs)?;
            secs.push(t.elapsed().as_secs_f64());
            assert_eq!(r.len(), args.batch);
        }
        let s = median(&secs);
        let ips = args.batch as f64 / s;
        println!(
            "batch of {}: {:.2} s median of {runs}, {ips:.2} images/s",
            args.batch, s
        );
        batch_json =
            serde_json::json!({ "images": args.batch, "median_s": s, "images_per_s": ips });
    }
    let rss = peak_rss_mb();
    if let Some(r) = rss {
        let mb = |v: Option<f64>| v.map_or("?".into(), |v| format!("{v:.0}"));
        println!(
            "peak RSS {r:.0} MB (after loading: {} MB, peak {}; after the first detection: {} MB, peak {})",
            mb(rss_load),
            mb(peak_load),
            mb(rss_first),
            mb(peak_first)
        );
    }
    if let Some(path) = &args.json {
        let j = serde_json::json!({
            "total_ms": total_med,
            "min_ms": total_min,
            "load_ms": load_ms,
            "first_ms": first_ms,
            "stages": {
                "decode_ms": stage_med[0],
                "preprocess_ms": stage_med[1],
                "backbone_ms": stage_med[2],
                "fpn_ms": stage_med[3],
                "head_ms": stage_med[4],
                "postprocess_ms": stage_med[5],
            },
            "threads": threads,
            "peak_rss_mb": rss,
            "rss_mb": {
                "after_load": rss_load,
                "peak_during_load": peak_load,
                "after_first": rss_first,
                "peak_during_first": peak_first,
            },
            "iters": stage_times.len(),
            "candidates": n_cands,
            "detections": n_dets,
            "batch": batch_json,
        });
        std::fs::write(path, serde_json::to_string_pretty(&j)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
