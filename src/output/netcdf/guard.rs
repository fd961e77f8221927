//! Corrupt files must not crash or hang the readers: the faults of the netCDF stack, contained.
//!
//! A damaged results file (a flipped byte, a bad sector, a copy cut short) fails in three ways
//! inside the libraries the readers call, none of which is an error return:
//!
//! - the `netcdf` crate panics: several of its lookups `unwrap()` the C library's error (e.g.
//!   `File::attribute` on an attribute HDF5 cannot open, `Netcdf(-107)`);
//! - libhdf5 dereferences a damaged offset and the process is killed by SIGSEGV (the global
//!   heap that holds the strings: `H5HG_read` from `nc_get_vars_string`);
//! - libhdf5 loops without end (the same heap, reached from `nc_inq_var` through a variable's
//!   fill value).
//!
//! Panics are caught in-process ([`contained`]). Crashes and endless loops cannot be: every file
//! is first read by a child process ([`probe`]: the running executable, re-invoked with the
//! hidden subcommand `grainforce probe-netcdf FILE`, which calls [`probe_file`]) under a timeout
//! that grows with the file's size; a child killed by a signal, or still running at the timeout,
//! makes the file [`NetcdfError::Damaged`], and the reader never opens it. The probe is enabled by
//! the command line ([`enable_probe`]); the library used on its own (tests, other programs)
//! contains panics only, since the executable it runs in cannot be re-invoked as `grainforce`.
//!
//! A file is probed once per process (keyed by path, size and modification time), and the files
//! this process writes itself are not probed ([`trust`]): the readers of `merge` and `--resume`
//! open each file many times, one increment at a time.

use std::cell::Cell;
use std::collections::HashMap;
use std::io::Read;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Mutex, Once, OnceLock};
use std::time::{Duration, Instant, SystemTime};

use ::netcdf::types::NcVariableType;

use super::{NcStr, NetcdfError};

/// The hidden subcommand that runs [`probe_file`] in the child.
pub const PROBE_SUBCOMMAND: &str = "probe-netcdf";

/// The environment variable that overrides [`PROBE_BASE_TIMEOUT`], in seconds (tests use a short
/// one; a slow file system may need a longer one).
pub const PROBE_TIMEOUT_ENV: &str = "GRAINFORCE_PROBE_TIMEOUT";

/// The probe's timeout for an empty file; it adds one second per [`PROBE_BYTES_PER_SECOND`]. The
/// probe of a valid 8 MB results file takes 0.04 s (docs/robustness.md): the timeout is far
/// beyond what a sound file needs, and a hang costs that long before it is reported.
pub const PROBE_BASE_TIMEOUT: Duration = Duration::from_secs(10);

/// The slowest read rate the probe's timeout allows for, bytes per second.
pub const PROBE_BYTES_PER_SECOND: u64 = 5_000_000;

thread_local! {
    /// Depth of [`contained`] calls on this thread: the panic hook is silent inside one.
    static CONTAINING: Cell<usize> = const { Cell::new(0) };
}

/// Installs, once, a panic hook that stays silent for the panics [`contained`] turns into errors
/// (they are reported as such) and hands every other panic to the hook that was there before.
fn install_quiet_hook() {
    static HOOK: Once = Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if CONTAINING.with(|c| c.get()) == 0 {
                previous(info);
            }
        }));
    });
}

/// Runs `f`, which reads `path` through the `netcdf` crate, turning a panic inside it into
/// [`NetcdfError::Damaged`]. Why this is safe to go on from: the crate's own lock (hdf5's
/// `parking_lot` reentrant mutex) does not poison, our [`library_lock`](super::library_lock) is
/// held outside `f` (so unwinding never releases it poisoned), and the files `f` opened are closed
/// as the panic unwinds through them, before the error is returned.
pub(crate) fn contained<T>(path: &Path, f: impl FnOnce() -> Result<T, NetcdfError>) -> Result<T, NetcdfError> {
    install_quiet_hook();
    CONTAINING.with(|c| c.set(c.get() + 1));
    let res = catch_unwind(AssertUnwindSafe(f));
    CONTAINING.with(|c| c.set(c.get() - 1));
    match res {
        Ok(r) => r,
        Err(payload) => {
            let what = payload
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| payload.downcast_ref::<&str>().copied())
                .unwrap_or("a panic");
            Err(NetcdfError::Damaged {
                path: path.to_path_buf(),
                detail: format!("the netCDF library failed on it ({what})"),
            })
        }
    }
}

/// The executable the probe re-invokes; unset: no probe.
static PROBE_EXE: OnceLock<PathBuf> = OnceLock::new();

/// Files probed (or written by this process) and found sound: path → (size, modification time).
fn sound() -> &'static Mutex<HashMap<PathBuf, (u64, SystemTime)>> {
    static SOUND: OnceLock<Mutex<HashMap<PathBuf, (u64, SystemTime)>>> = OnceLock::new();
    SOUND.get_or_init(|| Mutex::new(HashMap::new()))
}

fn stamp(path: &Path) -> Option<(u64, SystemTime)> {
    let m = std::fs::metadata(path).ok()?;
    Some((m.len(), m.modified().ok()?))
}

/// Probe every results file in a child process, `exe probe-netcdf FILE`, before reading it in
/// this one. The command line calls this with `std::env::current_exe()`; `exe` must be a
/// `grainforce` binary.
pub fn enable_probe(exe: PathBuf) {
    let _ = PROBE_EXE.set(exe);
}

/// Records `path`, just written by this process, as sound: the readers do not probe it.
pub(crate) fn trust(path: &Path) {
    if PROBE_EXE.get().is_none() {
        return;
    }
    if let Some(s) = stamp(path) {
        sound().lock().unwrap_or_else(|p| p.into_inner()).insert(path.to_path_buf(), s);
    }
}

/// The probe's timeout for a file of `bytes`: [`PROBE_BASE_TIMEOUT`] (or the environment's
/// [`PROBE_TIMEOUT_ENV`]) plus one second per [`PROBE_BYTES_PER_SECOND`].
pub fn probe_timeout(bytes: u64) -> Duration {
    let base = std::env::var(PROBE_TIMEOUT_ENV)
        .ok()
        .and_then(|s| s.trim().parse::<f64>().ok())
        .filter(|s| !s.is_nan() && *s > 0.0)
        .map_or(PROBE_BASE_TIMEOUT, |s| Duration::try_from_secs_f64(s).unwrap_or(Duration::MAX));
    base.saturating_add(Duration::from_secs_f64(bytes as f64 / PROBE_BYTES_PER_SECOND as f64))
}

/// Checks, in a child process, that reading `path` neither crashes nor hangs the netCDF stack
/// (where [`enable_probe`] was called; otherwise does nothing). A file that does not exist, or
/// whose child cannot be started, is left to the reader's own error.
pub(crate) fn probe(path: &Path) -> Result<(), NetcdfError> {
    let Some(exe) = PROBE_EXE.get() else {
        return Ok(());
    };
    let Some(s) = stamp(path) else {
        return Ok(());
    };
    if sound().lock().unwrap_or_else(|p| p.into_inner()).get(path) == Some(&s) {
        return Ok(());
    }
    let damaged = |detail: String| NetcdfError::Damaged { path: path.to_path_buf(), detail };
    let Ok(mut child) = Command::new(exe)
        .arg(PROBE_SUBCOMMAND)
        .arg("--") // a file named `-x.nc` is not an option
        .arg(path)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
    else {
        return Ok(());
    };
    // Read stderr to its end while waiting (a child blocked on a full pipe would look like a
    // hang), keeping its last 64 KiB: the error is the last line.
    let mut pipe = child.stderr.take();
    let reader = std::thread::spawn(move || {
        const KEEP: usize = 64 * 1024;
        let mut kept: Vec<u8> = Vec::new();
        if let Some(p) = pipe.as_mut() {
            let mut buf = [0u8; 8192];
            while let Ok(n) = p.read(&mut buf) {
                if n == 0 {
                    break;
                }
                kept.extend_from_slice(&buf[..n]);
                if kept.len() > 2 * KEEP {
                    kept.drain(..kept.len() - KEEP);
                }
            }
        }
        String::from_utf8_lossy(&kept).into_owned()
    });
    let timeout = probe_timeout(s.0);
    let t0 = Instant::now();
    let mut pause = Duration::from_millis(1);
    let status = loop {
        match child.try_wait() {
            Ok(Some(st)) => break Some(st),
            Ok(None) if t0.elapsed() >= timeout => {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
            Ok(None) => {
                std::thread::sleep(pause);
                pause = (pause * 2).min(Duration::from_millis(20));
            }
            Err(_) => {
                let _ = child.kill();
                let _ = child.wait();
                return Ok(());
            }
        }
    };
    let stderr = reader.join().unwrap_or_default();
    let Some(status) = status else {
        return Err(damaged(format!(
            "the netCDF library did not finish reading it in {:.1} s (a damaged file can make it loop forever; if the file is sound and the file system this slow, raise {PROBE_TIMEOUT_ENV}, in seconds)",
            timeout.as_secs_f64()
        )));
    };
    if status.success() {
        sound().lock().unwrap_or_else(|p| p.into_inner()).insert(path.to_path_buf(), s);
        return Ok(());
    }
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = status.signal() {
            let name = match sig {
                11 => " (SIGSEGV)",
                7 => " (SIGBUS)",
                6 => " (SIGABRT)",
                9 => " (SIGKILL: out of memory?)",
                _ => "",
            };
            return Err(damaged(format!("the netCDF/HDF5 library crashed reading it, signal {sig}{name}")));
        }
    }
    // The child's own error (it names the file), e.g. not netCDF at all, or an error the library
    // returned: the file is not read here, since the child stopped there and did not look further.
    let message = stderr
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("error: "))
        .or_else(|| stderr.lines().rev().find(|l| !l.trim().is_empty()))
        .unwrap_or("")
        .trim();
    // The child's own finding that the file is damaged (a contained panic) is that error here.
    let prefix = format!("{}: damaged file: ", path.display());
    if let Some(rest) = message.strip_prefix(&prefix) {
        let detail = rest.split("; restore it from a copy").next().unwrap_or(rest);
        return Err(damaged(detail.to_string()));
    }
    match status.code() {
        Some(2) if !message.is_empty() => Err(NetcdfError::Probe { path: path.to_path_buf(), message: message.to_string() }),
        code => Err(damaged(format!(
            "the check of it in a child process failed (exit {}){}",
            code.map_or("?".to_string(), |c| c.to_string()),
            if message.is_empty() { String::new() } else { format!(": {message}") }
        ))),
    }
}

/// [`probe`] of each of `paths`, several at a time (each is a child process that mostly waits on
/// the disk); the first error, in the order of `paths`.
pub(crate) fn probe_files(paths: &[&Path]) -> Result<(), NetcdfError> {
    probe_each(paths).into_iter().collect()
}

/// [`probe`] of each of `paths`, several at a time; the outcome of each, in the order of `paths`.
pub fn probe_each(paths: &[&Path]) -> Vec<Result<(), NetcdfError>> {
    use rayon::prelude::*;
    if PROBE_EXE.get().is_none() {
        return paths.iter().map(|_| Ok(())).collect();
    }
    paths.par_iter().map(|p| probe(p)).collect()
}

/// What the child of [`probe`] does: opens `path` and reads what every crash and hang found in
/// damaged files touches — every global attribute, every variable's type, dimensions and
/// attributes (its fill value among them), and every value of every string variable (the
/// variables along `increment` one increment at a time, so that memory stays that of one
/// increment). All of these live in HDF5's object headers and global heap, where a flipped
/// byte makes the library crash or loop. The numeric values are not read: where they are damaged
/// the library returns an error, which the reader reports (when this was written, 300 parts
/// with random byte flips, each read by `report` and `merge`, crashed or hung nowhere else; the
/// later flips of docs/robustness.md were read by this function, so they do not test that),
/// and reading them would double the time of every read. Errors are the library's, contained as
/// in the readers; what the values mean is the reader's to check.
pub fn probe_file(path: &Path) -> Result<(), NetcdfError> {
    let _serialised = super::library_lock();
    super::quiet_hdf5();
    let _cache = super::SmallChunkCache::new();
    contained(path, || {
        let file = super::write::nc(path, ::netcdf::open(path), || "cannot open as netCDF".into())?;
        for a in file.attributes() {
            let name = a.name();
            super::write::nc(path, a.value(), || format!("global attribute '{name}'"))?;
        }
        for v in file.variables() {
            let name = v.name();
            for a in v.attributes() {
                let attr = a.name();
                super::write::nc(path, a.value(), || format!("variable '{name}': attribute '{attr}'"))?;
            }
            if !matches!(v.vartype(), NcVariableType::String) {
                continue;
            }
            let dims: Vec<usize> = v.dimensions().iter().map(|d| d.len()).collect();
            let along = v.dimensions().first().is_some_and(|d| d.is_unlimited());
            for k in 0..if along { dims[0] } else { 1 } {
                let ext: Vec<std::ops::Range<usize>> =
                    dims.iter().enumerate().map(|(i, &n)| if along && i == 0 { k..k + 1 } else { 0..n }).collect();
                if ext.iter().any(|r| r.is_empty()) {
                    break;
                }
                let ptrs: Vec<NcStr> =
                    super::write::nc(path, v.get_values::<NcStr, _>(ext), || format!("variable '{name}': read values"))?;
                super::read::take_strings(ptrs);
            }
        }
        Ok(())
    })
}
