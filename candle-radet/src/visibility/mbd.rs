//! The fast raster-scan minimum barrier distance (MBD) solver of the official
//! code (`bbox2distance_ext.cpp::FastMBD`), bit for bit, and its "center" mode.
//!
//! The barrier of a path is, over the three channels, the largest
//! `max − min` intensity seen along it; each pixel keeps the colour bounds of
//! its best path so far and relaxes them from two already-visited neighbours
//! per pass. The official solver adds `α²/size · |p − seed|²` to the squared
//! barrier, which is why every pixel also remembers the seed its path starts
//! from. All arithmetic follows the C++ exactly (f64 costs, α² in f32, integer
//! size rule, strict `<`, in-place updates), so the f64 maps are identical.
//!
//! Three kernels, chosen at run time ([`MbdKernel`]): an AVX-512 skewed
//! wavefront that relaxes 16 rows at once (structure-of-arrays planes, see
//! `wave`), the same wavefront on AVX2 + FMA (8 rows, 4 f64 lanes a vector,
//! see `wave2`), and scalar passes (one 16-byte cell per pixel, four rows
//! interleaved) for other CPUs. All give the official maps bit for bit.

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::imgops;

/// Settings of the official solver (`MBD_box2distance` defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct MbdConfig {
    /// Weight of the Euclidean term (a C `float`: α² is rounded to f32).
    pub alpha: f32,
    /// Number of raster passes, alternating forward and backward.
    pub niter: usize,
    /// Crops of at least `base_size²` pixels scale the distance term down.
    pub base_size: usize,
    /// Spacing of the boundary seeds.
    pub interval: usize,
    /// Short side the crop is resized to in "center" mode.
    pub center_size: usize,
}

impl Default for MbdConfig {
    fn default() -> Self {
        Self {
            alpha: 0.1,
            niter: 4,
            base_size: 300,
            interval: 3,
            center_size: 150,
        }
    }
}

/// How a crop's map is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MbdMode {
    /// Resize to short side 150, 9x9 Gaussian blur, solve, resize back (training's mode).
    #[default]
    Center,
    /// The solver on the crop as it is.
    Raw,
}

impl std::str::FromStr for MbdMode {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "center" => Ok(Self::Center),
            "raw" => Ok(Self::Raw),
            _ => Err(Error::InvalidArgument(format!(
                "unknown MBD mode {s:?} (expected center or raw)"
            ))),
        }
    }
}

/// Which implementation of the raster passes a workspace runs. All give
/// the same f64 maps bit for bit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MbdKernel {
    /// The AVX-512 wavefront when the CPU has AVX-512F/BW (detected at run
    /// time), else the AVX2 one when it has AVX2 and FMA, provided the crop
    /// is not extremely thin; else the scalar passes.
    #[default]
    Auto,
    /// The scalar passes: one pixel at a time, four rows interleaved.
    Scalar,
    /// The AVX-512 wavefront (16 rows at once); solving fails where the CPU
    /// lacks AVX-512F/BW or a side is 2^26 or more.
    Avx512,
    /// The AVX2 + FMA wavefront (8 rows at once); solving fails where the
    /// CPU lacks AVX2/FMA or a side is 2^26 or more.
    Avx2,
}

impl MbdKernel {
    /// Whether this kernel can run on this CPU.
    ///
    /// ```
    /// use candle_radet::visibility::mbd::MbdKernel;
    /// assert!(MbdKernel::Scalar.is_available() && MbdKernel::Auto.is_available());
    /// ```
    pub fn is_available(self) -> bool {
        match self {
            Self::Auto | Self::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => wave::available(),
            #[cfg(not(target_arch = "x86_64"))]
            Self::Avx512 => false,
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => wave2::available(),
            #[cfg(not(target_arch = "x86_64"))]
            Self::Avx2 => false,
        }
    }

    /// The kernel [`Auto`](Self::Auto) picks on this CPU for a crop of
    /// ordinary shape (a vector kernel if there is one, else scalar).
    ///
    /// ```
    /// use candle_radet::visibility::mbd::MbdKernel;
    /// assert_ne!(MbdKernel::detect(), MbdKernel::Auto);
    /// ```
    pub fn detect() -> Self {
        if Self::Avx512.is_available() {
            Self::Avx512
        } else if Self::Avx2.is_available() {
            Self::Avx2
        } else {
            Self::Scalar
        }
    }
}

impl std::str::FromStr for MbdKernel {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "scalar" => Ok(Self::Scalar),
            "avx512" | "avx-512" => Ok(Self::Avx512),
            "avx2" => Ok(Self::Avx2),
            _ => Err(Error::InvalidArgument(format!(
                "unknown MBD kernel {s:?} (expected auto, scalar, avx512 or avx2)"
            ))),
        }
    }
}

/// The boundary seeds in label order, as `(y, x)`: top row then bottom row at
/// x = 0, interval, 2·interval, … (plus w−1 if missing), then the left and right
/// columns at y = 1, 1 + interval, … < h−1.
///
/// ```
/// let s = candle_radet::visibility::mbd::seeds(4, 5, 3);
/// assert_eq!(s, vec![(0, 0), (0, 3), (0, 4), (3, 0), (3, 3), (3, 4), (1, 0), (1, 4)]);
/// ```
pub fn seeds(h: usize, w: usize, interval: usize) -> Vec<(usize, usize)> {
    if h == 0 || w == 0 {
        return Vec::new();
    }
    let interval = interval.max(1);
    let mut xs: Vec<usize> = (0..w).step_by(interval).collect();
    if *xs.last().unwrap() != w - 1 {
        xs.push(w - 1);
    }
    let ys: Vec<usize> = (1..h.saturating_sub(1)).step_by(interval).collect();
    let mut out = Vec::with_capacity(2 * xs.len() + 2 * ys.len());
    out.extend(xs.iter().map(|&x| (0, x)));
    out.extend(xs.iter().map(|&x| (h - 1, x)));
    out.extend(ys.iter().map(|&y| (y, 0)));
    out.extend(ys.iter().map(|&y| (y, w - 1)));
    out
}

/// The factor of the squared Euclidean term: α²/size with α² in f32 and
/// size = 400 below `base²` pixels, else 400·⌊h·w / base²⌋.
pub fn distance_factor(h: usize, w: usize, cfg: &MbdConfig) -> f64 {
    let base2 = cfg.base_size * cfg.base_size;
    let size = if h * w < base2 {
        400.0
    } else {
        400.0 * ((h * w / base2.max(1)) as f64)
    };
    let a2: f32 = cfg.alpha * cfg.alpha;
    a2 as f64 / size
}

/// Per-pixel solver state, 16 bytes: the distance and, packed in one word,
/// the path's colour bounds and seed label: bytes 0-2 the upper bounds,
/// bytes 3-5 the lower bounds stored as `255 − lo` (so that both bounds
/// update with one unsigned byte max), bytes 6-7 the label.
#[derive(Clone, Copy)]
#[repr(C, align(16))]
struct Cell {
    d: f64,
    aux: u64,
}

/// Most seeds the 16-bit label holds: label `n_seeds` marks a pixel no
/// path has reached yet.
const MAX_SEEDS: usize = 0xFFFF;

/// `[p0, p1, p2, 255−p0, 255−p1, 255−p2, 0, 0]`: a pixel in the layout of
/// [`Cell::aux`], so that `max_bytes(aux, pix)` is the relaxed bounds.
#[inline(always)]
fn pack_pixel(p: &[u8]) -> u64 {
    let hi = p[0] as u64 | (p[1] as u64) << 8 | (p[2] as u64) << 16;
    hi | ((hi ^ 0xFF_FFFF) << 24)
}

/// Per-byte unsigned max of two words.
#[inline(always)]
fn max_bytes(a: u64, b: u64) -> u64 {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE2 is part of the x86_64 baseline.
    unsafe {
        use std::arch::x86_64::*;
        let r = _mm_max_epu8(_mm_cvtsi64_si128(a as i64), _mm_cvtsi64_si128(b as i64));
        _mm_cvtsi128_si64(r) as u64
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let (a, b) = (a.to_le_bytes(), b.to_le_bytes());
        u64::from_le_bytes(std::array::from_fn(|i| a[i].max(b[i])))
    }
}

/// Reusable buffers of the solver: keep one per thread to avoid fresh pages
/// on every crop.
#[derive(Default)]
pub struct MbdWorkspace {
    kernel: MbdKernel,
    #[cfg(target_arch = "x86_64")]
    bands: wave::Bands,
    #[cfg(target_arch = "x86_64")]
    bands2: wave2::Bands,
    cells: Vec<Cell>,
    pix: Vec<u64>,
    seeds: Vec<[i32; 2]>,
    b2: Option<Box<[f64; 256]>>,
}

/// Everything a pass reads besides the cells.
struct Ctx<'a> {
    pix: &'a [u64],
    seeds: &'a [[i32; 2]],
    b2: &'a [f64; 256],
    factor: f64,
    w: usize,
    /// The "unlabelled" label (= number of seeds).
    none: usize,
}

impl MbdWorkspace {
    /// An empty workspace; buffers grow on first use.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty workspace that runs the given kernel (tests and benchmarks
    /// compare them; [`MbdKernel::Auto`] is the right choice otherwise).
    pub fn with_kernel(kernel: MbdKernel) -> Self {
        Self {
            kernel,
            ..Self::default()
        }
    }

    /// The kernel this workspace was created with.
    pub fn kernel(&self) -> MbdKernel {
        self.kernel
    }

    /// The raw solver on an `h`x`w`x3 u8 crop (row-major, interleaved
    /// channels); returns the f64 distance map, row-major.
    ///
    /// ```
    /// use candle_radet::visibility::mbd::{MbdConfig, MbdWorkspace};
    /// let crop = vec![200u8; 6 * 7 * 3];
    /// let map = MbdWorkspace::new().solve(&crop, 6, 7, &MbdConfig::default()).unwrap();
    /// assert_eq!(map.len(), 42);
    /// assert_eq!(map[0], 0.0); // a seed
    /// ```
    pub fn solve(&mut self, img: &[u8], h: usize, w: usize, cfg: &MbdConfig) -> Result<Vec<f64>> {
        let mut out = vec![0.0; h * w];
        self.solve_into(img, h, w, cfg, &mut out)?;
        Ok(out)
    }

    /// [`solve`](Self::solve) writing into `out` (length h·w).
    pub fn solve_into(
        &mut self,
        img: &[u8],
        h: usize,
        w: usize,
        cfg: &MbdConfig,
        out: &mut [f64],
    ) -> Result<()> {
        check_crop("MBD crop", img, h, w, 3)?;
        if out.len() != h * w {
            return Err(Error::BufferSize {
                what: "MBD output",
                len: out.len(),
                h,
                w,
                channels: 1,
                expected: h * w,
            });
        }
        if h > i32::MAX as usize || w > i32::MAX as usize {
            return Err(Error::InvalidArgument(format!(
                "MBD crop {h}x{w} is too large"
            )));
        }
        let seeds = seeds(h, w, cfg.interval);
        match self.vector_kernel(h, w)? {
            #[cfg(target_arch = "x86_64")]
            Some(MbdKernel::Avx512) => {
                wave::solve(&mut self.bands, img, h, w, &seeds, cfg, out);
                return Ok(());
            }
            #[cfg(target_arch = "x86_64")]
            Some(MbdKernel::Avx2) => {
                wave2::solve(&mut self.bands2, img, h, w, &seeds, cfg, out);
                return Ok(());
            }
            _ => {}
        }
        if seeds.len() > MAX_SEEDS {
            out.copy_from_slice(&solve_plain(img, h, w, cfg));
            return Ok(());
        }
        let b2 = self.b2.get_or_insert_with(|| {
            let mut t = Box::new([0.0f64; 256]);
            for (m, v) in t.iter_mut().enumerate() {
                // Exactly the C++: (m / 255.) then squared.
                let b = m as f64 / 255.0;
                *v = b * b;
            }
            t
        });
        let n = h * w;
        let none = seeds.len();
        self.pix.clear();
        self.pix.extend(img.chunks_exact(3).map(pack_pixel));
        self.cells.clear();
        self.cells.extend(self.pix.iter().map(|&p| Cell {
            d: 255.0,
            aux: p | (none as u64) << 48,
        }));
        self.seeds.clear();
        // Labels index this table; the extra last entry serves unlabelled
        // neighbours, whose (finite, unused) cost is masked out.
        self.seeds
            .extend(seeds.iter().map(|&(y, x)| [y as i32, x as i32]));
        self.seeds.push([0, 0]);
        for (i, &(y, x)) in seeds.iter().enumerate() {
            let c = &mut self.cells[y * w + x];
            c.d = 0.0;
            c.aux = self.pix[y * w + x] | (i as u64) << 48;
        }
        let ctx = Ctx {
            pix: &self.pix,
            seeds: &self.seeds,
            b2,
            factor: distance_factor(h, w, cfg),
            w,
            none,
        };
        let cells = &mut self.cells[..n];
        // Until every pixel is labelled a neighbour may have no path yet;
        // afterwards the check is dead weight and is compiled out.
        let mut all_labelled = false;
        for i in 0..cfg.niter {
            let forward = i % 2 == 0;
            match (forward, all_labelled) {
                (true, false) => pass_forward::<true>(cells, &ctx, h),
                (true, true) => pass_forward::<false>(cells, &ctx, h),
                (false, false) => pass_backward::<true>(cells, &ctx, h),
                (false, true) => pass_backward::<false>(cells, &ctx, h),
            }
            if !all_labelled {
                all_labelled = cells.iter().all(|c| (c.aux >> 48) as usize != none);
            }
        }
        for (o, c) in out.iter_mut().zip(cells.iter()) {
            *o = c.d;
        }
        Ok(())
    }
}

impl MbdWorkspace {
    /// The vector kernel this crop runs on (`None`: the scalar passes).
    fn vector_kernel(&self, h: usize, w: usize) -> Result<Option<MbdKernel>> {
        #[cfg(target_arch = "x86_64")]
        let (fits, compact512, compact2) = (
            h < wave::MAX_SIDE && w < wave::MAX_SIDE,
            // Very thin crops (1 x 10^5, 10^5 x 1) would be mostly padding.
            wave::padded_cells(h, w) <= 8 * h * w + 65536,
            wave2::padded_cells(h, w) <= 8 * h * w + 65536,
        );
        #[cfg(not(target_arch = "x86_64"))]
        let (fits, compact512, compact2) = (false, false, false);
        let check = |k: MbdKernel, what: &str| {
            if !k.is_available() {
                Err(Error::InvalidArgument(format!(
                    "MBD kernel {k:?}: this CPU lacks {what}"
                )))
            } else if !fits {
                Err(Error::InvalidArgument(format!(
                    "MBD kernel {k:?}: crop {h}x{w} has a side of 2^26 or more"
                )))
            } else {
                Ok(Some(k))
            }
        };
        match self.kernel {
            MbdKernel::Scalar => Ok(None),
            MbdKernel::Auto => Ok(match MbdKernel::detect() {
                MbdKernel::Avx512 if fits && compact512 => Some(MbdKernel::Avx512),
                MbdKernel::Avx2 if fits && compact2 => Some(MbdKernel::Avx2),
                _ => None,
            }),
            MbdKernel::Avx512 => check(MbdKernel::Avx512, "AVX-512F/BW"),
            MbdKernel::Avx2 => check(MbdKernel::Avx2, "AVX2/FMA"),
        }
    }
}

fn check_crop(what: &'static str, img: &[u8], h: usize, w: usize, channels: usize) -> Result<()> {
    if h == 0 || w == 0 {
        return Err(Error::EmptyCrop { what, h, w });
    }
    let expected = h
        .checked_mul(w)
        .and_then(|v| v.checked_mul(channels))
        .ok_or_else(|| Error::InvalidArgument(format!("{what}: {h}x{w} overflows")))?;
    if img.len() != expected {
        return Err(Error::BufferSize {
            what,
            len: img.len(),
            h,
            w,
            channels,
            expected,
        });
    }
    Ok(())
}

/// Relax pixel `p` at `(x, y)` from its neighbour `q`, branch-free: the
/// official `if cost < D_p { D_p = cost; label, U, L = … }`.
///
/// # Safety
/// `p` and `q` must be in bounds of `cells` (and `ctx.pix`).
#[inline(always)]
unsafe fn relax<const CHECK: bool>(
    cells: *mut Cell,
    ctx: &Ctx,
    p: usize,
    q: usize,
    x: i32,
    y: i32,
) {
    // SAFETY: callers pass indices and pointers inside the workspace's
    // planes and run this only where its target features were detected.
    unsafe {
        let n = *cells.add(q);
        let v = max_bytes(n.aux, *ctx.pix.get_unchecked(p));
        let hi = v & 0xFF_FFFF;
        let lo = !(v >> 24) & 0xFF_FFFF;
        // hi ≥ lo in every byte, so one subtraction gives the three ranges.
        let r = hi - lo;
        let m = (r & 0xFF).max((r >> 8) & 0xFF).max(r >> 16) as u8;
        let lab = (v >> 48) as usize;
        // lab ≤ none < seeds.len() by construction.
        let s = *ctx.seeds.get_unchecked(lab);
        let dy = (s[0] - y) as i64;
        let dx = (s[1] - x) as i64;
        let cost = ctx.b2[m as usize] + ctx.factor * ((dy * dy + dx * dx) as f64);
        let cur = &mut *cells.add(p);
        select(cur, cost, v, !CHECK || lab != ctx.none);
    }
}

/// `if labelled && cost < cur.d { cur = (cost, aux) }` without a branch: it
/// would be mispredicted about half the time. On x86_64 the mask lives in
/// SSE registers, where the compiler does not turn it back into a jump.
#[inline(always)]
fn select(cur: &mut Cell, cost: f64, aux: u64, labelled: bool) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE2 is part of the x86_64 baseline.
    unsafe {
        use std::arch::x86_64::*;
        let c = _mm_set_sd(cost);
        let d = _mm_set_sd(cur.d);
        let lab = _mm_castsi128_pd(_mm_cvtsi64_si128(-(labelled as i64)));
        let m = _mm_and_pd(_mm_cmplt_sd(c, d), lab);
        let nd = _mm_or_pd(_mm_and_pd(m, c), _mm_andnot_pd(m, d));
        let va = _mm_castsi128_pd(_mm_cvtsi64_si128(aux as i64));
        let oa = _mm_castsi128_pd(_mm_cvtsi64_si128(cur.aux as i64));
        let na = _mm_or_pd(_mm_and_pd(m, va), _mm_andnot_pd(m, oa));
        cur.d = _mm_cvtsd_f64(nd);
        cur.aux = _mm_cvtsi128_si64(_mm_castpd_si128(na)) as u64;
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let keep = ((labelled && cost < cur.d) as u64).wrapping_sub(1);
        cur.d = f64::from_bits((cost.to_bits() & !keep) | (cur.d.to_bits() & keep));
        cur.aux = (aux & !keep) | (cur.aux & keep);
    }
}

/// Rows processed together in a wavefront: pixel (x, y) needs only
/// (x, y−1) and (x−1, y) of the same pass, so row y can trail row y−1 by
/// one pixel and the rows' dependency chains overlap in the CPU.
const LANES: usize = 4;

/// Top-left to bottom-right; neighbours above, then left.
fn pass_forward<const CHECK: bool>(cells: &mut [Cell], ctx: &Ctx, h: usize) {
    let w = ctx.w;
    debug_assert!(cells.len() == h * w && ctx.pix.len() == h * w);
    let c = cells.as_mut_ptr();
    // One pixel of the forward pass. SAFETY: callers pass x < w, y < h.
    let step = |x: usize, y: usize| unsafe {
        let p = y * w + x;
        if y > 0 {
            relax::<CHECK>(c, ctx, p, p - w, x as i32, y as i32);
        }
        if x > 0 {
            relax::<CHECK>(c, ctx, p, p - 1, x as i32, y as i32);
        }
    };
    // Inside a block every pixel but column 0 has both neighbours.
    let inner = |x: usize, y: usize| unsafe {
        let p = y * w + x;
        relax::<CHECK>(c, ctx, p, p - w, x as i32, y as i32);
        relax::<CHECK>(c, ctx, p, p - 1, x as i32, y as i32);
    };
    // Row 0 first (no row above), then blocks of LANES rows.
    (0..w).for_each(|x| step(x, 0));
    let mut y0 = 1;
    while y0 + LANES <= h {
        wavefront::<LANES>(w, |r, x| step(x, y0 + r), |r, x| inner(x, y0 + r));
        y0 += LANES;
    }
    for y in y0..h {
        (0..w).for_each(|x| step(x, y));
    }
}

/// Bottom-right to top-left; neighbours below, then right.
fn pass_backward<const CHECK: bool>(cells: &mut [Cell], ctx: &Ctx, h: usize) {
    let w = ctx.w;
    debug_assert!(cells.len() == h * w && ctx.pix.len() == h * w);
    let c = cells.as_mut_ptr();
    // SAFETY: callers pass x < w, y < h.
    let step = |x: usize, y: usize| unsafe {
        let p = y * w + x;
        if y + 1 < h {
            relax::<CHECK>(c, ctx, p, p + w, x as i32, y as i32);
        }
        if x + 1 < w {
            relax::<CHECK>(c, ctx, p, p + 1, x as i32, y as i32);
        }
    };
    let inner = |x: usize, y: usize| unsafe {
        let p = y * w + x;
        relax::<CHECK>(c, ctx, p, p + w, x as i32, y as i32);
        relax::<CHECK>(c, ctx, p, p + 1, x as i32, y as i32);
    };
    (0..w).rev().for_each(|x| step(x, h - 1));
    let mut rows_left = h - 1; // rows 0..rows_left still to do, bottom up
    while rows_left >= LANES {
        let top = rows_left - 1;
        wavefront::<LANES>(
            w,
            |r, x| step(w - 1 - x, top - r),
            |r, x| inner(w - 1 - x, top - r),
        );
        rows_left -= LANES;
    }
    for y in (0..rows_left).rev() {
        (0..w).rev().for_each(|x| step(x, y));
    }
}

/// Visit the `L`x`w` block as a skewed wavefront: at time t, lane r does
/// column t − r. Every (x, r) comes after (x, r−1) and (x−1, r). `edge`
/// handles the ramps and column 0, `inner` the steady state (column ≥ 1 in
/// every lane, so it needs no bounds checks).
#[inline(always)]
fn wavefront<const L: usize>(
    w: usize,
    mut edge: impl FnMut(usize, usize),
    mut inner: impl FnMut(usize, usize),
) {
    for t in 0..w + L - 1 {
        if t >= L && t < w {
            for r in 0..L {
                inner(r, t - r);
            }
        } else {
            for r in 0..L {
                if t >= r && t - r < w {
                    edge(r, t - r);
                }
            }
        }
    }
}

/// The raster passes as a skewed wavefront in AVX-512, 8 f64 lanes per
/// vector and `G` vectors per band of `R = 8·G` rows.
///
/// Pixel (x, y) of a pass needs only its own state from the previous pass
/// and the final states of (x, y∓1) and (x∓1, y) in this pass (up then left
/// forward, down then right backward). Storing row `r` of a band shifted
/// right by `r` ("slot" k = x + r) puts one anti-diagonal in each slot: at
/// slot k every row's up neighbour and left neighbour lie in slot k−1, so
/// all R rows relax at once and the per-pixel order of the official loop
/// (strict `<`, up before left, in place) is kept exactly. The vector of
/// `G` vectors per band are independent chains, which hides latency.
///
/// Labels are not needed: only the seed's coordinates enter the cost, so
/// each cell keeps them (as f64, exact below 2^26) and "labelled" is
/// `d < 255` (a cell gets a label exactly when its distance drops below the
/// initial 255). Cells outside the crop (the skew's triangles, rows past h,
/// one band above and below) hold d = NaN: never updated (`cost < NaN` is
/// false) and never relaxed from (`NaN < 255` is false), so there are no
/// edge cases in the loops.
#[cfg(target_arch = "x86_64")]
mod wave {
    use std::arch::x86_64::*;

    /// Vectors per band.
    const G: usize = 2;
    /// Rows per band.
    const R: usize = 8 * G;
    /// Largest side the f64 distance term is exact for (|dx|² + |dy|² < 2^53).
    pub(super) const MAX_SIDE: usize = 1 << 26;

    /// Cells (crop and padding) the planes hold for an `h`x`w` crop.
    pub(super) fn padded_cells(h: usize, w: usize) -> usize {
        let g = Geo::new(h, w);
        (g.nb + 2) * g.slots * R
    }

    #[derive(Clone, Copy)]
    #[repr(C, align(64))]
    pub(super) struct F8([f64; 8]);
    #[derive(Clone, Copy)]
    #[repr(C, align(64))]
    pub(super) struct U8([u64; 8]);

    /// The cells in skewed band layout, one plane per field.
    #[derive(Default)]
    pub(super) struct Bands {
        d: Vec<F8>,
        sy: Vec<F8>,
        sx: Vec<F8>,
        aux: Vec<U8>,
        pix: Vec<U8>,
    }

    pub(super) fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
    }

    /// Band `b` (0 and nb+1 are the padding bands), slot `s`: vector index
    /// of the first of its `G` vectors.
    #[derive(Clone, Copy)]
    struct Geo {
        w: usize,
        nb: usize,
        slots: usize,
    }

    impl Geo {
        fn new(h: usize, w: usize) -> Self {
            // Slots k ∈ [−(R−1), w + 2R − 3]: the passes run k ∈ [0, w+R−2]
            // and read one slot before/after and the neighbouring band's
            // slot k ± (R−1).
            Self {
                w,
                nb: h.div_ceil(R),
                slots: w + 3 * R - 3,
            }
        }
        fn vec(&self, band: usize, slot: usize) -> usize {
            (band * self.slots + slot) * G
        }
        /// Slot of column x in row r (x may be "negative" via wrapping).
        fn slot(x: usize, r: usize) -> usize {
            x + r + R - 1
        }
    }

    /// A vector type of 8 lanes.
    trait Lanes: Sized {
        type T;
    }
    impl Lanes for F8 {
        type T = f64;
    }
    impl Lanes for U8 {
        type T = u64;
    }

    /// A plane as flat lanes.
    fn lanes<V: Lanes>(v: &mut [V]) -> &mut [V::T] {
        // SAFETY: F8 and U8 are repr(C) [T; 8] with T = V::T.
        unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr().cast(), v.len() * 8) }
    }

    /// Solve an `h`x`w`x3 crop, writing the f64 map. Callers check
    /// `h, w < MAX_SIDE` and `available()`.
    pub(super) fn solve(
        b: &mut Bands,
        img: &[u8],
        h: usize,
        w: usize,
        seeds: &[(usize, usize)],
        cfg: &super::MbdConfig,
        out: &mut [f64],
    ) {
        let factor = super::distance_factor(h, w, cfg);
        debug_assert!(available() && h < MAX_SIDE && w < MAX_SIDE);
        let geo = Geo::new(h, w);
        let nv = (geo.nb + 2) * geo.slots * G;
        // Only d must be reset: padding is NaN, crop pixels 255, seeds 0.
        // Stale seed coordinates and bounds elsewhere are never read
        // (unlabelled or padding) or are overwritten below.
        fn grow<V: Copy>(v: &mut Vec<V>, n: usize, z: V) {
            if v.len() != n {
                v.clear();
                v.resize(n, z);
            }
        }
        grow(&mut b.d, nv, F8([0.0; 8]));
        grow(&mut b.sy, nv, F8([0.0; 8]));
        grow(&mut b.sx, nv, F8([0.0; 8]));
        grow(&mut b.aux, nv, U8([0; 8]));
        grow(&mut b.pix, nv, U8([0; 8]));
        let d: &mut [f64] = lanes(&mut b.d);
        d.fill(f64::NAN);
        {
            let pix: &mut [u64] = lanes(&mut b.pix);
            let aux: &mut [u64] = lanes(&mut b.aux);
            for (y, row) in img.chunks_exact(w * 3).enumerate() {
                let r = y % R;
                // Lane of (x, y) = e0 + x·R.
                let e0 = geo.vec(y / R + 1, Geo::slot(0, r)) * 8 + r;
                for (x, px) in row.chunks_exact(3).enumerate() {
                    let e = e0 + x * R;
                    let v = super::pack_pixel(px);
                    d[e] = 255.0;
                    pix[e] = v;
                    aux[e] = v;
                }
            }
        }
        let sy: &mut [f64] = lanes(&mut b.sy);
        let sx: &mut [f64] = lanes(&mut b.sx);
        for &(y, x) in seeds {
            let e = geo.vec(y / R + 1, Geo::slot(x, y % R)) * 8 + y % R;
            d[e] = 0.0;
            sy[e] = y as f64;
            sx[e] = x as f64;
        }
        for i in 0..cfg.niter {
            // SAFETY: available() was checked by the caller; every index the
            // passes touch lies inside the planes (see Geo::new).
            unsafe {
                if i % 2 == 0 {
                    for band in 1..=geo.nb {
                        forward(b, &geo, band, factor);
                    }
                } else {
                    for band in (1..=geo.nb).rev() {
                        backward(b, &geo, band, factor);
                    }
                }
            }
        }
        let d: &mut [f64] = lanes(&mut b.d);
        for (y, row) in out.chunks_exact_mut(w).enumerate() {
            let r = y % R;
            let e0 = geo.vec(y / R + 1, Geo::slot(0, r)) * 8 + r;
            for (x, o) in row.iter_mut().enumerate() {
                *o = d[e0 + x * R];
            }
        }
    }

    /// One vector of cells.
    #[derive(Clone, Copy)]
    struct St {
        d: __m512d,
        sy: __m512d,
        sx: __m512d,
        aux: __m512i,
    }

    struct Planes {
        d: *mut f64,
        sy: *mut f64,
        sx: *mut f64,
        aux: *mut i64,
        pix: *const i64,
    }

    impl Planes {
        fn of(b: &mut Bands) -> Self {
            Self {
                d: b.d.as_mut_ptr().cast(),
                sy: b.sy.as_mut_ptr().cast(),
                sx: b.sx.as_mut_ptr().cast(),
                aux: b.aux.as_mut_ptr().cast(),
                pix: b.pix.as_ptr().cast(),
            }
        }
    }

    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn load(p: &Planes, v: usize) -> St {
        // SAFETY: callers pass indices and pointers inside the workspace's
        // planes and run this only where its target features were detected.
        unsafe {
            St {
                d: _mm512_load_pd(p.d.add(v * 8)),
                sy: _mm512_load_pd(p.sy.add(v * 8)),
                sx: _mm512_load_pd(p.sx.add(v * 8)),
                aux: _mm512_load_si512(p.aux.add(v * 8).cast()),
            }
        }
    }

    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn store(p: &Planes, v: usize, c: &St, changed: __mmask8) {
        // SAFETY: callers pass indices and pointers inside the workspace's
        // planes and run this only where its target features were detected.
        unsafe {
            // Only changed lanes: after the first pass most vectors do not
            // change, and their cache lines then stay clean (no write-back).
            _mm512_mask_store_pd(p.d.add(v * 8), changed, c.d);
            _mm512_mask_store_pd(p.sy.add(v * 8), changed, c.sy);
            _mm512_mask_store_pd(p.sx.add(v * 8), changed, c.sx);
            _mm512_mask_store_epi64(p.aux.add(v * 8).cast(), changed, c.aux);
        }
    }

    /// Lanes `[b[I], …, b[7], a[0], …, a[I−1]]`: `a` shifted up by 8−I lanes
    /// with the top lanes of `b` entering below.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn align<const I: i32>(a: &St, b: &St) -> St {
        let f = |x: __m512d, y: __m512d| {
            _mm512_castsi512_pd(_mm512_alignr_epi64::<I>(
                _mm512_castpd_si512(x),
                _mm512_castpd_si512(y),
            ))
        };
        St {
            d: f(a.d, b.d),
            sy: f(a.sy, b.sy),
            sx: f(a.sx, b.sx),
            aux: _mm512_alignr_epi64::<I>(a.aux, b.aux),
        }
    }

    /// The official relaxation of the cells `c` from their neighbours `n`,
    /// lane by lane: cost = (max_c(hi − lo)/255)² + f·|p − seed(n)|² in f64;
    /// if n is labelled and cost < d, take it. Returns the lanes that took it.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn relax(
        c: &mut St,
        n: &St,
        pix: __m512i,
        x: __m512d,
        y: __m512d,
        f: __m512d,
    ) -> __mmask8 {
        // Bytes 0-2 hi, 3-5 255−lo: one unsigned max updates both bounds.
        let v = _mm512_max_epu8(n.aux, pix);
        let lo = _mm512_xor_si512(_mm512_srli_epi64::<24>(v), _mm512_set1_epi64(0xFF_FFFF));
        let r = _mm512_sub_epi8(v, lo); // bytes 0-2: hi − lo ≥ 0
        let t = _mm512_max_epu8(r, _mm512_srli_epi64::<8>(r));
        let t = _mm512_max_epu8(t, _mm512_srli_epi64::<16>(r));
        // (t & 0xFF) | bits(2^52), minus 2^52: the byte as an exact f64.
        let mb = _mm512_ternarylogic_epi64::<0xEA>(
            t,
            _mm512_set1_epi64(0xFF),
            _mm512_set1_epi64(0x4330_0000_0000_0000),
        );
        let m = _mm512_sub_pd(
            _mm512_castsi512_pd(mb),
            _mm512_set1_pd(4_503_599_627_370_496.0),
        );
        // m / 255 correctly rounded without a division (see
        // `reciprocal_division_is_exact`): q0 ≈ m/255, then one Newton
        // step on the exact residual m − 255·q0.
        let inv = _mm512_set1_pd(1.0 / 255.0);
        let q0 = _mm512_mul_pd(m, inv);
        let res = _mm512_fnmadd_pd(q0, _mm512_set1_pd(255.0), m);
        let b = _mm512_fmadd_pd(res, inv, q0);
        let dy = _mm512_sub_pd(n.sy, y);
        let dx = _mm512_sub_pd(n.sx, x);
        // Integers below 2^53: exact, as the C++ int64 sum.
        let dist = _mm512_add_pd(_mm512_mul_pd(dy, dy), _mm512_mul_pd(dx, dx));
        let cost = _mm512_add_pd(_mm512_mul_pd(b, b), _mm512_mul_pd(f, dist));
        let labelled = _mm512_cmp_pd_mask::<_CMP_LT_OQ>(n.d, _mm512_set1_pd(255.0));
        let take = _mm512_mask_cmp_pd_mask::<_CMP_LT_OQ>(labelled, cost, c.d);
        c.d = _mm512_mask_mov_pd(c.d, take, cost);
        c.sy = _mm512_mask_mov_pd(c.sy, take, n.sy);
        c.sx = _mm512_mask_mov_pd(c.sx, take, n.sx);
        c.aux = _mm512_mask_mov_epi64(c.aux, take, v);
        take
    }

    /// Lane r of vector g holds row 8g + r: its offset in the band.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn rows(g: usize) -> __m512d {
        _mm512_add_pd(
            _mm512_set_pd(7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0, 0.0),
            _mm512_set1_pd((8 * g) as f64),
        )
    }

    /// Forward pass over one band (top-left to bottom-right; up, then left).
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn forward(b: &mut Bands, geo: &Geo, band: usize, factor: f64) {
        // SAFETY: callers pass indices and pointers inside the workspace's
        // planes and run this only where its target features were detected.
        unsafe {
            let p = Planes::of(b);
            let f = _mm512_set1_pd(factor);
            let one = _mm512_set1_pd(1.0);
            let y0 = _mm512_set1_pd(((band - 1) * R) as f64);
            let mut yv = [_mm512_setzero_pd(); G];
            let mut xv = [_mm512_setzero_pd(); G];
            for g in 0..G {
                yv[g] = _mm512_add_pd(y0, rows(g));
                xv[g] = _mm512_sub_pd(_mm512_setzero_pd(), rows(g)); // slot k = 0
            }
            // Slot k = −1 is all padding.
            let mut prev = [load(&p, geo.vec(band, R - 2)); G];
            for (g, pr) in prev.iter_mut().enumerate() {
                *pr = load(&p, geo.vec(band, R - 2) + g);
            }
            for k in 0..geo.w + R - 1 {
                let s = k + R - 1;
                let cur = geo.vec(band, s);
                // Row R−1 of the band above, column x = k.
                let above = load(&p, geo.vec(band - 1, s + R - 1) + G - 1);
                let mut next = prev;
                for g in 0..G {
                    let up = align::<7>(&prev[g], if g == 0 { &above } else { &prev[g - 1] });
                    let mut c = load(&p, cur + g);
                    let px = _mm512_load_si512(p.pix.add((cur + g) * 8).cast());
                    let k1 = relax(&mut c, &up, px, xv[g], yv[g], f);
                    let k2 = relax(&mut c, &prev[g], px, xv[g], yv[g], f);
                    store(&p, cur + g, &c, k1 | k2);
                    next[g] = c;
                    xv[g] = _mm512_add_pd(xv[g], one);
                }
                prev = next;
            }
        }
    }

    /// Backward pass over one band (bottom-right to top-left; down, then right).
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn backward(b: &mut Bands, geo: &Geo, band: usize, factor: f64) {
        // SAFETY: callers pass indices and pointers inside the workspace's
        // planes and run this only where its target features were detected.
        unsafe {
            let p = Planes::of(b);
            let f = _mm512_set1_pd(factor);
            let one = _mm512_set1_pd(1.0);
            let y0 = _mm512_set1_pd(((band - 1) * R) as f64);
            let steps = geo.w + R - 1;
            let k0 = _mm512_set1_pd((steps - 1) as f64);
            let mut yv = [_mm512_setzero_pd(); G];
            let mut xv = [_mm512_setzero_pd(); G];
            for g in 0..G {
                yv[g] = _mm512_add_pd(y0, rows(g));
                xv[g] = _mm512_sub_pd(k0, rows(g));
            }
            // Slot k = steps is all padding.
            let last = geo.vec(band, steps + R - 1);
            let mut prev = [load(&p, last); G];
            for (g, pr) in prev.iter_mut().enumerate() {
                *pr = load(&p, last + g);
            }
            for k in (0..steps).rev() {
                let s = k + R - 1;
                let cur = geo.vec(band, s);
                // Row 0 of the band below, column x = k − (R−1).
                let below = load(&p, geo.vec(band + 1, s + 1 - R));
                let mut next = prev;
                for g in 0..G {
                    let down = align::<1>(if g == G - 1 { &below } else { &prev[g + 1] }, &prev[g]);
                    let mut c = load(&p, cur + g);
                    let px = _mm512_load_si512(p.pix.add((cur + g) * 8).cast());
                    let k1 = relax(&mut c, &down, px, xv[g], yv[g], f);
                    let k2 = relax(&mut c, &prev[g], px, xv[g], yv[g], f);
                    store(&p, cur + g, &c, k1 | k2);
                    next[g] = c;
                    xv[g] = _mm512_sub_pd(xv[g], one);
                }
                prev = next;
            }
        }
    }
}

/// The wavefront of [`wave`] on 256-bit vectors (AVX2 + FMA, e.g. AMD Zen 2/3,
/// Intel Haswell and later without AVX-512).
///
/// Same skewed band layout and same lane-wise arithmetic (f64 distances and
/// seed coordinates, the exact reciprocal division, strict `<`, up before
/// left), so the maps are the official ones bit for bit. A vector holds 4
/// f64 lanes, so a band of `R = 4·G` rows is `G` vectors per slot; the
/// neighbour one row up (down) is the vector shifted by one lane with the
/// last (first) lane of the vector above (below) shifted in, which AVX2 does
/// with a 128-bit lane permute and an in-lane shuffle. AVX2 has no mask
/// registers: "take" is an all-ones/all-zeros f64 lane mask and updates are
/// blends, and every vector is stored back.
#[cfg(target_arch = "x86_64")]
mod wave2 {
    use std::arch::x86_64::*;

    /// Vectors per band. Each slot's relaxation is a ~30-cycle chain; two
    /// independent vectors (and the two neighbours' costs, which do not
    /// depend on each other) fill the pipes. 3 and 4 vectors measured no
    /// faster on Zen 3 (the 16 ymm registers spill) and pad more rows.
    const G: usize = 2;
    /// Rows per band.
    const R: usize = 4 * G;
    /// Largest side the f64 distance term is exact for (|dx|² + |dy|² < 2^53).
    pub(super) const MAX_SIDE: usize = 1 << 26;

    /// Cells (crop and padding) the planes hold for an `h`x`w` crop.
    pub(super) fn padded_cells(h: usize, w: usize) -> usize {
        let g = Geo::new(h, w);
        (g.nb + 2) * g.slots * R
    }

    #[derive(Clone, Copy)]
    #[repr(C, align(32))]
    pub(super) struct F4([f64; 4]);
    #[derive(Clone, Copy)]
    #[repr(C, align(32))]
    pub(super) struct U4([u64; 4]);

    /// The cells in skewed band layout, one plane per field.
    #[derive(Default)]
    pub(super) struct Bands {
        d: Vec<F4>,
        sy: Vec<F4>,
        sx: Vec<F4>,
        aux: Vec<U4>,
        pix: Vec<U4>,
    }

    pub(super) fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }

    /// Band `b` (0 and nb+1 are the padding bands), slot `s`: vector index
    /// of the first of its `G` vectors.
    #[derive(Clone, Copy)]
    struct Geo {
        w: usize,
        nb: usize,
        slots: usize,
    }

    impl Geo {
        fn new(h: usize, w: usize) -> Self {
            // As in `wave`: slots k ∈ [−(R−1), w + 2R − 3].
            Self {
                w,
                nb: h.div_ceil(R),
                slots: w + 3 * R - 3,
            }
        }
        fn vec(&self, band: usize, slot: usize) -> usize {
            (band * self.slots + slot) * G
        }
        /// Slot of column x in row r.
        fn slot(x: usize, r: usize) -> usize {
            x + r + R - 1
        }
    }

    fn lanes_f(v: &mut [F4]) -> &mut [f64] {
        // SAFETY: F4 is repr(C) [f64; 4].
        unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr().cast(), v.len() * 4) }
    }
    fn lanes_u(v: &mut [U4]) -> &mut [u64] {
        // SAFETY: U4 is repr(C) [u64; 4].
        unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr().cast(), v.len() * 4) }
    }

    /// Solve an `h`x`w`x3 crop, writing the f64 map. Callers check
    /// `h, w < MAX_SIDE` and `available()`.
    pub(super) fn solve(
        b: &mut Bands,
        img: &[u8],
        h: usize,
        w: usize,
        seeds: &[(usize, usize)],
        cfg: &super::MbdConfig,
        out: &mut [f64],
    ) {
        let factor = super::distance_factor(h, w, cfg);
        debug_assert!(available() && h < MAX_SIDE && w < MAX_SIDE);
        let geo = Geo::new(h, w);
        let nv = (geo.nb + 2) * geo.slots * G;
        fn grow<V: Copy>(v: &mut Vec<V>, n: usize, z: V) {
            if v.len() != n {
                v.clear();
                v.resize(n, z);
            }
        }
        grow(&mut b.d, nv, F4([0.0; 4]));
        grow(&mut b.sy, nv, F4([0.0; 4]));
        grow(&mut b.sx, nv, F4([0.0; 4]));
        grow(&mut b.aux, nv, U4([0; 4]));
        grow(&mut b.pix, nv, U4([0; 4]));
        let d = lanes_f(&mut b.d);
        d.fill(f64::NAN);
        {
            let pix = lanes_u(&mut b.pix);
            let aux = lanes_u(&mut b.aux);
            for (y, row) in img.chunks_exact(w * 3).enumerate() {
                let r = y % R;
                // Lane of (x, y) = e0 + x·R.
                let e0 = geo.vec(y / R + 1, Geo::slot(0, r)) * 4 + r;
                for (x, px) in row.chunks_exact(3).enumerate() {
                    let e = e0 + x * R;
                    let v = super::pack_pixel(px);
                    d[e] = 255.0;
                    pix[e] = v;
                    aux[e] = v;
                }
            }
        }
        let sy = lanes_f(&mut b.sy);
        let sx = lanes_f(&mut b.sx);
        for &(y, x) in seeds {
            let e = geo.vec(y / R + 1, Geo::slot(x, y % R)) * 4 + y % R;
            d[e] = 0.0;
            sy[e] = y as f64;
            sx[e] = x as f64;
        }
        for i in 0..cfg.niter {
            // SAFETY: available() was checked by the caller; every index the
            // passes touch lies inside the planes (see Geo::new).
            unsafe {
                if i % 2 == 0 {
                    for band in 1..=geo.nb {
                        forward(b, &geo, band, factor);
                    }
                } else {
                    for band in (1..=geo.nb).rev() {
                        backward(b, &geo, band, factor);
                    }
                }
            }
        }
        let d = lanes_f(&mut b.d);
        for (y, row) in out.chunks_exact_mut(w).enumerate() {
            let r = y % R;
            let e0 = geo.vec(y / R + 1, Geo::slot(0, r)) * 4 + r;
            for (x, o) in row.iter_mut().enumerate() {
                *o = d[e0 + x * R];
            }
        }
    }

    /// One vector of cells (`aux` kept as f64 bits: it is only moved and
    /// blended, never computed on, in this form).
    #[derive(Clone, Copy)]
    struct St {
        d: __m256d,
        sy: __m256d,
        sx: __m256d,
        aux: __m256d,
    }

    struct Planes {
        d: *mut f64,
        sy: *mut f64,
        sx: *mut f64,
        aux: *mut f64,
        pix: *const __m256i,
    }

    impl Planes {
        fn of(b: &mut Bands) -> Self {
            Self {
                d: b.d.as_mut_ptr().cast(),
                sy: b.sy.as_mut_ptr().cast(),
                sx: b.sx.as_mut_ptr().cast(),
                aux: b.aux.as_mut_ptr().cast(),
                pix: b.pix.as_ptr().cast(),
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn load(p: &Planes, v: usize) -> St {
        // SAFETY: callers pass indices and pointers inside the workspace's
        // planes and run this only where its target features were detected.
        unsafe {
            St {
                d: _mm256_load_pd(p.d.add(v * 4)),
                sy: _mm256_load_pd(p.sy.add(v * 4)),
                sx: _mm256_load_pd(p.sx.add(v * 4)),
                aux: _mm256_load_pd(p.aux.add(v * 4)),
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn store(p: &Planes, v: usize, c: &St) {
        // SAFETY: callers pass indices and pointers inside the workspace's
        // planes and run this only where its target features were detected.
        unsafe {
            // Unconditional: skipping unchanged vectors on a movemask branch
            // (mispredicted where many pixels still change) and `vmaskmovpd`
            // both measured slower on Zen 3.
            _mm256_store_pd(p.d.add(v * 4), c.d);
            _mm256_store_pd(p.sy.add(v * 4), c.sy);
            _mm256_store_pd(p.sx.add(v * 4), c.sx);
            _mm256_store_pd(p.aux.add(v * 4), c.aux);
        }
    }

    /// `[b3, a0, a1, a2]`: the cells one row up of `a`'s rows, `b` being
    /// the vector of the 4 rows above `a`'s.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn shift_up(a: &St, b: &St) -> St {
        let f = |a: __m256d, b: __m256d| {
            // [b2, b3, a0, a1], then pick lanes 1, a0, 3, a2.
            let t = _mm256_permute2f128_pd::<0x21>(b, a);
            _mm256_shuffle_pd::<0b0101>(t, a)
        };
        St {
            d: f(a.d, b.d),
            sy: f(a.sy, b.sy),
            sx: f(a.sx, b.sx),
            aux: f(a.aux, b.aux),
        }
    }

    /// `[b1, b2, b3, a0]`: the cells one row down of `b`'s rows, `a` being
    /// the vector of the 4 rows below `b`'s.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn shift_down(a: &St, b: &St) -> St {
        let f = |a: __m256d, b: __m256d| {
            // [b2, b3, a0, a1], then pick b1, lane 0, b3, lane 2.
            let t = _mm256_permute2f128_pd::<0x21>(b, a);
            _mm256_shuffle_pd::<0b0101>(b, t)
        };
        St {
            d: f(a.d, b.d),
            sy: f(a.sy, b.sy),
            sx: f(a.sx, b.sx),
            aux: f(a.aux, b.aux),
        }
    }

    /// The official relaxation of the cells `c` from their neighbours `n`,
    /// lane by lane (see `wave::relax`).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn relax(c: &mut St, n: &St, pix: __m256i, x: __m256d, y: __m256d, f: __m256d) {
        // Bytes 0-2 hi, 3-5 255−lo: one unsigned max updates both bounds.
        let v = _mm256_max_epu8(_mm256_castpd_si256(n.aux), pix);
        let lo = _mm256_xor_si256(_mm256_srli_epi64::<24>(v), _mm256_set1_epi64x(0xFF_FFFF));
        let r = _mm256_sub_epi8(v, lo); // bytes 0-2: hi − lo ≥ 0
        let t = _mm256_max_epu8(r, _mm256_srli_epi64::<8>(r));
        let t = _mm256_max_epu8(t, _mm256_srli_epi64::<16>(r));
        // (t & 0xFF) | bits(2^52), minus 2^52: the byte as an exact f64.
        let mb = _mm256_or_si256(
            _mm256_and_si256(t, _mm256_set1_epi64x(0xFF)),
            _mm256_set1_epi64x(0x4330_0000_0000_0000),
        );
        let m = _mm256_sub_pd(
            _mm256_castsi256_pd(mb),
            _mm256_set1_pd(4_503_599_627_370_496.0),
        );
        // m / 255 correctly rounded (see `reciprocal_division_is_exact`).
        let inv = _mm256_set1_pd(1.0 / 255.0);
        let q0 = _mm256_mul_pd(m, inv);
        let res = _mm256_fnmadd_pd(q0, _mm256_set1_pd(255.0), m);
        let b = _mm256_fmadd_pd(res, inv, q0);
        let dy = _mm256_sub_pd(n.sy, y);
        let dx = _mm256_sub_pd(n.sx, x);
        // Integers below 2^53: exact, as the C++ int64 sum. No FMA here:
        // the C++ rounds each product.
        let dist = _mm256_add_pd(_mm256_mul_pd(dy, dy), _mm256_mul_pd(dx, dx));
        let cost = _mm256_add_pd(_mm256_mul_pd(b, b), _mm256_mul_pd(f, dist));
        let labelled = _mm256_cmp_pd::<_CMP_LT_OQ>(n.d, _mm256_set1_pd(255.0));
        let take = _mm256_and_pd(labelled, _mm256_cmp_pd::<_CMP_LT_OQ>(cost, c.d));
        c.d = _mm256_blendv_pd(c.d, cost, take);
        c.sy = _mm256_blendv_pd(c.sy, n.sy, take);
        c.sx = _mm256_blendv_pd(c.sx, n.sx, take);
        c.aux = _mm256_blendv_pd(c.aux, _mm256_castsi256_pd(v), take);
    }

    /// Lane r of vector g holds row 4g + r: its offset in the band.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn rows(g: usize) -> __m256d {
        _mm256_add_pd(
            _mm256_set_pd(3.0, 2.0, 1.0, 0.0),
            _mm256_set1_pd((4 * g) as f64),
        )
    }

    /// Forward pass over one band (top-left to bottom-right; up, then left).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward(b: &mut Bands, geo: &Geo, band: usize, factor: f64) {
        // SAFETY: callers pass indices and pointers inside the workspace's
        // planes and run this only where its target features were detected.
        unsafe {
            let p = Planes::of(b);
            let f = _mm256_set1_pd(factor);
            let one = _mm256_set1_pd(1.0);
            let y0 = _mm256_set1_pd(((band - 1) * R) as f64);
            let mut yv = [_mm256_setzero_pd(); G];
            let mut xv = [_mm256_setzero_pd(); G];
            for g in 0..G {
                yv[g] = _mm256_add_pd(y0, rows(g));
                xv[g] = _mm256_sub_pd(_mm256_setzero_pd(), rows(g)); // slot k = 0
            }
            // Slot k = −1 is all padding.
            let mut prev = [load(&p, geo.vec(band, R - 2)); G];
            for (g, pr) in prev.iter_mut().enumerate() {
                *pr = load(&p, geo.vec(band, R - 2) + g);
            }
            for k in 0..geo.w + R - 1 {
                let s = k + R - 1;
                let cur = geo.vec(band, s);
                // Row R−1 of the band above, column x = k.
                let above = load(&p, geo.vec(band - 1, s + R - 1) + G - 1);
                let mut next = prev;
                for g in 0..G {
                    let up = shift_up(&prev[g], if g == 0 { &above } else { &prev[g - 1] });
                    let mut c = load(&p, cur + g);
                    let px = _mm256_load_si256(p.pix.add(cur + g));
                    relax(&mut c, &up, px, xv[g], yv[g], f);
                    relax(&mut c, &prev[g], px, xv[g], yv[g], f);
                    store(&p, cur + g, &c);
                    next[g] = c;
                    xv[g] = _mm256_add_pd(xv[g], one);
                }
                prev = next;
            }
        }
    }

    /// Backward pass over one band (bottom-right to top-left; down, then right).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn backward(b: &mut Bands, geo: &Geo, band: usize, factor: f64) {
        // SAFETY: callers pass indices and pointers inside the workspace's
        // planes and run this only where its target features were detected.
        unsafe {
            let p = Planes::of(b);
            let f = _mm256_set1_pd(factor);
            let one = _mm256_set1_pd(1.0);
            let y0 = _mm256_set1_pd(((band - 1) * R) as f64);
            let steps = geo.w + R - 1;
            let k0 = _mm256_set1_pd((steps - 1) as f64);
            let mut yv = [_mm256_setzero_pd(); G];
            let mut xv = [_mm256_setzero_pd(); G];
            for g in 0..G {
                yv[g] = _mm256_add_pd(y0, rows(g));
                xv[g] = _mm256_sub_pd(k0, rows(g));
            }
            // Slot k = steps is all padding.
            let last = geo.vec(band, steps + R - 1);
            let mut prev = [load(&p, last); G];
            for (g, pr) in prev.iter_mut().enumerate() {
                *pr = load(&p, last + g);
            }
            for k in (0..steps).rev() {
                let s = k + R - 1;
                let cur = geo.vec(band, s);
                // Row 0 of the band below, column x = k − (R−1).
                let below = load(&p, geo.vec(band + 1, s + 1 - R));
                let mut next = prev;
                for g in 0..G {
                    let down = shift_down(if g == G - 1 { &below } else { &prev[g + 1] }, &prev[g]);
                    let mut c = load(&p, cur + g);
                    let px = _mm256_load_si256(p.pix.add(cur + g));
                    relax(&mut c, &down, px, xv[g], yv[g], f);
                    relax(&mut c, &prev[g], px, xv[g], yv[g], f);
                    store(&p, cur + g, &c);
                    next[g] = c;
                    xv[g] = _mm256_sub_pd(xv[g], one);
                }
                prev = next;
            }
        }
    }
}

/// The official algorithm written the plain way (labels, seed table,
/// bounds checks): the fallback for crops with more than 65 535 seeds, and
/// the yardstick the fast passes are tested against.
fn solve_plain(img: &[u8], h: usize, w: usize, cfg: &MbdConfig) -> Vec<f64> {
    let seeds = seeds(h, w, cfg.interval);
    let mut label = vec![-1i64; h * w];
    let mut d = vec![255.0f64; h * w];
    for (i, &(y, x)) in seeds.iter().enumerate() {
        label[y * w + x] = i as i64;
        d[y * w + x] = 0.0;
    }
    let mut hi = img.to_vec();
    let mut lo = img.to_vec();
    let factor = distance_factor(h, w, cfg);
    for it in 0..cfg.niter {
        let (ys, xs, off): (Vec<i64>, Vec<i64>, [(i64, i64); 2]) = if it % 2 == 0 {
            (
                (0..h as i64).collect(),
                (0..w as i64).collect(),
                [(0, -1), (-1, 0)],
            )
        } else {
            (
                (0..h as i64).rev().collect(),
                (0..w as i64).rev().collect(),
                [(0, 1), (1, 0)],
            )
        };
        for &y in &ys {
            for &x in &xs {
                for &(ox, oy) in &off {
                    let (nx, ny) = (x + ox, y + oy);
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let ni = (ny as usize) * w + nx as usize;
                    let l = label[ni];
                    if l < 0 {
                        continue;
                    }
                    let p = (y as usize) * w + x as usize;
                    let mut mx = [0u8; 3];
                    let mut mn = [0u8; 3];
                    let mut cc = 0i32;
                    for c in 0..3 {
                        mx[c] = hi[ni * 3 + c].max(img[p * 3 + c]);
                        mn[c] = lo[ni * 3 + c].min(img[p * 3 + c]);
                        cc = cc.max(mx[c] as i32 - mn[c] as i32);
                    }
                    let mut cost = cc as f64 / 255.0;
                    cost *= cost;
                    let (sy, sx) = seeds[l as usize];
                    let (sy, sx) = (sy as i64, sx as i64);
                    cost += factor * (((sy - y) * (sy - y) + (sx - x) * (sx - x)) as f64);
                    if cost < d[p] {
                        d[p] = cost;
                        label[p] = l;
                        hi[p * 3..p * 3 + 3].copy_from_slice(&mx);
                        lo[p * 3..p * 3 + 3].copy_from_slice(&mn);
                    }
                }
            }
        }
    }
    d
}

/// The raw solver on an `h`x`w`x3 u8 crop with the default settings.
///
/// ```
/// use candle_radet::visibility::mbd::mbd_raw;
/// // A bright square on a dark background is far from the boundary.
/// let (h, w) = (40, 40);
/// let mut img = vec![10u8; h * w * 3];
/// for y in 10..30 { for x in 10..30 { for c in 0..3 { img[(y * w + x) * 3 + c] = 250; } } }
/// let map = mbd_raw(&img, h, w).unwrap();
/// assert!(map[20 * w + 20] > 0.5 && map[2 * w + 2] < 0.1);
/// ```
pub fn mbd_raw(img: &[u8], h: usize, w: usize) -> Result<Vec<f64>> {
    MbdWorkspace::new().solve(img, h, w, &MbdConfig::default())
}

/// The size the crop is resized to in "center" mode, computed as the
/// official Python does: `int(w * (150 / min(w, h)))` in f64 (so a short
/// side of 291 becomes 149, not 150).
pub fn center_size(h: usize, w: usize, short: usize) -> (usize, usize) {
    let ratio = short as f64 / h.min(w) as f64;
    (((h as f64) * ratio) as usize, ((w as f64) * ratio) as usize)
}

/// "center" mode: resize the crop so its short side is 150 (OpenCV
/// bilinear), blur 9x9, solve, resize the f64 map back to `h`x`w`.
pub fn mbd_center_with(
    ws: &mut MbdWorkspace,
    img: &[u8],
    h: usize,
    w: usize,
    cfg: &MbdConfig,
) -> Result<Vec<f64>> {
    check_crop("MBD crop", img, h, w, 3)?;
    let (nh, nw) = center_size(h, w, cfg.center_size);
    if nh == 0 || nw == 0 {
        return Err(Error::EmptyCrop {
            what: "MBD crop resized for center mode",
            h: nh,
            w: nw,
        });
    }
    let small = imgops::resize_bilinear_u8(img, w, h, 3, nw, nh);
    let blurred = imgops::gaussian_blur_9x9_u8(&small, nw, nh, 3);
    let map = ws.solve(&blurred, nh, nw, cfg)?;
    Ok(imgops::resize_bilinear_f64(&map, nw, nh, w, h))
}

/// A crop's map in the given mode with the default settings.
pub fn mbd_map(img: &[u8], h: usize, w: usize, mode: MbdMode) -> Result<Vec<f64>> {
    let mut ws = MbdWorkspace::new();
    let cfg = MbdConfig::default();
    match mode {
        MbdMode::Raw => ws.solve(img, h, w, &cfg),
        MbdMode::Center => mbd_center_with(&mut ws, img, h, w, &cfg),
    }
}

/// One u8 HxWx3 crop for [`mbd_many`].
#[derive(Debug, Clone, Copy)]
pub struct Crop<'a> {
    pub data: &'a [u8],
    pub h: usize,
    pub w: usize,
}

thread_local! {
    /// One workspace per thread for [`mbd_many`] and the per-box maps:
    /// fresh planes would cost page faults on every crop. Keeps the largest
    /// crop's buffers alive.
    static WORKSPACE: std::cell::Cell<Option<MbdWorkspace>> = const { std::cell::Cell::new(None) };
}

/// Runs `f` on this thread's reused workspace. The workspace is taken out
/// for the duration, so a nested call (rayon work stealing) gets a fresh one
/// instead of a borrow panic.
pub(crate) fn with_workspace<R>(f: impl FnOnce(&mut MbdWorkspace) -> R) -> R {
    let mut ws = WORKSPACE.take().unwrap_or_default();
    let r = f(&mut ws);
    WORKSPACE.set(Some(ws));
    r
}

/// Maps of many crops, spread over rayon's threads (one reused workspace
/// per thread). Results are in input order and identical to the serial
/// solver.
pub fn mbd_many(crops: &[Crop<'_>], mode: MbdMode, cfg: &MbdConfig) -> Result<Vec<Vec<f64>>> {
    crops
        .par_iter()
        .map(|c| {
            with_workspace(|ws| match mode {
                MbdMode::Raw => ws.solve(c.data, c.h, c.w, cfg),
                MbdMode::Center => mbd_center_with(ws, c.data, c.h, c.w, cfg),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise(n: usize, seed: u64) -> Vec<u8> {
        let mut rng = crate::visibility::Rng::new(seed);
        (0..n).map(|_| rng.next_u8()).collect()
    }

    #[test]
    fn fast_passes_match_plain_algorithm() {
        let cfg = MbdConfig::default();
        for (k, &(h, w)) in [
            (1, 1),
            (1, 7),
            (7, 1),
            (2, 2),
            (3, 5),
            (17, 23),
            (64, 9),
            (31, 40),
        ]
        .iter()
        .enumerate()
        {
            let img = noise(h * w * 3, k as u64);
            let got = MbdWorkspace::new().solve(&img, h, w, &cfg).unwrap();
            let want = solve_plain(&img, h, w, &cfg);
            assert_eq!(got, want, "{h}x{w}");
        }
        // Large-crop size rule (h·w ≥ 300²) and a short niter.
        let img = noise(310 * 300 * 3, 9);
        let cfg2 = MbdConfig {
            niter: 3,
            ..cfg.clone()
        };
        assert_eq!(
            MbdWorkspace::new().solve(&img, 310, 300, &cfg2).unwrap(),
            solve_plain(&img, 310, 300, &cfg2)
        );
    }

    #[test]
    fn kernels_agree_with_plain_algorithm() {
        let cfg = MbdConfig::default();
        let kernels = [
            MbdKernel::Scalar,
            MbdKernel::Avx512,
            MbdKernel::Avx2,
            MbdKernel::Auto,
        ];
        let mut sizes = vec![(1, 1), (1, 2), (2, 1), (2, 2), (1, 37), (37, 1), (3, 3)];
        sizes.extend([
            (15, 9),
            (16, 16),
            (17, 33),
            (31, 2),
            (33, 17),
            (48, 5),
            (5, 48),
        ]);
        sizes.extend([(47, 61), (64, 64), (97, 13), (150, 200)]);
        for (k, &(h, w)) in sizes.iter().enumerate() {
            let img = noise(h * w * 3, 100 + k as u64);
            let want = solve_plain(&img, h, w, &cfg);
            for kernel in kernels.into_iter().filter(|k| k.is_available()) {
                let got = MbdWorkspace::with_kernel(kernel)
                    .solve(&img, h, w, &cfg)
                    .unwrap();
                assert!(
                    got.iter()
                        .zip(&want)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{kernel:?} {h}x{w}"
                );
            }
        }
        // Smooth content (long paths, many ties), other settings, and one
        // workspace reused across sizes.
        let mut ws = MbdWorkspace::with_kernel(MbdKernel::Auto);
        for (k, &(h, w, niter, interval)) in [
            (40, 50, 1, 3),
            (40, 50, 5, 1),
            (23, 90, 2, 7),
            (90, 23, 6, 4),
        ]
        .iter()
        .enumerate()
        {
            let mut img = noise(h * w * 3, 7 + k as u64);
            for (i, v) in img.iter_mut().enumerate() {
                *v = (*v / 64) * 20 + ((i / 3) % w) as u8 / 4;
            }
            let cfg = MbdConfig {
                niter,
                interval,
                ..MbdConfig::default()
            };
            assert_eq!(
                ws.solve(&img, h, w, &cfg).unwrap(),
                solve_plain(&img, h, w, &cfg),
                "{h}x{w} niter {niter} interval {interval}"
            );
        }
    }

    /// The AVX-512 kernel computes m/255 for the 256 possible byte ranges
    /// as q0 = m·(1/255), q = q0 + (m − 255·q0)·(1/255) with fused
    /// multiply-adds; this must equal the C++ `m / 255.` exactly.
    #[test]
    fn reciprocal_division_is_exact() {
        let inv = 1.0f64 / 255.0;
        for m in 0..=255u32 {
            let m = m as f64;
            let q0 = m * inv;
            let q = (-q0).mul_add(255.0, m).mul_add(inv, q0);
            assert_eq!(q.to_bits(), (m / 255.0).to_bits(), "m = {m}");
        }
    }

    #[test]
    fn unreachable_pixels_keep_255() {
        // A 1xN strip so long that the distance term exceeds 255: the
        // official solver leaves those pixels unlabelled at 255.
        let w = 200_000;
        let img = vec![0u8; w * 3];
        let cfg = MbdConfig {
            interval: 150_000,
            ..MbdConfig::default()
        };
        let got = MbdWorkspace::new().solve(&img, 1, w, &cfg).unwrap();
        assert_eq!(got, solve_plain(&img, 1, w, &cfg));
    }

    #[test]
    fn factor_rule() {
        let cfg = MbdConfig::default();
        assert_eq!(distance_factor(10, 10, &cfg), 0.010000000707805157 / 400.0);
        assert_eq!(
            distance_factor(300, 300, &cfg),
            0.010000000707805157 / 400.0
        );
        assert_eq!(
            distance_factor(400, 600, &cfg),
            0.010000000707805157 / 800.0
        );
        assert_eq!(center_size(291, 500, 150).0, 149);
        assert_eq!(center_size(87, 212, 150), (150, 365));
    }

    #[test]
    fn bad_crops() {
        let mut ws = MbdWorkspace::new();
        let cfg = MbdConfig::default();
        assert!(matches!(
            ws.solve(&[], 0, 3, &cfg),
            Err(Error::EmptyCrop { .. })
        ));
        assert!(matches!(
            ws.solve(&[0; 10], 2, 2, &cfg),
            Err(Error::BufferSize { .. })
        ));
    }
}
