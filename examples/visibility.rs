//! Visibility maps and visibility-guided positive sampling on one image.
//!
//! ```text
//! cargo run --release --example visibility -- --image I.png \
//!     (--box x1,y1,x2,y2 … | --boxes B.json) [--mask M.png …] [--mode center|raw] \
//!     [--pad F] [--seed N] --out DIR [--dump T.safetensors]
//! ```
//!
//! Writes `DIR/box{i}_map.png` (the box's map as a heat map over the crop,
//! with a colour bar) and `DIR/assign.png` (the image with the boxes, the
//! cells RADet's sampler drew in green — brighter = more visible, larger =
//! coarser level — and the cells FCOS centre sampling takes as red
//! outlines). `--dump` writes `box{i}.map` (the box-region map: f64 for
//! `raw`, f32 for `center` and masks). With `--pad 0` the map is exactly the
//! official solver on the box crop.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use candle_radet::assign::{center_sampling, visibility_sampling, AssignConfig, Grid};
use candle_radet::draw::{self, heatmap};
use candle_radet::fsutil::write_atomic;
use candle_radet::visibility::boxmap::{box_maps, mask_maps, BoxMap, BoxMapConfig, Mask};
use candle_radet::visibility::{MbdMode, Rng};
use clap::{Parser, ValueEnum};
use image::RgbImage;

/// `--mode`: how the MBD map of a box is computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Mode {
    /// Training's: the crop resized to short side 150 and blurred, solved,
    /// resized back.
    Center,
    /// The solver on the crop as it is.
    Raw,
}

impl From<Mode> for MbdMode {
    fn from(m: Mode) -> Self {
        match m {
            Mode::Center => MbdMode::Center,
            Mode::Raw => MbdMode::Raw,
        }
    }
}

/// Writes `img` as a PNG atomically.
fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    draw::save_png(img, path).with_context(|| format!("writing {}", path.display()))
}

#[derive(Parser, Debug)]
#[command(about = "RADet visibility maps and visibility-guided positive sampling")]
struct Args {
    /// Input image.
    #[arg(long)]
    image: PathBuf,
    /// Boxes as x1,y1,x2,y2 in pixels (repeat the flag or list several;
    /// write `--box=-5,0,9,9` for a leading minus).
    #[arg(long = "box", num_args = 1.., value_name = "X1,Y1,X2,Y2")]
    boxes: Vec<String>,
    /// A JSON file {"boxes": [[x1, y1, x2, y2], …]}.
    #[arg(long = "boxes", value_name = "B.json", conflicts_with = "boxes")]
    boxes_json: Option<PathBuf>,
    /// Ground-truth visible masks instead of MBD: one image-size mask for
    /// all boxes, or one per box in box order (nonzero maximum = visible).
    #[arg(long, num_args = 1..)]
    mask: Vec<PathBuf>,
    /// MBD mode.
    #[arg(long, value_enum, default_value_t = Mode::Center)]
    mode: Mode,
    /// Each box side grows by ⌈side · pad⌉ before solving (official 0.05).
    #[arg(long, default_value_t = 0.05)]
    pad: f64,
    /// Seed of the fill colours and of the positive draws.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Write the box-region maps as `box{i}.map` to this safetensors file.
    #[arg(long)]
    dump: Option<PathBuf>,
}

fn parse_box(s: &str) -> Result<[f32; 4]> {
    let v: Vec<f32> = s
        .split(',')
        .map(|t| t.trim().parse::<f32>())
        .collect::<std::result::Result<_, _>>()
        .with_context(|| format!("--box {s:?}: expected four numbers x1,y1,x2,y2"))?;
    ensure!(
        v.len() == 4,
        "--box {s:?}: expected four numbers x1,y1,x2,y2, got {}",
        v.len()
    );
    Ok([v[0], v[1], v[2], v[3]])
}

fn read_boxes(path: &Path) -> Result<Vec<[f32; 4]>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let json: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let arr = json
        .get("boxes")
        .and_then(|b| b.as_array())
        .with_context(|| {
            format!(
                "{}: expected {{\"boxes\": [[x1, y1, x2, y2], …]}}",
                path.display()
            )
        })?;
    arr.iter()
        .enumerate()
        .map(|(i, b)| {
            let v: Option<Vec<f32>> = b.as_array().map(|a| {
                a.iter()
                    .filter_map(|x| x.as_f64())
                    .map(|x| x as f32)
                    .collect()
            });
            match v {
                Some(v) if v.len() == 4 && b.as_array().is_some_and(|a| a.len() == 4) => {
                    Ok([v[0], v[1], v[2], v[3]])
                }
                _ => bail!("{}: box {i} is not four numbers: {b}", path.display()),
            }
        })
        .collect()
}

fn crop_rgb(img: &RgbImage, r: [usize; 4]) -> RgbImage {
    let [x1, y1, x2, y2] = r;
    RgbImage::from_fn((x2 - x1) as u32, (y2 - y1) as u32, |x, y| {
        *img.get_pixel(x1 as u32 + x, y1 as u32 + y)
    })
}

/// The box's heat map over its crop, enlarged when small, with a colour bar.
fn map_picture(img: &RgbImage, m: &BoxMap, title: &str) -> RgbImage {
    let crop = crop_rgb(img, m.region);
    let vmax = heatmap::map_max(&m.map);
    let over = heatmap::overlay(&crop, &m.map, vmax, 0.65);
    let (w, h) = over.dimensions();
    let factor = 256u32
        .div_ceil(h.max(1))
        .clamp(1, 8)
        .min((1024 / w.max(1)).max(1));
    let big = heatmap::enlarge(&over, factor);
    let mut pic = heatmap::with_colorbar(&big, vmax);
    draw::draw_text(&mut pic, 3, 3, title, [255, 255, 255], 1);
    pic
}

/// Blend `color` over the square of side `side` centred on `(cx, cy)`.
fn shade_square(img: &mut RgbImage, cx: f32, cy: f32, side: f32, color: [u8; 3], alpha: f32) {
    let (w, h) = img.dimensions();
    let half = side / 2.0;
    let x0 = (cx - half).round().max(0.0) as u32;
    let y0 = (cy - half).round().max(0.0) as u32;
    let x1 = ((cx + half).round() as u32).min(w);
    let y1 = ((cy + half).round() as u32).min(h);
    for y in y0..y1 {
        for x in x0..x1 {
            let p = img.get_pixel_mut(x, y);
            for (c, &k) in p.0.iter_mut().zip(&color) {
                *c = ((1.0 - alpha) * *c as f32 + alpha * k as f32).round() as u8;
            }
        }
    }
}

fn main() -> Result<()> {
    let args = Args::parse();
    let mode: MbdMode = args.mode.into();
    let dynimg = image::open(&args.image)
        .with_context(|| format!("reading image {}", args.image.display()))?;
    let img = dynimg.to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    ensure!(w > 0 && h > 0, "{}: empty image", args.image.display());

    let boxes: Vec<[f32; 4]> = match &args.boxes_json {
        Some(p) => read_boxes(p)?,
        None => args
            .boxes
            .iter()
            .map(|s| parse_box(s))
            .collect::<Result<_>>()?,
    };
    ensure!(
        !boxes.is_empty(),
        "no boxes: give --box x1,y1,x2,y2 or --boxes B.json"
    );
    ensure!(
        args.pad.is_finite() && args.pad >= 0.0,
        "--pad must be a non-negative number"
    );

    // Visibility maps: the box-region maps and the image-size maps the sampler reads.
    let mut rng = Rng::new(args.seed);
    let (maps, full): (Vec<BoxMap>, Vec<Vec<f32>>) = if args.mask.is_empty() {
        let cfg = BoxMapConfig {
            mode,
            pad_ratio: args.pad,
            ..Default::default()
        };
        let maps = box_maps(img.as_raw(), h, w, &boxes, &cfg, &mut rng)?;
        let full = maps.iter().map(|m| m.to_image_map(h, w)).collect();
        (maps, full)
    } else {
        ensure!(
            args.mask.len() == 1 || args.mask.len() == boxes.len(),
            "--mask: give one mask for all boxes or one per box ({} boxes, {} masks)",
            boxes.len(),
            args.mask.len()
        );
        let planes: Vec<(Vec<u8>, usize, usize)> = args
            .mask
            .iter()
            .map(|p| {
                let m = image::open(p)
                    .with_context(|| format!("reading mask {}", p.display()))?
                    .to_luma8();
                Ok((m.as_raw().clone(), m.height() as usize, m.width() as usize))
            })
            .collect::<Result<_>>()?;
        let masks: Vec<Mask> = (0..boxes.len())
            .map(|i| {
                let (d, mh, mw) = &planes[if planes.len() == 1 { 0 } else { i }];
                Mask {
                    data: d,
                    h: *mh,
                    w: *mw,
                }
            })
            .collect();
        mask_maps(&masks, h, w, &boxes)?.into_iter().unzip()
    };

    // Sampling on the image's own grid.
    let acfg = AssignConfig::default();
    let grid = Grid::new(h, w, &acfg.strides)?;
    let refs: Vec<&[f32]> = full.iter().map(|m| &m[..]).collect();
    let vis = visibility_sampling(&grid, &boxes, &refs, h, w, &acfg, &mut rng)?;
    let cen = center_sampling(&grid, &boxes, h, w, &acfg)?;

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let source = if args.mask.is_empty() {
        match args.mode {
            Mode::Center => "center",
            Mode::Raw => "raw",
        }
    } else {
        "mask"
    };
    println!(
        "{:>3} {:>22} {:>9} {:>9} {:>9} {:>8} {:>14} {:>14}",
        "box", "region", "map", "max", "mean", "uniform", "vis pos/draws", "centre pos"
    );
    for (i, m) in maps.iter().enumerate() {
        let mx = heatmap::map_max(&m.map);
        let mean = m.map.iter().sum::<f64>() / m.map.len().max(1) as f64;
        let vp = vis.positives_of(i);
        let draws: f32 = vp.iter().map(|&c| vis.weight[c]).sum();
        let cp = cen.positives_of(i);
        let [x1, y1, x2, y2] = m.region;
        println!(
            "{i:>3} {:>22} {source:>9} {mx:>9.4} {mean:>9.4} {:>8} {:>14} {:>14}",
            format!("[{x1},{y1},{x2},{y2}]"),
            m.uniform,
            format!("{}/{}", vp.len(), draws),
            cp.len()
        );
        let pic = map_picture(&img, m, &format!("box {i} ({source})"));
        save_png(&pic, &args.out.join(format!("box{i}_map.png")))?;
    }

    // assign.png
    let mut pic = img.clone();
    for (i, b) in boxes.iter().enumerate() {
        draw::draw_box(&mut pic, *b, draw::palette(i), 2);
        draw::draw_text(
            &mut pic,
            b[0] as i32 + 3,
            b[1] as i32 + 3,
            &format!("{i}"),
            draw::palette(i),
            2,
        );
    }
    let side = |i: usize| (grid.strides[grid.level[i]] as f32 * 0.75).max(4.0);
    let mut gmax: HashMap<i64, f32> = HashMap::new();
    for (i, &g) in vis.gt.iter().enumerate() {
        if g > 0 {
            let e = gmax.entry(g).or_insert(0.0);
            *e = e.max(vis.visibility[i]);
        }
    }
    for (i, &g) in vis.gt.iter().enumerate() {
        if g > 0 {
            let p = grid.points[i];
            let t = vis.visibility[i] / gmax[&g].max(f32::MIN_POSITIVE);
            let green = [0, (80.0 + 175.0 * t) as u8, 0];
            shade_square(&mut pic, p[0], p[1], side(i), green, 0.85);
        }
    }
    for (i, &g) in cen.gt.iter().enumerate() {
        if g > 0 {
            let p = grid.points[i];
            let s = side(i) / 2.0 + 1.0;
            draw::draw_box(
                &mut pic,
                [p[0] - s, p[1] - s, p[0] + s, p[1] + s],
                [255, 0, 0],
                1,
            );
        }
    }
    draw::draw_text(
        &mut pic,
        4,
        h as i32 - 12,
        &format!("green: visibility draws ({source})  red: centre sampling"),
        [255, 255, 255],
        1,
    );
    let path = args.out.join("assign.png");
    save_png(&pic, &path)?;

    if let Some(dump) = &args.dump {
        write_dump(dump, &maps, mode, !args.mask.is_empty())?;
        println!("wrote {}", dump.display());
    }
    println!(
        "wrote {} and {}",
        args.out.join("box{i}_map.png").display(),
        path.display()
    );
    Ok(())
}

/// `box{i}.map` for each box: f64 for raw MBD, f32 for center mode and masks.
fn write_dump(path: &Path, maps: &[BoxMap], mode: MbdMode, masks: bool) -> Result<()> {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let f64s = mode == MbdMode::Raw && !masks;
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = maps
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let (bw, bh) = m.size();
            let data: Vec<u8> = if f64s {
                m.map.iter().flat_map(|v| v.to_le_bytes()).collect()
            } else {
                m.map
                    .iter()
                    .flat_map(|&v| (v as f32).to_le_bytes())
                    .collect()
            };
            (format!("box{i}.map"), data, vec![bh, bw])
        })
        .collect();
    let dtype = if f64s { Dtype::F64 } else { Dtype::F32 };
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(n, d, s)| Ok((n.clone(), TensorView::new(dtype, s.clone(), d)?)))
        .collect::<Result<_>>()?;
    let bytes = safetensors::serialize(views, None).context("serialising the maps")?;
    write_atomic(path, |f| std::io::Write::write_all(f, &bytes))
        .with_context(|| format!("writing {}", path.display()))
}
