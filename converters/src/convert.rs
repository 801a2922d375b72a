//! Checkpoint → state dict → architecture → checked safetensors.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};

use candle_radet::weights::{self, Dtype, SrcDtype, TensorView};
use candle_radet::{presets, Config};

use crate::pickle::{StorageDtype, Value};
use crate::pth::{Checkpoint, Format, RawTensor};
use crate::ConvertError;

/// Options of [`convert`] (the `radet-convert` flags).
#[derive(Clone, Debug, Default)]
pub struct ConvertOptions {
    /// BOP dataset preset (`lmo`, `tless`, `tudl`, `icbin`, `itodd`, `hb`,
    /// `ycbv`): class names when the checkpoint has none, BOP category ids,
    /// and a class-count check against the head.
    pub dataset: Option<String>,
    /// Class names overriding everything else (one per head channel).
    pub classes: Option<Vec<String>>,
    /// Write F16 instead of F32.
    pub half: bool,
    /// Overwrite an existing output (never the input).
    pub force: bool,
    /// Convert even if some tensors hold NaN or Inf.
    pub allow_nonfinite: bool,
}

/// What [`convert`] wrote. `Display` is the one-line summary.
#[derive(Clone, Debug)]
pub struct Summary {
    pub input: PathBuf,
    pub output: PathBuf,
    pub format: Format,
    /// Whether the checkpoint was an mmcv dict (meta + state_dict) or a bare state dict.
    pub mmcv: bool,
    pub tensors: usize,
    pub parameters: usize,
    /// `num_batches_tracked` entries dropped.
    pub dropped: usize,
    pub half: bool,
    pub config: Config,
    /// Temporary files of earlier, killed runs for the same output that this
    /// run removed (see [`remove_stale_temp_files`]).
    pub removed_temps: Vec<PathBuf>,
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = &self.config;
        let shown: Vec<&str> = c.classes.iter().take(8).map(String::as_str).collect();
        let more = if c.classes.len() > 8 { ", …" } else { "" };
        write!(
            f,
            "{} ({} {}) -> {}: {} tensors ({} num_batches_tracked dropped), {} parameters, {}, {} classes [{}{}], ResNet-{} base {} + FPN {}x{} + head {}x{}",
            self.input.display(),
            self.format.as_str(),
            if self.mmcv { "mmcv checkpoint" } else { "state dict" },
            self.output.display(),
            self.tensors,
            self.dropped,
            self.parameters,
            if self.half { "F16" } else { "F32" },
            c.classes.len(),
            shown.join(", "),
            more,
            c.backbone.depth,
            c.backbone.base_channels,
            c.neck.out_channels,
            c.neck.num_outs,
            c.head.feat_channels,
            c.head.stacked_convs,
        )?;
        for p in &self.removed_temps {
            write!(f, "\nremoved {} (left by an interrupted run)", p.display())?;
        }
        Ok(())
    }
}

/// A checkpoint reduced to what inference needs.
pub struct LoadedCheckpoint {
    pub checkpoint: Checkpoint,
    /// State-dict tensors in file order, `module.` stripped, without
    /// `num_batches_tracked`.
    pub tensors: Vec<(String, RawTensor)>,
    pub dropped: usize,
    pub mmcv: bool,
    /// `meta.CLASSES` as strings, and as ids when they were ints.
    pub classes: Option<Vec<String>>,
    pub class_ids: Option<Vec<u32>>,
    /// `meta.config` text.
    pub config_text: Option<String>,
    /// Other scalar `meta` fields, as text.
    pub meta: BTreeMap<String, String>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ConvertError + '_ {
    move |source| ConvertError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Reads a checkpoint file and extracts its state dict and meta.
pub fn load_state_dict(path: &Path) -> Result<LoadedCheckpoint, ConvertError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    state_dict_from_bytes(bytes)
}

/// [`load_state_dict`] on the bytes of a checkpoint file.
pub fn state_dict_from_bytes(bytes: Vec<u8>) -> Result<LoadedCheckpoint, ConvertError> {
    let checkpoint = Checkpoint::parse(bytes)?;
    let obj = &checkpoint.object;
    let (sd, meta, mmcv) = match obj.get("state_dict").or_else(|| obj.get("model")) {
        Some(sd) => (sd, obj.get("meta"), true),
        None => (obj, None, false),
    };
    let entries = sd.as_dict().ok_or_else(|| ConvertError::Layout {
        reason: format!("the state dict is a {}, not a dict", sd.kind()),
    })?;
    let mut tensors = Vec::with_capacity(entries.len());
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut dropped = 0;
    for (k, v) in entries {
        let key = k.as_str().ok_or_else(|| ConvertError::Layout {
            reason: format!("a state dict key is a {}, not a string", k.kind()),
        })?;
        let Value::Tensor(t) = v else {
            return Err(ConvertError::Layout {
                reason: format!("state dict entry `{key}` is a {}, not a tensor", v.kind()),
            });
        };
        let name = key.strip_prefix("module.").unwrap_or(key).to_string();
        if name.ends_with("num_batches_tracked") {
            dropped += 1;
            continue;
        }
        let raw = checkpoint.tensor(&name, t)?;
        if let Some(&i) = seen.get(&name) {
            return Err(ConvertError::Layout {
                reason: format!(
                    "`{key}` and `{}` are the same tensor once `module.` is stripped",
                    tensors
                        .get(i)
                        .map_or("?", |(n, _): &(String, RawTensor)| n.as_str())
                ),
            });
        }
        seen.insert(name.clone(), tensors.len());
        tensors.push((name, raw));
    }
    let mut classes = None;
    let mut class_ids = None;
    let mut config_text = None;
    let mut fields = BTreeMap::new();
    if let Some(meta) = meta.and_then(Value::as_dict) {
        for (k, v) in meta {
            let Some(k) = k.as_str() else { continue };
            match (k, v) {
                ("CLASSES", v) => {
                    let items = v.as_seq().ok_or_else(|| ConvertError::Layout {
                        reason: format!("meta.CLASSES is a {}", v.kind()),
                    })?;
                    let mut names = Vec::new();
                    let mut ids = Vec::new();
                    for it in items {
                        match it {
                            Value::Str(s) => names.push(s.to_string()),
                            Value::Int(i) => {
                                names.push(i.to_string());
                                ids.push(u32::try_from(*i).map_err(|_| ConvertError::Layout {
                                    reason: format!("meta.CLASSES holds the id {i}"),
                                })?);
                            }
                            other => {
                                return Err(ConvertError::Layout {
                                    reason: format!("meta.CLASSES holds a {}", other.kind()),
                                })
                            }
                        }
                    }
                    if !ids.is_empty() && ids.len() == names.len() {
                        class_ids = Some(ids);
                    }
                    classes = Some(names);
                }
                ("config", Value::Str(s)) => config_text = Some(s.to_string()),
                (k, Value::Str(s)) => {
                    fields.insert(k.to_string(), s.to_string());
                }
                (k, Value::Int(i)) => {
                    fields.insert(k.to_string(), i.to_string());
                }
                (k, Value::Float(x)) => {
                    fields.insert(k.to_string(), x.to_string());
                }
                (k, Value::Bool(b)) => {
                    fields.insert(k.to_string(), b.to_string());
                }
                _ => {}
            }
        }
    }
    Ok(LoadedCheckpoint {
        checkpoint,
        tensors,
        dropped,
        mmcv,
        classes,
        class_ids,
        config_text,
        meta: fields,
    })
}

/// Infers the architecture from tensor shapes: ResNet depth from the block
/// type and blocks per stage, base width from `conv1`, FPN width and
/// levels, head width, stacked convs and number of classes.
///
/// The result still has to pass [`weights::check_tensors`]; this only
/// reads the few tensors that determine the sizes.
pub fn infer_config(tensors: &[(String, Vec<usize>)]) -> Result<Config, ConvertError> {
    let shapes: HashMap<&str, &[usize]> = tensors
        .iter()
        .map(|(n, s)| (n.as_str(), s.as_slice()))
        .collect();
    let arch = |reason: String| ConvertError::Architecture { reason };
    let need = |k: &str| -> Result<&[usize], ConvertError> {
        shapes.get(k).copied().ok_or_else(|| {
            let mut tops: Vec<&str> = Vec::new();
            for (n, _) in tensors {
                let t = n.split('.').next().unwrap_or(n);
                if !tops.contains(&t) {
                    tops.push(t);
                }
            }
            arch(format!(
                "no `{k}`: not a RADet (ResNet + FPN + RADet head) state dict (its {} tensors are under: {})",
                tensors.len(),
                tops.iter().take(12).copied().collect::<Vec<_>>().join(", ")
            ))
        })
    };
    let dim = |k: &str, s: &[usize], n: usize| -> Result<(), ConvertError> {
        if s.len() != n {
            return Err(arch(format!("`{k}` has shape {s:?}, expected {n} dims")));
        }
        Ok(())
    };
    let count = |f: &dyn Fn(usize) -> String| {
        (0..)
            .take_while(|&i| shapes.contains_key(f(i).as_str()))
            .count()
    };

    let conv1 = need("backbone.conv1.weight")?;
    dim("backbone.conv1.weight", conv1, 4)?;
    let base = conv1[0];
    if base == 0 {
        return Err(arch(
            "`backbone.conv1.weight` has no output channels".into(),
        ));
    }
    let bottleneck = shapes.contains_key("backbone.layer1.0.conv3.weight");
    let mut blocks = [0usize; 4];
    for (i, b) in blocks.iter_mut().enumerate() {
        *b = count(&|j| format!("backbone.layer{}.{j}.conv1.weight", i + 1));
    }
    let depth = match (bottleneck, blocks) {
        (false, [2, 2, 2, 2]) => 18,
        (false, [3, 4, 6, 3]) => 34,
        (true, [3, 4, 6, 3]) => 50,
        (true, [3, 4, 23, 3]) => 101,
        (true, [3, 8, 36, 3]) => 152,
        (b, bl) => {
            return Err(arch(format!(
            "ResNet stages with {bl:?} {} blocks match no supported depth (18, 34, 50, 101, 152)",
            if b { "bottleneck" } else { "basic" }
        )))
        }
    };
    let lat = need("neck.lateral_convs.0.conv.weight")?;
    dim("neck.lateral_convs.0.conv.weight", lat, 4)?;
    let width = lat[0];
    let num_outs = count(&|k| format!("neck.fpn_convs.{k}.conv.weight"));
    let stacked = count(&|i| format!("bbox_head.cls_convs.{i}.conv.weight"));
    let feat = if stacked > 0 {
        let s = need("bbox_head.cls_convs.0.conv.weight")?;
        dim("bbox_head.cls_convs.0.conv.weight", s, 4)?;
        s[0]
    } else {
        width
    };
    let cls = need("bbox_head.atss_cls.weight")?;
    dim("bbox_head.atss_cls.weight", cls, 4)?;
    let num_classes = cls[0];
    if num_classes == 0 {
        return Err(arch(
            "`bbox_head.atss_cls.weight` has no output channels".into(),
        ));
    }
    let levels = count(&|l| format!("bbox_head.scales.{l}.scale"));
    if num_outs > 16 {
        return Err(arch(format!("{num_outs} FPN levels (at most 16)")));
    }
    for (what, w) in [
        ("base width", base),
        ("FPN width", width),
        ("head width", feat),
        ("classes", num_classes),
    ] {
        if w == 0 || w > weights::MAX_WIDTH {
            return Err(arch(format!(
                "{what} {w} (expected 1..={})",
                weights::MAX_WIDTH
            )));
        }
    }
    if num_outs == 0 || levels != num_outs {
        return Err(arch(format!(
            "{num_outs} FPN output convs but {levels} head scales"
        )));
    }
    let mut cfg = Config::with_widths(
        depth,
        base,
        width,
        (0..num_classes).map(|i| format!("class_{i}")).collect(),
    );
    cfg.neck.num_outs = num_outs;
    cfg.head.strides = (0..num_outs).map(|l| 8usize << l).collect();
    cfg.head.stacked_convs = stacked;
    cfg.head.feat_channels = feat;
    Ok(cfg)
}

/// `module.`-free names and shapes of a loaded checkpoint.
fn shapes_of(ck: &LoadedCheckpoint) -> Vec<(String, Vec<usize>)> {
    ck.tensors
        .iter()
        .map(|(n, t)| (n.clone(), t.shape.clone()))
        .collect()
}

/// Picks class names (`--classes` > `meta.CLASSES` > `--dataset` >
/// `class_i`) and category ids, checking every source against the head.
fn resolve_classes(
    cfg: &mut Config,
    ck: &LoadedCheckpoint,
    opts: &ConvertOptions,
) -> Result<(), ConvertError> {
    let n = cfg.head.num_classes;
    let preset = match &opts.dataset {
        Some(d) => Some(presets::preset(d).ok_or_else(|| {
            ConvertError::InvalidOption(format!(
                "unknown dataset `{d}` (expected one of {})",
                presets::DATASETS.join(", ")
            ))
        })?),
        None => None,
    };
    if let Some(p) = &preset {
        if p.classes.len() != n {
            return Err(ConvertError::Classes {
                reason: format!(
                    "dataset `{}` has {} classes but the head (`bbox_head.atss_cls.weight`) predicts {n}",
                    p.name,
                    p.classes.len()
                ),
            });
        }
        cfg.dataset = Some(p.name.to_string());
    }
    let (names, ids) = if let Some(c) = &opts.classes {
        if c.len() != n {
            return Err(ConvertError::Classes {
                reason: format!(
                    "--classes gives {} names for a head with {n} classes",
                    c.len()
                ),
            });
        }
        (c.clone(), preset.as_ref().map(|p| p.category_ids.clone()))
    } else if let Some(c) = &ck.classes {
        if c.len() != n {
            return Err(ConvertError::Classes {
                reason: format!(
                    "meta.CLASSES lists {} classes but the head (`bbox_head.atss_cls.weight`) predicts {n}; pass --classes to override",
                    c.len()
                ),
            });
        }
        let ids = ck
            .class_ids
            .clone()
            .or_else(|| preset.as_ref().map(|p| p.category_ids.clone()));
        (c.clone(), ids)
    } else if let Some(p) = &preset {
        (p.classes.clone(), Some(p.category_ids.clone()))
    } else {
        ((0..n).map(|i| format!("class_{i}")).collect(), None)
    };
    cfg.classes = names;
    cfg.category_ids = ids;
    Ok(())
}

/// Names of float tensors holding NaN or Inf.
fn nonfinite(ck: &LoadedCheckpoint) -> Vec<String> {
    let b = &ck.checkpoint.bytes;
    ck.tensors
        .iter()
        .filter(|(_, t)| {
            let d = &b[t.range.clone()];
            match t.dtype {
                StorageDtype::F32 => d.chunks_exact(4).any(|e| {
                    u32::from_le_bytes([e[0], e[1], e[2], e[3]]) & 0x7f80_0000 == 0x7f80_0000
                }),
                StorageDtype::F16 => d
                    .chunks_exact(2)
                    .any(|e| u16::from_le_bytes([e[0], e[1]]) & 0x7c00 == 0x7c00),
                StorageDtype::BF16 => d
                    .chunks_exact(2)
                    .any(|e| u16::from_le_bytes([e[0], e[1]]) & 0x7f80 == 0x7f80),
                StorageDtype::F64 => d
                    .chunks_exact(8)
                    .any(|e| !f64::from_le_bytes(e.try_into().expect("8 bytes")).is_finite()),
                _ => false,
            }
        })
        .map(|(n, _)| n.clone())
        .collect()
}

/// Whether `a` and `b` name the same existing file.
fn same_file(a: &Path, b: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
    }
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

/// Converts checkpoint `input` to safetensors `output` (see the crate docs).
/// Nothing is written unless every check passes; the output appears
/// atomically.
pub fn convert(
    input: &Path,
    output: &Path,
    opts: &ConvertOptions,
) -> Result<Summary, ConvertError> {
    convert_with_progress(input, output, opts, |_, _| Ok(()))
}

/// [`convert`], calling `progress(tensors written, total)` while the output
/// is written (see [`weights::write_safetensors_with_progress`]): for a
/// progress bar, or to cancel by returning an error (nothing is written).
///
/// ```no_run
/// use radet_convert::{convert_with_progress, ConvertOptions};
/// let summary = convert_with_progress(
///     "ycbv.pth".as_ref(),
///     "ycbv.safetensors".as_ref(),
///     &ConvertOptions::default(),
///     |done, total| {
///         eprint!("\r{done}/{total}");
///         Ok(())
///     },
/// )?;
/// # Ok::<(), radet_convert::ConvertError>(())
/// ```
pub fn convert_with_progress(
    input: &Path,
    output: &Path,
    opts: &ConvertOptions,
    progress: impl FnMut(usize, usize) -> std::io::Result<()>,
) -> Result<Summary, ConvertError> {
    if same_file(input, output) {
        return Err(ConvertError::SameAsInput {
            path: output.to_path_buf(),
        });
    }
    if output.exists() && !opts.force {
        return Err(ConvertError::OutputExists {
            path: output.to_path_buf(),
        });
    }
    if output.is_dir() {
        return Err(ConvertError::InvalidOption(format!(
            "output {} is a directory",
            output.display()
        )));
    }
    let ck = load_state_dict(input)?;
    let cfg = checked_config(&ck, input, opts)?;

    // Official order of the expected table.
    let by_name: HashMap<&str, &RawTensor> =
        ck.tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
    let expected = weights::expected_tensors(&cfg)?;
    let bytes = &ck.checkpoint.bytes;
    let views: Vec<TensorView<'_>> = expected
        .iter()
        .map(|(n, _)| {
            let t = by_name[n.as_str()];
            TensorView {
                name: n,
                shape: &t.shape,
                dtype: match t.dtype {
                    StorageDtype::F16 => SrcDtype::F16,
                    StorageDtype::BF16 => SrcDtype::BF16,
                    StorageDtype::F64 => SrcDtype::F64,
                    _ => SrcDtype::F32,
                },
                data: &bytes[t.range.clone()],
            }
        })
        .collect();
    let parameters = views
        .iter()
        .map(|v| v.shape.iter().product::<usize>())
        .sum();

    let mut meta = BTreeMap::new();
    meta.insert(
        candle_radet::config::METADATA_KEY.to_string(),
        cfg.to_json(),
    );
    meta.insert(
        candle_radet::config::FORMAT_KEY.to_string(),
        candle_radet::config::FORMAT_VERSION.to_string(),
    );
    if let Some(text) = &ck.config_text {
        meta.insert(weights::SOURCE_CONFIG_KEY.to_string(), text.clone());
    }
    for (k, v) in &ck.meta {
        if matches!(
            k.as_str(),
            "mmdet_version" | "mmcv_version" | "iter" | "epoch" | "time"
        ) {
            meta.insert(format!("{}{k}", weights::SOURCE_META_PREFIX), v.clone());
        }
    }
    if let Some(name) = input.file_name() {
        meta.insert(
            weights::SOURCE_FILE_KEY.to_string(),
            name.to_string_lossy().into_owned(),
        );
    }
    meta.insert(
        weights::SOURCE_FORMAT_KEY.to_string(),
        ck.checkpoint.format.as_str().to_string(),
    );
    meta.insert(
        weights::CONVERTER_KEY.to_string(),
        concat!("radet-convert ", env!("CARGO_PKG_VERSION")).to_string(),
    );
    let out_dtype = if opts.half { Dtype::F16 } else { Dtype::F32 };
    let removed_temps = remove_stale_temp_files(output);
    weights::write_safetensors_with_progress(output, &views, out_dtype, &meta, progress)?;
    Ok(Summary {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        format: ck.checkpoint.format,
        mmcv: ck.mmcv,
        tensors: views.len(),
        parameters,
        dropped: ck.dropped,
        half: opts.half,
        config: cfg,
        removed_temps,
    })
}

/// The temporary file that process `pid` writes `output` through before the
/// rename: `.<name>.tmp-<pid>` next to it ([`candle_radet::fsutil::temp_path`],
/// which [`candle_radet::weights::write_safetensors`] writes through). A run
/// killed mid-write (SIGKILL, power loss) leaves it behind; the CLI removes
/// it itself on SIGINT/SIGTERM/SIGHUP.
pub fn temp_path(output: &Path, pid: u32) -> PathBuf {
    candle_radet::fsutil::temp_path(output, pid)
}

/// Removes temporary files for `output` (see [`temp_path`]) whose process
/// is gone, i.e. the debris of killed conversions, and returns their paths.
/// Files of live processes (a conversion running now), our own and anything
/// not of exactly that naming are left alone; errors are ignored (the
/// cleanup is best-effort and never blocks a conversion). A pid that has
/// been reused by an unrelated live process keeps its file until that
/// process exits: the safe direction.
///
/// ```no_run
/// let removed = radet_convert::remove_stale_temp_files("out/ycbv.safetensors".as_ref());
/// for p in removed {
///     eprintln!("removed {}", p.display());
/// }
/// ```
pub fn remove_stale_temp_files(output: &Path) -> Vec<PathBuf> {
    let Some(name) = output.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return Vec::new();
    };
    let prefix = format!(".{name}.tmp-");
    let dir = match output.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    let me = std::process::id();
    let mut removed = Vec::new();
    for e in entries.flatten() {
        let file_name = e.file_name();
        let Some(pid) = file_name
            .to_str()
            .and_then(|f| f.strip_prefix(&prefix))
            .filter(|p| !p.is_empty() && p.bytes().all(|b| b.is_ascii_digit()))
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if pid == me || process_alive(pid) {
            continue;
        }
        // Only regular files: never follow or delete a directory or symlink.
        let path = e.path();
        if e.file_type().is_ok_and(|t| t.is_file()) && std::fs::remove_file(&path).is_ok() {
            removed.push(path);
        }
    }
    removed
}

/// Whether process `pid` exists (unknown counts as alive, so nothing of a
/// possibly running conversion is removed).
fn process_alive(pid: u32) -> bool {
    #[cfg(unix)]
    {
        let Ok(p) = libc::pid_t::try_from(pid) else {
            return true;
        };
        if p <= 0 {
            return true;
        }
        // SAFETY: signal 0 only checks that the process exists.
        if unsafe { libc::kill(p, 0) } == 0 {
            return true;
        }
        std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
    }
    #[cfg(not(unix))]
    {
        let _ = pid;
        true
    }
}

/// `num_groups=N` of the head's GroupNorm in the mmcv config text, if any
/// (the official configs use the mmdet default, 32).
fn gn_groups_from_config(text: &str) -> Option<usize> {
    let head = &text[text.find("bbox_head")?..];
    let gn = &head[head.find("type='GN'")?..];
    let end = gn.find(')').unwrap_or(gn.len());
    let g = &gn[..end];
    let v = &g[g.find("num_groups=")? + "num_groups=".len()..];
    let digits: String = v.chars().take_while(|c| c.is_ascii_digit()).collect();
    digits.parse().ok()
}

/// The balanced `dict(...)` text that follows `start` in `text`.
fn dict_after<'a>(text: &'a str, start: &str) -> Option<&'a str> {
    let i = text.find(start)? + start.len();
    let rest = &text[i..];
    let mut depth = 1usize;
    for (j, c) in rest.char_indices() {
        match c {
            '(' | '[' | '{' => depth += 1,
            ')' | ']' | '}' => {
                depth -= 1;
                if depth == 0 {
                    return Some(&rest[..j]);
                }
            }
            _ => {}
        }
    }
    None
}

/// The literal after `key=` in a dict's text (up to `,` or `)` at depth 0).
fn field<'a>(dict: &'a str, key: &str) -> Option<&'a str> {
    let pat = format!("{key}=");
    let mut from = 0;
    while let Some(k) = dict[from..].find(&pat) {
        let at = from + k;
        let before = dict[..at].chars().next_back();
        if before.is_none_or(|c| !(c.is_alphanumeric() || c == '_')) {
            let rest = &dict[at + pat.len()..];
            let mut depth = 0i32;
            let end = rest
                .char_indices()
                .find(|&(_, c)| {
                    match c {
                        '(' | '[' | '{' => depth += 1,
                        ')' | ']' | '}' => depth -= 1,
                        _ => {}
                    }
                    depth < 0 || (depth == 0 && c == ',')
                })
                .map_or(rest.len(), |(j, _)| j);
            return Some(rest[..end].trim());
        }
        from = at + pat.len();
    }
    None
}

fn num<T: std::str::FromStr>(s: Option<&str>) -> Option<T> {
    s?.trim().parse().ok()
}

fn floats(s: Option<&str>) -> Option<Vec<f32>> {
    let s = s?
        .trim()
        .trim_start_matches(['[', '('])
        .trim_end_matches([']', ')']);
    s.split(',')
        .map(|x| x.trim().parse().ok())
        .collect::<Option<Vec<f32>>>()
}

/// Test settings from the mmcv config text: `test_cfg` (score threshold,
/// pre-NMS top-k, max detections, fusion type / IoU threshold /
/// `iou_enable` / `sima`), the test pipeline's `img_scale` and
/// `size_divisor`, `img_norm_cfg`, and the box coder's `clip_border`.
/// Settings it cannot find keep their official defaults. Returns the names
/// of the settings it read.
pub fn test_settings_from_config(
    text: &str,
    t: &mut candle_radet::TestConfig,
) -> Vec<&'static str> {
    use candle_radet::Fusion;
    let mut read = Vec::new();
    // Top-level assignments start a line (or the text).
    let text = &format!("\n{text}");
    let cfg = dict_after(text, "\ntest_cfg = dict(").or_else(|| dict_after(text, "test_cfg=dict("));
    if let Some(c) = cfg {
        if let Some(v) = num(field(c, "score_thr")) {
            t.score_thr = v;
            read.push("score_thr");
        }
        if let Some(v) = num(field(c, "nms_pre")) {
            t.nms_pre = v;
            read.push("nms_pre");
        }
        if let Some(v) = num(field(c, "max_per_img")) {
            t.max_per_img = v;
            read.push("max_per_img");
        }
        if let Some(n) = dict_after(c, "nms=dict(") {
            let method = match field(n, "type").map(|s| s.trim_matches(['\'', '"'])) {
                Some("vote") => Some(Fusion::Vote),
                Some("global_vote" | "globalvote" | "global-vote") => Some(Fusion::GlobalVote),
                Some("nms") => Some(Fusion::Nms),
                _ => None,
            };
            if let Some(m) = method {
                t.fusion.method = m;
                read.push("nms.type");
            }
            if let Some(v) = num(field(n, "iou_threshold")) {
                t.fusion.iou_threshold = v;
                read.push("nms.iou_threshold");
            }
            match field(n, "iou_enable") {
                Some("True") => t.fusion.iou_enable = true,
                Some("False") => t.fusion.iou_enable = false,
                _ => {}
            }
            if matches!(field(n, "iou_enable"), Some("True" | "False")) {
                read.push("nms.iou_enable");
            }
            if let Some(v) = num(field(n, "sima")) {
                t.fusion.sigma = v;
                read.push("nms.sima");
            }
        }
    }
    if let Some(p) = dict_after(text, "\ntest_pipeline = [") {
        if let Some(s) = floats(field(p, "img_scale")).filter(|s| s.len() == 2) {
            let (a, b) = (s[0].max(s[1]), s[0].min(s[1]));
            if a >= 1.0 && b >= 1.0 && a <= 100_000.0 {
                t.input_size = (a as u32, b as u32);
                read.push("img_scale");
            }
        }
        if let Some(d) = dict_after(p, "type='Pad'") {
            if let Some(v) = num::<usize>(field(d, "size_divisor")).filter(|&v| v > 0) {
                t.size_divisor = v;
                read.push("size_divisor");
            }
        }
    }
    if let Some(b) = dict_after(text, "bbox_coder=dict(") {
        match field(b, "clip_border") {
            Some("True") => t.clip_border = true,
            Some("False") => t.clip_border = false,
            _ => {}
        }
        if matches!(field(b, "clip_border"), Some("True" | "False")) {
            read.push("bbox_coder.clip_border");
        }
    }
    if let Some(n) = dict_after(text, "\nimg_norm_cfg = dict(") {
        if let Some(m) = floats(field(n, "mean")).filter(|m| m.len() == 3) {
            t.mean = [m[0], m[1], m[2]];
            read.push("mean");
        }
        if let Some(s) =
            floats(field(n, "std")).filter(|s| s.len() == 3 && s.iter().all(|&x| x > 0.0))
        {
            t.std = [s[0], s[1], s[2]];
            read.push("std");
        }
    }
    read
}

/// Everything [`convert`] checks before writing: infers the configuration
/// of a loaded checkpoint, checks every tensor against it, resolves the
/// classes and refuses non-float or (unless allowed) non-finite weights.
/// `source` names the checkpoint in errors.
pub fn checked_config(
    ck: &LoadedCheckpoint,
    source: &Path,
    opts: &ConvertOptions,
) -> Result<Config, ConvertError> {
    let shapes = shapes_of(ck);
    let mut cfg = infer_config(&shapes)?;
    weights::check_tensors(&cfg, &shapes, source)?;
    if let Some(text) = &ck.config_text {
        if let Some(g) = gn_groups_from_config(text) {
            cfg.head.gn_groups = g;
        }
        test_settings_from_config(text, &mut cfg.test);
    }
    resolve_classes(&mut cfg, ck, opts)?;
    cfg.validate()?;
    for (n, t) in &ck.tensors {
        if !t.dtype.is_float() {
            return Err(ConvertError::BadTensor {
                tensor: n.clone(),
                reason: format!("element type {:?}, expected a float", t.dtype),
            });
        }
    }
    if !opts.allow_nonfinite {
        let bad = nonfinite(ck);
        if !bad.is_empty() {
            return Err(ConvertError::NonFinite { tensors: bad });
        }
    }

    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// BasicBlock ResNets (18, 34) and the `small` training preset: the
    /// architecture inferred from the tensor shapes alone is the one that
    /// made them (GN groups aside, which come from the config text).
    #[test]
    fn infers_basic_block_architectures() {
        let names = |n: usize| (0..n).map(|i| format!("c{i}")).collect::<Vec<_>>();
        for want in [
            Config::with_widths(18, 64, 256, names(3)),
            Config::with_widths(34, 16, 64, names(2)),
            Config::small(names(5)),
        ] {
            let tensors = weights::expected_tensors(&want).unwrap();
            let got = infer_config(&tensors).unwrap();
            assert_eq!(got.backbone, want.backbone);
            assert_eq!(got.neck, want.neck);
            assert_eq!(got.head.stacked_convs, want.head.stacked_convs);
            assert_eq!(got.head.feat_channels, want.head.feat_channels);
            assert_eq!(got.classes.len(), want.classes.len());
            assert!(!got.backbone.bottleneck());
            let mut same = got.clone();
            same.head.gn_groups = want.head.gn_groups;
            weights::check_tensors(&same, &tensors, Path::new("x")).unwrap();
        }
        // A basic-block stage layout that matches no depth is refused.
        let mut t = weights::expected_tensors(&Config::with_widths(18, 8, 32, names(1))).unwrap();
        t.retain(|(n, _)| !n.starts_with("backbone.layer4.1."));
        assert!(infer_config(&t).is_err());
    }

    const TEXT: &str = "img_norm_cfg = dict(\n    mean=[1.5, 2.0, 3.0], std=[4.0, 5.0, 6.0], to_rgb=True)\n\
train_pipeline = [dict(type='Pad', size_divisor=16)]\n\
test_pipeline = [\n    dict(type='LoadImageFromFile'),\n    dict(\n        type='MultiScaleFlipAug',\n        img_scale=(720, 540),\n        flip=False,\n        transforms=[\n            dict(type='Pad', size_divisor=64),\n        ])\n]\n\
model = dict(bbox_head=dict(type='RADetHead', norm_cfg=dict(type='GN', num_groups=16, requires_grad=True),\n    bbox_coder=dict(type='TBLRBBoxCoder', normalizer=0.125, clip_border=False),\n    test_cfg=dict(score_thr=0.3)))\n\
test_cfg = dict(\n    nms_pre=500,\n    min_bbox_size=0,\n    score_thr=0.1,\n    nms=dict(\n        type='nms',\n        iou_threshold=0.5,\n        cluster_score=['cls', 'iou'],\n        iou_enable=True,\n        sima=0.05),\n    max_per_img=0)\n";

    #[test]
    fn reads_test_settings_from_mmcv_text() {
        let mut t = candle_radet::TestConfig::default();
        let read = test_settings_from_config(TEXT, &mut t);
        assert_eq!(read.len(), 12, "{read:?}");
        assert!(!t.clip_border);
        assert_eq!(t.score_thr, 0.1);
        assert_eq!(t.nms_pre, 500);
        assert_eq!(t.max_per_img, 0);
        assert_eq!(t.fusion.method, candle_radet::Fusion::Nms);
        assert_eq!(t.fusion.iou_threshold, 0.5);
        assert!(t.fusion.iou_enable);
        assert_eq!(t.fusion.sigma, 0.05);
        assert_eq!(t.input_size, (720, 540));
        assert_eq!(t.size_divisor, 64);
        assert_eq!(t.mean, [1.5, 2.0, 3.0]);
        assert_eq!(t.std, [4.0, 5.0, 6.0]);
        assert_eq!(gn_groups_from_config(TEXT), Some(16));
    }

    #[test]
    fn unknown_text_keeps_defaults() {
        let mut t = candle_radet::TestConfig::default();
        assert!(test_settings_from_config("x = 1\ntest_cfg = dict(score_thr=", &mut t).is_empty());
        assert_eq!(t, candle_radet::TestConfig::default());
    }
}
