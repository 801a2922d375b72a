//! Throughput of the MBD solver: single-threaded per crop size, side by
//! side with a g++ -O3 build of the official loop, and many boxes spread
//! over 1 and 2 threads.
//!
//! `cargo run --release --example mbd_bench -- [--image I] [--iters N] [--rounds N] [--boxes N]`
//!
//! Crops come from the image (default: the ops fixture photo), mirrored at
//! its edges when the crop is larger. Mpix/s counts crop pixels solved (all
//! four passes) per second. Each size runs `--rounds` alternating rounds of
//! the C++ loop and our kernels (`--iters` timed runs each, medians), so
//! load from other processes hits all of them alike; "cpu" is the thread's
//! on-CPU time, which excludes time the core spent on other processes.
//! The threaded run reports how many cores it kept busy (process CPU time
//! over wall time): below 2 with 2 threads means other processes held a core.
//!
//! The C++ reference is `official_loop.cpp` written out at run time: the
//! official `FastMBD` loop structure (label map, f64 distances, colour
//! bounds, two neighbours per pixel with bounds and label checks) on plain
//! arrays instead of torch tensors, so it is if anything faster than the
//! shipped extension. Its maps are compared with ours bit for bit.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_radet::visibility::mbd::{self, Crop, MbdConfig, MbdKernel, MbdMode, MbdWorkspace};
use clap::Parser;

#[derive(Parser, Debug)]
struct Args {
    /// Source photo for the crops.
    #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/ops/image.png"))]
    image: String,
    /// Timed repetitions per size and round (single-threaded).
    #[arg(long, default_value_t = 20)]
    iters: usize,
    /// Alternating rounds (C++, scalar, the vector kernel) per size.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Number of boxes for the threaded run.
    #[arg(long, default_value_t = 32)]
    boxes: usize,
    /// Skip the C++ reference (no g++ needed).
    #[arg(long)]
    no_cpp: bool,
    /// Also time "center" mode (resize, blur, solve, resize back).
    #[arg(long)]
    center: bool,
}

/// The official loop on plain arrays. Input file: i32 h, i32 w, h·w·3
/// bytes; prints "wall_median cpu_median" seconds over `iters` runs and
/// writes the last f64 map to the output file.
const OFFICIAL_LOOP_CPP: &str = r#"
#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <vector>

static double clock_s(clockid_t c) {
    timespec t;
    clock_gettime(c, &t);
    return t.tv_sec + t.tv_nsec * 1e-9;
}

struct State {
    std::vector<int32_t> label;
    std::vector<double> dist;
    std::vector<uint8_t> upper, lower;
};

static void fast_mbd(const uint8_t* img, int h, int w, const std::vector<int64_t>& sy,
                     const std::vector<int64_t>& sx, float alpha, int niter, int base, State& s) {
    double size = h * w < base * base ? 400. : 400. * (w * h / (base * base));
    double factor = alpha * alpha / size;
    size_t n = (size_t)h * w;
    s.label.assign(n, -1);
    s.dist.assign(n, 255.);
    for (size_t i = 0; i < sy.size(); i++) {
        s.label[sy[i] * w + sx[i]] = (int32_t)i;
        s.dist[sy[i] * w + sx[i]] = 0.;
    }
    s.upper.assign(img, img + n * 3);
    s.lower.assign(img, img + n * 3);
    for (int it = 0; it < niter; it++) {
        int step = it % 2 == 0 ? 1 : -1;
        int x0 = step > 0 ? 0 : w - 1, x1 = step > 0 ? w : -1;
        int y0 = step > 0 ? 0 : h - 1, y1 = step > 0 ? h : -1;
        int off_x[2] = {0, -step}, off_y[2] = {-step, 0};
        for (int y = y0; y != y1; y += step) {
            for (int x = x0; x != x1; x += step) {
                const uint8_t* px = img + ((size_t)y * w + x) * 3;
                size_t q = (size_t)y * w + x;
                for (int k = 0; k < 2; k++) {
                    int nx = x + off_x[k], ny = y + off_y[k];
                    if (nx < 0 || nx >= w || ny < 0 || ny >= h) continue;
                    size_t o = (size_t)ny * w + nx;
                    int32_t l = s.label[o];
                    if (l < 0) continue;
                    uint8_t hi[3], lo[3];
                    int range[3];
                    for (int c = 0; c < 3; c++) {
                        hi[c] = std::max(s.upper[o * 3 + c], px[c]);
                        lo[c] = std::min(s.lower[o * 3 + c], px[c]);
                        range[c] = hi[c] - lo[c];
                    }
                    double cost = 0;
                    cost += std::max(std::max(range[0], range[1]), range[2]) / 255.;
                    cost *= cost;
                    cost += factor * ((sy[l] - y) * (sy[l] - y) + (sx[l] - x) * (sx[l] - x));
                    if (cost < s.dist[q]) {
                        s.dist[q] = cost;
                        s.label[q] = l;
                        std::memcpy(&s.upper[q * 3], hi, 3);
                        std::memcpy(&s.lower[q * 3], lo, 3);
                    }
                }
            }
        }
    }
}

int main(int argc, char** argv) {
    if (argc != 4) return 2;
    FILE* f = std::fopen(argv[1], "rb");
    int32_t hw[2];
    if (!f || std::fread(hw, 4, 2, f) != 2) return 3;
    int h = hw[0], w = hw[1];
    std::vector<uint8_t> img((size_t)h * w * 3);
    if (std::fread(img.data(), 1, img.size(), f) != img.size()) return 3;
    std::fclose(f);
    // Seeds as SPEC 5 (the official Python computes them the same way).
    std::vector<int64_t> xs, ys, sy, sx;
    for (int x = 0; x < w; x += 3) xs.push_back(x);
    if (xs.back() != w - 1) xs.push_back(w - 1);
    for (int y = 1; y < h - 1; y += 3) ys.push_back(y);
    for (int64_t x : xs) { sy.push_back(0); sx.push_back(x); }
    for (int64_t x : xs) { sy.push_back(h - 1); sx.push_back(x); }
    for (int64_t y : ys) { sy.push_back(y); sx.push_back(0); }
    for (int64_t y : ys) { sy.push_back(y); sx.push_back(w - 1); }
    int iters = std::atoi(argv[2]);
    State s;
    fast_mbd(img.data(), h, w, sy, sx, 0.1f, 4, 300, s);  // warm-up
    std::vector<double> wall, cpu;
    for (int i = 0; i < iters; i++) {
        double w0 = clock_s(CLOCK_MONOTONIC), c0 = clock_s(CLOCK_THREAD_CPUTIME_ID);
        fast_mbd(img.data(), h, w, sy, sx, 0.1f, 4, 300, s);
        cpu.push_back(clock_s(CLOCK_THREAD_CPUTIME_ID) - c0);
        wall.push_back(clock_s(CLOCK_MONOTONIC) - w0);
    }
    std::sort(wall.begin(), wall.end());
    std::sort(cpu.begin(), cpu.end());
    std::printf("%.9f %.9f\n", wall[wall.size() / 2], cpu[cpu.size() / 2]);
    FILE* o = std::fopen(argv[3], "wb");
    if (!o) return 4;
    std::fwrite(s.dist.data(), 8, s.dist.size(), o);
    std::fclose(o);
    return 0;
}
"#;

/// Build the C++ reference with g++ -O3 into `dir`.
fn build_cpp(dir: &Path) -> Result<PathBuf> {
    let src = dir.join("official_loop.cpp");
    let bin = dir.join("official_loop");
    std::fs::write(&src, OFFICIAL_LOOP_CPP).context("writing official_loop.cpp")?;
    let out = Command::new("g++")
        .args(["-O3", "-std=c++17", "-o"])
        .arg(&bin)
        .arg(&src)
        .output()
        .context("running g++ (use --no-cpp to skip the C++ reference)")?;
    if !out.status.success() {
        bail!("g++ failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    Ok(bin)
}

/// Run the C++ reference on a crop: (median wall s, median cpu s, map).
fn run_cpp(
    bin: &Path,
    dir: &Path,
    c: &[u8],
    h: usize,
    w: usize,
    iters: usize,
) -> Result<(f64, f64, Vec<f64>)> {
    let input = dir.join("crop.bin");
    let output = dir.join("map.bin");
    let mut bytes = Vec::with_capacity(8 + c.len());
    bytes.extend((h as i32).to_le_bytes());
    bytes.extend((w as i32).to_le_bytes());
    bytes.extend_from_slice(c);
    std::fs::write(&input, bytes).context("writing crop.bin")?;
    let out = Command::new(bin)
        .arg(&input)
        .arg(iters.max(1).to_string())
        .arg(&output)
        .output()
        .context("running the C++ reference")?;
    if !out.status.success() {
        bail!("C++ reference failed with {}", out.status);
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let v: Vec<f64> = text
        .split_whitespace()
        .map(str::parse)
        .collect::<std::result::Result<_, _>>()
        .with_context(|| format!("parsing C++ output {text:?}"))?;
    if v.len() != 2 {
        bail!("unexpected C++ output {text:?}");
    }
    let map = std::fs::read(&output)
        .context("reading map.bin")?
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    Ok((v[0], v[1], map))
}

/// An `h`x`w` crop of the photo starting at `(x0, y0)`, mirrored at the edges.
fn crop(img: &image::RgbImage, h: usize, w: usize, x0: usize, y0: usize) -> Vec<u8> {
    let (iw, ih) = (img.width() as usize, img.height() as usize);
    let mirror = |v: usize, n: usize| {
        let p = v % (2 * n);
        if p < n {
            p
        } else {
            2 * n - 1 - p
        }
    };
    let mut out = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            let p = img.get_pixel(mirror(x0 + x, iw) as u32, mirror(y0 + y, ih) as u32);
            out.extend_from_slice(&p.0);
        }
    }
    out
}

/// On-CPU seconds of `clock` (a `libc::CLOCK_*_CPUTIME_ID`), NaN on error.
fn cpu_clock(clock: libc::clockid_t) -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own.
    let r = unsafe { libc::clock_gettime(clock, &mut t) };
    if r == 0 {
        t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
    } else {
        f64::NAN
    }
}

/// On-CPU time of this thread in seconds.
fn thread_cpu() -> f64 {
    cpu_clock(libc::CLOCK_THREAD_CPUTIME_ID)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Median wall and on-CPU seconds of `f` over `iters` runs.
fn time(iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64)> {
    let (mut wall, mut cpu) = (Vec::new(), Vec::new());
    for _ in 0..iters.max(1) {
        let c0 = thread_cpu();
        let t = Instant::now();
        f()?;
        wall.push(t.elapsed().as_secs_f64());
        cpu.push(thread_cpu() - c0);
    }
    Ok((median(wall), median(cpu)))
}

/// On-CPU time of the whole process (all threads) in seconds.
fn process_cpu() -> f64 {
    cpu_clock(libc::CLOCK_PROCESS_CPUTIME_ID)
}

/// Load average over the last minute, for the record.
fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}

fn main() -> Result<()> {
    let args = Args::parse();
    let img = image::open(&args.image)
        .with_context(|| format!("reading {}", args.image))?
        .to_rgb8();
    let cfg = MbdConfig::default();
    let dir = std::env::temp_dir().join(format!("radet-mbd-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let cpp = if args.no_cpp {
        None
    } else {
        Some(build_cpp(&dir)?)
    };
    let kernel = MbdKernel::detect();
    println!(
        "MBD raster solver, {} ({}x{}), {} rounds x {} runs, load average {}, vector kernel {:?}",
        args.image,
        img.width(),
        img.height(),
        args.rounds,
        args.iters,
        loadavg(),
        kernel
    );
    println!(
        "{:>8} | {:>15} | {:>15} | {:>15} | {:>10} | exact",
        "HxW",
        "C++ Mpix/s",
        "scalar Mpix/s",
        format!("{kernel:?} Mpix/s"),
        "ours/C++"
    );
    println!(
        "{:>8} | {:>7} {:>7} | {:>7} {:>7} | {:>7} {:>7} | {:>10} |",
        "", "cpu", "wall", "cpu", "wall", "cpu", "wall", "cpu"
    );
    let mut scalar = MbdWorkspace::with_kernel(MbdKernel::Scalar);
    let mut fast = MbdWorkspace::new();
    for &(h, w) in &[(150usize, 200usize), (300, 400), (400, 600)] {
        let c = crop(&img, h, w, 37, 11);
        let px = (h * w) as f64 / 1e6;
        let mut out = vec![0.0; h * w];
        let (mut cpp_t, mut sc_t, mut fa_t) = (Vec::new(), Vec::new(), Vec::new());
        let mut exact = true;
        for _ in 0..args.rounds.max(1) {
            if let Some(bin) = &cpp {
                let (wall, cpu, map) = run_cpp(bin, &dir, &c, h, w, args.iters)?;
                cpp_t.push((wall, cpu));
                fast.solve_into(&c, h, w, &cfg, &mut out)?;
                exact &= map
                    .iter()
                    .zip(&out)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
            }
            scalar.solve_into(&c, h, w, &cfg, &mut out)?; // warm-up
            sc_t.push(time(args.iters, || {
                Ok(scalar.solve_into(&c, h, w, &cfg, &mut out)?)
            })?);
            fast.solve_into(&c, h, w, &cfg, &mut out)?;
            fa_t.push(time(args.iters, || {
                Ok(fast.solve_into(&c, h, w, &cfg, &mut out)?)
            })?);
        }
        let rate = |t: &[(f64, f64)]| -> (f64, f64) {
            if t.is_empty() {
                return (f64::NAN, f64::NAN);
            }
            let cpu = median(t.iter().map(|x| x.1).collect());
            let wall = median(t.iter().map(|x| x.0).collect());
            (px / cpu, px / wall)
        };
        let (cc, cw) = rate(&cpp_t);
        let (sc, sw) = rate(&sc_t);
        let (fc, fw) = rate(&fa_t);
        let num = |v: f64, prec: usize| {
            if v.is_nan() {
                "-".to_string()
            } else {
                format!("{v:.prec$}")
            }
        };
        println!(
            "{:>8} | {:>7} {:>7} | {sc:>7.1} {sw:>7.1} | {fc:>7.1} {fw:>7.1} | {:>9}x | {}",
            format!("{h}x{w}"),
            num(cc, 1),
            num(cw, 1),
            num(fc / cc, 2),
            if cpp.is_none() {
                "-"
            } else if exact {
                "yes"
            } else {
                "NO"
            }
        );
        if args.center {
            let (wall, cpu) = time(args.iters, || {
                std::hint::black_box(mbd::mbd_center_with(&mut fast, &c, h, w, &cfg)?);
                Ok(())
            })?;
            println!(
                "{:>8} center mode: {:.1} Mpix/s cpu, {:.1} wall",
                format!("{h}x{w}"),
                px / cpu,
                px / wall
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);

    // Many boxes of mixed sizes, on pools of 1 and 2 threads.
    let sizes = [
        (150usize, 200usize),
        (120, 90),
        (300, 400),
        (64, 80),
        (200, 150),
    ];
    let crops: Vec<(Vec<u8>, usize, usize)> = (0..args.boxes)
        .map(|i| {
            let (h, w) = sizes[i % sizes.len()];
            (crop(&img, h, w, (i * 53) % 500, (i * 31) % 300), h, w)
        })
        .collect();
    let refs: Vec<Crop> = crops
        .iter()
        .map(|(d, h, w)| Crop {
            data: d,
            h: *h,
            w: *w,
        })
        .collect();
    let pix = crops.iter().map(|c| c.1 * c.2).sum::<usize>() as f64 / 1e6;
    let mut one = 0.0;
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .context("building a thread pool")?;
        let (t, busy) = pool.install(|| -> Result<(f64, f64)> {
            mbd::mbd_many(&refs, MbdMode::Raw, &cfg)?; // warm-up
            let (mut v, mut cores) = (Vec::new(), Vec::new());
            for _ in 0..7 {
                let c = process_cpu();
                let t = Instant::now();
                std::hint::black_box(mbd::mbd_many(&refs, MbdMode::Raw, &cfg)?);
                let wall = t.elapsed().as_secs_f64();
                v.push(wall);
                cores.push((process_cpu() - c) / wall);
            }
            Ok((median(v), median(cores)))
        })?;
        if threads == 1 {
            one = t;
        }
        println!(
            "{} boxes ({pix:.2} Mpix), {threads} thread(s): {:.1} ms = {:.0} boxes/s = {:.1} Mpix/s wall ({:.2}x), {busy:.2} cores busy",
            args.boxes,
            t * 1e3,
            args.boxes as f64 / t,
            pix / t,
            one / t
        );
    }
    println!("load average after: {}", loadavg());
    Ok(())
}
