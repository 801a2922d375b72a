//! The official training augmentation (SPEC §6), in the official order:
//! keep-ratio resize → random background behind the visible masks →
//! CosyPose colour augmentation → horizontal flip; and, off by default, a
//! random zoom after the resize ([`zoom_sample`]), which the official
//! pipeline does not have.
//!
//! Everything is a pure function of the sample and a `u64` seed (each stage
//! draws from its own [`Rng`] stream derived from the seed, so switching one
//! stage off does not change the draws of the others). Images are 8-bit RGB,
//! boxes `[x1, y1, x2, y2]` in f32 pixels (x2 = x + w of BOP's
//! `[x, y, w, h]`, mmdet's convention, no +1), masks 8-bit with non-zero =
//! visible.
//!
//! The colour operations follow Pillow's C code (`ImageEnhance` blends,
//! `GaussianBlur` as three extended box blurs, the SMOOTH kernel of
//! `Sharpness`); they have not been compared with Pillow bit for bit.

use std::path::{Path, PathBuf};

use image::{GrayImage, RgbImage};

use super::{splitmix64, TrainSample};
use crate::boxes::clip_box;
use crate::visibility::Rng;
use crate::{imgops, Error, Result};

/// One `ImageEnhance` operation: applied with probability `p`, factor drawn
/// uniformly from `range` (Python's `random.uniform`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Enhance {
    pub p: f64,
    pub range: (f64, f64),
}

/// CosyPose colour augmentation (`CosyPoseAug` of the official configs).
///
/// With probability `p` the image goes through, in order: Gaussian blur of
/// an integer radius drawn from `blur_radius` (inclusive, always applied),
/// then sharpness, contrast, brightness and colour enhancement, each with
/// its own probability. `None` in a field switches that operation off.
#[derive(Debug, Clone, PartialEq)]
pub struct ColorAug {
    /// Probability of the whole chain (0.8).
    pub p: f64,
    /// Blur radius range, inclusive ((1, 3)).
    pub blur_radius: Option<(u32, u32)>,
    /// p 0.3, factor 0-50.
    pub sharpness: Option<Enhance>,
    /// p 0.3, factor 0.2-50.
    pub contrast: Option<Enhance>,
    /// p 0.5, factor 0.1-6.
    pub brightness: Option<Enhance>,
    /// p 0.3, factor 0-20.
    pub color: Option<Enhance>,
}

impl Default for ColorAug {
    fn default() -> Self {
        Self {
            p: 0.8,
            blur_radius: Some((1, 3)),
            sharpness: Some(Enhance {
                p: 0.3,
                range: (0.0, 50.0),
            }),
            contrast: Some(Enhance {
                p: 0.3,
                range: (0.2, 50.0),
            }),
            brightness: Some(Enhance {
                p: 0.5,
                range: (0.1, 6.0),
            }),
            color: Some(Enhance {
                p: 0.3,
                range: (0.0, 20.0),
            }),
        }
    }
}

/// The augmentation settings. Defaults are the official training pipeline,
/// except that the random background needs a folder ([`Backgrounds`]),
/// passed separately.
///
/// ```
/// use candle_radet::train::augment::AugmentConfig;
/// let cfg = AugmentConfig::default();
/// assert_eq!((cfg.size, cfg.background_prob, cfg.flip_prob), ((640, 480), 0.3, 0.5));
/// let plain = AugmentConfig::none(); // resize only
/// assert!(plain.color.is_none() && plain.flip_prob == 0.0);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentConfig {
    /// Keep-ratio target `(long, short)` as mmcv's `img_scale` ((640, 480)).
    pub size: (u32, u32),
    /// Resize at all (off: images keep their size).
    pub resize: bool,
    /// Probability of replacing the pixels outside the visible masks by a
    /// background image (0.3). Needs masks and a [`Backgrounds`] folder.
    pub background_prob: f64,
    /// CosyPose colour augmentation (on).
    pub color: Option<ColorAug>,
    /// Probability of a horizontal flip (0.5).
    pub flip_prob: f64,
    /// Random zoom after the resize, its factor drawn uniformly from
    /// `(lo, hi)` ([`zoom_sample`]; default off, not in the official
    /// pipeline): objects at more scales than the resize alone gives.
    pub zoom: Option<(f64, f64)>,
    /// Clip boxes to the image at each geometric stage (true), as mmdet's
    /// `bbox_clip_border` in the official pipeline. Off, a box keeps its
    /// amodal extent past the border, so a model learns where an object
    /// cut by the frame ends: for ground truth scored amodally (as
    /// `synth`'s); such a model runs with [`TestConfig::clip_border`] off.
    ///
    /// [`TestConfig::clip_border`]: crate::TestConfig::clip_border
    pub clip_boxes: bool,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            size: (640, 480),
            resize: true,
            background_prob: 0.3,
            color: Some(ColorAug::default()),
            flip_prob: 0.5,
            zoom: None,
            clip_boxes: true,
        }
    }
}

impl AugmentConfig {
    /// Only the resize: no random stage (the official pipeline "without its
    /// random parts", as in the training-step fixture).
    pub fn none() -> Self {
        Self {
            background_prob: 0.0,
            color: None,
            flip_prob: 0.0,
            ..Self::default()
        }
    }
}

/// A folder of background images (`*.jpg`, `*.jpeg`, `*.png`, sorted by
/// name so that a seed picks the same file everywhere). Listed at open,
/// decoded when drawn.
#[derive(Debug, Clone)]
pub struct Backgrounds {
    files: Vec<PathBuf>,
}

impl Backgrounds {
    /// Lists the images of `dir`; an error if it has none.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
        let mut files = Vec::new();
        for e in rd {
            let p = e.map_err(|e| Error::io(dir, e))?.path();
            let ext = p
                .extension()
                .map(|e| e.to_string_lossy().to_ascii_lowercase())
                .unwrap_or_default();
            if p.is_file() && matches!(ext.as_str(), "jpg" | "jpeg" | "png") {
                files.push(p);
            }
        }
        files.sort();
        if files.is_empty() {
            return Err(Error::InvalidArgument(format!(
                "background folder {}: no .jpg or .png images",
                dir.display()
            )));
        }
        Ok(Self { files })
    }

    /// The listed files, in draw order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// Decodes file `i` as RGB (errors name the file).
    pub fn load(&self, i: usize) -> Result<RgbImage> {
        let p = &self.files[i % self.files.len()];
        let img = crate::preprocess::load_image(p)?;
        Ok(crate::preprocess::to_rgb8(&img))
    }
}

/// Stage streams: each stage's draws depend only on the seed and the stage.
const STAGE_BACKGROUND: u64 = 1;
const STAGE_COLOR: u64 = 2;
const STAGE_FLIP: u64 = 3;
const STAGE_ZOOM: u64 = 4;

fn stage_rng(seed: u64, stage: u64) -> Rng {
    Rng::new(splitmix64(
        seed ^ splitmix64(stage.wrapping_mul(0x5851_F42D)),
    ))
}

/// Python's `random.uniform(a, b)`.
fn uniform(rng: &mut Rng, (a, b): (f64, f64)) -> f64 {
    a + (b - a) * rng.next_f64()
}

/// Applies the whole augmentation to a decoded sample (image and masks in
/// original pixels), with all randomness from `seed`.
///
/// ```
/// use candle_radet::train::{augment::{augment, AugmentConfig}, TrainSample};
/// let s = TrainSample {
///     image: image::RgbImage::new(1280, 960),
///     boxes: vec![[100.0, 200.0, 300.0, 400.0]],
///     labels: vec![0],
///     masks: None,
///     source: "example".into(),
/// };
/// let out = augment(s, &AugmentConfig::none(), None, 7).unwrap();
/// assert_eq!(out.image.dimensions(), (640, 480));
/// assert_eq!(out.boxes[0], [50.0, 100.0, 150.0, 200.0]);
/// ```
pub fn augment(
    mut s: TrainSample,
    cfg: &AugmentConfig,
    backgrounds: Option<&Backgrounds>,
    seed: u64,
) -> Result<TrainSample> {
    if cfg.resize {
        resize_sample(&mut s, cfg.size, cfg.clip_boxes)?;
    }
    if let Some(range) = cfg.zoom {
        let mut rng = stage_rng(seed, STAGE_ZOOM);
        let factor = uniform(&mut rng, range);
        let at = (rng.next_f64(), rng.next_f64());
        zoom_sample(&mut s, factor, at, cfg.clip_boxes)?;
    }
    if let (Some(bg), Some(masks)) = (backgrounds, s.masks.as_ref()) {
        let mut rng = stage_rng(seed, STAGE_BACKGROUND);
        if rng.next_f64() < cfg.background_prob {
            let pick = (rng.next_u64() % bg.files().len() as u64) as usize;
            let back = bg.load(pick)?;
            replace_background(&mut s.image, masks, &back);
        }
    }
    if let Some(c) = &cfg.color {
        let mut rng = stage_rng(seed, STAGE_COLOR);
        color_augment(&mut s.image, c, &mut rng);
    }
    let mut rng = stage_rng(seed, STAGE_FLIP);
    if rng.next_f64() < cfg.flip_prob {
        flip_sample(&mut s);
    }
    Ok(s)
}

/// mmdet's keep-ratio `Resize` of a sample in place
/// ([`super::prep::resize_keep_ratio`], shared with the fidelity test):
/// OpenCV-exact bilinear image, boxes scaled (and clipped with `clip`),
/// masks nearest. A sample already at its target size is left as it is.
pub fn resize_sample(s: &mut TrainSample, size: (u32, u32), clip: bool) -> Result<()> {
    let (w, h) = (s.image.width() as usize, s.image.height() as usize);
    if w > 0 && h > 0 && crate::preprocess::rescale_size(w, h, size) == (w, h) {
        return Ok(());
    }
    let r = super::prep::resize_keep_ratio(&s.image, &s.boxes, s.masks.as_deref(), size, clip)?;
    s.image = r.image;
    s.boxes = r.boxes;
    s.masks = r.masks;
    Ok(())
}

/// Zooms a sample by `factor` and puts it back on its own canvas: the
/// image (bilinear), boxes and masks (nearest) scaled, then a window of the
/// canvas's size cropped from it (`factor` > 1) or it placed on black
/// (`factor` < 1), at `at` (each in 0..1) of the slack on each axis. Boxes
/// are clipped to the canvas with `clip` (else they keep their extent past
/// it); instances whose box leaves the canvas or that keep no visible
/// pixel are dropped, and a sample that would lose all of them is left as
/// it is.
///
/// ```
/// use candle_radet::train::{augment::zoom_sample, TrainSample};
/// let mut s = TrainSample {
///     image: image::RgbImage::new(40, 30),
///     boxes: vec![[10.0, 10.0, 20.0, 16.0]],
///     labels: vec![0],
///     masks: None,
///     source: "example".into(),
/// };
/// let mut t = s.clone();
/// zoom_sample(&mut s, 2.0, (0.0, 0.0), true).unwrap(); // the top-left quarter
/// assert_eq!(s.image.dimensions(), (40, 30));
/// assert_eq!(s.boxes[0], [20.0, 20.0, 40.0, 30.0]);
/// zoom_sample(&mut t, 2.0, (0.0, 0.0), false).unwrap(); // amodal
/// assert_eq!(t.boxes[0], [20.0, 20.0, 40.0, 32.0]);
/// ```
pub fn zoom_sample(s: &mut TrainSample, factor: f64, at: (f64, f64), clip: bool) -> Result<()> {
    let (w, h) = (s.image.width() as usize, s.image.height() as usize);
    if !(factor.is_finite() && factor > 0.0) {
        return Err(Error::Train(format!(
            "zoom factor {factor} is not positive"
        )));
    }
    let zw = ((w as f64 * factor).round() as usize).max(1);
    let zh = ((h as f64 * factor).round() as usize).max(1);
    if w == 0 || h == 0 || (zw, zh) == (w, h) {
        return Ok(());
    }
    // Zoomed pixel (x, y) lands at (x + dx, y + dy) of the canvas.
    let offset = |z: usize, n: usize, a: f64| -> isize {
        let slack = z.abs_diff(n) as f64 * a.clamp(0.0, 1.0);
        if z >= n {
            -(slack.floor() as isize)
        } else {
            slack.floor() as isize
        }
    };
    let (dx, dy) = (offset(zw, w, at.0), offset(zh, h, at.1));
    let (sx, sy) = (zw as f64 / w as f64, zh as f64 / h as f64);
    let map = |v: f32, scale: f64, d: isize| (v as f64 * scale + d as f64) as f32;
    let (wf, hf) = (w as f32, h as f32);
    let boxes: Vec<[f32; 4]> = s
        .boxes
        .iter()
        .map(|b| {
            let z = [
                map(b[0], sx, dx),
                map(b[1], sy, dy),
                map(b[2], sx, dx),
                map(b[3], sy, dy),
            ];
            if clip {
                clip_box(z, wf, hf)
            } else {
                z
            }
        })
        .collect();
    let masks: Option<Vec<Vec<u8>>> = s.masks.as_ref().map(|ms| {
        ms.iter()
            .map(|m| {
                let z = super::prep::resize_mask_nearest(m.as_raw(), w, h, zw, zh);
                place(&z, (zw, zh), 1, (dx, dy), (w, h))
            })
            .collect()
    });
    let keep: Vec<bool> = boxes
        .iter()
        .enumerate()
        .map(|(i, &b)| {
            let c = clip_box(b, wf, hf);
            c[2] > c[0]
                && c[3] > c[1]
                && masks
                    .as_ref()
                    .is_none_or(|ms| ms.get(i).is_some_and(|m| m.iter().any(|&p| p != 0)))
        })
        .collect();
    if !keep.iter().any(|&k| k) {
        return Ok(());
    }
    let zoomed = imgops::resize_bilinear_u8(s.image.as_raw(), w, h, 3, zw, zh);
    s.image = RgbImage::from_raw(
        w as u32,
        h as u32,
        place(&zoomed, (zw, zh), 3, (dx, dy), (w, h)),
    )
    .ok_or_else(|| Error::Train("zoomed image buffer".into()))?;
    let kept = |i: &usize| keep[*i];
    s.boxes = (0..boxes.len()).filter(kept).map(|i| boxes[i]).collect();
    s.labels = (0..s.labels.len())
        .filter(kept)
        .map(|i| s.labels[i])
        .collect();
    if let Some(ms) = masks {
        s.masks = Some(
            ms.into_iter()
                .enumerate()
                .filter(|(i, _)| keep[*i])
                .map(|(_, m)| {
                    GrayImage::from_raw(w as u32, h as u32, m)
                        .ok_or_else(|| Error::Train("zoomed mask buffer".into()))
                })
                .collect::<Result<_>>()?,
        );
    }
    Ok(())
}

/// `src` (`z.0 × z.1` pixels of `c` channels) on a zero canvas of `n.0 ×
/// n.1`, its pixel (x, y) at (x + d.0, y + d.1); what falls outside is cut.
fn place(src: &[u8], z: (usize, usize), c: usize, d: (isize, isize), n: (usize, usize)) -> Vec<u8> {
    let ((zw, zh), (dx, dy), (w, h)) = (z, d, n);
    let mut out = vec![0u8; w * h * c];
    let x0 = dx.clamp(0, w as isize) as usize;
    let x1 = (dx + zw as isize).clamp(0, w as isize) as usize;
    if x0 >= x1 {
        return out;
    }
    let sx0 = (x0 as isize - dx) as usize;
    for y in 0..h {
        let sy = y as isize - dy;
        if sy < 0 || sy >= zh as isize {
            continue;
        }
        let from = (sy as usize * zw + sx0) * c;
        out[(y * w + x0) * c..(y * w + x1) * c].copy_from_slice(&src[from..from + (x1 - x0) * c]);
    }
    out
}

/// The official `RandomBackground`: `back` is resized to the image
/// (OpenCV bilinear) and replaces every pixel outside the union of the
/// visible masks; pixels of any mask keep their colour.
pub fn replace_background(img: &mut RgbImage, masks: &[GrayImage], back: &RgbImage) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let back = if back.dimensions() == img.dimensions() {
        back.as_raw().clone()
    } else {
        imgops::resize_bilinear_u8(
            back.as_raw(),
            back.width() as usize,
            back.height() as usize,
            3,
            w,
            h,
        )
    };
    let px = img.as_mut();
    for i in 0..w * h {
        let fg = masks
            .iter()
            .any(|m| m.as_raw().get(i).is_some_and(|&v| v != 0));
        if !fg {
            px[i * 3..i * 3 + 3].copy_from_slice(&back[i * 3..i * 3 + 3]);
        }
    }
}

/// mmdet's horizontal `RandomFlip`: the image and masks mirrored, boxes
/// `x1' = w − x2`, `x2' = w − x1`.
pub fn flip_sample(s: &mut TrainSample) {
    let w = s.image.width() as f32;
    image::imageops::flip_horizontal_in_place(&mut s.image);
    for b in &mut s.boxes {
        *b = [w - b[2], b[1], w - b[0], b[3]];
    }
    if let Some(masks) = &mut s.masks {
        for m in masks.iter_mut() {
            image::imageops::flip_horizontal_in_place(m);
        }
    }
}

/// The CosyPose chain on one image (see [`ColorAug`]).
pub fn color_augment(img: &mut RgbImage, cfg: &ColorAug, rng: &mut Rng) {
    // `if random.random() > p: skip`.
    if rng.next_f64() > cfg.p {
        return;
    }
    if let Some((lo, hi)) = cfg.blur_radius {
        let k = lo + (rng.next_u64() % (hi.saturating_sub(lo) as u64 + 1)) as u32;
        pil_gaussian_blur(img, k as f32);
    }
    type Op = fn(&mut RgbImage, f32);
    let ops: [(Option<Enhance>, Op); 4] = [
        (cfg.sharpness, enhance_sharpness),
        (cfg.contrast, enhance_contrast),
        (cfg.brightness, enhance_brightness),
        (cfg.color, enhance_color),
    ];
    for (e, f) in ops {
        if let Some(e) = e {
            // `if random.random() <= p: enhance(random.uniform(a, b))`.
            if rng.next_f64() <= e.p {
                f(img, uniform(rng, e.range) as f32);
            }
        }
    }
}

/// Pillow's `Image.blend(degenerate, img, factor)` in f32, truncated and
/// clipped to 0..=255 (what every `ImageEnhance` does).
fn blend_into(img: &mut [u8], degenerate: impl Fn(usize) -> u8, factor: f32) {
    for (i, v) in img.iter_mut().enumerate() {
        let d = degenerate(i) as f32;
        let t = d + factor * (*v as f32 - d);
        *v = if t <= 0.0 {
            0
        } else if t >= 255.0 {
            255
        } else {
            t as u8
        };
    }
}

/// Pillow's RGB → L: `(19595 R + 38470 G + 7471 B + 2^15) >> 16`.
fn luma(p: &[u8]) -> u8 {
    ((p[0] as u32 * 19595 + p[1] as u32 * 38470 + p[2] as u32 * 7471 + 0x8000) >> 16) as u8
}

/// `ImageEnhance.Brightness(img).enhance(f)`: blend with black.
pub fn enhance_brightness(img: &mut RgbImage, f: f32) {
    blend_into(img.as_mut(), |_| 0, f);
}

/// `ImageEnhance.Color(img).enhance(f)`: blend with the grey (L) image.
pub fn enhance_color(img: &mut RgbImage, f: f32) {
    let grey: Vec<u8> = img.as_raw().chunks_exact(3).map(luma).collect();
    blend_into(img.as_mut(), |i| grey[i / 3], f);
}

/// `ImageEnhance.Contrast(img).enhance(f)`: blend with the mean grey level
/// `int(mean(L) + 0.5)`.
pub fn enhance_contrast(img: &mut RgbImage, f: f32) {
    let n = (img.width() as u64 * img.height() as u64).max(1);
    let sum: u64 = img.as_raw().chunks_exact(3).map(|p| luma(p) as u64).sum();
    let mean = (sum as f64 / n as f64 + 0.5) as u8;
    blend_into(img.as_mut(), |_| mean, f);
}

/// `ImageEnhance.Sharpness(img).enhance(f)`: blend with the image under
/// Pillow's 3x3 SMOOTH kernel (1 1 1 / 1 5 1 / 1 1 1, ÷13 in f32, rows
/// summed below-centre-above onto a 0.5 rounding offset and truncated;
/// border pixels unfiltered).
pub fn enhance_sharpness(img: &mut RgbImage, f: f32) {
    let smooth = smooth3x3(img);
    blend_into(img.as_mut(), |i| smooth[i], f);
}

fn smooth3x3(img: &RgbImage) -> Vec<u8> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let src = img.as_raw();
    let mut out = src.clone();
    if w < 3 || h < 3 {
        return out;
    }
    let (k1, k5) = (1.0f32 / 13.0, 5.0f32 / 13.0);
    let kernel = [k1, k1, k1, k1, k5, k1, k1, k1, k1];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            for c in 0..3 {
                let at = |yy: usize, xx: usize| src[(yy * w + xx) * 3 + c] as f32;
                let mut ss = 0.5f32;
                for (r, yy) in [y + 1, y, y - 1].into_iter().enumerate() {
                    let k = &kernel[r * 3..r * 3 + 3];
                    ss += at(yy, x - 1) * k[0] + at(yy, x) * k[1] + at(yy, x + 1) * k[2];
                }
                out[(y * w + x) * 3 + c] = if ss <= 0.0 {
                    0
                } else if ss >= 255.0 {
                    255
                } else {
                    ss as u8
                };
            }
        }
    }
    out
}

/// The box radius of Pillow's `GaussianBlur(radius)` for `passes` box
/// blurs (Gwosdek et al. 2011, "extended box"), with Pillow's mix of f32
/// variables and f64 intermediate expressions.
pub fn pil_box_radius(radius: f32, passes: u32) -> f32 {
    let sigma2 = radius * radius / passes as f32;
    let l_big = (12.0 * sigma2 as f64 + 1.0).sqrt() as f32;
    let l = ((l_big as f64 - 1.0) / 2.0).floor() as f32;
    let mut a = (2.0 * l + 1.0) * (l * (l + 1.0) - 3.0 * sigma2);
    a /= 6.0 * (sigma2 - (l + 1.0) * (l + 1.0));
    l + a
}

/// `img.filter(ImageFilter.GaussianBlur(radius))`: three horizontal box
/// blurs of radius [`pil_box_radius`], then three vertical ones; edge
/// pixels extend. Runs per channel on planes, vertical passes on the
/// transposed plane (as Pillow does), so every pass reads contiguous lines.
pub fn pil_gaussian_blur(img: &mut RgbImage, radius: f32) {
    let r = pil_box_radius(radius, 3);
    if r <= 0.0 {
        return;
    }
    let (w, h) = (img.width() as usize, img.height() as usize);
    let px = img.as_mut();
    let mut plane = vec![0u8; w * h];
    let mut t = vec![0u8; w * h];
    let mut scratch = Vec::new();
    for c in 0..3 {
        for (p, v) in plane.iter_mut().zip(px.iter().skip(c).step_by(3)) {
            *p = *v;
        }
        for _ in 0..3 {
            plane
                .chunks_exact_mut(w)
                .for_each(|l| box_blur_line(l, r, &mut scratch));
        }
        transpose(&plane, w, h, &mut t);
        for _ in 0..3 {
            t.chunks_exact_mut(h)
                .for_each(|l| box_blur_line(l, r, &mut scratch));
        }
        transpose(&t, h, w, &mut plane);
        for (v, p) in px.iter_mut().skip(c).step_by(3).zip(&plane) {
            *v = *p;
        }
    }
}

/// `src` is `h` rows of `w`; `dst` becomes `w` rows of `h`.
fn transpose(src: &[u8], w: usize, h: usize, dst: &mut [u8]) {
    const B: usize = 32;
    for y0 in (0..h).step_by(B) {
        for x0 in (0..w).step_by(B) {
            for y in y0..(y0 + B).min(h) {
                for x in x0..(x0 + B).min(w) {
                    dst[x * h + y] = src[y * w + x];
                }
            }
        }
    }
}

/// Pillow's `ImagingLineBoxBlur8`, in place: the 2⌊r⌋+1 pixels around x
/// weighted `ww = ⌊2^24 / (2r + 1)⌋`, the two next ones `fw` (the
/// fractional part), indices clamped to the line, `(sum + 2^23) >> 24`.
fn box_blur_line(line: &mut [u8], radius: f32, pad: &mut Vec<u32>) {
    let n = line.len();
    if n == 0 {
        return;
    }
    let ri = radius as usize;
    let ww = ((1u32 << 24) as f32 / (radius * 2.0 + 1.0)) as u32;
    let fw = ((1u32 << 24) - (ri as u32 * 2 + 1) * ww) / 2;
    // The line with ri + 1 copies of each end pixel on either side: padded
    // index i + ri + 1 is the clamped source index i.
    let e = ri + 1;
    pad.clear();
    pad.resize(e, line[0] as u32);
    pad.extend(line.iter().map(|&v| v as u32));
    pad.resize(n + 2 * e, line[n - 1] as u32);
    // Window sum for x = −1: source −1−ri ..= −1+ri.
    let mut acc: u32 = pad[0..2 * ri + 1].iter().sum();
    for (x, out) in line.iter_mut().enumerate() {
        // Padded indices of x−ri−1, x+ri, x+ri+1.
        let (far_l, add, far_r) = (x, x + 2 * ri + 1, x + 2 * ri + 2);
        acc = acc + pad[add] - pad[far_l];
        let bulk = acc * ww + (pad[far_l] + pad[far_r]) * fw;
        *out = ((bulk + (1 << 23)) >> 24) as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(w: u32, h: u32, boxes: Vec<[f32; 4]>) -> TrainSample {
        let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let masks = boxes
            .iter()
            .map(|b| {
                GrayImage::from_fn(w, h, |x, y| {
                    let (x, y) = (x as f32 + 0.5, y as f32 + 0.5);
                    image::Luma([u8::from(x > b[0] && x < b[2] && y > b[1] && y < b[3]) * 255])
                })
            })
            .collect();
        TrainSample {
            image: img,
            labels: (0..boxes.len()).collect(),
            boxes,
            masks: Some(masks),
            source: "test".into(),
        }
    }

    #[test]
    fn zoom_in_crops_and_moves_boxes_masks_and_pixels_together() {
        let mut s = sample(
            40,
            30,
            vec![[4.0, 2.0, 12.0, 10.0], [30.0, 20.0, 38.0, 28.0]],
        );
        // 2x, the window at the top left: the second object is cut away.
        zoom_sample(&mut s, 2.0, (0.0, 0.0), true).unwrap();
        assert_eq!(s.image.dimensions(), (40, 30));
        assert_eq!(s.boxes, vec![[8.0, 4.0, 24.0, 20.0]]);
        assert_eq!(s.labels, vec![0]);
        let m = &s.masks.as_ref().unwrap()[0];
        assert_eq!(m.dimensions(), (40, 30));
        assert_eq!(m.get_pixel(16, 12).0[0], 255);
        assert_eq!(m.get_pixel(30, 12).0[0], 0);
        // Canvas pixel (x, y) shows original pixel (x/2, y/2).
        let p = s.image.get_pixel(20, 10).0;
        assert!(
            (p[0] as i32 - 10).abs() <= 1 && (p[1] as i32 - 5).abs() <= 1,
            "{p:?}"
        );
    }

    #[test]
    fn zoom_out_pads_with_black_at_the_offset() {
        let mut s = sample(40, 30, vec![[4.0, 2.0, 12.0, 10.0]]);
        // Half size, placed at the far end of the slack (20 and 15 pixels).
        zoom_sample(&mut s, 0.5, (1.0, 1.0), true).unwrap();
        assert_eq!(s.boxes, vec![[22.0, 16.0, 26.0, 20.0]]);
        assert_eq!(s.image.get_pixel(5, 5).0, [0, 0, 0]);
        let m = &s.masks.as_ref().unwrap()[0];
        assert_eq!(m.get_pixel(24, 18).0[0], 255);
        assert_eq!(m.get_pixel(10, 10).0[0], 0);
    }

    #[test]
    fn zoom_keeps_a_sample_it_would_empty_and_one_as_is() {
        let orig = sample(40, 30, vec![[30.0, 20.0, 38.0, 28.0]]);
        let mut s = orig.clone();
        zoom_sample(&mut s, 2.0, (0.0, 0.0), true).unwrap();
        assert_eq!(s.boxes, orig.boxes);
        assert_eq!(s.image, orig.image);
        let mut s = orig.clone();
        zoom_sample(&mut s, 1.0, (0.3, 0.7), true).unwrap();
        assert_eq!(s.image, orig.image);
        assert!(zoom_sample(&mut s, 0.0, (0.0, 0.0), true).is_err());
    }

    #[test]
    fn box_blur_keeps_flat_lines_and_matches_direct_sum() {
        let mut flat = vec![77u8; 20];
        let mut pad = Vec::new();
        box_blur_line(&mut flat, 1.7, &mut pad);
        assert!(flat.iter().all(|&v| v == 77), "{flat:?}");
        // Against the direct formula at every position.
        let line: Vec<u8> = (0..23).map(|i| ((i * 37) % 251) as u8).collect();
        for r in [0.25f32, 1.0, 2.6, 7.3, 40.0] {
            let mut out = line.clone();
            box_blur_line(&mut out, r, &mut pad);
            let ri = r as i64;
            let ww = ((1u32 << 24) as f32 / (r * 2.0 + 1.0)) as u64;
            let fw = ((1u64 << 24) - (ri as u64 * 2 + 1) * ww) / 2;
            let at = |i: i64| line[i.clamp(0, 22) as usize] as u64;
            for x in 0..23i64 {
                let s: u64 = (x - ri..=x + ri).map(at).sum();
                let b = s * ww + (at(x - ri - 1) + at(x + ri + 1)) * fw;
                assert_eq!(out[x as usize] as u64, (b + (1 << 23)) >> 24, "r {r} x {x}");
            }
        }
    }

    #[test]
    fn gaussian_radius_rule() {
        // radius 1, 3 passes: σ² = 1/3, L = √5, l = 0, a = 0.25.
        assert!((pil_box_radius(1.0, 3) - 0.25).abs() < 1e-6);
        assert!(pil_box_radius(3.0, 3) > pil_box_radius(2.0, 3));
    }

    #[test]
    fn enhance_factors() {
        let mut img = RgbImage::from_fn(5, 4, |x, y| image::Rgb([x as u8 * 40, y as u8 * 50, 100]));
        let orig = img.clone();
        for f in [
            enhance_brightness,
            enhance_color,
            enhance_contrast,
            enhance_sharpness,
        ] {
            // Factor 1 is the identity.
            let mut c = orig.clone();
            f(&mut c, 1.0);
            assert_eq!(c, orig);
        }
        enhance_brightness(&mut img, 0.0);
        assert!(img.as_raw().iter().all(|&v| v == 0));
        let mut c = orig.clone();
        enhance_color(&mut c, 0.0);
        assert!(c.pixels().all(|p| p[0] == p[1] && p[1] == p[2]));
        let mut c = orig.clone();
        enhance_contrast(&mut c, 0.0);
        let first = c.as_raw()[0];
        assert!(c.as_raw().iter().all(|&v| v == first));
        let mut c = orig.clone();
        enhance_brightness(&mut c, 6.0);
        assert_eq!(c.get_pixel(4, 3).0, [255, 255, 255]);
        assert_eq!(c.get_pixel(1, 0).0, [240, 0, 255]);
    }
}
