//! Head outputs → per-cell candidates in original pixels (SPEC §3 steps
//! 6-9): sigmoid, score threshold, per-level top-k, anchors, TBLR decode,
//! clipping to the resized image, rescaling. Slices in, no tensors.
//!
//! ```
//! use candle_radet::postprocess::{candidates, LevelOutput};
//! use candle_radet::{config::Config, preprocess::ImageMeta};
//! let cfg = Config::with_widths(50, 16, 64, vec!["a".into()]);
//! // One 1x1 level of stride 8: class logit 0 (score 0.5), iou logit 0, no regression.
//! let (cls, reg, iou) = ([0.0f32], [0.0f32; 4], [0.0f32]);
//! let levels = [LevelOutput { cls: &cls, reg: &reg, iou: &iou, height: 1, width: 1, stride: 8 }];
//! let meta = ImageMeta { ori_shape: (8, 8), img_shape: (8, 8), pad_shape: (32, 32), scale_factor: [1.0; 4] };
//! let c = candidates(&levels, 1, &meta, &cfg.head, &cfg.test);
//! assert_eq!(c.boxes, vec![[0.0; 4]]);
//! assert_eq!((c.cls[0], c.iou[0], c.labels[0]), (0.5, 0.5, 0));
//! assert_eq!(c.anchors, vec![[-32.0, -32.0, 32.0, 32.0]]);
//! ```

use crate::boxes::{anchors::anchor_at, coder::tblr_decode, grid_points};
use crate::config::HeadConfig;
use crate::preprocess::ImageMeta;
use crate::{Error, Result, TestConfig};

/// One FPN level of head outputs for one image, CHW planes.
#[derive(Clone, Copy, Debug)]
pub struct LevelOutput<'a> {
    /// `num_classes · H · W` classification logits.
    pub cls: &'a [f32],
    /// `4 · H · W` TBLR regression (after the scale and ReLU).
    pub reg: &'a [f32],
    /// `H · W` IoU logits.
    pub iou: &'a [f32],
    pub height: usize,
    pub width: usize,
    pub stride: usize,
}

/// Candidates of one image before fusion, levels concatenated (P3 first),
/// each level in descending score order. Boxes and anchors are in original
/// pixels.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Candidates {
    pub boxes: Vec<[f32; 4]>,
    /// `sigmoid(cls)` of the (cell, class) pair.
    pub cls: Vec<f32>,
    /// `sigmoid(iou)` of the cell.
    pub iou: Vec<f32>,
    pub labels: Vec<usize>,
    pub anchors: Vec<[f32; 4]>,
}

impl Candidates {
    pub fn len(&self) -> usize {
        self.boxes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.boxes.is_empty()
    }

    /// `cls · iou`, the official cluster and vote score.
    pub fn scores(&self) -> Vec<f32> {
        self.cls.iter().zip(&self.iou).map(|(c, i)| c * i).collect()
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// [`try_candidates`] for outputs known to be consistent (from the model).
///
/// # Panics
/// If a level's slices do not match its `height · width` (see
/// [`try_candidates`] for the checked form).
pub fn candidates(
    levels: &[LevelOutput],
    num_classes: usize,
    meta: &ImageMeta,
    head: &HeadConfig,
    test: &TestConfig,
) -> Candidates {
    match try_candidates(levels, num_classes, meta, head, test) {
        Ok(c) => c,
        Err(e) => panic!("{e}"),
    }
}

/// Official `_get_bboxes_single` without fusion: per level, the (cell,
/// class) pairs with `sigmoid(cls) > score_thr`, at most `nms_pre` of them
/// by score (ties: lower cell, then lower class first), decoded against the
/// cell's anchor, clipped to `img_shape`, divided by `scale_factor`.
/// `nms_pre = 0` keeps every pair above the threshold.
pub fn try_candidates(
    levels: &[LevelOutput],
    num_classes: usize,
    meta: &ImageMeta,
    head: &HeadConfig,
    test: &TestConfig,
) -> Result<Candidates> {
    let mut out = Candidates::default();
    let sf = meta.scale_factor;
    let clip = test.clip_border.then_some(meta.img_shape);
    for (li, lv) in levels.iter().enumerate() {
        let hw = lv.height * lv.width;
        let bad = |what: String| Err(Error::LevelShape { level: li, what });
        if lv.cls.len() != num_classes * hw {
            return bad(format!(
                "cls has {} values for {num_classes} classes x {}x{}",
                lv.cls.len(),
                lv.height,
                lv.width
            ));
        }
        if lv.reg.len() != 4 * hw {
            return bad(format!(
                "reg has {} values for 4 x {}x{}",
                lv.reg.len(),
                lv.height,
                lv.width
            ));
        }
        if lv.iou.len() != hw {
            return bad(format!(
                "iou has {} values for {}x{}",
                lv.iou.len(),
                lv.height,
                lv.width
            ));
        }
        if lv.stride == 0 {
            return bad("stride 0".into());
        }
        // (score, flat index cell·C + class), in the official `nonzero` order.
        let mut kept: Vec<(f32, usize)> = Vec::new();
        for cell in 0..hw {
            for c in 0..num_classes {
                let s = sigmoid(lv.cls[c * hw + cell]);
                if s > test.score_thr {
                    kept.push((s, cell * num_classes + c));
                }
            }
        }
        // Descending score, stable (NaN cannot pass the threshold).
        kept.sort_by(|a, b| b.0.total_cmp(&a.0));
        if test.nms_pre > 0 {
            kept.truncate(test.nms_pre);
        }
        if kept.is_empty() {
            continue;
        }
        let points = grid_points(lv.height, lv.width, lv.stride);
        for (s, flat) in kept {
            let (cell, c) = (flat / num_classes, flat % num_classes);
            let anchor = anchor_at(points[cell], lv.stride, head.octave_base_scale);
            let tblr = [0, 1, 2, 3].map(|k| lv.reg[k * hw + cell]);
            let b = tblr_decode(anchor, tblr, head.normalizer, clip);
            out.boxes
                .push([b[0] / sf[0], b[1] / sf[1], b[2] / sf[2], b[3] / sf[3]]);
            out.anchors.push([
                anchor[0] / sf[0],
                anchor[1] / sf[1],
                anchor[2] / sf[2],
                anchor[3] / sf[3],
            ]);
            out.cls.push(s);
            out.iou.push(sigmoid(lv.iou[cell]));
            out.labels.push(c);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    fn meta() -> ImageMeta {
        ImageMeta {
            ori_shape: (64, 64),
            img_shape: (64, 64),
            pad_shape: (64, 64),
            scale_factor: [1.0; 4],
        }
    }

    #[test]
    fn threshold_topk_and_order() {
        let cfg = Config::with_widths(50, 16, 64, vec!["a".into(), "b".into()]);
        let mut test = cfg.test.clone();
        test.nms_pre = 2;
        // 1x3 level, 2 classes: logits per class plane.
        let cls = [-10.0, 1.0, 2.0, /* class b */ 3.0, -10.0, 1.0];
        let reg = [0.0f32; 12];
        let iou = [0.0f32; 3];
        let lv = LevelOutput {
            cls: &cls,
            reg: &reg,
            iou: &iou,
            height: 1,
            width: 3,
            stride: 8,
        };
        let c = candidates(&[lv], 2, &meta(), &cfg.head, &test);
        assert_eq!(c.labels, vec![1, 0]);
        assert_eq!(c.boxes, vec![[0.0; 4], [16.0, 0.0, 16.0, 0.0]]);
        assert_eq!(c.cls, vec![sigmoid(3.0), sigmoid(2.0)]);
        // Equal scores 1.0 (cell 1 class a, cell 2 class b): lower cell first.
        test.nms_pre = 1000;
        let c = candidates(&[lv], 2, &meta(), &cfg.head, &test);
        assert_eq!(c.labels, vec![1, 0, 0, 1]);
        assert_eq!(c.anchors[2], [8.0 - 32.0, -32.0, 8.0 + 32.0, 32.0]);
    }

    #[test]
    fn clip_border_off_keeps_boxes_past_the_image() {
        let cfg = Config::with_widths(50, 16, 64, vec!["a".into()]);
        // One cell at (0, 0), anchor side 64: deltas 1 reach 8 px past it.
        let (cls, iou) = ([5.0f32], [0.0f32]);
        let reg = [1.0f32, 10.0, 1.0, 10.0];
        let lv = LevelOutput {
            cls: &cls,
            reg: &reg,
            iou: &iou,
            height: 1,
            width: 1,
            stride: 8,
        };
        let c = candidates(&[lv], 1, &meta(), &cfg.head, &cfg.test);
        assert_eq!(c.boxes, vec![[0.0, 0.0, 64.0, 64.0]]);
        let mut test = cfg.test.clone();
        test.clip_border = false;
        let c = candidates(&[lv], 1, &meta(), &cfg.head, &test);
        assert_eq!(c.boxes, vec![[-8.0, -8.0, 80.0, 80.0]]);
    }

    #[test]
    fn shape_mismatch_is_an_error() {
        let cfg = Config::with_widths(50, 16, 64, vec!["a".into()]);
        let lv = LevelOutput {
            cls: &[0.0; 2],
            reg: &[0.0; 4],
            iou: &[0.0],
            height: 1,
            width: 1,
            stride: 8,
        };
        let e = try_candidates(&[lv], 1, &meta(), &cfg.head, &cfg.test).unwrap_err();
        assert!(e.to_string().contains("level 0"), "{e}");
    }
}
