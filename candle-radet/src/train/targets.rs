//! Per-cell training targets from a sampler's [`Assignment`], as the
//! official `RADetHead._get_target_single` builds them: labels, TBLR box
//! targets and loss weights, with each cell's anchor box. Pure (no tensors).

use crate::assign::{Assignment, Grid};
use crate::boxes::anchors::anchor_at;
use crate::error::{Error, Result};

/// One image's per-cell targets, in grid order (level by level, row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct ImageTargets {
    /// Class of each cell; `num_classes` is background. Ignored cells carry
    /// the *last* box's label (the official `gt_labels[0 - 1]`); their weight
    /// is 0, so no loss changes, but they count as rows of the positive set.
    pub labels: Vec<usize>,
    /// `(top, bottom, left, right)` of the assigned box against the cell's
    /// anchor, in units of `normalizer · anchor side`; zero for every cell
    /// that is not positive.
    pub bbox_targets: Vec<[f32; 4]>,
    /// Loss weight (draw count, 0 ignored, 1 negative).
    pub weights: Vec<f32>,
    /// Assigned box, 1-based; 0 ignored; −1 negative (copied from the assignment).
    pub gt: Vec<i64>,
    /// Anchor box of each cell (`octave_base_scale · stride` square on the grid point).
    pub anchors: Vec<[f32; 4]>,
    /// Level of each cell.
    pub level: Vec<usize>,
}

/// mmdet's `bboxes2tblr` (normalised by the anchor's width and height), in f32
/// in the official order of operations.
///
/// ```
/// use candle_radet::train::targets::tblr_encode;
/// // anchor of side 64 centred at (32, 32); a box 8 px around the centre → 1.
/// let t = tblr_encode([0., 0., 64., 64.], [24., 24., 40., 40.], 0.125);
/// assert_eq!(t, [1., 1., 1., 1.]);
/// ```
pub fn tblr_encode(anchor: [f32; 4], gt: [f32; 4], normalizer: f32) -> [f32; 4] {
    let cx = (anchor[0] + anchor[2]) / 2.0;
    let cy = (anchor[1] + anchor[3]) / 2.0;
    let w = anchor[2] - anchor[0];
    let h = anchor[3] - anchor[1];
    let top = (cy - gt[1]) / h;
    let bottom = (gt[3] - cy) / h;
    let left = (cx - gt[0]) / w;
    let right = (gt[2] - cx) / w;
    [
        top / normalizer,
        bottom / normalizer,
        left / normalizer,
        right / normalizer,
    ]
}

/// mmdet's `tblr2bboxes` without clipping (what the loss decodes with), f32.
pub fn tblr_decode_unclipped(anchor: [f32; 4], tblr: [f32; 4], normalizer: f32) -> [f32; 4] {
    crate::boxes::tblr_decode(anchor, tblr, normalizer, None)
}

/// Targets of one image: `grid` and `assignment` from [`crate::assign`],
/// `boxes` / `labels` its ground truth, `num_classes` the head's classes.
///
/// ```
/// use candle_radet::assign::{center_sampling, AssignConfig, Grid};
/// use candle_radet::train::targets::image_targets;
/// let cfg = AssignConfig::default();
/// let grid = Grid::new(64, 64, &cfg.strides).unwrap();
/// let boxes = [[4.0, 4.0, 60.0, 60.0]];
/// let a = center_sampling(&grid, &boxes, 64, 64, &cfg).unwrap();
/// let t = image_targets(&grid, &boxes, &[2], &a, 3, 8.0, 0.125).unwrap();
/// assert_eq!(t.labels.iter().filter(|&&l| l == 2).count(), 9);
/// assert_eq!(t.labels[0], 3); // background
/// ```
pub fn image_targets(
    grid: &Grid,
    boxes: &[[f32; 4]],
    labels: &[usize],
    assignment: &Assignment,
    num_classes: usize,
    octave_base_scale: f32,
    normalizer: f32,
) -> Result<ImageTargets> {
    let n = grid.len();
    if assignment.gt.len() != n || assignment.weight.len() != n {
        return Err(Error::Train(format!(
            "assignment has {} cells ({} weights), the grid {n}",
            assignment.gt.len(),
            assignment.weight.len()
        )));
    }
    if boxes.len() != labels.len() {
        return Err(Error::Train(format!(
            "{} boxes but {} labels",
            boxes.len(),
            labels.len()
        )));
    }
    if let Some(&l) = labels.iter().find(|&&l| l >= num_classes) {
        return Err(Error::Train(format!(
            "label {l} out of range for {num_classes} classes"
        )));
    }
    let anchors: Vec<[f32; 4]> = grid
        .points
        .iter()
        .zip(&grid.level)
        .map(|(&p, &l)| anchor_at(p, grid.strides[l], octave_base_scale))
        .collect();
    let mut out = ImageTargets {
        labels: vec![num_classes; n],
        bbox_targets: vec![[0.0; 4]; n],
        weights: assignment.weight.clone(),
        gt: assignment.gt.clone(),
        anchors,
        level: grid.level.clone(),
    };
    if boxes.is_empty() {
        return Ok(out);
    }
    for i in 0..n {
        let g = assignment.gt[i];
        if g > boxes.len() as i64 {
            return Err(Error::Train(format!(
                "cell {i} is assigned to box {g} of {}",
                boxes.len()
            )));
        }
        if g > 0 {
            let b = (g - 1) as usize;
            out.labels[i] = labels[b];
            out.bbox_targets[i] = tblr_encode(out.anchors[i], boxes[b], normalizer);
        } else if g == 0 {
            // Python's index −1: the last box.
            out.labels[i] = *labels.last().expect("non-empty");
        }
    }
    Ok(out)
}

/// A batch's targets flattened in the official loss order: level by level,
/// within a level image by image, within an image row-major — the order of
/// `cat([x.permute(0, 2, 3, 1).reshape(-1, C) for x in levels])`.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchTargets {
    pub labels: Vec<usize>,
    pub bbox_targets: Vec<[f32; 4]>,
    pub weights: Vec<f32>,
    pub gt: Vec<i64>,
    pub anchors: Vec<[f32; 4]>,
    /// Number of images.
    pub num_images: usize,
    pub num_classes: usize,
    /// Box coder normaliser (1/8).
    pub normalizer: f32,
}

impl BatchTargets {
    /// Interleaves per-image targets (all of the same grid) into loss order.
    pub fn new(images: &[ImageTargets], num_classes: usize, normalizer: f32) -> Result<Self> {
        let Some(first) = images.first() else {
            return Err(Error::Train("no images in the batch".into()));
        };
        let n = first.labels.len();
        if images
            .iter()
            .any(|t| t.labels.len() != n || t.level != first.level)
        {
            return Err(Error::Train(
                "images of one batch must share one grid (the same resized size)".into(),
            ));
        }
        let levels = first.level.iter().copied().max().map_or(0, |m| m + 1);
        // Start of each level's cells.
        let mut starts = vec![0usize; levels + 1];
        for &l in &first.level {
            starts[l + 1] += 1;
        }
        for l in 0..levels {
            starts[l + 1] += starts[l];
        }
        let total = n * images.len();
        let mut b = BatchTargets {
            labels: Vec::with_capacity(total),
            bbox_targets: Vec::with_capacity(total),
            weights: Vec::with_capacity(total),
            gt: Vec::with_capacity(total),
            anchors: Vec::with_capacity(total),
            num_images: images.len(),
            num_classes,
            normalizer,
        };
        for l in 0..levels {
            for t in images {
                let r = starts[l]..starts[l + 1];
                b.labels.extend_from_slice(&t.labels[r.clone()]);
                b.bbox_targets.extend_from_slice(&t.bbox_targets[r.clone()]);
                b.weights.extend_from_slice(&t.weights[r.clone()]);
                b.gt.extend_from_slice(&t.gt[r.clone()]);
                b.anchors.extend_from_slice(&t.anchors[r]);
            }
        }
        Ok(b)
    }

    /// Number of cells over all images and levels.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// True when there are no cells.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Rows `RADetHead.loss` treats as positive: a label in `[0, C)` — the
    /// drawn cells *and* the ignored ones.
    pub fn positive_rows(&self) -> Vec<usize> {
        (0..self.len())
            .filter(|&i| self.labels[i] < self.num_classes)
            .collect()
    }

    /// Σ weights of the positive rows (`num_pos`).
    pub fn positive_weight(&self) -> f32 {
        self.positive_rows().iter().map(|&i| self.weights[i]).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assign::AssignConfig;

    #[test]
    fn encode_decode_roundtrip() {
        let a = [-32.0, -16.0, 32.0, 48.0];
        let g = [-10.0, 0.0, 25.0, 40.0];
        let t = tblr_encode(a, g, 0.125);
        let d = tblr_decode_unclipped(a, t, 0.125);
        for k in 0..4 {
            assert!((d[k] - g[k]).abs() < 1e-5, "{d:?} {g:?}");
        }
    }

    #[test]
    fn ignored_cells_take_the_last_label_and_batch_order_is_level_major() {
        let cfg = AssignConfig::default();
        let grid = Grid::new(16, 24, &cfg.strides).unwrap();
        let n = grid.len();
        let mut gt = vec![-1i64; n];
        let mut weight = vec![1.0f32; n];
        gt[1] = 2;
        weight[1] = 3.0;
        gt[2] = 0;
        weight[2] = 0.0;
        let a = Assignment {
            gt,
            weight,
            visibility: vec![0.0; n],
        };
        let boxes = [[0.0, 0.0, 10.0, 10.0], [2.0, 2.0, 20.0, 14.0]];
        let t = image_targets(&grid, &boxes, &[1, 0], &a, 2, 8.0, 0.125).unwrap();
        assert_eq!(t.labels[1], 0);
        assert_eq!(t.labels[2], 0); // the last box's label
        assert_eq!(t.labels[3], 2);
        assert_eq!(t.bbox_targets[2], [0.0; 4]);
        assert_ne!(t.bbox_targets[1], [0.0; 4]);
        let b = BatchTargets::new(&[t.clone(), t.clone()], 2, 0.125).unwrap();
        // Level 0 has 2x3 cells: image 0's six, then image 1's six, then level 1.
        assert_eq!(grid.sizes[0], (2, 3));
        assert_eq!(b.len(), 2 * n);
        assert_eq!(b.labels[1], 0);
        assert_eq!(b.labels[7], 0);
        assert_eq!(b.positive_rows(), vec![1, 2, 7, 8]);
        assert_eq!(b.positive_weight(), 6.0);
        // Out-of-range assignments are errors, not panics.
        let mut bad = a.clone();
        bad.gt[0] = 3;
        assert!(image_targets(&grid, &boxes, &[1, 0], &bad, 2, 8.0, 0.125).is_err());
        assert!(image_targets(&grid, &boxes, &[1, 5], &a, 2, 8.0, 0.125).is_err());
    }
}
