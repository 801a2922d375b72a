//! Boxes as `[x1, y1, x2, y2]` in pixels (f32): grid points and anchors,
//! the TBLR box coder, IoU. Plain slices, no tensors.

pub mod anchors;
pub mod coder;
pub mod iou;

pub use anchors::{anchors, grid_points};
pub use coder::{clip_box, tblr_decode};
pub use iou::{area, iou};
