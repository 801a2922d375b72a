//! # radet-convert
//!
//! Converts official RADet (mmdetection 2.x) PyTorch checkpoints — the zip
//! form of torch ≥ 1.6 and the legacy pre-1.6 stream, mmcv checkpoint dicts
//! or bare state dicts, fp32 or fp16 — into candle-radet safetensors whose
//! `__metadata__` carries the full [`candle_radet::Config`] (see
//! [`candle_radet::weights`] for the metadata keys).
//!
//! Loading never executes anything: [`pickle`] is a data-only unpickler with
//! an allowlist of globals, and every size the file declares is checked
//! against the file before allocation.
//!
//! ```no_run
//! use radet_convert::{convert, ConvertOptions};
//! let opts = ConvertOptions { dataset: Some("ycbv".into()), ..Default::default() };
//! let summary = convert("ycbv.pth".as_ref(), "ycbv.safetensors".as_ref(), &opts)?;
//! println!("{summary}");
//! # Ok::<(), radet_convert::ConvertError>(())
//! ```

pub mod convert;
pub mod pickle;
pub mod pth;

use std::path::PathBuf;

pub use convert::{
    checked_config, convert, convert_with_progress, load_state_dict, remove_stale_temp_files,
    state_dict_from_bytes, temp_path, ConvertOptions, LoadedCheckpoint, Summary,
};

/// Everything that can go wrong while converting; each variant says what
/// and where (byte offset, tensor name, storage key, …).
#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// Neither a zip archive nor a pickle stream, or a zip that is not a
    /// torch checkpoint.
    #[error("not a PyTorch checkpoint: {reason}")]
    NotACheckpoint { reason: String },

    /// The file ends before a declared structure does.
    #[error("truncated checkpoint: {what}")]
    Truncated { what: String },

    /// A malformed zip archive.
    #[error("bad zip archive: {reason}")]
    Zip { reason: String },

    /// A legacy stream that does not start with torch's magic number.
    #[error("wrong magic number for a legacy torch checkpoint: found {found}, expected 0x1950a86a20f9469cfc6c")]
    BadMagic { found: String },

    #[error("unknown pickle opcode 0x{opcode:02x} at byte {at}")]
    UnknownOpcode { at: usize, opcode: u8 },

    #[error("unsupported pickle opcode {name} at byte {at}")]
    UnsupportedOpcode { at: usize, name: String },

    /// A global outside the allowlist (the pickle wanted to call or build it).
    #[error("forbidden global `{module}.{name}` at byte {at}: checkpoints may only use OrderedDict, torch tensor rebuild functions and storage types; nothing was executed")]
    ForbiddenGlobal {
        at: usize,
        module: String,
        name: String,
    },

    /// A malformed pickle (stack underflow, wrong argument types, …).
    #[error("malformed pickle at byte {at}: {reason}")]
    Pickle { at: usize, reason: String },

    /// A storage that is missing, too short for its tensor, or inconsistent.
    #[error("{tensor}: {reason}")]
    Storage { tensor: String, reason: String },

    /// A tensor with an impossible shape, stride or offset.
    #[error("tensor `{tensor}`: {reason}")]
    BadTensor { tensor: String, reason: String },

    #[error("unsupported checkpoint: {what}")]
    Unsupported { what: String },

    /// The unpickled object is not a (checkpoint with a) state dict.
    #[error("not a RADet checkpoint: {reason}")]
    Layout { reason: String },

    /// The tensors do not describe a RADet ResNet-FPN-head network.
    #[error("cannot infer the architecture: {reason}")]
    Architecture { reason: String },

    /// Missing, unexpected or wrong-shape tensors, or a write error.
    #[error(transparent)]
    Weights(#[from] candle_radet::Error),

    /// Tensors with NaN or Inf values.
    #[error("{} tensors hold NaN or Inf values (pass --allow-nonfinite to convert anyway): {}", .tensors.len(), .tensors.join(", "))]
    NonFinite { tensors: Vec<String> },

    /// Class names that do not fit the head.
    #[error("classes: {reason}")]
    Classes { reason: String },

    #[error("{path} exists (pass --force to overwrite)")]
    OutputExists { path: PathBuf },

    #[error("output {path} is the input checkpoint; refusing to overwrite it")]
    SameAsInput { path: PathBuf },

    #[error("invalid option: {0}")]
    InvalidOption(String),
}
