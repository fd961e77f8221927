//! Reading a file first in a child process: libhdf5 (under netCDF-4 results files, HDF5 label
//! volumes, tables and grain files alike) can crash (SIGSEGV, SIGABRT) or loop forever on a damaged file, and neither is an
//! error return that the reader could report. The readers therefore have the file read by the
//! running executable, re-invoked with a hidden subcommand, under a timeout that grows with the
//! file's size; a child killed by a signal or still running at the timeout makes the file damaged,
//! and the reader never opens it in this process.
//!
//! This module is what the probes share: the executable ([`enable`]), the files found sound (by
//! path, size and modification time: a file is probed once per process), the timeout, and running
//! the child ([`run_child`], [`check_input`]). [`crate::output::netcdf`] probes results files
//! with it, [`crate::fabric::volume`] HDF5 label volumes, and the readers of HDF5 tables and
//! ImageD11 grain files their files ([`PROBE_HDF5_SUBCOMMAND`], [`read_hdf5_through`]).

use std::collections::HashMap;
use std::ffi::OsString;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant, SystemTime};

/// The environment variable that overrides [`PROBE_BASE_TIMEOUT`], in seconds (tests use a short
/// one; a slow file system may need a longer one).
pub const PROBE_TIMEOUT_ENV: &str = "GRAINFORCE_PROBE_TIMEOUT";

/// The probe's timeout for an empty file; it adds one second per [`PROBE_BYTES_PER_SECOND`]. The
/// probe of a valid 8 MB results file takes 0.04 s (docs/robustness.md): the timeout is far
/// beyond what a sound file needs, and a hang costs that long before it is reported.
pub const PROBE_BASE_TIMEOUT: Duration = Duration::from_secs(10);

/// The slowest read rate the probe's timeout allows for, bytes per second.
pub const PROBE_BYTES_PER_SECOND: u64 = 5_000_000;

/// The executable the probes re-invoke; unset: no probe.
static PROBE_EXE: OnceLock<PathBuf> = OnceLock::new();

/// Probe files in a child process, `exe <subcommand> … FILE`, before reading them in this one.
/// The command line calls this with `std::env::current_exe()`; `exe` must be a `grainforce`
/// binary. The library used on its own (tests, other programs) does not probe, since the
/// executable it runs in cannot be re-invoked as `grainforce`.
pub fn enable(exe: PathBuf) {
    let _ = PROBE_EXE.set(exe);
}

/// Whether [`enable`] was called.
pub fn enabled() -> bool {
    PROBE_EXE.get().is_some()
}

/// The executable given to [`enable`], if it was called.
pub fn exe() -> Option<&'static Path> {
    PROBE_EXE.get().map(PathBuf::as_path)
}

/// A command for a probe's child: `exe`, with no file descriptor of this process but its standard
/// streams. libhdf5 opens files without `O_CLOEXEC` and `flock`s them; a child that inherited the
/// descriptor of a results file being written by another thread would keep that file's lock for
/// its whole life, and the next open of it for writing (a checkpoint) would fail with "unable to
/// lock file". The streaming child of a label volume lives as long as the extraction.
pub fn child_command(exe: &Path) -> Command {
    let mut c = Command::new(exe);
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: between fork and exec only async-signal-safe calls (close_range, fcntl,
        // getrlimit via sysconf) are made, on descriptors of the child's own copy of the table;
        // nothing is allocated. Marked close-on-exec rather than closed: std's own pipe that
        // reports a failed exec is already close-on-exec and must stay open until the exec.
        unsafe {
            c.pre_exec(|| {
                if libc::syscall(libc::SYS_close_range, 3u32, u32::MAX, libc::CLOSE_RANGE_CLOEXEC) != 0 {
                    let max = libc::sysconf(libc::_SC_OPEN_MAX);
                    let max = if max < 0 { 1024 } else { max.min(1 << 20) as i32 };
                    for fd in 3..max {
                        libc::fcntl(fd, libc::F_SETFD, libc::FD_CLOEXEC);
                    }
                }
                Ok(())
            });
        }
    }
    c
}

/// Reads a child's standard error to its end on a thread (a child blocked on a full pipe would
/// look like a hang) and returns its last 64 KiB: the error is the last line.
pub fn collect_stderr(mut pipe: Option<std::process::ChildStderr>) -> std::thread::JoinHandle<String> {
    std::thread::spawn(move || {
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
    })
}

/// Files probed (or written by this process) and found sound: path → (size, modification time).
fn sound() -> &'static Mutex<HashMap<PathBuf, (u64, SystemTime)>> {
    static SOUND: OnceLock<Mutex<HashMap<PathBuf, (u64, SystemTime)>>> = OnceLock::new();
    SOUND.get_or_init(|| Mutex::new(HashMap::new()))
}

fn stamp(path: &Path) -> Option<(u64, SystemTime)> {
    let m = std::fs::metadata(path).ok()?;
    Some((m.len(), m.modified().ok()?))
}

/// Records `path`, just written by this process (or probed), as sound: it is not probed again
/// while its size and modification time are unchanged.
pub fn trust(path: &Path) {
    if !enabled() {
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

/// How the child of [`run_child`] ended.
#[derive(Debug)]
pub enum ChildEnd {
    /// It exited 0: the file is sound (and recorded as such).
    Sound,
    /// It was killed by this signal (unix).
    Signal(i32),
    /// It was still running at this timeout, and was killed.
    TimedOut(Duration),
    /// It exited with this code (`None`: no code) and this standard error (its last 64 KiB).
    Failed(Option<i32>, String),
}

impl ChildEnd {
    /// What a signal means, in words, e.g. `signal 11 (SIGSEGV)`.
    pub fn signal_name(sig: i32) -> String {
        let name = match sig {
            11 => " (SIGSEGV)",
            7 => " (SIGBUS)",
            6 => " (SIGABRT)",
            9 => " (SIGKILL: out of memory?)",
            _ => "",
        };
        format!("signal {sig}{name}")
    }
}

/// Runs `exe <args…> -- <path>` (where [`enable`] was called) and waits for it, at most
/// [`probe_timeout`] of the file's size. `None`: no probe — not enabled, the file already found
/// sound (unchanged), or no file or no child to start (left to the reader's own error).
pub fn run_child(args: &[OsString], path: &Path) -> Option<ChildEnd> {
    let exe = PROBE_EXE.get()?;
    let s = stamp(path)?;
    if sound().lock().unwrap_or_else(|p| p.into_inner()).get(path) == Some(&s) {
        return None;
    }
    let mut child = child_command(exe)
        .args(args)
        .arg("--") // a file named `-x.nc` is not an option
        .arg(path)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .ok()?;
    let reader = collect_stderr(child.stderr.take());
    let timeout = probe_timeout(s.0);
    let t0 = Instant::now();
    let mut pause = Duration::from_millis(1);
    let status: Option<ExitStatus> = loop {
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
                return None;
            }
        }
    };
    let stderr = reader.join().unwrap_or_default();
    let Some(status) = status else {
        return Some(ChildEnd::TimedOut(timeout));
    };
    if status.success() {
        sound().lock().unwrap_or_else(|p| p.into_inner()).insert(path.to_path_buf(), s);
        return Some(ChildEnd::Sound);
    }
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = status.signal() {
            return Some(ChildEnd::Signal(sig));
        }
    }
    Some(ChildEnd::Failed(status.code(), stderr))
}

/// Why a file whose child `library` did not finish reading in `timeout` is called damaged.
pub fn timed_out(library: &str, timeout: Duration) -> String {
    format!(
        "the {library} library did not finish reading it in {:.1} s (a damaged file can make it loop forever; if the file is sound and the file system this slow, raise {PROBE_TIMEOUT_ENV}, in seconds)",
        timeout.as_secs_f64()
    )
}

/// The error line of a child's standard error: its last `error: …` line, or its last non-empty
/// line.
pub fn error_line(stderr: &str) -> &str {
    stderr
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("error: "))
        .or_else(|| stderr.lines().rev().find(|l| !l.trim().is_empty()))
        .unwrap_or("")
        .trim()
}

/// The hidden subcommand whose child reads an HDF5 input file whole ([`read_hdf5_through`]).
pub const PROBE_HDF5_SUBCOMMAND: &str = "probe-hdf5";

/// For an input file: runs the child `exe <args…> -- path` ([`run_child`]) and says whether the
/// file is damaged: `Err(detail)` if the child was killed by a signal, was still reading at the
/// timeout, or failed otherwise than with a clean error (exit 2, which the reader in this process
/// meets too, and reports with its place).
pub fn check_input(args: &[OsString], path: &Path) -> Result<(), String> {
    match run_child(args, path) {
        None | Some(ChildEnd::Sound) | Some(ChildEnd::Failed(Some(2), _)) => Ok(()),
        Some(ChildEnd::Signal(sig)) => Err(format!("the HDF5 library crashed reading it, {}", ChildEnd::signal_name(sig))),
        Some(ChildEnd::TimedOut(t)) => Err(timed_out("HDF5", t)),
        Some(ChildEnd::Failed(code, stderr)) => {
            let line = error_line(&stderr);
            Err(format!(
                "the check of it in a child process failed (exit {}){}",
                code.map_or("?".to_string(), |c| c.to_string()),
                if line.is_empty() { String::new() } else { format!(": {line}") }
            ))
        }
    }
}

/// [`check_input`] of an HDF5 tables or grain file by [`read_hdf5_through`] in the child, as an
/// [`crate::error::InputError`] naming the file.
pub fn check_hdf5_input(path: &Path) -> Result<(), crate::error::InputError> {
    check_input(&[PROBE_HDF5_SUBCOMMAND.into()], path).map_err(|d| {
        crate::error::InputError::new(crate::error::InputErrorKind::Format, path, format!("damaged file: {d}; restore it from a copy, or write it again"))
    })
}

/// What the child of [`check_hdf5_input`] does: opens `path` with libhdf5 and reads every group,
/// every attribute and every dataset whole (as numbers, or as variable-length strings), as the
/// readers of HDF5 tables (`fabric::h5tables`) and ImageD11 grain files do. The library's error
/// returns are ignored (the readers report them): only a crash or a hang matters here. Not for
/// label volumes, which a child reads and streams ([`crate::fabric::volume::stream`]).
pub fn read_hdf5_through(path: &Path) -> Result<(), crate::error::InputError> {
    use hdf5_metno as hdf5;
    use hdf5::types::{VarLenAscii, VarLenUnicode};
    fn attrs(loc: &hdf5::Location) {
        for name in loc.attr_names().unwrap_or_default() {
            if let Ok(a) = loc.attr(&name) {
                let _ = a.read_raw::<f64>().is_ok() || a.read_raw::<i64>().is_ok() || a.read_raw::<VarLenUnicode>().is_ok() || a.read_raw::<VarLenAscii>().is_ok();
            }
        }
    }
    fn walk(g: &hdf5::Group, depth: usize) {
        attrs(g);
        if depth > 32 {
            return;
        }
        for m in g.member_names().unwrap_or_default() {
            if let Ok(sub) = g.group(&m) {
                walk(&sub, depth + 1);
            } else if let Ok(ds) = g.dataset(&m) {
                attrs(&ds);
                let _ = crate::fabric::volume::source::missing_filter(&ds);
                let _ = ds.shape();
                let _ = ds.dtype().and_then(|t| t.to_descriptor());
                let _ = ds.read_raw::<f64>().is_ok() || ds.read_raw::<i64>().is_ok() || ds.read_raw::<VarLenUnicode>().is_ok() || ds.read_raw::<VarLenAscii>().is_ok();
            }
        }
    }
    let file = hdf5::File::open(path).map_err(|e| crate::error::InputError::new(crate::error::InputErrorKind::Io, path, format!("cannot open as HDF5: {e}")))?;
    walk(&file, 0);
    Ok(())
}
