//! `radet-convert IN.pth OUT.safetensors`: official RADet checkpoint →
//! candle-radet safetensors (see `weights/README.md`).

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use radet_convert::{convert_with_progress, ConvertOptions};

/// `--dataset`: the BOP datasets with official RADet checkpoints.
#[derive(Clone, Copy, Debug, ValueEnum)]
enum Dataset {
    Lmo,
    Tless,
    Tudl,
    Icbin,
    Itodd,
    Hb,
    Ycbv,
}

/// What the hidden `--interrupt-halfway` test hook does half-way through
/// writing the output.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Interrupt {
    /// Abort the process, like a SIGKILL: the temporary file stays.
    Abort,
    /// Wait until killed, so a test can send a signal mid-write.
    Stall,
}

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
    #[arg(long, value_enum)]
    dataset: Option<Dataset>,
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
    /// Test hook (the interrupt tests): stop half-way through the write.
    #[arg(long, value_enum, hide = true)]
    interrupt_halfway: Option<Interrupt>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let opts = ConvertOptions {
        dataset: args
            .dataset
            .and_then(|d| d.to_possible_value())
            .map(|v| v.get_name().to_string()),
        classes: args.classes,
        half: args.half,
        force: args.force,
        allow_nonfinite: args.allow_nonfinite,
    };
    // Ctrl-C / kill during the write: remove our temporary file, then die of
    // the signal as usual (a SIGKILL'd run's file is removed by the next run).
    #[cfg(unix)]
    signals::remove_on_signal(&radet_convert::temp_path(&args.output, std::process::id()));
    let interrupt = args.interrupt_halfway;
    let progress = |done: usize, total: usize| {
        if let Some(how) = interrupt.filter(|_| done == total / 2) {
            if how == Interrupt::Abort {
                std::process::abort();
            }
            loop {
                std::thread::sleep(std::time::Duration::from_secs(1));
            }
        }
        Ok(())
    };
    let summary =
        convert_with_progress(&args.input, &args.output, &opts, progress).with_context(|| {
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
