//! The `detect` and `dump` examples and `Detector` on the tiny fixture:
//! JSON output, drawn image, tensor dump, and clear errors (with no output
//! files) on bad input.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use candle_core::Device;
use candle_radet::detector::Detector;
use radet_convert::{convert, ConvertOptions};

fn tiny(name: &str) -> PathBuf {
    common::fixtures().join("radet-tiny").join(name)
}

/// The converted tiny checkpoint, shared by the tests of this file.
fn weights() -> &'static Path {
    static W: OnceLock<PathBuf> = OnceLock::new();
    W.get_or_init(|| {
        let dir = common::tmpdir("detector-weights");
        let out = dir.join("tiny.safetensors");
        convert(&tiny("checkpoint.pth"), &out, &ConvertOptions::default()).expect("convert");
        out
    })
}

fn detect_bin() -> &'static Path {
    static B: OnceLock<PathBuf> = OnceLock::new();
    B.get_or_init(|| common::example_bin("detect"))
}

fn run(args: &[&str], cwd: &Path) -> Output {
    Command::new(detect_bin())
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("running detect")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The JSON and picture paths `detect` is asked to write in `dir`.
fn outputs(dir: &Path) -> (PathBuf, PathBuf) {
    (dir.join("d.json"), dir.join("d.png"))
}

#[test]
fn detect_example_writes_json_and_png() {
    let dir = common::tmpdir("detect-ok");
    let (json, png) = outputs(&dir);
    let img = tiny("image.png");
    let o = run(
        &[
            "--weights",
            s(weights()),
            "--image",
            s(&img),
            "--json",
            s(&json),
            "--out",
            s(&png),
        ],
        &dir,
    );
    assert!(
        o.status.success(),
        "detect failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("100 detections"), "table: {stdout}");

    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(j["width"], 600);
    assert_eq!(j["height"], 400);
    assert!(j["image"].as_str().unwrap().ends_with("image.png"));
    let dets = j["detections"].as_array().unwrap();
    let r = candle_core::safetensors::load(tiny("reference.safetensors"), &Device::Cpu).unwrap();
    let want = r["detections"].to_vec2::<f32>().unwrap();
    let want_l = r["detection_labels"].to_vec1::<i64>().unwrap();
    assert_eq!(dets.len(), want.len());
    for (i, d) in dets.iter().enumerate() {
        assert_eq!(d["label"].as_i64().unwrap(), want_l[i], "label {i}");
        assert_eq!(
            d["class"].as_str().unwrap(),
            format!("object_{}", want_l[i] + 1)
        );
        let b: Vec<f64> = d["bbox"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        for k in 0..4 {
            assert!(
                (b[k] - want[i][k] as f64).abs() <= 0.01,
                "box {i}: {b:?} vs {:?}",
                want[i]
            );
        }
        assert!((d["score"].as_f64().unwrap() - want[i][4] as f64).abs() <= 1e-4);
    }

    let drawn = image::open(&png).unwrap();
    assert_eq!((drawn.width(), drawn.height()), (600, 400));
    let orig = image::open(&img).unwrap().to_rgb8();
    assert_ne!(drawn.to_rgb8(), orig, "boxes were drawn");
    assert_no_temporary_files(&dir);
}

/// `dump` writes every tensor of the fixture under its name, shape and
/// dtype, with the official values: the input bit for bit, features and
/// head outputs within 1e-4 of each tensor's largest magnitude, the fused
/// detections within 0.01 px and the same labels.
#[test]
fn dump_example_writes_the_fixture_tensors() {
    let dir = common::tmpdir("dump-ok");
    let out = dir.join("t.safetensors");
    let o = common::run_example(
        "dump",
        &[
            "--weights",
            s(weights()),
            "--image",
            s(&tiny("image.png")),
            "--out",
            s(&out),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = candle_core::safetensors::load(tiny("reference.safetensors"), &Device::Cpu).unwrap();
    let d = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
    assert_eq!(d.len(), r.len(), "tensor count");
    for (name, want) in &r {
        let got = d.get(name).unwrap_or_else(|| panic!("dump lacks {name}"));
        assert_eq!(got.dims(), want.dims(), "{name}");
        assert_eq!(got.dtype(), want.dtype(), "{name}");
        let rel = |tol: f32| {
            let diff = common::max_abs_diff(got, want);
            let scale = common::max_abs(want).max(f32::MIN_POSITIVE);
            assert!(diff <= tol * scale, "{name}: {diff} of {scale}");
        };
        match name.as_str() {
            "input" => rel(0.0),
            "detections" => {
                let (g, w) = (
                    got.to_vec2::<f32>().unwrap(),
                    want.to_vec2::<f32>().unwrap(),
                );
                for (i, (g, w)) in g.iter().zip(&w).enumerate() {
                    for k in 0..4 {
                        assert!((g[k] - w[k]).abs() <= 0.01, "detection {i}: {g:?} vs {w:?}");
                    }
                    assert!((g[4] - w[4]).abs() <= 1e-4, "detection {i}: {g:?} vs {w:?}");
                }
            }
            "detection_labels" => assert_eq!(
                got.to_vec1::<i64>().unwrap(),
                want.to_vec1::<i64>().unwrap()
            ),
            n if n.starts_with("backbone.") || n.starts_with("neck.") || n.starts_with("head.") => {
                rel(1e-4)
            }
            // Candidates: same count (checked by the shape); their order
            // and values are the parity test's business.
            _ => {}
        }
    }
    assert_no_temporary_files(&dir);
}

fn assert_no_temporary_files(dir: &Path) {
    let leftovers: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert!(
        leftovers
            .iter()
            .all(|n| !n.to_string_lossy().contains(".tmp")),
        "temporary files left: {leftovers:?}"
    );
}

#[test]
fn detect_options_change_the_result() {
    let dir = common::tmpdir("detect-opts");
    let img = tiny("image.png");
    let count = |extra: &[&str]| {
        let json = dir.join("o.json");
        let mut a = vec![
            "--weights",
            s(weights()),
            "--image",
            s(&img),
            "--json",
            s(&json),
        ];
        a.extend_from_slice(extra);
        let o = run(&a, &dir);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        let labels: Vec<i64> = j["detections"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d["label"].as_i64().unwrap())
            .collect();
        labels
    };
    // Global vote: at most one instance per class.
    let g = count(&["--fusion", "global-vote"]);
    let mut u = g.clone();
    u.sort();
    u.dedup();
    assert_eq!(u.len(), g.len(), "global vote repeats a class: {g:?}");
    assert!(!g.is_empty());
    // A threshold above every score leaves nothing.
    assert!(count(&["--score-thr", "0.9999"]).len() < 100);
    assert_eq!(count(&["--fusion", "nms"]).len(), 100);
}

fn assert_fails(args: &[&str], dir: &Path, needle: &str, outputs: &[&Path]) {
    let o = run(args, dir);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "expected failure for {args:?}");
    assert!(
        err.contains(needle),
        "error for {args:?} should mention `{needle}`:\n{err}"
    );
    assert!(!err.contains("panicked"), "panic for {args:?}:\n{err}");
    for p in outputs {
        assert!(!p.exists(), "{} written despite the error", p.display());
    }
    assert_no_temporary_files(dir);
}

#[test]
fn bad_inputs_give_clear_errors_and_no_output() {
    let dir = common::tmpdir("detect-bad");
    let (json, png) = outputs(&dir);
    let outs = ["--json", s(&json), "--out", s(&png)];
    let all = [json.as_path(), png.as_path()];
    let w = s(weights());
    // `--weights W --image I EXTRA… --json … --out …` must fail
    // mentioning `needle`, with no output written.
    let bad = |weights: &str, image: &str, extra: &[&str], needle: &str| {
        let mut args = vec!["--weights", weights, "--image", image];
        args.extend_from_slice(extra);
        args.extend_from_slice(&outs);
        assert_fails(&args, &dir, needle, &all);
    };

    // Missing image.
    let missing = dir.join("no-such.png");
    bad(w, s(&missing), &[], "no-such.png");
    // Unreadable image: text with a .png name.
    let fake = dir.join("fake.png");
    std::fs::write(&fake, b"this is not an image").unwrap();
    bad(w, s(&fake), &[], "fake.png");
    // Empty (zero-byte) image file.
    let empty = dir.join("empty.png");
    std::fs::write(&empty, b"").unwrap();
    bad(w, s(&empty), &[], "empty.png");
    // Safetensors without our metadata (the reference tensors).
    let refst = tiny("reference.safetensors");
    let img = tiny("image.png");
    bad(s(&refst), s(&img), &[], "radet-convert");
    // A checkpoint instead of safetensors.
    let pth = tiny("checkpoint.pth");
    bad(s(&pth), s(&img), &[], "checkpoint.pth");
    // Bad option values.
    bad(w, s(&img), &["--score-thr", "1.5"], "score-thr");
    bad(w, s(&img), &["--fusion", "mean"], "fusion");
    // An output directory that does not exist: nothing half-written elsewhere.
    let o = run(
        &[
            "--weights",
            w,
            "--image",
            s(&img),
            "--json",
            s(&dir.join("nodir/x.json")),
        ],
        &dir,
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("x.json"));
}

#[test]
fn library_rejects_empty_images_and_bad_tensors() {
    let det = Detector::load(weights(), &Device::Cpu).unwrap();
    let empty = image::DynamicImage::new_rgb8(0, 0);
    let e = det.detect(&empty).unwrap_err().to_string();
    assert!(e.to_lowercase().contains("empty"), "{e}");
    let e = det
        .detect_batch(&[image::DynamicImage::new_rgb8(32, 32), empty])
        .unwrap_err();
    assert!(e.to_string().to_lowercase().contains("empty"), "{e}");
    let x =
        candle_core::Tensor::zeros((1, 4, 64, 64), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(det
        .forward(&x)
        .unwrap_err()
        .to_string()
        .contains("4 channels"));
    let e = Detector::load(tiny("reference.safetensors"), &Device::Cpu).unwrap_err();
    assert!(e.to_string().contains("reference.safetensors"), "{e}");
}

#[test]
fn one_detector_from_many_threads() {
    let det = std::sync::Arc::new(Detector::load(weights(), &Device::Cpu).unwrap());
    let img = candle_radet::preprocess::load_image(tiny("image.png")).unwrap();
    let small = image::imageops::thumbnail(&img, 150, 100);
    let small = image::DynamicImage::ImageRgba8(small);
    let want = det.detect(&small).unwrap();
    let hs: Vec<_> = (0..3)
        .map(|_| {
            let (det, small) = (det.clone(), small.clone());
            std::thread::spawn(move || det.detect(&small).unwrap())
        })
        .collect();
    for h in hs {
        assert_eq!(h.join().unwrap(), want);
    }
    for d in &want {
        assert!(
            d.bbox[0] >= 0.0 && d.bbox[2] <= 150.001 && d.bbox[1] >= 0.0 && d.bbox[3] <= 100.001,
            "{d:?}"
        );
    }
}

fn status_mb(key: &str) -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = s.lines().find(|l| l.starts_with(key)).unwrap();
    line.split_whitespace()
        .nth(1)
        .unwrap()
        .parse::<f64>()
        .unwrap()
        / 1024.0
}

/// The load test: 1,000 detections on one shared `Detector` from four
/// threads with stable memory. The network is the full-size official R50
/// (316 tensors, 32.2 M parameters, seeded random weights, 21 classes) so the
/// weights and activations are those of a real model; the test input is
/// resized to 320x240 (half the official 640x480) and the candidate threshold
/// lowered to 0.005 so that every image goes through a full top-k, decode and
/// fusion, to keep 1,000 forwards within minutes on 2 cores. Four images of
/// different sizes and aspect ratios (three padded shapes) are detected in
/// rotation; every result must equal that image's first, single-threaded
/// result. Memory: VmRSS/VmHWM after the first 10 detections (warm-up: every
/// thread has run) and after 1,000, plus VmRSS sampled every 250 ms; fails if
/// the peak grows by more than 150 MB after warm-up or the resident size
/// trends upwards (the highest sample of the last 500 images above the highest
/// of images 10-500 by more than 64 MB): a leak of ~150 KB per image fails.
/// Slow (10-30 min on a shared 2-core machine), so not in the default suite:
/// `cargo test --release --test detector -- --ignored --nocapture load_`.
#[test]
#[ignore]
fn load_1000_detections_from_threads() {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::sync::{Arc, Mutex};
    use std::time::{Duration, Instant};

    const THREADS: usize = 4;
    let classes = (0..21).map(|i| format!("obj_{i:02}")).collect();
    let mut det = Detector::random(candle_radet::Config::r50(classes), 5, &Device::Cpu).unwrap();
    det.test_config_mut().input_size = (320, 240);
    det.set_score_thr(0.005);
    let det = Arc::new(det);
    let photo = candle_radet::preprocess::load_image(tiny("image.png")).unwrap();
    let pattern = |w: u32, h: u32| {
        image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(w, h, |x, y| {
            let v = (x * 7 + y * 13) ^ (x * y);
            image::Rgb([(v % 251) as u8, (x % 256) as u8, (y * 3 % 256) as u8])
        }))
    };
    let imgs = Arc::new(vec![
        photo,
        pattern(640, 480),
        pattern(480, 640),
        pattern(1280, 720),
    ]);
    let t = Instant::now();
    let want: Arc<Vec<_>> = Arc::new(imgs.iter().map(|i| det.detect(i).unwrap()).collect());
    let per_image: Vec<usize> = want.iter().map(Vec::len).collect();
    assert!(per_image.iter().all(|&n| n > 0), "{per_image:?}");
    eprintln!(
        "reference detections {per_image:?} in {:.1} s",
        t.elapsed().as_secs_f64()
    );

    let done = Arc::new(AtomicUsize::new(0));
    let samples = Arc::new(Mutex::new(Vec::<(usize, f64)>::new()));
    let run_until = |target: usize| {
        let stop = Arc::new(AtomicBool::new(false));
        let sampler = {
            let (done, samples, stop) = (done.clone(), samples.clone(), stop.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::SeqCst) {
                    let n = done.load(Ordering::SeqCst).min(target);
                    samples.lock().unwrap().push((n, status_mb("VmRSS:")));
                    std::thread::sleep(Duration::from_millis(250));
                }
            })
        };
        let hs: Vec<_> = (0..THREADS)
            .map(|_| {
                let (det, imgs, want, done) =
                    (det.clone(), imgs.clone(), want.clone(), done.clone());
                std::thread::spawn(move || loop {
                    let i = done.fetch_add(1, Ordering::SeqCst);
                    if i >= target {
                        break;
                    }
                    let k = i % imgs.len();
                    assert_eq!(det.detect(&imgs[k]).unwrap(), want[k], "detection {i}");
                })
            })
            .collect();
        for h in hs {
            h.join().unwrap();
        }
        stop.store(true, Ordering::SeqCst);
        sampler.join().unwrap();
        done.store(target, Ordering::SeqCst);
    };
    let t = Instant::now();
    run_until(10);
    let (hwm10, rss10) = (status_mb("VmHWM:"), status_mb("VmRSS:"));
    eprintln!(
        "10 detections in {:.1} s: VmHWM {hwm10:.0} MB, VmRSS {rss10:.0} MB",
        t.elapsed().as_secs_f64()
    );
    run_until(1000);
    let (hwm1000, rss1000) = (status_mb("VmHWM:"), status_mb("VmRSS:"));
    let secs = t.elapsed().as_secs_f64();
    let samples = samples.lock().unwrap();
    let max_in = |lo: usize, hi: usize| {
        samples
            .iter()
            .filter(|(n, _)| (lo..hi).contains(n))
            .map(|&(_, r)| r)
            .fold(0.0f64, f64::max)
    };
    let (early, late) = (max_in(10, 500), max_in(500, 1001));
    let curve: Vec<String> = (1..=10)
        .map(|k| {
            format!(
                "{}",
                max_in((k - 1) * 100, k * 100 + usize::from(k == 10)).round()
            )
        })
        .collect();
    eprintln!(
        "1000 detections ({THREADS} threads) in {secs:.1} s ({:.2} images/s): VmHWM {hwm10:.0} MB after 10, {hwm1000:.0} MB after 1000; VmRSS {rss10:.0} / {rss1000:.0} MB; max VmRSS per 100 images [{}] MB; images 10-500 max {early:.0} MB, 500-1000 max {late:.0} MB ({} samples)",
        1000.0 / secs,
        curve.join(", "),
        samples.len()
    );
    assert!(samples.len() >= 10, "too few RSS samples");
    assert!(
        hwm1000 <= hwm10 + 150.0,
        "peak memory grew after warm-up: {hwm10:.0} → {hwm1000:.0} MB"
    );
    assert!(
        late <= early + 64.0,
        "resident memory trends upwards: max {early:.0} MB over images 10-500, {late:.0} MB over 500-1000"
    );
}

/// The backbone writes residual sums over buffers it owns (the shortcut's
/// output, or the previous block's): the caller's input must be untouched,
/// and a second call on the same input must give bit-identical features.
#[test]
fn features_leave_the_input_alone_and_repeat_exactly() {
    use candle_core::Tensor;
    let cfg = candle_radet::Config::with_widths(50, 16, 64, vec!["a".into(); 3]);
    let det = Detector::random(cfg, 3, &Device::Cpu).unwrap();
    let x = Tensor::randn(0f32, 1.0, (1, 3, 96, 128), &Device::Cpu).unwrap();
    let before: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
    let flat = |ts: &[Tensor]| -> Vec<Vec<f32>> {
        ts.iter()
            .map(|t| t.flatten_all().unwrap().to_vec1().unwrap())
            .collect()
    };
    let (c1, p1) = det.model().features(&x).unwrap();
    let (f1, q1) = (flat(&c1), flat(&p1));
    let (c2, p2) = det.model().features(&x).unwrap();
    assert_eq!(before, x.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    // The first call's tensors did not change when the second ran.
    assert_eq!(f1, flat(&c1));
    assert_eq!(q1, flat(&p1));
    assert_eq!(f1, flat(&c2));
    assert_eq!(q1, flat(&p2));
}

/// The backbone's speed knobs change no bit of its features: chaining a
/// block's last conv with the next block's first conv band by band
/// (`KernelOptions::chain`), and im2col bands sized to their panel
/// (`KernelOptions::panel_bands`), against running each conv alone with
/// bands of the default size. The input is large enough for layers 1-2 to
/// be cut into bands (which is where both apply), and the features are
/// compared with those of one thread too, where nothing is banded (the
/// batch path runs so).
#[test]
fn backbone_knobs_and_threads_give_the_same_bits() {
    use candle_core::Tensor;
    use candle_radet::kernels::KernelOptions;
    let cfg = candle_radet::Config::with_widths(50, 16, 64, vec!["a".into(); 3]);
    let build = |opts: KernelOptions| {
        Detector::random_builder(cfg.clone(), 4)
            .kernel_options(opts)
            .build()
            .unwrap()
    };
    let x = Tensor::randn(0f32, 1.0, (1, 3, 256, 352), &Device::Cpu).unwrap();
    let run = |det: &Detector| -> Vec<Vec<u32>> {
        let c = det.install(|| det.model().backbone.forward(&x)).unwrap();
        c.iter()
            .map(|t| {
                let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
                v.iter().map(|v| v.to_bits()).collect()
            })
            .collect()
    };
    let want = run(&build(KernelOptions::default()));
    let opts = |chain, panel_bands| KernelOptions {
        chain,
        panel_bands,
        ..Default::default()
    };
    let one = KernelOptions {
        threads: Some(1),
        ..Default::default()
    };
    for (label, got) in [
        ("chain off", run(&build(opts(false, true)))),
        ("panel bands off", run(&build(opts(true, false)))),
        ("both off", run(&build(opts(false, false)))),
        ("one thread", run(&build(one))),
    ] {
        for (l, (g, w)) in got.iter().zip(&want).enumerate() {
            let differ = g.iter().zip(w).filter(|(a, b)| a != b).count();
            assert_eq!(
                differ,
                0,
                "{label}: C{} differs in {differ} of {}",
                l + 2,
                w.len()
            );
        }
    }
}
