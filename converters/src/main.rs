//! `radet-convert IN.pth OUT.safetensors`: official RADet checkpoint →
//! candle-radet safetensors (see `weights/README.md`).

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use radet_convert::{convert, ConvertOptions};

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Convert an official RADet (mmdetection) checkpoint to candle-radet safetensors"
)]
struct Args {
    /// The PyTorch checkpoint (.pth, zip or legacy format).
    input: PathBuf,
    /// The safetensors file to write.
    output: PathBuf,
    /// BOP dataset: class names and category ids when the checkpoint has none.
    #[arg(long, value_parser = ["lmo", "tless", "tudl", "icbin", "itodd", "hb", "ycbv"])]
    dataset: Option<String>,
    /// Class names, comma separated, overriding the checkpoint's.
    #[arg(long, value_delimiter = ',')]
    classes: Option<Vec<String>>,
    /// Write F16 weights instead of F32.
    #[arg(long)]
    half: bool,
    /// Overwrite an existing output.
    #[arg(long)]
    force: bool,
    /// Convert even if some weights are NaN or Inf.
    #[arg(long)]
    allow_nonfinite: bool,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let opts = ConvertOptions {
        dataset: args.dataset,
        classes: args.classes,
        half: args.half,
        force: args.force,
        allow_nonfinite: args.allow_nonfinite,
    };
    // Ctrl-C / kill during the write: remove our temporary file, then die of
    // the signal as usual (a SIGKILL'd run's file is removed by the next run).
    #[cfg(unix)]
    signals::remove_on_signal(&radet_convert::temp_path(&args.output, std::process::id()));
    let summary = convert(&args.input, &args.output, &opts).with_context(|| {
        format!(
            "converting {} to {}",
            args.input.display(),
            args.output.display()
        )
    })?;
    println!("{summary}");
    Ok(())
}

#[cfg(unix)]
mod signals {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    use std::path::Path;
    use std::sync::OnceLock;

    static TEMP: OnceLock<CString> = OnceLock::new();

    /// Only async-signal-safe calls: unlink, signal, raise.
    extern "C" fn on_signal(sig: libc::c_int) {
        if let Some(p) = TEMP.get() {
            // SAFETY: a NUL-terminated path that lives for the whole process.
            unsafe { libc::unlink(p.as_ptr()) };
        }
        // SAFETY: restore the default action and re-raise, so the exit
        // status says "killed by <sig>" as without the handler.
        unsafe {
            libc::signal(sig, libc::SIG_DFL);
            libc::raise(sig);
        }
    }

    /// On SIGINT, SIGTERM or SIGHUP, unlink `temp` (it is named after our
    /// pid, so it is ours; after the rename it no longer exists).
    pub fn remove_on_signal(temp: &Path) {
        let Ok(c) = CString::new(temp.as_os_str().as_bytes()) else {
            return;
        };
        if TEMP.set(c).is_err() {
            return;
        }
        let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
            // SAFETY: installing a handler that only makes signal-safe calls.
            unsafe { libc::signal(sig, handler) };
        }
    }
}
