//! Backgrounds: random crops of photos, and procedural ones (noise at
//! several scales, gradients, stripes, tiles, random shapes), so that a
//! detector does not learn a dozen photos by heart.

use std::path::{Path, PathBuf};

use image::RgbImage;
use serde::Deserialize;

use super::objects::list_images;
use super::rng::Rng;
use crate::{Error, Result};

/// An RGB working image, `f32` in 0..255, row-major `h·w·3`.
#[derive(Clone, Debug, PartialEq)]
pub struct Canvas {
    pub w: usize,
    pub h: usize,
    pub data: Vec<f32>,
}

impl Canvas {
    /// A canvas filled with `color`.
    pub fn filled(w: usize, h: usize, color: [f32; 3]) -> Self {
        let mut data = Vec::with_capacity(w * h * 3);
        for _ in 0..w * h {
            data.extend_from_slice(&color);
        }
        Self { w, h, data }
    }

    /// Rounds to 8 bits.
    pub fn to_rgb8(&self) -> RgbImage {
        let buf = self
            .data
            .iter()
            .map(|v| v.round().clamp(0.0, 255.0) as u8)
            .collect();
        RgbImage::from_raw(self.w as u32, self.h as u32, buf).expect("size matches")
    }
}

/// The photos to crop backgrounds from.
#[derive(Clone, Debug, Default)]
pub struct BackgroundSet {
    pub photos: Vec<RgbImage>,
    /// Where each photo came from.
    pub files: Vec<PathBuf>,
}

#[derive(Deserialize)]
struct BgEntry {
    file: String,
}

fn image_err(path: &Path, reason: impl Into<String>) -> Error {
    Error::SynthImage {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

impl BackgroundSet {
    /// Reads `dir/backgrounds.json` (a list of `{file}`) and its images, or
    /// every PNG/JPEG of `dir` in file-name order.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        if !dir.is_dir() {
            return Err(Error::SynthList {
                path: dir.to_path_buf(),
                reason: "not a folder of background images".into(),
            });
        }
        let list = dir.join("backgrounds.json");
        let files = if list.is_file() {
            let text = std::fs::read_to_string(&list).map_err(|e| Error::io(&list, e))?;
            let entries: Vec<BgEntry> =
                serde_json::from_str(&text).map_err(|e| Error::SynthList {
                    path: list.clone(),
                    reason: format!("not a list of {{file}}: {e}"),
                })?;
            let mut files = Vec::new();
            for (i, e) in entries.iter().enumerate() {
                let p = dir.join(&e.file);
                if !p.is_file() {
                    return Err(Error::SynthList {
                        path: list.clone(),
                        reason: format!(
                            "entry {i} names `{}`, which does not exist in {}",
                            e.file,
                            dir.display()
                        ),
                    });
                }
                files.push(p);
            }
            files
        } else {
            list_images(dir, &["png", "jpg", "jpeg"])?
        };
        if files.is_empty() {
            return Err(Error::SynthList {
                path: dir.to_path_buf(),
                reason: "holds no background images".into(),
            });
        }
        let mut photos = Vec::with_capacity(files.len());
        for p in &files {
            let img = image::open(p).map_err(|e| match e {
                image::ImageError::IoError(source) => Error::io(p, source),
                e => image_err(p, format!("cannot decode image: {e}")),
            })?;
            if img.width() < 8 || img.height() < 8 {
                return Err(image_err(
                    p,
                    format!(
                        "background is {}x{}: too small to crop (needs 8x8)",
                        img.width(),
                        img.height()
                    ),
                ));
            }
            photos.push(img.to_rgb8());
        }
        Ok(Self { photos, files })
    }
}

fn random_color(rng: &mut Rng) -> [f32; 3] {
    [
        rng.range(0.0, 255.0) as f32,
        rng.range(0.0, 255.0) as f32,
        rng.range(0.0, 255.0) as f32,
    ]
}

fn lerp3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + t * (b[0] - a[0]),
        a[1] + t * (b[1] - a[1]),
        a[2] + t * (b[2] - a[2]),
    ]
}

/// A random crop of `photo`, scaled to `w x h`, maybe mirrored, colour shifted.
pub fn photo_crop(rng: &mut Rng, photo: &RgbImage, w: usize, h: usize) -> Canvas {
    let (pw, ph) = (photo.width() as f64, photo.height() as f64);
    // Crop size in photo pixels per output pixel: at most what fits.
    let fit = (pw / w as f64).min(ph / h as f64);
    let s = fit * rng.range(0.45, 1.0);
    let (cw, ch) = (w as f64 * s, h as f64 * s);
    let ox = rng.range(0.0, (pw - cw).max(0.0));
    let oy = rng.range(0.0, (ph - ch).max(0.0));
    let (flip_x, flip_y) = (rng.chance(0.5), rng.chance(0.2));
    let gain = [
        rng.range(0.7, 1.3) as f32,
        rng.range(0.7, 1.3) as f32,
        rng.range(0.7, 1.3) as f32,
    ];
    let bright = rng.range(-30.0, 30.0) as f32;
    let raw = photo.as_raw();
    let (iw, ih) = (photo.width() as usize, photo.height() as usize);
    let mut data = vec![0.0f32; w * h * 3];
    // Separable bilinear coordinates.
    let xs: Vec<(usize, usize, f32)> = (0..w)
        .map(|x| {
            let xx = if flip_x { w - 1 - x } else { x };
            let u = (ox + (xx as f64 + 0.5) * s - 0.5).clamp(0.0, (iw - 1) as f64);
            let x0 = u.floor() as usize;
            (x0, (x0 + 1).min(iw - 1), (u - x0 as f64) as f32)
        })
        .collect();
    for y in 0..h {
        let yy = if flip_y { h - 1 - y } else { y };
        let v = (oy + (yy as f64 + 0.5) * s - 0.5).clamp(0.0, (ih - 1) as f64);
        let y0 = v.floor() as usize;
        let y1 = (y0 + 1).min(ih - 1);
        let ay = (v - y0 as f64) as f32;
        let (r0, r1) = (
            &raw[y0 * iw * 3..(y0 + 1) * iw * 3],
            &raw[y1 * iw * 3..(y1 + 1) * iw * 3],
        );
        let row = &mut data[y * w * 3..(y + 1) * w * 3];
        for (x, &(x0, x1, ax)) in xs.iter().enumerate() {
            for c in 0..3 {
                let t =
                    r0[x0 * 3 + c] as f32 + ax * (r0[x1 * 3 + c] as f32 - r0[x0 * 3 + c] as f32);
                let b =
                    r1[x0 * 3 + c] as f32 + ax * (r1[x1 * 3 + c] as f32 - r1[x0 * 3 + c] as f32);
                row[x * 3 + c] = ((t + ay * (b - t)) * gain[c] + bright).clamp(0.0, 255.0);
            }
        }
    }
    Canvas { w, h, data }
}

/// Smooth value noise in `[0, 1]` with lattice spacing `cell` pixels,
/// summed over `octaves` halvings of the cell (weights halving too).
pub fn value_noise(rng: &mut Rng, w: usize, h: usize, cell: f64, octaves: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; w * h];
    let mut amp = 1.0f32;
    let mut total = 0.0f32;
    let mut cell = cell.max(2.0);
    for _ in 0..octaves.max(1) {
        let gw = (w as f64 / cell).ceil() as usize + 2;
        let gh = (h as f64 / cell).ceil() as usize + 2;
        let grid: Vec<f32> = (0..gw * gh).map(|_| rng.f64() as f32).collect();
        let xs: Vec<(usize, f32)> = (0..w)
            .map(|x| {
                let u = x as f64 / cell;
                let i = u.floor();
                let t = (u - i) as f32;
                (i as usize, t * t * (3.0 - 2.0 * t))
            })
            .collect();
        for y in 0..h {
            let v = y as f64 / cell;
            let j = v.floor() as usize;
            let t = (v - j as f64) as f32;
            let ty = t * t * (3.0 - 2.0 * t);
            let (g0, g1) = (
                &grid[j * gw..(j + 1) * gw],
                &grid[(j + 1) * gw..(j + 2) * gw],
            );
            for (x, &(i, tx)) in xs.iter().enumerate() {
                let a = g0[i] + tx * (g0[i + 1] - g0[i]);
                let b = g1[i] + tx * (g1[i + 1] - g1[i]);
                out[y * w + x] += amp * (a + ty * (b - a));
            }
        }
        total += amp;
        amp *= 0.5;
        cell = (cell / 2.0).max(2.0);
    }
    for v in &mut out {
        *v /= total;
    }
    out
}

/// Coverage in `[0, 1]` of a star-shaped blob at pixel offset `(dx, dy)`
/// from its centre: radius `radii[k]` at angle `2πk/n`, linearly
/// interpolated, with a one-pixel soft edge. `radii` empty = circle `r0`.
#[inline]
pub(crate) fn blob_alpha(dx: f64, dy: f64, radii: &[f64], r0: f64) -> f32 {
    let d = (dx * dx + dy * dy).sqrt();
    let r = if radii.is_empty() {
        r0
    } else {
        let n = radii.len();
        let a = dy.atan2(dx).rem_euclid(std::f64::consts::TAU) / std::f64::consts::TAU * n as f64;
        let k = a.floor() as usize % n;
        let t = a - a.floor();
        radii[k] * (1.0 - t) + radii[(k + 1) % n] * t
    };
    (r - d + 0.5).clamp(0.0, 1.0) as f32
}

/// Radii of a random star-shaped outline (ellipse-like to spiky).
pub(crate) fn random_radii(rng: &mut Rng, r: f64) -> Vec<f64> {
    let n = rng.int(3, 12) as usize;
    let spiky = rng.range(0.0, 0.6);
    let (ex, rot) = (rng.range(0.5, 1.0), rng.range(0.0, std::f64::consts::TAU));
    (0..n)
        .map(|k| {
            let a = k as f64 / n as f64 * std::f64::consts::TAU + rot;
            // Ellipse radius at this angle, then a random dent.
            let e = 1.0 / ((a.cos() / 1.0).powi(2) + (a.sin() / ex).powi(2)).sqrt();
            r * e * (1.0 - spiky * rng.f64())
        })
        .collect()
}

/// Paints a filled blob of `color` centred at `(cx, cy)`.
fn paint_blob(c: &mut Canvas, cx: f64, cy: f64, radii: &[f64], color: [f32; 3]) {
    let rmax = radii.iter().cloned().fold(0.0, f64::max) + 1.0;
    let (x0, x1) = (
        (cx - rmax).floor().max(0.0) as usize,
        ((cx + rmax).ceil().max(0.0) as usize).min(c.w),
    );
    let (y0, y1) = (
        (cy - rmax).floor().max(0.0) as usize,
        ((cy + rmax).ceil().max(0.0) as usize).min(c.h),
    );
    for y in y0..y1 {
        for x in x0..x1 {
            let a = blob_alpha(x as f64 + 0.5 - cx, y as f64 + 0.5 - cy, radii, 0.0);
            if a > 0.0 {
                let p = &mut c.data[(y * c.w + x) * 3..(y * c.w + x) * 3 + 3];
                for k in 0..3 {
                    p[k] += a * (color[k] - p[k]);
                }
            }
        }
    }
}

/// Which procedural family.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Family {
    Noise,
    Gradient,
    Stripes,
    Tiles,
    Shapes,
}

fn procedural_family(rng: &mut Rng, w: usize, h: usize, fam: Family) -> Canvas {
    let mut c = Canvas::filled(w, h, random_color(rng));
    match fam {
        Family::Noise => {
            let cols = [random_color(rng), random_color(rng), random_color(rng)];
            let cell = rng.log_range(4.0, (w.max(h) as f64 / 2.0).max(8.0));
            let oct = rng.int(1, 5) as usize;
            let n = value_noise(rng, w, h, cell, oct);
            for (i, v) in n.iter().enumerate() {
                let col = if *v < 0.5 {
                    lerp3(cols[0], cols[1], *v * 2.0)
                } else {
                    lerp3(cols[1], cols[2], *v * 2.0 - 1.0)
                };
                c.data[i * 3..i * 3 + 3].copy_from_slice(&col);
            }
        }
        Family::Gradient => {
            let (a, b) = (random_color(rng), random_color(rng));
            let radial = rng.chance(0.4);
            let th = rng.range(0.0, std::f64::consts::TAU);
            let (dx, dy) = (th.cos(), th.sin());
            let (cx, cy) = (rng.range(0.0, w as f64), rng.range(0.0, h as f64));
            let diag = ((w * w + h * h) as f64).sqrt();
            for y in 0..h {
                for x in 0..w {
                    let t = if radial {
                        ((x as f64 - cx).hypot(y as f64 - cy) / diag).min(1.0)
                    } else {
                        ((x as f64 * dx + y as f64 * dy) / diag * 0.5 + 0.5).clamp(0.0, 1.0)
                    };
                    let i = (y * w + x) * 3;
                    c.data[i..i + 3].copy_from_slice(&lerp3(a, b, t as f32));
                }
            }
        }
        Family::Stripes => {
            let (a, b) = (random_color(rng), random_color(rng));
            let th = rng.range(0.0, std::f64::consts::PI);
            let (dx, dy) = (th.cos(), th.sin());
            let period = rng.log_range(4.0, 80.0);
            let duty = rng.range(0.2, 0.8);
            let soft = rng.chance(0.5);
            for y in 0..h {
                for x in 0..w {
                    let p = ((x as f64 * dx + y as f64 * dy) / period).rem_euclid(1.0);
                    let t = if soft {
                        (0.5 + 0.5 * (p * std::f64::consts::TAU).cos()) as f32
                    } else {
                        (p < duty) as u8 as f32
                    };
                    let i = (y * w + x) * 3;
                    c.data[i..i + 3].copy_from_slice(&lerp3(a, b, t));
                }
            }
        }
        Family::Tiles => {
            let size = rng.log_range(6.0, 100.0);
            let th = rng.range(0.0, std::f64::consts::FRAC_PI_2);
            let (ct, st) = (th.cos(), th.sin());
            let checker = rng.chance(0.5);
            let (a, b) = (random_color(rng), random_color(rng));
            let palette: Vec<[f32; 3]> = (0..8).map(|_| random_color(rng)).collect();
            let grout = rng
                .chance(0.5)
                .then(|| (random_color(rng), rng.range(0.03, 0.15)));
            for y in 0..h {
                for x in 0..w {
                    let u = (x as f64 * ct + y as f64 * st) / size;
                    let v = (-(x as f64) * st + y as f64 * ct) / size;
                    let (iu, iv) = (u.floor() as i64, v.floor() as i64);
                    let mut col = if checker {
                        if (iu + iv).rem_euclid(2) == 0 {
                            a
                        } else {
                            b
                        }
                    } else {
                        palette[(super::rng::mix64((iu as u64) << 32 ^ iv as u64) % 8) as usize]
                    };
                    if let Some((g, gw)) = grout {
                        if u - u.floor() < gw || v - v.floor() < gw {
                            col = g;
                        }
                    }
                    let i = (y * w + x) * 3;
                    c.data[i..i + 3].copy_from_slice(&col);
                }
            }
        }
        Family::Shapes => {
            let n = rng.int(8, 50);
            let big = w.max(h) as f64;
            for _ in 0..n {
                let r = rng.log_range(big * 0.02, big * 0.25);
                let radii = random_radii(rng, r);
                let (cx, cy) = (rng.range(0.0, w as f64), rng.range(0.0, h as f64));
                let col = random_color(rng);
                paint_blob(&mut c, cx, cy, &radii, col);
            }
        }
    }
    c
}

/// A procedural background: one family, sometimes blended with a second.
pub fn procedural(rng: &mut Rng, w: usize, h: usize) -> Canvas {
    const FAMS: [Family; 5] = [
        Family::Noise,
        Family::Gradient,
        Family::Stripes,
        Family::Tiles,
        Family::Shapes,
    ];
    let fam = FAMS[rng.index(FAMS.len())];
    let mut c = procedural_family(rng, w, h, fam);
    if rng.chance(0.5) {
        let fam = FAMS[rng.index(FAMS.len())];
        let other = procedural_family(rng, w, h, fam);
        let t = rng.range(0.2, 0.5) as f32;
        for (a, b) in c.data.iter_mut().zip(&other.data) {
            *a += t * (b - *a);
        }
    }
    c
}

/// Where backgrounds come from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BackgroundMode {
    /// Photo crops, and procedural ones with probability `procedural`.
    Mixed { procedural: f64 },
    /// Procedural only (held-out splits whose photos stay out of training).
    ProceduralOnly,
}

/// One background for an image.
pub fn make_background(
    rng: &mut Rng,
    set: &BackgroundSet,
    mode: BackgroundMode,
    w: usize,
    h: usize,
) -> Canvas {
    match mode {
        BackgroundMode::Mixed { procedural: p } if !set.photos.is_empty() && !rng.chance(p) => {
            let photo = &set.photos[rng.index(set.photos.len())];
            photo_crop(rng, photo, w, h)
        }
        _ => procedural(rng, w, h),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_stays_in_unit_range() {
        let n = value_noise(&mut Rng::new(1), 37, 23, 5.0, 4);
        assert!(n.iter().all(|v| (0.0..=1.0).contains(v)));
        assert!(n.iter().any(|v| *v < 0.45) && n.iter().any(|v| *v > 0.55));
    }

    #[test]
    fn crop_of_constant_photo_is_constant_per_channel() {
        let photo = RgbImage::from_pixel(50, 40, image::Rgb([100, 100, 100]));
        let c = photo_crop(&mut Rng::new(3), &photo, 20, 10);
        let first = [c.data[0], c.data[1], c.data[2]];
        assert!(c.data.chunks(3).all(|p| p == first));
    }
}
