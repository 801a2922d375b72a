//! End to end: `synth` a tiny split, `train` on it (with validation AP),
//! `detect` with the result, and a run killed with SIGKILL then `--resume`d
//! on another thread count logs the same losses and saves the same model as
//! an uninterrupted one.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn objects_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/objects")
}

fn synth(root: &Path) {
    let o = common::run_example(
        "synth",
        &[
            "--objects".as_ref(),
            objects_dir().as_os_str(),
            "--background".as_ref(),
            "procedural".as_ref(),
            "--out".as_ref(),
            root.as_os_str(),
            "--split".as_ref(),
            "train".as_ref(),
            "--images".as_ref(),
            "8".as_ref(),
            "--size".as_ref(),
            "160x120".as_ref(),
            "--objects-per-image".as_ref(),
            "2..3".as_ref(),
        ],
    );
    assert!(
        o.status.success(),
        "synth: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn train_args(data: &Path, out: &Path, iters: u64) -> Vec<String> {
    [
        "--data",
        data.to_str().unwrap(),
        "--split",
        "train",
        "--preset",
        "small",
        "--sampling",
        "mask",
        "--iters",
        &iters.to_string(),
        "--batch",
        "2",
        "--size",
        "160x120",
        "--test-size",
        "200x150",
        "--zoom",
        "0.8,1.25",
        "--threads",
        "1",
        "--checkpoint-every",
        "2",
        "--val-data",
        data.to_str().unwrap(),
        "--val-split",
        "train",
        "--eval-every",
        "3",
        "--val-images",
        "4",
        "--out",
        out.to_str().unwrap(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

/// (iter, loss_cls, loss_bbox, loss_iou) of every line, checking the fields.
fn read_log(run: &Path) -> Vec<(u64, f64, f64, f64)> {
    let text = std::fs::read_to_string(run.join("log.jsonl")).unwrap();
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            for k in [
                "lr",
                "loss_cls",
                "loss_bbox",
                "loss_iou",
                "grad_norm",
                "images_per_s",
            ] {
                assert!(v[k].as_f64().is_some_and(f64::is_finite), "{k} in {l}");
            }
            (
                v["iter"].as_u64().unwrap(),
                v["loss_cls"].as_f64().unwrap(),
                v["loss_bbox"].as_f64().unwrap(),
                v["loss_iou"].as_f64().unwrap(),
            )
        })
        .collect()
}

#[test]
fn synth_train_detect_resume() {
    let root = common::tmpdir("train-e2e");
    let data = root.join("synth");
    synth(&data);
    let iters = 6;

    // Uninterrupted.
    let full = root.join("full");
    let o = common::run_example("train", &train_args(&data, &full, iters));
    assert!(
        o.status.success(),
        "train: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    for f in ["model.safetensors", "last.safetensors", "curves.png"] {
        assert!(full.join(f).is_file(), "{f}");
    }
    image::open(full.join("curves.png")).unwrap();
    let log_full = read_log(&full);
    // Validation AP at the evaluation steps (iterations 2 and 5), in [0, 1].
    let text = std::fs::read_to_string(full.join("log.jsonl")).unwrap();
    let evals: Vec<u64> = text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| {
            ["val_ap", "val_ap50"]
                .iter()
                .all(|k| v[*k].as_f64().is_some_and(|a| (0.0..=1.0).contains(&a)))
        })
        .map(|v| v["iter"].as_u64().unwrap())
        .collect();
    assert_eq!(evals, [2, 5]);
    assert_eq!(
        log_full.iter().map(|l| l.0).collect::<Vec<_>>(),
        (0..iters).collect::<Vec<_>>()
    );

    // The checkpoint is not a model, and says so.
    let Err(e) = candle_radet::detector::Detector::load(
        full.join("last.safetensors"),
        &candle_core::Device::Cpu,
    ) else {
        panic!("a checkpoint loaded as a model");
    };
    assert!(
        matches!(e, candle_radet::Error::TrainingCheckpoint { .. }),
        "{e}"
    );

    // The model names the synth classes with their BOP ids.
    let cfg = candle_radet::weights::read_config(&full.join("model.safetensors")).unwrap();
    assert_eq!(cfg.classes, ["logo_disc", "coffee_cup", "gold_coin"]);
    assert_eq!(cfg.category_ids, Some(vec![1, 2, 6]));
    // ... and runs at the size `--test-size` asked for.
    assert_eq!(cfg.test.input_size, (200, 150));
    let json = root.join("det.json");
    let img = data.join("train/000000/rgb/000000.png");
    let o = common::run_example(
        "detect",
        &[
            "--weights".as_ref(),
            full.join("model.safetensors").as_os_str(),
            "--image".as_ref(),
            img.as_os_str(),
            "--score-thr".as_ref(),
            "0".as_ref(),
            "--json".as_ref(),
            json.as_os_str(),
        ],
    );
    assert!(
        o.status.success(),
        "detect: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let dets: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let dets = dets["detections"].as_array().unwrap();
    assert!(!dets.is_empty());
    for d in dets {
        let c = d["class"].as_str().unwrap();
        assert!(cfg.classes.iter().any(|n| n == c), "{c}");
    }

    // Killed after the checkpoint at iteration 2, then resumed with another
    // thread count: the same losses and the same model, bit for bit.
    let cut = root.join("cut");
    let mut child = Command::new(common::example_bin("train"))
        .args(train_args(&data, &cut, iters))
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        let done = std::fs::read_to_string(cut.join("log.jsonl"))
            .map(|t| t.lines().count())
            .unwrap_or(0);
        if done >= 3 && cut.join("last.safetensors").is_file() {
            break;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "run ended before the kill"
        );
        assert!(t0.elapsed() < Duration::from_secs(120), "no checkpoint");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let mut args = train_args(&data, &cut, iters);
    let t = args.iter().position(|a| a == "--threads").unwrap();
    args[t + 1] = "2".into();
    args.push("--resume".into());
    let o = common::run_example("train", &args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "resume: {err}");
    assert!(err.contains("resumed at iteration"), "{err}");
    assert_eq!(read_log(&cut), log_full);
    assert!(
        std::fs::read(cut.join("model.safetensors")).unwrap()
            == std::fs::read(full.join("model.safetensors")).unwrap(),
        "the resumed 2-thread run saved another model than the 1-thread run"
    );
    let _ = std::fs::remove_dir_all(&root);
}
