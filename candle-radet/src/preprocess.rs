//! Image → normalised, padded network input, exactly as the official test
//! pipeline (SPEC §3 steps 1-4): 8-bit RGB, keep-ratio OpenCV bilinear
//! resize into (640, 480), `(x − mean)·(1/std)`, zero padding to a multiple
//! of 32. [`load_image`] reads the size from the file's header first and
//! refuses images over [`DEFAULT_MAX_PIXELS`] (settable with
//! [`load_image_with`] and [`LoadOptions`]) before decoding anything.
//!
//! ```no_run
//! use candle_radet::{preprocess::{load_image, preprocess}, TestConfig};
//! let img = load_image("photo.jpg")?;
//! let p = preprocess(&img, &TestConfig::default(), &candle_core::Device::Cpu)?;
//! assert_eq!(p.tensor.dims()[..2], [1, 3]);
//! println!("{:?} -> {:?}", p.meta.ori_shape, p.meta.img_shape);
//! # Ok::<(), candle_radet::Error>(())
//! ```

use std::path::Path;

use candle_core::{Device, Tensor};
use image::DynamicImage;

use crate::{imgops, Error, Result, TestConfig};

/// Where an image went on its way into the network (mmdet's `img_meta`).
/// Shapes are `(height, width)`.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageMeta {
    /// Size of the decoded image.
    pub ori_shape: (usize, usize),
    /// Size after the keep-ratio resize.
    pub img_shape: (usize, usize),
    /// Size after padding to the size divisor.
    pub pad_shape: (usize, usize),
    /// `(new_w/w, new_h/h, new_w/w, new_h/h)` in f32: boxes are divided by it
    /// to go back to original pixels.
    pub scale_factor: [f32; 4],
}

/// A prepared image: tensor `[1, 3, Hp, Wp]` f32 and its [`ImageMeta`].
#[derive(Clone, Debug)]
pub struct Preprocessed {
    pub tensor: Tensor,
    pub meta: ImageMeta,
}

/// Default [`LoadOptions::max_pixels`]: 2^26 = 67,108,864 pixels (8192 x 8192).
///
/// Pillow's `MAX_IMAGE_PIXELS` (89,478,485) is a quarter gigabyte of 8-bit
/// RGB; ours is a little lower because the detector looks at 640x480 at most
/// and a service should not hold half a gigabyte per request: 2^26 pixels
/// still takes the largest common sensors (48 MP phones, 61 MP full frame,
/// 8K video frames), and costs at most 192 MiB as 8-bit RGB, 512 MiB as
/// 16-bit RGBA, before the resize. Raise it for 100 MP medium-format photos.
pub const DEFAULT_MAX_PIXELS: u64 = 1 << 26;

/// How [`load_image_with`] reads a file.
///
/// ```
/// use candle_radet::preprocess::{LoadOptions, DEFAULT_MAX_PIXELS};
/// assert_eq!(LoadOptions::default().max_pixels, Some(DEFAULT_MAX_PIXELS));
/// let opts = LoadOptions::with_max_pixels(12_000_000); // a 12 MP camera at most
/// assert_eq!(LoadOptions::unlimited().max_pixels, None);
/// # let _ = opts;
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LoadOptions {
    /// Largest `width x height` accepted. Checked on the header, before any
    /// pixel is decoded or allocated, so a small file that inflates to
    /// gigabytes (a decompression bomb) is refused at once with
    /// [`Error::ImageTooLarge`]. `None`: no limit.
    pub max_pixels: Option<u64>,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            max_pixels: Some(DEFAULT_MAX_PIXELS),
        }
    }
}

impl LoadOptions {
    /// At most `max_pixels` pixels.
    pub fn with_max_pixels(max_pixels: u64) -> Self {
        Self {
            max_pixels: Some(max_pixels),
        }
    }

    /// No pixel limit (trusted input only).
    pub fn unlimited() -> Self {
        Self { max_pixels: None }
    }

    /// The `image` crate's decoder limits: its default 512 MiB allocation
    /// cap, raised to what a `max_pixels` image can need (16 bytes a pixel
    /// for 32-bit float RGBA), so the pixel limit is the one that decides.
    fn decoder_limits(&self) -> image::Limits {
        match self.max_pixels {
            None => image::Limits::no_limits(),
            Some(p) => {
                let mut l = image::Limits::default();
                let need = p.saturating_mul(16);
                l.max_alloc = Some(l.max_alloc.unwrap_or(0).max(need));
                l
            }
        }
    }
}

/// [`load_image_with`] with the default [`LoadOptions`] (at most
/// [`DEFAULT_MAX_PIXELS`] pixels).
pub fn load_image(path: impl AsRef<Path>) -> Result<DynamicImage> {
    load_image_with(path, &LoadOptions::default())
}

/// Reads an image file the way the official loader does: decoded by the
/// `image` crate, EXIF orientation applied (`cv2.imread` applies it too).
/// The size is read from the header first and an image over
/// [`LoadOptions::max_pixels`] is refused without decoding it. The pixels stay
/// in the file's own layout (8-bit grey stays one byte a pixel): converting
/// to RGB happens after the resize, in [`preprocess`]. Errors name the file.
///
/// ```no_run
/// use candle_radet::preprocess::{load_image_with, LoadOptions};
/// match load_image_with("upload.png", &LoadOptions::with_max_pixels(25_000_000)) {
///     Ok(img) => println!("{}x{}", img.width(), img.height()),
///     Err(candle_radet::Error::ImageTooLarge { pixels, limit, .. }) => {
///         eprintln!("refused: {pixels} pixels > {limit}")
///     }
///     Err(e) => eprintln!("{e}"),
/// }
/// ```
pub fn load_image_with(path: impl AsRef<Path>, opts: &LoadOptions) -> Result<DynamicImage> {
    let path = path.as_ref();
    let reader = image::ImageReader::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = reader
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?;
    if reader.format().is_none() {
        return Err(Error::ImageDecode {
            path: path.into(),
            reason: "not a recognised image format".into(),
        });
    }
    reader.limits(opts.decoder_limits());
    // Header only: no pixel is decoded before the size is checked.
    let mut decoder = reader.into_decoder().map_err(|e| Error::ImageDecode {
        path: path.into(),
        reason: e.to_string(),
    })?;
    use image::ImageDecoder;
    let (width, height) = decoder.dimensions();
    let pixels = u64::from(width) * u64::from(height);
    if let Some(limit) = opts.max_pixels.filter(|&l| pixels > l) {
        return Err(Error::ImageTooLarge {
            path: path.into(),
            width,
            height,
            pixels,
            limit,
        });
    }
    let orientation = decoder.orientation().ok();
    let mut img = DynamicImage::from_decoder(decoder).map_err(|e| Error::ImageDecode {
        path: path.into(),
        reason: e.to_string(),
    })?;
    if let Some(o) = orientation {
        img.apply_orientation(o);
    }
    Ok(img)
}

/// Any decoded image as interleaved 8-bit RGB, the way `cv2.imread(..,
/// IMREAD_COLOR)` gives it (after mmdet's BGR→RGB): grey is replicated,
/// alpha is dropped (not composited), and 16-bit samples keep their high
/// byte (`v >> 8`, what `cv2.imread` gives for 16-bit PNG, PNM and grey
/// TIFF — not the rounding `image::to_rgb8` does; OpenCV's 16-bit *colour*
/// TIFF path rounds instead and can differ by 1). Float images go through
/// `image::to_rgb8` (clamped to [0, 1]).
pub fn to_rgb8(img: &DynamicImage) -> image::RgbImage {
    use DynamicImage as D;
    let (w, h) = (img.width(), img.height());
    let hi = |v: u16| (v >> 8) as u8;
    let from16 = |data: Vec<u8>| image::RgbImage::from_raw(w, h, data).expect("sized buffer");
    match img {
        D::ImageRgb8(i) => i.clone(),
        D::ImageLuma16(i) => from16(i.pixels().flat_map(|p| [hi(p.0[0]); 3]).collect()),
        D::ImageLumaA16(i) => from16(i.pixels().flat_map(|p| [hi(p.0[0]); 3]).collect()),
        D::ImageRgb16(i) => from16(i.pixels().flat_map(|p| p.0.map(hi)).collect()),
        D::ImageRgba16(i) => from16(
            i.pixels()
                .flat_map(|p| [hi(p.0[0]), hi(p.0[1]), hi(p.0[2])])
                .collect(),
        ),
        // 8-bit grey, grey+alpha, RGBA: replicate / drop alpha, exact.
        other => other.to_rgb8(),
    }
}

/// The keep-ratio target size `(new_w, new_h)` of mmcv's `rescale_size`:
/// `s = min(long / max(h, w), short / min(h, w))`, `floor(w·s + 0.5)`.
/// A side that would round to 0 (very thin images, where the official code
/// fails inside OpenCV) is kept at 1 pixel.
pub fn rescale_size(w: usize, h: usize, input_size: (u32, u32)) -> (usize, usize) {
    let long = input_size.0.max(input_size.1) as f64;
    let short = input_size.0.min(input_size.1) as f64;
    let s = (long / w.max(h) as f64).min(short / w.min(h) as f64);
    let nw = (w as f64 * s + 0.5) as usize;
    let nh = (h as f64 * s + 0.5) as usize;
    (nw.max(1), nh.max(1))
}

fn check_image(img: &DynamicImage) -> Result<()> {
    let (w, h) = (img.width(), img.height());
    if w == 0 || h == 0 {
        return Err(Error::EmptyImage {
            width: w,
            height: h,
        });
    }
    Ok(())
}

/// The keep-ratio resize of `img` to `nw x nh`, done on the decoded
/// buffer's own layout where that gives the same bytes as resizing
/// [`to_rgb8`]'s output (the resize treats channels independently): no
/// full-size RGB copy of grey, grey+alpha or RGBA images, a one-byte plane
/// of the high bytes for 16-bit grey. Returns the interleaved result, its
/// channel count and which of its channels are R, G and B.
fn resize_native(
    img: &DynamicImage,
    w: usize,
    h: usize,
    nw: usize,
    nh: usize,
) -> (Vec<u8>, usize, [usize; 3]) {
    use DynamicImage as D;
    let resize = |raw: &[u8], cn| imgops::resize_bilinear_u8(raw, w, h, cn, nw, nh);
    const RGB: [usize; 3] = [0, 1, 2];
    const GREY: [usize; 3] = [0, 0, 0];
    let hi = |v: u16| (v >> 8) as u8;
    match img {
        D::ImageRgb8(i) => (resize(i.as_raw(), 3), 3, RGB),
        D::ImageRgba8(i) => (resize(i.as_raw(), 4), 4, RGB),
        D::ImageLuma8(i) => (resize(i.as_raw(), 1), 1, GREY),
        D::ImageLumaA8(i) => (resize(i.as_raw(), 2), 2, GREY),
        D::ImageLuma16(i) => {
            let plane: Vec<u8> = i.as_raw().iter().map(|&v| hi(v)).collect();
            (resize(&plane, 1), 1, GREY)
        }
        D::ImageLumaA16(i) => {
            let plane: Vec<u8> = i.as_raw().iter().step_by(2).map(|&v| hi(v)).collect();
            (resize(&plane, 1), 1, GREY)
        }
        other => (resize(to_rgb8(other).as_raw(), 3), 3, RGB),
    }
}

/// Resize + normalise one image into a `3 x pad_h x pad_w` CHW buffer
/// (padding 0), returning the buffer and the meta. Works on slices; the
/// tensor is built by the caller.
pub fn prepare_chw(img: &DynamicImage, cfg: &TestConfig) -> Result<(Vec<f32>, ImageMeta)> {
    check_image(img)?;
    if cfg.input_size.0 == 0 || cfg.input_size.1 == 0 {
        return Err(Error::InvalidConfig(format!(
            "test input_size {:?} has a zero side",
            cfg.input_size
        )));
    }
    let div = cfg.size_divisor.max(1);
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (nw, nh) = rescale_size(w, h, cfg.input_size);
    let too_big = |reason: String| Error::ImageSize {
        width: w as u32,
        height: h as u32,
        reason,
    };
    // Guard against absurd configs (the resized image is what we allocate).
    if nw.saturating_mul(nh) > (1 << 28) {
        return Err(too_big(format!(
            "resizes to {nw}x{nh}, over 2^28 pixels (input_size {:?})",
            cfg.input_size
        )));
    }
    let (resized, cn, pick) = resize_native(img, w, h, nw, nh);
    let (ph, pw) = (nh.div_ceil(div) * div, nw.div_ceil(div) * div);
    let mut chw = vec![0f32; 3 * ph * pw];
    for c in 0..3 {
        // mmcv: mean as f32, 1/std in f64 then applied as f32 (cv2.multiply
        // converts the scalar to the image's depth).
        let mean = cfg.mean[c];
        let stdinv = (1.0 / cfg.std[c] as f64) as f32;
        let plane = &mut chw[c * ph * pw..(c + 1) * ph * pw];
        for y in 0..nh {
            let src = &resized[y * nw * cn + pick[c]..(y + 1) * nw * cn];
            let dst = &mut plane[y * pw..y * pw + nw];
            for (d, &v) in dst.iter_mut().zip(src.iter().step_by(cn)) {
                *d = (v as f32 - mean) * stdinv;
            }
        }
    }
    let sx = (nw as f64 / w as f64) as f32;
    let sy = (nh as f64 / h as f64) as f32;
    let meta = ImageMeta {
        ori_shape: (h, w),
        img_shape: (nh, nw),
        pad_shape: (ph, pw),
        scale_factor: [sx, sy, sx, sy],
    };
    Ok((chw, meta))
}

/// One image → `[1, 3, Hp, Wp]` f32 on `device` plus its [`ImageMeta`].
/// An empty (0-pixel) image is an [`Error::EmptyImage`].
pub fn preprocess(img: &DynamicImage, cfg: &TestConfig, device: &Device) -> Result<Preprocessed> {
    let (chw, meta) = prepare_chw(img, cfg)?;
    let (ph, pw) = meta.pad_shape;
    let tensor = Tensor::from_vec(chw, (1, 3, ph, pw), device)?;
    Ok(Preprocessed { tensor, meta })
}

/// Several images → `[N, 3, Hmax, Wmax]`, each padded (bottom/right, 0) to
/// the batch's largest padded size, as mmdet's collate does. The metas keep
/// each image's own `pad_shape`.
pub fn preprocess_batch(
    imgs: &[DynamicImage],
    cfg: &TestConfig,
    device: &Device,
) -> Result<(Tensor, Vec<ImageMeta>)> {
    if imgs.is_empty() {
        return Err(Error::EmptyBatch);
    }
    let prepared = imgs
        .iter()
        .map(|i| prepare_chw(i, cfg))
        .collect::<Result<Vec<_>>>()?;
    let hmax = prepared.iter().map(|p| p.1.pad_shape.0).max().unwrap_or(0);
    let wmax = prepared.iter().map(|p| p.1.pad_shape.1).max().unwrap_or(0);
    let mut data = vec![0f32; imgs.len() * 3 * hmax * wmax];
    let mut metas = Vec::with_capacity(imgs.len());
    for (n, (chw, meta)) in prepared.into_iter().enumerate() {
        let (ph, pw) = meta.pad_shape;
        for c in 0..3 {
            for y in 0..ph {
                let src = &chw[(c * ph + y) * pw..(c * ph + y) * pw + pw];
                let off = ((n * 3 + c) * hmax + y) * wmax;
                data[off..off + pw].copy_from_slice(src);
            }
        }
        metas.push(meta);
    }
    let t = Tensor::from_vec(data, (imgs.len(), 3, hmax, wmax), device)?;
    Ok((t, metas))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rescale_rule() {
        assert_eq!(rescale_size(600, 400, (640, 480)), (640, 427));
        assert_eq!(rescale_size(640, 480, (640, 480)), (640, 480));
        assert_eq!(rescale_size(720, 540, (640, 480)), (640, 480));
        assert_eq!(rescale_size(400, 600, (640, 480)), (427, 640));
        assert_eq!(rescale_size(1000, 100, (640, 480)), (640, 64));
        assert_eq!(rescale_size(1, 10000, (640, 480)), (1, 640));
    }

    #[test]
    fn empty_image_is_an_error() {
        let img = DynamicImage::new_rgb8(0, 10);
        let e = preprocess(&img, &TestConfig::default(), &Device::Cpu).unwrap_err();
        assert!(
            matches!(
                e,
                Error::EmptyImage {
                    width: 0,
                    height: 10
                }
            ),
            "{e}"
        );
        assert!(matches!(
            preprocess_batch(&[], &TestConfig::default(), &Device::Cpu),
            Err(Error::EmptyBatch)
        ));
    }

    #[test]
    fn sixteen_bit_keeps_high_byte_and_grey_replicates() {
        let mut g = image::ImageBuffer::<image::Luma<u16>, _>::new(3, 1);
        g.put_pixel(0, 0, image::Luma([383]));
        g.put_pixel(1, 0, image::Luma([65535]));
        g.put_pixel(2, 0, image::Luma([640]));
        let rgb = to_rgb8(&DynamicImage::ImageLuma16(g));
        assert_eq!(rgb.as_raw(), &[1, 1, 1, 255, 255, 255, 2, 2, 2]);
        let la = image::GrayAlphaImage::from_raw(1, 1, vec![77, 0]).unwrap();
        assert_eq!(
            to_rgb8(&DynamicImage::ImageLumaA8(la)).as_raw(),
            &[77, 77, 77]
        );
        let rgba = image::RgbaImage::from_raw(1, 1, vec![1, 2, 3, 0]).unwrap();
        assert_eq!(
            to_rgb8(&DynamicImage::ImageRgba8(rgba)).as_raw(),
            &[1, 2, 3]
        );
    }

    #[test]
    fn batch_pads_to_max() {
        let cfg = TestConfig::default();
        let a = DynamicImage::new_rgb8(600, 400);
        let b = DynamicImage::new_rgb8(400, 600);
        let (t, metas) = preprocess_batch(&[a, b], &cfg, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[2, 3, 640, 640]);
        assert_eq!(metas[0].pad_shape, (448, 640));
        assert_eq!(metas[1].pad_shape, (640, 448));
        // Padding is 0 and a black pixel normalises to -mean/std.
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let expect = (0.0 - cfg.mean[0]) * (1.0 / cfg.std[0] as f64) as f32;
        assert_eq!(v[0], expect);
        assert_eq!(v[450 * 640], 0.0);
    }
}
