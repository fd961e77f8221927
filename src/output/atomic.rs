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
        io::ErrorKind::PermissionDenied => " (check that the output directory is writable)",
        io::ErrorKind::NotFound => " (does the output directory exist?)",
        io::ErrorKind::StorageFull | io::ErrorKind::QuotaExceeded => " (the disk is full: free some space; no partial file was left)",
        _ => "",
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
    tmp.persist(path).map_err(|e| werr(e.error))?;
    // Sync the directory so that the rename itself survives a crash.
    if let Ok(d) = fs::File::open(&dir) {
        let _ = d.sync_all();
    }
    Ok(())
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
