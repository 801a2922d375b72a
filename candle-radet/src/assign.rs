//! Label assignment for training: which grid cells learn which box.
//!
//! [`visibility_sampling`] is RADet's sampler (the official
//! `LabelAssignment` pipeline step): positives are *drawn* from the cells of
//! a box with probability proportional to the box's visibility map, so they
//! land on the visible, rigid part of the object instead of its geometric
//! centre (which an occluder may cover). [`center_sampling`] is the FCOS
//! baseline it replaces: every cell within 1.5 strides of the box centre.
//!
//! Both return one entry per cell over all levels, in grid-point order
//! (level by level, row-major, point `(i·stride, j·stride)`): the assigned
//! ground truth (1-based; 0 = ignored; −1 = negative) and the loss weight.

use crate::error::{Error, Result};
pub use crate::visibility::Rng;

/// Upper end of the last level's range (the official `INF`).
pub const INF: f32 = 1e8;

/// Clip of cell visibilities before sampling (the official `EPS`).
pub const EPS: f32 = 1e-8;

/// The grid points of all levels, in the network's output order.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    /// `(x, y)` of each cell's grid point, in image pixels.
    pub points: Vec<[f32; 2]>,
    /// The level of each cell (index into `strides`).
    pub level: Vec<usize>,
    /// Stride of each level.
    pub strides: Vec<usize>,
    /// `(feat_h, feat_w)` of each level: `(⌈h/stride⌉, ⌈w/stride⌉)`.
    pub sizes: Vec<(usize, usize)>,
}

impl Grid {
    /// The grid of an `img_h`x`img_w` (resized, unpadded) image, as the
    /// official assigner builds it from `img_shape`.
    ///
    /// ```
    /// use candle_radet::assign::Grid;
    /// let g = Grid::new(480, 640, &[8, 16, 32, 64, 128]).unwrap();
    /// assert_eq!(g.sizes[0], (60, 80));
    /// assert_eq!(g.points.len(), 60 * 80 + 30 * 40 + 15 * 20 + 8 * 10 + 4 * 5);
    /// assert_eq!(g.points[1], [8.0, 0.0]);
    /// ```
    pub fn new(img_h: usize, img_w: usize, strides: &[usize]) -> Result<Self> {
        if img_h == 0 || img_w == 0 {
            return Err(Error::EmptyCrop {
                what: "image for label assignment",
                h: img_h,
                w: img_w,
            });
        }
        if strides.is_empty() || strides.contains(&0) {
            return Err(Error::Assign(format!(
                "strides must be non-empty and positive, got {strides:?}"
            )));
        }
        let mut g = Grid {
            points: Vec::new(),
            level: Vec::new(),
            strides: strides.to_vec(),
            sizes: Vec::new(),
        };
        for (l, &s) in strides.iter().enumerate() {
            let (fh, fw) = (img_h.div_ceil(s), img_w.div_ceil(s));
            let pts = crate::boxes::anchors::grid_points(fh, fw, s);
            g.level.extend(std::iter::repeat_n(l, pts.len()));
            g.points.extend(pts);
            g.sizes.push((fh, fw));
        }
        Ok(g)
    }

    /// Number of cells over all levels.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when there are no cells.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Settings of both samplers (official defaults of the released configs).
#[derive(Debug, Clone, PartialEq)]
pub struct AssignConfig {
    /// Strides of the levels.
    pub strides: Vec<usize>,
    /// Per level, the range of `max(l, t, r, b)` a cell may regress (inclusive).
    pub ranges: Vec<(f32, f32)>,
    /// Cells with visibility ≤ `threshold · max` are negatives (0.2 in the
    /// released configs, 0.25 in the paper).
    pub threshold: f32,
    /// Positive draws per box.
    pub k: usize,
    /// With fewer than `k` non-negative cells, draw `k` with replacement
    /// (the released `balance_sample=True`); otherwise take each once.
    pub balance: bool,
    /// Centre sampling radius, in strides.
    pub center_radius: f32,
}

impl Default for AssignConfig {
    fn default() -> Self {
        Self {
            strides: vec![8, 16, 32, 64, 128],
            ranges: vec![
                (-1.0, 64.0),
                (64.0, 128.0),
                (128.0, 256.0),
                (256.0, 512.0),
                (512.0, INF),
            ],
            threshold: 0.2,
            k: 10,
            balance: true,
            center_radius: 1.5,
        }
    }
}

impl AssignConfig {
    fn validate(&self) -> Result<()> {
        if self.strides.len() != self.ranges.len() {
            return Err(Error::Assign(format!(
                "{} strides but {} regress ranges",
                self.strides.len(),
                self.ranges.len()
            )));
        }
        if !(0.0..1.0).contains(&self.threshold) {
            return Err(Error::Assign(format!(
                "threshold must be in [0, 1), got {}",
                self.threshold
            )));
        }
        if !(self.center_radius.is_finite() && self.center_radius > 0.0) {
            return Err(Error::Assign(format!(
                "centre sampling radius must be positive, got {}",
                self.center_radius
            )));
        }
        Ok(())
    }
}

/// Per-cell result of a sampler.
#[derive(Debug, Clone, PartialEq)]
pub struct Assignment {
    /// 1-based index of the assigned box; 0 = ignored; −1 = negative.
    pub gt: Vec<i64>,
    /// Loss weight: draw count for positives, 0 for ignored, 1 for negatives.
    pub weight: Vec<f32>,
    /// The visibility of each positive cell under its box's map (0 elsewhere;
    /// for drawing and inspection).
    pub visibility: Vec<f32>,
}

impl Assignment {
    /// Indices of the cells assigned to box `g` (0-based).
    pub fn positives_of(&self, g: usize) -> Vec<usize> {
        let want = g as i64 + 1;
        (0..self.gt.len()).filter(|&i| self.gt[i] == want).collect()
    }
}

fn check_boxes(boxes: &[[f32; 4]], img_h: usize, img_w: usize) -> Result<()> {
    for (index, b) in boxes.iter().enumerate() {
        let bad = |reason: &str| Error::BadBox {
            index,
            bbox: *b,
            img_w,
            img_h,
            reason: reason.to_string(),
        };
        if b.iter().any(|v| !v.is_finite()) {
            return Err(bad("coordinates must be finite"));
        }
        if b[2] <= b[0] || b[3] <= b[1] {
            return Err(bad("empty or inverted (need x2 > x1 and y2 > y1)"));
        }
    }
    Ok(())
}

/// `(l, t, r, b)` distances of point `p` to box `b`, in f32 as the official numpy code.
#[inline]
fn ltrb(p: [f32; 2], b: &[f32; 4]) -> [f32; 4] {
    [p[0] - b[0], p[1] - b[1], b[2] - p[0], b[3] - p[1]]
}

#[inline]
fn in_range(d: &[f32; 4], range: (f32, f32)) -> bool {
    let mx = d[0].max(d[1]).max(d[2]).max(d[3]);
    mx >= range.0 && mx <= range.1
}

/// RADet's visibility-guided positive sampling.
///
/// `maps[g]` is box `g`'s visibility map over the whole `img_h`x`img_w`
/// image, row-major (see [`crate::visibility::boxmap`]). For each box, from
/// the smallest area up, the candidates are the cells strictly inside it
/// (`min(l, t, r, b) > 0.01`) whose `max(l, t, r, b)` is in their level's
/// range and which no smaller box has claimed (as positive or ignored);
/// cells with visibility > `threshold · max` are non-negative, `k` of them
/// are drawn ∝ visibility and weighted by their draw count, the other
/// non-negatives are ignored.
///
/// ```
/// use candle_radet::assign::{visibility_sampling, AssignConfig, Grid, Rng};
/// let (h, w) = (64, 64);
/// let cfg = AssignConfig::default();
/// let grid = Grid::new(h, w, &cfg.strides).unwrap();
/// let boxes = [[4.0, 4.0, 60.0, 60.0]];
/// let map = vec![1.0f32; h * w];
/// let a = visibility_sampling(&grid, &boxes, &[&map[..]], h, w, &cfg, &mut Rng::new(0)).unwrap();
/// let drawn: f32 = (0..grid.len()).filter(|&i| a.gt[i] == 1).map(|i| a.weight[i]).sum();
/// assert_eq!(drawn, 10.0);
/// ```
pub fn visibility_sampling(
    grid: &Grid,
    boxes: &[[f32; 4]],
    maps: &[&[f32]],
    img_h: usize,
    img_w: usize,
    cfg: &AssignConfig,
    rng: &mut Rng,
) -> Result<Assignment> {
    cfg.validate()?;
    check_grid(grid, cfg)?;
    check_boxes(boxes, img_h, img_w)?;
    if maps.len() != boxes.len() {
        return Err(Error::Assign(format!(
            "{} boxes but {} visibility maps",
            boxes.len(),
            maps.len()
        )));
    }
    for (index, m) in maps.iter().enumerate() {
        if m.len() != img_h * img_w {
            return Err(Error::MaskSize {
                index,
                what: "visibility map",
                got: format!("{} values", m.len()),
                img_w,
                img_h,
            });
        }
    }
    let n = grid.len();
    let mut gt = vec![-1i64; n];
    let mut weight = vec![1.0f32; n];
    let mut vis_out = vec![0.0f32; n];

    // Pixel of each grid point (truncation, as `astype(int64)`), clamped
    // defensively: grid points of `Grid::new` are always inside the image.
    let pix: Vec<usize> = grid
        .points
        .iter()
        .map(|p| {
            let x = (p[0].max(0.0) as usize).min(img_w - 1);
            let y = (p[1].max(0.0) as usize).min(img_h - 1);
            y * img_w + x
        })
        .collect();

    let areas: Vec<f32> = boxes
        .iter()
        .map(|b| (b[2] - b[0]) * (b[3] - b[1]))
        .collect();
    let mut order: Vec<usize> = (0..boxes.len()).collect();
    order.sort_by(|&a, &b| areas[a].total_cmp(&areas[b])); // stable, like Python's sorted

    let mut cand = Vec::new();
    let mut pro = Vec::new();
    for g in order {
        let b = &boxes[g];
        cand.clear();
        pro.clear();
        for i in 0..n {
            if gt[i] != -1 {
                continue;
            }
            let d = ltrb(grid.points[i], b);
            let mn = d[0].min(d[1]).min(d[2]).min(d[3]);
            if mn > 0.01 && in_range(&d, cfg.ranges[grid.level[i]]) {
                cand.push(i);
                pro.push(maps[g][pix[i]].max(EPS));
            }
        }
        if cand.is_empty() {
            continue;
        }
        let mx = pro.iter().cloned().fold(f32::MIN, f32::max);
        // numpy 1.x: python float × float32 scalar is f64, compared with the
        // f32 array after rounding back to f32.
        let thr = (cfg.threshold as f64 * mx as f64) as f32;
        let (non_neg, nn_pro): (Vec<usize>, Vec<f32>) = cand
            .iter()
            .zip(&pro)
            .filter(|(_, &p)| p > thr)
            .map(|(&i, &p)| (i, p))
            .unzip();
        if non_neg.is_empty() {
            continue;
        }
        let counts = draw(&nn_pro, cfg.k, cfg.balance, rng);
        for ((&cell, &c), &p) in non_neg.iter().zip(&counts).zip(&nn_pro) {
            if c > 0 {
                gt[cell] = g as i64 + 1;
                weight[cell] = c as f32;
                vis_out[cell] = p;
            } else {
                gt[cell] = 0;
                weight[cell] = 0.0;
            }
        }
    }
    Ok(Assignment {
        gt,
        weight,
        visibility: vis_out,
    })
}

/// A visible mask as a visibility map (the released configs'
/// `GenerateDistanceMap(with_gt_mask=True)`): 1 where visible, 0 elsewhere.
///
/// The official loader reads a BOP `mask_visib` PNG as `(png / 255)` cast to
/// `uint8` (255 → 1, anything else → 0) and hands those 0/1 masks to the
/// sampler unchanged, which clips cell values at [`EPS`]: a box whose mask
/// misses every candidate cell still draws its `k` positives, uniformly.
/// Here any non-zero value is visible (the [`crate::train::TrainSample`]
/// contract), the same for 0/255 and 0/1 masks.
///
/// ```
/// assert_eq!(candle_radet::assign::mask_visibility(&[0, 255, 1, 0]), vec![0.0, 1.0, 1.0, 0.0]);
/// ```
pub fn mask_visibility(mask: &[u8]) -> Vec<f32> {
    mask.iter()
        .map(|&v| if v != 0 { 1.0 } else { 0.0 })
        .collect()
}

/// [`visibility_sampling`] with each box's visible mask (`img_h`x`img_w`,
/// row-major, non-zero = visible) as its visibility map.
///
/// ```
/// use candle_radet::assign::{mask_sampling, AssignConfig, Grid, Rng};
/// let (h, w) = (64, 64);
/// let cfg = AssignConfig::default();
/// let grid = Grid::new(h, w, &cfg.strides).unwrap();
/// // Only the left half of the box is visible: positives land there.
/// let mask: Vec<u8> = (0..h * w).map(|i| if i % w < 32 { 255 } else { 0 }).collect();
/// let a = mask_sampling(&grid, &[[4.0, 4.0, 60.0, 60.0]], &[&mask[..]], h, w, &cfg, &mut Rng::new(0)).unwrap();
/// assert!(a.positives_of(0).iter().all(|&i| grid.points[i][0] < 32.0));
/// ```
pub fn mask_sampling(
    grid: &Grid,
    boxes: &[[f32; 4]],
    masks: &[&[u8]],
    img_h: usize,
    img_w: usize,
    cfg: &AssignConfig,
    rng: &mut Rng,
) -> Result<Assignment> {
    if masks.len() != boxes.len() {
        return Err(Error::Assign(format!(
            "{} boxes but {} masks",
            boxes.len(),
            masks.len()
        )));
    }
    for (index, m) in masks.iter().enumerate() {
        if m.len() != img_h * img_w {
            return Err(Error::MaskSize {
                index,
                what: "mask",
                got: format!("{} values", m.len()),
                img_w,
                img_h,
            });
        }
    }
    let maps: Vec<Vec<f32>> = masks.iter().map(|m| mask_visibility(m)).collect();
    let refs: Vec<&[f32]> = maps.iter().map(|m| &m[..]).collect();
    visibility_sampling(grid, boxes, &refs, img_h, img_w, cfg, rng)
}

fn check_grid(grid: &Grid, cfg: &AssignConfig) -> Result<()> {
    if grid.points.len() != grid.level.len() {
        return Err(Error::Assign(format!(
            "grid has {} points but {} level indices",
            grid.points.len(),
            grid.level.len()
        )));
    }
    if let Some(&l) = grid.level.iter().find(|&&l| l >= cfg.ranges.len()) {
        return Err(Error::Assign(format!(
            "grid level {l} has no regress range ({} configured)",
            cfg.ranges.len()
        )));
    }
    Ok(())
}

/// Draw counts per non-negative cell, as the official `random_sample`:
/// `k` draws ∝ `pro` without replacement when there are at least `k` cells
/// (numpy's algorithm for `choice(replace=False, p=…)`), with replacement
/// when there are fewer and `balance` is set, else every cell once.
fn draw(pro: &[f32], k: usize, balance: bool, rng: &mut Rng) -> Vec<u32> {
    let n = pro.len();
    let mut counts = vec![0u32; n];
    if n == 0 || k == 0 {
        return counts;
    }
    // sample_pro = pro / sum(pro), in f32 as the official code.
    let sum: f32 = pro.iter().sum();
    let p: Vec<f64> = pro.iter().map(|&v| (v / sum) as f64).collect();
    if n < k {
        if !balance {
            counts.iter_mut().for_each(|c| *c = 1);
            return counts;
        }
        let cdf = cdf_of(&p);
        for _ in 0..k {
            counts[search_right(&cdf, rng.next_f64())] += 1;
        }
        return counts;
    }
    // numpy: repeatedly draw the missing number of samples from the
    // renormalised cdf of the not-yet-chosen cells, keeping new uniques in
    // order of first appearance.
    let mut p = p;
    let mut chosen = 0;
    let mut batch = Vec::new();
    while chosen < k {
        let cdf = cdf_of(&p);
        batch.clear();
        for _ in 0..(k - chosen) {
            let j = search_right(&cdf, rng.next_f64());
            if counts[j] == 0 && !batch.contains(&j) {
                batch.push(j);
            }
        }
        for &j in &batch {
            counts[j] = 1;
            p[j] = 0.0;
        }
        chosen += batch.len();
    }
    counts
}

fn cdf_of(p: &[f64]) -> Vec<f64> {
    let mut acc = 0.0;
    let mut cdf: Vec<f64> = p
        .iter()
        .map(|&v| {
            acc += v;
            acc
        })
        .collect();
    let last = *cdf.last().unwrap();
    if last > 0.0 {
        cdf.iter_mut().for_each(|v| *v /= last);
    }
    cdf
}

/// First index whose cdf value is > u (numpy `searchsorted(side='right')`),
/// clamped to the last cell.
fn search_right(cdf: &[f64], u: f64) -> usize {
    cdf.partition_point(|&c| c <= u).min(cdf.len() - 1)
}

/// FCOS centre sampling, the baseline: a cell is positive for a box when its
/// grid point lies strictly inside both the box and the square of radius
/// `center_radius · stride` around the box centre (clipped to the box), and
/// `max(l, t, r, b)` is in its level's range; among several such boxes the
/// smallest area wins (first index on ties). All other cells are negatives;
/// every weight is 1.
///
/// ```
/// use candle_radet::assign::{center_sampling, AssignConfig, Grid};
/// let cfg = AssignConfig::default();
/// let grid = Grid::new(64, 64, &cfg.strides).unwrap();
/// let a = center_sampling(&grid, &[[4.0, 4.0, 60.0, 60.0]], 64, 64, &cfg).unwrap();
/// // Level 0 (stride 8): the 3x3 cells within 12 px of the centre (32, 32).
/// assert_eq!(a.positives_of(0).len(), 9);
/// ```
pub fn center_sampling(
    grid: &Grid,
    boxes: &[[f32; 4]],
    img_h: usize,
    img_w: usize,
    cfg: &AssignConfig,
) -> Result<Assignment> {
    cfg.validate()?;
    check_grid(grid, cfg)?;
    check_boxes(boxes, img_h, img_w)?;
    let n = grid.len();
    let mut gt = vec![-1i64; n];
    let areas: Vec<f32> = boxes
        .iter()
        .map(|b| (b[2] - b[0]) * (b[3] - b[1]))
        .collect();
    for (i, out) in gt.iter_mut().enumerate() {
        let p = grid.points[i];
        let stride = grid.strides[grid.level[i]] as f32 * cfg.center_radius;
        let mut best: Option<(f32, usize)> = None;
        for (g, b) in boxes.iter().enumerate() {
            let (cx, cy) = ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0);
            let (xmin, ymin) = (cx - stride, cy - stride);
            let (xmax, ymax) = (cx + stride, cy + stride);
            let cb = [
                if xmin > b[0] { xmin } else { b[0] },
                if ymin > b[1] { ymin } else { b[1] },
                if xmax > b[2] { b[2] } else { xmax },
                if ymax > b[3] { b[3] } else { ymax },
            ];
            let d = ltrb(p, &cb);
            if d[0].min(d[1]).min(d[2]).min(d[3]) <= 0.0 {
                continue;
            }
            if !in_range(&ltrb(p, b), cfg.ranges[grid.level[i]]) {
                continue;
            }
            if best.is_none_or(|(a, _)| areas[g] < a) {
                best = Some((areas[g], g));
            }
        }
        if let Some((_, g)) = best {
            *out = g as i64 + 1;
        }
    }
    Ok(Assignment {
        gt,
        weight: vec![1.0; n],
        visibility: vec![0.0; n],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draw_without_replacement_is_exactly_k_distinct() {
        let mut rng = Rng::new(3);
        let pro: Vec<f32> = (0..50).map(|i| 0.1 + i as f32).collect();
        for _ in 0..100 {
            let c = draw(&pro, 10, true, &mut rng);
            assert_eq!(c.iter().sum::<u32>(), 10);
            assert!(c.iter().all(|&v| v <= 1));
        }
    }

    #[test]
    fn draw_with_replacement_when_few() {
        let mut rng = Rng::new(4);
        let c = draw(&[1.0, 2.0, 3.0], 10, true, &mut rng);
        assert_eq!(c.iter().sum::<u32>(), 10);
        assert_eq!(draw(&[1.0, 2.0, 3.0], 10, false, &mut rng), vec![1, 1, 1]);
    }

    #[test]
    fn draw_follows_probabilities() {
        // Cell 1 has 9x the weight of cell 0: with replacement it should be
        // drawn about 90% of the time.
        let mut rng = Rng::new(5);
        let mut tot = [0u32; 2];
        for _ in 0..2000 {
            let c = draw(&[1.0, 9.0], 10, true, &mut rng);
            tot[0] += c[0];
            tot[1] += c[1];
        }
        let frac = tot[1] as f64 / (tot[0] + tot[1]) as f64;
        assert!((frac - 0.9).abs() < 0.01, "{frac}");
    }
}
