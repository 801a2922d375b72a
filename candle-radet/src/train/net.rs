//! The RADet network for training: the architecture and official key names
//! of [`crate::model`] (ResNet with Bottleneck or BasicBlock, FPN, the head
//! with GroupNorm and per-level scales), on candle's own differentiable ops
//! with every tensor a [`Var`] of a [`VarMap`], so `backward` reaches them.
//!
//! Two modes ([`BnMode`]):
//! - fine-tuning (the released configs): every BatchNorm uses its running
//!   statistics and never updates them (`norm_eval`), but γ/β of layers 2-4
//!   learn; `frozen_stages = 1` leaves the stem and layer1 without gradient.
//! - from scratch: BatchNorm normalises with the batch's statistics and
//!   updates its running averages (momentum 0.1, unbiased variance), all
//!   parameters learn; the saved running statistics fold at load like any BN.
//!
//! Differences from candle's stock ops, all for the backward pass: strided
//! convolutions read an explicitly padded and cropped input (candle's conv
//! backward takes one output padding for both axes, wrong when height and
//! width differ in parity); the stem's 3x3/2 max-pool with padding and the
//! FPN's non-integer nearest upsampling are ops of their own here.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;

use crate::config::{Config, FORMAT_KEY, FORMAT_VERSION, METADATA_KEY};
use crate::error::{Error, Result};
use crate::kernels::{conv_norm_act, conv_norm_add_relu, ConvNorm, Norm};
use crate::visibility::Rng;
use crate::weights::{self, expected_tensors, SrcDtype, TensorView};

/// BatchNorm eps (PyTorch default).
pub const BN_EPS: f64 = 1e-5;
/// GroupNorm eps (mmcv default).
pub const GN_EPS: f64 = 1e-5;

/// How the backbone's BatchNorms behave in training.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BnMode {
    /// Running statistics, never updated (`norm_eval=True`).
    Frozen,
    /// Batch statistics in training, running averages updated with `momentum`.
    Batch { momentum: f64 },
}

/// Training-network options.
#[derive(Debug, Clone, PartialEq)]
pub struct NetOptions {
    pub bn: BnMode,
    /// Backbone stages without gradient: 0 none, 1 the stem and layer1
    /// (`frozen_stages=1`), k the stem and layers 1..=k.
    pub frozen_stages: usize,
}

impl NetOptions {
    /// Fine-tuning an official checkpoint: frozen BN statistics, stem + layer1 frozen.
    pub fn fine_tune() -> Self {
        Self {
            bn: BnMode::Frozen,
            frozen_stages: 1,
        }
    }

    /// From scratch: batch-statistics BN, everything trained.
    pub fn scratch() -> Self {
        Self {
            bn: BnMode::Batch { momentum: 0.1 },
            frozen_stages: 0,
        }
    }
}

/// Per-level head outputs, each `[N, ·, H_l, W_l]`: cls logits, TBLR
/// distances (after scale and ReLU), iou logits.
#[derive(Debug, Clone)]
pub struct TrainOutputs {
    pub cls: Vec<Tensor>,
    pub reg: Vec<Tensor>,
    pub iou: Vec<Tensor>,
}

/// The network, its [`VarMap`] and which tensors learn.
pub struct TrainNet {
    cfg: Config,
    opts: NetOptions,
    varmap: VarMap,
    /// Official names and shapes in state-dict order.
    order: Vec<(String, Vec<usize>)>,
    vars: HashMap<String, Var>,
    device: Device,
    dtype: DType,
}

impl std::fmt::Debug for TrainNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainNet")
            .field("opts", &self.opts)
            .field("tensors", &self.order.len())
            .finish()
    }
}

fn is_buffer(name: &str) -> bool {
    name.ends_with(".running_mean") || name.ends_with(".running_var")
}

impl TrainNet {
    /// From `tensors` holding every official key of `cfg` (any float dtype).
    pub fn from_tensors(
        cfg: &Config,
        tensors: &HashMap<String, Tensor>,
        opts: NetOptions,
        device: &Device,
    ) -> Result<Self> {
        Self::from_tensors_as(cfg, tensors, opts, device, DType::F32)
    }

    /// [`Self::from_tensors`] holding every tensor as `dtype` (f64 for
    /// precision checks; training runs f32).
    pub fn from_tensors_as(
        cfg: &Config,
        tensors: &HashMap<String, Tensor>,
        opts: NetOptions,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        cfg.validate()?;
        let order = expected_tensors(cfg)?;
        let varmap = VarMap::new();
        let mut vars = HashMap::new();
        for (name, shape) in &order {
            let t = tensors
                .get(name)
                .ok_or_else(|| Error::Train(format!("initial weights lack `{name}`")))?;
            if t.dims() != shape.as_slice() {
                return Err(Error::Train(format!(
                    "initial weight `{name}` has shape {:?}, the architecture needs {shape:?}",
                    t.dims()
                )));
            }
            let v = Var::from_tensor(&t.to_dtype(dtype)?.to_device(device)?)?;
            vars.insert(name.clone(), v.clone());
            varmap
                .data()
                .lock()
                .expect("varmap lock")
                .insert(name.clone(), v);
        }
        Ok(Self {
            cfg: cfg.clone(),
            opts,
            varmap,
            order,
            vars,
            device: device.clone(),
            dtype,
        })
    }

    /// A copy of this network holding its tensors as `dtype`.
    pub fn with_dtype(&self, dtype: DType) -> Result<Self> {
        let t: HashMap<String, Tensor> = self.tensors()?.into_iter().collect();
        Self::from_tensors_as(&self.cfg, &t, self.opts.clone(), &self.device, dtype)
    }

    /// From a converted `.safetensors` (its config from the metadata).
    pub fn load(path: &Path, opts: NetOptions, device: &Device) -> Result<Self> {
        let cfg = weights::check(path)?;
        let tensors = candle_core::safetensors::load(path, &Device::Cpu)?;
        Self::from_tensors(&cfg, &tensors, opts, device)
    }

    /// From scratch with mmdet's initialisation, seeded: backbone convs
    /// kaiming-normal (fan_out, ReLU), BN γ 1 β 0 except the last BN of each
    /// residual block at γ 0 (`zero_init_residual`), FPN convs xavier-uniform,
    /// head convs normal(0, 0.01), `atss_cls` bias at the 0.01 prior
    /// (−log(99)), biases 0, GN γ 1 β 0, running mean 0 / var 1, scales 1.
    pub fn init(cfg: &Config, seed: u64, opts: NetOptions, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let order = expected_tensors(cfg)?;
        let mut rng = Rng::new(seed);
        let last_bn = if cfg.backbone.bottleneck() {
            ".bn3."
        } else {
            ".bn2."
        };
        let mut tensors = HashMap::new();
        for (name, shape) in &order {
            let n: usize = shape.iter().product();
            let vals: Vec<f32> = if name.ends_with(".running_var") {
                vec![1.0; n]
            } else if name.ends_with(".running_mean") {
                vec![0.0; n]
            } else if name.ends_with(".scale") {
                vec![1.0; n]
            } else if shape.len() == 4 {
                let fan_out = shape[0] * shape[2] * shape[3];
                let fan_in = shape[1] * shape[2] * shape[3];
                if name.starts_with("backbone.") {
                    normal(&mut rng, n, (2.0 / fan_out as f64).sqrt())
                } else if name.starts_with("neck.") {
                    let b = (6.0 / (fan_in + fan_out) as f64).sqrt();
                    (0..n)
                        .map(|_| ((rng.next_f64() * 2.0 - 1.0) * b) as f32)
                        .collect()
                } else {
                    normal(&mut rng, n, 0.01)
                }
            } else if name == "bbox_head.atss_cls.bias" {
                vec![-((1.0f64 - 0.01) / 0.01).ln() as f32; n]
            } else if name.ends_with(".bias")
                || (name.starts_with("backbone.layer") && name.contains(last_bn))
            {
                // Biases, and the BN γ of each block's last norm.
                vec![0.0; n]
            } else {
                vec![1.0; n] // BN / GN γ
            };
            tensors.insert(
                name.clone(),
                Tensor::from_vec(vals, shape.as_slice(), &Device::Cpu)?,
            );
        }
        Self::from_tensors(cfg, &tensors, opts, device)
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Names the classes and their BOP category ids in the saved model's
    /// metadata (what `Detector` labels with and `bop` writes as `obj_id`),
    /// e.g. when fine-tuning weights converted for another class list.
    /// The count must equal the network's class count.
    pub fn set_classes(&mut self, pairs: &[(u32, String)], dataset: Option<String>) -> Result<()> {
        if pairs.len() != self.cfg.classes.len() {
            return Err(Error::InvalidConfig(format!(
                "{} classes given for a network with {}",
                pairs.len(),
                self.cfg.classes.len()
            )));
        }
        self.cfg.classes = pairs.iter().map(|p| p.1.clone()).collect();
        self.cfg.category_ids = Some(pairs.iter().map(|p| p.0).collect());
        self.cfg.dataset = dataset;
        Ok(())
    }
    /// Sets the saved model's test resize target to the training size
    /// (`(width, height)`, stored as `(long, short)`), so inference sees
    /// objects at the scale they were trained at.
    pub fn set_input_size(&mut self, (w, h): (u32, u32)) {
        self.cfg.test.input_size = (w.max(h), w.min(h));
    }
    /// Whether the saved model clamps its boxes to the image (its
    /// [`TestConfig::clip_border`](crate::TestConfig::clip_border)); off
    /// for a model trained on boxes past the border.
    pub fn set_clip_border(&mut self, on: bool) {
        self.cfg.test.clip_border = on;
    }

    pub fn options(&self) -> &NetOptions {
        &self.opts
    }
    pub fn device(&self) -> &Device {
        &self.device
    }
    /// The [`VarMap`] holding every tensor (parameters and BN statistics).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Whether parameter `name` is frozen (no gradient) under the options.
    pub fn is_frozen(&self, name: &str) -> bool {
        let k = self.opts.frozen_stages;
        if k == 0 {
            return false;
        }
        if name.starts_with("backbone.conv1.") || name.starts_with("backbone.bn1.") {
            return true;
        }
        (1..=k).any(|i| name.starts_with(&format!("backbone.layer{i}.")))
    }

    /// Parameter names (no BN statistics) in state-dict order.
    pub fn parameter_names(&self) -> Vec<String> {
        self.order
            .iter()
            .filter(|(n, _)| !is_buffer(n))
            .map(|(n, _)| n.clone())
            .collect()
    }

    /// The trainable parameters in state-dict order.
    pub fn trainable(&self) -> Vec<(String, Var)> {
        self.parameter_names()
            .into_iter()
            .filter(|n| !self.is_frozen(n))
            .map(|n| {
                let v = self.vars[&n].clone();
                (n, v)
            })
            .collect()
    }

    /// The frozen parameters' names in state-dict order.
    pub fn frozen(&self) -> Vec<String> {
        self.parameter_names()
            .into_iter()
            .filter(|n| self.is_frozen(n))
            .collect()
    }

    /// The [`Var`] of an official key.
    pub fn var(&self, name: &str) -> Option<&Var> {
        self.vars.get(name)
    }

    /// A tensor for the forward pass: the Var itself if it learns,
    /// detached otherwise.
    fn p(&self, name: &str) -> Result<Tensor> {
        let v = self
            .vars
            .get(name)
            .ok_or_else(|| Error::Train(format!("no tensor `{name}`")))?;
        if is_buffer(name) || self.is_frozen(name) {
            Ok(v.as_tensor().detach())
        } else {
            Ok(v.as_tensor().clone())
        }
    }

    /// `[N, 3, H, W]` normalised padded input → per-level head outputs.
    /// `train`: batch-statistics BN updates its running averages (in
    /// [`BnMode::Batch`]); with `train = false` every BN uses its running
    /// statistics (evaluation).
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<TrainOutputs> {
        let c = self.backbone(x, train)?;
        let p = self.fpn(&c[1..])?;
        self.head(&p)
    }

    /// C2..C5.
    pub fn backbone(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let bb = &self.cfg.backbone;
        let blocks = bb.stage_blocks()?;
        let w = self.p("backbone.conv1.weight")?;
        let mut x = self.conv_bn(x, &w, "backbone.bn1", (2, 3), train, (true, true), None)?;
        let mut outs = Vec::with_capacity(4);
        for (i, &n) in blocks.iter().enumerate() {
            for b in 0..n {
                let stride = if i > 0 && b == 0 { 2 } else { 1 };
                let pre = format!("backbone.layer{}.{b}", i + 1);
                x = self.block(&x, &pre, stride, train)?;
            }
            outs.push(x.clone());
        }
        Ok(outs)
    }

    fn block(&self, x: &Tensor, pre: &str, stride: usize, train: bool) -> Result<Tensor> {
        let ds = format!("{pre}.downsample.0.weight");
        let short = if self.vars.contains_key(&ds) {
            let bn = format!("{pre}.downsample.1");
            self.conv_bn(
                x,
                &self.p(&ds)?,
                &bn,
                (stride, 0),
                train,
                (false, false),
                None,
            )?
        } else {
            x.clone()
        };
        // conv `i` then bn `i`, at (stride, padding), then ReLU; the last
        // one adds the shortcut before its ReLU (one op).
        let layer = |x: &Tensor, i: usize, at: (usize, usize), residual: Option<&Tensor>| {
            let w = self.p(&format!("{pre}.conv{i}.weight"))?;
            self.conv_bn(
                x,
                &w,
                &format!("{pre}.bn{i}"),
                at,
                train,
                (true, false),
                residual,
            )
        };
        if self.cfg.backbone.bottleneck() {
            let y = layer(x, 1, (1, 0), None)?;
            let y = layer(&y, 2, (stride, 1), None)?;
            layer(&y, 3, (1, 0), Some(&short))
        } else {
            let y = layer(x, 1, (stride, 1), None)?;
            layer(&y, 2, (1, 1), Some(&short))
        }
    }

    /// `conv(x, w)` at `(stride, padding)`, then BatchNorm `pre` (then ReLU
    /// and the stem's max pool as `(relu, pool)` say; with `residual`, it
    /// is added before the ReLU), as one op ([`conv_norm_act`],
    /// [`conv_norm_add_relu`]): batch statistics when training a
    /// [`BnMode::Batch`] network (updating the running averages), the
    /// running statistics otherwise.
    #[allow(clippy::too_many_arguments)]
    fn conv_bn(
        &self,
        x: &Tensor,
        w: &Tensor,
        pre: &str,
        (stride, pad): (usize, usize),
        train: bool,
        (relu, pool): (bool, bool),
        residual: Option<&Tensor>,
    ) -> Result<Tensor> {
        let gamma = self.p(&format!("{pre}.weight"))?;
        let beta = self.p(&format!("{pre}.bias"))?;
        let fused = |spec: ConvNorm<'_>| -> Result<crate::kernels::NormOutput> {
            Ok(match residual {
                None => conv_norm_act(x, w, &gamma, &beta, spec)?,
                Some(r) => conv_norm_add_relu(x, w, &gamma, &beta, r, spec)?,
            })
        };
        let spec = |norm| ConvNorm {
            stride,
            pad,
            norm,
            eps: BN_EPS,
            relu,
            pool,
        };
        match (self.opts.bn, train) {
            (BnMode::Batch { momentum }, true) => {
                let out = fused(spec(Norm::Batch))?;
                // Running averages (PyTorch: unbiased batch variance) over
                // the conv's output, `n · ho · wo` values per channel.
                let (n, _, h, wd) = x.dims4()?;
                let k = w.dims4()?.2;
                let side = |s: usize| (s + 2 * pad - k) / stride + 1;
                let m = (n * side(h) * side(wd)) as f64;
                let unbiased = if m > 1.0 { m / (m - 1.0) } else { 1.0 };
                for (name, stat, k) in [
                    ("running_mean", &out.mean, 1.0),
                    ("running_var", &out.var, unbiased),
                ] {
                    let v = &self.vars[&format!("{pre}.{name}")];
                    let old: Vec<f32> = v
                        .as_tensor()
                        .to_dtype(DType::F64)?
                        .to_vec1::<f64>()?
                        .iter()
                        .zip(stat)
                        .map(|(o, s)| (o * (1.0 - momentum) + s * k * momentum) as f32)
                        .collect();
                    v.set(&Tensor::new(old, v.device())?.to_dtype(v.dtype())?)?;
                }
                Ok(out.y)
            }
            _ => {
                let f = |s: &str| -> Result<Vec<f32>> {
                    Ok(self
                        .p(&format!("{pre}.{s}"))?
                        .to_dtype(DType::F32)?
                        .to_vec1()?)
                };
                let (mean, var) = (f("running_mean")?, f("running_var")?);
                let frozen = Norm::Frozen {
                    mean: &mean,
                    var: &var,
                };
                Ok(fused(spec(frozen))?.y)
            }
        }
    }

    /// P3..P7 from C3..C5.
    pub fn fpn(&self, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        let n = inputs.len();
        let mut lat = Vec::with_capacity(n);
        for (i, x) in inputs.iter().enumerate() {
            let pre = format!("neck.lateral_convs.{i}.conv");
            lat.push(conv(
                x,
                &self.p(&format!("{pre}.weight"))?,
                Some(&self.p(&format!("{pre}.bias"))?),
                1,
                0,
            )?);
        }
        for i in (1..n).rev() {
            lat[i - 1] = crate::kernels::add_upsampled(&lat[i - 1], &lat[i])?;
        }
        let fpn = |x: &Tensor, i: usize, stride: usize| -> Result<Tensor> {
            let pre = format!("neck.fpn_convs.{i}.conv");
            conv(
                x,
                &self.p(&format!("{pre}.weight"))?,
                Some(&self.p(&format!("{pre}.bias"))?),
                stride,
                1,
            )
            .map_err(Into::into)
        };
        let mut outs = Vec::with_capacity(self.cfg.neck.num_outs);
        for (i, l) in lat.iter().enumerate() {
            outs.push(fpn(l, i, 1)?);
        }
        for i in n..self.cfg.neck.num_outs {
            let prev = outs.last().expect("a level").clone();
            outs.push(fpn(&prev, i, 2)?);
        }
        Ok(outs)
    }

    /// The head on every level.
    pub fn head(&self, feats: &[Tensor]) -> Result<TrainOutputs> {
        let h = &self.cfg.head;
        let mut out = TrainOutputs {
            cls: Vec::new(),
            reg: Vec::new(),
            iou: Vec::new(),
        };
        let pred = |x: &Tensor, name: &str| -> Result<Tensor> {
            let pre = format!("bbox_head.{name}");
            conv(
                x,
                &self.p(&format!("{pre}.weight"))?,
                Some(&self.p(&format!("{pre}.bias"))?),
                1,
                1,
            )
            .map_err(Into::into)
        };
        let reg_iou = {
            let p = |name: &str, s: &str| self.p(&format!("bbox_head.{name}.{s}"));
            let cat = |s: &str| -> Result<Tensor> {
                Ok(Tensor::cat(
                    &[p("atss_reg", s)?, p("atss_centerness", s)?],
                    0,
                )?)
            };
            (cat("weight")?, cat("bias")?)
        };
        for (l, x) in feats.iter().enumerate() {
            let tower = |name: &str| -> Result<Tensor> {
                let mut y = x.clone();
                for i in 0..h.stacked_convs {
                    let pre = format!("bbox_head.{name}.{i}");
                    let spec = ConvNorm {
                        stride: 1,
                        pad: 1,
                        norm: Norm::Group(h.gn_groups),
                        eps: GN_EPS,
                        relu: true,
                        pool: false,
                    };
                    y = conv_norm_act(
                        &y,
                        &self.p(&format!("{pre}.conv.weight"))?,
                        &self.p(&format!("{pre}.gn.weight"))?,
                        &self.p(&format!("{pre}.gn.bias"))?,
                        spec,
                    )?
                    .y;
                }
                Ok(y)
            };
            let c = tower("cls_convs")?;
            let r = tower("reg_convs")?;
            let scale = self.p(&format!("bbox_head.scales.{l}.scale"))?;
            out.cls.push(pred(&c, "atss_cls")?);
            // The box (4) and IoU (1) convs read the same tower: one conv
            // of 5 outputs builds its columns once each way.
            let both = conv(&r, &reg_iou.0, Some(&reg_iou.1), 1, 1)?;
            out.reg
                .push(relu(&both.narrow(1, 0, 4)?.broadcast_mul(&scale)?)?);
            out.iou.push(both.narrow(1, 4, 1)?);
        }
        Ok(out)
    }

    /// Every tensor (parameters and BN statistics) in state-dict order, as f32.
    pub fn tensors(&self) -> Result<Vec<(String, Tensor)>> {
        self.order
            .iter()
            .map(|(n, _)| Ok((n.clone(), self.vars[n].as_tensor().to_dtype(DType::F32)?)))
            .collect()
    }

    /// Writes `model.safetensors`-style weights: official key names and the
    /// crate's `radet.config` metadata, so [`crate::Detector::load`] runs it.
    /// Atomic (temporary file, then rename).
    /// The inference [`crate::detector::Detector`] of the current weights,
    /// with BN folded exactly as when the saved model loads (for validation
    /// during training without a round trip through a file).
    pub fn detector(&self) -> Result<crate::detector::Detector> {
        let tensors: HashMap<String, Tensor> = self.tensors()?.into_iter().collect();
        let vb = candle_nn::VarBuilder::from_tensors(tensors, DType::F32, &self.device);
        crate::detector::Detector::new(self.cfg.clone(), vb, &self.device)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        self.save_as(path, weights::Dtype::F32)
    }

    /// [`TrainNet::save`] storing the tensors as `dtype` (F16 halves the
    /// file; inference computes in f32 either way).
    pub fn save_as(&self, path: &Path, dtype: weights::Dtype) -> Result<()> {
        let mut meta = BTreeMap::new();
        meta.insert(METADATA_KEY.to_string(), self.cfg.to_json());
        meta.insert(FORMAT_KEY.to_string(), FORMAT_VERSION.to_string());
        write_tensors_as(path, &self.tensors()?, &meta, dtype)
    }

    /// Replaces every tensor's value (e.g. on resume); shapes must match.
    pub fn set_tensors(&self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        for (name, shape) in &self.order {
            let t = tensors
                .get(name)
                .ok_or_else(|| Error::Train(format!("checkpoint lacks `{name}`")))?;
            if t.dims() != shape.as_slice() {
                return Err(Error::Train(format!(
                    "checkpoint tensor `{name}` has shape {:?}, expected {shape:?}",
                    t.dims()
                )));
            }
            self.vars[name].set(&t.to_dtype(self.dtype)?.to_device(&self.device)?)?;
        }
        Ok(())
    }
}

/// Writes named f32 tensors with `meta` through [`weights::write_safetensors`].
pub fn write_tensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    meta: &BTreeMap<String, String>,
) -> Result<()> {
    write_tensors_as(path, tensors, meta, weights::Dtype::F32)
}

/// [`write_tensors`] storing the tensors as `dtype`.
pub fn write_tensors_as(
    path: &Path,
    tensors: &[(String, Tensor)],
    meta: &BTreeMap<String, String>,
    dtype: weights::Dtype,
) -> Result<()> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, t)| {
            let v: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            Ok((n.clone(), t.dims().to_vec(), b))
        })
        .collect::<Result<_>>()?;
    let views: Vec<TensorView<'_>> = bytes
        .iter()
        .map(|(n, s, b)| TensorView {
            name: n,
            shape: s,
            dtype: SrcDtype::F32,
            data: b,
        })
        .collect();
    weights::write_safetensors(path, &views, dtype, meta)
}

fn normal(rng: &mut Rng, n: usize, std: f64) -> Vec<f32> {
    (0..n)
        .map(|_| {
            // Box–Muller.
            let u1 = rng.next_f64().max(1e-300);
            let u2 = rng.next_f64();
            ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos() * std) as f32
        })
        .collect()
}

/// A convolution (square kernel) plus optional bias: the im2col-GEMM op
/// with its own backward for f32 ([`crate::kernels::conv2d_train`]).
pub fn conv(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    pad: usize,
) -> candle_core::Result<Tensor> {
    match bias {
        Some(b) => crate::kernels::conv2d_bias_train(x, w, b, stride, pad),
        None => crate::kernels::conv2d_train(x, w, stride, pad),
    }
}

/// ReLU with PyTorch's gradient: zero where the input is not positive
/// (candle's own `relu` passes the gradient at exactly 0).
pub use crate::kernels::relu_train as relu;

#[cfg(test)]
mod tests {
    use super::*;

    fn max_abs(t: &Tensor) -> f64 {
        t.abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    /// The strided conv with mixed-parity sides: forward equals candle's
    /// padded conv, and its gradients match finite differences.
    #[test]
    fn strided_conv_backward_on_mixed_parity() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 3, 7, 10), &dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f64, 1.0, (4, 3, 3, 3), &dev)?)?;
        let y = conv(x.as_tensor(), w.as_tensor(), None, 2, 1)?;
        let want = x.as_tensor().conv2d(w.as_tensor(), 1, 2, 1, 1)?;
        assert_eq!(y.dims(), want.dims());
        assert!(max_abs(&(&y - &want)?) < 1e-12);
        let r = Tensor::randn(0f64, 1.0, y.dims(), &dev)?;
        let f = |x: &Tensor, w: &Tensor| (conv(x, w, None, 2, 1)? * &r)?.sum_all();
        let g = f(x.as_tensor(), w.as_tensor())?.backward()?;
        let gx = g.get(x.as_tensor()).unwrap();
        assert_eq!(gx.dims(), x.dims());
        let gx: Vec<f64> = gx.flatten_all()?.to_vec1()?;
        let x0: Vec<f64> = x.as_tensor().flatten_all()?.to_vec1()?;
        for i in (0..x0.len()).step_by(7) {
            let e = |d: f64| -> candle_core::Result<f64> {
                let mut v = x0.clone();
                v[i] += d;
                f(&Tensor::from_vec(v, x.dims(), &dev)?, w.as_tensor())?.to_scalar::<f64>()
            };
            let num = (e(1e-6)? - e(-1e-6)?) / 2e-6;
            assert!((num - gx[i]).abs() < 1e-6, "x[{i}]: {num} vs {}", gx[i]);
        }
        Ok(())
    }

    #[test]
    fn maxpool_and_upsample_gradients() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (1, 2, 5, 8), &dev)?)?;
        let y = crate::kernels::max_pool_3x3_s2(x.as_tensor())?;
        assert_eq!(y.dims(), [1, 2, 3, 4]);
        // Forward equals the max over the padded windows.
        let xv: Vec<f64> = x.as_tensor().flatten_all()?.to_vec1()?;
        let yv: Vec<f64> = y.flatten_all()?.to_vec1()?;
        let at = |c: usize, yy: isize, xx: isize| {
            if !(0..5).contains(&yy) || !(0..8).contains(&xx) {
                f64::NEG_INFINITY
            } else {
                xv[c * 40 + yy as usize * 8 + xx as usize]
            }
        };
        for c in 0..2 {
            for oy in 0..3 {
                for ox in 0..4 {
                    let mut m = f64::NEG_INFINITY;
                    for ky in -1..=1 {
                        for kx in -1..=1 {
                            m = m.max(at(c, 2 * oy + ky, 2 * ox + kx));
                        }
                    }
                    assert_eq!(yv[c * 12 + oy as usize * 4 + ox as usize], m);
                }
            }
        }
        let g = y.sum_all()?.backward()?;
        let gx: Vec<f64> = g.get(x.as_tensor()).unwrap().flatten_all()?.to_vec1()?;
        assert_eq!(gx.iter().sum::<f64>(), 24.0);
        // Nearest 3 → 7 (non-integer factor): each input's gradient counts its copies.
        let z = Var::from_tensor(&Tensor::randn(0f64, 1.0, (1, 1, 3, 2), &dev)?)?;
        let zero = Tensor::zeros((1, 1, 7, 5), DType::F64, &dev)?;
        let u = crate::kernels::add_upsampled(&zero, z.as_tensor())?;
        let g = u.sum_all()?.backward()?;
        let gz: Vec<f64> = g.get(z.as_tensor()).unwrap().flatten_all()?.to_vec1()?;
        // rows 0..7 → ⌊d·3/7⌋ = 0,0,0,1,1,2,2; cols 0..5 → ⌊d·2/5⌋ = 0,0,0,1,1.
        assert_eq!(gz, vec![9.0, 6.0, 6.0, 4.0, 6.0, 4.0]);
        Ok(())
    }

    #[test]
    fn frozen_and_trainable_sets() -> Result<()> {
        let cfg = Config::with_widths(18, 8, 32, vec!["a".into(), "b".into()]);
        let dev = Device::Cpu;
        let net = TrainNet::init(&cfg, 0, NetOptions::fine_tune(), &dev)?;
        let frozen = net.frozen();
        assert!(frozen.iter().all(|n| n.starts_with("backbone.conv1")
            || n.starts_with("backbone.bn1")
            || n.starts_with("backbone.layer1.")));
        assert!(frozen.contains(&"backbone.layer1.1.bn2.bias".to_string()));
        assert!(net
            .trainable()
            .iter()
            .any(|(n, _)| n == "backbone.layer2.0.bn1.weight"));
        assert!(net.trainable().iter().all(|(n, _)| !is_buffer(n)));
        let scratch = TrainNet::init(&cfg, 0, NetOptions::scratch(), &dev)?;
        assert!(scratch.frozen().is_empty());
        assert_eq!(scratch.trainable().len(), net.parameter_names().len());
        Ok(())
    }
}
