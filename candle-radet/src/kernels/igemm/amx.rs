//! Implicit-GEMM convolution on AMX tiles with f32 accuracy (bf16x6).
//!
//! One AMX tile product (`tdpbf16ps`, 16×16×32 bf16 multiply-adds into f32)
//! does in 16 cycles what takes the AVX-512 FMA units about 16 times longer
//! in f32, but a bf16 keeps only 8 bits of mantissa. Each f32 operand is
//! therefore split into three bf16 parts, `x = x₀ + x₁ + x₂` with `xᵢ` the
//! nearest bf16 to what the earlier parts left (24 bits together, all of an
//! f32's), and each product is summed as the six part products `aᵢ·bⱼ` with
//! `i + j ≤ 2`, accumulated in f32. The three it drops are below 2⁻²⁶ of the
//! product, so the result matches an f32 convolution to the order of f32
//! rounding (the fixture parity's worst feature: 8.4e-6 of its largest
//! value, against 6.8e-6 for the f32 microkernel). Three parts are needed:
//! with two (`bf16x3`) the parity test's head outputs drifted to 1.05e-4.
//! Six products still run about twice as fast as the f32 microkernel.
//!
//! The layout follows [`super::avx512`]: the output `[Co × N]` is
//! `W[Co × K] · B[K × N]`, the weights are split and packed at load time, and
//! each work item packs its band of the im2col matrix `B` (through
//! [`super::avx512::pack_b`], then split into bf16 parts in the VNNI layout
//! AMX wants). The tile kernel keeps a 32-channel × 32-pixel block of the
//! output in four accumulator tiles; partial sums between `K` blocks stay in
//! tile layout in scratch, and only the last block writes the output,
//! through the bias / residual / ReLU epilogue.
//!
//! Stride-1 convs with `kh > 1` whose output width is a multiple of 16 also
//! keep their weights in `(ky, c, kx)` order ([`RowPack`]): a work item then
//! packs the `1 × kw` im2col of its rows plus `kh − 1` once and reads it `kh`
//! times, a whole number of pixel tiles apart (3x less packing for 3x3
//! convs; the head's P3 convs, layer1–2 and the FPN's P3 at 640x480). Both
//! orders are kept because the head's weights serve every level's width.
//!
//! Linux only: the process asks the kernel for the tile state once
//! (`arch_prctl`); elsewhere, or if refused, convolutions use the f32
//! microkernel.
//!
//! Not run on the project's current (AMD Zen 3) machines, which have no
//! AMX: it is checked against the portable path on a small convolution
//! before its first use (`kernels::check`) and falls back to it if they
//! disagree.

use std::arch::asm;
use std::arch::x86_64::*;
use std::cell::Cell;
use std::sync::OnceLock;

use super::avx512::{low_lanes, pack_b};
use super::plan::{for_each_item, plan, segments, split, Part, NR};
use crate::kernels::epilogue::Epilogue;
use crate::kernels::geom::Geom;
use crate::kernels::options::MicroTuning;
use crate::kernels::ptr::SendPtr;
use crate::kernels::scratch::with_scratch;

/// Output channels per accumulator tile row block, and pixels per column block.
const T: usize = 16;
/// K elements per tile (32 bf16 = 64 bytes per tile row).
const KG: usize = 32;
/// u16 elements in one 16×32 bf16 tile.
const TILE: usize = T * KG;
/// bf16 parts each operand is split into.
const PLANES: usize = 3;
/// u16 elements of one (block, K group): its [`PLANES`] tiles.
const GROUP: usize = PLANES * TILE;

/// Whether this CPU and OS can run the AMX kernel (detected once).
pub(crate) fn supported() -> bool {
    static AVAIL: OnceLock<bool> = OnceLock::new();
    *AVAIL.get_or_init(detect)
}

/// CPUID says AMX-TILE and AMX-BF16, and Linux lets this process use the
/// tile data state (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`).
fn detect() -> bool {
    if !is_x86_feature_detected!("avx512f") {
        return false;
    }
    // CPUID leaf 7 exists on every CPU with AVX-512.
    let edx = __cpuid_count(7, 0).edx;
    let (amx_bf16, amx_tile) = (edx >> 22 & 1 == 1, edx >> 24 & 1 == 1);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    #[cfg(target_os = "linux")]
    {
        const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
        const XFEATURE_XTILEDATA: libc::c_long = 18;
        // SAFETY: `arch_prctl(ARCH_REQ_XCOMP_PERM, ...)` takes two integers
        // and only changes which XSAVE features this process may use.
        let ret = unsafe {
            libc::syscall(
                libc::SYS_arch_prctl,
                ARCH_REQ_XCOMP_PERM,
                XFEATURE_XTILEDATA,
            )
        };
        ret == 0
    }
    #[cfg(not(target_os = "linux"))]
    false
}

/// The tile configuration: all eight tiles 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileCfg {
    palette: u8,
    start_row: u8,
    _reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

thread_local! {
    static CONFIGURED: Cell<bool> = const { Cell::new(false) };
}

/// Loads the tile configuration on this thread (once).
fn configure_tiles() {
    if CONFIGURED.with(|c| c.replace(true)) {
        return;
    }
    let mut cfg = TileCfg {
        palette: 1,
        start_row: 0,
        _reserved: [0; 14],
        colsb: [0; 16],
        rows: [0; 16],
    };
    for t in 0..8 {
        cfg.colsb[t] = 64;
        cfg.rows[t] = 16;
    }
    // SAFETY: `supported()` checked AMX and the OS permission; the
    // configuration is a valid palette-1 layout.
    unsafe { asm!("ldtilecfg [{}]", in(reg) &cfg as *const TileCfg, options(nostack)) };
}

/// Round to nearest even bf16, kept in the high half of the f32 bits (the
/// low half zero): the value `hi` of the split.
#[inline(always)]
fn bf16_bits(x: f32) -> u32 {
    let b = x.to_bits();
    b.wrapping_add(0x7fff + ((b >> 16) & 1)) & 0xffff_0000
}

/// `x` split into bf16 parts `x ≈ p₀ + p₁ + p₂` (see the module docs).
pub(crate) fn split_bf16(x: f32) -> [u16; PLANES] {
    let mut parts = [0u16; PLANES];
    let mut r = x;
    for p in &mut parts {
        let b = bf16_bits(r);
        *p = (b >> 16) as u16;
        r -= f32::from_bits(b);
    }
    parts
}

/// Weights packed for the tile kernel: for every pair of 16-channel blocks
/// (zero rows past `Co`) and every group of 32 `K` (zero past `K`), the
/// [`PLANES`] part tiles (16 rows × 32 bf16) of the first block, then those
/// of the second: the kernel reads one contiguous stream.
#[derive(Debug, Clone)]
pub(crate) struct AmxA {
    data: Vec<u16>,
    /// Offset of the first 64-byte-aligned element of `data`.
    off: usize,
    /// K groups per channel block.
    groups: usize,
    /// Pairs of 16-channel blocks.
    pairs: usize,
    /// The same weights in row-shift order, for stride-1 convs with
    /// `kh > 1` (see [`RowPack`]).
    rows: Option<Box<RowPack>>,
}

/// Weights of a stride-1 `kh × kw` conv with `K` ordered `(ky, c, kx)`,
/// each `ky`'s `Ci·kw` padded to whole groups: `gpr` groups per `ky`.
///
/// With this order the im2col matrix of tap row `ky` is that of tap row 0
/// shifted by `ky` output rows, so a work item packs the `1 × kw` im2col of
/// its rows plus `kh − 1` once and reads it `kh` times, a whole number of
/// pixel tiles apart when the output width is a multiple of 16 (3x less
/// packing for 3x3 convs).
#[derive(Debug, Clone)]
struct RowPack {
    a: AmxA,
    kh: usize,
    gpr: usize,
}

impl AmxA {
    /// From `[Co, K]` row-major weights.
    pub(crate) fn new(w: &[f32], co: usize, k: usize) -> Self {
        let groups = k.div_ceil(KG);
        let mut me = Self::zeroed(co.div_ceil(2 * T), groups);
        for c in 0..co {
            for (kk, &v) in w[c * k..(c + 1) * k].iter().enumerate() {
                me.set(c, kk / KG, kk % KG, v);
            }
        }
        me
    }

    /// Weight `v` of output channel `c` at column `col` of its K group `g`,
    /// split into its parts.
    fn set(&mut self, c: usize, g: usize, col: usize, v: f32) {
        let (pair, half, r) = (c / (2 * T), c / T % 2, c % T);
        let t = self.off + ((pair * self.groups + g) * 2 + half) * GROUP + r * KG + col;
        for (pl, part) in split_bf16(v).into_iter().enumerate() {
            self.data[t + pl * TILE] = part;
        }
    }

    fn zeroed(pairs: usize, groups: usize) -> Self {
        let data = vec![0u16; pairs * groups * 2 * GROUP + 32];
        let off = data.as_ptr().align_offset(64).min(32);
        Self {
            data,
            off,
            groups,
            pairs,
            rows: None,
        }
    }

    /// Adds the row-shift packing of `[Co, Ci, kh, kw]` (OIHW) weights.
    pub(crate) fn with_rows(
        mut self,
        w: &[f32],
        co: usize,
        ci: usize,
        (kh, kw): (usize, usize),
    ) -> Self {
        let gpr = (ci * kw).div_ceil(KG);
        let groups = kh * gpr;
        let mut r = Self::zeroed(co.div_ceil(2 * T), groups);
        for c in 0..co {
            for i in 0..ci {
                for ky in 0..kh {
                    for kx in 0..kw {
                        let kk = i * kw + kx;
                        let v = w[((c * ci + i) * kh + ky) * kw + kx];
                        r.set(c, ky * gpr + kk / KG, kk % KG, v);
                    }
                }
            }
        }
        self.rows = Some(Box::new(RowPack { a: r, kh, gpr }));
        self
    }

    /// The weights of `[a | b]` (`[Co, K_a + K_b]`, each part's `K` padded
    /// to 32) from two packings with the same `Co`.
    pub(crate) fn concat(a: &Self, b: &Self) -> Self {
        let mut me = Self::zeroed(a.pairs, a.groups + b.groups);
        let (la, lb) = (a.groups * 2 * GROUP, b.groups * 2 * GROUP);
        for pair in 0..a.pairs.min(b.pairs) {
            let d = me.off + pair * (la + lb);
            me.data[d..d + la].copy_from_slice(&a.data[a.off + pair * la..][..la]);
            me.data[d + la..d + la + lb].copy_from_slice(&b.data[b.off + pair * lb..][..lb]);
        }
        me
    }

    /// The first tile of block pair `pair`, K group `g` (the others follow).
    fn tile(&self, pair: usize, g: usize) -> *const u16 {
        self.data[self.off + (pair * self.groups + g) * 2 * GROUP..].as_ptr()
    }
}

/// `out = epi(Σᵢ convᵢ(xᵢ))` on AMX, as [`super::conv_parts`].
///
/// # Safety
/// [`supported`] must be true; as [`super::conv_parts`].
pub(crate) unsafe fn conv_parts(
    parts: &[Part],
    a: &AmxA,
    tune: &MicroTuning,
    out: *mut f32,
    epi: Epilogue,
) {
    // SAFETY: the caller upholds this function's `# Safety` contract,
    // which is what every pointer access and intrinsic below relies on.
    unsafe {
        let Some(g) = parts.first().map(|p| p.g) else {
            return;
        };
        let n = g.ho * g.wo;
        if n == 0 || g.co == 0 {
            return;
        }
        // K of each part, padded to whole groups (the packing's unit).
        let ks: Vec<usize> = parts
            .iter()
            .map(|p| (p.g.ci * p.g.kh * p.g.kw).div_ceil(KG) * KG)
            .collect();
        debug_assert_eq!(a.groups * KG, ks.iter().sum::<usize>());
        let threads = rayon::current_num_threads().max(1);
        let (tiles, pairs) = (n.div_ceil(2 * T), g.co.div_ceil(2 * T));
        let kc = amx_kc(tune);
        if let Some(rp) = &a.rows {
            if parts.len() == 1 && g.stride == 1 && g.kh == rp.kh && g.wo % T == 0 && tune.amx_rows
            {
                return conv_rows(&parts[0], rp, kc, tune.band_max, out, epi, threads);
            }
        }
        let (n_bands, n_chunks) = plan(
            tiles,
            pairs,
            &ks,
            threads,
            (2 * T, 2 * T, kc),
            tune.band_max,
        );
        let dst = SendPtr(out);
        for_each_item(
            (tiles, pairs),
            (n_bands, n_chunks),
            threads,
            |(t0, t1), cs| {
                let px = (t0 * 2 * T, (t1 * 2 * T).min(n));
                // SAFETY: this item writes output rows of channel pairs `cs` at
                // columns px only; items are disjoint.
                run_item(parts, dst.get(), epi, px, cs, kc, Weights::Im2col(a));
            },
        );
    }
}

/// [`MicroTuning::amx_kc`] rounded up to whole K groups.
fn amx_kc(tune: &MicroTuning) -> usize {
    tune.amx_kc.div_ceil(KG).max(1) * KG
}

/// [`conv_parts`] of one stride-1 conv with a [`RowPack`] and an output
/// width that is a multiple of 16: items are bands of whole output rows.
///
/// # Safety
/// As [`conv_parts`].
unsafe fn conv_rows(
    p: &Part,
    rp: &RowPack,
    kc: usize,
    band_max: usize,
    out: *mut f32,
    epi: Epilogue,
    threads: usize,
) {
    let g = p.g;
    let pairs = g.co.div_ceil(2 * T);
    let ks = [rp.kh * rp.gpr * KG];
    let (n_bands, n_chunks) = plan(g.ho, pairs, &ks, threads, (g.wo, 2 * T, kc), band_max);
    // The `1 × kw` conv whose output rows `oy .. oy + kh − 1` are the tap
    // rows of output row `oy`.
    let part = Part {
        g: Geom {
            kh: 1,
            ho: g.ho + rp.kh - 1,
            ..g
        },
        x: p.x,
    };
    let dst = SendPtr(out);
    for_each_item(
        (g.ho, pairs),
        (n_bands, n_chunks),
        threads,
        |(y0, y1), cs| {
            let px = (y0 * g.wo, y1 * g.wo);
            // SAFETY: this item writes output rows y0..y1 of channel pairs `cs`
            // only; items are disjoint.
            unsafe {
                run_item(
                    std::slice::from_ref(&part),
                    dst.get(),
                    epi,
                    px,
                    cs,
                    kc,
                    Weights::Rows(rp),
                )
            };
        },
    );
}

/// The weights [`run_item`] uses, and how it reads `B` for them.
#[derive(Clone, Copy)]
enum Weights<'a> {
    /// Im2col order: `B` is packed for the output pixels themselves.
    Im2col(&'a AmxA),
    /// [`RowPack`] order: `parts` is the `1 × kw` conv whose output rows
    /// `oy .. oy + kh − 1` are the tap rows of output row `oy`. Its pixels
    /// for the item's rows plus `kh − 1` are packed once and read `kh`
    /// times, tap row `ky` `ky·W/16` pixel tiles further.
    Rows(&'a RowPack),
}

/// Output pixels `p0..p1` of the channel pairs (32 channels each) `c0..c1`.
///
/// # Safety
/// As [`conv_parts`]; the caller owns that part of `out`.
unsafe fn run_item(
    parts: &[Part],
    out: *mut f32,
    epi: Epilogue,
    (p0, p1): (usize, usize),
    (c0, c1): (usize, usize),
    kc: usize,
    weights: Weights,
) {
    // SAFETY: the caller upholds this function's `# Safety` contract,
    // which is what every pointer access and intrinsic below relies on.
    unsafe {
        configure_tiles();
        let g0 = parts[0].g;
        // Tap rows read (`reps`), K groups per tap row, pixel tiles per row.
        let (a, reps, gpr) = match weights {
            Weights::Im2col(a) => (a, 1, 0),
            Weights::Rows(rp) => (&rp.a, rp.kh, rp.gpr),
        };
        let tpr = g0.wo / T;
        // The real output's rows (the `1 × kw` conv has `kh − 1` more).
        let n = (g0.ho + 1 - reps) * g0.wo;
        let (q0, q1) = (p0, p1 + (reps - 1) * g0.wo);
        let cap = kc / KG;
        // K blocks in groups: (part, first group, groups, group offset of the
        // part in the weights).
        let mut k_blocks = Vec::new();
        let mut g_off = 0;
        for (pi, p) in parts.iter().enumerate() {
            let groups = (p.g.ci * p.g.kh * p.g.kw).div_ceil(KG);
            let nb = groups.div_ceil(cap);
            for kb in 0..nb {
                let (s, e) = split(groups, nb, kb);
                k_blocks.push((pi, s, e - s, g_off));
            }
            g_off += groups;
        }
        let gmax = k_blocks.iter().map(|b| b.2).max().unwrap_or(0);
        // Packed pixels (`q0..q1`) and output pixel tiles of 16, in pairs; the
        // panel holds every tile the shifted reads reach (zeros past `q1`).
        let npx = q1 - q0;
        let tiles48 = npx.div_ceil(NR);
        let n16 = (p1 - p0).div_ceil(2 * T) * 2;
        let n16p = npx.div_ceil(T).max(n16 + (reps - 1) * tpr);
        let segs: Vec<_> = parts.iter().map(|p| segments(&p.g, (q0, q1))).collect();
        // Scratch (f32 units): the f32 im2col stage of one group, the bf16 B
        // panel (two u16 per f32), the 32×32 accumulator block; 64-byte aligned.
        let stage_len = tiles48 * KG * NR;
        // u16 in f32 units.
        let panel_len = (n16p * gmax * GROUP).div_ceil(2 * 16) * 16;
        // Partial sums between K blocks stay in tile layout, one [32][32] block
        // per (channel pair, pixel pair); only the last K block writes `out`.
        let c_len = 4 * T * T;
        let acc_len = if k_blocks.len() * reps > 1 {
            (c1 - c0) * (n16 / 2) * c_len
        } else {
            0
        };
        with_scratch(1, stage_len + panel_len + c_len + acc_len + 48, |buf| {
            let off = buf.as_ptr().align_offset(64).min(16);
            let (stage, rest) = buf[off..].split_at_mut(stage_len);
            let (panel, rest) = rest.split_at_mut(panel_len);
            let (cbuf, rest) = rest.split_at_mut(c_len);
            let acc = rest.as_mut_ptr();
            let panel = panel.as_mut_ptr() as *mut u16;
            for (bi, &(pi, gs, gn, g_off)) in k_blocks.iter().enumerate() {
                let p = &parts[pi];
                let k = p.g.ci * p.g.kh * p.g.kw;
                for gl in 0..gn {
                    let k0 = (gs + gl) * KG;
                    let k1 = (k0 + KG).min(k);
                    pack_b(
                        &p.g,
                        p.x,
                        &segs[pi],
                        npx,
                        (k0, k1),
                        &mut stage[..tiles48 * (k1 - k0) * NR],
                    );
                    split_panel(stage.as_ptr(), tiles48, k1 - k0, n16p, panel, gl, gn);
                }
                for ky in 0..reps {
                    let first = bi == 0 && ky == 0;
                    let last = bi + 1 == k_blocks.len() && ky + 1 == reps;
                    for cp in c0..c1 {
                        let a0 = a.tile(cp, g_off + ky * gpr + gs);
                        let ch = 2 * T * cp;
                        let rows = (2 * T).min(g0.co - ch);
                        for j in 0..n16 / 2 {
                            let pb = panel.add((2 * j + ky * tpr) * gn * GROUP);
                            let partial = acc.add(((cp - c0) * (n16 / 2) + j) * c_len);
                            let dst = if last { cbuf.as_mut_ptr() } else { partial };
                            let b = (pb as *const u16, pb.add(gn * GROUP) as *const u16);
                            tile_block(a0, b, gn, (!first).then_some(partial), dst);
                            if !last {
                                continue;
                            }
                            let pt = p0 + 2 * T * j;
                            let cols = (2 * T).min(p1 - pt);
                            store_block(
                                cbuf.as_ptr(),
                                out.add(ch * n + pt),
                                n,
                                rows,
                                cols,
                                (
                                    epi.bias.map(|v| v[ch..].as_ptr()),
                                    epi.residual.map(|r| r[ch * n + pt..].as_ptr()),
                                    epi.relu,
                                ),
                            );
                        }
                    }
                }
            }
        });
    }
}

/// Splits one packed group of the im2col stage (`[tile48][rows][48]` f32,
/// `rows ≤ 32`) into its bf16 parts in AMX's VNNI layout (row `r` holds `K`
/// rows `2r, 2r+1` interleaved per pixel) at group `gl` of the panel
/// `[tile16][gn][part][16][32]`. Pixel tiles past the stage are zero.
#[target_feature(enable = "avx512f")]
unsafe fn split_panel(
    stage: *const f32,
    tiles48: usize,
    rows: usize,
    n16: usize,
    panel: *mut u16,
    gl: usize,
    gn: usize,
) {
    // SAFETY: the caller upholds this function's `# Safety` contract,
    // which is what every pointer access and intrinsic below relies on.
    unsafe {
        let zero = _mm512_setzero_si512();
        let one = _mm512_set1_epi32(1);
        let bias = _mm512_set1_epi32(0x7fff);
        let mask = _mm512_set1_epi32(0xffff_0000u32 as i32);
        // Round to nearest even bf16 (in the high half; the low half zero).
        let round = |v: __m512i| {
            let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(v), one);
            _mm512_and_si512(_mm512_add_epi32(_mm512_add_epi32(v, bias), lsb), mask)
        };
        let sub = |a: __m512i, b: __m512i| {
            _mm512_castps_si512(_mm512_sub_ps(
                _mm512_castsi512_ps(a),
                _mm512_castsi512_ps(b),
            ))
        };
        for j in 0..n16 {
            let d = panel.add((j * gn + gl) * GROUP);
            let (t, lane) = (j / 3, (j % 3) * 16);
            for r in 0..T {
                let (mut x, mut y) = if t >= tiles48 || 2 * r >= rows {
                    (zero, zero)
                } else {
                    let src = stage.add((t * rows + 2 * r) * NR + lane);
                    let x = _mm512_castps_si512(_mm512_loadu_ps(src));
                    let y = if 2 * r + 1 < rows {
                        _mm512_castps_si512(_mm512_loadu_ps(src.add(NR)))
                    } else {
                        zero
                    };
                    (x, y)
                };
                for pl in 0..PLANES {
                    let (rx, ry) = (round(x), round(y));
                    let v = _mm512_or_si512(ry, _mm512_srli_epi32::<16>(rx));
                    _mm512_store_si512(d.add(pl * TILE + r * KG) as *mut __m512i, v);
                    (x, y) = (sub(x, rx), sub(y, ry));
                }
            }
        }
    }
}

/// The 32×32 f32 block `C = init + A·B` over `gn` K groups into `c`
/// (`[32][32]`, 64-byte aligned; `init` likewise, or zero): `a` holds the
/// weight tiles of a block pair (as [`AmxA`]), `b0`/`b1` those of two pixel
/// tiles (parts 0, 1, 2 per group, groups [`GROUP`] apart). Each group adds the six part products `aᵢ·bⱼ` with
/// `i + j ≤ 2`; the three it drops are below 2⁻²⁶ of the product.
///
/// # Safety
/// Tiles configured on this thread; every pointer covers `gn` groups.
unsafe fn tile_block(
    a: *const u16,
    (b0, b1): (*const u16, *const u16),
    gn: usize,
    init: Option<*const f32>,
    c: *mut f32,
) {
    // SAFETY: the caller upholds this function's `# Safety` contract,
    // which is what every pointer access and intrinsic below relies on.
    unsafe {
        let s = 64usize;
        // The accumulator tiles' places in a `[32][32]` block, rows 128 B apart.
        let quarters = |c: *const f32| [0, T, 2 * T * T, 2 * T * T + T].map(|o| c.wrapping_add(o));
        let row_bytes = 2 * T * 4;
        match init {
            Some(i) => {
                let [c0, c1, c2, c3] = quarters(i);
                asm!(
                    "tileloadd tmm0, [{c0} + {s}]",
                    "tileloadd tmm1, [{c1} + {s}]",
                    "tileloadd tmm2, [{c2} + {s}]",
                    "tileloadd tmm3, [{c3} + {s}]",
                    c0 = in(reg) c0,
                    c1 = in(reg) c1,
                    c2 = in(reg) c2,
                    c3 = in(reg) c3,
                    s = in(reg) row_bytes,
                    options(nostack, readonly)
                )
            }
            None => asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                options(nostack)
            ),
        }
        for g in 0..gn {
            let (o, oa) = (g * GROUP, g * 2 * GROUP);
            // Parts at +0, +1024, +2048 bytes; p, q (tmm4, 5) are the weight
            // tiles of the two channel blocks, x, y (tmm6, 7) the pixel tiles.
            // Products in the order (a0,b2), (a0,b0), (a0,b1), (a1,b1), (a1,b0),
            // (a2,b0): 14 tile loads for 24 products. Tile registers are not
            // renamed, so each reload is placed right after the last product
            // that reads the old tile, while the other two tiles keep the unit
            // busy (about 20% faster than loading at the step boundaries).
            asm!(
                "tileloadd tmm4, [{a0} + {s}]",
                "tileloadd tmm6, [{b0} + {s} + 2048]",
                "tileloadd tmm5, [{a1} + {s}]",
                "tileloadd tmm7, [{b1} + {s} + 2048]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tileloadd tmm6, [{b0} + {s}]",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "tileloadd tmm7, [{b1} + {s}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tileloadd tmm6, [{b0} + {s} + 1024]",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "tileloadd tmm7, [{b1} + {s} + 1024]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tileloadd tmm4, [{a0} + {s} + 1024]",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "tileloadd tmm5, [{a1} + {s} + 1024]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tileloadd tmm6, [{b0} + {s}]",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "tileloadd tmm7, [{b1} + {s}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tileloadd tmm4, [{a0} + {s} + 2048]",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "tileloadd tmm5, [{a1} + {s} + 2048]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a0 = in(reg) a.add(oa),
                a1 = in(reg) a.add(oa + GROUP),
                b0 = in(reg) b0.add(o),
                b1 = in(reg) b1.add(o),
                s = in(reg) s,
                options(nostack, readonly)
            );
        }
        let [c0, c1, c2, c3] = quarters(c);
        asm!(
            "tilestored [{c0} + {s}], tmm0",
            "tilestored [{c1} + {s}], tmm1",
            "tilestored [{c2} + {s}], tmm2",
            "tilestored [{c3} + {s}], tmm3",
            c0 = in(reg) c0,
            c1 = in(reg) c1,
            c2 = in(reg) c2,
            c3 = in(reg) c3,
            s = in(reg) row_bytes,
            options(nostack)
        );
    }
}

/// Epilogue pointers of one block: bias, residual (the output's layout), ReLU.
type BlockEpi = (Option<*const f32>, Option<*const f32>, bool);

/// Writes the `rows × cols` corner of the `[32][32]` block `c` to `out` (row
/// stride `ldc`) through the epilogue.
///
/// # Safety
/// AVX-512F; `out` (and the residual) cover `rows × cols` at stride `ldc`.
#[target_feature(enable = "avx512f")]
unsafe fn store_block(
    c: *const f32,
    out: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    (bias, res, relu): BlockEpi,
) {
    // SAFETY: the caller upholds this function's `# Safety` contract,
    // which is what every pointer access and intrinsic below relies on.
    unsafe {
        let masks = [0, 1].map(|j| low_lanes(cols.saturating_sub(16 * j)));
        let zero = _mm512_setzero_ps();
        for i in 0..rows {
            let o = out.add(i * ldc);
            for (j, &m) in masks.iter().enumerate() {
                if m == 0 {
                    continue;
                }
                let mut v = _mm512_load_ps(c.add(i * 2 * T + 16 * j));
                if let Some(b) = bias {
                    v = _mm512_add_ps(v, _mm512_set1_ps(*b.add(i)));
                }
                if let Some(r) = res {
                    v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(m, r.add(i * ldc + 16 * j)));
                }
                if relu {
                    v = _mm512_max_ps(v, zero);
                }
                _mm512_mask_storeu_ps(o.add(16 * j), m, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_close_and_exact_for_bf16_values() {
        let mut rng = crate::visibility::Rng::new(7);
        for _ in 0..10_000 {
            let x = (rng.next_f32() - 0.5) * 1e3;
            let p = split_bf16(x).map(|b| f32::from_bits((b as u32) << 16));
            // Each part holds the next 8+ bits exactly: the sum is x to
            // within 2^-26, and the first two parts to within 2^-17.
            assert!(
                (p[0] + p[1] + p[2] - x).abs() <= x.abs() * 2f32.powi(-24),
                "{x}"
            );
            assert!((p[0] + p[1] - x).abs() <= x.abs() * 2f32.powi(-17), "{x}");
        }
        // A value that is already a bf16 has no lower parts.
        assert_eq!(split_bf16(1.5), [0x3fc0, 0, 0]);
        assert_eq!(split_bf16(-0.0)[1..], [0, 0]);
    }
}
