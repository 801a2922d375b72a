//! Architecture and test-time settings.
//!
//! A [`Config`] is everything needed to build the network and run the
//! official test pipeline. The converter stores it as JSON in the
//! safetensors `__metadata__` (key [`METADATA_KEY`]), so a converted file
//! loads with no other file. Defaults are the official RADet R50 settings
//! (`configs/bop/r50_*.py`).

use serde::{Deserialize, Serialize};

/// Key of the JSON [`Config`] inside the safetensors `__metadata__`.
pub const METADATA_KEY: &str = "radet.config";
/// Key of the format version inside the safetensors `__metadata__`.
pub const FORMAT_KEY: &str = "radet.format";
/// Current value stored under [`FORMAT_KEY`].
pub const FORMAT_VERSION: &str = "1";

/// The full model + test configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub backbone: BackboneConfig,
    pub neck: FpnConfig,
    pub head: HeadConfig,
    #[serde(default)]
    pub test: TestConfig,
    /// Class names, one per head output channel (object ids as strings for
    /// T-LESS, ITODD, HB).
    pub classes: Vec<String>,
    /// BOP object id of each class (same length as `classes`), when known.
    #[serde(default)]
    pub category_ids: Option<Vec<u32>>,
    /// Dataset preset the classes came from (`lmo`, `ycbv`, …), if any.
    #[serde(default)]
    pub dataset: Option<String>,
}

/// mmdet `ResNet` ("pytorch" style, frozen BN at test time).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BackboneConfig {
    /// 18, 34 (basic blocks) or 50, 101, 152 (bottlenecks).
    pub depth: usize,
    /// Stem width; stage i has `base_channels * 2^i` channels (×4 after a bottleneck).
    #[serde(default = "default_base_channels")]
    pub base_channels: usize,
}

/// mmdet `FPN` with `start_level = 1`, `add_extra_convs = 'on_output'`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FpnConfig {
    /// Channels of C3, C4, C5.
    pub in_channels: Vec<usize>,
    pub out_channels: usize,
    /// Number of outputs (P3..P7 = 5).
    #[serde(default = "default_num_outs")]
    pub num_outs: usize,
}

/// The RADet (ATSS-style) head shared over the FPN levels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadConfig {
    pub num_classes: usize,
    pub in_channels: usize,
    pub feat_channels: usize,
    #[serde(default = "default_stacked_convs")]
    pub stacked_convs: usize,
    #[serde(default = "default_gn_groups")]
    pub gn_groups: usize,
    /// Strides of P3..P7.
    #[serde(default = "default_strides")]
    pub strides: Vec<usize>,
    /// Anchor side = `octave_base_scale * stride`.
    #[serde(default = "default_octave_base_scale")]
    pub octave_base_scale: f32,
    /// TBLR coder normaliser (1/8): deltas are in units of `normalizer * anchor side`.
    #[serde(default = "default_normalizer")]
    pub normalizer: f32,
}

/// How per-cell candidates become detections.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Fusion {
    /// Score-weighted voting within IoU clusters (the official default).
    #[default]
    Vote,
    /// Voting, but at most one cluster (instance) per class.
    GlobalVote,
    /// Plain per-class NMS on `cls * iou` (the paper's baseline).
    Nms,
}

impl std::str::FromStr for Fusion {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "vote" => Ok(Fusion::Vote),
            "global-vote" | "global_vote" => Ok(Fusion::GlobalVote),
            "nms" => Ok(Fusion::Nms),
            other => Err(crate::Error::InvalidArgument(format!(
                "unknown fusion method `{other}` (expected vote, global-vote or nms)"
            ))),
        }
    }
}

/// Fusion settings (`test_cfg.nms` of the official configs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FusionConfig {
    #[serde(default)]
    pub method: Fusion,
    /// IoU above which a candidate joins a cluster (0.65).
    #[serde(default = "default_iou_threshold")]
    pub iou_threshold: f32,
    /// Weight each member's vote by `exp(-(1-IoU)^2 / sigma)`.
    #[serde(default)]
    pub iou_enable: bool,
    /// σ of the `iou_enable` weighting (0.025).
    #[serde(default = "default_sigma")]
    pub sigma: f32,
}

impl Default for FusionConfig {
    fn default() -> Self {
        Self {
            method: Fusion::Vote,
            iou_threshold: default_iou_threshold(),
            iou_enable: false,
            sigma: default_sigma(),
        }
    }
}

/// Test-time preprocessing and post-processing settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TestConfig {
    /// Keep-ratio resize target `(long, short)` = (640, 480).
    #[serde(default = "default_input_size")]
    pub input_size: (u32, u32),
    /// Pad height and width up to multiples of this (32).
    #[serde(default = "default_size_divisor")]
    pub size_divisor: usize,
    /// RGB mean and std of the normalisation.
    #[serde(default = "default_mean")]
    pub mean: [f32; 3],
    #[serde(default = "default_std")]
    pub std: [f32; 3],
    /// Candidates need `sigmoid(cls) > score_thr` (0.05).
    #[serde(default = "default_score_thr")]
    pub score_thr: f32,
    /// Per level, keep at most this many (cell, class) pairs (1000).
    #[serde(default = "default_nms_pre")]
    pub nms_pre: usize,
    /// Keep the first this many fused detections (100; 0 keeps all).
    #[serde(default = "default_max_per_img")]
    pub max_per_img: usize,
    /// Clamp decoded boxes to the resized image, as the official coder does
    /// (mmdet's `clip_border`, default `true`). A model trained on amodal
    /// boxes that run past the image border (objects cut by the frame) can
    /// predict those extents; with `false` its boxes keep them.
    #[serde(default = "default_clip_border")]
    pub clip_border: bool,
    #[serde(default)]
    pub fusion: FusionConfig,
}

impl Default for TestConfig {
    fn default() -> Self {
        Self {
            input_size: default_input_size(),
            size_divisor: default_size_divisor(),
            mean: default_mean(),
            std: default_std(),
            score_thr: default_score_thr(),
            nms_pre: default_nms_pre(),
            max_per_img: default_max_per_img(),
            clip_border: default_clip_border(),
            fusion: FusionConfig::default(),
        }
    }
}

impl BackboneConfig {
    /// Blocks per stage for a supported depth.
    pub fn stage_blocks(&self) -> crate::Result<[usize; 4]> {
        match self.depth {
            18 => Ok([2, 2, 2, 2]),
            34 | 50 => Ok([3, 4, 6, 3]),
            101 => Ok([3, 4, 23, 3]),
            152 => Ok([3, 8, 36, 3]),
            d => Err(crate::Error::InvalidConfig(format!(
                "unsupported ResNet depth {d} (expected 18, 34, 50, 101 or 152)"
            ))),
        }
    }

    /// Whether stages use bottleneck blocks (depth ≥ 50).
    pub fn bottleneck(&self) -> bool {
        self.depth >= 50
    }

    /// Output channels of stages 1..4 (C2..C5).
    pub fn out_channels(&self) -> [usize; 4] {
        let e = if self.bottleneck() { 4 } else { 1 };
        let b = self.base_channels;
        [b * e, b * 2 * e, b * 4 * e, b * 8 * e]
    }
}

impl Config {
    /// The official R50 architecture for `classes`, with official test settings.
    pub fn r50(classes: Vec<String>) -> Self {
        Self::with_widths(50, 64, 256, classes)
    }

    /// The `small` training preset: ResNet-18 at base width 32, FPN 64, a
    /// head of width 64 with 2 stacked conv + GN(16) + ReLU per tower
    /// (≈3.2 M parameters), trained from scratch with batch-statistics BN.
    ///
    /// ```
    /// let cfg = candle_radet::Config::small(vec!["a".into(); 3]);
    /// assert_eq!(cfg.neck.in_channels, vec![64, 128, 256]);
    /// assert_eq!((cfg.head.stacked_convs, cfg.head.gn_groups), (2, 16));
    /// ```
    pub fn small(classes: Vec<String>) -> Self {
        let mut c = Self::with_widths(18, 32, 64, classes);
        c.head.stacked_convs = 2;
        c.head.gn_groups = 16;
        c
    }

    /// A ResNet-FPN-RADet architecture: ResNet `depth` with `base_channels`,
    /// FPN and head of width `width`.
    pub fn with_widths(
        depth: usize,
        base_channels: usize,
        width: usize,
        classes: Vec<String>,
    ) -> Self {
        let backbone = BackboneConfig {
            depth,
            base_channels,
        };
        let c = backbone.out_channels();
        Self {
            neck: FpnConfig {
                in_channels: vec![c[1], c[2], c[3]],
                out_channels: width,
                num_outs: default_num_outs(),
            },
            head: HeadConfig {
                num_classes: classes.len(),
                in_channels: width,
                feat_channels: width,
                stacked_convs: default_stacked_convs(),
                gn_groups: default_gn_groups(),
                strides: default_strides(),
                octave_base_scale: default_octave_base_scale(),
                normalizer: default_normalizer(),
            },
            backbone,
            test: TestConfig::default(),
            classes,
            category_ids: None,
            dataset: None,
        }
    }

    /// Checks internal consistency (class count, widths, levels).
    pub fn validate(&self) -> crate::Result<()> {
        let err = |m: String| Err(crate::Error::InvalidConfig(m));
        self.backbone.stage_blocks()?;
        if self.classes.len() != self.head.num_classes {
            return err(format!(
                "{} class names for a head with {} classes",
                self.classes.len(),
                self.head.num_classes
            ));
        }
        if let Some(ids) = &self.category_ids {
            if ids.len() != self.classes.len() {
                return err(format!(
                    "{} category ids for {} classes",
                    ids.len(),
                    self.classes.len()
                ));
            }
        }
        if self.head.strides.len() != self.neck.num_outs {
            return err(format!(
                "{} head strides for {} FPN outputs",
                self.head.strides.len(),
                self.neck.num_outs
            ));
        }
        if self.head.gn_groups == 0 || !self.head.feat_channels.is_multiple_of(self.head.gn_groups)
        {
            return err(format!(
                "head width {} is not divisible into {} GroupNorm groups",
                self.head.feat_channels, self.head.gn_groups
            ));
        }
        Ok(())
    }

    /// Serialises to the JSON stored in the safetensors metadata.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("Config serialises")
    }

    /// Parses the JSON stored in the safetensors metadata.
    pub fn from_json(s: &str) -> crate::Result<Self> {
        serde_json::from_str(s)
            .map_err(|e| crate::Error::InvalidConfig(format!("config JSON: {e}")))
    }
}

fn default_base_channels() -> usize {
    64
}
fn default_num_outs() -> usize {
    5
}
fn default_stacked_convs() -> usize {
    4
}
fn default_gn_groups() -> usize {
    32
}
fn default_strides() -> Vec<usize> {
    vec![8, 16, 32, 64, 128]
}
fn default_octave_base_scale() -> f32 {
    8.0
}
fn default_normalizer() -> f32 {
    1.0 / 8.0
}
fn default_iou_threshold() -> f32 {
    0.65
}
fn default_sigma() -> f32 {
    0.025
}
fn default_input_size() -> (u32, u32) {
    (640, 480)
}
fn default_size_divisor() -> usize {
    32
}
fn default_mean() -> [f32; 3] {
    [123.675, 116.28, 103.53]
}
fn default_std() -> [f32; 3] {
    [58.395, 57.12, 57.375]
}
fn default_score_thr() -> f32 {
    0.05
}
fn default_nms_pre() -> usize {
    1000
}
fn default_clip_border() -> bool {
    true
}

fn default_max_per_img() -> usize {
    100
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn r50_widths_and_roundtrip() {
        let cfg = Config::r50((0..21).map(|i| format!("c{i}")).collect());
        assert_eq!(cfg.neck.in_channels, vec![512, 1024, 2048]);
        cfg.validate().unwrap();
        let back = Config::from_json(&cfg.to_json()).unwrap();
        assert_eq!(back, cfg);
    }

    #[test]
    fn tiny_and_basic_block_widths() {
        let cfg = Config::with_widths(50, 16, 64, vec!["a".into(); 3]);
        assert_eq!(cfg.neck.in_channels, vec![128, 256, 512]);
        let cfg = Config::with_widths(18, 64, 256, vec!["a".into()]);
        assert_eq!(cfg.neck.in_channels, vec![128, 256, 512]);
        assert!(Config::with_widths(42, 64, 256, vec![]).validate().is_err());
    }
}
