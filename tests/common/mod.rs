//! Shared test helpers.
#![allow(dead_code)]

use std::path::PathBuf;

/// The official code's outputs kept in the repository (`tests/fixtures`, see
/// its README); override with `RADET_FIXTURES`.
pub fn fixtures() -> PathBuf {
    if let Ok(p) = std::env::var("RADET_FIXTURES") {
        return PathBuf::from(p);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// A fresh temporary directory for one test.
pub fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("radet-test-{}-{}", name, std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `target/<profile>/examples/<name>`, next to this test's `deps/` directory.
/// Built with cargo once per test process (`cargo test` builds examples, but
/// `cargo test --test X` does not; an up-to-date build is a no-op).
pub fn example_bin(name: &str) -> PathBuf {
    use std::collections::HashSet;
    use std::sync::Mutex;
    static BUILT: Mutex<Option<HashSet<String>>> = Mutex::new(None);
    let exe = std::env::current_exe().unwrap();
    let profile_dir = exe.parent().unwrap().parent().unwrap().to_path_buf();
    let mut built = BUILT.lock().unwrap_or_else(|e| e.into_inner());
    if built
        .get_or_insert_with(HashSet::new)
        .insert(name.to_string())
    {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = std::process::Command::new(cargo);
        cmd.current_dir(env!("CARGO_MANIFEST_DIR"))
            .args(["build", "--quiet", "--example", name]);
        if profile_dir.file_name().is_some_and(|n| n == "release") {
            cmd.arg("--release");
        }
        let st = cmd.status().expect("running cargo build --example");
        assert!(st.success(), "cargo build --example {name} failed");
    }
    profile_dir
        .join("examples")
        .join(format!("{name}{}", std::env::consts::EXE_SUFFIX))
}

/// Runs `examples/<name>` with `args` and returns its output.
pub fn run_example<S: AsRef<std::ffi::OsStr>>(name: &str, args: &[S]) -> std::process::Output {
    let bin = example_bin(name);
    std::process::Command::new(&bin)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("running {}: {e}", bin.display()))
}

/// Largest |x| of a tensor (as f32).
pub fn max_abs(t: &candle_core::Tensor) -> f32 {
    t.to_dtype(candle_core::DType::F32)
        .and_then(|t| t.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
        .expect("max |x|")
}

/// Largest |a − b| of two tensors of the same shape (as f32).
pub fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shape");
    let f = |t: &candle_core::Tensor| t.to_dtype(candle_core::DType::F32).expect("to f32");
    max_abs(&(f(a) - f(b)).expect("a - b"))
}

/// All values of a tensor as f32.
pub fn f32s(t: &candle_core::Tensor) -> Vec<f32> {
    t.to_dtype(candle_core::DType::F32)
        .and_then(|t| t.flatten_all()?.to_vec1())
        .expect("tensor values")
}

/// A JSON list of `[x1, y1, x2, y2]` boxes.
pub fn json_boxes(v: &serde_json::Value) -> Vec<[f32; 4]> {
    v.as_array()
        .expect("a list of boxes")
        .iter()
        .map(|b| {
            let v: Vec<f32> = b
                .as_array()
                .expect("a box")
                .iter()
                .map(|x| x.as_f64().expect("a number") as f32)
                .collect();
            [v[0], v[1], v[2], v[3]]
        })
        .collect()
}
