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
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::Once;

use ::netcdf::types::NcVariableType;

use super::{NcStr, NetcdfError};

/// The hidden subcommand that runs [`probe_file`] in the child.
pub const PROBE_SUBCOMMAND: &str = "probe-netcdf";

pub use crate::probe::{probe_timeout, PROBE_TIMEOUT_ENV};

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

/// Probe every results file in a child process, `exe probe-netcdf FILE`, before reading it in
/// this one (and every HDF5 input: `exe probe-labels`, `exe probe-hdf5`, [`crate::probe`]). The
/// command line calls this with `std::env::current_exe()`; `exe` must be a `grainforce` binary.
pub fn enable_probe(exe: PathBuf) {
    crate::probe::enable(exe);
}

/// Records `path`, just written by this process, as sound: the readers do not probe it.
pub(crate) fn trust(path: &Path) {
    crate::probe::trust(path);
}

/// Checks, in a child process, that reading `path` neither crashes nor hangs the netCDF stack
/// (where [`enable_probe`] was called; otherwise does nothing). A file that does not exist, or
/// whose child cannot be started, is left to the reader's own error.
pub(crate) fn probe(path: &Path) -> Result<(), NetcdfError> {
    use crate::probe::ChildEnd;
    let damaged = |detail: String| NetcdfError::Damaged { path: path.to_path_buf(), detail };
    let (code, stderr) = match crate::probe::run_child(&[PROBE_SUBCOMMAND.into()], path) {
        None | Some(ChildEnd::Sound) => return Ok(()),
        Some(ChildEnd::TimedOut(timeout)) => {
            return Err(damaged(crate::probe::timed_out("netCDF", timeout)))
        }
        Some(ChildEnd::Signal(sig)) => {
            return Err(damaged(format!("the netCDF/HDF5 library crashed reading it, {}", ChildEnd::signal_name(sig))))
        }
        Some(ChildEnd::Failed(code, stderr)) => (code, stderr),
    };
    // The child's own error (it names the file), e.g. not netCDF at all, or an error the library
    // returned: the file is not read here, since the child stopped there and did not look further.
    let message = crate::probe::error_line(&stderr);
    // The child's own finding that the file is damaged (a contained panic) is that error here.
    let prefix = format!("{}: damaged file: ", path.display());
    if let Some(rest) = message.strip_prefix(&prefix) {
        let detail = rest.split("; restore it from a copy").next().unwrap_or(rest);
        return Err(damaged(detail.to_string()));
    }
    match code {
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
    if !crate::probe::enabled() {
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
