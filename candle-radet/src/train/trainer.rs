//! The training loop: a batch of [`TrainSample`]s → normalised padded
//! tensors → visibility maps → assignment → targets → losses → backward →
//! `clip_grad_norm_(35)` → AdamW at the OneCycle rate; checkpoints with the
//! optimiser state for resuming.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::time::Instant;

use candle_core::{Device, Tensor};
use rayon::prelude::*;

use super::losses::{radet_losses, LossConfig};
use super::net::{write_tensors, TrainNet};
use super::optim::{clip_grad_norm, AdamW, AdamWConfig, Moments, OneCycle};
use super::prep::{normalize_pad_into, pad_to, TRAIN_SIZE_DIVISOR};
use super::targets::{image_targets, BatchTargets};
use super::{splitmix64, TrainSample};
use crate::assign::{self, AssignConfig, Grid, Rng};
use crate::boxes::clip_box;
use crate::config::{FORMAT_KEY, FORMAT_VERSION, METADATA_KEY};
use crate::error::{Error, Result};
use crate::visibility::boxmap::{box_maps, BoxMapConfig};

/// Where the sampler's visibility maps come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampling {
    /// Ground-truth visible masks (the released configs).
    Mask,
    /// The MBD map of each box ("center" mode: the paper's mask-free method).
    Mbd,
    /// FCOS centre sampling (the baseline; no visibility map).
    Center,
}

/// Settings of a run.
#[derive(Debug, Clone)]
pub struct TrainerConfig {
    pub sampling: Sampling,
    /// Peak learning rate of the OneCycle schedule.
    pub lr: f64,
    /// Schedule length in iterations.
    pub total_steps: u64,
    pub seed: u64,
    pub max_grad_norm: f64,
    pub adamw: AdamWConfig,
    pub assign: AssignConfig,
    pub loss: LossConfig,
    pub boxmap: BoxMapConfig,
}

impl TrainerConfig {
    /// The official settings for a run of `total_steps` iterations.
    pub fn new(sampling: Sampling, total_steps: u64, seed: u64) -> Self {
        Self {
            sampling,
            lr: 4e-4,
            total_steps,
            seed,
            max_grad_norm: 35.0,
            adamw: AdamWConfig::default(),
            assign: AssignConfig::default(),
            loss: LossConfig::default(),
            boxmap: BoxMapConfig::default(),
        }
    }
}

/// What one iteration did.
#[derive(Debug, Clone, PartialEq)]
pub struct StepStats {
    /// 0-based iteration that was run.
    pub iter: u64,
    pub lr: f64,
    pub loss_cls: f32,
    pub loss_bbox: f32,
    pub loss_iou: f32,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Σ weights of the positive cells of the batch.
    pub positives: f32,
    /// Where the iteration's time went.
    pub timing: StageTimes,
}

/// Seconds spent in each stage of one iteration.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    /// Batch tensor, sampling (visibility maps for MBD) and targets.
    pub targets: f64,
    /// Network forward and the three losses.
    pub forward: f64,
    /// Autograd backward.
    pub backward: f64,
    /// Gradient gathering, clipping, AdamW and the parameter update.
    pub optimizer: f64,
}

impl StepStats {
    pub fn total(&self) -> f32 {
        self.loss_cls + self.loss_bbox + self.loss_iou
    }
}

/// The network, its optimiser and schedule, and the iteration count.
pub struct Trainer {
    pub net: TrainNet,
    pub cfg: TrainerConfig,
    pub opt: AdamW,
    pub schedule: OneCycle,
    names: Vec<String>,
    /// Next iteration to run (0-based).
    pub iter: u64,
}

impl Trainer {
    pub fn new(net: TrainNet, cfg: TrainerConfig) -> Self {
        let tr = net.trainable();
        let sizes: Vec<usize> = tr.iter().map(|(_, v)| v.as_tensor().elem_count()).collect();
        let names = tr.into_iter().map(|(n, _)| n).collect();
        let opt = AdamW::new(cfg.adamw.clone(), &sizes);
        let schedule = OneCycle::new(cfg.lr, cfg.total_steps);
        Self {
            net,
            cfg,
            opt,
            schedule,
            names,
            iter: 0,
        }
    }

    /// The batch tensor `[N, 3, H, W]` (normalised, padded to 16) and the
    /// shared unpadded size. Images of a batch must have one size (the
    /// official assigner builds every image's grid from its own size, and the
    /// loss needs them equal).
    pub fn batch_tensor(&self, samples: &[TrainSample]) -> Result<(Tensor, (usize, usize))> {
        let first = samples
            .first()
            .ok_or_else(|| Error::Train("empty batch".into()))?;
        let (w, h) = (first.image.width() as usize, first.image.height() as usize);
        if let Some(s) = samples
            .iter()
            .find(|s| (s.image.width() as usize, s.image.height() as usize) != (w, h))
        {
            return Err(Error::Train(format!(
                "{} is {}x{}, {} is {w}x{h}: one batch needs one image size",
                s.source,
                s.image.width(),
                s.image.height(),
                first.source
            )));
        }
        let (ph, pw) = (pad_to(h, TRAIN_SIZE_DIVISOR), pad_to(w, TRAIN_SIZE_DIVISOR));
        let t = crate::TestConfig::default();
        // One image per task (a serial pass of the step otherwise).
        let mut data = vec![0f32; samples.len() * 3 * ph * pw];
        data.par_chunks_mut(3 * ph * pw)
            .zip(samples)
            .try_for_each(|(out, s)| normalize_pad_into(&s.image, t.mean, t.std, (ph, pw), out))?;
        let x = Tensor::from_vec(data, (samples.len(), 3, ph, pw), self.net.device())?;
        Ok((x, (h, w)))
    }

    /// The batch tensor and its targets, sample `k` assigned with the
    /// randomness of `seed(k)`.
    fn inputs(
        &self,
        samples: &[TrainSample],
        seed: impl Fn(usize) -> u64,
    ) -> Result<(Tensor, BatchTargets)> {
        let (x, _) = self.batch_tensor(samples)?;
        let hc = &self.net.config().head;
        // The head's cells cover the padded batch (mmdet's featmap sizes);
        // points in the padding fall outside every box.
        let grid = Grid::new(x.dim(2)?, x.dim(3)?, &hc.strides)?;
        let mut per = Vec::with_capacity(samples.len());
        for (k, s) in samples.iter().enumerate() {
            let a = self.assign(s, &grid, seed(k))?;
            per.push(image_targets(
                &grid,
                &s.boxes,
                &s.labels,
                &a,
                hc.num_classes,
                hc.octave_base_scale,
                hc.normalizer,
            )?);
        }
        Ok((x, BatchTargets::new(&per, hc.num_classes, hc.normalizer)?))
    }

    /// The sampler's assignment of one sample, its randomness from `seed`.
    pub fn assign(&self, s: &TrainSample, grid: &Grid, seed: u64) -> Result<assign::Assignment> {
        let (w, h) = (s.image.width() as usize, s.image.height() as usize);
        let mut rng = Rng::new(seed);
        let cfg = &self.cfg.assign;
        match self.cfg.sampling {
            Sampling::Center => assign::center_sampling(grid, &s.boxes, h, w, cfg),
            Sampling::Mask => {
                let masks = s.masks.as_ref().ok_or_else(|| {
                    Error::Train(format!("{}: mask sampling needs visible masks", s.source))
                })?;
                let refs: Vec<&[u8]> = masks.iter().map(|m| m.as_raw().as_slice()).collect();
                assign::mask_sampling(grid, &s.boxes, &refs, h, w, cfg, &mut rng)
            }
            Sampling::Mbd => {
                // The solver works inside the image: amodal boxes (unclipped
                // augmentation) are cut to it for the maps.
                let inside: Vec<[f32; 4]> = s
                    .boxes
                    .iter()
                    .map(|&b| clip_box(b, w as f32, h as f32))
                    .collect();
                let maps = box_maps(s.image.as_raw(), h, w, &inside, &self.cfg.boxmap, &mut rng)?;
                let full: Vec<Vec<f32>> = maps.iter().map(|m| m.to_image_map(h, w)).collect();
                let refs: Vec<&[f32]> = full.iter().map(|m| &m[..]).collect();
                assign::visibility_sampling(grid, &s.boxes, &refs, h, w, cfg, &mut rng)
            }
        }
    }

    /// One iteration on `samples` (already augmented): forward, losses,
    /// backward, clipping, AdamW at the schedule's rate for [`Self::iter`].
    /// A non-finite loss stops with [`Error::NonFiniteLoss`] before any
    /// parameter changes.
    pub fn step(&mut self, samples: &[TrainSample]) -> Result<StepStats> {
        let iter = self.iter;
        let mut timing = StageTimes::default();
        let mut clock = Instant::now();
        let mut lap = |t: &mut f64| {
            let now = Instant::now();
            *t = (now - clock).as_secs_f64();
            clock = now;
        };
        let (x, targets) = self.inputs(samples, |k| {
            splitmix64(self.cfg.seed ^ splitmix64(iter) ^ (k as u64).rotate_left(40))
        })?;
        lap(&mut timing.targets);
        let out = self.net.forward(&x, true)?;
        let losses = radet_losses(&out.cls, &out.reg, &out.iou, &targets, &self.cfg.loss)?;
        let (lc, lb, li) = losses.values()?;
        lap(&mut timing.forward);
        if !(lc.is_finite() && lb.is_finite() && li.is_finite()) {
            return Err(Error::NonFiniteLoss {
                iter: self.iter,
                cls: lc,
                bbox: lb,
                iou: li,
            });
        }
        let grads = losses.total()?.backward()?;
        lap(&mut timing.backward);
        let vars = self.net.trainable();
        // Copies out and back on all threads (the step's serial part
        // otherwise).
        let mut g: Vec<Vec<f32>> = vars
            .par_iter()
            .map(|(_, v)| match grads.get(v.as_tensor()) {
                Some(t) => t.flatten_all()?.to_vec1::<f32>(),
                None => Ok(vec![0.0; v.as_tensor().elem_count()]),
            })
            .collect::<candle_core::Result<_>>()?;
        let norm = {
            let mut refs: Vec<&mut [f32]> = g.iter_mut().map(|v| &mut v[..]).collect();
            clip_grad_norm(&mut refs, self.cfg.max_grad_norm)
        };
        let lr = self.schedule.lr(self.iter);
        let mut p: Vec<Vec<f32>> = vars
            .par_iter()
            .map(|(_, v)| v.as_tensor().flatten_all()?.to_vec1::<f32>())
            .collect::<candle_core::Result<_>>()?;
        {
            let mut pr: Vec<&mut [f32]> = p.iter_mut().map(|v| &mut v[..]).collect();
            let gr: Vec<&[f32]> = g.iter().map(|v| &v[..]).collect();
            self.opt.step(&mut pr, &gr, lr)?;
        }
        vars.par_iter()
            .zip(p)
            .try_for_each(|((_, v), vals)| -> Result<()> {
                let t = Tensor::from_vec(vals, v.as_tensor().dims(), v.as_tensor().device())?;
                Ok(v.set(&t)?)
            })?;
        lap(&mut timing.optimizer);
        let stats = StepStats {
            iter: self.iter,
            lr,
            loss_cls: lc,
            loss_bbox: lb,
            loss_iou: li,
            grad_norm: norm,
            positives: targets.positive_weight(),
            timing,
        };
        self.iter += 1;
        Ok(stats)
    }

    /// The three losses on `samples` without learning: BatchNorm on its
    /// running statistics, no backward, no step (validation).
    pub fn evaluate(&self, samples: &[TrainSample]) -> Result<StepStats> {
        let (x, targets) = self.inputs(samples, |k| {
            splitmix64(self.cfg.seed ^ 0xE7A1 ^ (k as u64).rotate_left(40))
        })?;
        let out = self.net.forward(&x, false)?;
        let losses = radet_losses(&out.cls, &out.reg, &out.iou, &targets, &self.cfg.loss)?;
        let (lc, lb, li) = losses.values()?;
        Ok(StepStats {
            iter: self.iter,
            lr: self.schedule.lr(self.iter),
            loss_cls: lc,
            loss_bbox: lb,
            loss_iou: li,
            grad_norm: 0.0,
            positives: targets.positive_weight(),
            timing: StageTimes::default(),
        })
    }

    /// Writes the training checkpoint (weights, AdamW moments, step count,
    /// iteration, seed) atomically: a temporary file, then rename.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let mut tensors = self.net.tensors()?;
        let dev = Device::Cpu;
        for (n, m) in self.names.iter().zip(&self.opt.moments) {
            let len = m.exp_avg.len();
            tensors.push((
                format!("optim.exp_avg.{n}"),
                Tensor::from_slice(&m.exp_avg, len, &dev)?,
            ));
            tensors.push((
                format!("optim.exp_avg_sq.{n}"),
                Tensor::from_slice(&m.exp_avg_sq, len, &dev)?,
            ));
        }
        let mut meta = BTreeMap::new();
        meta.insert(METADATA_KEY.to_string(), self.net.config().to_json());
        meta.insert(FORMAT_KEY.to_string(), FORMAT_VERSION.to_string());
        meta.insert("radet.train.iter".into(), self.iter.to_string());
        meta.insert("radet.train.adamw_step".into(), self.opt.step.to_string());
        meta.insert("radet.train.seed".into(), self.cfg.seed.to_string());
        write_tensors(path, &tensors, &meta)
    }

    /// Restores weights, moments, step and iteration from
    /// [`Self::save_checkpoint`]'s file (the same architecture and options).
    pub fn resume(&mut self, path: &Path) -> Result<()> {
        let h = crate::weights::read_header(path)?;
        let get = |k: &str| -> Result<u64> {
            h.metadata
                .get(k)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| {
                    Error::Train(format!("{}: no `{k}` in the checkpoint", path.display()))
                })
        };
        let iter = get("radet.train.iter")?;
        let step = get("radet.train.adamw_step")?;
        let all: HashMap<String, Tensor> = candle_core::safetensors::load(path, &Device::Cpu)?;
        self.net.set_tensors(&all)?;
        let mut moments = Vec::with_capacity(self.names.len());
        for n in &self.names {
            let take = |k: String| -> Result<Vec<f32>> {
                all.get(&k)
                    .ok_or_else(|| {
                        Error::Train(format!("{}: checkpoint lacks `{k}`", path.display()))
                    })?
                    .flatten_all()?
                    .to_vec1::<f32>()
                    .map_err(Into::into)
            };
            moments.push(Moments {
                exp_avg: take(format!("optim.exp_avg.{n}"))?,
                exp_avg_sq: take(format!("optim.exp_avg_sq.{n}"))?,
            });
        }
        self.opt.moments = moments;
        self.opt.step = step;
        self.iter = iter;
        Ok(())
    }
}
