//! Outputs are written whole or not at all: to a temporary file beside the target, flushed and
//! synced, then renamed over it. An interrupted run leaves the previous file (or none), never half
//! of one.

use std::fs;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// An error while writing an output file.
#[derive(Debug, thiserror::Error)]
#[error("cannot write {}: {source}{}", path.display(), hint(source))]
pub struct WriteError {
    /// The file that was being written.
    pub path: PathBuf,
    /// The underlying error.
    #[source]
    pub source: io::Error,
}

fn hint(e: &io::Error) -> &'static str {
    match e.kind() {
        _ if is_no_space(e) => " (the disk is full: free some space; no partial file was left)",
        _ if is_too_large(e) => " (the file-size limit of this process was reached, `ulimit -f`: raise it, or write elsewhere; no partial file was left)",
        io::ErrorKind::PermissionDenied => " (check that the output directory is writable)",
        io::ErrorKind::NotFound => " (does the output directory exist?)",
        _ => "",
    }
}

/// A full disk (ENOSPC) or quota (EDQUOT).
fn is_no_space(e: &io::Error) -> bool {
    matches!(e.kind(), io::ErrorKind::StorageFull | io::ErrorKind::QuotaExceeded) || matches!(e.raw_os_error(), Some(28 | 122))
}

/// A write beyond the process's file-size limit (EFBIG; `ulimit -f`, with SIGXFSZ ignored, as
/// [`ignore_file_size_signal`] makes it).
fn is_too_large(e: &io::Error) -> bool {
    matches!(e.kind(), io::ErrorKind::FileTooLarge) || e.raw_os_error() == Some(27)
}

/// The process's file-size limit (`ulimit -f`, RLIMIT_FSIZE) in bytes, where there is one.
pub fn file_size_limit() -> Option<u64> {
    #[cfg(unix)]
    {
        let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: getrlimit writes the struct it is given, nothing else.
        if unsafe { libc::getrlimit(libc::RLIMIT_FSIZE, &mut r) } == 0 && r.rlim_cur != libc::RLIM_INFINITY {
            return Some(r.rlim_cur as u64);
        }
    }
    None
}

/// Makes a write beyond the file-size limit fail with EFBIG instead of killing the process by
/// SIGXFSZ (its default action), so that the writer removes its temporary file and says why. Set
/// once by the command line.
pub fn ignore_file_size_signal() {
    #[cfg(unix)]
    // SAFETY: setting a signal's disposition to SIG_IGN installs no handler code.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
}

/// Whether the temporary file `tmp` of a failed write reached the process's
/// [file-size limit](file_size_limit): the netCDF library reports that only as an HDF error.
pub fn at_file_size_limit(tmp: &Path) -> Option<u64> {
    let limit = file_size_limit()?;
    let len = fs::metadata(tmp).ok()?.len();
    // HDF5 writes blocks: a failed write leaves the file at or just under the limit.
    (len + 64 * 1024 >= limit).then_some(limit)
}

/// Whether the file system of `dir` is out of space: a 1 MiB probe file written and synced there
/// fails with "no space" (ENOSPC, or EDQUOT for a quota). The netCDF library reports a full
/// disk only as "NetCDF: HDF error"; its writers ask this on a failure, before their partial
/// temporary file is removed (so that the space it holds still counts).
pub fn no_space_left(dir: &Path) -> bool {
    let dir = if dir.as_os_str().is_empty() { Path::new(".") } else { dir };
    let Ok(mut f) = tempfile::Builder::new().prefix(".grainforce-space-probe.").tempfile_in(dir) else {
        return false;
    };
    match f.write_all(&vec![0u8; 1 << 20]).and_then(|_| f.flush()).and_then(|_| f.as_file().sync_all()) {
        Ok(()) => false,
        Err(e) => is_no_space(&e),
    }
}

/// The error of an HDF5 writer for `path`: HDF5 gives the operating system's error only as text
/// (`errno = 28, error message = 'No space left on device'`); a full disk (ENOSPC) or quota
/// (EDQUOT) becomes that `io::Error`, with its hint, instead of HDF5's multi-line report.
pub fn hdf5_write_error(path: &Path, message: &str) -> WriteError {
    let source = if message.contains("errno = 28,") {
        io::Error::from_raw_os_error(28)
    } else if message.contains("errno = 122,") {
        io::Error::from_raw_os_error(122)
    } else {
        io::Error::other(message.to_string())
    };
    WriteError { path: path.to_path_buf(), source }
}

/// Writes `path` atomically: `fill` writes into a buffered temporary file in the same directory,
/// which is synced and renamed to `path` only if `fill` succeeds. On any error the temporary file
/// is removed.
pub fn write_atomic<F>(path: &Path, fill: F) -> Result<(), WriteError>
where
    F: FnOnce(&mut dyn Write) -> io::Result<()>,
{
    let werr = |source| WriteError { path: path.to_path_buf(), source };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut builder = tempfile::Builder::new();
    let prefix = format!(".{name}.");
    builder.prefix(&prefix).suffix(".tmp");
    // tempfile's default mode is 0600; an output file gets the usual 0644 (less the umask).
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(fs::Permissions::from_mode(0o644));
    }
    let tmp = builder.tempfile_in(&dir).map_err(werr)?;
    {
        let mut w = BufWriter::new(tmp.as_file());
        fill(&mut w).map_err(werr)?;
        w.flush().map_err(werr)?;
    }
    tmp.as_file().sync_all().map_err(werr)?;
    let staged = STAGED.with(|s| match s.borrow_mut().as_mut() {
        Some(list) => {
            list.push((tmp, path.to_path_buf(), dir.clone()));
            None
        }
        None => Some(tmp),
    });
    match staged {
        Some(tmp) => persist(tmp, path, &dir),
        None => Ok(()),
    }
}

fn persist(tmp: tempfile::NamedTempFile, path: &Path, dir: &Path) -> Result<(), WriteError> {
    tmp.persist(path).map_err(|e| WriteError { path: path.to_path_buf(), source: e.error })?;
    // Sync the directory so that the rename itself survives a crash.
    if let Ok(d) = fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

type Staged = Vec<(tempfile::NamedTempFile, PathBuf, PathBuf)>;

thread_local! {
    /// The files [`write_atomic`] wrote inside [`all_or_none`], not yet renamed into place.
    static STAGED: std::cell::RefCell<Option<Staged>> = const { std::cell::RefCell::new(None) };
}

/// Runs `write`, whose [`write_atomic`] calls (on this thread) are each written and synced to a
/// temporary file but renamed into place only when `write` has succeeded: a set of files that
/// belong together (grains.csv and contacts.csv of one volume) is replaced whole or not at all.
/// A full disk on the second file used to leave the first one new and the second one old: a
/// mismatched pair. On an error every temporary file is removed and the old files stay.
pub fn all_or_none<T, E: From<WriteError>>(write: impl FnOnce() -> Result<T, E>) -> Result<T, E> {
    let outer = STAGED.with(|s| s.borrow_mut().replace(Vec::new()));
    let r = write();
    let staged = STAGED.with(|s| std::mem::replace(&mut *s.borrow_mut(), outer)).unwrap_or_default();
    // On an error the staged temporary files are dropped here, which removes them.
    let v = r?;
    // Nested in another set: that one renames these with its own.
    let ours = STAGED.with(|s| match s.borrow_mut().as_mut() {
        Some(outer) => {
            outer.extend(staged);
            Vec::new()
        }
        None => staged,
    });
    for (tmp, path, dir) in ours {
        persist(tmp, &path, &dir)?;
    }
    Ok(v)
}

/// A temporary path beside `path` for writers (such as netCDF) that need a file name rather than
/// a stream; [`finish_atomic`] renames it into place.
pub fn temp_path_for(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    dir.join(format!(".{name}.{}.tmp", std::process::id()))
}

/// Syncs `tmp` and renames it to `path`; removes `tmp` on failure.
pub fn finish_atomic(tmp: &Path, path: &Path) -> Result<(), WriteError> {
    let res = (|| {
        fs::File::open(tmp)?.sync_all()?;
        fs::rename(tmp, path)
    })();
    if let Err(source) = res {
        let _ = fs::remove_file(tmp);
        return Err(WriteError { path: path.to_path_buf(), source });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_set_of_files_is_replaced_whole_or_not_at_all() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("grains.csv"), dir.path().join("contacts.csv"));
        write_atomic(&a, |w| w.write_all(b"old a")).unwrap();
        write_atomic(&b, |w| w.write_all(b"old b")).unwrap();
        // The second write fails (a full disk): the first is not renamed into place either.
        let r: Result<(), WriteError> = all_or_none(|| {
            write_atomic(&a, |w| w.write_all(b"new a"))?;
            assert_eq!(fs::read(&a).unwrap(), b"old a", "staged, not yet in place");
            write_atomic(&b, |_| Err(io::Error::from_raw_os_error(28)))
        });
        assert!(r.unwrap_err().to_string().contains("the disk is full"));
        assert_eq!((fs::read(&a).unwrap(), fs::read(&b).unwrap()), (b"old a".to_vec(), b"old b".to_vec()));
        let left: Vec<_> = fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left.len(), 2, "no temporary file left: {left:?}");
        // Both succeed, nested in an outer set: in place when the outer set ends.
        all_or_none(|| {
            all_or_none(|| write_atomic(&a, |w| w.write_all(b"new a")))?;
            assert_eq!(fs::read(&a).unwrap(), b"old a", "the outer set renames it");
            write_atomic(&b, |w| w.write_all(b"new b"))
        })
        .unwrap();
        assert_eq!((fs::read(&a).unwrap(), fs::read(&b).unwrap()), (b"new a".to_vec(), b"new b".to_vec()));
        // Outside a set, a write is in place at once.
        write_atomic(&a, |w| w.write_all(b"third")).unwrap();
        assert_eq!(fs::read(&a).unwrap(), b"third");
    }

    #[test]
    fn failed_fill_leaves_nothing_and_keeps_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.csv");
        write_atomic(&p, |w| w.write_all(b"old\n")).unwrap();
        let r = write_atomic(&p, |w| {
            w.write_all(b"partial")?;
            Err(io::Error::other("boom"))
        });
        assert!(r.is_err());
        assert_eq!(fs::read_to_string(&p).unwrap(), "old\n");
        let names: Vec<_> = fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 1, "temporary file left behind: {names:?}");
    }
}
