//! Plane geometry of an instance: homographies, the warp of a template, and
//! the colour jitter applied while sampling.

use super::objects::Pyramid;

/// A 3x3 homography, row-major, mapping `[x, y, 1]` to `[u, v, w]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Homography(pub [f64; 9]);

impl Homography {
    /// Maps a point.
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let m = &self.0;
        let w = m[6] * x + m[7] * y + m[8];
        (
            (m[0] * x + m[1] * y + m[2]) / w,
            (m[3] * x + m[4] * y + m[5]) / w,
        )
    }

    /// The inverse (adjugate over determinant), `None` when singular.
    pub fn inverse(&self) -> Option<Self> {
        let m = &self.0;
        let c = [
            m[4] * m[8] - m[5] * m[7],
            m[2] * m[7] - m[1] * m[8],
            m[1] * m[5] - m[2] * m[4],
            m[5] * m[6] - m[3] * m[8],
            m[0] * m[8] - m[2] * m[6],
            m[2] * m[3] - m[0] * m[5],
            m[3] * m[7] - m[4] * m[6],
            m[1] * m[6] - m[0] * m[7],
            m[0] * m[4] - m[1] * m[3],
        ];
        let det = m[0] * c[0] + m[1] * c[3] + m[2] * c[6];
        if !det.is_finite() || det.abs() < 1e-12 {
            return None;
        }
        Some(Self(c.map(|v| v / det)))
    }

    /// The homography taking the four points `src` to `dst` (direct linear
    /// transform with `h33 = 1`), `None` for degenerate quads.
    ///
    /// ```
    /// use candle_radet::synth::Homography;
    /// let sq = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
    /// let big = [[10.0, 10.0], [30.0, 10.0], [30.0, 30.0], [10.0, 30.0]];
    /// let h = Homography::from_quads(&sq, &big).unwrap();
    /// let (x, y) = h.apply(0.5, 0.5);
    /// assert!((x - 20.0).abs() < 1e-9 && (y - 20.0).abs() < 1e-9);
    /// ```
    pub fn from_quads(src: &[[f64; 2]; 4], dst: &[[f64; 2]; 4]) -> Option<Self> {
        let mut a = [[0.0f64; 9]; 8];
        for i in 0..4 {
            let ([x, y], [u, v]) = (src[i], dst[i]);
            a[2 * i] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, u];
            a[2 * i + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, v];
        }
        // Gaussian elimination with partial pivoting on the 8x8 system.
        for col in 0..8 {
            let piv = (col..8).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
            if a[piv][col].abs() < 1e-12 {
                return None;
            }
            a.swap(col, piv);
            let pivot = a[col];
            for (r, row) in a.iter_mut().enumerate() {
                if r != col {
                    let f = row[col] / pivot[col];
                    if f != 0.0 {
                        for (v, p) in row[col..].iter_mut().zip(&pivot[col..]) {
                            *v -= f * p;
                        }
                    }
                }
            }
        }
        let mut h = [1.0; 9];
        for i in 0..8 {
            h[i] = a[i][8] / a[i][i];
        }
        h.iter().all(|v| v.is_finite()).then_some(Self(h))
    }
}

/// An affine colour change `c' = gain·c + bias` per channel after a
/// saturation change, applied to straight (not premultiplied) colour.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ColorJitter {
    pub gain: [f32; 3],
    pub bias: f32,
    /// 1 keeps saturation, 0 makes grey.
    pub saturation: f32,
}

impl Default for ColorJitter {
    fn default() -> Self {
        Self {
            gain: [1.0; 3],
            bias: 0.0,
            saturation: 1.0,
        }
    }
}

impl ColorJitter {
    /// Applies to a premultiplied pixel (colour in 0..255 times alpha).
    #[inline]
    pub fn apply_premul(&self, p: [f32; 4]) -> [f32; 4] {
        let a = p[3];
        let grey = 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        let s = self.saturation;
        let mut out = [0.0f32; 4];
        for c in 0..3 {
            let v = grey + s * (p[c] - grey);
            out[c] = (self.gain[c] * v + self.bias * a).clamp(0.0, 255.0 * a);
        }
        out[3] = a;
        out
    }
}

/// A warped layer: premultiplied RGBA over a box of the image plane (which
/// may stick out of the image), and its silhouette (alpha ≥ ½).
#[derive(Clone, Debug)]
pub struct Patch {
    /// Top-left pixel of the box in image coordinates (may be negative).
    pub x0: i32,
    pub y0: i32,
    pub w: usize,
    pub h: usize,
    /// `w·h` premultiplied pixels, colour 0..255, alpha 0..1.
    pub rgba: Vec<[f32; 4]>,
    /// `w·h` silhouette flags.
    pub sil: Vec<bool>,
    /// Number of silhouette pixels (inside and outside the image).
    pub sil_count: usize,
}

impl Patch {
    /// Moves the patch so that its box centre lands on `(cx, cy)`.
    pub fn center_at(&mut self, cx: i32, cy: i32) {
        self.x0 = cx - (self.w / 2) as i32;
        self.y0 = cy - (self.h / 2) as i32;
    }

    /// Centre of the box.
    pub fn center(&self) -> (i32, i32) {
        (self.x0 + (self.w / 2) as i32, self.y0 + (self.h / 2) as i32)
    }
}

/// Bilinear sample of a premultiplied level at continuous coordinates
/// (pixel centres at `i + 0.5`); zero outside.
#[inline]
pub(crate) fn sample(data: &[[f32; 4]], w: usize, h: usize, u: f64, v: f64) -> [f32; 4] {
    let fx = u - 0.5;
    let fy = v - 0.5;
    let x0 = fx.floor();
    let y0 = fy.floor();
    let ax = (fx - x0) as f32;
    let ay = (fy - y0) as f32;
    let (x0, y0) = (x0 as i64, y0 as i64);
    let get = |x: i64, y: i64| -> [f32; 4] {
        if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
            [0.0; 4]
        } else {
            data[y as usize * w + x as usize]
        }
    };
    let (p00, p10, p01, p11) = (
        get(x0, y0),
        get(x0 + 1, y0),
        get(x0, y0 + 1),
        get(x0 + 1, y0 + 1),
    );
    let mut out = [0.0f32; 4];
    for c in 0..4 {
        let top = p00[c] + ax * (p10[c] - p00[c]);
        let bot = p01[c] + ax * (p11[c] - p01[c]);
        out[c] = top + ay * (bot - top);
    }
    out
}

/// Warps `pyr` (template pixel coordinates, level 0) by `h` into a patch
/// covering the image of the template's corners. The pyramid level is
/// chosen from the scale so that minification does not alias.
pub fn warp_template(pyr: &Pyramid, h: &Homography, jitter: &ColorJitter) -> Option<Patch> {
    let (tw, th) = (pyr.width() as f64, pyr.height() as f64);
    let corners = [[0.0, 0.0], [tw, 0.0], [tw, th], [0.0, th]].map(|[x, y]| h.apply(x, y));
    let (mut xmin, mut ymin, mut xmax, mut ymax) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for (x, y) in corners {
        xmin = xmin.min(x);
        ymin = ymin.min(y);
        xmax = xmax.max(x);
        ymax = ymax.max(y);
    }
    if !(xmin.is_finite() && ymin.is_finite() && xmax.is_finite() && ymax.is_finite()) {
        return None;
    }
    let (bx0, by0) = (xmin.floor() as i32, ymin.floor() as i32);
    let (w, hh) = (
        (xmax.ceil() as i32 - bx0).max(1) as usize,
        (ymax.ceil() as i32 - by0).max(1) as usize,
    );
    if w > 8192 || hh > 8192 {
        return None;
    }
    // Size ratio of the warped template to the template: pick the level
    // with at most 2x minification left for the bilinear filter.
    let scale = ((xmax - xmin) * (ymax - ymin) / (tw * th)).sqrt().max(1e-6);
    let level = pyr.level_for(scale);
    let (data, lw, lh) = pyr.level(level);
    let f = (1u32 << level) as f64;
    let inv = h.inverse()?;
    let mut rgba = vec![[0.0f32; 4]; w * hh];
    let mut sil = vec![false; w * hh];
    let mut count = 0;
    for y in 0..hh {
        for x in 0..w {
            let (u, v) = inv.apply((bx0 + x as i32) as f64 + 0.5, (by0 + y as i32) as f64 + 0.5);
            if !(u > -1.0 && v > -1.0 && u < tw + 1.0 && v < th + 1.0) {
                continue;
            }
            let p = sample(data, lw, lh, u / f, v / f);
            if p[3] <= 0.0 {
                continue;
            }
            let i = y * w + x;
            rgba[i] = jitter.apply_premul(p);
            if p[3] >= 0.5 {
                sil[i] = true;
                count += 1;
            }
        }
    }
    Some(Patch {
        x0: bx0,
        y0: by0,
        w,
        h: hh,
        rgba,
        sil,
        sil_count: count,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_round_trips() {
        let h = Homography([1.2, 0.1, 5.0, -0.2, 0.9, 3.0, 1e-4, -2e-4, 1.0]);
        let inv = h.inverse().unwrap();
        let (u, v) = h.apply(17.0, -4.0);
        let (x, y) = inv.apply(u, v);
        assert!((x - 17.0).abs() < 1e-9 && (y + 4.0).abs() < 1e-9);
    }

    #[test]
    fn degenerate_quad_has_no_homography() {
        let src = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        let line = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]];
        assert!(Homography::from_quads(&src, &line).is_none());
    }
}
