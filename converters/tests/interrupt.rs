//! The converter as a process: an interrupted run (the process aborts
//! half-way through writing, like a kill) leaves no output, and no temporary
//! file either once it is signalled or the next run has cleaned up.

use std::path::PathBuf;

fn fixtures() -> PathBuf {
    if let Ok(p) = std::env::var("RADET_FIXTURES") {
        return PathBuf::from(p);
    }
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/fixtures"
    ))
}

/// Killing the converter mid-write leaves no output and an intact input.
#[test]
fn interrupted_conversion_leaves_no_output() {
    let dir = std::env::temp_dir().join(format!("radet-convert-abort-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("o.safetensors");
    let input = fixtures().join("radet-tiny/checkpoint.pth");
    let before = std::fs::read(&input).unwrap();
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_radet-convert"))
        .arg(&input)
        .arg(&out)
        .env("RADET_WRITE_FAILPOINT", "abort")
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(!status.success());
    assert!(!out.exists(), "an interrupted run left {}", out.display());
    assert_eq!(std::fs::read(&input).unwrap(), before);
    // The partial data stayed in a hidden temporary file, half written.
    let tmp: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().contains(".tmp-"))
        .collect();
    assert_eq!(tmp.len(), 1, "{tmp:?}");
    let stale = tmp[0].clone();
    // It is named after the dead process; the next run removes it (and only
    // it: a live process's file and look-alike names stay).
    let live = radet_convert::temp_path(&out, std::process::id());
    std::fs::write(&live, b"a conversion running now").unwrap();
    let other = dir.join(".o.safetensors.tmp-12x");
    std::fs::write(&other, b"not ours").unwrap();
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_radet-convert"))
        .arg(&input)
        .arg(&out)
        .output()
        .unwrap();
    assert!(run.status.success(), "{run:?}");
    assert!(!stale.exists(), "{} was not cleaned up", stale.display());
    let said = String::from_utf8_lossy(&run.stdout);
    assert!(
        said.contains(&format!("removed {}", stale.display())),
        "{said}"
    );
    assert!(live.exists() && other.exists());
    candle_radet::weights::check(&out).unwrap();
    std::fs::remove_file(&live).unwrap();
    std::fs::remove_file(&other).unwrap();
    std::fs::remove_file(&out).unwrap();
    // An existing output survives an interrupted --force run untouched.
    std::fs::write(&out, b"previous").unwrap();
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_radet-convert"))
        .arg(&input)
        .arg(&out)
        .arg("--force")
        .env("RADET_WRITE_FAILPOINT", "abort")
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(!status.success());
    assert_eq!(std::fs::read(&out).unwrap(), b"previous");
}

/// SIGTERM, SIGINT or SIGHUP mid-write: the converter removes its temporary
/// file and dies of the signal; no output appears, an old output survives.
#[cfg(unix)]
#[test]
fn signalled_conversion_removes_its_temporary_file() {
    use std::os::unix::process::ExitStatusExt;
    use std::time::{Duration, Instant};

    let dir = std::env::temp_dir().join(format!("radet-convert-signal-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let input = fixtures().join("radet-tiny/checkpoint.pth");
    for (sig, force) in [
        (libc::SIGTERM, false),
        (libc::SIGINT, false),
        (libc::SIGHUP, true),
    ] {
        let out = dir.join("o.safetensors");
        if force {
            std::fs::write(&out, b"previous").unwrap();
        }
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_radet-convert"));
        cmd.arg(&input)
            .arg(&out)
            .env("RADET_WRITE_FAILPOINT", "stall");
        if force {
            cmd.arg("--force");
        }
        let mut child = cmd.stdout(std::process::Stdio::null()).spawn().unwrap();
        let tmp = radet_convert::temp_path(&out, child.id());
        // Wait until the writer is stalled half-way: the file holds data.
        let t0 = Instant::now();
        while std::fs::metadata(&tmp).map(|m| m.len()).unwrap_or(0) < 1024 {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "no temporary file {}",
                tmp.display()
            );
            assert!(
                child.try_wait().unwrap().is_none(),
                "converter exited early"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        // SAFETY: signalling our own child.
        assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, sig) }, 0);
        let status = child.wait().unwrap();
        assert_eq!(status.signal(), Some(sig), "{status:?}");
        assert!(!tmp.exists(), "signal {sig} left {}", tmp.display());
        if force {
            assert_eq!(std::fs::read(&out).unwrap(), b"previous");
            std::fs::remove_file(&out).unwrap();
        } else {
            assert!(!out.exists());
        }
    }
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
    std::fs::remove_dir_all(&dir).unwrap();
}
