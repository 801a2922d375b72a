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
