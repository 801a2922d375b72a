//! Decompression bombs are refused from the header; images under the limit
//! load; grey, grey+alpha, RGBA and 16-bit images preprocess straight from
//! their own layout to the same tensor as through an RGB copy.

mod common;

use std::path::Path;
use std::time::Instant;

use candle_radet::preprocess::{
    load_image, load_image_with, prepare_chw, to_rgb8, LoadOptions, DEFAULT_MAX_PIXELS,
};
use candle_radet::{Error, TestConfig};
use image::{DynamicImage, ImageBuffer, Luma, LumaA, Rgb, Rgba};

/// Deflate bits, least significant first (RFC 1951 §3.1.1).
#[derive(Default)]
struct Bits {
    out: Vec<u8>,
    acc: u64,
    n: u32,
}

impl Bits {
    fn put(&mut self, v: u64, nbits: u32) {
        self.acc |= v << self.n;
        self.n += nbits;
        while self.n >= 8 {
            self.out.push(self.acc as u8);
            self.acc >>= 8;
            self.n -= 8;
        }
    }

    /// A Huffman code, sent most significant bit first.
    fn code(&mut self, bits: &str) {
        for b in bits.bytes() {
            self.put(u64::from(b == b'1'), 1);
        }
    }

    fn zeros(&mut self, mut nbits: u64) {
        while nbits > 0 && self.n != 0 {
            self.put(0, 1);
            nbits -= 1;
        }
        self.out.resize(self.out.len() + (nbits / 8) as usize, 0);
        for _ in 0..nbits % 8 {
            self.put(0, 1);
        }
    }

    fn finish(mut self) -> Vec<u8> {
        if self.n > 0 {
            self.out.push(self.acc as u8);
        }
        self.out
    }
}

/// A zlib stream of `n` zero bytes at 2 bits per 258 bytes: one dynamic
/// Huffman block whose literal/length code has 3 symbols (`285` = length
/// 258 is the 1-bit code `0`, literal 0 is `10`, end of block `11`) and
/// whose distance code has distance 1 as `0`; so the body is all zero bits.
fn zlib_zeros(n: u64) -> Vec<u8> {
    assert!(n >= 1);
    let mut b = Bits::default();
    b.put(1, 1); // BFINAL
    b.put(2, 2); // dynamic Huffman
    b.put(286 - 257, 5); // HLIT
    b.put(2 - 1, 5); // HDIST
    b.put(18 - 4, 4); // HCLEN
                      // Code-length code: 18 → "0", 1 → "10", 2 → "11".
    const ORDER: [u32; 18] = [16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13, 2, 14, 1];
    for sym in ORDER {
        let len = match sym {
            18 => 1,
            1 | 2 => 2,
            _ => 0,
        };
        b.put(len, 3);
    }
    let zeros_run = |b: &mut Bits, k: u64| {
        b.code("0");
        b.put(k - 11, 7);
    };
    b.code("11"); // literal 0: length 2
    zeros_run(&mut b, 138); // literals 1..=138
    zeros_run(&mut b, 117); // literals 139..=255
    b.code("11"); // 256 (end of block): length 2
    zeros_run(&mut b, 28); // 257..=284
    b.code("10"); // 285: length 1
    b.code("10"); // distance 0: length 1
    b.code("10"); // distance 1: length 1
    b.code("10"); // literal 0
    let matches = (n - 1) / 258;
    b.zeros(2 * matches); // (length 258, distance 1) each
    for _ in 0..(n - 1 - 258 * matches) {
        b.code("10");
    }
    b.code("11");
    let mut z = vec![0x78, 0x01];
    z.extend(b.finish());
    // Adler-32 of n zeros: a = 1, b = n·1.
    let adler = ((n % 65521) << 16) | 1;
    z.extend((adler as u32).to_be_bytes());
    z
}

fn crc32(bytes: &[u8]) -> u32 {
    let table: Vec<u32> = (0..256u32)
        .map(|mut c| {
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
            c
        })
        .collect();
    let mut c = !0u32;
    for &b in bytes {
        c = table[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// A valid 8-bit grey PNG of `w x h` black pixels, written without ever
/// holding its pixels: ~1.6 MB for 40000x40000.
fn black_png(path: &Path, w: u32, h: u32) {
    let chunk = |out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]| {
        out.extend((data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend(kind);
        out.extend(data);
        let crc = crc32(&out[start..]);
        out.extend(crc.to_be_bytes());
    };
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([8, 0, 0, 0, 0]); // 8-bit grey, deflate, adaptive, no interlace
    chunk(&mut png, b"IHDR", &ihdr);
    // Each row: filter byte 0, then w zero samples.
    chunk(
        &mut png,
        b"IDAT",
        &zlib_zeros(u64::from(h) * (u64::from(w) + 1)),
    );
    chunk(&mut png, b"IEND", &[]);
    std::fs::write(path, png).unwrap();
}

#[test]
fn crafted_black_png_is_a_valid_image() {
    let dir = common::tmpdir("limits-crafted");
    for (w, h) in [(1, 1), (7, 3), (300, 200), (3000, 2000)] {
        let p = dir.join(format!("black_{w}x{h}.png"));
        black_png(&p, w, h);
        let img = load_image(&p).unwrap_or_else(|e| panic!("{w}x{h}: {e}"));
        let DynamicImage::ImageLuma8(g) = img else {
            panic!("{w}x{h}: not 8-bit grey")
        };
        assert_eq!(g.dimensions(), (w, h));
        assert!(g.as_raw().iter().all(|&v| v == 0), "{w}x{h}: not black");
    }
}

#[test]
fn decompression_bomb_is_refused_from_its_header() {
    let dir = common::tmpdir("limits-bomb");
    let p = dir.join("bomb.png");
    black_png(&p, 40000, 40000);
    let size = std::fs::metadata(&p).unwrap().len();
    assert!(size < 2_000_000, "{size} bytes");
    let t = Instant::now();
    let e = load_image(&p).unwrap_err();
    eprintln!(
        "{size}-byte 40000x40000 PNG refused in {:.3} ms",
        t.elapsed().as_secs_f64() * 1e3
    );
    match &e {
        Error::ImageTooLarge {
            path,
            width: 40000,
            height: 40000,
            pixels: 1_600_000_000,
            limit,
        } => {
            assert_eq!(path, &p);
            assert_eq!(*limit, DEFAULT_MAX_PIXELS);
        }
        other => panic!("wrong error: {other}"),
    }
    let msg = e.to_string();
    for part in ["bomb.png", "40000x40000", &DEFAULT_MAX_PIXELS.to_string()] {
        assert!(msg.contains(part), "{part} missing in: {msg}");
    }
    // A raised limit that is still below it refuses it too.
    let e = load_image_with(&p, &LoadOptions::with_max_pixels(1_599_999_999)).unwrap_err();
    assert!(matches!(e, Error::ImageTooLarge { .. }), "{e}");
}

#[test]
fn limit_is_inclusive_settable_and_format_independent() {
    let dir = common::tmpdir("limits-small");
    let img = DynamicImage::ImageRgb8(ImageBuffer::from_fn(100, 50, |x, y| {
        Rgb([x as u8, y as u8, (x ^ y) as u8])
    }));
    for ext in ["png", "jpg", "tif", "bmp", "webp", "ppm"] {
        let p = dir.join(format!("img.{ext}"));
        img.save(&p).unwrap();
        let ok = load_image_with(&p, &LoadOptions::with_max_pixels(5000))
            .unwrap_or_else(|e| panic!("{ext}: {e}"));
        assert_eq!((ok.width(), ok.height()), (100, 50), "{ext}");
        match load_image_with(&p, &LoadOptions::with_max_pixels(4999)) {
            Err(Error::ImageTooLarge {
                width: 100,
                height: 50,
                pixels: 5000,
                limit: 4999,
                ..
            }) => {}
            other => panic!("{ext}: {other:?}"),
        }
        assert!(
            load_image_with(&p, &LoadOptions::unlimited()).is_ok(),
            "{ext}"
        );
    }
}

/// `prepare_chw` as f32 bit patterns.
fn chw_bits(img: &DynamicImage) -> Vec<u32> {
    let (v, _) = prepare_chw(img, &TestConfig::default()).unwrap();
    v.into_iter().map(f32::to_bits).collect()
}

#[test]
fn grey_alpha_and_16_bit_resize_from_their_own_layout_bit_identically() {
    // Upscale, downscale, the exact 2x shrink, identity, a thin image.
    let sizes = [(37, 23), (1000, 700), (1280, 960), (640, 480), (3, 900)];
    for (w, h) in sizes {
        let v = |x: u32, y: u32, k: u32| ((x * 7 + y * 13 + k * 101 + (x * y) % 17) % 256) as u16;
        let v16 = |x: u32, y: u32, k: u32| v(x, y, k) << 8 | ((x * 31 + y + k) % 256) as u16;
        let imgs = [
            DynamicImage::ImageLuma8(ImageBuffer::from_fn(w, h, |x, y| Luma([v(x, y, 0) as u8]))),
            DynamicImage::ImageLumaA8(ImageBuffer::from_fn(w, h, |x, y| {
                LumaA([v(x, y, 0) as u8, v(x, y, 1) as u8])
            })),
            DynamicImage::ImageRgba8(ImageBuffer::from_fn(w, h, |x, y| {
                Rgba([0, 1, 2, 3].map(|k| v(x, y, k) as u8))
            })),
            DynamicImage::ImageLuma16(ImageBuffer::from_fn(w, h, |x, y| Luma([v16(x, y, 0)]))),
            DynamicImage::ImageLumaA16(ImageBuffer::from_fn(w, h, |x, y| {
                LumaA([v16(x, y, 0), v16(x, y, 1)])
            })),
            DynamicImage::ImageRgb16(ImageBuffer::from_fn(w, h, |x, y| {
                Rgb([0, 1, 2].map(|k| v16(x, y, k)))
            })),
            DynamicImage::ImageRgba16(ImageBuffer::from_fn(w, h, |x, y| {
                Rgba([0, 1, 2, 3].map(|k| v16(x, y, k)))
            })),
        ];
        for img in &imgs {
            let through_rgb = DynamicImage::ImageRgb8(to_rgb8(img));
            assert!(
                chw_bits(img) == chw_bits(&through_rgb),
                "{:?} {w}x{h}: differs from the RGB path",
                img.color()
            );
        }
    }
    // And from files, as the detector gets them.
    let dir = common::tmpdir("limits-native");
    let grey = ImageBuffer::from_fn(333, 250, |x, y| Luma([((x * 3 + y * 5) % 256) as u8]));
    let p = dir.join("grey.png");
    grey.save(&p).unwrap();
    let img = load_image(&p).unwrap();
    assert!(matches!(img, DynamicImage::ImageLuma8(_)));
    let rep = ImageBuffer::from_fn(333, 250, |x, y| Rgb([grey.get_pixel(x, y).0[0]; 3]));
    assert_eq!(chw_bits(&img), chw_bits(&DynamicImage::ImageRgb8(rep)));
}
