//! How the microkernels cut one image's GEMM into work items, and which
//! input elements each item's packed panel reads. No intrinsics here: the
//! AVX-512 and AMX kernels share it.

use std::sync::OnceLock;

use rayon::prelude::*;

use crate::kernels::geom::{valid_range, Geom};

/// Output pixels per micro-panel: three zmm vectors (the AVX-512 tile's
/// register columns; AMX reads the same panels).
pub(crate) const NR: usize = 3 * 16;

/// One input of a convolution on one image: its geometry and `[Ci, H, W]`
/// data. A convolution may have several (see [`conv_parts`]).
#[derive(Clone, Copy)]
pub(crate) struct Part<'a> {
    pub g: Geom,
    pub x: &'a [f32],
}

/// Runs `item(tile range, block range)` for every non-empty item of the cut
/// of `tiles × blocks` into `bands × chunks` (see [`plan`]), over rayon when
/// there is more than one item and thread.
pub(crate) fn for_each_item(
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
/// packed in blocks of at most `cap`, with bands of at most `band_max`
/// pixels.
///
/// Every chunk streams its weights once per band (`bands · Co · K`) and
/// every band is gathered once per chunk (`chunks · N · K`), so
/// the cut minimises `chunks · N + bands · Co / 4`, subject to: enough items
/// for the threads (a multiple of their number, at least two each), a band's
/// `kc × pixels` block of `B` within half of L2, and, when the output is
/// revisited per `kc` block, the item's output within half of L2.
pub(crate) fn plan(
    tiles: usize,
    blocks: usize,
    ks: &[usize],
    threads: usize,
    (nr, mr, cap): (usize, usize, usize),
    band_max: usize,
) -> (usize, usize) {
    let half_l2 = l2_bytes() / 2;
    let kc = ks
        .iter()
        .map(|&k| k.div_ceil(k.div_ceil(cap).max(1)))
        .max()
        .unwrap_or(0);
    let revisit = ks.iter().map(|&k| k.div_ceil(cap)).sum::<usize>() > 1;
    let band_max = (band_max / nr).max(1);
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
pub(crate) fn split(len: usize, parts: usize, i: usize) -> (usize, usize) {
    (len * i / parts, len * (i + 1) / parts)
}

/// A run of output pixels of one output row inside one micro-panel: lanes
/// `lane..lane+len` of tile `tile`.
#[derive(Clone, Copy)]
pub(crate) struct Seg {
    pub(crate) tile: u32,
    pub(crate) lane: u32,
    pub(crate) len: u32,
}

/// Where one segment reads for one kernel tap: lane `i` of the run reads
/// element `off + i·stride` of the channel plane if bit `i` of `keep` is
/// set, and is zero (padding) otherwise.
#[derive(Clone, Copy, Default)]
pub(crate) struct Src {
    pub(crate) keep: u64,
    pub(crate) off: i64,
}

/// The runs of output pixels `p0..p1` and, per kernel tap and run (laid out
/// `[tap][run]`), where they read. Computed once per work item, so the
/// packing loop does no index arithmetic or bounds logic per element.
pub(crate) fn segments(g: &Geom, (p0, p1): (usize, usize)) -> Segments {
    let pointwise = g.kh == 1 && g.kw == 1 && g.pad == 0 && g.stride == 1;
    let taps = g.kh * g.kw;
    let cols: Vec<(usize, usize)> = (0..g.kw)
        .map(|kx| valid_range(g.wo, g.w, kx, g.pad, g.stride))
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
pub(crate) struct Segments {
    pub(crate) segs: Vec<Seg>,
    pub(crate) srcs: Vec<Src>,
    pub(crate) span: (i64, i64),
}
