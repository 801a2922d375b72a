//! Our safetensors files: official tensor names plus the model and test
//! configuration as JSON in `__metadata__`, so a converted file loads with
//! no other file.
//!
//! - [`expected_tensors`]: the official key → shape table for a [`Config`]
//!   (what the converter checks against and what the model loads).
//! - [`read_header`] / [`read_config`]: parse only the header, with every
//!   declared size checked against the file before anything is allocated.
//! - [`check`]: header + tensors agree with the configuration; [`open`]
//!   also gives the tensors to a `VarBuilder` ([`FileTensors`]).
//! - [`write_safetensors`]: the atomic writer the converter uses
//!   ([`write_safetensors_with_progress`] reports each tensor written).
//!
//! Metadata keys written by `radet-convert` (all strings):
//!
//! | key | value |
//! |---|---|
//! | [`METADATA_KEY`] (`radet.config`) | [`Config::to_json`] |
//! | [`FORMAT_KEY`] (`radet.format`) | [`FORMAT_VERSION`] |
//! | [`SOURCE_CONFIG_KEY`] (`radet.source.config`) | the mmcv config text of the checkpoint (`meta.config`) |
//! | `radet.source.<field>` | other scalar `meta` fields: `mmdet_version`, `mmcv_version`, `iter`, `epoch`, `time` |
//! | [`SOURCE_FILE_KEY`] (`radet.source.file`) | file name of the converted checkpoint |
//! | [`SOURCE_FORMAT_KEY`] (`radet.source.format`) | `zip` or `legacy` |
//! | [`CONVERTER_KEY`] (`radet.converter`) | `radet-convert <version>` |

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::Path;

use crate::config::{Config, FORMAT_KEY, FORMAT_VERSION, METADATA_KEY};
use crate::{Error, Result};

/// Metadata key of the mmcv config text of the source checkpoint.
pub const SOURCE_CONFIG_KEY: &str = "radet.source.config";
/// Prefix of the other `meta` fields of the source checkpoint.
pub const SOURCE_META_PREFIX: &str = "radet.source.";
/// Metadata key of the source checkpoint's file name.
pub const SOURCE_FILE_KEY: &str = "radet.source.file";
/// Metadata key of the source container format (`zip` / `legacy`).
pub const SOURCE_FORMAT_KEY: &str = "radet.source.format";
/// Metadata key naming the tool that wrote the file.
pub const CONVERTER_KEY: &str = "radet.converter";

/// Largest header we accept (the safetensors crate's own limit).
const MAX_HEADER: u64 = 100_000_000;

/// The official key → shape table of the network described by `cfg`, in
/// state-dict order. BatchNorm layers contribute `weight`, `bias`,
/// `running_mean`, `running_var` (no `num_batches_tracked`).
///
/// Fails only for an unsupported ResNet depth.
///
/// ```
/// use candle_radet::{weights::expected_tensors, Config};
/// let cfg = Config::r50((0..21).map(|i| i.to_string()).collect());
/// let t = expected_tensors(&cfg).unwrap();
/// assert_eq!(t.len(), 369 - 53); // the R50 checkpoint minus its 53 num_batches_tracked
/// assert_eq!(t[0], ("backbone.conv1.weight".to_string(), vec![64, 3, 7, 7]));
/// ```
pub fn expected_tensors(cfg: &Config) -> Result<Vec<(String, Vec<usize>)>> {
    check_sizes(cfg)?;
    let mut t: Vec<(String, Vec<usize>)> = Vec::new();
    let bn = |t: &mut Vec<(String, Vec<usize>)>, p: &str, c: usize| {
        for s in ["weight", "bias", "running_mean", "running_var"] {
            t.push((format!("{p}.{s}"), vec![c]));
        }
    };
    // Backbone.
    let bb = &cfg.backbone;
    let blocks = bb.stage_blocks()?;
    let b = bb.base_channels;
    t.push(("backbone.conv1.weight".into(), vec![b, 3, 7, 7]));
    bn(&mut t, "backbone.bn1", b);
    let expansion = if bb.bottleneck() { 4 } else { 1 };
    let mut inplanes = b;
    for (i, &n) in blocks.iter().enumerate() {
        let planes = b << i;
        let stride = if i == 0 { 1 } else { 2 };
        for j in 0..n {
            let p = format!("backbone.layer{}.{j}", i + 1);
            if bb.bottleneck() {
                t.push((format!("{p}.conv1.weight"), vec![planes, inplanes, 1, 1]));
                bn(&mut t, &format!("{p}.bn1"), planes);
                t.push((format!("{p}.conv2.weight"), vec![planes, planes, 3, 3]));
                bn(&mut t, &format!("{p}.bn2"), planes);
                t.push((format!("{p}.conv3.weight"), vec![planes * 4, planes, 1, 1]));
                bn(&mut t, &format!("{p}.bn3"), planes * 4);
            } else {
                t.push((format!("{p}.conv1.weight"), vec![planes, inplanes, 3, 3]));
                bn(&mut t, &format!("{p}.bn1"), planes);
                t.push((format!("{p}.conv2.weight"), vec![planes, planes, 3, 3]));
                bn(&mut t, &format!("{p}.bn2"), planes);
            }
            if j == 0 && (stride != 1 || inplanes != planes * expansion) {
                t.push((
                    format!("{p}.downsample.0.weight"),
                    vec![planes * expansion, inplanes, 1, 1],
                ));
                bn(&mut t, &format!("{p}.downsample.1"), planes * expansion);
            }
            inplanes = planes * expansion;
        }
    }
    // Neck.
    let w = cfg.neck.out_channels;
    for (k, &c) in cfg.neck.in_channels.iter().enumerate() {
        t.push((
            format!("neck.lateral_convs.{k}.conv.weight"),
            vec![w, c, 1, 1],
        ));
        t.push((format!("neck.lateral_convs.{k}.conv.bias"), vec![w]));
    }
    for k in 0..cfg.neck.num_outs {
        t.push((format!("neck.fpn_convs.{k}.conv.weight"), vec![w, w, 3, 3]));
        t.push((format!("neck.fpn_convs.{k}.conv.bias"), vec![w]));
    }
    // Head.
    let h = &cfg.head;
    let f = h.feat_channels;
    for tower in ["cls_convs", "reg_convs"] {
        for i in 0..h.stacked_convs {
            let cin = if i == 0 { h.in_channels } else { f };
            let p = format!("bbox_head.{tower}.{i}");
            t.push((format!("{p}.conv.weight"), vec![f, cin, 3, 3]));
            t.push((format!("{p}.gn.weight"), vec![f]));
            t.push((format!("{p}.gn.bias"), vec![f]));
        }
    }
    let last = if h.stacked_convs == 0 {
        h.in_channels
    } else {
        f
    };
    for (name, c) in [
        ("atss_cls", h.num_classes),
        ("atss_reg", 4),
        ("atss_centerness", 1),
    ] {
        t.push((format!("bbox_head.{name}.weight"), vec![c, last, 3, 3]));
        t.push((format!("bbox_head.{name}.bias"), vec![c]));
    }
    for l in 0..h.strides.len() {
        t.push((format!("bbox_head.scales.{l}.scale"), vec![]));
    }
    Ok(t)
}

/// Largest channel count / class count we accept (guards the size
/// arithmetic against absurd configurations from untrusted metadata).
pub const MAX_WIDTH: usize = 1 << 16;

/// Rejects configurations whose sizes are zero or absurd, before any
/// arithmetic on them.
pub fn check_sizes(cfg: &Config) -> Result<()> {
    let err = |m: String| Err(Error::InvalidConfig(m));
    let widths = [
        ("backbone.base_channels", cfg.backbone.base_channels),
        ("neck.out_channels", cfg.neck.out_channels),
        ("head.in_channels", cfg.head.in_channels),
        ("head.feat_channels", cfg.head.feat_channels),
        ("head.num_classes", cfg.head.num_classes),
    ];
    for (name, w) in widths.into_iter().chain(
        cfg.neck
            .in_channels
            .iter()
            .map(|&c| ("neck.in_channels", c)),
    ) {
        if w == 0 || w > MAX_WIDTH {
            return err(format!("{name} = {w} (expected 1..={MAX_WIDTH})"));
        }
    }
    if cfg.neck.in_channels.len() > 8 || cfg.neck.num_outs > 16 || cfg.head.strides.len() > 16 {
        return err(format!(
            "{} FPN inputs, {} outputs, {} strides (at most 8, 16, 16)",
            cfg.neck.in_channels.len(),
            cfg.neck.num_outs,
            cfg.head.strides.len()
        ));
    }
    if cfg.head.stacked_convs > 64 {
        return err(format!(
            "{} stacked head convs (at most 64)",
            cfg.head.stacked_convs
        ));
    }
    Ok(())
}

/// Compares actual `(name, shape)` pairs with [`expected_tensors`]; every
/// missing, unexpected and wrong-shape key is listed in one
/// [`Error::TensorMismatch`].
pub fn check_tensors(cfg: &Config, actual: &[(String, Vec<usize>)], source: &Path) -> Result<()> {
    let expected = expected_tensors(cfg)?;
    let have: HashMap<&str, &Vec<usize>> = actual.iter().map(|(n, s)| (n.as_str(), s)).collect();
    let want: HashMap<&str, &Vec<usize>> = expected.iter().map(|(n, s)| (n.as_str(), s)).collect();
    let mut missing = Vec::new();
    let mut wrong_shape = Vec::new();
    for (n, s) in &expected {
        match have.get(n.as_str()) {
            None => missing.push(n.clone()),
            Some(a) if *a != s => wrong_shape.push(format!("{n}: {a:?}, expected {s:?}")),
            Some(_) => {}
        }
    }
    let unexpected: Vec<String> = actual
        .iter()
        .filter(|(n, _)| !want.contains_key(n.as_str()))
        .map(|(n, _)| n.clone())
        .collect();
    if missing.is_empty() && unexpected.is_empty() && wrong_shape.is_empty() {
        return Ok(());
    }
    if missing.is_empty()
        && wrong_shape.is_empty()
        && unexpected.iter().all(|n| n.starts_with("optim."))
    {
        return Err(Error::TrainingCheckpoint {
            path: source.to_path_buf(),
        });
    }
    Err(Error::TensorMismatch {
        path: source.to_path_buf(),
        missing,
        unexpected,
        wrong_shape,
    })
}

/// Element type of a tensor in a safetensors file (the ones we read or write).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    F32,
    F16,
    BF16,
    F64,
    I64,
}

impl Dtype {
    /// The safetensors header spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Dtype::F32 => "F32",
            Dtype::F16 => "F16",
            Dtype::BF16 => "BF16",
            Dtype::F64 => "F64",
            Dtype::I64 => "I64",
        }
    }
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::F16 | Dtype::BF16 => 2,
            Dtype::F32 => 4,
            Dtype::F64 | Dtype::I64 => 8,
        }
    }
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "F32" => Dtype::F32,
            "F16" => Dtype::F16,
            "BF16" => Dtype::BF16,
            "F64" => Dtype::F64,
            "I64" => Dtype::I64,
            _ => return None,
        })
    }
}

/// One tensor entry of a safetensors header.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorInfo {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    /// Byte range inside the data section.
    pub data_offsets: (u64, u64),
}

/// A parsed and validated safetensors header.
#[derive(Clone, Debug)]
pub struct Header {
    /// `__metadata__` (empty if absent).
    pub metadata: BTreeMap<String, String>,
    /// Tensors in data order.
    pub tensors: Vec<TensorInfo>,
    /// Byte offset of the data section in the file.
    pub data_start: u64,
}

/// Reads and validates a safetensors header: the declared length fits the
/// file, the JSON is well formed, every tensor's dtype is known, its shape
/// product does not overflow and matches its byte range, and the byte
/// ranges tile the data section exactly (as the safetensors crate requires).
pub fn read_header(path: &Path) -> Result<Header> {
    let not = |reason: String| Error::NotSafetensors {
        path: path.to_path_buf(),
        reason,
    };
    let mut f = File::open(path).map_err(|e| Error::io(path, e))?;
    let file_len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    if file_len < 8 {
        return Err(not(format!("{file_len} bytes, too short for a header")));
    }
    let mut n = [0u8; 8];
    f.read_exact(&mut n).map_err(|e| Error::io(path, e))?;
    let n = u64::from_le_bytes(n);
    if !(2..=MAX_HEADER).contains(&n) || n > file_len - 8 {
        return Err(Error::HeaderLength {
            path: path.to_path_buf(),
            declared: n,
            file_len,
        });
    }
    let mut buf = vec![0u8; n as usize];
    f.seek(SeekFrom::Start(8)).map_err(|e| Error::io(path, e))?;
    f.read_exact(&mut buf).map_err(|e| Error::io(path, e))?;
    parse_header(path, &buf, file_len)
}

/// [`read_header`] on a whole file in memory (`path` only names it in errors).
pub fn header_from_bytes(path: &Path, data: &[u8]) -> Result<Header> {
    let file_len = data.len() as u64;
    if file_len < 8 {
        return Err(Error::NotSafetensors {
            path: path.to_path_buf(),
            reason: format!("{file_len} bytes, too short for a header"),
        });
    }
    let n = u64::from_le_bytes(data[..8].try_into().expect("8 bytes"));
    if !(2..=MAX_HEADER).contains(&n) || n > file_len - 8 {
        return Err(Error::HeaderLength {
            path: path.to_path_buf(),
            declared: n,
            file_len,
        });
    }
    parse_header(path, &data[8..8 + n as usize], file_len)
}

/// Parses the JSON header `buf` of a file of `file_len` bytes.
fn parse_header(path: &Path, buf: &[u8], file_len: u64) -> Result<Header> {
    let not = |reason: String| Error::NotSafetensors {
        path: path.to_path_buf(),
        reason,
    };
    let n = buf.len() as u64;
    let text = std::str::from_utf8(buf).map_err(|_| not("header is not UTF-8".into()))?;
    if !text.starts_with('{') {
        return Err(not("header does not start with `{`".into()));
    }
    let json: serde_json::Value =
        serde_json::from_str(text.trim_end()).map_err(|e| not(format!("header JSON: {e}")))?;
    let obj = json
        .as_object()
        .ok_or_else(|| not("header is not a JSON object".into()))?;
    let mut metadata = BTreeMap::new();
    let mut tensors = Vec::with_capacity(obj.len());
    for (k, v) in obj {
        if k == "__metadata__" {
            let m = v
                .as_object()
                .ok_or_else(|| not("`__metadata__` is not an object".into()))?;
            for (mk, mv) in m {
                let s = mv
                    .as_str()
                    .ok_or_else(|| not(format!("metadata `{mk}` is not a string")))?;
                metadata.insert(mk.clone(), s.to_string());
            }
            continue;
        }
        let bad = |r: &str| not(format!("tensor `{k}`: {r}"));
        let dtype = v
            .get("dtype")
            .and_then(|d| d.as_str())
            .ok_or_else(|| bad("no dtype"))?;
        let dtype =
            Dtype::parse(dtype).ok_or_else(|| bad(&format!("unsupported dtype {dtype}")))?;
        let shape = v
            .get("shape")
            .and_then(|s| s.as_array())
            .ok_or_else(|| bad("no shape"))?
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| bad("shape is not a list of sizes"))?;
        let offs = v
            .get("data_offsets")
            .and_then(|s| s.as_array())
            .filter(|a| a.len() == 2)
            .and_then(|a| Some((a[0].as_u64()?, a[1].as_u64()?)))
            .ok_or_else(|| bad("data_offsets is not [begin, end]"))?;
        let numel = shape
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(d as u64))
            .and_then(|n| n.checked_mul(dtype.size() as u64))
            .ok_or_else(|| bad("shape product overflows"))?;
        if offs.1 < offs.0 || offs.1 - offs.0 != numel {
            return Err(bad(&format!(
                "byte range {:?} does not hold shape {shape:?} of {}",
                offs,
                dtype.as_str()
            )));
        }
        tensors.push(TensorInfo {
            name: k.clone(),
            dtype,
            shape,
            data_offsets: offs,
        });
    }
    tensors.sort_by_key(|t| t.data_offsets);
    let mut pos = 0u64;
    for t in &tensors {
        if t.data_offsets.0 != pos {
            return Err(not(format!(
                "tensor `{}` starts at byte {} of the data, expected {pos}",
                t.name, t.data_offsets.0
            )));
        }
        pos = t.data_offsets.1;
    }
    let data_start = 8 + n;
    if data_start.checked_add(pos) != Some(file_len) {
        return Err(not(format!(
            "header declares {pos} data bytes, the file holds {}",
            file_len - data_start
        )));
    }
    Ok(Header {
        metadata,
        tensors,
        data_start,
    })
}

/// Reads the [`Config`] of a converted file from its header only, and
/// validates it.
///
/// ```no_run
/// let cfg = candle_radet::weights::read_config("weights/default.safetensors".as_ref())?;
/// println!("{} classes", cfg.classes.len());
/// # Ok::<(), candle_radet::Error>(())
/// ```
pub fn read_config(path: &Path) -> Result<Config> {
    config_from_header(path, &read_header(path)?)
}

fn config_from_header(path: &Path, h: &Header) -> Result<Config> {
    let meta_err = |reason: String| Error::Metadata {
        path: path.to_path_buf(),
        reason,
    };
    let json = h.metadata.get(METADATA_KEY).ok_or_else(|| {
        meta_err(format!(
            "no `{METADATA_KEY}` entry: not written by radet-convert (convert the checkpoint with `radet-convert IN.pth OUT.safetensors`)"
        ))
    })?;
    match h.metadata.get(FORMAT_KEY) {
        Some(v) if v == FORMAT_VERSION => {}
        Some(v) => {
            return Err(meta_err(format!(
                "format version `{v}`, this library reads `{FORMAT_VERSION}`"
            )))
        }
        None => return Err(meta_err(format!("no `{FORMAT_KEY}` entry"))),
    }
    let cfg: Config = serde_json::from_str(json)
        .map_err(|e| meta_err(format!("`{METADATA_KEY}` is not a RADet config: {e}")))?;
    check_sizes(&cfg).map_err(|e| meta_err(e.to_string()))?;
    cfg.validate().map_err(|e| meta_err(e.to_string()))?;
    Ok(cfg)
}

/// Reads the header and checks that the tensors are exactly those of the
/// stored configuration (names, shapes, float dtypes), and that the class
/// count of the metadata matches the head. Returns the configuration.
pub fn check(path: &Path) -> Result<Config> {
    check_header(path, &read_header(path)?)
}

/// [`check`], and the file's tensors for a `VarBuilder`
/// ([`FileTensors`]), from one read of the header.
///
/// ```no_run
/// use candle_core::{DType, Device};
/// let (cfg, tensors) = candle_radet::weights::open("weights/default.safetensors".as_ref())?;
/// let vb = candle_nn::VarBuilder::from_backend(Box::new(tensors), DType::F32, Device::Cpu);
/// # let _ = (cfg, vb);
/// # Ok::<(), candle_radet::Error>(())
/// ```
pub fn open(path: &Path) -> Result<(Config, FileTensors)> {
    let header = read_header(path)?;
    let cfg = check_header(path, &header)?;
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let tensors = FileTensors {
        path: path.to_path_buf(),
        file: std::sync::Mutex::new(file),
        data_start: header.data_start,
        tensors: header
            .tensors
            .into_iter()
            .map(|t| (t.name.clone(), t))
            .collect(),
    };
    Ok((cfg, tensors))
}

/// A safetensors file's tensors, each read from the file when the model
/// asks for it, as a `VarBuilder` backend (`VarBuilder::from_backend`).
///
/// Unlike a memory map, whose pages count in the process's resident set
/// once read until it is unmapped (the whole file at the end of a load:
/// 129 MB for R50, on top of the packed weights), this holds one tensor
/// at a time: the load's peak is the model's weights plus its largest
/// tensor. The header was checked when it was opened ([`open`]), so every
/// tensor lies within the file.
#[derive(Debug)]
pub struct FileTensors {
    path: std::path::PathBuf,
    file: std::sync::Mutex<File>,
    data_start: u64,
    tensors: HashMap<String, TensorInfo>,
}

impl FileTensors {
    /// Reads tensor `name` into a tensor of its stored dtype.
    fn load(
        &self,
        name: &str,
        dev: &candle_core::Device,
    ) -> candle_core::Result<candle_core::Tensor> {
        use candle_core::Tensor;
        let t = self.tensors.get(name).ok_or_else(|| {
            candle_core::Error::CannotFindTensor {
                path: name.to_string(),
            }
            .bt()
        })?;
        let (a, b) = t.data_offsets;
        let mut bytes = vec![0u8; (b - a) as usize];
        {
            let mut f = self.file.lock().unwrap_or_else(|e| e.into_inner());
            f.seek(SeekFrom::Start(self.data_start + a))
                .and_then(|_| f.read_exact(&mut bytes))
                .map_err(|e| {
                    candle_core::Error::Msg(format!(
                        "{}: reading tensor `{name}`: {e}",
                        self.path.display()
                    ))
                })?;
        }
        let shape = t.shape.as_slice();
        macro_rules! from_le {
            ($ty:ty, $n:expr) => {{
                let v: Vec<$ty> = bytes
                    .chunks_exact($n)
                    .map(|c| <$ty>::from_le_bytes(c.try_into().expect("element bytes")))
                    .collect();
                Tensor::from_vec(v, shape, dev)
            }};
        }
        match t.dtype {
            Dtype::F32 => from_le!(f32, 4),
            Dtype::F64 => from_le!(f64, 8),
            Dtype::I64 => from_le!(i64, 8),
            Dtype::F16 => from_le!(half::f16, 2),
            Dtype::BF16 => from_le!(half::bf16, 2),
        }
    }
}

impl candle_nn::var_builder::SimpleBackend for FileTensors {
    fn get(
        &self,
        s: candle_core::Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: candle_core::DType,
        dev: &candle_core::Device,
    ) -> candle_core::Result<candle_core::Tensor> {
        let t = self.load(name, dev)?;
        if t.shape() != &s {
            return Err(candle_core::Error::UnexpectedShape {
                msg: format!("shape mismatch for {name}"),
                expected: s,
                got: t.shape().clone(),
            }
            .bt());
        }
        t.to_dtype(dtype)
    }

    fn get_unchecked(
        &self,
        name: &str,
        dtype: candle_core::DType,
        dev: &candle_core::Device,
    ) -> candle_core::Result<candle_core::Tensor> {
        self.load(name, dev)?.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// [`check`] on a whole file in memory (`path` only names it in errors).
pub fn check_bytes(path: &Path, data: &[u8]) -> Result<Config> {
    check_header(path, &header_from_bytes(path, data)?)
}

fn check_header(path: &Path, h: &Header) -> Result<Config> {
    let cfg = config_from_header(path, h)?;
    if let Some(t) = h
        .tensors
        .iter()
        .find(|t| t.name == "bbox_head.atss_cls.weight")
    {
        if t.shape.first() != Some(&cfg.classes.len()) {
            return Err(Error::ClassCount {
                path: path.to_path_buf(),
                classes: cfg.classes.len(),
                head: t.shape.first().copied().unwrap_or(0),
            });
        }
    }
    if let Some(t) = h
        .tensors
        .iter()
        .find(|t| !matches!(t.dtype, Dtype::F32 | Dtype::F16 | Dtype::BF16))
    {
        return Err(Error::NotSafetensors {
            path: path.to_path_buf(),
            reason: format!(
                "tensor `{}` has dtype {}, expected a float",
                t.name,
                t.dtype.as_str()
            ),
        });
    }
    let actual: Vec<(String, Vec<usize>)> = h
        .tensors
        .iter()
        .map(|t| (t.name.clone(), t.shape.clone()))
        .collect();
    check_tensors(&cfg, &actual, path)?;
    Ok(cfg)
}

/// Element type of a tensor's source bytes given to [`write_safetensors`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SrcDtype {
    F32,
    F16,
    BF16,
    F64,
}

impl SrcDtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            SrcDtype::F16 | SrcDtype::BF16 => 2,
            SrcDtype::F32 => 4,
            SrcDtype::F64 => 8,
        }
    }
}

/// One tensor to write: little-endian source bytes, converted on the fly.
#[derive(Clone, Debug)]
pub struct TensorView<'a> {
    pub name: &'a str,
    pub shape: &'a [usize],
    pub dtype: SrcDtype,
    pub data: &'a [u8],
}

/// Writes `tensors` (in the given order) as `out` (F32 or F16) with
/// `metadata`, atomically ([`crate::fsutil::write_atomic`]): on error `path`
/// is untouched and no temporary file is left. Converts element types in
/// small chunks, so memory stays at the size of the inputs.
pub fn write_safetensors(
    path: &Path,
    tensors: &[TensorView<'_>],
    out: Dtype,
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    write_safetensors_with_progress(path, tensors, out, metadata, |_, _| Ok(()))
}

/// [`write_safetensors`], calling `progress(done, total)` before the first
/// tensor and after each one, once its bytes have been handed to the
/// operating system (so the temporary file holds them). An error returned by
/// `progress` stops the write like an I/O error: nothing is written. For
/// progress bars and cancellation; the converter's interrupt tests stop the
/// process from it half-way through.
///
/// ```no_run
/// # use candle_radet::weights::{write_safetensors_with_progress, Dtype};
/// # let (tensors, meta) = (vec![], std::collections::BTreeMap::new());
/// write_safetensors_with_progress("out.safetensors".as_ref(), &tensors, Dtype::F32, &meta, |done, total| {
///     eprint!("\r{done}/{total} tensors");
///     Ok(())
/// })?;
/// # Ok::<(), candle_radet::Error>(())
/// ```
pub fn write_safetensors_with_progress(
    path: &Path,
    tensors: &[TensorView<'_>],
    out: Dtype,
    metadata: &BTreeMap<String, String>,
    mut progress: impl FnMut(usize, usize) -> std::io::Result<()>,
) -> Result<()> {
    if !matches!(out, Dtype::F32 | Dtype::F16) {
        return Err(Error::InvalidArgument(format!(
            "output dtype {} (expected F32 or F16)",
            out.as_str()
        )));
    }
    let mut header = serde_json::Map::new();
    header.insert(
        "__metadata__".into(),
        serde_json::to_value(metadata).expect("string map serialises"),
    );
    let mut offset = 0u64;
    for t in tensors {
        let numel: usize = t.shape.iter().product();
        if numel * t.dtype.size() != t.data.len() {
            return Err(Error::InvalidArgument(format!(
                "tensor `{}`: {} bytes for shape {:?}",
                t.name,
                t.data.len(),
                t.shape
            )));
        }
        let bytes = (numel * out.size()) as u64;
        header.insert(
            t.name.to_string(),
            serde_json::json!({
                "dtype": out.as_str(),
                "shape": t.shape,
                "data_offsets": [offset, offset + bytes],
            }),
        );
        offset += bytes;
    }
    let mut json = serde_json::to_string(&header).expect("header serialises");
    while !json.len().is_multiple_of(8) {
        json.push(' ');
    }
    crate::fsutil::write_atomic(path, |w| {
        w.write_all(&(json.len() as u64).to_le_bytes())?;
        w.write_all(json.as_bytes())?;
        w.flush()?;
        progress(0, tensors.len())?;
        let mut chunk = Vec::with_capacity(1 << 16);
        for (i, t) in tensors.iter().enumerate() {
            write_converted(w, t, out, &mut chunk)?;
            w.flush()?;
            progress(i + 1, tensors.len())?;
        }
        Ok(())
    })
}

fn write_converted<W: Write>(
    w: &mut W,
    t: &TensorView<'_>,
    out: Dtype,
    chunk: &mut Vec<u8>,
) -> std::io::Result<()> {
    use half::{bf16, f16};
    let same = matches!(
        (t.dtype, out),
        (SrcDtype::F32, Dtype::F32) | (SrcDtype::F16, Dtype::F16)
    );
    if same {
        return w.write_all(t.data);
    }
    let es = t.dtype.size();
    for part in t.data.chunks(es * 8192) {
        chunk.clear();
        for e in part.chunks_exact(es) {
            let v: f32 = match t.dtype {
                SrcDtype::F32 => f32::from_le_bytes([e[0], e[1], e[2], e[3]]),
                SrcDtype::F16 => f16::from_le_bytes([e[0], e[1]]).to_f32(),
                SrcDtype::BF16 => bf16::from_le_bytes([e[0], e[1]]).to_f32(),
                SrcDtype::F64 => f64::from_le_bytes(e.try_into().expect("8 bytes")) as f32,
            };
            match out {
                Dtype::F16 => chunk.extend_from_slice(&f16::from_f32(v).to_le_bytes()),
                _ => chunk.extend_from_slice(&v.to_le_bytes()),
            }
        }
        w.write_all(chunk)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn r50_table_has_official_counts() {
        let cfg = Config::r50((0..21).map(|i| i.to_string()).collect());
        let t = expected_tensors(&cfg).unwrap();
        // 369 tensors in the official checkpoint, 53 of them num_batches_tracked.
        assert_eq!(t.len(), 316);
        let n: usize = t.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
        // 32,212,500 values including the 53 int64 num_batches_tracked scalars.
        assert_eq!(n, 32_212_500 - 53);
        let get = |k: &str| t.iter().find(|(n, _)| n == k).unwrap().1.clone();
        assert_eq!(
            get("backbone.layer1.0.downsample.0.weight"),
            vec![256, 64, 1, 1]
        );
        assert_eq!(get("backbone.layer4.2.conv3.weight"), vec![2048, 512, 1, 1]);
        assert_eq!(
            get("neck.lateral_convs.2.conv.weight"),
            vec![256, 2048, 1, 1]
        );
        assert_eq!(get("bbox_head.atss_cls.weight"), vec![21, 256, 3, 3]);
        assert_eq!(get("bbox_head.scales.4.scale"), Vec::<usize>::new());
    }

    #[test]
    fn basic_block_table() {
        let cfg = Config::with_widths(18, 64, 256, vec!["a".into()]);
        let t = expected_tensors(&cfg).unwrap();
        assert!(t.iter().all(|(n, _)| !n.contains("layer1.0.downsample")));
        let get = |k: &str| t.iter().find(|(n, _)| n == k).unwrap().1.clone();
        assert_eq!(
            get("backbone.layer2.0.downsample.0.weight"),
            vec![128, 64, 1, 1]
        );
        assert_eq!(get("backbone.layer4.1.conv2.weight"), vec![512, 512, 3, 3]);
    }

    #[test]
    fn mismatch_lists_every_key() {
        let cfg = Config::with_widths(50, 16, 64, vec!["a".into(); 3]);
        let mut t = expected_tensors(&cfg).unwrap();
        t.remove(0);
        t[0].1 = vec![7];
        t.push(("extra.weight".into(), vec![1]));
        let e = check_tensors(&cfg, &t, Path::new("x"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("backbone.conv1.weight"), "{e}");
        assert!(e.contains("backbone.bn1.weight: [7]"), "{e}");
        assert!(e.contains("extra.weight"), "{e}");
    }
}
