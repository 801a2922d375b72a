//! Drawing on `image::RgbImage`: boxes, labels with a built-in 5x7 bitmap
//! font (no font files), a palette; heat maps in [`heatmap`].
//!
//! Everything clips to the image, so boxes partly (or wholly) outside it
//! are fine.
//!
//! ```
//! use candle_radet::draw::{draw_box, draw_label, palette};
//! let mut img = image::RgbImage::new(64, 48);
//! draw_box(&mut img, [8.0, 12.0, 40.0, 40.0], palette(0), 2);
//! draw_label(&mut img, [8.0, 12.0, 40.0, 40.0], "ape 0.93", palette(0));
//! assert_eq!(img.get_pixel(8, 30).0, palette(0));
//! ```

pub mod chart;
pub mod heatmap;

use std::path::Path;

use image::RgbImage;

/// Writes `img` to `path` as a PNG, atomically ([`crate::fsutil::write_atomic`]:
/// a reader never sees half a picture, and an error leaves `path` as it was).
pub fn save_png(img: &RgbImage, path: &Path) -> crate::Result<()> {
    crate::fsutil::write_atomic(path, |f| {
        img.write_to(f, image::ImageFormat::Png)
            .map_err(std::io::Error::other)
    })
}

/// Glyph advance and line height of the font at scale 1, in pixels.
pub const GLYPH_W: u32 = 6;
pub const GLYPH_H: u32 = 8;

/// 5x7 glyphs for ASCII 0x20..=0x7E, one byte per row, bit 4 = leftmost.
const FONT: [[u8; 7]; 95] = [
    [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00], // ' '
    [0x04, 0x04, 0x04, 0x04, 0x00, 0x00, 0x04], // !
    [0x0A, 0x0A, 0x0A, 0x00, 0x00, 0x00, 0x00], // "
    [0x0A, 0x0A, 0x1F, 0x0A, 0x1F, 0x0A, 0x0A], // #
    [0x04, 0x0F, 0x14, 0x0E, 0x05, 0x1E, 0x04], // $
    [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03], // %
    [0x0C, 0x12, 0x14, 0x08, 0x15, 0x12, 0x0D], // &
    [0x0C, 0x04, 0x08, 0x00, 0x00, 0x00, 0x00], // '
    [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02], // (
    [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08], // )
    [0x00, 0x04, 0x15, 0x0E, 0x15, 0x04, 0x00], // *
    [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00], // +
    [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08], // ,
    [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00], // -
    [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C], // .
    [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00], // /
    [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E], // 0
    [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E], // 1
    [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F], // 2
    [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E], // 3
    [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02], // 4
    [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E], // 5
    [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E], // 6
    [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08], // 7
    [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E], // 8
    [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C], // 9
    [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00], // :
    [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x04, 0x08], // ;
    [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02], // <
    [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00], // =
    [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08], // >
    [0x0E, 0x11, 0x01, 0x02, 0x04, 0x00, 0x04], // ?
    [0x0E, 0x11, 0x01, 0x0D, 0x15, 0x15, 0x0E], // @
    [0x0E, 0x11, 0x11, 0x11, 0x1F, 0x11, 0x11], // A
    [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E], // B
    [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E], // C
    [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C], // D
    [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F], // E
    [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10], // F
    [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F], // G
    [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11], // H
    [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E], // I
    [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C], // J
    [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11], // K
    [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F], // L
    [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11], // M
    [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11], // N
    [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E], // O
    [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10], // P
    [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D], // Q
    [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11], // R
    [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E], // S
    [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04], // T
    [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E], // U
    [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04], // V
    [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A], // W
    [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11], // X
    [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04], // Y
    [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F], // Z
    [0x0E, 0x08, 0x08, 0x08, 0x08, 0x08, 0x0E], // [
    [0x00, 0x10, 0x08, 0x04, 0x02, 0x01, 0x00], // backslash
    [0x0E, 0x02, 0x02, 0x02, 0x02, 0x02, 0x0E], // ]
    [0x04, 0x0A, 0x11, 0x00, 0x00, 0x00, 0x00], // ^
    [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F], // _
    [0x08, 0x04, 0x02, 0x00, 0x00, 0x00, 0x00], // `
    [0x00, 0x00, 0x0E, 0x01, 0x0F, 0x11, 0x0F], // a
    [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x1E], // b
    [0x00, 0x00, 0x0E, 0x10, 0x10, 0x11, 0x0E], // c
    [0x01, 0x01, 0x0D, 0x13, 0x11, 0x11, 0x0F], // d
    [0x00, 0x00, 0x0E, 0x11, 0x1F, 0x10, 0x0E], // e
    [0x06, 0x09, 0x08, 0x1C, 0x08, 0x08, 0x08], // f
    [0x00, 0x0F, 0x11, 0x11, 0x0F, 0x01, 0x0E], // g
    [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x11], // h
    [0x04, 0x00, 0x0C, 0x04, 0x04, 0x04, 0x0E], // i
    [0x02, 0x00, 0x06, 0x02, 0x02, 0x12, 0x0C], // j
    [0x10, 0x10, 0x12, 0x14, 0x18, 0x14, 0x12], // k
    [0x0C, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E], // l
    [0x00, 0x00, 0x1A, 0x15, 0x15, 0x11, 0x11], // m
    [0x00, 0x00, 0x16, 0x19, 0x11, 0x11, 0x11], // n
    [0x00, 0x00, 0x0E, 0x11, 0x11, 0x11, 0x0E], // o
    [0x00, 0x00, 0x1E, 0x11, 0x1E, 0x10, 0x10], // p
    [0x00, 0x00, 0x0D, 0x13, 0x0F, 0x01, 0x01], // q
    [0x00, 0x00, 0x16, 0x19, 0x10, 0x10, 0x10], // r
    [0x00, 0x00, 0x0E, 0x10, 0x0E, 0x01, 0x1E], // s
    [0x08, 0x08, 0x1C, 0x08, 0x08, 0x09, 0x06], // t
    [0x00, 0x00, 0x11, 0x11, 0x11, 0x13, 0x0D], // u
    [0x00, 0x00, 0x11, 0x11, 0x11, 0x0A, 0x04], // v
    [0x00, 0x00, 0x11, 0x11, 0x15, 0x15, 0x0A], // w
    [0x00, 0x00, 0x11, 0x0A, 0x04, 0x0A, 0x11], // x
    [0x00, 0x00, 0x11, 0x11, 0x0F, 0x01, 0x0E], // y
    [0x00, 0x00, 0x1F, 0x02, 0x04, 0x08, 0x1F], // z
    [0x02, 0x04, 0x04, 0x08, 0x04, 0x04, 0x02], // {
    [0x04, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04], // |
    [0x08, 0x04, 0x04, 0x02, 0x04, 0x04, 0x08], // }
    [0x00, 0x00, 0x08, 0x15, 0x02, 0x00, 0x00], // ~
];

/// Glyph rows of `c`; characters outside printable ASCII draw as `?`.
fn glyph(c: char) -> &'static [u8; 7] {
    let i = c as u32;
    if (0x20..=0x7E).contains(&i) {
        &FONT[(i - 0x20) as usize]
    } else {
        &FONT[('?' as u32 - 0x20) as usize]
    }
}

/// Twenty well-separated colours (tab20-like order), then golden-ratio hues.
const BASE: [[u8; 3]; 20] = [
    [230, 25, 75],
    [60, 180, 75],
    [0, 130, 200],
    [245, 130, 48],
    [145, 30, 180],
    [70, 240, 240],
    [240, 50, 230],
    [210, 245, 60],
    [250, 190, 212],
    [0, 128, 128],
    [220, 190, 255],
    [170, 110, 40],
    [255, 250, 200],
    [128, 0, 0],
    [170, 255, 195],
    [128, 128, 0],
    [255, 215, 180],
    [0, 0, 128],
    [255, 225, 25],
    [128, 128, 128],
];

/// A distinct, stable colour for class or cluster `i`.
///
/// ```
/// use candle_radet::draw::palette;
/// assert_ne!(palette(0), palette(1));
/// assert_eq!(palette(7), palette(7));
/// ```
pub fn palette(i: usize) -> [u8; 3] {
    if i < BASE.len() {
        return BASE[i];
    }
    // HSV with golden-ratio hue steps, full saturation, high value.
    let h = (i as f64 * 0.618_033_988_75).fract() * 6.0;
    let (s, v) = (0.75, 0.95);
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r, g, b].map(|u| ((u + m) * 255.0).round() as u8)
}

/// Sets pixel `(x, y)` if it lies inside the image.
fn put(img: &mut RgbImage, x: i64, y: i64, color: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u64) < img.width() as u64 && (y as u64) < img.height() as u64 {
        img.put_pixel(x as u32, y as u32, image::Rgb(color));
    }
}

/// Fills the rectangle `[x0, x1) x [y0, y1)` (clipped).
pub fn fill_rect(img: &mut RgbImage, x0: i64, y0: i64, x1: i64, y1: i64, color: [u8; 3]) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    for y in y0.max(0)..y1.min(h) {
        for x in x0.max(0)..x1.min(w) {
            img.put_pixel(x as u32, y as u32, image::Rgb(color));
        }
    }
}

/// Float coordinate → pixel index, saturating (NaN → 0).
fn px(v: f32) -> i64 {
    let v = v.round();
    if v.is_nan() {
        0
    } else {
        v.clamp(-1e9, 1e9) as i64
    }
}

/// Outline of `bbox = [x1, y1, x2, y2]` (pixels), `thickness` pixels wide,
/// growing inwards from the box edge so thick boxes stay on the object.
pub fn draw_box(img: &mut RgbImage, bbox: [f32; 4], color: [u8; 3], thickness: u32) {
    let (x1, y1) = (px(bbox[0].min(bbox[2])), px(bbox[1].min(bbox[3])));
    let (x2, y2) = (px(bbox[0].max(bbox[2])), px(bbox[1].max(bbox[3])));
    let t = thickness.max(1) as i64;
    // Clamp the drawn span so absurd boxes cost at most the image size.
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (cx1, cx2) = (x1.max(-t), x2.min(w + t));
    let (cy1, cy2) = (y1.max(-t), y2.min(h + t));
    for k in 0..t {
        for x in cx1..=cx2 {
            put(img, x, y1 + k, color);
            put(img, x, y2 - k, color);
        }
        for y in cy1..=cy2 {
            put(img, x1 + k, y, color);
            put(img, x2 - k, y, color);
        }
    }
}

/// Size in pixels of `text` drawn at `scale` (one line).
pub fn text_size(text: &str, scale: u32) -> (u32, u32) {
    let s = scale.max(1);
    let n = text.chars().count() as u32;
    (n * GLYPH_W * s, GLYPH_H * s)
}

/// Draws `text` with its top-left corner at `(x, y)`, each font pixel a
/// `scale x scale` square. Characters outside printable ASCII show as `?`;
/// `\n` starts a new line.
pub fn draw_text(img: &mut RgbImage, x: i32, y: i32, text: &str, color: [u8; 3], scale: u32) {
    let s = scale.max(1) as i64;
    let (mut cx, mut cy) = (x as i64, y as i64);
    for ch in text.chars() {
        if ch == '\n' {
            cx = x as i64;
            cy += GLYPH_H as i64 * s;
            continue;
        }
        if cx >= img.width() as i64 {
            continue;
        }
        for (r, bits) in glyph(ch).iter().enumerate() {
            for c in 0..5 {
                if bits & (0x10 >> c) != 0 {
                    let (px0, py0) = (cx + c as i64 * s, cy + r as i64 * s);
                    fill_rect(img, px0, py0, px0 + s, py0 + s, color);
                }
            }
        }
        cx += GLYPH_W as i64 * s;
    }
}

/// Black or white, whichever reads better on `bg`.
pub fn contrast(bg: [u8; 3]) -> [u8; 3] {
    let l = 0.299 * bg[0] as f32 + 0.587 * bg[1] as f32 + 0.114 * bg[2] as f32;
    if l > 140.0 {
        [0, 0, 0]
    } else {
        [255, 255, 255]
    }
}

/// A filled tag with `text` just above the box's top-left corner (inside
/// the box when there is no room above), text in black or white for contrast.
/// The font scale grows with the image (1 below 800 px, 2 up to 1600, …).
pub fn draw_label(img: &mut RgbImage, bbox: [f32; 4], text: &str, color: [u8; 3]) {
    let scale = (img.width().max(img.height()) / 800 + 1).min(4);
    let (tw, th) = text_size(text, scale);
    let pad = scale as i64;
    let x = px(bbox[0].min(bbox[2])).clamp(0, (img.width() as i64 - 1).max(0));
    let top = px(bbox[1].min(bbox[3]));
    let tag_h = th as i64 + 2 * pad;
    let y = if top - tag_h >= 0 {
        top - tag_h
    } else {
        top.max(0)
    };
    fill_rect(img, x, y, x + tw as i64 + 2 * pad, y + tag_h, color);
    draw_text(
        img,
        (x + pad) as i32,
        (y + pad + scale as i64 / 2) as i32,
        text,
        contrast(color),
        scale,
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_outline_and_clipping() {
        let mut img = RgbImage::new(20, 20);
        draw_box(&mut img, [2.0, 3.0, 10.0, 12.0], [255, 0, 0], 1);
        assert_eq!(img.get_pixel(2, 3).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(10, 12).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(6, 3).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(6, 7).0, [0, 0, 0]);
        // Thick boxes grow inwards.
        draw_box(&mut img, [2.0, 3.0, 10.0, 12.0], [0, 255, 0], 3);
        assert_eq!(img.get_pixel(4, 7).0, [0, 255, 0]);
        assert_eq!(img.get_pixel(5, 7).0, [0, 0, 0]);
        // Outside, huge, inverted or NaN boxes do not panic.
        draw_box(&mut img, [-50.0, -50.0, 100.0, 100.0], [1, 2, 3], 2);
        draw_box(&mut img, [1e30, 0.0, -1e30, 5.0], [1, 2, 3], 1);
        draw_box(&mut img, [f32::NAN; 4], [1, 2, 3], 1);
        let mut empty = RgbImage::new(0, 0);
        draw_box(&mut empty, [0.0, 0.0, 5.0, 5.0], [1, 2, 3], 1);
        draw_label(&mut empty, [0.0, 0.0, 5.0, 5.0], "x", [1, 2, 3]);
    }

    #[test]
    fn text_renders_glyph_bits() {
        let mut img = RgbImage::new(12, 8);
        draw_text(&mut img, 0, 0, "T", [9, 9, 9], 1);
        // 'T' top row is 5 pixels, then the stem in column 2.
        for x in 0..5 {
            assert_eq!(img.get_pixel(x, 0).0, [9, 9, 9]);
        }
        assert_eq!(img.get_pixel(2, 6).0, [9, 9, 9]);
        assert_eq!(img.get_pixel(0, 6).0, [0, 0, 0]);
        assert_eq!(text_size("ab", 2), (24, 16));
        draw_text(&mut img, -3, -3, "é\n~", [1, 1, 1], 3);
    }

    #[test]
    fn label_sits_above_or_inside() {
        let mut img = RgbImage::new(100, 100);
        draw_label(&mut img, [10.0, 50.0, 60.0, 90.0], "a", [255, 255, 255]);
        assert_eq!(img.get_pixel(10, 40).0, [255, 255, 255]);
        let mut img = RgbImage::new(100, 100);
        draw_label(&mut img, [10.0, 0.0, 60.0, 90.0], "a", [0, 0, 255]);
        assert_eq!(img.get_pixel(10, 1).0, [0, 0, 255]);
    }

    #[test]
    fn palette_is_distinct() {
        let colors: Vec<[u8; 3]> = (0..60).map(palette).collect();
        for i in 0..colors.len() {
            for j in i + 1..colors.len() {
                assert_ne!(colors[i], colors[j], "{i} and {j}");
            }
        }
    }
}
