//! Object templates: RGBA cut-outs whose alpha is the silhouette.
//!
//! A folder holds either `objects.json` (a list of `{obj_id, name, file}`,
//! extra fields allowed) and the files it names, or just PNG files: then
//! ids are `1..` in file-name order and names are the file stems.

use std::path::{Path, PathBuf};

use image::RgbaImage;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Alpha at or above this (of 255) counts as the object.
pub const ALPHA_THRESHOLD: u8 = 128;

/// One class: its BOP id, name and cut-out.
#[derive(Clone, Debug)]
pub struct Template {
    pub obj_id: u32,
    pub name: String,
    /// File name the template came from (as written to `objects.json`).
    pub file: String,
    pub pyramid: Pyramid,
    /// Opaque pixels (alpha ≥ [`ALPHA_THRESHOLD`]).
    pub px_count: usize,
}

/// An entry of `objects.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectEntry {
    pub obj_id: u32,
    pub name: String,
    pub file: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub px_count: Option<usize>,
}

/// Premultiplied RGBA (colour 0..255, alpha 0..1) at halving resolutions,
/// so that small instances are sampled from a matching level.
#[derive(Clone, Debug)]
pub struct Pyramid {
    levels: Vec<(Vec<[f32; 4]>, usize, usize)>,
}

impl Pyramid {
    /// Builds the levels of `img` down to a shorter side of 8 pixels.
    pub fn new(img: &RgbaImage) -> Self {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let base: Vec<[f32; 4]> = img
            .pixels()
            .map(|p| {
                let a = p[3] as f32 / 255.0;
                [p[0] as f32 * a, p[1] as f32 * a, p[2] as f32 * a, a]
            })
            .collect();
        let mut levels = vec![(base, w, h)];
        loop {
            let (prev, pw, ph) = levels.last().expect("level 0");
            if pw.min(ph) / 2 < 8 {
                break;
            }
            let (nw, nh) = (pw / 2, ph / 2);
            let mut next = vec![[0.0f32; 4]; nw * nh];
            for y in 0..nh {
                for x in 0..nw {
                    let mut s = [0.0f32; 4];
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let p = prev[(2 * y + dy) * pw + 2 * x + dx];
                        for c in 0..4 {
                            s[c] += 0.25 * p[c];
                        }
                    }
                    next[y * nw + x] = s;
                }
            }
            levels.push((next, nw, nh));
        }
        Self { levels }
    }

    /// Width of level 0.
    pub fn width(&self) -> usize {
        self.levels[0].1
    }

    /// Height of level 0.
    pub fn height(&self) -> usize {
        self.levels[0].2
    }

    /// `(pixels, width, height)` of level `l`.
    pub fn level(&self, l: usize) -> (&[[f32; 4]], usize, usize) {
        let (d, w, h) = &self.levels[l.min(self.levels.len() - 1)];
        (d, *w, *h)
    }

    /// The coarsest level still at least as fine as a warp of `scale`.
    pub fn level_for(&self, scale: f64) -> usize {
        let mut l = 0;
        while l + 1 < self.levels.len() && scale * f64::from(1u32 << (l + 1)) <= 1.0 {
            l += 1;
        }
        l
    }
}

fn image_err(path: &Path, reason: impl Into<String>) -> Error {
    Error::SynthImage {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn list_err(path: &Path, reason: impl Into<String>) -> Error {
    Error::SynthList {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

impl Template {
    /// Checks and prepares a cut-out. `path` names it in errors.
    ///
    /// ```
    /// use candle_radet::synth::Template;
    /// let mut img = image::RgbaImage::new(20, 10);
    /// img.put_pixel(5, 5, image::Rgba([200, 10, 10, 255]));
    /// let t = Template::from_rgba(1, "dot", "dot.png", &img, "dot.png".as_ref())?;
    /// assert_eq!(t.px_count, 1);
    /// assert!(Template::from_rgba(1, "x", "x.png", &image::RgbaImage::new(4, 4), "x.png".as_ref()).is_err());
    /// # Ok::<(), candle_radet::Error>(())
    /// ```
    pub fn from_rgba(
        obj_id: u32,
        name: &str,
        file: &str,
        img: &RgbaImage,
        path: &Path,
    ) -> Result<Self> {
        if img.width() == 0 || img.height() == 0 {
            return Err(image_err(
                path,
                format!("empty template ({}x{})", img.width(), img.height()),
            ));
        }
        let px_count = img.pixels().filter(|p| p[3] >= ALPHA_THRESHOLD).count();
        if px_count == 0 {
            return Err(image_err(
                path,
                "fully transparent: no pixel has alpha ≥ 128, so the object has no silhouette",
            ));
        }
        Ok(Self {
            obj_id,
            name: name.to_string(),
            file: file.to_string(),
            pyramid: Pyramid::new(img),
            px_count,
        })
    }

    /// Reads a template file: it must decode and carry an alpha channel.
    pub fn load(obj_id: u32, name: &str, path: &Path) -> Result<Self> {
        let img = image::open(path).map_err(|e| match e {
            image::ImageError::IoError(source) => Error::io(path, source),
            e => image_err(path, format!("cannot decode image: {e}")),
        })?;
        if !img.color().has_alpha() {
            return Err(image_err(
                path,
                format!(
                    "no alpha channel ({:?}): a template must be RGBA with alpha marking the object",
                    img.color()
                ),
            ));
        }
        let file = path
            .file_name()
            .map(|f| f.to_string_lossy().to_string())
            .unwrap_or_default();
        Self::from_rgba(obj_id, name, &file, &img.to_rgba8(), path)
    }

    /// The `objects.json` entry describing this template.
    pub fn entry(&self) -> ObjectEntry {
        ObjectEntry {
            obj_id: self.obj_id,
            name: self.name.clone(),
            file: self.file.clone(),
            width: Some(self.pyramid.width() as u32),
            height: Some(self.pyramid.height() as u32),
            px_count: Some(self.px_count),
        }
    }
}

/// The classes of a dataset, in `obj_id` order.
#[derive(Clone, Debug)]
pub struct ObjectSet {
    pub templates: Vec<Template>,
}

/// Sorted files of `dir` whose extension (lower case) is one of `exts`.
pub(crate) fn list_images(dir: &Path, exts: &[&str]) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let p = entry.map_err(|e| Error::io(dir, e))?.path();
        let ext = p
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        if p.is_file() && exts.contains(&ext.as_str()) {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

impl ObjectSet {
    /// Checks ids (non-zero, distinct) and sorts by id.
    pub fn new(mut templates: Vec<Template>) -> Result<Self> {
        if templates.is_empty() {
            return Err(Error::SynthConfig {
                option: "objects",
                reason: "no object templates".into(),
            });
        }
        templates.sort_by_key(|t| t.obj_id);
        for w in templates.windows(2) {
            if w[0].obj_id == w[1].obj_id {
                return Err(Error::SynthConfig {
                    option: "objects",
                    reason: format!(
                        "obj_id {} is used twice ({} and {})",
                        w[0].obj_id, w[0].file, w[1].file
                    ),
                });
            }
        }
        Ok(Self { templates })
    }

    /// Loads `dir/objects.json` and its files, or every PNG of `dir`.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        if !dir.is_dir() {
            return Err(list_err(dir, "not a folder of object templates"));
        }
        let list = dir.join("objects.json");
        if list.is_file() {
            let text = std::fs::read_to_string(&list).map_err(|e| Error::io(&list, e))?;
            let entries: Vec<ObjectEntry> = serde_json::from_str(&text).map_err(|e| {
                list_err(&list, format!("not a list of {{obj_id, name, file}}: {e}"))
            })?;
            if entries.is_empty() {
                return Err(list_err(&list, "lists no objects"));
            }
            let mut templates = Vec::with_capacity(entries.len());
            for (i, e) in entries.iter().enumerate() {
                if e.obj_id == 0 {
                    return Err(list_err(
                        &list,
                        format!("entry {i} ({}): obj_id must be ≥ 1", e.name),
                    ));
                }
                let p = dir.join(&e.file);
                if !p.is_file() {
                    return Err(list_err(
                        &list,
                        format!(
                            "entry {i} (obj_id {}) names `{}`, which does not exist in {}",
                            e.obj_id,
                            e.file,
                            dir.display()
                        ),
                    ));
                }
                let mut t = Template::load(e.obj_id, &e.name, &p)?;
                t.file = e.file.clone();
                templates.push(t);
            }
            return Self::new(templates);
        }
        let files = list_images(dir, &["png"])?;
        if files.is_empty() {
            return Err(list_err(
                dir,
                "holds neither objects.json nor any PNG template",
            ));
        }
        let templates = files
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let stem = p
                    .file_stem()
                    .map(|s| s.to_string_lossy().to_string())
                    .unwrap_or_default();
                Template::load(i as u32 + 1, &stem, p)
            })
            .collect::<Result<Vec<_>>>()?;
        Self::new(templates)
    }

    /// `objects.json` content for the dataset.
    pub fn entries(&self) -> Vec<ObjectEntry> {
        self.templates.iter().map(Template::entry).collect()
    }

    /// Largest template side in pixels.
    pub fn max_side(&self) -> usize {
        self.templates
            .iter()
            .map(|t| t.pyramid.width().max(t.pyramid.height()))
            .max()
            .unwrap_or(0)
    }
}
