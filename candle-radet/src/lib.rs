//! # candle-radet
//!
//! RADet ("Rigidity-Aware Detection for 6D Object Pose Estimation", CVPR 2023)
//! on [candle](https://github.com/huggingface/candle): load converted official
//! checkpoints, run the official test pipeline on a CPU, get the official boxes.
//!
//! Data flows one way: image → [`preprocess`] → [`model`] → [`postprocess`] →
//! [`fusion`] → detections. Pure algorithms (box coding, fusion, the visibility
//! map, sampling) work on slices and need no tensors.
//!
//! ```no_run
//! use candle_radet::{detector::Detector, Fusion};
//! let mut det = Detector::load("weights/default.safetensors", &candle_core::Device::Cpu)?;
//! det.set_fusion(Fusion::Vote); // or GlobalVote (one per class), Nms
//! let img = candle_radet::preprocess::load_image("photo.jpg")?;
//! for d in det.detect(&img)? {
//!     // boxes in original pixels: [x1, y1, x2, y2]
//!     println!("{} {:.3} {:?}", d.class_name, d.score, d.bbox);
//! }
//! // Lower level: candidates for your own fusion.
//! let p = det.preprocess(&img)?;
//! let cands = det.candidates(&det.forward(&p.tensor)?, 0, &p.meta)?;
//! println!("{} candidates", cands.boxes.len());
//! # Ok::<(), candle_radet::Error>(())
//! ```

#![deny(unsafe_op_in_unsafe_fn)]

pub mod config;
pub mod error;
pub mod fsutil;
pub mod presets;
pub mod weights;

pub mod imgops;
pub mod preprocess;

pub mod boxes;
pub mod fusion;
pub mod postprocess;

pub mod kernels;
pub mod model;

pub mod detector;

pub mod assign;
pub mod visibility;

pub mod train;

pub mod bop;
pub mod draw;
pub mod eval;
pub mod synth;

pub use candle_nn::VarBuilder;
pub use config::{Config, Fusion, FusionConfig, TestConfig};
pub use detector::{Detection, Detector, DetectorBuilder};
pub use error::{Error, Result};
pub use model::{HeadOutputs, RadetModel};
