//! Implicit-GEMM convolution on our own microkernels (x86-64 only): AVX-512
//! where the CPU has it, else AVX2 + FMA (see [`Isa`]).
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
/// ISA's default ([`Isa::kc_default`]).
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
/// block (default 192 on AVX-512, 256 on AVX2; 0 restores the default).
/// Affects speed only, never which values are summed.
#[doc(hidden)]
pub fn set_kc(kc: usize) {
    KC_MAX.store(kc, Ordering::Relaxed);
}

/// The vector instruction set a packed convolution runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Isa {
    /// 16-lane zmm microkernel (and AMX, where present).
    Avx512,
    /// 8-lane ymm microkernel with FMA: CPUs without AVX-512 (AMD Zen 1–3,
    /// most Intel client parts).
    Avx2,
}

impl Isa {
    /// AVX-512: a `kc × NR` micro-panel of 36 KB stays in the 48 KB L1 of
    /// the Xeons. AVX2: a quarter's three `[kc][8]` panels take 24 KB of
    /// Zen 3's 32 KB L1; against the `gemm` lowering on the whole R50 (3
    /// runs each), 128 was 7% slower, 256–512 2–3%, 768 7%.
    fn kc_default(self) -> usize {
        match self {
            Isa::Avx512 => 192,
            Isa::Avx2 => 256,
        }
    }

    fn kc_cap(self) -> usize {
        match KC_MAX.load(Ordering::Relaxed) {
            0 => self.kc_default(),
            kc => kc,
        }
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
    /// `gemm` lowering, or the AVX2 microkernel if opted in). Read when a
    /// [`super::PackedConv`] is created.
    pub fn set_avx512;
    /// [`set_avx512`] for the convolutions `f` creates on this thread only.
    pub fn with_avx512;
}

switch! {
    static AVX2 = false;
    /// Opts in to the AVX2 microkernel on CPUs without AVX-512 (or with
    /// [`set_avx512`] off); by default (off) they use the `gemm`-crate
    /// lowering, which measured as fast or faster on AMD Zen 3: the whole
    /// R50 at 640x480 took 1.02–1.06x the `gemm` lowering's time end to end
    /// (3 rounds each, several tunings), 1.02–1.03x as the sum of isolated
    /// layers. Read when a [`super::PackedConv`] is created.
    pub fn set_avx2_microkernel;
    /// [`set_avx2_microkernel`] for the convolutions `f` creates on this
    /// thread only.
    pub fn with_avx2_microkernel;
}

/// The microkernel new convolutions use: AVX-512F if the CPU has it (detected
/// once) and [`set_avx512`] did not turn it off, else AVX2 + FMA if it has
/// those and [`set_avx2_microkernel`] opted in; `None` otherwise or when
/// [`with_microkernel`] or [`set_microkernel`] turned the microkernel off.
pub(crate) fn isa() -> Option<Isa> {
    static CAPS: OnceLock<(bool, bool)> = OnceLock::new();
    let &(avx512, avx2) = CAPS.get_or_init(|| {
        (
            is_x86_feature_detected!("avx512f"),
            is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"),
        )
    });
    if !ENABLED.get() {
        None
    } else if avx512 && AVX512.get() {
        Some(Isa::Avx512)
    } else if avx2 && AVX2.get() {
        Some(Isa::Avx2)
    } else {
        None
    }
}

/// Weights packed for the microkernel: block `b` holds output channels
/// `b·MR .. b·MR+MR` (zero rows past `Co`) as `[K][MR]`.
#[derive(Debug, Clone)]
pub(crate) struct PackedA {
    data: Vec<f32>,
    k: usize,
    /// The kernel `data` is run on (the CPU must have it).
    isa: Isa,
    /// The AMX packing instead of `data`, when AMX is available at packing.
    amx: Option<Box<super::amx::AmxA>>,
}

impl PackedA {
    /// From `[Co, Ci, kh, kw]` (OIHW) weights of a convolution with this
    /// stride: as [`PackedA::new`], plus AMX's row-shift packing for
    /// stride-1 convs with `kh > 1`.
    pub(crate) fn new_conv(
        isa: Isa,
        w: &[f32],
        co: usize,
        ci: usize,
        (kh, kw): (usize, usize),
        stride: usize,
    ) -> Self {
        if isa == Isa::Avx2 {
            // K in `(ky, c, kx)` order: the row-shift packing's tap row `ky`
            // is then one contiguous range of K ([`pack_b_avx2`] packs the
            // im2col in the same order).
            let taps = kh * kw;
            let mut t = vec![0f32; w.len()];
            for o in 0..co {
                for c in 0..ci {
                    for ky in 0..kh {
                        for kx in 0..kw {
                            t[o * ci * taps + (ky * ci + c) * kw + kx] =
                                w[o * ci * taps + c * taps + ky * kw + kx];
                        }
                    }
                }
            }
            return Self::new(isa, &t, co, ci * taps);
        }
        let mut me = Self::new(isa, w, co, ci * kh * kw);
        if stride == 1 && kh > 1 {
            me.amx = me.amx.map(|a| Box::new(a.with_rows(w, co, ci, (kh, kw))));
        }
        me
    }

    /// From `[Co, K]` row-major weights, for `isa` (which the caller got
    /// from [`isa()`]).
    pub(crate) fn new(isa: Isa, w: &[f32], co: usize, k: usize) -> Self {
        // Below 32 output channels the AMX kernel's channel padding and its
        // bf16 split of B cost more than its faster products win (the head's
        // 5- and 21-channel outputs: 8.9 against 4.1 ms at P3).
        if isa == Isa::Avx512 && co >= super::amx::MIN_CO && super::amx::available() {
            return Self {
                data: Vec::new(),
                k,
                isa,
                amx: Some(Box::new(super::amx::AmxA::new(w, co, k))),
            };
        }
        let blocks = co.div_ceil(MR);
        let mut data = vec![0f32; blocks * k * MR];
        for c in 0..co {
            let (b, r) = (c / MR, c % MR);
            for (kk, &v) in w[c * k..(c + 1) * k].iter().enumerate() {
                data[b * k * MR + Self::at(isa, k, kk, r)] = v;
            }
        }
        Self {
            data,
            k,
            isa,
            amx: None,
        }
    }

    /// The weights of `[a | b]` (`[Co, K_a + K_b]`) from two packings with
    /// the same `Co`: each block's `[K][MR]` rows of `a`, then those of `b`.
    /// `None` when they were packed for different kernels.
    pub(crate) fn concat(a: &Self, b: &Self) -> Option<Self> {
        if a.isa != b.isa {
            return None;
        }
        match (&a.amx, &b.amx) {
            (Some(x), Some(y)) => {
                return Some(Self {
                    data: Vec::new(),
                    k: a.k + b.k,
                    isa: a.isa,
                    amx: Some(Box::new(super::amx::AmxA::concat(x, y))),
                })
            }
            (None, None) => {}
            _ => return None,
        }
        // Per block: AVX-512 `[K][MR]` rows are a's, then b's; AVX2's two
        // `[K][MR/2]` halves are each a's half, then b's.
        let runs = match a.isa {
            Isa::Avx512 => 1,
            Isa::Avx2 => 2,
        };
        let (pa, pb) = (a.k * MR, b.k * MR);
        let blocks = a
            .data
            .len()
            .checked_div(pa)
            .or(b.data.len().checked_div(pb))
            .unwrap_or(0);
        let mut data = Vec::with_capacity(a.data.len() + b.data.len());
        for blk in 0..blocks {
            for h in 0..runs {
                let (ra, rb) = (pa / runs, pb / runs);
                data.extend_from_slice(&a.data[blk * pa + h * ra..][..ra]);
                data.extend_from_slice(&b.data[blk * pb + h * rb..][..rb]);
            }
        }
        Some(Self {
            data,
            k: a.k + b.k,
            isa: a.isa,
            amx: None,
        })
    }

    /// Whether the weights were packed for the AMX kernel.
    pub(crate) fn is_amx(&self) -> bool {
        self.amx.is_some()
    }

    /// Where weight `(kk, r)` of a block of `k` rows lies within the block:
    /// `[K][MR]` for AVX-512; for AVX2 `[2][K][MR/2]`, so that each of its
    /// 4-channel quarters reads one contiguous stream.
    fn at(isa: Isa, k: usize, kk: usize, r: usize) -> usize {
        match isa {
            Isa::Avx512 => kk * MR + r,
            Isa::Avx2 => (r / QR * k + kk) * QR + r % QR,
        }
    }

    /// The micro-panel of block `b` starting at row `k0`: `[kc][MR]`
    /// (AVX-512), or the first of the two `[kc][MR/2]` halves, the second
    /// [`PackedA::half`] floats further (AVX2).
    fn panel(&self, b: usize, k0: usize) -> *const f32 {
        self.data[b * self.k * MR + Self::at(self.isa, self.k, k0, 0)..].as_ptr()
    }

    /// Floats between the two halves of an AVX2 block.
    fn half(&self) -> usize {
        self.k * QR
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
    let cap = a.isa.kc_cap();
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
    let kc_cap = a.isa.kc_cap();
    let n_item = p1 - p0;
    let packs: Vec<PartPack> = parts
        .iter()
        .map(|p| {
            let g = p.g;
            if row_shift(a.isa, &g) {
                // The `1 × kw` im2col of the band's rows plus `kh − 1`; a
                // 24-pixel quarter reads up to `kh − 1` rows past its start.
                let extra = (g.kh - 1) * g.wo;
                let reach = n_item.div_ceil(QC) * QC + extra;
                PartPack {
                    g: Geom {
                        kh: 1,
                        ho: g.ho + g.kh - 1,
                        ..g
                    },
                    k: g.ci * g.kw,
                    n_pix: n_item + extra,
                    tiles: reach.div_ceil(NR),
                    shifts: g.kh,
                }
            } else {
                PartPack {
                    g,
                    k: g.ci * g.kh * g.kw,
                    n_pix: n_item,
                    tiles: n_item.div_ceil(NR),
                    shifts: 1,
                }
            }
        })
        .collect();
    // The passes of the K loop, in order.
    let mut passes = Vec::new();
    let mut k_off = 0;
    for (pi, p) in parts.iter().enumerate() {
        let (kb_len, shifts) = (packs[pi].k, packs[pi].shifts);
        let nb = kb_len.div_ceil(kc_cap);
        for kb in 0..nb {
            let (k0, k1) = (kb * kb_len / nb, (kb + 1) * kb_len / nb);
            for ky in 0..shifts {
                passes.push(Pass {
                    pi,
                    k: (k0, k1),
                    w0: k_off + ky * kb_len + k0,
                    shift: ky * p.g.wo,
                    pack: ky == 0,
                });
            }
        }
        k_off += p.g.ci * p.g.kh * p.g.kw;
    }
    let kc_max = passes.iter().map(|p| p.k.1 - p.k.0).max().unwrap_or(0);
    let tiles = n_item.div_ceil(NR);
    let scratch_tiles = packs.iter().map(|p| p.tiles).max().unwrap_or(0);
    let segs: Vec<Segments> = packs
        .iter()
        .map(|p| segments(&p.g, (p0, p0 + p.n_pix)))
        .collect();
    // 64-byte aligned micro-panels: 16 spare floats for the alignment.
    let len = scratch_tiles * kc_max * NR;
    super::conv::with_scratch(1, len + 16, |buf| {
        let off = buf.as_ptr().align_offset(64).min(16);
        let bp = &mut buf[off..off + len];
        for (pass_i, pass) in passes.iter().enumerate() {
            let (k0, k1) = pass.k;
            let kc = k1 - k0;
            if pass.pack {
                let pp = &packs[pass.pi];
                let (x, sg, dst) = (
                    parts[pass.pi].x,
                    &segs[pass.pi],
                    &mut bp[..pp.tiles * kc * NR],
                );
                match a.isa {
                    Isa::Avx512 => pack_b(&pp.g, x, sg, pp.n_pix, (k0, k1), dst),
                    Isa::Avx2 => pack_b_avx2(&pp.g, x, sg, pp.n_pix, (k0, k1), dst),
                }
            }
            let (first, last) = (pass_i == 0, pass_i + 1 == passes.len());
            // AVX2 runs a tile's two 24-pixel column halves as separate
            // passes over the blocks, so that only one half of the B
            // micro-panel needs to stay in L1.
            let halves = match a.isa {
                Isa::Avx512 => 1,
                Isa::Avx2 => 2,
            };
            let tile = |t: usize, blk: usize, h: usize| {
                let pt = p0 + t * NR;
                let c0 = blk * MR;
                let tile_epi = last.then(|| TileEpi {
                    bias: epi.bias.map(|v| v[c0..].as_ptr()),
                    residual: epi.residual.map(|r| r[c0 * n + pt..].as_ptr()),
                    relu: epi.relu,
                });
                let ap = a.panel(blk, pass.w0);
                let (c, rows, cols) = (out.add(c0 * n + pt), MR.min(g0.co - c0), NR.min(p1 - pt));
                match a.isa {
                    Isa::Avx512 => {
                        let bt = bp.as_ptr().add(t * kc * NR);
                        micro(kc, ap, bt, c, n, rows, cols, !first, tile_epi)
                    }
                    Isa::Avx2 => {
                        if h * QC >= cols {
                            return;
                        }
                        // The three 8-pixel panels of virtual pixels
                        // `u..u + 24` (the shift is a multiple of 8).
                        let u = t * NR + h * QC + pass.shift;
                        let bv = [0, 8, 16].map(|o| bp.as_ptr().add((u + o) / 8 * kc * 8));
                        micro_avx2(
                            kc,
                            [ap, ap.add(a.half())],
                            bv,
                            (c.add(h * QC), n),
                            (rows, (cols - h * QC).min(QC)),
                            !first,
                            tile_epi.map(|e| TileEpi {
                                residual: e.residual.map(|r| r.add(h * QC)),
                                ..e
                            }),
                        )
                    }
                }
            };
            // Keep the smaller operand in L1 and stream the larger from L2:
            // a B micro-panel across the weight blocks (the usual case), or,
            // for few pixels and many channels, a weight micro-panel across
            // the tiles.
            if (b1 - b0) * MR <= tiles * NR {
                for t in 0..tiles {
                    for h in 0..halves {
                        for blk in b0..b1 {
                            tile(t, blk, h);
                        }
                    }
                }
            } else {
                for blk in b0..b1 {
                    for t in 0..tiles {
                        for h in 0..halves {
                            tile(t, blk, h);
                        }
                    }
                }
            }
        }
    });
}

/// What one part of a work item packs: the geometry `g` of its im2col (a
/// `kh = 1` one of `kh − 1` more rows with the row-shift packing), its `k`
/// rows and `n_pix` (virtual) pixels, the `tiles` of scratch its panels and
/// their reads need, and the `shifts` (tap rows) each packed block serves.
struct PartPack {
    g: Geom,
    k: usize,
    n_pix: usize,
    tiles: usize,
    shifts: usize,
}

/// One pass of an item's K loop: rows `k` of part `pi`'s B (packed first
/// when `pack`), against weight rows from `w0`, read `shift` virtual pixels
/// further (the row-shift packing's tap rows; 0 otherwise).
struct Pass {
    pi: usize,
    k: (usize, usize),
    w0: usize,
    shift: usize,
    pack: bool,
}

static AVX2_ROWS: AtomicBool = AtomicBool::new(true);

/// Benchmarking knob: the AVX2 kernel's row-shift packing (default on).
/// Affects speed only.
#[doc(hidden)]
pub fn set_avx2_rows(on: bool) {
    AVX2_ROWS.store(on, Ordering::Relaxed);
}

/// Whether a conv runs with the row-shift packing: on AVX2, stride 1,
/// `kh > 1` and an output width that is a multiple of 8.
///
/// Its `kh` tap rows then read one `1 × kw` im2col panel of the band's
/// rows plus `kh − 1`, tap row `ky` being `ky · wo` pixels further, which
/// packs `kh` times less. The shift must be a whole number of the 8-pixel
/// panels of [`pack_b_avx2`].
fn row_shift(isa: Isa, g: &Geom) -> bool {
    isa == Isa::Avx2
        && g.stride == 1
        && g.kh > 1
        && g.wo.is_multiple_of(8)
        && AVX2_ROWS.load(Ordering::Relaxed)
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

/// [`pack_b`] for CPUs without AVX-512, into `[tile][6][kc][8]`: each tile
/// as six panels of 8 pixels, so that each of [`micro_avx2`]'s three B
/// vectors per `k` is one contiguous stream, also when the row-shift
/// packing starts a quarter mid-way into a 24-pixel group. Lanes move 8 at
/// a time: masked loads (gathers for strided taps) that leave padding lanes
/// zero.
///
/// # Safety
/// AVX2; as [`pack_b`].
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn pack_b_avx2(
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
    let (tail, last) = (n_pix % NR, n_pix / NR);
    let s = g.stride;
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let step = _mm256_mullo_epi32(lanes, _mm256_set1_epi32(s as i32));
    // Rows in `(ky, c, kx)` order (see [`PackedA::new_conv`]).
    let row = g.ci * g.kw;
    let (mut ky, mut c, mut kx) = (k0 / row, k0 % row / g.kw, k0 % g.kw);
    let d0 = dst.as_mut_ptr();
    // As in `pack_b`: the planes `PREFETCH` channels ahead are fetched
    // before their (otherwise L3- or DRAM-bound) loads.
    let prefetch = |ch: usize| prefetch_plane(x, plane, sgs.span, ch);
    for ch in c + 1..=c + PREFETCH {
        prefetch(ch);
    }
    for kk in 0..kc {
        if kx == 0 && kk > 0 {
            prefetch(c + PREFETCH);
        }
        let tap = ky * g.kw + kx;
        let plane_ptr = x.as_ptr().add(c * plane);
        let ops = &srcs[tap * nseg..(tap + 1) * nseg];
        // Lane `l` of tile `t` at this row.
        let at = |t: usize, l: usize| d0.add(t * kc * NR + (l / 8 * kc + kk) * 8 + l % 8);
        for (sg, op) in segs.iter().zip(ops) {
            let (t, lane, len) = (sg.tile as usize, sg.lane as usize, sg.len as usize);
            // The run's pieces within one 8-pixel panel: lanes i0..i1 of the
            // run, lanes o..o + m of the panel.
            let mut i0 = 0;
            while i0 < len {
                let o = (lane + i0) % 8;
                let i1 = len.min(i0 + 8 - o);
                let (d, m) = (at(t, lane + i0), i1 - i0);
                // The kept lanes are one contiguous range `lo..hi` (padding
                // only ever cuts a run's ends); only they form addresses.
                let keep = (op.keep >> i0) & ((1u64 << m) - 1);
                // Lane 0's address may lie outside the plane; it is only
                // formed (wrapping), and masked-off lanes are never read.
                let src = plane_ptr.wrapping_offset(op.off as isize + (i0 * s) as isize);
                if s == 1 && m == 8 && keep == 0xff {
                    // The common case: a whole vector, no padding.
                    _mm256_storeu_ps(d, _mm256_loadu_ps(src));
                    i0 = i1;
                    continue;
                }
                let (lo, hi) = if keep == 0 {
                    (0, 0)
                } else {
                    (
                        o as i32 + keep.trailing_zeros() as i32,
                        o as i32 + 64 - keep.leading_zeros() as i32,
                    )
                };
                // In panel lanes: this piece owns o..o + m, reads lo..hi.
                let kept = lane_range(lanes, lo, hi);
                let src = src.wrapping_sub(o * s);
                let v = if _mm256_testz_si256(kept, kept) == 1 {
                    _mm256_setzero_ps()
                } else if s == 1 {
                    _mm256_maskload_ps(src, kept)
                } else {
                    _mm256_mask_i32gather_ps::<4>(
                        _mm256_setzero_ps(),
                        src,
                        step,
                        _mm256_castsi256_ps(kept),
                    )
                };
                let row = d.sub(o);
                let v = if m == 8 {
                    v
                } else {
                    // Blend into the panel row instead of a masked store
                    // (slow on AMD); the other lanes are other pieces'.
                    let owned = lane_range(lanes, o as i32, (o + m) as i32);
                    _mm256_blendv_ps(_mm256_loadu_ps(row), v, _mm256_castsi256_ps(owned))
                };
                _mm256_storeu_ps(row, v);
                i0 = i1;
            }
        }
        if tail != 0 {
            // Lanes past the last pixel.
            for l0 in (tail / 8 * 8..NR).step_by(8) {
                let lo = tail.max(l0);
                std::ptr::write_bytes(at(last, lo), 0, l0 + 8 - lo);
            }
        }
        kx += 1;
        if kx == g.kw {
            kx = 0;
            c += 1;
            if c == g.ci {
                c = 0;
                ky += 1;
            }
        }
    }
}

/// All-ones in lanes `lo..hi` of the `0..8` in `lanes`.
#[inline]
#[target_feature(enable = "avx2")]
fn lane_range(lanes: __m256i, lo: i32, hi: i32) -> __m256i {
    _mm256_and_si256(
        _mm256_cmpgt_epi32(lanes, _mm256_set1_epi32(lo - 1)),
        _mm256_cmpgt_epi32(_mm256_set1_epi32(hi), lanes),
    )
}

/// Rows (output channels) of one quarter of an AVX2 tile.
const QR: usize = MR / 2;
/// Columns (pixels) of one quarter of an AVX2 tile.
const QC: usize = NR / 2;

/// [`micro`] on 8-lane vectors, for one 24-pixel column half of the
/// `MR × NR` tile: two `4 × 24` quarters of 12 ymm accumulators each (16
/// registers in all; two FMAs per cycle with 4-cycle latency want at least
/// 8 in flight). `a` holds the block's two `[kc][4]` channel halves (see
/// [`PackedA::at`]), `b` the three `[kc][8]` panels of B (see
/// [`pack_b_avx2`]); `c` is the half's output and its row stride,
/// `cols ≤ 24`.
///
/// # Safety
/// AVX2 + FMA; as [`micro`].
#[target_feature(enable = "avx2,fma")]
unsafe fn micro_avx2(
    kc: usize,
    a: [*const f32; 2],
    b: [*const f32; 3],
    (c, ldc): (*mut f32, usize),
    (rows, cols): (usize, usize),
    accumulate: bool,
    epi: Option<TileEpi>,
) {
    for r0 in (0..rows).step_by(QR) {
        let e = epi.map(|e| TileEpi {
            bias: e.bias.map(|p| p.add(r0)),
            residual: e.residual.map(|p| p.add(r0 * ldc)),
            relu: e.relu,
        });
        quarter_avx2(
            kc,
            a[r0 / QR],
            b,
            c.add(r0 * ldc),
            ldc,
            (rows - r0).min(QR),
            cols,
            accumulate,
            e,
        );
    }
}

/// One `4 × 24` quarter of [`micro_avx2`]'s tile: `a` is `[kc][4]`, `b`
/// three `[kc][8]` panels. Rows past `rows` are computed (the weights are
/// zero there) but not stored.
#[allow(clippy::too_many_arguments)]
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn quarter_avx2(
    kc: usize,
    a: *const f32,
    b: [*const f32; 3],
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    accumulate: bool,
    epi: Option<TileEpi>,
) {
    // The output rows are read (accumulation) or at least written: fetch
    // them, and the residual's, now rather than stall on them after the
    // loop. Output written once (one K block) otherwise misses on every
    // line at the store, up to DRAM for layer1's 20 MB maps.
    for i in 0..rows {
        for p in [c.add(i * ldc)].into_iter().chain(
            epi.and_then(|e| e.residual)
                .map(|r| r.add(i * ldc) as *mut f32),
        ) {
            let p = p as *const i8;
            _mm_prefetch(p, _MM_HINT_T0);
            _mm_prefetch(p.add(4 * 24 - 4), _MM_HINT_T0);
        }
    }
    let z = _mm256_setzero_ps();
    let mut acc = [[z; 3]; 4];
    if kc > 0 {
        // Written out because LLVM's allocation of exactly 16 live ymm
        // registers (12 accumulators, 3 B vectors, 1 broadcast) shuffled
        // and spilled accumulators in every iteration, at half the speed.
        let [[mut c0, mut c1, mut c2], [mut c3, mut c4, mut c5], [mut c6, mut c7, mut c8], [mut c9, mut c10, mut c11]] =
            acc;
        std::arch::asm!(
            "2:",
            "vmovups ymm12, [{b0}]",
            "vmovups ymm13, [{b1}]",
            "vmovups ymm14, [{b2}]",
            "vbroadcastss ymm15, [{a}]",
            "vfmadd231ps ymm0, ymm15, ymm12",
            "vfmadd231ps ymm1, ymm15, ymm13",
            "vfmadd231ps ymm2, ymm15, ymm14",
            "vbroadcastss ymm15, [{a} + 4]",
            "vfmadd231ps ymm3, ymm15, ymm12",
            "vfmadd231ps ymm4, ymm15, ymm13",
            "vfmadd231ps ymm5, ymm15, ymm14",
            "vbroadcastss ymm15, [{a} + 8]",
            "vfmadd231ps ymm6, ymm15, ymm12",
            "vfmadd231ps ymm7, ymm15, ymm13",
            "vfmadd231ps ymm8, ymm15, ymm14",
            "vbroadcastss ymm15, [{a} + 12]",
            "vfmadd231ps ymm9, ymm15, ymm12",
            "vfmadd231ps ymm10, ymm15, ymm13",
            "vfmadd231ps ymm11, ymm15, ymm14",
            "add {a}, {sa}",
            "add {b0}, {sb}",
            "add {b1}, {sb}",
            "add {b2}, {sb}",
            "dec {k}",
            "jnz 2b",
            a = inout(reg) a => _,
            b0 = inout(reg) b[0] => _,
            b1 = inout(reg) b[1] => _,
            b2 = inout(reg) b[2] => _,
            k = inout(reg) kc => _,
            sa = const QR * 4,
            sb = const 8 * 4,
            inout("ymm0") c0, inout("ymm1") c1, inout("ymm2") c2,
            inout("ymm3") c3, inout("ymm4") c4, inout("ymm5") c5,
            inout("ymm6") c6, inout("ymm7") c7, inout("ymm8") c8,
            inout("ymm9") c9, inout("ymm10") c10, inout("ymm11") c11,
            out("ymm12") _, out("ymm13") _, out("ymm14") _, out("ymm15") _,
            options(nostack, readonly),
        );
        acc = [[c0, c1, c2], [c3, c4, c5], [c6, c7, c8], [c9, c10, c11]];
    }
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let masks: [__m256i; 3] = std::array::from_fn(|j| {
        _mm256_cmpgt_epi32(
            _mm256_set1_epi32(cols.saturating_sub(8 * j).min(8) as i32),
            lane,
        )
    });
    let full: [bool; 3] = std::array::from_fn(|j| cols >= 8 * (j + 1));
    let load = |p: *const f32, j: usize| {
        if full[j] {
            _mm256_loadu_ps(p)
        } else {
            _mm256_maskload_ps(p, masks[j])
        }
    };
    for (i, row) in acc.iter().enumerate().take(rows) {
        let crow = c.add(i * ldc);
        for (j, &v0) in row.iter().enumerate() {
            if 8 * j >= cols {
                break;
            }
            let p = crow.add(8 * j);
            let mut v = v0;
            if accumulate {
                v = _mm256_add_ps(v, load(p, j));
            }
            if let Some(e) = epi {
                if let Some(bias) = e.bias {
                    v = _mm256_add_ps(v, _mm256_set1_ps(*bias.add(i)));
                }
                if let Some(r) = e.residual {
                    v = _mm256_add_ps(v, load(r.add(i * ldc + 8 * j), j));
                }
                if e.relu {
                    v = _mm256_max_ps(v, z);
                }
            }
            if full[j] {
                _mm256_storeu_ps(p, v);
            } else {
                _mm256_maskstore_ps(p, masks[j], v);
            }
        }
    }
}
