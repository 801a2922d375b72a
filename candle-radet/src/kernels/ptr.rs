//! The raw output pointer that parallel work items share, and the
//! uninitialised outputs they fill.

/// The output pointer, shared by bands that write disjoint columns.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: bands write disjoint elements and all finish before the output is used.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// Through a method, so closures capture the `Send` wrapper, not the field.
    #[inline]
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

/// An output of `b` images of `per` elements, each image filled by
/// `fill(i, its first element)`. Not zeroed first: zeroing a fresh 20 MB
/// output costs as much as the GEMM of a 1x1 conv.
///
/// # Safety
/// `fill` must write all `per` elements at the pointer it is given.
pub(crate) unsafe fn per_image_output(
    b: usize,
    per: usize,
    mut fill: impl FnMut(usize, SendPtr),
) -> Vec<f32> {
    // SAFETY: image `i` lies within the `b · per` elements; the caller's
    // promise that each is written.
    unsafe {
        uninit_output(b * per, |base| {
            for i in 0..b {
                fill(i, SendPtr(base.get().add(i * per)));
            }
        })
    }
}

/// An output of `len` elements, filled by `fill(its first element)`, not
/// zeroed first ([`per_image_output`]).
///
/// # Safety
/// `fill` must write all `len` elements.
pub(crate) unsafe fn uninit_output(len: usize, fill: impl FnOnce(SendPtr)) -> Vec<f32> {
    let mut out = Vec::<f32>::with_capacity(len);
    fill(SendPtr(out.spare_capacity_mut().as_mut_ptr() as *mut f32));
    // SAFETY: `fill` wrote every element (the caller's promise).
    unsafe { out.set_len(len) };
    out
}
