//! Implicit-GEMM convolution on our own AVX-512 microkernel (x86-64 only).
//!
//! The convolution of one NCHW image is the GEMM `Out[Co × N] = W[Co × K] ·
//! B[K × N]` with `K = Ci·kh·kw` (OIHW order) and `N = Ho·Wo`, where `B` is the
//! im2col matrix. `B` is never materialised whole: each thread packs the
//! slice of it that it is about to use — `kc` rows × one band of output
//! pixels — straight from the input (strides, padding and zeros included),
//! into micro-panels of [`NR`] pixels that stay in L1. The weights are packed
//! at load time into micro-panels of [`MR`] output channels. The microkernel
//! keeps an `MR × NR` tile of the output in 24 zmm registers over `kc` steps
//! of one broadcast-FMA per channel and vector, so the output is touched once
//! per `kc` block; bias, residual add and ReLU are applied to the tile before
//! its last store. Compared with per-tap GEMMs on the `gemm` crate this
//! removes the per-call repacking and the nine read-modify-write passes over
//! the output.
//!
//! Work is split over rayon into items of (pixel band, output-channel range)
//! with roughly equal work per item and at least a few items per thread.

use std::arch::x86_64::*;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::OnceLock;

use rayon::prelude::*;

/// Output channels per micro-panel (register rows of the tile).
pub(crate) const MR: usize = 8;
/// zmm vectors per tile row.
const NV: usize = 3;
/// Output pixels per micro-panel (register columns of the tile).
pub(crate) const NR: usize = NV * 16;

/// Largest `kc` (rows of `B` per packed block); see [`set_kc`]. 0: the
/// default ([`KC_DEFAULT`]).
static KC_MAX: AtomicUsize = AtomicUsize::new(0);
/// Target output pixels per band; see [`set_band_max`].
static BAND_MAX: AtomicUsize = AtomicUsize::new(384);

/// Tuning knob for benchmarks: the most output pixels per work item
/// (default 384). Affects speed only.
#[doc(hidden)]
pub fn set_band_max(pixels: usize) {
    BAND_MAX.store(pixels.max(1), Ordering::Relaxed);
}

/// Tuning knob for benchmarks: the largest number of `K` rows packed per
/// block (default 192; 0 restores the default).
/// Affects speed only, never which values are summed.
#[doc(hidden)]
pub fn set_kc(kc: usize) {
    KC_MAX.store(kc, Ordering::Relaxed);
}

/// The most `K` rows per packed block by default ([`set_kc`]): a `kc ×
/// NR` micro-panel of 36 KB stays in the 48 KB L1 of the Xeons.
const KC_DEFAULT: usize = 192;

/// The largest `kc` in use: [`set_kc`]'s, else [`KC_DEFAULT`].
fn kc_cap() -> usize {
    match KC_MAX.load(Ordering::Relaxed) {
        0 => KC_DEFAULT,
        kc => kc,
    }
}

switch! {
    static ENABLED = true;
    /// Testing and benchmarking knob: convolutions packed while this is off
    /// use the `gemm`-crate lowering instead of the microkernels (the path of
    /// CPUs without AVX-512). Read when a [`super::PackedConv`] is created.
    pub fn set_microkernel;
    /// Runs `f` with the microkernel switched on or off for the convolutions
    /// it creates on this thread only, so tests can compare paths without
    /// racing on the process-wide [`set_microkernel`].
    pub fn with_microkernel;
}

switch! {
    static AVX512 = true;
    /// Testing and benchmarking knob: while off, convolutions packed on a
    /// CPU with AVX-512 take the path of a CPU without it (no AMX; the
    /// `gemm` lowering). Read when a
    /// [`super::PackedConv`] is created.
    pub fn set_avx512;
    /// [`set_avx512`] for the convolutions `f` creates on this thread only.
    pub fn with_avx512;
}

/// Whether new convolutions use the microkernel: the CPU has AVX-512F
/// (detected once) and neither [`set_avx512`] nor [`set_microkernel`]
/// turned it off.
pub(crate) fn available() -> bool {
    static CAPS: OnceLock<bool> = OnceLock::new();
    let avx512 = *CAPS.get_or_init(|| is_x86_feature_detected!("avx512f"));
    ENABLED.get() && avx512 && AVX512.get()
}

/// Weights packed for the microkernel: block `b` holds output channels
/// `b·MR .. b·MR+MR` (zero rows past `Co`) as `[K][MR]`.
#[derive(Debug, Clone)]
pub(crate) struct PackedA {
    data: Vec<f32>,
    k: usize,
    /// The AMX packing instead of `data`, when AMX is available at packing.
    amx: Option<Box<super::amx::AmxA>>,
}

impl PackedA {
    /// From `[Co, Ci, kh, kw]` (OIHW) weights of a convolution with this
    /// stride: as [`PackedA::new`], plus AMX's row-shift packing for
    /// stride-1 convs with `kh > 1`.
    pub(crate) fn new_conv(
        w: &[f32],
        co: usize,
        ci: usize,
        (kh, kw): (usize, usize),
        stride: usize,
    ) -> Self {
        let mut me = Self::new(w, co, ci * kh * kw);
        if stride == 1 && kh > 1 {
            me.amx = me.amx.map(|a| Box::new(a.with_rows(w, co, ci, (kh, kw))));
        }
        me
    }

    /// From `[Co, K]` row-major weights.
    pub(crate) fn new(w: &[f32], co: usize, k: usize) -> Self {
        // Below 32 output channels the AMX kernel's channel padding and its
        // bf16 split of B cost more than its faster products win (the head's
        // 5- and 21-channel outputs: 8.9 against 4.1 ms at P3).
        if co >= super::amx::MIN_CO && super::amx::available() {
            return Self {
                data: Vec::new(),
                k,
                amx: Some(Box::new(super::amx::AmxA::new(w, co, k))),
            };
        }
        let blocks = co.div_ceil(MR);
        let mut data = vec![0f32; blocks * k * MR];
        for c in 0..co {
            let (b, r) = (c / MR, c % MR);
            for (kk, &v) in w[c * k..(c + 1) * k].iter().enumerate() {
                data[b * k * MR + kk * MR + r] = v;
            }
        }
        Self {
            data,
            k,
            amx: None,
        }
    }

    /// The weights of `[a | b]` (`[Co, K_a + K_b]`) from two packings with
    /// the same `Co`: each block's `[K][MR]` rows of `a`, then those of `b`.
    /// `None` when they were packed for different kernels.
    pub(crate) fn concat(a: &Self, b: &Self) -> Option<Self> {
        match (&a.amx, &b.amx) {
            (Some(x), Some(y)) => {
                return Some(Self {
                    data: Vec::new(),
                    k: a.k + b.k,
                    amx: Some(Box::new(super::amx::AmxA::concat(x, y))),
                })
            }
            (None, None) => {}
            _ => return None,
        }
        let (pa, pb) = (a.k * MR, b.k * MR);
        let blocks = a
            .data
            .len()
            .checked_div(pa)
            .or(b.data.len().checked_div(pb))
            .unwrap_or(0);
        let mut data = Vec::with_capacity(a.data.len() + b.data.len());
        for blk in 0..blocks {
            data.extend_from_slice(&a.data[blk * pa..][..pa]);
            data.extend_from_slice(&b.data[blk * pb..][..pb]);
        }
        Some(Self {
            data,
            k: a.k + b.k,
            amx: None,
        })
    }

    /// Whether the weights were packed for the AMX kernel.
    pub(crate) fn is_amx(&self) -> bool {
        self.amx.is_some()
    }

    /// The `[kc][MR]` micro-panel of block `b` starting at row `k0`.
    fn panel(&self, b: usize, k0: usize) -> *const f32 {
        self.data[b * self.k * MR + k0 * MR..].as_ptr()
    }
}

/// Geometry of one convolution on one image.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Geom {
    pub ci: usize,
    pub co: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub ho: usize,
    pub wo: usize,
}

/// What is applied to the tile before its final store.
#[derive(Clone, Copy)]
pub(crate) struct Epi<'a> {
    pub bias: Option<&'a [f32]>,
    /// `[Co × N]`, the output's layout.
    pub residual: Option<&'a [f32]>,
    pub relu: bool,
}

/// One input of a convolution on one image: its geometry and `[Ci, H, W]`
/// data. A convolution may have several (see [`conv_parts`]).
#[derive(Clone, Copy)]
pub(crate) struct Part<'a> {
    pub g: Geom,
    pub x: &'a [f32],
}

/// `out[Co × Ho·Wo] = epi(conv(x))` for one image `x` (`[Ci, H, W]`).
/// `out` may be uninitialised: every element is written.
///
/// # Safety
/// `available()` must be true; `out` must hold `co · ho · wo` elements and
/// not alias `x` or the residual.
pub(crate) unsafe fn conv_image(g: &Geom, a: &PackedA, x: &[f32], out: *mut f32, epi: Epi) {
    conv_parts(&[Part { g: *g, x }], a, out, epi)
}

/// `out = epi(Σᵢ convᵢ(xᵢ))`: convolutions of several inputs onto the same
/// output, as one GEMM whose `K` runs over the parts in order (`a` holds
/// their weights side by side, `[Co, K₀ + K₁ + …]`). All parts share `co`,
/// `ho` and `wo`.
///
/// # Safety
/// As [`conv_image`], for every part.
pub(crate) unsafe fn conv_parts(parts: &[Part], a: &PackedA, out: *mut f32, epi: Epi) {
    if profiling() {
        let t = std::time::Instant::now();
        conv_parts_inner(parts, a, out, epi);
        let gs: Vec<Geom> = parts.iter().map(|p| p.g).collect();
        let how = if a.is_amx() { "amx" } else { "micro" };
        record_layer(&gs, how, t);
        return;
    }
    conv_parts_inner(parts, a, out, epi)
}

static PROFILE: AtomicBool = AtomicBool::new(false);
static LAYER_TIMES: std::sync::Mutex<Vec<(String, u64)>> = std::sync::Mutex::new(Vec::new());

/// Benchmarking knob: while on, every fast-path convolution records its
/// geometry, lowering and wall time; [`take_layer_times`] drains the record.
#[doc(hidden)]
pub fn set_profile(on: bool) {
    PROFILE.store(on, Ordering::Relaxed);
}

/// Whether [`set_profile`] is on.
pub(super) fn profiling() -> bool {
    PROFILE.load(Ordering::Relaxed)
}

/// Records one convolution (the parts of a sum) run by lowering `how`,
/// started at `t`.
pub(super) fn record_layer(gs: &[Geom], how: &str, t: std::time::Instant) {
    let ns = t.elapsed().as_nanos() as u64;
    let d: Vec<String> = gs
        .iter()
        .map(|g| {
            format!(
                "{}x{}/{} {}->{} @{}x{}",
                g.kh, g.kw, g.stride, g.ci, g.co, g.ho, g.wo
            )
        })
        .collect();
    if let Ok(mut v) = LAYER_TIMES.lock() {
        v.push((format!("{} {how}", d.join(" + ")), ns));
    }
}

/// The recorded `(description, nanoseconds)` of each convolution since the
/// last call, in call order (see [`set_profile`]).
#[doc(hidden)]
pub fn take_layer_times() -> Vec<(String, u64)> {
    LAYER_TIMES
        .lock()
        .map(|mut v| std::mem::take(&mut *v))
        .unwrap_or_default()
}

unsafe fn conv_parts_inner(parts: &[Part], a: &PackedA, out: *mut f32, epi: Epi) {
    let Some(g) = parts.first().map(|p| p.g) else {
        return;
    };
    let n = g.ho * g.wo;
    if n == 0 || g.co == 0 {
        return;
    }
    if let Some(am) = &a.amx {
        return super::amx::conv_parts(parts, am, out, epi);
    }
    let ks: Vec<usize> = parts.iter().map(|p| p.g.ci * p.g.kh * p.g.kw).collect();
    debug_assert_eq!(a.k, ks.iter().sum::<usize>());
    debug_assert!(parts
        .iter()
        .all(|p| p.x.len() >= p.g.ci * p.g.h * p.g.w
            && (p.g.co, p.g.ho, p.g.wo) == (g.co, g.ho, g.wo)));
    let threads = rayon::current_num_threads().max(1);
    let (tiles, blocks) = (n.div_ceil(NR), g.co.div_ceil(MR));
    let cap = kc_cap();
    let (n_bands, n_chunks) = plan(tiles, blocks, &ks, threads, (NR, MR, cap));
    let dst = super::conv::SendPtr(out);
    for_each_item(
        (tiles, blocks),
        (n_bands, n_chunks),
        threads,
        |(t0, t1), bs| {
            let (p0, p1) = (t0 * NR, (t1 * NR).min(n));
            // SAFETY: this item writes output rows of blocks `bs` at columns
            // p0..p1 only; items are disjoint.
            unsafe { run_item(parts, a, dst.get(), epi, (p0, p1), bs) };
        },
    );
}

/// Runs `item(tile range, block range)` for every non-empty item of the cut
/// of `tiles × blocks` into `bands × chunks` (see [`plan`]), over rayon when
/// there is more than one item and thread.
pub(super) fn for_each_item(
    (tiles, blocks): (usize, usize),
    (bands, chunks): (usize, usize),
    threads: usize,
    item: impl Fn((usize, usize), (usize, usize)) + Sync,
) {
    let run = |i: usize| {
        let t = split(tiles, bands, i / chunks);
        let b = split(blocks, chunks, i % chunks);
        if t.0 < t.1 && b.0 < b.1 {
            item(t, b);
        }
    };
    let items = bands * chunks;
    if items > 1 && threads > 1 {
        (0..items).into_par_iter().for_each(run);
    } else {
        (0..items).for_each(run);
    }
}

/// How one image's work is cut: `(bands of pixel tiles, chunks of channel
/// blocks)`, for tiles of `nr` pixels, blocks of `mr` channels and `K`
/// packed in blocks of at most `cap`.
///
/// Every chunk streams its weights once per band (`bands · Co · K`) and
/// every band is gathered once per chunk (`chunks · N · K`), so
/// the cut minimises `chunks · N + bands · Co / 4`, subject to: enough items
/// for the threads (a multiple of their number, at least two each), a band's
/// `kc × pixels` block of `B` within half of L2, and, when the output is
/// revisited per `kc` block, the item's output within half of L2.
pub(super) fn plan(
    tiles: usize,
    blocks: usize,
    ks: &[usize],
    threads: usize,
    (nr, mr, cap): (usize, usize, usize),
) -> (usize, usize) {
    let half_l2 = l2_bytes() / 2;
    let kc = ks
        .iter()
        .map(|&k| k.div_ceil(k.div_ceil(cap).max(1)))
        .max()
        .unwrap_or(0);
    let revisit = ks.iter().map(|&k| k.div_ceil(cap)).sum::<usize>() > 1;
    let band_max = (BAND_MAX.load(Ordering::Relaxed) / nr).max(1);
    let want = if threads > 1 { 2 * threads } else { 1 };
    let mut best = (f64::INFINITY, tiles.min(want), 1);
    for nc in 1..=blocks.min(64) {
        for nb in 1..=tiles {
            let (bt, bb) = (tiles.div_ceil(nb), blocks.div_ceil(nc));
            let fits = bt <= band_max
                && bt * nr * kc * 4 <= half_l2
                && (!revisit || bt * nr * bb * mr * 4 <= half_l2);
            let items = nb * nc;
            let balanced = items >= want && (threads == 1 || items % threads == 0);
            if fits && balanced {
                let cost = (nc * tiles * nr) as f64 + (nb * blocks * mr) as f64 / 4.0;
                if cost < best.0 {
                    best = (cost, nb, nc);
                }
                break; // more bands only add weight traffic
            }
        }
    }
    (best.1, best.2)
}

/// The per-core L2 size: Linux's sysfs cache description of CPU 0, else
/// 2 MB (Sapphire Rapids; Zen 3 has 512 KB, and planning its work items for
/// 2 MB spilled each band's revisited output to L3).
fn l2_bytes() -> usize {
    static L2: OnceLock<usize> = OnceLock::new();
    *L2.get_or_init(|| {
        let read = |i: usize, f: &str| {
            std::fs::read_to_string(format!("/sys/devices/system/cpu/cpu0/cache/index{i}/{f}"))
                .map(|s| s.trim().to_string())
                .ok()
        };
        (0..8)
            .find_map(|i| {
                if read(i, "level")? != "2" || read(i, "type")? == "Instruction" {
                    return None;
                }
                parse_size(&read(i, "size")?)
            })
            .filter(|&b| b >= 64 << 10)
            .unwrap_or(2 << 20)
    })
}

/// `"512K"`, `"2048K"`, `"2M"` or plain bytes, as sysfs writes cache sizes.
fn parse_size(s: &str) -> Option<usize> {
    let (num, mul) = match s.as_bytes().last()? {
        b'K' => (&s[..s.len() - 1], 1 << 10),
        b'M' => (&s[..s.len() - 1], 1 << 20),
        _ => (s, 1),
    };
    num.parse::<usize>().ok().map(|n| n * mul)
}

/// Part `i` of `0..len` cut into `parts` near-equal ranges.
pub(super) fn split(len: usize, parts: usize, i: usize) -> (usize, usize) {
    (len * i / parts, len * (i + 1) / parts)
}

/// Output pixels `p0..p1` of output-channel blocks `b0..b1`.
///
/// # Safety
/// As [`conv_image`]; the caller owns that part of `out`.
unsafe fn run_item(
    parts: &[Part],
    a: &PackedA,
    out: *mut f32,
    epi: Epi,
    (p0, p1): (usize, usize),
    (b0, b1): (usize, usize),
) {
    let g0 = parts[0].g;
    let n = g0.ho * g0.wo;
    let kc_cap = kc_cap();
    let n_item = p1 - p0;
    // The passes of the K loop, in order: (part, rows of its K, first
    // weight row).
    let mut passes = Vec::new();
    let mut k_off = 0;
    for (pi, p) in parts.iter().enumerate() {
        let k = p.g.ci * p.g.kh * p.g.kw;
        let nb = k.div_ceil(kc_cap);
        for kb in 0..nb {
            let (k0, k1) = (kb * k / nb, (kb + 1) * k / nb);
            passes.push((pi, (k0, k1), k_off + k0));
        }
        k_off += k;
    }
    let kc_max = passes.iter().map(|p| p.1 .1 - p.1 .0).max().unwrap_or(0);
    let tiles = n_item.div_ceil(NR);
    let segs: Vec<Segments> = parts
        .iter()
        .map(|p| segments(&p.g, (p0, p1)))
        .collect();
    // 64-byte aligned micro-panels: 16 spare floats for the alignment.
    let len = tiles * kc_max * NR;
    super::conv::with_scratch(1, len + 16, |buf| {
        let off = buf.as_ptr().align_offset(64).min(16);
        let bp = &mut buf[off..off + len];
        for (pass_i, &(pi, (k0, k1), w0)) in passes.iter().enumerate() {
            let kc = k1 - k0;
            let dst = &mut bp[..tiles * kc * NR];
            pack_b(&parts[pi].g, parts[pi].x, &segs[pi], n_item, (k0, k1), dst);
            let (first, last) = (pass_i == 0, pass_i + 1 == passes.len());
            let tile = |t: usize, blk: usize| {
                let pt = p0 + t * NR;
                let c0 = blk * MR;
                let tile_epi = last.then(|| TileEpi {
                    bias: epi.bias.map(|v| v[c0..].as_ptr()),
                    residual: epi.residual.map(|r| r[c0 * n + pt..].as_ptr()),
                    relu: epi.relu,
                });
                let ap = a.panel(blk, w0);
                let (c, rows, cols) = (out.add(c0 * n + pt), MR.min(g0.co - c0), NR.min(p1 - pt));
                let bt = bp.as_ptr().add(t * kc * NR);
                micro(kc, ap, bt, c, n, rows, cols, !first, tile_epi)
            };
            // Keep the smaller operand in L1 and stream the larger from L2:
            // a B micro-panel across the weight blocks (the usual case), or,
            // for few pixels and many channels, a weight micro-panel across
            // the tiles.
            if (b1 - b0) * MR <= tiles * NR {
                for t in 0..tiles {
                    for blk in b0..b1 {
                        tile(t, blk);
                    }
                }
            } else {
                for blk in b0..b1 {
                    for t in 0..tiles {
                        tile(t, blk);
                    }
                }
            }
        }
    });
}

/// A run of output pixels of one output row inside one micro-panel: lanes
/// `lane..lane+len` of tile `tile`.
#[derive(Clone, Copy)]
struct Seg {
    tile: u32,
    lane: u32,
    len: u32,
}

/// Where one segment reads for one kernel tap: lane `i` of the run reads
/// element `off + i·stride` of the channel plane if bit `i` of `keep` is
/// set, and is zero (padding) otherwise.
#[derive(Clone, Copy, Default)]
struct Src {
    keep: u64,
    off: i64,
}

/// The runs of output pixels `p0..p1` and, per kernel tap and run (laid out
/// `[tap][run]`), where they read. Computed once per work item, so the
/// packing loop does no index arithmetic or bounds logic per element.
pub(super) fn segments(g: &Geom, (p0, p1): (usize, usize)) -> Segments {
    let pointwise = g.kh == 1 && g.kw == 1 && g.pad == 0 && g.stride == 1;
    let taps = g.kh * g.kw;
    let cols: Vec<(usize, usize)> = (0..g.kw)
        .map(|kx| super::conv::valid_range(g.wo, g.w, kx, g.pad, g.stride))
        .collect();
    // (segment, output row, first output column)
    let mut runs = Vec::new();
    let mut q = p0;
    while q < p1 {
        // A pointwise conv's input plane is the row of B itself: no row splits.
        let (oy, ox, row_end) = if pointwise {
            (0, q, p1)
        } else {
            (q / g.wo, q % g.wo, p1.min((q / g.wo + 1) * g.wo))
        };
        let mut r = q;
        while r < row_end {
            let (t, lane) = ((r - p0) / NR, (r - p0) % NR);
            let len = (row_end - r).min(NR - lane);
            let seg = Seg {
                tile: t as u32,
                lane: lane as u32,
                len: len as u32,
            };
            runs.push((seg, oy, ox + (r - q)));
            r += len;
        }
        q = row_end;
    }
    let bits = |lo: usize, hi: usize| -> u64 {
        if hi <= lo {
            0
        } else {
            (u64::MAX >> (64 - (hi - lo))) << lo
        }
    };
    let mut srcs = Vec::with_capacity(taps * runs.len());
    let mut span = (i64::MAX, i64::MIN);
    for tap in 0..taps {
        let (ky, kx) = (tap / g.kw, tap % g.kw);
        for &(sg, oy, ox0) in &runs {
            let len = sg.len as usize;
            let iy = (oy * g.stride + ky) as isize - g.pad as isize;
            // (source, first and last lane read)
            let (src, lanes) = if pointwise {
                let src = Src {
                    keep: bits(0, len),
                    off: ox0 as i64,
                };
                (src, (0, len))
            } else if iy < 0 || iy as usize >= g.h {
                (Src::default(), (0, 0))
            } else {
                let (x_lo, x_hi) = cols[kx];
                let lo = x_lo.clamp(ox0, ox0 + len) - ox0;
                let hi = x_hi.clamp(ox0, ox0 + len) - ox0;
                let src = Src {
                    keep: bits(lo, hi),
                    off: iy as i64 * g.w as i64 + (ox0 * g.stride + kx) as i64 - g.pad as i64,
                };
                (src, (lo, hi))
            };
            if lanes.0 < lanes.1 {
                let at = |lane: usize| src.off + (lane * g.stride) as i64;
                span = (span.0.min(at(lanes.0)), span.1.max(at(lanes.1 - 1)));
            }
            srcs.push(src);
        }
    }
    Segments {
        segs: runs.into_iter().map(|r| r.0).collect(),
        srcs,
        span,
    }
}

/// What [`pack_b`] reads for one work item: the runs of output pixels, per
/// tap and run where they read ([`segments`]), and the span of a channel
/// plane all of them touch (`lo > hi` when none), for prefetching.
pub(super) struct Segments {
    segs: Vec<Seg>,
    srcs: Vec<Src>,
    span: (i64, i64),
}

/// The low `n` lanes as a mask (all 16 for `n ≥ 16`).
#[inline(always)]
pub(super) fn low_lanes(n: usize) -> __mmask16 {
    ((1u32 << n.min(16)) - 1) as __mmask16
}

/// Channels ahead whose band [`pack_b`] prefetches.
const PREFETCH: usize = 2;

/// Packs rows `k0..k1` of the im2col matrix for the pixels of `segs` into
/// `dst` as `[tile][kc][NR]` (lanes past the last pixel zero).
///
/// # Safety
/// AVX-512F; `segs`/`srcs` from [`segments`] for this geometry, `dst` holds
/// `tiles · kc · NR` floats.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn pack_b(
    g: &Geom,
    x: &[f32],
    sgs: &Segments,
    n_pix: usize,
    (k0, k1): (usize, usize),
    dst: &mut [f32],
) {
    let kc = k1 - k0;
    let plane = g.h * g.w;
    let taps = g.kh * g.kw;
    let (segs, srcs) = (&sgs.segs[..], &sgs.srcs[..]);
    let nseg = segs.len();
    debug_assert_eq!(srcs.len(), nseg * taps);
    debug_assert!(dst.len() >= n_pix.div_ceil(NR) * kc * NR);
    let tail = n_pix % NR;
    let last = n_pix / NR;
    let s = g.stride;
    let step = _mm512_mullo_epi32(
        _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
        _mm512_set1_epi32(s as i32),
    );
    let zero = _mm512_setzero_ps();
    let (mut c, mut tap) = (k0 / taps, k0 % taps);
    let d0 = dst.as_mut_ptr();
    // The channels `PREFETCH` ahead are fetched (the span of their planes
    // this band reads) before their loads: each channel is a new stream the
    // hardware prefetcher has not seen, and its first loads otherwise wait
    // on L3 or DRAM.
    let prefetch = |ch: usize| prefetch_plane(x, plane, sgs.span, ch);
    for ch in c + 1..=c + PREFETCH {
        prefetch(ch);
    }
    for kk in 0..kc {
        if tap == 0 && kk > 0 {
            prefetch(c + PREFETCH);
        }
        let plane_ptr = x.as_ptr().add(c * plane);
        let ops = &srcs[tap * nseg..(tap + 1) * nseg];
        for (sg, op) in segs.iter().zip(ops) {
            let d = d0.add((sg.tile as usize * kc + kk) * NR + sg.lane as usize);
            let len = sg.len as usize;
            // Lane 0's address may lie outside the plane; it is only formed
            // (wrapping), and masked-off lanes are never read.
            let base = plane_ptr.wrapping_offset(op.off as isize);
            for j in 0..len.div_ceil(16) {
                let keep = (op.keep >> (16 * j)) as __mmask16;
                let v = if keep == 0 {
                    zero
                } else if s == 1 {
                    _mm512_maskz_loadu_ps(keep, base.wrapping_add(16 * j))
                } else {
                    _mm512_mask_i32gather_ps::<4>(zero, keep, step, base.wrapping_add(16 * j * s))
                };
                _mm512_mask_storeu_ps(d.add(16 * j), low_lanes(len - 16 * j), v);
            }
        }
        if tail != 0 {
            // Lanes past the last pixel: zero (masked stores, not a memset call).
            let d = d0.add((last * kc + kk) * NR);
            for j in 0..NV {
                let m = !low_lanes(tail.saturating_sub(16 * j));
                _mm512_mask_storeu_ps(d.add(16 * j), m, zero);
            }
        }
        tap += 1;
        if tap == taps {
            tap = 0;
            c += 1;
        }
    }
}

/// Prefetches the `span` ([`Segments`]) of channel plane `ch` of `x`, if
/// that channel exists.
#[inline(always)]
fn prefetch_plane(x: &[f32], plane: usize, (lo, hi): (i64, i64), ch: usize) {
    if ch < x.len() / plane.max(1) && lo <= hi {
        let (a, b) = (
            lo.max(0) as usize * 4,
            (hi.max(0) as usize).min(plane - 1) * 4,
        );
        // SAFETY: `a..=b` lies within plane `ch` (clamped above), which
        // lies within `x`; prefetches do not fault anyway.
        let base = unsafe { x.as_ptr().add(ch * plane) } as *const i8;
        let mut o = a & !63;
        while o <= b {
            unsafe { _mm_prefetch::<_MM_HINT_T0>(base.wrapping_add(o)) };
            o += 64;
        }
    }
}

/// Epilogue pointers of one tile (already offset to its first channel/pixel).
#[derive(Clone, Copy)]
struct TileEpi {
    bias: Option<*const f32>,
    /// Row stride: the output's.
    residual: Option<*const f32>,
    relu: bool,
}

/// `C[rows × cols] (+)= A[kc × MR]ᵀ · B[kc × NR]`, then the epilogue.
///
/// # Safety
/// AVX-512F; `a` holds `kc·MR`, `b` `kc·NR` floats; `c` (row stride `ldc`)
/// covers `rows × cols` (and so does the residual).
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
unsafe fn micro(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    accumulate: bool,
    epi: Option<TileEpi>,
) {
    // The tile's rows are loaded at the end (accumulation, residual): start
    // fetching them now so the loads do not stall after the FMA loop.
    if accumulate || epi.is_some_and(|e| e.residual.is_some()) {
        for i in 0..rows {
            for p in [c.add(i * ldc)].into_iter().chain(
                epi.and_then(|e| e.residual)
                    .map(|r| r.add(i * ldc) as *mut f32),
            ) {
                let p = p as *const i8;
                _mm_prefetch(p, _MM_HINT_T0);
                _mm_prefetch(p.add(64), _MM_HINT_T0);
                _mm_prefetch(p.add(128), _MM_HINT_T0);
                _mm_prefetch(p.add(4 * NR - 4), _MM_HINT_T0);
            }
        }
    }
    let mut acc = [[_mm512_setzero_ps(); NV]; MR];
    let (mut ap, mut bp) = (a, b);
    for _ in 0..kc {
        let bv = [
            _mm512_loadu_ps(bp),
            _mm512_loadu_ps(bp.add(16)),
            _mm512_loadu_ps(bp.add(32)),
        ];
        for (i, row) in acc.iter_mut().enumerate() {
            let av = _mm512_set1_ps(*ap.add(i));
            for (j, v) in row.iter_mut().enumerate() {
                *v = _mm512_fmadd_ps(av, bv[j], *v);
            }
        }
        ap = ap.add(MR);
        bp = bp.add(NR);
    }
    let masks: [__mmask16; NV] = std::array::from_fn(|j| low_lanes(cols.saturating_sub(16 * j)));
    let zero = _mm512_setzero_ps();
    for (i, row) in acc.iter().enumerate().take(rows) {
        let crow = c.add(i * ldc);
        for (j, &v0) in row.iter().enumerate() {
            let m = masks[j];
            let p = crow.add(16 * j);
            let mut v = v0;
            if accumulate {
                v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(m, p));
            }
            if let Some(e) = epi {
                if let Some(bias) = e.bias {
                    v = _mm512_add_ps(v, _mm512_set1_ps(*bias.add(i)));
                }
                if let Some(r) = e.residual {
                    v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(m, r.add(i * ldc + 16 * j)));
                }
                if e.relu {
                    v = _mm512_max_ps(v, zero);
                }
            }
            _mm512_mask_storeu_ps(p, m, v);
        }
    }
}
