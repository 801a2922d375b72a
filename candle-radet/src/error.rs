//! The library's error type: each variant says what was wrong and where.
//!
//! Sections are owned by modules; add variants to your module's section.

use std::path::PathBuf;

/// Everything that can go wrong in candle-radet.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    // --- general -------------------------------------------------------
    #[error("invalid argument: {0}")]
    InvalidArgument(String),

    #[error("invalid config: {0}")]
    InvalidConfig(String),

    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error(transparent)]
    Candle(#[from] candle_core::Error),

    #[error("could not start the worker threads of detect_batch: {0}")]
    ThreadPool(String),
    // --- weights / loading ----------------------------------------------
    /// The file is not a safetensors file (or its header is malformed).
    #[error("{path}: not a valid safetensors file: {reason}")]
    NotSafetensors { path: PathBuf, reason: String },

    /// The 8-byte header length does not fit the file.
    #[error(
        "{path}: safetensors header length {declared} does not fit a file of {file_len} bytes"
    )]
    HeaderLength {
        path: PathBuf,
        declared: u64,
        file_len: u64,
    },

    /// `__metadata__` lacks our configuration or it does not parse/validate.
    #[error("{path}: metadata: {reason}")]
    Metadata { path: PathBuf, reason: String },

    /// A `train` checkpoint (`last.safetensors`: the weights plus AdamW
    /// state) given where a model is expected.
    #[error("{path}: a training checkpoint (weights plus optimiser state), not a model: load the run's model.safetensors")]
    TrainingCheckpoint { path: PathBuf },
    /// The tensors do not match the architecture of the configuration.
    #[error("{path}: tensors do not match the architecture: {}", mismatch_text(.missing, .unexpected, .wrong_shape))]
    TensorMismatch {
        path: PathBuf,
        missing: Vec<String>,
        unexpected: Vec<String>,
        wrong_shape: Vec<String>,
    },

    /// The metadata's class list disagrees with the classification head.
    #[error("{path}: metadata lists {classes} classes but `bbox_head.atss_cls.weight` has {head} output channels")]
    ClassCount {
        path: PathBuf,
        classes: usize,
        head: usize,
    },
    // --- images / preprocessing -----------------------------------------
    /// An image with no pixels (width or height 0).
    #[error("empty image ({width}x{height}): nothing to detect in")]
    EmptyImage { width: u32, height: u32 },

    /// An image file that could not be decoded.
    #[error("{path}: cannot decode image: {reason}")]
    ImageDecode { path: PathBuf, reason: String },

    /// An image whose keep-ratio resize would leave no pixels, or too large to hold.
    #[error("image {width}x{height} cannot be preprocessed: {reason}")]
    ImageSize {
        width: u32,
        height: u32,
        reason: String,
    },

    /// An image file whose header declares more pixels than the loader
    /// allows (a decompression bomb, or a limit set too low).
    #[error("{path}: image is {width}x{height} = {pixels} pixels, over the limit of {limit} pixels (raise it with LoadOptions::max_pixels / --max-pixels)")]
    ImageTooLarge {
        path: PathBuf,
        width: u32,
        height: u32,
        pixels: u64,
        limit: u64,
    },

    /// A batch with no images.
    #[error("empty batch: preprocess_batch needs at least one image")]
    EmptyBatch,

    // --- post-processing / fusion ---------------------------------------
    /// Head outputs of a level whose sizes disagree.
    #[error("level {level}: {what}")]
    LevelShape { level: usize, what: String },

    /// Candidate arrays of different lengths or with bad values.
    #[error("candidates: {0}")]
    Candidates(String),
    // --- visibility / assignment ----------------------------------------
    /// A pixel buffer whose length does not match the size it is said to have.
    #[error("{what}: buffer holds {len} values, {h}x{w}x{channels} needs {expected}")]
    BufferSize {
        what: &'static str,
        len: usize,
        h: usize,
        w: usize,
        channels: usize,
        expected: usize,
    },

    /// An image or crop with no pixels (the solver needs at least 1x1).
    #[error("{what} is empty ({h}x{w}): the visibility map needs at least one pixel")]
    EmptyCrop {
        what: &'static str,
        h: usize,
        w: usize,
    },

    /// A ground-truth box that cannot be used (outside the image, empty, inverted, not finite).
    #[error("box {index} [{x1}, {y1}, {x2}, {y2}] in a {img_w}x{img_h} image: {reason}", x1 = bbox[0], y1 = bbox[1], x2 = bbox[2], y2 = bbox[3])]
    BadBox {
        index: usize,
        bbox: [f32; 4],
        img_w: usize,
        img_h: usize,
        reason: String,
    },

    /// A visibility mask or map whose size differs from the image's.
    #[error("box {index}: {what} is {got}, the image is {img_w}x{img_h}")]
    MaskSize {
        index: usize,
        what: &'static str,
        got: String,
        img_w: usize,
        img_h: usize,
    },

    /// Inconsistent sampler inputs (levels, ranges, map count).
    #[error("assign: {0}")]
    Assign(String),

    /// A training input or state that does not fit (shapes, counts, files).
    #[error("train: {0}")]
    Train(String),

    /// The loss stopped being finite: training cannot continue from here.
    #[error(
        "iteration {iter}: non-finite loss (loss_cls {cls}, loss_bbox {bbox}, loss_iou {iou})"
    )]
    NonFiniteLoss {
        iter: u64,
        cls: f32,
        bbox: f32,
        iou: f32,
    },
    // --- BOP / evaluation -----------------------------------------------
    /// A JSON file (ground truth, detections, BOP annotations) that does not parse.
    #[error("{path}: invalid JSON: {source}")]
    EvalJson {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },

    /// Ground truth or detections that cannot be evaluated (says which entry).
    #[error("evaluation input: {0}")]
    EvalInput(String),

    /// A BOP dataset that does not follow the standard layout.
    #[error("BOP dataset {path}: {msg}")]
    Bop { path: PathBuf, msg: String },

    /// A `--shard I/N` specification that is not `I/N` with `1 <= I <= N`.
    #[error("shard `{spec}`: {reason}")]
    ShardSpec { spec: String, reason: String },

    /// Shard results that cannot be merged: missing, overlapping or from
    /// different runs (names the file).
    #[error("BOP shard {path}: {msg}")]
    Shard { path: PathBuf, msg: String },

    // --- synthetic scenes -------------------------------------------------
    /// An object template or background image that cannot be used.
    #[error("{path}: {reason}")]
    SynthImage { path: PathBuf, reason: String },

    /// A folder or list (`objects.json`, `backgrounds.json`) that is wrong.
    #[error("{path}: {reason}")]
    SynthList { path: PathBuf, reason: String },

    /// A generator option out of range.
    #[error("synth option `{option}`: {reason}")]
    SynthConfig {
        option: &'static str,
        reason: String,
    },

    /// The output dataset cannot be written as asked.
    #[error("{path}: {reason}")]
    SynthOutput { path: PathBuf, reason: String },

    // --- training data ---------------------------------------------------
    /// A training image, mask or annotation that cannot be used (names the file).
    #[error("{path}: {msg}")]
    TrainData { path: PathBuf, msg: String },

    /// The training data loader stopped or could not start.
    #[error("training data loader: {0}")]
    Loader(String),
}

/// `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}

/// `"2 missing: a, b; 1 unexpected: c; 1 wrong shape: d: [1], expected [2]"`,
/// each list cut after [`MISMATCH_LISTED`] names (the error struct keeps all).
fn mismatch_text(missing: &[String], unexpected: &[String], wrong_shape: &[String]) -> String {
    let mut parts = Vec::new();
    for (what, list) in [
        ("missing", missing),
        ("unexpected", unexpected),
        ("wrong shape", wrong_shape),
    ] {
        if !list.is_empty() {
            let mut text = list[..list.len().min(MISMATCH_LISTED)].join(", ");
            if list.len() > MISMATCH_LISTED {
                text.push_str(&format!(", … and {} more", list.len() - MISMATCH_LISTED));
            }
            parts.push(format!("{} {what}: {text}", list.len()));
        }
    }
    parts.join("; ")
}

/// Names listed per kind in a tensor-mismatch message.
const MISMATCH_LISTED: usize = 12;
