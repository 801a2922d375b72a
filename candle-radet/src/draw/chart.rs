//! Line charts (training curves, validation AP of several runs) drawn with
//! the built-in font: no plotting library, no font files.
//!
//! ```
//! use candle_radet::draw::chart::{line_chart, Chart, Line};
//! let chart = Chart {
//!     title: "val AP".into(),
//!     x_label: "iteration".into(),
//!     y_max: 1.0,
//!     lines: vec![Line { label: "mask".into(), color: [200, 30, 30], points: vec![(0.0, 0.1), (100.0, 0.3)] }],
//! };
//! let img = line_chart(&chart, 400, 200);
//! assert_eq!((img.width(), img.height()), (400, 200));
//! ```

use image::RgbImage;

use super::{draw_text, text_size};

/// One series: `(x, y)` points joined in order.
#[derive(Debug, Clone)]
pub struct Line {
    pub label: String,
    pub color: [u8; 3],
    pub points: Vec<(f64, f64)>,
}

/// What [`line_chart`] draws: the y axis runs from 0 to `y_max`, the x
/// axis over the points' range.
#[derive(Debug, Clone)]
pub struct Chart {
    /// Printed at the top right (e.g. the axes' units).
    pub title: String,
    /// Printed under the x axis, with the range.
    pub x_label: String,
    pub y_max: f64,
    pub lines: Vec<Line>,
}

const GRID: [u8; 3] = [225, 225, 225];
const GREY: [u8; 3] = [110, 110, 110];

/// The chart as a `w × h` picture: white ground, four horizontal grid
/// lines with their values, the legend across the top.
pub fn line_chart(chart: &Chart, w: u32, h: u32) -> RgbImage {
    let mut img = RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let (left, right, top, bottom) = (44.0, 20.0, 22.0, 24.0);
    let (pw, ph) = (w as f64 - left - right, h as f64 - top - bottom);
    let pts = chart.lines.iter().flat_map(|l| l.points.iter());
    let (x0, x1) = pts.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
        (a.min(p.0), b.max(p.0))
    });
    let (x0, span) = if x0.is_finite() {
        (x0, (x1 - x0).max(1e-9))
    } else {
        (0.0, 1.0)
    };
    let y_max = if chart.y_max > 0.0 { chart.y_max } else { 1.0 };
    let to_px = |x: f64, y: f64| {
        (
            left + pw * (x - x0) / span,
            top + ph * (1.0 - (y / y_max).clamp(0.0, 1.0)),
        )
    };
    // Grid lines with their values.
    for k in 0..=4 {
        let v = y_max * k as f64 / 4.0;
        let (_, y) = to_px(x0, v);
        segment(&mut img, (left, y), (left + pw, y), GRID);
        let t = format!("{v:.2}");
        let tw = text_size(&t, 1).0 as i32;
        draw_text(&mut img, left as i32 - 4 - tw, y as i32 - 3, &t, GREY, 1);
    }
    for l in &chart.lines {
        for p in l.points.windows(2) {
            let (a, b) = (to_px(p[0].0, p[0].1), to_px(p[1].0, p[1].1));
            // Two pixels thick.
            segment(&mut img, a, b, l.color);
            segment(&mut img, (a.0, a.1 + 1.0), (b.0, b.1 + 1.0), l.color);
        }
        if let [p] = l.points.as_slice() {
            let (x, y) = to_px(p.0, p.1);
            super::fill_rect(
                &mut img,
                x as i64 - 1,
                y as i64 - 1,
                x as i64 + 2,
                y as i64 + 2,
                l.color,
            );
        }
    }
    // Legend, title, x range.
    let mut x = left as i32;
    for l in &chart.lines {
        draw_text(&mut img, x, 6, &l.label, l.color, 1);
        x += text_size(&l.label, 1).0 as i32 + 14;
    }
    let tw = text_size(&chart.title, 1).0 as i32;
    draw_text(
        &mut img,
        w as i32 - right as i32 - tw,
        6,
        &chart.title,
        GREY,
        1,
    );
    if x0.is_finite() && chart.lines.iter().any(|l| !l.points.is_empty()) {
        let yb = h as i32 - 14;
        draw_text(
            &mut img,
            left as i32,
            yb,
            &format!("{} {x0}", chart.x_label),
            GREY,
            1,
        );
        let r = format!("{} {}", chart.x_label, x0 + span);
        let rw = text_size(&r, 1).0 as i32;
        draw_text(&mut img, w as i32 - right as i32 - rw, yb, &r, GREY, 1);
    }
    img
}

/// A one-pixel line from `a` to `b` (clipped).
fn segment(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), color: [u8; 3]) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 1 << 16);
    for t in 0..=steps {
        let u = t as f64 / steps as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * u, a.1 + (b.1 - a.1) * u);
        super::put(img, x.round() as i64, y.round() as i64, color);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_land_where_their_values_say() {
        let chart = Chart {
            title: String::new(),
            x_label: String::new(),
            y_max: 1.0,
            lines: vec![Line {
                label: String::new(),
                color: [255, 0, 0],
                points: vec![(0.0, 0.5), (10.0, 0.5)],
            }],
        };
        let img = line_chart(&chart, 200, 146);
        // Plot area: y from 22 to 122, so 0.5 is row 72; x from 44 to 180.
        assert_eq!(img.get_pixel(100, 72).0, [255, 0, 0]);
        assert_ne!(img.get_pixel(100, 40).0, [255, 0, 0]);
    }

    #[test]
    fn empty_and_degenerate_charts_draw() {
        let mut chart = Chart {
            title: "t".into(),
            x_label: "x".into(),
            y_max: 0.0,
            lines: vec![],
        };
        line_chart(&chart, 50, 40);
        chart.lines.push(Line {
            label: "one".into(),
            color: [0, 0, 255],
            points: vec![(3.0, f64::NAN)],
        });
        line_chart(&chart, 50, 40);
    }
}
