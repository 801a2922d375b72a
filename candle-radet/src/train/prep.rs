//! The deterministic parts of the official training pipeline
//! (`configs/base/datasets/bop_detection.py`): keep-ratio resize of image,
//! boxes and masks, normalisation and padding to a multiple of 16.

use crate::boxes::clip_box;
use crate::error::{Error, Result};
use crate::imgops;
use crate::preprocess::rescale_size;

/// Pad multiple of the training pipeline (the test pipeline pads to 32).
pub const TRAIN_SIZE_DIVISOR: usize = 16;

/// OpenCV `INTER_NEAREST` resize of a single-channel `sw`x`sh` image to
/// `dw`x`dh` (what mmcv's `imrescale(mask, interpolation='nearest')` runs):
/// source index `min(⌊d · (1 / (dsize / ssize))⌋, s − 1)` per axis, in f64.
pub fn resize_mask_nearest(src: &[u8], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<u8> {
    let ix = 1.0 / (dw as f64 / sw as f64);
    let iy = 1.0 / (dh as f64 / sh as f64);
    let xs: Vec<usize> = (0..dw)
        .map(|x| ((x as f64 * ix).floor() as usize).min(sw - 1))
        .collect();
    let mut out = Vec::with_capacity(dw * dh);
    for y in 0..dh {
        let sy = ((y as f64 * iy).floor() as usize).min(sh - 1);
        let row = &src[sy * sw..(sy + 1) * sw];
        out.extend(xs.iter().map(|&sx| row[sx]));
    }
    out
}

/// One image after the pipeline's resize: RGB, boxes and masks in resized pixels.
#[derive(Debug, Clone)]
pub struct Resized {
    pub image: image::RgbImage,
    pub boxes: Vec<[f32; 4]>,
    pub masks: Option<Vec<image::GrayImage>>,
    /// `(w_scale, h_scale, w_scale, h_scale)` as f32.
    pub scale_factor: [f32; 4],
}

/// mmdet's `Resize(img_scale=size, keep_ratio=True)`: the image with
/// OpenCV-exact bilinear, boxes times the f32 scale factor then (with
/// `clip`, mmdet's `bbox_clip_border`) clipped to the new size, masks nearest.
pub fn resize_keep_ratio(
    image: &image::RgbImage,
    boxes: &[[f32; 4]],
    masks: Option<&[image::GrayImage]>,
    size: (u32, u32),
    clip: bool,
) -> Result<Resized> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    if w == 0 || h == 0 {
        return Err(Error::EmptyImage {
            width: w as u32,
            height: h as u32,
        });
    }
    let (nw, nh) = rescale_size(w, h, size);
    let data = imgops::resize_bilinear_u8(image.as_raw(), w, h, 3, nw, nh);
    let img = image::RgbImage::from_raw(nw as u32, nh as u32, data)
        .ok_or_else(|| Error::Train("resized image buffer".into()))?;
    let sx = (nw as f64 / w as f64) as f32;
    let sy = (nh as f64 / h as f64) as f32;
    let boxes = boxes
        .iter()
        .map(|b| {
            let s = [b[0] * sx, b[1] * sy, b[2] * sx, b[3] * sy];
            if clip {
                clip_box(s, nw as f32, nh as f32)
            } else {
                s
            }
        })
        .collect();
    let masks = match masks {
        None => None,
        Some(ms) => Some(
            ms.iter()
                .enumerate()
                .map(|(i, m)| {
                    if (m.width() as usize, m.height() as usize) != (w, h) {
                        return Err(Error::MaskSize {
                            index: i,
                            what: "mask",
                            got: format!("{}x{}", m.width(), m.height()),
                            img_w: w,
                            img_h: h,
                        });
                    }
                    let d = resize_mask_nearest(m.as_raw(), w, h, nw, nh);
                    image::GrayImage::from_raw(nw as u32, nh as u32, d)
                        .ok_or_else(|| Error::Train("resized mask buffer".into()))
                })
                .collect::<Result<Vec<_>>>()?,
        ),
    };
    Ok(Resized {
        image: img,
        boxes,
        masks,
        scale_factor: [sx, sy, sx, sy],
    })
}

/// mmcv's `Normalize` (RGB, `(x − mean) · (1/std)` with the reciprocal in
/// f64, applied in f32) and `Pad` (zeros bottom/right to `pad_h`x`pad_w`)
/// into a CHW buffer.
pub fn normalize_pad(
    image: &image::RgbImage,
    mean: [f32; 3],
    std: [f32; 3],
    pad_h: usize,
    pad_w: usize,
) -> Result<Vec<f32>> {
    let mut chw = vec![0f32; 3 * pad_h * pad_w];
    normalize_pad_into(image, mean, std, (pad_h, pad_w), &mut chw)?;
    Ok(chw)
}

/// [`normalize_pad`] into `out` (`3 · pad_h · pad_w` values, every one
/// written, the padding with zeros).
pub fn normalize_pad_into(
    image: &image::RgbImage,
    mean: [f32; 3],
    std: [f32; 3],
    (pad_h, pad_w): (usize, usize),
    out: &mut [f32],
) -> Result<()> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    if pad_h < h || pad_w < w {
        return Err(Error::Train(format!(
            "pad size {pad_w}x{pad_h} smaller than the {w}x{h} image"
        )));
    }
    if out.len() != 3 * pad_h * pad_w {
        return Err(Error::Train(format!(
            "normalize_pad: {} values for 3x{pad_h}x{pad_w}",
            out.len()
        )));
    }
    if out.is_empty() {
        return Ok(());
    }
    let raw = image.as_raw();
    for (c, plane) in out.chunks_exact_mut(pad_h * pad_w).enumerate() {
        let m = mean[c];
        let inv = (1.0 / std[c] as f64) as f32;
        for (y, row) in plane.chunks_exact_mut(pad_w).enumerate() {
            if y >= h {
                row.fill(0.0);
                continue;
            }
            let src = &raw[y * w * 3..(y + 1) * w * 3];
            for (d, px) in row[..w].iter_mut().zip(src.chunks_exact(3)) {
                *d = (px[c] as f32 - m) * inv;
            }
            row[w..].fill(0.0);
        }
    }
    Ok(())
}

/// `n` rounded up to a multiple of `div`.
pub fn pad_to(n: usize, div: usize) -> usize {
    n.div_ceil(div.max(1)) * div.max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_indices_like_opencv() {
        // 4 → 6: ⌊d · 4/6⌋ = 0, 0, 1, 2, 2, 3.
        let src = [10u8, 20, 30, 40];
        assert_eq!(
            resize_mask_nearest(&src, 4, 1, 6, 1),
            vec![10, 10, 20, 30, 30, 40]
        );
        // Shrinking 4 → 2: 0, 2.
        assert_eq!(resize_mask_nearest(&src, 4, 1, 2, 1), vec![10, 30]);
    }

    #[test]
    fn normalize_pad_writes_every_value() {
        let img = image::RgbImage::from_raw(2, 1, vec![10, 20, 30, 40, 50, 60]).unwrap();
        let (mean, std) = ([10.0, 20.0, 30.0], [2.0, 4.0, 5.0]);
        // A stale buffer: the padding must come out zero.
        let mut out = vec![f32::NAN; 3 * 2 * 3];
        normalize_pad_into(&img, mean, std, (2, 3), &mut out).unwrap();
        #[rustfmt::skip]
        let want = [
            0.0, 15.0, 0.0, 0.0, 0.0, 0.0,
            0.0, 7.5, 0.0, 0.0, 0.0, 0.0,
            0.0, 6.0, 0.0, 0.0, 0.0, 0.0,
        ];
        assert_eq!(out, want);
        assert_eq!(normalize_pad(&img, mean, std, 2, 3).unwrap(), want);
        assert!(normalize_pad_into(&img, mean, std, (2, 3), &mut out[1..]).is_err());
        assert!(normalize_pad(&img, mean, std, 1, 1).is_err());
    }

    #[test]
    fn resize_scales_and_clips_boxes() {
        let img = image::RgbImage::new(60, 40);
        let r = resize_keep_ratio(&img, &[[0.0, 0.0, 61.0, 20.0]], None, (640, 480), true).unwrap();
        assert_eq!((r.image.width(), r.image.height()), (640, 427));
        assert_eq!(r.boxes[0][2], 640.0); // clipped
        assert!((r.boxes[0][3] - 20.0 * 427.0 / 40.0).abs() < 1e-3);
        // Unclipped (bbox_clip_border=False): the box keeps its extent.
        let b = [[-6.0, 0.0, 61.0, 20.0]];
        let r = resize_keep_ratio(&img, &b, None, (640, 480), false).unwrap();
        assert!((r.boxes[0][0] + 64.0).abs() < 1e-3);
        assert!((r.boxes[0][2] - 61.0 * 640.0 / 60.0).abs() < 1e-3);
    }
}
