//! One image: background, instances placed top-down with their occlusion
//! asked for in advance, distractors, compositing, image-level blur and
//! noise, and the BOP annotation of every instance.
//!
//! Placement goes from the top of the stack downwards: each new layer lies
//! *under* everything placed so far, so how much of it is covered is known
//! the moment it is placed and never changes afterwards. An instance asked
//! to be occluded is moved around (near an already placed layer) until
//! [`Config::occluded_range`] of its in-image silhouette is covered; a lightly
//! covered one until less than `occluded_range.0` is. Every instance keeps
//! `visib_fract ≥` [`Config::min_visib_fract`]; an instance that cannot be
//! placed so after several shapes and positions is dropped (counted in
//! [`Scene::dropped`]).

use image::{GrayImage, RgbImage};

use super::background::{blob_alpha, make_background, random_radii, BackgroundSet, Canvas};
use super::objects::ObjectSet;
use super::rng::Rng;
use super::warp::{warp_template, ColorJitter, Homography, Patch};
use super::Config;

/// What was asked of an instance's cover by the layers above it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cover {
    /// `occluded_range` of the in-image silhouette covered.
    Occluded,
    /// Less than `occluded_range.0` covered.
    Light,
}

/// One annotated instance, with BOP's `scene_gt_info` quantities.
///
/// Definitions (the BOP toolkit's `calc_gt_info.py`, no depth image here so
/// every in-image silhouette pixel is "valid"):
/// - `px_count_all`: silhouette pixels, also those outside the image;
/// - `px_count_valid`: silhouette pixels inside the image (`mask/`);
/// - `px_count_visib`: of those, the ones no layer above covers (`mask_visib/`);
/// - `visib_fract = px_count_visib / px_count_all` (truncation lowers it too);
/// - boxes `[x, y, w, h]` as `misc.calc_2d_bbox`: `x, y` the smallest pixel
///   coordinates, `w = x_max − x_min`, `h = y_max − y_min` (one less than the
///   pixel span); `bbox_obj` over the whole silhouette, not clipped (may start
///   left of or above the image, or end beyond it); `bbox_visib` over the
///   visible pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct Instance {
    pub obj_id: u32,
    /// Index into [`ObjectSet::templates`].
    pub class: usize,
    pub bbox_obj: [i64; 4],
    pub bbox_visib: [i64; 4],
    pub px_count_all: u64,
    pub px_count_valid: u64,
    pub px_count_visib: u64,
    pub visib_fract: f64,
    /// What the placement asked for.
    pub cover: Cover,
}

impl Instance {
    /// Fraction of the in-image silhouette covered by layers above
    /// (`1 − px_count_visib / px_count_valid`): the occlusion, truncation aside.
    pub fn covered(&self) -> f64 {
        if self.px_count_valid == 0 {
            0.0
        } else {
            1.0 - self.px_count_visib as f64 / self.px_count_valid as f64
        }
    }
}

/// A composed image and its annotations, instances listed top-down
/// (instance 0 is the topmost object).
#[derive(Clone, Debug)]
pub struct Scene {
    pub rgb: RgbImage,
    pub instances: Vec<Instance>,
    /// Per instance, its in-image silhouette (255 inside).
    pub masks: Vec<GrayImage>,
    /// Per instance, its visible part (255 visible).
    pub masks_visib: Vec<GrayImage>,
    /// Instances that could not be placed as asked and were left out.
    pub dropped: usize,
    /// Distractors drawn.
    pub distractors: usize,
}

/// Counts of a patch at a position against the occupancy map.
#[derive(Clone, Copy, Debug, Default)]
struct Fit {
    inside: usize,
    covered: usize,
}

fn fit(p: &Patch, occ: &[u16], w: usize, h: usize) -> Fit {
    let mut f = Fit::default();
    for py in 0..p.h {
        let y = p.y0 + py as i32;
        if y < 0 || y >= h as i32 {
            continue;
        }
        let xa = (-p.x0).max(0) as usize;
        let xb = ((w as i32 - p.x0).max(0) as usize).min(p.w);
        let sil = &p.sil[py * p.w..(py + 1) * p.w];
        let row = &occ[y as usize * w..(y as usize + 1) * w];
        for px in xa..xb {
            if sil[px] {
                f.inside += 1;
                f.covered += (row[(p.x0 + px as i32) as usize] != 0) as usize;
            }
        }
    }
    f
}

/// Marks the patch's silhouette pixels not yet owned as owned by `id`.
fn stamp(p: &Patch, occ: &mut [u16], w: usize, h: usize, id: u16) {
    for py in 0..p.h {
        let y = p.y0 + py as i32;
        if y < 0 || y >= h as i32 {
            continue;
        }
        let xa = (-p.x0).max(0) as usize;
        let xb = ((w as i32 - p.x0).max(0) as usize).min(p.w);
        for px in xa..xb {
            if p.sil[py * p.w + px] {
                let o = &mut occ[y as usize * w + (p.x0 + px as i32) as usize];
                if *o == 0 {
                    *o = id;
                }
            }
        }
    }
}

/// Alpha-blends a premultiplied patch over the canvas.
fn blend(c: &mut Canvas, p: &Patch) {
    for py in 0..p.h {
        let y = p.y0 + py as i32;
        if y < 0 || y >= c.h as i32 {
            continue;
        }
        let xa = (-p.x0).max(0) as usize;
        let xb = ((c.w as i32 - p.x0).max(0) as usize).min(p.w);
        for px in xa..xb {
            let s = p.rgba[py * p.w + px];
            if s[3] <= 0.0 {
                continue;
            }
            let i = (y as usize * c.w + (p.x0 + px as i32) as usize) * 3;
            let d = &mut c.data[i..i + 3];
            for k in 0..3 {
                d[k] = s[k] + (1.0 - s[3]) * d[k];
            }
        }
    }
}

/// Separable Gaussian blur of the canvas (edge pixels repeated).
fn gaussian_blur(c: &mut Canvas, sigma: f64) {
    let r = (sigma * 3.0).ceil().max(1.0) as i64;
    let k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let s: f32 = k.iter().sum();
    let k: Vec<f32> = k.iter().map(|v| v / s).collect();
    let (w, h) = (c.w as i64, c.h as i64);
    let mut tmp = vec![0.0f32; c.data.len()];
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0.0f32; 3];
            for (j, kv) in k.iter().enumerate() {
                let xx = (x + j as i64 - r).clamp(0, w - 1);
                let i = ((y * w + xx) * 3) as usize;
                for (a, v) in acc.iter_mut().zip(&c.data[i..i + 3]) {
                    *a += kv * v;
                }
            }
            let o = ((y * w + x) * 3) as usize;
            tmp[o..o + 3].copy_from_slice(&acc);
        }
    }
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0.0f32; 3];
            for (j, kv) in k.iter().enumerate() {
                let yy = (y + j as i64 - r).clamp(0, h - 1);
                let i = ((yy * w + x) * 3) as usize;
                for (a, v) in acc.iter_mut().zip(&tmp[i..i + 3]) {
                    *a += kv * v;
                }
            }
            let o = ((y * w + x) * 3) as usize;
            c.data[o..o + 3].copy_from_slice(&acc);
        }
    }
}

/// Rounds to 8 bits adding zero-mean noise of standard deviation `sigma`
/// (a sum of four uniforms: close to Gaussian, one random draw per sample).
fn quantize_with_noise(c: &Canvas, rng: &mut Rng, sigma: f32) -> RgbImage {
    let scale = sigma * 3f32.sqrt() / 65535.0;
    let buf = c
        .data
        .iter()
        .map(|v| {
            let n = if sigma > 0.0 {
                let r = rng.next_u64();
                let s = (r & 0xFFFF) + ((r >> 16) & 0xFFFF) + ((r >> 32) & 0xFFFF) + (r >> 48);
                // Sum of 4 U(0, 65535): mean 131070, sd 65535·sqrt(4/12).
                (s as f32 - 131_070.0) * scale
            } else {
                0.0
            };
            (v + n).round().clamp(0.0, 255.0) as u8
        })
        .collect();
    RgbImage::from_raw(c.w as u32, c.h as u32, buf).expect("size matches")
}

/// The warped patch of one instance of `class`: scale, in-plane rotation,
/// flip, mild perspective and colour jitter drawn from `cfg`.
fn instance_patch(rng: &mut Rng, cfg: &Config, objects: &ObjectSet, class: usize) -> Option<Patch> {
    let t = &objects.templates[class];
    let (tw, th) = (t.pyramid.width() as f64, t.pyramid.height() as f64);
    let short = cfg.width.min(cfg.height) as f64;
    let size = rng.log_range(
        cfg.min_size_px,
        (cfg.max_size_frac * short).max(cfg.min_size_px + 1e-6),
    );
    let s = size / tw.max(th);
    let th_rad = rng.range(-cfg.rotation_deg, cfg.rotation_deg).to_radians();
    let flip = rng.chance(cfg.flip_prob);
    let (ct, st) = (th_rad.cos(), th_rad.sin());
    let src = [[0.0, 0.0], [tw, 0.0], [tw, th], [0.0, th]];
    let jit = cfg.perspective * size;
    let mut dst = [[0.0; 2]; 4];
    for (d, [x, y]) in dst.iter_mut().zip(src) {
        let mut u = (x - tw / 2.0) * s;
        let v = (y - th / 2.0) * s;
        if flip {
            u = -u;
        }
        *d = [
            ct * u - st * v + rng.range(-jit, jit),
            st * u + ct * v + rng.range(-jit, jit),
        ];
    }
    let h = Homography::from_quads(&src, &dst)?;
    let b = rng.range(cfg.brightness.0, cfg.brightness.1) as f32;
    let g = cfg.channel_gain as f32;
    let jitter = ColorJitter {
        gain: [0; 3].map(|_| b * (1.0 + g * rng.range(-1.0, 1.0) as f32)),
        bias: rng.range(-cfg.color_bias, cfg.color_bias) as f32,
        saturation: rng.range(cfg.saturation.0, cfg.saturation.1) as f32,
    };
    let p = warp_template(&t.pyramid, &h, &jitter)?;
    (p.sil_count > 0).then_some(p)
}

/// A distractor: a random blob filled with a flat colour, noise, stripes,
/// a small texture patch of a template or a patch of a background photo.
/// Never a whole object, so it never looks like an unannotated instance.
fn distractor_patch(
    rng: &mut Rng,
    cfg: &Config,
    objects: &ObjectSet,
    bgs: &BackgroundSet,
) -> Patch {
    let short = cfg.width.min(cfg.height) as f64;
    let size = rng.log_range(
        cfg.min_size_px,
        (cfg.max_size_frac * short * 0.8).max(cfg.min_size_px + 1e-6),
    );
    let r = size / 2.0;
    let radii = random_radii(rng, r);
    let n = (2.0 * r).ceil() as usize + 3;
    let c = n as f64 / 2.0;
    let base = [
        rng.range(0.0, 255.0) as f32,
        rng.range(0.0, 255.0) as f32,
        rng.range(0.0, 255.0) as f32,
    ];
    let other = [
        rng.range(0.0, 255.0) as f32,
        rng.range(0.0, 255.0) as f32,
        rng.range(0.0, 255.0) as f32,
    ];
    let kind = rng.index(5);
    // Texture sources: a window of a template (≤ 40% of its side) or a photo.
    let tex_t = &objects.templates[rng.index(objects.templates.len())];
    let (tw, th) = (tex_t.pyramid.width() as f64, tex_t.pyramid.height() as f64);
    let win = rng.range(0.15, 0.4) * tw.min(th);
    let (wx, wy) = (rng.range(0.0, tw - win), rng.range(0.0, th - win));
    let photo = (!bgs.photos.is_empty()).then(|| &bgs.photos[rng.index(bgs.photos.len())]);
    let (phx, phy) = photo.map_or((0.0, 0.0), |p| {
        (
            rng.range(0.0, (p.width() as f64 - n as f64).max(0.0)),
            rng.range(0.0, (p.height() as f64 - n as f64).max(0.0)),
        )
    });
    let stripe = (
        rng.range(0.0, std::f64::consts::PI),
        rng.log_range(3.0, 30.0),
    );
    let noise = if kind == 1 {
        let cell = rng.log_range(3.0, 20.0);
        super::background::value_noise(rng, n, n, cell, 3)
    } else {
        Vec::new()
    };
    let (l0, lw, lh) = tex_t.pyramid.level(0);
    let mut rgba = vec![[0.0f32; 4]; n * n];
    let mut sil = vec![false; n * n];
    let mut count = 0;
    for y in 0..n {
        for x in 0..n {
            let a = blob_alpha(x as f64 + 0.5 - c, y as f64 + 0.5 - c, &radii, r);
            if a <= 0.0 {
                continue;
            }
            let col = match kind {
                0 => base,
                1 => {
                    let t = noise[y * n + x];
                    [0, 1, 2].map(|k| base[k] + t * (other[k] - base[k]))
                }
                2 => {
                    let p = ((x as f64 * stripe.0.cos() + y as f64 * stripe.0.sin()) / stripe.1)
                        .rem_euclid(1.0);
                    if p < 0.5 {
                        base
                    } else {
                        other
                    }
                }
                4 if photo.is_some() => {
                    let ph = photo.expect("checked");
                    let px = ph.get_pixel(
                        ((phx as usize + x) as u32).min(ph.width() - 1),
                        ((phy as usize + y) as u32).min(ph.height() - 1),
                    );
                    [px[0] as f32, px[1] as f32, px[2] as f32]
                }
                _ => {
                    let u = wx + (x as f64 + 0.5) / n as f64 * win;
                    let v = wy + (y as f64 + 0.5) / n as f64 * win;
                    let p = super::warp::sample(l0, lw, lh, u, v);
                    if p[3] > 0.5 {
                        [p[0] / p[3], p[1] / p[3], p[2] / p[3]]
                    } else {
                        base
                    }
                }
            };
            rgba[y * n + x] = [col[0] * a, col[1] * a, col[2] * a, a];
            if a >= 0.5 {
                sil[y * n + x] = true;
                count += 1;
            }
        }
    }
    Patch {
        x0: 0,
        y0: 0,
        w: n,
        h: n,
        rgba,
        sil,
        sil_count: count,
    }
}

/// A centre near an already placed layer (so that it covers the new one).
fn near(rng: &mut Rng, anchor: &Patch, p: &Patch) -> (i32, i32) {
    let (ax, ay) = anchor.center();
    let th = rng.range(0.0, std::f64::consts::TAU);
    let r = rng.range(0.0, 1.0);
    let ex = (anchor.w + p.w) as f64 / 2.0;
    let ey = (anchor.h + p.h) as f64 / 2.0;
    (
        (ax as f64 + th.cos() * r * ex) as i32,
        (ay as f64 + th.sin() * r * ey) as i32,
    )
}

/// `round(x)` up or down at random so that the expected value is `x`.
fn stochastic_round(rng: &mut Rng, x: f64) -> usize {
    let f = x.floor();
    (f as usize) + rng.chance(x - f) as usize
}

/// Tries per shape when looking for a position, and shapes per instance.
const POSITION_TRIES: usize = 30;
const SHAPE_TRIES: usize = 4;

/// Composes one image from `rng` (see the module docs).
pub fn compose(rng: &mut Rng, cfg: &Config, objects: &ObjectSet, bgs: &BackgroundSet) -> Scene {
    let (w, h) = (cfg.width as usize, cfg.height as usize);
    let mut canvas = make_background(rng, bgs, cfg.background, w, h);
    let n_obj = rng.int(
        cfg.objects_per_image.0 as i64,
        cfg.objects_per_image.1 as i64,
    ) as usize;
    let n_dis = rng.int(cfg.distractors.0 as i64, cfg.distractors.1 as i64) as usize;
    // Covers asked of the objects, top one light; the others get the asked
    // share of occluded ones (rounded at random so the mean is exact).
    let mut covers = vec![Cover::Light; n_obj];
    if n_obj > 1 {
        let k = stochastic_round(rng, cfg.occluded * (n_obj - 1) as f64).min(n_obj - 1);
        let mut idx: Vec<usize> = (1..n_obj).collect();
        rng.shuffle(&mut idx);
        for &i in &idx[..k] {
            covers[i] = Cover::Occluded;
        }
    }
    // Stack order, top-down: objects in `covers` order, distractors anywhere.
    let mut slots: Vec<Option<usize>> = (0..n_obj)
        .map(Some)
        .chain((0..n_dis).map(|_| None))
        .collect();
    let mut positions: Vec<usize> = (0..slots.len()).collect();
    rng.shuffle(&mut positions);
    let dis_pos: Vec<usize> = positions[..n_dis].to_vec();
    let mut next_obj = 0;
    for (i, s) in slots.iter_mut().enumerate() {
        if dis_pos.contains(&i) {
            *s = None;
        } else {
            *s = Some(next_obj);
            next_obj += 1;
        }
    }

    let mut occ = vec![0u16; w * h];
    // Placed layers, top-down, with the object's class when annotated.
    let mut layers: Vec<(Patch, Option<(usize, Cover)>)> = Vec::new();
    let mut dropped = 0;
    let (lo, hi) = cfg.occluded_range;
    for slot in slots {
        match slot {
            None => {
                let mut p = distractor_patch(rng, cfg, objects, bgs);
                let (cx, cy) = if !layers.is_empty() && rng.chance(0.6) {
                    {
                        let a = rng.index(layers.len());
                        near(rng, &layers[a].0, &p)
                    }
                } else {
                    (
                        rng.int(0, w as i64 - 1) as i32,
                        rng.int(0, h as i64 - 1) as i32,
                    )
                };
                p.center_at(cx, cy);
                stamp(&p, &mut occ, w, h, layers.len() as u16 + 1);
                layers.push((p, None));
            }
            Some(k) => {
                let cover = if layers.is_empty() {
                    Cover::Light
                } else {
                    covers[k]
                };
                let mut placed = None;
                'shapes: for _ in 0..SHAPE_TRIES {
                    let class = rng.index(objects.templates.len());
                    let Some(mut p) = instance_patch(rng, cfg, objects, class) else {
                        continue;
                    };
                    for _ in 0..POSITION_TRIES {
                        let (cx, cy) = match cover {
                            Cover::Occluded => {
                                let a = rng.index(layers.len());
                                near(rng, &layers[a].0, &p)
                            }
                            Cover::Light => (
                                rng.int(0, w as i64 - 1) as i32,
                                rng.int(0, h as i64 - 1) as i32,
                            ),
                        };
                        p.center_at(cx, cy);
                        let f = fit(&p, &occ, w, h);
                        if f.inside == 0
                            || (f.inside as f64) < cfg.min_in_image * p.sil_count as f64
                        {
                            continue;
                        }
                        let visib = (f.inside - f.covered) as f64 / p.sil_count as f64;
                        let cov = f.covered as f64 / f.inside as f64;
                        let ok = match cover {
                            Cover::Occluded => (lo..=hi).contains(&cov),
                            Cover::Light => cov < lo,
                        };
                        if ok && visib >= cfg.min_visib_fract {
                            placed = Some((p, class));
                            break 'shapes;
                        }
                    }
                }
                match placed {
                    Some((p, class)) => {
                        stamp(&p, &mut occ, w, h, layers.len() as u16 + 1);
                        layers.push((p, Some((class, cover))));
                    }
                    None => dropped += 1,
                }
            }
        }
    }

    for (p, _) in layers.iter().rev() {
        blend(&mut canvas, p);
    }
    if rng.chance(cfg.blur_prob) {
        let sigma = rng.range(cfg.blur_sigma.0, cfg.blur_sigma.1);
        if sigma > 0.05 {
            gaussian_blur(&mut canvas, sigma);
        }
    }
    let noise = rng.range(0.0, cfg.noise_sigma_max) as f32;
    let rgb = quantize_with_noise(&canvas, rng, noise);

    let mut instances = Vec::new();
    let mut masks = Vec::new();
    let mut masks_visib = Vec::new();
    for (li, (p, what)) in layers.iter().enumerate() {
        let Some((class, cover)) = *what else {
            continue;
        };
        let id = li as u16 + 1;
        let mut mask = GrayImage::new(w as u32, h as u32);
        let mut mvis = GrayImage::new(w as u32, h as u32);
        let (mut valid, mut visib) = (0u64, 0u64);
        let (mut ob, mut vb) = (
            [i64::MAX, i64::MAX, i64::MIN, i64::MIN],
            [i64::MAX, i64::MAX, i64::MIN, i64::MIN],
        );
        let grow = |b: &mut [i64; 4], x: i64, y: i64| {
            b[0] = b[0].min(x);
            b[1] = b[1].min(y);
            b[2] = b[2].max(x);
            b[3] = b[3].max(y);
        };
        for py in 0..p.h {
            for px in 0..p.w {
                if !p.sil[py * p.w + px] {
                    continue;
                }
                let (x, y) = (p.x0 as i64 + px as i64, p.y0 as i64 + py as i64);
                grow(&mut ob, x, y);
                if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                    continue;
                }
                valid += 1;
                mask.put_pixel(x as u32, y as u32, image::Luma([255]));
                if occ[y as usize * w + x as usize] == id {
                    visib += 1;
                    mvis.put_pixel(x as u32, y as u32, image::Luma([255]));
                    grow(&mut vb, x, y);
                }
            }
        }
        let to_xywh = |b: [i64; 4]| {
            if b[0] > b[2] {
                [-1; 4]
            } else {
                [b[0], b[1], b[2] - b[0], b[3] - b[1]]
            }
        };
        let all = p.sil_count as u64;
        instances.push(Instance {
            obj_id: objects.templates[class].obj_id,
            class,
            bbox_obj: if visib > 0 { to_xywh(ob) } else { [-1; 4] },
            bbox_visib: to_xywh(vb),
            px_count_all: all,
            px_count_valid: valid,
            px_count_visib: visib,
            visib_fract: if all > 0 {
                visib as f64 / all as f64
            } else {
                0.0
            },
            cover,
        });
        masks.push(mask);
        masks_visib.push(mvis);
    }
    Scene {
        rgb,
        instances,
        masks,
        masks_visib,
        dropped,
        distractors: n_dis,
    }
}
