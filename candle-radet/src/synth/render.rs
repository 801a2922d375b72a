//! A picture of one generated image for people to check: the RGB with the
//! amodal boxes (`bbox_obj`) and class names, beside the visible masks in
//! one colour per instance (hidden parts of each silhouette dimmed) with the
//! visible boxes (`bbox_visib`).

use image::RgbImage;

use super::compose::Scene;
use super::objects::ObjectSet;
use crate::draw;

fn xyxy(b: [i64; 4]) -> [f32; 4] {
    [
        b[0] as f32,
        b[1] as f32,
        (b[0] + b[2]) as f32,
        (b[1] + b[3]) as f32,
    ]
}

/// Side-by-side picture (twice the image width).
pub fn render(scene: &Scene, objects: &ObjectSet) -> RgbImage {
    let (w, h) = (scene.rgb.width(), scene.rgb.height());
    let mut out = RgbImage::from_pixel(2 * w, h, image::Rgb([32, 32, 32]));
    image::imageops::replace(&mut out, &scene.rgb, 0, 0);
    // Bottom-up so that the top instance's colour wins where silhouettes overlap.
    for i in (0..scene.instances.len()).rev() {
        let col = draw::palette(i);
        let dim = col.map(|c| (c as u32 * 2 / 7) as u8);
        for (x, y, p) in scene.masks[i].enumerate_pixels() {
            if p[0] > 0 {
                let v = scene.masks_visib[i].get_pixel(x, y)[0] > 0;
                if v || out.get_pixel(w + x, y).0 == [32, 32, 32] {
                    out.put_pixel(w + x, y, image::Rgb(if v { col } else { dim }));
                }
            }
        }
    }
    for (i, inst) in scene.instances.iter().enumerate() {
        let col = draw::palette(i);
        let b = xyxy(inst.bbox_obj);
        draw::draw_box(&mut out, b, col, 2);
        let name = &objects.templates[inst.class].name;
        draw::draw_label(&mut out, b, &format!("{name} {:.2}", inst.visib_fract), col);
        if inst.bbox_visib[2] >= 0 {
            let v = xyxy(inst.bbox_visib);
            draw::draw_box(
                &mut out,
                [v[0] + w as f32, v[1], v[2] + w as f32, v[3]],
                [255, 255, 255],
                1,
            );
        }
    }
    out
}
