//! BOP datasets in and out.
//!
//! - [`BopDataset`]: a lazy reader of the standard layout
//!   (`<split>/<scene:06>/{rgb|gray}/<im:06>.{png,jpg,tif}`, `scene_gt.json`,
//!   `scene_gt_info.json`, `scene_camera.json`, `mask_visib/<im>_<inst>.png`)
//!   and of `test_targets_bop19.json`. Opening lists the scenes only; a
//!   scene's JSON is read by [`BopDataset::load_scene`], an image by
//!   [`BopDataset::load_image`].
//! - Ground truth for evaluation ([`BopDataset::coco_gt`]) as the BOP toolkit
//!   builds it (`scripts/calc_gt_coco.py`): amodal box by default, the
//!   visible box with [`GtBox::Visible`]; area = visible pixel count;
//!   instances with no visible pixel dropped; instances with
//!   `visib_fract < min_visib_fract` (0.1) flagged `ignore`.
//! - Detection results ([`BopResult`]): the JSON list
//!   `{scene_id, image_id, category_id, score, bbox: [x, y, w, h], time}`.
//!
//! COCO annotation files such as the official `tools/bop_to_coco.py` output
//! load with [`CocoGt::from_file`](crate::eval::CocoGt::from_file); [`annotate_scene_ids`] recovers scene and
//! image ids from their file names so BOP results can be scored against them.

mod results;
mod scene;
pub mod shard;

pub use results::{
    category_ids, read_results, result_from_xyxy, to_coco_detections, write_results, BopResult,
};
pub use scene::{
    annotate_scene_ids, mark_low_visibility, parse_image_path, read_targets, target_images,
    visibility_bin, BopDataset, BopScene, Camera, GtBox, GtInstance, GtOptions, Target,
    VISIBILITY_BINS,
};

/// Runs `det` on `images` of `ds` and scores the detections against `gt`
/// (from [`BopDataset::coco_gt`]) as pycocotools would, honouring the
/// ground truth's `ignore` flags: a model's AP on a split in one call
/// (validation during training, checks of a shipped model). Category ids
/// come from the model's metadata.
///
/// ```no_run
/// use candle_radet::bop::{score_detector, BopDataset, GtOptions};
/// let det = candle_radet::detector::Detector::load("weights/default.safetensors", &candle_core::Device::Cpu)?;
/// let ds = BopDataset::open("data/synth", "test")?;
/// let images = ds.all_images()?;
/// let cfg = det.config();
/// let categories = cfg.category_ids.clone().unwrap_or_default().into_iter().zip(cfg.classes.clone()).collect();
/// let gt = ds.coco_gt(&images, &GtOptions { categories, ..GtOptions::default() })?;
/// println!("AP {:.3}", score_detector(&det, &ds, &images, &gt)?.stats.ap);
/// # Ok::<(), candle_radet::Error>(())
/// ```
pub fn score_detector(
    det: &crate::detector::Detector,
    ds: &BopDataset,
    images: &[(u32, u32)],
    gt: &crate::eval::CocoGt,
) -> crate::Result<crate::eval::Evaluation> {
    let ids = det.config().category_ids.clone().ok_or_else(|| {
        crate::Error::EvalInput("the model's metadata has no category ids".into())
    })?;
    let mut results = Vec::new();
    for &(scene, im) in images {
        let img = crate::preprocess::load_image(ds.image_path(scene, im)?)?;
        for d in det.detect(&img)? {
            results.push(result_from_xyxy(
                scene, im, d.label, d.bbox, d.score, &ids, 0.0,
            )?);
        }
    }
    let mut dets = to_coco_detections(&results);
    gt.resolve_detections(&mut dets)?;
    let params = crate::eval::EvalParams {
        honor_ignore: true,
        ..crate::eval::EvalParams::default()
    };
    crate::eval::evaluate(gt, &dets, &params)
}
