//! Per-box visibility maps, as the official training pipeline builds them
//! (`GenerateDistanceMap`): either the MBD map of a slightly enlarged crop,
//! or the ground-truth visible mask.
//!
//! MBD path, per box (integer coordinates, truncated): enlarge by
//! `⌈w·pad⌉`/`⌈h·pad⌉` on each side, fill the part outside the image with a
//! random colour (so the image border is not mistaken for the object's),
//! solve, crop back to the box, paste into an image-size map that is zero
//! outside the box. Boxes whose `(w+1)·(h+1)` is at most 32² get a uniform
//! map of ones: too few pixels for a meaningful barrier.

use rayon::prelude::*;

use super::mbd::{self, MbdConfig, MbdMode, MbdWorkspace};
use super::Rng;
use crate::error::{Error, Result};

/// Settings of the per-box pipeline (official defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct BoxMapConfig {
    /// How each crop is solved.
    pub mode: MbdMode,
    /// Each side of the box grows by `⌈side · pad_ratio⌉` pixels.
    pub pad_ratio: f64,
    /// Boxes with `(w+1)·(h+1)` at or below this get a uniform map.
    pub small_object_size: f32,
    /// Solver settings.
    pub mbd: MbdConfig,
    /// Reproduce the official clip of the enlarged box to `[0, size − 1]`,
    /// which leaves the image's last column/row out of the crop (filled with
    /// the colour instead) when the enlarged box reaches it. Off by default:
    /// every in-image pixel is copied, so `pad_ratio = 0` is exactly the
    /// solver on the box crop.
    pub official_edge_clip: bool,
}

impl Default for BoxMapConfig {
    fn default() -> Self {
        Self {
            mode: MbdMode::Center,
            pad_ratio: 0.05,
            small_object_size: 32.0 * 32.0,
            mbd: MbdConfig::default(),
            official_edge_clip: false,
        }
    }
}

/// One box's map.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxMap {
    /// The box in integer pixels `[x1, y1, x2, y2]` (x2, y2 exclusive).
    pub region: [usize; 4],
    /// The map over the box region, row-major, `(y2 − y1)·(x2 − x1)` values.
    pub map: Vec<f64>,
    /// True when the box was too small and got a uniform map.
    pub uniform: bool,
    /// The colour that filled the enlarged crop outside the image.
    pub fill: [u8; 3],
}

impl BoxMap {
    /// Width and height of the region.
    pub fn size(&self) -> (usize, usize) {
        (
            self.region[2] - self.region[0],
            self.region[3] - self.region[1],
        )
    }

    /// The image-size f32 map the sampler reads: the box map pasted at its
    /// region, zero elsewhere.
    pub fn to_image_map(&self, img_h: usize, img_w: usize) -> Vec<f32> {
        let mut out = vec![0.0f32; img_h * img_w];
        let (bw, _) = self.size();
        let [x1, y1, x2, y2] = self.region;
        for y in y1..y2.min(img_h) {
            let src = &self.map[(y - y1) * bw..(y - y1 + 1) * bw];
            for (o, &v) in out[y * img_w + x1..y * img_w + x2.min(img_w)]
                .iter_mut()
                .zip(src)
            {
                *o = v as f32;
            }
        }
        out
    }
}

/// Validate box `index` against a `w`x`h` image and return its integer
/// region (coordinates truncated, as `astype(int)`).
pub fn box_region(index: usize, b: &[f32; 4], h: usize, w: usize) -> Result<[usize; 4]> {
    let bad = |reason: String| Error::BadBox {
        index,
        bbox: *b,
        img_w: w,
        img_h: h,
        reason,
    };
    if b.iter().any(|v| !v.is_finite()) {
        return Err(bad("coordinates must be finite".into()));
    }
    if b[2] <= b[0] || b[3] <= b[1] {
        return Err(bad("empty or inverted (need x2 > x1 and y2 > y1)".into()));
    }
    let (wf, hf) = (w as f32, h as f32);
    if b[0] >= wf || b[1] >= hf || b[2] <= 0.0 || b[3] <= 0.0 {
        return Err(bad("lies outside the image".into()));
    }
    if b[0] < 0.0 || b[1] < 0.0 || b[2] > wf || b[3] > hf {
        return Err(bad(format!(
            "extends past the image (must lie within [0, {w}] x [0, {h}])"
        )));
    }
    let r = [b[0] as usize, b[1] as usize, b[2] as usize, b[3] as usize];
    if r[2] <= r[0] || r[3] <= r[1] {
        return Err(bad(format!(
            "covers no whole pixel (integer box [{}, {}, {}, {}])",
            r[0], r[1], r[2], r[3]
        )));
    }
    Ok(r)
}

/// The enlarged crop of `region` (HxWx3), its size, and where the box sits in it.
pub fn padded_crop(
    img: &[u8],
    h: usize,
    w: usize,
    region: [usize; 4],
    pad_ratio: f64,
    fill: [u8; 3],
    official_edge_clip: bool,
) -> (Vec<u8>, usize, usize, [usize; 4]) {
    let [x1, y1, x2, y2] = region;
    let (bw, bh) = (x2 - x1, y2 - y1);
    let px = ((bw as f64) * pad_ratio).ceil().max(0.0) as usize;
    let py = ((bh as f64) * pad_ratio).ceil().max(0.0) as usize;
    let (cw, ch) = (bw + 2 * px, bh + 2 * py);
    let mut crop: Vec<u8> = fill.iter().copied().cycle().take(cw * ch * 3).collect();
    // The enlarged box in image coordinates (may stick out on every side).
    let (ex1, ey1) = (x1 as i64 - px as i64, y1 as i64 - py as i64);
    let (ex2, ey2) = ((x2 + px) as i64, (y2 + py) as i64);
    let (xmax, ymax) = if official_edge_clip {
        (w as i64 - 1, h as i64 - 1)
    } else {
        (w as i64, h as i64)
    };
    let rx1 = ex1.clamp(0, w as i64 - 1);
    let ry1 = ey1.clamp(0, h as i64 - 1);
    let rx2 = ex2.clamp(0, xmax);
    let ry2 = ey2.clamp(0, ymax);
    if rx2 > rx1 && ry2 > ry1 {
        let n = (rx2 - rx1) as usize * 3;
        for y in ry1..ry2 {
            let cy = (y - ey1) as usize;
            let cx = (rx1 - ex1) as usize;
            let src = (y as usize * w + rx1 as usize) * 3;
            let dst = (cy * cw + cx) * 3;
            crop[dst..dst + n].copy_from_slice(&img[src..src + n]);
        }
    }
    (crop, ch, cw, [px, py, px + bw, py + bh])
}

#[allow(clippy::too_many_arguments)]
fn solve_box(
    ws: &mut MbdWorkspace,
    img: &[u8],
    h: usize,
    w: usize,
    b: &[f32; 4],
    region: [usize; 4],
    fill: [u8; 3],
    cfg: &BoxMapConfig,
) -> Result<BoxMap> {
    let (bw, bh) = (region[2] - region[0], region[3] - region[1]);
    // The official area test uses the float box, +1 on each side.
    let area = (b[2] - b[0] + 1.0) * (b[3] - b[1] + 1.0);
    if area <= cfg.small_object_size {
        return Ok(BoxMap {
            region,
            map: vec![1.0; bw * bh],
            uniform: true,
            fill,
        });
    }
    let (crop, ch, cw, inner) = padded_crop(
        img,
        h,
        w,
        region,
        cfg.pad_ratio,
        fill,
        cfg.official_edge_clip,
    );
    let full = match cfg.mode {
        MbdMode::Raw => ws.solve(&crop, ch, cw, &cfg.mbd)?,
        MbdMode::Center => mbd::mbd_center_with(ws, &crop, ch, cw, &cfg.mbd)?,
    };
    let mut map = Vec::with_capacity(bw * bh);
    for y in inner[1]..inner[3] {
        map.extend_from_slice(&full[y * cw + inner[0]..y * cw + inner[2]]);
    }
    Ok(BoxMap {
        region,
        map,
        uniform: false,
        fill,
    })
}

/// MBD visibility maps of `boxes` in an `h`x`w`x3 u8 image, boxes spread
/// over threads. Fill colours are drawn from `rng` in box order (three
/// channels per box, drawn for every box), so results do not depend on the
/// thread count.
///
/// ```
/// use candle_radet::visibility::boxmap::{box_maps, BoxMapConfig};
/// use candle_radet::visibility::{MbdMode, Rng};
/// let (h, w) = (60, 80);
/// let img = vec![128u8; h * w * 3];
/// let cfg = BoxMapConfig { mode: MbdMode::Raw, ..Default::default() };
/// let maps = box_maps(&img, h, w, &[[10.0, 10.0, 70.0, 50.0], [0.0, 0.0, 8.0, 8.0]], &cfg, &mut Rng::new(0)).unwrap();
/// assert_eq!(maps[0].map.len(), 60 * 40);
/// assert!(maps[1].uniform);
/// ```
pub fn box_maps(
    img: &[u8],
    h: usize,
    w: usize,
    boxes: &[[f32; 4]],
    cfg: &BoxMapConfig,
    rng: &mut Rng,
) -> Result<Vec<BoxMap>> {
    if h == 0 || w == 0 {
        return Err(Error::EmptyCrop {
            what: "image",
            h,
            w,
        });
    }
    if img.len() != h * w * 3 {
        return Err(Error::BufferSize {
            what: "image",
            len: img.len(),
            h,
            w,
            channels: 3,
            expected: h * w * 3,
        });
    }
    if !(cfg.pad_ratio.is_finite() && cfg.pad_ratio >= 0.0) {
        return Err(Error::InvalidArgument(format!(
            "pad ratio must be finite and non-negative, got {}",
            cfg.pad_ratio
        )));
    }
    let mut jobs = Vec::with_capacity(boxes.len());
    for (i, b) in boxes.iter().enumerate() {
        let region = box_region(i, b, h, w)?;
        let fill = [rng.next_u8(), rng.next_u8(), rng.next_u8()];
        jobs.push((b, region, fill));
    }
    jobs.par_iter()
        .map(|&(b, region, fill)| {
            super::mbd::with_workspace(|ws| solve_box(ws, img, h, w, b, region, fill, cfg))
        })
        .collect()
}

/// A single-channel mask, row-major.
#[derive(Debug, Clone, Copy)]
pub struct Mask<'a> {
    pub data: &'a [u8],
    pub h: usize,
    pub w: usize,
}

/// Ground-truth visible masks as visibility maps (the released configs'
/// `with_gt_mask=True` path): each image-size mask becomes 1 where it equals
/// its maximum and 0 elsewhere (the official `(m / m.max()).astype(uint8)`;
/// an all-zero mask stays zero). The whole image map is kept, as officially.
pub fn mask_maps(
    masks: &[Mask<'_>],
    h: usize,
    w: usize,
    boxes: &[[f32; 4]],
) -> Result<Vec<(BoxMap, Vec<f32>)>> {
    if masks.len() != boxes.len() {
        return Err(Error::Assign(format!(
            "{} boxes but {} masks",
            boxes.len(),
            masks.len()
        )));
    }
    let mut out = Vec::with_capacity(boxes.len());
    for (i, (m, b)) in masks.iter().zip(boxes).enumerate() {
        let region = box_region(i, b, h, w)?;
        if (m.h, m.w) != (h, w) || m.data.len() != h * w {
            return Err(Error::MaskSize {
                index: i,
                what: "mask",
                got: format!("{}x{} ({} values)", m.w, m.h, m.data.len()),
                img_w: w,
                img_h: h,
            });
        }
        let mx = m.data.iter().copied().max().unwrap_or(0);
        let full: Vec<f32> = m
            .data
            .iter()
            .map(|&v| if mx > 0 && v == mx { 1.0 } else { 0.0 })
            .collect();
        let [x1, y1, x2, y2] = region;
        let mut map = Vec::with_capacity((x2 - x1) * (y2 - y1));
        for y in y1..y2 {
            map.extend(full[y * w + x1..y * w + x2].iter().map(|&v| v as f64));
        }
        out.push((
            BoxMap {
                region,
                map,
                uniform: false,
                fill: [0; 3],
            },
            full,
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regions_and_errors() {
        assert_eq!(
            box_region(0, &[1.5, 2.9, 10.2, 20.0], 30, 30).unwrap(),
            [1, 2, 10, 20]
        );
        for b in [
            [5.0, 5.0, 5.0, 9.0],
            [9.0, 5.0, 5.0, 9.0],
            [-1.0, 0.0, 5.0, 5.0],
            [0.0, 0.0, 31.0, 5.0],
            [40.0, 40.0, 50.0, 50.0],
            [f32::NAN, 0.0, 5.0, 5.0],
            [3.2, 3.0, 3.7, 9.0],
        ] {
            let e = box_region(3, &b, 30, 30).unwrap_err().to_string();
            assert!(e.contains("box 3"), "{e}");
        }
    }

    #[test]
    fn padded_crop_fills_outside() {
        let (h, w) = (10, 12);
        let img: Vec<u8> = (0..h * w * 3).map(|i| (i % 251) as u8).collect();
        // Box at the top-left corner: the pad sticks out left and top.
        let (c, ch, cw, inner) = padded_crop(&img, h, w, [0, 0, 10, 10], 0.05, [7, 8, 9], false);
        assert_eq!((ch, cw, inner), (12, 12, [1, 1, 11, 11]));
        assert_eq!(&c[0..3], &[7, 8, 9]);
        // Crop pixel (1,1) is image pixel (0,0); crop (11, 11) is image (10, 10) → row 10 is outside.
        assert_eq!(&c[(cw + 1) * 3..(cw + 1) * 3 + 3], &img[0..3]);
        assert_eq!(&c[(11 * cw + 11) * 3..(11 * cw + 11) * 3 + 3], &[7, 8, 9]);
        assert_eq!(
            &c[(10 * cw + 11) * 3..(10 * cw + 11) * 3 + 3],
            &img[(9 * w + 10) * 3..(9 * w + 10) * 3 + 3]
        );
        // Box reaching the right edge: crop column 10 is image column 11, the last.
        let px = |c: &[u8], cw: usize, y: usize, x: usize| {
            c[(y * cw + x) * 3..(y * cw + x) * 3 + 3].to_vec()
        };
        let (c2, _, cw2, _) = padded_crop(&img, h, w, [2, 0, 12, 10], 0.05, [7, 8, 9], true);
        assert_eq!(px(&c2, cw2, 1, 9), img[10 * 3..11 * 3].to_vec());
        assert_eq!(px(&c2, cw2, 1, 10), vec![7, 8, 9]); // official clip drops it
        let (c3, _, cw3, _) = padded_crop(&img, h, w, [2, 0, 12, 10], 0.05, [7, 8, 9], false);
        assert_eq!(px(&c3, cw3, 1, 10), img[11 * 3..12 * 3].to_vec());
        assert_eq!(px(&c3, cw3, 1, 11), vec![7, 8, 9]);
    }
}
