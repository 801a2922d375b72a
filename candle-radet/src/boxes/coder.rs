//! mmdet's `TBLRBBoxCoder` decode (`normalizer = 1/8`, normalised by the
//! anchor size, boxes clipped to the image).

/// Decodes `(top, bottom, left, right)` deltas against `anchor`, like
/// mmdet's `tblr2bboxes` in f32: deltas are scaled by `normalizer` and by
/// the anchor height (t, b) or width (l, r), measured from the anchor centre;
/// the result is clamped to `[0, img_w] x [0, img_h]` when `max_shape =
/// Some((img_h, img_w))`.
///
/// ```
/// use candle_radet::boxes::tblr_decode;
/// // anchor of side 64 centred at (32, 32); deltas 1 → 1 · 1/8 · 64 = 8 px.
/// let b = tblr_decode([0., 0., 64., 64.], [1., 1., 1., 2.], 0.125, Some((100, 100)));
/// assert_eq!(b, [24., 24., 48., 40.]);
/// ```
pub fn tblr_decode(
    anchor: [f32; 4],
    tblr: [f32; 4],
    normalizer: f32,
    max_shape: Option<(usize, usize)>,
) -> [f32; 4] {
    let cx = (anchor[0] + anchor[2]) / 2.0;
    let cy = (anchor[1] + anchor[3]) / 2.0;
    let w = anchor[2] - anchor[0];
    let h = anchor[3] - anchor[1];
    let top = tblr[0] * normalizer * h;
    let bottom = tblr[1] * normalizer * h;
    let left = tblr[2] * normalizer * w;
    let right = tblr[3] * normalizer * w;
    let b = [cx - left, cy - top, cx + right, cy + bottom];
    match max_shape {
        Some((img_h, img_w)) => clip_box(b, img_w as f32, img_h as f32),
        None => b,
    }
}

/// `b` clamped to `[0, w] x [0, h]` as `torch.clamp(min=0, max=m)` does
/// it (max first, then min).
///
/// ```
/// use candle_radet::boxes::clip_box;
/// assert_eq!(clip_box([-3.0, 2.0, 70.0, 9.0], 64.0, 48.0), [0.0, 2.0, 64.0, 9.0]);
/// ```
pub fn clip_box(b: [f32; 4], w: f32, h: f32) -> [f32; 4] {
    [
        b[0].max(0.0).min(w),
        b[1].max(0.0).min(h),
        b[2].max(0.0).min(w),
        b[3].max(0.0).min(h),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decode_and_clip() {
        let a = [-32.0, -32.0, 32.0, 32.0];
        assert_eq!(tblr_decode(a, [0.0; 4], 0.125, None), [0.0; 4]);
        // left 1 → x1 = -8, clipped to 0; bottom 20 → 160, clipped to 100.
        let b = tblr_decode(a, [1.0, 20.0, 1.0, 1.0], 0.125, Some((100, 50)));
        assert_eq!(b, [0.0, 0.0, 8.0, 100.0]);
        let b = tblr_decode(
            [0.0, 0.0, 64.0, 64.0],
            [0.5, 0.5, 0.5, 9.0],
            0.125,
            Some((480, 50)),
        );
        assert_eq!(b, [28.0, 28.0, 50.0, 36.0]);
    }
}
