//! Damaged results files: every command that reads one fails with exit 2 and a message naming the
//! file, and never panics, crashes or hangs (src/output/netcdf/guard.rs).
//!
//! `tests/data/damaged-netcdf/sound.nc` is the results file of `grainforce demo --grains 60
//! --increments 2`. The damaged files are made from it by the byte edits below, found by random
//! byte flips (docs/robustness.md): without the guard, reading the first makes the `netcdf` crate
//! panic (`Netcdf(-107)` unwrapped), the second makes libhdf5 dereference a bad pointer (SIGSEGV)
//! and the third makes glibc abort on a bad `free` (SIGABRT).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use grainforce::output::netcdf::{read_index, read_results, NetcdfError};

/// Name, and (offset, new byte) edits of `sound.nc`.
const DAMAGED: [(&str, &[(usize, u8)]); 3] =
    [("panic", &[(5699, 0o235)]), ("sigsegv", &[(9593, 0o302)]), ("sigabrt", &[(9295, 0o46), (9480, 0o211)])];

fn sound() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/damaged-netcdf/sound.nc")
}

/// Writes the damaged copies into `dir`; returns their paths, in the order of [`DAMAGED`].
fn damaged(dir: &Path) -> Vec<PathBuf> {
    let bytes = std::fs::read(sound()).unwrap();
    DAMAGED
        .iter()
        .map(|(name, edits)| {
            let mut b = bytes.clone();
            for &(at, v) in *edits {
                assert_ne!(b[at], v, "{name}: the edit at {at} changes the byte");
                b[at] = v;
            }
            let p = dir.join(format!("{name}.nc"));
            std::fs::write(&p, b).unwrap();
            p
        })
        .collect()
}

fn grainforce(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_grainforce")).current_dir(dir).args(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn the_sound_file_reads() {
    let r = read_results(&sound()).unwrap();
    assert_eq!(r.increments.len(), 2);
    let dir = tempfile::tempdir().unwrap();
    let o = grainforce(dir.path(), &["report", sound().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // A name that looks like an option reaches the probe as a file; a timeout beyond any
    // duration is "never", not a panic.
    std::fs::copy(sound(), dir.path().join("-run1.nc")).unwrap();
    let o = grainforce(dir.path(), &["report", "--", "-run1.nc"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // Not netCDF at all: the library's words once, not once more for each cause.
    std::fs::write(dir.path().join("notes.nc"), "not a netCDF file\n").unwrap();
    let o = grainforce(dir.path(), &["report", "notes.nc"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert_eq!(stderr(&o).matches("Unknown file format").count(), 1, "{}", stderr(&o));
    let o = Command::new(env!("CARGO_BIN_EXE_grainforce"))
        .current_dir(dir.path())
        .env("GRAINFORCE_PROBE_TIMEOUT", "1e30")
        .args(["report", "--", "-run1.nc"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

/// The reproducers are what they claim: read in a process of its own without the child-process
/// guard, the second and third kill it with a signal (if they stopped doing so, e.g. with a fixed
/// libhdf5, this test says so and the guard's need should be looked at again).
#[test]
fn unguarded_the_damaged_files_crash_the_netcdf_stack() {
    let dir = tempfile::tempdir().unwrap();
    let files = damaged(dir.path());
    // The hidden probe subcommand reads the file in-process, panics contained but crashes not.
    let o = grainforce(dir.path(), &["probe-netcdf", files[0].to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("the netCDF library failed on it"), "{}", stderr(&o));
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        for (f, sig) in files[1..].iter().zip([11, 6]) {
            let o = grainforce(dir.path(), &["probe-netcdf", f.to_str().unwrap()]);
            assert_eq!(o.status.signal(), Some(sig), "{}: {:?} {}", f.display(), o.status, stderr(&o));
        }
    }
}

/// In a library (no child-process probe): the panic is an error naming the file.
#[test]
fn the_library_turns_the_crates_panic_into_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = &damaged(dir.path())[0];
    for e in [read_results(p).map(|_| ()).unwrap_err(), read_index(p).map(|_| ()).unwrap_err()] {
        assert!(matches!(e, NetcdfError::Damaged { .. }), "{e:?}");
        let s = e.to_string();
        assert!(s.starts_with(&p.display().to_string()) && s.contains("damaged file"), "{s}");
    }
}

#[test]
fn every_reader_command_reports_a_damaged_file_with_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let sound = sound();
    for f in damaged(d) {
        let name = f.file_name().unwrap().to_str().unwrap().to_string();
        let commands: Vec<Vec<&str>> = vec![
            vec!["report", &name],
            vec!["plot", &name, "-o", "figs"],
            vec!["export-vtk", &name, "-o", "vtk"],
            vec!["merge", sound.to_str().unwrap(), &name, "-o", "merged.nc"],
        ];
        for args in commands {
            let o = grainforce(d, &args);
            let err = stderr(&o);
            assert_eq!(o.status.code(), Some(2), "{args:?}: {:?}\n{err}", o.status);
            assert!(err.contains(&format!("{name}: damaged file")), "{args:?}: the error names the file: {err}");
            assert!(!err.contains("panicked"), "{args:?}: {err}");
            assert!(!d.join("merged.nc").exists(), "{args:?}: no output from a damaged part");
        }
    }
}

/// A probe past its timeout is reported as a hang, naming the setting that changes it: a named
/// pipe that nobody writes stands in for a file that makes libhdf5 loop (reading it blocks for
/// ever), and the reader never opens it in-process.
#[cfg(unix)]
#[test]
fn a_probe_past_its_timeout_is_reported_as_a_hang() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("stuck.nc");
    assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let t = std::time::Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_grainforce"))
        .current_dir(dir.path())
        .env("GRAINFORCE_PROBE_TIMEOUT", "0.5")
        .args(["report", "stuck.nc"])
        .output()
        .unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("stuck.nc: damaged file") && err.contains("did not finish reading it in"), "{err}");
    assert!(err.contains("GRAINFORCE_PROBE_TIMEOUT"), "{err}");
    assert!(t.elapsed().as_secs_f64() < 30.0, "the child was killed at the timeout");
}

/// A results file that does not fit on its disk: the netCDF library says only "HDF error"; the
/// message says the device is full and what to do, and no partial file is left. Needs a small
/// tmpfs, so it runs where the test may mount one (as root, as in CI); elsewhere it says so.
#[test]
fn a_full_disk_is_named_and_leaves_no_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    assert!(!grainforce::output::netcdf::no_space_left(dir.path()), "a temporary directory with room is not full");
    let full = dir.path().join("full");
    std::fs::create_dir(&full).unwrap();
    let mounted = Command::new("mount").args(["-t", "tmpfs", "-o", "size=300k", "tmpfs"]).arg(&full).output();
    if !mounted.as_ref().is_ok_and(|o| o.status.success()) {
        eprintln!("skipped: cannot mount a small tmpfs here (needs root)");
        return;
    }
    struct Unmount<'a>(&'a Path);
    impl Drop for Unmount<'_> {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(self.0).status();
        }
    }
    let _unmount = Unmount(&full);
    assert!(grainforce::output::netcdf::no_space_left(&full), "300 KiB free is less than the 1 MiB probe: full");
    let demo = grainforce(dir.path(), &["demo", "d", "--grains", "300", "--increments", "2", "-q"]);
    assert!(demo.status.success(), "{}", stderr(&demo));
    let out = full.join("r.nc");
    let o = grainforce(&dir.path().join("d"), &["run", "campaign.toml", "-q", "-o", out.to_str().unwrap()]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("no space left on the device") && e.contains("r.nc") && e.contains("-o"), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    // Neither a partial results file nor an empty checkpoint directory.
    let left: Vec<_> = std::fs::read_dir(&full).unwrap().map(|d| d.unwrap().file_name()).collect();
    assert!(left.is_empty(), "left behind: {left:?}");

    // HDF5 writes much of a file at its close: a fabric.h5 that does not fit was once left
    // truncated and renamed into place, with exit 0. Fill the disk to 8 KiB of the end.
    let spheres = grainforce::fabric::volume::phantom::cubic_lattice(4, 6.0, 1.0, grainforce::tensor::Vec3::repeat(7.0));
    let labels = dir.path().join("labels.tif");
    grainforce::fabric::volume::phantom::write_tiff_u16(&labels, &spheres, [56, 56, 56]).unwrap();
    let filler = full.join("filler");
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&filler).unwrap();
        while f.write_all(&[0u8; 4096]).is_ok() {}
        let len = f.metadata().unwrap().len();
        f.set_len(len.saturating_sub(8192)).unwrap();
    }
    let fab = full.join("fab");
    let o = grainforce(dir.path(), &["fabric", labels.to_str().unwrap(), "--voxel-size", "10um", "--format", "h5", "-q", "-o", fab.to_str().unwrap()]);
    let e = stderr(&o);
    assert_ne!(o.status.code(), Some(0), "a fabric that does not fit is an error: {e}");
    assert!(e.contains("fabric.h5") && e.contains("the disk is full"), "{e}");
    let left: Vec<_> = std::fs::read_dir(&fab).map(|r| r.map(|d| d.unwrap().file_name()).collect()).unwrap_or_default();
    assert!(left.is_empty(), "left behind: {left:?}");
}

/// Under a file-size limit (`ulimit -f`) a write beyond it used to kill the process by SIGXFSZ,
/// leaving its temporary file: now the write fails, the error names the limit, and nothing is
/// left behind. The same for a table (`synth`'s CSV files).
#[test]
fn a_file_size_limit_is_named_and_leaves_no_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let demo = grainforce(dir.path(), &["demo", "d", "--grains", "300", "--increments", "2", "-q"]);
    assert!(demo.status.success(), "{}", stderr(&demo));
    let out = dir.path().join("out");
    std::fs::create_dir(&out).unwrap();
    let limited = |cwd: &Path, args: &str| {
        // bash's ulimit -f counts KiB.
        Command::new("bash").current_dir(cwd).arg("-c").arg(format!("ulimit -f 200 && exec {} {args}", env!("CARGO_BIN_EXE_grainforce"))).output().unwrap()
    };
    let o = limited(&dir.path().join("d"), &format!("run campaign.toml -q -o {}", out.join("r.nc").display()));
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("file-size limit of 204800 bytes") && e.contains("ulimit -f") && e.contains("r.nc"), "{e}");
    let left: Vec<_> = std::fs::read_dir(&out).unwrap().map(|d| d.unwrap().file_name()).collect();
    assert!(left.is_empty(), "left behind: {left:?}");
    let o = limited(&out, "synth --grains 3000 --equilibrium-only -q -o s");
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("ulimit -f") && e.contains("no partial file"), "{e}");
    let left: Vec<_> = std::fs::read_dir(out.join("s")).map(|r| r.map(|d| d.unwrap().file_name()).collect()).unwrap_or_default();
    assert!(left.is_empty(), "left behind: {left:?}");
}
