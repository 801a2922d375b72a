//! The RADet network: ResNet backbone → FPN → RADet head, built on the
//! official checkpoint key names (`backbone.*`, `neck.*`, `bbox_head.*`).
//!
//! ```no_run
//! use candle_core::{DType, Device, Tensor};
//! use candle_radet::{model::RadetModel, Config};
//! # fn main() -> candle_radet::Result<()> {
//! let dev = Device::Cpu;
//! let cfg = Config::r50(vec!["obj".into(); 21]);
//! let vb = unsafe {
//!     candle_nn::VarBuilder::from_mmaped_safetensors(&["weights/default.safetensors"], DType::F32, &dev)?
//! };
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

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

pub use conv::ConvLayer;
pub use fpn::Fpn;
pub use head::{HeadOutputs, RadetHead};
pub use resnet::ResNet;

use crate::config::Config;

/// Backbone, neck and head, exposed separately so each stage can be run
/// (and timed) on its own.
#[derive(Clone, Debug)]
pub struct RadetModel {
    pub backbone: ResNet,
    pub neck: Fpn,
    pub head: RadetHead,
}

impl RadetModel {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let backbone = ResNet::new(&cfg.backbone, vb.pp("backbone"))?;
        let neck = Fpn::new(&cfg.neck, vb.pp("neck"))?;
        let head = RadetHead::new(&cfg.head, cfg.neck.num_outs, vb.pp("bbox_head"))?;
        Ok(Self {
            backbone,
            neck,
            head,
        })
    }

    /// All intermediate features: C2..C5 and P3..P7 (run on a rayon pool
    /// thread, see [`crate::kernels::on_worker`]).
    pub fn features(&self, x: &Tensor) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        crate::kernels::on_worker(|| {
            let c = self.backbone.forward(x)?;
            let p = self.neck.forward(&c[1..])?;
            Ok((c, p))
        })
    }

    /// `[N, 3, H, W]` normalised, padded input → per-level head outputs.
    pub fn forward(&self, x: &Tensor) -> Result<HeadOutputs> {
        crate::kernels::on_worker(|| {
            let (_, p) = self.features(x)?;
            self.head.forward(&p)
        })
    }
}
