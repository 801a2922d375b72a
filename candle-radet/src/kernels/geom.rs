//! Convolution geometry shared by the lowerings.

/// Outputs `o < n_out` whose input `o·s + k − pad` lies in `[0, n_in)`.
#[inline]
pub(crate) fn valid_range(
    n_out: usize,
    n_in: usize,
    k: usize,
    pad: usize,
    s: usize,
) -> (usize, usize) {
    let lo = if k >= pad { 0 } else { (pad - k).div_ceil(s) }.min(n_out);
    let hi = if n_in + pad <= k {
        0
    } else {
        ((n_in - 1 + pad - k) / s + 1).min(n_out)
    };
    (lo, hi.max(lo))
}

/// Geometry of one convolution on one image (the x86-64 microkernels').
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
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
