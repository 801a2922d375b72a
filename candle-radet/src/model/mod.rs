//! The RADet network: ResNet backbone → FPN → RADet head, built on the
//! official checkpoint key names (`backbone.*`, `neck.*`, `bbox_head.*`).
//!
//! ```no_run
//! use candle_core::{DType, Device, Tensor};
//! use candle_radet::model::RadetModel;
//! # fn main() -> candle_radet::Result<()> {
//! let dev = Device::Cpu;
//! let (cfg, tensors) = candle_radet::weights::open("weights/default.safetensors".as_ref())?;
//! let vb = candle_nn::VarBuilder::from_backend(Box::new(tensors), DType::F32, dev.clone());
//! let model = RadetModel::new(&cfg, vb)?;
//! let x = Tensor::zeros((1, 3, 480, 640), DType::F32, &dev)?;
//! let out = model.forward(&x)?; // per-level cls / reg / iou
//! assert_eq!(out.cls.len(), 5);
//! # Ok(()) }
//! ```

pub mod conv;
pub mod fpn;
pub mod head;
pub mod resnet;

use std::sync::Arc;

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

pub use conv::ConvLayer;
pub use fpn::Fpn;
pub use head::{HeadOutputs, RadetHead};
pub use resnet::ResNet;

use crate::config::Config;
use crate::kernels::KernelOptions;

/// Backbone, neck and head, exposed separately so each stage can be run
/// (and timed) on its own, with the [`KernelOptions`] they were built with.
#[derive(Clone, Debug)]
pub struct RadetModel {
    pub backbone: ResNet,
    pub neck: Fpn,
    pub head: RadetHead,
    options: KernelOptions,
    /// The model's own thread pool ([`KernelOptions::threads`]).
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl RadetModel {
    /// The network for the default [`KernelOptions`].
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Self::with_options(cfg, vb, &KernelOptions::default())
    }

    /// The network with every layer packed for the kernels `opts` selects
    /// on this CPU. They hold for every run, on whatever thread it happens
    /// (they are stored in the layers); with `opts.threads`, the model runs
    /// on its own rayon pool of that many threads.
    pub fn with_options(cfg: &Config, vb: VarBuilder, opts: &KernelOptions) -> Result<Self> {
        let pool = match opts.threads {
            Some(n) => Some(Arc::new(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n.max(1))
                    .thread_name(|i| format!("radet-{i}"))
                    .build()
                    .map_err(|e| candle_core::Error::Msg(format!("thread pool: {e}")))?,
            )),
            None => None,
        };
        let backbone = ResNet::with_options(&cfg.backbone, vb.pp("backbone"), opts)?;
        let neck = Fpn::with_options(&cfg.neck, vb.pp("neck"), opts)?;
        let head = RadetHead::with_options(&cfg.head, cfg.neck.num_outs, vb.pp("bbox_head"), opts)?;
        Ok(Self {
            backbone,
            neck,
            head,
            options: opts.clone(),
            pool,
        })
    }

    /// The options the layers were built with.
    pub fn options(&self) -> &KernelOptions {
        &self.options
    }

    /// Runs `f` where the model's layers should run: on the model's own
    /// pool if it has one, else on a thread of rayon's global pool
    /// ([`crate::kernels::on_worker`]). Wrap direct calls of the stages
    /// (`backbone.forward`, ...) in it; the entry points below do.
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        match &self.pool {
            Some(p) => p.install(f),
            None => crate::kernels::on_worker(f),
        }
    }

    /// The threads the model's layers run on.
    pub fn threads(&self) -> usize {
        self.install(rayon::current_num_threads)
    }

    /// All intermediate features: C2..C5 and P3..P7.
    pub fn features(&self, x: &Tensor) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        self.install(|| {
            let c = self.backbone.forward(x)?;
            let p = self.neck.forward(&c[1..])?;
            Ok((c, p))
        })
    }

    /// `[N, 3, H, W]` normalised, padded input → per-level head outputs.
    pub fn forward(&self, x: &Tensor) -> Result<HeadOutputs> {
        self.install(|| self.forward_here(x))
    }

    /// [`Self::forward`] on the calling thread's pool (for callers that
    /// chose the threads themselves, as one image per core does).
    pub(crate) fn forward_here(&self, x: &Tensor) -> Result<HeadOutputs> {
        let c = self.backbone.forward(x)?;
        let p = self.neck.forward(&c[1..])?;
        self.head.forward(&p)
    }
}
