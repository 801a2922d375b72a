//! The AVX-512 microkernel: an `MR × NR` tile of the output in 24 zmm
//! registers over `kc` steps of one broadcast-FMA per channel and vector,
//! with the im2col panel it reads packed per work item straight from the
//! input (strides, padding and zeros included).

use std::arch::x86_64::*;

use super::plan::{for_each_item, plan, segments, Part, Segments, NR};
use crate::kernels::epilogue::Epilogue;
use crate::kernels::geom::Geom;
use crate::kernels::options::MicroTuning;
use crate::kernels::ptr::SendPtr;
use crate::kernels::scratch::with_scratch;

/// Output channels per micro-panel (register rows of the tile).
pub(crate) const MR: usize = 8;
/// zmm vectors per tile row.
const NV: usize = NR / 16;

/// Weights packed for the microkernel: block `b` holds output channels
/// `b·MR .. b·MR+MR` (zero rows past `Co`) as `[K][MR]`.
#[derive(Debug, Clone)]
pub(crate) struct Weights {
    data: Vec<f32>,
    k: usize,
}

impl Weights {
    /// From `[Co, K]` row-major weights.
    pub(crate) fn new(w: &[f32], co: usize, k: usize) -> Self {
        let blocks = co.div_ceil(MR);
        let mut data = vec![0f32; blocks * k * MR];
        for c in 0..co {
            let (b, r) = (c / MR, c % MR);
            for (kk, &v) in w[c * k..(c + 1) * k].iter().enumerate() {
                data[b * k * MR + kk * MR + r] = v;
            }
        }
        Self { data, k }
    }

    /// The `[Co, K]` row-major weights back (the packing is a permutation
    /// plus zero rows: exact).
    pub(crate) fn unpack(&self, co: usize) -> Vec<f32> {
        let k = self.k;
        let mut w = vec![0f32; co * k];
        for (c, row) in w.chunks_exact_mut(k.max(1)).enumerate().take(co) {
            let (b, r) = (c / MR, c % MR);
            for (kk, v) in row.iter_mut().enumerate() {
                *v = self.data[b * k * MR + kk * MR + r];
            }
        }
        w
    }

    /// The weights of `[a | b]` (`[Co, K_a + K_b]`) from two packings with
    /// the same `Co`: each block's `[K][MR]` rows of `a`, then those of `b`.
    pub(crate) fn concat(a: &Self, b: &Self) -> Self {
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
        Self { data, k: a.k + b.k }
    }

    /// The `[kc][MR]` micro-panel of block `b` starting at row `k0`.
    fn panel(&self, b: usize, k0: usize) -> *const f32 {
        self.data[b * self.k * MR + k0 * MR..].as_ptr()
    }
}

/// `out = epi(Σᵢ convᵢ(xᵢ))` on the microkernel: see
/// [`super::conv_parts`].
///
/// # Safety
/// The CPU must have AVX-512F; as [`super::conv_parts`].
pub(crate) unsafe fn conv_parts(
    parts: &[Part],
    a: &Weights,
    tune: &MicroTuning,
    out: *mut f32,
    epi: Epilogue,
) {
    let Some(g) = parts.first().map(|p| p.g) else {
        return;
    };
    let n = g.ho * g.wo;
    if n == 0 || g.co == 0 {
        return;
    }
    let ks: Vec<usize> = parts.iter().map(|p| p.g.ci * p.g.kh * p.g.kw).collect();
    debug_assert_eq!(a.k, ks.iter().sum::<usize>());
    debug_assert!(parts
        .iter()
        .all(|p| p.x.len() >= p.g.ci * p.g.h * p.g.w
            && (p.g.co, p.g.ho, p.g.wo) == (g.co, g.ho, g.wo)));
    let threads = rayon::current_num_threads().max(1);
    let (tiles, blocks) = (n.div_ceil(NR), g.co.div_ceil(MR));
    let cap = tune.kc.max(1);
    let (n_bands, n_chunks) = plan(tiles, blocks, &ks, threads, (NR, MR, cap), tune.band_max);
    let dst = SendPtr(out);
    for_each_item(
        (tiles, blocks),
        (n_bands, n_chunks),
        threads,
        |(t0, t1), bs| {
            let (p0, p1) = (t0 * NR, (t1 * NR).min(n));
            // SAFETY: this item writes output rows of blocks `bs` at columns
            // p0..p1 only; items are disjoint.
            unsafe { run_item(parts, a, cap, dst.get(), epi, (p0, p1), bs) };
        },
    );
}

/// Output pixels `p0..p1` of output-channel blocks `b0..b1`.
///
/// # Safety
/// As [`conv_parts`]; the caller owns that part of `out`.
unsafe fn run_item(
    parts: &[Part],
    a: &Weights,
    kc_cap: usize,
    out: *mut f32,
    epi: Epilogue,
    (p0, p1): (usize, usize),
    (b0, b1): (usize, usize),
) {
    // SAFETY: the caller upholds this function's `# Safety` contract,
    // which is what every pointer access and intrinsic below relies on.
    unsafe {
        let g0 = parts[0].g;
        let n = g0.ho * g0.wo;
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
        let segs: Vec<Segments> = parts.iter().map(|p| segments(&p.g, (p0, p1))).collect();
        // 64-byte aligned micro-panels: 16 spare floats for the alignment.
        let len = tiles * kc_max * NR;
        with_scratch(1, len + 16, |buf| {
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
                    let (c, rows, cols) =
                        (out.add(c0 * n + pt), MR.min(g0.co - c0), NR.min(p1 - pt));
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
}

/// The low `n` lanes as a mask (all 16 for `n ≥ 16`).
#[inline(always)]
pub(crate) fn low_lanes(n: usize) -> __mmask16 {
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
pub(crate) unsafe fn pack_b(
    g: &Geom,
    x: &[f32],
    sgs: &Segments,
    n_pix: usize,
    (k0, k1): (usize, usize),
    dst: &mut [f32],
) {
    // SAFETY: the caller upholds this function's `# Safety` contract,
    // which is what every pointer access and intrinsic below relies on.
    unsafe {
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
                        _mm512_mask_i32gather_ps::<4>(
                            zero,
                            keep,
                            step,
                            base.wrapping_add(16 * j * s),
                        )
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
}

/// Prefetches the `span` ([`Segments`]) of channel plane `ch` of `x`, if
/// that channel exists.
#[inline(always)]
fn prefetch_plane(x: &[f32], plane: usize, (lo, hi): (i64, i64), ch: usize) {
    if ch < x.len() / plane.max(1) && lo <= hi {
        let (a, b) = (lo.max(0) as usize, (hi.max(0) as usize).min(plane - 1));
        if a <= b {
            crate::kernels::cpu::prefetch_l1(&x[ch * plane + a..=ch * plane + b]);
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
    // SAFETY: the caller upholds this function's `# Safety` contract,
    // which is what every pointer access and intrinsic below relies on.
    unsafe {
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
        let masks: [__mmask16; NV] =
            std::array::from_fn(|j| low_lanes(cols.saturating_sub(16 * j)));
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
}
