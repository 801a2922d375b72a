//! BOP detection results (SPEC §7) and the category-id mapping.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::eval::CocoDetection;
use crate::{Error, Result};

/// One detection in the BOP results format. `image_id` is the BOP image id
/// within `scene_id`; `time` is the wall time (s) spent on the whole image,
/// the same for all its detections (−1 if unknown).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BopResult {
    pub scene_id: u32,
    pub image_id: u32,
    pub category_id: u32,
    pub score: f64,
    /// `[x, y, w, h]` in original pixels.
    pub bbox: [f64; 4],
    #[serde(default = "unknown_time")]
    pub time: f64,
}

fn unknown_time() -> f64 {
    -1.0
}

/// A BOP result from a detector box `[x1, y1, x2, y2]` with head-channel
/// `label`, mapped through `category_ids` (one BOP object id per class).
///
/// ```
/// use candle_radet::bop::result_from_xyxy;
/// let r = result_from_xyxy(48, 7, 1, [10.0, 20.0, 110.0, 70.0], 0.9, &[1, 5, 6], 0.25).unwrap();
/// assert_eq!((r.category_id, r.bbox), (5, [10.0, 20.0, 100.0, 50.0]));
/// assert!(result_from_xyxy(48, 7, 3, [0.0; 4], 0.9, &[1, 5, 6], 0.25).is_err());
/// ```
pub fn result_from_xyxy(
    scene_id: u32,
    image_id: u32,
    label: usize,
    bbox: [f32; 4],
    score: f32,
    category_ids: &[u32],
    time: f64,
) -> Result<BopResult> {
    let category_id = *category_ids.get(label).ok_or_else(|| {
        Error::EvalInput(format!(
            "scene {scene_id} image {image_id}: detection label {label} but only {} category ids",
            category_ids.len()
        ))
    })?;
    let [x1, y1, x2, y2] = bbox.map(f64::from);
    Ok(BopResult {
        scene_id,
        image_id,
        category_id,
        score: f64::from(score),
        bbox: [x1, y1, x2 - x1, y2 - y1],
        time,
    })
}

/// BOP object ids of a model's classes: the checkpoint's own ids, else the
/// dataset preset's (checked against the class count), else `1..=n` — the
/// official `bop_to_coco` numbering (category id = class index + 1).
pub fn category_ids(
    own: Option<&[u32]>,
    dataset: Option<&str>,
    num_classes: usize,
) -> Result<Vec<u32>> {
    if let Some(ids) = own {
        if ids.len() != num_classes {
            return Err(Error::InvalidConfig(format!(
                "{} category ids for {num_classes} classes",
                ids.len()
            )));
        }
        return Ok(ids.to_vec());
    }
    if let Some(name) = dataset {
        let p = crate::presets::preset(name).ok_or_else(|| {
            Error::InvalidArgument(format!(
                "unknown dataset `{name}` (expected one of {:?})",
                crate::presets::DATASETS
            ))
        })?;
        if p.category_ids.len() != num_classes {
            return Err(Error::InvalidConfig(format!(
                "dataset {name} has {} classes but the model has {num_classes}",
                p.category_ids.len()
            )));
        }
        return Ok(p.category_ids);
    }
    Ok((1..=num_classes as u32).collect())
}

/// Writes results as a JSON list, atomically (temporary file, then rename).
pub fn write_results(path: impl AsRef<Path>, results: &[BopResult]) -> Result<()> {
    let path = path.as_ref();
    let json = serde_json::to_vec(results).map_err(|source| Error::EvalJson {
        path: path.to_path_buf(),
        source,
    })?;
    crate::fsutil::write_bytes_atomic(path, &json)
}

/// Reads a BOP results file.
pub fn read_results(path: impl AsRef<Path>) -> Result<Vec<BopResult>> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|source| Error::EvalJson {
        path: path.to_path_buf(),
        source,
    })
}

/// BOP results as COCO detections that keep their `scene_id`
/// (resolve them with [`crate::eval::CocoGt::resolve_detections`]).
pub fn to_coco_detections(results: &[BopResult]) -> Vec<CocoDetection> {
    results
        .iter()
        .map(|r| CocoDetection {
            image_id: i64::from(r.image_id),
            category_id: i64::from(r.category_id),
            bbox: r.bbox,
            score: r.score,
            scene_id: Some(r.scene_id),
        })
        .collect()
}
