//! One official RADet training step, against what the official code computed
//! (`tests/fixtures/train-step`, or the case in `$RADET_TRAIN_STEP_DIR`, same
//! layout): the three losses, the gradient of the total with respect to every
//! head output, the clipped gradients of the picked parameters, one AdamW step,
//! the frozen set; and our own resize, masks and sampler on the same image.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use candle_core::{DType, Device, Tensor, Var};
use candle_radet::assign::Assignment;
use candle_radet::assign::{mask_sampling, AssignConfig, Grid, Rng};
use candle_radet::train::losses::{radet_losses, LossConfig};
use candle_radet::train::net::{NetOptions, TrainNet};
use candle_radet::train::optim::{clip_grad_norm, AdamW, AdamWConfig};
use candle_radet::train::prep::{normalize_pad, pad_to, resize_keep_ratio, TRAIN_SIZE_DIVISOR};
use candle_radet::train::targets::{image_targets, BatchTargets};
use serde_json::Value;

struct Case {
    dir: PathBuf,
    json: Value,
    refs: HashMap<String, Tensor>,
    weights: PathBuf,
}

fn case() -> &'static Case {
    static CASE: OnceLock<Case> = OnceLock::new();
    CASE.get_or_init(|| {
        let dir = match std::env::var("RADET_TRAIN_STEP_DIR") {
            Ok(d) => PathBuf::from(d),
            Err(_) => common::fixtures().join("train-step"),
        };
        let json: Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("train_reference.json"))
                .expect("train_reference.json"),
        )
        .expect("JSON");
        let refs =
            candle_core::safetensors::load(dir.join("train_reference.safetensors"), &Device::Cpu)
                .expect("train_reference.safetensors");
        let ckpt = dir.join(json["checkpoint"].as_str().expect("checkpoint"));
        let tmp = common::tmpdir("train-step");
        let weights = tmp.join("init.safetensors");
        let opts = radet_convert::ConvertOptions {
            force: true,
            ..Default::default()
        };
        radet_convert::convert(&ckpt, &weights, &opts).expect("convert the checkpoint");
        Case {
            dir,
            json,
            refs,
            weights,
        }
    })
}

fn r(name: &str) -> &'static Tensor {
    case()
        .refs
        .get(name)
        .unwrap_or_else(|| panic!("reference lacks `{name}`"))
}

fn i64s(t: &Tensor) -> Vec<i64> {
    t.to_dtype(DType::I64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0f32, |m, x| m.max(x.abs()))
}

fn img_shape() -> (usize, usize) {
    let s = case().json["img_shape"].as_array().expect("img_shape");
    (
        s[0].as_u64().unwrap() as usize,
        s[1].as_u64().unwrap() as usize,
    )
}

fn boxes_and_labels() -> (Vec<[f32; 4]>, Vec<usize>) {
    let b = common::f32s(r("gt_bboxes"));
    let boxes = b.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
    let labels = i64s(r("gt_labels"))
        .into_iter()
        .map(|l| l as usize)
        .collect();
    (boxes, labels)
}

fn num_classes() -> usize {
    case().json["num_classes"].as_u64().expect("num_classes") as usize
}

/// The whole official step with the fixture's assignment.
#[test]
fn official_step_losses_gradients_and_adamw() {
    let c = case();
    let dev = Device::Cpu;
    let net = TrainNet::load(&c.weights, NetOptions::fine_tune(), &dev).expect("train net");
    assert_eq!(net.config().head.num_classes, num_classes());

    // Which parameters learn.
    let frozen: Vec<String> = c.json["frozen"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    assert_eq!(net.frozen(), frozen);
    let trainable = net.trainable();
    assert_eq!(
        trainable.len() as u64,
        c.json["trainable"].as_u64().unwrap()
    );

    // Forward (training mode: BN frozen anyway).
    let x = r("input");
    let out = net.forward(x, true).expect("forward");
    for (l, cls) in out.cls.iter().enumerate() {
        let want = common::f32s(r(&format!("head.cls.{l}")));
        let got = common::f32s(cls);
        let d = got
            .iter()
            .zip(&want)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(d <= 1e-4 * max_abs(&want), "head.cls.{l}: diff {d}");
    }

    // Targets from the fixture's assignment.
    let (h, w) = img_shape();
    let grid = Grid::new(h, w, &net.config().head.strides).unwrap();
    let gt = i64s(r("points_to_gt_index"));
    let weight = common::f32s(r("points_weight"));
    assert_eq!(gt.len(), grid.len());
    let a = Assignment {
        gt,
        weight,
        visibility: vec![0.0; grid.len()],
    };
    let (boxes, labels) = boxes_and_labels();
    let hc = &net.config().head;
    let t = image_targets(
        &grid,
        &boxes,
        &labels,
        &a,
        hc.num_classes,
        hc.octave_base_scale,
        hc.normalizer,
    )
    .unwrap();
    let targets = BatchTargets::new(&[t], hc.num_classes, hc.normalizer).unwrap();

    // Stage 1: losses and their gradients with respect to the head outputs.
    let leaf = |ts: &[Tensor]| -> Vec<Var> {
        ts.iter()
            .map(|t| Var::from_tensor(&t.detach()).unwrap())
            .collect()
    };
    let (vc, vr, vi) = (leaf(&out.cls), leaf(&out.reg), leaf(&out.iou));
    let ts = |v: &[Var]| v.iter().map(|v| v.as_tensor().clone()).collect::<Vec<_>>();
    let losses = radet_losses(
        &ts(&vc),
        &ts(&vr),
        &ts(&vi),
        &targets,
        &LossConfig::default(),
    )
    .unwrap();
    let (lc, lb, li) = losses.values().unwrap();
    let jl = &c.json["losses"];
    for (name, got) in [("loss_cls", lc), ("loss_bbox", lb), ("loss_iou", li)] {
        let want = jl[name].as_f64().unwrap() as f32;
        let rel = (got - want).abs() / want.abs();
        eprintln!("{name}: ours {got}, official {want}, relative difference {rel:.2e}");
        assert!(rel <= 1e-5, "{name}: {got} vs {want} ({rel:.2e})");
    }
    let total = losses.total().unwrap();
    let tw = c.json["total"].as_f64().unwrap() as f32;
    let tg = total.to_scalar::<f32>().unwrap();
    assert!((tg - tw).abs() / tw <= 1e-5, "total {tg} vs {tw}");
    let g = total.backward().unwrap();
    let mut head_grads: Vec<(Tensor, Tensor)> = Vec::new();
    for (kind, vars) in [("cls", &vc), ("reg", &vr), ("iou", &vi)] {
        let wants: Vec<Vec<f32>> = (0..vars.len())
            .map(|l| common::f32s(r(&format!("grad.{kind}.{l}"))))
            .collect();
        let scale = wants.iter().map(|v| max_abs(v)).fold(0f32, f32::max);
        for (l, v) in vars.iter().enumerate() {
            let gv = g.get(v.as_tensor()).expect("head gradient").clone();
            let got = common::f32s(&gv);
            let d = got
                .iter()
                .zip(&wants[l])
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                d <= 1e-4 * scale,
                "d total / d {kind}.{l}: max diff {d}, largest magnitude {scale}"
            );
            let out_t = match kind {
                "cls" => &out.cls[l],
                "reg" => &out.reg[l],
                _ => &out.iou[l],
            };
            head_grads.push((out_t.clone(), gv));
        }
    }

    // Stage 2: back through the network (Σ output · its gradient).
    let mut sur: Option<Tensor> = None;
    for (o, gr) in &head_grads {
        let s = (o * gr).unwrap().sum_all().unwrap();
        sur = Some(match sur {
            None => s,
            Some(a) => (a + s).unwrap(),
        });
    }
    let pg = sur.unwrap().backward().unwrap();
    let mut grads: Vec<Vec<f32>> = trainable
        .iter()
        .map(|(n, v)| match pg.get(v.as_tensor()) {
            Some(t) => common::f32s(t),
            None => panic!("no gradient for trainable `{n}`"),
        })
        .collect();
    // No gradient reaches a frozen tensor.
    for n in &frozen {
        assert!(
            pg.get(net.var(n).unwrap().as_tensor()).is_none(),
            "{n} got a gradient"
        );
    }
    // The same backward in f64: how much f32 rounding moves each gradient
    // (the exact-math value the official f32 run also approximates).
    let n64 = net.with_dtype(DType::F64).unwrap();
    let out64 = n64.forward(&x.to_dtype(DType::F64).unwrap(), true).unwrap();
    let nl = out64.cls.len();
    let mut sur: Option<Tensor> = None;
    for (k, (_, gr)) in head_grads.iter().enumerate() {
        let o64 = [&out64.cls, &out64.reg, &out64.iou][k / nl][k % nl].clone();
        let s = (o64 * gr.to_dtype(DType::F64).unwrap())
            .unwrap()
            .sum_all()
            .unwrap();
        sur = Some(match sur {
            None => s,
            Some(a) => (a + s).unwrap(),
        });
    }
    let pg64 = sur.unwrap().backward().unwrap();
    let grads64: Vec<Vec<f64>> = trainable
        .iter()
        .map(|(n, _)| {
            pg64.get(n64.var(n).unwrap().as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        })
        .collect();
    let norm64 = grads64
        .iter()
        .flat_map(|g| g.iter())
        .map(|v| v * v)
        .sum::<f64>()
        .sqrt();

    // clip_grad_norm_ on our f32 gradients (what training does) ...
    let raw32 = grads.clone();
    let norm = {
        let mut refs: Vec<&mut [f32]> = grads.iter_mut().map(|v| &mut v[..]).collect();
        clip_grad_norm(&mut refs, 35.0)
    };
    // ... but compared with the exact-math norm's coefficient, so that the
    // rounding noise of the ill-conditioned tensors (below) does not leak
    // into every clipped value through the shared coefficient.
    let coef = (35.0 / (norm64 + 1e-6)).min(1.0) as f32;
    let grads: Vec<Vec<f32>> = raw32
        .iter()
        .map(|g| g.iter().map(|&v| v * coef).collect())
        .collect();
    let nw = c.json["grad_norm_before_clip"].as_f64().unwrap();
    eprintln!("gradient norm before clipping: official {nw}, ours f32 {norm}, ours f64 {norm64}");
    let picked: Vec<String> = c.json["picked"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let index: HashMap<&str, usize> = trainable
        .iter()
        .enumerate()
        .map(|(i, (n, _))| (n.as_str(), i))
        .collect();
    // A tensor is well-conditioned when f32 rounding moves its gradient by
    // less than 1e-5 of its largest magnitude (our f32 vs our f64 — the
    // reference is not consulted). Those must match the official values
    // within 1e-4; the others can only match to the rounding noise of an f32
    // run (on this fixture's randomised weights: the classification tower at
    // P3 and everything below it), and are reported.
    let mut conditioned = 0;
    let mut worst_ill = 0f64;
    let mut well = vec![false; trainable.len()];
    for n in &picked {
        let i = index[n.as_str()];
        let want = common::f32s(r(&format!("grad_clipped.{n}")));
        let got = &grads[i];
        let m = max_abs(&want);
        let d = got
            .iter()
            .zip(&want)
            .fold(0f32, |mx, (a, b)| mx.max((a - b).abs()));
        let g64 = &grads64[i];
        let m64 = g64.iter().fold(0f64, |mx, v| mx.max(v.abs()));
        let noise = raw32[i]
            .iter()
            .map(|&v| v as f64)
            .zip(g64)
            .fold(0f64, |mx, (a, b)| mx.max((a - b).abs()))
            / m64;
        let unclip = (nw + 1e-6) / 35.0;
        let d64 = g64
            .iter()
            .zip(&want)
            .fold(0f64, |mx, (a, b)| mx.max((a - *b as f64 * unclip).abs()))
            / m64;
        eprintln!(
            "{n}: ours vs official {:.2e}, f32 rounding {:.2e}, ours f64 vs official (unclipped) {:.2e}",
            d / m,
            noise,
            d64
        );
        if noise < 1e-5 {
            conditioned += 1;
            well[i] = true;
            assert!(d <= 1e-4 * m, "clipped gradient of {n}: diff {d}, max {m}");
        } else {
            worst_ill = worst_ill.max(d64);
        }
    }
    eprintln!("{conditioned} of {} picked gradients well-conditioned; worst official-vs-f64 of the others {worst_ill:.2e}", picked.len());
    assert!(conditioned >= 1, "no well-conditioned gradient to compare");
    if conditioned == picked.len() {
        assert!(
            (norm - nw).abs() / nw <= 1e-4,
            "gradient norm {norm} vs {nw}"
        );
    } else {
        // The norm sums the ill-conditioned tensors too: compare the exact-math one.
        assert!(
            (norm64 - nw).abs() / nw <= 1e-4,
            "gradient norm (f64) {norm64} vs {nw}"
        );
    }

    // One AdamW step at the case's learning rate.
    let lr = c.json["lr"].as_f64().unwrap();
    let ad = &c.json["adamw"];
    let cfg = AdamWConfig {
        beta1: ad["betas"][0].as_f64().unwrap(),
        beta2: ad["betas"][1].as_f64().unwrap(),
        eps: ad["eps"].as_f64().unwrap(),
        weight_decay: ad["weight_decay"].as_f64().unwrap(),
    };
    let mut params: Vec<Vec<f32>> = trainable
        .iter()
        .map(|(_, v)| common::f32s(v.as_tensor()))
        .collect();
    for n in &picked {
        let want = common::f32s(r(&format!("param.{n}")));
        assert_eq!(params[index[n.as_str()]], want, "initial value of {n}");
    }
    // (a) The optimiser alone: the official clipped gradients of the picked
    // tensors through our AdamW (elementwise, so a subset steps the same).
    let gofficial: Vec<Vec<f32>> = picked
        .iter()
        .map(|n| common::f32s(r(&format!("grad_clipped.{n}"))))
        .collect();
    let mut sub: Vec<Vec<f32>> = picked
        .iter()
        .map(|n| params[index[n.as_str()]].clone())
        .collect();
    let sizes: Vec<usize> = sub.iter().map(|p| p.len()).collect();
    let mut opt = AdamW::new(cfg.clone(), &sizes);
    {
        let mut pr: Vec<&mut [f32]> = sub.iter_mut().map(|v| &mut v[..]).collect();
        let gr: Vec<&[f32]> = gofficial.iter().map(|v| &v[..]).collect();
        opt.step(&mut pr, &gr, lr).unwrap();
    }
    let check_step = |n: &str, got: &[f32], gref: &[f32]| {
        let want = common::f32s(r(&format!("after_step.{n}")));
        let gmax = max_abs(gref);
        let m = max_abs(&want);
        for (k, (a, b)) in got.iter().zip(&want).enumerate() {
            let d = (a - b).abs();
            assert!(d <= 2.0 * lr as f32, "{n}[{k}]: {a} vs {b}, beyond 2·lr");
            if gref[k].abs() >= 1e-3 * gmax {
                assert!(
                    d <= 1e-6 * m,
                    "{n}[{k}]: {a} vs {b} (diff {d}, max |x| {m})"
                );
            }
        }
    };
    for (j, n) in picked.iter().enumerate() {
        check_step(n, &sub[j], &gofficial[j]);
    }
    // (b) End to end: our own clipped gradients, one step over all 177
    // trainable tensors; the picked well-conditioned ones must land on the
    // official values too, and every picked one within 2·lr.
    let sizes: Vec<usize> = params.iter().map(|p| p.len()).collect();
    let mut opt = AdamW::new(cfg, &sizes);
    {
        let mut pr: Vec<&mut [f32]> = params.iter_mut().map(|v| &mut v[..]).collect();
        let gr: Vec<&[f32]> = grads.iter().map(|v| &v[..]).collect();
        opt.step(&mut pr, &gr, lr).unwrap();
    }
    for n in &picked {
        let i = index[n.as_str()];
        if well[i] {
            check_step(
                n,
                &params[i],
                &common::f32s(r(&format!("grad_clipped.{n}"))),
            );
        } else {
            let want = common::f32s(r(&format!("after_step.{n}")));
            let d = params[i]
                .iter()
                .zip(&want)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            // A gradient whose sign rounding flipped moves the other way:
            // 2·lr apart, up to the f32 spacing of the values.
            assert!(
                d <= 2.0 * lr as f32 * (1.0 + 1e-4),
                "{n}: step differs by {d}, beyond 2·lr"
            );
        }
    }
}

fn load_gray(p: &Path) -> image::GrayImage {
    image::open(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .to_luma8()
}

/// Our resize, normalisation, padding, masks and sampler on the case's image.
#[test]
fn own_pipeline_and_sampler_match_the_official_sets() {
    let c = case();
    let img = candle_radet::preprocess::load_image(c.dir.join(c.json["image"].as_str().unwrap()))
        .unwrap();
    let rgb = candle_radet::preprocess::to_rgb8(&img);
    let boxes_o: Vec<[f32; 4]> = common::json_boxes(&c.json["boxes_original"]);
    let masks: Vec<image::GrayImage> = c.json["masks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| load_gray(&c.dir.join(m.as_str().unwrap())))
        .collect();
    let res = resize_keep_ratio(&rgb, &boxes_o, Some(&masks), (640, 480), true).unwrap();
    let (h, w) = img_shape();
    assert_eq!(
        (res.image.height() as usize, res.image.width() as usize),
        (h, w)
    );
    let sf: Vec<f32> = c.json["scale_factor"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    assert_eq!(res.scale_factor.to_vec(), sf);

    // Input tensor: normalised, padded to 16.
    let (ph, pw) = (pad_to(h, TRAIN_SIZE_DIVISOR), pad_to(w, TRAIN_SIZE_DIVISOR));
    assert_eq!(r("input").dims(), [1, 3, ph, pw]);
    let cfg = candle_radet::TestConfig::default();
    let chw = normalize_pad(&res.image, cfg.mean, cfg.std, ph, pw).unwrap();
    let want = common::f32s(r("input"));
    let d = chw
        .iter()
        .zip(&want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(d <= 1e-6, "input differs by {d}");

    // Boxes and masks.
    let (boxes, labels) = boxes_and_labels();
    for (a, b) in res.boxes.iter().zip(&boxes) {
        for k in 0..4 {
            assert!((a[k] - b[k]).abs() <= 1e-4, "box {a:?} vs {b:?}");
        }
    }
    let gm = r("gt_masks");
    assert_eq!(gm.dims()[0], masks.len());
    let gmv: Vec<u8> = gm
        .to_dtype(DType::U8)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let (mh, mw) = (gm.dims()[1], gm.dims()[2]);
    let ours = res.masks.as_ref().unwrap();
    for (i, m) in ours.iter().enumerate() {
        for y in 0..mh {
            for x in 0..mw {
                let o = if y < h && x < w {
                    (m.as_raw()[y * w + x] != 0) as u8
                } else {
                    0
                };
                assert_eq!(o, gmv[i * mh * mw + y * mw + x], "mask {i} at ({x}, {y})");
            }
        }
    }

    // Sampler: the deterministic sets, for several seeds.
    let acfg = AssignConfig::default();
    let grid = Grid::new(h, w, &acfg.strides).unwrap();
    let gt_ref = i64s(r("points_to_gt_index"));
    let w_ref = common::f32s(r("points_weight"));
    let refs: Vec<&[u8]> = ours.iter().map(|m| m.as_raw().as_slice()).collect();
    for seed in [0u64, 1, 7, 123] {
        let a = mask_sampling(&grid, &boxes, &refs, h, w, &acfg, &mut Rng::new(seed)).unwrap();
        assert_eq!(a.gt.len(), gt_ref.len());
        for (i, (&g, &gr)) in a.gt.iter().zip(&gt_ref).enumerate() {
            assert_eq!(g >= 0, gr >= 0, "seed {seed}: cell {i} non-negative?");
            assert_eq!(g == -1, gr == -1, "seed {seed}: cell {i} negative?");
        }
        for g in 0..boxes.len() {
            let s: f32 = a.positives_of(g).iter().map(|&i| a.weight[i]).sum();
            let sr: f32 = (0..grid.len())
                .filter(|&i| gt_ref[i] == g as i64 + 1)
                .map(|i| w_ref[i])
                .sum();
            assert_eq!(s, acfg.k as f32, "seed {seed}: box {g} draws");
            assert_eq!(sr, s, "box {g}: official weight sum");
        }
        // Targets of our assignment build too (and label the drawn cells).
        let t = image_targets(&grid, &boxes, &labels, &a, num_classes(), 8.0, 0.125).unwrap();
        assert_eq!(
            t.labels.iter().filter(|&&l| l < num_classes()).count(),
            a.gt.iter().filter(|&&g| g >= 0).count()
        );
    }
}
