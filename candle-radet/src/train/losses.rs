//! The three losses of `RADetHead.loss`, as candle tensor ops so that
//! autograd gives their gradients:
//!
//! - classification: sigmoid focal loss (γ 2, α 0.25) per (cell, class),
//!   one-hot targets, each cell's row times its weight, summed and divided
//!   by `Σ positive weights + number of images`;
//! - box: prediction and target decoded against the cell's anchor, GIoU
//!   loss (eps 1e-6) weighted by `clamp(IoU(pred, target), 1e-12) · weight`
//!   with the IoU detached, `Σ w·(1 − GIoU) / Σ w`, times 2;
//! - IoU branch: BCE with logits between the iou logit and that detached
//!   IoU, weighted by the positive weights over their sum.
//!
//! Every function works in the dtype of its inputs (f32 in training, f64
//! for the finite-difference checks).

use candle_core::{DType, Device, Result, Tensor};

use super::targets::BatchTargets;

/// The head's EPS: lower clamp of the IoU that weights the box loss.
pub const IOU_WEIGHT_EPS: f64 = 1e-12;
/// eps of `bbox_overlaps` (IoU and GIoU): floor of union and enclosing area.
pub const OVERLAP_EPS: f64 = 1e-6;

/// Loss settings (official values by default).
#[derive(Debug, Clone, PartialEq)]
pub struct LossConfig {
    pub gamma: f64,
    pub alpha: f64,
    /// `loss_bbox` weight (GIoU × 2).
    pub bbox_weight: f64,
    pub cls_weight: f64,
    pub iou_weight: f64,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            gamma: 2.0,
            alpha: 0.25,
            bbox_weight: 2.0,
            cls_weight: 1.0,
            iou_weight: 1.0,
        }
    }
}

/// The three loss terms (0-dim tensors).
#[derive(Debug, Clone)]
pub struct Losses {
    pub cls: Tensor,
    pub bbox: Tensor,
    pub iou: Tensor,
}

impl Losses {
    /// `loss_cls + loss_bbox + loss_iou`.
    pub fn total(&self) -> Result<Tensor> {
        (&self.cls + &self.bbox)? + &self.iou
    }

    /// The three values as f32 `(cls, bbox, iou)`.
    pub fn values(&self) -> Result<(f32, f32, f32)> {
        let f = |t: &Tensor| t.to_dtype(DType::F32)?.to_scalar::<f32>();
        Ok((f(&self.cls)?, f(&self.bbox)?, f(&self.iou)?))
    }
}

/// Per-level `[N, C, H, W]` outputs flattened to `[Σ N·H·W, C]` in loss
/// order (level, image, row-major cell).
pub fn flatten_levels(levels: &[Tensor]) -> Result<Tensor> {
    let flat = levels
        .iter()
        .map(|t| {
            let (n, c, h, w) = t.dims4()?;
            t.permute((0, 2, 3, 1))?.reshape((n * h * w, c))
        })
        .collect::<Result<Vec<_>>>()?;
    Tensor::cat(&flat, 0)
}

/// `max(x, 0) − x·t + log(1 + exp(−|x|))`: binary cross-entropy with logits
/// (PyTorch's stable form), elementwise.
pub fn bce_with_logits(x: &Tensor, t: &Tensor) -> Result<Tensor> {
    let pos = x.relu()?;
    let soft = ((x.abs()?.neg()?.exp()? + 1.0)?).log()?;
    (pos - (x * t)?)? + soft
}

/// `1 / (1 + exp(−x))`, from differentiable primitives.
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    (x.neg()?.exp()? + 1.0)?.recip()
}

/// Elementwise sigmoid focal loss (mmcv's formula, the focal weight not
/// detached): `bce(x, t) · (α t + (1−α)(1−t)) · pt^γ`, `pt = (1−p) t + p (1−t)`.
pub fn focal_elementwise(x: &Tensor, t: &Tensor, gamma: f64, alpha: f64) -> Result<Tensor> {
    let p = sigmoid(x)?;
    let one_t = t.affine(-1.0, 1.0)?;
    let pt = ((p.affine(-1.0, 1.0)? * t)? + (&p * &one_t)?)?;
    let pw = if gamma == 2.0 {
        pt.sqr()?
    } else {
        pt.powf(gamma)?
    };
    let aw = (t.affine(alpha, 0.0)? + one_t.affine(1.0 - alpha, 0.0)?)?;
    bce_with_logits(x, t)? * (aw * pw)?
}

/// Classification loss: `Σ_cells weight · Σ_classes focal / avg_factor`.
///
/// `logits` `[M, C]`, `labels` (C = background) and `weights` of the M cells.
/// On the CPU (f32 or f64) one op computes the loss and its gradient in f64
/// ([`focal_terms`]): as elementwise candle ops it was some 30 passes over
/// the `M × C` logits each way; elsewhere it composes
/// [`focal_elementwise`].
pub fn focal_loss(
    logits: &Tensor,
    labels: &[usize],
    weights: &[f32],
    avg_factor: f64,
    gamma: f64,
    alpha: f64,
) -> Result<Tensor> {
    let (m, c) = logits.dims2()?;
    if labels.len() != m || weights.len() != m {
        candle_core::bail!(
            "focal loss: {m} rows, {} labels, {} weights",
            labels.len(),
            weights.len()
        );
    }
    let dev = logits.device();
    let dt = logits.dtype();
    if dev.is_cpu() && matches!(dt, DType::F32 | DType::F64) {
        let op = FocalLoss {
            labels: labels.to_vec(),
            weights: weights.to_vec(),
            avg_factor,
            gamma,
            alpha,
        };
        return logits.contiguous()?.apply_op1(op);
    }
    let mut onehot = vec![0f32; m * c];
    for (i, &l) in labels.iter().enumerate() {
        if l < c {
            onehot[i * c + l] = 1.0;
        }
    }
    let t = Tensor::from_vec(onehot, (m, c), dev)?.to_dtype(dt)?;
    let w = Tensor::from_slice(weights, (m, 1), dev)?.to_dtype(dt)?;
    let l = focal_elementwise(logits, &t, gamma, alpha)?.broadcast_mul(&w)?;
    l.sum_all()? / avg_factor
}

/// The focal loss of one logit `x` against target `t` (0 or 1) and its
/// derivative, in f64: `bce · aw · pt^γ` with `aw = α t + (1−α)(1−t)`,
/// `pt = (1−p) t + p (1−t)` (the focal weight not detached, as mmcv's
/// `py_sigmoid_focal_loss`), so `d/dx = aw · ((p − t) pt^γ + bce · γ
/// pt^(γ−1) · (1 − 2t) p (1 − p))`.
///
/// ```
/// let (l, d) = candle_radet::train::losses::focal_terms(0.0, 1.0, 2.0, 0.25);
/// // p = 1/2: 0.25 · (1/2)² · ln 2, and its slope.
/// assert!((l - 0.25 * 0.25 * 2f64.ln()).abs() < 1e-15);
/// assert!(d < 0.0);
/// ```
pub fn focal_terms(x: f64, t: f64, gamma: f64, alpha: f64) -> (f64, f64) {
    let p = 1.0 / (1.0 + (-x).exp());
    let bce = x.max(0.0) - x * t + (-x.abs()).exp().ln_1p();
    let pt = (1.0 - p) * t + p * (1.0 - t);
    let aw = alpha * t + (1.0 - alpha) * (1.0 - t);
    let (pw, dpw) = if gamma == 2.0 {
        (pt * pt, 2.0 * pt)
    } else {
        (pt.powf(gamma), gamma * pt.powf(gamma - 1.0))
    };
    let dpt = (1.0 - 2.0 * t) * p * (1.0 - p);
    (bce * aw * pw, aw * ((p - t) * pw + bce * dpw * dpt))
}

/// [`focal_loss`] as one op over `[M, C]` logits.
struct FocalLoss {
    labels: Vec<usize>,
    weights: Vec<f32>,
    avg_factor: f64,
    gamma: f64,
    alpha: f64,
}

/// Rows per block of the loss's sum: blocks are summed in order, so the
/// value does not depend on the thread count.
const FOCAL_ROWS: usize = 256;

impl FocalLoss {
    /// The loss over rows `r` of `x` (`c` classes) and, if `grad` is given,
    /// `scale · d(loss)/dx` into it.
    fn rows(
        &self,
        x: &[f64],
        c: usize,
        r0: usize,
        mut grad: Option<&mut [f64]>,
        scale: f64,
    ) -> f64 {
        let mut sum = 0f64;
        for (j, row) in x.chunks_exact(c).enumerate() {
            let i = r0 + j;
            let w = self.weights[i] as f64;
            for (k, &v) in row.iter().enumerate() {
                let t = if self.labels[i] == k { 1.0 } else { 0.0 };
                let (l, d) = focal_terms(v, t, self.gamma, self.alpha);
                sum += w * l;
                if let Some(g) = grad.as_deref_mut() {
                    g[j * c + k] = scale * w * d;
                }
            }
        }
        sum
    }

    fn value(&self, x: &[f64], c: usize) -> f64 {
        use rayon::prelude::*;
        let parts: Vec<f64> = x
            .par_chunks(FOCAL_ROWS * c)
            .enumerate()
            .map(|(b, blk)| self.rows(blk, c, b * FOCAL_ROWS, None, 0.0))
            .collect();
        parts.iter().sum::<f64>() / self.avg_factor
    }

    fn grad(&self, x: &[f64], c: usize, scale: f64) -> Vec<f64> {
        use rayon::prelude::*;
        let mut g = vec![0f64; x.len()];
        g.par_chunks_mut(FOCAL_ROWS * c)
            .zip(x.par_chunks(FOCAL_ROWS * c))
            .enumerate()
            .for_each(|(b, (g, blk))| {
                self.rows(blk, c, b * FOCAL_ROWS, Some(g), scale / self.avg_factor);
            });
        g
    }
}

/// A CPU tensor's values as f64 (f32 or f64 storage).
fn cpu_f64(s: &candle_core::CpuStorage, l: &candle_core::Layout) -> Result<Vec<f64>> {
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("focal loss: non-contiguous logits".into()))?;
    Ok(match s {
        candle_core::CpuStorage::F32(v) => v[a..b].iter().map(|&x| x as f64).collect(),
        candle_core::CpuStorage::F64(v) => v[a..b].to_vec(),
        _ => candle_core::bail!("focal loss: f32 or f64 logits"),
    })
}

impl candle_core::CustomOp1 for FocalLoss {
    fn name(&self) -> &'static str {
        "radet-focal-loss"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (_, c) = l.shape().dims2()?;
        let v = self.value(&cpu_f64(s, l)?, c);
        let out = match s {
            candle_core::CpuStorage::F32(_) => candle_core::CpuStorage::F32(vec![v as f32]),
            _ => candle_core::CpuStorage::F64(vec![v]),
        };
        Ok((out, candle_core::Shape::from(())))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, dy: &Tensor) -> Result<Option<Tensor>> {
        let (_, c) = x.dims2()?;
        let scale = dy.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        let xv: Vec<f64> = x.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
        let g = self.grad(&xv, c, scale);
        Ok(Some(
            Tensor::from_vec(g, x.shape(), x.device())?.to_dtype(x.dtype())?,
        ))
    }
}

/// Boxes `[P, 4]` (x1, y1, x2, y2) decoded from TBLR `[P, 4]` against
/// `anchors` (no clipping), as mmdet's `tblr2bboxes`.
pub fn tblr_decode_tensor(tblr: &Tensor, anchors: &[[f32; 4]], normalizer: f64) -> Result<Tensor> {
    let p = anchors.len();
    let dev = tblr.device();
    let dt = tblr.dtype();
    let col = |f: &dyn Fn(&[f32; 4]) -> f32| -> Result<Tensor> {
        let v: Vec<f32> = anchors.iter().map(f).collect();
        Tensor::from_vec(v, (p, 1), dev)?.to_dtype(dt)
    };
    let cx = col(&|a| (a[0] + a[2]) / 2.0)?;
    let cy = col(&|a| (a[1] + a[3]) / 2.0)?;
    let w = col(&|a| a[2] - a[0])?;
    let h = col(&|a| a[3] - a[1])?;
    let loc = tblr.affine(normalizer, 0.0)?;
    let part = |i: usize| loc.narrow(1, i, 1);
    let top = part(0)?.mul(&h)?;
    let bottom = part(1)?.mul(&h)?;
    let left = part(2)?.mul(&w)?;
    let right = part(3)?.mul(&w)?;
    Tensor::cat(
        &[(&cx - left)?, (&cy - top)?, (&cx + right)?, (&cy + bottom)?],
        1,
    )
}

/// Aligned overlaps of `[P, 4]` box sets: `(IoU, GIoU)`, each `[P]`, mmdet's
/// `bbox_overlaps(is_aligned=True)` with `eps` flooring union and enclosing area.
pub fn aligned_iou_giou(a: &Tensor, b: &Tensor, eps: f64) -> Result<(Tensor, Tensor)> {
    let c = |t: &Tensor, i: usize| t.narrow(1, i, 1)?.squeeze(1);
    let (ax1, ay1, ax2, ay2) = (c(a, 0)?, c(a, 1)?, c(a, 2)?, c(a, 3)?);
    let (bx1, by1, bx2, by2) = (c(b, 0)?, c(b, 1)?, c(b, 2)?, c(b, 3)?);
    let area_a = ((&ax2 - &ax1)? * (&ay2 - &ay1)?)?;
    let area_b = ((&bx2 - &bx1)? * (&by2 - &by1)?)?;
    let zero = area_a.zeros_like()?;
    let epst = (zero.ones_like()? * eps)?;
    let iw = (ax2.minimum(&bx2)? - ax1.maximum(&bx1)?)?.maximum(&zero)?;
    let ih = (ay2.minimum(&by2)? - ay1.maximum(&by1)?)?.maximum(&zero)?;
    let overlap = (iw * ih)?;
    let union = ((&area_a + &area_b)? - &overlap)?.maximum(&epst)?;
    let iou = (&overlap / &union)?;
    let ew = (ax2.maximum(&bx2)? - ax1.minimum(&bx1)?)?.maximum(&zero)?;
    let eh = (ay2.maximum(&by2)? - ay1.minimum(&by1)?)?.maximum(&zero)?;
    let enclose = (ew * eh)?.maximum(&epst)?;
    let giou = (&iou - ((&enclose - &union)? / &enclose)?)?;
    Ok((iou, giou))
}

/// The three losses of `RADetHead.loss` for a batch: `cls`, `reg`, `iou`
/// are the head's per-level outputs (`[N, C, H, W]`, `[N, 4, H, W]`,
/// `[N, 1, H, W]`), `targets` the batch's cells in the same order.
pub fn radet_losses(
    cls: &[Tensor],
    reg: &[Tensor],
    iou: &[Tensor],
    targets: &BatchTargets,
    cfg: &LossConfig,
) -> Result<Losses> {
    let flat_cls = flatten_levels(cls)?;
    let flat_reg = flatten_levels(reg)?;
    let flat_iou = flatten_levels(iou)?;
    let m = flat_cls.dim(0)?;
    if m != targets.len() || flat_reg.dim(0)? != m || flat_iou.dim(0)? != m {
        candle_core::bail!(
            "losses: head outputs have {m} cells, targets {}",
            targets.len()
        );
    }
    let dev = flat_cls.device().clone();
    let dt = flat_cls.dtype();
    let rows = targets.positive_rows();
    let num_pos: f32 = rows.iter().map(|&i| targets.weights[i]).sum();
    let loss_cls = (focal_loss(
        &flat_cls,
        &targets.labels,
        &targets.weights,
        num_pos as f64 + targets.num_images as f64,
        cfg.gamma,
        cfg.alpha,
    )? * cfg.cls_weight)?;

    if num_pos <= 0.0 {
        // Official: the sums of the (weightless) positive rows' predictions;
        // with no such rows, zero still tied to the graph.
        let pick = |t: &Tensor| -> Result<Tensor> {
            if rows.is_empty() {
                // (A multiply by a zero tensor: candle drops `affine(0)` from the graph.)
                let s = t.sum_all()?;
                s.mul(&s.zeros_like()?)
            } else {
                t.index_select(&index_tensor(&rows, &dev)?, 0)?.sum_all()
            }
        };
        return Ok(Losses {
            cls: loss_cls,
            bbox: pick(&flat_reg)?,
            iou: pick(&flat_iou)?,
        });
    }
    // Rows of weight 0 (the ignored cells) add exactly 0 to both weighted
    // sums: only the drawn cells are decoded.
    let pos: Vec<usize> = rows
        .iter()
        .copied()
        .filter(|&i| targets.weights[i] > 0.0)
        .collect();
    let idx = index_tensor(&pos, &dev)?;
    let anchors: Vec<[f32; 4]> = pos.iter().map(|&i| targets.anchors[i]).collect();
    let nrm = targets.normalizer;
    let tgt_boxes: Vec<f32> = pos
        .iter()
        .flat_map(|&i| {
            super::targets::tblr_decode_unclipped(targets.anchors[i], targets.bbox_targets[i], nrm)
        })
        .collect();
    let tgt = Tensor::from_vec(tgt_boxes, (pos.len(), 4), &dev)?.to_dtype(dt)?;
    let pred = tblr_decode_tensor(&flat_reg.index_select(&idx, 0)?, &anchors, nrm as f64)?;
    let (iou_t, giou) = aligned_iou_giou(&pred, &tgt, OVERLAP_EPS)?;
    let iou_t = iou_t.detach();
    let pw: Vec<f32> = pos.iter().map(|&i| targets.weights[i]).collect();
    let pw = Tensor::from_vec(pw, pos.len(), &dev)?.to_dtype(dt)?;
    let w = iou_t
        .maximum(&(iou_t.ones_like()? * IOU_WEIGHT_EPS)?)?
        .mul(&pw)?;
    let w_sum = w.sum_all()?;
    let loss_bbox = ((giou.affine(-1.0, 1.0)? * &w)?.sum_all()?.div(&w_sum)? * cfg.bbox_weight)?;
    let iou_pred = flat_iou.index_select(&idx, 0)?.squeeze(1)?;
    let loss_iou = ((bce_with_logits(&iou_pred, &iou_t)? * &pw)?.sum_all()? / num_pos as f64)?;
    let loss_iou = (loss_iou * cfg.iou_weight)?;
    Ok(Losses {
        cls: loss_cls,
        bbox: loss_bbox,
        iou: loss_iou,
    })
}

fn index_tensor(rows: &[usize], dev: &Device) -> Result<Tensor> {
    let v: Vec<u32> = rows.iter().map(|&i| i as u32).collect();
    Tensor::from_vec(v, rows.len(), dev)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assign::{Assignment, Grid};
    use crate::train::targets::{image_targets, BatchTargets};
    use crate::visibility::Rng;
    use candle_core::Var;

    fn rand_vec(rng: &mut Rng, n: usize, lo: f64, hi: f64) -> Vec<f64> {
        (0..n).map(|_| lo + (hi - lo) * rng.next_f64()).collect()
    }

    /// Central finite differences of `f` at `x0` against autograd, in f64.
    fn check_grad(
        name: &str,
        x0: &[f64],
        shape: &[usize],
        f: &dyn Fn(&Tensor) -> Result<Tensor>,
    ) -> Result<()> {
        let dev = Device::Cpu;
        let v = Var::from_vec(x0.to_vec(), shape, &dev)?;
        let y = f(v.as_tensor())?;
        let g = y.backward()?;
        let got: Vec<f64> = g
            .get(v.as_tensor())
            .expect("gradient")
            .flatten_all()?
            .to_vec1()?;
        let h = 1e-6;
        let mut worst = 0f64;
        let gmax = got.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-3);
        for i in 0..x0.len() {
            let mut xp = x0.to_vec();
            xp[i] += h;
            let mut xm = x0.to_vec();
            xm[i] -= h;
            let fp = f(&Tensor::from_vec(xp, shape, &dev)?)?.to_scalar::<f64>()?;
            let fm = f(&Tensor::from_vec(xm, shape, &dev)?)?.to_scalar::<f64>()?;
            let num = (fp - fm) / (2.0 * h);
            worst = worst.max((num - got[i]).abs() / gmax);
        }
        assert!(
            worst < 1e-6,
            "{name}: worst relative gradient error {worst}"
        );
        Ok(())
    }

    #[test]
    fn focal_gradient_matches_finite_differences() -> Result<()> {
        let mut rng = Rng::new(11);
        let (m, c) = (7, 3);
        let x0 = rand_vec(&mut rng, m * c, -4.0, 4.0);
        let labels = vec![0, 3, 2, 1, 3, 0, 2];
        let weights = vec![2.0, 1.0, 0.0, 1.0, 1.0, 3.0, 1.0];
        check_grad("focal", &x0, &[m, c], &|x| {
            focal_loss(x, &labels, &weights, 7.5, 2.0, 0.25)
        })
    }

    /// The one-op loss against the composed elementwise ops (f64): value
    /// and gradient.
    #[test]
    fn focal_op_matches_the_composed_ops() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(21);
        let (m, c) = (700, 5);
        let x0 = rand_vec(&mut rng, m * c, -9.0, 9.0);
        let labels: Vec<usize> = (0..m).map(|i| (i * 7) % (c + 1)).collect();
        let weights: Vec<f32> = (0..m).map(|i| (i % 4) as f32 * 0.5).collect();
        for gamma in [2.0, 1.5] {
            let x = Var::from_vec(x0.clone(), (m, c), &dev)?;
            let fused = focal_loss(x.as_tensor(), &labels, &weights, 9.5, gamma, 0.25)?;
            let mut onehot = vec![0f64; m * c];
            for (i, &l) in labels.iter().enumerate() {
                if l < c {
                    onehot[i * c + l] = 1.0;
                }
            }
            let t = Tensor::from_vec(onehot, (m, c), &dev)?;
            let w = Tensor::from_vec(weights.iter().map(|&v| v as f64).collect(), (m, 1), &dev)?;
            let composed = (focal_elementwise(x.as_tensor(), &t, gamma, 0.25)?
                .broadcast_mul(&w)?
                .sum_all()?
                / 9.5)?;
            let (a, b) = (fused.to_scalar::<f64>()?, composed.to_scalar::<f64>()?);
            assert!((a - b).abs() <= 1e-12 * b.abs(), "γ {gamma}: {a} vs {b}");
            let g1: Vec<f64> = fused
                .backward()?
                .get(x.as_tensor())
                .unwrap()
                .flatten_all()?
                .to_vec1()?;
            let g2: Vec<f64> = composed
                .backward()?
                .get(x.as_tensor())
                .unwrap()
                .flatten_all()?
                .to_vec1()?;
            for (p, q) in g1.iter().zip(&g2) {
                assert!((p - q).abs() <= 1e-12, "γ {gamma}: {p} vs {q}");
            }
        }
        Ok(())
    }

    #[test]
    fn focal_matches_its_definition() -> Result<()> {
        // One cell, one class, target 1: α (1−p)² (−log p).
        let x = Tensor::new(&[[0.3f64]], &Device::Cpu)?;
        let got = focal_loss(&x, &[0], &[1.0], 1.0, 2.0, 0.25)?.to_scalar::<f64>()?;
        let p = 1.0 / (1.0 + (-0.3f64).exp());
        let want = 0.25 * (1.0 - p).powi(2) * -p.ln();
        assert!((got - want).abs() < 1e-12, "{got} {want}");
        // Target 0: (1−α) p² (−log(1−p)).
        let got = focal_loss(&x, &[1], &[2.0], 4.0, 2.0, 0.25)?.to_scalar::<f64>()?;
        let want = 0.75 * p * p * -(1.0 - p).ln() * 2.0 / 4.0;
        assert!((got - want).abs() < 1e-12, "{got} {want}");
        Ok(())
    }

    #[test]
    fn bce_gradient_and_values() -> Result<()> {
        let mut rng = Rng::new(12);
        let x0 = rand_vec(&mut rng, 9, -30.0, 30.0);
        let t = Tensor::from_vec(rand_vec(&mut rng, 9, 0.0, 1.0), 9, &Device::Cpu)?;
        check_grad("bce", &x0, &[9], &|x| bce_with_logits(x, &t)?.sum_all())?;
        // Large logits stay finite and exact.
        let x = Tensor::new(&[100f64, -100.0], &Device::Cpu)?;
        let t = Tensor::new(&[0f64, 1.0], &Device::Cpu)?;
        let v: Vec<f64> = bce_with_logits(&x, &t)?.to_vec1()?;
        assert!((v[0] - 100.0).abs() < 1e-9 && (v[1] - 100.0).abs() < 1e-9);
        Ok(())
    }

    #[test]
    fn giou_gradient_matches_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(13);
        let p = 6;
        let anchors: Vec<[f32; 4]> = (0..p)
            .map(|i| {
                let c = 20.0 + 10.0 * i as f32;
                [c - 32.0, c - 32.0, c + 32.0, c + 32.0]
            })
            .collect();
        let x0 = rand_vec(&mut rng, p * 4, 0.5, 6.0);
        let tgt = Tensor::from_vec(
            (0..p)
                .flat_map(|i| {
                    let c = 20.0 + 10.0 * i as f64;
                    [c - 15.0, c - 25.0, c + 18.0 + i as f64, c + 9.0]
                })
                .collect::<Vec<f64>>(),
            (p, 4),
            &dev,
        )?;
        check_grad("giou", &x0, &[p, 4], &|x| {
            let pred = tblr_decode_tensor(x, &anchors, 0.125)?;
            let (_, g) = aligned_iou_giou(&pred, &tgt, OVERLAP_EPS)?;
            g.affine(-1.0, 1.0)?.sum_all()
        })
    }

    /// All three losses through `radet_losses` against finite differences of
    /// every head output, on a small random batch of two images.
    #[test]
    fn radet_losses_gradients_match_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let strides = [8usize, 16];
        let (h, w, c) = (32usize, 40usize, 2usize);
        let grid = Grid::new(h, w, &strides).unwrap();
        let n = grid.len();
        let mut rng = Rng::new(14);
        let boxes = [[3.0f32, 2.0, 30.0, 25.0], [10.0, 8.0, 38.0, 31.0]];
        let mut imgs = Vec::new();
        for im in 0..2 {
            let mut gt = vec![-1i64; n];
            let mut wt = vec![1.0f32; n];
            for i in 0..n {
                let r = rng.next_f64();
                if r < 0.15 {
                    gt[i] = 1 + ((i + im) % 2) as i64;
                    wt[i] = 1.0 + (i % 3) as f32;
                } else if r < 0.25 {
                    gt[i] = 0;
                    wt[i] = 0.0;
                }
            }
            let a = Assignment {
                gt,
                weight: wt,
                visibility: vec![0.0; n],
            };
            imgs.push(image_targets(&grid, &boxes, &[1, 0], &a, c, 8.0, 0.125).unwrap());
        }
        let t = BatchTargets::new(&imgs, c, 0.125).unwrap();
        let sizes = grid.sizes.clone();
        // One flat parameter vector holding every level's cls, reg, iou.
        let per: Vec<(usize, usize)> = sizes.iter().map(|&(a, b)| (a, b)).collect();
        let count: usize = per.iter().map(|&(a, b)| 2 * (c + 5) * a * b).sum();
        let mut x0 = rand_vec(&mut rng, count, -2.0, 2.0);
        // Keep the TBLR outputs positive, like the ReLU'd head.
        let mut off = 0;
        for &(a, b) in &per {
            off += 2 * c * a * b;
            for v in &mut x0[off..off + 2 * 4 * a * b] {
                *v = v.abs() * 2.0 + 0.5;
            }
            off += 2 * 5 * a * b;
        }
        let split = |x: &Tensor| -> Result<(Vec<Tensor>, Vec<Tensor>, Vec<Tensor>)> {
            let (mut cl, mut rg, mut io) = (vec![], vec![], vec![]);
            let mut o = 0;
            for &(a, b) in &per {
                let take = |k: usize, o: &mut usize| -> Result<Tensor> {
                    let t = x.narrow(0, *o, 2 * k * a * b)?.reshape((2, k, a, b))?;
                    *o += 2 * k * a * b;
                    Ok(t)
                };
                cl.push(take(c, &mut o)?);
                rg.push(take(4, &mut o)?);
                io.push(take(1, &mut o)?);
            }
            Ok((cl, rg, io))
        };
        let cfg = LossConfig::default();
        // The classification term end to end. (The box and IoU terms weight
        // by a detached IoU that finite differences would move: their parts
        // are checked above, the whole against PyTorch in tests/train_step.rs.)
        check_grad("radet loss_cls", &x0, &[count], &|x| {
            let (cl, rg, io) = split(x)?;
            radet_losses(&cl, &rg, &io, &t, &cfg).map(|l| l.cls)
        })?;
        // The whole batch: positive box and IoU terms, finite gradients.
        let v = Var::from_vec(x0.clone(), count, &dev)?;
        let (cl, rg, io) = split(v.as_tensor())?;
        let l = radet_losses(&cl, &rg, &io, &t, &cfg)?;
        let (b, i) = (l.bbox.to_scalar::<f64>()?, l.iou.to_scalar::<f64>()?);
        assert!(
            b.is_finite() && b > 0.0 && i.is_finite() && i > 0.0,
            "{b} {i}"
        );
        let g = l.total()?.backward()?;
        let gv: Vec<f64> = g.get(v.as_tensor()).expect("grad").to_vec1()?;
        assert!(gv.iter().all(|v| v.is_finite()));
        Ok(())
    }

    #[test]
    fn no_positives_gives_zero_box_and_iou_losses() -> Result<()> {
        let dev = Device::Cpu;
        let grid = Grid::new(16, 16, &[8]).unwrap();
        let n = grid.len();
        let a = Assignment {
            gt: vec![-1; n],
            weight: vec![1.0; n],
            visibility: vec![0.0; n],
        };
        let t = image_targets(&grid, &[], &[], &a, 2, 8.0, 0.125).unwrap();
        let b = BatchTargets::new(&[t], 2, 0.125).unwrap();
        let cls = Var::from_tensor(&Tensor::ones((1, 2, 2, 2), DType::F32, &dev)?)?;
        let reg = Var::from_tensor(&Tensor::ones((1, 4, 2, 2), DType::F32, &dev)?)?;
        let iou = Var::from_tensor(&Tensor::ones((1, 1, 2, 2), DType::F32, &dev)?)?;
        let l = radet_losses(
            &[cls.as_tensor().clone()],
            &[reg.as_tensor().clone()],
            &[iou.as_tensor().clone()],
            &b,
            &LossConfig::default(),
        )?;
        let (c, bb, i) = l.values()?;
        assert_eq!((bb, i), (0.0, 0.0));
        // All negatives, avg factor = 0 + 1 image: 8 entries of (1−α)p²·softplus(1).
        let p = 1.0 / (1.0 + (-1.0f64).exp());
        let want = 8.0 * 0.75 * p * p * (1.0 + 1f64.exp()).ln();
        assert!((c as f64 - want).abs() < 1e-5, "{c} {want}");
        let g = l.total()?.backward()?;
        assert!(g.get(reg.as_tensor()).is_some());
        Ok(())
    }
}
