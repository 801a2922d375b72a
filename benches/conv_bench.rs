//! Times the fast convolution (`kernels::PackedConv`) against candle's own
//! `conv2d` on every convolution shape of RADet R50 at 640x480, side by side,
//! and sums them into a whole-network estimate (convolutions only).
//!
//! ```text
//! cargo bench --bench conv_bench -- --iters 5
//! ```
//!
//! The machines are shared: absolute numbers are noisy, the ratio measured in
//! one run (interleaved) is the figure to trust.

use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use std::collections::HashMap;

use candle_core::DType;
use candle_radet::kernels::{
    max_pool2d, Avx512, FusedGroupNorm, KernelOptions, PackedConv, Winograd,
};
use candle_radet::{Config, RadetModel, VarBuilder};
use clap::Parser;

#[derive(Parser, Debug)]
#[command(about = "Fast conv vs candle conv2d on the RADet R50 layer shapes")]
struct Args {
    /// Timed runs per shape and implementation (the median is reported).
    #[arg(long, default_value_t = 5)]
    iters: usize,

    /// Input size WxH of the network.
    #[arg(long, default_value = "640x480")]
    size: String,

    /// Skip candle's conv2d (only time ours).
    #[arg(long)]
    no_candle: bool,

    /// Largest K block of the microkernel (tuning; default the library's).
    #[arg(long)]
    kc: Option<usize>,

    /// Most output pixels per microkernel work item (tuning).
    #[arg(long)]
    band_max: Option<usize>,

    /// Also time the `gemm`-crate lowering (the default path of CPUs without
    /// AVX-512, and of other architectures), interleaved with ours.
    #[arg(long)]
    gemm: bool,

    /// Skip the 2048^3 sgemm calibration.
    #[arg(long)]
    no_calibration: bool,

    /// Only shapes whose name contains this.
    #[arg(long)]
    filter: Option<String>,

    /// Also time ours with this many output pixels per band (0: unbanded),
    /// interleaved with the default, to tune the banding.
    #[arg(long)]
    band: Option<usize>,

    /// Instead of single layers, time the whole R50 network (random weights)
    /// per stage, fast kernels vs candle's own ops, and report peak RSS.
    #[arg(long)]
    network: bool,

    /// Run the f32 AVX-512 microkernel even where AMX is available.
    #[arg(long)]
    no_amx: bool,

    /// Where the AVX-512 microkernel (and AMX) runs: `auto` where the CPU
    /// has AMX (elsewhere as `off`), `on` wherever it has AVX-512, `off`
    /// nowhere (the `gemm`-crate lowering with Winograd).
    #[arg(long, default_value = "auto")]
    avx512: Avx512,

    /// No Winograd on the `gemm`-crate path.
    #[arg(long)]
    no_winograd: bool,

    /// Winograd F(2x2, 3x3) instead of F(4x4, 3x3) on the `gemm`-crate path.
    #[arg(long)]
    winograd_f2: bool,

    /// Also time ours with Winograd F(2x2, 3x3), interleaved with the
    /// default (F(4x4, 3x3)), on the `gemm`-crate path.
    #[arg(long)]
    f2: bool,

    /// Number of classes of the head (width of atss_cls).
    #[arg(long, default_value_t = 21)]
    classes: usize,

    /// (Passed by `cargo bench`.)
    #[arg(long, hide = true)]
    bench: bool,
}

impl Args {
    /// The kernel options the flags select.
    fn options(&self) -> KernelOptions {
        let d = KernelOptions::default();
        KernelOptions {
            amx: !self.no_amx,
            avx512: self.avx512,
            winograd: match (self.no_winograd, self.winograd_f2) {
                (true, _) => Winograd::Off,
                (false, true) => Winograd::F2,
                (false, false) => Winograd::F4,
            },
            micro: candle_radet::kernels::MicroTuning {
                kc: self.kc.unwrap_or(d.micro.kc),
                band_max: self.band_max.unwrap_or(d.micro.band_max),
                ..d.micro
            },
            ..d
        }
    }
}

/// One convolution shape of the network and how often it occurs.
struct Shape {
    name: String,
    count: usize,
    ci: usize,
    co: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
}

impl Shape {
    fn out_hw(&self) -> (usize, usize) {
        let p = self.k / 2;
        (
            (self.h + 2 * p - self.k) / self.stride + 1,
            (self.w + 2 * p - self.k) / self.stride + 1,
        )
    }

    fn gflop(&self) -> f64 {
        let (ho, wo) = self.out_hw();
        2.0 * (self.co * self.ci * self.k * self.k * ho * wo) as f64 * 1e-9
    }
}

/// Every convolution of ResNet-50 + FPN + RADet head at input `h × w`.
fn r50_shapes(h: usize, w: usize, classes: usize) -> Vec<Shape> {
    let mut v = Vec::new();
    let mut add = |name: String, count, ci, co, h, w, k, stride| {
        v.push(Shape {
            name,
            count,
            ci,
            co,
            h,
            w,
            k,
            stride,
        })
    };
    let down = |x: usize, s: usize| (x - 1) / s + 1; // 3x3/7x7 with pad k/2, and 1x1
    let (h2, w2) = (down(h, 2), down(w, 2));
    add("stem 7x7/2 3->64".into(), 1, 3, 64, h, w, 7, 2);
    let (mut fh, mut fw) = (down(h2, 2), down(w2, 2)); // after the max pool
    let mut cin = 64;
    let mut c_fpn_in = Vec::new();
    for (i, (blocks, width)) in [(3usize, 64usize), (4, 128), (6, 256), (3, 512)]
        .into_iter()
        .enumerate()
    {
        let s = if i == 0 { 1 } else { 2 };
        let (oh, ow) = (down(fh, s), down(fw, s));
        let l = format!("layer{}", i + 1);
        add(
            format!("{l} conv1 1x1 {cin}->{width} (b0)"),
            1,
            cin,
            width,
            fh,
            fw,
            1,
            1,
        );
        add(
            format!("{l} conv2 3x3/{s} {width} (b0)"),
            1,
            width,
            width,
            fh,
            fw,
            3,
            s,
        );
        add(
            format!("{l} conv3 1x1 {width}->{}", 4 * width),
            blocks,
            width,
            4 * width,
            oh,
            ow,
            1,
            1,
        );
        add(
            format!("{l} downsample 1x1/{s} {cin}->{}", 4 * width),
            1,
            cin,
            4 * width,
            fh,
            fw,
            1,
            s,
        );
        if blocks > 1 {
            add(
                format!("{l} conv1 1x1 {}->{width}", 4 * width),
                blocks - 1,
                4 * width,
                width,
                oh,
                ow,
                1,
                1,
            );
            add(
                format!("{l} conv2 3x3 {width}"),
                blocks - 1,
                width,
                width,
                oh,
                ow,
                3,
                1,
            );
        }
        cin = 4 * width;
        (fh, fw) = (oh, ow);
        if i >= 1 {
            c_fpn_in.push((cin, oh, ow));
        }
    }
    let mut levels = Vec::new();
    for (j, &(c, lh, lw)) in c_fpn_in.iter().enumerate() {
        add(
            format!("fpn lateral{j} 1x1 {c}->256"),
            1,
            c,
            256,
            lh,
            lw,
            1,
            1,
        );
        add(
            format!("fpn conv{j} 3x3 256 @{lh}x{lw}"),
            1,
            256,
            256,
            lh,
            lw,
            3,
            1,
        );
        levels.push((lh, lw));
    }
    let (mut lh, mut lw) = *levels.last().expect("three levels");
    for j in 3..5 {
        add(
            format!("fpn conv{j} 3x3/2 256 @{lh}x{lw}"),
            1,
            256,
            256,
            lh,
            lw,
            3,
            2,
        );
        (lh, lw) = (down(lh, 2), down(lw, 2));
        levels.push((lh, lw));
    }
    for (l, &(lh, lw)) in levels.iter().enumerate() {
        add(
            format!("head P{} tower 3x3 256 @{lh}x{lw}", l + 3),
            8,
            256,
            256,
            lh,
            lw,
            3,
            1,
        );
        add(
            format!("head P{} cls 3x3 256->{classes}", l + 3),
            1,
            256,
            classes,
            lh,
            lw,
            3,
            1,
        );
        add(
            format!("head P{} reg 3x3 256->4", l + 3),
            1,
            256,
            4,
            lh,
            lw,
            3,
            1,
        );
        add(
            format!("head P{} iou 3x3 256->1", l + 3),
            1,
            256,
            1,
            lh,
            lw,
            3,
            1,
        );
    }
    v
}

/// CPU time of all threads of this process so far, in seconds (Linux
/// schedstat; 0 elsewhere). Less sensitive than wall time to other processes
/// on a shared machine.
fn cpu_seconds() -> f64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
        return 0.0;
    };
    dir.filter_map(|e| {
        let p = e.ok()?.path().join("schedstat");
        let s = std::fs::read_to_string(p).ok()?;
        s.split_whitespace().next()?.parse::<f64>().ok()
    })
    .sum::<f64>()
        * 1e-9
}

/// Per variant: (minimum wall seconds, mean CPU seconds) per call. The
/// variants run interleaved, so drift from other processes hits all alike;
/// the minimum is the run least disturbed by them.
fn time_interleaved(
    iters: usize,
    fs: &mut [Box<dyn FnMut() -> Result<()> + '_>],
) -> Result<Vec<(f64, f64)>> {
    for f in fs.iter_mut() {
        f()?; // warm-up: scratch buffers, page faults
    }
    let mut res = vec![(f64::INFINITY, 0.0); fs.len()];
    for _ in 0..iters {
        for (f, r) in fs.iter_mut().zip(res.iter_mut()) {
            let c0 = cpu_seconds();
            let s = Instant::now();
            f()?;
            r.0 = r.0.min(s.elapsed().as_secs_f64());
            r.1 += (cpu_seconds() - c0) / iters as f64;
        }
    }
    Ok(res)
}

fn main() -> Result<()> {
    let args = Args::parse();
    let (w, h) = args
        .size
        .split_once('x')
        .and_then(|(a, b)| Some((a.parse::<usize>().ok()?, b.parse::<usize>().ok()?)))
        .context("--size must be WxH, e.g. 640x480")?;
    let iters = args.iters.max(1);
    let opts = args.options();
    let dev = Device::Cpu;
    if args.network {
        return network(h, w, iters, args.classes, args.no_candle, args.gemm, &opts);
    }
    let shapes = r50_shapes(h, w, args.classes);
    println!(
        "input {w}x{h}, {} threads, min of {iters} interleaved runs; shared machine: absolute numbers are noisy",
        candle_core::utils::get_num_threads()
    );
    println!(
        "{:<38} {:>3} {:>7} {:>9} {:>8} {:>8} {:>9} {:>8} {:>8} {:>6}",
        "shape",
        "n",
        "GFLOP",
        "ours ms",
        "GFLOP/s",
        "cpu ms",
        "candle ms",
        "GFLOP/s",
        "cpu ms",
        "x"
    );
    if !args.no_calibration {
        calibrate(iters)?;
    }
    let mut names = vec!["ours".to_string()];
    if let Some(b) = args.band {
        names.push(format!("ours band={b}"));
    }
    if args.f2 {
        names.push("ours F2".into());
    }
    if args.gemm {
        names.push("gemm".into());
    }
    if !args.no_candle {
        names.push("candle".into());
    }
    print!("{:<38} {:>3} {:>7}", "shape", "n", "GFLOP");
    for v in &names {
        print!(
            " | {:>14} {:>7} {:>7}",
            format!("{v} ms"),
            "GFLOP/s",
            "cpu ms"
        );
    }
    println!();
    let mut tot_flop = 0.0;
    let mut tot = vec![(0.0, 0.0); names.len()];
    for s in &shapes {
        if let Some(f) = &args.filter {
            if !s.name.contains(f.as_str()) {
                continue;
            }
        }
        let x = Tensor::randn(0f32, 1.0, (1, s.ci, s.h, s.w), &dev)?;
        let wt = Tensor::randn(0f32, 0.05, (s.co, s.ci, s.k, s.k), &dev)?;
        let b = Tensor::randn(0f32, 0.1, s.co, &dev)?;
        // The variants are packed only when asked for.
        let pack =
            |o: &KernelOptions| PackedConv::with_options(&wt, Some(&b), s.stride, s.k / 2, o);
        let conv = pack(&opts)?;
        let mut fs: Vec<Box<dyn FnMut() -> Result<()>>> = vec![Box::new(|| {
            conv.forward(&x, true, None)?;
            Ok(())
        })];
        if let Some(band_pixels) = args.band {
            let (c, x) = (
                pack(&KernelOptions {
                    band_pixels,
                    ..opts.clone()
                })?,
                &x,
            );
            fs.push(Box::new(move || {
                c.forward(x, true, None)?;
                Ok(())
            }));
        }
        if args.f2 {
            let f2 = KernelOptions {
                winograd: Winograd::F2,
                ..opts.clone()
            };
            let (c, x) = (pack(&f2)?, &x);
            fs.push(Box::new(move || {
                c.forward(x, true, None)?;
                Ok(())
            }));
        }
        if args.gemm {
            let gemm = KernelOptions {
                avx512: Avx512::Off,
                ..opts.clone()
            };
            let (c, x) = (pack(&gemm)?, &x);
            fs.push(Box::new(move || {
                c.forward(x, true, None)?;
                Ok(())
            }));
        }
        if !args.no_candle {
            fs.push(Box::new(|| {
                conv.forward_candle(&x, true, None)?;
                Ok(())
            }));
        }
        let res = time_interleaved(iters, &mut fs)?;
        let g = s.gflop();
        print!("{:<38} {:>3} {:>7.3}", s.name, s.count, g);
        for (r, t) in res.iter().zip(tot.iter_mut()) {
            print!(" | {:>14.2} {:>7.1} {:>7.2}", r.0 * 1e3, g / r.0, r.1 * 1e3);
            t.0 += r.0 * s.count as f64;
            t.1 += r.1 * s.count as f64;
        }
        println!();
        tot_flop += g * s.count as f64;
    }
    println!("network convs: {tot_flop:.2} GFLOP (sum over shapes of count x min time)");
    let gn = gn_times(h, w, iters, args.filter.as_deref())?;
    for (v, t) in names.iter().zip(&tot) {
        println!(
            "  {v:<16} {:.3} s ({:.1} GFLOP/s); CPU {:.3} s, i.e. {:.3} s on 2 otherwise idle cores if both stay busy",
            t.0,
            tot_flop / t.0,
            t.1,
            t.1 / 2.0
        );
    }
    if args.filter.as_deref().is_none_or(|f| "maxpool".contains(f)) {
        let x = Tensor::randn(0f32, 1.0, (1, 64, h.div_ceil(2), w.div_ceil(2)), &dev)?.relu()?;
        let r = time_interleaved(
            iters,
            &mut [
                Box::new(|| {
                    max_pool2d(&x, 3, 2, 1)?;
                    Ok(())
                }),
                Box::new(|| {
                    // What the stem did before: two zero-padding copies, candle's pool.
                    x.pad_with_zeros(2, 1, 1)?
                        .pad_with_zeros(3, 1, 1)?
                        .max_pool2d_with_stride(3, 2)?;
                    Ok(())
                }),
            ],
        )?;
        println!(
            "stem max pool 3x3/2 on 64x{}x{}: ours {:.1} ms, candle pad+pool {:.1} ms",
            h.div_ceil(2),
            w.div_ceil(2),
            r[0].0 * 1e3,
            r[1].0 * 1e3
        );
    }
    if let Some((ours, candle)) = gn {
        println!(
            "head GroupNorm+ReLU (40 per image): fused {:.1} ms, candle-nn {:.1} ms",
            ours * 1e3,
            candle * 1e3
        );
    }
    Ok(())
}

/// Total time of the head's 40 GroupNorm+ReLU (8 per level), fused vs
/// candle-nn, or `None` when filtered out.
fn gn_times(h: usize, w: usize, iters: usize, filter: Option<&str>) -> Result<Option<(f64, f64)>> {
    if filter.is_some_and(|f| !"groupnorm".contains(f)) {
        return Ok(None);
    }
    let dev = Device::Cpu;
    let gamma = Tensor::randn(1f32, 0.1, 256, &dev)?;
    let beta = Tensor::randn(0f32, 0.1, 256, &dev)?;
    let gn = FusedGroupNorm::new(gamma, beta, 32, 1e-5)?;
    let (mut lh, mut lw) = ((h - 1) / 8 + 1, (w - 1) / 8 + 1);
    let (mut ours, mut candle) = (0.0, 0.0);
    for _ in 0..5 {
        let x = Tensor::randn(0f32, 1.0, (1, 256, lh, lw), &dev)?;
        let r = time_interleaved(
            iters,
            &mut [
                Box::new(|| {
                    gn.forward(&x, true)?;
                    Ok(())
                }),
                Box::new(|| {
                    gn.forward_candle(&x, true)?;
                    Ok(())
                }),
            ],
        )?;
        ours += 8.0 * r[0].0;
        candle += 8.0 * r[1].0;
        (lh, lw) = ((lh - 1) / 2 + 1, (lw - 1) / 2 + 1);
    }
    Ok(Some((ours, candle)))
}

/// What the GEMM engine gives right now on this (shared) machine: a 2048^3
/// sgemm through candle's matmul. Returns GFLOP per CPU-second.
fn calibrate(iters: usize) -> Result<f64> {
    let dev = Device::Cpu;
    let n = 2048;
    let a = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
    let b = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
    let (t, cpu) = time_interleaved(
        iters,
        &mut [Box::new(|| {
            a.matmul(&b)?;
            Ok(())
        })],
    )?[0];
    let g = 2.0 * (n * n * n) as f64 * 1e-9;
    println!(
        "calibration: {n}^3 sgemm (candle matmul) {:.1} ms, {:.1} GFLOP/s wall, {:.1} GFLOP per CPU-second",
        t * 1e3,
        g / t,
        g / cpu
    );
    Ok(g / cpu)
}

/// Random R50 weights under the official key names: He-initialised convs,
/// BatchNorm statistics near identity, so activations stay in range.
fn random_r50(classes: usize, dev: &Device) -> Result<HashMap<String, Tensor>> {
    let mut m = HashMap::new();
    let conv = |m: &mut HashMap<String, Tensor>,
                name: &str,
                co: usize,
                ci: usize,
                k: usize,
                bias: bool|
     -> Result<()> {
        let std = (2.0 / (ci * k * k) as f64).sqrt();
        m.insert(
            format!("{name}.weight"),
            Tensor::randn(0f32, std as f32, (co, ci, k, k), dev)?,
        );
        if bias {
            m.insert(format!("{name}.bias"), Tensor::randn(0f32, 0.01, co, dev)?);
        }
        Ok(())
    };
    let norm = |m: &mut HashMap<String, Tensor>, name: &str, c: usize, bn: bool| -> Result<()> {
        m.insert(format!("{name}.weight"), Tensor::randn(1f32, 0.1, c, dev)?);
        m.insert(format!("{name}.bias"), Tensor::randn(0f32, 0.1, c, dev)?);
        if bn {
            m.insert(
                format!("{name}.running_mean"),
                Tensor::randn(0f32, 0.1, c, dev)?,
            );
            let v = (Tensor::randn(0f32, 0.1, c, dev)?.abs()? + 1.0)?;
            m.insert(format!("{name}.running_var"), v);
        }
        Ok(())
    };
    conv(&mut m, "backbone.conv1", 64, 3, 7, false)?;
    norm(&mut m, "backbone.bn1", 64, true)?;
    let mut cin = 64;
    for (i, blocks) in [3usize, 4, 6, 3].into_iter().enumerate() {
        let width = 64 << i;
        for b in 0..blocks {
            let p = format!("backbone.layer{}.{b}", i + 1);
            let ci = if b == 0 { cin } else { 4 * width };
            conv(&mut m, &format!("{p}.conv1"), width, ci, 1, false)?;
            conv(&mut m, &format!("{p}.conv2"), width, width, 3, false)?;
            conv(&mut m, &format!("{p}.conv3"), 4 * width, width, 1, false)?;
            for j in 1..=3 {
                let c = if j == 3 { 4 * width } else { width };
                norm(&mut m, &format!("{p}.bn{j}"), c, true)?;
            }
            if b == 0 {
                conv(
                    &mut m,
                    &format!("{p}.downsample.0"),
                    4 * width,
                    ci,
                    1,
                    false,
                )?;
                norm(&mut m, &format!("{p}.downsample.1"), 4 * width, true)?;
            }
        }
        cin = 4 * width;
    }
    for (j, c) in [512usize, 1024, 2048].into_iter().enumerate() {
        conv(
            &mut m,
            &format!("neck.lateral_convs.{j}.conv"),
            256,
            c,
            1,
            true,
        )?;
    }
    for j in 0..5 {
        conv(
            &mut m,
            &format!("neck.fpn_convs.{j}.conv"),
            256,
            256,
            3,
            true,
        )?;
    }
    for tower in ["cls_convs", "reg_convs"] {
        for j in 0..4 {
            conv(
                &mut m,
                &format!("bbox_head.{tower}.{j}.conv"),
                256,
                256,
                3,
                false,
            )?;
            norm(&mut m, &format!("bbox_head.{tower}.{j}.gn"), 256, false)?;
        }
    }
    conv(&mut m, "bbox_head.atss_cls", classes, 256, 3, true)?;
    conv(&mut m, "bbox_head.atss_reg", 4, 256, 3, true)?;
    conv(&mut m, "bbox_head.atss_centerness", 1, 256, 3, true)?;
    for l in 0..5 {
        m.insert(
            format!("bbox_head.scales.{l}.scale"),
            Tensor::new(1f32, dev)?,
        );
    }
    Ok(m)
}

/// Peak resident set of this process (VmHWM), in MB.
fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// The whole R50 network at `w × h`, per stage, fast kernels vs candle.
fn network(
    h: usize,
    w: usize,
    iters: usize,
    classes: usize,
    no_candle: bool,
    gemm: bool,
    opts: &KernelOptions,
) -> Result<()> {
    let dev = Device::Cpu;
    let names: Vec<String> = (1..=classes).map(|i| format!("class_{i}")).collect();
    let cfg = Config::with_widths(50, 64, 256, names);
    let vb = VarBuilder::from_tensors(random_r50(classes, &dev)?, DType::F32, &dev);
    let model = RadetModel::with_options(&cfg, vb.clone(), opts)
        .context("building the random R50 model")?;
    // The same weights packed for the `gemm`-crate lowering, and for
    // candle's own ops.
    let gemm_opts = KernelOptions {
        avx512: Avx512::Off,
        ..opts.clone()
    };
    let model_gemm = RadetModel::with_options(&cfg, vb.clone(), &gemm_opts)
        .context("building the gemm-lowered model")?;
    let model_candle = RadetModel::with_options(&cfg, vb, &KernelOptions::candle())
        .context("building the candle model")?;
    let x = Tensor::randn(0f32, 1.0, (1, 3, h, w), &dev)?;
    // Results agree (a quick check that both paths compute the same).
    let ours = model.forward(&x)?;
    if !no_candle {
        let theirs = model_candle.forward(&x)?;
        let d = (&ours.cls[0] - &theirs.cls[0])?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        let m = theirs.cls[0]
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        println!(
            "head.cls.0 fast vs candle: max diff {:.2e} of max {m:.3}",
            d
        );
    }
    let calib = calibrate(iters.min(3))?;
    let mut variants = vec![("fast", &model)];
    if gemm {
        variants.push(("gemm", &model_gemm));
    }
    if !no_candle {
        variants.push(("candle", &model_candle));
    }
    let mut cpu = vec![0.0; variants.len()];
    // [variant][stage] -> times
    let mut t = vec![vec![Vec::new(); 4]; variants.len()];
    for _ in 0..iters {
        for (vi, &(_, model)) in variants.iter().enumerate() {
            let c0 = cpu_seconds();
            let s0 = Instant::now();
            let c = model.backbone.forward(&x)?;
            let s1 = Instant::now();
            let p = model.neck.forward(&c[1..])?;
            let s2 = Instant::now();
            let hd = model.head.forward(&p)?;
            drop(hd);
            let s3 = Instant::now();
            cpu[vi] += (cpu_seconds() - c0) / iters as f64;
            for (k, d) in [s1 - s0, s2 - s1, s3 - s2, s3 - s0].into_iter().enumerate() {
                t[vi][k].push(d.as_secs_f64());
            }
        }
    }
    let med = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    let gflop = [50.05, 9.75, 61.16, 120.96];
    println!("R50 at {w}x{h}, {iters} interleaved runs (median / min, ms); shared machine: noisy");
    print!("{:<10} {:>8}", "stage", "GFLOP");
    for (name, _) in &variants {
        print!(" | {:>20} {:>8}", format!("{name} med/min"), "GFLOP/s");
    }
    println!();
    for (k, name) in ["backbone", "fpn", "head", "total"].iter().enumerate() {
        print!("{name:<10} {:>8.2}", gflop[k]);
        for tv in &t {
            let (md, mn) = (
                med(&tv[k]),
                tv[k].iter().cloned().fold(f64::INFINITY, f64::min),
            );
            print!(
                " | {:>9.1} / {:>8.1} {:>8.1}",
                md * 1e3,
                mn * 1e3,
                gflop[k] / md
            );
        }
        println!();
    }
    for (vi, &(name, _)) in variants.iter().enumerate() {
        let eff = 120.96 / cpu[vi] / calib;
        println!(
            "{}: {:.2} CPU-s per forward = {:.0}% of the calibration sgemm's GFLOP per CPU-second",
            name,
            cpu[vi],
            eff * 100.0
        );
    }
    if let Some(rss) = peak_rss_mb() {
        println!(
            "peak RSS {rss:.0} MB{}",
            if no_candle {
                ""
            } else {
                " (includes candle's path; use --no-candle for ours alone)"
            }
        );
    }
    Ok(())
}
