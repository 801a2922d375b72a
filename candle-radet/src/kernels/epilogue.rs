//! What every lowering applies to its outputs after the products: bias,
//! residual add and ReLU, in that order (`relu(conv + bias + residual)`).

use super::ptr::SendPtr;

/// Bias, residual add and ReLU after the products, on `[Co × n]` outputs.
/// The microkernels apply the same fields to each register tile instead.
#[derive(Clone, Copy)]
pub(crate) struct Epilogue<'a> {
    pub(crate) bias: Option<&'a [f32]>,
    pub(crate) residual: Option<&'a [f32]>,
    pub(crate) relu: bool,
    pub(crate) n: usize,
}

impl Epilogue<'_> {
    #[inline]
    pub(crate) fn is_noop(&self) -> bool {
        self.bias.is_none() && self.residual.is_none() && !self.relu
    }

    /// `dst[i] = relu?(src[i] + bias[c] + residual[c][start + i])`; `src` may
    /// be `dst` itself (`None`).
    #[inline(always)]
    pub(crate) fn segment(&self, c: usize, start: usize, src: Option<&[f32]>, dst: &mut [f32]) {
        let b = self.bias.map_or(0.0, |b| b[c]);
        let len = dst.len();
        let r = self
            .residual
            .map(|r| &r[c * self.n + start..c * self.n + start + len]);
        if self.relu {
            segment::<true>(b, src, r, dst)
        } else {
            segment::<false>(b, src, r, dst)
        }
    }

    /// In place on columns `col0..col0+nb` of channels `chans` of `dst`
    /// (`[Co × n]`).
    ///
    /// # Safety
    /// `dst` must hold those elements, initialised, and the caller must own
    /// them (nobody else reads or writes them meanwhile).
    pub(crate) unsafe fn apply(
        &self,
        dst: SendPtr,
        col0: usize,
        nb: usize,
        chans: std::ops::Range<usize>,
    ) {
        if self.is_noop() {
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if super::cpu::has_avx2() {
            // SAFETY: the CPU has AVX2; the caller's promise for `dst`.
            return unsafe { self.apply_avx2(dst, col0, nb, chans) };
        }
        // SAFETY: the caller's promise.
        unsafe { self.apply_on(dst, col0, nb, chans) }
    }

    /// [`Self::apply_on`] compiled for AVX2 (8 lanes instead of SSE's 4).
    ///
    /// # Safety
    /// The CPU must have AVX2; as [`Self::apply`].
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn apply_avx2(
        &self,
        dst: SendPtr,
        col0: usize,
        nb: usize,
        chans: std::ops::Range<usize>,
    ) {
        // SAFETY: the caller's promise.
        unsafe { self.apply_on(dst, col0, nb, chans) }
    }

    /// [`Self::apply`] without the dispatch.
    ///
    /// # Safety
    /// As [`Self::apply`].
    #[inline(always)]
    unsafe fn apply_on(&self, dst: SendPtr, col0: usize, nb: usize, chans: std::ops::Range<usize>) {
        for c in chans {
            // SAFETY: the caller owns these columns of row `c`.
            let seg =
                unsafe { std::slice::from_raw_parts_mut(dst.get().add(c * self.n + col0), nb) };
            self.segment(c, col0, None, seg);
        }
    }

    /// From the band's wide output of channels `chans` (`[chans × rows × wp]`)
    /// to output rows `y0..y1` of `dst` (`[Co × n]`, rows `wo` wide),
    /// keeping the first `wo` columns of each row.
    ///
    /// # Safety
    /// `dst` must hold those rows of channels `chans`, and the caller must
    /// own them.
    pub(crate) unsafe fn compact(
        &self,
        wide: &[f32],
        wp: usize,
        dst: SendPtr,
        (y0, y1, wo): (usize, usize, usize),
        chans: std::ops::Range<usize>,
    ) {
        let rows = y1 - y0;
        let c0 = chans.start;
        for c in chans {
            let src = &wide[(c - c0) * rows * wp..(c - c0 + 1) * rows * wp];
            // SAFETY: the caller owns output rows y0..y1 of channel `c`.
            let seg = unsafe {
                std::slice::from_raw_parts_mut(dst.get().add(c * self.n + y0 * wo), rows * wo)
            };
            for y in 0..rows {
                let s = &src[y * wp..y * wp + wo];
                let d = &mut seg[y * wo..(y + 1) * wo];
                if self.is_noop() {
                    d.copy_from_slice(s);
                } else {
                    self.segment(c, (y0 + y) * wo, Some(s), d);
                }
            }
        }
    }
}

/// The epilogue's inner loops, monomorphised so each is one vector loop.
#[inline(always)]
fn segment<const RELU: bool>(b: f32, src: Option<&[f32]>, r: Option<&[f32]>, dst: &mut [f32]) {
    // `max` without NaN special-casing: one vmaxps (NaN → 0, like `f32::max`).
    let act = |v: f32| if !RELU || v > 0.0 { v } else { 0.0 };
    match (src, r) {
        (Some(s), Some(r)) => {
            for ((d, &s), &r) in dst.iter_mut().zip(s).zip(r) {
                *d = act(s + b + r);
            }
        }
        (Some(s), None) => {
            for (d, &s) in dst.iter_mut().zip(s) {
                *d = act(s + b);
            }
        }
        (None, Some(r)) => {
            for (d, &r) in dst.iter_mut().zip(r) {
                *d = act(*d + b + r);
            }
        }
        (None, None) => {
            for d in dst.iter_mut() {
                *d = act(*d + b);
            }
        }
    }
}
