//! Synthetic training scenes: cut-out objects pasted, cluttered and heavily
//! occluded, onto photo crops and procedural backgrounds, written as a BOP
//! dataset (and COCO annotations) with exact boxes and visible masks.
//!
//! Pure parts work on `image` buffers: [`objects`] (templates), [`background`]
//! (photo crops, procedural), [`warp`] (homographies, template warps),
//! [`compose`](mod@compose) (placement with occlusion control, compositing, annotation).
//! [`writer`] writes a split; [`render`] draws a picture of one image.
//!
//! ```
//! use candle_radet::synth::{compose, BackgroundSet, Config, ObjectSet, Rng, Template};
//! let mut img = image::RgbaImage::new(60, 40);
//! for (x, y, p) in img.enumerate_pixels_mut() {
//!     if (x as i32 - 30).pow(2) + (y as i32 - 20).pow(2) < 300 {
//!         *p = image::Rgba([200, 40, 40, 255]);
//!     }
//! }
//! let objects = ObjectSet::new(vec![Template::from_rgba(1, "disc", "disc.png", &img, "disc.png".as_ref())?])?;
//! let cfg = Config { width: 160, height: 120, min_size_px: 24.0, ..Config::default() };
//! cfg.validate()?;
//! let scene = compose::compose(&mut Rng::for_item(cfg.seed, 0), &cfg, &objects, &BackgroundSet::default());
//! for inst in &scene.instances {
//!     assert!(inst.visib_fract >= cfg.min_visib_fract);
//! }
//! # Ok::<(), candle_radet::Error>(())
//! ```
//!
//! # What is annotated, exactly
//! See [`compose::Instance`]: the BOP toolkit's `calc_gt_info.py` quantities
//! and `misc.calc_2d_bbox` boxes, computed from the pasted silhouettes
//! (alpha ≥ ½ after the warp). `mask/` is the in-image silhouette, `mask_visib/`
//! its part not covered by any layer above (objects or distractors).
//! Occlusion as controlled by [`Config::occluded`] is the covered share of the
//! *in-image* silhouette ([`compose::Instance::covered`]); truncation by the
//! border is limited by [`Config::min_in_image`] and lowers `visib_fract`
//! (as in BOP) but does not make an instance "occluded".

pub mod background;
pub mod compose;
pub mod objects;
pub mod render;
pub mod rng;
pub mod warp;
pub mod writer;

pub use background::{BackgroundMode, BackgroundSet, Canvas};
pub use compose::{compose, Cover, Instance, Scene};
pub use objects::{ObjectEntry, ObjectSet, Template};
pub use rng::Rng;
pub use warp::{ColorJitter, Homography, Patch};
pub use writer::{write_split, RgbFormat, SplitReport, SplitSpec};

use crate::{Error, Result};

/// Everything that shapes a generated image. Defaults are what the default
/// model is trained on.
#[derive(Clone, Debug, PartialEq)]
pub struct Config {
    /// Image size in pixels.
    pub width: u32,
    pub height: u32,
    /// Run seed: image `i` is made from `Rng::for_item(seed, i)` alone.
    pub seed: u64,
    /// Images per BOP scene folder.
    pub images_per_scene: u32,
    /// Annotated objects drawn per image, inclusive (fewer when some
    /// cannot be placed as asked).
    pub objects_per_image: (u32, u32),
    /// Unannotated distractors per image, inclusive.
    pub distractors: (u32, u32),
    /// Share of instances (all but the top one) placed to be occluded.
    pub occluded: f64,
    /// Covered share of the in-image silhouette of an occluded instance;
    /// light ones stay below the lower end.
    pub occluded_range: (f64, f64),
    /// Every instance keeps at least this `visib_fract` (BOP's definition).
    pub min_visib_fract: f64,
    /// At least this share of an instance's silhouette is inside the image.
    pub min_in_image: f64,
    /// Object size (longest template side after scaling): log-uniform from
    /// `min_size_px` to `max_size_frac` of the shorter image side.
    pub min_size_px: f64,
    pub max_size_frac: f64,
    /// In-plane rotation, uniform in ±this many degrees.
    pub rotation_deg: f64,
    /// Probability of a mirror image (set 0 for objects with text that
    /// never appear mirrored).
    pub flip_prob: f64,
    /// Corner jitter of the perspective warp, as a share of the size.
    pub perspective: f64,
    /// Per-instance brightness gain range, per-channel gain spread,
    /// additive bias (±, 0..255 units), saturation range.
    pub brightness: (f64, f64),
    pub channel_gain: f64,
    pub color_bias: f64,
    pub saturation: (f64, f64),
    /// Image-level Gaussian blur: probability and sigma range (pixels).
    pub blur_prob: f64,
    pub blur_sigma: (f64, f64),
    /// Image-level noise: standard deviation uniform in `0..this` (0..255).
    pub noise_sigma_max: f64,
    /// Background source.
    pub background: BackgroundMode,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            width: 640,
            height: 480,
            seed: 0,
            images_per_scene: 100,
            objects_per_image: (3, 8),
            distractors: (0, 3),
            occluded: 0.65,
            occluded_range: (0.35, 0.85),
            min_visib_fract: 0.08,
            min_in_image: 0.5,
            min_size_px: 40.0,
            max_size_frac: 0.6,
            rotation_deg: 180.0,
            flip_prob: 0.5,
            perspective: 0.08,
            brightness: (0.7, 1.3),
            channel_gain: 0.08,
            color_bias: 15.0,
            saturation: (0.6, 1.3),
            blur_prob: 0.5,
            blur_sigma: (0.3, 1.5),
            noise_sigma_max: 8.0,
            background: BackgroundMode::Mixed { procedural: 0.4 },
        }
    }
}

fn bad(option: &'static str, reason: impl Into<String>) -> Error {
    Error::SynthConfig {
        option,
        reason: reason.into(),
    }
}

fn check_range(option: &'static str, (lo, hi): (f64, f64), min: f64, max: f64) -> Result<()> {
    if !(lo.is_finite() && hi.is_finite() && lo <= hi && lo >= min && hi <= max) {
        return Err(bad(
            option,
            format!("{lo}..{hi} is not an ordered range within {min}..{max}"),
        ));
    }
    Ok(())
}

fn check_frac(option: &'static str, v: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&v) {
        return Err(bad(option, format!("{v} is not within 0..1")));
    }
    Ok(())
}

impl Config {
    /// Checks every option; the error names the option and what is wrong.
    pub fn validate(&self) -> Result<()> {
        if self.width < 16 || self.height < 16 || self.width > 16384 || self.height > 16384 {
            return Err(bad(
                "size",
                format!(
                    "{}x{}: each side must be 16..16384 pixels",
                    self.width, self.height
                ),
            ));
        }
        if self.images_per_scene == 0 {
            return Err(bad("images_per_scene", "must be at least 1"));
        }
        let (a, b) = self.objects_per_image;
        if a == 0 || a > b || b > 1000 {
            return Err(bad(
                "objects_per_image",
                format!("{a}..{b}: need 1 ≤ min ≤ max ≤ 1000"),
            ));
        }
        let (a, b) = self.distractors;
        if a > b || b > 1000 {
            return Err(bad(
                "distractors",
                format!("{a}..{b}: need min ≤ max ≤ 1000"),
            ));
        }
        check_frac("occluded", self.occluded)?;
        check_range("occluded_range", self.occluded_range, 0.0, 1.0)?;
        if self.occluded_range.0 <= 0.0 || self.occluded_range.1 >= 1.0 {
            return Err(bad(
                "occluded_range",
                "both ends must lie strictly between 0 and 1",
            ));
        }
        check_frac("min_visib_fract", self.min_visib_fract)?;
        if self.min_visib_fract > 1.0 - self.occluded_range.1 {
            return Err(bad(
                "min_visib_fract",
                format!(
                    "{} leaves no room under occluded_range.1 = {}",
                    self.min_visib_fract, self.occluded_range.1
                ),
            ));
        }
        check_frac("min_in_image", self.min_in_image)?;
        let short = self.width.min(self.height) as f64;
        if !(self.min_size_px.is_finite() && self.min_size_px >= 4.0) {
            return Err(bad(
                "min_size_px",
                format!("{}: must be at least 4 pixels", self.min_size_px),
            ));
        }
        if !(self.max_size_frac > 0.0 && self.max_size_frac <= 1.0) {
            return Err(bad(
                "max_size_frac",
                format!("{} is not within (0, 1]", self.max_size_frac),
            ));
        }
        if self.min_size_px > self.max_size_frac * short {
            return Err(bad(
                "size",
                format!(
                    "{}x{} is too small for the objects: the largest object ({} x {short} = {:.0} px) would be smaller than the smallest ({} px)",
                    self.width, self.height, self.max_size_frac, self.max_size_frac * short, self.min_size_px
                ),
            ));
        }
        if !(self.rotation_deg.is_finite() && (0.0..=180.0).contains(&self.rotation_deg)) {
            return Err(bad(
                "rotation_deg",
                format!("{} is not within 0..180", self.rotation_deg),
            ));
        }
        check_frac("flip_prob", self.flip_prob)?;
        if !(0.0..=0.3).contains(&self.perspective) {
            return Err(bad(
                "perspective",
                format!("{} is not within 0..0.3", self.perspective),
            ));
        }
        check_range("brightness", self.brightness, 0.0, 4.0)?;
        check_frac("channel_gain", self.channel_gain)?;
        if !(0.0..=255.0).contains(&self.color_bias) {
            return Err(bad(
                "color_bias",
                format!("{} is not within 0..255", self.color_bias),
            ));
        }
        check_range("saturation", self.saturation, 0.0, 4.0)?;
        check_frac("blur_prob", self.blur_prob)?;
        check_range("blur_sigma", self.blur_sigma, 0.0, 10.0)?;
        if !(0.0..=100.0).contains(&self.noise_sigma_max) {
            return Err(bad(
                "noise_sigma_max",
                format!("{} is not within 0..100", self.noise_sigma_max),
            ));
        }
        if let BackgroundMode::Mixed { procedural } = self.background {
            check_frac("background.procedural", procedural)?;
        }
        Ok(())
    }
}
