//! Atomic file writes: a reader sees the old file or the whole new one,
//! never a part, and a failed or interrupted write leaves no output.
//!
//! The data goes to a hidden temporary file next to the target
//! (`.<name>.tmp-<pid>`, see [`temp_path`]), is synced to disk, and is then
//! renamed over the target; the directory is synced so the rename itself
//! survives a crash. On error the temporary file is removed. A process killed
//! mid-write (SIGKILL, power loss) can leave its temporary file behind; its
//! name carries the writer's pid so that cleanup can tell whose it is
//! (`radet_convert::remove_stale_temp_files`).
//!
//! ```no_run
//! use std::io::Write;
//! candle_radet::fsutil::write_atomic("out/result.json".as_ref(), |w| {
//!     w.write_all(b"[]")
//! })?;
//! candle_radet::fsutil::write_bytes_atomic("out/other.json".as_ref(), b"{}")?;
//! # Ok::<(), candle_radet::Error>(())
//! ```

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The temporary file process `pid` writes `path` through:
/// `.<name>.tmp-<pid>` in the same directory (so the rename never crosses
/// file systems).
pub fn temp_path(path: &Path, pid: u32) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    path.with_file_name(format!(".{name}.tmp-{pid}"))
}

/// Writes `path` atomically with `write`, which gets a buffered writer on
/// the temporary file (it also implements `Seek`, for encoders that need
/// it). The temporary file is created new: if one of this process's name
/// already exists (a concurrent write of the same path from another thread)
/// the call fails instead of sharing it.
///
/// Errors name the file: the temporary one if writing or syncing failed,
/// `path` if the rename did. `path` is untouched on any error.
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<()> {
    if path.file_name().is_none() {
        return Err(Error::InvalidArgument(format!(
            "{}: not a file path",
            path.display()
        )));
    }
    let tmp = temp_path(path, std::process::id());
    let written = (|| -> std::io::Result<()> {
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()
    })();
    if let Err(e) = written {
        // `create_new` failing means the file is not ours: leave it.
        if e.kind() != std::io::ErrorKind::AlreadyExists {
            let _ = std::fs::remove_file(&tmp);
        }
        return Err(Error::io(&tmp, e));
    }
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    // Make the rename itself durable (best effort: not every platform can
    // open a directory).
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// [`write_atomic`] of a byte buffer.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |w| w.write_all(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("radet-fsutil-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn entries(d: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn writes_and_replaces_leaving_no_temporary_file() {
        let d = dir("ok");
        let p = d.join("a.json");
        write_bytes_atomic(&p, b"first").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"first");
        write_atomic(&p, |w| {
            w.write_all(b"sec")?;
            w.write_all(b"ond")
        })
        .unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert_eq!(entries(&d), ["a.json"]);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_failed_write_keeps_the_old_file_and_removes_the_temporary_one() {
        let d = dir("fail");
        let p = d.join("a.bin");
        std::fs::write(&p, b"old").unwrap();
        let e = write_atomic(&p, |w| {
            w.write_all(b"half of it")?;
            Err(std::io::Error::other("encoder gave up"))
        })
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("encoder gave up") && e.contains(".a.bin.tmp-"),
            "{e}"
        );
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        assert_eq!(entries(&d), ["a.bin"]);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn errors_name_the_file_and_touch_nothing() {
        let d = dir("err");
        // A missing directory: the error names the temporary file's path.
        let p = d.join("no-such-dir/x.json");
        let e = write_bytes_atomic(&p, b"x").unwrap_err().to_string();
        assert!(e.contains("no-such-dir"), "{e}");
        // A directory as the target: the rename fails, nothing is left.
        std::fs::create_dir(d.join("sub")).unwrap();
        std::fs::write(d.join("sub/keep"), b"k").unwrap();
        let e = write_bytes_atomic(&d.join("sub"), b"x")
            .unwrap_err()
            .to_string();
        assert!(e.contains("sub"), "{e}");
        assert_eq!(entries(&d), ["sub"]);
        assert_eq!(entries(&d.join("sub")), ["keep"]);
        // No file name at all.
        assert!(write_bytes_atomic(Path::new("/"), b"x").is_err());
        // Someone else's temporary file of our name is not overwritten.
        let p = d.join("b.json");
        let theirs = temp_path(&p, std::process::id());
        std::fs::write(&theirs, b"theirs").unwrap();
        assert!(write_bytes_atomic(&p, b"x").is_err());
        assert_eq!(std::fs::read(&theirs).unwrap(), b"theirs");
        assert!(!p.exists());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn temp_path_is_hidden_next_to_the_target() {
        assert_eq!(
            temp_path(Path::new("w/x.safetensors"), 42),
            Path::new("w/.x.safetensors.tmp-42")
        );
        assert_eq!(temp_path(Path::new("x"), 7), Path::new(".x.tmp-7"));
    }
}
