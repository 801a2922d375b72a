//! The deterministic parts of the official training pipeline
//! (`configs/base/datasets/bop_detection.py`): keep-ratio resize of image,
//! boxes and masks, normalisation and padding to a multiple of 16.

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
/// OpenCV-exact bilinear, boxes times the f32 scale factor then clipped to
/// the new size, masks nearest.
pub fn resize_keep_ratio(
    image: &image::RgbImage,
    boxes: &[[f32; 4]],
    masks: Option<&[image::GrayImage]>,
    size: (u32, u32),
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
            [
                (b[0] * sx).clamp(0.0, nw as f32),
                (b[1] * sy).clamp(0.0, nh as f32),
                (b[2] * sx).clamp(0.0, nw as f32),
                (b[3] * sy).clamp(0.0, nh as f32),
            ]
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
    let (w, h) = (image.width() as usize, image.height() as usize);
    if pad_h < h || pad_w < w {
        return Err(Error::Train(format!(
            "pad size {pad_w}x{pad_h} smaller than the {w}x{h} image"
        )));
    }
    let raw = image.as_raw();
    let mut chw = vec![0f32; 3 * pad_h * pad_w];
    for c in 0..3 {
        let m = mean[c];
        let inv = (1.0 / std[c] as f64) as f32;
        let plane = &mut chw[c * pad_h * pad_w..(c + 1) * pad_h * pad_w];
        for y in 0..h {
            for x in 0..w {
                plane[y * pad_w + x] = (raw[(y * w + x) * 3 + c] as f32 - m) * inv;
            }
        }
    }
    Ok(chw)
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
    fn resize_scales_and_clips_boxes() {
        let img = image::RgbImage::new(60, 40);
        let r = resize_keep_ratio(&img, &[[0.0, 0.0, 61.0, 20.0]], None, (640, 480)).unwrap();
        assert_eq!((r.image.width(), r.image.height()), (640, 427));
        assert_eq!(r.boxes[0][2], 640.0); // clipped
        assert!((r.boxes[0][3] - 20.0 * 427.0 / 40.0).abs() < 1e-3);
    }
}
